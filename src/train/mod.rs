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

pub mod bench;
pub mod checkpoint;
pub mod run_dir;
pub mod session;
pub mod settings;

use crate::agent::policy::PolicyKind;
use crate::agent::{Agent, AgentConfig, Trajectories};
use crate::config::{ActingContext, Config};
use crate::env::{self, ActionSpace, AreaResize, Env, Frame};
use crate::model::{
    Latents, Observation, RewardProbe, WorldModel, WorldModelBatch, WorldModelConfig,
    WorldModelOptimizer,
};
use crate::objects::{self, ObjectExtractor};
use crate::replay::chunks::ChunkStore;
use crate::replay::{Batch, ReplayBuffer, Transition};
use anyhow::{Context, bail};
use burn::module::Module;
use burn::tensor::{Device, Int, Tensor, TensorData};
use checkpoint::{Meta, Saving};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use run_dir::RunDir;
use session::{Episode, Session};
use std::collections::VecDeque;
use std::path::{Path, PathBuf};
use std::sync::Arc;
use std::sync::atomic::{AtomicBool, Ordering};
use std::time::Instant;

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
        let (context, current) = match self.mode {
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
                (all.slice_time(0..n), all.slice_time(n..n + 1))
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
                (Latents::cat_time(hist), wm.encode(obs).samples)
            }
        };
        let actions = Tensor::<2, Int>::from_data(TensorData::new(acts, [1, n]), &device);
        let mut cache = wm.empty_cache();
        let hidden = wm.observe(&context, actions, &mut cache);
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
    let mut state = wm.start_imagination(&obs, actions);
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
    let mut env = env::make(&config.env).context("cannot build the environment")?;
    let space = env.action_space();
    if let ActionSpace::MultiBinary(keys) = space
        && keys > 31
    {
        bail!("{keys} keys: octorm stores key states as 31-bit masks");
    }
    let mut perception = Perception::new(config, env.as_ref())?;
    let device = opts.device.clone().autodiff();

    let wm_cfg = settings::world_model_config(config, space, perception.obj_dim);
    wm_cfg.validate().context("invalid world-model settings")?;
    let agent_cfg: AgentConfig = settings::agent_config(config, wm_cfg.feature_dim(), space);
    let replay_cfg = settings::replay_config(config, perception.obj_dim);
    let t = &config.train;

    // Fresh or resumed state.
    let (run_path, mut wm, mut wm_optim, mut agent, mut replay, mut chunks, mut meta);
    let mut saved_session = None;
    let mut resumed_from = None;
    if let Some(resume) = &opts.resume {
        let ckpt = checkpoint::resolve(resume)?;
        let m = checkpoint::load_meta(&ckpt)?;
        // Compared as parsed and written again, so a run recorded before a config key existed
        // (and so without it) still matches its own config with that key's default.
        let recorded = crate::config::parse(
            &ckpt.join("meta.json").display().to_string(),
            &m.config,
            &[],
        )
        .map(|c| toml::to_string_pretty(&c).expect("a config serialises to TOML"))?;
        if recorded != resolved_toml {
            bail!(
                "{} was trained with a different config; resume uses the run's own config.toml (differences are not applied)",
                ckpt.display()
            );
        }
        let mut w = m.world_model.init(&device);
        checkpoint::load_weights(&mut w, &ckpt.join("world_model.safetensors"))?;
        let mut o = WorldModelOptimizer::new(&m.world_model);
        o.set_optimizer(checkpoint::load_optimizer(
            o.optimizer().clone(),
            &ckpt.join("world_model_optim.bpk"),
        )?);
        let mut a = Agent::new(m.agent.clone(), &device);
        checkpoint::load_weights(&mut a.nets, &ckpt.join("agent.safetensors"))?;
        a.optim.set_optimizer(checkpoint::load_optimizer(
            a.optim.optimizer().clone(),
            &ckpt.join("agent_optim.bpk"),
        )?);
        a.normalizer = m.normalizer.clone();
        let (r, c) = checkpoint::load_replay(&ckpt, replay_cfg.clone())
            .with_context(|| format!("cannot load the replay of {}", ckpt.display()))?;
        saved_session = checkpoint::load_session(&ckpt)?;
        resumed_from = Some(ckpt.clone());
        run_path = resume_run_dir(resume, &ckpt);
        (wm, wm_optim, agent, replay, chunks, meta) = (w, o, a, r, c, m);
    } else {
        run_path = opts.run_dir.clone().unwrap_or_else(|| {
            config
                .logging
                .run_root
                .join(format!("{}-{}", opts.name, run_dir::timestamp()))
        });
        // Seeded, so a run is reproducible from its config (a domain apart from the steps').
        opts.device.seed(session::device_seed(t.seed, u64::MAX));
        wm = wm_cfg.init(&device);
        wm_optim = WorldModelOptimizer::new(&wm_cfg);
        agent = Agent::new(agent_cfg.clone(), &device);
        replay = ReplayBuffer::new(replay_cfg.clone());
        chunks = ChunkStore::new(run_path.join("replay"), None);
        meta = Meta::fresh(
            resolved_toml.to_string(),
            wm_cfg.clone(),
            agent_cfg.clone(),
            agent.normalizer.clone(),
            ChaCha8Rng::seed_from_u64(t.seed),
        );
    }
    let mut rd = if opts.resume.is_some() {
        RunDir::open(&run_path)?
    } else {
        RunDir::create(&run_path, resolved_toml)?
    };
    rd.log(&format!(
        "{} {}: env {}; objects: {}; world model {:?} (feature dim {}); device {:?}",
        if opts.resume.is_some() {
            "resume"
        } else {
            "start"
        },
        run_path.display(),
        env.describe(),
        perception.describe(),
        wm_cfg.modules,
        wm_cfg.feature_dim(),
        opts.device
    ));

    let mut rng = meta.rng.clone();
    // The step of the newest checkpoint on disk, so the end of the run does not write the same
    // step again: replacing a checkpoint has a moment where its directory is gone.
    let mut saved_at = resumed_from.as_ref().map(|_| meta.env_steps);
    let mut last_ckpt: Option<PathBuf> = resumed_from;
    let mut actor = Actor::new(t.env_context, t.acting_context);
    let mut ep = open_episode(
        saved_session,
        env.as_mut(),
        &mut perception,
        &mut actor,
        (t.seed, meta.env_steps),
        &opts.device,
        &mut rd,
    )?;
    let bar = opts.progress_bar.then(|| {
        let b = indicatif::ProgressBar::new(t.total_steps);
        b.set_style(
            indicatif::ProgressStyle::with_template(
                "{bar:30} {pos}/{len} env steps  {per_sec}  eta {eta}  {msg}",
            )
            .expect("valid template"),
        );
        b.set_position(meta.env_steps);
        b
    });
    let started = Instant::now();
    let start_steps = meta.env_steps;
    let (mut act_time, mut train_time) = (0f64, 0f64);
    // Seconds in the three parts of the train steps since the last log line.
    let mut part_time = [0f64; 3];
    let mut part_steps = 0u64;
    // The actor-critic's latest stats: it updates on every `imagine_every`-th train step only.
    let mut last_ac: Option<crate::agent::AgentStats> = None;
    let mut interrupted = false;

    while meta.env_steps < t.total_steps {
        if opts.interrupted.load(Ordering::SeqCst) {
            interrupted = true;
            break;
        }
        // The device's random stream cannot be saved, so it restarts at every step from the
        // step's own seed: a run resumed at any step draws what the uncut run drew.
        opts.device
            .seed(session::device_seed(t.seed, meta.env_steps));
        // Act.
        let t0 = Instant::now();
        let perceived = perception.perceive(&ep.frame)?;
        let warm = replay.len() as u64 >= t.warmup_steps.max(t.batch_length as u64);
        let wm_v = wm.valid();
        let obs = single_observation(&perceived, &wm_cfg, &opts.device);
        let (action, latents) = if ep.first {
            // Every episode starts with NOOP (action 0 of the minimal set).
            (0, None)
        } else if !warm || rng.random::<f64>() < t.epsilon {
            (space.random_code(&mut rng), None)
        } else {
            actor.act(&wm_v, &agent, &obs, &mut rng, false)
        };
        actor.record(&wm_v, obs, latents, action as i64);
        let step = env.step(&space.action(action))?;
        for note in env.take_notes() {
            rd.log(&format!("env at step {}: {note}", meta.env_steps + 1));
        }
        replay.push(Transition {
            frame: &perceived.frame,
            objects: &perceived.objects,
            presence: &perceived.presence,
            action: action as u32,
            reward: step.reward,
            terminated: step.terminated,
            life_lost: step.life_lost,
            first: ep.first,
        })?;
        act_time += t0.elapsed().as_secs_f64();
        meta.env_steps += 1;
        ep.ret += f64::from(step.reward);
        ep.len += 1;
        ep.first = false;
        ep.frame = step.observation.frame;
        let capped = ep.len >= t.max_episode_steps;
        if step.terminated || step.truncated || capped {
            meta.episodes += 1;
            rd.metrics(
                meta.env_steps,
                "episode",
                &[
                    ("episode/return", ep.ret),
                    ("episode/length", ep.len as f64),
                    ("episode/index", meta.episodes as f64),
                ],
            );
            ep.recent.push_back(ep.ret);
            if ep.recent.len() > 10 {
                ep.recent.pop_front();
            }
            rd.log(&format!(
                "step {}: episode {} return {} length {}",
                meta.env_steps, meta.episodes, ep.ret, ep.len
            ));
            ep.frame = env.reset(None)?.frame;
            perception.reset();
            actor.clear();
            (ep.ret, ep.len, ep.first) = (0.0, 0, true);
        }

        // Train, honouring the train ratio over the run.
        if warm {
            meta.train_debt += t.train_ratio;
        }
        while meta.train_debt >= 1.0 {
            meta.train_debt -= 1.0;
            let inject_nan = opts.inject_nan_at == Some(meta.train_steps);
            let (w, report) = train_step(
                wm,
                &mut wm_optim,
                &mut agent,
                &replay,
                &mut rng,
                t,
                &mut meta,
                inject_nan,
                &opts.device,
            );
            wm = w;
            let report = match report {
                Ok(r) => r,
                Err(StepFailure::NonFinite(name)) => {
                    bail!(non_finite(name, meta.env_steps, &last_ckpt))
                }
                Err(StepFailure::Replay(e)) => return Err(e),
            };
            let stats = report.world_model;
            ep.probes.extend(stats.reward_probe);
            if let Some(ac) = report.actor_critic {
                last_ac = Some(ac);
            }
            train_time += report.seconds.iter().sum::<f64>();
            for (total, secs) in part_time.iter_mut().zip(report.seconds) {
                *total += secs;
            }
            part_steps += 1;
            // The first line once the actor-critic has updated, then every `log_every`.
            let first = meta.train_steps == t.imagine_every.max(1) as u64;
            if meta.train_steps % config.logging.log_every.max(1) == 0 || first {
                let mut values: Vec<(&str, f64)> = stats
                    .losses
                    .iter()
                    .map(|(n, v)| (*n, f64::from(*v)))
                    .collect();
                values.push(("world_model/grad_norm", f64::from(stats.grad_norm)));
                // Pooled over the train steps since the last log line: one batch holds few
                // reward events.
                if let Some(p) = RewardProbe::pool(&ep.probes) {
                    values.extend(p.to_scalars().iter().map(|(n, v)| (*n, f64::from(*v))));
                }
                ep.probes.clear();
                if let Some(ac) = &last_ac {
                    values.extend(ac.values.iter().map(|(n, v)| (*n, f64::from(*v))));
                }
                values.push(("train/imaginations", meta.imaginations as f64));
                values.push(("train/actor_critic_steps", meta.actor_critic_steps as f64));
                let elapsed = started.elapsed().as_secs_f64().max(1e-9);
                values.push((
                    "env/steps_per_second",
                    (meta.env_steps - start_steps) as f64 / elapsed,
                ));
                values.push(("train/steps_per_second", meta.train_steps as f64 / elapsed));
                values.push((
                    "train/seconds_per_train_step",
                    train_time / meta.train_steps as f64,
                ));
                for (name, secs) in [
                    "train/seconds_world_model",
                    "train/seconds_imagination",
                    "train/seconds_actor_critic",
                ]
                .into_iter()
                .zip(part_time)
                {
                    values.push((name, secs / part_steps as f64));
                }
                (part_time, part_steps) = ([0.0; 3], 0);
                values.push((
                    "env/seconds_per_env_step",
                    act_time / (meta.env_steps - start_steps).max(1) as f64,
                ));
                rd.metrics(meta.env_steps, "train", &values);
            }
        }

        if meta.env_steps % t.checkpoint_every == 0 {
            meta.rng = rng.clone();
            meta.normalizer = agent.normalizer.clone();
            let session = capture(env.as_ref(), &perception, &ep, &actor);
            match save_checkpoint(
                &rd,
                &meta,
                &wm,
                &wm_optim,
                &agent,
                &replay,
                &mut chunks,
                &session,
            ) {
                Ok(p) => {
                    last_ckpt = Some(p);
                    saved_at = Some(meta.env_steps);
                }
                // Training is in memory and the previous checkpoint intact: a full disk is no
                // reason to lose the steps since, so go on and try again at the next interval
                // (the final checkpoint's failure does stop the run).
                Err(e) => {
                    let next = if meta.env_steps >= t.total_steps {
                        "the final one is tried next".to_string()
                    } else {
                        format!(
                            "the next one is tried at step {}",
                            (meta.env_steps + t.checkpoint_every).min(t.total_steps)
                        )
                    };
                    let msg = format!(
                        "checkpoint at step {} failed; training goes on, {next}{}: {e:#}",
                        meta.env_steps,
                        last_ckpt
                            .as_ref()
                            .map(|p| format!(" (the last good one is {})", p.display()))
                            .unwrap_or_default()
                    );
                    rd.warn(&msg);
                }
            }
        }
        if meta.env_steps % config.logging.log_every.max(1) == 0 || bar.is_some() {
            let mean = if ep.recent.is_empty() {
                f64::NAN
            } else {
                ep.recent.iter().sum::<f64>() / ep.recent.len() as f64
            };
            let msg = format!(
                "episodes {}  mean return (last {}) {mean:.2}  train steps {}",
                meta.episodes,
                ep.recent.len(),
                meta.train_steps
            );
            match &bar {
                Some(b) => {
                    b.set_position(meta.env_steps);
                    b.set_message(msg);
                }
                None => {
                    let sps = (meta.env_steps - start_steps) as f64
                        / started.elapsed().as_secs_f64().max(1e-9);
                    println!(
                        "step {}/{} ({sps:.1} steps/s)  {msg}",
                        meta.env_steps, t.total_steps
                    );
                }
            }
        }
    }
    if let Some(b) = &bar {
        b.finish_and_clear();
    }
    meta.rng = rng.clone();
    meta.normalizer = agent.normalizer.clone();
    let session = capture(env.as_ref(), &perception, &ep, &actor);
    let final_ckpt = match (&last_ckpt, saved_at) {
        // Nothing has changed since the checkpoint of this very step.
        (Some(p), Some(at)) if at == meta.env_steps => Ok(p.clone()),
        _ => save_checkpoint(
            &rd,
            &meta,
            &wm,
            &wm_optim,
            &agent,
            &replay,
            &mut chunks,
            &session,
        ),
    }
    .with_context(|| {
        format!(
            "the final checkpoint at step {} could not be written; {}",
            meta.env_steps,
            match &last_ckpt {
                Some(p) => format!("the last good checkpoint is {}", p.display()),
                None => "no checkpoint was written before it".into(),
            }
        )
    })?;
    rd.log(&format!(
        "{} at step {}; checkpoint {}",
        if interrupted {
            "interrupted"
        } else {
            "finished"
        },
        meta.env_steps,
        final_ckpt.display()
    ));
    Ok(TrainSummary {
        run_dir: run_path,
        env_steps: meta.env_steps,
        train_steps: meta.train_steps,
        episodes: meta.episodes,
        last_checkpoint: Some(final_ckpt),
        interrupted,
    })
}

