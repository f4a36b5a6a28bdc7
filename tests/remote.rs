//! The remote environment (`env.kind = "remote"`) against scripted game servers: real TCP on
//! 127.0.0.1 with an ephemeral port, the server side written with the crate's game-protocol
//! functions, so the trainer side ([`RemoteEnv`]) runs as it does against `python/octorm_env`.
//! Every socket has a timeout and every loop a bound, so a broken build fails instead of
//! hanging. The Python server itself is tested in `tests/remote_python.rs` and `python/tests`.

use octorm::config::{EnvKind, EnvSection, RemoteSection};
use octorm::env::hollow_knight::HollowKnightEnv;
use octorm::env::hollow_knight::protocol as hk;
use octorm::env::remote::protocol::{
    self, EnvInfo, ErrorCode, ErrorMessage, FrameEncoding, Message, SpaceSpec, WireAction,
};
use octorm::env::remote::{RemoteEnv, RemoteError};
use octorm::env::wire;
use octorm::env::{Action, ActionSpace, Env, EnvError};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use std::net::{TcpListener, TcpStream};
use std::thread::JoinHandle;
use std::time::{Duration, Instant};

const W: u32 = 8;
const H: u32 = 6;
/// No socket wait in these tests is longer.
const WAIT: Duration = Duration::from_secs(5);

fn info(space: SpaceSpec, lives: bool) -> EnvInfo {
    EnvInfo {
        name: "Scripted-v0".into(),
        action_space: space,
        width: W,
        height: H,
        encoding: FrameEncoding::Rgb8,
        fps: None,
        lives,
        objects: Vec::new(),
        max_episode_steps: None,
    }
}

fn discrete(n: u64) -> SpaceSpec {
    SpaceSpec::Discrete {
        n,
        names: Vec::new(),
    }
}

fn config(address: &str) -> EnvSection {
    EnvSection {
        kind: EnvKind::Remote,
        address: address.to_string(),
        connect_timeout_secs: 2.0,
        step_timeout_secs: 2.0,
        reset_timeout_secs: 2.0,
        reconnect_attempts: 3,
        reconnect_backoff_secs: 0.01,
        reconnect_max_secs: 5.0,
        ..EnvSection::default()
    }
}

fn obs(i: u64, reward: f64, terminated: bool, truncated: bool, lives: Option<i64>) -> Message {
    Message::Observation(protocol::Observation {
        frame_index: i,
        width: W,
        height: H,
        encoding: FrameEncoding::Rgb8,
        reward,
        terminated,
        truncated,
        lives,
        frame: vec![i as u8; (W * H * 3) as usize],
    })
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
                std::thread::sleep(Duration::from_millis(2))
            }
            Err(e) => panic!("accept: {e}"),
        }
    }
    None
}

fn server<T: Send + 'static>(
    f: impl FnOnce(TcpListener) -> T + Send + 'static,
) -> (String, JoinHandle<T>) {
    let l = TcpListener::bind("127.0.0.1:0").unwrap();
    let addr = l.local_addr().unwrap().to_string();
    (addr, std::thread::spawn(move || f(l)))
}

/// Accepts and completes the handshake for `game`.
fn accept_game(l: &TcpListener, game: &EnvInfo) -> Option<TcpStream> {
    let mut s = accept(l)?;
    protocol::server_handshake(&mut s, None, "scripted", game).ok()?;
    Some(s)
}

fn next(s: &mut TcpStream) -> Option<Message> {
    protocol::read_skipping_heartbeats(s).ok()
}

fn send(s: &mut TcpStream, m: &Message) {
    protocol::write_message(s, m).unwrap();
}

