//! `octorm hk-bridge` end to end under Xvfb: the real binary captures a test window (xcap),
//! presses keys into it (enigo, XTest), follows the log the window writes as the event mod
//! would, and serves the trainer side ([`HollowKnightEnv`] or the protocol functions) over
//! loopback TCP. The window records every key event it receives; the tests compare that with
//! the steps sent. Xvfb missing is a failure that says to run scripts/deps.sh.

mod common;

use common::hk_game::{BLUE, BridgeProcess, GameWindow, Xvfb};
use octorm::config::{EnvKind, EnvSection};
use octorm::env::hollow_knight::protocol::{
    self, ErrorCode, Hello, Message, PROTOCOL_VERSION, ProtocolError, Step,
};
use octorm::env::hollow_knight::{HollowKnightEnv, KEYS};
use octorm::env::{Action, Env, Frame};
use rand::{Rng, SeedableRng};
use std::net::TcpStream;
use std::path::Path;
use std::time::Duration;

const TOKEN: &str = "bridge-test-token";
const W: u16 = 320;
const H: u16 = 200;
const KEY_NAMES: &str = "wasdjkli";

/// A window, a log and a bridge serving them.
struct Rig {
    _x: Xvfb,
    window: GameWindow,
    bridge: BridgeProcess,
    _dir: tempfile::TempDir,
}

fn rig(title: &str, extra: &[&str]) -> Rig {
    let x = Xvfb::start();
    let dir = tempfile::tempdir().unwrap();
    let log = dir.path().join("custom_log.log");
    // A previous game's log, which the bridge must not read as this game's events.
    std::fs::write(
        &log,
        "1: <SceneChanged>|<GG_Mawlek>\n2: <DamageTaken>|<3>|<-1>\n",
    )
    .unwrap();
    let window = GameWindow::open(&x.display, title, W, H, &log);
    let log_arg = log.to_str().unwrap().to_string();
    let mut args = vec![
        "--window",
        title,
        "--log",
        &log_arg,
        "--listen",
        "127.0.0.1:0",
        "--token",
        TOKEN,
        "--first-reset-script",
        "tap:w,wait:0.2,tap:k,fight:5,wait:0.2",
    ];
    if !extra.contains(&"--reset-script") {
        args.extend([
            "--reset-script",
            "hub:5,wait:0.2,tap:w,wait:0.2,tap:k,fight:5,wait:0.2",
        ]);
    }
    args.extend_from_slice(extra);
    let bridge = BridgeProcess::start(&x.display, &args);
    // The game starts: the mod moves the old log aside and writes a new one.
    std::fs::rename(&log, dir.path().join("old_custom_log.log")).unwrap();
    std::fs::write(&log, "0: HKRL Env Mod loaded\n").unwrap();
    Rig {
        _x: x,
        window,
        bridge,
        _dir: dir,
    }
}

fn config(address: &str, token: &str) -> EnvSection {
    EnvSection {
        kind: EnvKind::HollowKnight,
        address: address.to_string(),
        token: Some(token.into()),
        connect_timeout_secs: 5.0,
        step_timeout_secs: 5.0,
        reset_timeout_secs: 15.0,
        reconnect_attempts: 0,
        ..EnvSection::default()
    }
}

/// The key events that taking the held keys from `from` to `to` sends: releases, then
/// presses, each in bit order.
fn diff(from: u32, to: u32) -> Vec<String> {
    let names: Vec<char> = KEY_NAMES.chars().collect();
    let mut out = Vec::new();
    for (i, c) in names.iter().enumerate() {
        if from >> i & 1 == 1 && to >> i & 1 == 0 {
            out.push(format!("-{c}"));
        }
    }
    for (i, c) in names.iter().enumerate() {
        if to >> i & 1 == 1 && from >> i & 1 == 0 {
            out.push(format!("+{c}"));
        }
    }
    out
}

fn taps(keys: &str) -> Vec<String> {
    keys.chars()
        .flat_map(|c| [format!("+{c}"), format!("-{c}")])
        .collect()
}

/// The frame shows the keys the window held when it was captured, and its orientation.
fn assert_frame_shows(frame: &Frame, held: u32, fight: bool, what: &str) {
    assert_eq!(
        (frame.width, frame.height),
        (W as usize, H as usize),
        "{what}"
    );
    assert_eq!(
        frame.pixel(2, 2),
        [255, 255, 255],
        "{what}: top-left corner"
    );
    let expected = [held as u8, if fight { 100 } else { 0 }, BLUE];
    assert_eq!(
        frame.pixel(W as usize / 2, H as usize - 1),
        expected,
        "{what}: the window's colour (red = held keys {held:#010b})"
    );
}

