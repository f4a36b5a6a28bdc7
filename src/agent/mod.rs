//! The DreamerV3-style actor-critic (docs/method.md section 4), trained only on imagined trajectories.
//!
//! - [`policy`]: action distributions (categorical for Atari, independent keys for Hollow
//!   Knight): sampling, log-probabilities, entropy.
//! - [`returns`]: λ-returns and the percentile return normaliser.
//! - [`imagination`]: the imagined trajectories the actor-critic trains on.
//! - this module: the actor and critic networks, the slow critic and the update.

pub mod imagination;
pub mod policy;
pub mod returns;

use burn::module::{Module, ModuleMapper, ModuleVisitor, Param};
use burn::nn::{Initializer, Linear, LinearConfig};
use burn::tensor::{Device, Int, Tensor};
use serde::{Deserialize, Serialize};

use crate::model::kernels::linear::linear;
use crate::model::layers::Mlp;
use crate::model::losses::TwoHot;
use crate::model::optim::ClippedAdam;
use policy::PolicyKind;
use returns::{LambdaBootstrap, NormStart, ReturnNormalizer, ReturnPercentile, lambda_return};

/// What the critic is regressed onto besides its own λ-return (`agent.slow_critic_target`).
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum SlowCriticTarget {
    /// The λ-return computed from the slow critic's values: the OC-STORM reference.
    #[default]
    LambdaReturn,
    /// The slow critic's value of the same state: the paper's text and DreamerV3.
    Value,
}

/// How the critic's output layer starts (`agent.critic_init`).
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum CriticInit {
    /// The layer's usual random initialisation: the reference (PyTorch's default `Linear`).
    #[default]
    Random,
    /// Zero weights, so every value starts at 0: DreamerV3.
    Zeros,
}

// What checkpoints from before these options were trained with.
fn legacy_slow_target() -> SlowCriticTarget {
    SlowCriticTarget::Value
}
fn legacy_bootstrap() -> LambdaBootstrap {
    LambdaBootstrap::Next
}
fn legacy_norm_start() -> NormStart {
    NormStart::FirstBatch
}
fn legacy_percentile() -> ReturnPercentile {
    ReturnPercentile::Linear
}
fn legacy_critic_init() -> CriticInit {
    CriticInit::Zeros
}

/// Sizes and hyperparameters of the actor-critic (paper values by default).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct AgentConfig {
    /// Width of the world-model features the networks read.
    pub feature_dim: usize,
    pub policy: PolicyKind,
    pub hidden: usize,
    pub layers: usize,
    pub critic_bins: usize,
    /// Range of the critic's two-hot bins, in symlog space.
    pub critic_low: f32,
    pub critic_high: f32,
    pub gamma: f32,
    pub lambda: f32,
    pub entropy_coef: f32,
    #[serde(alias = "lr")]
    pub learning_rate: f64,
    #[serde(alias = "adam_eps")]
    pub adam_epsilon: f32,
    pub grad_clip: f32,
    pub slow_critic_decay: f32,
    pub return_norm_decay: f32,
    pub return_percentile_low: f32,
    pub return_percentile_high: f32,
    #[serde(default = "legacy_slow_target")]
    pub slow_critic_target: SlowCriticTarget,
    #[serde(default = "legacy_bootstrap")]
    pub lambda_bootstrap: LambdaBootstrap,
    #[serde(default = "legacy_norm_start")]
    pub return_norm_start: NormStart,
    #[serde(default = "legacy_percentile")]
    pub return_percentile: ReturnPercentile,
    #[serde(default = "legacy_critic_init")]
    pub critic_init: CriticInit,
}

