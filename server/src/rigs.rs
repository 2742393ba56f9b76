//! Rigs: one supervisor task per rig that (re)starts its `rt-core serve` child when the rig is the
//! built-in simulator, connects to the core with `rt_core::client`, feeds its watchdog, archives the
//! running experiment's samples as they arrive, and fans telemetry out to live viewers.
//!
//! The blocking client runs on a bridge thread of its own; the async side talks to it through
//! channels. A core that dies is restarted (supervised rigs) or reconnected to (remote rigs); a run in
//! progress at that moment ends `aborted`.

use std::collections::HashMap;
use std::path::PathBuf;
use std::process::Stdio;
use std::sync::Arc;
use std::sync::atomic::{AtomicU64, Ordering};
use std::time::Duration;

use rt_core::client::Client;
use rt_core::experiment::Sample;
use rt_core::protocol::{
    ClientMessage, CoreEvent, CoreMessage, CoreState, EndReason, ErrorCode, LoopStats, RigDescription, Role,
    StartRefusal,
};
use rt_core::spec::{ExperimentConfig, ExperimentSpec};
use serde_json::json;
use tokio::io::AsyncBufReadExt;
use tokio::sync::{Mutex, broadcast, mpsc, oneshot};

use crate::archive::{Archive, NewRun};
use crate::error::ApiError;

/// What live viewers receive.
#[derive(Debug, Clone)]
pub enum LiveItem {
    Samples { run_id: Option<i64>, samples: Arc<Vec<Sample>> },
    Event(serde_json::Value),
    Status(serde_json::Value),
}

/// How a rig is reached.
#[derive(Debug, Clone)]
pub enum RigSource {
    /// A simulated rig in a child `rt-core serve` this server starts and restarts.
    Supervised { socket: PathBuf, muscle: String },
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
    /// go to this file instead.
    pub spilled_to: Option<PathBuf>,
}

#[derive(Debug, Default)]
pub struct RigState {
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

pub struct RigHandle {
    pub name: String,
    pub source: RigSource,
    pub state: Mutex<RigState>,
    commands: std::sync::Mutex<Option<CommandSender>>,
    /// Requests sent to the core and waiting for its answer, by request id.
    replies: std::sync::Mutex<HashMap<u64, oneshot::Sender<Reply>>>,
    next_request: AtomicU64,
    pub live: broadcast::Sender<LiveItem>,
    /// Live frames serialized once per rate for every viewer (see `live`).
    pub fanout: crate::live::Fanout,
}

/// Samples are written to the archive at least this often, so a crash loses at most about this much.
const FLUSH_EVERY: Duration = Duration::from_millis(250);
/// How long the archive may refuse a run's samples (held and retried meanwhile) before the run is
/// stopped and its samples spilled to a file.
const ARCHIVE_GRACE: Duration = Duration::from_secs(2);
const HEARTBEAT_EVERY: Duration = Duration::from_millis(50);
/// How often a server that only observes a remote core tries again to take control of it.
const RECLAIM_EVERY: Duration = Duration::from_secs(2);
/// The bridge stops feeding the core's watchdog when the async side has been stuck this long.
const STALL_LIMIT: Duration = Duration::from_secs(2);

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
            fanout: crate::live::Fanout::default(),
        })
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
            Ok(Ok(Reply::Ack { run })) => Ok(run),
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

    /// The rig as `GET /rigs/{rig}` shows it.
    pub async fn describe(&self) -> serde_json::Value {
        let s = self.state.lock().await;
        json!({
            "name": self.name,
            "connected": s.connected,
            "source": match &self.source {
                RigSource::Supervised { .. } => "simulator".to_string(),
                RigSource::Remote { endpoint } => endpoint.clone(),
            },
            "muscle": s.description.as_ref().map(|d| d.muscle),
            "rig": s.description,
            "loop": s.stats,
            "state": s.core,
            "trip": s.core.and_then(|c| c.trip),
            "tripped": s.core.is_some_and(|c| c.trip.is_some()),
            "running_run": s.active.as_ref().map(|a| a.run_id),
            "role": s.role,
            "restarts": s.restarts,
            "core_pid": s.core_pid,
            "last_error": s.last_error,
        })
    }

    /// Starts an experiment on this rig (`config` from `RigDescription::check_start`): one run at a
    /// time (409 naming the running run otherwise). Answers once the core has accepted the start;
    /// a start it refuses leaves the run `aborted` with the core's reason, and that refusal is the
    /// answer.
    pub async fn launch(
        &self,
        archive: &Archive,
        spec_json: &serde_json::Value,
        spec: ExperimentSpec,
        config: ExperimentConfig,
    ) -> Result<i64, ApiError> {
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
                status: "queued",
                batch_id: None,
            })
            .await?;
        state.active = Some(ActiveRun { run_id, config, core_run: None, spilled_to: None });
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
                if refused.is_some() {
                    archive.finish_run(run_id, "aborted", Some(&e.to_string()), &json!({}), &json!({})).await?;
                    // Unanswered rather than refused: make sure nothing runs that nobody archives.
                    if matches!(e, ApiError::Unavailable(_)) {
                        let _ = self.send(ClientMessage::Stop);
                    }
                }
                Err(e)
            }
        }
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

