//! Rigs: one [`RigHandle`] per rig, what the handlers call (describe, launch, request a command and
//! get the core's answer), and its supervisor, which (re)starts the `rt-core serve` child when the
//! rig is the built-in simulator, connects to the core with `rt_core::client`, archives the
//! running experiment's samples as they arrive, and hands telemetry to the live fan-out.
//!
//! Along its jobs: `supervisor` (the connection's life and the core's messages), `bridge` (the
//! blocking client's thread, which also feeds the core's watchdog), `ingest` (samples into the
//! archive, never dropped, and closing a run). The rig's state is this module's: handlers use
//! `RigHandle`'s methods, never its lock.

use std::collections::HashMap;
use std::path::PathBuf;
use std::sync::Arc;
use std::sync::atomic::{AtomicU64, Ordering};
use std::time::Duration;

use rt_core::experiment::Sample;
use rt_core::muscle::MuscleId;
use rt_core::protocol::{ClientMessage, CoreState, ErrorCode, LoopStats, RigDescription, Role, StartRefusal};
use rt_core::spec::{ControllerSpec, ExperimentConfig, ExperimentSpec};
use serde_json::json;
use tokio::sync::{Mutex, broadcast, oneshot};

use crate::archive::{Archive, NewRun};
use crate::error::ApiError;
use crate::status::{RunEnd, RunStatus};

mod bridge;
pub mod fanout;
mod ingest;
mod supervisor;

pub use ingest::{IDENTIFY_MAX_S, RunAnalysis, run_analysis};
pub use supervisor::{CoreSecret, supervise};

/// What live viewers receive.
#[derive(Debug, Clone)]
pub enum LiveItem {
    /// A batch of samples; `json` is each sample's JSON (the MCAP export's message), made once by
    /// the first Foxglove connection that needs it, for all of them.
    Samples {
        run_id: Option<i64>,
        samples: Arc<Vec<Sample>>,
        json: Arc<std::sync::OnceLock<Vec<Vec<u8>>>>,
    },
    Event(serde_json::Value),
    Status(serde_json::Value),
}

impl LiveItem {
    pub fn samples(run_id: Option<i64>, samples: Arc<Vec<Sample>>) -> LiveItem {
        LiveItem::Samples { run_id, samples, json: Arc::default() }
    }
}

/// Each sample of a batch as JSON, encoded once for every Foxglove connection.
pub fn samples_json<'a>(samples: &[Sample], json: &'a std::sync::OnceLock<Vec<Vec<u8>>>) -> &'a [Vec<u8>] {
    json.get_or_init(|| samples.iter().map(|s| serde_json::to_vec(s).unwrap_or_default()).collect())
}

/// How a rig is reached.
#[derive(Debug, Clone)]
pub enum RigSource {
    /// A child `rt-core serve` this server starts and restarts: the simulated rig, or with
    /// `rig_file` the hardware rig that file describes (`--rig-file FILE`). The core is this very
    /// executable (`muscle-lab rt-core serve …`) unless `core_bin` names another (`--core-bin`).
    Supervised { socket: PathBuf, muscle: String, rig_file: Option<PathBuf>, core_bin: Option<PathBuf> },
    /// A core running elsewhere (`--rig NAME=tcp://HOST:PORT`).
    Remote { endpoint: String },
}

/// A run the rig is executing (or about to).
#[derive(Debug, Clone)]
pub struct ActiveRun {
    pub run_id: i64,
    pub config: ExperimentConfig,
    /// The core's run number once it has started the experiment.
    pub core_run: Option<u64>,
    /// Set when the archive would not take this run's samples: the run was stopped and its samples
    /// go to its spill file instead. The `archive_failed` event, recorded with the run's close.
    pub archive_failed: Option<crate::spill::EndEvent>,
    /// The room kept for the run's samples and close outside the archive (see [`crate::spill`]).
    pub spill: Arc<std::sync::Mutex<crate::spill::RunSpill>>,
    /// The gains the run has now, as requested (the launch's, then each applied change).
    pub gains: Option<ControllerSpec>,
    /// The run time of the latest sample received, seconds.
    pub last_t_s: f64,
}

