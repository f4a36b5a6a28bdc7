//! The game protocol, version [`PROTOCOL_VERSION`]: the messages between the trainer
//! ([`super::RemoteEnv`], the TCP client) and a game server (`python/octorm_env`, or a user's
//! own). `docs/game-protocol.md` describes it byte by byte; keep them together.
//!
//! The framing, limits, `Error`, `Heartbeat` and `Bye` are the Hollow Knight protocol's
//! ([`crate::env::wire`]); this module has the messages whose fields differ, tagged as there:
//!
//! | tag | message       | sent by | header fields |
//! |-----|---------------|---------|---------------|
//! | 1   | `Hello`       | trainer | `protocol` (`"game"`), `version`, `token`, `client` |
//! | 2   | `Welcome`     | server  | `protocol`, `version`, `server`, `env`: {`name`, `action_space`, `width`, `height`, `encoding`, `fps`, `lives`, `objects`, `max_episode_steps`} |
//! | 3   | `Error`       | both    | `code`, `message` |
//! | 4   | `Reset`       | trainer | `seed` (optional) |
//! | 5   | `Step`        | trainer | `action`: an index, or a list (multi-binary, multi-discrete) |
//! | 6   | `Observation` | server  | `frame_index`, `width`, `height`, `encoding`, `reward`, `terminated`, `truncated`, `lives`; blob = the frame |
//! | 7   | `Heartbeat`   | both    | (none) |
//! | 8   | `Bye`         | both    | `reason` (optional) |
//!
//! `protocol` tells the two protocols apart: a Welcome without `"protocol": "game"` comes from a
//! Hollow Knight bridge and is refused with a message saying so.

use crate::env::frame::Frame;
use crate::env::wire::{self, check_size, invalid, parse_header, refuse, tokens_match};
pub use crate::env::wire::{
    Bye, ErrorCode, ErrorMessage, FrameEncoding, Heartbeat, MAX_KEYS, ProtocolError,
};
use serde::{Deserialize, Serialize};
use std::io::{Read, Write};

/// The protocol's name in `Hello` and `Welcome`.
pub const PROTOCOL_NAME: &str = "game";
/// The version this build speaks; both sides must use the same one.
pub const PROTOCOL_VERSION: u32 = 1;
/// Most actions a discrete space (or a multi-discrete one's combinations) may have.
pub const MAX_ACTIONS: u64 = 1024;

/// `Hello`: the trainer's first message.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Hello {
    /// `"game"`; absent in a Hollow Knight trainer's Hello.
    #[serde(default)]
    pub protocol: Option<String>,
    pub version: u32,
    #[serde(default)]
    pub token: String,
    #[serde(default)]
    pub client: String,
}

/// An action space as the Welcome declares it.
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize)]
#[serde(tag = "type", rename_all = "snake_case")]
pub enum SpaceSpec {
    /// One of `n` actions.
    Discrete {
        n: u64,
        #[serde(default)]
        names: Vec<String>,
    },
    /// `n` on/off keys.
    MultiBinary {
        n: u64,
        #[serde(default)]
        names: Vec<String>,
    },
    /// One choice of `nvec[i]` per component.
    MultiDiscrete {
        nvec: Vec<u64>,
        #[serde(default)]
        names: Vec<String>,
    },
}

