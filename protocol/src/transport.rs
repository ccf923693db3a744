//! The encrypted link (feature `tokio`): `Noise_NNpsk0_25519_ChaChaPoly_BLAKE2s` over any
//! `AsyncRead + AsyncWrite` (a `TcpStream`, or `tokio::io::duplex` in tests).
//!
//! Why Noise with a pre-shared key rather than TLS with pinned keys: the ring and the host are
//! paired once by copying one 32-byte secret, with no certificates, names or clocks to manage; the
//! `NNpsk0` pattern is two messages (one round trip), gives forward secrecy through fresh
//! ephemeral keys, and authenticates both ends by the PSK alone; `snow` is small, pure Rust and
//! fast on the ring's ARM board. TLS would add X.509 handling, a larger dependency and a
//! second secret format for the same guarantees.
//!
//! On the wire (details in `protocol/README.md`):
//!
//! ```text
//! initiator (host)                                   responder (ring)
//!   "LIMBRIG\x01"                        ->
//!   record(1, noise msg 1: e, psk; payload = hello)  ->
//!                                        <-  "LIMBRIG\x01"
//!                                        <-  record(1, noise msg 2: e, ee; payload = reply)
//!                                             or record(2, [1]) if msg 1 failed to authenticate
//!   transport: [u16 BE length | Noise transport message] ...  both ways
//! ```
//!
//! Handshake records are `type (u8) | length (u16 BE) | bytes`. The responder reads nothing but
//! the first Noise message until it has authenticated it; the initiator reads nothing but the
//! second. After the handshake each direction carries the framed message stream (see
//! [`crate::frame`]) cut into chunks of at most [`MAX_CHUNK`] bytes, each sealed as one Noise
//! transport message (at most 65535 bytes with its 16-byte tag), so a frame of any allowed size
//! crosses the 64 KiB Noise limit cleanly and the receiver never buffers more than one record
//! plus one frame.

use std::sync::Arc;
use std::time::Duration;

use tokio::io::{AsyncRead, AsyncReadExt, AsyncWrite, AsyncWriteExt, ReadHalf, WriteHalf};

use crate::control::{ErrorCode, ErrorMessage};
use crate::frame::FrameError;
use crate::handshake::{
    DeviceWelcome, HandshakeError, HandshakeReply, HostHello, decode_hello, decode_reply,
    encode_hello, encode_reply,
};
use crate::key::PairingKey;
use crate::message::{Message, MessageDecoder, MessageError, ReadError, encode_message};

/// The Noise protocol name.
pub const NOISE_PARAMS: &str = "Noise_NNpsk0_25519_ChaChaPoly_BLAKE2s";
/// Mixed into the handshake hash: both sides must agree on it.
pub const PROLOGUE: &[u8] = b"limbrig transport 1";
/// Sent first by both sides.
pub const PREAMBLE: [u8; 8] = *b"LIMBRIG\x01";
/// Largest Noise message, bytes.
pub const MAX_NOISE_MESSAGE: usize = 65535;
/// Authentication tag per transport message, bytes.
pub const TAG_LEN: usize = 16;
/// Largest plaintext chunk per transport message, bytes.
pub const MAX_CHUNK: usize = MAX_NOISE_MESSAGE - TAG_LEN;
/// Default time allowed for the whole handshake.
pub const HANDSHAKE_TIMEOUT: Duration = Duration::from_secs(10);

const RECORD_NOISE: u8 = 1;
const RECORD_REJECT: u8 = 2;
const REJECT_WRONG_KEY: u8 = 1;

/// Which end noticed a key mismatch.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum KeyMismatch {
    /// Our check of the peer's handshake message failed.
    DetectedHere,
    /// The peer told us our handshake message failed its check.
    ReportedByPeer,
}

