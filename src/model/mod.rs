//! The OC-STORM world model: object and visual categorical VAEs, a spatial-temporal transformer
//! with a key/value cache for imagination, dynamics/reward/termination heads, the losses and the
//! world-model update.
//!
//! One code path serves the three module configurations of the paper (objects only, visual only
//! = STORM, both = OC-STORM); see [`ModuleSelection`].

pub mod bench;
pub mod config;
pub mod error;
pub mod heads;
pub mod latent;
pub mod layers;
pub mod losses;
pub mod object_vae;
pub mod optim;
pub mod stems;
pub mod transformer;
pub mod visual_vae;
pub mod world_model;

pub use config::{LossWeights, ModuleSelection, WorldModelConfig};
pub use error::ModelError;
pub use optim::{WorldModelOptimizer, WorldModelStats, clip_grad_norm, global_grad_norm};
pub use transformer::KvCache;
pub use world_model::{
    ImaginationState, ImaginedStep, Latents, Observation, Posterior, Priors, WorldModel,
    WorldModelBatch, WorldModelLosses, WorldModelOutput,
};
