//! Running a suite: claiming its root directory ([`plan`]: the checks that keep one suite's
//! runs out of another's directory, and what each run needs next), the `octorm train` and
//! `octorm eval` command lines both executors run, and the local executor ([`run_local`]): up
//! to `jobs` runs at once as child processes.
//!
//! Children run in process groups of their own, so a terminal's Ctrl-C reaches only the suite,
//! which forwards one SIGINT to each: a run that gets two signals stops without its
//! checkpoint, so the terminal's and the suite's must not both reach it.

use super::file::{EvalMode, EvalSpec, RunSpec, Suite, SuiteRecord};
use super::status::{self, RunProgress, RunState, State};
use crate::config::Config;
use std::collections::VecDeque;
use std::path::{Path, PathBuf};
use std::process::{Child, Command, Stdio};
use std::time::Duration;

/// A suite directory that cannot take this suite (the command layer exits with code 2).
#[derive(Debug, thiserror::Error)]
pub enum RootError {
    #[error(
        "{root} belongs to another suite, `{other}` (from {source_name}); give this suite another --root"
    )]
    OtherSuite {
        root: PathBuf,
        other: String,
        source_name: String,
    },
    #[error(
        "{root} is not empty and holds no suite.json, so it is not a suite's directory; give an empty or new --root"
    )]
    NotASuite { root: PathBuf },
    #[error(
        "{root} holds suite `{name}` with other settings: {what}; a suite's runs keep their settings (only train.total_steps may be raised), so give the changed suite another --root"
    )]
    Changed {
        root: PathBuf,
        name: String,
        what: String,
    },
    #[error(
        "{run} was trained with another config than the suite gives it ({keys}); nothing was changed; give this suite another --root"
    )]
    OtherConfig { run: PathBuf, keys: String },
    #[error(
        "{run} is being run by process {pid} on this machine (state.json); wait for it, or stop it, before running the suite again"
    )]
    Busy { run: PathBuf, pid: u32 },
    #[error("{0} is not a suite record")]
    BadRecord(PathBuf, #[source] anyhow::Error),
    #[error("cannot write {path}")]
    Io {
        path: PathBuf,
        #[source]
        source: std::io::Error,
    },
}

/// What a run needs next.
#[derive(Debug, Clone, PartialEq, Eq)]
pub enum Next {
    /// Trained and evaluated.
    Skip,
    /// No checkpoint yet: train from the start (a run directory a killed run left without a
    /// checkpoint has its config.toml and metrics.jsonl removed first).
    New,
    /// Continue from the latest checkpoint, at `from` env steps.
    Resume { from: u64 },
    /// Trained to its steps; only the evaluation is missing.
    Eval,
}

/// A run of the suite and what it needs next.
#[derive(Debug, Clone)]
pub struct Planned {
    /// The run's index in the suite (its Slurm array task index).
    pub index: usize,
    pub spec: RunSpec,
    pub next: Next,
    pub state: Option<RunState>,
}

/// Checks that `root` is this suite's (or new) and that every started run was started with the
/// config the suite gives it, then says what each run needs. Writes nothing.
pub fn plan(root: &Path, suite: &Suite) -> Result<Vec<Planned>, RootError> {
    let record = suite.record();
    match SuiteRecord::read(root) {
        Err(e) => return Err(RootError::BadRecord(root.join("suite.json"), e)),
        Ok(Some(old)) => check_same_suite(root, &old, &record)?,
        Ok(None) => {
            let empty = std::fs::read_dir(root).map_or(true, |mut d| d.next().is_none());
            if !empty {
                return Err(RootError::NotASuite {
                    root: root.to_path_buf(),
                });
            }
        }
    }
    let mut planned = Vec::new();
    for (index, (spec, wanted)) in suite.runs.iter().zip(&suite.records).enumerate() {
        let progress = RunProgress::read(root, spec);
        let config_toml = progress.dir.join("config.toml");
        if let Ok(text) = std::fs::read_to_string(&config_toml) {
            let keys = config_differences(&text, wanted);
            if !keys.is_empty() {
                return Err(RootError::OtherConfig {
                    run: progress.dir.clone(),
                    keys,
                });
            }
        }
        if let Some(s) = &progress.state
            && s.state == State::Running
            && status::local_alive(s) == Some(true)
        {
            return Err(RootError::Busy {
                run: progress.dir.clone(),
                pid: s.pid.unwrap_or(0),
            });
        }
        let next = match &progress.checkpoint {
            _ if progress.is_done() => Next::Skip,
            Some((_, steps)) if *steps >= spec.total_steps => Next::Eval,
            Some((_, steps)) => Next::Resume { from: *steps },
            None => Next::New,
        };
        planned.push(Planned {
            index,
            spec: spec.clone(),
            next,
            state: progress.state,
        });
    }
    Ok(planned)
}

