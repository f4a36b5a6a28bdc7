//! The Hollow Knight environment against scripted game bridges: real TCP on 127.0.0.1 with an
//! ephemeral port, the bridge side written with the crate's protocol functions, so the trainer
//! side ([`HollowKnightEnv`]) runs exactly as it does against the real bridge. Every socket has
//! a timeout and every loop a bound, so a broken build fails instead of hanging.

use octorm::config::{EnvKind, EnvSection};
use octorm::env::hollow_knight::events::{Event, LogTail, parse_line};
use octorm::env::hollow_knight::protocol::{
    self, ErrorCode, ErrorMessage, FrameEncoding, GameConfig, Message, ProtocolError,
};
use octorm::env::hollow_knight::{HollowKnightEnv, KEYS};
use octorm::env::{Action, ActionSpace, Env, EnvError, Frame};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use std::io::Write;
use std::net::{TcpListener, TcpStream};
use std::thread::JoinHandle;
use std::time::{Duration, Instant};

const TOKEN: &str = "secret-token";
const W: u32 = 8;
const H: u32 = 6;
/// No socket wait in these tests is longer.
const WAIT: Duration = Duration::from_secs(5);

fn game(encoding: FrameEncoding) -> GameConfig {
    GameConfig {
        fps: 9.0,
        width: W,
        height: H,
        encoding,
        keys: KEYS.iter().map(|k| k.to_lowercase()).collect(),
        boss: "Mawlek".into(),
    }
}

fn config(address: &str) -> EnvSection {
    EnvSection {
        kind: EnvKind::HollowKnight,
        address: address.to_string(),
        token: Some(TOKEN.into()),
        connect_timeout_secs: 2.0,
        step_timeout_secs: 2.0,
        reset_timeout_secs: 2.0,
        reconnect_attempts: 3,
        reconnect_backoff_secs: 0.02,
        reconnect_max_secs: 5.0,
        ..EnvSection::default()
    }
}

/// The frame a scripted bridge sends as its `i`th: every byte `i`, but a gradient in red so
/// rows and columns are distinguishable.
fn frame(i: u64) -> Frame {
    let mut f = Frame::new(W as usize, H as usize);
    for (p, px) in f.data.chunks_exact_mut(3).enumerate() {
        px.copy_from_slice(&[p as u8, i as u8, 255 - i as u8]);
    }
    f
}

fn observation(i: u64, encoding: FrameEncoding, events: Vec<Event>, hp: i64) -> Message {
    let f = frame(i);
    let bytes = match encoding {
        FrameEncoding::Rgb8 => f.data,
        FrameEncoding::Png => protocol::encode_png(&f).unwrap(),
    };
    Message::Observation(protocol::Observation {
        frame_index: i,
        width: W,
        height: H,
        encoding,
        events,
        hp,
        terminated: false,
        truncated: false,
        win: false,
        frame: bytes,
    })
}

/// A listener on an ephemeral loopback port and its address.
fn listen() -> (TcpListener, String) {
    let l = TcpListener::bind("127.0.0.1:0").unwrap();
    let addr = l.local_addr().unwrap().to_string();
    (l, addr)
}

/// Accepts one connection within [`WAIT`], or `None`.
fn accept(l: &TcpListener) -> Option<TcpStream> {
    l.set_nonblocking(true).unwrap();
    let deadline = Instant::now() + WAIT;
    while Instant::now() < deadline {
        match l.accept() {
            Ok((s, _)) => {
                s.set_nonblocking(false).unwrap();
                s.set_read_timeout(Some(WAIT)).unwrap();
                s.set_write_timeout(Some(WAIT)).unwrap();
                return Some(s);
            }
            Err(e) if e.kind() == std::io::ErrorKind::WouldBlock => {
                std::thread::sleep(Duration::from_millis(5))
            }
            Err(e) => panic!("accept: {e}"),
        }
    }
    None
}

/// Accepts and completes the handshake as a bridge with [`TOKEN`].
fn accept_bridge(l: &TcpListener, g: &GameConfig) -> TcpStream {
    let mut s = accept(l).expect("the trainer connects");
    protocol::server_handshake(&mut s, Some(TOKEN), "scripted-bridge", g).expect("handshake");
    s
}

fn expect_reset(s: &mut TcpStream) {
    match protocol::read_skipping_heartbeats(s).unwrap() {
        Message::Reset(_) => {}
        m => panic!("expected Reset, got {m:?}"),
    }
}

fn expect_step(s: &mut TcpStream) -> u32 {
    match protocol::read_skipping_heartbeats(s).unwrap() {
        Message::Step(st) => st.keys,
        m => panic!("expected Step, got {m:?}"),
    }
}

fn send(s: &mut TcpStream, m: &Message) {
    protocol::write_message(s, m).unwrap();
}

fn bridge<T: Send + 'static>(
    f: impl FnOnce(TcpListener) -> T + Send + 'static,
) -> (String, JoinHandle<T>) {
    let (l, addr) = listen();
    (addr, std::thread::spawn(move || f(l)))
}

fn hit(name: &str, hp: i64, delta: i64) -> Event {
    Event::EnemyHealthChange {
        name: name.into(),
        hp,
        delta,
    }
}

fn scene(s: &str) -> Event {
    Event::SceneChanged { scene: s.into() }
}

fn keys(m: u64) -> Action {
    Action::MultiBinary(m)
}

/// One step's expected outcome: reward, life lost, terminated.
type Expect = (f32, bool, bool);

