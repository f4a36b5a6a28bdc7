//! What the bridge's end-to-end test and benchmark run against: a private Xvfb server, a test
//! window standing in for the game (it draws frames that show which keys it holds, records
//! every key event it receives, and writes the event mod's log as the game would), and the
//! real `octorm hk-bridge` binary.
//!
//! Without a window manager nobody sets the EWMH root property `_NET_CLIENT_LIST_STACKING`
//! through which xcap lists windows, so the test window sets it itself (listing only
//! itself); everything else (the capture through xcap, the key events through enigo/XTest,
//! the log through the file system, the trainer over TCP) is the real thing.

#![allow(dead_code)]

use std::io::{BufRead, BufReader, Write};
use std::path::{Path, PathBuf};
use std::process::{Child, Command, Stdio};
use std::sync::atomic::{AtomicBool, AtomicU32, Ordering};
use std::sync::{Arc, Mutex};
use std::thread::JoinHandle;
use std::time::{Duration, Instant};
use x11rb::connection::Connection;
use x11rb::protocol::Event;
use x11rb::protocol::xproto::{
    AtomEnum, AutoRepeatMode, ChangeKeyboardControlAux, ConnectionExt as _, CreateGCAux,
    CreateWindowAux, EventMask, InputFocus, PropMode, Rectangle, WindowClass,
};
use x11rb::wrapper::ConnectionExt as _;

/// The test window's frame colour: red = the held keys' mask (`w a s d j k l i` = bits 0..7),
/// green = 0 in the hub, 100 in a fight, blue = this.
pub const BLUE: u8 = 0x40;
pub const KEYS: &str = "wasdjkli";

/// An Xvfb server on a free display, stopped on drop.
pub struct Xvfb {
    child: Child,
    pub display: String,
}

static NEXT_DISPLAY: AtomicU32 = AtomicU32::new(0);

impl Xvfb {
    /// Starts Xvfb on the first display in 90.. that has no lock file. Panics, saying how to
    /// install it, when Xvfb is missing.
    pub fn start() -> Self {
        let found = Command::new("sh")
            .args(["-c", "command -v Xvfb"])
            .output()
            .map(|o| o.status.success())
            .unwrap_or(false);
        assert!(
            found,
            "Xvfb is not installed: run scripts/deps.sh (it installs xvfb and the bridge's build \
             dependencies); the Hollow Knight bridge's end-to-end tests need it"
        );
        let base = 90 + std::process::id() % 400;
        for _ in 0..50 {
            let n = base + NEXT_DISPLAY.fetch_add(1, Ordering::SeqCst);
            if Path::new(&format!("/tmp/.X{n}-lock")).exists()
                || Path::new(&format!("/tmp/.X11-unix/X{n}")).exists()
            {
                continue;
            }
            let child = Command::new("Xvfb")
                .arg(format!(":{n}"))
                // -noreset: the readiness probe is the first client, and a server that resets when
                // it leaves refuses connections for a moment.
                .args([
                    "-screen",
                    "0",
                    "1400x800x24",
                    "-nolisten",
                    "tcp",
                    "-noreset",
                ])
                .stdin(Stdio::null())
                .stdout(Stdio::null())
                .stderr(Stdio::null())
                .spawn()
                .expect("start Xvfb");
            let mut x = Xvfb {
                child,
                display: format!(":{n}"),
            };
            let deadline = Instant::now() + Duration::from_secs(10);
            while Instant::now() < deadline {
                if x11rb::connect(Some(&x.display)).is_ok() {
                    return x;
                }
                if let Ok(Some(_)) = x.child.try_wait() {
                    break; // lost a race for this display; try the next
                }
                std::thread::sleep(Duration::from_millis(50));
            }
            let _ = x.child.kill();
        }
        panic!("could not start Xvfb on any display");
    }
}

impl Drop for Xvfb {
    fn drop(&mut self) {
        let _ = self.child.kill();
        let _ = self.child.wait();
    }
}

/// One key event the window received: `+w` pressed, `-w` released.
pub type KeyEvent = String;

/// What the window's thread shares with the test.
#[derive(Default)]
pub struct Shared {
    pub keys: Mutex<Vec<KeyEvent>>,
    pub held: AtomicU32,
    pub stop: AtomicBool,
}

