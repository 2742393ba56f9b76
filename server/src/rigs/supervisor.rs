//! A rig's supervisor: start (supervised rigs) or reach the core, serve the connection until it
//! drops, and act on the core's messages: samples to the archive and the viewers, events into the
//! run's record, answers to whoever waits for them.

use std::path::PathBuf;
use std::process::Stdio;
use std::sync::Arc;
use std::time::Duration;

use rt_core::client::Client;
use rt_core::experiment::{Sample, TripReason};
use rt_core::protocol::{CoreEvent, CoreMessage, EndReason, Role, ValvePower};
use rt_core::rig::ChainState;
use serde_json::json;
use tokio::io::AsyncBufReadExt;
use tokio::sync::mpsc;

use super::bridge::{Liveness, RUNTIME_TICK, bridge};
use super::ingest::{Ending, Ingest, end_run};
use super::{LiveItem, Reply, RigHandle, RigSource, with_run};
use crate::archive::Archive;
use crate::status::{RunEnd, RunStatus};

/// Samples are written to the archive at least this often, so a crash loses at most about this much.
const FLUSH_EVERY: Duration = Duration::from_millis(250);
/// How often a server that only observes a remote core tries again to take control of it.
const RECLAIM_EVERY: Duration = Duration::from_secs(2);

/// The shared secret of the core link: `core.token` in the data folder (made on first start,
/// readable by this user only), proved in the link's handshake and never sent; and this server's
/// own link key, `core-link.key` (0600), whose public half `core-link.pub` names the one client a
/// core lets control it. The supervised core is started with `--token-file` on the secret and
/// `--controller-key` on the public key; a core elsewhere with copies of both files.
#[derive(Clone)]
pub struct CoreSecret {
    pub file: PathBuf,
    pub secret: Arc<str>,
    pub identity: Arc<rt_core::link::Identity>,
}

impl CoreSecret {
    /// Reads `DIR/core.token`, creating it (0600) with a fresh secret if it is not there.
    pub fn load_or_create(data_dir: &std::path::Path) -> anyhow::Result<CoreSecret> {
        use anyhow::Context;
        let file = data_dir.join("core.token");
        if !file.exists() {
            write_private_file(&file, &format!("{}\n", crate::secret::secret_hex()?))?;
        }
        let secret = std::fs::read_to_string(&file).with_context(|| format!("reading {}", file.display()))?;
        let identity = Arc::new(load_or_create_identity(data_dir)?);
        Ok(CoreSecret { file, secret: secret.trim().into(), identity })
    }
}

/// Writes `text` into the new file `path`, readable by this user only (a secret: never replaced).
fn write_private_file(path: &std::path::Path, text: &str) -> anyhow::Result<()> {
    use anyhow::Context;
    use std::io::Write;
    use std::os::unix::fs::OpenOptionsExt;
    let mut out = std::fs::OpenOptions::new()
        .write(true)
        .create_new(true)
        .mode(0o600)
        .open(path)
        .with_context(|| format!("creating {}", path.display()))?;
    out.write_all(text.as_bytes()).with_context(|| format!("writing {}", path.display()))
}

/// Reads `DIR/core-link.key`, creating it (0600) with a fresh key pair if it is not there, and
/// (re)writes its public half to `DIR/core-link.pub` for remote cores' `--controller-key-file`.
fn load_or_create_identity(data_dir: &std::path::Path) -> anyhow::Result<rt_core::link::Identity> {
    use anyhow::Context;
    let file = data_dir.join("core-link.key");
    if !file.exists() {
        write_private_file(&file, &rt_core::link::Identity::generate()?.to_file_text())?;
    }
    let text = std::fs::read_to_string(&file).with_context(|| format!("reading {}", file.display()))?;
    let identity =
        rt_core::link::Identity::from_file_text(&text).with_context(|| format!("reading {}", file.display()))?;
    let public = data_dir.join("core-link.pub");
    std::fs::write(&public, format!("{}\n", identity.public_hex()))
        .with_context(|| format!("writing {}", public.display()))?;
    Ok(identity)
}

