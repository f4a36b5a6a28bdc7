//! The world-model update: Adam with global-norm gradient clipping.
//!
//! burn's built-in clipping works per tensor, which changes the direction of the update; the
//! reference clips the norm of all gradients taken together (`clip_grad_norm_`), so this module
//! does that itself.

use burn::module::{Module, ModuleVisitor, Param};
use burn::optim::{GradientsParams, ModuleOptimizer};
use burn::tensor::Tensor;

use super::config::WorldModelConfig;
use super::world_model::{WorldModel, WorldModelBatch};

struct SquaredNorms<'a> {
    grads: &'a GradientsParams,
    sums: Vec<Tensor<1>>,
}

impl ModuleVisitor for SquaredNorms<'_> {
    fn visit_float<const D: usize>(&mut self, param: &Param<Tensor<D>>) {
        if let Some(g) = self.grads.get::<D>(param.id) {
            self.sums.push(g.square().sum());
        }
    }
}

struct Scale<'a> {
    grads: &'a mut GradientsParams,
    factor: f32,
}

impl ModuleVisitor for Scale<'_> {
    fn visit_float<const D: usize>(&mut self, param: &Param<Tensor<D>>) {
        if let Some(g) = self.grads.remove::<D>(param.id) {
            self.grads.register(param.id, g.mul_scalar(self.factor));
        }
    }
}

/// The L2 norm of all of `module`'s gradients in `grads` taken together.
pub fn global_grad_norm<M: Module>(module: &M, grads: &GradientsParams) -> f32 {
    let mut visitor = SquaredNorms {
        grads,
        sums: Vec::new(),
    };
    module.visit(&mut visitor);
    if visitor.sums.is_empty() {
        return 0.0;
    }
    // One host read for the whole model.
    Tensor::cat(visitor.sums, 0)
        .sum()
        .into_scalar::<f32>()
        .sqrt()
}

/// Scales all gradients by `max_norm / norm` when their global norm exceeds `max_norm` (as
/// PyTorch's `clip_grad_norm_`). Returns the clipped gradients and the norm before clipping.
pub fn clip_grad_norm<M: Module>(
    module: &M,
    mut grads: GradientsParams,
    max_norm: f32,
) -> (GradientsParams, f32) {
    let norm = global_grad_norm(module, &grads);
    let factor = max_norm / (norm + 1e-6);
    if factor < 1.0 {
        module.visit(&mut Scale {
            grads: &mut grads,
            factor,
        });
    }
    (grads, norm)
}

/// What one world-model update reports.
#[derive(Debug, Clone, PartialEq)]
pub struct WorldModelStats {
    /// Loss terms before the update, named as in
    /// [`WorldModelLosses::NAMES`](super::WorldModelLosses::NAMES).
    pub losses: Vec<(&'static str, f32)>,
    /// Global gradient norm before clipping.
    pub grad_norm: f32,
    /// How well the reward head separates the batch's reward events (see [`RewardProbe`]);
    /// `None` when the batch holds no step with a non-zero reward.
    pub reward_probe: Option<RewardProbe>,
}

/// The reward head read on the steps of a training batch where the real reward is non-zero.
/// A head that only learned the average reward of an event scores a sign accuracy near the
/// share of the commoner sign and an error near the rewards' spread; the actor learns nothing
/// from it. This is the first thing to look at when a policy does not improve.
#[derive(Debug, Clone, Copy, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct RewardProbe {
    /// Steps with a non-zero reward in the batch.
    pub events: usize,
    /// Mean `|predicted - real|` over those steps.
    pub event_error: f32,
    /// Share of those steps where the prediction has the real reward's sign.
    pub sign_accuracy: f32,
    /// Mean `|predicted|` over the zero-reward steps (false alarms).
    pub quiet_magnitude: f32,
}

impl RewardProbe {
    /// From predicted and real rewards of the same steps; `None` without a non-zero reward.
    pub fn measure(predicted: &[f32], real: &[f32]) -> Option<Self> {
        assert_eq!(predicted.len(), real.len(), "one prediction per step");
        let (mut events, mut err, mut right, mut quiet, mut quiet_n) =
            (0usize, 0f32, 0usize, 0f32, 0usize);
        for (&p, &r) in predicted.iter().zip(real) {
            if r != 0.0 {
                events += 1;
                err += (p - r).abs();
                right += usize::from(p.signum() == r.signum() && p != 0.0);
            } else {
                quiet += p.abs();
                quiet_n += 1;
            }
        }
        (events > 0).then(|| Self {
            events,
            event_error: err / events as f32,
            sign_accuracy: right as f32 / events as f32,
            quiet_magnitude: if quiet_n > 0 {
                quiet / quiet_n as f32
            } else {
                0.0
            },
        })
    }

