//! `octorm env`: build the configured environment, run random actions, report what it is,
//! how fast it runs and a digest of everything it showed.

use crate::cli::EnvArgs;
use crate::config;
use crate::env::{self, ActionSpace, AreaResize, Frame};
use crate::video::GifWriter;
use anyhow::Context;
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;
use sha2::{Digest, Sha256};
use std::process::ExitCode;
use std::time::{Duration, Instant};

pub fn run(args: EnvArgs) -> anyhow::Result<ExitCode> {
    let loaded = config::load(&args.config.config, &args.config.overrides)?;
    let cfg = &loaded.config.env;
    let mut env = env::make(cfg).context("cannot build the environment")?;
    let (w, h) = env.frame_size();
    let side = cfg.image_size as usize;
    let mut resize = AreaResize::new((w, h), (side, side));
    println!("config: {}", loaded.source_name);
    println!("env: {}", env.describe());
    println!("frame: {h}x{w} (HxW) RGB; visual input {side}x{side} RGB (area filter)");
    let space = env.action_space();
    let names = env.action_names();
    match space {
        ActionSpace::Discrete(n) => println!("actions: Discrete({n}): {}", names.join(" ")),
        ActionSpace::MultiBinary(n) => println!("actions: MultiBinary({n}): {}", names.join(" ")),
    }

    let mut gif = args
        .gif
        .as_deref()
        .map(|p| GifWriter::create(p, 67).with_context(|| format!("cannot create {}", p.display())))
        .transpose()?;
    // The actions get their own stream so changing the policy never changes the env's draws.
    let mut rng = ChaCha8Rng::seed_from_u64(args.seed ^ 0x9e37_79b9_7f4a_7c15);
    let mut digest_full = Sha256::new();
    let mut digest_small = Sha256::new();
    let mut small = Frame::new(side, side);
    let mut observed = 0u64;
    let mut record = |frame: &Frame, small: &Frame| -> anyhow::Result<()> {
        digest_full.update(&frame.data);
        digest_small.update(&small.data);
        observed += 1;
        if let Some(g) = gif.as_mut() {
            g.push(frame).context("cannot write the GIF")?;
        }
        Ok(())
    };

    // Only env steps and resizes are timed: hashing and GIF encoding are reporting overhead.
    let mut busy = Duration::ZERO;
    let t = Instant::now();
    let mut frame = env.reset(Some(args.seed))?.frame;
    resize.apply_into(&frame, &mut small);
    busy += t.elapsed();
    record(&frame, &small)?;

    let (mut episodes, mut ep_return, mut returns, mut lives_lost) = (0u64, 0f64, Vec::new(), 0u64);
    for _ in 0..args.steps {
        let action = space.random(&mut rng);
        let t = Instant::now();
        let step = env.step(&action)?;
        frame = step.observation.frame;
        resize.apply_into(&frame, &mut small);
        busy += t.elapsed();
        record(&frame, &small)?;
        ep_return += f64::from(step.reward);
        lives_lost += u64::from(step.life_lost);
        if step.terminated || step.truncated {
            episodes += 1;
            returns.push(ep_return);
            ep_return = 0.0;
            let t = Instant::now();
            frame = env.reset(None)?.frame;
            resize.apply_into(&frame, &mut small);
            busy += t.elapsed();
            record(&frame, &small)?;
        }
    }

    let secs = busy.as_secs_f64().max(1e-9);
    let steps_per_s = args.steps as f64 / secs;
    let raw = match cfg.kind {
        config::EnvKind::Atari => format!(
            " ({:.0} raw frames/s)",
            steps_per_s * f64::from(cfg.frame_skip)
        ),
        config::EnvKind::Catch | config::EnvKind::HollowKnight => String::new(),
    };
    println!(
        "ran {} steps in {secs:.3} s: {steps_per_s:.0} steps/s{raw}, {side}x{side} resize included",
        args.steps
    );
    let shown: Vec<String> = returns.iter().map(|r| format!("{r}")).collect();
    println!(
        "episodes finished: {episodes}{}; lives lost: {lives_lost}; return so far in the open episode: {ep_return}",
        if shown.is_empty() {
            String::new()
        } else {
            format!(" (returns {})", shown.join(", "))
        }
    );
    println!(
        "observations: {observed}; sha256 of {h}x{w} frames: {:x}",
        digest_full.finalize()
    );
    println!(
        "observations: {observed}; sha256 of {side}x{side} frames: {:x}",
        digest_small.finalize()
    );
    if let Some(path) = &args.gif {
        println!("wrote {}", path.display());
    }
    if let Some(path) = &args.png {
        side_by_side(&frame, &small)
            .save_png(path)
            .with_context(|| format!("cannot write {}", path.display()))?;
        println!(
            "wrote {} (last observation, visual input on the right)",
            path.display()
        );
    }
    Ok(ExitCode::SUCCESS)
}

/// The full frame with the small one to its right, top-aligned, on black.
fn side_by_side(full: &Frame, small: &Frame) -> Frame {
    let width = full.width + 4 + small.width;
    let height = full.height.max(small.height);
    let mut out = Frame::new(width, height);
    for (img, x0) in [(full, 0), (small, full.width + 4)] {
        for y in 0..img.height {
            let src = &img.data[y * img.width * 3..(y + 1) * img.width * 3];
            let dst = (y * width + x0) * 3;
            out.data[dst..dst + src.len()].copy_from_slice(src);
        }
    }
    out
}
