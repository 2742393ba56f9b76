//! The one client of the core's protocol: connect over a Unix socket or TCP, say hello, send
//! commands, receive telemetry. Blocking std I/O with a reader thread that decodes frames into a
//! channel, so any caller (a test, the async server through a blocking task) can use it. Given the
//! core's shared secret, it first runs the link's handshake ([`crate::link`]) and then speaks in
//! encrypted records; the secret itself is never sent.

use std::io::{Read, Write};
use std::net::TcpStream;
use std::os::unix::net::UnixStream;
use std::sync::mpsc::{self, Receiver};
use std::thread;
use std::time::Duration;

use crate::link::{Identity, Link, LinkError, LinkKey};
use crate::protocol::{
    ClientMessage, CoreMessage, FrameDecoder, PROTOCOL_VERSION, RigDescription, Role, encode, encode_request,
};

/// Why a connection failed.
#[derive(Debug, thiserror::Error)]
pub enum ClientError {
    #[error("cannot connect to {endpoint}: {source}")]
    Connect { endpoint: String, source: std::io::Error },
    #[error("endpoint {0:?} is neither unix:PATH nor tcp://HOST:PORT")]
    Endpoint(String),
    #[error("connection lost: {0}")]
    Io(#[from] std::io::Error),
    #[error("the core did not say hello in time")]
    NoHello,
    #[error(
        "the core closed the connection before its hello: it refused the link's handshake (this shared secret is \
         not the core's), or it does not expect one (it has no --token-file)"
    )]
    LinkRefused,
    #[error(transparent)]
    Link(#[from] LinkError),
    #[error("the core refused the hello: {0}")]
    Refused(String),
    #[error("the core refused the E-STOP: {0}")]
    EstopRefused(String),
    #[error("the core did not acknowledge the E-STOP within {0:?}")]
    NoAck(Duration),
}

/// What an E-STOP sent straight to a core ([`estop`]) came to.
#[derive(Debug, Clone, serde::Serialize)]
pub struct EstopAck {
    pub rig: String,
    pub acknowledged: bool,
    /// From connecting to the core's acknowledgement, milliseconds.
    pub latency_ms: f64,
    /// Whether this client was an observer (another client, the server, controls the core; an
    /// observer may always E-STOP).
    pub observer: bool,
}

/// E-STOPs the core at `endpoint` directly, with no server in between, and waits up to `timeout`
/// for its acknowledgement: for the technician at the rig PC when the web side is unreachable
/// (`rt-core estop`, `muscle-lab estop`). The core trips on its next tick and stays latched.
pub fn estop(endpoint: &str, token: Option<&str>, timeout: Duration) -> Result<EstopAck, ClientError> {
    let began = std::time::Instant::now();
    let mut client = Client::connect_with_token(endpoint, "estop", token)?;
    client.send_request(1, &ClientMessage::Estop)?;
    let deadline = began + timeout;
    while let Some(left) = deadline.checked_duration_since(std::time::Instant::now()) {
        match client.recv_timeout(left.min(Duration::from_millis(50))) {
            Some(CoreMessage::Ack { id: Some(1), .. }) => {
                return Ok(EstopAck {
                    rig: client.rig.name.clone(),
                    acknowledged: true,
                    latency_ms: began.elapsed().as_secs_f64() * 1e3,
                    observer: client.role == Role::Observer,
                });
            }
            Some(CoreMessage::Error { id: Some(1), message, .. }) => return Err(ClientError::EstopRefused(message)),
            _ => {}
        }
    }
    Err(ClientError::NoAck(timeout))
}

/// An open connection to a core.
pub struct Client {
    writer: Box<dyn Write + Send>,
    incoming: Receiver<CoreMessage>,
    pub rig: RigDescription,
    pub role: Role,
}

impl Client {
    /// Connects to `unix:PATH` (or a bare path) or `tcp://HOST:PORT` and says hello as `name`.
    pub fn connect(endpoint: &str, name: &str) -> Result<Client, ClientError> {
        Client::connect_with_token(endpoint, name, None)
    }

    /// [`Client::connect`] to a core started with `serve --token-file`: the link's handshake
    /// proves `token` (with a key made for this connection, so the core sees an observer unless it
    /// has no `--controller-key`).
    pub fn connect_with_token(endpoint: &str, name: &str, token: Option<&str>) -> Result<Client, ClientError> {
        Client::connect_as(endpoint, name, token, None)
    }

    /// [`Client::connect_with_token`] as `identity` (the key a core's `--controller-key` names
    /// controls; none: a key made for this connection).
    pub fn connect_as(
        endpoint: &str,
        name: &str,
        token: Option<&str>,
        identity: Option<&Identity>,
    ) -> Result<Client, ClientError> {
        match Client::connect_once(endpoint, name, token, identity) {
            // A core with no secret on this machine (a developer's, a test's) speaks plain frames;
            // nothing secret was sent to it. Over a network the link is insisted on.
            Err(ClientError::Link(LinkError::PlainPeer)) if is_local(endpoint) => {
                Client::connect_once(endpoint, name, None, None)
            }
            other => other,
        }
    }

