//! [`train`], the loop, and the parts it runs in this order at every env step:
//! [`Trainer::act_and_store`] (perceive, act, step the environment, store the step, close the
//! episode at its end), [`Trainer::train_due`] (the train steps the train ratio owes: each
//! updates the world model, imagines and updates the actor-critic, [`super::step`]; then its
//! `train` metrics line), [`Trainer::checkpoint_if_due`] and [`Trainer::report_progress`];
//! [`Trainer::start_or_resume`] builds the state and [`Trainer::finish`] writes the final
//! checkpoint. What the loop decides from plain numbers (how many train steps are owed, when a
//! metrics line is due, its values, the progress message) is a free function, tested below.

use super::acting::{Choice, Perception, Player, Remembered};
use super::checkpoint::{self, Meta, Saving};
use super::resume;
use super::run_dir::{self, RunDir};
use super::session::{self, Episode, Session};
use super::settings;
use super::step::{StepFailure, train_step};
use crate::agent::{Agent, AgentConfig, AgentStats};
use crate::config::{ActingContext, Config};
use crate::env::{self, ActionSpace, Env};
use crate::model::{
    RewardProbe, WorldModel, WorldModelConfig, WorldModelOptimizer, WorldModelStats,
};
use crate::replay::chunks::ChunkStore;
use crate::replay::{ReplayBuffer, ReplayConfig, Transition};
use anyhow::{Context, bail};
use burn::module::Module;
use burn::tensor::Device;
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use std::collections::VecDeque;
use std::path::{Path, PathBuf};
use std::sync::Arc;
use std::sync::atomic::{AtomicBool, Ordering};
use std::time::Instant;

/// Options of a training run beyond the config.
#[derive(Debug, Clone)]
pub struct TrainOptions {
    pub device: Device,
    /// The device as train.log names it (`DeviceChoice::describe`: the wgpu adapter included).
    pub device_name: String,
    /// Where the run goes; a new `<run_root>/<name>-s<seed>-<timestamp>/` when `None` (with
    /// `-2`, `-3`, ... where another run took that name).
    pub run_dir: Option<PathBuf>,
    /// Continue the run in this directory.
    pub resume: Option<PathBuf>,
    pub name: String,
    /// Show an indicatif bar (a terminal) or print plain lines.
    pub progress_bar: bool,
    /// Test hook: poison the reward of the world-model batch at this train step, so the NaN
    /// guard is exercised through the real loss.
    pub inject_nan_at: Option<u64>,
    /// Set to stop the run (as SIGINT and SIGTERM do): it checkpoints and stops at its next env
    /// step or train step.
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

/// Trains as the config says. Returns how the run ended; an error for a non-finite loss (with
/// the last good checkpoint named) or any failure on the way.
///
/// The run goes on a worker of rayon's pool, so the kernels' parallel loops start there as
/// local jobs. Called from outside the pool, each one was injected into it and waited for
/// (a futex sleep and wake per op): 12 % of a one-core train step at `atari-cpu/boxing.toml`'s
/// sizes, more on two cores (docs/performance.md, "Running inside the pool").
pub fn train(
    config: &Config,
    resolved_toml: &str,
    opts: &TrainOptions,
) -> anyhow::Result<TrainSummary> {
    rayon::scope(|_| train_here(config, resolved_toml, opts))
}

fn train_here(
    config: &Config,
    resolved_toml: &str,
    opts: &TrainOptions,
) -> anyhow::Result<TrainSummary> {
    let t = &config.train;
    let mut run = Trainer::start_or_resume(config, resolved_toml, opts)?;
    let mut interrupted = false;
    while run.meta.env_steps < t.total_steps {
        if stop_requested(opts) {
            interrupted = true;
            break;
        }
        // The device's random stream cannot be saved, so it restarts at every step from the
        // step's own seed: a run resumed at any step draws what the uncut run drew.
        opts.device
            .seed(session::device_seed(t.seed, run.meta.env_steps));
        // Act and store the step. An environment that fails for good (a game server gone for
        // longer than the reconnect settings allow) still gets a checkpoint of every step
        // stored before it, so the run resumes where it stopped.
        let warm = match run.act_and_store() {
            Ok(warm) => warm,
            Err(e) => return Err(run.stop_after(e)),
        };
        // The train steps the ratio owes (update the world model, imagine, update the
        // actor-critic), each with its metrics line where one is due.
        run.train_due(warm)?;
        run.checkpoint_if_due();
        run.report_progress();
    }
    run.finish(interrupted)
}

/// Whether the run should stop: `opts.interrupted` was set, or SIGINT or SIGTERM arrived
/// ([`crate::signals`]).
fn stop_requested(opts: &TrainOptions) -> bool {
    opts.interrupted.load(Ordering::SeqCst) || crate::signals::received().is_some()
}

/// What the training loop holds and changes between two env steps.
///
/// Fields drop in the order the loop's locals did when it was one function: the progress bar
/// and the episode first, the run directory (which closes the run log) before the models, the
/// environment last.
pub(super) struct Trainer<'a> {
    config: &'a Config,
    opts: &'a TrainOptions,
    bar: Option<indicatif::ProgressBar>,
    timers: Timers,
    /// The actor-critic's latest stats: it updates on every `imagine_every`-th train step only.
    last_ac: Option<AgentStats>,
    ep: Episode,
    last_ckpt: Option<PathBuf>,
    /// The step of the newest checkpoint on disk, so the end of the run does not write the same
    /// step again: replacing a checkpoint has a moment where its directory is gone.
    saved_at: Option<u64>,
    rng: ChaCha8Rng,
    rd: RunDir,
    pub(super) meta: Meta,
    chunks: ChunkStore,
    replay: ReplayBuffer,
    agent: Agent,
    wm_optim: WorldModelOptimizer,
    /// `None` only inside a train step, which takes the model by value.
    wm: Option<WorldModel>,
    run_path: PathBuf,
    player: Player,
    space: ActionSpace,
    env: Box<dyn Env>,
}

