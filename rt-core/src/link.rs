//! The core link's security, for a core started with a shared secret (`serve --token-file`): a
//! Noise handshake, `Noise_XXpsk3_25519_ChaChaPoly_BLAKE2s` through the `snow` crate, with a key
//! derived from the secret as its pre-shared key, and then every byte of the frame stream in
//! encrypted, authenticated records. The secret never crosses the wire: a peer proves it holds it by
//! completing the handshake, and a record altered, replayed or reordered ends the connection.
//!
//! Each side also has a static X25519 key ([`Identity`]), sent encrypted in the handshake. The core
//! learns the client's, and grants `control` only to the controller's key (`serve
//! --controller-key`): a client that holds the secret but not the controller's private key is at
//! most an observer.
//!
//! A record is a 2-byte big-endian length and that many bytes of Noise message (≤ 65,535: 16 of
//! them the tag). Handshake messages travel the same way. A plain frame (whose first two bytes,
//! the high half of its 4-byte length, are zero) is recognised, so a client that does not speak
//! the handshake is told why instead of being cut off.

use std::io::{self, Read, Write};
use std::sync::Arc;

use sha2::Digest;
use snow::StatelessTransportState;

/// The Noise protocol the link speaks.
pub const NOISE_PARAMS: &str = "Noise_XXpsk3_25519_ChaChaPoly_BLAKE2s";
/// Binds the handshake to this protocol: a peer speaking another one fails it.
const PROLOGUE: &[u8] = b"muscle-lab core link v1";
/// Largest Noise message.
const MAX_RECORD: usize = 65_535;
/// Plaintext bytes per record (the rest is the authentication tag).
const MAX_PLAIN: usize = MAX_RECORD - 16;

/// Why a link could not be made.
#[derive(Debug, thiserror::Error)]
pub enum LinkError {
    #[error(
        "the core link's handshake failed: {0} (the two sides' shared secrets differ, or the peer does not \
         speak the link's protocol)"
    )]
    Handshake(String),
    #[error("the peer sent a plain frame where the link's handshake was due (it does not have the shared secret)")]
    PlainPeer,
    #[error("not a core link key: {0}")]
    BadKey(String),
    #[error(transparent)]
    Io(#[from] io::Error),
}

impl From<snow::Error> for LinkError {
    fn from(e: snow::Error) -> LinkError {
        LinkError::Handshake(e.to_string())
    }
}

fn params() -> snow::params::NoiseParams {
    NOISE_PARAMS.parse().expect("a valid Noise protocol name")
}

/// The pre-shared key both ends derive from the core's shared secret (SHA-256 of a label and the
/// secret; the secret's own bytes are never used as a key, nor sent).
#[derive(Clone)]
pub struct LinkKey([u8; 32]);

impl LinkKey {
    pub fn from_secret(secret: &str) -> LinkKey {
        let mut hash = sha2::Sha256::new();
        hash.update(b"muscle-lab core link psk v1\0");
        hash.update(secret.trim().as_bytes());
        LinkKey(hash.finalize().into())
    }
}

impl std::fmt::Debug for LinkKey {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str("LinkKey(..)")
    }
}

/// A static X25519 key pair: who a side is on the link.
#[derive(Clone)]
pub struct Identity {
    private: Vec<u8>,
    public: [u8; 32],
}

impl std::fmt::Debug for Identity {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(f, "Identity({})", self.public_hex())
    }
}

impl Identity {
    /// A fresh key pair from the OS's random source.
    pub fn generate() -> Result<Identity, LinkError> {
        let pair = snow::Builder::new(params()).generate_keypair()?;
        let public = pair.public.try_into().map_err(|_| LinkError::BadKey("a public key of 32 bytes".into()))?;
        Ok(Identity { private: pair.private, public })
    }

    /// The text of a key file: the private key's hex, then the public key's, one per line.
    pub fn to_file_text(&self) -> String {
        format!("{}\n{}\n", hex::encode(&self.private), self.public_hex())
    }

    /// Reads [`Identity::to_file_text`]'s form.
    pub fn from_file_text(text: &str) -> Result<Identity, LinkError> {
        let mut lines = text.lines().map(str::trim).filter(|l| !l.is_empty());
        let (Some(private), Some(public)) = (lines.next(), lines.next()) else {
            return Err(LinkError::BadKey("two lines, the private and the public key in hex".into()));
        };
        let private = hex::decode(private).map_err(|e| LinkError::BadKey(format!("the private key: {e}")))?;
        if private.len() != 32 {
            return Err(LinkError::BadKey("the private key is not 32 bytes".into()));
        }
        Ok(Identity { private, public: public_key_from_hex(public)? })
    }

