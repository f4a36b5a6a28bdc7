//! The interface every environment adapter implements ([`Env`]) and what it exchanges with the
//! agent: the action space and actions, observations, steps, and the errors.

use super::frame::Frame;
use super::hollow_knight::error::HollowKnightError;
use super::remote::error::RemoteError;

/// What an agent may do each step.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum ActionSpace {
    /// One of `n` actions.
    Discrete(usize),
    /// `n` independent on/off keys (Hollow Knight's W A S D J K L I).
    MultiBinary(usize),
}

impl ActionSpace {
    /// Number of actions (Discrete) or keys (MultiBinary).
    pub fn size(&self) -> usize {
        match *self {
            ActionSpace::Discrete(n) | ActionSpace::MultiBinary(n) => n,
        }
    }

    /// The action an agent's code means: an action index (Discrete) or a key bitmask
    /// (MultiBinary), as replay and the world model store it.
    pub fn action(&self, code: u64) -> Action {
        match *self {
            ActionSpace::Discrete(_) => Action::Discrete(code as usize),
            ActionSpace::MultiBinary(_) => Action::MultiBinary(code),
        }
    }

    /// A uniformly random action code: an index, or each key on with probability 1/2.
    pub fn random_code(&self, rng: &mut impl rand::Rng) -> u64 {
        match *self {
            ActionSpace::Discrete(n) => rng.random_range(0..n) as u64,
            ActionSpace::MultiBinary(n) => rng.random::<u64>() & ((1u64 << n) - 1),
        }
    }

    /// [`random_code`](Self::random_code) as an action.
    pub fn random(&self, rng: &mut impl rand::Rng) -> Action {
        self.action(self.random_code(rng))
    }
}

/// One action, matching the environment's [`ActionSpace`].
#[derive(Debug, Clone, PartialEq, Eq)]
pub enum Action {
    Discrete(usize),
    /// Bit `i` set = key `i` held down.
    MultiBinary(u64),
}

/// What an environment shows after a reset or a step.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Observation {
    /// The full-resolution RGB frame (210x160 for Atari); the object extractor reads this one,
    /// the visual module a resized copy.
    pub frame: Frame,
}

/// The outcome of one agent step.
#[derive(Debug, Clone, PartialEq)]
pub struct Step {
    pub observation: Observation,
    /// Reward summed over the step's raw frames.
    pub reward: f32,
    /// The game ended (game over).
    pub terminated: bool,
    /// The episode was cut by a time limit; never a termination.
    pub truncated: bool,
    /// A life was lost on this step; the episode goes on unless `terminated`.
    pub life_lost: bool,
}

/// An environment adapter.
pub trait Env {
    fn action_space(&self) -> ActionSpace;
    /// A human-readable name per action (Discrete) or key (MultiBinary).
    fn action_names(&self) -> Vec<String>;
    /// `(width, height)` of the full-resolution frame.
    fn frame_size(&self) -> (usize, usize);
    /// Starts an episode. `Some(seed)` reseeds the environment (same seed, same episodes);
    /// `None` continues the current random stream.
    fn reset(&mut self, seed: Option<u64>) -> Result<Observation, EnvError>;
    fn step(&mut self, action: &Action) -> Result<Step, EnvError>;
    /// One line describing the environment and its protocol, for logs.
    fn describe(&self) -> String;
    /// Ground-truth object masks of the current frame, where the environment knows them
    /// (the toy game does; Atari does not): one byte per pixel, 0 = background, `i` = object
    /// `i` (1-based, in the order of `objects.names`).
    fn object_masks(&self) -> Option<Vec<u8>> {
        None
    }
    /// Messages about the environment's own health since the last call (a dropped
    /// connection, a reconnect), for the run log.
    fn take_notes(&mut self) -> Vec<String> {
        Vec::new()
    }
    /// The environment's whole state (emulator, random stream, episode counters) as bytes, so
    /// a resumed run continues the same episode; `None` where it cannot be captured (a game on
    /// another machine).
    fn save_state(&self) -> Result<Option<Vec<u8>>, EnvError> {
        Ok(None)
    }
    /// Restores what [`save_state`](Self::save_state) returned on an environment built from the
    /// same config; the next `step` continues from there.
    fn restore_state(&mut self, _state: &[u8]) -> Result<(), EnvError> {
        Err(EnvError::State(format!(
            "{} cannot restore a saved state",
            self.describe()
        )))
    }
}

#[derive(Debug, thiserror::Error)]
pub enum EnvError {
    #[error("unknown Atari game `{0}`")]
    UnknownGame(String),
    #[error(
        "this octorm was built without the `atari` feature (no ALE); rebuild with it to play `{0}`"
    )]
    NoAtari(String),
    #[error("cannot write the ROM for `{game}` to {path}")]
    RomWrite {
        game: String,
        path: std::path::PathBuf,
        #[source]
        source: std::io::Error,
    },
    #[error("action {action:?} does not fit the action space {space:?}")]
    InvalidAction { action: Action, space: ActionSpace },
    #[error("step called before reset")]
    NotReset,
    #[error("saved environment state: {0}")]
    State(String),
    #[error(transparent)]
    HollowKnight(#[from] HollowKnightError),
    #[error(transparent)]
    Remote(#[from] RemoteError),
}