/// Errors on the encrypted link.
#[derive(Debug, thiserror::Error)]
pub enum TransportError {
    /// Reading or writing the stream failed.
    #[error("connection I/O failed")]
    Io(#[from] std::io::Error),
    /// The peer does not hold our pairing key.
    #[error(
        "pairing key mismatch ({}): the ring and the host hold different pairing keys; make \
         a key with `limbrig pair --out FILE` and install the same file on both ends",
        match .0 { KeyMismatch::DetectedHere => "the peer's handshake failed our key check", KeyMismatch::ReportedByPeer => "the peer rejected our handshake" }
    )]
    WrongKey(KeyMismatch),
    /// The versions, identities or refusal in the handshake.
    #[error(transparent)]
    Handshake(#[from] HandshakeError),
    /// The peer is not a limbrig endpoint.
    #[error(
        "the peer is not a limbrig endpoint (it sent {} instead of the limbrig preamble); check \
         the address and port",
        peer_bytes(found)
    )]
    NotLimbrig {
        /// What it sent.
        found: [u8; 8],
    },
    /// The peer broke the handshake record format.
    #[error("malformed handshake record: {0}")]
    BadHandshakeRecord(String),
    /// The peer closed the connection during the handshake.
    #[error("the peer closed the connection during the handshake")]
    ClosedDuringHandshake,
    /// The handshake took too long.
    #[error(
        "the handshake did not finish within {0:?}; the peer is stalled or not a limbrig endpoint"
    )]
    HandshakeTimeout(Duration),
    /// A transport message failed authentication after the handshake.
    #[error("a message failed authentication: it was altered or corrupted in transit; reconnect")]
    Tampered,
    /// A transport record is shorter than its tag.
    #[error("transport record of {0} bytes is shorter than the 16-byte tag")]
    BadRecord(usize),
    /// The stream ended inside a transport record or a frame.
    #[error("the connection closed in the middle of a message: {0}")]
    Truncated(FrameError),
    /// The framing inside the encrypted stream broke (fatal).
    #[error(transparent)]
    Frame(FrameError),
    /// A frame held a bad or unknown message; the connection can go on.
    #[error(transparent)]
    Message(#[from] MessageError),
    /// An earlier send was cancelled half-way; the stream is unusable.
    #[error("an earlier send was interrupted mid-message; the connection must be dropped")]
    Broken,
    /// The Noise library reported an error.
    #[error("Noise protocol error")]
    Noise(#[from] snow::Error),
}

impl TransportError {
    /// Whether the connection can still be used after this error (only an unknown or bad
    /// message inside an intact frame).
    #[must_use]
    pub fn is_recoverable(&self) -> bool {
        matches!(self, TransportError::Message(_))
    }
}

impl From<ReadError> for TransportError {
    fn from(e: ReadError) -> Self {
        match e {
            ReadError::Frame(f) => TransportError::Frame(f),
            ReadError::Message(m) => TransportError::Message(m),
        }
    }
}

fn builder(key: &PairingKey) -> Result<snow::Builder<'_>, TransportError> {
    let params: snow::params::NoiseParams = NOISE_PARAMS.parse()?;
    Ok(snow::Builder::new(params)
        .psk(0, key.as_bytes())?
        .prologue(PROLOGUE)?)
}

async fn read_exact_hs<S: AsyncRead + Unpin>(
    s: &mut S,
    buf: &mut [u8],
) -> Result<(), TransportError> {
    match s.read_exact(buf).await {
        Ok(_) => Ok(()),
        Err(e) if e.kind() == std::io::ErrorKind::UnexpectedEof => {
            Err(TransportError::ClosedDuringHandshake)
        }
        Err(e) => Err(e.into()),
    }
}

async fn read_preamble<S: AsyncRead + Unpin>(s: &mut S) -> Result<(), TransportError> {
    let mut p = [0u8; 8];
    read_exact_hs(s, &mut p).await?;
    if p != PREAMBLE {
        return Err(TransportError::NotLimbrig { found: p });
    }
    Ok(())
}

/// Read one handshake record into `buf` (65535 bytes), returning its type and length.
async fn read_record<S: AsyncRead + Unpin>(
    s: &mut S,
    buf: &mut [u8],
) -> Result<(u8, usize), TransportError> {
    let mut h = [0u8; 3];
    read_exact_hs(s, &mut h).await?;
    let len = usize::from(u16::from_be_bytes([h[1], h[2]]));
    // len <= 65535 = buf.len(): bounded by the u16.
    read_exact_hs(s, &mut buf[..len]).await?;
    Ok((h[0], len))
}

