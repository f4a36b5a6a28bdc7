//! The bridge's server loop: one trainer at a time over TCP, speaking
//! [`crate::env::hollow_knight::protocol`] (the same encoder, decoder and handshake as the
//! trainer side).
//!
//! Per connection: the handshake (a wrong version or token is refused with `Error` and logged
//! here), then `Reset` (release every key, run the reset script, send the fight's first frame)
//! and `Step` (change only the keys that differ, wait for the next tick at `game.fps`, capture,
//! send the frame with the events the mod logged since the last one). Every key is released
//! when a fight ends, when the connection closes or drops, when no Step came for the
//! watchdog time during a fight (the next observation then says `truncated`), and when the
//! stop flag (Ctrl-C) is raised. A new connection waiting while the current one is idle past
//! the watchdog replaces it, so a trainer that reconnects after a half-open drop is not locked
//! out.

use super::capture::{Capture, fit};
use super::feed::EventFeed;
use super::keys::{HeldKeys, Keyboard};
use super::script::ResetStep;
use crate::env::Frame;
use crate::env::hollow_knight::protocol::{
    self, Bye, Deadline, ErrorCode, ErrorMessage, FrameEncoding, GameConfig, Heartbeat, Hello,
    Message, Observation, ProtocolError,
};
use std::io::ErrorKind;
use std::net::{SocketAddr, TcpListener, TcpStream};
use std::sync::Arc;
use std::sync::atomic::{AtomicBool, AtomicUsize, Ordering};
use std::sync::mpsc::{Receiver, RecvTimeoutError, Sender};
use std::time::{Duration, Instant};

/// How often an idle bridge looks at the socket, the stop flag and the clock.
const POLL: Duration = Duration::from_millis(10);
/// How often an idle bridge reads the event log (to release keys as soon as a fight ends).
const LOG_POLL: Duration = Duration::from_millis(100);
/// Heartbeats during a long reset.
const HEARTBEAT: Duration = Duration::from_secs(1);
/// A message whose first byte has arrived must arrive whole within this (a deadline, not a limit
/// on each read); writes too.
const IO_TIMEOUT: Duration = Duration::from_secs(10);
/// An unauthenticated connection has this long for its whole handshake, however it sends.
const HANDSHAKE_TIMEOUT: Duration = Duration::from_secs(5);
/// Handshakes under way at once; a connection beyond them is closed at once.
const MAX_HANDSHAKES: usize = 16;
/// How long a reset's menu key is held.
const TAP_HOLD: Duration = Duration::from_millis(50);

/// What the bridge serves, validated by the command.
#[derive(Debug, Clone)]
pub struct Settings {
    /// Announced in every Welcome; `width`/`height` is every frame's size.
    pub game: GameConfig,
    /// `None`: any token is accepted (only on a loopback address).
    pub token: Option<String>,
    /// No Step (or Reset) for this long during a fight releases every key and truncates the
    /// episode.
    pub watchdog: Duration,
    /// The player's health when a fight starts (the reference: 9 masks).
    pub max_hp: i64,
    pub reset: Vec<ResetStep>,
    pub first_reset: Vec<ResetStep>,
}

pub const SERVER_NAME: &str = concat!("octorm-hk-bridge ", env!("CARGO_PKG_VERSION"));

/// Why a conversation stopped.
enum Fail {
    /// The connection is gone or unusable; nothing more can be sent.
    Gone(String),
    /// Tell the trainer, then close.
    Refuse(ErrorCode, String),
    /// The stop flag was raised.
    Stop,
    /// A new, authenticated connection replaces this idle one.
    Replaced(Authenticated),
}

/// A connection that completed the handshake.
struct Authenticated {
    stream: TcpStream,
    peer: SocketAddr,
    hello: Hello,
}

impl From<ProtocolError> for Fail {
    fn from(e: ProtocolError) -> Self {
        Fail::Gone(e.to_string())
    }
}

/// The state of one connection.
struct Conn {
    peer: SocketAddr,
    frames: u64,
    in_fight: bool,
    /// The watchdog released the keys during this fight; the next observation is truncated.
    cut: bool,
    steps: u64,
    last_message: Instant,
    next_tick: Instant,
}

/// The game side: capture, keys, event log, and the loop that serves trainers.
pub struct Bridge<C: Capture, K: Keyboard> {
    settings: Settings,
    capture: C,
    keys: HeldKeys<K>,
    feed: EventFeed,
    stop: Arc<AtomicBool>,
    resets: u64,
    warned_resize: bool,
}