#[derive(Debug, Default)]
struct RigState {
    pub connected: bool,
    pub description: Option<RigDescription>,
    pub stats: LoopStats,
    pub core: Option<CoreState>,
    pub restarts: u64,
    pub core_pid: Option<u32>,
    pub active: Option<ActiveRun>,
    pub last_error: Option<String>,
    /// Whether this server controls the core or only observes it (another client controls it).
    pub role: Option<Role>,
}

/// A rig as the API and the live stream show it (`GET /rigs/{rig}` adds its lease).
#[derive(Debug, Clone, serde::Serialize, utoipa::ToSchema)]
pub struct RigView {
    pub name: String,
    pub connected: bool,
    /// Milliseconds since the server last heard from the core (null before it ever has): the age
    /// of `state`, `loop` and `trip`.
    pub state_age_ms: Option<u64>,
    /// The core has been silent past its watchdog while connected (frozen, or a link that carries
    /// nothing): what this shows of it is old.
    pub stale: bool,
    /// `simulator` for the supervised simulated core, `rig file PATH` for a supervised hardware
    /// rig, else the remote endpoint.
    pub source: String,
    pub muscle: Option<MuscleId>,
    /// The core's description of itself (null until it connects).
    #[schema(value_type = Value)]
    pub rig: Option<RigDescription>,
    /// Loop timing statistics (null until reported).
    #[serde(rename = "loop")]
    #[schema(value_type = Value)]
    pub loop_: LoopStats,
    /// The core's last reported state (null until reported).
    #[schema(value_type = Value)]
    pub state: Option<CoreState>,
    /// The trip that holds the rig in its safe state, if any.
    #[schema(value_type = Value)]
    pub trip: Option<rt_core::experiment::Trip>,
    pub tripped: bool,
    /// A hardware rig's E-STOP chain (`[estop_input]` in its rig file): `closed`, or `open` (a
    /// button pressed: the rig is tripped `hardware_estop` and a clear-trip is refused until it
    /// closes); null when the rig has none, or before the core reported it.
    pub estop_input: Option<rt_core::rig::ChainState>,
    /// A hardware rig's valve power (`[enable_output]`): `enabled` while the core drives the power
    /// relay's charge pump (running and armed), `off` while it holds it low (tripped, exiting);
    /// null when the rig has no enable line.
    pub valve_power: Option<rt_core::protocol::ValvePower>,
    pub running_run: Option<i64>,
    /// `control` or `observer` (another client controls the core); null until connected.
    #[schema(value_type = Option<String>)]
    pub role: Option<Role>,
    pub restarts: u64,
    pub core_pid: Option<u32>,
    pub last_error: Option<String>,
}

pub struct RigHandle {
    pub name: String,
    pub source: RigSource,
    state: Mutex<RigState>,
    commands: std::sync::Mutex<Option<CommandSender>>,
    /// Requests sent to the core and waiting for its answer, by request id.
    replies: std::sync::Mutex<HashMap<u64, oneshot::Sender<Reply>>>,
    next_request: AtomicU64,
    pub live: broadcast::Sender<LiveItem>,
    /// Live frames serialized once per rate for every viewer (see `live`).
    pub fanout: fanout::Fanout,
    /// The last [`RECENT_S`] of what viewers were sent (the running run's, or the rig at rest), so a
    /// viewer that connects (a reload) sees the rig's recent past at once.
    recent: std::sync::Mutex<Recent>,
    /// When the supervisor last took a message from the core, ms after `epoch` (0: never).
    heard_ms: AtomicU64,
    epoch: std::time::Instant,
    /// Set when the server stops: the supervisor starts no new core and tells its core to end
    /// cleanly (SIGTERM), so the core's latch file records a clean stop.
    pub stopping: std::sync::atomic::AtomicBool,
    /// Events of what the core did that the archive refused (a full disk), oldest first: held and
    /// retried on every flush tick until they are in ([`RigHandle::record_event`]).
    unrecorded: std::sync::Mutex<std::collections::VecDeque<Unrecorded>>,
}

/// An event waiting for the archive.
#[derive(Debug, Clone)]
struct Unrecorded {
    run_id: Option<i64>,
    kind: String,
    body: serde_json::Value,
}

