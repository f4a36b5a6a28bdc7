//! The OC-STORM world model: object and visual categorical VAEs, a spatial-temporal transformer
//! with a key/value cache for imagination, dynamics/reward/termination heads, the losses and the
//! world-model update.
//!
//! The files, by role:
//! - configuration: [`config`] (every size and hyperparameter, the module selection and the
//!   backbone), [`error`];
//! - encoders and decoders: [`object_vae`] (the object MLP VAE), [`visual_vae`] (the CNN VAE),
//!   [`latent`] (categorical latents: unimix, straight-through samples, KL terms), [`draws`]
//!   (uniforms given from outside for those samples, for the parity tests);
//! - the sequence model: [`stems`] (latent + action tokens), [`transformer`] (spatial and
//!   temporal attention blocks, the key/value cache), [`heads`] (dynamics, reward and
//!   termination), [`layers`] (the MLP and feed-forward building blocks);
//! - training: [`losses`], [`world_model`] (the model: encode, observe, losses, imagination
//!   steps), [`optim`] (the world-model update: Adam with global-norm clipping), [`param_ids`];
//! - [`kernels`]: the CPU kernels the layers above call (convolutions, linear, the
//!   normalisations, activations, Adam's update, cached attention), apart from the method.
//!
//! One code path serves the three module configurations of the paper (objects only, visual only
//! = STORM, both = OC-STORM); see [`ModuleSelection`]. Visual only runs STORM's own backbone by
//! default, as the reference does, or OC-STORM's with one token; see [`Backbone`].
//!
//! # Use
//!
//! ```text
//! let cfg = WorldModelConfig::paper(ModuleSelection::Both, k, obj_dim, num_actions);
//! let mut model = cfg.init(&device.autodiff());
//! let mut optim = WorldModelOptimizer::new(&cfg);
//! // training: batch = WorldModelBatch { observation, actions, rewards, terminations }
//! let (next, stats) = optim.step(model, &batch);   // stats.losses: named scalars
//! model = next;
//! // imagination, on the inference copy (no dropout, no graph):
//! let frozen = model.valid();
//! let mut state = frozen.start_imagination(&context_observation, context_actions, horizon);
//! for _ in 0..horizon {
//!     let features = frozen.state_features(&state);         // [batch, cfg.feature_dim()]
//!     let actions = policy(features);                       // [batch] Int
//!     let step = frozen.imagine_step(&mut state, actions);  // reward, termination_prob
//! }
//! ```

pub mod config;
pub mod draws;
pub mod error;
pub mod heads;
pub mod kernels;
pub mod latent;
pub mod layers;
pub mod losses;
pub mod object_vae;
pub mod optim;
pub mod param_ids;
pub mod stems;
pub mod transformer;
pub mod visual_vae;
pub mod world_model;

pub use config::{Backbone, KeyEncoding, LossWeights, ModuleSelection, WorldModelConfig};
pub use error::ModelError;
pub use optim::{
    RewardProbe, WorldModelOptimizer, WorldModelStats, clip_grad_norm, global_grad_norm,
};
pub use transformer::KvCache;
pub use world_model::{
    ImaginationState, ImaginedStep, Latents, Observation, Posterior, Priors, WorldModel,
    WorldModelBatch, WorldModelLosses, WorldModelOutput,
};