#[test]
fn scripted_fights_give_the_reference_rewards_life_loss_end_and_win() {
    // Fight 1, won: each step's events and what the trainer must make of them.
    let won: Vec<(Vec<Event>, Expect)> = vec![
        // A nail hit on the boss: 32 / 32.
        (vec![hit("Mawlek Body", 718, -32)], (1.0, false, false)),
        // A hit on a minion (0.3 * 20 / 32) in the step the player is hit: a life loss.
        (
            vec![
                hit("Mawlek Head", 80, -20),
                Event::DamageTaken { hp: 8, damage: -1 },
            ],
            (0.1875, true, false),
        ),
        // A heal of one mask: +2; an enemy regaining health: nothing.
        (
            vec![
                Event::Heal { hp: 9, amount: 1 },
                hit("Mawlek Body", 750, 32),
            ],
            (2.0, false, false),
        ),
        // Spawns, unknown events, a scene that is not the hub: nothing.
        (
            vec![
                Event::EnableEnemy {
                    name: "Mawlek Arm".into(),
                    hp: 50,
                },
                Event::Unknown {
                    tag: "BossPhase".into(),
                    fields: vec!["2".into()],
                },
                scene("GG_Mawlek"),
            ],
            (0.0, false, false),
        ),
        // The killing blows, then back in the hub: the fight is over, alive.
        (
            vec![hit("Mawlek Body", 0, -64), scene("GG_Workshop")],
            (2.0, false, true),
        ),
    ];
    // Fight 2, lost: hit to 0 masks, then back in the hub.
    let lost: Vec<(Vec<Event>, Expect)> = vec![
        (
            vec![Event::DamageTaken { hp: 1, damage: -8 }],
            (0.0, true, false),
        ),
        (
            vec![Event::DamageTaken { hp: 0, damage: -1 }],
            (0.0, true, false),
        ),
        (vec![scene("GG_Workshop")], (0.0, false, true)),
    ];
    let script: Vec<Vec<Event>> = won
        .iter()
        .chain(&lost)
        .map(|(events, _)| events.clone())
        .collect();
    let won_len = won.len();
    let (addr, server) = bridge(move |l| {
        let mut s = accept_bridge(&l, &game(FrameEncoding::Rgb8));
        let mut received = Vec::new();
        let mut i = 0;
        for (n, events) in script.into_iter().enumerate() {
            if n == 0 || n == won_len {
                expect_reset(&mut s);
                send(&mut s, &observation(i, FrameEncoding::Rgb8, vec![], 9));
                i += 1;
            }
            received.push(expect_step(&mut s));
            send(&mut s, &observation(i, FrameEncoding::Rgb8, events, 9));
            i += 1;
        }
        received
    });

    let dir = tempfile::tempdir().unwrap();
    let token_file = dir.path().join("token");
    std::fs::write(&token_file, format!("  {TOKEN}\n")).unwrap();
    let mut cfg = config(&addr);
    cfg.token = None;
    cfg.token_file = Some(token_file);
    let mut env = HollowKnightEnv::new(&cfg).unwrap();
    assert_eq!(env.action_space(), ActionSpace::MultiBinary(8));
    assert_eq!(env.action_names(), ["W", "A", "S", "D", "J", "K", "L", "I"]);
    assert_eq!(env.frame_size(), (W as usize, H as usize));
    let described = env.describe();
    assert!(
        described.contains("boss Mawlek") && described.contains("8x6 rgb8"),
        "{described}"
    );
    assert!(matches!(env.step(&keys(0)), Err(EnvError::NotReset)));

    let mut sent = Vec::new();
    let mut frame_index = 0;
    for (fight, expected_win) in [(&won, true), (&lost, false)] {
        let obs = env.reset(None).unwrap();
        assert_eq!(obs.frame, frame(frame_index));
        assert_eq!(env.last_win(), None);
        frame_index += 1;
        for (n, (_, (reward, life_lost, terminated))) in fight.iter().enumerate() {
            let mask = (n as u64 * 37 + 5) % 256;
            sent.push(mask as u32);
            let step = env.step(&keys(mask)).unwrap();
            assert!(
                (step.reward - reward).abs() < 1e-6,
                "step {n}: reward {} != {reward}",
                step.reward
            );
            assert_eq!(step.life_lost, *life_lost, "step {n}: life lost");
            assert_eq!(step.terminated, *terminated, "step {n}: terminated");
            assert!(!step.truncated);
            assert_eq!(step.observation.frame, frame(frame_index));
            frame_index += 1;
        }
        assert_eq!(env.last_win(), Some(expected_win));
        assert!(matches!(env.step(&keys(0)), Err(EnvError::NotReset)));
    }
    assert_eq!(env.hp(), 0);
    assert_eq!(
        server.join().unwrap(),
        sent,
        "the bridge got the masks sent"
    );
    assert_eq!(env.reconnects(), 0);
}

#[test]
fn png_frames_and_the_bridges_own_flags() {
    let (addr, server) = bridge(move |l| {
        let g = game(FrameEncoding::Png);
        let mut s = accept_bridge(&l, &g);
        // Episode 1: the bridge truncates (its watchdog).
        expect_reset(&mut s);
        send(&mut s, &observation(0, FrameEncoding::Png, vec![], 5));
        expect_step(&mut s);
        let Message::Observation(mut o) = observation(1, FrameEncoding::Png, vec![], 5) else {
            unreachable!()
        };
        o.truncated = true;
        send(&mut s, &Message::Observation(o));
        // Episode 2: heartbeats between messages; the bridge ends the fight without a hub
        // event and says it was won.
        expect_reset(&mut s);
        send(&mut s, &Message::Heartbeat(protocol::Heartbeat {}));
        send(&mut s, &observation(2, FrameEncoding::Png, vec![], 5));
        expect_step(&mut s);
        send(&mut s, &Message::Heartbeat(protocol::Heartbeat {}));
        let Message::Observation(mut o) = observation(3, FrameEncoding::Png, vec![], 5) else {
            unreachable!()
        };
        o.terminated = true;
        o.win = true;
        send(&mut s, &Message::Observation(o));
        // The trainer's Bye when it is dropped.
        protocol::read_skipping_heartbeats(&mut s).unwrap()
    });
    let mut env = HollowKnightEnv::new(&config(&addr)).unwrap();
    assert!(env.describe().contains("png"));
    assert_eq!(env.reset(None).unwrap().frame, frame(0));
    let step = env.step(&keys(0b1000_0001)).unwrap();
    assert!(step.truncated && !step.terminated);
    assert_eq!(step.observation.frame, frame(1));
    assert_eq!(env.last_win(), None);
    assert_eq!(env.reset(None).unwrap().frame, frame(2));
    // Keys outside the 8-bit mask and discrete actions are refused before anything is sent.
    for bad in [keys(256), Action::Discrete(1)] {
        assert!(matches!(
            env.step(&bad),
            Err(EnvError::InvalidAction { .. })
        ));
    }
    let step = env.step(&keys(0)).unwrap();
    assert!(step.terminated && !step.truncated);
    assert_eq!(env.last_win(), Some(true));
    drop(env);
    match server.join().unwrap() {
        Message::Bye(b) => assert!(b.reason.contains("closing"), "{b:?}"),
        m => panic!("expected Bye, got {m:?}"),
    }
}