const J: u32 = 1 << 4;
const L: u32 = 1 << 6;
const I: u32 = 1 << 7;

#[test]
fn the_bridge_captures_the_window_and_holds_exactly_the_keys_each_step_sends() {
    let rig = rig("Hollow Knight e2e", &[]);
    let mut env = HollowKnightEnv::new(&config(&rig.bridge.address, TOKEN)).unwrap();
    assert_eq!(env.game().width, W as u32);
    assert_eq!(env.game().keys.join(""), KEY_NAMES);
    let mut expected: Vec<String> = Vec::new();
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(12);

    for episode in 0..2 {
        let obs = env.reset(None).unwrap();
        // The reset tapped w, then k, which started the fight in the window.
        expected.extend(taps("wk"));
        assert_frame_shows(&obs.frame, 0, true, "the reset's frame");
        let mut held = 0u32;
        let mut hp = 9;
        let steps = 12;
        for t in 0..steps {
            // Random keys, the spell key (which ends the window's fight) only at the end; the
            // second episode ends by the trainer going away instead.
            let mut mask = rng.random::<u32>() & 0x7f;
            if t == steps - 1 && episode == 0 {
                mask |= I;
            }
            let step = env.step(&Action::MultiBinary(u64::from(mask))).unwrap();
            let what = format!("episode {episode} step {t}, keys {mask:#010b}");
            expected.extend(diff(held, mask));
            let pressed = mask & !held;
            held = mask;
            let hit = pressed & J != 0;
            let hurt = pressed & L != 0;
            if hurt {
                hp -= 1;
            }
            let over = pressed & I != 0;
            assert_frame_shows(&step.observation.frame, mask, !over, &what);
            assert_eq!(step.reward, if hit { 1.0 } else { 0.0 }, "{what}: reward");
            assert_eq!(step.life_lost, hurt, "{what}: life lost");
            assert_eq!(step.terminated, over, "{what}: terminated");
            assert!(!step.truncated, "{what}");
            if over {
                assert_eq!(env.last_win(), Some(hp > 0), "{what}: win");
                // The fight is over: the bridge lets go of everything.
                expected.extend(diff(held, 0));
                break;
            }
        }
        if episode == 1 {
            // The trainer goes away mid-fight with keys held: the bridge releases them.
            drop(env);
            expected.extend(diff(held, 0));
            let got = rig.window.wait_keys(expected.len());
            assert_eq!(got, expected);
            rig.bridge.wait_stderr("the connection closed");
            return;
        }
        let got = rig.window.wait_keys(expected.len());
        assert_eq!(got, expected, "after episode {episode}");
    }
    unreachable!();
}

fn hello(s: &mut TcpStream, version: u32, token: &str) -> Result<protocol::Welcome, ProtocolError> {
    protocol::write_message(
        s,
        &Message::Hello(Hello {
            version,
            token: token.into(),
            client: "bridge-test".into(),
        }),
    )?;
    match protocol::read_skipping_heartbeats(s)? {
        Message::Welcome(w) => Ok(w),
        Message::Error(e) => Err(ProtocolError::Peer {
            code: e.code,
            message: e.message,
        }),
        m => panic!("unexpected {m:?}"),
    }
}

fn connect(address: &str) -> TcpStream {
    let s = TcpStream::connect(address).unwrap();
    s.set_read_timeout(Some(Duration::from_secs(10))).unwrap();
    s.set_write_timeout(Some(Duration::from_secs(10))).unwrap();
    s
}

fn exchange(s: &mut TcpStream, msg: Message) -> protocol::Observation {
    protocol::write_message(s, &msg).unwrap();
    match protocol::read_skipping_heartbeats(s).unwrap() {
        Message::Observation(o) => o,
        m => panic!("expected an Observation, got {m:?}"),
    }
}