/// The most events held for the archive a rig keeps (bounded memory); past it the oldest is logged
/// in full and let go.
pub const MAX_UNRECORDED: usize = 10_000;

/// Seconds of recent telemetry a new viewer gets.
pub const RECENT_S: f64 = 10.0;

#[derive(Default)]
struct Recent {
    run_id: Option<i64>,
    samples: std::collections::VecDeque<Sample>,
}

impl RigHandle {
    pub fn new(name: String, source: RigSource) -> Arc<RigHandle> {
        let (live, _) = broadcast::channel(4096);
        Arc::new(RigHandle {
            name,
            source,
            state: Mutex::new(RigState::default()),
            commands: std::sync::Mutex::new(None),
            replies: std::sync::Mutex::new(HashMap::new()),
            next_request: AtomicU64::new(1),
            live,
            fanout: fanout::Fanout::default(),
            recent: std::sync::Mutex::new(Recent::default()),
            stopping: std::sync::atomic::AtomicBool::new(false),
            heard_ms: AtomicU64::new(0),
            epoch: std::time::Instant::now(),
            unrecorded: std::sync::Mutex::new(std::collections::VecDeque::new()),
        })
    }

    /// Records an event of what the core did: in the archive now or, when the archive refuses it
    /// (or older ones still wait), held and retried until it is in, in order. The action already
    /// happened, so this never fails the request; it returns the warning for the reply instead.
    pub async fn record_event(
        &self,
        archive: &Archive,
        run_id: Option<i64>,
        kind: &str,
        body: serde_json::Value,
    ) -> Option<String> {
        let waiting = !self.unrecorded.lock().expect("not poisoned").is_empty();
        let why = if waiting {
            "older events still wait for the archive".to_string()
        } else {
            match archive.add_event(run_id, Some(&self.name), kind, &body).await {
                Ok(()) => return None,
                Err(e) => e.to_string(),
            }
        };
        let mut held = self.unrecorded.lock().expect("not poisoned");
        if held.len() >= MAX_UNRECORDED
            && let Some(dropped) = held.pop_front()
        {
            tracing::error!("rig {}: the archive refused this event for too long, let go: {dropped:?}", self.name);
        }
        held.push_back(Unrecorded { run_id, kind: kind.to_string(), body });
        Some(format!("the archive did not take the {kind} event yet ({why}); it is held and retried until it does"))
    }

    /// Retries the held events, oldest first, until the archive refuses one again.
    pub(crate) async fn retry_unrecorded(&self, archive: &Archive) {
        loop {
            let Some(next) = self.unrecorded.lock().expect("not poisoned").front().cloned() else { return };
            if let Err(e) = archive.add_event(next.run_id, Some(&self.name), &next.kind, &next.body).await {
                crate::coalesce::error("held events", || {
                    format!("rig {}: the archive still refuses them: {e}", self.name)
                });
                return;
            }
            self.unrecorded.lock().expect("not poisoned").pop_front();
        }
    }

    /// How many events wait for the archive.
    pub fn unrecorded_events(&self) -> usize {
        self.unrecorded.lock().expect("not poisoned").len()
    }

    /// A message from the core has just been taken.
    pub(crate) fn heard(&self) {
        let ms = self.epoch.elapsed().as_millis().max(1) as u64;
        self.heard_ms.store(ms, std::sync::atomic::Ordering::Release);
    }

    /// How old the state this server holds of the core is (since its last message), if it has one.
    pub fn state_age(&self) -> Option<std::time::Duration> {
        let ms = self.heard_ms.load(std::sync::atomic::Ordering::Acquire);
        (ms > 0).then(|| self.epoch.elapsed().saturating_sub(std::time::Duration::from_millis(ms)))
    }

    /// Whether the core has been silent past its watchdog (its state here is then old): a frozen
    /// core, or a link that carries nothing.
    fn stale(&self, connected: bool, description: Option<&RigDescription>) -> bool {
        let watchdog_s = description.map_or(0.25, |d| d.watchdog_s);
        connected && self.state_age().is_some_and(|age| age.as_secs_f64() > watchdog_s.max(0.25))
    }

