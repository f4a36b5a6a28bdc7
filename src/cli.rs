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
    /// Score a trained agent over full episodes; writes eval.json, a histogram of the returns
    /// and optionally a GIF.
    Eval(EvalArgs),
    /// Draw learning curves from run directories: episode returns (runs overlaid, or seeds
    /// grouped as mean and band) and losses, as PNG.
    Plot(commands::plot::PlotArgs),
    /// Time parts of the system (the paper's runtime table).
    #[command(subcommand)]
    Bench(BenchCommand),
    /// Make an annotation set: collect frames, propose masks from colour rules, write overlays
    /// to check; hand-edited masks are kept on re-runs.
    Annotate(AnnotateArgs),
    /// Run the configured object extractor over an episode: overlay GIF and per-object
    /// coverage, to check tracking before training.
    Extract(ExtractArgs),
    /// The game side of Hollow Knight (run it on the game machine): serves the trainer over
    /// TCP, captures the game window, presses and releases keys, tails the event mod's log.
    HkBridge(HkBridgeArgs),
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
    /// Device: auto, flex, cuda, cuda:N, wgpu, wgpu:gpu or wgpu:cpu (see `octorm devices`).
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
pub struct TrainStepBenchArgs {
    /// Cases: cpu-both-k2, cpu-visual, cpu-objects-k2, paper-both-k2, small, or all (every case
    /// but small).
    #[arg(default_value = "cpu-both-k2")]
    pub cases: Vec<String>,
    /// Timed schedule cycles (imagine_every train steps each; the median is reported).
    #[arg(long, default_value_t = 2)]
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
    /// Device: auto, flex, cuda, cuda:N, wgpu, wgpu:gpu or wgpu:cpu (see `octorm devices`).
    #[arg(long, default_value = "auto")]
    pub device: DeviceChoice,
}

/// `octorm hk-bridge`; every flag is checked before the bridge listens.
#[derive(Debug, Args)]
pub struct HkBridgeArgs {
    /// Address to listen on. Anything but a loopback address needs --token or --token-file;
    /// open only this port to the training machine (the connection is not encrypted).
    #[arg(long, value_name = "ADDR", default_value = "127.0.0.1:7799")]
    pub listen: String,
    /// The shared token the trainer must send (its `env.token`).
    #[arg(long, value_name = "TOKEN", conflicts_with = "token_file")]
    pub token: Option<String>,
    /// A file holding the shared token (its contents, trimmed; the trainer's `env.token_file`).
    #[arg(long, value_name = "FILE")]
    pub token_file: Option<PathBuf>,
    /// The game window: the first window whose title is this, or else contains it
    /// (case-insensitive).
    #[arg(long, value_name = "TITLE", default_value = "Hollow Knight")]
    pub window: String,
    /// The event mod's log (default on Windows: %USERPROFILE%\AppData\LocalLow\Team
    /// Cherry\Hollow Knight\custom_log.log; required elsewhere).
    #[arg(long, value_name = "FILE")]
    pub log: Option<PathBuf>,
    /// Agent steps per second the bridge paces itself to (the paper: 9).
    #[arg(long, default_value_t = 9.0)]
    pub fps: f64,
    /// Pixels cut from the captured window's sides (title bar, borders): LEFT,TOP,RIGHT,BOTTOM.
    #[arg(long, value_name = "L,T,R,B", default_value = "0,0,0,0")]
    pub crop: String,
    /// Frame size sent, WIDTHxHEIGHT (default: the cropped window's size at start; the
    /// reference's client area is 1275x711). Captures of another size are resized.
    #[arg(long, value_name = "WxH")]
    pub size: Option<String>,
    /// How frames are sent: rgb8 (raw, fastest on a LAN) or png (smaller, slower to encode).
    #[arg(long, default_value = "rgb8", value_parser = ["rgb8", "png"])]
    pub encoding: String,
    /// The key held for each bit of a step's mask, bit 0 first: letters, digits, up, down,
    /// left, right, space, enter, escape, tab, shift, ctrl, alt. The trainer needs 8 (W A S D
    /// J K L I: up, left, down, right, attack, jump, dash, spell, as bound in the game).
    #[arg(long, value_name = "KEYS", default_value = "w,a,s,d,j,k,l,i")]
    pub keys: String,
    /// The boss being fought, announced to the trainer (Mawlek, HornetProtector, MantisLords,
    /// MageLord, GodTamer, HKPrime).
    #[arg(long, default_value = "Mawlek")]
    pub boss: String,
    /// Seconds without a Step during a fight after which every key is released and the
    /// episode is truncated.
    #[arg(long, value_name = "SECS", default_value_t = 3.0)]
    pub watchdog: f64,
    /// The player's health when a fight starts (masks).
    #[arg(long, default_value_t = 9)]
    pub max_hp: i64,
    /// The hub scene: the log's change back to it ends a fight.
    #[arg(long, value_name = "SCENE", default_value = "GG_Workshop")]
    pub hub: String,
    /// How a reset gets from the hub into a fight, after the first: steps `hub:SECS` (wait for
    /// the hub), `wait:SECS`, `tap:KEY`, `fight:SECS` (wait for the fight's scene), or `none`.
    #[arg(
        long,
        value_name = "STEPS",
        default_value = crate::hk_bridge::script::DEFAULT_RESET
    )]
    pub reset_script: String,
    /// The first reset's script (the knight already stands at the statue).
    #[arg(
        long,
        value_name = "STEPS",
        default_value = crate::hk_bridge::script::DEFAULT_FIRST_RESET
    )]
    pub first_reset_script: String,
    /// Capture one frame into this PNG, print its size and exit (to check the window and
    /// --crop before training).
    #[arg(long, value_name = "FILE")]
    pub snapshot: Option<PathBuf>,
}

#[derive(Debug, Args)]
pub struct DevicesArgs {
    /// Device to check: auto, flex, cuda, cuda:N, wgpu, wgpu:gpu or wgpu:cpu.
    #[arg(long, default_value = "auto")]
    pub device: DeviceChoice,
}

/// The process entry point: parses arguments, runs, prints errors, picks the exit code
/// (0 success, 1 failure, 2 bad usage, bad config or bad input file).
pub fn main() -> ExitCode {
    crate::alloc::keep_freed_memory();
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
                    || c.downcast_ref::<crate::plot::PlotError>()
                        .is_some_and(|e| e.is_bad_input())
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
        Command::Plot(args) => commands::plot::run(args),
        Command::Bench(BenchCommand::WorldModel(args)) => commands::bench::world_model(args),
        Command::Bench(BenchCommand::Extractor(args)) => commands::bench::extractor(args),
        Command::Bench(BenchCommand::TrainStep(args)) => commands::bench::train_step(args),
        Command::Annotate(args) => commands::annotate::run(args),
        Command::Extract(args) => commands::extract::run(args),
        Command::HkBridge(args) => commands::hk_bridge::run(args),
    }
}