fn non_finite(name: &str, step: u64, last: &Option<PathBuf>) -> String {
    format!(
        "training stopped at env step {step}: `{name}` is not finite (NaN or inf); {}",
        match last {
            Some(p) => format!("the last good checkpoint is {}", p.display()),
            None => "no checkpoint was written before it".into(),
        }
    )
}

#[allow(clippy::too_many_arguments)]
fn save_checkpoint(
    rd: &RunDir,
    meta: &Meta,
    wm: &WorldModel,
    wm_optim: &WorldModelOptimizer,
    agent: &Agent,
    replay: &ReplayBuffer,
    chunks: &mut ChunkStore,
    session: &Session,
) -> anyhow::Result<PathBuf> {
    Ok(checkpoint::save(
        &rd.checkpoints(),
        Saving {
            meta,
            world_model: wm,
            agent: &agent.nets,
            world_model_optim: wm_optim.optimizer(),
            agent_optim: agent.optim.optimizer(),
            replay: Some((replay, chunks)),
            session: Some(session),
        },
        2,
    )?)
}

/// The loop's state for the checkpoint.
fn capture(env: &dyn Env, perception: &Perception, ep: &Episode, actor: &Actor) -> Session {
    let env_state = match env.save_state() {
        Ok(Some(bytes)) => Ok(bytes),
        Ok(None) => Err(format!(
            "the environment cannot save its state ({})",
            env.describe()
        )),
        Err(e) => Err(format!("the environment could not save its state: {e}")),
    };
    Session::capture(env_state, perception.save_state(), ep, actor)
}