    /// The server is stopping: ends a supervised core cleanly (SIGTERM: its run ends on a tick
    /// commanding the safe state, its latch file says it stopped cleanly) and waits up to `within`
    /// for it to exit. A remote core is left as it is.
    pub async fn stop_core(&self, within: std::time::Duration) {
        self.stopping.store(true, std::sync::atomic::Ordering::SeqCst);
        let Some(pid) = self.state.lock().await.core_pid else { return };
        // SAFETY: kill on our own child's pid with a standard signal.
        unsafe { libc::kill(pid as libc::pid_t, libc::SIGTERM) };
        let deadline = tokio::time::Instant::now() + within;
        while tokio::time::Instant::now() < deadline && std::path::Path::new(&format!("/proc/{pid}/stat")).exists() {
            // A zombie until the supervisor reaps it: ended all the same.
            let stat = std::fs::read_to_string(format!("/proc/{pid}/stat")).unwrap_or_default();
            if stat.split(") ").nth(1).is_some_and(|rest| rest.starts_with('Z')) {
                break;
            }
            tokio::time::sleep(std::time::Duration::from_millis(20)).await;
        }
    }

    /// Sends a command to the core without waiting for its answer; 503 if the rig is not connected.
    pub fn send(&self, message: ClientMessage) -> Result<(), ApiError> {
        self.send_with_id(None, message)
    }

    fn send_with_id(&self, id: Option<u64>, message: ClientMessage) -> Result<(), ApiError> {
        let guard = self.commands.lock().expect("not poisoned");
        match guard.as_ref() {
            Some(tx) if tx.send((id, message)).is_ok() => Ok(()),
            _ => Err(ApiError::Unavailable(format!("rig {} is not connected", self.name))),
        }
    }

    /// Sends a command and waits for the core's answer: its acknowledgement (with the core's run
    /// number for a start), or the refusal it gave as a problem (409, 422 or 503; see
    /// [`refusal`]). 503 when the core goes away or does not answer within [`REPLY_WITHIN`].
    pub async fn request(&self, message: ClientMessage) -> Result<Option<u64>, ApiError> {
        self.request_acked(message).await.map(|acked| acked.run)
    }

    /// [`RigHandle::request`], with everything the core's acknowledgement carries.
    pub async fn request_acked(&self, message: ClientMessage) -> Result<Acked, ApiError> {
        let id = self.next_request.fetch_add(1, Ordering::Relaxed);
        let (tx, rx) = oneshot::channel();
        self.replies.lock().expect("not poisoned").insert(id, tx);
        let command = message.command();
        if let Err(e) = self.send_with_id(Some(id), message) {
            self.replies.lock().expect("not poisoned").remove(&id);
            return Err(e);
        }
        let answer = tokio::time::timeout(REPLY_WITHIN, rx).await;
        self.replies.lock().expect("not poisoned").remove(&id);
        match answer {
            Ok(Ok(Reply::Ack { run, zero })) => Ok(Acked { run, zero }),
            Ok(Ok(Reply::Refused { code, message, field })) => Err(refusal(&self.name, code, message, field)),
            Ok(Err(_)) => Err(ApiError::Unavailable(format!(
                "rig {}: the core went away before it answered {command}",
                self.name
            ))),
            Err(_) => Err(ApiError::Unavailable(format!(
                "rig {}: the core did not answer {command} within {} s",
                self.name,
                REPLY_WITHIN.as_secs()
            ))),
        }
    }

    /// Hands the core's answer to request `id` to whoever waits for it.
    fn answer(&self, id: Option<u64>, reply: Reply) -> bool {
        let waiting = id.and_then(|id| self.replies.lock().expect("not poisoned").remove(&id));
        waiting.is_some_and(|tx| tx.send(reply).is_ok())
    }

