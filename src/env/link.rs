//! The trainer's connection to a game over TCP, shared by the Hollow Knight environment and the
//! remote one: the settings from `[env]`, the token, connecting with retries and backoff, and
//! closing with a `Bye`. Each protocol brings its own handshake ([`connect_retrying`] takes
//! it as a function) and its own messages.

use super::wire::{self, Deadline, ProtocolError};
use crate::config::EnvSection;
use std::net::{SocketAddr, TcpStream, ToSocketAddrs};
use std::path::PathBuf;
use std::time::{Duration, Instant};

/// The longest wait between two connection attempts.
const MAX_BACKOFF: Duration = Duration::from_secs(30);
/// How often a trainer waiting for its peer says so.
const WAIT_NOTICE: Duration = Duration::from_secs(5);

/// What can stop a connection to a game.
#[derive(Debug, thiserror::Error)]
pub enum LinkError {
    #[error("cannot read the token file {path} (env.token_file)")]
    TokenFile {
        path: PathBuf,
        #[source]
        source: std::io::Error,
    },
    #[error("the token file {0} (env.token_file) is empty")]
    EmptyTokenFile(PathBuf),
    #[error("cannot resolve the address `{address}` of {peer}: {detail}")]
    Address {
        peer: &'static str,
        address: String,
        detail: String,
    },
    #[error(
        "cannot reach {peer} at {address} after {attempts} attempt{} in {seconds:.1} s; last error: {last}",
        plural(.attempts)
    )]
    Unreachable {
        peer: &'static str,
        address: String,
        attempts: u32,
        seconds: f64,
        last: String,
    },
    #[error("{peer} at {address} refused this trainer")]
    Refused {
        peer: &'static str,
        address: String,
        #[source]
        source: ProtocolError,
    },
}

fn plural(n: &u32) -> &'static str {
    if *n == 1 { "" } else { "s" }
}

/// Connection and retry settings, from the config.
#[derive(Debug, Clone)]
pub struct Link {
    /// Who is at the other end, for messages ("the Hollow Knight bridge").
    pub peer: &'static str,
    pub address: String,
    pub token: String,
    pub connect_timeout: Duration,
    pub step_timeout: Duration,
    pub reset_timeout: Duration,
    retries: u32,
    backoff: Duration,
    retry_for: Duration,
}

/// Seconds from the config as a duration; out-of-range values (a config that skipped
/// validation) become 1 ms or a year, so no deadline arithmetic overflows.
fn secs(s: f64) -> Duration {
    let s = if s.is_finite() { s } else { 3.0e7 };
    Duration::from_secs_f64(s.clamp(0.001, 3.0e7))
}

/// Resolves the token: `env.token`, else the contents of `env.token_file`, else none (empty).
fn token(config: &EnvSection) -> Result<String, LinkError> {
    if let Some(t) = &config.token {
        return Ok(t.clone());
    }
    let Some(path) = &config.token_file else {
        return Ok(String::new());
    };
    let text = std::fs::read_to_string(path).map_err(|source| LinkError::TokenFile {
        path: path.clone(),
        source,
    })?;
    let t = text.trim();
    if t.is_empty() {
        return Err(LinkError::EmptyTokenFile(path.clone()));
    }
    Ok(t.to_string())
}

impl Link {
    /// The settings `[env]` gives for a connection to `peer`.
    pub fn from_config(config: &EnvSection, peer: &'static str) -> Result<Self, LinkError> {
        Ok(Self {
            peer,
            address: config.address.clone(),
            token: token(config)?,
            connect_timeout: secs(config.connect_timeout_secs),
            step_timeout: secs(config.step_timeout_secs),
            reset_timeout: secs(config.reset_timeout_secs),
            retries: config.reconnect_attempts,
            backoff: secs(config.reconnect_backoff_secs),
            retry_for: secs(config.reconnect_max_secs),
        })
    }

    /// How many retries the config allows in a row.
    pub fn retries(&self) -> u32 {
        self.retries
    }
}

/// Counts retries against the attempt and time limits and sleeps between them.
pub struct Backoff {
    peer: &'static str,
    retries: u32,
    limit: u32,
    started: Instant,
    retry_for: Duration,
    delay: Duration,
}

impl Backoff {
    pub fn new(link: &Link) -> Self {
        Self {
            peer: link.peer,
            retries: 0,
            limit: link.retries,
            started: Instant::now(),
            retry_for: link.retry_for,
            delay: link.backoff,
        }
    }

