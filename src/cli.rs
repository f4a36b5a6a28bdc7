//! Command-line parsing and the top level: `main` → [`run`] → one command, with errors printed
//! once, as a readable chain.

use crate::commands;
use crate::config::ConfigError;
use crate::device::DeviceChoice;
use clap::{Args, Parser, Subcommand};
use std::path::PathBuf;
use std::process::ExitCode;

/// Object-centric model-based reinforcement learning (OC-STORM).
#[derive(Debug, Parser)]
#[command(name = "octorm", version, about, long_about = None)]
pub struct Cli {
    #[command(subcommand)]
    pub command: Command,
    /// Show more log messages on stderr (-v info, -vv debug, -vvv trace); `RUST_LOG`
    /// overrides. train.log always gets info and above.
    #[arg(long, short, global = true, action = clap::ArgAction::Count, conflicts_with = "quiet")]
    pub verbose: u8,
    /// Only errors on stderr.
    #[arg(long, short, global = true)]
    pub quiet: bool,
}

#[derive(Debug, Subcommand)]
pub enum Command {
    /// Run the configured environment with random actions: action set, frame size, speed and
    /// a digest of every observation (to compare runs across machines).
    Env(EnvArgs),
    /// List the compute backends built into this binary and check that one works.
    Devices(DevicesArgs),
    /// Train an agent: world model and actor-critic, with metrics and checkpoints in a run
    /// directory.
    Train(TrainArgs),
    /// Score a trained agent over full episodes; writes eval.json and optionally a GIF.
    Eval(EvalArgs),
    /// Time parts of the system (the paper's runtime table).
    #[command(subcommand)]
    Bench(BenchCommand),
    /// Make an annotation set: collect frames, propose masks from colour rules, write overlays
    /// to check; hand-edited masks are kept on re-runs.
    Annotate(AnnotateArgs),
    /// Run the configured object extractor over an episode: overlay GIF and per-object
    /// coverage, to check tracking before training.
    Extract(ExtractArgs),
}

/// The config file and its overrides, shared by every command that reads a config.
#[derive(Debug, Args)]
pub struct ConfigArgs {
    /// Config file: a path, or a shipped config such as `atari/pong.toml`.
    #[arg(long, short, value_name = "FILE")]
    pub config: String,
    /// Override a config value, e.g. `--set train.seed=3` (repeatable).
    #[arg(long = "set", value_name = "SECTION.KEY=VALUE")]
    pub overrides: Vec<String>,
}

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

#[derive(Debug, Args)]
pub struct AnnotateArgs {
    #[command(flatten)]
    pub config: ConfigArgs,
    /// Output directory (default: the config's objects.annotations).
    #[arg(long, value_name = "DIR")]
    pub out: Option<PathBuf>,
    /// Frames to annotate.
    #[arg(long, default_value_t = 6)]
    pub frames: usize,
    /// Episodes to spread the frames over.
    #[arg(long, default_value_t = 3)]
    pub episodes: usize,
    /// Agent steps between collected frames.
    #[arg(long, default_value_t = 40)]
    pub stride: usize,
    /// Seed for the environment and the policy.
    #[arg(long, default_value_t = 0)]
    pub seed: u64,
    /// How actions are chosen while collecting.
    #[arg(long, value_enum, default_value_t = commands::annotate::Policy::Random)]
    pub policy: commands::annotate::Policy,
    /// Collect new frames even where frames exist (hand-edited masks and their frames stay).
    #[arg(long)]
    pub recollect: bool,
    /// Print every colour in the frames with its pixel count, components and extent (for
    /// writing rules).
    #[arg(long)]
    pub colors: bool,
}

#[derive(Debug, Args)]
pub struct ExtractArgs {
    #[command(flatten)]
    pub config: ConfigArgs,
    /// Agent steps to run (random actions, resetting at episode ends).
    #[arg(long, default_value_t = 500)]
    pub steps: u64,
    /// Output directory for extract.gif.
    #[arg(long, value_name = "DIR", default_value = "runs/extract")]
    pub out: PathBuf,
    /// Seed for the environment and the random actions.
    #[arg(long, default_value_t = 0)]
    pub seed: u64,
    /// Read the frames from DIR/00000.png, 00001.png, ... (one episode) instead of playing
    /// the environment; `--steps` is then ignored.
    #[arg(long, value_name = "DIR")]
    pub frames: Option<PathBuf>,
    /// Also write every frame used as DIR/00000.png, ... (to re-run the same frames elsewhere).
    #[arg(long, value_name = "DIR")]
    pub save_frames: Option<PathBuf>,
    /// Write the features as JSON lines, one per frame:
    /// `{"frame": i, "episode": e, "present": [..], "features": [[..], ..]}`.
    #[arg(long, value_name = "FILE")]
    pub features: Option<PathBuf>,
}

