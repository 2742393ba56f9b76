//! One experiment, stepped tick by tick: reference, controller or open-loop program, and the safety
//! envelope. This is the code the simulator runner and the real-time loop both drive.
//!
//! Each tick: read the sensors, check the envelope on the measured values, compute the command (or the
//! safe command once tripped), write the valves, and return the tick's [`Sample`]. A trip latches: the
//! experiment ends at that tick with both muscles commanded to P0. `tick` allocates nothing, reads no
//! clock and does no I/O beyond the [`Rig`] it is handed.

use serde::{Deserialize, Serialize};

use crate::controller::{ControlTerms, Controller, Gains};
use crate::reference::Reference;
use crate::rig::{PressureCommand, Rig, RigFault, SensorReading};
use crate::spec::{Envelope, ExperimentConfig, Program};

/// Everything recorded at one tick. Angles in radians, pressures in pascals, voltages in volts.
#[derive(Debug, Clone, Copy, PartialEq, Default, Serialize, Deserialize)]
pub struct Sample {
    /// Tick index from the experiment's start (0-based): the sequence number of the sample.
    pub seq: u64,
    pub t_s: f64,
    pub theta_ref_rad: f64,
    /// Measured angle (encoder).
    pub theta_rad: f64,
    /// θr − θ (against the raw reference, whatever the controller uses).
    pub error_rad: f64,
    pub p1_cmd_pa: f64,
    pub p2_cmd_pa: f64,
    /// Measured pressures (sensors).
    pub p1_pa: f64,
    pub p2_pa: f64,
    pub v1_volts: f64,
    pub v2_volts: f64,
    pub u_p_pa: f64,
    pub u_i_pa: f64,
    pub u_ff_pa: f64,
}

/// Why a trip happened.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[cfg_attr(feature = "openapi", derive(utoipa::ToSchema))]
#[serde(rename_all = "snake_case")]
pub enum TripReason {
    /// |θ| crossed the envelope's angle limit.
    AngleLimit,
    /// A measured pressure crossed the envelope's pressure limit.
    PressureLimit,
    /// The rig's I/O failed.
    RigFault,
    /// The operator pressed the emergency stop.
    Estop,
    /// The controlling server stopped sending heartbeats during an experiment.
    Watchdog,
    /// A hardware rig's board failed a read or write, or a sensor read outside its physical range.
    DaqError,
    /// The core started after one that did not end cleanly (a crash, a kill, its server gone):
    /// latched at start until someone clears it (`serve --latch-file`).
    CoreRestarted,
    /// A hardware rig's E-STOP chain (`[estop_input]`) opened: a button was pressed, a wire cut, or
    /// the input could not be read.
    HardwareEstop,
}

impl TripReason {
    pub fn as_str(self) -> &'static str {
        match self {
            TripReason::AngleLimit => "angle_limit",
            TripReason::PressureLimit => "pressure_limit",
            TripReason::RigFault => "rig_fault",
            TripReason::Estop => "estop",
            TripReason::Watchdog => "watchdog",
            TripReason::DaqError => "daq_error",
            TripReason::CoreRestarted => "core_restarted",
            TripReason::HardwareEstop => "hardware_estop",
        }
    }
}

/// A latched trip: the reason, when, and the measured value against its limit (SI). A watchdog
/// trip's value is how long the heartbeats had been silent, and its limit the watchdog, seconds.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct Trip {
    pub reason: TripReason,
    pub t_s: f64,
    pub value: f64,
    pub limit: f64,
}

impl Trip {
    /// A trip that carries no measured value (fault, e-stop, watchdog).
    pub fn without_value(reason: TripReason, t_s: f64) -> Trip {
        Trip { reason, t_s, value: 0.0, limit: 0.0 }
    }

    /// The trip a rig's fault gives: `daq_error` for a hardware board's, `rig_fault` otherwise.
    fn of_fault(fault: RigFault, t_s: f64) -> Trip {
        let reason = if fault == RigFault::Daq { TripReason::DaqError } else { TripReason::RigFault };
        Trip::without_value(reason, t_s)
    }
}