impl AgentConfig {
    /// The paper's actor-critic over `feature_dim` features.
    pub fn paper(feature_dim: usize, policy: PolicyKind) -> Self {
        // The critic's bins span the reward bins' range, as in the reference.
        let rewards = crate::model::WorldModelConfig::default();
        Self {
            feature_dim,
            policy,
            hidden: 512,
            layers: 3,
            critic_bins: 255,
            critic_low: rewards.reward_low,
            critic_high: rewards.reward_high,
            gamma: 0.985,
            lambda: 0.95,
            entropy_coef: 1e-3,
            learning_rate: 3e-5,
            adam_epsilon: 1e-5,
            grad_clip: 100.0,
            slow_critic_decay: 0.98,
            return_norm_decay: 0.99,
            return_percentile_low: 0.05,
            return_percentile_high: 0.95,
            slow_critic_target: SlowCriticTarget::default(),
            lambda_bootstrap: LambdaBootstrap::default(),
            return_norm_start: NormStart::default(),
            return_percentile: ReturnPercentile::default(),
            critic_init: CriticInit::default(),
        }
    }

    pub fn two_hot(&self) -> TwoHot {
        TwoHot::new(self.critic_bins, self.critic_low, self.critic_high)
    }

    /// Builds actor, critic and slow critic (a copy of the critic).
    pub fn init(&self, device: &Device) -> ActorCritic {
        let mut widths = vec![self.feature_dim];
        widths.extend(std::iter::repeat_n(self.hidden, self.layers));
        let actor = Head {
            body: Mlp::new(&widths, device),
            out: LinearConfig::new(self.hidden, self.policy.num_logits()).init(device),
        };
        let critic_head = || {
            let out = LinearConfig::new(self.hidden, self.critic_bins);
            let out = match self.critic_init {
                CriticInit::Random => out,
                CriticInit::Zeros => out.with_initializer(Initializer::Zeros),
            };
            Head {
                body: Mlp::new(&widths, device),
                out: out.init(device),
            }
        };
        let critic = critic_head();
        // A separate module (its own parameter ids, so the optimiser never touches it) holding
        // a copy of the critic's weights.
        let slow_critic = ema(critic_head(), &critic, 0.0);
        // Ids that a rebuilt agent shares, so a checkpoint's optimiser state finds its params
        // (paths differ between critic and slow critic, so their ids do too).
        crate::model::param_ids::stable_param_ids(
            ActorCritic {
                slow_critic,
                actor,
                critic,
            },
            "agent",
        )
    }
}

/// An MLP with an output layer.
#[derive(Module, Debug)]
pub struct Head {
    body: Mlp,
    out: Linear,
}

impl Head {
    /// # Shapes
    /// - `x`: `[..., feature_dim]`
    /// - output: `[..., outputs]`
    pub fn forward<const D: usize>(&self, x: Tensor<D>) -> Tensor<D> {
        linear(&self.out, self.body.forward(x))
    }
}

/// Actor, critic and the slow critic that regularises the critic.
#[derive(Module, Debug)]
pub struct ActorCritic {
    pub actor: Head,
    pub critic: Head,
    pub slow_critic: Head,
}

/// Imagined trajectories, as the update takes them.
#[derive(Debug, Clone)]
pub struct Trajectories {
    /// `[batch, horizon + 1, feature_dim]`: features of every imagined state, the last one
    /// only for bootstrapping.
    pub features: Tensor<3>,
    /// `[batch, horizon]` (Discrete) actions taken from each state, or `[batch, horizon, keys]`
    /// 0/1 key states (MultiBinary) flattened as `[batch, horizon * keys]`.
    pub actions: Tensor<2, Int>,
    /// `[batch, horizon]` predicted rewards of each step.
    pub rewards: Tensor<2>,
    /// `[batch, horizon]` 1 where the step is predicted to continue, 0 where it terminates.
    pub continues: Tensor<2>,
    /// `[batch, horizon]` log-probability of each action under the actor that imagined it.
    /// Where given, the policy gradient is weighted by the importance ratio of the current
    /// actor to that one (the reference's off-policy loss, for the later of several updates
    /// on one imagined batch); where `None`, plain REINFORCE.
    pub behaviour_log_probs: Option<Tensor<2>>,
}

