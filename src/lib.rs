//! octorm: object-centric model-based reinforcement learning (OC-STORM) in Rust.
pub mod model;
