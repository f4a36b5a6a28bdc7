//! Memory a run will hold, checked against what the machine has before anything is allocated:
//! the replay buffer takes `train.replay_capacity` steps at once, and an allocation larger than
//! the machine aborts the process (after the warm-up had been spent, before this check). The
//! models and one train step are estimated from below (their weight matrices, the optimiser's
//! state, the largest activations), so a run refused here could not have run; one that passes
//! may still need more.

use crate::agent::AgentConfig;
use crate::config::TrainSection;
use crate::model::{Backbone, WorldModelConfig};
use crate::replay::ReplayConfig;

/// A run that cannot fit in this machine's memory.
#[derive(Debug, thiserror::Error)]
#[error(
    "this run needs at least {} of memory ({parts}), but this machine has {} available; lower train.replay_capacity (or store object features as train.replay_precision = \"f16\"), the batch sizes or the model's sizes",
    human_bytes(*need),
    human_bytes(*available)
)]
pub struct MemoryError {
    /// What the estimate is made of, for the message: `replay 12.3 GB, ...`.
    pub parts: String,
    pub need: u64,
    pub available: u64,
}

/// The transformer's attention blocks: a spatial and a temporal one per layer, or STORM's
/// temporal one.
fn attention_blocks(c: &WorldModelConfig) -> u64 {
    let per_layer = match c.backbone {
        Backbone::SpatialTemporal => 2,
        Backbone::Storm => 1,
    };
    c.num_layers as u64 * per_layer
}

/// A lower bound on the world model's parameters: the weight matrices of its transformer, VAEs,
/// token stems and heads (biases, norms and embeddings left out).
pub fn world_model_params(c: &WorldModelConfig) -> u64 {
    let (d, f) = (c.d_model as u64, c.ffn_hidden as u64);
    let mut n = attention_blocks(c) * (4 * d * d + 2 * d * f);
    let a = c.action_inputs() as u64;
    if c.modules.has_objects() {
        let (o, h, e) = (
            c.obj_dim as u64,
            c.object_hidden as u64,
            c.object_embed as u64,
        );
        let z = c.obj_latent_dim() as u64;
        // Encoder obj_dim -> h -> h -> embed, decoder latent -> h -> obj_dim at least.
        n += o * h + h * h + h * e + z * h + h * o;
        n += (z + a) * d;
    }
    if c.modules.has_visual() {
        let stages = (c.image_size / c.vis_final_width.max(1)).max(1).ilog2();
        let mut ch = c.visual_channels as u64;
        // 4 x 4 kernels, channels doubling at each stride-2 stage; the decoder mirrors it.
        let mut convs = c.image_channels as u64 * ch * 16;
        for _ in 1..stages {
            convs += ch * 2 * ch * 16;
            ch *= 2;
        }
        let flat = ch * (c.vis_final_width as u64).pow(2);
        let z = c.vis_latent_dim() as u64;
        n += 2 * convs + 2 * flat * z + (z + a) * d;
    }
    n + d * c.reward_bins as u64
}

/// A lower bound on the actor's, the critic's and the slow critic's parameters.
pub fn agent_params(c: &AgentConfig) -> u64 {
    let (fd, h, l) = (c.feature_dim as u64, c.hidden as u64, c.layers as u64);
    let body = fd * h + l.saturating_sub(1) * h * h;
    let logits = c.policy.num_logits() as u64;
    3 * body + h * (logits + 2 * c.critic_bins as u64)
}

/// A lower bound on one train step's activations, in floats: the transformer's inputs and
/// feed-forward hidden values kept for the backward pass over a world-model batch, the visual
/// encoder's first feature maps, and the key/value cache of an imagination.
pub fn train_step_floats(c: &WorldModelConfig, t: &TrainSection) -> u64 {
    let tokens = c.tokens_per_step() as u64;
    let blocks = attention_blocks(c);
    let (d, f) = (c.d_model as u64, c.ffn_hidden as u64);
    let steps = (t.batch_size * t.batch_length) as u64;
    let mut n = steps * tokens * blocks * (d + f);
    if c.modules.has_visual() {
        let half = (c.image_size / 2) as u64;
        n += steps * c.visual_channels as u64 * half * half;
    }
    let imagined = (t.imagine_every.max(1) * t.imagine_batch_size) as u64
        * (t.imagine_context + t.imagine_horizon) as u64;
    // Keys and values of every temporal block (spatial blocks keep no cache).
    n + imagined * tokens * c.num_layers as u64 * 2 * d
}