#[test]
fn wrong_token_is_refused_on_both_sides_without_retrying() {
    let (addr, server) = bridge(move |l| {
        let mut s = accept(&l).unwrap();
        let refused = protocol::server_handshake(
            &mut s,
            Some(TOKEN),
            "scripted-bridge",
            &game(FrameEncoding::Rgb8),
        );
        drop(s);
        // A refusal must not be retried: no second connection comes.
        l.set_nonblocking(true).unwrap();
        std::thread::sleep(Duration::from_millis(300));
        let again = l.accept().is_ok();
        (refused, again)
    });
    let mut cfg = config(&addr);
    cfg.token = Some("not-the-token".into());
    let started = Instant::now();
    let err = HollowKnightEnv::new(&cfg).err().expect("refused");
    let text = format!(
        "{err}: {}",
        std::error::Error::source(&err).map_or(String::new(), |s| s.to_string())
    );
    assert!(
        text.contains("refused this trainer")
            && text.contains("bad_token")
            && text.contains("does not match"),
        "{text}"
    );
    assert!(started.elapsed() < Duration::from_secs(2));
    let (refused, again) = server.join().unwrap();
    match refused {
        Err(ProtocolError::Refused { code, message }) => {
            assert_eq!(code, ErrorCode::BadToken);
            assert!(message.contains("does not match"), "{message}");
        }
        r => panic!("the bridge should refuse, got {r:?}"),
    }
    assert!(!again, "the trainer retried after a refusal");
}

#[test]
fn wrong_version_is_refused_on_both_sides() {
    // A trainer of another version, against the bridge's handshake.
    let (addr, server) = bridge(move |l| {
        let mut s = accept(&l).unwrap();
        protocol::server_handshake(&mut s, None, "scripted-bridge", &game(FrameEncoding::Rgb8))
    });
    let mut c = TcpStream::connect(&addr).unwrap();
    c.set_read_timeout(Some(WAIT)).unwrap();
    send(
        &mut c,
        &Message::Hello(protocol::Hello {
            version: 99,
            token: String::new(),
            client: "future-trainer".into(),
        }),
    );
    match protocol::read_message(&mut c).unwrap() {
        Message::Error(ErrorMessage { code, message }) => {
            assert_eq!(code, ErrorCode::VersionMismatch);
            assert!(
                message.contains("version 99") && message.contains("version 1"),
                "{message}"
            );
        }
        m => panic!("expected Error, got {m:?}"),
    }
    assert!(
        matches!(protocol::read_message(&mut c), Err(ProtocolError::Closed)),
        "the bridge closes"
    );
    assert!(matches!(
        server.join().unwrap(),
        Err(ProtocolError::Refused {
            code: ErrorCode::VersionMismatch,
            ..
        })
    ));

    // A bridge of another version, against the trainer.
    let (addr, server) = bridge(move |l| {
        let mut s = accept(&l).unwrap();
        let hello = protocol::read_message(&mut s).unwrap();
        send(
            &mut s,
            &Message::Welcome(protocol::Welcome {
                version: 2,
                server: "future-bridge".into(),
                game: game(FrameEncoding::Rgb8),
            }),
        );
        (hello, protocol::read_message(&mut s).unwrap())
    });
    let err = HollowKnightEnv::new(&config(&addr)).err().expect("refused");
    let text = format!("{err}: {}", std::error::Error::source(&err).unwrap());
    assert!(
        text.contains("future-bridge") && text.contains("version 2") && text.contains("version 1"),
        "{text}"
    );
    let (hello, reply) = server.join().unwrap();
    assert!(
        matches!(hello, Message::Hello(h) if h.version == protocol::PROTOCOL_VERSION && h.token == TOKEN)
    );
    match reply {
        Message::Error(e) => {
            assert_eq!(e.code, ErrorCode::VersionMismatch);
            assert!(e.message.contains("version 2"), "{}", e.message);
        }
        m => panic!("the trainer should answer Error, got {m:?}"),
    }
}

