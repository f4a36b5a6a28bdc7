//! From the user's TOML sections to the model, agent and replay configs.

use crate::agent::AgentConfig;
use crate::agent::policy::{KeyPolicy, PolicyKind};
use crate::config::Config;
use crate::env::ActionSpace;
use crate::model::{Backbone, LossWeights, WorldModelConfig};
use crate::replay::ReplayConfig;

/// The world model a config describes, for an environment with action space `space` and an
/// extractor emitting `obj_dim`-sized features.
pub fn world_model_config(c: &Config, space: ActionSpace, obj_dim: usize) -> WorldModelConfig {
    let wm = &c.world_model;
    // What the TOML does not expose stays the paper's.
    let paper = WorldModelConfig::default();
    WorldModelConfig {
        modules: wm.modules,
        backbone: wm
            .backbone
            .unwrap_or_else(|| Backbone::reference_for(wm.modules)),
        num_objects: c.objects.names.len().max(1),
        obj_dim: obj_dim.max(1),
        num_actions: space.size(),
        multi_binary: matches!(space, ActionSpace::MultiBinary(_)),
        key_encoding: wm.key_encoding,
        object_hidden: wm.object_hidden,
        object_embed: wm.object_embed,
        object_categoricals: wm.object_categoricals,
        object_classes: wm.object_classes,
        image_size: c.env.image_size as usize,
        image_channels: paper.image_channels,
        visual_channels: wm.visual_channels,
        vis_final_width: (c.env.image_size as usize) >> wm.visual_stages,
        visual_categoricals: wm.visual_categoricals,
        visual_classes: wm.visual_classes,
        d_model: wm.d_model,
        num_layers: wm.num_layers,
        num_heads: wm.num_heads,
        ffn_hidden: wm.ffn_hidden,
        dropout: wm.dropout,
        max_seq_len: wm.max_seq_len,
        unimix: wm.unimix as f32,
        reward_bins: wm.reward_bins,
        reward_low: wm.reward_low as f32,
        reward_high: wm.reward_high as f32,
        free_bits: wm.free_bits as f32,
        loss_weights: LossWeights {
            reconstruction_objects: wm.reconstruction_weight as f32,
            reconstruction_visual: wm.reconstruction_weight as f32,
            reward: wm.reward_weight as f32,
            termination: wm.termination_weight as f32,
            dynamics: wm.dynamics_weight as f32,
            representation: wm.representation_weight as f32,
        },
        learning_rate: wm.learning_rate,
        adam_epsilon: wm.adam_epsilon as f32,
        adam_beta1: paper.adam_beta1,
        adam_beta2: paper.adam_beta2,
        grad_clip: wm.grad_clip as f32,
    }
}

/// The actor-critic a config describes over `feature_dim` world-model features.
pub fn agent_config(c: &Config, feature_dim: usize, space: ActionSpace) -> AgentConfig {
    let a = &c.agent;
    AgentConfig {
        feature_dim,
        policy: match (space, a.key_policy) {
            (ActionSpace::Discrete(n), _) => PolicyKind::Categorical(n),
            (ActionSpace::MultiBinary(n), KeyPolicy::Pairs) => PolicyKind::KeyPairs(n),
            (ActionSpace::MultiBinary(n), KeyPolicy::Independent) => PolicyKind::MultiBinary(n),
        },
        hidden: a.hidden,
        layers: a.layers,
        critic_bins: a.critic_bins,
        critic_low: c.world_model.reward_low as f32,
        critic_high: c.world_model.reward_high as f32,
        gamma: a.gamma as f32,
        lambda: a.lambda as f32,
        entropy_coef: a.entropy_coef as f32,
        learning_rate: a.learning_rate,
        adam_epsilon: a.adam_epsilon as f32,
        grad_clip: a.grad_clip as f32,
        slow_critic_decay: a.slow_critic_decay as f32,
        return_norm_decay: a.return_norm_decay as f32,
        return_percentile_low: a.return_percentile_low as f32,
        return_percentile_high: a.return_percentile_high as f32,
        slow_critic_target: a.slow_critic_target,
        lambda_bootstrap: a.lambda_bootstrap,
        return_norm_start: a.return_norm_start,
        return_percentile: a.return_percentile,
        critic_init: a.critic_init,
    }
}

/// The replay buffer a config describes.
pub fn replay_config(c: &Config, obj_dim: usize) -> ReplayConfig {
    let k = if c.world_model.modules.has_objects() {
        c.objects.names.len()
    } else {
        0
    };
    ReplayConfig {
        capacity: c.train.replay_capacity as usize,
        image_size: c.env.image_size as usize,
        num_objects: k,
        obj_dim: if k == 0 { 0 } else { obj_dim },
        precision: c.train.replay_precision,
        recency_fraction: c.train.recency_fraction,
        recency_base: c.train.recency_base,
        recency_mixture: c.train.recency_mixture,
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::model::ModuleSelection;

    /// The TOML defaults and the model's and agent's paper configs are one set of numbers:
    /// a default config must describe exactly the paper's model and agent, for every module
    /// selection and both kinds of action space.
    #[test]
    fn default_config_is_the_paper_model_and_agent() {
        let obj_dim = 2048;
        for modules in [
            ModuleSelection::Both,
            ModuleSelection::Objects,
            ModuleSelection::Visual,
        ] {
            for space in [ActionSpace::Discrete(6), ActionSpace::MultiBinary(8)] {
                let mut c = Config::default();
                c.world_model.modules = modules;
                let wm = world_model_config(&c, space, obj_dim);
                // A default config names no objects; the model still gets one slot.
                let paper = WorldModelConfig {
                    multi_binary: matches!(space, ActionSpace::MultiBinary(_)),
                    ..WorldModelConfig::paper(modules, 1, obj_dim, space.size())
                };
                assert_eq!(wm, paper, "{modules:?}, {space:?}");

                let feature_dim = wm.feature_dim();
                // Held keys as the reference takes them: a pair of logits per key.
                let policy = match space {
                    ActionSpace::Discrete(n) => PolicyKind::Categorical(n),
                    ActionSpace::MultiBinary(n) => PolicyKind::KeyPairs(n),
                };
                assert_eq!(
                    agent_config(&c, feature_dim, space),
                    AgentConfig::paper(feature_dim, policy),
                    "{modules:?}, {space:?}"
                );
            }
        }
    }
}