#[test]
fn wrong_tokens_and_versions_are_refused_on_both_sides() {
    let rig = rig("Hollow Knight refusals", &[]);
    let addr = rig.bridge.address.clone();

    let e = hello(&mut connect(&addr), PROTOCOL_VERSION, "wrong").unwrap_err();
    assert!(
        matches!(
            e,
            ProtocolError::Peer {
                code: ErrorCode::BadToken,
                ..
            }
        ),
        "{e}"
    );
    rig.bridge
        .wait_stderr("the token from `bridge-test` does not match this bridge's token");

    let e = hello(&mut connect(&addr), PROTOCOL_VERSION + 1, TOKEN).unwrap_err();
    assert!(e.to_string().contains("speaks protocol version 2"), "{e}");
    rig.bridge
        .wait_stderr("`bridge-test` speaks protocol version 2, this bridge speaks version 1");

    // The trainer side reports a refusal as an error at once, with the bridge's reason.
    let err = match HollowKnightEnv::new(&config(&addr, "wrong")) {
        Err(e) => e,
        Ok(_) => panic!("a wrong token was accepted"),
    };
    let chain = format!("{:#}", anyhow::Error::new(err));
    assert!(chain.contains("refused this trainer"), "{chain}");
    assert!(
        chain.contains("does not match this bridge's token"),
        "{chain}"
    );

    // A message that is not a Hello first, and a Step before any Reset.
    let mut s = connect(&addr);
    protocol::write_message(&mut s, &Message::Step(Step { keys: 1 })).unwrap();
    match protocol::read_message(&mut s).unwrap() {
        Message::Error(e) => assert_eq!(e.code, ErrorCode::BadRequest, "{}", e.message),
        m => panic!("{m:?}"),
    }
    let mut s = connect(&addr);
    hello(&mut s, PROTOCOL_VERSION, TOKEN).unwrap();
    protocol::write_message(&mut s, &Message::Step(Step { keys: 1 })).unwrap();
    match protocol::read_message(&mut s).unwrap() {
        Message::Error(e) => {
            assert_eq!(e.code, ErrorCode::NotReady);
            assert!(e.message.contains("send Reset first"), "{}", e.message);
        }
        m => panic!("{m:?}"),
    }
    // No key was ever pressed by any of this.
    assert_eq!(rig.window.keys(), Vec::<String>::new());
}

#[test]
fn the_watchdog_and_ctrl_c_release_every_key() {
    // The watchdog leaves the window's fight running, so the second reset does not wait for
    // the hub.
    let mut rig = rig(
        "Hollow Knight watchdog",
        &[
            "--watchdog",
            "0.5",
            "--reset-script",
            "tap:w,wait:0.2,tap:k,fight:5",
        ],
    );
    let mut s = connect(&rig.bridge.address);
    let welcome = hello(&mut s, PROTOCOL_VERSION, TOKEN).unwrap();
    assert_eq!(welcome.game.keys.len(), KEYS.len());
    let o = exchange(&mut s, Message::Reset(protocol::Reset {}));
    assert_eq!((o.frame_index, o.hp), (0, 9));
    let held = 0b0000_1011; // w a d
    let o = exchange(&mut s, Message::Step(Step { keys: held }));
    assert!(!o.truncated);
    let mut expected = taps("wk");
    expected.extend(diff(0, held));
    assert_eq!(rig.window.wait_keys(expected.len()), expected);

    // No step for longer than the watchdog: every key goes up, and the next step says the
    // episode was cut.
    std::thread::sleep(Duration::from_millis(1200));
    expected.extend(diff(held, 0));
    assert_eq!(rig.window.wait_keys(expected.len()), expected);
    rig.bridge.wait_stderr("the watchdog");
    let o = exchange(&mut s, Message::Step(Step { keys: held }));
    assert!(o.truncated && !o.terminated);
    assert_eq!(rig.window.keys(), expected, "a cut episode presses nothing");

    // A trainer that reconnects while the old connection idles (a half-open drop) replaces it
    // once the old one has been idle for the watchdog time.
    let mut s2 = connect(&rig.bridge.address);
    hello(&mut s2, PROTOCOL_VERSION, TOKEN).unwrap();
    match protocol::read_skipping_heartbeats(&mut s) {
        Ok(Message::Bye(b)) => assert!(b.reason.contains("replaced"), "{}", b.reason),
        other => panic!("expected Bye, got {other:?}"),
    }
    let mut s = s2;

    // A new fight, keys held, then Ctrl-C: the bridge releases them, says goodbye and stops.
    let o = exchange(&mut s, Message::Reset(protocol::Reset {}));
    assert!(!o.truncated);
    expected.extend(taps("wk"));
    let o = exchange(&mut s, Message::Step(Step { keys: 0b101 }));
    assert!(!o.truncated);
    expected.extend(diff(0, 0b101));
    assert_eq!(rig.window.wait_keys(expected.len()), expected);
    let code = rig.bridge.interrupt();
    assert_eq!(code, Some(130), "{}", rig.bridge.stderr());
    expected.extend(diff(0b101, 0));
    assert_eq!(rig.window.wait_keys(expected.len()), expected);
    match protocol::read_skipping_heartbeats(&mut s) {
        Ok(Message::Bye(b)) => assert!(b.reason.contains("stopping"), "{}", b.reason),
        other => panic!("expected Bye, got {other:?}"),
    }
}