#[test]
fn a_dropped_connection_truncates_the_episode_and_reset_reconnects() {
    let (addr, server) = bridge(move |l| {
        let g = game(FrameEncoding::Rgb8);
        // Connection 1: two good steps, then it goes away with a step unanswered.
        let mut s = accept_bridge(&l, &g);
        expect_reset(&mut s);
        send(&mut s, &observation(0, FrameEncoding::Rgb8, vec![], 9));
        expect_step(&mut s);
        send(
            &mut s,
            &observation(
                1,
                FrameEncoding::Rgb8,
                vec![hit("Mawlek Body", 700, -32)],
                9,
            ),
        );
        expect_step(&mut s);
        drop(s);
        // Connection 2: the reset's answer stops half-way.
        let mut s = accept_bridge(&l, &g);
        expect_reset(&mut s);
        let bytes = protocol::encode(&observation(2, FrameEncoding::Rgb8, vec![], 9));
        s.write_all(&bytes[..bytes.len() / 2]).unwrap();
        drop(s);
        // Connection 3: a reset, then garbage in answer to a step.
        let mut s = accept_bridge(&l, &g);
        expect_reset(&mut s);
        send(&mut s, &observation(3, FrameEncoding::Rgb8, vec![], 9));
        expect_step(&mut s);
        s.write_all(&[6, 0, 0, 0, 42, 1, 0, 0, 0, b'x']).unwrap();
        // Connection 4: a whole fight.
        let mut s4 = accept_bridge(&l, &g);
        drop(s);
        expect_reset(&mut s4);
        send(&mut s4, &observation(4, FrameEncoding::Rgb8, vec![], 9));
        expect_step(&mut s4);
        send(
            &mut s4,
            &observation(
                5,
                FrameEncoding::Rgb8,
                vec![hit("Mawlek Body", 0, -64), scene("GG_Workshop")],
                9,
            ),
        );
    });
    let mut env = HollowKnightEnv::new(&config(&addr)).unwrap();
    env.reset(None).unwrap();
    assert_eq!(env.step(&keys(1)).unwrap().reward, 1.0);
    let step = env.step(&keys(2)).unwrap();
    assert!(step.truncated && !step.terminated && !step.life_lost);
    assert_eq!(step.reward, 0.0);
    assert_eq!(step.observation.frame, frame(1), "the last frame stands in");
    assert!(matches!(env.step(&keys(0)), Err(EnvError::NotReset)));

    // Reconnects (2), the reset is cut, reconnects again (3).
    assert_eq!(env.reset(None).unwrap().frame, frame(3));
    assert_eq!(env.reconnects(), 2);
    let step = env.step(&keys(3)).unwrap();
    assert!(step.truncated);

    assert_eq!(env.reset(None).unwrap().frame, frame(4));
    let step = env.step(&keys(0)).unwrap();
    assert!(step.terminated && step.reward == 2.0);
    assert_eq!(env.last_win(), Some(true));
    assert_eq!(env.reconnects(), 3);
    server.join().unwrap();

    let notes = env.notes().join("\n");
    for needle in [
        "connection lost during a step: the connection was closed",
        "message truncated",
        "unknown message tag 42",
        "reconnected to",
    ] {
        assert!(
            notes.contains(needle),
            "no `{needle}` in the notes:\n{notes}"
        );
    }
}

#[test]
fn reconnection_gives_up_within_its_bounds() {
    // Nothing listens: the first connect fails after 1 + 3 attempts.
    let (l, addr) = listen();
    drop(l);
    let started = Instant::now();
    let err = HollowKnightEnv::new(&config(&addr))
        .err()
        .expect("unreachable");
    let text = err.to_string();
    assert!(
        text.contains("after 4 attempts") && text.contains(&addr),
        "{text}"
    );
    // The OS's reason comes through (Linux: "Connection refused").
    assert!(text.contains("refused"), "{text}");
    assert!(started.elapsed() < Duration::from_secs(3));

    // The bridge goes away for good: the step truncates, the reset gives up.
    let (addr, server) = bridge(move |l| {
        let mut s = accept_bridge(&l, &game(FrameEncoding::Rgb8));
        expect_reset(&mut s);
        send(&mut s, &observation(0, FrameEncoding::Rgb8, vec![], 9));
    });
    let mut cfg = config(&addr);
    cfg.reconnect_attempts = 2;
    // Built the way the commands build it.
    let mut env = octorm::env::make(&cfg).unwrap();
    env.reset(None).unwrap();
    server.join().unwrap();
    assert!(env.step(&keys(0)).unwrap().truncated);
    let started = Instant::now();
    let err = env.reset(None).unwrap_err();
    assert!(err.to_string().contains("after 3 attempts"), "{err}");
    assert!(started.elapsed() < Duration::from_secs(3));
}

/// A bridge that answers the Hello with `bytes` and closes.
fn bridge_answering(bytes: Vec<u8>) -> (String, JoinHandle<()>) {
    bridge(move |l| {
        let mut s = accept(&l).unwrap();
        let _ = protocol::read_message(&mut s).unwrap();
        let _ = s.write_all(&bytes);
    })
}

#[test]
fn oversized_truncated_and_malformed_messages_are_clear_errors() {
    let welcome = |header: &[u8]| {
        let mut v = ((5 + header.len()) as u32).to_le_bytes().to_vec();
        v.push(2);
        v.extend_from_slice(&(header.len() as u32).to_le_bytes());
        v.extend_from_slice(header);
        v
    };
    let mut truncated = protocol::encode(&Message::Welcome(protocol::Welcome {
        version: 1,
        server: "s".into(),
        game: game(FrameEncoding::Rgb8),
    }));
    truncated.truncate(truncated.len() - 3);
    let cases: Vec<(Vec<u8>, &str)> = vec![
        (
            (64u32 << 20).to_le_bytes().to_vec(),
            "message of 67108864 bytes is over the limit of 33554432 bytes",
        ),
        (truncated, "message truncated"),
        (welcome(b"{\"version\":1,"), "malformed Welcome header"),
        (
            welcome(b"{\"version\":1}"),
            "malformed Welcome header: missing field `game`",
        ),
        (vec![3, 0, 0, 0], "shorter than the 5-byte minimum"),
        (vec![1, 2], "message truncated: expected 4 bytes, got 2"),
        (vec![], "the connection was closed"),
    ];
    for (bytes, needle) in cases {
        let (addr, server) = bridge_answering(bytes);
        let mut cfg = config(&addr);
        cfg.reconnect_attempts = 0;
        let err = HollowKnightEnv::new(&cfg).err().expect("an error");
        assert!(err.to_string().contains(needle), "`{needle}` not in: {err}");
        server.join().unwrap();
    }

    // And the bridge's side: a trainer that sends junk gets an Error back saying why.
    let cases: Vec<(Vec<u8>, &str)> = vec![
        (u32::MAX.to_le_bytes().to_vec(), "over the limit"),
        (
            vec![8, 0, 0, 0, 1, 2, 0, 0, 0, b'{', b'}'],
            "message truncated",
        ),
        (
            vec![6, 0, 0, 0, 1, 1, 0, 0, 0, b'{'],
            "malformed Hello header",
        ),
        (
            vec![6, 0, 0, 0, 200, 1, 0, 0, 0, b'x'],
            "unknown message tag 200",
        ),
        (
            protocol::encode(&Message::Reset(protocol::Reset {})),
            "expected Hello, got Reset",
        ),
    ];
    for (bytes, needle) in cases {
        let (addr, server) = bridge(move |l| {
            let mut s = accept(&l).unwrap();
            protocol::server_handshake(&mut s, None, "b", &game(FrameEncoding::Rgb8))
        });
        let mut c = TcpStream::connect(&addr).unwrap();
        c.set_read_timeout(Some(WAIT)).unwrap();
        c.write_all(&bytes).unwrap();
        // A frame cut short only ends when the sender stops writing.
        c.shutdown(std::net::Shutdown::Write).unwrap();
        match protocol::read_message(&mut c).unwrap() {
            Message::Error(e) => {
                assert_eq!(e.code, ErrorCode::BadRequest);
                assert!(
                    e.message.contains(needle),
                    "`{needle}` not in: {}",
                    e.message
                );
            }
            m => panic!("expected Error, got {m:?}"),
        }
        assert!(matches!(
            server.join().unwrap(),
            Err(ProtocolError::Refused { .. })
        ));
    }
}

