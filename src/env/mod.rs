//! Environments: a small [`Env`] trait ([`interface`]) and its adapters: Atari through ALE
//! ([`atari`], with the `atari` feature), the toy catch game ([`catch`]), Hollow Knight over
//! TCP ([`hollow_knight`]) and any game behind a game server over TCP ([`remote`], the game
//! protocol); the two TCP ones share their framing ([`wire`]) and connection handling
//! ([`link`]). [`make`] builds the one a config names. Beside them: [`frame`], frame resizing, the known Atari games and their reference scores ([`games`]), and
//! [`probe`], the random-action run behind `octorm env`.
//!
//! `terminated`, `truncated` and `life_lost` are three different facts and stay separate here;
//! the replay buffer decides what it stores as a termination (docs/method.md section 1).

#[cfg(feature = "atari")]
pub mod atari;
pub mod catch;
pub mod frame;
pub mod games;
pub mod hollow_knight;
pub mod interface;
pub mod link;
pub mod probe;
pub mod remote;
mod resize;
pub mod wire;

pub use frame::Frame;
pub use interface::{Action, ActionSpace, Env, EnvError, Observation, Step};
pub use resize::AreaResize;

use crate::config::{EnvKind, EnvSection};

/// Builds the environment a config names.
pub fn make(config: &EnvSection) -> Result<Box<dyn Env>, EnvError> {
    match config.kind {
        #[cfg(feature = "atari")]
        EnvKind::Atari => Ok(Box::new(atari::AtariEnv::new(config)?)),
        #[cfg(not(feature = "atari"))]
        EnvKind::Atari => Err(EnvError::NoAtari(config.game.clone())),
        EnvKind::Catch => Ok(Box::new(catch::CatchEnv::new(&config.catch))),
        EnvKind::HollowKnight => Ok(Box::new(hollow_knight::HollowKnightEnv::new(config)?)),
        EnvKind::Remote => Ok(Box::new(remote::RemoteEnv::new(config)?)),
    }
}