/// The old record must be this suite's: same name, every run it has with the same settings
/// (new runs may be added; a run's steps may be raised).
fn check_same_suite(root: &Path, old: &SuiteRecord, new: &SuiteRecord) -> Result<(), RootError> {
    if old.name != new.name {
        return Err(RootError::OtherSuite {
            root: root.to_path_buf(),
            other: old.name.clone(),
            source_name: old.source.clone(),
        });
    }
    let changed = |what: String| RootError::Changed {
        root: root.to_path_buf(),
        name: old.name.clone(),
        what,
    };
    if old.eval != new.eval {
        return Err(changed(format!(
            "evaluation {} episodes {:?} before, {} {:?} now",
            old.eval.episodes, old.eval.mode, new.eval.episodes, new.eval.mode
        )));
    }
    let without_steps = |o: &[String]| -> Vec<String> {
        o.iter()
            .filter(|s| !s.trim_start().starts_with("train.total_steps"))
            .cloned()
            .collect()
    };
    for run in &old.runs {
        let Some(now) = new.runs.iter().find(|r| r.id == run.id) else {
            return Err(changed(format!(
                "run {} is not in the suite any more",
                run.id
            )));
        };
        if now.config != run.config
            || now.seed != run.seed
            || without_steps(&now.overrides) != without_steps(&run.overrides)
        {
            return Err(changed(format!(
                "run {} had config {} with {:?}, now {} with {:?}",
                run.id, run.config, run.overrides, now.config, now.overrides
            )));
        }
        if now.total_steps < run.total_steps {
            return Err(changed(format!(
                "run {} had {} env steps, now {}",
                run.id, run.total_steps, now.total_steps
            )));
        }
    }
    Ok(())
}

/// The dotted keys in which a run's recorded `config.toml` and the suite's config for it differ
/// (`train.total_steps` aside: a suite may raise it); empty where they agree.
fn config_differences(recorded: &str, wanted: &str) -> String {
    let parse = |t: &str| -> Option<toml::Table> {
        let mut c: Config = toml::from_str(t).ok()?;
        c.train.total_steps = 0;
        toml::Table::try_from(c).ok()
    };
    let (Some(a), Some(b)) = (parse(recorded), parse(wanted)) else {
        return "its config.toml is not a config octorm reads".into();
    };
    let mut keys = Vec::new();
    diff_tables("", &a, &b, &mut keys);
    if keys.len() > 6 {
        let more = keys.len() - 6;
        keys.truncate(6);
        keys.push(format!("and {more} more"));
    }
    keys.join(", ")
}

fn diff_tables(prefix: &str, a: &toml::Table, b: &toml::Table, keys: &mut Vec<String>) {
    let names: std::collections::BTreeSet<&String> = a.keys().chain(b.keys()).collect();
    for name in names {
        let dotted = if prefix.is_empty() {
            name.clone()
        } else {
            format!("{prefix}.{name}")
        };
        match (a.get(name), b.get(name)) {
            (Some(toml::Value::Table(x)), Some(toml::Value::Table(y))) => {
                diff_tables(&dotted, x, y, keys)
            }
            (x, y) if x != y => keys.push(dotted),
            _ => {}
        }
    }
}

