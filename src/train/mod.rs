//! The training loop (SPEC.md section 5), in the order it runs: act in the environment and
//! store the step; every `1 / train_ratio` steps take one train step ([`train_step`]); checkpoint.
//!
//! A train step is a world-model update on `batch_size x batch_length` replayed steps. The
//! actor-critic follows the reference's code (`Agent.update`, `ppo_ratio` = 4) by default:
//! on every `train.imagine_every`-th world-model update (n = 4) it imagines
//! `n x imagine_batch_size` trajectories of `imagine_horizon` steps from replayed contexts of
//! `imagine_context` steps, in one batch, and runs n updates, one on each `imagine_batch_size`
//! slice, with the policy loss `-E[exp(log π - log π_old) · A]` (π_old: the actor that
//! imagined; ratio 1 on the first update, unclipped). SPEC.md and the paper's text describe one
//! imagination and one REINFORCE update per world-model update: `train.imagine_every = 1`.
//! Both average one actor-critic update per world-model update; the reference's schedule
//! imagines four times fewer, four times larger batches.
//!
//! [`train`] is that loop as a short driver; its parts and their state are in `trainer`.

pub mod bench;
pub mod checkpoint;
pub mod run_dir;
pub mod session;
pub mod settings;
mod trainer;

use crate::agent::policy::PolicyKind;
use crate::agent::{Agent, Trajectories};
use crate::config::{ActingContext, Config};
use crate::env::{AreaResize, Env, Frame};
use crate::model::{
    Latents, Observation, WorldModel, WorldModelBatch, WorldModelConfig, WorldModelOptimizer,
};
use crate::objects::{self, ObjectExtractor};
use crate::replay::{Batch, ReplayBuffer};
use anyhow::Context;
use burn::module::Module;
use burn::tensor::{Device, Int, Tensor, TensorData};
use checkpoint::Meta;
use rand_chacha::ChaCha8Rng;
use std::collections::VecDeque;
use std::path::PathBuf;
use std::sync::Arc;
use std::sync::atomic::{AtomicBool, Ordering};
use std::time::Instant;
use trainer::Trainer;

/// Turns environment frames into what the replay buffer and the models take: the resized
/// visual input and, with the object module on, the extractor's features.
pub struct Perception {
    resize: AreaResize,
    small: Frame,
    extractor: Option<Box<dyn ObjectExtractor>>,
    last: Option<objects::ObjectFrame>,
    pub obj_dim: usize,
}

/// One perceived step, host-side.
pub struct Perceived {
    /// `S * S * 3` RGB bytes, HWC.
    pub frame: Vec<u8>,
    /// `K * obj_dim` features (zeros for absent objects).
    pub objects: Vec<f32>,
    pub presence: Vec<bool>,
}

impl Perception {
    pub fn new(cfg: &Config, env: &dyn Env) -> anyhow::Result<Self> {
        let side = cfg.env.image_size as usize;
        let extractor = if cfg.world_model.modules.has_objects() {
            Some(
                objects::build(&cfg.objects)
                    .context("cannot build the object extractor")?
                    .context("the object module is on but objects.extractor is \"none\"")?,
            )
        } else {
            None
        };
        let obj_dim = extractor.as_ref().map_or(0, |e| e.feature_dim());
        Ok(Self {
            resize: AreaResize::new(env.frame_size(), (side, side)),
            small: Frame::new(side, side),
            extractor,
            last: None,
            obj_dim,
        })
    }

    /// What the extractor saw in the last perceived frame (for overlays).
    pub fn last_objects(&self) -> Option<&objects::ObjectFrame> {
        self.last.as_ref()
    }

    /// Call at every episode start.
    pub fn reset(&mut self) {
        if let Some(e) = self.extractor.as_mut() {
            e.reset();
        }
    }

    pub fn describe(&self) -> String {
        self.extractor
            .as_ref()
            .map_or_else(|| "no object extractor".into(), |e| e.describe())
    }

