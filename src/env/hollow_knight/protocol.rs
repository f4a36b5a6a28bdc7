//! The wire protocol between the trainer ([`super::HollowKnightEnv`], the TCP client) and the
//! game-side bridge (the TCP server on the Windows machine), version [`PROTOCOL_VERSION`].
//! `docs/hollow-knight-protocol.md` is the same description with examples; keep them together.
//!
//! # Framing
//!
//! Every message is one frame:
//!
//! ```text
//! u32 LE  N            payload length, 5 <= N <= MAX_MESSAGE_BYTES (32 MiB)
//! payload (N bytes):
//!   u8      tag        message kind (table below)
//!   u32 LE  H          header length, H <= N - 5
//!   H bytes header     UTF-8 JSON object, the message's fields
//!   N-5-H   blob       binary data; only an Observation carries one (its frame), otherwise empty
//! ```
//!
//! A receiver checks `N` against the maximum before it allocates anything, and rejects a frame
//! whose header length overruns the payload, whose header is not valid JSON for its tag, whose
//! tag is unknown, or whose blob is present where none belongs or has the wrong size. Each is a
//! [`ProtocolError`] value; [`decode`] and [`read_message`] never panic on any input. Unknown
//! header fields are ignored (so fields can be added without a version change); a change that
//! is not additive gets a new version.
//!
//! | tag | message       | sent by | header fields |
//! |-----|---------------|---------|---------------|
//! | 1   | `Hello`       | trainer | `version`, `token`, `client` |
//! | 2   | `Welcome`     | bridge  | `version`, `server`, `game`: {`fps`, `width`, `height`, `encoding`, `keys`, `boss`} |
//! | 3   | `Error`       | both    | `code`, `message` |
//! | 4   | `Reset`       | trainer | (none) |
//! | 5   | `Step`        | trainer | `keys` (bitmask, bit `i` = `game.keys[i]` held) |
//! | 6   | `Observation` | bridge  | `frame_index`, `width`, `height`, `encoding`, `events`, `hp`, `terminated`, `truncated`, `win`; blob = the frame |
//! | 7   | `Heartbeat`   | both    | (none) |
//! | 8   | `Bye`         | both    | `reason` (optional) |
//!
//! # Conversation
//!
//! 1. The trainer connects and sends `Hello{version, token, client}`.
//! 2. The bridge answers `Welcome{version, server, game}`, or, for a different version, a token
//!    that does not match, or any other first message, `Error{code, message}` and closes. The
//!    trainer checks the Welcome's version too and answers a mismatch with `Error` before it
//!    closes. A refusal is reported on both sides with the reason.
//! 3. `Reset{}` → `Observation` (the first frame of a fight; the bridge releases every key,
//!    walks into the fight and waits for it to start). `Step{keys}` → `Observation` (the bridge
//!    changes only the keys whose state differs, waits for the next tick at `game.fps`, and
//!    returns the frame and the events logged since the previous step). Exactly one
//!    `Observation` answers each `Reset` and `Step`.
//! 4. `Heartbeat{}` may be sent by either side between messages; the receiver ignores it (a
//!    bridge sends them during a long reset so the trainer knows it is alive).
//! 5. `Bye{reason}` says the sender is about to close. A closed connection without `Bye` is a
//!    drop: the bridge releases every key; the trainer truncates the episode and reconnects.
//!
//! `Error.code` is one of `version_mismatch`, `bad_token`, `bad_request`, `not_ready`,
//! `internal` (an unknown code reads as `other`). Frames are `rgb8` (`width*height*3` bytes,
//! row-major, top row first) or `png` (an 8-bit PNG of exactly `width x height`).

use super::events::Event;
use crate::env::frame::Frame;
use serde::{Deserialize, Serialize};
use std::io::{ErrorKind, Read, Write};
use std::net::TcpStream;
use std::time::{Duration, Instant};

/// The protocol version this build speaks; both sides must use the same one.
pub const PROTOCOL_VERSION: u32 = 1;
/// The largest payload accepted or sent (a 4K RGB frame fits).
pub const MAX_MESSAGE_BYTES: u32 = 32 * 1024 * 1024;
/// Tag byte plus header length.
const MIN_PAYLOAD: u32 = 5;
/// Largest frame side accepted, in pixels.
pub const MAX_FRAME_SIDE: u32 = 16_384;
/// Largest frame accepted as decoded RGB bytes (a 4K frame is 25 MB): a PNG's few hundred
/// kilobytes can declare a frame of gigabytes, so the size is checked before decoding.
pub const MAX_FRAME_BYTES: u64 = 64 << 20;
/// Most keys a key map may name (a step's bitmask is a `u32`).
pub const MAX_KEYS: usize = 32;
const PNG_SIGNATURE: [u8; 8] = [0x89, b'P', b'N', b'G', b'\r', b'\n', 0x1a, b'\n'];