/// Writes `root/suite.toml` (the suite as resolved) and `root/suite.json` (its record).
pub fn write_record(root: &Path, suite: &Suite) -> Result<(), RootError> {
    let io = |path: PathBuf| move |source| RootError::Io { path, source };
    std::fs::create_dir_all(root.join("runs")).map_err(io(root.join("runs")))?;
    let toml_text = format!(
        "# The suite {} as `octorm suite run` resolved it from {}.\n{}",
        suite.resolved.name,
        suite.source_name,
        toml::to_string_pretty(&suite.resolved).expect("a suite serialises to TOML")
    );
    let json = serde_json::to_vec_pretty(&suite.record()).expect("a record serialises");
    for (name, bytes) in [("suite.toml", toml_text.into_bytes()), ("suite.json", json)] {
        let path = root.join(name);
        let tmp = root.join(format!(".{name}.tmp"));
        std::fs::write(&tmp, bytes).map_err(io(tmp.clone()))?;
        std::fs::rename(&tmp, &path).map_err(io(path))?;
    }
    Ok(())
}

/// A new run's `octorm train` arguments beside `--run-dir` and `--device`: its config and
/// every override.
pub fn new_run_args(spec: &RunSpec) -> Vec<String> {
    let mut args = vec!["--config".to_string(), spec.config.clone()];
    for o in &spec.overrides {
        args.extend(["--set".into(), o.clone()]);
    }
    args
}

/// The arguments of the `octorm train` that takes a run on: a new run with its config and
/// overrides, or `--resume` (raising `train.total_steps` where the suite raised it).
pub fn train_args(root: &Path, p: &Planned, device: &str) -> Vec<String> {
    let dir = status::run_dir(root, &p.spec.id).display().to_string();
    let mut args: Vec<String> = vec!["train".into()];
    match p.next {
        Next::Resume { .. } => args.extend([
            "--resume".into(),
            dir,
            "--set".into(),
            format!("train.total_steps={}", p.spec.total_steps),
        ]),
        _ => {
            args.extend(new_run_args(&p.spec));
            args.extend(["--run-dir".into(), dir]);
        }
    }
    args.extend(["--device".into(), device.into()]);
    args
}

/// `octorm eval`'s flags for the suite's evaluation.
pub fn eval_flags(eval: &EvalSpec) -> Vec<String> {
    vec![
        "--episodes".into(),
        eval.episodes.to_string(),
        match eval.mode {
            EvalMode::Greedy => "--greedy".into(),
            EvalMode::Sampled => "--sampled".into(),
        },
    ]
}

/// The arguments of the `octorm eval` that scores a trained run.
pub fn eval_args(root: &Path, spec: &RunSpec, eval: &EvalSpec, device: &str) -> Vec<String> {
    let mut args = vec![
        "eval".into(),
        "--checkpoint".into(),
        status::run_dir(root, &spec.id).display().to_string(),
    ];
    args.extend(eval_flags(eval));
    args.extend(["--device".into(), device.into()]);
    args
}

/// Removes what a run killed before its first checkpoint left (its config.toml and
/// metrics.jsonl), so that `octorm train --run-dir` starts it again; its train.log is kept.
pub fn clear_unstarted(run_dir: &Path) -> std::io::Result<()> {
    for name in ["config.toml", "metrics.jsonl"] {
        match std::fs::remove_file(run_dir.join(name)) {
            Err(e) if e.kind() != std::io::ErrorKind::NotFound => return Err(e),
            _ => {}
        }
    }
    Ok(())
}

