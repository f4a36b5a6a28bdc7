//! octorm: object-centric model-based reinforcement learning (OC-STORM) in Rust.
//!
//! Data flows one way: [`env`] → [`objects`] → [`replay`] → [`model`] (world model,
//! imagination) → [`agent`] (actor-critic) → [`env`]. The binary is a thin layer over [`cli`].

pub mod agent;
pub mod alloc;
pub mod cli;
pub mod commands;
pub mod config;
pub mod device;
pub mod env;
pub mod hk_bridge;
pub mod logging;
pub mod model;
pub mod objects;
pub mod plot;
pub mod replay;
pub mod train;
pub mod video;
