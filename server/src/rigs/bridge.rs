//! The bridge thread between the blocking protocol client and the async side; it also feeds the
//! core's watchdog, so neither viewers nor archive writes on the runtime can delay a heartbeat.

use std::sync::Arc;
use std::sync::atomic::{AtomicU64, Ordering};
use std::time::Duration;

use rt_core::client::Client;
use rt_core::protocol::{ClientMessage, CoreMessage, Role};
use tokio::sync::mpsc;

const HEARTBEAT_EVERY: Duration = Duration::from_millis(50);
/// The bridge stops feeding the core's watchdog when the async runtime has not run for this long
/// (a ticker task of its own beats every [`RUNTIME_TICK`]), ...
pub(super) const RUNTIME_STALL_LIMIT: Duration = Duration::from_secs(2);
pub(super) const RUNTIME_TICK: Duration = Duration::from_millis(100);
/// ... or when the rig's supervisor has not taken the core's messages for this long (it writes
/// them to the archive, whose writes may wait on a busy disk for a while: only a wedged one stops
/// the rig).
pub(super) const SUPERVISOR_STALL_LIMIT: Duration = Duration::from_secs(10);
/// A gap between two turns of the bridge's loop this long means this process did not run.
const PROCESS_GAP: Duration = Duration::from_millis(200);

/// Moves commands to the blocking client and its messages back, until the core goes away, and feeds
/// the core's watchdog every [`HEARTBEAT_EVERY`] from this thread, so the rig's link never waits
/// behind viewers or archive writes on the async runtime. It withholds the heartbeats while the
/// async side is stuck ([`Liveness::stalled`]): a hung server lets the rig go safe. Each such
/// episode is logged once, with how long it lasted, and kept for the run's record.
pub(super) fn bridge(
    mut client: Client,
    commands: std::sync::mpsc::Receiver<(Option<u64>, ClientMessage)>,
    messages: mpsc::UnboundedSender<CoreMessage>,
    alive: Arc<Liveness>,
) {
    // The heartbeats' thread: scheduled ahead of other work on a busy host, where allowed.
    rt_core::serve::clock::favour_heartbeat_thread();
    let controls = client.role == Role::Control;
    let mut next_heartbeat = std::time::Instant::now();
    let mut last_turn = std::time::Instant::now();
    // This loop turns every few milliseconds; a long gap means the whole process did not run
    // (stopped, or starved of CPU), heartbeats included. Checked before a message goes on too, so
    // the record of it is there when the supervisor reads the core's news of a watchdog trip.
    let mut check_gap = |alive: &Liveness| {
        let now = std::time::Instant::now();
        if now.duration_since(last_turn) >= PROCESS_GAP {
            alive.process_gap(now.duration_since(last_turn));
        }
        last_turn = now;
    };
    loop {
        check_gap(&alive);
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
            // Only the controlling client feeds the watchdog (an observer's heartbeat is refused).
            if controls && alive.may_heartbeat() && client.send(&ClientMessage::Heartbeat).is_err() {
                return;
            }
        }
        match client.poll(Duration::from_millis(2)) {
            Ok(Some(message)) => {
                check_gap(&alive);
                if messages.send(message).is_err() {
                    return;
                }
            }
            Ok(None) => {}
            Err(_) => return,
        }
    }
}

/// Which part of the async side was stuck.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub(super) enum Stuck {
    /// The async runtime ran nothing (its workers all blocked or starved).
    Runtime,
    /// The rig's supervisor took no message from the core (waiting on the archive).
    Supervisor,
    /// The whole process did not run (stopped, or starved of CPU): no heartbeat could go out.
    Process,
}

/// An episode during which the bridge withheld the core's heartbeats.
#[derive(Debug, Clone, Copy)]
pub(super) struct Stall {
    pub stuck: Stuck,
    /// How long that part had been stuck when the heartbeats were last withheld.
    pub for_s: f64,
    /// When the episode was last seen, from the liveness's epoch.
    at: Duration,
    /// Whether the heartbeats are still being withheld.
    ongoing: bool,
}

impl Stall {
    /// `server: async runtime stalled 2.3 s (heartbeats withheld)`, for events and logs.
    pub fn describe(&self) -> String {
        match self.stuck {
            Stuck::Runtime => {
                format!(
                    "server: its async runtime ran nothing for {:.1} s, so it withheld the core's heartbeats",
                    self.for_s
                )
            }
            Stuck::Supervisor => format!(
                "server: the rig's supervisor took no core message for {:.1} s, so it withheld the core's heartbeats",
                self.for_s
            ),
            Stuck::Process => format!(
                "server: the process did not run for {:.1} s (stopped, or starved of CPU), heartbeats and all",
                self.for_s
            ),
        }
    }
}

