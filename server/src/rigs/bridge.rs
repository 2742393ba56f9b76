//! The bridge thread between the blocking protocol client and the async side; it also feeds the
//! core's watchdog, so neither viewers nor archive writes on the runtime can delay a heartbeat.

use std::sync::Arc;
use std::time::Duration;

use rt_core::client::Client;
use rt_core::protocol::{ClientMessage, CoreMessage, Role};
use tokio::sync::mpsc;

const HEARTBEAT_EVERY: Duration = Duration::from_millis(50);
/// The bridge stops feeding the core's watchdog when the async side has been stuck this long.
const STALL_LIMIT: Duration = Duration::from_secs(2);

/// Moves commands to the blocking client and its messages back, until the core goes away, and feeds
/// the core's watchdog every [`HEARTBEAT_EVERY`] from this thread, so the rig's link never waits
/// behind viewers or archive writes on the async runtime. It stops feeding it when the async side
/// has not shown life for [`STALL_LIMIT`]: a hung server lets the rig go safe.
pub(super) fn bridge(
    mut client: Client,
    commands: std::sync::mpsc::Receiver<(Option<u64>, ClientMessage)>,
    messages: mpsc::UnboundedSender<CoreMessage>,
    alive: Arc<Liveness>,
) {
    let controls = client.role == Role::Control;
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
            // Only the controlling client feeds the watchdog (an observer's heartbeat is refused).
            if controls && alive.within(STALL_LIMIT) && client.send(&ClientMessage::Heartbeat).is_err() {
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
pub(super) struct Liveness {
    epoch: std::time::Instant,
    last_ms: std::sync::atomic::AtomicU64,
}

impl Liveness {
    pub(super) fn new() -> Liveness {
        Liveness { epoch: std::time::Instant::now(), last_ms: std::sync::atomic::AtomicU64::new(0) }
    }

    pub(super) fn beat(&self) {
        let now = self.epoch.elapsed().as_millis() as u64;
        self.last_ms.store(now, std::sync::atomic::Ordering::Release);
    }

    pub(super) fn within(&self, limit: Duration) -> bool {
        let last = Duration::from_millis(self.last_ms.load(std::sync::atomic::Ordering::Acquire));
        self.epoch.elapsed().saturating_sub(last) < limit
    }
}