/// Wall-clock accounting for the throughput metrics, over this process's part of the run.
struct Timers {
    started: Instant,
    /// The env step this process started at.
    start_steps: u64,
    /// Seconds acting: perceiving, choosing the action, stepping the environment, storing.
    act: f64,
    /// Seconds in train steps.
    train: f64,
    /// Seconds in the three parts of the train steps since the last log line, and their count.
    parts: [f64; 3],
    part_steps: u64,
}

impl Timers {
    fn new(start_steps: u64) -> Self {
        Self {
            started: Instant::now(),
            start_steps,
            act: 0.0,
            train: 0.0,
            parts: [0.0; 3],
            part_steps: 0,
        }
    }

    /// Adds a train step's seconds in the world-model update, imagination and actor-critic.
    fn add_train_step(&mut self, seconds: [f64; 3]) {
        self.train += seconds.iter().sum::<f64>();
        for (total, secs) in self.parts.iter_mut().zip(seconds) {
            *total += secs;
        }
        self.part_steps += 1;
    }
}

/// The world model and its optimiser, the agent, the replay and the record a run goes on with.
struct Restored {
    wm: WorldModel,
    wm_optim: WorldModelOptimizer,
    agent: Agent,
    replay: ReplayBuffer,
    chunks: ChunkStore,
    meta: Meta,
    run_path: PathBuf,
    session: Option<Session>,
    /// The checkpoint resumed from.
    from: Option<PathBuf>,
}

impl<'a> Trainer<'a> {
    /// Builds the environment and the models, fresh or from the checkpoint `opts.resume`
    /// names, opens the run directory and the episode to play.
    pub(super) fn start_or_resume(
        config: &'a Config,
        resolved_toml: &str,
        opts: &'a TrainOptions,
    ) -> anyhow::Result<Self> {
        let mut env = env::make(&config.env).context("cannot build the environment")?;
        let space = env.action_space();
        if let ActionSpace::MultiBinary(keys) = space
            && keys > 31
        {
            bail!("{keys} keys: octorm stores key states as 31-bit masks");
        }
        let mut player = Player::new(config, env.as_ref())?;
        let obj_dim = player.perception.obj_dim;
        let wm_cfg = settings::world_model_config(config, space, obj_dim);
        wm_cfg.validate().context("invalid world-model settings")?;
        let agent_cfg = settings::agent_config(config, wm_cfg.feature_dim(), space);
        let replay_cfg = settings::replay_config(config, obj_dim);
        super::memory::check(
            &replay_cfg,
            &wm_cfg,
            &agent_cfg,
            &config.train,
            super::memory::available_bytes(),
        )?;
        let t = &config.train;

        let restored = match &opts.resume {
            Some(resume) => resume_from(resume, resolved_toml, &opts.device, replay_cfg)?,
            None => fresh(config, resolved_toml, opts, &wm_cfg, agent_cfg, replay_cfg)?,
        };
        let resumed_at = opts.resume.as_ref().map(|_| restored.meta.env_steps);
        let dropped = match resumed_at {
            Some(step) => run_dir::truncate_metrics(&restored.run_path, step)?,
            None => 0,
        };
        let mut rd = if opts.resume.is_some() {
            RunDir::open(&restored.run_path)?
        } else {
            RunDir::create(&restored.run_path, resolved_toml)?
        };
        // A resumed run keeps the model its checkpoint holds (a visual-only checkpoint from
        // before `world_model.backbone` is spatial-temporal, whatever the config now resolves).
        let wm_cfg = restored.wm.config().clone();
        rd.log(&format!(
            "{} {}: env {}; objects: {}; world model {:?}, {:?} backbone (feature dim {}); device {}",
            if opts.resume.is_some() {
                "resume"
            } else {
                "start"
            },
            restored.run_path.display(),
            env.describe(),
            player.perception.describe(),
            wm_cfg.modules,
            wm_cfg.backbone,
            wm_cfg.feature_dim(),
            opts.device_name
        ));
        if let Some(step) = resumed_at {
            if dropped > 0 {
                rd.log(&format!(
                    "resume at step {step}: {dropped} lines of metrics.jsonl after it (written after its checkpoint) dropped; they are written again"
                ));
            }
            rewrite_run_config(&mut rd, config, resolved_toml)?;
        }

        let Restored {
            wm,
            wm_optim,
            agent,
            replay,
            chunks,
            meta,
            run_path,
            session,
            from,
        } = restored;
        let rng = meta.rng.clone();
        let saved_at = from.as_ref().map(|_| meta.env_steps);
        let ep = open_episode(
            session,
            env.as_mut(),
            &mut player,
            (t.seed, meta.env_steps),
            &opts.device,
            &mut rd,
        )?;
        let bar = opts.progress_bar.then(|| {
            let b = indicatif::ProgressBar::new(t.total_steps);
            b.set_style(progress_style(warm_at(t)));
            b.set_position(meta.env_steps);
            b
        });
        let timers = Timers::new(meta.env_steps);
        Ok(Self {
            config,
            opts,
            bar,
            timers,
            last_ac: None,
            ep,
            last_ckpt: from,
            saved_at,
            rng,
            rd,
            meta,
            chunks,
            replay,
            agent,
            wm_optim,
            wm: Some(wm),
            run_path,
            player,
            space,
            env,
        })
    }