    /// Pools probes of several batches, weighting each by its events.
    pub fn pool(probes: &[RewardProbe]) -> Option<Self> {
        let events: usize = probes.iter().map(|p| p.events).sum();
        (events > 0).then(|| {
            let w = |f: fn(&RewardProbe) -> f32| {
                probes.iter().map(|p| f(p) * p.events as f32).sum::<f32>() / events as f32
            };
            Self {
                events,
                event_error: w(|p| p.event_error),
                sign_accuracy: w(|p| p.sign_accuracy),
                quiet_magnitude: w(|p| p.quiet_magnitude),
            }
        })
    }

    /// Metric names and values as logged.
    pub fn to_scalars(&self) -> Vec<(&'static str, f32)> {
        vec![
            ("world_model/reward_events", self.events as f32),
            ("world_model/reward_event_error", self.event_error),
            ("world_model/reward_event_sign_accuracy", self.sign_accuracy),
            ("world_model/reward_quiet_magnitude", self.quiet_magnitude),
        ]
    }
}

impl WorldModelStats {
    /// The value of one named loss term.
    pub fn get(&self, name: &str) -> Option<f32> {
        self.losses
            .iter()
            .find(|(n, _)| *n == name)
            .map(|(_, v)| *v)
    }

    /// The total loss.
    pub fn total(&self) -> f32 {
        self.get("world_model/total_loss").unwrap_or(f32::NAN)
    }
}

/// Adam (lr, betas and epsilon from the config) with global-norm clipping.
#[derive(Clone)]
pub struct WorldModelOptimizer {
    inner: ClippedAdam,
}

impl WorldModelOptimizer {
    /// The paper's optimiser for the given config (Adam lr 1e-4, clip 1000 by default).
    pub fn new(cfg: &WorldModelConfig) -> Self {
        Self {
            inner: ClippedAdam::new(
                cfg.learning_rate,
                cfg.adam_epsilon,
                cfg.adam_beta1,
                cfg.adam_beta2,
                cfg.grad_clip,
            ),
        }
    }

    /// Backpropagates `loss`, clips the gradients of `module` by global norm and applies Adam.
    /// Returns the updated module and the norm before clipping.
    pub fn apply<M: Module>(&mut self, module: M, loss: Tensor<1>) -> (M, f32) {
        self.inner.apply(module, loss)
    }

    /// The optimiser's state, for checkpoints.
    pub fn optimizer(&self) -> &ModuleOptimizer {
        self.inner.optimizer()
    }

    /// Replaces the optimiser's state (from a checkpoint).
    pub fn set_optimizer(&mut self, optim: ModuleOptimizer) {
        self.inner.set_optimizer(optim);
    }

    /// One world-model gradient step on `batch`. The model must live on an autodiff device.
    pub fn step(
        &mut self,
        model: WorldModel,
        batch: &WorldModelBatch,
    ) -> (WorldModel, WorldModelStats) {
        let output = model.forward(batch);
        let losses = model.losses(batch, &output);
        let scalars = losses.to_scalars();
        let reward_probe = reward_probe(&model, &output.reward_logits, batch);
        let (model, grad_norm) = self.apply(model, losses.total);
        (
            model,
            WorldModelStats {
                losses: scalars,
                grad_norm,
                reward_probe,
            },
        )
    }
}

fn reward_probe(
    model: &WorldModel,
    reward_logits: &Tensor<3>,
    batch: &WorldModelBatch,
) -> Option<RewardProbe> {
    let [b, t, bins] = reward_logits.dims();
    let host = |x: Tensor<1>| {
        x.into_data()
            .convert::<f32>()
            .try_to_vec::<f32>()
            .expect("f32 rewards")
    };
    let real = host(batch.rewards.clone().detach().reshape([b * t]));
    if real.iter().all(|&r| r == 0.0) {
        return None;
    }
    let predicted = host(
        model
            .config()
            .two_hot()
            .decode(reward_logits.clone().detach().reshape([b * t, bins])),
    );
    RewardProbe::measure(&predicted, &real)
}

/// Adam with global-norm gradient clipping, for any module (the actor-critic's update uses
/// it with lr 3e-5, eps 1e-5, clip 100).
#[derive(Clone)]
pub struct ClippedAdam {
    optim: ModuleOptimizer,
    lr: f64,
    max_grad_norm: f32,
}