/// How a frame's bytes are laid out.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum FrameEncoding {
    /// `width * height * 3` bytes, RGB, row-major from the top row.
    Rgb8,
    /// A PNG file (8-bit; grey, RGB or with alpha, which is dropped).
    Png,
}

impl std::fmt::Display for FrameEncoding {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(match self {
            FrameEncoding::Rgb8 => "rgb8",
            FrameEncoding::Png => "png",
        })
    }
}

/// `Hello`: the trainer's first message.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Hello {
    pub version: u32,
    /// The shared secret; empty when none is configured.
    pub token: String,
    /// Who is connecting, for the bridge's log (`octorm 0.1.0`).
    pub client: String,
}

/// The game the bridge drives.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct GameConfig {
    /// Agent steps per second the bridge paces itself to (the paper: 9).
    pub fps: f64,
    /// Frame size in pixels (the reference: 1275x711, the window's client area).
    pub width: u32,
    pub height: u32,
    /// How frames are sent.
    pub encoding: FrameEncoding,
    /// The key held while bit `i` of a step's mask is set (`W A S D J K L I`).
    pub keys: Vec<String>,
    /// The boss being fought (`Mawlek`, `HornetProtector`, ...).
    pub boss: String,
}

/// `Welcome`: the bridge accepts the connection.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Welcome {
    pub version: u32,
    /// Who is answering (`octorm-hk-bridge 0.1.0`).
    #[serde(default)]
    pub server: String,
    pub game: GameConfig,
}

/// Why a peer was refused or a request failed.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum ErrorCode {
    VersionMismatch,
    BadToken,
    BadRequest,
    /// The game is not in a state to do what was asked (no fight to step, no hub to reset in).
    NotReady,
    Internal,
    /// A code this build does not know.
    #[serde(other)]
    Other,
}

impl std::fmt::Display for ErrorCode {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(match self {
            ErrorCode::VersionMismatch => "version_mismatch",
            ErrorCode::BadToken => "bad_token",
            ErrorCode::BadRequest => "bad_request",
            ErrorCode::NotReady => "not_ready",
            ErrorCode::Internal => "internal",
            ErrorCode::Other => "other",
        })
    }
}

/// `Error`: a refusal or failure, with a message for people.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct ErrorMessage {
    pub code: ErrorCode,
    pub message: String,
}

/// `Reset`: start a fight.
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
pub struct Reset {}

/// `Step`: hold exactly the keys whose bits are set until the next step.
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
pub struct Step {
    pub keys: u32,
}

/// `Observation`: the frame after a reset or step and what happened since the last one.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Observation {
    /// Frames sent on this connection so far (0 for the first).
    pub frame_index: u64,
    pub width: u32,
    pub height: u32,
    pub encoding: FrameEncoding,
    /// The mod's events logged since the previous observation, in log order.
    #[serde(default)]
    pub events: Vec<Event>,
    /// The player's masks as the bridge last saw them.
    pub hp: i64,
    /// The bridge saw the fight end (the scene went back to the hub).
    #[serde(default)]
    pub terminated: bool,
    /// The bridge cut the episode (watchdog, the game left the fight some other way).
    #[serde(default)]
    pub truncated: bool,
    /// The fight ended with the player alive.
    #[serde(default)]
    pub win: bool,
    /// The frame (the blob), encoded as `encoding` says.
    #[serde(skip)]
    pub frame: Vec<u8>,
}

/// `Heartbeat`: nothing happened, the sender is alive.
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
pub struct Heartbeat {}

/// `Bye`: the sender is closing the connection.
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
pub struct Bye {
    #[serde(default)]
    pub reason: String,
}

/// One protocol message.
#[derive(Debug, Clone, PartialEq)]
pub enum Message {
    Hello(Hello),
    Welcome(Welcome),
    Error(ErrorMessage),
    Reset(Reset),
    Step(Step),
    Observation(Observation),
    Heartbeat(Heartbeat),
    Bye(Bye),
}

impl Message {
    /// The message's tag byte.
    pub fn tag(&self) -> u8 {
        match self {
            Message::Hello(_) => 1,
            Message::Welcome(_) => 2,
            Message::Error(_) => 3,
            Message::Reset(_) => 4,
            Message::Step(_) => 5,
            Message::Observation(_) => 6,
            Message::Heartbeat(_) => 7,
            Message::Bye(_) => 8,
        }
    }

    /// The message's name, for errors and logs.
    pub fn kind(&self) -> &'static str {
        tag_name(self.tag()).unwrap_or("?")
    }
}

