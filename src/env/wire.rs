//! What the two game protocols share: the framing of a message (length prefix, tag, JSON
//! header, blob), its limits, the errors reading one can give, the shared messages (`Error`,
//! `Heartbeat`, `Bye`), frame pixels (`rgb8`, `png`), deadlines over a TCP stream and the token
//! comparison. The [Hollow Knight protocol](super::hollow_knight::protocol) and the
//! [game protocol](super::remote::protocol) each define their own messages on top;
//! `docs/hollow-knight-protocol.md` and `docs/game-protocol.md` describe them byte by byte.
//!
//! Nothing here panics on any input: every problem is a [`ProtocolError`] value.

use crate::env::frame::Frame;
use serde::{Deserialize, Serialize};
use std::io::{ErrorKind, Read, Write};
use std::net::TcpStream;
use std::time::{Duration, Instant};

/// The largest payload accepted or sent (a 4K RGB frame fits).
pub const MAX_MESSAGE_BYTES: u32 = 32 * 1024 * 1024;
/// Tag byte plus header length.
pub const MIN_PAYLOAD: u32 = 5;
/// Largest frame side accepted, in pixels.
pub const MAX_FRAME_SIDE: u32 = 16_384;
/// Largest frame accepted as decoded RGB bytes (a 4K frame is 25 MB): a PNG's few hundred
/// kilobytes can declare a frame of gigabytes, so the size is checked before decoding.
pub const MAX_FRAME_BYTES: u64 = 64 << 20;
/// Most keys a key map may name (a step's bitmask is a `u32`).
pub const MAX_KEYS: usize = 32;
pub const PNG_SIGNATURE: [u8; 8] = [0x89, b'P', b'N', b'G', b'\r', b'\n', 0x1a, b'\n'];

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
    /// The environment behind a game server failed (its step raised, it returned a non-finite
    /// reward or a frame of another size); game protocol only.
    EnvError,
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
            ErrorCode::EnvError => "env_error",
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

/// `Heartbeat`: nothing happened, the sender is alive.
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
pub struct Heartbeat {}

/// `Bye`: the sender is closing the connection.
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
pub struct Bye {
    #[serde(default)]
    pub reason: String,
}

/// The name of each tag; both protocols use the same eight.
pub fn tag_name(tag: u8) -> Option<&'static str> {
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
    /// or the last error of [`crate::env::hollow_knight::HollowKnightError::Unreachable`] carries it.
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

/// A header as `T`, or the reason it is not one.
pub fn parse_header<T: serde::de::DeserializeOwned>(
    kind: &'static str,
    header: &[u8],
) -> Result<T, ProtocolError> {
    serde_json::from_slice(header).map_err(|e| ProtocolError::MalformedHeader {
        kind,
        detail: e.to_string(),
    })
}

/// An `Invalid` error of message `kind`.
pub fn invalid(kind: &'static str, detail: impl Into<String>) -> ProtocolError {
    ProtocolError::Invalid {
        kind,
        detail: detail.into(),
    }
}

/// Refuses a frame size outside the limits.
pub fn check_size(kind: &'static str, width: u32, height: u32) -> Result<(), ProtocolError> {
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

/// Refuses a payload length outside the limits.
pub fn check_length(len: u32) -> Result<u32, ProtocolError> {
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

/// The tag of `Error`, the one message both protocols send from the shared code.
pub const ERROR_TAG: u8 = 3;
/// The tag of the only message that carries a blob, `Observation`.
pub const OBSERVATION_TAG: u8 = 6;

/// The whole frame: length prefix, tag, header length, header, blob. It may be over
/// [`MAX_MESSAGE_BYTES`]; [`write_frame`] refuses to send such a frame.
pub fn frame_bytes(tag: u8, header: &[u8], blob: &[u8]) -> Vec<u8> {
    let payload_len = MIN_PAYLOAD as usize + header.len() + blob.len();
    let mut out = Vec::with_capacity(4 + payload_len);
    out.extend_from_slice(&(payload_len.min(u32::MAX as usize) as u32).to_le_bytes());
    out.push(tag);
    out.extend_from_slice(&(header.len() as u32).to_le_bytes());
    out.extend_from_slice(header);
    out.extend_from_slice(blob);
    out
}

/// One payload taken apart: its tag and name, its header's bytes and its blob.
#[derive(Debug, Clone, Copy)]
pub struct Parts<'a> {
    pub tag: u8,
    pub kind: &'static str,
    pub header: &'a [u8],
    pub blob: &'a [u8],
}

/// Splits one payload (the bytes after the length prefix), checking its length, header length,
/// tag and that only an `Observation` carries a blob.
pub fn split_payload(payload: &[u8]) -> Result<Parts<'_>, ProtocolError> {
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
    if tag != OBSERVATION_TAG && !blob.is_empty() {
        return Err(ProtocolError::UnexpectedBlob {
            kind,
            len: blob.len(),
        });
    }
    Ok(Parts {
        tag,
        kind,
        header,
        blob,
    })
}