    pub fn public(&self) -> [u8; 32] {
        self.public
    }

    pub fn public_hex(&self) -> String {
        hex::encode(self.public)
    }
}

/// A public key given as 64 hex digits (`--controller-key`).
pub fn public_key_from_hex(text: &str) -> Result<[u8; 32], LinkError> {
    let bytes = hex::decode(text.trim()).map_err(|e| LinkError::BadKey(format!("the public key: {e}")))?;
    bytes.try_into().map_err(|_| LinkError::BadKey("a public key is 32 bytes (64 hex digits)".into()))
}

/// A link after its handshake: the two directions' cipher states and the peer's static key.
pub struct Link {
    state: Arc<StatelessTransportState>,
    pub peer: [u8; 32],
}

impl std::fmt::Debug for Link {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(f, "Link(peer {})", hex::encode(self.peer))
    }
}

impl Link {
    /// The client's side of the handshake over `stream` (which then carries the link's records).
    pub fn initiate<S: Read + Write>(stream: &mut S, key: &LinkKey, me: &Identity) -> Result<Link, LinkError> {
        let mut handshake = snow::Builder::new(params())
            .prologue(PROLOGUE)?
            .local_private_key(&me.private)?
            .psk(3, &key.0)?
            .build_initiator()?;
        let mut buf = vec![0u8; MAX_RECORD];
        let n = handshake.write_message(&[], &mut buf)?; // → e
        write_record(stream, &buf[..n])?;
        let message = read_record(stream)?; // ← e, ee, s, es
        handshake.read_message(&message, &mut buf)?;
        let n = handshake.write_message(&[], &mut buf)?; // → s, se, psk
        write_record(stream, &buf[..n])?;
        Link::finish(handshake)
    }

    /// The core's side of the handshake over `stream`.
    pub fn respond<S: Read + Write>(stream: &mut S, key: &LinkKey, me: &Identity) -> Result<Link, LinkError> {
        let mut handshake = snow::Builder::new(params())
            .prologue(PROLOGUE)?
            .local_private_key(&me.private)?
            .psk(3, &key.0)?
            .build_responder()?;
        let mut buf = vec![0u8; MAX_RECORD];
        let message = read_record(stream)?;
        handshake.read_message(&message, &mut buf)?;
        let n = handshake.write_message(&[], &mut buf)?;
        write_record(stream, &buf[..n])?;
        let message = read_record(stream)?;
        handshake.read_message(&message, &mut buf)?;
        Link::finish(handshake)
    }

    fn finish(handshake: snow::HandshakeState) -> Result<Link, LinkError> {
        let peer = handshake.get_remote_static().unwrap_or_default();
        let peer: [u8; 32] = peer.try_into().map_err(|_| LinkError::Handshake("no static key from the peer".into()))?;
        Ok(Link { state: Arc::new(handshake.into_stateless_transport_mode()?), peer })
    }

    /// The link's two halves over a stream's two handles.
    pub fn split<R: Read, W: Write>(self, reader: R, writer: W) -> (LinkReader<R>, LinkWriter<W>) {
        let reader = LinkReader {
            inner: reader,
            state: self.state.clone(),
            nonce: 0,
            raw: Vec::new(),
            plain: vec![0; MAX_RECORD],
            plain_at: 0,
            plain_end: 0,
        };
        let writer = LinkWriter { inner: writer, state: self.state, nonce: 0, record: vec![0; MAX_RECORD + 2] };
        (reader, writer)
    }
}

fn write_record<W: Write>(stream: &mut W, message: &[u8]) -> io::Result<()> {
    let mut record = Vec::with_capacity(message.len() + 2);
    record.extend_from_slice(&(message.len() as u16).to_be_bytes());
    record.extend_from_slice(message);
    stream.write_all(&record)?;
    stream.flush()
}

fn read_record<R: Read>(stream: &mut R) -> Result<Vec<u8>, LinkError> {
    let mut length = [0u8; 2];
    stream.read_exact(&mut length)?;
    let length = u16::from_be_bytes(length) as usize;
    if length == 0 {
        return Err(LinkError::PlainPeer);
    }
    let mut message = vec![0u8; length];
    stream.read_exact(&mut message)?;
    Ok(message)
}

/// The reading half: records in, plaintext out. Keeps a record that arrives in pieces across read
/// timeouts until it is whole.
pub struct LinkReader<R> {
    inner: R,
    state: Arc<StatelessTransportState>,
    nonce: u64,
    raw: Vec<u8>,
    plain: Vec<u8>,
    plain_at: usize,
    plain_end: usize,
}