impl<C: Capture, K: Keyboard> Bridge<C, K> {
    pub fn new(
        settings: Settings,
        capture: C,
        keys: HeldKeys<K>,
        feed: EventFeed,
        stop: Arc<AtomicBool>,
    ) -> Self {
        Self {
            settings,
            capture,
            keys,
            feed,
            stop,
            resets: 0,
            warned_resize: false,
        }
    }

    fn stopped(&self) -> bool {
        self.stop.load(Ordering::SeqCst)
    }

    /// Serves trainers on `listener`, one at a time, until the stop flag is raised. Connections
    /// are authenticated apart from the game ([`gatekeeper`]), so a stranger that connects and
    /// stalls never holds the bridge.
    pub fn serve(&mut self, listener: TcpListener) -> std::io::Result<()> {
        let (incoming, gate) = gatekeeper(
            listener,
            self.settings.token.clone(),
            self.settings.game.clone(),
            self.stop.clone(),
        )?;
        let mut next: Option<Authenticated> = None;
        while !self.stopped() {
            let conn = match next.take() {
                Some(c) => c,
                None => match incoming.recv_timeout(POLL) {
                    Ok(c) => c,
                    Err(RecvTimeoutError::Timeout) => continue,
                    Err(RecvTimeoutError::Disconnected) => break,
                },
            };
            next = self.session(conn, &incoming);
        }
        self.release_keys("the bridge is stopping");
        let _ = gate.join();
        Ok(())
    }

    fn release_keys(&mut self, why: &str) {
        match self.keys.release_all() {
            Ok(0) => {}
            Ok(n) => tracing::info!("released {n} held key(s): {why}"),
            Err(e) => tracing::error!("releasing the keys ({why}) failed: {e}"),
        }
    }

    /// One authenticated connection until it closes; returns a connection that replaced it.
    fn session(
        &mut self,
        conn: Authenticated,
        incoming: &Receiver<Authenticated>,
    ) -> Option<Authenticated> {
        let Authenticated {
            stream: mut s,
            peer,
            hello,
        } = conn;
        let setup = s
            .set_read_timeout(Some(IO_TIMEOUT))
            .and_then(|_| s.set_write_timeout(Some(IO_TIMEOUT)));
        if let Err(e) = setup {
            tracing::warn!("{peer}: cannot set up the connection: {e}");
            return None;
        }
        tracing::info!("{peer}: `{}` connected", hello.client);
        let now = Instant::now();
        let mut conn = Conn {
            peer,
            frames: 0,
            in_fight: false,
            cut: false,
            steps: 0,
            last_message: now,
            next_tick: now,
        };
        let outcome = self.converse(&mut s, &mut conn, incoming);
        let mut replaced = None;
        let why = match outcome {
            Fail::Gone(why) => why,
            Fail::Refuse(code, message) => {
                tracing::warn!("{peer}: closing with {code}: {message}");
                let _ = send(&mut s, &Message::Error(ErrorMessage { code, message }));
                format!("closed after an error ({code})")
            }
            Fail::Stop => {
                let _ = send(
                    &mut s,
                    &Message::Bye(Bye {
                        reason: "the bridge is stopping".into(),
                    }),
                );
                "the bridge is stopping".into()
            }
            Fail::Replaced(new) => {
                let new_peer = new.peer;
                let _ = send(
                    &mut s,
                    &Message::Bye(Bye {
                        reason: format!("replaced by a new connection from {new_peer}"),
                    }),
                );
                replaced = Some(new);
                format!("idle, replaced by a new connection from {new_peer}")
            }
        };
        let _ = s.shutdown(std::net::Shutdown::Both);
        tracing::info!("{peer}: disconnected ({why})");
        self.release_keys("the connection closed");
        replaced
    }