    /// The extractor's tracking state (`None` without an extractor), or why it is not saved.
    pub fn save_state(&self) -> Result<Option<Vec<u8>>, String> {
        match &self.extractor {
            None => Ok(None),
            Some(e) => e.save_state().map(Some).ok_or_else(|| {
                format!("the extractor does not save its memory ({})", e.describe())
            }),
        }
    }

    /// Restores [`save_state`](Self::save_state).
    pub fn restore_state(&mut self, state: Option<&[u8]>) -> Result<(), String> {
        match (&mut self.extractor, state) {
            (None, None) => Ok(()),
            (Some(e), Some(s)) => e.restore_state(s).map_err(|e| e.to_string()),
            (Some(_), None) => Err("the session has no extractor state".into()),
            (None, Some(_)) => {
                Err("the session has an extractor state but the run no extractor".into())
            }
        }
    }

    pub fn perceive(&mut self, frame: &Frame) -> anyhow::Result<Perceived> {
        self.resize.apply_into(frame, &mut self.small);
        let (objects, presence) = match self.extractor.as_mut() {
            Some(e) => {
                let o = e.extract(frame).context("object extraction failed")?;
                let out = (o.features.clone(), o.present.clone());
                self.last = Some(o);
                out
            }
            None => (Vec::new(), Vec::new()),
        };
        Ok(Perceived {
            frame: self.small.data.clone(),
            objects,
            presence,
        })
    }
}

/// Host batch → model tensors on `device`.
pub fn to_model_batch(b: &Batch, cfg: &WorldModelConfig, device: &Device) -> WorldModelBatch {
    let (n, t) = (b.batch, b.len);
    WorldModelBatch {
        observation: to_observation(b, cfg, device),
        actions: Tensor::from_data(TensorData::new(b.actions.clone(), [n, t]), device),
        rewards: Tensor::from_data(TensorData::new(b.rewards.clone(), [n, t]), device),
        terminations: Tensor::from_data(TensorData::new(b.terminations.clone(), [n, t]), device),
    }
}

fn to_observation(b: &Batch, cfg: &WorldModelConfig, device: &Device) -> Observation {
    let (n, t, s) = (b.batch, b.len, cfg.image_size);
    Observation {
        objects: cfg.modules.has_objects().then(|| {
            Tensor::from_data(
                TensorData::new(b.objects.clone(), [n, t, cfg.num_objects, cfg.obj_dim]),
                device,
            )
        }),
        frames: cfg
            .modules
            .has_visual()
            .then(|| Tensor::from_data(TensorData::new(b.frames.clone(), [n, t, 3, s, s]), device)),
    }
}

/// Options of a training run beyond the config.
#[derive(Debug, Clone)]
pub struct TrainOptions {
    pub device: Device,
    /// The device as train.log names it (`DeviceChoice::describe`: the wgpu adapter included).
    pub device_name: String,
    /// Where the run goes; a new `<run_root>/<name>-<timestamp>/` when `None`.
    pub run_dir: Option<PathBuf>,
    /// Continue the run in this directory.
    pub resume: Option<PathBuf>,
    pub name: String,
    /// Show an indicatif bar (a terminal) or print plain lines.
    pub progress_bar: bool,
    /// Test hook: poison the reward of the world-model batch at this train step, so the NaN
    /// guard is exercised through the real loss.
    pub inject_nan_at: Option<u64>,
    /// Set from a Ctrl-C handler: checkpoint and stop.
    pub interrupted: Arc<AtomicBool>,
}

/// How a run ended.
#[derive(Debug)]
pub struct TrainSummary {
    pub run_dir: PathBuf,
    pub env_steps: u64,
    pub train_steps: u64,
    pub episodes: u64,
    pub last_checkpoint: Option<PathBuf>,
    pub interrupted: bool,
}

/// The agent acting in the real environment: a short history of observations (or their
/// posterior samples) and actions gives the hidden state, the current observation's posterior
/// the latent (the same feature layout imagination uses). As the reference does, the default
/// ([`ActingContext::Reencode`]) encodes the whole context again every step, so the history is
/// seen through the current encoders; [`ActingContext::Cached`] keeps each step's sample from
/// when it was seen, and encodes one frame a step.
pub struct Actor {
    history: VecDeque<(Remembered, i64)>,
    context: usize,
    mode: ActingContext,
}