    /// Perceives the current frame, chooses the action (NOOP on an episode's first step,
    /// random before warm-up and with probability `epsilon`, else the actor's), steps the
    /// environment and stores the step; at the episode's end logs it and starts the next.
    /// Returns whether the replay was warm, that is, whether this step owes train steps.
    pub(super) fn act_and_store(&mut self) -> anyhow::Result<bool> {
        let t = &self.config.train;
        let t0 = Instant::now();
        let warm = self.replay.len() as u64 >= warm_at(t);
        let wm_v = self.wm.as_ref().expect(HELD).valid();
        let space = self.space;
        let (perceived, action) = self.player.act(
            &self.ep.frame,
            &wm_v,
            &self.agent,
            &self.opts.device,
            &mut self.rng,
            |rng| {
                if !warm || rng.random::<f64>() < t.epsilon {
                    Choice::Given(space.random_code(rng))
                } else {
                    Choice::Policy { greedy: false }
                }
            },
        )?;
        let step = self.env.step(&self.space.action(action))?;
        for note in self.env.take_notes() {
            self.rd
                .log(&format!("env at step {}: {note}", self.meta.env_steps + 1));
        }
        self.replay.push(Transition {
            frame: &perceived.frame,
            objects: &perceived.objects,
            presence: &perceived.presence,
            action: action as u32,
            reward: step.reward,
            terminated: step.terminated,
            life_lost: step.life_lost,
            first: self.ep.first,
        })?;
        self.timers.act += t0.elapsed().as_secs_f64();
        self.meta.env_steps += 1;
        let ep = &mut self.ep;
        ep.ret += f64::from(step.reward);
        ep.len += 1;
        ep.first = false;
        ep.frame = step.observation.frame;
        let capped = ep.len >= t.max_episode_steps;
        if step.terminated || step.truncated || capped {
            self.end_episode()?;
        }
        Ok(warm)
    }

