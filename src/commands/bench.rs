//! `octorm bench`: timings in the shape of the paper's runtime table.

use super::ConfigArgs;
use crate::bench::world_model::{BenchOptions, BenchParts, run};
use crate::device::DeviceChoice;
use anyhow::Context;
use clap::{Args, Subcommand};
use std::process::ExitCode;

/// A count that must be at least 1: a median of nothing would be reported as a figure.
fn at_least_one() -> clap::builder::RangedU64ValueParser<usize> {
    clap::builder::RangedU64ValueParser::<usize>::new().range(1..)
}

#[derive(Debug, Subcommand)]
pub enum BenchCommand {
    /// A world-model gradient step and a 512 x 16 imagination (context 4), in ms per part.
    WorldModel(WorldModelBenchArgs),
    /// Per-frame latency of the configured object extractor on random-policy frames, in total
    /// and per model graph (Cutie, SAM2).
    Extractor(ExtractorBenchArgs),
    /// The amortised train step as training runs it (world-model update, imagination and
    /// actor-critic updates per train.imagine_every), per part, and the policy's sample step.
    TrainStep(TrainStepBenchArgs),
}

#[derive(Debug, Args)]
pub struct WorldModelBenchArgs {
    /// Cases: small, paper-both-k2, paper-both-k3, paper-visual, paper-objects-k2,
    /// target-both-k2, or all.
    #[arg(default_value = "small")]
    pub cases: Vec<String>,
    /// Timed repetitions per part (the median is reported; at least 1).
    #[arg(long, default_value_t = 3, value_parser = at_least_one())]
    pub reps: usize,
    /// Untimed repetitions first.
    #[arg(long, default_value_t = 1)]
    pub warmup: usize,
    /// Which parts: all, train or imagine.
    #[arg(long, default_value = "all", value_parser = ["all", "train", "imagine"])]
    pub parts: String,
    /// Device: auto, flex, cuda, cuda:N, wgpu, wgpu:gpu or wgpu:cpu (see `octorm devices`).
    #[arg(long, default_value = "auto")]
    pub device: DeviceChoice,
}

#[derive(Debug, Args)]
pub struct ExtractorBenchArgs {
    #[command(flatten)]
    pub config: ConfigArgs,
    /// Timed frames (one episode's worth of steady state after the warm-up; at least 1; with
    /// `--frames DIR`, at most what the folder holds after the warm-up).
    #[arg(long, default_value_t = 60, value_parser = at_least_one())]
    pub timed: usize,
    /// Untimed frames first (working memory fills in 5 x 4 = 20 frames for Cutie).
    #[arg(long, default_value_t = 20)]
    pub warmup: usize,
    #[command(flatten)]
    pub folder: super::extract::FramesArgs,
    /// Seed for the environment and the random actions.
    #[arg(long, default_value_t = 0)]
    pub seed: u64,
}

#[derive(Debug, Args)]
pub struct TrainStepBenchArgs {
    /// Cases: cpu-both-k2, cpu-visual, cpu-objects-k2, paper-both-k2, atari-cpu-boxing, small, or all (every case
    /// but small).
    #[arg(default_value = "cpu-both-k2")]
    pub cases: Vec<String>,
    /// Timed schedule cycles (imagine_every train steps each; the median is reported; at least
    /// 1).
    #[arg(long, default_value_t = 2, value_parser = at_least_one())]
    pub reps: usize,
    /// Untimed cycles first.
    #[arg(long, default_value_t = 1)]
    pub warmup: usize,
    /// Time only the policy sample steps (on the untrained model: the same work), skipping the
    /// train step's minutes.
    #[arg(long)]
    pub policy_only: bool,
    /// Device: auto, flex, cuda, cuda:N, wgpu, wgpu:gpu or wgpu:cpu (see `octorm devices`).
    #[arg(long, default_value = "auto")]
    pub device: DeviceChoice,
}

pub fn world_model(args: WorldModelBenchArgs) -> anyhow::Result<ExitCode> {
    let device = args
        .device
        .open()
        .with_context(|| format!("cannot open device `{}`", args.device))?;
    println!("device: {}", args.device.concrete());
    let opts = BenchOptions {
        cases: args.cases,
        reps: args.reps,
        warmup: args.warmup,
        parts: match args.parts.as_str() {
            "train" => BenchParts::Train,
            "imagine" => BenchParts::Imagine,
            _ => BenchParts::All,
        },
        device,
    };
    run(&opts, &mut std::io::stdout().lock())?;
    Ok(ExitCode::SUCCESS)
}