/// Valid messages of every kind, the seeds the fuzzer mutates.
fn corpus() -> Vec<Vec<u8>> {
    let mut msgs = vec![
        Message::Hello(protocol::Hello {
            version: 1,
            token: "t".into(),
            client: "c".into(),
        }),
        Message::Welcome(protocol::Welcome {
            version: 1,
            server: "s".into(),
            game: game(FrameEncoding::Png),
        }),
        Message::Error(ErrorMessage {
            code: ErrorCode::NotReady,
            message: "m".into(),
        }),
        Message::Reset(protocol::Reset {}),
        Message::Step(protocol::Step { keys: 0xff }),
        Message::Heartbeat(protocol::Heartbeat {}),
        Message::Bye(protocol::Bye { reason: "r".into() }),
    ];
    let events = vec![
        hit("Mawlek Body", 10, -5),
        Event::DamageTaken { hp: 3, damage: -1 },
        Event::Unknown {
            tag: "X".into(),
            fields: vec![],
        },
    ];
    msgs.push(observation(0, FrameEncoding::Rgb8, events.clone(), 9));
    msgs.push(observation(1, FrameEncoding::Png, events, 9));
    msgs.iter().map(protocol::encode).collect()
}

#[test]
fn the_decoder_survives_100k_random_and_mutated_messages() {
    let started = Instant::now();
    let corpus = corpus();
    let mut rng = ChaCha8Rng::seed_from_u64(12);
    let (mut ok, mut errors) = (0u32, std::collections::BTreeMap::<String, u32>::new());
    const N: u32 = 120_000;
    for i in 0..N {
        let mut buf = if i % 4 == 0 {
            // Random bytes, often behind a plausible length prefix and tag.
            let n = rng.random_range(0..48);
            let mut b: Vec<u8> = (0..n).map(|_| rng.random()).collect();
            if rng.random_bool(0.5) && b.len() >= 5 {
                b[..4].copy_from_slice(&((n - 4) as u32).to_le_bytes());
                b[4] = rng.random_range(0..10);
            }
            b
        } else {
            corpus[rng.random_range(0..corpus.len())].clone()
        };
        // Up to four mutations of the kinds a broken or hostile peer produces.
        for _ in 0..rng.random_range(usize::from(i % 4 != 0)..=4) {
            if buf.is_empty() {
                buf.push(rng.random());
                continue;
            }
            let at = rng.random_range(0..buf.len());
            match rng.random_range(0..7) {
                0 => buf[at] ^= 1 << rng.random_range(0..8),
                1 => buf[at] = rng.random(),
                2 => buf.truncate(at),
                3 => buf.insert(at, rng.random()),
                4 => {
                    // A new length prefix or header length, small or huge.
                    let v: u32 = if rng.random_bool(0.5) {
                        rng.random_range(0..64)
                    } else {
                        rng.random()
                    };
                    let off = if rng.random_bool(0.5) { 0 } else { 5 };
                    if buf.len() >= off + 4 {
                        buf[off..off + 4].copy_from_slice(&v.to_le_bytes());
                    }
                }
                5 => {
                    // Keep the frame consistent after growing it, so the payload is parsed.
                    buf.extend((0..rng.random_range(1..8)).map(|_| rng.random::<u8>()));
                    if buf.len() >= 4 {
                        let n = (buf.len() - 4) as u32;
                        buf[..4].copy_from_slice(&n.to_le_bytes());
                    }
                }
                _ => {
                    buf.remove(at);
                    if rng.random_bool(0.5) && buf.len() >= 4 {
                        let n = (buf.len() - 4) as u32;
                        buf[..4].copy_from_slice(&n.to_le_bytes());
                    }
                }
            }
        }
        let decoded = protocol::decode(&buf);
        let read = protocol::read_message(&mut buf.as_slice());
        match (&decoded, &read) {
            (Ok((m, used)), Ok(r)) => {
                assert_eq!(m, r);
                assert!(*used <= buf.len());
                // Whatever decodes re-encodes to something that decodes the same.
                assert_eq!(&protocol::decode(&protocol::encode(m)).unwrap().0, m);
                if let Message::Observation(o) = m {
                    let _ = protocol::decode_frame(o);
                }
                ok += 1;
            }
            (Err(e), Err(_)) => {
                let text = e.to_string();
                assert!(!text.is_empty());
                let kind = format!("{e:?}");
                let kind = kind.split([' ', '(', '{']).next().unwrap().to_string();
                *errors.entry(kind).or_default() += 1;
            }
            (d, r) => panic!("decode and read_message disagree on {buf:?}: {d:?} vs {r:?}"),
        }
    }
    let elapsed = started.elapsed();
    eprintln!("{N} messages in {elapsed:?}: {ok} decoded, errors {errors:?}");
    assert!(
        ok > 1000,
        "too few messages survived mutation to test the decoder: {ok}"
    );
    for kind in [
        "Oversized",
        "TooShort",
        "Truncated",
        "HeaderOverrun",
        "UnknownTag",
        "MalformedHeader",
        "UnexpectedBlob",
        "BadBlob",
    ] {
        assert!(errors.contains_key(kind), "no {kind} among {errors:?}");
    }
    assert!(elapsed < Duration::from_secs(5), "fuzzing took {elapsed:?}");
}