    /// Records the episode that just ended (metrics, the recent returns, the log) and starts a
    /// new one.
    fn end_episode(&mut self) -> anyhow::Result<()> {
        let (meta, ep) = (&mut self.meta, &mut self.ep);
        meta.episodes += 1;
        self.rd.metrics(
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
        // Every step so far took a random action: the episode measures the random baseline.
        if meta.env_steps <= warm_at(&self.config.train) {
            ep.random_returns.push(ep.ret);
        }
        self.rd.log(&format!(
            "step {}: episode {} return {} length {}",
            meta.env_steps, meta.episodes, ep.ret, ep.len
        ));
        ep.frame = self.env.reset(None)?.frame;
        self.player.begin_episode();
        (ep.ret, ep.len, ep.first) = (0.0, 0, true);
        Ok(())
    }

    /// Takes the train steps the train ratio owes after an env step (`warm`: the step counts
    /// towards the ratio), each followed by its `train` metrics line where one is due. The
    /// error names a non-finite value and the last good checkpoint.
    pub(super) fn train_due(&mut self, warm: bool) -> anyhow::Result<()> {
        let config = self.config;
        let t = &config.train;
        let owed = owed_train_steps(&mut self.meta.train_debt, warm, t.train_ratio);
        for taken in 0..owed {
            // A stop asked for inside a burst (a large train ratio) is seen at the next train
            // step; the steps not taken stay owed, so the resumed run takes them.
            if stop_requested(self.opts) {
                self.meta.train_debt += (owed - taken) as f64;
                break;
            }
            let inject_nan = self.opts.inject_nan_at == Some(self.meta.train_steps);
            let (wm, report) = train_step(
                self.wm.take().expect(HELD),
                &mut self.wm_optim,
                &mut self.agent,
                &self.replay,
                &mut self.rng,
                t,
                &mut self.meta,
                inject_nan,
                &self.opts.device,
            );
            self.wm = Some(wm);
            let report = match report {
                Ok(r) => r,
                Err(StepFailure::NonFinite(name)) => {
                    bail!(non_finite(name, self.meta.env_steps, &self.last_ckpt))
                }
                Err(StepFailure::Replay(e)) => return Err(e),
            };
            let stats = report.world_model;
            self.ep.probes.extend(stats.reward_probe);
            if let Some(ac) = report.actor_critic {
                self.last_ac = Some(ac);
            }
            self.timers.add_train_step(report.seconds);
            if train_log_due(
                self.meta.train_steps,
                config.logging.log_every,
                t.imagine_every,
            ) {
                self.log_train(&stats);
            }
        }
        Ok(())
    }

    /// Writes a `train` metrics line; the reward probes and the part timers start again.
    fn log_train(&mut self, stats: &WorldModelStats) {
        // Pooled over the train steps since the last log line: one batch holds few reward
        // events.
        let probe = RewardProbe::pool(&self.ep.probes);
        self.ep.probes.clear();
        if let Some(p) = probe {
            self.ep.event_error = Some(p.event_error);
        }
        self.rd.log(&format!(
            "step {}: {}",
            self.meta.env_steps,
            learning_summary(&self.ep, self.random_baseline())
        ));
        let elapsed = self.timers.started.elapsed().as_secs_f64().max(1e-9);
        let values = train_metrics(
            stats,
            probe,
            self.last_ac.as_ref(),
            &self.meta,
            &self.timers,
            elapsed,
        );
        (self.timers.parts, self.timers.part_steps) = ([0.0; 3], 0);
        self.rd.metrics(self.meta.env_steps, "train", &values);
    }

    /// Checkpoints every `checkpoint_every` env steps. A failure is a warning: training is in
    /// memory and the previous checkpoint intact, so a full disk is no reason to lose the steps
    /// since; the next interval tries again (the final checkpoint's failure does stop the run).
    pub(super) fn checkpoint_if_due(&mut self) {
        let t = &self.config.train;
        if !self.meta.env_steps.is_multiple_of(t.checkpoint_every) {
            return;
        }
        let session = self.snapshot();
        match self.write_checkpoint(&session) {
            Ok(p) => {
                self.last_ckpt = Some(p);
                self.saved_at = Some(self.meta.env_steps);
            }
            Err(e) => {
                let next = if self.meta.env_steps >= t.total_steps {
                    "the final one is tried next".to_string()
                } else {
                    format!(
                        "the next one is tried at step {}",
                        (self.meta.env_steps + t.checkpoint_every).min(t.total_steps)
                    )
                };
                let msg = format!(
                    "checkpoint at step {} failed; training goes on, {next}{}: {e:#}",
                    self.meta.env_steps,
                    self.last_ckpt
                        .as_ref()
                        .map(|p| format!(" (the last good one is {})", p.display()))
                        .unwrap_or_default()
                );
                self.rd.warn(&msg);
            }
        }
    }

    /// Moves the progress bar, or prints a progress line every `log_every` env steps.
    pub(super) fn report_progress(&mut self) {
        let total = self.config.train.total_steps;
        let steps = self.meta.env_steps;
        if !steps.is_multiple_of(self.config.logging.log_every.max(1)) && self.bar.is_none() {
            return;
        }
        let msg = progress_message(
            self.meta.episodes,
            &self.ep,
            self.random_baseline(),
            self.meta.train_steps,
        );
        match &self.bar {
            Some(b) => {
                b.set_position(steps);
                b.set_message(msg);
            }
            None => {
                let sps = (steps - self.timers.start_steps) as f64
                    / self.timers.started.elapsed().as_secs_f64().max(1e-9);
                println!("step {steps}/{total} ({sps:.1} steps/s)  {msg}");
            }
        }
    }

    /// Writes the final checkpoint (unless the last one is of this very step) and says how the
    /// run ended.
    pub(super) fn finish(mut self, interrupted: bool) -> anyhow::Result<TrainSummary> {
        if let Some(b) = &self.bar {
            b.finish_and_clear();
        }
        let final_ckpt = self.checkpoint_now().with_context(|| {
            format!(
                "the final checkpoint at step {} could not be written; {}",
                self.meta.env_steps,
                match &self.last_ckpt {
                    Some(p) => format!("the last good checkpoint is {}", p.display()),
                    None => "no checkpoint was written before it".into(),
                }
            )
        })?;
        self.rd.log(&format!(
            "{} at step {}; checkpoint {}",
            if interrupted {
                "interrupted"
            } else {
                "finished"
            },
            self.meta.env_steps,
            final_ckpt.display()
        ));
        Ok(TrainSummary {
            run_dir: self.run_path.clone(),
            env_steps: self.meta.env_steps,
            train_steps: self.meta.train_steps,
            episodes: self.meta.episodes,
            last_checkpoint: Some(final_ckpt),
            interrupted,
        })
    }

    /// Checkpoints what the run has (unless the last checkpoint is of this very step) after
    /// `e` stopped it, and returns `e` with where to resume.
    fn stop_after(mut self, e: anyhow::Error) -> anyhow::Error {
        if let Some(b) = &self.bar {
            b.finish_and_clear();
        }
        let step = self.meta.env_steps;
        let saved = self.checkpoint_now();
        let said = match saved {
            Ok(p) => format!(
                "stopped at step {step}; checkpoint {} holds every step stored so far (resume with `octorm train --resume {}`)",
                p.display(),
                self.run_path.display()
            ),
            Err(ce) => format!(
                "stopped at step {step}; its checkpoint could not be written ({ce:#}){}",
                match &self.last_ckpt {
                    Some(p) => format!(", the last good one is {}", p.display()),
                    None => String::new(),
                }
            ),
        };
        self.rd.log(&format!("{said}: {e:#}"));
        e.context(said)
    }

    /// A checkpoint of this very step: the last one where nothing has changed since, else a
    /// new one.
    fn checkpoint_now(&mut self) -> anyhow::Result<PathBuf> {
        match (&self.last_ckpt, self.saved_at) {
            (Some(p), Some(at)) if at == self.meta.env_steps => Ok(p.clone()),
            _ => {
                let session = self.snapshot();
                self.write_checkpoint(&session)
            }
        }
    }

    /// Brings the record's RNG and normaliser up to date and captures the session, for a
    /// checkpoint.
    fn snapshot(&mut self) -> Session {
        self.meta.rng = self.rng.clone();
        self.meta.normalizer = self.agent.normalizer.clone();
        capture(self.env.as_ref(), &self.player, &self.ep)
    }

    fn write_checkpoint(&mut self, session: &Session) -> anyhow::Result<PathBuf> {
        save_checkpoint(
            &self.rd,
            &self.meta,
            self.wm.as_ref().expect(HELD),
            &self.wm_optim,
            &self.agent,
            &self.replay,
            &mut self.chunks,
            session,
        )
    }
}

const HELD: &str = "the world model is back after every train step";

/// On resume: the run directory's `config.toml` rewritten with what this resume trains with
/// (the recorded config, `train.total_steps` as extended); a file that says something else was
/// edited by hand, and the edit is named, since a resume does not apply it.
fn rewrite_run_config(rd: &mut RunDir, config: &Config, recorded: &str) -> anyhow::Result<()> {
    let path = rd.path.join("config.toml");
    let mut used = crate::config::parse(&path.display().to_string(), recorded, &[])?;
    used.train.total_steps = config.train.total_steps;
    used.world_model.backbone = config.world_model.backbone;
    let on_disk = std::fs::read_to_string(&path)
        .map_err(|e| e.to_string())
        .and_then(|text| {
            crate::config::parse(&path.display().to_string(), &text, &[]).map_err(|e| e.to_string())
        });
    let edited = match on_disk {
        Ok(mut c) => {
            c.train.total_steps = used.train.total_steps;
            c.world_model.backbone = c.world_model.backbone.or(used.world_model.backbone);
            (c != used).then(|| "its settings differ from the run's recorded config".to_string())
        }
        Err(why) => Some(why),
    };
    if let Some(why) = edited {
        rd.warn(&format!(
            "{}: {why}; a resume trains with the recorded config (only --set train.total_steps applies), so the file is rewritten with it",
            path.display()
        ));
    }
    rd.rewrite_config(&resume::resolved_toml(&used))?;
    Ok(())
}

/// The state in the checkpoint `resume` resolves to, which must have been trained with
/// `resolved_toml`.
fn resume_from(
    resume: &Path,
    resolved_toml: &str,
    device: &Device,
    replay_cfg: ReplayConfig,
) -> anyhow::Result<Restored> {
    let device = device.clone().autodiff();
    let ckpt = checkpoint::resolve(resume)?;
    let m = checkpoint::load_meta(&ckpt)?;
    resume::check_trained_with(&ckpt, &m, resolved_toml)?;
    let mut wm = m.world_model.init(&device);
    checkpoint::load_weights(&mut wm, &ckpt.join(checkpoint::WORLD_MODEL_FILE))?;
    let mut wm_optim = WorldModelOptimizer::new(&m.world_model);
    wm_optim.set_optimizer(checkpoint::load_optimizer(
        wm_optim.optimizer().clone(),
        &ckpt.join("world_model_optim.bpk"),
    )?);
    let mut agent = Agent::new(m.agent.clone(), &device);
    checkpoint::load_weights(&mut agent.nets, &ckpt.join(checkpoint::AGENT_FILE))?;
    agent.optim.set_optimizer(checkpoint::load_optimizer(
        agent.optim.optimizer().clone(),
        &ckpt.join("agent_optim.bpk"),
    )?);
    agent.normalizer = m.normalizer.clone();
    let (replay, chunks) = checkpoint::load_replay(&ckpt, replay_cfg)
        .with_context(|| format!("cannot load the replay of {}", ckpt.display()))?;
    let session = checkpoint::load_session(&ckpt)?;
    Ok(Restored {
        wm,
        wm_optim,
        agent,
        replay,
        chunks,
        meta: m,
        run_path: resume_run_dir(resume, &ckpt),
        session,
        from: Some(ckpt),
    })
}

/// A new run's state, in `opts.run_dir` or a new directory under `logging.run_root`.
fn fresh(
    config: &Config,
    resolved_toml: &str,
    opts: &TrainOptions,
    wm_cfg: &WorldModelConfig,
    agent_cfg: AgentConfig,
    replay_cfg: ReplayConfig,
) -> anyhow::Result<Restored> {
    let device = opts.device.clone().autodiff();
    let t = &config.train;
    let run_path = match &opts.run_dir {
        Some(dir) => dir.clone(),
        None => run_dir::claim_new(
            &config.logging.run_root,
            &format!("{}-s{}-{}", opts.name, t.seed, run_dir::timestamp()),
        )?,
    };
    // Seeded, so a run is reproducible from its config (a domain apart from the steps').
    opts.device.seed(session::device_seed(t.seed, u64::MAX));
    let wm = wm_cfg.init(&device);
    let wm_optim = WorldModelOptimizer::new(wm_cfg);
    let agent = Agent::new(agent_cfg.clone(), &device);
    let replay = ReplayBuffer::new(replay_cfg);
    let chunks = ChunkStore::new(run_path.join("replay"), None);
    let meta = Meta::fresh(
        resolved_toml.to_string(),
        wm_cfg.clone(),
        agent_cfg,
        agent.normalizer.clone(),
        ChaCha8Rng::seed_from_u64(t.seed),
    );
    Ok(Restored {
        wm,
        wm_optim,
        agent,
        replay,
        chunks,
        meta,
        run_path,
        session: None,
        from: None,
    })
}

/// The train steps owed after an env step: a warm step adds `train_ratio` to the debt, and
/// every whole step of it is paid. The fraction carries over (and into checkpoints), so the
/// ratio holds over the run, not per step.
fn owed_train_steps(debt: &mut f64, warm: bool, train_ratio: f64) -> u64 {
    if warm {
        *debt += train_ratio;
    }
    let mut owed = 0;
    while *debt >= 1.0 {
        *debt -= 1.0;
        owed += 1;
    }
    owed
}

/// Whether train step `train_steps` (counted after it) writes a metrics line: the first once
/// the actor-critic has updated, then every `log_every`.
fn train_log_due(train_steps: u64, log_every: u64, imagine_every: usize) -> bool {
    let first = train_steps == imagine_every.max(1) as u64;
    train_steps.is_multiple_of(log_every.max(1)) || first
}

/// The values of a `train` metrics line: the last train step's world-model losses and gradient
/// norm, the reward probe pooled since the last line, the actor-critic's latest stats, the
/// counts, the throughput over `elapsed` seconds and the mean seconds per part since the last
/// line.
fn train_metrics(
    stats: &WorldModelStats,
    probe: Option<RewardProbe>,
    actor_critic: Option<&AgentStats>,
    meta: &Meta,
    timers: &Timers,
    elapsed: f64,
) -> Vec<(&'static str, f64)> {
    let mut values: Vec<(&str, f64)> = stats
        .losses
        .iter()
        .map(|(n, v)| (*n, f64::from(*v)))
        .collect();
    values.push(("world_model/grad_norm", f64::from(stats.grad_norm)));
    if let Some(p) = probe {
        values.extend(p.to_scalars().iter().map(|(n, v)| (*n, f64::from(*v))));
    }
    if let Some(ac) = actor_critic {
        values.extend(ac.values.iter().map(|(n, v)| (*n, f64::from(*v))));
    }
    values.push(("train/imaginations", meta.imaginations as f64));
    values.push(("train/actor_critic_steps", meta.actor_critic_steps as f64));
    values.push((
        "env/steps_per_second",
        (meta.env_steps - timers.start_steps) as f64 / elapsed,
    ));
    values.push(("train/steps_per_second", meta.train_steps as f64 / elapsed));
    values.push((
        "train/seconds_per_train_step",
        timers.train / meta.train_steps as f64,
    ));
    for (name, secs) in [
        "train/seconds_world_model",
        "train/seconds_imagination",
        "train/seconds_actor_critic",
    ]
    .into_iter()
    .zip(timers.parts)
    {
        values.push((name, secs / timers.part_steps as f64));
    }
    values.push((
        "env/seconds_per_env_step",
        timers.act / (meta.env_steps - timers.start_steps).max(1) as f64,
    ));
    values
}

/// The replay size from which env steps owe train steps: the warm-up, and at least one
/// sequence to sample.
fn warm_at(t: &crate::config::TrainSection) -> u64 {
    t.warmup_steps.max(t.batch_length as u64)
}

/// The progress bar: the rate to one decimal, and no estimate of the time left during the
/// warm-up, whose env steps (no train steps yet) run many times faster than the rest.
fn progress_style(warm_at: u64) -> indicatif::ProgressStyle {
    indicatif::ProgressStyle::with_template("{bar:30} {pos}/{len} env steps  {rate}  {eta}  {msg}")
        .expect("valid template")
        .with_key(
            "rate",
            |state: &indicatif::ProgressState, w: &mut dyn std::fmt::Write| {
                let _ = write!(w, "{:.1} steps/s", state.per_sec());
            },
        )
        .with_key(
            "eta",
            move |state: &indicatif::ProgressState, w: &mut dyn std::fmt::Write| {
                let _ = if state.pos() < warm_at {
                    write!(w, "warming up")
                } else {
                    write!(w, "eta {:#}", indicatif::HumanDuration(state.eta()))
                };
            },
        )
}

/// Where a run's random baseline comes from.
#[derive(Debug, Clone, Copy, PartialEq)]
enum Baseline {
    /// `train.random_baseline`.
    Given(f64),
    /// The mean over this many warm-up episodes.
    Measured(f64, usize),
    /// The Atari 100k table's random score.
    Table(f64),
}

impl std::fmt::Display for Baseline {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        match *self {
            Baseline::Given(b) => write!(f, "random {b:.2} (given)"),
            Baseline::Measured(b, 1) => write!(f, "random {b:.2} (1 warm-up episode)"),
            Baseline::Measured(b, n) => write!(f, "random {b:.2} ({n} warm-up episodes)"),
            Baseline::Table(b) => write!(f, "random {b:.2} (Atari 100k table)"),
        }
    }
}

