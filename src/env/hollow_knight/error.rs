//! What can stop the Hollow Knight environment.

use super::protocol::ProtocolError;
use std::path::PathBuf;

/// What can stop the Hollow Knight environment.
#[derive(Debug, thiserror::Error)]
pub enum HollowKnightError {
    #[error("cannot read the Hollow Knight token file {path}")]
    TokenFile {
        path: PathBuf,
        #[source]
        source: std::io::Error,
    },
    #[error("the Hollow Knight token file {0} is empty")]
    EmptyTokenFile(PathBuf),
    #[error("cannot resolve the Hollow Knight bridge address `{address}`: {detail}")]
    Address { address: String, detail: String },
    #[error(
        "cannot reach the Hollow Knight bridge at {address} after {attempts} attempt{} in {seconds:.1} s; last error: {last}",
        plural(.attempts)
    )]
    Unreachable {
        address: String,
        attempts: u32,
        seconds: f64,
        last: String,
    },
    #[error("the Hollow Knight bridge at {address} refused this trainer")]
    Refused {
        address: String,
        #[source]
        source: ProtocolError,
    },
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

fn plural(n: &u32) -> &'static str {
    if *n == 1 { "" } else { "s" }
}
