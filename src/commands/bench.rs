//! `octorm bench`: timings in the shape of the paper's runtime table.

use crate::cli::{ExtractorBenchArgs, TrainStepBenchArgs, WorldModelBenchArgs};
use crate::model::bench::{BenchOptions, BenchParts, run};
use anyhow::Context;
use std::process::ExitCode;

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
    crate::train::bench::run(
        &args.cases,
        &device,
        args.warmup,
        args.reps,
        args.policy_only,
        &mut std::io::stdout().lock(),
    )?;
    Ok(ExitCode::SUCCESS)
}

/// Collects `warmup + frames` random-policy frames first, so only `extract` is timed; the
/// extractor runs them as one episode (reset once, as at an episode start).
pub fn extractor(args: ExtractorBenchArgs) -> anyhow::Result<ExitCode> {
    use crate::env;
    use rand::SeedableRng;
    let loaded = crate::config::load(&args.config.config, &args.config.overrides)?;
    let cfg = &loaded.config;
    let mut extractor = crate::objects::build(&cfg.objects)
        .context("cannot build the object extractor")?
        .context("objects.extractor is \"none\": there is nothing to time")?;
    let mut env = env::make(&cfg.env).context("cannot build the environment")?;
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(args.seed);
    let mut frames = vec![env.reset(Some(args.seed))?.frame];
    while frames.len() < args.warmup + args.frames {
        let action = env.action_space().random(&mut rng);
        let step = env.step(&action)?;
        frames.push(step.observation.frame);
        if step.terminated || step.truncated {
            frames.push(env.reset(None)?.frame);
        }
    }
    println!("config: {}", loaded.source_name);
    println!("extractor: {}", extractor.describe());
    extractor.reset();
    for f in &frames[..args.warmup] {
        extractor.extract(f)?;
    }
    extractor.take_timings();
    let mut per_frame = Vec::with_capacity(args.frames);
    for f in &frames[args.warmup..args.warmup + args.frames] {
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
        "{} timed frames after {} warm-up frames: {mean:.2} ms/frame mean, {median:.2} ms median",
        args.frames, args.warmup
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