impl Trajectories {
    /// Trajectories `range` of the batch.
    pub fn slice(&self, range: std::ops::Range<usize>) -> Self {
        let [_, l1, f] = self.features.dims();
        let a = self.actions.dims()[1];
        let l = l1 - 1;
        Self {
            features: self.features.clone().slice([range.clone(), 0..l1, 0..f]),
            actions: self.actions.clone().slice([range.clone(), 0..a]),
            rewards: self.rewards.clone().slice([range.clone(), 0..l]),
            continues: self.continues.clone().slice([range.clone(), 0..l]),
            behaviour_log_probs: self
                .behaviour_log_probs
                .as_ref()
                .map(|p| p.clone().slice([range, 0..l])),
        }
    }

    /// Number of trajectories.
    pub fn len(&self) -> usize {
        self.features.dims()[0]
    }

    /// Whether there are none.
    pub fn is_empty(&self) -> bool {
        self.len() == 0
    }
}

/// What one actor-critic update reports (metric names as logged).
/// The actor-critic's loss on imagined trajectories and the quantities it is made of
/// ([`Agent::objective`]).
pub struct Objective {
    /// The total loss `[1]`, on the autodiff graph.
    pub loss: Tensor<1>,
    /// λ-returns `[batch, horizon]` of the critic.
    pub returns: Tensor<2>,
    /// The critic's second target `[batch, horizon]` (the slow critic's λ-return or value).
    pub slow_target: Tensor<2>,
    /// Normalised advantages `[batch, horizon]`.
    pub advantages: Tensor<2>,
    /// The return normaliser's scale, max(1, high - low).
    pub scale: f32,
    /// Total, policy, value, slow-critic loss, entropy, mean return, mean |advantage|, mean
    /// reward, on the host.
    host: Vec<f32>,
}

#[derive(Debug, Clone, PartialEq)]
pub struct AgentStats {
    pub values: Vec<(&'static str, f32)>,
}

impl AgentStats {
    pub fn get(&self, name: &str) -> Option<f32> {
        self.values.iter().find(|(n, _)| *n == name).map(|p| p.1)
    }
}

/// The actor-critic's training state: networks, optimiser and return normaliser.
pub struct Agent {
    pub config: AgentConfig,
    pub nets: ActorCritic,
    pub optim: ClippedAdam,
    pub normalizer: ReturnNormalizer,
}

impl Agent {
    /// A fresh agent on `device` (an autodiff device for training).
    pub fn new(config: AgentConfig, device: &Device) -> Self {
        Self {
            nets: config.init(device),
            optim: ClippedAdam::new(
                config.learning_rate,
                config.adam_epsilon,
                0.9,
                0.999,
                config.grad_clip,
            ),
            normalizer: ReturnNormalizer::new(
                config.return_norm_decay,
                config.return_percentile_low,
                config.return_percentile_high,
                config.return_norm_start,
                config.return_percentile,
            ),
            config,
        }
    }

    /// Value estimates, `[..]` from features `[.., feature_dim]`, through `head`.
    fn values<const D: usize, const E: usize>(
        &self,
        head: &Head,
        features: Tensor<D>,
    ) -> Tensor<E> {
        let dims = features.dims();
        let n: usize = dims[..D - 1].iter().product();
        let logits = head.forward(features).reshape([n, self.config.critic_bins]);
        let mut out = [0usize; E];
        out.copy_from_slice(&dims[..D - 1]);
        self.config.two_hot().decode(logits).reshape(out)
    }

    /// Logits of the policy at `features`.
    ///
    /// # Shapes
    /// - `features`: `[n, feature_dim]`
    /// - output: `[n, num_logits]`
    pub fn policy_logits(&self, features: Tensor<2>) -> Tensor<2> {
        self.nets.actor.forward(features)
    }

