//! `octorm suite`: run a benchmark suite (games x seeds) locally or on a Slurm cluster, see
//! where its runs stand, and report it (docs/suite.md).

use crate::device::DeviceChoice;
use crate::signals;
use crate::suite::executor::{self, LocalOptions, Next, Planned};
use crate::suite::file::{self, Suite, SuiteRecord};
use crate::suite::report::{self, ReportOptions};
use crate::suite::slurm::{self, SlurmOptions};
use crate::suite::status::{self, RunProgress};
use anyhow::Context;
use clap::{Args, Subcommand, ValueEnum};
use std::path::{Path, PathBuf};
use std::process::ExitCode;

#[derive(Debug, Subcommand)]
pub enum SuiteCommand {
    /// Run a suite's runs that are not done (resuming the unfinished ones), locally or as a
    /// Slurm job array.
    Run(RunArgs),
    /// Print a table of a suite's runs: state, Slurm job, env steps, last evaluation.
    Status(StatusArgs),
    /// Report a suite: per-game scores beside the paper's, human-normalised aggregates with
    /// stratified-bootstrap intervals, plots (Markdown, CSV, JSON, PNG; docs/statistics.md).
    Report(ReportArgs),
}

#[derive(Debug, Clone, Copy, PartialEq, Eq, ValueEnum)]
pub enum ExecutorKind {
    /// Child processes on this machine, `--jobs` at once.
    Local,
    /// One sbatch array, a task per run.
    Slurm,
}

#[derive(Debug, Args)]
pub struct RunArgs {
    /// Suite file: a path, or a shipped suite (`smoke.toml`, `atari100k.toml`).
    #[arg(value_name = "SUITE")]
    pub suite: String,
    /// The suite's directory: suite.toml, suite.json and `runs/<id>/` (created if missing).
    #[arg(long, value_name = "DIR")]
    pub root: PathBuf,
    #[arg(long, value_enum, default_value = "local")]
    pub executor: ExecutorKind,
    /// Device of every run: auto, flex, cuda, cuda:N, wgpu, wgpu:gpu or wgpu:cpu.
    #[arg(long, default_value = "auto")]
    pub device: DeviceChoice,
    /// Local: runs at once.
    #[arg(long, default_value_t = 1, value_parser = clap::value_parser!(u32).range(1..),
          help_heading = "Local executor")]
    pub jobs: u32,
    /// Local: compute threads per run (default: this machine's cores over --jobs).
    #[arg(long, value_parser = clap::value_parser!(u32).range(1..), help_heading = "Local executor")]
    pub threads: Option<u32>,
    /// Slurm: print the sbatch script and submit nothing.
    #[arg(long, help_heading = "Slurm executor")]
    pub dry_run: bool,
    /// Slurm: `--partition`.
    #[arg(long, help_heading = "Slurm executor")]
    pub partition: Option<String>,
    /// Slurm: `--account`.
    #[arg(long, help_heading = "Slurm executor")]
    pub account: Option<String>,
    /// Slurm: `--time`, the time limit of a task (`24:00:00`).
    #[arg(long, help_heading = "Slurm executor")]
    pub time: Option<String>,
    /// Slurm: `--gres`, e.g. `gpu:1` for one GPU per run.
    #[arg(long, help_heading = "Slurm executor")]
    pub gres: Option<String>,
    /// Slurm: `--cpus-per-task` (also each run's compute threads).
    #[arg(long, default_value_t = 2, help_heading = "Slurm executor")]
    pub cpus_per_task: u32,
    /// Slurm: `--mem`, e.g. `32G`.
    #[arg(long, help_heading = "Slurm executor")]
    pub mem: Option<String>,
    /// Slurm: at most N tasks at once (`--array=...%N`).
    #[arg(long, value_name = "N", help_heading = "Slurm executor")]
    pub max_parallel: Option<usize>,
    /// Slurm: seconds before the time limit at which a task checkpoints and requeues itself.
    #[arg(
        long,
        value_name = "SECS",
        default_value_t = 120,
        help_heading = "Slurm executor"
    )]
    pub signal_before: u32,
    /// Slurm: leave `--requeue` out of the script.
    #[arg(long, help_heading = "Slurm executor")]
    pub no_requeue: bool,
    /// Slurm: another `#SBATCH` line, e.g. `--sbatch-line=--qos=high` (repeatable).
    #[arg(long, value_name = "LINE", help_heading = "Slurm executor")]
    pub sbatch_line: Vec<String>,
}

