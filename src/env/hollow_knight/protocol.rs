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
use crate::env::wire::{self, check_size, invalid, parse_header, refuse};
pub use crate::env::wire::{
    Bye, Deadline, ErrorCode, ErrorMessage, FrameEncoding, Heartbeat, MAX_FRAME_BYTES,
    MAX_FRAME_SIDE, MAX_KEYS, MAX_MESSAGE_BYTES, ProtocolError, encode_png, tokens_match,
};
use serde::{Deserialize, Serialize};
use std::io::{Read, Write};

/// The protocol version this build speaks; both sides must use the same one.
pub const PROTOCOL_VERSION: u32 = 1;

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

wire::protocol_messages!();

/// Decodes one payload (the bytes after the length prefix).
pub fn decode_payload(payload: &[u8]) -> Result<Message, ProtocolError> {
    let wire::Parts {
        tag,
        kind,
        header,
        blob,
    } = wire::split_payload(payload)?;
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
            wire::check_blob(o.encoding, o.width, o.height, blob)?;
            o.frame = blob.to_vec();
            Message::Observation(o)
        }
        7 => Message::Heartbeat(parse_header(kind, header)?),
        8 => Message::Bye(parse_header(kind, header)?),
        _ => return Err(ProtocolError::UnknownTag(tag)),
    };
    Ok(msg)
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
    wire::decode_pixels(o.encoding, o.width, o.height, &o.frame)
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