impl ClippedAdam {
    pub fn new(lr: f64, eps: f32, beta1: f32, beta2: f32, max_grad_norm: f32) -> Self {
        Self {
            optim: super::kernels::adam::FusedAdam::module_optimizer(beta1, beta2, eps),
            lr,
            max_grad_norm,
        }
    }

    /// Backpropagates `loss`, clips the gradients of `module` by global norm and applies Adam.
    /// Returns the updated module and the norm before clipping.
    pub fn apply<M: Module>(&mut self, module: M, loss: Tensor<1>) -> (M, f32) {
        let grads = GradientsParams::from_grads(loss.backward(), &module);
        let (grads, norm) = clip_grad_norm(&module, grads, self.max_grad_norm);
        (self.optim.step(self.lr, module, grads), norm)
    }

    /// The optimiser's state (moments, step counts) for checkpoints.
    pub fn optimizer(&self) -> &ModuleOptimizer {
        &self.optim
    }

    /// Replaces the optimiser's state (from a checkpoint).
    pub fn set_optimizer(&mut self, optim: ModuleOptimizer) {
        self.optim = optim;
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::model::config::ModuleSelection;
    use crate::model::world_model::Observation;
    use crate::model::world_model::tests::tiny_config;
    use burn::nn::{Linear, LinearConfig};
    use burn::tensor::{Device, Int, TensorData};

    #[test]
    fn reward_probe_separates_a_conditional_head_from_an_average_one() {
        let real = [0.0, 1.0, 0.0, -1.0, -1.0, 0.0];
        // A head that predicts each event's sign.
        let good = RewardProbe::measure(&[0.1, 0.8, 0.0, -0.9, -0.7, -0.1], &real).unwrap();
        assert_eq!(good.events, 3);
        assert!((good.event_error - (0.2 + 0.1 + 0.3) / 3.0).abs() < 1e-6);
        assert_eq!(good.sign_accuracy, 1.0);
        assert!((good.quiet_magnitude - 0.2 / 3.0).abs() < 1e-6);
        // A head that predicts the average event reward (-1/3) everywhere it sees an event.
        let avg = RewardProbe::measure(&[0.0, -0.33, 0.0, -0.33, -0.33, 0.0], &real).unwrap();
        assert!((avg.sign_accuracy - 2.0 / 3.0).abs() < 1e-6);
        assert!(avg.event_error > 0.6);
        assert_eq!(RewardProbe::measure(&[0.5, 0.5], &[0.0, 0.0]), None);
        let pooled = RewardProbe::pool(&[good, avg]).unwrap();
        assert_eq!(pooled.events, 6);
        assert!((pooled.sign_accuracy - 5.0 / 6.0).abs() < 1e-6);
    }

    #[derive(Module, Debug)]
    struct Two {
        a: Linear,
        b: Linear,
    }

    #[test]
    fn global_norm_clipping_scales_all_gradients_together() {
        let device = Device::flex().autodiff();
        device.seed(1);
        let model = Two {
            a: LinearConfig::new(3, 2).init(&device),
            b: LinearConfig::new(3, 2).init(&device),
        };
        let x = Tensor::<2>::from_floats([[1.0, -2.0, 3.0]], &device);
        // Gradient of b is 100x that of a: per-tensor clipping would change their ratio.
        let loss = model.a.forward(x.clone()).sum() + model.b.forward(x).sum().mul_scalar(100.0);
        let grads = GradientsParams::from_grads(loss.backward(), &model);
        let ga: Tensor<2> = grads.get(model.a.weight.id).unwrap();
        let gb: Tensor<2> = grads.get(model.b.weight.id).unwrap();
        let sq = |t: Tensor<2>| t.square().sum().into_scalar::<f32>();
        let sqb = |t: Tensor<1>| t.square().sum().into_scalar::<f32>();
        let bias_a: Tensor<1> = grads.get(model.a.bias.as_ref().unwrap().id).unwrap();
        let bias_b: Tensor<1> = grads.get(model.b.bias.as_ref().unwrap().id).unwrap();
        let hand = (sq(ga.clone()) + sq(gb.clone()) + sqb(bias_a) + sqb(bias_b)).sqrt();
        let norm = global_grad_norm(&model, &grads);
        assert!((norm - hand).abs() < 1e-3 * hand, "{norm} vs {hand}");

        let (clipped, before) = clip_grad_norm(&model, grads, 1.0);
        assert!((before - hand).abs() < 1e-3 * hand);
        let after = global_grad_norm(&model, &clipped);
        assert!((after - 1.0).abs() < 1e-4, "clipped norm {after}");
        let ca: Tensor<2> = clipped.get(model.a.weight.id).unwrap();
        let cb: Tensor<2> = clipped.get(model.b.weight.id).unwrap();
        let ratio_before = sq(gb).sqrt() / sq(ga).sqrt();
        let ratio_after = sq(cb).sqrt() / sq(ca).sqrt();
        assert!((ratio_before - ratio_after).abs() < 1e-3 * ratio_before);

        // Below the limit nothing changes.
        let (same, _) = clip_grad_norm(&model, clipped, 10.0);
        assert!((global_grad_norm(&model, &same) - 1.0).abs() < 1e-4);
    }

    /// Two objects bouncing in [0, 1]: the action pushes object 0 left, not at all, or right;
    /// object 1 moves on its own. Features describe position and velocity; frames draw each
    /// object as a vertical bar in its own colour channel; reward 1 when object 0 hits a wall,
    /// termination when object 1 does.
    fn bouncing_dataset(
        b: usize,
        t: usize,
        cfg: &crate::model::WorldModelConfig,
        device: &Device,
    ) -> WorldModelBatch {
        let s = cfg.image_size;
        let d = cfg.obj_dim;
        let mut objects = vec![0.0f32; b * t * 2 * d];
        let mut frames = vec![0.0f32; b * t * 3 * s * s];
        let mut actions = vec![0i64; b * t];
        let mut rewards = vec![0.0f32; b * t];
        let mut terms = vec![0.0f32; b * t];
        for seq in 0..b {
            let mut pos = [0.1 + 0.1 * seq as f32, 0.9 - 0.07 * seq as f32];
            let mut vel = [0.05f32, -0.08];
            for step in 0..t {
                let i = seq * t + step;
                let action = (seq + step * (seq % 2 + 1)) % 3;
                actions[i] = action as i64;
                for k in 0..2 {
                    let o = (i * 2 + k) * d;
                    objects[o] = pos[k] * 2.0 - 1.0;
                    objects[o + 1] = vel[k] * 10.0;
                    for j in 2..d {
                        objects[o + j] = ((j as f32) * pos[k] * 3.0).sin();
                    }
                    let col = ((pos[k] * s as f32) as usize).min(s - 1);
                    for row in 0..s {
                        frames[((i * 3 + k) * s + row) * s + col] = 1.0;
                    }
                }
                // Dynamics after observing step `step` with action `action`.
                vel[0] += (action as f32 - 1.0) * 0.03;
                for k in 0..2 {
                    pos[k] += vel[k];
                    if !(0.0..=1.0).contains(&pos[k]) {
                        pos[k] = pos[k].clamp(0.0, 1.0);
                        vel[k] = -vel[k];
                        if k == 0 {
                            rewards[i] = 1.0;
                        } else {
                            terms[i] = 1.0;
                        }
                    }
                }
            }
        }
        WorldModelBatch {
            observation: Observation {
                objects: Some(Tensor::from_data(
                    TensorData::new(objects, [b, t, 2, d]),
                    device,
                )),
                frames: Some(Tensor::from_data(
                    TensorData::new(frames, [b, t, 3, s, s]),
                    device,
                )),
            },
            actions: Tensor::<2, Int>::from_data(TensorData::new(actions, [b, t]), device),
            rewards: Tensor::from_data(TensorData::new(rewards, [b, t]), device),
            terminations: Tensor::from_data(TensorData::new(terms, [b, t]), device),
        }
    }

    #[test]
    fn two_hundred_steps_halve_the_loss_on_bouncing_objects() {
        let device = Device::flex().autodiff();
        device.seed(2024);
        // A larger learning rate than the paper's 1e-4, so that 200 steps of a tiny model show
        // clear progress.
        let cfg = crate::model::WorldModelConfig {
            learning_rate: 1e-3,
            ..tiny_config(ModuleSelection::Both)
        };
        let batch = bouncing_dataset(6, cfg.max_seq_len, &cfg, &device);
        let mut model = cfg.init(&device);
        let mut optim = WorldModelOptimizer::new(&cfg);
        let mut totals = Vec::new();
        for _ in 0..200 {
            let (next, stats) = optim.step(model, &batch);
            model = next;
            assert!(stats.grad_norm.is_finite());
            totals.push(stats.total());
        }
        let first: f32 = totals[..5].iter().sum::<f32>() / 5.0;
        let last: f32 = totals[totals.len() - 5..].iter().sum::<f32>() / 5.0;
        eprintln!("world-model total loss: first 5 steps {first:.3}, last 5 steps {last:.3}");
        assert!(last < 0.5 * first, "loss went from {first} to {last}");
    }
}