impl SpaceSpec {
    /// The space's type as the protocol names it.
    pub fn type_name(&self) -> &'static str {
        match self {
            SpaceSpec::Discrete { .. } => "discrete",
            SpaceSpec::MultiBinary { .. } => "multi_binary",
            SpaceSpec::MultiDiscrete { .. } => "multi_discrete",
        }
    }

    /// How many actions (discrete, and multi-discrete's combinations) or keys.
    pub fn count(&self) -> u64 {
        match self {
            SpaceSpec::Discrete { n, .. } | SpaceSpec::MultiBinary { n, .. } => *n,
            SpaceSpec::MultiDiscrete { nvec, .. } => nvec
                .iter()
                .try_fold(1u64, |a, &n| a.checked_mul(n))
                .unwrap_or(u64::MAX),
        }
    }

    fn names(&self) -> &[String] {
        match self {
            SpaceSpec::Discrete { names, .. }
            | SpaceSpec::MultiBinary { names, .. }
            | SpaceSpec::MultiDiscrete { names, .. } => names,
        }
    }

    /// Within the protocol's limits, with one name per action, key or component where names
    /// are given.
    fn check(&self) -> Result<(), String> {
        let n = self.count();
        match self {
            SpaceSpec::Discrete { .. } if !(1..=MAX_ACTIONS).contains(&n) => {
                return Err(format!(
                    "a discrete space of {n} actions; 1..={MAX_ACTIONS} are allowed"
                ));
            }
            SpaceSpec::MultiBinary { .. } if !(1..=MAX_KEYS as u64).contains(&n) => {
                return Err(format!(
                    "a multi-binary space of {n} keys; 1..={MAX_KEYS} are allowed"
                ));
            }
            SpaceSpec::MultiDiscrete { nvec, .. } => {
                if nvec.is_empty() || nvec.len() > MAX_KEYS {
                    return Err(format!(
                        "a multi-discrete space of {} components; 1..={MAX_KEYS} are allowed",
                        nvec.len()
                    ));
                }
                if let Some(bad) = nvec.iter().position(|&k| k == 0) {
                    return Err(format!(
                        "component {bad} of the multi-discrete space has 0 choices"
                    ));
                }
                if n > MAX_ACTIONS {
                    return Err(format!(
                        "a multi-discrete space of {n} combinations; at most {MAX_ACTIONS} are allowed"
                    ));
                }
            }
            _ => {}
        }
        let parts = match self {
            SpaceSpec::MultiDiscrete { nvec, .. } => nvec.len() as u64,
            _ => n,
        };
        let names = self.names();
        if !names.is_empty() && names.len() as u64 != parts {
            return Err(format!(
                "{} names for {parts} {}",
                names.len(),
                match self {
                    SpaceSpec::Discrete { .. } => "actions",
                    SpaceSpec::MultiBinary { .. } => "keys",
                    SpaceSpec::MultiDiscrete { .. } => "components",
                }
            ));
        }
        Ok(())
    }
}

/// The game a server drives, as its Welcome declares it.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct EnvInfo {
    #[serde(default)]
    pub name: String,
    pub action_space: SpaceSpec,
    pub width: u32,
    pub height: u32,
    pub encoding: FrameEncoding,
    /// Agent steps per second the server paces itself to; `None`: unpaced.
    #[serde(default)]
    pub fps: Option<f64>,
    /// Every Observation carries `lives`.
    #[serde(default)]
    pub lives: bool,
    #[serde(default)]
    pub objects: Vec<String>,
    #[serde(default)]
    pub max_episode_steps: Option<u64>,
}

/// `Welcome`: the server accepts the connection.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Welcome {
    /// `"game"`; absent in a Hollow Knight bridge's Welcome.
    #[serde(default)]
    pub protocol: Option<String>,
    pub version: u32,
    #[serde(default)]
    pub server: String,
    /// Required in the game protocol; `None` only in another protocol's Welcome, which the
    /// handshake refuses by name.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub env: Option<EnvInfo>,
}

/// `Reset`: start an episode, reseeded where `seed` is given.
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
pub struct Reset {
    #[serde(default)]
    pub seed: Option<u64>,
}

/// A Step's action on the wire.
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize)]
#[serde(untagged)]
pub enum WireAction {
    /// A discrete action's index.
    Index(u64),
    /// One value per key (0 or 1) or per component.
    List(Vec<u64>),
}

/// `Step`: take one action.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Step {
    pub action: WireAction,
}

/// `Observation`: the frame after a reset or step, the reward and how the episode stands.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Observation {
    pub frame_index: u64,
    pub width: u32,
    pub height: u32,
    pub encoding: FrameEncoding,
    #[serde(default)]
    pub reward: f64,
    #[serde(default)]
    pub terminated: bool,
    #[serde(default)]
    pub truncated: bool,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub lives: Option<i64>,
    /// The frame (the blob), encoded as `encoding` says.
    #[serde(skip)]
    pub frame: Vec<u8>,
}

wire::protocol_messages!();

/// Checks a Welcome's game against the protocol's limits.
fn check_env(env: &EnvInfo) -> Result<(), ProtocolError> {
    check_size("Welcome", env.width, env.height)?;
    env.action_space
        .check()
        .map_err(|d| invalid("Welcome", format!("env.action_space: {d}")))?;
    if let Some(fps) = env.fps
        && !(fps.is_finite() && fps > 0.0)
    {
        return Err(invalid(
            "Welcome",
            format!("env.fps must be positive or null (got {fps})"),
        ));
    }
    Ok(())
}