/// What the core answered to a request.
#[derive(Debug)]
enum Reply {
    Ack { run: Option<u64> },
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
        ErrorCode::QueueFull | ErrorCode::ShuttingDown => ApiError::Unavailable(detail),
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

/// Runs a rig's supervisor for ever.
pub async fn supervise(rig: Arc<RigHandle>, archive: Archive) {
    loop {
        let mut child = None;
        let endpoint = match &rig.source {
            RigSource::Remote { endpoint } => endpoint.clone(),
            RigSource::Supervised { socket, muscle } => match spawn_core(&rig.name, socket, muscle).await {
                Ok(c) => {
                    rig.state.lock().await.core_pid = c.id();
                    child = Some(c);
                    format!("unix:{}", socket.display())
                }
                Err(e) => {
                    tracing::error!("rig {}: cannot start its core: {e:#}", rig.name);
                    rig.state.lock().await.last_error = Some(format!("cannot start the core: {e:#}"));
                    tokio::time::sleep(Duration::from_secs(1)).await;
                    continue;
                }
            },
        };
        match connect(&endpoint, &rig.name).await {
            Ok(client) => {
                tracing::info!("rig {}: connected to {endpoint}", rig.name);
                serve_connection(&rig, &archive, client).await;
                tracing::warn!("rig {}: lost its core", rig.name);
            }
            Err(e) => {
                rig.state.lock().await.last_error = Some(e.to_string());
            }
        }
        if let Some(mut c) = child {
            let _ = c.kill().await;
            let mut state = rig.state.lock().await;
            state.restarts += 1;
            state.core_pid = None;
            let restarts = state.restarts;
            drop(state);
            let event = json!({"kind": "core_restarted", "restarts": restarts});
            let _ = archive.add_event(None, Some(&rig.name), "core_restarted", &event).await;
            let _ = rig.live.send(LiveItem::Event(event));
            tracing::warn!("rig {}: restarting its core (restart {restarts})", rig.name);
        }
        tokio::time::sleep(Duration::from_millis(200)).await;
    }
}

async fn spawn_core(name: &str, socket: &PathBuf, muscle: &str) -> anyhow::Result<tokio::process::Child> {
    let exe = std::env::current_exe()?;
    let mut child = tokio::process::Command::new(exe)
        .args(["rt-core", "serve", "--name", name, "--muscle", muscle, "--parent-pid", &std::process::id().to_string()])
        .arg("--socket")
        .arg(socket)
        .stdout(Stdio::piped())
        .stdin(Stdio::null())
        .kill_on_drop(true)
        .spawn()?;
    let stdout = child.stdout.take().ok_or_else(|| anyhow::anyhow!("no stdout"))?;
    let mut lines = tokio::io::BufReader::new(stdout).lines();
    let line = tokio::time::timeout(Duration::from_secs(10), lines.next_line()).await??;
    anyhow::ensure!(line.is_some_and(|l| l.contains("listening")), "the core did not start listening");
    Ok(child)
}

async fn connect(endpoint: &str, name: &str) -> anyhow::Result<Client> {
    let endpoint = endpoint.to_string();
    let name = format!("muscle-lab/{name}");
    let mut last = None;
    for _ in 0..20 {
        let (e, n) = (endpoint.clone(), name.clone());
        match tokio::task::spawn_blocking(move || Client::connect(&e, &n)).await? {
            Ok(client) => return Ok(client),
            Err(e) => last = Some(e),
        }
        tokio::time::sleep(Duration::from_millis(100)).await;
    }
    Err(anyhow::anyhow!("cannot connect to {endpoint}: {}", last.map(|e| e.to_string()).unwrap_or_default()))
}

/// Moves commands to the blocking client and its messages back, until the core goes away, and feeds
/// the core's watchdog every [`HEARTBEAT_EVERY`] from this thread, so the rig's link never waits
/// behind viewers or archive writes on the async runtime. It stops feeding it when the async side
/// has not shown life for [`STALL_LIMIT`]: a hung server lets the rig go safe.
fn bridge(
    mut client: Client,
    commands: std::sync::mpsc::Receiver<(Option<u64>, ClientMessage)>,
    messages: mpsc::UnboundedSender<CoreMessage>,
    alive: Arc<Liveness>,
) {
    let mut next_heartbeat = std::time::Instant::now();
    loop {
        loop {
            match commands.try_recv() {
                Ok((id, command)) => {
                    let sent = match id {
                        Some(id) => client.send_request(id, &command),
                        None => client.send(&command),
                    };
                    if sent.is_err() {
                        return;
                    }
                }
                Err(std::sync::mpsc::TryRecvError::Empty) => break,
                Err(std::sync::mpsc::TryRecvError::Disconnected) => return,
            }
        }
        if std::time::Instant::now() >= next_heartbeat {
            next_heartbeat += HEARTBEAT_EVERY;
            if alive.within(STALL_LIMIT) && client.send(&ClientMessage::Heartbeat).is_err() {
                return;
            }
        }
        match client.poll(Duration::from_millis(2)) {
            Ok(Some(message)) => {
                if messages.send(message).is_err() {
                    return;
                }
            }
            Ok(None) => {}
            Err(_) => return,
        }
    }
}

/// When the async side last handled the core's messages or its flush tick.
struct Liveness {
    epoch: std::time::Instant,
    last_ms: std::sync::atomic::AtomicU64,
}

impl Liveness {
    fn new() -> Liveness {
        Liveness { epoch: std::time::Instant::now(), last_ms: std::sync::atomic::AtomicU64::new(0) }
    }

