//! Rigs: one supervisor task per rig that (re)starts its `rt-core serve` child when the rig is the
//! built-in simulator, connects to the core with `rt_core::client`, feeds its watchdog, archives the
//! running experiment's samples as they arrive, and fans telemetry out to live viewers.
//!
//! The blocking client runs on a bridge thread of its own; the async side talks to it through
//! channels. A core that dies is restarted (supervised rigs) or reconnected to (remote rigs); a run in
//! progress at that moment ends `aborted`.

use std::path::PathBuf;
use std::process::Stdio;
use std::sync::Arc;
use std::time::Duration;

use rt_core::client::Client;
use rt_core::experiment::Sample;
use rt_core::protocol::{ClientMessage, CoreEvent, CoreMessage, CoreState, EndReason, LoopStats, RigDescription};
use rt_core::spec::ExperimentConfig;
use serde_json::json;
use tokio::io::AsyncBufReadExt;
use tokio::sync::{Mutex, broadcast, mpsc};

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
}

pub struct RigHandle {
    pub name: String,
    pub source: RigSource,
    pub state: Mutex<RigState>,
    commands: std::sync::Mutex<Option<std::sync::mpsc::Sender<ClientMessage>>>,
    pub live: broadcast::Sender<LiveItem>,
}

/// Samples are written to the archive at least this often, so a crash loses at most about this much.
const FLUSH_EVERY: Duration = Duration::from_millis(250);
const HEARTBEAT_EVERY: Duration = Duration::from_millis(50);

impl RigHandle {
    pub fn new(name: String, source: RigSource) -> Arc<RigHandle> {
        let (live, _) = broadcast::channel(4096);
        Arc::new(RigHandle {
            name,
            source,
            state: Mutex::new(RigState::default()),
            commands: std::sync::Mutex::new(None),
            live,
        })
    }