fn record(kind: u8, bytes: &[u8]) -> Vec<u8> {
    let mut out = Vec::with_capacity(3 + bytes.len());
    out.push(kind);
    out.extend_from_slice(&(bytes.len() as u16).to_be_bytes());
    out.extend_from_slice(bytes);
    out
}

/// Connect as the host (Noise initiator) with the default timeout. Returns the connection and
/// the ring's identity.
///
/// # Errors
/// [`TransportError::WrongKey`], [`TransportError::Handshake`] (version mismatch naming both
/// versions, or the ring refused), [`TransportError::NotLimbrig`], I/O and timeouts.
pub async fn connect<S>(
    stream: S,
    key: &PairingKey,
    hello: &HostHello,
) -> Result<(Connection<S>, DeviceWelcome), TransportError>
where
    S: AsyncRead + AsyncWrite + Unpin,
{
    match tokio::time::timeout(HANDSHAKE_TIMEOUT, connect_inner(stream, key, hello)).await {
        Ok(r) => r,
        Err(_) => Err(TransportError::HandshakeTimeout(HANDSHAKE_TIMEOUT)),
    }
}

async fn connect_inner<S>(
    mut stream: S,
    key: &PairingKey,
    hello: &HostHello,
) -> Result<(Connection<S>, DeviceWelcome), TransportError>
where
    S: AsyncRead + AsyncWrite + Unpin,
{
    let mut hs = builder(key)?.build_initiator()?;
    let payload = encode_hello(hello)?;
    let mut msg = vec![0u8; MAX_NOISE_MESSAGE];
    let n = hs.write_message(&payload, &mut msg)?;
    let mut out = PREAMBLE.to_vec();
    out.extend_from_slice(&record(RECORD_NOISE, &msg[..n]));
    stream.write_all(&out).await?;
    stream.flush().await?;

    read_preamble(&mut stream).await?;
    let (kind, len) = read_record(&mut stream, &mut msg).await?;
    match kind {
        RECORD_NOISE => {}
        RECORD_REJECT if len == 1 && msg[0] == REJECT_WRONG_KEY => {
            return Err(TransportError::WrongKey(KeyMismatch::ReportedByPeer));
        }
        other => {
            return Err(TransportError::BadHandshakeRecord(format!(
                "record type {other} with {len} bytes where the second Noise message belongs"
            )));
        }
    }
    let mut reply = vec![0u8; MAX_NOISE_MESSAGE];
    let m = match hs.read_message(&msg[..len], &mut reply) {
        Ok(m) => m,
        Err(snow::Error::Decrypt) => {
            return Err(TransportError::WrongKey(KeyMismatch::DetectedHere));
        }
        Err(e) => return Err(e.into()),
    };
    let (peer_version, welcome) = decode_reply(&reply[..m])?;
    let noise = hs.into_stateless_transport_mode()?;
    Ok((Connection::new(stream, noise, peer_version), welcome))
}

/// Accept as the ring (Noise responder) with the default timeout, welcoming every host that
/// proves the key and speaks our major version.
///
/// # Errors
/// As [`accept_with`].
pub async fn accept<S>(
    stream: S,
    key: &PairingKey,
    welcome: &DeviceWelcome,
) -> Result<(Connection<S>, HostHello), TransportError>
where
    S: AsyncRead + AsyncWrite + Unpin,
{
    accept_with(stream, key, |_| HandshakeReply::Welcome(welcome.clone())).await
}