    /// The update's loss on `traj` (with its parts), before the optimiser step; the return
    /// normaliser takes the batch's returns here. [`update`](Self::update) is this and the step.
    pub fn objective(&mut self, traj: &Trajectories) -> Objective {
        let cfg = &self.config;
        let [b, l1, f] = traj.features.dims();
        let l = l1 - 1;
        let features = traj.features.clone().detach();

        // One critic pass over every state: its values (detached) give the λ-returns, and the
        // same logits of the first `l` states are regressed onto them.
        let bins = cfg.critic_bins;
        let two_hot = cfg.two_hot();
        let critic_logits = self
            .nets
            .critic
            .forward(features.clone().reshape([b * l1, f]));
        let values: Tensor<2> = two_hot
            .decode(critic_logits.clone().detach())
            .reshape([b, l1]);
        let slow_values: Tensor<2> = self.values(&self.nets.slow_critic, features.clone());
        let returns = lambda_return(
            traj.rewards.clone(),
            traj.continues.clone(),
            values.clone(),
            cfg.gamma,
            cfg.lambda,
            cfg.lambda_bootstrap,
        );
        let slow_target = slow_critic_target(
            cfg,
            traj.rewards.clone(),
            traj.continues.clone(),
            slow_values.detach(),
        );
        let scale = self.normalizer.update(&returns);
        let baseline = values.slice([0..b, 0..l]);
        let advantages = (returns.clone() - baseline).div_scalar(scale).detach();
        let slow_target_out = slow_target.clone();

        let states = features.slice([0..b, 0..l, 0..f]).reshape([b * l, f]);
        let logits = self.nets.actor.forward(states);
        let log_probs = cfg
            .policy
            .log_prob(logits.clone(), traj.actions.clone(), b * l);
        let entropy = cfg.policy.entropy(logits).mean();
        // Off-policy: exp(log π - log π_old) has the gradient ratio · ∇log π, which is
        // REINFORCE's where the actor has not moved since imagining (ratio 1).
        let weights = match &traj.behaviour_log_probs {
            Some(old) => (log_probs - old.clone().detach().reshape([b * l])).exp(),
            None => log_probs,
        };
        let policy_loss = (weights * advantages.clone().reshape([b * l])).mean().neg();
        let advantages_out = advantages.clone();

        let critic_logits = critic_logits
            .reshape([b, l1, bins])
            .slice([0..b, 0..l, 0..bins])
            .reshape([b * l, bins]);
        let value_loss = two_hot.loss(
            critic_logits.clone(),
            returns.clone().detach().reshape([b * l]),
        );
        let slow_loss = two_hot.loss(critic_logits, slow_target.reshape([b * l]));
        let loss = policy_loss.clone() + value_loss.clone() + slow_loss.clone()
            - entropy.clone().mul_scalar(cfg.entropy_coef).reshape([1]);

        let host = Tensor::cat(
            vec![
                loss.clone().detach(),
                policy_loss.detach(),
                value_loss.detach(),
                slow_loss.detach(),
                entropy.detach().reshape([1]),
                returns.clone().mean().reshape([1]).detach(),
                advantages.clone().abs().mean().reshape([1]),
                traj.rewards.clone().mean().reshape([1]).detach(),
            ],
            0,
        )
        .into_data()
        .convert::<f32>()
        .try_to_vec::<f32>()
        .expect("f32 scalars");
        Objective {
            loss,
            returns,
            slow_target: slow_target_out,
            advantages: advantages_out,
            scale,
            host,
        }
    }