/// Decodes one payload (the bytes after the length prefix).
pub fn decode_payload(payload: &[u8]) -> Result<Message, ProtocolError> {
    let wire::Parts {
        tag,
        kind,
        header,
        blob,
    } = wire::split_payload(payload)?;
    Ok(match tag {
        1 => Message::Hello(parse_header(kind, header)?),
        2 => {
            let w: Welcome = parse_header(kind, header)?;
            // Another protocol's Welcome is left for the handshake to name.
            if w.protocol.as_deref() == Some(PROTOCOL_NAME) {
                let env = w
                    .env
                    .as_ref()
                    .ok_or_else(|| invalid(kind, "it has no `env`"))?;
                check_env(env)?;
            }
            Message::Welcome(w)
        }
        3 => Message::Error(parse_header(kind, header)?),
        4 => Message::Reset(parse_header(kind, header)?),
        5 => Message::Step(parse_header(kind, header)?),
        6 => {
            let mut o: Observation = parse_header(kind, header)?;
            check_size(kind, o.width, o.height)?;
            if !o.reward.is_finite() || o.reward.abs() > f64::from(f32::MAX) {
                return Err(invalid(
                    kind,
                    format!("reward {:?} is not a finite 32-bit number", o.reward),
                ));
            }
            if let Some(l) = o.lives
                && l < 0
            {
                return Err(invalid(kind, format!("lives {l} is negative")));
            }
            wire::check_blob(o.encoding, o.width, o.height, blob)?;
            o.frame = blob.to_vec();
            Message::Observation(o)
        }
        7 => Message::Heartbeat(parse_header(kind, header)?),
        8 => Message::Bye(parse_header(kind, header)?),
        _ => return Err(ProtocolError::UnknownTag(tag)),
    })
}

