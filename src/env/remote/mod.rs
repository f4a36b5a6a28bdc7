//! Any game behind a game server, over TCP with the game protocol ([`protocol`],
//! `docs/game-protocol.md`): `env.kind = "remote"`. The server (`python/octorm_env` wraps any
//! Gymnasium environment) declares its action space and frame in its Welcome, which is checked
//! against `[env.remote]`; every Observation brings the frame, the reward, `terminated`,
//! `truncated` and, where declared, the lives left, kept apart as far as the replay.
//!
//! # Actions
//!
//! A discrete space is `ActionSpace::Discrete(n)`; a multi-binary one `MultiBinary(n)` (bit `i`
//! of the mask is key `i`, sent as a list of 0/1); a multi-discrete one reaches the agent as
//! `Discrete(prod nvec)`, one action per combination with the first component varying slowest,
//! and is sent as the list of components.
//!
//! # Life loss
//!
//! Where the server declares `lives`, a drop in the count from one Observation to the next is
//! [`Step::life_lost`], as for Atari.
//!
//! # A dropped connection, a failing server
//!
//! As for Hollow Knight: a step whose exchange fails (closed, a timeout, a message that does
//! not decode, a frame of another size than declared, an `Error` from the server, the
//! environment's own failure among them) returns the last frame with no reward and
//! `truncated = true`, so the episode closes and every stored step stays; the next reset
//! reconnects with backoff (`env.reconnect_*`). A server that fails again and again without
//! one good step between (more than `env.reconnect_attempts` failures in a row) stops the run
//! with its last error. A refusal (protocol, version, token) and a Welcome that does not match
//! the config (or, on a reconnection, the first Welcome) stop at once: retrying cannot fix
//! them.

pub mod error;
pub mod protocol;

pub use error::RemoteError;

use super::frame::Frame;
use super::interface::{Action, ActionSpace, Env, EnvError, Observation, Step};
use super::link::{self, Backoff, Link, connect_retrying};
use super::wire::{self, ErrorCode};
use crate::config::{EnvSection, RemoteSection};
use protocol::{EnvInfo, Message, ProtocolError, SpaceSpec, WireAction};
use std::net::TcpStream;
use std::time::Duration;

/// Who a remote trainer talks to, for messages.
const PEER: &str = "the game server";
/// Who this trainer says it is in its Hello.
const CLIENT: &str = concat!("octorm ", env!("CARGO_PKG_VERSION"));

/// The trainer side of a game served over the game protocol.
pub struct RemoteEnv {
    link: Link,
    stream: Option<TcpStream>,
    /// The game as the first Welcome declared it; a reconnection must declare the same.
    game: EnvInfo,
    server: String,
    space: ActionSpace,
    last_frame: Frame,
    lives: Option<i64>,
    in_episode: bool,
    /// Failed exchanges since the last good step.
    failures: u32,
    reconnects: u64,
    notes: Vec<String>,
}

