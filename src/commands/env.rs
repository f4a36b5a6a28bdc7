//! `octorm env`: build the configured environment, run random actions, report what it is,
//! how fast it runs and a digest of everything it showed.

use super::ConfigArgs;
use crate::config;
use crate::env::probe::{self, RandomRun};
use crate::env::{self, ActionSpace, Frame};
use crate::video::GifWriter;
use anyhow::Context;
use clap::Args;
use std::path::PathBuf;
use std::process::ExitCode;

#[derive(Debug, Args)]
pub struct EnvArgs {
    #[command(flatten)]
    pub config: ConfigArgs,
    /// Agent steps to run.
    #[arg(long, default_value_t = 1000)]
    pub steps: u64,
    /// Seed for the environment and the random actions.
    #[arg(long, default_value_t = 0)]
    pub seed: u64,
    /// Write the observations as an animated GIF.
    #[arg(long, value_name = "FILE")]
    pub gif: Option<PathBuf>,
    /// Write the last observation as a PNG, with its 64x64 visual input beside it.
    #[arg(long, value_name = "FILE")]
    pub png: Option<PathBuf>,
}

pub fn run(args: EnvArgs) -> anyhow::Result<ExitCode> {
    let loaded = config::load(&args.config.config, &args.config.overrides)?;
    let cfg = &loaded.config.env;
    let mut env = env::make(cfg).context("cannot build the environment")?;
    let (w, h) = env.frame_size();
    let side = cfg.image_size as usize;
    println!("config: {}", loaded.source_name);
    println!("env: {}", env.describe());
    println!("frame: {h}x{w} (HxW) RGB; visual input {side}x{side} RGB (area filter)");
    let names = env.action_names();
    match env.action_space() {
        ActionSpace::Discrete(n) => println!("actions: Discrete({n}): {}", names.join(" ")),
        ActionSpace::MultiBinary(n) => println!("actions: MultiBinary({n}): {}", names.join(" ")),
    }

    let mut gif = args
        .gif
        .as_deref()
        .map(|p| GifWriter::create(p, 67).with_context(|| format!("cannot create {}", p.display())))
        .transpose()?;
    let ran = probe::random_run(env.as_mut(), args.steps, args.seed, side, |frame| {
        gif.as_mut()
            .map_or(Ok(()), |g| g.push(frame).context("cannot write the GIF"))
    })?;

    let secs = ran.busy.as_secs_f64().max(1e-9);
    let steps_per_s = args.steps as f64 / secs;
    let raw = match cfg.kind {
        config::EnvKind::Atari => format!(
            " ({:.0} raw frames/s)",
            steps_per_s * f64::from(cfg.frame_skip)
        ),
        config::EnvKind::Catch | config::EnvKind::HollowKnight | config::EnvKind::Remote => {
            String::new()
        }
    };
    println!(
        "ran {} steps in {secs:.3} s: {steps_per_s:.0} steps/s{raw}, {side}x{side} resize included",
        args.steps
    );
    print_digests(&ran, (w, h), side);
    if let Some(path) = &args.gif {
        println!("wrote {}", path.display());
    }
    if let Some(path) = &args.png {
        side_by_side(&ran.last, &ran.last_small)
            .save_png(path)
            .with_context(|| format!("cannot write {}", path.display()))?;
        println!(
            "wrote {} (last observation, visual input on the right)",
            path.display()
        );
    }
    Ok(ExitCode::SUCCESS)
}

/// The episodes, lives and observation digests of a run.
fn print_digests(ran: &RandomRun, (w, h): (usize, usize), side: usize) {
    let shown: Vec<String> = ran.returns.iter().map(|r| format!("{r}")).collect();
    println!(
        "episodes finished: {}{}; lives lost: {}; return so far in the open episode: {}",
        ran.returns.len(),
        if shown.is_empty() {
            String::new()
        } else {
            format!(" (returns {})", shown.join(", "))
        },
        ran.lives_lost,
        ran.open_return
    );
    println!(
        "observations: {}; sha256 of {h}x{w} frames: {}",
        ran.observed, ran.digest_full
    );
    println!(
        "observations: {}; sha256 of {side}x{side} frames: {}",
        ran.observed, ran.digest_small
    );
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
