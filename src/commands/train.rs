//! `octorm train`: train an agent as a config says, or continue a run with `--resume`.

use crate::config::{self, Progress};
use crate::device::DeviceChoice;
use crate::signals;
use crate::train::resume::RunConfig;
use crate::train::{self, TrainOptions};
use anyhow::Context;
use clap::Args;
use std::io::IsTerminal;
use std::path::PathBuf;
use std::process::ExitCode;
use std::sync::Arc;
use std::sync::atomic::AtomicBool;

#[derive(Debug, Args)]
pub struct TrainArgs {
    /// Config file: a path, or a shipped config such as `atari/pong.toml` (not with --resume,
    /// which uses the run's own config).
    #[arg(long, short, value_name = "FILE", required_unless_present = "resume")]
    pub config: Option<String>,
    /// Override a config value, e.g. `--set train.total_steps=5000` (repeatable).
    #[arg(long = "set", value_name = "SECTION.KEY=VALUE")]
    pub overrides: Vec<String>,
    /// Device: auto, flex, cuda, cuda:N, wgpu, wgpu:gpu or wgpu:cpu (see `octorm devices`).
    #[arg(long, default_value = "auto")]
    pub device: DeviceChoice,
    /// Run directory (default: `<logging.run_root>/<config name>-s<seed>-<timestamp>`, with
    /// `-2`, `-3`, ... where another run took that name).
    #[arg(long, value_name = "DIR", conflicts_with = "resume")]
    pub run_dir: Option<PathBuf>,
    /// Continue the run in this directory from its latest checkpoint (with
    /// `--set train.total_steps=N` to extend it).
    #[arg(long, value_name = "RUN_DIR", conflicts_with = "config")]
    pub resume: Option<PathBuf>,
    /// Test hook: make the world-model loss NaN at this train step.
    #[arg(long, hide = true)]
    pub inject_nan_at: Option<u64>,
}

pub fn run(args: TrainArgs) -> anyhow::Result<ExitCode> {
    let RunConfig {
        mut config,
        record,
        name,
    } = match (&args.resume, &args.config) {
        (Some(resume), _) => RunConfig::resume(resume, &args.overrides)?,
        (None, Some(path)) => RunConfig::new_run(path, &args.overrides)?,
        (None, None) => unreachable!("clap requires --config without --resume"),
    };
    let (device, adapter) = args
        .device
        .open_with_adapter()
        .with_context(|| format!("cannot open device `{}`", args.device))?;
    config.objects.onnx.gpu_device = Some(args.device.is_gpu());
    signals::install(
        "\noctorm: stopping after this step and writing a checkpoint (a second signal stops at once, keeping the previous checkpoint)\n",
    )
    .context("cannot install the SIGINT and SIGTERM handlers")?;
    let opts = TrainOptions {
        device,
        device_name: args.device.describe(adapter.as_ref()),
        run_dir: args.run_dir.clone(),
        resume: args.resume.clone(),
        name,
        progress_bar: match config.logging.progress {
            Progress::Bar => true,
            Progress::Plain => false,
            Progress::Auto => std::io::stdout().is_terminal(),
        },
        inject_nan_at: args.inject_nan_at,
        interrupted: Arc::new(AtomicBool::new(false)),
    };
    println!(
        "training on {} for {} env steps (train ratio {}, {} world model)",
        opts.device_name,
        config.train.total_steps,
        config.train.train_ratio,
        model_name(&config.world_model)
    );
    let summary = train::train(&config, &record, &opts)?;
    print_summary(&summary);
    Ok(ExitCode::from(
        match (summary.interrupted, signals::received()) {
            (false, _) => 0,
            (true, signal) => signals::exit_code(signal.unwrap_or(signals::SIGINT)),
        },
    ))
}

fn print_summary(summary: &train::TrainSummary) {
    let ended = if summary.interrupted {
        "interrupted"
    } else {
        "finished"
    };
    println!(
        "{ended} after {} env steps, {} train steps, {} episodes",
        summary.env_steps, summary.train_steps, summary.episodes
    );
    println!("run directory: {}", summary.run_dir.display());
    if let Some(c) = &summary.last_checkpoint {
        println!("checkpoint: {}", c.display());
    }
}

/// The world model as the start-up line names it.
fn model_name(wm: &config::WorldModelSection) -> &'static str {
    match (wm.modules, wm.backbone) {
        (config::Modules::Both, _) => "objects + visual",
        (config::Modules::Objects, _) => "objects-only",
        (config::Modules::Visual, Some(config::Backbone::SpatialTemporal)) => {
            "visual-only spatial-temporal"
        }
        (config::Modules::Visual, _) => "visual-only (STORM)",
    }
}