    /// Waits before the next retry, saying so every [`WAIT_NOTICE`] (`why`: the last attempt's
    /// error); `false` when the limits allow none.
    pub fn wait(&mut self, address: &str, why: &dyn std::fmt::Display) -> bool {
        let left = self.retry_for.saturating_sub(self.started.elapsed());
        if self.retries >= self.limit || left.is_zero() {
            return false;
        }
        self.retries += 1;
        let until = Instant::now() + self.delay.min(left);
        tracing::warn!(
            "waiting for {} at {address} (attempt {} failed: {why}); trying again for up to {:.0} s more",
            self.peer,
            self.retries,
            left.as_secs_f64()
        );
        loop {
            let rest = until.saturating_duration_since(Instant::now());
            if rest.is_zero() {
                break;
            }
            std::thread::sleep(rest.min(WAIT_NOTICE));
            if Instant::now() < until {
                tracing::warn!(
                    "still waiting for {} at {address} ({:.0} s so far)",
                    self.peer,
                    self.started.elapsed().as_secs_f64()
                );
            }
        }
        self.delay = (self.delay * 2).min(MAX_BACKOFF);
        true
    }

    pub fn attempts(&self) -> u32 {
        self.retries + 1
    }

    /// The error for giving up, `last` being the last attempt's.
    pub fn gave_up(&self, link: &Link, last: &dyn std::fmt::Display) -> LinkError {
        LinkError::Unreachable {
            peer: link.peer,
            address: link.address.clone(),
            attempts: self.attempts(),
            seconds: self.started.elapsed().as_secs_f64(),
            last: last.to_string(),
        }
    }
}

fn resolve(link: &Link) -> Result<Vec<SocketAddr>, LinkError> {
    let err = |detail: String| LinkError::Address {
        peer: link.peer,
        address: link.address.clone(),
        detail,
    };
    let addrs: Vec<SocketAddr> = link
        .address
        .to_socket_addrs()
        .map_err(|e| err(e.to_string()))?
        .collect();
    if addrs.is_empty() {
        return Err(err("no addresses".into()));
    }
    Ok(addrs)
}

/// The handshake of one protocol, run under the connect deadline.
pub type Handshake<'a, W> = &'a dyn Fn(&mut Deadline<'_>) -> Result<W, ProtocolError>;

/// One connection attempt: TCP connect and handshake.
fn connect_once<W>(link: &Link, handshake: Handshake<W>) -> Result<(TcpStream, W), ProtocolError> {
    let addrs = resolve(link).map_err(|e| {
        ProtocolError::Io(std::io::Error::new(
            std::io::ErrorKind::NotFound,
            e.to_string(),
        ))
    })?;
    let mut last = None;
    for addr in addrs {
        match TcpStream::connect_timeout(&addr, link.connect_timeout) {
            Ok(s) => {
                let _ = s.set_nodelay(true);
                // Heartbeats or a trickled Welcome do not stretch the handshake.
                let mut io = Deadline::new(
                    &s,
                    link.connect_timeout,
                    format!(
                        "the handshake with {} at {addr} (env.connect_timeout_secs)",
                        link.peer
                    ),
                );
                let welcome = handshake(&mut io)?;
                return Ok((s, welcome));
            }
            Err(e) => last = Some(e),
        }
    }
    Err(ProtocolError::Io(last.unwrap_or_else(|| {
        std::io::Error::new(std::io::ErrorKind::NotFound, "no address")
    })))
}

/// Connects, retrying with backoff; a refusal of the version or token ends it at once.
pub fn connect_retrying<W>(
    link: &Link,
    backoff: &mut Backoff,
    handshake: Handshake<W>,
) -> Result<(TcpStream, W), LinkError> {
    resolve(link)?;
    loop {
        match connect_once(link, handshake) {
            Ok(ok) => return Ok(ok),
            Err(e) if e.is_refusal() => {
                return Err(LinkError::Refused {
                    peer: link.peer,
                    address: link.address.clone(),
                    source: e,
                });
            }
            Err(e) => {
                if !backoff.wait(&link.address, &e) {
                    return Err(backoff.gave_up(link, &e));
                }
            }
        }
    }
}

/// Says `Bye{why}` (best effort: the peer may be gone) and closes the connection.
pub fn close(stream: &mut Option<TcpStream>, why: &str) {
    if let Some(mut s) = stream.take() {
        let _ = s.set_write_timeout(Some(Duration::from_millis(200)));
        let _ = wire::write_frame(&mut s, &wire::bye_frame(why));
        let _ = s.shutdown(std::net::Shutdown::Both);
    }
}