#[derive(Debug, Args)]
pub struct TrainArgs {
    /// Config file: a path, or a shipped config such as `atari/pong.toml` (not with --resume,
    /// which uses the run's own config).
    #[arg(long, short, value_name = "FILE", required_unless_present = "resume")]
    pub config: Option<String>,
    /// Override a config value, e.g. `--set train.total_steps=5000` (repeatable).
    #[arg(long = "set", value_name = "SECTION.KEY=VALUE")]
    pub overrides: Vec<String>,
    /// Device: auto, flex, cuda, cuda:N or wgpu.
    #[arg(long, default_value = "auto")]
    pub device: DeviceChoice,
    /// Run directory (default: `<logging.run_root>/<config name>-<timestamp>`).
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

#[derive(Debug, Args)]
pub struct EvalArgs {
    /// A checkpoint directory, or a run directory (its latest checkpoint).
    #[arg(long, value_name = "PATH")]
    pub checkpoint: PathBuf,
    /// Episodes to play (default: the config's eval.episodes).
    #[arg(long)]
    pub episodes: Option<u32>,
    /// Seed of the first episode (default: the config's eval.seed).
    #[arg(long)]
    pub seed: Option<u64>,
    /// Take the most probable action instead of sampling.
    #[arg(long)]
    pub greedy: bool,
    /// Write the first episode as an animated GIF, with object boxes.
    #[arg(long, value_name = "FILE")]
    pub video: Option<PathBuf>,
    /// Device: auto, flex, cuda, cuda:N or wgpu.
    #[arg(long, default_value = "auto")]
    pub device: DeviceChoice,
}

#[derive(Debug, Subcommand)]
pub enum BenchCommand {
    /// A world-model gradient step and a 512 x 16 imagination (context 4), in ms per part.
    WorldModel(WorldModelBenchArgs),
    /// Per-frame latency of the configured object extractor on random-policy frames, in total
    /// and per model graph (Cutie, SAM2).
    Extractor(ExtractorBenchArgs),
}

#[derive(Debug, Args)]
pub struct ExtractorBenchArgs {
    #[command(flatten)]
    pub config: ConfigArgs,
    /// Timed frames (one episode's worth of steady state after the warm-up).
    #[arg(long, default_value_t = 60)]
    pub frames: usize,
    /// Untimed frames first (working memory fills in 5 x 4 = 20 frames for Cutie).
    #[arg(long, default_value_t = 20)]
    pub warmup: usize,
    /// Seed for the environment and the random actions.
    #[arg(long, default_value_t = 0)]
    pub seed: u64,
}

#[derive(Debug, Args)]
pub struct WorldModelBenchArgs {
    /// Cases: small, paper-both-k2, paper-both-k3, paper-visual, paper-objects-k2,
    /// target-both-k2, or all.
    #[arg(default_value = "small")]
    pub cases: Vec<String>,
    /// Timed repetitions per part (the median is reported).
    #[arg(long, default_value_t = 3)]
    pub reps: usize,
    /// Untimed repetitions first.
    #[arg(long, default_value_t = 1)]
    pub warmup: usize,
    /// Which parts: all, train or imagine.
    #[arg(long, default_value = "all", value_parser = ["all", "train", "imagine"])]
    pub parts: String,
    /// Device: auto, flex, cuda, cuda:N or wgpu.
    #[arg(long, default_value = "auto")]
    pub device: DeviceChoice,
}

#[derive(Debug, Args)]
pub struct DevicesArgs {
    /// Device to check: auto, flex, cuda, cuda:N or wgpu.
    #[arg(long, default_value = "auto")]
    pub device: DeviceChoice,
}

/// The process entry point: parses arguments, runs, prints errors, picks the exit code
/// (0 success, 1 failure, 2 bad usage or bad config).
pub fn main() -> ExitCode {
    let cli = Cli::parse();
    crate::logging::init(if cli.quiet {
        -1
    } else {
        cli.verbose.min(3) as i8
    });
    match run(cli) {
        Ok(code) => code,
        Err(err) => {
            eprintln!("error: {err}");
            for cause in err.chain().skip(1) {
                eprintln!("  caused by: {cause}");
            }
            if err.chain().any(|c| {
                c.downcast_ref::<ConfigError>().is_some()
                    || c.downcast_ref::<crate::objects::BuildError>()
                        .is_some_and(|e| e.is_config())
            }) {
                ExitCode::from(2)
            } else {
                ExitCode::FAILURE
            }
        }
    }
}

pub fn run(cli: Cli) -> anyhow::Result<ExitCode> {
    match cli.command {
        Command::Env(args) => commands::env::run(args),
        Command::Devices(args) => commands::devices::run(args),
        Command::Train(args) => commands::train::run(args),
        Command::Eval(args) => commands::eval::run(args),
        Command::Bench(BenchCommand::WorldModel(args)) => commands::bench::world_model(args),
        Command::Bench(BenchCommand::Extractor(args)) => commands::bench::extractor(args),
        Command::Annotate(args) => commands::annotate::run(args),
        Command::Extract(args) => commands::extract::run(args),
    }
}