/// The random baseline: given, else measured over the warm-up's episodes, else the table's.
fn baseline(config: &Config, random_returns: &[f64]) -> Option<Baseline> {
    if let Some(b) = config.train.random_baseline {
        return Some(Baseline::Given(b));
    }
    if !random_returns.is_empty() {
        let n = random_returns.len();
        return Some(Baseline::Measured(
            random_returns.iter().sum::<f64>() / n as f64,
            n,
        ));
    }
    (config.env.kind == crate::config::EnvKind::Atari)
        .then(|| crate::env::games::reference_scores(&config.env.game))
        .flatten()
        .map(|(random, _)| Baseline::Table(random))
}

impl Trainer<'_> {
    fn random_baseline(&self) -> Option<Baseline> {
        baseline(self.config, &self.ep.random_returns)
    }
}

/// The recent returns against the random baseline, and the reward head's event error: what
/// says within the first half hour whether a run learns.
fn learning_summary(ep: &Episode, baseline: Option<Baseline>) -> String {
    let mut s = if ep.recent.is_empty() {
        "no episode finished yet".to_string()
    } else {
        let mean = ep.recent.iter().sum::<f64>() / ep.recent.len() as f64;
        format!("mean return (last {}) {mean:.2}", ep.recent.len())
    };
    if let Some(b) = baseline {
        s.push_str(&format!(" vs {b}"));
    }
    if let Some(e) = ep.event_error {
        s.push_str(&format!("  reward event error {e:.3}"));
    }
    s
}