fn tag_name(tag: u8) -> Option<&'static str> {
    Some(match tag {
        1 => "Hello",
        2 => "Welcome",
        3 => "Error",
        4 => "Reset",
        5 => "Step",
        6 => "Observation",
        7 => "Heartbeat",
        8 => "Bye",
        _ => return None,
    })
}

/// Everything that can go wrong reading, writing or negotiating; a value, never a panic.
#[derive(Debug, thiserror::Error)]
pub enum ProtocolError {
    #[error("the connection was closed")]
    Closed,
    /// The I/O error is part of the message, not a separate cause, so a reconnection note
    /// or the last error of [`super::HollowKnightError::Unreachable`] carries it.
    #[error("i/o error on the connection: {0}")]
    Io(std::io::Error),
    #[error("message of {len} bytes is over the limit of {max} bytes")]
    Oversized { len: u64, max: u32 },
    #[error(
        "message of {len} bytes is shorter than the {MIN_PAYLOAD}-byte minimum (tag and header length)"
    )]
    TooShort { len: u32 },
    #[error("message truncated: expected {expected} bytes, got {got}")]
    Truncated { expected: u64, got: u64 },
    #[error("header length {header} overruns the {available} bytes of the message after it")]
    HeaderOverrun { header: u32, available: u32 },
    #[error("unknown message tag {0}")]
    UnknownTag(u8),
    #[error("malformed {kind} header: {detail}")]
    MalformedHeader { kind: &'static str, detail: String },
    #[error("{kind} carries a {len}-byte blob, but only an Observation carries one")]
    UnexpectedBlob { kind: &'static str, len: usize },
    #[error("bad frame: {detail}")]
    BadBlob { detail: String },
    #[error("invalid {kind}: {detail}")]
    Invalid { kind: &'static str, detail: String },
    #[error("the peer reported an error ({code}): {message}")]
    Peer { code: ErrorCode, message: String },
    #[error("refused the peer ({code}): {message}")]
    Refused { code: ErrorCode, message: String },
    #[error("unexpected {got} message while waiting for {expected}")]
    Unexpected {
        got: &'static str,
        expected: &'static str,
    },
}

impl From<std::io::Error> for ProtocolError {
    fn from(e: std::io::Error) -> Self {
        ProtocolError::Io(e)
    }
}

impl ProtocolError {
    /// A refusal of the version or the token, by either side: trying again with the same
    /// settings cannot succeed.
    pub fn is_refusal(&self) -> bool {
        matches!(
            self,
            ProtocolError::Peer {
                code: ErrorCode::VersionMismatch | ErrorCode::BadToken,
                ..
            } | ProtocolError::Refused {
                code: ErrorCode::VersionMismatch | ErrorCode::BadToken,
                ..
            }
        )
    }
}

fn header_json(msg: &Message) -> Vec<u8> {
    let json = match msg {
        Message::Hello(m) => serde_json::to_vec(m),
        Message::Welcome(m) => serde_json::to_vec(m),
        Message::Error(m) => serde_json::to_vec(m),
        Message::Reset(m) => serde_json::to_vec(m),
        Message::Step(m) => serde_json::to_vec(m),
        Message::Observation(m) => serde_json::to_vec(m),
        Message::Heartbeat(m) => serde_json::to_vec(m),
        Message::Bye(m) => serde_json::to_vec(m),
    };
    // Plain structs with string keys and finite numbers only (a non-finite fps becomes
    // `null`, which the receiver rejects).
    json.expect("protocol headers serialize to JSON")
}

/// The whole frame for `msg`: length prefix, tag, header length, header, blob. It may be over
/// [`MAX_MESSAGE_BYTES`]; [`write_message`] refuses to send such a frame.
pub fn encode(msg: &Message) -> Vec<u8> {
    let header = header_json(msg);
    let blob: &[u8] = match msg {
        Message::Observation(o) => &o.frame,
        _ => &[],
    };
    let payload_len = MIN_PAYLOAD as usize + header.len() + blob.len();
    let mut out = Vec::with_capacity(4 + payload_len);
    out.extend_from_slice(&(payload_len.min(u32::MAX as usize) as u32).to_le_bytes());
    out.push(msg.tag());
    out.extend_from_slice(&(header.len() as u32).to_le_bytes());
    out.extend_from_slice(&header);
    out.extend_from_slice(blob);
    out
}

fn parse_header<T: serde::de::DeserializeOwned>(
    kind: &'static str,
    header: &[u8],
) -> Result<T, ProtocolError> {
    serde_json::from_slice(header).map_err(|e| ProtocolError::MalformedHeader {
        kind,
        detail: e.to_string(),
    })
}

fn invalid(kind: &'static str, detail: impl Into<String>) -> ProtocolError {
    ProtocolError::Invalid {
        kind,
        detail: detail.into(),
    }
}

fn check_size(kind: &'static str, width: u32, height: u32) -> Result<(), ProtocolError> {
    if width == 0 || height == 0 || width > MAX_FRAME_SIDE || height > MAX_FRAME_SIDE {
        return Err(invalid(
            kind,
            format!("frame size {width}x{height} is outside 1..={MAX_FRAME_SIDE} pixels a side"),
        ));
    }
    let bytes = u64::from(width) * u64::from(height) * 3;
    if bytes > MAX_FRAME_BYTES {
        return Err(invalid(
            kind,
            format!(
                "frame size {width}x{height} decodes to {bytes} bytes, over the {MAX_FRAME_BYTES} accepted"
            ),
        ));
    }
    Ok(())
}

/// Decodes one payload (the bytes after the length prefix).
pub fn decode_payload(payload: &[u8]) -> Result<Message, ProtocolError> {
    let len = payload.len();
    if len > MAX_MESSAGE_BYTES as usize {
        return Err(ProtocolError::Oversized {
            len: len as u64,
            max: MAX_MESSAGE_BYTES,
        });
    }
    if len < MIN_PAYLOAD as usize {
        return Err(ProtocolError::TooShort { len: len as u32 });
    }
    let tag = payload[0];
    let header_len = u32::from_le_bytes([payload[1], payload[2], payload[3], payload[4]]);
    let available = (len - MIN_PAYLOAD as usize) as u32;
    if header_len > available {
        return Err(ProtocolError::HeaderOverrun {
            header: header_len,
            available,
        });
    }
    let kind = tag_name(tag).ok_or(ProtocolError::UnknownTag(tag))?;
    let split = MIN_PAYLOAD as usize + header_len as usize;
    let (header, blob) = (&payload[MIN_PAYLOAD as usize..split], &payload[split..]);
    if tag != 6 && !blob.is_empty() {
        return Err(ProtocolError::UnexpectedBlob {
            kind,
            len: blob.len(),
        });
    }
    let msg = match tag {
        1 => Message::Hello(parse_header(kind, header)?),
        2 => {
            let w: Welcome = parse_header(kind, header)?;
            let g = &w.game;
            check_size(kind, g.width, g.height)?;
            if !(g.fps.is_finite() && g.fps > 0.0) {
                return Err(invalid(
                    kind,
                    format!("fps must be positive (got {})", g.fps),
                ));
            }
            if g.keys.is_empty() || g.keys.len() > MAX_KEYS {
                return Err(invalid(
                    kind,
                    format!(
                        "the key map names {} keys; 1..={MAX_KEYS} are allowed",
                        g.keys.len()
                    ),
                ));
            }
            Message::Welcome(w)
        }
        3 => Message::Error(parse_header(kind, header)?),
        4 => Message::Reset(parse_header(kind, header)?),
        5 => Message::Step(parse_header(kind, header)?),
        6 => {
            let mut o: Observation = parse_header(kind, header)?;
            check_size(kind, o.width, o.height)?;
            match o.encoding {
                FrameEncoding::Rgb8 => {
                    let expected = o.width as usize * o.height as usize * 3;
                    if blob.len() != expected {
                        return Err(ProtocolError::BadBlob {
                            detail: format!(
                                "{} bytes, but {}x{} rgb8 needs {expected}",
                                blob.len(),
                                o.width,
                                o.height
                            ),
                        });
                    }
                }
                FrameEncoding::Png => {
                    if !blob.starts_with(&PNG_SIGNATURE) {
                        return Err(ProtocolError::BadBlob {
                            detail: format!(
                                "{} bytes that do not start with the PNG signature",
                                blob.len()
                            ),
                        });
                    }
                }
            }
            o.frame = blob.to_vec();
            Message::Observation(o)
        }
        7 => Message::Heartbeat(parse_header(kind, header)?),
        8 => Message::Bye(parse_header(kind, header)?),
        _ => return Err(ProtocolError::UnknownTag(tag)),
    };
    Ok(msg)
}

/// Decodes the first frame in `buf` (length prefix included); returns the message and the
/// bytes it used. A buffer that ends inside the frame is [`ProtocolError::Truncated`].
pub fn decode(buf: &[u8]) -> Result<(Message, usize), ProtocolError> {
    if buf.len() < 4 {
        return Err(ProtocolError::Truncated {
            expected: 4,
            got: buf.len() as u64,
        });
    }
    let len = check_length(u32::from_le_bytes([buf[0], buf[1], buf[2], buf[3]]))?;
    let end = 4 + len as usize;
    if buf.len() < end {
        return Err(ProtocolError::Truncated {
            expected: end as u64,
            got: buf.len() as u64,
        });
    }
    Ok((decode_payload(&buf[4..end])?, end))
}

fn check_length(len: u32) -> Result<u32, ProtocolError> {
    if len > MAX_MESSAGE_BYTES {
        return Err(ProtocolError::Oversized {
            len: u64::from(len),
            max: MAX_MESSAGE_BYTES,
        });
    }
    if len < MIN_PAYLOAD {
        return Err(ProtocolError::TooShort { len });
    }
    Ok(len)
}

/// Reads into `buf` until it is full or the stream ends; returns the bytes read.
fn read_full(r: &mut impl Read, buf: &mut [u8]) -> std::io::Result<usize> {
    let mut got = 0;
    while got < buf.len() {
        match r.read(&mut buf[got..]) {
            Ok(0) => break,
            Ok(n) => got += n,
            Err(e) if e.kind() == std::io::ErrorKind::Interrupted => {}
            Err(e) => return Err(e),
        }
    }
    Ok(got)
}

/// Reads one message. The stream ending before the first byte is [`ProtocolError::Closed`];
/// ending inside a message is [`ProtocolError::Truncated`]. The length is checked before the
/// payload is allocated.
pub fn read_message<R: Read>(r: &mut R) -> Result<Message, ProtocolError> {
    let mut prefix = [0u8; 4];
    match read_full(r, &mut prefix)? {
        0 => return Err(ProtocolError::Closed),
        4 => {}
        got => {
            return Err(ProtocolError::Truncated {
                expected: 4,
                got: got as u64,
            });
        }
    }
    let len = check_length(u32::from_le_bytes(prefix))?;
    // Grown as bytes arrive, so a peer that announces 32 MiB and sends nothing costs nothing.
    let mut payload = Vec::with_capacity((len as usize).min(1 << 16));
    r.take(u64::from(len)).read_to_end(&mut payload)?;
    if payload.len() < len as usize {
        return Err(ProtocolError::Truncated {
            expected: u64::from(len),
            got: payload.len() as u64,
        });
    }
    decode_payload(&payload)
}

/// Writes one message (and flushes). A message over the limit is refused before anything is
/// written.
pub fn write_message(w: &mut impl Write, msg: &Message) -> Result<(), ProtocolError> {
    let frame = encode(msg);
    let len = (frame.len() - 4) as u64;
    if len > u64::from(MAX_MESSAGE_BYTES) {
        return Err(ProtocolError::Oversized {
            len,
            max: MAX_MESSAGE_BYTES,
        });
    }
    w.write_all(&frame)?;
    w.flush()?;
    Ok(())
}

/// A TCP stream under one deadline for a whole exchange: every read and write gets the time
/// left, so the exchange ends in time however its bytes arrive (a byte at a time, Heartbeats in
/// between), and the deadline passing is an error that names what took too long and the time
/// it had (not the socket's bare `WouldBlock`).
pub struct Deadline<'a> {
    stream: &'a TcpStream,
    deadline: Instant,
    allowed: Duration,
    what: String,
}

impl<'a> Deadline<'a> {
    /// `what` had `allowed` from now, on `stream`.
    pub fn new(stream: &'a TcpStream, allowed: Duration, what: impl Into<String>) -> Self {
        Self {
            stream,
            deadline: Instant::now() + allowed,
            allowed,
            what: what.into(),
        }
    }

    fn left(&self) -> std::io::Result<Duration> {
        let left = self.deadline.saturating_duration_since(Instant::now());
        if left.is_zero() {
            Err(self.timed_out())
        } else {
            Ok(left)
        }
    }

    fn timed_out(&self) -> std::io::Error {
        std::io::Error::new(
            std::io::ErrorKind::TimedOut,
            format!(
                "{} took longer than {:.1} s",
                self.what,
                self.allowed.as_secs_f64()
            ),
        )
    }

    /// The socket's own timeouts as this deadline's error.
    fn named(&self, r: std::io::Result<usize>) -> std::io::Result<usize> {
        match r {
            Err(e) if matches!(e.kind(), ErrorKind::WouldBlock | ErrorKind::TimedOut) => {
                Err(self.timed_out())
            }
            r => r,
        }
    }
}

impl Read for Deadline<'_> {
    fn read(&mut self, buf: &mut [u8]) -> std::io::Result<usize> {
        self.stream.set_read_timeout(Some(self.left()?))?;
        let r = (&mut &*self.stream).read(buf);
        self.named(r)
    }
}