#[derive(Debug, Args)]
pub struct StatusArgs {
    /// The suite's directory (its --root).
    #[arg(value_name = "DIR")]
    pub dir: PathBuf,
}

#[derive(Debug, Args)]
pub struct ReportArgs {
    /// The suite's directory (its --root).
    #[arg(value_name = "DIR")]
    pub dir: PathBuf,
    /// Where the report goes (default: DIR/report).
    #[arg(long, value_name = "DIR")]
    pub out: Option<PathBuf>,
    /// Another suite's directory to compare with (its aggregates beside these, and the
    /// probability of improvement).
    #[arg(long, value_name = "OTHER_DIR")]
    pub compare: Option<PathBuf>,
    /// Stratified-bootstrap samples per confidence interval.
    #[arg(long, value_name = "N", default_value_t = ReportOptions::default().bootstrap_samples)]
    pub bootstrap_samples: usize,
    /// The bootstrap's seed.
    #[arg(long, value_name = "S", default_value_t = ReportOptions::default().seed)]
    pub seed: u64,
    /// Normalise with the paper's rounded random and human scores instead of the standard
    /// ones.
    #[arg(long)]
    pub paper_normalisation: bool,
}

pub fn run(cmd: SuiteCommand) -> anyhow::Result<ExitCode> {
    match cmd {
        SuiteCommand::Run(args) => run_suite(args),
        SuiteCommand::Status(args) => print_status(&args.dir),
        SuiteCommand::Report(args) => report(args),
    }
}

/// Writes the report; exits 1 when some runs have no evaluation yet (they are listed, and the
/// report covers the rest).
fn report(args: ReportArgs) -> anyhow::Result<ExitCode> {
    let opts = ReportOptions {
        out: args.out,
        compare: args.compare,
        bootstrap_samples: args.bootstrap_samples,
        seed: args.seed,
        paper_normalisation: args.paper_normalisation,
    };
    let outcome = report::write_report(&args.dir, &opts)?;
    print!("{}", outcome.summary());
    if outcome.missing.is_empty() && outcome.compare_missing.is_empty() {
        Ok(ExitCode::SUCCESS)
    } else {
        eprintln!(
            "error: {} runs have no evaluation yet; the report covers the rest",
            outcome.missing.len() + outcome.compare_missing.len()
        );
        Ok(ExitCode::FAILURE)
    }
}

fn run_suite(args: RunArgs) -> anyhow::Result<ExitCode> {
    let suite = file::load(&args.suite)?;
    let root = std::path::absolute(&args.root)
        .with_context(|| format!("cannot resolve {}", args.root.display()))?;
    let plan = executor::plan(&root, &suite)?;
    println!("suite {}: {}", suite.resolved.name, plan_summary(&plan));
    let octorm = std::env::current_exe().context("cannot find the octorm binary's path")?;
    match args.executor {
        ExecutorKind::Local => run_local(&args, &root, &suite, plan, octorm),
        ExecutorKind::Slurm => run_slurm(&args, &root, &suite, &plan, octorm),
    }
}

fn plan_summary(plan: &[Planned]) -> String {
    let count = |f: fn(&Next) -> bool| plan.iter().filter(|p| f(&p.next)).count();
    format!(
        "{} runs: {} done, {} to resume, {} to evaluate, {} to start",
        plan.len(),
        count(|n| *n == Next::Skip),
        count(|n| matches!(n, Next::Resume { .. })),
        count(|n| *n == Next::Eval),
        count(|n| *n == Next::New),
    )
}