    /// Keeps what viewers were just sent: the last [`RECENT_S`] of one run (or of the rig at rest).
    pub fn remember(&self, run_id: Option<i64>, samples: &[Sample]) {
        let mut recent = self.recent.lock().expect("not poisoned");
        let restarted = samples.first().zip(recent.samples.back()).is_some_and(|(new, old)| new.t_s < old.t_s);
        if recent.run_id != run_id || restarted {
            recent.samples.clear();
            recent.run_id = run_id;
        }
        recent.samples.extend(samples.iter().copied());
        let newest = recent.samples.back().map_or(0.0, |s| s.t_s);
        while recent.samples.front().is_some_and(|s| s.t_s < newest - RECENT_S) {
            recent.samples.pop_front();
        }
    }

    /// The last [`RECENT_S`] viewers were sent, and whose run it was.
    pub fn recent(&self) -> (Option<i64>, Vec<Sample>) {
        let recent = self.recent.lock().expect("not poisoned");
        (recent.run_id, recent.samples.iter().copied().collect())
    }

    /// The core's description of the rig, once connected.
    pub async fn description(&self) -> Option<RigDescription> {
        self.state.lock().await.description.clone()
    }

    /// The core's last reported state (θ, pressures, trip), if it has reported.
    pub async fn core_state(&self) -> Option<CoreState> {
        self.state.lock().await.core
    }

    /// The archive's id of the run the rig is executing, if any.
    pub async fn running_run(&self) -> Option<i64> {
        self.state.lock().await.active.as_ref().map(|a| a.run_id)
    }

    /// The running closed-loop run, its gains now (as requested: the launch's, then each applied
    /// change) and its time now (the latest sample's, seconds), where a live gain change would take
    /// over. `None` when no closed-loop run is going.
    pub async fn running_gains(&self) -> Option<(i64, ControllerSpec, f64)> {
        let s = self.state.lock().await;
        let active = s.active.as_ref()?;
        Some((active.run_id, active.gains.clone()?, active.last_t_s))
    }

    /// The status viewers get while the core is silent past its watchdog (none while it speaks).
    pub(crate) async fn stale_status(&self) -> Option<serde_json::Value> {
        let s = self.state.lock().await;
        self.stale(s.connected, s.description.as_ref()).then(|| {
            json!({"rig": self.name, "connected": true, "stale": true,
                   "state_age_ms": self.state_age().map(|a| a.as_millis() as u64)})
        })
    }

    /// The rig as `GET /rigs/{rig}` shows it.
    pub async fn describe(&self) -> RigView {
        let s = self.state.lock().await;
        RigView {
            name: self.name.clone(),
            connected: s.connected,
            // How old this state is, and whether the core has been silent past its watchdog.
            state_age_ms: self.state_age().map(|a| a.as_millis() as u64),
            stale: self.stale(s.connected, s.description.as_ref()),
            source: match &self.source {
                RigSource::Supervised { rig_file: Some(path), .. } => format!("rig file {}", path.display()),
                RigSource::Supervised { .. } => "simulator".to_string(),
                RigSource::Remote { endpoint } => endpoint.clone(),
            },
            muscle: s.description.as_ref().map(|d| d.muscle),
            rig: s.description.clone(),
            loop_: s.stats,
            state: s.core,
            trip: s.core.and_then(|c| c.trip),
            tripped: s.core.is_some_and(|c| c.trip.is_some()),
            // A hardware rig's safety lines, where its rig file wires them (null otherwise).
            estop_input: s.core.and_then(|c| c.estop_input),
            valve_power: s.core.and_then(|c| c.valve_power),
            running_run: s.active.as_ref().map(|a| a.run_id),
            role: s.role,
            restarts: s.restarts,
            core_pid: s.core_pid,
            last_error: s.last_error.clone(),
        }
    }