/// Accept as the ring, letting `decide` answer the authenticated host's hello (for example with
/// [`crate::handshake::busy_refusal`]).
///
/// # Errors
/// [`TransportError::WrongKey`] (the host was told, too), [`TransportError::Handshake`] with
/// `VersionMismatch` (the host was told our version) or `Refused` (when `decide` refused),
/// [`TransportError::NotLimbrig`], I/O and timeouts.
pub async fn accept_with<S, F>(
    stream: S,
    key: &PairingKey,
    decide: F,
) -> Result<(Connection<S>, HostHello), TransportError>
where
    S: AsyncRead + AsyncWrite + Unpin,
    F: FnOnce(&HostHello) -> HandshakeReply,
{
    match tokio::time::timeout(HANDSHAKE_TIMEOUT, accept_inner(stream, key, decide)).await {
        Ok(r) => r,
        Err(_) => Err(TransportError::HandshakeTimeout(HANDSHAKE_TIMEOUT)),
    }
}

async fn accept_inner<S, F>(
    mut stream: S,
    key: &PairingKey,
    decide: F,
) -> Result<(Connection<S>, HostHello), TransportError>
where
    S: AsyncRead + AsyncWrite + Unpin,
    F: FnOnce(&HostHello) -> HandshakeReply,
{
    let mut hs = builder(key)?.build_responder()?;
    read_preamble(&mut stream).await?;
    let mut msg = vec![0u8; MAX_NOISE_MESSAGE];
    let (kind, len) = read_record(&mut stream, &mut msg).await?;
    if kind != RECORD_NOISE {
        return Err(TransportError::BadHandshakeRecord(format!(
            "record type {kind} where the first Noise message belongs"
        )));
    }
    let mut payload = vec![0u8; MAX_NOISE_MESSAGE];
    let n = match hs.read_message(&msg[..len], &mut payload) {
        Ok(n) => n,
        Err(snow::Error::Decrypt) => {
            let mut out = PREAMBLE.to_vec();
            out.extend_from_slice(&record(RECORD_REJECT, &[REJECT_WRONG_KEY]));
            // Best effort: the error we return is the same whether the host hears it or not.
            let _ = stream.write_all(&out).await;
            let _ = stream.flush().await;
            return Err(TransportError::WrongKey(KeyMismatch::DetectedHere));
        }
        Err(e) => return Err(e.into()),
    };
    // The host proved the key; answer every outcome inside the (authenticated) second message.
    let (outcome, reply) = match decode_hello(&payload[..n]) {
        Ok((version, hello)) => {
            let reply = decide(&hello);
            match &reply {
                HandshakeReply::Welcome(_) => (Ok((version, hello)), reply),
                HandshakeReply::Refused(e) => (
                    Err(TransportError::Handshake(HandshakeError::Refused(
                        e.clone(),
                    ))),
                    reply,
                ),
                HandshakeReply::IncompatibleVersion => (
                    Err(TransportError::BadHandshakeRecord(
                        "the accept callback answered IncompatibleVersion to a compatible host"
                            .into(),
                    )),
                    reply,
                ),
            }
        }
        Err(e @ HandshakeError::VersionMismatch { .. }) => {
            (Err(e.into()), HandshakeReply::IncompatibleVersion)
        }
        Err(e) => {
            let refusal = HandshakeReply::Refused(ErrorMessage {
                code: ErrorCode::BAD_REQUEST,
                message: format!("the ring could not read the hello: {e}"),
                in_reply_to: None,
            });
            (Err(e.into()), refusal)
        }
    };
    let reply_bytes = encode_reply(&reply)?;
    let m = hs.write_message(&reply_bytes, &mut msg)?;
    let mut out = PREAMBLE.to_vec();
    out.extend_from_slice(&record(RECORD_NOISE, &msg[..m]));
    stream.write_all(&out).await?;
    stream.flush().await?;
    let (version, hello) = outcome?;
    let noise = hs.into_stateless_transport_mode()?;
    Ok((Connection::new(stream, noise, version), hello))
}

/// The receiving half of a connection.
#[derive(Debug)]
pub struct Receiver<R> {
    reader: R,
    noise: Arc<snow::StatelessTransportState>,
    nonce: u64,
    record: Box<[u8]>,
    filled: usize,
    plain: Vec<u8>,
    plain_pos: usize,
    decoder: MessageDecoder,
}

