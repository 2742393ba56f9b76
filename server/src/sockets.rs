//! What every long-lived WebSocket of the server (the live stream, a replay, a Foxglove session)
//! keeps to, so that no client holds a seat, a task or a descriptor it does not use:
//! - a send that the client does not take within [`SEND_TIMEOUT`] ends the socket (a reader that
//!   stopped reading, or a peer that vanished without a FIN);
//! - [`Keepalive`] pings every third of the idle limit and ends a socket silent for the whole of
//!   it (browsers and WebSocket libraries answer pings by themselves);
//! - each socket also waits on [`crate::auth::guard::Credentials::revocation`]; [`Watch`] is the
//!   one place that watches both (a loop needs one `select!` arm for them).

use std::time::Duration;

use axum::extract::ws::{Message, WebSocket};
use futures_util::SinkExt;
use futures_util::stream::SplitSink;
use tokio::time::{Instant, Interval};

/// Longest a client may take to accept one message.
pub const SEND_TIMEOUT: Duration = Duration::from_secs(10);
/// Longest a client may stay silent (no pong, no message) before its socket ends, unless
/// configured otherwise (`--socket-idle-s`).
pub const IDLE_LIMIT: Duration = Duration::from_secs(45);

pub type Sink = SplitSink<WebSocket, Message>;

/// Sends `message`; false if the socket is gone or the client did not take it in time.
pub async fn send(sink: &mut Sink, message: Message) -> bool {
    matches!(tokio::time::timeout(SEND_TIMEOUT, sink.send(message)).await, Ok(Ok(())))
}

/// Pings a client and notices when it has gone silent.
pub struct Keepalive {
    ping: Interval,
    heard: Instant,
    limit: Duration,
}

/// What [`Keepalive::due`] found.
pub enum Due {
    /// Send this ping.
    Ping(Message),
    /// The client has been silent for the whole idle limit: end the socket.
    Silent,
}

impl Keepalive {
    pub fn new(limit: Duration) -> Keepalive {
        let every = (limit / 3).max(Duration::from_millis(100));
        let mut ping = tokio::time::interval_at(Instant::now() + every, every);
        ping.set_missed_tick_behavior(tokio::time::MissedTickBehavior::Delay);
        Keepalive { ping, heard: Instant::now(), limit }
    }

    /// The client said something (a pong, a control, anything).
    pub fn heard(&mut self) {
        self.heard = Instant::now();
    }

    /// Resolves when the next ping is due.
    pub async fn due(&mut self) -> Due {
        self.ping.tick().await;
        if self.heard.elapsed() >= self.limit { Due::Silent } else { Due::Ping(Message::Ping(Default::default())) }
    }
}

/// Queues `message` without flushing; false as [`send`].
pub async fn feed(sink: &mut Sink, message: Message) -> bool {
    matches!(tokio::time::timeout(SEND_TIMEOUT, sink.feed(message)).await, Ok(Ok(())))
}

/// Flushes what was fed; false as [`send`].
pub async fn flush(sink: &mut Sink) -> bool {
    matches!(tokio::time::timeout(SEND_TIMEOUT, sink.flush()).await, Ok(Ok(())))
}

/// What ends a socket besides its own work, watched in one place: the sign-in's revocation and the
/// client's silence, and the pings between.
pub struct Watch {
    keepalive: Keepalive,
    revocation: std::pin::Pin<Box<dyn std::future::Future<Output = Message> + Send>>,
}

/// What [`Watch::next`] found.
pub enum Watched {
    /// Send this ping, and go on.
    Ping(Message),
    /// End the socket, sending this close frame first if there is one.
    End(Option<Message>),
}

impl Watch {
    pub fn new(credentials: crate::auth::guard::Credentials, idle_limit: Duration) -> Watch {
        let revocation = Box::pin(async move { credentials.revocation().await });
        Watch { keepalive: Keepalive::new(idle_limit), revocation }
    }

    /// The client said something (a pong, a control, anything).
    pub fn heard(&mut self) {
        self.keepalive.heard();
    }

    /// Resolves when a ping is due or the socket must end.
    pub async fn next(&mut self) -> Watched {
        tokio::select! {
            close = &mut self.revocation => Watched::End(Some(close)),
            due = self.keepalive.due() => match due {
                Due::Ping(ping) => Watched::Ping(ping),
                Due::Silent => Watched::End(None),
            },
        }
    }
}

/// Acts on what a [`Watch`] found; false when the socket must end.
pub async fn tend(sink: &mut Sink, watched: Watched) -> bool {
    match watched {
        Watched::Ping(ping) => send(sink, ping).await,
        Watched::End(close) => {
            if let Some(close) = close {
                let _ = send(sink, close).await;
            }
            false
        }
    }
}