    fn converse(
        &mut self,
        s: &mut TcpStream,
        conn: &mut Conn,
        incoming: &Receiver<Authenticated>,
    ) -> Fail {
        loop {
            if let Err(f) = self.wait_for_message(s, conn, incoming) {
                return f;
            }
            // Once its first byte is in, a message has IO_TIMEOUT to arrive whole, however slowly
            // its bytes come.
            let msg = match protocol::read_message(&mut Deadline::new(s, IO_TIMEOUT, "a message")) {
                Ok(m) => m,
                Err(e @ (ProtocolError::Closed | ProtocolError::Io(_))) => {
                    return Fail::Gone(e.to_string());
                }
                Err(e) => {
                    return Fail::Refuse(
                        ErrorCode::BadRequest,
                        format!("cannot read the message: {e}"),
                    );
                }
            };
            let counts = matches!(msg, Message::Reset(_) | Message::Step(_));
            let result = match msg {
                Message::Heartbeat(_) => Ok(()),
                Message::Bye(b) => {
                    return Fail::Gone(format!("the trainer said goodbye: {}", b.reason));
                }
                Message::Reset(_) => self.reset(s, conn),
                Message::Step(st) => self.step(s, conn, st.keys),
                other => Err(Fail::Refuse(
                    ErrorCode::BadRequest,
                    format!(
                        "unexpected {} message: after the handshake the bridge takes Reset, Step, Heartbeat and Bye",
                        other.kind()
                    ),
                )),
            };
            if let Err(f) = result {
                return f;
            }
            // The watchdog counts from the answer: a long reset is not an idle trainer, and a
            // trainer that only sends heartbeats is not stepping.
            if counts {
                conn.last_message = Instant::now();
            }
        }
    }

    /// Waits until a message starts to arrive, meanwhile watching the stop flag, the event log
    /// (a fight that ends releases the keys at once), the watchdog and new authenticated
    /// connections.
    fn wait_for_message(
        &mut self,
        s: &mut TcpStream,
        conn: &mut Conn,
        incoming: &Receiver<Authenticated>,
    ) -> Result<(), Fail> {
        s.set_read_timeout(Some(POLL))
            .map_err(|e| Fail::Gone(e.to_string()))?;
        let mut last_log_poll = Instant::now();
        loop {
            if self.stopped() {
                return Err(Fail::Stop);
            }
            match s.peek(&mut [0u8; 1]) {
                Ok(0) => return Err(Fail::Gone("the connection was closed".into())),
                Ok(_) => {
                    s.set_read_timeout(Some(IO_TIMEOUT))
                        .map_err(|e| Fail::Gone(e.to_string()))?;
                    return Ok(());
                }
                Err(e)
                    if matches!(
                        e.kind(),
                        ErrorKind::WouldBlock | ErrorKind::TimedOut | ErrorKind::Interrupted
                    ) => {}
                Err(e) => return Err(Fail::Gone(format!("i/o error on the connection: {e}"))),
            }
            let idle = conn.last_message.elapsed();
            if conn.in_fight && last_log_poll.elapsed() >= LOG_POLL {
                last_log_poll = Instant::now();
                self.poll_log();
                if self.feed.fight_over() && self.keys.held() != 0 {
                    self.release_keys("the fight ended");
                }
            }
            if conn.in_fight && !conn.cut && idle >= self.settings.watchdog {
                conn.cut = true;
                tracing::warn!(
                    "{}: no step for {:.1} s (the watchdog): released every key; the episode ends truncated at the next step",
                    conn.peer,
                    idle.as_secs_f64()
                );
                self.release_keys("watchdog");
            }
            if idle >= self.settings.watchdog
                && let Ok(new) = incoming.try_recv()
            {
                return Err(Fail::Replaced(new));
            }
        }
    }

    fn poll_log(&mut self) {
        if let Err(e) = self.feed.poll() {
            tracing::warn!(
                "cannot read the event log {}: {e}",
                self.feed.path().display()
            );
        }
    }

    fn grab(&mut self) -> Result<Frame, Fail> {
        let frame = self
            .capture
            .grab()
            .map_err(|e| Fail::Refuse(ErrorCode::Internal, e))?;
        let (w, h) = (self.settings.game.width, self.settings.game.height);
        if (frame.width, frame.height) != (w as usize, h as usize) && !self.warned_resize {
            self.warned_resize = true;
            tracing::warn!(
                "the {} is now {}x{}, not the announced {w}x{h}: frames are resized to {w}x{h}",
                self.capture.describe(),
                frame.width,
                frame.height
            );
        }
        Ok(fit(frame, w, h))
    }

    fn observe(
        &mut self,
        conn: &mut Conn,
        frame: Frame,
        terminated: bool,
        truncated: bool,
    ) -> Result<Message, Fail> {
        let g = &self.settings.game;
        let bytes = match g.encoding {
            FrameEncoding::Rgb8 => frame.data,
            FrameEncoding::Png => protocol::encode_png(&frame)
                .map_err(|e| Fail::Refuse(ErrorCode::Internal, e.to_string()))?,
        };
        let hp = self.feed.hp();
        let obs = Observation {
            frame_index: conn.frames,
            width: g.width,
            height: g.height,
            encoding: g.encoding,
            events: self.feed.take_events(),
            hp,
            terminated,
            truncated,
            win: terminated && hp > 0,
            frame: bytes,
        };
        conn.frames += 1;
        Ok(Message::Observation(obs))
    }