    /// Sends a command to the core; 503 if the rig is not connected.
    pub fn send(&self, message: ClientMessage) -> Result<(), ApiError> {
        let guard = self.commands.lock().expect("not poisoned");
        match guard.as_ref() {
            Some(tx) if tx.send(message).is_ok() => Ok(()),
            _ => Err(ApiError::Unavailable(format!("rig {} is not connected", self.name))),
        }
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
            "restarts": s.restarts,
            "core_pid": s.core_pid,
            "last_error": s.last_error,
        })
    }

    /// Starts an experiment on this rig: one run at a time (409 naming the running run otherwise).
    pub async fn launch(
        &self,
        archive: &Archive,
        spec_json: &serde_json::Value,
        config: ExperimentConfig,
    ) -> Result<i64, ApiError> {
        let mut state = self.state.lock().await;
        if !state.connected {
            return Err(ApiError::Unavailable(format!("rig {} is not connected", self.name)));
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
        let description = state.description.clone().ok_or_else(|| ApiError::Unavailable("rig not ready".into()))?;
        if config.muscle != description.muscle {
            return Err(ApiError::invalid(
                format!("rig {} has {} muscles, not {}", self.name, description.muscle, config.muscle),
                Some("muscle".into()),
            ));
        }
        let spec: rt_core::spec::ExperimentSpec =
            serde_json::from_value(spec_json.clone()).map_err(|e| ApiError::bad_request(e.to_string()))?;
        if spec.plant != rt_core::spec::PlantSpec::default() {
            return Err(ApiError::invalid(rt_core::serve::hub::PLANT_ON_A_RIG, Some("plant".into())));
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
        state.active = Some(ActiveRun { run_id, config, core_run: None });
        drop(state);
        if let Err(e) = self.send(ClientMessage::start(spec)) {
            self.state.lock().await.active = None;
            archive.finish_run(run_id, "aborted", Some("rig not connected"), &json!({}), &json!({})).await?;
            return Err(e);
        }
        Ok(run_id)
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

/// Moves commands to the blocking client and its messages back, until the core goes away.
fn bridge(
    mut client: Client,
    commands: std::sync::mpsc::Receiver<ClientMessage>,
    messages: mpsc::UnboundedSender<CoreMessage>,
) {
    loop {
        loop {
            match commands.try_recv() {
                Ok(command) => {
                    if client.send(&command).is_err() {
                        return;
                    }
                }
                Err(std::sync::mpsc::TryRecvError::Empty) => break,
                Err(std::sync::mpsc::TryRecvError::Disconnected) => return,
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

async fn serve_connection(rig: &Arc<RigHandle>, archive: &Archive, client: Client) {
    let (cmd_tx, cmd_rx) = std::sync::mpsc::channel();
    let (msg_tx, mut msg_rx) = mpsc::unbounded_channel();
    {
        let mut state = rig.state.lock().await;
        state.connected = true;
        state.description = Some(client.rig.clone());
        state.last_error = None;
    }
    *rig.commands.lock().expect("not poisoned") = Some(cmd_tx.clone());
    let bridge_thread = std::thread::spawn(move || bridge(client, cmd_rx, msg_tx));

    // Heartbeats on a task of their own: a slow archive write in the loop below must not starve the
    // core's watchdog and stop a healthy run.
    let heartbeat = tokio::spawn({
        let commands = cmd_tx.clone();
        async move {
            let mut every = tokio::time::interval(HEARTBEAT_EVERY);
            loop {
                every.tick().await;
                if commands.send(ClientMessage::Heartbeat).is_err() {
                    return;
                }
            }
        }
    });
    let mut pending: Vec<Sample> = Vec::new();
    let mut flush = tokio::time::interval(FLUSH_EVERY);
    loop {
        tokio::select! {
            message = msg_rx.recv() => match message {
                Some(message) => on_message(rig, archive, &mut pending, message).await,
                None => break,
            },
            _ = flush.tick() => flush_pending(rig, archive, &mut pending).await,
        }
    }
    heartbeat.abort();
    *rig.commands.lock().expect("not poisoned") = None;
    drop(cmd_tx);
    let _ = tokio::task::spawn_blocking(move || bridge_thread.join()).await;

    flush_pending(rig, archive, &mut pending).await;
    let mut state = rig.state.lock().await;
    state.connected = false;
    if let Some(active) = state.active.take() {
        drop(state);
        end_run(rig, archive, &active, "aborted", Some("core connection lost")).await;
    }
}

async fn flush_pending(rig: &RigHandle, archive: &Archive, pending: &mut Vec<Sample>) {
    if pending.is_empty() {
        return;
    }
    let run_id = rig.state.lock().await.active.as_ref().map(|a| a.run_id);
    if let Some(run_id) = run_id
        && let Err(e) = archive.append_samples(run_id, pending).await
    {
        tracing::error!("rig {}: archiving samples of run {run_id} failed: {e}", rig.name);
    }
    pending.clear();
}

async fn on_message(rig: &Arc<RigHandle>, archive: &Archive, pending: &mut Vec<Sample>, message: CoreMessage) {
    match message {
        CoreMessage::Samples { run, samples, .. } => {
            let run_id = {
                let state = rig.state.lock().await;
                state.active.as_ref().filter(|a| a.core_run == Some(run)).map(|a| a.run_id)
            };
            let samples = Arc::new(samples);
            if run_id.is_some() {
                pending.extend_from_slice(&samples);
                if pending.len() >= 5000 {
                    flush_pending(rig, archive, pending).await;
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
        CoreMessage::Error { message, .. } => {
            let mut state = rig.state.lock().await;
            state.last_error = Some(message.clone());
            // A start the core refused leaves the queued run behind: it ends aborted.
            let refused =
                state.active.as_ref().filter(|a| a.core_run.is_none() && message.starts_with("start")).cloned();
            if refused.is_some() {
                state.active = None;
            }
            drop(state);
            if let Some(active) = refused {
                end_run(rig, archive, &active, "aborted", Some(&message)).await;
            }
            let _ = rig.live.send(LiveItem::Event(json!({"kind": "error", "message": message})));
        }
        CoreMessage::Hello { .. } | CoreMessage::Ack { .. } => {}
    }
}

async fn on_event(rig: &Arc<RigHandle>, archive: &Archive, pending: &mut Vec<Sample>, event: CoreEvent) {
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
            flush_pending(rig, archive, pending).await;
            let mut state = rig.state.lock().await;
            let active = state.active.take_if(|a| a.core_run == Some(run));
            drop(state);
            if let Some(active) = active {
                run_id = Some(active.run_id);
                let (status, end_reason) = match reason {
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

/// Closes a run: metrics from the archived samples, then the final status.
async fn end_run(rig: &RigHandle, archive: &Archive, active: &ActiveRun, status: &str, end_reason: Option<&str>) {
    let samples = archive.samples(active.run_id).await.unwrap_or_default();
    let config = active.config.clone();
    let (metrics, identification) = tokio::task::spawn_blocking(move || {
        let metrics = rt_core::metrics::compute(&config, &samples);
        let identification = rt_core::identify::from_run(&config, &samples);
        (serde_json::to_value(metrics).unwrap_or_default(), serde_json::to_value(identification).unwrap_or_default())
    })
    .await
    .unwrap_or_default();
    if let Err(e) = archive.finish_run(active.run_id, status, end_reason, &metrics, &identification).await {
        tracing::error!("rig {}: closing run {} failed: {e}", rig.name, active.run_id);
    }
}