/// The memory this machine can give a new process without swapping, where the system says
/// (`MemAvailable` in /proc/meminfo on Linux).
pub fn available_bytes() -> Option<u64> {
    let text = std::fs::read_to_string("/proc/meminfo").ok()?;
    let line = text.lines().find(|l| l.starts_with("MemAvailable:"))?;
    let kb: u64 = line.split_whitespace().nth(1)?.parse().ok()?;
    Some(kb * 1024)
}

/// Refuses a run whose replay buffer, models (weights, gradients and Adam's two moments) and
/// one train step's activations (float32) together exceed `available` bytes (nothing to check
/// where the machine's memory is unknown).
pub fn check(
    replay: &ReplayConfig,
    world_model: &WorldModelConfig,
    agent: &AgentConfig,
    train: &TrainSection,
    available: Option<u64>,
) -> Result<(), MemoryError> {
    let replay_bytes = (replay.capacity as u64).saturating_mul(replay.bytes_per_step() as u64);
    let params = world_model_params(world_model) + agent_params(agent);
    let model_bytes = params.saturating_mul(16);
    let step_bytes = train_step_floats(world_model, train).saturating_mul(4);
    let need = replay_bytes
        .saturating_add(model_bytes)
        .saturating_add(step_bytes);
    match available {
        Some(available) if need > available => Err(MemoryError {
            parts: format!(
                "replay {} ({} steps of {} bytes), models {}, one train step {}",
                human_bytes(replay_bytes),
                replay.capacity,
                replay.bytes_per_step(),
                human_bytes(model_bytes),
                human_bytes(step_bytes)
            ),
            need,
            available,
        }),
        _ => Ok(()),
    }
}

/// `12.3 GB`, `512.0 MB`.
fn human_bytes(n: u64) -> String {
    let n = n as f64;
    if n >= 1e9 {
        format!("{:.1} GB", n / 1e9)
    } else {
        format!("{:.1} MB", n / 1e6)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::agent::policy::PolicyKind;
    use crate::model::ModuleSelection;
    use crate::replay::{Precision, RecencyMixture};
    use burn::module::Module;
    use burn::tensor::Device;

    fn replay(capacity: usize) -> ReplayConfig {
        ReplayConfig {
            capacity,
            image_size: 64,
            num_objects: 0,
            obj_dim: 0,
            precision: Precision::F32,
            recency_fraction: 0.0,
            recency_base: 1.0,
            recency_mixture: RecencyMixture::default(),
        }
    }

    #[test]
    fn a_run_larger_than_the_memory_is_refused_with_its_parts() {
        let wm = WorldModelConfig::paper(ModuleSelection::Visual, 0, 0, 6);
        let agent = AgentConfig::paper(wm.feature_dim(), PolicyKind::Categorical(6));
        let t = TrainSection::default();
        let check = |capacity, available| check(&replay(capacity), &wm, &agent, &t, available);
        assert!(check(100_000, Some(8 << 30)).is_ok());
        assert!(check(100_000_000, None).is_ok());
        let text = check(100_000_000, Some(8 << 30)).unwrap_err().to_string();
        assert!(
            text.contains("replay 1230.4 GB") && text.contains("8.6 GB available"),
            "{text}"
        );
        assert!(available_bytes().is_some_and(|b| b > 0));
    }

    /// The estimates are lower bounds of the real models, and not far below them.
    #[test]
    fn the_parameter_estimates_bound_the_real_models_from_below() {
        let device = Device::flex();
        for modules in [
            ModuleSelection::Both,
            ModuleSelection::Visual,
            ModuleSelection::Objects,
        ] {
            let wm = WorldModelConfig::paper(modules, 3, 64, 6);
            let real = wm.init(&device).num_params() as u64;
            let est = world_model_params(&wm);
            assert!(
                est <= real && est * 2 >= real,
                "{modules:?}: {est} of {real}"
            );
            let agent = AgentConfig::paper(wm.feature_dim(), PolicyKind::Categorical(6));
            let real = crate::agent::Agent::new(agent.clone(), &device)
                .nets
                .num_params() as u64;
            let est = agent_params(&agent);
            assert!(
                est <= real && est * 2 >= real,
                "{modules:?}: agent {est} of {real}"
            );
        }
    }
}