    fn beat(&self) {
        let now = self.epoch.elapsed().as_millis() as u64;
        self.last_ms.store(now, std::sync::atomic::Ordering::Release);
    }

    fn within(&self, limit: Duration) -> bool {
        let last = Duration::from_millis(self.last_ms.load(std::sync::atomic::Ordering::Acquire));
        self.epoch.elapsed().saturating_sub(last) < limit
    }
}

async fn serve_connection(rig: &Arc<RigHandle>, archive: &Archive, client: Client) {
    let (cmd_tx, cmd_rx) = std::sync::mpsc::channel();
    let (msg_tx, mut msg_rx) = mpsc::unbounded_channel();
    {
        let mut state = rig.state.lock().await;
        state.connected = true;
        state.description = Some(client.rig.clone());
        state.role = Some(client.role);
        state.last_error = None;
    }
    let observing = client.role == Role::Observer;
    if observing {
        tracing::warn!("rig {}: another client controls its core; this server only observes it", rig.name);
    }
    *rig.commands.lock().expect("not poisoned") = Some(cmd_tx.clone());
    let alive = Arc::new(Liveness::new());
    alive.beat();
    let bridge_thread = std::thread::spawn({
        let alive = alive.clone();
        move || bridge(client, cmd_rx, msg_tx, alive)
    });
    let mut pending = Ingest::default();
    let mut flush = tokio::time::interval(FLUSH_EVERY);
    // Observing a remote core another client controls: say hello again now and then, so this
    // server takes control as soon as that client leaves.
    let reclaim = observing && matches!(rig.source, RigSource::Remote { .. });
    let reclaim_at = tokio::time::sleep(RECLAIM_EVERY);
    tokio::pin!(reclaim_at);
    loop {
        tokio::select! {
            message = msg_rx.recv() => match message {
                Some(message) => on_message(rig, archive, &mut pending, message).await,
                None => break,
            },
            _ = flush.tick() => pending.flush(rig, archive).await,
            _ = &mut reclaim_at, if reclaim => break,
        }
        alive.beat();
    }
    *rig.commands.lock().expect("not poisoned") = None;
    drop(cmd_tx);
    let _ = tokio::task::spawn_blocking(move || bridge_thread.join()).await;

    pending.flush_last(rig, archive).await;
    rig.replies.lock().expect("not poisoned").clear(); // their requests answer 503
    let mut state = rig.state.lock().await;
    state.connected = false;
    state.role = None;
    if let Some(active) = state.active.take() {
        drop(state);
        end_run(rig, archive, &active, "aborted", Some("core connection lost")).await;
    }
}

/// The running run's samples on their way to the archive. None is ever dropped: when the archive
/// refuses them they are held and retried; after [`ARCHIVE_GRACE`] of refusals the run is stopped
/// (safe state), the held samples and every later one of the run go to a CSV file in the data
/// folder's `spill/`, and the run's events say so.
#[derive(Default)]
struct Ingest {
    samples: Vec<Sample>,
    /// Since when the archive has refused them.
    failing_since: Option<std::time::Instant>,
}

impl Ingest {
    /// Archives the held samples (retrying later if the archive refuses them).
    async fn flush(&mut self, rig: &RigHandle, archive: &Archive) {
        self.flush_or_spill(rig, archive, false).await;
    }