/// The progress line's message: episodes, the recent returns against the random baseline, the
/// reward head's event error, train steps.
fn progress_message(
    episodes: u64,
    ep: &Episode,
    baseline: Option<Baseline>,
    train_steps: u64,
) -> String {
    format!(
        "episodes {episodes}  {}  train steps {train_steps}",
        learning_summary(ep, baseline)
    )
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
fn capture(env: &dyn Env, player: &Player, ep: &Episode) -> Session {
    let env_state = match env.save_state() {
        Ok(Some(bytes)) => Ok(bytes),
        Ok(None) => Err(format!(
            "the environment cannot save its state ({})",
            env.describe()
        )),
        Err(e) => Err(format!("the environment could not save its state: {e}")),
    };
    Session::capture(
        env_state,
        player.perception.save_state(),
        ep,
        &player.history,
    )
}

/// The episode a run starts with: the saved one where the session can continue it, else a new
/// one, seeded by the step count so a resumed run does not replay its first episode.
fn open_episode(
    saved: Option<Session>,
    env: &mut dyn Env,
    player: &mut Player,
    (seed, step): (u64, u64),
    device: &Device,
    rd: &mut RunDir,
) -> anyhow::Result<Episode> {
    let (mut recent, mut probes, mut random_returns) = (VecDeque::new(), Vec::new(), Vec::new());
    if let Some(s) = saved {
        let mode = player.history.mode;
        match continue_session(&s, env, &mut player.perception, mode, device) {
            Ok((ep, history)) => {
                player.history.history = history.into();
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
                random_returns = s.random_returns;
            }
        }
    }
    let frame = env.reset(Some(seed.wrapping_add(step)))?.frame;
    // The history is empty here: a new player's, or one whose session did not continue.
    player.perception.reset();
    Ok(Episode {
        frame,
        ret: 0.0,
        len: 0,
        first: true,
        recent,
        probes,
        random_returns,
        event_error: None,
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

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_train_ratio_owes_floor_of_its_share_of_the_warm_steps() {
        for (ratio, steps, owed) in [(0.25, 10, 2), (0.5, 7, 3), (1.0, 5, 5), (1.5, 5, 7)] {
            let mut debt = 0.0;
            let mut paid = Vec::new();
            for _ in 0..steps {
                paid.push(owed_train_steps(&mut debt, true, ratio));
            }
            assert_eq!(paid.iter().sum::<u64>(), owed, "ratio {ratio}: {paid:?}");
            // Whole steps are paid as soon as they are owed; only the fraction carries.
            assert_eq!(debt, (ratio * steps as f64).fract(), "ratio {ratio}");
        }
        // One train step every fourth env step, not four on the last.
        let mut debt = 0.0;
        let paid: Vec<u64> = (0..8)
            .map(|_| owed_train_steps(&mut debt, true, 0.25))
            .collect();
        assert_eq!(paid, [0, 0, 0, 1, 0, 0, 0, 1]);
    }

    #[test]
    fn steps_before_warm_up_owe_nothing_and_a_resumed_debt_carries() {
        let mut debt = 0.75;
        assert_eq!(owed_train_steps(&mut debt, false, 0.5), 0);
        assert_eq!(debt, 0.75);
        assert_eq!(owed_train_steps(&mut debt, true, 0.5), 1);
        assert_eq!(debt, 0.25);
    }

    #[test]
    fn a_train_line_is_due_on_the_first_actor_critic_update_then_every_log_every() {
        let due: Vec<u64> = (1..=25).filter(|&s| train_log_due(s, 10, 4)).collect();
        assert_eq!(due, [4, 10, 20]);
        // 0 means every step (as 1), and imagine_every 0 is 1.
        assert!((1..=3).all(|s| train_log_due(s, 0, 0)));
    }

    fn meta(env_steps: u64, train_steps: u64) -> Meta {
        let config = Config::default();
        let space = ActionSpace::Discrete(3);
        let wm_cfg = settings::world_model_config(&config, space, 4);
        let agent_cfg = settings::agent_config(&config, wm_cfg.feature_dim(), space);
        let normalizer = crate::agent::returns::ReturnNormalizer::new(
            0.99,
            0.05,
            0.95,
            crate::agent::returns::NormStart::Zero,
            crate::agent::returns::ReturnPercentile::KthValue,
        );
        let mut m = Meta::fresh(
            String::new(),
            wm_cfg,
            agent_cfg,
            normalizer,
            ChaCha8Rng::seed_from_u64(0),
        );
        m.env_steps = env_steps;
        m.train_steps = train_steps;
        m.imaginations = 5;
        m.actor_critic_steps = 20;
        m
    }

    #[test]
    fn a_train_line_holds_losses_probe_actor_critic_counts_and_timings() {
        let stats = WorldModelStats {
            losses: vec![("world_model/loss", 1.5), ("world_model/kl", 0.25)],
            grad_norm: 2.0,
            reward_probe: None,
        };
        let probe = RewardProbe {
            events: 3,
            event_error: 0.5,
            sign_accuracy: 1.0,
            quiet_magnitude: 0.125,
        };
        let ac = AgentStats {
            values: vec![("actor/entropy", 0.75)],
        };
        let timers = Timers {
            started: Instant::now(),
            start_steps: 100,
            act: 30.0,
            train: 60.0,
            parts: [4.0, 2.0, 1.0],
            part_steps: 2,
        };
        // 300 env steps and 20 train steps in 10 seconds, since step 100.
        let values = train_metrics(
            &stats,
            Some(probe),
            Some(&ac),
            &meta(400, 20),
            &timers,
            10.0,
        );
        let expected: Vec<(&str, f64)> = vec![
            ("world_model/loss", 1.5),
            ("world_model/kl", 0.25),
            ("world_model/grad_norm", 2.0),
            ("world_model/reward_events", 3.0),
            ("world_model/reward_event_error", 0.5),
            ("world_model/reward_event_sign_accuracy", 1.0),
            ("world_model/reward_quiet_magnitude", 0.125),
            ("actor/entropy", 0.75),
            ("train/imaginations", 5.0),
            ("train/actor_critic_steps", 20.0),
            ("env/steps_per_second", 30.0),
            ("train/steps_per_second", 2.0),
            ("train/seconds_per_train_step", 3.0),
            ("train/seconds_world_model", 2.0),
            ("train/seconds_imagination", 1.0),
            ("train/seconds_actor_critic", 0.5),
            ("env/seconds_per_env_step", 0.1),
        ];
        assert_eq!(values, expected);

        // Without a probe or an actor-critic update yet, and before any env step here.
        let values = train_metrics(&stats, None, None, &meta(100, 20), &timers, 10.0);
        let names: Vec<&str> = values.iter().map(|(n, _)| *n).collect();
        assert!(!names.contains(&"actor/entropy"));
        assert!(!names.contains(&"world_model/reward_events"));
        assert_eq!(values.len(), expected.len() - 5);
        let get = |n: &str| values.iter().find(|(k, _)| *k == n).unwrap().1;
        assert_eq!(get("env/steps_per_second"), 0.0);
        assert_eq!(get("env/seconds_per_env_step"), 30.0);
    }

    #[test]
    fn the_progress_message_means_the_recent_returns_against_the_random_baseline() {
        let ep = |recent: &[f64], random: &[f64], event_error| Episode {
            frame: crate::env::Frame {
                width: 1,
                height: 1,
                data: vec![0; 3],
            },
            ret: 0.0,
            len: 0,
            first: true,
            recent: recent.iter().copied().collect(),
            probes: Vec::new(),
            random_returns: random.to_vec(),
            event_error,
        };
        let mut config = Config::default();
        config.env.kind = crate::config::EnvKind::Catch;
        let early = ep(&[], &[], None);
        assert_eq!(
            progress_message(0, &early, baseline(&config, &early.random_returns), 0),
            "episodes 0  no episode finished yet  train steps 0"
        );
        let warm = ep(&[1.0, 2.0, 4.5], &[-1.0, 0.0], Some(1.25));
        assert_eq!(
            progress_message(3, &warm, baseline(&config, &warm.random_returns), 12),
            "episodes 3  mean return (last 3) 2.50 vs random -0.50 (2 warm-up episodes)  reward event error 1.250  train steps 12"
        );
        config.train.random_baseline = Some(0.3);
        assert_eq!(
            learning_summary(&warm, baseline(&config, &warm.random_returns)),
            "mean return (last 3) 2.50 vs random 0.30 (given)  reward event error 1.250"
        );
        // An Atari game whose warm-up ended no episode: the table's random score.
        config.train.random_baseline = None;
        config.env.kind = crate::config::EnvKind::Atari;
        config.env.game = "boxing".into();
        let (random, _) = crate::env::games::reference_scores("boxing").unwrap();
        assert_eq!(baseline(&config, &[]), Some(Baseline::Table(random)));
    }
}
