//! Hollow Knight boss fights (docs/method.md section 7), played over TCP: the game runs on a Windows
//! machine with the event mod and the game-side bridge, which listens for this environment,
//! the trainer side. The wire protocol is in [`protocol`] and
//! `docs/hollow-knight-protocol.md`; the mod's log lines in [`events`].
//!
//! # Actions
//!
//! `ActionSpace::MultiBinary(8)`, keys `W A S D J K L I` (move up, left, down, right; attack;
//! jump; dash; spell): bit `i` of the mask holds key `i` down until the next step. The bridge
//! presses and releases only the keys that changed.
//!
//! # Reward, life loss, episode end
//!
//! Computed here from the events in each observation, as the OC-STORM reference does
//! ([`reward`] has each term):
//!
//! - damage dealt: `-delta / 32` per enemy health drop, weight 1 on the boss, 0.3 on other
//!   enemies (`env.nail_damage`, `env.minor_enemy_weight`, boss from `env.boss`);
//! - healing: `+2` per mask (`env.heal_reward`);
//! - damage taken: no reward; [`Step::life_lost`], which the replay buffer stores as a
//!   termination;
//! - the scene going back to `GG_Workshop` (`env.hub_scene`): [`Step::terminated`]; a win
//!   when the player's health, tracked from the events since the reset's `hp`, is above 0
//!   ([`HollowKnightEnv::last_win`]). An observation the bridge marks `terminated` ends the
//!   episode too; without a hub event in it, its `win` flag is the verdict.
//! - an observation the bridge marks `truncated` (its watchdog, the game leaving the fight
//!   some other way) truncates the episode.
//!
//! The reset observation's events are not scored (the reference skips to the log's end when a
//! fight starts).
//!
//! # A dropped connection
//!
//! When the connection fails during a step (closed, reset, a timeout, a message that does not
//! decode, an `Error` from the bridge), the step returns the last frame with no reward and
//! `truncated = true`, so the episode closes cleanly and the replay keeps every stored step.
//! The next [`reset`](Env::reset) reconnects, waiting `env.reconnect_backoff_secs` before the
//! first retry and twice as long before each next one, for at most `env.reconnect_attempts`
//! retries and `env.reconnect_max_secs` seconds. Each drop and reconnection is printed to
//! stderr (`hollow_knight: ...`) and kept in [`HollowKnightEnv::notes`]. A refused handshake
//! (another protocol version, a wrong token) is an error at once: retrying cannot fix it.

pub mod error;
pub mod events;
pub mod protocol;
pub mod reward;

pub use error::HollowKnightError;

use super::frame::Frame;
use super::interface::{Action, ActionSpace, Env, EnvError, Observation, Step};
use super::link::{self, Backoff, Link, connect_retrying};
use crate::config::EnvSection;
use protocol::{GameConfig, Message, ProtocolError};
use reward::{RewardTerms, Scorer};
use std::net::TcpStream;
use std::time::Duration;

/// The keys, in bit order.
pub const KEYS: [&str; 8] = ["W", "A", "S", "D", "J", "K", "L", "I"];
/// The trainer side of a Hollow Knight fight.
pub struct HollowKnightEnv {
    config: EnvSection,
    link: Link,
    stream: Option<TcpStream>,
    /// The game as the first Welcome announced it; a reconnection must announce the same.
    game: GameConfig,
    bridge: String,
    scorer: Scorer,
    last_frame: Frame,
    in_episode: bool,
    last_win: Option<bool>,
    reconnects: u64,
    notes: Vec<String>,
    /// Notes already handed to [`Env::take_notes`].
    notes_taken: usize,
}