    /// As `flush`, for the last time for this run: what the archive refuses is spilled at once.
    async fn flush_last(&mut self, rig: &RigHandle, archive: &Archive) {
        self.flush_or_spill(rig, archive, true).await;
    }

    async fn flush_or_spill(&mut self, rig: &RigHandle, archive: &Archive, last: bool) {
        if self.samples.is_empty() {
            return;
        }
        let active = rig.state.lock().await.active.as_ref().map(|a| (a.run_id, a.spilled_to.clone()));
        let Some((run_id, spilled_to)) = active else {
            self.samples.clear(); // samples of no archived run (the rig at rest)
            return;
        };
        if let Some(path) = spilled_to {
            if let Err(e) = spill(&path, &self.samples) {
                tracing::error!("rig {}: spilling run {run_id}'s samples to {} failed: {e}", rig.name, path.display());
            }
            self.samples.clear();
            return;
        }
        let Err(e) = archive.append_samples(run_id, &self.samples).await else {
            self.samples.clear();
            self.failing_since = None;
            return;
        };
        let since = *self.failing_since.get_or_insert_with(|| {
            tracing::error!("rig {}: the archive refuses run {run_id}'s samples ({e}); holding them", rig.name);
            std::time::Instant::now()
        });
        if since.elapsed() < ARCHIVE_GRACE && !last {
            return;
        }
        let path = archive.dir.join("spill").join(format!("run-{run_id}-samples.csv"));
        let spilled = self.samples.len();
        let written = spill(&path, &self.samples);
        self.samples.clear();
        self.failing_since = None;
        if let Some(active) = rig.state.lock().await.active.as_mut().filter(|a| a.run_id == run_id) {
            active.spilled_to = Some(path.clone());
        }
        let _ = rig.send(ClientMessage::Stop);
        let event = json!({"kind": "archive_failed", "error": e.to_string(), "spill_file": path,
                           "spilled_samples": spilled, "spill_written": written.is_ok()});
        tracing::error!("rig {}: run {run_id} stopped: the archive refused its samples; {event}", rig.name);
        let _ = archive.add_event(Some(run_id), Some(&rig.name), "archive_failed", &event).await;
        let _ = rig.live.send(LiveItem::Event(with_run(event, Some(run_id))));
    }

