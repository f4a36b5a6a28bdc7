//! Imagination: the actor-critic's only experience. From a replayed context the world model
//! runs its transformer over the real steps, then the actor picks each next action from the
//! features of the imagined state and the world model predicts the next latents, reward and
//! termination, for `train.imagine_horizon` steps.

use super::Head;
use super::Trajectories;
use super::policy::PolicyKind;
use crate::model::{Observation, WorldModel};
use burn::tensor::{Int, Tensor};

/// Imagines `horizon` steps from the context `obs` (`[n, c, ...]`) and its `actions`
/// (`[n, c]`) and returns the trajectories for the actor-critic. World model and actor are
/// the inference copies: no graph, no dropout.
pub fn imagine(
    wm: &WorldModel,
    actor: &Head,
    policy: PolicyKind,
    obs: &Observation,
    actions: Tensor<2, Int>,
    horizon: usize,
) -> Trajectories {
    let n = actions.dims()[0];
    let mut state = wm.start_imagination(obs, actions, horizon);
    let mut features = vec![wm.state_features(&state)];
    let (mut acts, mut rewards, mut conts) = (Vec::new(), Vec::new(), Vec::new());
    let mut log_probs = Vec::new();
    for _ in 0..horizon {
        let logits = actor.forward(features.last().expect("one state").clone());
        // The actor-critic takes the sampled keys as 0/1 values; the world model their bitmask.
        let sampled = policy.sample(logits.clone());
        let a = match policy {
            PolicyKind::Categorical(_) => sampled.clone().reshape([n]),
            PolicyKind::MultiBinary(_) | PolicyKind::KeyPairs(_) => {
                WorldModel::key_bitmask(sampled.clone())
            }
        };
        let step = wm.imagine_step(&mut state, a);
        let width = match policy {
            PolicyKind::Categorical(_) => 1,
            PolicyKind::MultiBinary(keys) | PolicyKind::KeyPairs(keys) => keys,
        };
        let sampled = sampled.reshape([n, width]);
        log_probs.push(policy.log_prob(logits, sampled.clone(), n).reshape([n, 1]));
        acts.push(sampled);
        rewards.push(step.reward.reshape([n, 1]));
        // Binary continuation, as the reference: the step terminates where p > 0.5.
        conts.push(
            step.termination_prob
                .lower_elem(0.5)
                .float()
                .reshape([n, 1]),
        );
        features.push(wm.state_features(&state));
    }
    let features: Vec<Tensor<3>> = features.into_iter().map(|f| f.unsqueeze_dim(1)).collect();
    Trajectories {
        features: Tensor::cat(features, 1),
        actions: Tensor::cat(acts, 1),
        rewards: Tensor::cat(rewards, 1),
        continues: Tensor::cat(conts, 1),
        behaviour_log_probs: Some(Tensor::cat(log_probs, 1)),
    }
}