/// Times the amortised train step of each case on a replay of random steps.
pub fn train_step(args: TrainStepBenchArgs) -> anyhow::Result<ExitCode> {
    let device = args
        .device
        .open()
        .with_context(|| format!("cannot open device `{}`", args.device))?;
    println!("device: {}", args.device.concrete());
    crate::bench::train_step::run(
        &args.cases,
        &device,
        args.warmup,
        args.reps,
        args.policy_only,
        &mut std::io::stdout().lock(),
    )?;
    Ok(ExitCode::SUCCESS)
}

/// Collects `warmup + timed` frames first (random-policy frames, run as one episode: reset
/// once, as at an episode start; or a `--frames` folder, reset at its episode starts), so only
/// `extract` is timed.
pub fn extractor(args: ExtractorBenchArgs) -> anyhow::Result<ExitCode> {
    let loaded = crate::config::load(&args.config.config, &args.config.overrides)?;
    let cfg = &loaded.config;
    let folder = args.folder.open()?;
    let mut extractor = crate::objects::build(&cfg.objects)
        .context("cannot build the object extractor")?
        .context("objects.extractor is \"none\": there is nothing to time")?;
    let frames = match folder {
        Some(folder) => folder_frames(folder, args.warmup + args.timed)?,
        None => played_frames(&cfg.env, args.seed, args.warmup + args.timed)?,
    };
    if frames.len() <= args.warmup {
        anyhow::bail!(
            "the --frames folder holds {} frames, none left to time after --warmup {}",
            frames.len(),
            args.warmup
        );
    }
    let timed = frames.len() - args.warmup;
    println!("config: {}", loaded.source_name);
    println!("extractor: {}", extractor.describe());
    for (f, starts) in &frames[..args.warmup] {
        if *starts {
            extractor.reset();
        }
        extractor.extract(f)?;
    }
    extractor.take_timings();
    let mut per_frame = Vec::with_capacity(timed);
    for (f, starts) in &frames[args.warmup..] {
        if *starts {
            extractor.reset();
        }
        let t = std::time::Instant::now();
        std::hint::black_box(extractor.extract(f)?);
        per_frame.push(t.elapsed().as_secs_f64() * 1e3);
    }
    let n = per_frame.len().max(1) as f64;
    let mean = per_frame.iter().sum::<f64>() / n;
    let mut sorted = per_frame.clone();
    sorted.sort_by(f64::total_cmp);
    let median = sorted.get(sorted.len() / 2).copied().unwrap_or(0.0);
    println!(
        "{timed} timed frames after {} warm-up frames: {mean:.2} ms/frame mean, {median:.2} ms median",
        args.warmup
    );
    for (graph, busy, calls) in extractor.take_timings() {
        println!(
            "  {graph:<18} {:8.2} ms/frame ({calls} calls, {:.2} ms/call)",
            busy.as_secs_f64() * 1e3 / n,
            busy.as_secs_f64() * 1e3 / (calls.max(1) as f64)
        );
    }
    Ok(ExitCode::SUCCESS)
}

/// `n` random-policy frames of `env`, the first marked as an episode start (the rest run on as
/// one episode, as the bench always has: steady state, not resets, is what it times).
fn played_frames(
    env_cfg: &crate::config::EnvSection,
    seed: u64,
    n: usize,
) -> anyhow::Result<Vec<(crate::env::Frame, bool)>> {
    use rand::SeedableRng;
    let mut env = crate::env::make(env_cfg).context("cannot build the environment")?;
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(seed);
    let mut frames = vec![(env.reset(Some(seed))?.frame, true)];
    while frames.len() < n {
        let action = env.action_space().random(&mut rng);
        let step = env.step(&action)?;
        frames.push((step.observation.frame, false));
        if step.terminated || step.truncated {
            frames.push((env.reset(None)?.frame, false));
        }
    }
    Ok(frames)
}

/// The first `n` frames of a `--frames` folder, with its episode starts.
fn folder_frames(
    folder: crate::objects::extract::FrameFolder,
    n: usize,
) -> anyhow::Result<Vec<(crate::env::Frame, bool)>> {
    let mut source = crate::objects::extract::FrameSource::folder(folder);
    let mut frames = Vec::new();
    while frames.len() < n {
        match source.next_frame()? {
            Some(f) => frames.push(f),
            None => break,
        }
    }
    Ok(frames)
}