    /// Sleeps `d` in short slices, sending a Heartbeat every second and reading the log.
    fn pause(&mut self, s: &mut TcpStream, d: Duration) -> Result<(), Fail> {
        self.until(s, d, |_| false).map(|_| ())
    }

    /// Waits up to `d` for `done(feed)`; `Ok(false)` when the time ran out.
    fn until(
        &mut self,
        s: &mut TcpStream,
        d: Duration,
        done: impl Fn(&EventFeed) -> bool,
    ) -> Result<bool, Fail> {
        let start = Instant::now();
        let mut beat = start;
        loop {
            self.poll_log();
            if done(&self.feed) {
                return Ok(true);
            }
            if self.stopped() {
                return Err(Fail::Stop);
            }
            let left = d.saturating_sub(start.elapsed());
            if left.is_zero() {
                return Ok(false);
            }
            if beat.elapsed() >= HEARTBEAT {
                beat = Instant::now();
                send(s, &Message::Heartbeat(Heartbeat {}))?;
            }
            std::thread::sleep(left.min(Duration::from_millis(50)));
        }
    }

    fn tap_error(e: String) -> Fail {
        Fail::Refuse(ErrorCode::Internal, e)
    }

    fn reset(&mut self, s: &mut TcpStream, conn: &mut Conn) -> Result<(), Fail> {
        let started = Instant::now();
        self.release_keys("reset");
        conn.in_fight = false;
        conn.cut = false;
        let script = if self.resets == 0 {
            self.settings.first_reset.clone()
        } else {
            self.settings.reset.clone()
        };
        self.resets += 1;
        let hub = || "the hub".to_string();
        for step in &script {
            match *step {
                ResetStep::Wait(d) => self.pause(s, d)?,
                ResetStep::Tap(k) => self.keys.tap(k, TAP_HOLD).map_err(Self::tap_error)?,
                ResetStep::AwaitHub(d) => {
                    if !self.until(s, d, EventFeed::in_hub)? {
                        return Err(Fail::Refuse(
                            ErrorCode::NotReady,
                            format!(
                                "the knight is not back in {} after {:.1} s (the log's last scene is `{}`)",
                                hub(),
                                d.as_secs_f64(),
                                self.feed.scene().unwrap_or("?")
                            ),
                        ));
                    }
                }
                ResetStep::AwaitFight(d) => {
                    if !self.until(s, d, |f| !f.in_hub())? {
                        return Err(Fail::Refuse(
                            ErrorCode::NotReady,
                            format!(
                                "no fight started within {:.1} s of the reset keys (the log {} shows no scene change away from {}; is the knight at the statue, and the event mod loaded?)",
                                d.as_secs_f64(),
                                self.feed.path().display(),
                                hub()
                            ),
                        ));
                    }
                }
            }
        }
        let grabbed = Instant::now();
        let frame = self.grab()?;
        self.poll_log();
        // The reset's own events go out with its observation (the trainer does not score
        // them); the fight's count starts after.
        let reset_events = self.feed.take_events();
        self.feed.start_fight(self.settings.max_hp);
        let mut msg = self.observe(conn, frame, false, false)?;
        if let Message::Observation(o) = &mut msg {
            o.events = reset_events;
        }
        send(s, &msg)?;
        conn.in_fight = true;
        conn.steps = 0;
        conn.next_tick = grabbed + self.period();
        tracing::info!(
            "{}: reset {} done in {:.1} s, scene `{}`",
            conn.peer,
            self.resets,
            started.elapsed().as_secs_f64(),
            self.feed.scene().unwrap_or("?")
        );
        Ok(())
    }

    fn period(&self) -> Duration {
        Duration::from_secs_f64(1.0 / self.settings.game.fps)
    }