impl Write for Deadline<'_> {
    fn write(&mut self, buf: &[u8]) -> std::io::Result<usize> {
        self.stream.set_write_timeout(Some(self.left()?))?;
        let r = (&mut &*self.stream).write(buf);
        self.named(r)
    }

    fn flush(&mut self) -> std::io::Result<()> {
        (&mut &*self.stream).flush()
    }
}

/// Reads the next message that is not a [`Heartbeat`].
pub fn read_skipping_heartbeats(r: &mut impl Read) -> Result<Message, ProtocolError> {
    loop {
        match read_message(r)? {
            Message::Heartbeat(_) => continue,
            m => return Ok(m),
        }
    }
}

/// Compares two tokens in time independent of where they differ.
fn tokens_match(a: &str, b: &str) -> bool {
    let (a, b) = (a.as_bytes(), b.as_bytes());
    let mut diff = a.len() ^ b.len();
    for i in 0..a.len().max(b.len()) {
        let x = a.get(i).copied().unwrap_or(0);
        let y = b.get(i).copied().unwrap_or(0);
        diff |= usize::from(x ^ y);
    }
    diff == 0
}

/// Sends `Error{code, message}` (best effort: the peer may be gone) and returns the refusal.
fn refuse(s: &mut impl Write, code: ErrorCode, message: String) -> ProtocolError {
    let _ = write_message(
        s,
        &Message::Error(ErrorMessage {
            code,
            message: message.clone(),
        }),
    );
    ProtocolError::Refused { code, message }
}