/// The game-protocol handshake with `token`.
fn handshake(
    token: &str,
) -> impl Fn(&mut wire::Deadline<'_>) -> Result<(String, EnvInfo), ProtocolError> + '_ {
    move |io| protocol::client_handshake(io, token, CLIENT)
}

/// The agent's view of a declared space.
fn action_space(spec: &SpaceSpec) -> ActionSpace {
    match spec {
        SpaceSpec::Discrete { n, .. } => ActionSpace::Discrete(*n as usize),
        SpaceSpec::MultiBinary { n, .. } => ActionSpace::MultiBinary(*n as usize),
        SpaceSpec::MultiDiscrete { .. } => ActionSpace::Discrete(spec.count() as usize),
    }
}

/// The components of multi-discrete combination `i`, the first component varying slowest.
fn combination(nvec: &[u64], i: u64) -> Vec<u64> {
    let mut rest = i;
    let mut parts = vec![0; nvec.len()];
    for (k, &n) in nvec.iter().enumerate().rev() {
        parts[k] = rest % n;
        rest /= n;
    }
    parts
}

/// Each way the declared game differs from what `[env.remote]` asks for.
pub fn differences(game: &EnvInfo, want: &RemoteSection) -> Vec<String> {
    let mut out = Vec::new();
    let space = &game.action_space;
    if let Some(t) = &want.action_space
        && t != space.type_name()
    {
        out.push(format!(
            "its action space is {}, env.remote.action_space says {t}",
            space.type_name()
        ));
    }
    if let Some(n) = want.actions
        && n != space.count()
    {
        out.push(format!(
            "it has {} {}, env.remote.actions says {n}",
            space.count(),
            match space {
                SpaceSpec::MultiBinary { .. } => "keys",
                SpaceSpec::MultiDiscrete { .. } => "action combinations",
                SpaceSpec::Discrete { .. } => "actions",
            }
        ));
    }
    if let Some(w) = want.width
        && w != game.width
    {
        out.push(format!(
            "its frames are {} pixels wide, env.remote.width says {w}",
            game.width
        ));
    }
    if let Some(h) = want.height
        && h != game.height
    {
        out.push(format!(
            "its frames are {} pixels high, env.remote.height says {h}",
            game.height
        ));
    }
    out
}

/// Each way a reconnection's game differs from the first.
fn changes(first: &EnvInfo, now: &EnvInfo) -> Vec<String> {
    let mut out = Vec::new();
    if now.action_space != first.action_space {
        out.push(format!(
            "action space {:?}, first {:?}",
            now.action_space, first.action_space
        ));
    }
    if (now.width, now.height) != (first.width, first.height) {
        out.push(format!(
            "frames {}x{}, first {}x{}",
            now.width, now.height, first.width, first.height
        ));
    }
    if now.lives != first.lives {
        out.push(format!("lives {}, first {}", now.lives, first.lives));
    }
    out
}

impl RemoteEnv {
    /// Connects to the server at `config.address` (retrying as the config allows) and checks
    /// its game against `[env.remote]`.
    pub fn new(config: &EnvSection) -> Result<Self, RemoteError> {
        let link = Link::from_config(config, PEER)?;
        let mut backoff = Backoff::new(&link);
        let (mut stream, (server, game)) =
            connect_retrying(&link, &mut backoff, &handshake(&link.token))?;
        let differences = differences(&game, &config.remote);
        if !differences.is_empty() {
            let _ = wire::refuse(
                &mut stream,
                ErrorCode::BadRequest,
                format!(
                    "the trainer's config does not match this game: {}",
                    differences.join("; ")
                ),
            );
            return Err(RemoteError::Mismatch {
                server,
                address: link.address.clone(),
                differences,
            });
        }
        Ok(Self {
            space: action_space(&game.action_space),
            last_frame: Frame::new(game.width as usize, game.height as usize),
            link,
            stream: Some(stream),
            game,
            server,
            lives: None,
            in_episode: false,
            failures: 0,
            reconnects: 0,
            notes: Vec::new(),
        })
    }

    /// The game as the server declared it.
    pub fn game(&self) -> &EnvInfo {
        &self.game
    }

    /// How many times the environment reconnected after a drop.
    pub fn reconnects(&self) -> u64 {
        self.reconnects
    }

    fn note(&mut self, text: String) {
        tracing::warn!("remote: {text}");
        self.notes.push(text);
    }

    /// The action as the protocol sends it; `None` when it does not fit the space.
    fn wire_action(&self, action: &Action) -> Option<WireAction> {
        match (&self.game.action_space, action) {
            (SpaceSpec::Discrete { n, .. }, Action::Discrete(i)) if (*i as u64) < *n => {
                Some(WireAction::Index(*i as u64))
            }
            (SpaceSpec::MultiBinary { n, .. }, Action::MultiBinary(mask))
                if *n >= 64 || *mask < 1u64 << *n =>
            {
                Some(WireAction::List((0..*n).map(|k| (mask >> k) & 1).collect()))
            }
            (SpaceSpec::MultiDiscrete { nvec, .. }, Action::Discrete(i))
                if (*i as u64) < self.game.action_space.count() =>
            {
                Some(WireAction::List(combination(nvec, *i as u64)))
            }
            _ => None,
        }
    }

    /// Sends `msg` and waits up to `timeout` for the Observation that answers it.
    fn exchange(
        &mut self,
        msg: &Message,
        timeout: Duration,
    ) -> Result<protocol::Observation, ProtocolError> {
        let stream = self.stream.as_ref().ok_or(ProtocolError::Closed)?;
        // One deadline for the request and its answer: Heartbeats and a trickled Observation
        // do not extend it.
        let mut io = wire::Deadline::new(
            stream,
            timeout,
            format!("the server's Observation answering {}", msg.kind()),
        );
        let o = protocol::request_observation(&mut io, msg, "the server")?;
        if (o.width, o.height) != (self.game.width, self.game.height) {
            return Err(ProtocolError::Invalid {
                kind: "Observation",
                detail: format!(
                    "frame {}x{}, but the Welcome declared {}x{}",
                    o.width, o.height, self.game.width, self.game.height
                ),
            });
        }
        if self.game.lives && o.lives.is_none() {
            return Err(ProtocolError::Invalid {
                kind: "Observation",
                detail: "no `lives`, which the Welcome declared".into(),
            });
        }
        Ok(o)
    }

    /// Connects again after a drop, checking the server still serves the same game.
    fn reconnect(&mut self, backoff: &mut Backoff) -> Result<(), RemoteError> {
        let (stream, (_, game)) =
            connect_retrying(&self.link, backoff, &handshake(&self.link.token))?;
        let differences = changes(&self.game, &game);
        if !differences.is_empty() {
            return Err(RemoteError::Changed {
                address: self.link.address.clone(),
                differences,
            });
        }
        self.stream = Some(stream);
        self.reconnects += 1;
        let n = self.reconnects;
        self.note(format!(
            "reconnected to {} (reconnection {n}, after {} attempt(s))",
            self.link.address,
            backoff.attempts()
        ));
        Ok(())
    }

    /// Counts a failed exchange; past `env.reconnect_attempts` in a row, the error that stops.
    fn failed(&mut self, e: &ProtocolError) -> Result<(), RemoteError> {
        self.failures += 1;
        if self.failures > self.link.retries() {
            return Err(RemoteError::Failing {
                address: self.link.address.clone(),
                failures: self.failures,
                allowed: self.link.retries(),
                last: e.to_string(),
            });
        }
        Ok(())
    }
}

impl Env for RemoteEnv {
    fn take_notes(&mut self) -> Vec<String> {
        std::mem::take(&mut self.notes)
    }

    fn action_space(&self) -> ActionSpace {
        self.space
    }

    fn action_names(&self) -> Vec<String> {
        let given = |names: &[String], n: u64| -> Vec<String> {
            if names.is_empty() {
                (0..n).map(|i| i.to_string()).collect()
            } else {
                names.to_vec()
            }
        };
        match &self.game.action_space {
            SpaceSpec::Discrete { n, names } | SpaceSpec::MultiBinary { n, names } => {
                given(names, *n)
            }
            SpaceSpec::MultiDiscrete { nvec, names } => {
                let names = given(names, nvec.len() as u64);
                (0..self.game.action_space.count())
                    .map(|i| {
                        names
                            .iter()
                            .zip(combination(nvec, i))
                            .map(|(name, v)| format!("{name}={v}"))
                            .collect::<Vec<_>>()
                            .join(",")
                    })
                    .collect()
            }
        }
    }

    fn frame_size(&self) -> (usize, usize) {
        (self.game.width as usize, self.game.height as usize)
    }

    fn reset(&mut self, seed: Option<u64>) -> Result<Observation, EnvError> {
        self.in_episode = false;
        let mut backoff = Backoff::new(&self.link);
        loop {
            if self.stream.is_none() {
                self.reconnect(&mut backoff)?;
            }
            let timeout = self.link.reset_timeout;
            let result = self
                .exchange(&Message::Reset(protocol::Reset { seed }), timeout)
                .and_then(|o| Ok((protocol::decode_frame(&o)?, o.lives)));
            match result {
                Ok((frame, lives)) => {
                    self.lives = lives;
                    self.last_frame = frame.clone();
                    self.in_episode = true;
                    return Ok(Observation { frame });
                }
                Err(e) => {
                    let why = format!("reset failed: {e}");
                    link::close(&mut self.stream, &why);
                    self.note(format!("{why}; reconnecting to {}", self.link.address));
                    if !backoff.wait(&self.link.address, &e) {
                        return Err(RemoteError::from(backoff.gave_up(&self.link, &e)).into());
                    }
                }
            }
        }
    }

    fn step(&mut self, action: &Action) -> Result<Step, EnvError> {
        if !self.in_episode {
            return Err(EnvError::NotReset);
        }
        let Some(wire_action) = self.wire_action(action) else {
            return Err(EnvError::InvalidAction {
                action: action.clone(),
                space: self.space,
            });
        };
        let timeout = self.link.step_timeout;
        let result = self
            .exchange(
                &Message::Step(protocol::Step {
                    action: wire_action,
                }),
                timeout,
            )
            .and_then(|o| Ok((protocol::decode_frame(&o)?, o)));
        let (frame, obs) = match result {
            Ok(ok) => ok,
            Err(e) => {
                let why = format!("the step failed: {e}");
                link::close(&mut self.stream, &why);
                self.in_episode = false;
                self.failed(&e)?;
                self.note(format!(
                    "{why}; the episode ends truncated and the next reset reconnects"
                ));
                return Ok(Step {
                    observation: Observation {
                        frame: self.last_frame.clone(),
                    },
                    reward: 0.0,
                    terminated: false,
                    truncated: true,
                    life_lost: false,
                });
            }
        };
        self.failures = 0;
        let life_lost = matches!((self.lives, obs.lives), (Some(a), Some(b)) if b < a);
        self.lives = obs.lives;
        let terminated = obs.terminated;
        let truncated = obs.truncated && !terminated;
        if terminated || truncated {
            self.in_episode = false;
        }
        self.last_frame = frame.clone();
        Ok(Step {
            observation: Observation { frame },
            reward: obs.reward as f32,
            terminated,
            truncated,
            life_lost,
        })
    }

    fn describe(&self) -> String {
        let g = &self.game;
        let space = match &g.action_space {
            SpaceSpec::Discrete { n, .. } => format!("{n} discrete actions"),
            SpaceSpec::MultiBinary { n, .. } => format!("{n} keys"),
            SpaceSpec::MultiDiscrete { nvec, .. } => format!(
                "multi-discrete {nvec:?} as {} actions",
                g.action_space.count()
            ),
        };
        let pace = match g.fps {
            Some(f) => format!("{f} steps/s"),
            None => "unpaced".into(),
        };
        format!(
            "remote game `{}` from `{}` at {} (game protocol v{}): {}x{} {} frames, {space}, {pace}{}",
            g.name,
            self.server,
            self.link.address,
            protocol::PROTOCOL_VERSION,
            g.width,
            g.height,
            g.encoding,
            if g.lives { ", lives" } else { "" },
        )
    }
}

impl Drop for RemoteEnv {
    fn drop(&mut self) {
        link::close(&mut self.stream, "the trainer is closing");
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn multi_discrete_combinations_run_first_component_slowest() {
        let game = EnvInfo {
            name: String::new(),
            action_space: SpaceSpec::MultiDiscrete {
                nvec: vec![2, 3],
                names: vec!["a".into(), "b".into()],
            },
            width: 1,
            height: 1,
            encoding: wire::FrameEncoding::Rgb8,
            fps: None,
            lives: false,
            objects: Vec::new(),
            max_episode_steps: None,
        };
        let env = RemoteEnv {
            link: Link::from_config(&EnvSection::default(), PEER).unwrap(),
            stream: None,
            space: action_space(&game.action_space),
            game,
            server: String::new(),
            last_frame: Frame::new(1, 1),
            lives: None,
            in_episode: false,
            failures: 0,
            reconnects: 0,
            notes: Vec::new(),
        };
        assert_eq!(env.action_space(), ActionSpace::Discrete(6));
        assert_eq!(
            env.wire_action(&Action::Discrete(4)),
            Some(WireAction::List(vec![1, 1]))
        );
        assert_eq!(env.wire_action(&Action::Discrete(6)), None);
        assert_eq!(env.action_names()[5], "a=1,b=2");
        let want = RemoteSection {
            action_space: Some("discrete".into()),
            actions: Some(5),
            width: Some(1),
            height: Some(2),
        };
        let d = differences(&env.game, &want);
        assert_eq!(d.len(), 3, "{d:?}");
        assert!(d[1].contains("6 action combinations"), "{d:?}");
    }
}
