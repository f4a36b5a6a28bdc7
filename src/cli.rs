//! Command-line parsing and the top level: `main` → [`run`] → one command, with errors printed
//! once, as a readable chain.

use crate::commands::{self, bench::BenchCommand};
use crate::config::ConfigError;
use clap::{Parser, Subcommand};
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
    Env(commands::env::EnvArgs),
    /// List the compute backends built into this binary and check that one works.
    Devices(commands::devices::DevicesArgs),
    /// Train an agent: world model and actor-critic, with metrics and checkpoints in a run
    /// directory.
    Train(commands::train::TrainArgs),
    /// Score a trained agent over full episodes; writes eval.json, a histogram of the returns
    /// and optionally a GIF.
    Eval(commands::eval::EvalArgs),
    /// Draw learning curves from run directories: episode returns (runs overlaid, or seeds
    /// grouped as mean and band) and losses, as PNG.
    Plot(commands::plot::PlotArgs),
    /// Time parts of the system (the paper's runtime table).
    #[command(subcommand)]
    Bench(commands::bench::BenchCommand),
    /// Make an annotation set: collect frames, propose masks from colour rules, write overlays
    /// to check; hand-edited masks are kept on re-runs.
    Annotate(commands::annotate::AnnotateArgs),
    /// Run the configured object extractor over an episode: overlay GIF and per-object
    /// coverage, to check tracking before training.
    Extract(commands::extract::ExtractArgs),
    /// The game side of Hollow Knight (run it on the game machine): serves the trainer over
    /// TCP, captures the game window, presses and releases keys, tails the event mod's log.
    HkBridge(commands::hk_bridge::HkBridgeArgs),
    /// Bring a checkpoint of the reference (weipu-zhang/OC-STORM) into octorm: its weights
    /// through the documented name map, as a run directory that `octorm eval` plays.
    ImportReference(commands::import_reference::ImportReferenceArgs),
    /// Benchmark suites (games x seeds): run them locally or on Slurm, resumably, and see
    /// where their runs stand.
    #[command(subcommand)]
    Suite(commands::suite::SuiteCommand),
}

/// The process entry point: parses arguments, runs, prints errors, picks the exit code
/// (0 success, 1 failure, 2 bad usage, bad config, a run too large for this machine or bad
/// input file).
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
                    || c.downcast_ref::<crate::train::memory::MemoryError>()
                        .is_some()
                    || c.downcast_ref::<crate::plot::PlotError>()
                        .is_some_and(|e| e.is_bad_input())
                    || c.downcast_ref::<crate::suite::file::SuiteError>().is_some()
                    || c.downcast_ref::<crate::suite::executor::RootError>()
                        .is_some()
                    || c.downcast_ref::<crate::suite::report::ReportError>()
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
        Command::ImportReference(args) => commands::import_reference::run(args),
        Command::Plot(args) => commands::plot::run(args),
        Command::Bench(BenchCommand::WorldModel(args)) => commands::bench::world_model(args),
        Command::Bench(BenchCommand::Extractor(args)) => commands::bench::extractor(args),
        Command::Bench(BenchCommand::TrainStep(args)) => commands::bench::train_step(args),
        Command::Annotate(args) => commands::annotate::run(args),
        Command::Extract(args) => commands::extract::run(args),
        Command::HkBridge(args) => commands::hk_bridge::run(args),
        Command::Suite(cmd) => commands::suite::run(cmd),
    }
}