#[test]
fn bad_settings_stop_the_bridge_before_it_listens() {
    let x = Xvfb::start();
    let dir = tempfile::tempdir().unwrap();
    let log = dir.path().join("custom_log.log");
    let _window = GameWindow::open(&x.display, "Hollow Knight settings", 64, 48, &log);
    let run = |args: &[&str]| {
        let out = std::process::Command::new(common::hk_game::octorm())
            .arg("hk-bridge")
            .args(args)
            .env("DISPLAY", &x.display)
            .env_remove("WAYLAND_DISPLAY")
            .env_remove("XDG_SESSION_TYPE")
            .output()
            .unwrap();
        (
            out.status.code(),
            String::from_utf8_lossy(&out.stderr).into_owned(),
        )
    };
    let log = log.to_str().unwrap();
    let (code, err) = run(&["--log", log, "--listen", "0.0.0.0:0"]);
    assert_eq!(code, Some(1));
    assert!(err.contains("needs a shared token"), "{err}");
    let (code, err) = run(&["--log", log, "--window", "No Such Game"]);
    assert_eq!(code, Some(1));
    assert!(err.contains("cannot find the game window"), "{err}");
    assert!(
        err.contains("`Hollow Knight settings`"),
        "the windows seen: {err}"
    );
    let (_, err) = run(&["--log", log, "--listen", "not-an-address"]);
    assert!(err.contains("is not an address"), "{err}");

    // --snapshot writes what the bridge would send.
    let png = dir.path().join("snap.png");
    let (code, err) = run(&[
        "--log",
        log,
        "--window",
        "Hollow Knight settings",
        "--crop",
        "2,2,2,2",
        "--snapshot",
        png.to_str().unwrap(),
    ]);
    assert_eq!(code, Some(0), "{err}");
    let img = image::open(Path::new(&png)).unwrap().to_rgb8();
    assert_eq!(img.dimensions(), (60, 44));
    assert_eq!(img.get_pixel(30, 30).0, [0, 0, BLUE]);
    // The crop cut 2 of the 8 white corner pixels on each side.
    assert_eq!(img.get_pixel(5, 5).0, [255, 255, 255]);
    assert_eq!(img.get_pixel(6, 6).0, [0, 0, BLUE]);
}

/// Strangers that connect and stall (silence, a byte every second, Heartbeats and no Hello) do
/// not hold the bridge: a trainer connecting after them is served at once, and each stranger is
/// dropped when its handshake's deadline passes.
#[test]
fn a_stalling_stranger_never_holds_the_bridge() {
    use std::io::Write;
    let rig = rig("Hollow Knight strangers", &[]);
    let addr = rig.bridge.address.clone();
    let silent = TcpStream::connect(&addr).unwrap();
    let mut trickler = TcpStream::connect(&addr).unwrap();
    let hello = protocol::encode(&Message::Hello(Hello {
        version: PROTOCOL_VERSION,
        token: TOKEN.into(),
        client: "trickler".into(),
    }));
    let feed = std::thread::spawn(move || {
        for b in hello.iter().take(8) {
            if trickler.write_all(std::slice::from_ref(b)).is_err() {
                return;
            }
            std::thread::sleep(Duration::from_secs(1));
        }
    });
    let mut beating = TcpStream::connect(&addr).unwrap();
    let beats = std::thread::spawn(move || {
        for _ in 0..16 {
            let beat = Message::Heartbeat(protocol::Heartbeat {});
            if protocol::write_message(&mut beating, &beat).is_err() {
                return;
            }
            std::thread::sleep(Duration::from_millis(500));
        }
    });
    std::thread::sleep(Duration::from_millis(300));
    let started = std::time::Instant::now();
    let mut env = HollowKnightEnv::new(&config(&addr, TOKEN)).unwrap();
    assert!(
        started.elapsed() < Duration::from_secs(3),
        "the trainer waited {:?} behind the strangers",
        started.elapsed()
    );
    env.reset(None).unwrap();
    rig.bridge
        .wait_stderr("the trainer's Hello took longer than 5.0 s");
    feed.join().unwrap();
    beats.join().unwrap();
    drop(silent);
}
