//! Errors of the world model: invalid configurations and inputs that do not fit the model.

use thiserror::Error;

/// Why a world-model configuration or input was refused.
#[derive(Debug, Clone, PartialEq, Eq, Error)]
pub enum ModelError {
    /// A size or switch in the configuration cannot produce a working model.
    #[error("invalid world-model config: {0}")]
    InvalidConfig(String),
    /// An input tensor does not match what the configured model expects.
    #[error("world-model input does not fit the model: {0}")]
    InvalidInput(String),
}
