//! What can stop the remote environment.

use crate::env::link::LinkError;

/// What can stop the remote environment.
#[derive(Debug, thiserror::Error)]
pub enum RemoteError {
    #[error(transparent)]
    Link(#[from] LinkError),
    #[error(
        "the game server `{server}` at {address} declares a game that does not match the config: {}",
        .differences.join("; ")
    )]
    Mismatch {
        server: String,
        address: String,
        differences: Vec<String>,
    },
    #[error(
        "the game server at {address} came back with another game: {}",
        .differences.join("; ")
    )]
    Changed {
        address: String,
        differences: Vec<String>,
    },
    #[error(
        "the game server at {address} failed {failures} times in a row without a good step between (env.reconnect_attempts = {allowed}); last: {last}"
    )]
    Failing {
        address: String,
        failures: u32,
        allowed: u32,
        last: String,
    },
}