/// Runs a rig's supervisor for ever.
pub async fn supervise(rig: Arc<RigHandle>, archive: Archive, secret: CoreSecret) {
    loop {
        if rig.stopping.load(std::sync::atomic::Ordering::SeqCst) {
            return;
        }
        let mut child = None;
        let endpoint = match &rig.source {
            RigSource::Remote { endpoint } => endpoint.clone(),
            RigSource::Supervised { socket, muscle, rig_file, core_bin } => {
                match spawn_core(&rig.name, socket, muscle, rig_file, core_bin, &secret).await {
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
                }
            }
        };
        match connect(&endpoint, &rig.name, &secret).await {
            Ok(client) => {
                tracing::info!("rig {}: connected to {endpoint}", rig.name);
                match serve_connection(&rig, &archive, client).await {
                    Ended::Lost => tracing::warn!("rig {}: lost its core", rig.name),
                    Ended::Reclaim => tracing::debug!("rig {}: saying hello again to take control", rig.name),
                }
            }
            Err(e) => {
                rig.state.lock().await.last_error = Some(e.to_string());
            }
        }
        if let Some(mut c) = child {
            if rig.stopping.load(std::sync::atomic::Ordering::SeqCst) {
                let _ = c.wait().await;
                return;
            }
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

async fn spawn_core(
    name: &str,
    socket: &PathBuf,
    muscle: &str,
    rig_file: &Option<PathBuf>,
    core_bin: &Option<PathBuf>,
    secret: &CoreSecret,
) -> anyhow::Result<tokio::process::Child> {
    let mut command = match core_bin {
        Some(bin) => tokio::process::Command::new(bin),
        None => {
            let mut own = tokio::process::Command::new(std::env::current_exe()?);
            own.arg("rt-core");
            own
        }
    };
    command
        .args(["serve", "--name", name, "--muscle", muscle, "--parent-pid", &std::process::id().to_string()])
        .arg("--socket")
        .arg(socket)
        .arg("--token-file")
        .arg(&secret.file)
        .arg("--controller-key")
        .arg(secret.identity.public_hex())
        // The trip latch outlives the core: a respawned core comes back tripped, never armed.
        .arg("--latch-file")
        .arg(socket.with_extension("latch"));
    // A hardware rig: the file gives its name, muscle, rate and board (`rt-core serve --rig-file`).
    if let Some(path) = rig_file {
        command.arg("--rig-file").arg(path);
    }
    let mut child = command.stdout(Stdio::piped()).stdin(Stdio::null()).kill_on_drop(true).spawn()?;
    let stdout = child.stdout.take().ok_or_else(|| anyhow::anyhow!("no stdout"))?;
    let mut lines = tokio::io::BufReader::new(stdout).lines();
    let line = tokio::time::timeout(Duration::from_secs(10), lines.next_line()).await??;
    anyhow::ensure!(line.is_some_and(|l| l.contains("listening")), "the core did not start listening");
    Ok(child)
}

async fn connect(endpoint: &str, name: &str, secret: &CoreSecret) -> anyhow::Result<Client> {
    let endpoint = endpoint.to_string();
    let name = format!("muscle-lab/{name}");
    let mut last = None;
    for _ in 0..20 {
        let (e, n, s, me) = (endpoint.clone(), name.clone(), secret.secret.clone(), secret.identity.clone());
        match tokio::task::spawn_blocking(move || Client::connect_as(&e, &n, Some(&s), Some(&me))).await? {
            Ok(client) => return Ok(client),
            Err(e) => last = Some(e),
        }
        tokio::time::sleep(Duration::from_millis(100)).await;
    }
    Err(anyhow::anyhow!("cannot connect to {endpoint}: {}", last.map(|e| e.to_string()).unwrap_or_default()))
}

/// Why a connection ended.
enum Ended {
    /// The core went away (or the bridge did).
    Lost,
    /// This server only observed; it leaves to say hello again and take control if it is free.
    Reclaim,
}

async fn serve_connection(rig: &Arc<RigHandle>, archive: &Archive, client: Client) -> Ended {
    let (cmd_tx, cmd_rx) = std::sync::mpsc::channel();
    let (msg_tx, mut msg_rx) = mpsc::unbounded_channel();
    {
        let mut state = rig.state.lock().await;
        state.connected = true;
        // Nothing of a previous core (its trip, its run, its loop figures) may pass for this one's:
        // this core's state follows its hello, and its loop figures within a second.
        state.core = None;
        state.stats = Default::default();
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
    alive.runtime_beat();
    alive.supervisor_beat();
    // The runtime's pulse, apart from this loop: archive writes here may wait on a busy disk
    // without that counting as a hung server (the bridge allows the supervisor longer).
    let ticker = tokio::spawn({
        let alive = alive.clone();
        async move {
            let mut tick = tokio::time::interval(RUNTIME_TICK);
            loop {
                tick.tick().await;
                alive.runtime_beat();
            }
        }
    });
    let bridge_thread = std::thread::Builder::new().name("rig-bridge".into()).spawn({
        let alive = alive.clone();
        move || bridge(client, cmd_rx, msg_tx, alive)
    });
    let bridge_thread = match bridge_thread {
        Ok(thread) => thread,
        Err(e) => {
            // Out of threads: as if the core went away; the supervisor reconnects.
            tracing::error!("rig {}: cannot start the thread that talks to its core: {e}", rig.name);
            ticker.abort();
            return Ended::Lost;
        }
    };
    let mut pending = Ingest::default();
    let mut flush = tokio::time::interval(FLUSH_EVERY);
    // Observing a remote core another client controls: say hello again now and then, so this
    // server takes control as soon as that client leaves.
    let reclaim = observing && matches!(rig.source, RigSource::Remote { .. });
    let reclaim_at = tokio::time::sleep(RECLAIM_EVERY);
    tokio::pin!(reclaim_at);
    let ended = loop {
        tokio::select! {
            message = msg_rx.recv() => match message {
                Some(message) => on_message(rig, archive, &mut pending, &alive, message).await,
                None => break Ended::Lost,
            },
            _ = flush.tick() => {
                pending.flush(rig, archive).await;
                rig.retry_unrecorded(archive).await;
                // A core silent past its watchdog (frozen, or a link carrying nothing): viewers are
                // told its state is old, every flush tick until it speaks again.
                if let Some(status) = rig.stale_status().await {
                    let _ = rig.live.send(LiveItem::Status(status));
                }
            }
            _ = &mut reclaim_at, if reclaim => break Ended::Reclaim,
        }
        alive.supervisor_beat();
    };
    ticker.abort();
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
        let ending = Ending {
            status: RunStatus::Aborted,
            end: RunEnd::CoreConnectionLost,
            timing: None,
            detail: None,
            event: None,
        };
        end_run(rig, archive, &active, ending).await;
    }
    ended
}

async fn on_message(
    rig: &Arc<RigHandle>,
    archive: &Archive,
    pending: &mut Ingest,
    alive: &Liveness,
    message: CoreMessage,
) {
    rig.heard();
    match message {
        CoreMessage::Samples { run, samples, .. } => {
            let run_id = {
                let mut state = rig.state.lock().await;
                let active = state.active.as_mut().filter(|a| a.core_run == Some(run));
                active.map(|a| {
                    a.last_t_s = samples.last().map_or(a.last_t_s, |s| s.t_s);
                    a.run_id
                })
            };
            let samples = Arc::new(samples);
            if run_id.is_some() {
                pending.samples.extend_from_slice(&samples);
                // While the archive refuses samples, retries wait for the flush tick.
                if pending.samples.len() >= 5000 && !pending.failing() {
                    pending.flush(rig, archive).await;
                }
            }
            rig.remember(run_id, &samples);
            let _ = rig.live.send(LiveItem::samples(run_id, samples));
        }
        CoreMessage::Stats { stats, state: core } => {
            let mut state = rig.state.lock().await;
            if stats.ticks > 0 {
                state.stats = stats;
            }
            state.core = Some(core);
            let status = json!({"rig": rig.name, "connected": true, "loop": state.stats, "state": core,
                                "running_run": state.active.as_ref().map(|a| a.run_id), "role": state.role,
                                "stale": false, "state_age_ms": 0});
            drop(state);
            let _ = rig.live.send(LiveItem::Status(status));
        }
        CoreMessage::Event { event } => on_event(rig, archive, pending, alive, event).await,
        CoreMessage::Error { code, message, field, id } => {
            rig.state.lock().await.last_error = Some(message.clone());
            let event = json!({"kind": "error", "code": code, "message": message});
            // Whoever sent the request acts on the refusal (a refused start ends its run aborted).
            if !rig.answer(id, Reply::Refused { code, message, field }) {
                tracing::warn!("rig {}: the core refused an unawaited request: {event}", rig.name);
            }
            let _ = rig.live.send(LiveItem::Event(event));
        }
        CoreMessage::Ack { id, run, zero, .. } => {
            rig.answer(id, Reply::Ack { run, zero });
        }
        CoreMessage::Reading { t_s, theta_rad, p1_pa, p2_pa } => {
            // The rig at rest, as a sample of no run (it holds the safe command: P0 on both).
            let p0_pa = rig.description().await.map_or(0.0, |d| rt_core::units::psi_to_pa(d.basic_pressure_psi));
            let sample = Sample {
                seq: (t_s * 1e3).round() as u64,
                t_s,
                theta_rad,
                p1_pa,
                p2_pa,
                p1_cmd_pa: p0_pa,
                p2_cmd_pa: p0_pa,
                ..Sample::default()
            };
            let samples = Arc::new(vec![sample]);
            rig.remember(None, &samples);
            let _ = rig.live.send(LiveItem::samples(None, samples));
        }
        CoreMessage::Hello { .. } => {}
    }
}

async fn on_event(rig: &Arc<RigHandle>, archive: &Archive, pending: &mut Ingest, alive: &Liveness, event: CoreEvent) {
    let mut body = serde_json::to_value(event).unwrap_or_default();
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
        // The hardware safety lines' edges, likewise (and archived as the run's events below).
        CoreEvent::EstopInput { open } => {
            if let Some(core) = rig.state.lock().await.core.as_mut() {
                core.estop_input = Some(if open { ChainState::Open } else { ChainState::Closed });
            }
        }
        CoreEvent::ValvePower { enabled } => {
            if let Some(core) = rig.state.lock().await.core.as_mut() {
                core.valve_power = Some(if enabled { ValvePower::Enabled } else { ValvePower::Off });
            }
        }
        CoreEvent::ExperimentStarted { run, .. } => {
            let mut state = rig.state.lock().await;
            // The start's ack may have named the core's run already.
            if let Some(active) = state.active.as_mut().filter(|a| a.core_run.is_none_or(|r| r == run)) {
                active.core_run = Some(run);
                let id = active.run_id;
                drop(state);
                let _ = archive.mark_running(id).await;
            }
        }
        CoreEvent::ExperimentEnded { run, reason, trip, overruns, worst_lateness_us, .. } => {
            pending.flush_last(rig, archive).await;
            let mut state = rig.state.lock().await;
            let active = state.active.take_if(|a| a.core_run == Some(run));
            drop(state);
            if let Some(active) = active {
                run_id = Some(active.run_id);
                let (status, end) = match active.archive_failed {
                    Some(_) => (RunStatus::Aborted, RunEnd::ArchiveFailed),
                    None => crate::status::from_core(reason, trip),
                };
                let detail = if reason == EndReason::Watchdog {
                    let (side, detail) = watchdog_cause(alive, trip);
                    tracing::warn!("rig {}: run {} ended by the core's watchdog: {detail}", rig.name, active.run_id);
                    body["silent_side"] = json!(side);
                    body["detail"] = json!(detail);
                    Some(detail)
                } else {
                    // The rig's own E-STOP chain: the core's words say it was not the console's.
                    trip.filter(|t| t.reason == TripReason::HardwareEstop).map(|t| t.to_string())
                };
                let timing = json!({"overruns": overruns, "worst_lateness_us": worst_lateness_us});
                // Closing the run reads its samples for the metrics: off this loop, which must keep
                // taking the core's messages (the next run may already be starting).
                let (rig, archive) = (rig.clone(), archive.clone());
                tokio::spawn(async move {
                    let event = Some(crate::spill::EndEvent {
                        at: crate::archive::now(),
                        kind: kind.clone(),
                        body: body.clone(),
                    });
                    let ending = Ending { status, end, timing: Some(timing), detail: detail.as_deref(), event };
                    end_run(&rig, &archive, &active, ending).await;
                    let _ = rig.live.send(LiveItem::Event(with_run(body, run_id)));
                });
                return;
            }
        }
        _ => {}
    }
    let _ = archive.add_event(run_id, Some(&rig.name), &kind, &body).await;
    let _ = rig.live.send(LiveItem::Event(with_run(body, run_id)));
}

/// Which side went silent when the core's watchdog ended a run, and how long, in words: this
/// server, if it withheld the heartbeats because its async side was stuck, else the link or the
/// core's I/O side (the core heard nothing for the trip's `value`).
fn watchdog_cause(alive: &Liveness, trip: Option<rt_core::experiment::Trip>) -> (&'static str, String) {
    if let Some(stall) = alive.recent_stall(Duration::from_secs(5)) {
        return ("server", stall.describe());
    }
    match trip.filter(|t| t.limit > 0.0) {
        Some(t) => (
            "core",
            format!(
                "core: no heartbeat reached its loop for {:.0} ms (watchdog {:.0} ms) though this server sent them \
                 every 50 ms: the link or the core's I/O side was slow",
                t.value * 1e3,
                t.limit * 1e3
            ),
        ),
        None => ("core", "core: no heartbeat reached its loop within its watchdog".into()),
    }
}
