//! Scoring a trained agent (`octorm eval`): full episodes with a checkpoint's policy, acting as
//! in training (the same [`Player`]: NOOP on each episode's first step), greedy by default as the
//! reference evaluates; the mean return, its spread and, for an Atari 100k game, the
//! human-normalised score; written beside the checkpoint as `eval.json` and a histogram.

use super::acting::{Choice, Player};
use super::checkpoint::{self, Meta};
use super::session::device_seed;
use crate::agent::Agent;
use crate::config::{Config, EnvKind};
use crate::device::DeviceChoice;
use crate::env::{self, games};
use crate::model::WorldModel;
use crate::objects::draw;
use crate::video::GifWriter;
use anyhow::Context;
use burn::module::Module;
use burn::tensor::Device;
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;
use std::path::{Path, PathBuf};

/// A checkpoint's policy, ready to play: the config it was trained with, its world model (the
/// inference copy) and its agent, on the device.
pub struct TrainedPolicy {
    /// The checkpoint directory.
    pub checkpoint: PathBuf,
    pub meta: Meta,
    pub config: Config,
    pub world_model: WorldModel,
    pub agent: Agent,
    pub device: Device,
}

impl TrainedPolicy {
    /// Loads the policy of the checkpoint `path` resolves to (a checkpoint, or a run directory's
    /// latest) onto the device `choice` opens. Only the policy's files are read and checked.
    pub fn load(path: &Path, choice: &DeviceChoice) -> anyhow::Result<Self> {
        let ckpt = checkpoint::resolve(path)?;
        let meta = checkpoint::load_policy_meta(&ckpt)?;
        let mut config = checkpoint::recorded_config(&ckpt, &meta, &[])?;
        config.objects.onnx.gpu_device = Some(choice.is_gpu());
        let device = choice
            .open()
            .with_context(|| format!("cannot open device `{choice}`"))?;
        let mut wm: WorldModel = meta.world_model.init(&device);
        checkpoint::load_weights(&mut wm, &ckpt.join(checkpoint::WORLD_MODEL_FILE))?;
        let mut agent = Agent::new(meta.agent.clone(), &device);
        checkpoint::load_weights(&mut agent.nets, &ckpt.join(checkpoint::AGENT_FILE))?;
        Ok(Self {
            checkpoint: ckpt,
            meta,
            config,
            world_model: wm.valid(),
            agent,
            device,
        })
    }
}

/// How to evaluate.
#[derive(Debug, Clone)]
pub struct EvalSettings {
    /// Episodes to play (at least one).
    pub episodes: u32,
    /// Episode `i` resets the environment with `seed + i`; the actions' draws are seeded with
    /// `seed`, the latents' per episode, so the same checkpoint and seed score the same.
    pub seed: u64,
    /// The policy's most probable action, else a sample.
    pub greedy: bool,
    /// Write the first episode here as a GIF, with the extractor's object boxes.
    pub video: Option<PathBuf>,
}

/// The scores of an evaluation.
#[derive(Debug, Clone)]
pub struct EvalReport {
    pub returns: Vec<f64>,
    pub mean: f64,
    /// The population standard deviation of the returns.
    pub std: f64,
    /// `(mean - random) / (human - random)` for an Atari 100k game.
    pub human_normalised: Option<f64>,
    /// SIGINT or SIGTERM stopped it: `returns` holds the episodes that ended before.
    pub interrupted: bool,
}

/// What [`evaluate`] reports while it plays.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum EvalEvent {
    /// Every [`PROGRESS_EVERY`] steps of an episode (a Pong episode is minutes on a CPU).
    Progress { episode: u32, steps: u64, ret: f64 },
    /// An episode ended.
    Episode { episode: u32, ret: f64, steps: u64 },
}

/// Steps between two [`EvalEvent::Progress`] reports.
pub const PROGRESS_EVERY: u64 = 1000;

/// Plays `settings.episodes` full episodes (a life loss goes on; game over or the time limit
/// ends one), telling `report` how it goes. SIGINT or SIGTERM, where the caller installed
/// [`crate::signals`], stops it at the next step.
///
/// It plays on a worker of rayon's pool, as training does (`train::train` says why).
pub fn evaluate(
    policy: &TrainedPolicy,
    settings: &EvalSettings,
    report: impl FnMut(EvalEvent) + Send,
) -> anyhow::Result<EvalReport> {
    rayon::scope(|_| evaluate_here(policy, settings, report))
}