#[test]
fn the_log_tail_follows_a_log_written_in_pieces() {
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("custom_log.log");
    std::fs::write(&path, b"0: HKRL Env Mod loaded\r\n").unwrap();
    let mut tail = LogTail::from_end(&path).unwrap();
    let lines: Vec<String> = (1..=200)
        .map(|i| match i % 5 {
            0 => format!("{i}: <SceneChanged>|<GG_Mawlek>\r\n"),
            1 => format!("{i}: <EnableEnemy>|<Mawlek Body>|<{}>\r\n", 1000 + i),
            2 => format!("{i}: <EnemyHealthChange>|<Mawlek Body>|<{i}>|<-21>\r\n"),
            3 => format!("{i}: <DamageTaken>|<{}>|<-1>\r\n", i % 9),
            _ => format!("{i}: <Heal>|<{}>|<1>\r\n", i % 9),
        })
        .collect();
    let bytes: Vec<u8> = lines.concat().into_bytes();
    let writer = {
        let path = path.clone();
        std::thread::spawn(move || {
            let mut f = std::fs::OpenOptions::new().append(true).open(path).unwrap();
            let mut rng = ChaCha8Rng::seed_from_u64(3);
            let mut at = 0;
            while at < bytes.len() {
                let n = rng.random_range(1..40).min(bytes.len() - at);
                f.write_all(&bytes[at..at + n]).unwrap();
                f.flush().unwrap();
                at += n;
                if rng.random_bool(0.3) {
                    std::thread::sleep(Duration::from_micros(200));
                }
            }
        })
    };
    let mut got = Vec::new();
    let deadline = Instant::now() + WAIT;
    while got.len() < lines.len() && Instant::now() < deadline {
        let read = tail.poll().unwrap();
        assert!(!read.restarted);
        got.extend(read.lines);
    }
    writer.join().unwrap();
    let want: Vec<&str> = lines.iter().map(|l| l.trim_end()).collect();
    assert_eq!(got, want);
    for (i, line) in got.iter().enumerate() {
        let parsed = parse_line(line).unwrap();
        assert_eq!(parsed.id, Some(i as u64 + 1));
        assert!(!matches!(parsed.event, Event::Unknown { .. }), "{line}");
    }
}

#[test]
fn the_config_selects_the_environment_and_checks_its_settings() {
    let text = r#"
[env]
kind = "hollow_knight"
address = "192.168.1.20:7799"
token_file = "hk-token.txt"
boss = "Pure Vessel"

[world_model]
modules = "visual"
"#;
    let cfg = octorm::config::parse("hk.toml", text, &[]).unwrap();
    assert_eq!(cfg.env.kind, EnvKind::HollowKnight);
    assert_eq!(cfg.env.address, "192.168.1.20:7799");
    assert_eq!(cfg.env.nail_damage, 32.0);
    assert_eq!(cfg.env.minor_enemy_weight, 0.3);
    assert_eq!(cfg.env.heal_reward, 2.0);
    assert_eq!(cfg.env.hub_scene, "GG_Workshop");
    // The resolved config is saved with the run and loads back the same.
    let saved = toml::to_string(&cfg).unwrap();
    assert_eq!(
        octorm::config::parse("saved.toml", &saved, &[]).unwrap(),
        cfg
    );

    let bad = r#"
[env]
kind = "hollow_knight"
address = "no-port"
token = "a"
token_file = "b"
nail_damage = 0
reconnect_max_secs = -1
"#;
    let err = octorm::config::parse("bad.toml", bad, &[])
        .unwrap_err()
        .to_string();
    for needle in [
        "env.address",
        "host:port",
        "env.token_file",
        "not both",
        "env.nail_damage",
        "env.reconnect_max_secs",
    ] {
        assert!(err.contains(needle), "`{needle}` not in:\n{err}");
    }
}

#[test]
fn octorm_env_plays_a_scripted_bridge() {
    // The real binary against a bridge that ends a fight every 7 steps, one boss hit a step.
    let (addr, server) = bridge(move |l| {
        let mut s = accept_bridge(&l, &game(FrameEncoding::Rgb8));
        let (mut i, mut in_fight, mut masks) = (0u64, 0u32, Vec::new());
        loop {
            let msg = match protocol::read_skipping_heartbeats(&mut s) {
                Ok(m) => m,
                Err(_) => return masks,
            };
            let events = match msg {
                Message::Reset(_) => {
                    in_fight = 0;
                    vec![]
                }
                Message::Step(st) => {
                    masks.push(st.keys);
                    in_fight += 1;
                    let mut e = vec![hit("Mawlek Body", 100, -32)];
                    if in_fight == 7 {
                        e.push(scene("GG_Workshop"));
                    }
                    e
                }
                Message::Bye(_) => return masks,
                m => panic!("unexpected {m:?}"),
            };
            send(&mut s, &observation(i, FrameEncoding::Rgb8, events, 9));
            i += 1;
        }
    });
    let dir = tempfile::tempdir().unwrap();
    let cfg = dir.path().join("hk.toml");
    std::fs::write(
        &cfg,
        format!(
            "[env]\nkind = \"hollow_knight\"\naddress = \"{addr}\"\ntoken = \"{TOKEN}\"\n\n[world_model]\nmodules = \"visual\"\n"
        ),
    )
    .unwrap();
    let out = std::process::Command::new(env!("CARGO_BIN_EXE_octorm"))
        .args(["env", "--config", cfg.to_str().unwrap(), "--steps", "20"])
        .output()
        .unwrap();
    let stdout = String::from_utf8_lossy(&out.stdout);
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert!(out.status.success(), "stdout:\n{stdout}\nstderr:\n{stderr}");
    assert!(stdout.contains("Hollow Knight, boss Mawlek"), "{stdout}");
    assert!(
        stdout.contains("episodes finished: 2 (returns 7, 7)"),
        "{stdout}"
    );
    let masks = server.join().unwrap();
    assert_eq!(masks.len(), 20);
    assert!(masks.iter().all(|&m| m < 256));
}