fn run_local(
    args: &RunArgs,
    root: &Path,
    suite: &Suite,
    plan: Vec<Planned>,
    octorm: PathBuf,
) -> anyhow::Result<ExitCode> {
    let cores = std::thread::available_parallelism().map_or(1, |n| n.get());
    let jobs = args.jobs as usize;
    let opts = LocalOptions {
        jobs,
        threads: args.threads.map_or((cores / jobs).max(1), |t| t as usize),
        device: args.device.to_string(),
        octorm,
    };
    executor::write_record(root, suite)?;
    signals::install(
        "\noctorm: stopping the runs; each writes a checkpoint (a second signal stops this process at once, the runs still checkpoint)\n",
    )
    .context("cannot install the SIGINT and SIGTERM handlers")?;
    println!(
        "{jobs} at once, {} thread{} each; logs in {}/runs/<id>/suite.log",
        opts.threads,
        if opts.threads == 1 { "" } else { "s" },
        root.display()
    );
    let outcome = executor::run_local(root, suite, plan, &opts, &mut |line| println!("{line}"))?;
    println!(
        "{} done, {} stopped, {} failed this time; `octorm suite status {}` shows every run",
        outcome.done.len(),
        outcome.stopped.len(),
        outcome.failed.len(),
        root.display()
    );
    Ok(match (outcome.signal, outcome.failed.is_empty()) {
        (Some(signal), _) => ExitCode::from(signals::exit_code(signal)),
        (None, false) => ExitCode::FAILURE,
        (None, true) => ExitCode::SUCCESS,
    })
}

fn run_slurm(
    args: &RunArgs,
    root: &Path,
    suite: &Suite,
    plan: &[Planned],
    octorm: PathBuf,
) -> anyhow::Result<ExitCode> {
    let opts = SlurmOptions {
        partition: args.partition.clone(),
        account: args.account.clone(),
        time: args.time.clone(),
        gres: args.gres.clone(),
        cpus_per_task: args.cpus_per_task,
        mem: args.mem.clone(),
        max_parallel: args.max_parallel,
        signal_before: args.signal_before,
        requeue: !args.no_requeue,
        extra: args.sbatch_line.clone(),
        device: args.device.to_string(),
        octorm,
    };
    if args.dry_run {
        let todo = slurm::to_submit(plan, &None);
        print!("{}", slurm::script(root, suite, plan, &todo, &opts));
        return Ok(ExitCode::SUCCESS);
    }
    slurm::check_cluster()?;
    let todo = slurm::to_submit(plan, &slurm::active_jobs());
    if todo.is_empty() {
        println!("nothing to submit: every run is done, queued or running");
        return Ok(ExitCode::SUCCESS);
    }
    executor::write_record(root, suite)?;
    let text = slurm::script(root, suite, plan, &todo, &opts);
    let job = slurm::submit(root, suite, plan, &todo, &text)?;
    let ids: Vec<&str> = plan
        .iter()
        .filter(|p| todo.contains(&p.index))
        .map(|p| p.spec.id.as_str())
        .collect();
    println!(
        "submitted array job {job}: {} task{} ({})\nscript: {}\nfollow it with `octorm suite status {}` or `squeue -j {job}`",
        todo.len(),
        if todo.len() == 1 { "" } else { "s" },
        ids.join(", "),
        slurm::script_path(root, suite).display(),
        root.display()
    );
    Ok(ExitCode::SUCCESS)
}

fn print_status(dir: &Path) -> anyhow::Result<ExitCode> {
    let record = SuiteRecord::read(dir)?.with_context(|| {
        format!(
            "{} holds no suite.json, so it is not a suite's directory (`octorm suite run SUITE --root DIR` makes one)",
            dir.display()
        )
    })?;
    let runs: Vec<RunProgress> = record
        .runs
        .iter()
        .map(|spec| RunProgress::read(dir, spec))
        .collect();
    let uses_slurm = runs
        .iter()
        .any(|r| r.state.as_ref().is_some_and(|s| s.executor == "slurm"));
    let active = if uses_slurm {
        slurm::active_jobs()
    } else {
        None
    };
    let alive = |s: &status::RunState| {
        if s.executor == "slurm" {
            slurm::alive(&active, s)
        } else {
            status::local_alive(s)
        }
    };
    print!("{}", status::table(&record, &runs, &alive));
    Ok(ExitCode::SUCCESS)
}