impl<R: Read> Read for LinkReader<R> {
    fn read(&mut self, out: &mut [u8]) -> io::Result<usize> {
        loop {
            if self.plain_at < self.plain_end {
                let n = out.len().min(self.plain_end - self.plain_at);
                out[..n].copy_from_slice(&self.plain[self.plain_at..self.plain_at + n]);
                self.plain_at += n;
                return Ok(n);
            }
            if self.raw.len() >= 2 {
                let length = u16::from_be_bytes([self.raw[0], self.raw[1]]) as usize;
                if self.raw.len() >= 2 + length {
                    let n = self
                        .state
                        .read_message(self.nonce, &self.raw[2..2 + length], &mut self.plain)
                        .map_err(|e| io::Error::new(io::ErrorKind::InvalidData, format!("core link record: {e}")))?;
                    self.nonce += 1;
                    self.raw.drain(..2 + length);
                    (self.plain_at, self.plain_end) = (0, n);
                    continue;
                }
            }
            let mut chunk = [0u8; 16 * 1024];
            let n = self.inner.read(&mut chunk)?;
            if n == 0 {
                return Ok(0);
            }
            self.raw.extend_from_slice(&chunk[..n]);
        }
    }
}

/// The writing half: plaintext in, one record per at most [`MAX_PLAIN`] bytes out.
pub struct LinkWriter<W> {
    inner: W,
    state: Arc<StatelessTransportState>,
    nonce: u64,
    record: Vec<u8>,
}

impl<W: Write> Write for LinkWriter<W> {
    fn write(&mut self, data: &[u8]) -> io::Result<usize> {
        let take = data.len().min(MAX_PLAIN);
        let n = self
            .state
            .write_message(self.nonce, &data[..take], &mut self.record[2..])
            .map_err(|e| io::Error::other(format!("core link record: {e}")))?;
        self.nonce += 1;
        self.record[..2].copy_from_slice(&(n as u16).to_be_bytes());
        self.inner.write_all(&self.record[..2 + n])?;
        Ok(take)
    }

    fn flush(&mut self) -> io::Result<()> {
        self.inner.flush()
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use std::os::unix::net::UnixStream;

    fn linked(client_secret: &str, core_secret: &str) -> (Result<Link, LinkError>, Result<Link, LinkError>) {
        let (mut a, mut b) = UnixStream::pair().unwrap();
        let (client, core) = (Identity::generate().unwrap(), Identity::generate().unwrap());
        let core_key = LinkKey::from_secret(core_secret);
        let responder = std::thread::spawn(move || Link::respond(&mut b, &core_key, &core));
        let initiated = Link::initiate(&mut a, &LinkKey::from_secret(client_secret), &client);
        (initiated, responder.join().unwrap())
    }

    #[test]
    fn both_sides_with_the_secret_link_and_learn_each_others_key() {
        let (mut a, mut b) = UnixStream::pair().unwrap();
        let (client, core) = (Identity::generate().unwrap(), Identity::generate().unwrap());
        let key = LinkKey::from_secret("s3cret-s3cret-s3cret-s3cret-s3cr");
        let (core_id, key2) = (core.clone(), key.clone());
        let b2 = b.try_clone().unwrap();
        let responder = std::thread::spawn(move || {
            let link = Link::respond(&mut b, &key2, &core_id).unwrap();
            let peer = link.peer;
            let (mut reader, _writer) = link.split(b2.try_clone().unwrap(), b2);
            let mut got = vec![0u8; 200_000];
            reader.read_exact(&mut got).unwrap();
            (peer, got)
        });
        let link = Link::initiate(&mut a, &key, &client).unwrap();
        assert_eq!(link.peer, core.public());
        let (_reader, mut writer) = link.split(a.try_clone().unwrap(), a);
        // More than one record's worth, so it is split and joined again.
        let sent: Vec<u8> = (0..200_000u32).map(|i| (i % 251) as u8).collect();
        writer.write_all(&sent).unwrap();
        let (peer, got) = responder.join().unwrap();
        assert_eq!(peer, client.public());
        assert_eq!(got, sent);
    }

    #[test]
    fn another_secret_fails_the_handshake_on_the_core_side() {
        let (_client, core) = linked("the-one-secret-the-one-secret-xx", "another-secret-another-secret-xx");
        assert!(matches!(core, Err(LinkError::Handshake(_))), "{core:?}");
    }

    #[test]
    fn an_identity_survives_its_file() {
        let me = Identity::generate().unwrap();
        let back = Identity::from_file_text(&me.to_file_text()).unwrap();
        assert_eq!((back.public(), &back.private), (me.public(), &me.private));
        assert!(Identity::from_file_text("nothing").is_err());
        assert!(public_key_from_hex("abcd").is_err());
    }
}
