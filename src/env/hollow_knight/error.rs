//! What can stop the Hollow Knight environment.

use crate::env::link::LinkError;

/// What can stop the Hollow Knight environment.
#[derive(Debug, thiserror::Error)]
pub enum HollowKnightError {
    #[error(transparent)]
    Link(#[from] LinkError),
    #[error(
        "the Hollow Knight bridge at {address} announces {got}; this environment needs {expected}"
    )]
    Incompatible {
        address: String,
        got: String,
        expected: String,
    },
    #[error(
        "unknown Hollow Knight boss `{boss}` and no env.major_enemies given; known bosses: {known}"
    )]
    UnknownBoss { boss: String, known: String },
}