fn evaluate_here(
    policy: &TrainedPolicy,
    settings: &EvalSettings,
    mut report: impl FnMut(EvalEvent),
) -> anyhow::Result<EvalReport> {
    let cfg = &policy.config;
    let mut env = env::make(&cfg.env).context("cannot build the environment")?;
    let mut player = Player::new(cfg, env.as_ref())?;
    let seed = settings.seed;
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    let mut gif = settings
        .video
        .as_deref()
        .map(|p| GifWriter::create(p, 67).with_context(|| format!("cannot create {}", p.display())))
        .transpose()?;
    let choice = Choice::Policy {
        greedy: settings.greedy,
    };
    let mut returns = Vec::new();
    let mut interrupted = false;
    'episodes: for ep in 0..settings.episodes.max(1) {
        let mut frame = env.reset(Some(seed.wrapping_add(u64::from(ep))))?.frame;
        player.begin_episode();
        // The latents are samples from the device's stream: seeded per episode, the same
        // checkpoint and seed score the same.
        policy.device.seed(device_seed(seed, u64::from(ep)));
        let (mut ret, mut len) = (0f64, 0u64);
        loop {
            if crate::signals::received().is_some() {
                interrupted = true;
                break 'episodes;
            }
            let (_, action) = player.act(
                &frame,
                &policy.world_model,
                &policy.agent,
                &policy.device,
                &mut rng,
                |_| choice,
            )?;
            if ep == 0
                && let Some(g) = gif.as_mut()
            {
                let shown = match player.perception.last_objects() {
                    Some(o) => draw::tracking_overlay(&frame, o, &cfg.objects.names),
                    None => frame.clone(),
                };
                g.push(&shown).context("cannot write the video")?;
            }
            let step = env.step(&env.action_space().action(action))?;
            ret += f64::from(step.reward);
            len += 1;
            frame = step.observation.frame;
            if step.terminated || step.truncated {
                break;
            }
            if len.is_multiple_of(PROGRESS_EVERY) {
                report(EvalEvent::Progress {
                    episode: ep,
                    steps: len,
                    ret,
                });
            }
        }
        report(EvalEvent::Episode {
            episode: ep,
            ret,
            steps: len,
        });
        returns.push(ret);
    }
    let n = returns.len().max(1) as f64;
    let mean = returns.iter().sum::<f64>() / n;
    let std = (returns.iter().map(|r| (r - mean).powi(2)).sum::<f64>() / n).sqrt();
    let human_normalised = (cfg.env.kind == EnvKind::Atari)
        .then(|| games::reference_scores(&cfg.env.game))
        .flatten()
        .map(|(random, human)| (mean - random) / (human - random));
    Ok(EvalReport {
        returns,
        mean,
        std,
        human_normalised,
        interrupted,
    })
}

impl EvalReport {
    /// Writes `eval.json` and the returns' histogram `eval-returns.png` into the checkpoint
    /// directory; returns their paths.
    pub fn write(
        &self,
        policy: &TrainedPolicy,
        settings: &EvalSettings,
    ) -> anyhow::Result<[PathBuf; 2]> {
        let ckpt = &policy.checkpoint;
        let report = serde_json::json!({
            "checkpoint": ckpt.display().to_string(),
            "env_steps": policy.meta.env_steps,
            "episodes": self.returns.len(),
            "seed": settings.seed,
            "greedy": settings.greedy,
            "returns": self.returns,
            "mean_return": self.mean,
            "std_return": self.std,
            "human_normalised_score": self.human_normalised,
        });
        let out = ckpt.join("eval.json");
        std::fs::write(&out, serde_json::to_vec_pretty(&report)?)
            .with_context(|| format!("cannot write {}", out.display()))?;
        let hist = ckpt.join("eval-returns.png");
        let title = format!(
            "returns of {} episodes at step {} ({})",
            self.returns.len(),
            policy.meta.env_steps,
            if settings.greedy { "greedy" } else { "sampled" }
        );
        crate::plot::return_histogram(&self.returns, &title, &hist)?;
        Ok([out, hist])
    }
}