/// The trainer's side of the handshake: sends `Hello`, returns the bridge's `Welcome`. A
/// Welcome of another version is answered with `Error` and returned as
/// [`ProtocolError::Refused`]; the bridge's `Error` is [`ProtocolError::Peer`].
pub fn client_handshake<S: Read + Write>(
    s: &mut S,
    token: &str,
    client: &str,
) -> Result<Welcome, ProtocolError> {
    write_message(
        s,
        &Message::Hello(Hello {
            version: PROTOCOL_VERSION,
            token: token.to_string(),
            client: client.to_string(),
        }),
    )?;
    match read_skipping_heartbeats(s)? {
        Message::Welcome(w) if w.version == PROTOCOL_VERSION => Ok(w),
        Message::Welcome(w) => Err(refuse(
            s,
            ErrorCode::VersionMismatch,
            format!(
                "the bridge `{}` speaks protocol version {}, this trainer speaks version {PROTOCOL_VERSION}",
                w.server, w.version
            ),
        )),
        Message::Error(e) => Err(ProtocolError::Peer {
            code: e.code,
            message: e.message,
        }),
        other => Err(refuse(
            s,
            ErrorCode::BadRequest,
            format!("expected Welcome, got {}", other.kind()),
        )),
    }
}

/// The bridge's side of the handshake: reads `Hello`, checks the version and (when
/// `expected_token` is `Some`) the token, and answers `Welcome`. A refusal sends `Error` with
/// the reason and returns [`ProtocolError::Refused`]; the caller closes the connection.
pub fn server_handshake<S: Read + Write>(
    s: &mut S,
    expected_token: Option<&str>,
    server: &str,
    game: &GameConfig,
) -> Result<Hello, ProtocolError> {
    let hello = match read_skipping_heartbeats(s) {
        Ok(Message::Hello(h)) => h,
        Ok(other) => {
            return Err(refuse(
                s,
                ErrorCode::BadRequest,
                format!("expected Hello, got {}", other.kind()),
            ));
        }
        Err(e @ (ProtocolError::Closed | ProtocolError::Io(_))) => return Err(e),
        Err(e) => {
            return Err(refuse(
                s,
                ErrorCode::BadRequest,
                format!("unreadable Hello: {e}"),
            ));
        }
    };
    if hello.version != PROTOCOL_VERSION {
        return Err(refuse(
            s,
            ErrorCode::VersionMismatch,
            format!(
                "`{}` speaks protocol version {}, this bridge speaks version {PROTOCOL_VERSION}",
                hello.client, hello.version
            ),
        ));
    }
    if let Some(expected) = expected_token
        && !tokens_match(expected, &hello.token)
    {
        return Err(refuse(
            s,
            ErrorCode::BadToken,
            format!(
                "the token from `{}` does not match this bridge's token",
                hello.client
            ),
        ));
    }
    write_message(
        s,
        &Message::Welcome(Welcome {
            version: PROTOCOL_VERSION,
            server: server.to_string(),
            game: game.clone(),
        }),
    )?;
    Ok(hello)
}