/// One step of an [`Actor`]'s history.
#[derive(Debug, Clone)]
pub enum Remembered {
    /// A `[1, 1, ...]` observation, encoded again each step.
    Observation(Observation),
    /// Its `[1, 1, ...]` posterior sample, kept.
    Latents(Latents),
}

impl Actor {
    /// An actor that remembers the last `context` steps.
    pub fn new(context: usize, mode: ActingContext) -> Self {
        Self {
            history: VecDeque::new(),
            context,
            mode,
        }
    }

    /// Forgets the history (at every episode start).
    pub fn clear(&mut self) {
        self.history.clear();
    }

    /// Whether there is no history yet (an episode's first step).
    pub fn is_empty(&self) -> bool {
        self.history.is_empty()
    }

    /// Samples an action (the mode with `greedy`) for observation `obs` given the history;
    /// returns it with the observation's sample where that was computed on the way, which
    /// [`record`](Self::record) takes.
    ///
    /// # Panics
    /// With an empty history: the first step of an episode has no hidden state, and the
    /// protocol takes NOOP there.
    pub fn act(
        &mut self,
        wm: &WorldModel,
        agent: &Agent,
        obs: &Observation,
        rng: &mut ChaCha8Rng,
        greedy: bool,
    ) -> (u64, Option<Latents>) {
        let device = obs
            .frames
            .as_ref()
            .map(|f| f.device())
            .or_else(|| obs.objects.as_ref().map(|o| o.device()))
            .expect("an observation part");
        let acts: Vec<i64> = self.history.iter().map(|(_, a)| *a).collect();
        let n = acts.len();
        let actions = Tensor::<2, Int>::from_data(TensorData::new(acts, [1, n]), &device);
        let observe = |context: &Latents| wm.observe(context, actions, &mut wm.single_pass_cache());
        let (hidden, current) = match self.mode {
            ActingContext::Reencode => {
                let mut steps: Vec<Observation> = self
                    .history
                    .iter()
                    .map(|(r, _)| match r {
                        Remembered::Observation(o) => o.clone(),
                        Remembered::Latents(_) => panic!("a re-encoding actor keeps observations"),
                    })
                    .collect();
                steps.push(obs.clone());
                let all = wm.encode(&Observation::cat_time(steps)).samples;
                (observe(&all.slice_time(0..n)), all.slice_time(n..n + 1))
            }
            ActingContext::Cached => {
                let hist: Vec<Latents> = self
                    .history
                    .iter()
                    .map(|(r, _)| match r {
                        Remembered::Latents(l) => l.clone(),
                        Remembered::Observation(_) => panic!("a caching actor keeps latents"),
                    })
                    .collect();
                let context = Latents::cat_time(hist);
                let encode = || wm.encode(obs).samples;
                if device == Device::flex() {
                    // The history's pass does not need this frame: on the CPU both at once, on
                    // the pool (alone, their products are too small to keep both threads busy;
                    // a GPU queues them anyway). Only the encoding draws random numbers, so the
                    // draws keep their order.
                    rayon::join(|| observe(&context), encode)
                } else {
                    (observe(&context), encode())
                }
            }
        };
        let [_, t, slots, d] = hidden.dims();
        let last = hidden.slice([0..1, t - 1..t, 0..slots, 0..d]);
        let features = wm
            .features(&current, last)
            .reshape([1, wm.config().feature_dim()]);
        let logits = agent
            .nets
            .actor
            .valid()
            .forward(features)
            .into_data()
            .convert::<f32>()
            .try_to_vec::<f32>()
            .expect("f32 logits");
        let action = agent.config.policy.sample_host(&logits, greedy, rng);
        let kept = (self.mode == ActingContext::Cached).then_some(current);
        (action, kept)
    }