impl HollowKnightEnv {
    /// Connects to the bridge at `config.address` (retrying as the config allows) and learns
    /// the game's frame size, key map and boss.
    pub fn new(config: &EnvSection) -> Result<Self, EnvError> {
        let link = Link::from_config(config, PEER).map_err(HollowKnightError::from)?;
        let mut backoff = Backoff::new(&link);
        let (stream, welcome) = connect_retrying(&link, &mut backoff, &handshake(&link.token))
            .map_err(HollowKnightError::from)?;
        let game = welcome.game;
        if game.keys.len() != KEYS.len() {
            return Err(HollowKnightError::Incompatible {
                address: link.address.clone(),
                got: format!("{} keys ({})", game.keys.len(), game.keys.join(" ")),
                expected: format!("{} keys ({})", KEYS.len(), KEYS.join(" ")),
            }
            .into());
        }
        let boss = if config.boss.trim().is_empty() {
            game.boss.clone()
        } else {
            config.boss.clone()
        };
        let mut terms = if config.major_enemies.is_empty() {
            let names =
                reward::major_enemies(&boss).ok_or_else(|| HollowKnightError::UnknownBoss {
                    boss: boss.clone(),
                    known: reward::known_bosses().join(", "),
                })?;
            RewardTerms::reference(names)
        } else {
            let names: Vec<&str> = config.major_enemies.iter().map(String::as_str).collect();
            RewardTerms::reference(&names)
        };
        terms.nail_damage = config.nail_damage;
        terms.minor_enemy_weight = config.minor_enemy_weight;
        terms.heal_reward = config.heal_reward;
        terms.hub_scene = config.hub_scene.clone();
        let last_frame = Frame::new(game.width as usize, game.height as usize);
        Ok(Self {
            config: config.clone(),
            link,
            stream: Some(stream),
            game,
            bridge: welcome.server,
            scorer: Scorer::new(terms),
            last_frame,
            in_episode: false,
            last_win: None,
            reconnects: 0,
            notes: Vec::new(),
            notes_taken: 0,
        })
    }

    /// The game as the bridge announced it.
    pub fn game(&self) -> &GameConfig {
        &self.game
    }

    /// The reward constants in use.
    pub fn reward_terms(&self) -> &RewardTerms {
        self.scorer.terms()
    }

    /// The player's health, from the reset's `hp` and the events since.
    pub fn hp(&self) -> i64 {
        self.scorer.hp()
    }

    /// Whether the last episode that terminated was won; `None` before the first, and after a
    /// reset until the next termination.
    pub fn last_win(&self) -> Option<bool> {
        self.last_win
    }

    /// How many times the environment reconnected after a drop.
    pub fn reconnects(&self) -> u64 {
        self.reconnects
    }

    /// Every drop and reconnection so far, in order (also printed to stderr).
    pub fn notes(&self) -> &[String] {
        &self.notes
    }

    fn note(&mut self, text: String) {
        tracing::warn!("hollow_knight: {text}");
        self.notes.push(text);
    }

    fn drop_connection(&mut self, why: &str) {
        link::close(&mut self.stream, why);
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
        let mut io = protocol::Deadline::new(
            stream,
            timeout,
            format!("the bridge's Observation answering {}", msg.kind()),
        );
        let o = protocol::request_observation(&mut io, msg, "the bridge")?;
        if (o.width, o.height) != (self.game.width, self.game.height) {
            return Err(ProtocolError::Invalid {
                kind: "Observation",
                detail: format!(
                    "frame {}x{}, but the game was announced as {}x{}",
                    o.width, o.height, self.game.width, self.game.height
                ),
            });
        }
        Ok(o)
    }

