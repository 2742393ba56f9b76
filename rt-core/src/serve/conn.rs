//! Listeners and connections: each accepted stream gets a reader thread (bytes → frames → hub) and a
//! writer thread (hub → bytes). A frame that stays incomplete for [`TRUNCATION_TIMEOUT`] is reported as
//! truncated and dropped, so a half-sent frame never stalls a connection. On a core with a shared
//! secret the reader thread first runs the link's handshake ([`crate::link`]), within
//! [`HANDSHAKE_TIMEOUT`], and both threads then move encrypted records.

use std::io::{ErrorKind, Read, Write};
use std::net::{Shutdown, TcpListener, TcpStream};
use std::os::unix::net::{UnixListener, UnixStream};
use std::sync::Arc;
use std::sync::atomic::{AtomicU64, AtomicUsize, Ordering};
use std::sync::mpsc::{Sender, sync_channel};
use std::thread;
use std::time::{Duration, Instant};

use crate::link::{Identity, Link, LinkError, LinkKey};
use crate::protocol::{ClientRequest, CoreMessage, ErrorCode, FrameDecoder, FrameError, encode, salvage_id};

use super::hub::{Frame, HubInput};

/// How long an incomplete frame may wait for the rest of its bytes.
pub const TRUNCATION_TIMEOUT: Duration = Duration::from_secs(1);
/// Frames queued for one connection's writer (about 10 s of 1 kHz telemetry).
const OUT_QUEUE: usize = 1024;
const READ_POLL: Duration = Duration::from_millis(100);
/// How long a client may take over the link's handshake.
pub const HANDSHAKE_TIMEOUT: Duration = Duration::from_secs(5);

/// What a core with a shared secret needs for its links.
pub struct LinkConfig {
    pub key: LinkKey,
    /// This core's own key.
    pub me: Identity,
}

static NEXT_ID: AtomicU64 = AtomicU64::new(1);
/// Writer threads still running (each ends once the hub drops its sender and its queue is written).
static OPEN_WRITERS: AtomicUsize = AtomicUsize::new(0);

/// Waits until every connection's writer has delivered its queue and ended, or `timeout` has passed
/// (a client that reads nothing must not hold up an exit). Called at shutdown, after the hub dropped
/// its senders.
pub fn wait_for_writers(timeout: Duration) {
    let deadline = Instant::now() + timeout;
    while OPEN_WRITERS.load(Ordering::Acquire) > 0 && Instant::now() < deadline {
        thread::sleep(Duration::from_millis(2));
    }
}

/// A stream the core can serve: Unix or TCP.
pub trait Stream: Read + Write + Send + 'static {
    fn split(&self) -> std::io::Result<Self>
    where
        Self: Sized;
    fn set_read_timeout(&self, timeout: Option<Duration>) -> std::io::Result<()>;
    /// Ends the stream's writing half: the peer reads everything sent, then end of stream.
    fn shutdown_write(&self);
}

impl Stream for UnixStream {
    fn split(&self) -> std::io::Result<Self> {
        self.try_clone()
    }
    fn set_read_timeout(&self, timeout: Option<Duration>) -> std::io::Result<()> {
        UnixStream::set_read_timeout(self, timeout)
    }
    fn shutdown_write(&self) {
        let _ = self.shutdown(Shutdown::Write);
    }
}

impl Stream for TcpStream {
    fn split(&self) -> std::io::Result<Self> {
        self.try_clone()
    }
    fn set_read_timeout(&self, timeout: Option<Duration>) -> std::io::Result<()> {
        let _ = self.set_nodelay(true);
        TcpStream::set_read_timeout(self, timeout)
    }
    fn shutdown_write(&self) {
        let _ = self.shutdown(Shutdown::Write);
    }
}

/// Accepts Unix connections for ever on a thread of its own.
pub fn accept_unix(listener: UnixListener, hub: Sender<HubInput>, link: Option<Arc<LinkConfig>>) {
    accept_on_thread("accept-unix", move || listener.accept().map(|(s, _)| s), hub, link);
}

/// Accepts TCP connections for ever on a thread of its own.
pub fn accept_tcp(listener: TcpListener, hub: Sender<HubInput>, link: Option<Arc<LinkConfig>>) {
    accept_on_thread("accept-tcp", move || listener.accept().map(|(s, _)| s), hub, link);
}

fn accept_on_thread<S: Stream>(
    name: &str,
    mut accept: impl FnMut() -> std::io::Result<S> + Send + 'static,
    hub: Sender<HubInput>,
    link: Option<Arc<LinkConfig>>,
) {
    thread::Builder::new()
        .name(name.into())
        .spawn(move || {
            loop {
                match accept() {
                    Ok(stream) => start_connection(stream, hub.clone(), link.clone()),
                    // Out of descriptors and the like: wait rather than spin.
                    Err(_) => thread::sleep(Duration::from_millis(10)),
                }
            }
        })
        .expect("spawning the accept thread");
}