    /// Appends a step to the history: the observation, or its posterior sample (`latents`
    /// when [`act`](Self::act) returned it, else encoded here).
    pub fn record(
        &mut self,
        wm: &WorldModel,
        obs: Observation,
        latents: Option<Latents>,
        action: i64,
    ) {
        let step = match self.mode {
            ActingContext::Reencode => Remembered::Observation(obs),
            ActingContext::Cached => {
                Remembered::Latents(latents.unwrap_or_else(|| wm.encode(&obs).samples))
            }
        };
        self.history.push_back((step, action));
        while self.history.len() > self.context {
            self.history.pop_front();
        }
    }
}

/// One observation as a `[1, 1, ...]` model input.
pub fn single_observation(p: &Perceived, cfg: &WorldModelConfig, device: &Device) -> Observation {
    let s = cfg.image_size;
    let mut chw = Vec::with_capacity(3 * s * s);
    crate::replay::push_chw(&p.frame, &mut chw);
    Observation {
        objects: cfg.modules.has_objects().then(|| {
            Tensor::from_data(
                TensorData::new(p.objects.clone(), [1, 1, cfg.num_objects, cfg.obj_dim]),
                device,
            )
        }),
        frames: cfg
            .modules
            .has_visual()
            .then(|| Tensor::from_data(TensorData::new(chw, [1, 1, 3, s, s]), device)),
    }
}