    /// Connects again after a drop, checking the bridge still runs the same game.
    fn reconnect(&mut self, backoff: &mut Backoff) -> Result<(), HollowKnightError> {
        let (stream, welcome) =
            connect_retrying(&self.link, backoff, &handshake(&self.link.token))?;
        let (old, new) = (&self.game, &welcome.game);
        if (new.width, new.height, new.keys.len()) != (old.width, old.height, old.keys.len()) {
            return Err(HollowKnightError::Incompatible {
                address: self.link.address.clone(),
                got: format!("{}x{} with {} keys", new.width, new.height, new.keys.len()),
                expected: format!(
                    "the {}x{} with {} keys it announced first",
                    old.width,
                    old.height,
                    old.keys.len()
                ),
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
}

/// Who a Hollow Knight trainer talks to, for messages.
const PEER: &str = "the Hollow Knight bridge";

/// Who this trainer says it is in its Hello.
const CLIENT: &str = concat!("octorm ", env!("CARGO_PKG_VERSION"));

/// The Hollow Knight handshake with `token`.
fn handshake(
    token: &str,
) -> impl Fn(&mut protocol::Deadline<'_>) -> Result<protocol::Welcome, ProtocolError> + '_ {
    move |io| protocol::client_handshake(io, token, CLIENT)
}

impl Env for HollowKnightEnv {
    fn take_notes(&mut self) -> Vec<String> {
        let new = self.notes[self.notes_taken..].to_vec();
        self.notes_taken = self.notes.len();
        new
    }

    fn action_space(&self) -> ActionSpace {
        ActionSpace::MultiBinary(KEYS.len())
    }

    fn action_names(&self) -> Vec<String> {
        KEYS.iter().map(|k| k.to_string()).collect()
    }

    fn frame_size(&self) -> (usize, usize) {
        (self.game.width as usize, self.game.height as usize)
    }

    /// Starts a fight. The game cannot be seeded; `seed` is ignored.
    fn reset(&mut self, _seed: Option<u64>) -> Result<Observation, EnvError> {
        self.in_episode = false;
        self.last_win = None;
        let mut backoff = Backoff::new(&self.link);
        loop {
            if self.stream.is_none() {
                self.reconnect(&mut backoff)?;
            }
            let timeout = self.link.reset_timeout;
            let result = self
                .exchange(&Message::Reset(protocol::Reset {}), timeout)
                .and_then(|o| Ok((protocol::decode_frame(&o)?, o.hp)));
            match result {
                Ok((frame, hp)) => {
                    self.scorer.start(hp);
                    self.last_frame = frame.clone();
                    self.in_episode = true;
                    return Ok(Observation { frame });
                }
                Err(e) => {
                    let why = format!("reset failed: {e}");
                    self.drop_connection(&why);
                    self.note(format!("{why}; reconnecting to {}", self.link.address));
                    if !backoff.wait(&self.link.address, &e) {
                        return Err(HollowKnightError::from(backoff.gave_up(&self.link, &e)).into());
                    }
                }
            }
        }
    }

    fn step(&mut self, action: &Action) -> Result<Step, EnvError> {
        if !self.in_episode {
            return Err(EnvError::NotReset);
        }
        let keys = match *action {
            Action::MultiBinary(m) if m < 1 << KEYS.len() => m as u32,
            _ => {
                return Err(EnvError::InvalidAction {
                    action: action.clone(),
                    space: self.action_space(),
                });
            }
        };
        let timeout = self.link.step_timeout;
        let result = self
            .exchange(&Message::Step(protocol::Step { keys }), timeout)
            .and_then(|o| Ok((protocol::decode_frame(&o)?, o)));
        let (frame, obs) = match result {
            Ok(ok) => ok,
            Err(e) => {
                let why = format!("connection lost during a step: {e}");
                self.drop_connection(&why);
                self.note(format!(
                    "{why}; the episode ends truncated and the next reset reconnects"
                ));
                self.in_episode = false;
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
        let outcome = self.scorer.score(&obs.events);
        let terminated = outcome.fight_over || obs.terminated;
        let truncated = obs.truncated && !terminated;
        if terminated {
            self.last_win = Some(if outcome.fight_over {
                outcome.hp > 0
            } else {
                obs.win
            });
        }
        if terminated || truncated {
            self.in_episode = false;
        }
        self.last_frame = frame.clone();
        Ok(Step {
            observation: Observation { frame },
            reward: outcome.reward as f32,
            terminated,
            truncated,
            life_lost: outcome.life_lost,
        })
    }

    fn describe(&self) -> String {
        let g = &self.game;
        let boss = if self.config.boss.trim().is_empty() {
            &g.boss
        } else {
            &self.config.boss
        };
        format!(
            "Hollow Knight, boss {boss}, over TCP to the bridge `{}` at {} (protocol v{}): {}x{} {} frames at {} steps/s, keys {} (bridge keys {})",
            self.bridge,
            self.link.address,
            protocol::PROTOCOL_VERSION,
            g.width,
            g.height,
            g.encoding,
            g.fps,
            KEYS.join(" "),
            g.keys.join(" "),
        )
    }
}

impl Drop for HollowKnightEnv {
    fn drop(&mut self) {
        self.drop_connection("the trainer is closing");
    }
}