    /// Starts an experiment on this rig (`config` from `RigDescription::check_start`; `origin` says
    /// who launched it, why, and the check that cleared it): one run at a
    /// time (409 naming the running run otherwise). Answers once the core has accepted the start;
    /// a start it refuses leaves the run `aborted` with the core's reason, and that refusal is the
    /// answer.
    pub async fn launch(
        &self,
        archive: &Archive,
        spec_json: &serde_json::Value,
        spec: ExperimentSpec,
        config: ExperimentConfig,
        origin: LaunchOrigin<'_>,
    ) -> Result<i64, ApiError> {
        let LaunchOrigin { preflight, launched_by, queue_item, batch_id } = origin;
        // Room for the whole run outside the archive, and for its close in it, before anything
        // starts: a run that has started can always keep its samples and be closed.
        let room = archive.spill().keep_archive_reserve().and_then(|()| archive.spill().reserve(config.total_ticks));
        let room = room.map_err(|e| match e {
            crate::spill::SpillError::Io { .. } => ApiError::Internal(e.into()),
            _ => ApiError::InsufficientStorage(e.to_string()),
        })?;
        let mut state = self.state.lock().await;
        if !state.connected {
            return Err(ApiError::Unavailable(format!("rig {} is not connected", self.name)));
        }
        if state.role == Some(Role::Observer) {
            return Err(self.observing());
        }
        if let Some(active) = &state.active {
            return Err(ApiError::Conflict {
                detail: format!("rig {} is running run {}", self.name, active.run_id),
                running_run: Some(active.run_id),
            });
        }
        if let Some(trip) = state.core.and_then(|c| c.trip) {
            return Err(ApiError::Conflict {
                detail: format!("rig {} is tripped ({}): clear the trip first", self.name, trip.reason.as_str()),
                running_run: None,
            });
        }
        let run_id = archive
            .create_run(NewRun {
                rig: Some(&self.name),
                muscle: config.muscle.name(),
                mode: "realtime",
                spec: spec_json,
                controller_kind: spec.controller.as_ref().map(|c| c.kind()),
                reference_kind: spec.reference.kind(),
                rate_hz: config.rate_hz,
                status: RunStatus::Queued,
                batch_id,
                launched_by: Some(launched_by),
                queue_item,
                core_version: state.description.as_ref().and_then(|d| d.core_version.as_deref()),
                rig_file_sha256: state.description.as_ref().and_then(|d| d.rig_file_sha256.as_deref()),
            })
            .await?;
        // The check that cleared the launch, recorded before the core starts (the end of the run
        // compares what the rig did with its prediction).
        if let Some(event) = &preflight {
            archive.add_event(Some(run_id), Some(&self.name), "preflight", event).await?;
        }
        let spill = match room.assign(run_id) {
            Ok(spill) => Arc::new(std::sync::Mutex::new(spill)),
            Err(e) => {
                let detail = format!("naming the spill file of run {run_id}: {e}");
                archive
                    .finish_run(run_id, RunStatus::Aborted, RunEnd::Refused, Some(&detail), &json!({}), &json!({}))
                    .await?;
                return Err(ApiError::Internal(anyhow::anyhow!(detail)));
            }
        };
        let gains = spec.controller.clone();
        state.active =
            Some(ActiveRun { run_id, config, core_run: None, archive_failed: None, spill, gains, last_t_s: 0.0 });
        drop(state);
        match self.request(ClientMessage::start(spec)).await {
            Ok(core_run) => {
                if let Some(active) = self.state.lock().await.active.as_mut().filter(|a| a.run_id == run_id) {
                    active.core_run = active.core_run.or(core_run);
                }
                Ok(run_id)
            }
            Err(e) => {
                let refused = self.state.lock().await.active.take_if(|a| a.run_id == run_id && a.core_run.is_none());
                if let Some(refused) = refused {
                    refused.spill.lock().expect("not poisoned").finish();
                    let detail = e.to_string();
                    archive
                        .finish_run(run_id, RunStatus::Aborted, RunEnd::Refused, Some(&detail), &json!({}), &json!({}))
                        .await?;
                    // Unanswered rather than refused: make sure nothing runs that nobody archives.
                    if matches!(e, ApiError::Unavailable(_)) {
                        let _ = self.send(ClientMessage::Stop);
                    }
                }
                Err(e)
            }
        }
    }