/// Copies the latest checkpoint's `eval.json` to `run_dir/eval.json`, the run's result.
pub fn publish_eval(run_dir: &Path) -> anyhow::Result<()> {
    use anyhow::Context;
    let ckpt = crate::train::checkpoint::resolve(run_dir)?;
    let tmp = run_dir.join(".eval.json.tmp");
    std::fs::copy(ckpt.join("eval.json"), &tmp)
        .with_context(|| format!("cannot copy {}", ckpt.join("eval.json").display()))?;
    std::fs::rename(&tmp, run_dir.join("eval.json"))
        .with_context(|| format!("cannot write {}", run_dir.join("eval.json").display()))
}

/// How the local executor runs.
#[derive(Debug, Clone)]
pub struct LocalOptions {
    /// Runs at once.
    pub jobs: usize,
    /// Compute threads per run (`RAYON_NUM_THREADS`, which burn-flex's and gemm's pools read).
    pub threads: usize,
    pub device: String,
    /// The octorm binary the runs use.
    pub octorm: PathBuf,
}

/// How a local suite run ended.
#[derive(Debug, Clone, Default, PartialEq, Eq)]
pub struct LocalOutcome {
    pub done: Vec<String>,
    pub failed: Vec<String>,
    /// Stopped by a signal, their checkpoints written; the next `suite run` resumes them.
    pub stopped: Vec<String>,
    /// The signal that stopped the suite, if one did.
    pub signal: Option<i32>,
}

enum Phase {
    Train,
    Eval,
}

struct Active {
    planned: Planned,
    phase: Phase,
    child: Child,
}

/// Runs every run of `plan` that is not done, `opts.jobs` at once, each trained then evaluated
/// in child processes whose output goes to the run's `suite.log`. Stops them (one SIGINT each)
/// when [`crate::signals`] records a signal, waits for their checkpoints and returns.
pub fn run_local(
    root: &Path,
    suite: &Suite,
    plan: Vec<Planned>,
    opts: &LocalOptions,
    say: &mut dyn FnMut(&str),
) -> anyhow::Result<LocalOutcome> {
    let mut queue: VecDeque<Planned> = plan.into_iter().filter(|p| p.next != Next::Skip).collect();
    let mut active: Vec<Active> = Vec::new();
    let mut outcome = LocalOutcome::default();
    let mut forwarded = false;
    loop {
        if let Some(signal) = crate::signals::received()
            && !forwarded
        {
            forwarded = true;
            outcome.signal = Some(signal);
            for p in queue.drain(..) {
                say(&format!("{}: not started (stopping)", p.spec.id));
            }
            for a in &active {
                interrupt(&a.child);
            }
        }
        while !forwarded && active.len() < opts.jobs.max(1) {
            let Some(p) = queue.pop_front() else { break };
            let run_dir = status::run_dir(root, &p.spec.id);
            std::fs::create_dir_all(&run_dir)?;
            let (phase, args, what) = match p.next {
                Next::Eval => (
                    Phase::Eval,
                    eval_args(root, &p.spec, &suite.resolved.eval, &opts.device),
                    "evaluating".to_string(),
                ),
                Next::Resume { from } => (
                    Phase::Train,
                    train_args(root, &p, &opts.device),
                    format!("resuming at env step {from} of {}", p.spec.total_steps),
                ),
                _ => {
                    clear_unstarted(&run_dir)?;
                    (
                        Phase::Train,
                        train_args(root, &p, &opts.device),
                        format!("training ({} env steps)", p.spec.total_steps),
                    )
                }
            };
            say(&format!("{}: {what}", p.spec.id));
            let child = spawn(opts, &run_dir, &args)?;
            running(&run_dir, &child)?;
            active.push(Active {
                planned: p,
                phase,
                child,
            });
        }
        if active.is_empty() {
            break;
        }
        let mut i = 0;
        while i < active.len() {
            let Some(exit) = active[i].child.try_wait()? else {
                i += 1;
                continue;
            };
            let a = &mut active[i];
            let run_dir = status::run_dir(root, &a.planned.spec.id);
            let id = a.planned.spec.id.clone();
            let code = exit.code().unwrap_or(-1);
            let stopped = code == 130 || code == 143 || exit.code().is_none();
            match (&a.phase, code) {
                (Phase::Train, 0) if !forwarded => {
                    say(&format!("{id}: evaluating"));
                    let args = eval_args(root, &a.planned.spec, &suite.resolved.eval, &opts.device);
                    a.child = spawn(opts, &run_dir, &args)?;
                    a.phase = Phase::Eval;
                    running(&run_dir, &a.child)?;
                    i += 1;
                    continue;
                }
                (Phase::Eval, 0) => {
                    publish_eval(&run_dir)?;
                    finish(&run_dir, State::Done, Some(0), "")?;
                    let summary = RunProgress::read(root, &a.planned.spec)
                        .eval
                        .map_or(String::new(), |e| {
                            format!(": mean return {:.2} ± {:.2}", e.mean_return, e.std_return)
                        });
                    say(&format!("{id}: done{summary}"));
                    outcome.done.push(id);
                }
                (Phase::Train, 0) => {
                    finish(
                        &run_dir,
                        State::Stopped,
                        Some(0),
                        "trained; the evaluation was not started",
                    )?;
                    say(&format!(
                        "{id}: trained; evaluation left for the next suite run"
                    ));
                    outcome.stopped.push(id);
                }
                _ if stopped => {
                    finish(&run_dir, State::Stopped, Some(code), "stopped by a signal")?;
                    say(&format!("{id}: stopped; the next suite run resumes it"));
                    outcome.stopped.push(id);
                }
                (phase, _) => {
                    let what = match phase {
                        Phase::Train => "train",
                        Phase::Eval => "eval",
                    };
                    let message = format!("octorm {what} exited with {code}");
                    finish(&run_dir, State::Failed, Some(code), &message)?;
                    say(&format!(
                        "{id}: failed ({message}); see {}",
                        run_dir.join("suite.log").display()
                    ));
                    outcome.failed.push(id);
                }
            }
            active.swap_remove(i);
        }
        std::thread::sleep(Duration::from_millis(100));
    }
    Ok(outcome)
}