impl std::fmt::Display for Trip {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        match self.reason {
            TripReason::AngleLimit => write!(
                f,
                "angle {:.2}° crossed the ±{:.2}° limit at t = {:.4} s",
                self.value.to_degrees(),
                self.limit.to_degrees(),
                self.t_s
            ),
            TripReason::PressureLimit => write!(
                f,
                "pressure {:.2} psi crossed the {:.2} psi limit at t = {:.4} s",
                crate::units::pa_to_psi(self.value),
                crate::units::pa_to_psi(self.limit),
                self.t_s
            ),
            TripReason::RigFault => write!(f, "rig I/O fault at t = {:.4} s", self.t_s),
            TripReason::DaqError => write!(f, "DAQ read or write failed at t = {:.4} s", self.t_s),
            TripReason::Estop => write!(f, "emergency stop at t = {:.4} s", self.t_s),
            TripReason::HardwareEstop => write!(f, "the hardware E-STOP chain opened at t = {:.4} s", self.t_s),
            TripReason::CoreRestarted => {
                write!(f, "the core restarted after one that did not end cleanly; clear the trip once checked")
            }
            TripReason::Watchdog if self.limit > 0.0 => write!(
                f,
                "no heartbeat from the controlling client for {:.0} ms (watchdog {:.0} ms) at t = {:.4} s",
                self.value * 1e3,
                self.limit * 1e3,
                self.t_s
            ),
            TripReason::Watchdog => write!(f, "heartbeats stopped; watchdog at t = {:.4} s", self.t_s),
        }
    }
}

/// How far an experiment has got.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(tag = "state", rename_all = "snake_case")]
pub enum Status {
    Running,
    Completed,
    Tripped {
        trip: Trip,
    },
    /// Ended early on request (stop, e-stop, watchdog, shutdown, the hardware E-STOP chain); the
    /// reason is the caller's.
    Stopped {
        reason: StopReason,
    },
}

/// Why the caller ended an experiment early.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum StopReason {
    Stop,
    Estop,
    Watchdog,
    /// The process running the experiment is exiting.
    Shutdown,
    /// A hardware rig's E-STOP chain opened.
    HardwareEstop,
    /// A hardware rig's board failed outside the experiment's own reads and writes (the valves'
    /// power enable).
    DaqError,
}

/// What one tick produced.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct TickOutcome {
    pub sample: Sample,
    /// Set on the tick the experiment ended: completed, tripped, or the first tick after `stop`.
    pub ended: Option<Status>,
}

enum Mode {
    ClosedLoop { controller: Controller, reference: Reference },
    FreeVibration,
    Static { hold_s: f64 },
}

/// A running experiment.
pub struct Experiment {
    mode: Mode,
    /// The staircase of the static test (empty otherwise); allocated once at construction.
    static_dp_pa: Vec<f64>,
    envelope: Envelope,
    basic_pressure_pa: f64,
    max_pressure_pa: f64,
    dt_s: f64,
    total_ticks: u64,
    next_tick: u64,
    status: Status,
    /// Whether the last tick's command was at a limit (see [`Experiment::saturated`]).
    saturated: bool,
}

impl Experiment {
    pub fn new(config: &ExperimentConfig) -> Experiment {
        let dt_s = config.dt_s();
        let p0 = config.plant.basic_pressure_pa;
        let (mode, static_dp_pa) = match &config.program {
            Program::ClosedLoop { gains, reference } => (
                Mode::ClosedLoop {
                    controller: Controller::new(*gains, dt_s, p0, config.plant.max_pressure_pa),
                    reference: *reference,
                },
                Vec::new(),
            ),
            Program::FreeVibration { .. } => (Mode::FreeVibration, Vec::new()),
            Program::Static { dp_pa, hold_s } => (Mode::Static { hold_s: *hold_s }, dp_pa.clone()),
        };
        Experiment {
            mode,
            static_dp_pa,
            envelope: config.envelope,
            basic_pressure_pa: p0,
            max_pressure_pa: config.plant.max_pressure_pa,
            dt_s,
            total_ticks: config.total_ticks,
            next_tick: 0,
            status: Status::Running,
            saturated: false,
        }
    }

    pub fn status(&self) -> Status {
        self.status
    }

    /// Number of ticks the experiment lasts if nothing ends it early.
    pub fn total_ticks(&self) -> u64 {
        self.total_ticks
    }

    /// Whether the last tick's command was at a limit: the controller's output saturated (its δPr
    /// clamped so both commands stay in [0, Pmax]), or a static step commanding a pressure at or past
    /// 0 or Pmax. False for the safe command and free vibration.
    pub fn saturated(&self) -> bool {
        self.saturated
    }

    pub fn is_running(&self) -> bool {
        matches!(self.status, Status::Running)
    }