    fn step(&mut self, s: &mut TcpStream, conn: &mut Conn, mask: u32) -> Result<(), Fail> {
        let n = self.keys.map().len();
        if n < 32 && mask >> n != 0 {
            return Err(Fail::Refuse(
                ErrorCode::BadRequest,
                format!("Step keys {mask:#x} set bits at or above {n}, the number of keys"),
            ));
        }
        if !conn.in_fight {
            return Err(Fail::Refuse(
                ErrorCode::NotReady,
                "no fight to step: send Reset first (the last fight ended or none started)".into(),
            ));
        }
        let truncated = conn.cut;
        if !truncated {
            self.keys
                .set(mask)
                .map_err(|e| Fail::Refuse(ErrorCode::Internal, e))?;
        }
        sleep_until(conn.next_tick);
        let grabbed = Instant::now();
        conn.next_tick = grabbed + self.period();
        let frame = self.grab()?;
        self.poll_log();
        let terminated = self.feed.fight_over();
        conn.steps += 1;
        if terminated || truncated {
            conn.in_fight = false;
            self.release_keys(if terminated {
                "the fight ended"
            } else {
                "the episode was truncated"
            });
            tracing::info!(
                "{}: fight over after {} steps: {}",
                conn.peer,
                conn.steps,
                if terminated {
                    if self.feed.hp() > 0 { "won" } else { "lost" }
                } else {
                    "truncated (watchdog)"
                }
            );
        }
        let msg = self.observe(conn, frame, terminated, truncated && !terminated)?;
        send(s, &msg)?;
        Ok(())
    }
}

/// Accepts connections on `listener` until `stop` is raised and runs each one's handshake on
/// a thread of its own, under [`HANDSHAKE_TIMEOUT`] for the whole of it (Heartbeats and a
/// trickled Hello do not extend it); the connections that authenticate arrive on the returned
/// channel. A stranger that connects and says nothing, or a byte every few seconds, costs a
/// thread for five seconds and never holds the bridge; beyond [`MAX_HANDSHAKES`] at once,
/// connections are closed unread.
fn gatekeeper(
    listener: TcpListener,
    token: Option<String>,
    game: GameConfig,
    stop: Arc<AtomicBool>,
) -> std::io::Result<(Receiver<Authenticated>, std::thread::JoinHandle<()>)> {
    listener.set_nonblocking(true)?;
    let (tx, rx) = std::sync::mpsc::channel();
    let active = Arc::new(AtomicUsize::new(0));
    let gate = std::thread::spawn(move || {
        while !stop.load(Ordering::SeqCst) {
            match listener.accept() {
                Ok((stream, peer)) => {
                    if active.load(Ordering::SeqCst) >= MAX_HANDSHAKES {
                        tracing::warn!("{peer}: {MAX_HANDSHAKES} handshakes under way; closed");
                        continue;
                    }
                    active.fetch_add(1, Ordering::SeqCst);
                    let (tx, active) = (tx.clone(), active.clone());
                    let (token, game) = (token.clone(), game.clone());
                    std::thread::spawn(move || {
                        handshake(stream, peer, token.as_deref(), &game, &tx);
                        active.fetch_sub(1, Ordering::SeqCst);
                    });
                }
                Err(e) if e.kind() == ErrorKind::WouldBlock => std::thread::sleep(POLL),
                Err(e) => {
                    tracing::warn!("cannot accept a connection: {e}");
                    std::thread::sleep(Duration::from_millis(200));
                }
            }
        }
    });
    Ok((rx, gate))
}

/// One connection's handshake; an authenticated connection goes to `tx`.
fn handshake(
    stream: TcpStream,
    peer: SocketAddr,
    token: Option<&str>,
    game: &GameConfig,
    tx: &Sender<Authenticated>,
) {
    if let Err(e) = stream
        .set_nonblocking(false)
        .and_then(|_| stream.set_nodelay(true))
    {
        tracing::warn!("{peer}: cannot set up the connection: {e}");
        return;
    }
    let mut io = Deadline::new(&stream, HANDSHAKE_TIMEOUT, "the trainer's Hello");
    match protocol::server_handshake(&mut io, token, SERVER_NAME, game) {
        Ok(hello) => {
            let _ = tx.send(Authenticated {
                stream,
                peer,
                hello,
            });
        }
        Err(e) => {
            tracing::warn!("{peer}: {e}");
            let _ = stream.shutdown(std::net::Shutdown::Both);
        }
    }
}

fn send(s: &mut TcpStream, msg: &Message) -> Result<(), Fail> {
    protocol::write_message(s, msg).map_err(Fail::from)
}

/// Sleeps until `deadline`: the OS sleep for most of it, then a short spin, so a tick is not
/// late by a coarse timer's granularity.
fn sleep_until(deadline: Instant) {
    const SPIN: Duration = Duration::from_millis(2);
    let now = Instant::now();
    if deadline > now + SPIN {
        std::thread::sleep(deadline - now - SPIN);
    }
    while Instant::now() < deadline {
        std::hint::spin_loop();
    }
}
