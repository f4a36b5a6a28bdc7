//! octorm: object-centric model-based reinforcement learning (OC-STORM) in Rust.
//!
//! Data flows one way: [`env`] → [`objects`] → replay → world model → imagination → actor-critic
//! → [`env`]. The binary is a thin layer over [`cli`].

pub mod cli;
pub mod commands;
pub mod config;
pub mod device;
pub mod env;
pub mod objects;
pub mod video;