    /// Changes the running run's gains: sent to the core, and once it acknowledges them recorded in
    /// the run's events (`gains_applied`, with the gains before and after and the run time, to the
    /// latest sample). Returns the run's id, that time, and a warning if the archive did not take
    /// the record yet (held and retried: the core applied the gains). 409 when no run is going.
    pub async fn apply_gains(
        &self,
        archive: &Archive,
        controller: ControllerSpec,
    ) -> Result<(i64, f64, Option<String>), ApiError> {
        let Some(run_id) = self.running_run().await else {
            return Err(ApiError::Conflict {
                detail: format!("rig {} runs no experiment to change gains of", self.name),
                running_run: None,
            });
        };
        self.request(ClientMessage::SetGains { controller: controller.clone() }).await?;
        let mut state = self.state.lock().await;
        let Some(active) = state.active.as_mut().filter(|a| a.run_id == run_id) else {
            return Ok((run_id, 0.0, None)); // it ended meanwhile; the core applied them to its last ticks
        };
        let before = active.gains.replace(controller.clone());
        let t_s = active.last_t_s;
        drop(state);
        let event = json!({"kind": "gains_applied", "t_s": t_s, "before": before, "gains": controller});
        let warning = self.record_event(archive, Some(run_id), "gains_applied", event).await;
        Ok((run_id, t_s, warning))
    }

    /// The 409 for commands while this server only observes the rig.
    pub fn observing(&self) -> ApiError {
        ApiError::Conflict {
            detail: format!(
                "this server only observes rig {}: another client controls its core; it takes control when that client leaves",
                self.name
            ),
            running_run: None,
        }
    }
}

/// Commands to the bridge thread, with their request id when someone waits for the answer.
type CommandSender = std::sync::mpsc::Sender<(Option<u64>, ClientMessage)>;

/// Where a launch comes from: the pre-flight event that cleared it, who launched it, and the queue
/// item it runs for.
pub struct LaunchOrigin<'a> {
    pub preflight: Option<serde_json::Value>,
    pub launched_by: &'a str,
    pub queue_item: Option<i64>,
    /// The realtime batch it belongs to.
    pub batch_id: Option<i64>,
}

/// What the core's acknowledgement of a request said: the run it started, what a zero measured.
#[derive(Debug, Clone, Copy)]
pub struct Acked {
    pub run: Option<u64>,
    pub zero: Option<rt_core::rig::ZeroResult>,
}

/// What the core answered to a request.
#[derive(Debug)]
enum Reply {
    Ack { run: Option<u64>, zero: Option<rt_core::rig::ZeroResult> },
    Refused { code: ErrorCode, message: String, field: Option<String> },
}

/// How long a request waits for the core's answer.
pub const REPLY_WITHIN: Duration = Duration::from_secs(2);

/// The problem document for a refusal by the core (or by `check_start`): 409 for what the rig's
/// state forbids now, 422 for what the request itself gets wrong, 503 for a core that cannot take
/// it now, 500 for what would be this server's own bug (a frame it got wrong).
pub fn refusal(rig: &str, code: ErrorCode, message: String, field: Option<String>) -> ApiError {
    let detail = format!("rig {rig}: {message}");
    match code {
        ErrorCode::ReadOnly | ErrorCode::Busy | ErrorCode::Tripped | ErrorCode::NoRun | ErrorCode::OpenLoop => {
            ApiError::Conflict { detail, running_run: None }
        }
        ErrorCode::Invalid | ErrorCode::WrongRig => ApiError::invalid(detail, field),
        ErrorCode::QueueFull | ErrorCode::ShuttingDown | ErrorCode::Unauthorized | ErrorCode::DaqError => {
            ApiError::Unavailable(detail)
        }
        ErrorCode::Malformed | ErrorCode::Oversized | ErrorCode::Truncated | ErrorCode::Protocol => {
            ApiError::Internal(anyhow::anyhow!("the core refused a frame of ours ({code:?}): {detail}"))
        }
    }
}

impl From<StartRefusal> for ApiError {
    fn from(e: StartRefusal) -> ApiError {
        match e.code {
            ErrorCode::Invalid | ErrorCode::WrongRig => ApiError::invalid(e.message, e.field),
            _ => ApiError::Conflict { detail: e.message, running_run: None },
        }
    }
}

/// An event as viewers get it: with the archive's run id.
fn with_run(mut body: serde_json::Value, run_id: Option<i64>) -> serde_json::Value {
    if let Some(o) = body.as_object_mut() {
        o.insert("run_id".into(), json!(run_id));
    }
    body
}