/// The test window: a thread with its own X connection.
pub struct GameWindow {
    pub shared: Arc<Shared>,
    pub title: String,
    thread: Option<JoinHandle<()>>,
}

/// The mod's log as the window writes it.
struct ModLog {
    path: PathBuf,
    id: u64,
    boss_hp: i64,
    hp: i64,
}

impl ModLog {
    /// Writes one line in two pieces, so the bridge sees partial lines.
    fn line(&mut self, text: &str) {
        let mut f = std::fs::OpenOptions::new()
            .create(true)
            .append(true)
            .open(&self.path)
            .unwrap();
        let line = format!("{}: {text}\r\n", self.id);
        self.id += 1;
        let (a, b) = line.split_at(line.len() / 2);
        f.write_all(a.as_bytes()).unwrap();
        f.flush().unwrap();
        f.write_all(b.as_bytes()).unwrap();
    }
}

impl GameWindow {
    /// Opens a `width x height` window titled `title` on `display`; its key presses write
    /// `log` as the event mod would: in the hub `k` starts a fight (scene `GG_Mawlek`); in a
    /// fight `j` hits the boss for 32, `l` costs the player a mask, `i` ends the fight (back
    /// to `GG_Workshop`).
    pub fn open(display: &str, title: &str, width: u16, height: u16, log: &Path) -> Self {
        let shared = Arc::new(Shared::default());
        let (ready_tx, ready_rx) = std::sync::mpsc::channel();
        let (display, t, log) = (display.to_string(), title.to_string(), log.to_path_buf());
        let sh = shared.clone();
        let thread = std::thread::spawn(move || {
            run_window(&display, &t, width, height, log, sh, ready_tx);
        });
        ready_rx
            .recv_timeout(Duration::from_secs(10))
            .expect("the test window opens");
        GameWindow {
            shared,
            title: title.to_string(),
            thread: Some(thread),
        }
    }

    pub fn keys(&self) -> Vec<KeyEvent> {
        self.shared.keys.lock().unwrap().clone()
    }

    /// Waits until the window has received `n` key events (or 5 s), then returns them all.
    pub fn wait_keys(&self, n: usize) -> Vec<KeyEvent> {
        let deadline = Instant::now() + Duration::from_secs(5);
        while self.keys().len() < n && Instant::now() < deadline {
            std::thread::sleep(Duration::from_millis(10));
        }
        self.keys()
    }
}

impl Drop for GameWindow {
    fn drop(&mut self) {
        self.shared.stop.store(true, Ordering::SeqCst);
        if let Some(t) = self.thread.take() {
            let _ = t.join();
        }
    }
}

fn intern(conn: &impl Connection, name: &str) -> u32 {
    conn.intern_atom(false, name.as_bytes())
        .unwrap()
        .reply()
        .unwrap()
        .atom
}