    /// One update of actor and critic on imagined trajectories (docs/method.md section 4):
    /// λ-returns from the critic, REINFORCE with percentile-normalised advantages and an entropy
    /// bonus, two-hot critic regression to the returns and to the slow critic (its λ-return or
    /// its value, [`SlowCriticTarget`]), global-norm clipping, Adam, then the slow critic's EMA
    /// step.
    pub fn update(&mut self, traj: &Trajectories) -> AgentStats {
        let Objective {
            loss, scale, host, ..
        } = self.objective(traj);
        // burn's optimiser takes the module by value; the clone shares the parameter tensors.
        let (mut nets, grad_norm) = self.optim.apply(self.nets.clone(), loss);
        nets.slow_critic = ema(
            nets.slow_critic,
            &nets.critic,
            self.config.slow_critic_decay,
        );
        self.nets = nets;

        let names = [
            "actor_critic/total_loss",
            "actor/policy_loss",
            "critic/value_loss",
            "critic/slow_critic_loss",
            "actor/entropy",
            "actor_critic/lambda_return_mean",
            "actor/advantage_abs_mean",
            "imagination/reward_mean",
        ];
        let mut values: Vec<(&'static str, f32)> = names.into_iter().zip(host).collect();
        values.push(("actor_critic/return_scale", scale));
        values.push(("actor_critic/grad_norm", grad_norm));
        AgentStats { values }
    }
}

/// The critic's second regression target ([`SlowCriticTarget`]).
///
/// # Shapes
/// - `rewards`, `continues`: `[b, l]`
/// - `slow_values`: `[b, l + 1]`
/// - output: `[b, l]`
pub fn slow_critic_target(
    cfg: &AgentConfig,
    rewards: Tensor<2>,
    continues: Tensor<2>,
    slow_values: Tensor<2>,
) -> Tensor<2> {
    let [b, l] = rewards.dims();
    match cfg.slow_critic_target {
        SlowCriticTarget::LambdaReturn => lambda_return(
            rewards,
            continues,
            slow_values,
            cfg.gamma,
            cfg.lambda,
            cfg.lambda_bootstrap,
        ),
        SlowCriticTarget::Value => slow_values.slice([0..b, 0..l]),
    }
}

struct Collect(Vec<Tensor<1>>);

impl ModuleVisitor for Collect {
    fn visit_float<const D: usize>(&mut self, param: &Param<Tensor<D>>) {
        self.0.push(param.val().detach().flatten(0, D - 1));
    }
}

struct Blend {
    fast: std::vec::IntoIter<Tensor<1>>,
    decay: f32,
}

impl ModuleMapper for Blend {
    fn map_float<const D: usize>(&mut self, param: Param<Tensor<D>>) -> Param<Tensor<D>> {
        let fast = self.fast.next().expect("same module structure");
        let decay = self.decay;
        param.map(|slow| {
            let shape = slow.shape();
            (slow.detach().mul_scalar(decay) + fast.reshape(shape).mul_scalar(1.0 - decay)).detach()
        })
    }
}

/// `slow <- decay * slow + (1 - decay) * fast`, parameter by parameter.
pub fn ema(slow: Head, fast: &Head, decay: f32) -> Head {
    let mut collect = Collect(Vec::new());
    fast.visit(&mut collect);
    slow.map(&mut Blend {
        fast: collect.0.into_iter(),
        decay,
    })
    .no_grad()
}

#[cfg(test)]
mod tests {
    use super::*;
    use burn::tensor::{Distribution, TensorData};

    fn tiny(policy: PolicyKind) -> AgentConfig {
        AgentConfig {
            hidden: 16,
            layers: 2,
            critic_bins: 15,
            ..AgentConfig::paper(6, policy)
        }
    }

    #[test]
    fn slow_critic_targets_by_hand() {
        let device = Device::flex();
        let t = |v: Vec<f32>, n: usize| Tensor::<2>::from_data(TensorData::new(v, [1, n]), &device);
        let mut cfg = AgentConfig {
            gamma: 0.5,
            lambda: 0.5,
            ..tiny(PolicyKind::Categorical(3))
        };
        let target = |cfg: &AgentConfig| {
            slow_critic_target(
                cfg,
                t(vec![1.0, 2.0], 2),
                t(vec![1.0, 0.0], 2),
                t(vec![4.0, 8.0, 16.0], 3),
            )
            .into_data()
            .try_to_vec::<f32>()
            .unwrap()
        };
        // The reference: the λ-return of the slow values, R_1 = 2, R_0 = 1 + 0.5 (0.5 * 4 + 0.5 * 2).
        assert_eq!(cfg.slow_critic_target, SlowCriticTarget::LambdaReturn);
        assert_eq!(cfg.lambda_bootstrap, LambdaBootstrap::Current);
        assert_eq!(target(&cfg), [2.5, 2.0]);
        cfg.lambda_bootstrap = LambdaBootstrap::Next;
        assert_eq!(target(&cfg), [3.5, 2.0]);
        // The paper's text: the slow critic's own values of the first l states.
        cfg.slow_critic_target = SlowCriticTarget::Value;
        assert_eq!(target(&cfg), [4.0, 8.0]);
    }

