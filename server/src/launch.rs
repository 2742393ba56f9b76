//! The one way a realtime experiment starts, whoever asks (`POST /experiments`, a rig's queue, a
//! realtime batch; Foxglove's `start` is that same REST request): the rig's lease, rt-core's start
//! rules, the run's budget, the disk, the pre-flight check on the rig's model, then the core's start,
//! and the launcher's lease kept for the run's whole length.

use std::sync::Arc;

use rt_core::spec::WrittenSpec;

use crate::AppState;
use crate::auth::lease::LeaseKind;
use crate::error::{ApiError, ApiResult};
use crate::http::rig;
use crate::{preflight, simulate};

/// A realtime launch as the launch service takes it.
pub struct Launch {
    /// The description as its author wrote it; the rig supplies what it leaves out.
    pub written: WrittenSpec,
    /// What the pre-flight check is told.
    pub assumptions: preflight::Assumptions,
    /// The rig's queue item that launches it, if one does.
    pub queue_item: Option<i64>,
    /// The batch it belongs to, if any.
    pub batch_id: Option<i64>,
}

impl Launch {
    /// A launch at a request's asking (no queue item, no batch).
    pub fn requested(written: WrittenSpec, assumptions: preflight::Assumptions) -> Launch {
        Launch { written, assumptions, queue_item: None, batch_id: None }
    }
}

/// Launches `launch` on rig `name` as `caller`: the rig's lease, the start rules, the run's budget,
/// the disk and the pre-flight check, then the core's start. The console's launch and the rig's
/// queue both come here.
pub async fn launch_realtime(
    state: &AppState,
    name: &str,
    launch: Launch,
    caller: &crate::auth::Principal,
) -> ApiResult<i64> {
    let rig = rig(state, name)?;
    // One operator per rig: the launch takes the rig's lease, or is refused naming its holder. A
    // launch that is then refused gives back a lease it took.
    let was_free = state.leases.current(name).is_none();
    let queue_item = launch.queue_item;
    if let Err(e) = state.leases.claim(name, caller, LeaseKind::Request) {
        refused("launch", name, caller, queue_item, &e);
        return Err(e);
    }
    let launched = launch_holding_the_lease(state, &rig, name, launch, caller).await;
    match launched {
        Ok(launched) => {
            keep_lease_while_running(state, rig, caller, launched.run_id);
            // Bookkeeping after the act: the core has started the run.
            tracing::info!(
                rig = name,
                run_id = launched.run_id,
                mode = "realtime",
                launched_by = crate::logging::name(&caller.name).as_str(),
                queue_item,
                batch_id = launched.batch_id,
                reference_kind = launched.reference_kind,
                controller_kind = launched.controller_kind,
                rate_hz = launched.rate_hz,
                duration_s = launched.duration_s,
                "run launched"
            );
            Ok(launched.run_id)
        }
        Err(e) => {
            if was_free {
                let _ = state.leases.release(name, caller);
            }
            refused("launch", name, caller, queue_item, &e);
            Err(e)
        }
    }
}

/// Logs a launch or gain change (`what`) that was refused, once it was: the rig, who asked, the
/// answer's status and its words. A 5xx is the server's fault, logged as an error.
pub fn refused(
    what: &'static str,
    rig: &str,
    caller: &crate::auth::Principal,
    queue_item: Option<i64>,
    error: &ApiError,
) {
    let status = error.status().as_u16();
    let by = crate::logging::name(&caller.name);
    let why = crate::logging::why(&error.to_string());
    if status >= 500 {
        tracing::error!(rig, what, by = by.as_str(), queue_item, status, why = why.as_str(), "{what} failed");
    } else {
        tracing::warn!(rig, what, by = by.as_str(), queue_item, status, why = why.as_str(), "{what} refused");
    }
}

/// What a launch that went says about its run, for its log line.
struct Launched {
    run_id: i64,
    batch_id: Option<i64>,
    reference_kind: &'static str,
    controller_kind: Option<&'static str>,
    rate_hz: f64,
    duration_s: f64,
}

/// The launcher holds the rig's lease for the whole run, however long, renewed every second (more
/// often for a lease shorter than 4 s) until the run has ended (a silence of the script while its run goes does not hand the rig to another).
fn keep_lease_while_running(
    state: &AppState,
    rig: Arc<crate::rigs::RigHandle>,
    caller: &crate::auth::Principal,
    run_id: i64,
) {
    let (leases, caller) = (state.leases.clone(), caller.clone());
    // Well within the lease's timeout, however short `--lease-timeout-s` is: renewed only as often
    // as it lapses, it would lapse between two renewals and another could take the rig mid-run.
    let every = (leases.timeout() / 4).min(std::time::Duration::from_secs(1));
    tokio::spawn(async move {
        loop {
            tokio::time::sleep(every).await;
            if rig.running_run().await != Some(run_id) {
                return;
            }
            let _ = leases.claim(&rig.name, &caller, LeaseKind::Request);
        }
    });
}

async fn launch_holding_the_lease(
    state: &AppState,
    rig: &Arc<crate::rigs::RigHandle>,
    name: &str,
    launch: Launch,
    caller: &crate::auth::Principal,
) -> ApiResult<Launched> {
    let Launch { mut written, assumptions, queue_item, batch_id } = launch;
    let description = rig.description().await;
    let description = description.ok_or_else(|| ApiError::Unavailable(format!("rig {name} is not connected")))?;
    description.complete(&mut written);
    let spec = written.parse()?;
    // The start rules are rt-core's, the very ones the core applies.
    let config = description.check_start(&spec)?;
    simulate::check_budget(&config, simulate::MAX_REALTIME_SAMPLES)?;
    simulate::check_disk(&state.archive, config.total_ticks, state.simulations.limits.disk_reserve_bytes)?;
    // The pre-flight check on the rig's model: an unsafe launch needs its reasons acknowledged.
    let model =
        preflight::on_rig_model(&state.archive, name, Some(&description.identified), &spec, &assumptions).await?;
    let checked = state.dry_runs.check(model.resolve()?, preflight::ACTING_PATIENCE).await?;
    checked.enforce("the launch", &assumptions.acknowledge)?;
    let event = checked.event("launch", &assumptions.acknowledge);
    let origin = crate::rigs::LaunchOrigin { preflight: Some(event), launched_by: &caller.name, queue_item, batch_id };
    let (reference_kind, controller_kind) = (spec.reference.kind(), spec.controller.as_ref().map(|c| c.kind()));
    let (rate_hz, duration_s) = (config.rate_hz, config.duration_s);
    let run_id = rig.launch(&state.archive, &written.to_value(), spec, config, origin).await?;
    Ok(Launched { run_id, batch_id, reference_kind, controller_kind, rate_hz, duration_s })
}