    fn failing(&self) -> bool {
        self.failing_since.is_some()
    }
}

/// Appends samples to a CSV spill file (with a header row when it is new).
fn spill(path: &std::path::Path, samples: &[Sample]) -> std::io::Result<()> {
    use std::io::Write;
    if let Some(dir) = path.parent() {
        std::fs::create_dir_all(dir)?;
    }
    let new = !path.exists();
    let mut file = std::fs::OpenOptions::new().create(true).append(true).open(path)?;
    let mut text = Vec::with_capacity(samples.len() * 200);
    if new {
        crate::series::csv_header(&mut text);
    }
    samples.iter().for_each(|s| crate::series::csv_row(&mut text, s));
    file.write_all(&text)?;
    file.sync_all()
}

async fn on_message(rig: &Arc<RigHandle>, archive: &Archive, pending: &mut Ingest, message: CoreMessage) {
    match message {
        CoreMessage::Samples { run, samples, .. } => {
            let run_id = {
                let state = rig.state.lock().await;
                state.active.as_ref().filter(|a| a.core_run == Some(run)).map(|a| a.run_id)
            };
            let samples = Arc::new(samples);
            if run_id.is_some() {
                pending.samples.extend_from_slice(&samples);
                // While the archive refuses samples, retries wait for the flush tick.
                if pending.samples.len() >= 5000 && !pending.failing() {
                    pending.flush(rig, archive).await;
                }
            }
            let _ = rig.live.send(LiveItem::Samples { run_id, samples });
        }
        CoreMessage::Stats { stats, state: core } => {
            let mut state = rig.state.lock().await;
            if stats.ticks > 0 {
                state.stats = stats;
            }
            state.core = Some(core);
            let status = json!({"rig": rig.name, "connected": true, "loop": state.stats, "state": core,
                                "running_run": state.active.as_ref().map(|a| a.run_id)});
            drop(state);
            let _ = rig.live.send(LiveItem::Status(status));
        }
        CoreMessage::Event { event } => on_event(rig, archive, pending, event).await,
        CoreMessage::Error { code, message, field, id } => {
            rig.state.lock().await.last_error = Some(message.clone());
            let event = json!({"kind": "error", "code": code, "message": message});
            // Whoever sent the request acts on the refusal (a refused start ends its run aborted).
            if !rig.answer(id, Reply::Refused { code, message, field }) {
                tracing::warn!("rig {}: the core refused an unawaited request: {event}", rig.name);
            }
            let _ = rig.live.send(LiveItem::Event(event));
        }
        CoreMessage::Ack { id, run, .. } => {
            rig.answer(id, Reply::Ack { run });
        }
        CoreMessage::Hello { .. } => {}
    }
}

async fn on_event(rig: &Arc<RigHandle>, archive: &Archive, pending: &mut Ingest, event: CoreEvent) {
    let body = serde_json::to_value(event).unwrap_or_default();
    let kind = body["kind"].as_str().unwrap_or("event").to_string();
    let mut run_id = rig.state.lock().await.active.as_ref().map(|a| a.run_id);
    match event {
        // Keep the trip state current between the core's once-a-second stats.
        CoreEvent::Tripped { trip } => {
            if let Some(core) = rig.state.lock().await.core.as_mut() {
                core.trip = Some(trip);
            }
        }
        CoreEvent::TripCleared => {
            if let Some(core) = rig.state.lock().await.core.as_mut() {
                core.trip = None;
            }
        }
        CoreEvent::ExperimentStarted { run, .. } => {
            let mut state = rig.state.lock().await;
            if let Some(active) = state.active.as_mut().filter(|a| a.core_run.is_none()) {
                active.core_run = Some(run);
                let id = active.run_id;
                drop(state);
                let _ = archive.mark_running(id).await;
            }
        }
        CoreEvent::ExperimentEnded { run, reason, trip, .. } => {
            pending.flush_last(rig, archive).await;
            let mut state = rig.state.lock().await;
            let active = state.active.take_if(|a| a.core_run == Some(run));
            drop(state);
            if let Some(active) = active {
                run_id = Some(active.run_id);
                let (status, end_reason) = match reason {
                    _ if active.spilled_to.is_some() => ("aborted", "archive_failed"),
                    EndReason::Completed => ("completed", "completed"),
                    EndReason::Stopped => ("stopped", "stop"),
                    EndReason::Estop => ("stopped", "estop"),
                    EndReason::Watchdog => ("tripped", "watchdog"),
                    EndReason::Tripped => ("tripped", trip.map_or("tripped", |t| t.reason.as_str())),
                    EndReason::Shutdown => ("interrupted", "core shut down"),
                };
                let _ = archive.add_event(run_id, Some(&rig.name), &kind, &body).await;
                end_run(rig, archive, &active, status, Some(end_reason)).await;
                let _ = rig.live.send(LiveItem::Event(with_run(body, run_id)));
                return;
            }
        }
        _ => {}
    }
    let _ = archive.add_event(run_id, Some(&rig.name), &kind, &body).await;
    let _ = rig.live.send(LiveItem::Event(with_run(body, run_id)));
}

fn with_run(mut body: serde_json::Value, run_id: Option<i64>) -> serde_json::Value {
    if let Some(o) = body.as_object_mut() {
        o.insert("run_id".into(), json!(run_id));
    }
    body
}

/// Closes a run: metrics from the archived samples in one streaming pass, then the final status.
async fn end_run(rig: &RigHandle, archive: &Archive, active: &ActiveRun, status: &str, end_reason: Option<&str>) {
    let (metrics, identification) = match run_analysis(archive, active.run_id, &active.config).await {
        Ok(RunAnalysis { metrics, identification, identify_skipped }) => {
            if let Some(samples) = identify_skipped {
                tracing::warn!(
                    "rig {}: run {} has {samples} samples, more than {IDENTIFY_MAX_S} s worth: identification skipped",
                    rig.name,
                    active.run_id
                );
            }
            (metrics, identification)
        }
        Err(e) => {
            tracing::error!("rig {}: reading run {}'s samples for its metrics failed: {e}", rig.name, active.run_id);
            Default::default()
        }
    };
    let metrics = serde_json::to_value(metrics).unwrap_or_default();
    let identification = serde_json::to_value(identification).unwrap_or_default();
    if let Err(e) = archive.finish_run(active.run_id, status, end_reason, &metrics, &identification).await {
        tracing::error!("rig {}: closing run {} failed: {e}", rig.name, active.run_id);
    }
}

/// Identification reads a whole record; only free-vibration and static runs of at most this many
/// seconds are gathered for it (both are short by nature: seconds, or steps × hold).
pub const IDENTIFY_MAX_S: f64 = 600.0;

/// What the end of a run computes from its archived samples.
#[derive(Debug, Default)]
pub struct RunAnalysis {
    pub metrics: rt_core::metrics::Metrics,
    pub identification: rt_core::identify::Identification,
    /// The run's sample count when it was too long to identify.
    pub identify_skipped: Option<u64>,
}

/// A run's metrics from one pass over its archived chunks (memory: one chunk and the accumulator,
/// whatever the run's length) and, for free-vibration and static runs of at most
/// [`IDENTIFY_MAX_S`], its identification from the samples gathered on the way.
pub async fn run_analysis(archive: &Archive, run_id: i64, config: &ExperimentConfig) -> sqlx::Result<RunAnalysis> {
    use rt_core::spec::Program;
    let recorded = archive.run(run_id).await?.map_or(0, |r| r.sample_count.max(0) as u64);
    let mut metrics = rt_core::metrics::MetricsAccumulator::with_len(config, recorded);
    let identifies = matches!(config.program, Program::FreeVibration { .. } | Program::Static { .. });
    let identify_cap = (IDENTIFY_MAX_S * config.rate_hz).floor() as u64;
    let mut identify_skipped = (identifies && recorded > identify_cap).then_some(recorded);
    let mut gathered: Option<Vec<Sample>> =
        (identifies && identify_skipped.is_none()).then(|| Vec::with_capacity(recorded as usize));
    let everything = crate::download::Span { from_s: f64::NEG_INFINITY, to_s: f64::INFINITY };
    let mut cursor = crate::download::SpanCursor::new(archive, run_id, config.rate_hz, everything).await?;
    while let Some(chunk) = cursor.next().await? {
        chunk.iter().for_each(|s| metrics.push(s));
        if let Some(samples) = &mut gathered {
            if samples.len() + chunk.len() > identify_cap as usize {
                gathered = None;
                identify_skipped = Some(recorded.max(identify_cap + 1));
            } else {
                samples.extend_from_slice(&chunk);
            }
        }
    }
    let metrics = metrics.finish();
    let identification = match gathered {
        Some(samples) => {
            let config = config.clone();
            tokio::task::spawn_blocking(move || rt_core::identify::from_run(&config, &samples))
                .await
                .unwrap_or_default()
        }
        None => rt_core::identify::Identification::default(),
    };
    Ok(RunAnalysis { metrics, identification, identify_skipped })
}