/// The sending half of a connection.
#[derive(Debug)]
pub struct Sender<W> {
    writer: W,
    noise: Arc<snow::StatelessTransportState>,
    nonce: u64,
    out: Vec<u8>,
    broken: bool,
}

/// An authenticated, encrypted message connection.
#[derive(Debug)]
pub struct Connection<S> {
    receiver: Receiver<ReadHalf<S>>,
    sender: Sender<WriteHalf<S>>,
    peer_version: crate::ProtocolVersion,
}

impl<S: AsyncRead + AsyncWrite> Connection<S> {
    fn new(
        stream: S,
        noise: snow::StatelessTransportState,
        peer_version: crate::ProtocolVersion,
    ) -> Self {
        let noise = Arc::new(noise);
        let (reader, writer) = tokio::io::split(stream);
        Self {
            receiver: Receiver {
                reader,
                noise: Arc::clone(&noise),
                nonce: 0,
                record: vec![0u8; 2 + MAX_NOISE_MESSAGE].into_boxed_slice(),
                filled: 0,
                plain: Vec::with_capacity(MAX_CHUNK),
                plain_pos: 0,
                decoder: MessageDecoder::new(),
            },
            sender: Sender {
                writer,
                noise,
                nonce: 0,
                out: Vec::new(),
                broken: false,
            },
            peer_version,
        }
    }

    /// The version the peer announced in the handshake.
    #[must_use]
    pub fn peer_version(&self) -> crate::ProtocolVersion {
        self.peer_version
    }

    /// Send one message.
    ///
    /// # Errors
    /// As [`Sender::send`].
    pub async fn send(&mut self, message: &Message) -> Result<(), TransportError> {
        self.sender.send(message).await
    }

    /// Send already framed bytes (see [`Sender::send_frame`]).
    ///
    /// # Errors
    /// As [`Sender::send_frame`].
    pub async fn send_frame(&mut self, frame: &[u8]) -> Result<(), TransportError> {
        self.sender.send_frame(frame).await
    }

    /// Receive one message: `Ok(None)` when the peer closed cleanly between messages.
    ///
    /// # Errors
    /// As [`Receiver::recv`].
    pub async fn recv(&mut self) -> Result<Option<Message>, TransportError> {
        self.receiver.recv().await
    }

    /// Split into halves that can be used from different tasks.
    #[must_use]
    pub fn into_split(self) -> (Receiver<ReadHalf<S>>, Sender<WriteHalf<S>>) {
        (self.receiver, self.sender)
    }
}

impl<W: AsyncWrite + Unpin> Sender<W> {
    /// Send one message: its frame is cut into chunks of at most [`MAX_CHUNK`] bytes, each sealed
    /// as one Noise transport message, all written at once. Not cancel-safe: if the future is
    /// dropped mid-write, later sends fail with [`TransportError::Broken`].
    ///
    /// # Errors
    /// [`TransportError::Message`] if the message cannot be encoded (too large), I/O errors,
    /// [`TransportError::Broken`].
    pub async fn send(&mut self, message: &Message) -> Result<(), TransportError> {
        if self.broken {
            return Err(TransportError::Broken);
        }
        let frame = encode_message(message)?;
        self.send_frame(&frame).await
    }

    /// Send bytes that are already framed (for example an acquisition kept encoded in the
    /// ring's spool), without decoding and re-encoding them. The bytes must be whole frames;
    /// the receiver checks them like any other.
    ///
    /// # Errors
    /// I/O errors, [`TransportError::Broken`].
    pub async fn send_frame(&mut self, frame: &[u8]) -> Result<(), TransportError> {
        if self.broken {
            return Err(TransportError::Broken);
        }
        let chunks = frame.len().div_ceil(MAX_CHUNK).max(1);
        self.out.clear();
        self.out.reserve(frame.len() + chunks * (2 + TAG_LEN));
        for chunk in frame.chunks(MAX_CHUNK) {
            let start = self.out.len();
            let sealed = chunk.len() + TAG_LEN;
            self.out.resize(start + 2 + sealed, 0);
            self.out[start..start + 2].copy_from_slice(&(sealed as u16).to_be_bytes());
            let n = self
                .noise
                .write_message(self.nonce, chunk, &mut self.out[start + 2..])?;
            debug_assert_eq!(n, sealed);
            self.nonce += 1;
        }
        self.broken = true;
        self.writer.write_all(&self.out).await?;
        self.writer.flush().await?;
        self.broken = false;
        Ok(())
    }