/// When the async side last showed life: its runtime (a ticker task) and the rig's supervisor
/// (each message or flush it handled), and the last episode in which that was too long ago.
pub(super) struct Liveness {
    epoch: std::time::Instant,
    runtime_ms: AtomicU64,
    supervisor_ms: AtomicU64,
    /// The current or last stall (the bridge writes it; the supervisor reads it when a run ends by
    /// the watchdog). Never touched on a real-time path.
    stall: std::sync::Mutex<Option<Stall>>,
}

impl Liveness {
    pub(super) fn new() -> Liveness {
        Liveness {
            epoch: std::time::Instant::now(),
            runtime_ms: AtomicU64::new(0),
            supervisor_ms: AtomicU64::new(0),
            stall: std::sync::Mutex::new(None),
        }
    }

    fn now(&self) -> Duration {
        self.epoch.elapsed()
    }

    /// The runtime ran (the ticker task).
    pub(super) fn runtime_beat(&self) {
        self.runtime_ms.store(self.now().as_millis() as u64, Ordering::Release);
    }

    /// The supervisor handled a message or a flush.
    pub(super) fn supervisor_beat(&self) {
        self.supervisor_ms.store(self.now().as_millis() as u64, Ordering::Release);
    }

    fn silent_for(&self, last_ms: &AtomicU64) -> Duration {
        self.now().saturating_sub(Duration::from_millis(last_ms.load(Ordering::Acquire)))
    }

    /// What is stuck now, and for how long, if anything is past its limit.
    fn stalled(&self) -> Option<(Stuck, Duration)> {
        let runtime = self.silent_for(&self.runtime_ms);
        let supervisor = self.silent_for(&self.supervisor_ms);
        if runtime >= RUNTIME_STALL_LIMIT {
            Some((Stuck::Runtime, runtime))
        } else if supervisor >= SUPERVISOR_STALL_LIMIT {
            Some((Stuck::Supervisor, supervisor))
        } else {
            None
        }
    }

    /// Whether the bridge may feed the watchdog now; records (and logs once) a stall episode.
    fn may_heartbeat(&self) -> bool {
        let now = self.now();
        let mut stall = self.stall.lock().unwrap_or_else(|e| e.into_inner());
        match self.stalled() {
            None => {
                if let Some(last) = stall.as_mut().filter(|s| s.ongoing) {
                    last.ongoing = false;
                    tracing::warn!("async side alive again after {:.1} s: heartbeats resume", last.for_s);
                }
                true
            }
            Some((stuck, for_)) => {
                let new = !stall.as_ref().is_some_and(|s| s.ongoing);
                let episode = Stall { stuck, for_s: for_.as_secs_f64(), at: now, ongoing: true };
                if new {
                    tracing::error!("{}", episode.describe());
                }
                *stall = Some(episode);
                false
            }
        }
    }

    /// The whole process was not running for `gap` (seen by the bridge when it ran again).
    fn process_gap(&self, gap: Duration) {
        let episode = Stall { stuck: Stuck::Process, for_s: gap.as_secs_f64(), at: self.now(), ongoing: false };
        tracing::error!("{}", episode.describe());
        *self.stall.lock().unwrap_or_else(|e| e.into_inner()) = Some(episode);
    }

    /// The stall episode seen within `within` of now, if any (why a watchdog trip happened).
    pub(super) fn recent_stall(&self, within: Duration) -> Option<Stall> {
        let now = self.now();
        let stall = *self.stall.lock().unwrap_or_else(|e| e.into_inner());
        stall.filter(|s| now.saturating_sub(s.at) <= within)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn heartbeats_are_withheld_while_the_runtime_or_the_supervisor_is_stuck_and_the_episode_is_kept() {
        let alive = Liveness::new();
        alive.runtime_beat();
        alive.supervisor_beat();
        assert!(alive.may_heartbeat());
        assert!(alive.recent_stall(Duration::from_secs(60)).is_none());
        // The runtime last ran 3 s ago (as if the epoch were older).
        let alive = Liveness { epoch: std::time::Instant::now() - Duration::from_secs(3), ..Liveness::new() };
        alive.supervisor_beat();
        assert!(!alive.may_heartbeat());
        let stall = alive.recent_stall(Duration::from_secs(1)).expect("a stall");
        assert_eq!(stall.stuck, Stuck::Runtime);
        assert!(stall.for_s >= 3.0, "{stall:?}");
        assert!(stall.describe().contains("async runtime ran nothing for 3."), "{}", stall.describe());
        alive.runtime_beat();
        assert!(alive.may_heartbeat(), "alive again");
        // A supervisor stuck past its longer limit, with the runtime fine.
        let alive = Liveness { epoch: std::time::Instant::now() - Duration::from_secs(11), ..Liveness::new() };
        alive.runtime_beat();
        assert!(!alive.may_heartbeat());
        assert_eq!(alive.recent_stall(Duration::from_secs(1)).map(|s| s.stuck), Some(Stuck::Supervisor));
    }
}