/// A short training run against a scripted bridge whose first connection drops mid-episode:
/// the episode closes as truncated, the environment reconnects, training finishes, the run
/// log says what happened, and the replay holds every step.
#[test]
fn training_survives_a_dropped_connection_with_its_replay_intact() {
    let (addr, server) = bridge(move |l| {
        let mut connections = 0;
        while let Some(mut s) = accept(&l) {
            protocol::server_handshake(
                &mut s,
                Some(TOKEN),
                "scripted-bridge",
                &game(FrameEncoding::Rgb8),
            )
            .expect("handshake");
            connections += 1;
            let (mut i, mut in_fight) = (0u64, 0u32);
            while let Ok(msg) = protocol::read_skipping_heartbeats(&mut s) {
                let events = match msg {
                    Message::Reset(_) => {
                        in_fight = 0;
                        vec![]
                    }
                    Message::Step(_) => {
                        in_fight += 1;
                        let mut e = vec![hit("Mawlek Body", 100, -32)];
                        if in_fight == 9 {
                            e.push(scene("GG_Workshop"));
                        }
                        e
                    }
                    Message::Bye(_) => return connections,
                    m => panic!("unexpected {m:?}"),
                };
                // The first connection dies in the middle of its 4th step of its 3rd fight.
                if connections == 1 && i == 2 * 10 + 4 {
                    drop(s);
                    break;
                }
                send(&mut s, &observation(i, FrameEncoding::Rgb8, events, 9));
                i += 1;
            }
        }
        connections
    });
    let dir = tempfile::tempdir().unwrap();
    let cfg = dir.path().join("hk.toml");
    std::fs::write(
        &cfg,
        format!(
            "[env]\nkind = \"hollow_knight\"\naddress = \"{addr}\"\ntoken = \"{TOKEN}\"\nimage_size = 16\nreconnect_backoff_secs = 0.05\n\n\
             [world_model]\nmodules = \"visual\"\nvisual_stages = 2\nvisual_channels = 4\nd_model = 32\nffn_hidden = 64\nnum_heads = 2\nmax_seq_len = 16\n\n\
             [agent]\nhidden = 32\nlayers = 1\n\n\
             [train]\ntotal_steps = 80\nwarmup_steps = 40\nbatch_size = 4\nbatch_length = 8\nimagine_batch_size = 8\nimagine_context = 2\nimagine_horizon = 4\nenv_context = 4\ntrain_ratio = 0.25\nreplay_capacity = 500\ncheckpoint_every = 1000\n\n\
             [logging]\nlog_every = 10\n"
        ),
    )
    .unwrap();
    let run_dir = dir.path().join("run");
    let out = std::process::Command::new(env!("CARGO_BIN_EXE_octorm"))
        .args([
            "train",
            "--config",
            cfg.to_str().unwrap(),
            "--device",
            "flex",
            "--run-dir",
            run_dir.to_str().unwrap(),
        ])
        .output()
        .unwrap();
    let stdout = String::from_utf8_lossy(&out.stdout);
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert!(out.status.success(), "stdout:\n{stdout}\nstderr:\n{stderr}");
    assert!(stdout.contains("finished after 80 env steps"), "{stdout}");
    let log = std::fs::read_to_string(run_dir.join("train.log")).unwrap();
    assert!(
        log.contains("env at step") && log.contains("reconnect"),
        "{log}"
    );
    let metrics = std::fs::read_to_string(run_dir.join("metrics.jsonl")).unwrap();
    let episodes: Vec<serde_json::Value> = metrics
        .lines()
        .map(|l| serde_json::from_str::<serde_json::Value>(l).unwrap())
        .filter(|v| v["kind"] == "episode")
        .collect();
    assert!(episodes.len() >= 3, "{metrics}");
    // Two whole fights (9 hits each) before the drop, then the cut one.
    assert_eq!(
        episodes[0]["episode/return"].as_f64(),
        Some(9.0),
        "{metrics}"
    );
    assert_eq!(
        episodes[2]["episode/return"].as_f64(),
        Some(3.0),
        "{metrics}"
    );
    assert_eq!(
        episodes[2]["episode/length"].as_f64(),
        Some(4.0),
        "{metrics}"
    );
    let ckpt = run_dir.join("checkpoints/step-000000080");
    let ix = octorm::replay::chunks::read_index(&ckpt).unwrap();
    assert_eq!((ix.pushed, ix.len), (80, 80));
    drop(out);
    assert_eq!(server.join().unwrap(), 2);
}

/// The six boss configs parse, name the reference's boss (whose enemies the reward knows) and
/// as many objects as the paper's table.
#[test]
fn every_boss_config_matches_the_papers_table() {
    let csv = std::fs::read_to_string(concat!(
        env!("CARGO_MANIFEST_DIR"),
        "/../shared/reference/hollow_knight.csv"
    ))
    .unwrap_or_else(|_| {
        // CI's checkout has shared/ beside it; a standalone clone carries the same numbers here.
        "boss,num_objects\nGod Tamer,4\nHornet Protector,2\nMage Lord,3\nMantis Lords,3\nMawlek,3\nPure Vessel,2\n"
            .to_string()
    });
    let header: Vec<&str> = csv.lines().next().unwrap().split(',').collect();
    let k_col = header.iter().position(|h| *h == "num_objects").unwrap();
    let mut seen = 0;
    for line in csv.lines().skip(1) {
        let cols: Vec<&str> = line.split(',').collect();
        let file = cols[0].to_lowercase().replace(' ', "_");
        let path = format!("hollow_knight/{file}.toml");
        let loaded = octorm::config::load(&path, &[]).unwrap_or_else(|e| panic!("{path}: {e}"));
        let c = &loaded.config;
        assert_eq!(c.env.kind, octorm::config::EnvKind::HollowKnight, "{path}");
        assert_eq!(
            c.objects.names.len(),
            cols[k_col].parse::<usize>().unwrap(),
            "{path}"
        );
        assert!(
            octorm::env::hollow_knight::reward::major_enemies(&c.env.boss).is_some(),
            "{path}: boss {}",
            c.env.boss
        );
        seen += 1;
    }
    assert!(seen >= 6);
}