    #[test]
    fn old_agent_configs_keep_what_they_were_trained_with() {
        let mut json = serde_json::to_value(tiny(PolicyKind::Categorical(3))).unwrap();
        for key in [
            "slow_critic_target",
            "lambda_bootstrap",
            "return_norm_start",
            "return_percentile",
            "critic_init",
        ] {
            json.as_object_mut().unwrap().remove(key);
        }
        let old: AgentConfig = serde_json::from_value(json).unwrap();
        assert_eq!(old.slow_critic_target, SlowCriticTarget::Value);
        assert_eq!(old.return_percentile, ReturnPercentile::Linear);
        assert_eq!(old.lambda_bootstrap, LambdaBootstrap::Next);
        assert_eq!(old.return_norm_start, NormStart::FirstBatch);
        assert_eq!(old.critic_init, CriticInit::Zeros);
    }

    /// Checkpoints from before the renames to the TOML names (issue 35) hold `lr` and
    /// `adam_eps`.
    #[test]
    fn old_field_names_still_load() {
        let cfg = AgentConfig {
            learning_rate: 1e-3,
            adam_epsilon: 1e-7,
            ..tiny(PolicyKind::Categorical(3))
        };
        let mut json = serde_json::to_value(&cfg).unwrap();
        let fields = json.as_object_mut().unwrap();
        for (new, old) in [("learning_rate", "lr"), ("adam_epsilon", "adam_eps")] {
            let value = fields.remove(new).unwrap();
            fields.insert(old.to_string(), value);
        }
        let old: AgentConfig = serde_json::from_value(json).unwrap();
        assert_eq!(old, cfg);
    }

    #[test]
    fn slow_critic_is_an_ema_of_the_critic() {
        let device = Device::flex();
        let cfg = tiny(PolicyKind::Categorical(3));
        let nets = cfg.init(&device);
        let other = cfg.init(&device).critic;
        let x = Tensor::<2>::random([4, 6], Distribution::Default, &device);
        let slow = ema(nets.slow_critic.clone(), &other, 0.98);
        let mut a = Collect(Vec::new());
        slow.visit(&mut a);
        let mut s0 = Collect(Vec::new());
        nets.slow_critic.visit(&mut s0);
        let mut f = Collect(Vec::new());
        other.visit(&mut f);
        for ((got, s), f) in a.0.into_iter().zip(s0.0).zip(f.0) {
            let want = s.mul_scalar(0.98) + f.mul_scalar(0.02);
            let diff: f32 = (got - want).abs().max().into_scalar();
            assert!(diff < 1e-6, "{diff}");
        }
        let _ = slow.forward(x);
    }