    /// Shut down the sending direction (the peer's `recv` then returns `Ok(None)`).
    ///
    /// # Errors
    /// I/O errors.
    pub async fn shutdown(&mut self) -> Result<(), TransportError> {
        self.writer.shutdown().await?;
        Ok(())
    }
}

impl<R: AsyncRead + Unpin> Receiver<R> {
    /// Receive one message: `Ok(None)` when the peer closed cleanly between messages. Cancel-safe
    /// (bytes read before a cancellation are kept for the next call), so it can sit in
    /// `tokio::select!`.
    ///
    /// # Errors
    /// [`TransportError::Message`] for an unknown or bad message in an intact frame (call again to
    /// go on); fatal: [`TransportError::Truncated`], [`TransportError::Tampered`],
    /// [`TransportError::Frame`], [`TransportError::BadRecord`], I/O errors.
    pub async fn recv(&mut self) -> Result<Option<Message>, TransportError> {
        loop {
            if self.plain_pos < self.plain.len() {
                let mut input = &self.plain[self.plain_pos..];
                let result = self.decoder.decode(&mut input);
                self.plain_pos = self.plain.len() - input.len();
                match result {
                    Ok(Some(m)) => return Ok(Some(m)),
                    Ok(None) => {}
                    Err(e) => return Err(e.into()),
                }
                continue;
            }
            // The record's 2-byte length first, then its body; each read keeps what it got in
            // `self`, so a cancelled call loses nothing.
            let need = if self.filled < 2 {
                2
            } else {
                let len = usize::from(u16::from_be_bytes([self.record[0], self.record[1]]));
                if len < TAG_LEN {
                    return Err(TransportError::BadRecord(len));
                }
                2 + len
            };
            if self.filled < need {
                let n = self
                    .reader
                    .read(&mut self.record[self.filled..need])
                    .await?;
                if n == 0 {
                    if self.filled == 0 {
                        return match self.decoder.finish() {
                            Ok(()) => Ok(None),
                            Err(e) => Err(TransportError::Truncated(e)),
                        };
                    }
                    return Err(TransportError::Truncated(FrameError::Truncated {
                        received: self.filled as u64,
                        expected: need as u64,
                    }));
                }
                self.filled += n;
                continue;
            }
            let len = need - 2;
            self.plain.resize(len - TAG_LEN, 0);
            match self
                .noise
                .read_message(self.nonce, &self.record[2..need], &mut self.plain)
            {
                Ok(n) => self.plain.truncate(n),
                Err(snow::Error::Decrypt) => return Err(TransportError::Tampered),
                Err(e) => return Err(e.into()),
            }
            self.nonce += 1;
            self.plain_pos = 0;
            self.filled = 0;
        }
    }
}

/// A non-limbrig peer's first bytes as a person reads them: text when they are text (an HTTP
/// or SSH server says who it is), hex otherwise.
fn peer_bytes(found: &[u8]) -> String {
    if found
        .iter()
        .all(|&b| b.is_ascii_graphic() || b == b' ' || b == b'\r' || b == b'\n')
    {
        format!("{:?}", String::from_utf8_lossy(found))
    } else {
        format!("the bytes {found:02x?}")
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_non_limbrig_peer_is_quoted_as_text_when_it_is_text() {
        let e = TransportError::NotLimbrig {
            found: *b"HTTP/1.1",
        };
        assert!(e.to_string().contains("it sent \"HTTP/1.1\""), "{e}");
        let e = TransportError::NotLimbrig {
            found: [0, 1, 2, 0xff, 4, 5, 6, 7],
        };
        assert!(e.to_string().contains("[00, 01, 02, ff"), "{e}");
    }
}