/// The payload of the first frame in `buf` (length prefix included) and the bytes the frame
/// used. A buffer that ends inside the frame is [`ProtocolError::Truncated`].
pub fn payload_in(buf: &[u8]) -> Result<(&[u8], usize), ProtocolError> {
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
    Ok((&buf[4..end], end))
}

/// Reads one payload. The stream ending before the first byte is [`ProtocolError::Closed`];
/// ending inside a message is [`ProtocolError::Truncated`]. The length is checked before the
/// payload is allocated.
pub fn read_payload<R: Read>(r: &mut R) -> Result<Vec<u8>, ProtocolError> {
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
    Ok(payload)
}

/// Writes one whole frame (and flushes). A frame over the limit is refused before anything is
/// written.
pub fn write_frame(w: &mut impl Write, frame: &[u8]) -> Result<(), ProtocolError> {
    let len = frame.len().saturating_sub(4) as u64;
    if len > u64::from(MAX_MESSAGE_BYTES) {
        return Err(ProtocolError::Oversized {
            len,
            max: MAX_MESSAGE_BYTES,
        });
    }
    w.write_all(frame)?;
    w.flush()?;
    Ok(())
}

/// Checks an observation's blob against its declared size and encoding before it is kept:
/// `rgb8` must be exactly `width*height*3` bytes, `png` must start with the PNG signature.
pub fn check_blob(
    encoding: FrameEncoding,
    width: u32,
    height: u32,
    blob: &[u8],
) -> Result<(), ProtocolError> {
    match encoding {
        FrameEncoding::Rgb8 => {
            let expected = width as usize * height as usize * 3;
            if blob.len() != expected {
                return Err(ProtocolError::BadBlob {
                    detail: format!(
                        "{} bytes, but {width}x{height} rgb8 needs {expected}",
                        blob.len()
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
    Ok(())
}

/// A frame's bytes as RGB pixels, `width x height` as declared.
pub fn decode_pixels(
    encoding: FrameEncoding,
    width: u32,
    height: u32,
    bytes: &[u8],
) -> Result<Frame, ProtocolError> {
    check_size("Observation", width, height)?;
    let (w, h) = (width as usize, height as usize);
    match encoding {
        FrameEncoding::Rgb8 => {
            check_blob(encoding, width, height, bytes)?;
            Ok(Frame {
                width: w,
                height: h,
                data: bytes.to_vec(),
            })
        }
        FrameEncoding::Png => decode_png(bytes, w, h),
    }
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

/// Compares two tokens in time independent of where they differ.
pub fn tokens_match(a: &str, b: &str) -> bool {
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
pub fn refuse(s: &mut impl Write, code: ErrorCode, message: String) -> ProtocolError {
    let header = serde_json::to_vec(&ErrorMessage {
        code,
        message: message.clone(),
    })
    .expect("an Error header serializes");
    let _ = write_frame(s, &frame_bytes(ERROR_TAG, &header, &[]));
    ProtocolError::Refused { code, message }
}

pub fn decode_png(bytes: &[u8], w: usize, h: usize) -> Result<Frame, ProtocolError> {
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

/// The tag of `Bye`.
pub const BYE_TAG: u8 = 8;

/// The whole `Bye{reason}` frame, the same in both protocols.
pub fn bye_frame(reason: &str) -> Vec<u8> {
    let header = serde_json::to_vec(&Bye {
        reason: reason.to_string(),
    })
    .expect("a Bye header serializes");
    frame_bytes(BYE_TAG, &header, &[])
}

/// The message set both protocols define the same way over their own `Hello`, `Welcome`,
/// `Reset`, `Step` and `Observation` types (and the shared `Error`, `Heartbeat`, `Bye`): the
/// `Message` enum with its tags and names, and `encode`, `decode`, `read_message`,
/// `write_message`, `request_observation` and `read_skipping_heartbeats`, over the protocol's own `decode_payload`.
/// Expanded inside each protocol module, which keeps its plain functions as its API.
macro_rules! protocol_messages {
    () => {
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
            /// The message's tag byte (the same in both protocols).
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
                $crate::env::wire::tag_name(self.tag()).unwrap_or("?")
            }

            fn header_json(&self) -> Vec<u8> {
                let json = match self {
                    Message::Hello(m) => serde_json::to_vec(m),
                    Message::Welcome(m) => serde_json::to_vec(m),
                    Message::Error(m) => serde_json::to_vec(m),
                    Message::Reset(m) => serde_json::to_vec(m),
                    Message::Step(m) => serde_json::to_vec(m),
                    Message::Observation(m) => serde_json::to_vec(m),
                    Message::Heartbeat(m) => serde_json::to_vec(m),
                    Message::Bye(m) => serde_json::to_vec(m),
                };
                // Plain structs with string keys; a non-finite float becomes `null`, which
                // the receiver rejects.
                json.expect("protocol headers serialize to JSON")
            }
        }

        /// The whole frame for `msg`: length prefix, tag, header length, header, blob. It may
        /// be over the size limit; [`write_message`] refuses to send such a frame.
        pub fn encode(msg: &Message) -> Vec<u8> {
            let blob: &[u8] = match msg {
                Message::Observation(o) => &o.frame,
                _ => &[],
            };
            $crate::env::wire::frame_bytes(msg.tag(), &msg.header_json(), blob)
        }

        /// Decodes the first frame in `buf` (length prefix included); returns the message and
        /// the bytes it used. A buffer that ends inside the frame is
        /// [`ProtocolError::Truncated`].
        pub fn decode(buf: &[u8]) -> Result<(Message, usize), ProtocolError> {
            let (payload, used) = $crate::env::wire::payload_in(buf)?;
            Ok((decode_payload(payload)?, used))
        }

        /// Reads one message. The stream ending before the first byte is
        /// [`ProtocolError::Closed`]; ending inside a message is [`ProtocolError::Truncated`].
        /// The length is checked before the payload is allocated.
        pub fn read_message<R: std::io::Read>(r: &mut R) -> Result<Message, ProtocolError> {
            decode_payload(&$crate::env::wire::read_payload(r)?)
        }

        /// Writes one message (and flushes). A message over the limit is refused before
        /// anything is written.
        pub fn write_message(
            w: &mut impl std::io::Write,
            msg: &Message,
        ) -> Result<(), ProtocolError> {
            $crate::env::wire::write_frame(w, &encode(msg))
        }

        /// Sends `msg` and reads its answer, the next Observation: Heartbeats are skipped, an
        /// `Error` or a `Bye` from `peer` ("the bridge") is [`ProtocolError::Peer`], any other
        /// message [`ProtocolError::Unexpected`]. `io` carries the exchange's deadline.
        pub fn request_observation(
            io: &mut (impl std::io::Read + std::io::Write),
            msg: &Message,
            peer: &str,
        ) -> Result<Observation, ProtocolError> {
            write_message(io, msg)?;
            loop {
                match read_message(io)? {
                    Message::Heartbeat(_) => continue,
                    Message::Observation(o) => return Ok(o),
                    Message::Error(e) => {
                        return Err(ProtocolError::Peer {
                            code: e.code,
                            message: e.message,
                        });
                    }
                    Message::Bye(b) => {
                        return Err(ProtocolError::Peer {
                            code: $crate::env::wire::ErrorCode::Other,
                            message: format!("{peer} said goodbye: {}", b.reason),
                        });
                    }
                    other => {
                        return Err(ProtocolError::Unexpected {
                            got: other.kind(),
                            expected: "Observation",
                        });
                    }
                }
            }
        }

        /// Reads the next message that is not a [`Heartbeat`].
        pub fn read_skipping_heartbeats(
            r: &mut impl std::io::Read,
        ) -> Result<Message, ProtocolError> {
            loop {
                match read_message(r)? {
                    Message::Heartbeat(_) => continue,
                    m => return Ok(m),
                }
            }
        }
    };
}
pub(crate) use protocol_messages;