fn start_connection<S: Stream>(stream: S, hub: Sender<HubInput>, link: Option<Arc<LinkConfig>>) {
    let id = NEXT_ID.fetch_add(1, Ordering::Relaxed);
    // The handshake happens on the connection's own thread: a slow client never holds up accepts.
    let _ = thread::Builder::new().name(format!("conn-{id}-read")).spawn(move || serve(id, stream, hub, link));
}

/// A connection's two ends: plain, or the link's once its handshake is done.
type Ends = (Option<[u8; 32]>, Box<dyn Read + Send>, Box<dyn Write + Send>);

/// The connection's ends after the link's handshake, if this core has a secret; None if the client
/// failed it (it was told why, when it spoke plain frames).
fn open_ends<S: Stream>(mut stream: S, writer: S, link: Option<&LinkConfig>) -> Option<Ends> {
    let Some(link) = link else {
        return Some((None, Box::new(stream), Box::new(writer)));
    };
    stream.set_read_timeout(Some(HANDSHAKE_TIMEOUT)).ok()?;
    match Link::respond(&mut stream, &link.key, &link.me) {
        Ok(linked) => {
            let peer = linked.peer;
            let (reader, writer) = linked.split(stream, writer);
            Some((Some(peer), Box::new(reader), Box::new(writer)))
        }
        Err(LinkError::PlainPeer) => {
            let refusal = CoreMessage::Error {
                code: ErrorCode::Unauthorized,
                message: "this core needs its shared secret (the file of --token-file), proved in the core link's \
                          handshake: connect with that secret"
                    .into(),
                field: None,
                id: None,
            };
            let mut writer = writer;
            let _ = writer.write_all(&encode(&refusal));
            writer.shutdown_write();
            None
        }
        Err(_) => None,
    }
}

fn serve<S: Stream>(id: u64, stream: S, hub: Sender<HubInput>, link: Option<Arc<LinkConfig>>) {
    let (Ok(writer), Ok(closer)) = (stream.split(), stream.split()) else {
        return;
    };
    let Some((peer, reader, mut writer)) = open_ends(stream, writer, link.as_deref()) else {
        return;
    };
    if closer.set_read_timeout(Some(READ_POLL)).is_err() {
        return;
    }
    let (out_tx, out_rx) = sync_channel::<Frame>(OUT_QUEUE);
    if hub.send(HubInput::Connected { id, out: out_tx, peer }).is_err() {
        return;
    }
    OPEN_WRITERS.fetch_add(1, Ordering::AcqRel);
    let spawned = thread::Builder::new().name(format!("conn-{id}-write")).spawn(move || {
        for frame in out_rx {
            if writer.write_all(&frame).is_err() {
                break;
            }
        }
        let _ = writer.flush();
        closer.shutdown_write();
        OPEN_WRITERS.fetch_sub(1, Ordering::AcqRel);
    });
    if spawned.is_err() {
        OPEN_WRITERS.fetch_sub(1, Ordering::AcqRel);
    }
    read_loop(id, reader, hub);
}

fn read_loop(id: u64, mut stream: Box<dyn Read + Send>, hub: Sender<HubInput>) {
    // Heartbeats come in here.
    super::clock::favour_heartbeat_thread();
    let mut decoder = FrameDecoder::new();
    let mut buf = vec![0u8; 64 * 1024];
    let mut incomplete_since: Option<Instant> = None;
    loop {
        match stream.read(&mut buf) {
            Ok(0) => break,
            Ok(n) => decoder.push(&buf[..n]),
            Err(e) if matches!(e.kind(), ErrorKind::WouldBlock | ErrorKind::TimedOut | ErrorKind::Interrupted) => {}
            Err(_) => break,
        }
        while let Some(frame) = decoder.next_frame() {
            let input = match frame {
                Ok(payload) => match serde_json::from_slice::<ClientRequest>(&payload) {
                    Ok(request) => HubInput::Message { id, request: Box::new(request) },
                    Err(e) => HubInput::BadFrame {
                        id,
                        code: ErrorCode::Malformed,
                        request: salvage_id(&payload),
                        message: FrameError::Malformed(e.to_string()).to_string(),
                    },
                },
                Err(e) => HubInput::BadFrame { id, code: e.code(), request: None, message: e.to_string() },
            };
            if hub.send(input).is_err() {
                return;
            }
        }
        if !decoder.mid_frame() {
            incomplete_since = None;
        } else if incomplete_since.get_or_insert_with(Instant::now).elapsed() >= TRUNCATION_TIMEOUT {
            let message = format!(
                "truncated frame: {} bytes held and {} still owed after {TRUNCATION_TIMEOUT:?}; dropped",
                decoder.pending(),
                decoder.skipping()
            );
            decoder.reset();
            incomplete_since = None;
            if hub.send(HubInput::BadFrame { id, code: ErrorCode::Truncated, request: None, message }).is_err() {
                return;
            }
        }
    }
    let _ = hub.send(HubInput::Disconnected { id });
}