    fn connect_once(
        endpoint: &str,
        name: &str,
        token: Option<&str>,
        identity: Option<&Identity>,
    ) -> Result<Client, ClientError> {
        let connect_err = |source| ClientError::Connect { endpoint: endpoint.to_string(), source };
        if let Some(addr) = endpoint.strip_prefix("tcp://") {
            let stream = TcpStream::connect(addr).map_err(connect_err)?;
            let _ = stream.set_nodelay(true);
            let reader = stream.try_clone()?;
            let timeouts = stream.try_clone()?;
            let set = move |t| timeouts.set_read_timeout(t);
            Client::open(stream, reader, set, name, token, identity)
        } else {
            let path = endpoint.strip_prefix("unix:").unwrap_or(endpoint);
            if path.is_empty() || path.contains("://") {
                return Err(ClientError::Endpoint(endpoint.to_string()));
            }
            let stream = UnixStream::connect(path).map_err(connect_err)?;
            let reader = stream.try_clone()?;
            let timeouts = stream.try_clone()?;
            let set = move |t| timeouts.set_read_timeout(t);
            Client::open(stream, reader, set, name, token, identity)
        }
    }

    /// The link's handshake when there is a secret, then the hello.
    fn open<S: Read + Write + Send + 'static>(
        mut stream: S,
        reader: S,
        set_read_timeout: impl Fn(Option<Duration>) -> std::io::Result<()>,
        name: &str,
        token: Option<&str>,
        identity: Option<&Identity>,
    ) -> Result<Client, ClientError> {
        let Some(token) = token else {
            return Client::handshake(Box::new(stream), Box::new(reader), name);
        };
        let fresh;
        let me = match identity {
            Some(me) => me,
            None => {
                fresh = Identity::generate()?;
                &fresh
            }
        };
        set_read_timeout(Some(Duration::from_secs(5)))?;
        let link = match Link::initiate(&mut stream, &LinkKey::from_secret(token), me) {
            Ok(link) => link,
            Err(LinkError::Io(e)) if e.kind() == std::io::ErrorKind::UnexpectedEof => {
                return Err(ClientError::LinkRefused);
            }
            Err(e) => return Err(e.into()),
        };
        set_read_timeout(None)?;
        let (reader, writer) = link.split(reader, stream);
        Client::handshake(Box::new(writer), Box::new(reader), name)
    }

    fn handshake(
        mut writer: Box<dyn Write + Send>,
        mut reader: Box<dyn Read + Send>,
        name: &str,
    ) -> Result<Client, ClientError> {
        let (tx, rx) = mpsc::channel();
        thread::Builder::new().name("rt-client-read".into()).spawn(move || {
            let mut decoder = FrameDecoder::new();
            let mut buf = vec![0u8; 64 * 1024];
            while let Ok(n) = reader.read(&mut buf) {
                if n == 0 {
                    break;
                }
                decoder.push(&buf[..n]);
                while let Some(frame) = decoder.next_message::<CoreMessage>() {
                    let message = frame.unwrap_or_else(|e| CoreMessage::Error {
                        code: e.code(),
                        message: format!("from the core: {e}"),
                        field: None,
                        id: None,
                    });
                    if tx.send(message).is_err() {
                        return;
                    }
                }
            }
        })?;
        // The secret is proved by the link, never sent: no token in the hello.
        let hello = ClientMessage::Hello { protocol: PROTOCOL_VERSION, client: Some(name.to_string()), token: None };
        writer.write_all(&encode(&hello))?;
        loop {
            match rx.recv_timeout(Duration::from_secs(5)) {
                Ok(CoreMessage::Hello { rig, role, .. }) => {
                    return Ok(Client { writer, incoming: rx, rig, role });
                }
                Ok(CoreMessage::Error { message, .. }) => return Err(ClientError::Refused(message)),
                Ok(_) => continue,
                Err(mpsc::RecvTimeoutError::Disconnected) => return Err(ClientError::LinkRefused),
                Err(mpsc::RecvTimeoutError::Timeout) => return Err(ClientError::NoHello),
            }
        }
    }

    /// Sends one message (a request without an id).
    pub fn send(&mut self, message: &ClientMessage) -> Result<(), ClientError> {
        self.send_raw(&encode(message))
    }

    /// Sends one message as request `id`: the core's `ack` or `error` for it carries the same id.
    pub fn send_request(&mut self, id: u64, message: &ClientMessage) -> Result<(), ClientError> {
        self.send_raw(&encode_request(Some(id), message))
    }

    /// Sends raw bytes (for tests of the core's handling of bad frames).
    pub fn send_raw(&mut self, bytes: &[u8]) -> Result<(), ClientError> {
        self.writer.write_all(bytes)?;
        self.writer.flush()?;
        Ok(())
    }

    /// The next message, waiting at most `timeout`; None on timeout or when the core has gone.
    pub fn recv_timeout(&self, timeout: Duration) -> Option<CoreMessage> {
        self.incoming.recv_timeout(timeout).ok()
    }

    /// The next message within `timeout` (`Ok(None)` if none came), or `Err` once the core has closed
    /// the connection.
    pub fn poll(&self, timeout: Duration) -> Result<Option<CoreMessage>, Disconnected> {
        match self.incoming.recv_timeout(timeout) {
            Ok(m) => Ok(Some(m)),
            Err(mpsc::RecvTimeoutError::Timeout) => Ok(None),
            Err(mpsc::RecvTimeoutError::Disconnected) => Err(Disconnected),
        }
    }
}

/// A Unix socket, or TCP to a loopback address.
fn is_local(endpoint: &str) -> bool {
    use std::net::ToSocketAddrs;
    match endpoint.strip_prefix("tcp://") {
        Some(addr) => addr.to_socket_addrs().is_ok_and(|mut all| all.all(|a| a.ip().is_loopback())),
        None => true,
    }
}

/// The core closed the connection.
#[derive(Debug, Clone, Copy, PartialEq, Eq, thiserror::Error)]
#[error("the core closed the connection")]
pub struct Disconnected;