#[test]
fn episodes_keep_reward_terminated_truncated_and_lives_apart() {
    let game = info(discrete(3), true);
    let g = game.clone();
    let (addr, srv) = server(move |l| {
        let mut s = accept_game(&l, &g).unwrap();
        let mut seen = Vec::new();
        // Episode 1: two steps, a life lost on the second, then truncated by a time limit.
        // Episode 2: terminated and truncated together (terminated wins).
        let script = [
            obs(1, 1.0, false, false, Some(3)),
            obs(2, -0.5, false, false, Some(2)),
            obs(3, 0.0, false, true, Some(2)),
            obs(5, 2.0, true, true, Some(0)),
        ];
        let mut i = 0;
        while let Some(m) = next(&mut s) {
            match m {
                Message::Reset(r) => {
                    seen.push(format!("reset {:?}", r.seed));
                    send(&mut s, &obs(0, 0.0, false, false, Some(3)));
                }
                Message::Step(st) => {
                    seen.push(format!("step {:?}", st.action));
                    send(&mut s, &script[i]);
                    i += 1;
                }
                Message::Bye(_) => break,
                m => panic!("unexpected {m:?}"),
            }
        }
        seen
    });
    let mut env = RemoteEnv::new(&config(&addr)).unwrap();
    assert_eq!(env.action_space(), ActionSpace::Discrete(3));
    assert_eq!(env.action_names(), ["0", "1", "2"]);
    assert_eq!(env.frame_size(), (W as usize, H as usize));
    assert!(env.describe().contains("Scripted-v0"), "{}", env.describe());
    let first = env.reset(Some(7)).unwrap();
    assert_eq!(first.frame.data[0], 0);
    let outcome = |s: octorm::env::Step| (s.reward, s.life_lost, s.terminated, s.truncated);
    assert_eq!(
        outcome(env.step(&Action::Discrete(2)).unwrap()),
        (1.0, false, false, false)
    );
    assert_eq!(
        outcome(env.step(&Action::Discrete(0)).unwrap()),
        (-0.5, true, false, false)
    );
    assert_eq!(
        outcome(env.step(&Action::Discrete(1)).unwrap()),
        (0.0, false, false, true)
    );
    assert!(matches!(
        env.step(&Action::Discrete(1)),
        Err(EnvError::NotReset)
    ));
    env.reset(None).unwrap();
    // An action outside the space is the trainer's own error; nothing is sent.
    assert!(matches!(
        env.step(&Action::Discrete(3)),
        Err(EnvError::InvalidAction { .. })
    ));
    let last = env.step(&Action::Discrete(1)).unwrap();
    assert_eq!(outcome(last), (2.0, true, true, false));
    drop(env);
    assert_eq!(
        srv.join().unwrap(),
        [
            "reset Some(7)",
            "step Index(2)",
            "step Index(0)",
            "step Index(1)",
            "reset None",
            "step Index(1)"
        ]
    );
}

#[test]
fn multi_binary_and_multi_discrete_actions_go_out_as_lists() {
    for (space, action, sent) in [
        (
            SpaceSpec::MultiBinary {
                n: 3,
                names: vec!["L".into(), "R".into(), "J".into()],
            },
            Action::MultiBinary(0b101),
            vec![1, 0, 1],
        ),
        (
            SpaceSpec::MultiDiscrete {
                nvec: vec![3, 2],
                names: Vec::new(),
            },
            Action::Discrete(5),
            vec![2, 1],
        ),
    ] {
        let g = info(space, false);
        let (addr, srv) = server(move |l| {
            let mut s = accept_game(&l, &g).unwrap();
            let mut got = None;
            while let Some(m) = next(&mut s) {
                match m {
                    Message::Reset(_) => send(&mut s, &obs(0, 0.0, false, false, None)),
                    Message::Step(st) => {
                        got = Some(st.action);
                        send(&mut s, &obs(1, 0.0, false, false, None));
                    }
                    _ => break,
                }
            }
            got
        });
        let mut env = RemoteEnv::new(&config(&addr)).unwrap();
        env.reset(None).unwrap();
        env.step(&action).unwrap();
        drop(env);
        assert_eq!(srv.join().unwrap(), Some(WireAction::List(sent)));
    }
}

