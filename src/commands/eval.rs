//! `octorm eval`: play full episodes with a trained agent and report its score (eval.json and a
//! histogram of the returns, eval-returns.png, beside the checkpoint).

use crate::device::DeviceChoice;
use crate::signals;
use crate::train::evaluate::{EvalEvent, EvalSettings, TrainedPolicy, evaluate};
use anyhow::Context;
use clap::Args;
use std::path::PathBuf;
use std::process::ExitCode;

#[derive(Debug, Args)]
pub struct EvalArgs {
    /// A checkpoint directory, or a run directory (its latest checkpoint).
    #[arg(long, value_name = "PATH")]
    pub checkpoint: PathBuf,
    /// Episodes to play, at least 1 (default: the config's eval.episodes).
    #[arg(long, value_parser = clap::value_parser!(u32).range(1..))]
    pub episodes: Option<u32>,
    /// Seed of the first episode (default: the config's eval.seed).
    #[arg(long)]
    pub seed: Option<u64>,
    /// Take the most probable action (`eval.greedy`, on by default, as the reference evaluates).
    #[arg(long, conflicts_with = "sampled")]
    pub greedy: bool,
    /// Sample actions from the policy instead of taking the most probable one.
    #[arg(long)]
    pub sampled: bool,
    /// Write the first episode as an animated GIF, with object boxes.
    #[arg(long, value_name = "FILE")]
    pub video: Option<PathBuf>,
    /// Device: auto, flex, cuda, cuda:N, wgpu, wgpu:gpu or wgpu:cpu (see `octorm devices`).
    #[arg(long, default_value = "auto")]
    pub device: DeviceChoice,
}

pub fn run(args: EvalArgs) -> anyhow::Result<ExitCode> {
    signals::install("\noctorm: stopping after this step (a second signal stops at once)\n")
        .context("cannot install the SIGINT and SIGTERM handlers")?;
    let policy = TrainedPolicy::load(&args.checkpoint, &args.device)?;
    let eval = &policy.config.eval;
    let settings = EvalSettings {
        episodes: args.episodes.unwrap_or(eval.episodes),
        seed: args.seed.unwrap_or(eval.seed),
        greedy: args.greedy || (eval.greedy && !args.sampled),
        video: args.video.clone(),
    };
    println!(
        "evaluating {} over {} episodes ({})",
        policy.checkpoint.display(),
        settings.episodes,
        if settings.greedy {
            "greedy"
        } else {
            "sampled actions"
        }
    );
    let report = evaluate(&policy, &settings, print_event)?;
    if report.interrupted {
        println!(
            "interrupted after {} of {} episodes; eval.json is not written (a score needs every episode)",
            report.returns.len(),
            settings.episodes
        );
        let signal = signals::received().unwrap_or(signals::SIGINT);
        return Ok(ExitCode::from(signals::exit_code(signal)));
    }
    println!(
        "mean return {:.2} ± {:.2} over {} episodes",
        report.mean,
        report.std,
        report.returns.len()
    );
    if let Some(h) = report.human_normalised {
        println!("human-normalised score {h:.3}");
    }
    for written in report.write(&policy, &settings)? {
        println!("wrote {}", written.display());
    }
    if let Some(p) = &args.video {
        println!("wrote {}", p.display());
    }
    Ok(ExitCode::SUCCESS)
}

fn print_event(event: EvalEvent) {
    match event {
        EvalEvent::Progress {
            episode,
            steps,
            ret,
        } => println!(
            "episode {}: {steps} steps so far, return {ret}",
            episode + 1
        ),
        EvalEvent::Episode {
            episode,
            ret,
            steps,
        } => println!("episode {}: return {ret} ({steps} steps)", episode + 1),
    }
}