/// Imagines `horizon` steps from replayed context and returns the trajectories for the
/// actor-critic (world model and actor in inference mode: no graph, no dropout).
pub fn imagine(
    wm: &WorldModel,
    actor: &crate::agent::Head,
    policy: PolicyKind,
    context: &Batch,
    horizon: usize,
    device: &Device,
) -> Trajectories {
    let cfg = wm.config();
    let (n, c) = (context.batch, context.len);
    let obs = to_observation(context, cfg, device);
    let actions =
        Tensor::<2, Int>::from_data(TensorData::new(context.actions.clone(), [n, c]), device);
    let mut state = wm.start_imagination(&obs, actions, horizon);
    let mut features = vec![wm.state_features(&state)];
    let (mut acts, mut rewards, mut conts) = (Vec::new(), Vec::new(), Vec::new());
    let mut log_probs = Vec::new();
    for _ in 0..horizon {
        let logits = actor.forward(features.last().expect("one state").clone());
        // The actor-critic takes the sampled keys as 0/1 values; the world model their bitmask.
        let sampled = policy.sample(logits.clone());
        let a = match policy {
            PolicyKind::Categorical(_) => sampled.clone().reshape([n]),
            PolicyKind::MultiBinary(_) => WorldModel::key_bitmask(sampled.clone()),
        };
        let step = wm.imagine_step(&mut state, a);
        let width = match policy {
            PolicyKind::Categorical(_) => 1,
            PolicyKind::MultiBinary(keys) => keys,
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

/// Why a train step stopped.
enum StepFailure {
    /// This loss or actor-critic value is NaN or infinite.
    NonFinite(&'static str),
    Replay(anyhow::Error),
}

/// What one train step did.
struct StepReport {
    world_model: crate::model::WorldModelStats,
    /// The last actor-critic update's stats, on the steps that update it.
    actor_critic: Option<crate::agent::AgentStats>,
    /// Seconds in the world-model update, imagination and the actor-critic updates.
    seconds: [f64; 3],
}

/// One train step per the schedule (`train.imagine_every` = n): a world-model update on a
/// replayed batch of `batch_size x batch_length`; on every n-th, `n x imagine_batch_size`
/// trajectories imagined in one batch from replayed contexts, then n actor-critic updates, one
/// per `imagine_batch_size` slice, each importance-weighted against the actor that imagined
/// the batch (the first update is on-policy, ratio 1). This is the reference's
/// `Agent.update` with `ppo_ratio` = n; n = 1 is one imagination and one REINFORCE update per
/// world-model update. Counts go into `meta`. The error names a non-finite loss.
#[allow(clippy::too_many_arguments)]
fn train_step(
    wm: WorldModel,
    wm_optim: &mut WorldModelOptimizer,
    agent: &mut Agent,
    replay: &ReplayBuffer,
    rng: &mut ChaCha8Rng,
    t: &crate::config::TrainSection,
    meta: &mut Meta,
    inject_nan: bool,
    device: &Device,
) -> (WorldModel, Result<StepReport, StepFailure>) {
    let wm_cfg = wm.config().clone();
    let t0 = Instant::now();
    let batch = match replay.sample(t.batch_size, t.batch_length, rng) {
        Ok(b) => b,
        Err(e) => return (wm, Err(StepFailure::Replay(e.into()))),
    };
    let mut model_batch = to_model_batch(&batch, &wm_cfg, &device.clone().autodiff());
    if inject_nan {
        model_batch.rewards = model_batch.rewards.mul_scalar(f32::NAN);
    }
    let (wm, stats) = wm_optim.step(wm, &model_batch);
    meta.train_steps += 1;
    let t_wm = t0.elapsed().as_secs_f64();
    if let Some(name) = finite(&stats.losses) {
        return (wm, Err(StepFailure::NonFinite(name)));
    }
    let n = t.imagine_every.max(1);
    if !meta.train_steps.is_multiple_of(n as u64) {
        let report = StepReport {
            world_model: stats,
            actor_critic: None,
            seconds: [t_wm, 0.0, 0.0],
        };
        return (wm, Ok(report));
    }
    let b = t.imagine_batch_size;
    let context = match replay.sample(n * b, t.imagine_context, rng) {
        Ok(c) => c,
        Err(e) => return (wm, Err(StepFailure::Replay(e.into()))),
    };
    let traj = imagine(
        &wm.valid(),
        &agent.nets.actor.valid(),
        agent.config.policy,
        &context,
        t.imagine_horizon,
        device,
    );
    meta.imaginations += 1;
    let traj = Trajectories {
        features: traj.features.autodiff(),
        actions: traj.actions.autodiff(),
        rewards: traj.rewards.autodiff(),
        continues: traj.continues.autodiff(),
        // One update per imagination needs no ratio: it would be 1.
        behaviour_log_probs: traj
            .behaviour_log_probs
            .filter(|_| n > 1)
            .map(|p| p.autodiff()),
    };
    let t_imagine = t0.elapsed().as_secs_f64();
    let mut last = None;
    for i in 0..n {
        let ac = agent.update(&traj.slice(i * b..(i + 1) * b));
        meta.actor_critic_steps += 1;
        if let Some(name) = finite(&ac.values) {
            return (wm, Err(StepFailure::NonFinite(name)));
        }
        last = Some(ac);
    }
    let t_all = t0.elapsed().as_secs_f64();
    let report = StepReport {
        world_model: stats,
        actor_critic: last,
        seconds: [t_wm, t_imagine - t_wm, t_all - t_imagine],
    };
    (wm, Ok(report))
}

fn finite(stats: &[(&'static str, f32)]) -> Option<&'static str> {
    stats.iter().find(|(_, v)| !v.is_finite()).map(|(n, _)| *n)
}

/// Trains as the config says. Returns how the run ended; an error for a non-finite loss (with
/// the last good checkpoint named) or any failure on the way.
pub fn train(
    config: &Config,
    resolved_toml: &str,
    opts: &TrainOptions,
) -> anyhow::Result<TrainSummary> {
    let t = &config.train;
    let mut run = Trainer::start_or_resume(config, resolved_toml, opts)?;
    let mut interrupted = false;
    while run.meta.env_steps < t.total_steps {
        if opts.interrupted.load(Ordering::SeqCst) {
            interrupted = true;
            break;
        }
        // The device's random stream cannot be saved, so it restarts at every step from the
        // step's own seed: a run resumed at any step draws what the uncut run drew.
        opts.device
            .seed(session::device_seed(t.seed, run.meta.env_steps));
        let warm = run.act_one_step()?;
        // Train, honouring the train ratio over the run.
        run.train_due(warm)?;
        run.checkpoint_if_due();
        run.report_progress();
    }
    run.finish(interrupted)
}