/// The observation's frame as RGB pixels.
pub fn decode_frame(o: &Observation) -> Result<Frame, ProtocolError> {
    check_size("Observation", o.width, o.height)?;
    let (w, h) = (o.width as usize, o.height as usize);
    match o.encoding {
        FrameEncoding::Rgb8 => {
            if o.frame.len() != w * h * 3 {
                return Err(ProtocolError::BadBlob {
                    detail: format!(
                        "{} bytes, but {w}x{h} rgb8 needs {}",
                        o.frame.len(),
                        w * h * 3
                    ),
                });
            }
            Ok(Frame {
                width: w,
                height: h,
                data: o.frame.clone(),
            })
        }
        FrameEncoding::Png => decode_png(&o.frame, w, h),
    }
}

fn decode_png(bytes: &[u8], w: usize, h: usize) -> Result<Frame, ProtocolError> {
    let bad = |detail: String| ProtocolError::BadBlob { detail };
    // Enough for the declared size as 8-bit RGBA plus the decoder's own buffers; a PNG that
    // claims more is refused before it is inflated.
    let limits = png::Limits {
        bytes: w * h * 4 * 2 + (1 << 20),
    };
    let mut dec = png::Decoder::new_with_limits(std::io::Cursor::new(bytes), limits);
    dec.set_transformations(png::Transformations::normalize_to_color8());
    let (pw, ph) = dec
        .read_header_info()
        .map_err(|e| bad(format!("not a readable PNG: {e}")))?
        .size();
    if (pw as usize, ph as usize) != (w, h) {
        return Err(bad(format!(
            "the PNG is {pw}x{ph}, the observation says {w}x{h}"
        )));
    }
    let mut reader = dec
        .read_info()
        .map_err(|e| bad(format!("not a readable PNG: {e}")))?;
    let size = reader
        .output_buffer_size()
        .ok_or_else(|| bad("PNG too large".into()))?;
    let mut buf = vec![0u8; size];
    let info = reader
        .next_frame(&mut buf)
        .map_err(|e| bad(format!("cannot decode the PNG: {e}")))?;
    let channels = match info.color_type {
        png::ColorType::Grayscale => 1,
        png::ColorType::GrayscaleAlpha => 2,
        png::ColorType::Rgb => 3,
        png::ColorType::Rgba => 4,
        png::ColorType::Indexed => {
            return Err(bad("indexed PNG left unexpanded".into()));
        }
    };
    if info.bit_depth != png::BitDepth::Eight {
        return Err(bad(format!(
            "PNG bit depth {:?}, 8 expected",
            info.bit_depth
        )));
    }
    let mut data = Vec::with_capacity(w * h * 3);
    for y in 0..h {
        let row = &buf[y * info.line_size..][..w * channels];
        for px in row.chunks_exact(channels) {
            match channels {
                1 | 2 => data.extend_from_slice(&[px[0], px[0], px[0]]),
                _ => data.extend_from_slice(&px[..3]),
            }
        }
    }
    Ok(Frame {
        width: w,
        height: h,
        data,
    })
}