#[test]
fn a_welcome_that_does_not_match_the_config_is_refused_naming_each_difference() {
    let (addr, srv) = server(|l| {
        let mut s = accept_game(&l, &info(discrete(4), false)).unwrap();
        next(&mut s)
    });
    let mut cfg = config(&addr);
    cfg.remote = RemoteSection {
        action_space: Some("multi_binary".into()),
        actions: Some(6),
        width: Some(W),
        height: Some(84),
    };
    let e = RemoteEnv::new(&cfg).err().expect("refused");
    let text = e.to_string();
    for says in [
        "discrete, env.remote.action_space says multi_binary",
        "4 actions, env.remote.actions says 6",
        "6 pixels high, env.remote.height says 84",
    ] {
        assert!(text.contains(says), "{text}");
    }
    assert!(!text.contains("wide"), "{text}");
    // The server was told why.
    match srv.join().unwrap() {
        Some(Message::Error(ErrorMessage {
            code: ErrorCode::BadRequest,
            message,
        })) => assert!(message.contains("env.remote.actions says 6"), "{message}"),
        m => panic!("expected an Error, got {m:?}"),
    }
}

#[test]
fn the_two_protocols_refuse_each_other_by_name_without_retrying() {
    // A remote trainer at a Hollow Knight bridge.
    let (addr, srv) = server(|l| {
        let mut s = accept(&l).unwrap();
        let game = hk::GameConfig {
            fps: 9.0,
            width: W,
            height: H,
            encoding: FrameEncoding::Rgb8,
            keys: "w a s d j k l i".split(' ').map(String::from).collect(),
            boss: "Mawlek".into(),
        };
        hk::server_handshake(&mut s, None, "octorm-hk-bridge", &game).unwrap();
        let told = hk::read_message(&mut s).ok();
        // No second attempt comes.
        (told, accept(&l).is_none())
    });
    let started = Instant::now();
    let mut cfg = config(&addr);
    cfg.reconnect_attempts = 5;
    let e = RemoteEnv::new(&cfg).err().expect("refused");
    let chain = format!("{:?}", anyhow::Error::from(e));
    assert!(chain.contains("Hollow Knight protocol"), "{chain}");
    assert!(chain.contains(r#"env.kind = "hollow_knight""#), "{chain}");
    assert!(started.elapsed() < Duration::from_secs(2));
    let (told, no_retry) = srv.join().unwrap();
    assert!(matches!(told, Some(hk::Message::Error(_))), "{told:?}");
    assert!(no_retry);

    // A Hollow Knight trainer at a game server.
    let (addr, srv) = server(|l| {
        let mut s = accept(&l).unwrap();
        protocol::server_handshake(&mut s, None, "octorm_env", &info(discrete(3), false))
            .unwrap_err()
            .to_string()
    });
    let mut cfg = config(&addr);
    cfg.kind = EnvKind::HollowKnight;
    let e = HollowKnightEnv::new(&cfg).err().expect("refused");
    let chain = format!("{:?}", anyhow::Error::from(e));
    assert!(chain.contains("game protocol"), "{chain}");
    assert!(srv.join().unwrap().contains("game protocol"));
}

/// One bad answer per connection, each as a hostile or broken server sends it.
#[test]
fn bad_observations_truncate_the_episode_and_the_next_reset_reconnects() {
    let game = info(discrete(3), true);
    type Answer = Box<dyn Fn(&mut TcpStream) + Send>;
    let bad: Vec<(&str, Answer)> = vec![
        (
            "frame 4x6, but the Welcome declared 8x6",
            Box::new(|s: &mut TcpStream| {
                let Message::Observation(mut o) = obs(1, 0.0, false, false, Some(3)) else {
                    unreachable!()
                };
                o.width = 4;
                o.frame.truncate(4 * 6 * 3);
                send(s, &Message::Observation(o));
            }),
        ),
        (
            "reward 1e39 is not a finite 32-bit number",
            Box::new(|s: &mut TcpStream| {
                let header = format!(
                    r#"{{"frame_index":1,"width":{W},"height":{H},"encoding":"rgb8","reward":1e39,"lives":3}}"#
                );
                let frame = wire::frame_bytes(6, header.as_bytes(), &[0; (W * H * 3) as usize]);
                wire::write_frame(s, &frame).unwrap();
            }),
        ),
        (
            "no `lives`, which the Welcome declared",
            Box::new(|s: &mut TcpStream| send(s, &obs(1, 0.0, false, false, None))),
        ),
        (
            "message truncated",
            Box::new(|s: &mut TcpStream| {
                let mut b = protocol::encode(&obs(1, 0.0, false, false, Some(3)));
                b.truncate(b.len() / 2);
                std::io::Write::write_all(s, &b).unwrap();
                s.shutdown(std::net::Shutdown::Write).unwrap();
            }),
        ),
        (
            "took longer than 1.0 s",
            Box::new(|s: &mut TcpStream| {
                // Silent mid-episode: wait for the trainer to give up on this connection.
                let _ = next(s);
            }),
        ),
        (
            "(env_error): step raised ValueError: broken",
            Box::new(|s: &mut TcpStream| {
                send(
                    s,
                    &Message::Error(ErrorMessage {
                        code: ErrorCode::EnvError,
                        message: "step raised ValueError: broken".into(),
                    }),
                )
            }),
        ),
    ];
    let expected: Vec<String> = bad.iter().map(|(s, _)| s.to_string()).collect();
    let g = game.clone();
    let (addr, srv) = server(move |l| {
        let mut connections = 0;
        for (_, answer) in &bad {
            let mut s = accept_game(&l, &g).unwrap();
            connections += 1;
            assert!(matches!(next(&mut s), Some(Message::Reset(_))));
            send(&mut s, &obs(0, 0.0, false, false, Some(3)));
            assert!(matches!(next(&mut s), Some(Message::Step(_))));
            answer(&mut s);
        }
        // A good connection at the end.
        let mut s = accept_game(&l, &g).unwrap();
        assert!(matches!(next(&mut s), Some(Message::Reset(_))));
        send(&mut s, &obs(0, 0.0, false, false, Some(3)));
        assert!(matches!(next(&mut s), Some(Message::Step(_))));
        send(&mut s, &obs(1, 1.0, false, false, Some(3)));
        connections + 1
    });
    let mut cfg = config(&addr);
    cfg.step_timeout_secs = 1.0;
    // Six failures in a row: each is a drop to recover from, not a server failing for good.
    cfg.reconnect_attempts = 10;
    let mut env = RemoteEnv::new(&cfg).unwrap();
    for says in &expected {
        env.reset(None).unwrap();
        let step = env.step(&Action::Discrete(1)).unwrap();
        assert!(step.truncated && !step.terminated && step.reward == 0.0);
        let notes = env.take_notes().join("\n");
        assert!(notes.contains(says.as_str()), "{says}: {notes}");
    }
    env.reset(None).unwrap();
    assert_eq!(env.step(&Action::Discrete(1)).unwrap().reward, 1.0);
    assert_eq!(env.reconnects(), expected.len() as u64);
    drop(env);
    assert_eq!(srv.join().unwrap(), expected.len() + 1);
}

#[test]
fn a_server_failing_every_step_stops_the_environment_with_its_message() {
    let g = info(discrete(3), false);
    let (addr, _srv) = server(move |l| {
        while let Some(mut s) = accept_game(&l, &g) {
            if let Some(Message::Reset(_)) = next(&mut s) {
                send(&mut s, &obs(0, 0.0, false, false, None));
            }
            if let Some(Message::Step(_)) = next(&mut s) {
                send(
                    &mut s,
                    &Message::Error(ErrorMessage {
                        code: ErrorCode::EnvError,
                        message: "step raised RuntimeError: always".into(),
                    }),
                );
            }
        }
    });
    let mut cfg = config(&addr);
    cfg.reconnect_attempts = 2;
    let mut env = RemoteEnv::new(&cfg).unwrap();
    let mut truncated = 0;
    let err = loop {
        env.reset(None).unwrap();
        match env.step(&Action::Discrete(0)) {
            Ok(s) if s.truncated => truncated += 1,
            Ok(s) => panic!("{s:?}"),
            Err(e) => break e,
        }
        assert!(truncated < 10);
    };
    assert_eq!(truncated, 2);
    assert!(
        matches!(
            &err,
            EnvError::Remote(RemoteError::Failing { failures: 3, .. })
        ),
        "{err}"
    );
    assert!(err.to_string().contains("RuntimeError: always"), "{err}");
}

/// The tiny visual-only model of the Hollow Knight tests, as a remote game's config.
fn tiny_config(addr: &str, total: u64) -> String {
    format!(
        "[env]\nkind = \"remote\"\naddress = \"{addr}\"\nimage_size = 16\nreconnect_attempts = 2\nreconnect_backoff_secs = 0.01\n\n\
         [world_model]\nmodules = \"visual\"\nvisual_stages = 2\nvisual_channels = 4\nd_model = 32\nffn_hidden = 64\nnum_heads = 2\nmax_seq_len = 16\n\n\
         [agent]\nhidden = 32\nlayers = 1\n\n\
         [train]\ntotal_steps = {total}\nwarmup_steps = 40\nbatch_size = 4\nbatch_length = 8\nimagine_batch_size = 8\nimagine_context = 2\nimagine_horizon = 4\nenv_context = 4\ntrain_ratio = 0.25\nreplay_capacity = 500\ncheckpoint_every = 1000\n\n\
         [logging]\nlog_every = 10\n"
    )
}

#[test]
fn training_stops_on_a_failing_server_with_every_stored_step_checkpointed() {
    let g = info(discrete(3), false);
    // Good for 50 steps (episodes of 10), then every step fails on every connection.
    let (addr, _srv) = server(move |l| {
        let mut steps = 0u64;
        while let Some(mut s) = accept_game(&l, &g) {
            let mut t = 0u64;
            while let Some(m) = next(&mut s) {
                match m {
                    Message::Reset(_) => {
                        t = 0;
                        send(&mut s, &obs(0, 0.0, false, false, None));
                    }
                    Message::Step(_) if steps < 50 => {
                        steps += 1;
                        t += 1;
                        send(&mut s, &obs(t, 1.0, t == 10, false, None));
                    }
                    Message::Step(_) => {
                        send(
                            &mut s,
                            &Message::Error(ErrorMessage {
                                code: ErrorCode::EnvError,
                                message: "step raised OSError: the game crashed".into(),
                            }),
                        );
                        break;
                    }
                    _ => break,
                }
            }
        }
    });
    let dir = tempfile::tempdir().unwrap();
    let cfg = dir.path().join("remote.toml");
    std::fs::write(&cfg, tiny_config(&addr, 200)).unwrap();
    let run_dir = dir.path().join("run");
    let out = std::process::Command::new(env!("CARGO_BIN_EXE_octorm"))
        .args([
            "train",
            "--config",
            cfg.to_str().unwrap(),
            "--device",
            "flex",
        ])
        .args(["--run-dir", run_dir.to_str().unwrap()])
        .output()
        .unwrap();
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert!(!out.status.success(), "{stderr}");
    // 50 good steps, then two failed ones (each ends its episode as truncated and is stored),
    // and the third failure in a row stops the run.
    assert!(stderr.contains("stopped at step 52"), "{stderr}");
    assert!(stderr.contains("OSError: the game crashed"), "{stderr}");
    assert!(stderr.contains("--resume"), "{stderr}");
    let ckpt = run_dir.join("checkpoints/step-000000052");
    let ix = octorm::replay::chunks::read_index(&ckpt).unwrap();
    assert_eq!((ix.pushed, ix.len), (52, 52));
    let log = std::fs::read_to_string(run_dir.join("train.log")).unwrap();
    assert!(log.contains("env at step"), "{log}");
}

/// Valid messages of every kind, encoded: the seeds of the fuzz corpus.
fn corpus() -> Vec<Vec<u8>> {
    let welcome = |space| {
        Message::Welcome(protocol::Welcome {
            protocol: Some("game".into()),
            version: 1,
            server: "s".into(),
            env: Some(info(space, true)),
        })
    };
    [
        Message::Hello(protocol::Hello {
            protocol: Some("game".into()),
            version: 1,
            token: "t".into(),
            client: "c".into(),
        }),
        welcome(discrete(5)),
        welcome(SpaceSpec::MultiBinary {
            n: 4,
            names: Vec::new(),
        }),
        welcome(SpaceSpec::MultiDiscrete {
            nvec: vec![2, 3],
            names: vec!["a".into(), "b".into()],
        }),
        Message::Error(ErrorMessage {
            code: ErrorCode::EnvError,
            message: "m".into(),
        }),
        Message::Reset(protocol::Reset { seed: Some(3) }),
        Message::Step(protocol::Step {
            action: WireAction::List(vec![1, 0]),
        }),
        obs(4, -1.0, false, true, Some(2)),
        Message::Heartbeat(protocol::Heartbeat {}),
        Message::Bye(protocol::Bye { reason: "r".into() }),
    ]
    .iter()
    .map(protocol::encode)
    .collect()
}

/// A random message: random bytes behind a plausible prefix, or a corpus message mutated the
/// ways a broken or hostile peer mutates one.
fn random_message(rng: &mut ChaCha8Rng, corpus: &[Vec<u8>], i: u32) -> Vec<u8> {
    let mut buf = if i.is_multiple_of(4) {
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
    for _ in 0..rng.random_range(usize::from(!i.is_multiple_of(4))..=4) {
        if buf.is_empty() {
            buf.push(rng.random());
            continue;
        }
        let at = rng.random_range(0..buf.len());
        match rng.random_range(0..6) {
            0 => buf[at] ^= 1 << rng.random_range(0..8),
            1 => buf[at] = rng.random(),
            2 => buf.truncate(at),
            3 => buf.insert(at, rng.random()),
            4 => {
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
            _ => {
                // A header value replaced, keeping the frame consistent so it is parsed.
                if let Ok((payload, _)) = wire::payload_in(&buf)
                    && let Ok(parts) = wire::split_payload(payload)
                    && let Ok(mut v) = serde_json::from_slice::<serde_json::Value>(parts.header)
                    && let Some(obj) = v.as_object_mut()
                    && !obj.is_empty()
                {
                    let keys: Vec<String> = obj.keys().cloned().collect();
                    let key = &keys[rng.random_range(0..keys.len())];
                    obj[key] = match rng.random_range(0..6) {
                        0 => serde_json::json!(null),
                        1 => serde_json::json!(-1),
                        2 => serde_json::json!(1e300),
                        3 => serde_json::json!("x"),
                        4 => serde_json::json!([1, 2, 3]),
                        _ => serde_json::json!(u64::MAX),
                    };
                    let header = serde_json::to_vec(&v).unwrap();
                    buf = wire::frame_bytes(parts.tag, &header, parts.blob);
                }
            }
        }
    }
    buf
}

#[test]
fn the_decoder_survives_100k_random_and_mutated_messages() {
    let corpus = corpus();
    let mut rng = ChaCha8Rng::seed_from_u64(39);
    let (mut ok, mut errors) = (0u32, std::collections::HashSet::new());
    for i in 0..100_000 {
        let buf = random_message(&mut rng, &corpus, i);
        match protocol::decode(&buf) {
            Ok(_) => ok += 1,
            Err(e) => {
                errors.insert(std::mem::discriminant(&e));
            }
        }
        let _ = protocol::read_message(&mut buf.as_slice());
    }
    // Both outcomes happen, and many kinds of error.
    assert!(ok > 1_000, "{ok}");
    assert!(errors.len() >= 6, "{}", errors.len());
}

/// 10,000 random answers to the trainer's steps, over a real socket: the trainer never
/// panics; a bad answer ends its episode as truncated and the next reset reconnects (with
/// retries: garbage after a good message desynchronises the stream until the deadline).
#[test]
fn the_trainer_survives_10k_random_messages_from_a_server() {
    use std::sync::Arc;
    use std::sync::atomic::{AtomicBool, AtomicU32, Ordering};
    const N: u32 = 10_000;
    let corpus = corpus();
    let g = info(discrete(5), true);
    let sent = Arc::new(AtomicU32::new(0));
    let done = Arc::new(AtomicBool::new(false));
    let (s2, d2) = (sent.clone(), done.clone());
    let (addr, srv) = server(move |l| {
        let mut rng = ChaCha8Rng::seed_from_u64(40);
        let mut connections = 0u32;
        // Blocking: polling for 10,000 connections would be most of the test's time. The test
        // connects once more to wake it when it is done.
        while let Ok((mut s, _)) = l.accept() {
            if d2.load(Ordering::SeqCst) {
                break;
            }
            s.set_read_timeout(Some(WAIT)).unwrap();
            if protocol::server_handshake(&mut s, None, "fuzz", &g).is_err() {
                continue;
            }
            connections += 1;
            while let Some(m) = next(&mut s) {
                match m {
                    Message::Reset(_) => send(&mut s, &obs(0, 0.0, false, false, Some(3))),
                    Message::Step(_) if s2.load(Ordering::SeqCst) >= N => {
                        send(&mut s, &obs(1, 0.0, false, false, Some(3)))
                    }
                    Message::Step(_) => {
                        let i = s2.fetch_add(1, Ordering::SeqCst);
                        let buf = random_message(&mut rng, &corpus, i);
                        let _ = std::io::Write::write_all(&mut s, &buf);
                        match protocol::decode(&buf) {
                            // The end of the connection follows a message that does not
                            // decode, so the trainer need not wait out its deadline.
                            Err(_) => {
                                let _ = s.shutdown(std::net::Shutdown::Write);
                                break;
                            }
                            // The trainer waits on past a Heartbeat for its Observation.
                            Ok((Message::Heartbeat(_), _)) => {
                                send(&mut s, &obs(1, 0.0, false, false, Some(3)))
                            }
                            Ok(_) => {}
                        }
                    }
                    _ => break,
                }
            }
        }
        connections
    });
    let mut cfg = config(&addr);
    cfg.step_timeout_secs = 0.5;
    cfg.reset_timeout_secs = 0.5;
    cfg.reconnect_attempts = 1_000_000;
    cfg.reconnect_backoff_secs = 0.001;
    cfg.reconnect_max_secs = 30.0;
    let mut env = RemoteEnv::new(&cfg).unwrap();
    let (mut good, mut ended) = (0u32, 0u32);
    let started = Instant::now();
    while sent.load(Ordering::SeqCst) < N {
        assert!(started.elapsed() < Duration::from_secs(120), "too slow");
        env.reset(None).unwrap_or_else(|e| panic!("reset: {e}"));
        for _ in 0..20 {
            match env.step(&Action::Discrete(1)) {
                Ok(s) if s.truncated || s.terminated => {
                    ended += 1;
                    break;
                }
                Ok(_) => good += 1,
                Err(e) => panic!("{e}"),
            }
        }
    }
    drop(env);
    done.store(true, Ordering::SeqCst);
    let _ = TcpStream::connect(&addr);
    let connections = srv.join().unwrap();
    // Mostly ended episodes: few mutations leave a valid Observation.
    assert!(good >= 20 && ended > 5_000, "{good} good, {ended} ended");
    assert!(connections > 1_000, "{connections}");
}