/// The episode a run starts with: the saved one where the session can continue it, else a new
/// one, seeded by the step count so a resumed run does not replay its first episode.
fn open_episode(
    saved: Option<Session>,
    env: &mut dyn Env,
    perception: &mut Perception,
    actor: &mut Actor,
    (seed, step): (u64, u64),
    device: &Device,
    rd: &mut RunDir,
) -> anyhow::Result<Episode> {
    let (mut recent, mut probes) = (VecDeque::new(), Vec::new());
    if let Some(s) = saved {
        match continue_session(&s, env, perception, actor.mode, device) {
            Ok((ep, history)) => {
                actor.history = history.into();
                rd.log(&format!(
                    "resume at step {step}: the episode goes on from its step {}",
                    ep.len
                ));
                return Ok(ep);
            }
            Err(why) => {
                rd.log(&format!(
                    "resume at step {step}: a new episode starts: {why}"
                ));
                recent = s.recent_returns.into_iter().collect();
                probes = s.probes;
            }
        }
    }
    let frame = env.reset(Some(seed.wrapping_add(step)))?.frame;
    perception.reset();
    Ok(Episode {
        frame,
        ret: 0.0,
        len: 0,
        first: true,
        recent,
        probes,
    })
}

fn continue_session(
    s: &Session,
    env: &mut dyn Env,
    perception: &mut Perception,
    mode: ActingContext,
    device: &Device,
) -> Result<(Episode, Vec<(Remembered, i64)>), String> {
    if let Some(why) = &s.unresumable {
        return Err(why.clone());
    }
    let (ep, history) = s.episode(device)?;
    let fits = |r: &Remembered| {
        matches!(
            (r, mode),
            (Remembered::Observation(_), ActingContext::Reencode)
                | (Remembered::Latents(_), ActingContext::Cached)
        )
    };
    if !history.iter().all(|(r, _)| fits(r)) {
        return Err("the saved acting history is of the other train.acting_context".into());
    }
    if (ep.frame.width, ep.frame.height) != env.frame_size() {
        return Err(format!(
            "the saved frame is {}x{}, the environment's {:?}",
            ep.frame.width,
            ep.frame.height,
            env.frame_size()
        ));
    }
    let state = s
        .env
        .as_ref()
        .ok_or("the session has no environment state")?;
    env.restore_state(&state.0).map_err(|e| e.to_string())?;
    perception.restore_state(s.extractor.as_ref().map(|h| h.0.as_slice()))?;
    Ok((ep, history))
}

/// The run directory of a checkpoint given to `--resume`.
fn resume_run_dir(given: &Path, ckpt: &Path) -> PathBuf {
    if given.join("config.toml").is_file() {
        return given.to_path_buf();
    }
    // .../run/checkpoints/step-N
    ckpt.parent()
        .and_then(Path::parent)
        .map_or_else(|| given.to_path_buf(), Path::to_path_buf)
}