    /// Replaces the controller's gains between two ticks, bumplessly. Returns false (and changes
    /// nothing) for open-loop experiments.
    pub fn set_gains(&mut self, gains: Gains) -> bool {
        match &mut self.mode {
            Mode::ClosedLoop { controller, .. } => {
                controller.set_gains(gains);
                true
            }
            _ => false,
        }
    }

    /// Ends the experiment now; the next command written is the safe one.
    pub fn stop(&mut self, reason: StopReason) {
        if self.is_running() {
            self.status = Status::Stopped { reason };
        }
    }

    fn check_envelope(&self, r: &SensorReading, t_s: f64) -> Option<Trip> {
        let e = &self.envelope;
        if r.theta_rad.abs() > e.max_angle_rad {
            return Some(Trip { reason: TripReason::AngleLimit, t_s, value: r.theta_rad, limit: e.max_angle_rad });
        }
        let p_max = r.p1_pa.max(r.p2_pa);
        if p_max > e.max_pressure_pa {
            return Some(Trip { reason: TripReason::PressureLimit, t_s, value: p_max, limit: e.max_pressure_pa });
        }
        None
    }

    /// Runs one tick against the rig. Call it once per period until `ended` is set.
    pub fn tick<R: Rig>(&mut self, rig: &mut R) -> TickOutcome {
        let seq = self.next_tick;
        let t_s = seq as f64 * self.dt_s;
        self.next_tick += 1;
        let reading = rig.read_sensors();
        let mut sample = Sample { seq, t_s, ..Sample::default() };
        let mut ended = None;
        self.saturated = false;

        // The rig's own safe state, not this run's P0: a description cannot move where a trip goes.
        let safe = (rig.safe_command(), ControlTerms::default(), 0.0);
        let (command, terms, theta_ref) = match (self.status, reading) {
            (Status::Running, Ok(r)) => match self.check_envelope(&r, t_s) {
                Some(trip) => {
                    ended = self.trip(trip);
                    safe
                }
                None => self.command(&r, t_s),
            },
            (Status::Running, Err(fault)) => {
                ended = self.trip(Trip::of_fault(fault, t_s));
                safe
            }
            (Status::Stopped { .. }, _) => {
                ended = Some(self.status);
                safe
            }
            _ => safe,
        };

        let reading = reading.unwrap_or_default();
        let volts = rig.write_valves(command).unwrap_or_else(|fault| {
            if self.is_running() {
                ended = self.trip(Trip::of_fault(fault, t_s));
            }
            Default::default()
        });

        if self.is_running() && self.next_tick >= self.total_ticks {
            self.status = Status::Completed;
            ended = Some(self.status);
        }

        sample.theta_ref_rad = theta_ref;
        sample.theta_rad = reading.theta_rad;
        sample.error_rad = theta_ref - reading.theta_rad;
        sample.p1_cmd_pa = command.p1_pa;
        sample.p2_cmd_pa = command.p2_pa;
        sample.p1_pa = reading.p1_pa;
        sample.p2_pa = reading.p2_pa;
        sample.v1_volts = volts.v1_volts;
        sample.v2_volts = volts.v2_volts;
        sample.u_p_pa = terms.p_pa;
        sample.u_i_pa = terms.i_pa;
        sample.u_ff_pa = terms.ff_pa;
        TickOutcome { sample, ended }
    }

    /// Latches a trip and returns the status to report as the end of the experiment.
    fn trip(&mut self, trip: Trip) -> Option<Status> {
        self.status = Status::Tripped { trip };
        Some(self.status)
    }