/// Encodes RGB pixels as an 8-bit RGB PNG (for a bridge sending `png` frames, and tests).
pub fn encode_png(frame: &Frame) -> Result<Vec<u8>, ProtocolError> {
    let mut out = Vec::new();
    let mut enc = png::Encoder::new(&mut out, frame.width as u32, frame.height as u32);
    enc.set_color(png::ColorType::Rgb);
    enc.set_depth(png::BitDepth::Eight);
    let err = |e: png::EncodingError| ProtocolError::BadBlob {
        detail: format!("cannot encode PNG: {e}"),
    };
    let mut writer = enc.write_header().map_err(err)?;
    writer.write_image_data(&frame.data).map_err(err)?;
    writer.finish().map_err(err)?;
    Ok(out)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_frame_that_would_decode_to_gigabytes_is_refused_before_it_is_decoded() {
        let png = encode_png(&Frame::new(8, 6)).unwrap();
        let obs = |width, height| Observation {
            frame_index: 0,
            width,
            height,
            encoding: FrameEncoding::Png,
            events: Vec::new(),
            hp: 5,
            terminated: false,
            truncated: false,
            win: false,
            frame: png.clone(),
        };
        assert!(decode_frame(&obs(8, 6)).is_ok());
        let err = decode_frame(&obs(16_384, 16_384)).unwrap_err();
        assert!(err.to_string().contains("over the"), "{err}");
        let mut welcome = game();
        (welcome.width, welcome.height) = (16_384, 16_384);
        let bytes = encode(&Message::Welcome(Welcome {
            version: PROTOCOL_VERSION,
            server: "s".into(),
            game: welcome,
        }));
        let err = decode(&bytes).unwrap_err();
        assert!(err.to_string().contains("over the"), "{err}");
    }

    fn game() -> GameConfig {
        GameConfig {
            fps: 9.0,
            width: 4,
            height: 2,
            encoding: FrameEncoding::Rgb8,
            keys: "W A S D J K L I".split(' ').map(String::from).collect(),
            boss: "Mawlek".into(),
        }
    }

    fn observation() -> Observation {
        Observation {
            frame_index: 3,
            width: 4,
            height: 2,
            encoding: FrameEncoding::Rgb8,
            events: vec![Event::Heal { hp: 9, amount: 1 }],
            hp: 9,
            terminated: false,
            truncated: false,
            win: false,
            frame: (0..24).collect(),
        }
    }

    fn every_message() -> Vec<Message> {
        vec![
            Message::Hello(Hello {
                version: PROTOCOL_VERSION,
                token: "t".into(),
                client: "c".into(),
            }),
            Message::Welcome(Welcome {
                version: PROTOCOL_VERSION,
                server: "s".into(),
                game: game(),
            }),
            Message::Error(ErrorMessage {
                code: ErrorCode::BadToken,
                message: "no".into(),
            }),
            Message::Reset(Reset {}),
            Message::Step(Step { keys: 0b1010_0001 }),
            Message::Observation(observation()),
            Message::Heartbeat(Heartbeat {}),
            Message::Bye(Bye {
                reason: "done".into(),
            }),
        ]
    }

    #[test]
    fn every_message_round_trips() {
        for m in every_message() {
            let bytes = encode(&m);
            let (back, used) = decode(&bytes).unwrap();
            assert_eq!(back, m);
            assert_eq!(used, bytes.len());
            assert_eq!(read_message(&mut bytes.as_slice()).unwrap(), m);
        }
    }

    #[test]
    fn the_layout_is_as_documented() {
        let bytes = encode(&Message::Step(Step { keys: 5 }));
        let header = br#"{"keys":5}"#;
        let mut expected = ((5 + header.len()) as u32).to_le_bytes().to_vec();
        expected.push(5);
        expected.extend_from_slice(&(header.len() as u32).to_le_bytes());
        expected.extend_from_slice(header);
        assert_eq!(bytes, expected);
    }

    #[test]
    fn bad_frames_are_clear_errors() {
        let oversized = (MAX_MESSAGE_BYTES + 1).to_le_bytes();
        let e = read_message(&mut oversized.as_slice()).unwrap_err();
        assert!(matches!(e, ProtocolError::Oversized { .. }), "{e}");
        assert!(e.to_string().contains("over the limit"), "{e}");

        let mut truncated = encode(&Message::Reset(Reset {}));
        truncated.pop();
        let e = read_message(&mut truncated.as_slice()).unwrap_err();
        assert!(matches!(e, ProtocolError::Truncated { .. }), "{e}");

        assert!(matches!(
            read_message(&mut [].as_slice()),
            Err(ProtocolError::Closed)
        ));
        assert!(matches!(
            decode_payload(&[9, 2, 0, 0, 0, b'{', b'}']),
            Err(ProtocolError::UnknownTag(9))
        ));
        assert!(matches!(
            decode_payload(&[5, 3, 0, 0, 0, b'{', b'"', b'k']),
            Err(ProtocolError::MalformedHeader { kind: "Step", .. })
        ));
        assert!(matches!(
            decode_payload(&[4, 200, 0, 0, 0, b'{', b'}']),
            Err(ProtocolError::HeaderOverrun { .. })
        ));
        assert!(matches!(
            decode_payload(&[4, 2, 0, 0, 0, b'{', b'}', 1]),
            Err(ProtocolError::UnexpectedBlob { kind: "Reset", .. })
        ));
        let mut short = observation();
        short.frame.pop();
        let e = decode(&encode(&Message::Observation(short))).unwrap_err();
        assert!(e.to_string().contains("rgb8 needs 24"), "{e}");
    }

    #[test]
    fn png_frames_decode_to_the_same_pixels() {
        let frame = Frame {
            width: 4,
            height: 2,
            data: (0..24).map(|i| i * 10).collect(),
        };
        let mut o = observation();
        o.encoding = FrameEncoding::Png;
        o.frame = encode_png(&frame).unwrap();
        let Message::Observation(back) = decode(&encode(&Message::Observation(o))).unwrap().0
        else {
            panic!("not an observation");
        };
        assert_eq!(decode_frame(&back).unwrap(), frame);
        // A PNG of another size than the header says is refused before decoding.
        let mut o = back.clone();
        o.width = 8;
        assert!(decode_frame(&o).unwrap_err().to_string().contains("4x2"));
    }

    #[test]
    fn tokens_compare_exactly() {
        assert!(tokens_match("abc", "abc"));
        assert!(tokens_match("", ""));
        assert!(!tokens_match("abc", "abd"));
        assert!(!tokens_match("abc", "abcd"));
        assert!(!tokens_match("", "a"));
    }
}