fn spawn(opts: &LocalOptions, run_dir: &Path, args: &[String]) -> anyhow::Result<Child> {
    use anyhow::Context;
    let log_path = run_dir.join("suite.log");
    let log = std::fs::OpenOptions::new()
        .create(true)
        .append(true)
        .open(&log_path)
        .with_context(|| format!("cannot open {}", log_path.display()))?;
    {
        use std::io::Write;
        let mut l = &log;
        writeln!(l, "\n$ octorm {}", args.join(" "))?;
    }
    let mut cmd = Command::new(&opts.octorm);
    cmd.args(args)
        .env("RAYON_NUM_THREADS", opts.threads.max(1).to_string())
        .stdin(Stdio::null())
        .stdout(log.try_clone()?)
        .stderr(log);
    #[cfg(unix)]
    {
        use std::os::unix::process::CommandExt;
        cmd.process_group(0);
    }
    cmd.spawn()
        .with_context(|| format!("cannot start {}", opts.octorm.display()))
}

fn running(run_dir: &Path, child: &Child) -> std::io::Result<()> {
    let mut s = RunState::new(State::Running, "local");
    s.pid = Some(child.id());
    s.write(run_dir)
}

fn finish(run_dir: &Path, state: State, code: Option<i32>, message: &str) -> std::io::Result<()> {
    let mut s = RunState::new(state, "local");
    s.exit_code = code;
    s.message = message.into();
    s.write(run_dir)
}

#[cfg(unix)]
fn interrupt(child: &Child) {
    // SAFETY: kill(2) on a child we started and have not reaped, so the pid is still ours.
    unsafe {
        libc::kill(child.id() as libc::pid_t, libc::SIGINT);
    }
}

#[cfg(not(unix))]
fn interrupt(_child: &Child) {}