    #[inline]
    fn command(&mut self, r: &SensorReading, t_s: f64) -> (PressureCommand, ControlTerms, f64) {
        let p0 = self.basic_pressure_pa;
        match &mut self.mode {
            Mode::ClosedLoop { controller, reference } => {
                let theta_ref = reference.at(t_s);
                let out = controller.update(theta_ref, r.theta_rad);
                self.saturated = out.saturated;
                (out.command, out.terms, theta_ref)
            }
            Mode::FreeVibration => (PressureCommand { p1_pa: p0, p2_pa: p0 }, ControlTerms::default(), 0.0),
            Mode::Static { hold_s } => {
                let last = self.static_dp_pa.len().saturating_sub(1);
                let step = ((t_s / *hold_s + 1e-9) as usize).min(last);
                let dp = self.static_dp_pa.get(step).copied().unwrap_or(0.0);
                let command = PressureCommand { p1_pa: p0 + dp / 2.0, p2_pa: p0 - dp / 2.0 };
                let (lo, hi) = (command.p1_pa.min(command.p2_pa), command.p1_pa.max(command.p2_pa));
                self.saturated = lo <= 0.0 || hi >= self.max_pressure_pa;
                (command, ControlTerms::default(), 0.0)
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::plant::SimRig;
    use crate::rig::{RigFault, ValveOutput};
    use crate::spec::ExperimentSpec;

    /// A simulated rig whose sensors fail from a given tick on, recording every command written.
    struct FailingRig {
        inner: SimRig,
        fail_from: usize,
        reads: usize,
        written: Vec<PressureCommand>,
    }

    impl Rig for FailingRig {
        fn read_sensors(&mut self) -> Result<SensorReading, RigFault> {
            self.reads += 1;
            if self.reads > self.fail_from { Err(RigFault::SensorRead) } else { self.inner.read_sensors() }
        }
        fn write_valves(&mut self, command: PressureCommand) -> Result<ValveOutput, RigFault> {
            self.written.push(command);
            self.inner.write_valves(command)
        }
        fn safe_command(&self) -> PressureCommand {
            self.inner.safe_command()
        }
    }

    fn step_config() -> ExperimentConfig {
        let json = r#"{"muscle": "rub-125", "controller": {"kind": "pi"}, "reference": {"kind": "step", "amplitude_deg": 5}, "duration_s": 1}"#;
        serde_json::from_str::<ExperimentSpec>(json).unwrap().resolve().unwrap()
    }

    #[test]
    fn a_sensor_fault_trips_and_commands_the_safe_state() {
        let config = step_config();
        let mut rig = FailingRig { inner: SimRig::new(config.plant), fail_from: 50, reads: 0, written: Vec::new() };
        let mut experiment = Experiment::new(&config);
        let mut ended = None;
        for _ in 0..100 {
            let outcome = experiment.tick(&mut rig);
            if outcome.ended.is_some() {
                ended = outcome.ended;
                break;
            }
        }
        let Some(Status::Tripped { trip }) = ended else { panic!("{ended:?}") };
        assert_eq!(trip.reason, TripReason::RigFault);
        assert_eq!(rig.written.len(), 51);
        assert_eq!(*rig.written.last().unwrap(), rig.safe_command());
        assert_ne!(rig.written[49], rig.safe_command(), "the controller was acting before the fault");
    }

    #[test]
    fn stop_takes_effect_on_the_next_tick_and_latches() {
        let config = step_config();
        let mut rig = SimRig::new(config.plant);
        let mut experiment = Experiment::new(&config);
        for _ in 0..10 {
            experiment.tick(&mut rig);
        }
        experiment.stop(StopReason::Estop);
        let outcome = experiment.tick(&mut rig);
        assert_eq!(
            (outcome.sample.p1_cmd_pa, outcome.sample.p2_cmd_pa),
            (rig.safe_command().p1_pa, rig.safe_command().p2_pa)
        );
        assert_eq!(experiment.status(), Status::Stopped { reason: StopReason::Estop });
        assert_eq!(outcome.ended, Some(Status::Stopped { reason: StopReason::Estop }), "that tick reports the end");
        // Latched: later ticks keep the safe command.
        let later = experiment.tick(&mut rig);
        assert_eq!(later.sample.p1_cmd_pa, rig.safe_command().p1_pa);
    }

    /// A description's own basic pressure drives its program, but a stop goes to the rig's safe state.
    #[test]
    fn a_stop_commands_the_rigs_safe_state_not_the_descriptions_p0() {
        let json = r#"{"muscle": "rub-125", "controller": {"kind": "pi"}, "reference": {"kind": "step", "amplitude_deg": 5},
                       "duration_s": 1, "basic_pressure_psi": 35}"#;
        let config = serde_json::from_str::<ExperimentSpec>(json).unwrap().resolve().unwrap();
        let mut rig = SimRig::new(step_config().plant); // the rig's P0: 30 psi
        let mut experiment = Experiment::new(&config);
        experiment.tick(&mut rig);
        experiment.stop(StopReason::Stop);
        let outcome = experiment.tick(&mut rig);
        assert_ne!(config.plant.basic_pressure_pa, rig.safe_command().p1_pa);
        assert_eq!(
            (outcome.sample.p1_cmd_pa, outcome.sample.p2_cmd_pa),
            (rig.safe_command().p1_pa, rig.safe_command().p2_pa)
        );
    }
}