/// The trainer's side of the handshake: sends `Hello`, returns the server's game. A Welcome
/// of another protocol or version, or without a game, is answered with `Error` and returned
/// as [`ProtocolError::Refused`]; the server's `Error` is [`ProtocolError::Peer`].
pub fn client_handshake<S: Read + Write>(
    s: &mut S,
    token: &str,
    client: &str,
) -> Result<(String, EnvInfo), ProtocolError> {
    write_message(
        s,
        &Message::Hello(Hello {
            protocol: Some(PROTOCOL_NAME.into()),
            version: PROTOCOL_VERSION,
            token: token.to_string(),
            client: client.to_string(),
        }),
    )?;
    match read_skipping_heartbeats(s)? {
        Message::Welcome(w) if w.protocol.as_deref() != Some(PROTOCOL_NAME) => Err(refuse(
            s,
            ErrorCode::VersionMismatch,
            match w.protocol {
                None => format!(
                    "`{}` speaks the Hollow Knight protocol (its Welcome has no `protocol`), not the game protocol; for a Hollow Knight bridge set env.kind = \"hollow_knight\"",
                    w.server
                ),
                Some(p) => format!(
                    "`{}` speaks protocol `{p}`, this trainer speaks `{PROTOCOL_NAME}`",
                    w.server
                ),
            },
        )),
        Message::Welcome(w) if w.version != PROTOCOL_VERSION => Err(refuse(
            s,
            ErrorCode::VersionMismatch,
            format!(
                "the server `{}` speaks game protocol version {}, this trainer speaks version {PROTOCOL_VERSION}",
                w.server, w.version
            ),
        )),
        Message::Welcome(Welcome {
            server,
            env: Some(env),
            ..
        }) => Ok((server, env)),
        Message::Welcome(_) => Err(refuse(
            s,
            ErrorCode::BadRequest,
            "the Welcome has no `env`".into(),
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

/// A server's side of the handshake (the Python package has its own; this one serves tests
/// and Rust game servers): reads `Hello`, checks protocol, version and (when `expected_token`
/// is `Some`) the token, and answers `Welcome`. A refusal sends `Error` and returns
/// [`ProtocolError::Refused`].
pub fn server_handshake<S: Read + Write>(
    s: &mut S,
    expected_token: Option<&str>,
    server: &str,
    env: &EnvInfo,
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
    if hello.protocol.as_deref() != Some(PROTOCOL_NAME) {
        let why = match &hello.protocol {
            None => format!(
                "a Hollow Knight trainer connected (`{}` sent a Hello without a \"protocol\" field; Hollow Knight training connects to `octorm hk-bridge`)",
                hello.client
            ),
            Some(p) => format!("`{}` asked for protocol \"{p}\"", hello.client),
        };
        return Err(refuse(
            s,
            ErrorCode::VersionMismatch,
            format!(
                "this server speaks the octorm game protocol (protocol \"{PROTOCOL_NAME}\"); {why}"
            ),
        ));
    }
    if hello.version != PROTOCOL_VERSION {
        return Err(refuse(
            s,
            ErrorCode::VersionMismatch,
            format!(
                "`{}` speaks game protocol version {}, this server speaks version {PROTOCOL_VERSION}",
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
                "the token from `{}` does not match this server's token",
                hello.client
            ),
        ));
    }
    write_message(
        s,
        &Message::Welcome(Welcome {
            protocol: Some(PROTOCOL_NAME.into()),
            version: PROTOCOL_VERSION,
            server: server.to_string(),
            env: Some(env.clone()),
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

    pub(crate) fn env_info() -> EnvInfo {
        EnvInfo {
            name: "Toy".into(),
            action_space: SpaceSpec::Discrete {
                n: 3,
                names: vec!["NOOP".into(), "LEFT".into(), "RIGHT".into()],
            },
            width: 4,
            height: 2,
            encoding: FrameEncoding::Rgb8,
            fps: None,
            lives: true,
            objects: vec!["ball".into()],
            max_episode_steps: Some(100),
        }
    }

    fn every_message() -> Vec<Message> {
        vec![
            Message::Hello(Hello {
                protocol: Some("game".into()),
                version: 1,
                token: "t".into(),
                client: "c".into(),
            }),
            Message::Welcome(Welcome {
                protocol: Some("game".into()),
                version: 1,
                server: "s".into(),
                env: Some(env_info()),
            }),
            Message::Error(ErrorMessage {
                code: ErrorCode::EnvError,
                message: "boom".into(),
            }),
            Message::Reset(Reset { seed: Some(7) }),
            Message::Reset(Reset { seed: None }),
            Message::Step(Step {
                action: WireAction::Index(2),
            }),
            Message::Step(Step {
                action: WireAction::List(vec![1, 0, 1]),
            }),
            Message::Observation(Observation {
                frame_index: 3,
                width: 4,
                height: 2,
                encoding: FrameEncoding::Rgb8,
                reward: -1.5,
                terminated: false,
                truncated: true,
                lives: Some(2),
                frame: (0..24).collect(),
            }),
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
    fn the_step_layout_is_the_documented_example() {
        let bytes = encode(&Message::Step(Step {
            action: WireAction::Index(2),
        }));
        let expected: Vec<u8> = [
            0x11, 0, 0, 0, 5, 0x0c, 0, 0, 0, b'{', b'"', b'a', b'c', b't', b'i', b'o', b'n', b'"',
            b':', b'2', b'}',
        ]
        .to_vec();
        assert_eq!(bytes, expected);
    }

    fn decode_header(tag: u8, header: &str, blob: &[u8]) -> Result<Message, ProtocolError> {
        decode(&wire::frame_bytes(tag, header.as_bytes(), blob)).map(|(m, _)| m)
    }

    #[test]
    fn bad_fields_are_named() {
        let frame = [0u8; 24];
        let obs = |rest: &str| {
            format!(r#"{{"frame_index":0,"width":4,"height":2,"encoding":"rgb8"{rest}}}"#)
        };
        let e = decode_header(6, &obs(r#","reward":1e39"#), &frame).unwrap_err();
        assert!(e.to_string().contains("reward"), "{e}");
        // JSON has no NaN: serde_json refuses the header.
        let e = decode_header(6, &obs(r#","reward":NaN"#), &frame).unwrap_err();
        assert!(matches!(e, ProtocolError::MalformedHeader { .. }), "{e}");
        let e = decode_header(6, &obs(r#","lives":-1"#), &frame).unwrap_err();
        assert!(e.to_string().contains("lives"), "{e}");
        let e = decode_header(6, &obs(""), &frame[..20]).unwrap_err();
        assert!(e.to_string().contains("rgb8 needs 24"), "{e}");
        let welcome = |space: &str| {
            format!(
                r#"{{"protocol":"game","version":1,"env":{{"action_space":{space},"width":4,"height":2,"encoding":"rgb8"}}}}"#
            )
        };
        for (space, says) in [
            (r#"{"type":"discrete","n":0}"#, "0 actions"),
            (r#"{"type":"discrete","n":2000}"#, "2000 actions"),
            (r#"{"type":"multi_binary","n":40}"#, "40 keys"),
            (r#"{"type":"multi_discrete","nvec":[]}"#, "0 components"),
            (r#"{"type":"multi_discrete","nvec":[3,0]}"#, "component 1"),
            (
                r#"{"type":"multi_discrete","nvec":[64,64]}"#,
                "4096 combinations",
            ),
            (
                r#"{"type":"discrete","n":2,"names":["a"]}"#,
                "1 names for 2 actions",
            ),
            (r#"{"type":"box"}"#, "unknown variant"),
        ] {
            let e = decode_header(2, &welcome(space), &[]).unwrap_err();
            assert!(e.to_string().contains(says), "{space}: {e}");
        }
        // A Hollow Knight Welcome decodes; the handshake names it.
        let hk = r#"{"version":1,"server":"bridge","game":{"fps":9.0}}"#;
        assert!(matches!(
            decode_header(2, hk, &[]).unwrap(),
            Message::Welcome(Welcome { env: None, .. })
        ));
    }

    /// A scripted peer: what it will send, and what it was sent.
    struct Peer {
        inbox: std::io::Cursor<Vec<u8>>,
        sent: Vec<u8>,
    }

    impl Read for Peer {
        fn read(&mut self, buf: &mut [u8]) -> std::io::Result<usize> {
            self.inbox.read(buf)
        }
    }

    impl Write for Peer {
        fn write(&mut self, buf: &[u8]) -> std::io::Result<usize> {
            self.sent.extend_from_slice(buf);
            Ok(buf.len())
        }
        fn flush(&mut self) -> std::io::Result<()> {
            Ok(())
        }
    }

    fn peer(messages: &[Message]) -> Peer {
        Peer {
            inbox: std::io::Cursor::new(messages.iter().flat_map(encode).collect()),
            sent: Vec::new(),
        }
    }

    #[test]
    fn the_handshake_refuses_another_protocol_by_name() {
        let hk_welcome = Message::Welcome(Welcome {
            protocol: None,
            version: 1,
            server: "octorm-hk-bridge".into(),
            env: None,
        });
        let mut p = peer(&[hk_welcome]);
        let e = client_handshake(&mut p, "", "me").unwrap_err();
        assert!(e.is_refusal(), "{e}");
        assert!(e.to_string().contains("Hollow Knight protocol"), "{e}");
        // The server was told why.
        let hello_len = wire::payload_in(&p.sent).unwrap().1;
        let (told, _) = decode(&p.sent[hello_len..]).unwrap();
        assert!(matches!(
            told,
            Message::Error(ErrorMessage {
                code: ErrorCode::VersionMismatch,
                ..
            })
        ));

        let mut p = peer(&[Message::Welcome(Welcome {
            protocol: Some("game".into()),
            version: 2,
            server: "s".into(),
            env: Some(env_info()),
        })]);
        let e = client_handshake(&mut p, "", "me").unwrap_err();
        assert!(e.to_string().contains("version 2"), "{e}");

        let hk_hello = Message::Hello(Hello {
            protocol: None,
            version: 1,
            token: String::new(),
            client: "octorm (hollow knight)".into(),
        });
        let mut p = peer(&[hk_hello]);
        let e = server_handshake(&mut p, None, "s", &env_info()).unwrap_err();
        assert!(e.to_string().contains("game protocol"), "{e}");

        let mut p = peer(&[every_message()[0].clone()]);
        let e = server_handshake(&mut p, Some("other"), "s", &env_info()).unwrap_err();
        assert!(e.is_refusal() && e.to_string().contains("token"), "{e}");
        let mut p = peer(&[every_message()[0].clone()]);
        assert!(server_handshake(&mut p, Some("t"), "s", &env_info()).is_ok());
    }
}