    #[test]
    fn an_update_improves_the_critic_and_reports_every_metric() {
        let device = Device::flex().autodiff();
        let cfg = AgentConfig {
            learning_rate: 1e-3,
            ..tiny(PolicyKind::Categorical(3))
        };
        let mut agent = Agent::new(cfg, &device);
        let (b, l) = (8, 5);
        let traj = Trajectories {
            features: Tensor::random([b, l + 1, 6], Distribution::Default, &device),
            actions: Tensor::from_data(
                TensorData::new((0..b * l).map(|i| (i % 3) as i64).collect(), [b, l]),
                &device,
            ),
            rewards: Tensor::ones([b, l], &device),
            continues: Tensor::ones([b, l], &device),
            behaviour_log_probs: None,
        };
        let first = agent.update(&traj);
        for _ in 0..30 {
            agent.update(&traj);
        }
        let last = agent.update(&traj);
        for name in [
            "actor/policy_loss",
            "critic/value_loss",
            "actor/entropy",
            "actor_critic/return_scale",
            "actor_critic/grad_norm",
        ] {
            assert!(
                first.get(name).is_some_and(f32::is_finite),
                "{name}: {first:?}"
            );
        }
        let (v0, v1) = (
            first.get("critic/value_loss").unwrap(),
            last.get("critic/value_loss").unwrap(),
        );
        assert!(v1 < v0, "critic loss should fall: {v0} -> {v1}");
        // Entropy of 3 uniform actions is ln 3.
        let e = first.get("actor/entropy").unwrap();
        assert!((e - 3f32.ln()).abs() < 0.2, "{e}");
    }

    /// The importance-weighted loss has REINFORCE's gradient while the actor is the one that
    /// imagined (ratio 1), and weights it by the ratio once the actor has moved.
    #[test]
    fn the_importance_ratio_is_reinforce_on_policy_and_reweights_off_policy() {
        let device = Device::flex().autodiff();
        let cfg = AgentConfig {
            learning_rate: 1e-3,
            ..tiny(PolicyKind::Categorical(3))
        };
        let (b, l) = (6, 4);
        device.seed(21);
        let features = Tensor::<3>::random([b, l + 1, 6], Distribution::Default, &device);
        let traj = Trajectories {
            features: features.clone(),
            actions: Tensor::from_data(
                TensorData::new((0..b * l).map(|i| (i % 3) as i64).collect(), [b, l]),
                &device,
            ),
            rewards: Tensor::random([b, l], Distribution::Normal(0.0, 1.0), &device),
            continues: Tensor::ones([b, l], &device),
            behaviour_log_probs: None,
        };
        let first = Agent::new(cfg.clone(), &device);
        // Three agents with the same weights and fresh optimisers (a module clone shares the
        // parameter tensors, which an update replaces rather than mutates).
        let agent_from = |_: u64| Agent {
            nets: first.nets.clone(),
            ..Agent::new(cfg.clone(), &device)
        };
        let actor_out = |a: &Agent| {
            let x = features
                .clone()
                .slice([0..b, 0..l, 0..6])
                .reshape([b * l, 6]);
            a.nets.actor.forward(x).detach()
        };
        let diff0 = |a: &Agent, c: &Agent| -> f32 {
            (actor_out(a) - actor_out(c)).abs().max().into_scalar()
        };
        let mut plain = agent_from(5);
        let mut on_policy = agent_from(5);
        let mut off_policy = agent_from(5);
        let logits = actor_out(&plain);
        assert!(
            diff0(&plain, &on_policy) == 0.0,
            "init differs {}",
            diff0(&plain, &on_policy)
        );
        let own = cfg
            .policy
            .log_prob(logits, traj.actions.clone(), b * l)
            .reshape([b, l]);
        plain.update(&traj);
        on_policy.update(&Trajectories {
            behaviour_log_probs: Some(own.clone()),
            ..traj.clone()
        });
        // An actor that had put twice the probability on some actions and half on others.
        let shift = Tensor::<2>::from_data(
            TensorData::new(
                (0..b * l)
                    .map(|i| if i % 2 == 0 { 2f32.ln() } else { -(2f32.ln()) })
                    .collect(),
                [b, l],
            ),
            &device,
        );
        off_policy.update(&Trajectories {
            behaviour_log_probs: Some(own + shift),
            ..traj
        });
        let diff = |a: &Agent, c: &Agent| -> f32 {
            (actor_out(a) - actor_out(c)).abs().max().into_scalar()
        };
        assert!(
            diff(&plain, &on_policy) < 1e-6,
            "{}",
            diff(&plain, &on_policy)
        );
        assert!(
            diff(&plain, &off_policy) > 1e-5,
            "{}",
            diff(&plain, &off_policy)
        );
    }
}
