//! A run's status and why it ended: closed sets, stored and sent as their snake_case names (serde
//! and sqlx alike), with the one mapping from how the core ended an experiment to what the archive
//! records. Nothing compares statuses as strings.

use rt_core::experiment::{Trip, TripReason};
use rt_core::protocol::EndReason;
use serde::{Deserialize, Serialize};

/// Where a run is in its life.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize, utoipa::ToSchema)]
#[serde(rename_all = "snake_case")]
pub enum RunStatus {
    /// Recorded, waiting for the core (realtime) or a worker (simulated).
    Queued,
    Running,
    Completed,
    /// Ended early by the Stop command.
    Stopped,
    /// Ended by a safety stop: the E-STOP, the watchdog, an envelope limit, a rig fault
    /// (`end_reason` says which).
    Tripped,
    /// Ended by a fault of the system: the core refused or lost it, the archive failed.
    Aborted,
    /// Cut off by a server restart; its data up to then is kept.
    Interrupted,
}

impl RunStatus {
    /// Whether the run has ended.
    pub fn ended(self) -> bool {
        !matches!(self, RunStatus::Queued | RunStatus::Running)
    }
}

/// Why a run ended (its `end_reason`).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize, utoipa::ToSchema)]
#[serde(rename_all = "snake_case")]
pub enum RunEnd {
    Completed,
    /// The Stop command.
    Stop,
    /// The E-STOP.
    Estop,
    /// The core's watchdog: no heartbeat from the server in time.
    Watchdog,
    AngleLimit,
    PressureLimit,
    RigFault,
    /// A trip the core did not say more about.
    Tripped,
    /// The archive refused the run's samples; they were spilled to a file and the run stopped.
    ArchiveFailed,
    ServerRestarted,
    CoreConnectionLost,
    /// The core exited (signal, its parent gone) and ended the run safely.
    CoreShutdown,
    /// The core refused the start, or did not answer it (`end_detail` says which and why).
    Refused,
    SimulationFailed,
}

impl RunEnd {
    /// The end a trip of this reason gives.
    pub fn of_trip(reason: TripReason) -> RunEnd {
        match reason {
            TripReason::AngleLimit => RunEnd::AngleLimit,
            TripReason::PressureLimit => RunEnd::PressureLimit,
            TripReason::RigFault => RunEnd::RigFault,
            TripReason::Estop => RunEnd::Estop,
            // The rig's own E-STOP button: an E-STOP like the console's (the trip says which).
            TripReason::HardwareEstop => RunEnd::Estop,
            TripReason::Watchdog => RunEnd::Watchdog,
            // The archive's end reasons have no `daq_error` yet; the trip event keeps the core's words.
            TripReason::DaqError => RunEnd::RigFault,
            // Latched at a core's start, so it never ends a run; listed for completeness.
            TripReason::CoreRestarted => RunEnd::Tripped,
        }
    }
}

/// How the core's end of an experiment is archived.
pub fn from_core(reason: EndReason, trip: Option<Trip>) -> (RunStatus, RunEnd) {
    match reason {
        EndReason::Completed => (RunStatus::Completed, RunEnd::Completed),
        EndReason::Stopped => (RunStatus::Stopped, RunEnd::Stop),
        EndReason::Estop => (RunStatus::Tripped, RunEnd::Estop),
        EndReason::Watchdog => (RunStatus::Tripped, RunEnd::Watchdog),
        EndReason::Tripped => (RunStatus::Tripped, trip.map_or(RunEnd::Tripped, |t| RunEnd::of_trip(t.reason))),
        EndReason::Shutdown => (RunStatus::Interrupted, RunEnd::CoreShutdown),
    }
}

/// Stores a closed set as its serde name (text) in either engine (sqlx's `Any` driver, which its
/// derive does not cover).
macro_rules! stored_by_name {
    ($t:ty) => {
        impl sqlx::Type<sqlx::Any> for $t {
            fn type_info() -> sqlx::any::AnyTypeInfo {
                <String as sqlx::Type<sqlx::Any>>::type_info()
            }

            fn compatible(ty: &sqlx::any::AnyTypeInfo) -> bool {
                <String as sqlx::Type<sqlx::Any>>::compatible(ty)
            }
        }

        impl<'q> sqlx::Encode<'q, sqlx::Any> for $t {
            fn encode_by_ref(
                &self,
                buf: &mut <sqlx::Any as sqlx::Database>::ArgumentBuffer,
            ) -> Result<sqlx::encode::IsNull, sqlx::error::BoxDynError> {
                <String as sqlx::Encode<'q, sqlx::Any>>::encode(name(self), buf)
            }
        }

        impl<'r> sqlx::Decode<'r, sqlx::Any> for $t {
            fn decode(value: sqlx::any::AnyValueRef<'r>) -> Result<Self, sqlx::error::BoxDynError> {
                let text = <String as sqlx::Decode<'r, sqlx::Any>>::decode(value)?;
                Ok(serde_json::from_value(serde_json::Value::String(text))?)
            }
        }
    };
}
stored_by_name!(RunStatus);
stored_by_name!(RunEnd);

/// The snake_case name a status or an end goes by on the wire and in the archive (for a log line).
pub fn name(value: impl Serialize) -> String {
    serde_json::to_value(value).ok().and_then(|v| v.as_str().map(str::to_string)).unwrap_or_default()
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn names_on_the_wire_are_the_archives() {
        assert_eq!(serde_json::to_value(RunStatus::Interrupted).unwrap(), "interrupted");
        assert_eq!(serde_json::to_value(RunEnd::ArchiveFailed).unwrap(), "archive_failed");
        assert_eq!(serde_json::from_value::<RunStatus>("queued".into()).unwrap(), RunStatus::Queued);
        assert!(serde_json::from_value::<RunStatus>("finished".into()).is_err());
    }

    #[test]
    fn every_core_end_maps_to_one_archived_end() {
        let trip = Trip::without_value(TripReason::PressureLimit, 1.0);
        assert_eq!(from_core(EndReason::Tripped, Some(trip)), (RunStatus::Tripped, RunEnd::PressureLimit));
        assert_eq!(from_core(EndReason::Estop, None), (RunStatus::Tripped, RunEnd::Estop));
        assert_eq!(from_core(EndReason::Stopped, None), (RunStatus::Stopped, RunEnd::Stop));
        let hardware = Trip::without_value(TripReason::HardwareEstop, 0.4);
        assert_eq!(from_core(EndReason::Estop, Some(hardware)), (RunStatus::Tripped, RunEnd::Estop));
        assert_eq!(RunEnd::of_trip(TripReason::HardwareEstop), RunEnd::Estop);
        assert_eq!(from_core(EndReason::Shutdown, None), (RunStatus::Interrupted, RunEnd::CoreShutdown));
        assert!(!RunStatus::Running.ended() && RunStatus::Aborted.ended());
    }

    #[test]
    fn a_log_line_names_them_as_the_api_does() {
        assert_eq!(name(RunStatus::Tripped), "tripped");
        assert_eq!(name(RunEnd::CoreConnectionLost), "core_connection_lost");
    }
}