fn run_window(
    display: &str,
    title: &str,
    width: u16,
    height: u16,
    log: PathBuf,
    shared: Arc<Shared>,
    ready: std::sync::mpsc::Sender<()>,
) {
    let (conn, screen_num) = x11rb::connect(Some(display)).expect("connect to Xvfb");
    let screen = conn.setup().roots[screen_num].clone();
    let win = conn.generate_id().unwrap();
    conn.create_window(
        x11rb::COPY_DEPTH_FROM_PARENT,
        win,
        screen.root,
        0,
        0,
        width,
        height,
        0,
        WindowClass::INPUT_OUTPUT,
        0,
        &CreateWindowAux::new()
            .background_pixel(screen.black_pixel)
            .event_mask(EventMask::KEY_PRESS | EventMask::KEY_RELEASE | EventMask::EXPOSURE),
    )
    .unwrap();
    let utf8 = intern(&conn, "UTF8_STRING");
    let net_wm_name = intern(&conn, "_NET_WM_NAME");
    let client_list = intern(&conn, "_NET_CLIENT_LIST_STACKING");
    conn.change_property8(PropMode::REPLACE, win, net_wm_name, utf8, title.as_bytes())
        .unwrap();
    conn.change_property8(
        PropMode::REPLACE,
        win,
        AtomEnum::WM_NAME,
        AtomEnum::STRING,
        title.as_bytes(),
    )
    .unwrap();
    conn.change_property32(
        PropMode::REPLACE,
        screen.root,
        client_list,
        AtomEnum::WINDOW,
        &[win],
    )
    .unwrap();
    conn.map_window(win).unwrap();
    // A held key must arrive as one press and one release, as it does in the game.
    conn.change_keyboard_control(
        &ChangeKeyboardControlAux::new().auto_repeat_mode(AutoRepeatMode::OFF),
    )
    .unwrap();
    conn.sync().unwrap();
    conn.set_input_focus(InputFocus::PARENT, win, x11rb::CURRENT_TIME)
        .unwrap();
    let gc = conn.generate_id().unwrap();
    conn.create_gc(gc, win, &CreateGCAux::new()).unwrap();
    let keymap = |conn: &x11rb::rust_connection::RustConnection| {
        let setup = conn.setup();
        let (min, max) = (setup.min_keycode, setup.max_keycode);
        let reply = conn
            .get_keyboard_mapping(min, max - min + 1)
            .unwrap()
            .reply()
            .unwrap();
        (min, reply)
    };
    let (mut min_kc, mut mapping) = keymap(&conn);
    let mut fight = false;
    let mut modlog = ModLog {
        path: log,
        id: 1,
        boss_hp: 750,
        hp: 9,
    };
    let draw = |conn: &x11rb::rust_connection::RustConnection, held: u32, fight: bool| {
        let color = (held << 16) | (if fight { 100 } else { 0 } << 8) | u32::from(BLUE);
        let full = Rectangle {
            x: 0,
            y: 0,
            width,
            height,
        };
        conn.change_gc(
            gc,
            &x11rb::protocol::xproto::ChangeGCAux::new().foreground(color),
        )
        .unwrap();
        conn.poly_fill_rectangle(win, gc, &[full]).unwrap();
        // A white corner shows the frame's orientation (row 0 is the top).
        conn.change_gc(
            gc,
            &x11rb::protocol::xproto::ChangeGCAux::new().foreground(0xffffff),
        )
        .unwrap();
        conn.poly_fill_rectangle(
            win,
            gc,
            &[Rectangle {
                x: 0,
                y: 0,
                width: 8,
                height: 8,
            }],
        )
        .unwrap();
        conn.flush().unwrap();
    };
    draw(&conn, 0, false);
    ready.send(()).unwrap();
    let mut held = 0u32;
    while !shared.stop.load(Ordering::SeqCst) {
        let Some(event) = conn.poll_for_event().unwrap() else {
            std::thread::sleep(Duration::from_millis(1));
            continue;
        };
        let (code, down) = match event {
            Event::KeyPress(e) => (e.detail, true),
            Event::KeyRelease(e) => (e.detail, false),
            Event::Expose(_) => {
                draw(&conn, held, fight);
                continue;
            }
            Event::MappingNotify(_) => {
                (min_kc, mapping) = keymap(&conn);
                continue;
            }
            _ => continue,
        };
        let per = mapping.keysyms_per_keycode as usize;
        let sym = mapping
            .keysyms
            .get(code.saturating_sub(min_kc) as usize * per)
            .copied()
            .unwrap_or(0);
        let c = char::from_u32(sym)
            .filter(char::is_ascii_graphic)
            .unwrap_or('?');
        shared
            .keys
            .lock()
            .unwrap()
            .push(format!("{}{c}", if down { '+' } else { '-' }));
        if let Some(bit) = KEYS.find(c) {
            if down {
                held |= 1 << bit;
            } else {
                held &= !(1 << bit);
            }
        }
        if down {
            match (fight, c) {
                (false, 'k') => {
                    fight = true;
                    modlog.boss_hp = 750;
                    modlog.hp = 9;
                    modlog.line("<SceneChanged>|<GG_Mawlek>");
                    modlog.line("<EnableEnemy>|<Mawlek Body>|<750>");
                }
                (true, 'j') => {
                    modlog.boss_hp -= 32;
                    let hp = modlog.boss_hp;
                    modlog.line(&format!("<EnemyHealthChange>|<Mawlek Body>|<{hp}>|<-32>"));
                }
                (true, 'l') => {
                    modlog.hp -= 1;
                    let hp = modlog.hp;
                    modlog.line(&format!("<DamageTaken>|<{hp}>|<-1>"));
                }
                (true, 'i') => {
                    fight = false;
                    modlog.line("<SceneChanged>|<GG_Workshop>");
                }
                _ => {}
            }
        }
        shared.held.store(held, Ordering::SeqCst);
        draw(&conn, held, fight);
    }
}