/// Making a boss's annotation set: `octorm annotate` with a Hollow Knight config collects its
/// frames through the bridge (random keys, fights reset by the bridge), proposes masks and
/// writes the set for a person to check and correct.
#[test]
fn annotate_records_a_boss_annotation_set_through_the_bridge() {
    let (addr, server) = bridge(move |l| {
        let mut s = accept_bridge(&l, &game(FrameEncoding::Rgb8));
        let (mut i, mut in_fight, mut resets) = (0u64, 0u32, 0u32);
        loop {
            let events = match protocol::read_skipping_heartbeats(&mut s) {
                Ok(Message::Reset(_)) => {
                    resets += 1;
                    in_fight = 0;
                    vec![]
                }
                Ok(Message::Step(_)) => {
                    in_fight += 1;
                    let mut e = vec![hit("Mawlek Body", 100, -32)];
                    if in_fight == 15 {
                        e.push(scene("GG_Workshop"));
                    }
                    e
                }
                Ok(Message::Bye(_)) | Err(_) => return resets,
                Ok(m) => panic!("unexpected {m:?}"),
            };
            send(&mut s, &observation(i, FrameEncoding::Rgb8, events, 9));
            i += 1;
        }
    });
    let dir = tempfile::tempdir().unwrap();
    let cfg = dir.path().join("hk.toml");
    std::fs::write(
        &cfg,
        format!(
            "[env]\nkind = \"hollow_knight\"\naddress = \"{addr}\"\ntoken = \"{TOKEN}\"\n\n[objects]\nnames = [\"knight\", \"boss\"]\n"
        ),
    )
    .unwrap();
    let out_dir = dir.path().join("annotations/mawlek");
    let out = std::process::Command::new(env!("CARGO_BIN_EXE_octorm"))
        .args([
            "annotate",
            "--config",
            cfg.to_str().unwrap(),
            "--out",
            out_dir.to_str().unwrap(),
            "--frames",
            "12",
            "--episodes",
            "3",
            "--stride",
            "3",
        ])
        .output()
        .unwrap();
    let stdout = String::from_utf8_lossy(&out.stdout);
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert!(out.status.success(), "stdout:\n{stdout}\nstderr:\n{stderr}");
    let frames = std::fs::read_dir(out_dir.join("frames")).unwrap().count();
    let masks = std::fs::read_dir(out_dir.join("masks")).unwrap().count();
    assert_eq!((frames, masks), (12, 12), "{stdout}");
    let objects = std::fs::read_to_string(out_dir.join("objects.toml")).unwrap();
    assert!(
        objects.contains("knight") && objects.contains("boss"),
        "{objects}"
    );
    // The frames came from more than one fight: the bridge was asked to reset between them.
    assert!(server.join().unwrap() >= 2);
}

/// A hostile bridge against the trainer's deadlines: one that answers the Hello with Heartbeats
/// forever, one that trickles its Welcome a byte at a time, and one that says nothing each hold
/// the connection for the connect timeout at most (1 s here), and the error says what timed out
/// and after how long; a bridge that trickles an Observation cannot stretch a step either.
#[test]
fn stalling_bridges_meet_a_deadline_however_their_bytes_arrive() {
    let stall = |behaviour: &'static str| {
        bridge(move |l| {
            let Some(mut s) = accept(&l) else { return };
            let _ = protocol::read_message(&mut s);
            let started = Instant::now();
            let welcome = protocol::encode(&Message::Welcome(protocol::Welcome {
                version: protocol::PROTOCOL_VERSION,
                server: "slow".into(),
                game: game(FrameEncoding::Rgb8),
            }));
            while started.elapsed() < Duration::from_secs(8) {
                let sent = match behaviour {
                    "heartbeats" => {
                        protocol::write_message(&mut s, &Message::Heartbeat(protocol::Heartbeat {}))
                            .is_ok()
                    }
                    "trickle" => {
                        let i = (started.elapsed().as_millis() / 100) as usize;
                        i >= welcome.len() || s.write_all(&welcome[i..i + 1]).is_ok()
                    }
                    _ => {
                        // Silent, until the trainer hangs up.
                        s.set_read_timeout(Some(Duration::from_millis(100)))
                            .unwrap();
                        !matches!(std::io::Read::read(&mut s, &mut [0u8; 1]), Ok(0))
                    }
                };
                if !sent {
                    return;
                }
                std::thread::sleep(Duration::from_millis(100));
            }
        })
    };
    for behaviour in ["heartbeats", "trickle", "silence"] {
        let (addr, server) = stall(behaviour);
        let mut cfg = config(&addr);
        cfg.connect_timeout_secs = 1.0;
        cfg.reconnect_attempts = 0;
        let started = Instant::now();
        let err = HollowKnightEnv::new(&cfg)
            .err()
            .expect("a stalled handshake");
        let took = started.elapsed();
        let text = err.to_string();
        assert!(
            took < Duration::from_secs(3),
            "{behaviour}: {took:?}: {text}"
        );
        assert!(
            text.contains("the handshake with the Hollow Knight bridge")
                && text.contains("longer than 1.0 s"),
            "{behaviour}: {text}"
        );
        server.join().unwrap();
    }

    // An Observation trickled after the Step: the step gives up at its own deadline.
    let (addr, server) = bridge(move |l| {
        let mut s = accept_bridge(&l, &game(FrameEncoding::Rgb8));
        expect_reset(&mut s);
        send(&mut s, &observation(0, FrameEncoding::Rgb8, vec![], 9));
        let _ = expect_step(&mut s);
        let bytes = protocol::encode(&observation(1, FrameEncoding::Rgb8, vec![], 9));
        for b in bytes.iter().take(60) {
            if s.write_all(std::slice::from_ref(b)).is_err() {
                return;
            }
            std::thread::sleep(Duration::from_millis(100));
        }
    });
    let mut cfg = config(&addr);
    cfg.step_timeout_secs = 1.0;
    cfg.reconnect_attempts = 0;
    let mut env = HollowKnightEnv::new(&cfg).unwrap();
    env.reset(None).unwrap();
    let started = Instant::now();
    let step = env.step(&keys(0)).unwrap();
    assert!(step.truncated, "a lost step truncates the episode");
    assert!(
        started.elapsed() < Duration::from_secs(3),
        "{:?}",
        started.elapsed()
    );
    server.join().unwrap();
}