/// The real `octorm hk-bridge`, its stdout's first line read (the address it listens on) and
/// its stderr collected.
pub struct BridgeProcess {
    pub child: Child,
    pub address: String,
    pub stderr: Arc<Mutex<String>>,
    stderr_thread: Option<JoinHandle<()>>,
}

/// The binary under test: `OCTORM_BIN` if set (the benchmark's release build, which another
/// build into the same target directory may have replaced), else this build's.
pub fn octorm() -> String {
    std::env::var("OCTORM_BIN").unwrap_or_else(|_| env!("CARGO_BIN_EXE_octorm").to_string())
}

impl BridgeProcess {
    /// Starts `octorm -v hk-bridge ARGS` on `display` and waits for its listening line.
    pub fn start(display: &str, args: &[&str]) -> Self {
        let mut child = Command::new(octorm())
            .arg("-v")
            .arg("hk-bridge")
            .args(args)
            .env("DISPLAY", display)
            // xcap would take the Wayland path if the session looked like Wayland.
            .env_remove("WAYLAND_DISPLAY")
            .env_remove("XDG_SESSION_TYPE")
            .env_remove("RUST_LOG")
            .stdin(Stdio::null())
            .stdout(Stdio::piped())
            .stderr(Stdio::piped())
            .spawn()
            .expect("start octorm hk-bridge");
        let stderr = Arc::new(Mutex::new(String::new()));
        let err_pipe = child.stderr.take().unwrap();
        let sink = stderr.clone();
        let stderr_thread = std::thread::spawn(move || {
            for line in BufReader::new(err_pipe).lines().map_while(Result::ok) {
                let mut s = sink.lock().unwrap();
                s.push_str(&line);
                s.push('\n');
            }
        });
        let (tx, rx) = std::sync::mpsc::channel();
        let out = child.stdout.take().unwrap();
        std::thread::spawn(move || {
            let mut lines = BufReader::new(out).lines();
            if let Some(Ok(first)) = lines.next() {
                let _ = tx.send(first);
            }
            for _ in lines {}
        });
        let first = match rx.recv_timeout(Duration::from_secs(20)) {
            Ok(l) => l,
            Err(_) => {
                let _ = child.kill();
                let status = child.wait().unwrap();
                std::thread::sleep(Duration::from_millis(100));
                panic!(
                    "the bridge did not start ({status}); stderr:\n{}",
                    stderr.lock().unwrap()
                );
            }
        };
        let address = first
            .split("listening on ")
            .nth(1)
            .and_then(|r| r.split(' ').next())
            .unwrap_or_else(|| panic!("no address in `{first}`"))
            .to_string();
        BridgeProcess {
            child,
            address,
            stderr,
            stderr_thread: Some(stderr_thread),
        }
    }

    pub fn stderr(&self) -> String {
        self.stderr.lock().unwrap().clone()
    }

    /// Waits up to 5 s for `needle` in the bridge's stderr.
    pub fn wait_stderr(&self, needle: &str) -> String {
        let deadline = Instant::now() + Duration::from_secs(5);
        while Instant::now() < deadline {
            let s = self.stderr();
            if s.contains(needle) {
                return s;
            }
            std::thread::sleep(Duration::from_millis(20));
        }
        panic!("`{needle}` not in the bridge's stderr:\n{}", self.stderr());
    }

    /// Sends SIGINT (Ctrl-C) and waits for the exit code.
    pub fn interrupt(&mut self) -> Option<i32> {
        let pid = self.child.id().to_string();
        Command::new("kill")
            .args(["-INT", &pid])
            .status()
            .expect("kill -INT");
        let deadline = Instant::now() + Duration::from_secs(10);
        while Instant::now() < deadline {
            if let Some(status) = self.child.try_wait().unwrap() {
                if let Some(t) = self.stderr_thread.take() {
                    let _ = t.join();
                }
                return status.code();
            }
            std::thread::sleep(Duration::from_millis(20));
        }
        panic!("the bridge did not stop after SIGINT");
    }
}

impl Drop for BridgeProcess {
    fn drop(&mut self) {
        let _ = self.child.kill();
        let _ = self.child.wait();
    }
}
