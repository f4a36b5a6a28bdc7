//! Where each run of a suite stands, read from its run directory: `state.json` (written by the
//! executor, or by the Slurm task itself), the latest checkpoint's `meta.json` (env steps) and
//! `eval.json` (the final evaluation); and the table `octorm suite status` prints.

use super::file::{RunSpec, SuiteRecord};
use serde::{Deserialize, Serialize};
use std::fmt::Write as _;
use std::path::{Path, PathBuf};

/// What a run is doing, as `state.json` says.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum State {
    /// Nothing has started it yet.
    Pending,
    /// Submitted to Slurm, not started.
    Queued,
    /// Training or evaluating.
    Running,
    /// Stopped by a signal with its checkpoint written; the next `suite run` resumes it.
    Stopped,
    /// Trained and evaluated: `eval.json` is there.
    Done,
    /// Training or evaluation exited with an error (the run's `suite.log` says which).
    Failed,
}

impl State {
    pub fn name(self) -> &'static str {
        match self {
            State::Pending => "pending",
            State::Queued => "queued",
            State::Running => "running",
            State::Stopped => "stopped",
            State::Done => "done",
            State::Failed => "failed",
        }
    }
}

/// `runs/<id>/state.json`. The Slurm task writes it from bash, so the fields are flat.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct RunState {
    pub state: State,
    /// `local` or `slurm`.
    #[serde(default)]
    pub executor: String,
    /// The Slurm array task, `<array job>_<task>`.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub job_id: Option<String>,
    /// The process running it (local), and where.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub pid: Option<u32>,
    #[serde(default)]
    pub host: String,
    /// Seconds since the Unix epoch.
    #[serde(default)]
    pub updated: u64,
    /// The exit code of the step that ended it.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub exit_code: Option<i32>,
    #[serde(default, skip_serializing_if = "String::is_empty")]
    pub message: String,
}

impl RunState {
    pub fn new(state: State, executor: &str) -> Self {
        Self {
            state,
            executor: executor.into(),
            job_id: None,
            pid: None,
            host: hostname(),
            updated: now(),
            exit_code: None,
            message: String::new(),
        }
    }

    /// Reads `run_dir/state.json`; `None` where there is none or it cannot be read (a run that
    /// never started).
    pub fn read(run_dir: &Path) -> Option<Self> {
        let text = std::fs::read_to_string(run_dir.join("state.json")).ok()?;
        serde_json::from_str(&text).ok()
    }

    /// Writes `run_dir/state.json` through a rename, so a reader never sees half of it.
    pub fn write(&self, run_dir: &Path) -> std::io::Result<()> {
        std::fs::create_dir_all(run_dir)?;
        let tmp = run_dir.join(format!(".state.json.{}", std::process::id()));
        std::fs::write(&tmp, serde_json::to_vec_pretty(self)?)?;
        std::fs::rename(&tmp, run_dir.join("state.json"))
    }
}

pub fn now() -> u64 {
    std::time::SystemTime::now()
        .duration_since(std::time::UNIX_EPOCH)
        .map_or(0, |d| d.as_secs())
}

pub fn hostname() -> String {
    std::fs::read_to_string("/proc/sys/kernel/hostname")
        .map(|h| h.trim().to_string())
        .or_else(|_| std::env::var("HOSTNAME"))
        .unwrap_or_default()
}

/// `eval.json`'s fields the table shows.
#[derive(Debug, Clone, PartialEq, Deserialize)]
pub struct EvalSummary {
    pub env_steps: u64,
    pub episodes: u64,
    pub mean_return: f64,
    pub std_return: f64,
    #[serde(default)]
    pub human_normalised_score: Option<f64>,
}

/// One run as its directory shows it.
#[derive(Debug, Clone)]
pub struct RunProgress {
    pub spec: RunSpec,
    pub dir: PathBuf,
    pub state: Option<RunState>,
    /// The latest checkpoint and its env step.
    pub checkpoint: Option<(PathBuf, u64)>,
    /// `runs/<id>/eval.json`, the run's final evaluation.
    pub eval: Option<EvalSummary>,
}

impl RunProgress {
    pub fn read(root: &Path, spec: &RunSpec) -> Self {
        let dir = run_dir(root, &spec.id);
        let checkpoint = crate::train::checkpoint::resolve(&dir).ok().and_then(|c| {
            let steps = crate::train::checkpoint::load_meta(&c).ok()?.env_steps;
            Some((c, steps))
        });
        let eval = std::fs::read_to_string(dir.join("eval.json"))
            .ok()
            .and_then(|t| serde_json::from_str(&t).ok());
        Self {
            spec: spec.clone(),
            state: RunState::read(&dir),
            dir,
            checkpoint,
            eval,
        }
    }

    /// Trained to its planned steps and evaluated there.
    pub fn is_done(&self) -> bool {
        self.eval
            .as_ref()
            .is_some_and(|e| e.env_steps >= self.spec.total_steps)
    }

    /// The state to show: `done` from the files whatever state.json says, `running` only where
    /// its process or Slurm job is alive (`alive`), else `stopped`.
    pub fn shown_state(&self, alive: &dyn Fn(&RunState) -> Option<bool>) -> State {
        if self.is_done() {
            return State::Done;
        }
        match &self.state {
            None => State::Pending,
            Some(s) if matches!(s.state, State::Running | State::Queued) => match alive(s) {
                Some(false) if self.checkpoint.is_some() => State::Stopped,
                Some(false) => State::Pending,
                _ => s.state,
            },
            Some(s) if s.state == State::Done => State::Stopped,
            Some(s) => s.state,
        }
    }
}

/// `root/runs/<id>`.
pub fn run_dir(root: &Path, id: &str) -> PathBuf {
    root.join("runs").join(id)
}

/// Whether a local run's process is alive: `None` (unknown) for another host's or without a
/// pid.
pub fn local_alive(s: &RunState) -> Option<bool> {
    if s.executor != "local" || s.host != hostname() {
        return None;
    }
    let pid = s.pid?;
    Some(pid_alive(pid))
}

#[cfg(unix)]
pub fn pid_alive(pid: u32) -> bool {
    // SAFETY: signal 0 checks that the process exists without touching it.
    let r = unsafe { libc::kill(pid as libc::pid_t, 0) };
    r == 0 || std::io::Error::last_os_error().raw_os_error() == Some(libc::EPERM)
}

#[cfg(not(unix))]
pub fn pid_alive(_pid: u32) -> bool {
    true
}

/// The status table: one line a run, then a count per state.
pub fn table(
    record: &SuiteRecord,
    runs: &[RunProgress],
    alive: &dyn Fn(&RunState) -> Option<bool>,
) -> String {
    let mut rows = vec![[
        "run".to_string(),
        "state".into(),
        "job".into(),
        "env steps".into(),
        "last eval".into(),
    ]];
    let mut counts = std::collections::BTreeMap::new();
    for r in runs {
        let state = r.shown_state(alive);
        *counts.entry(state.name()).or_insert(0) += 1;
        let steps = r.checkpoint.as_ref().map_or(0, |(_, s)| *s);
        let eval = r.eval.as_ref().map_or("-".to_string(), |e| {
            let hns = e
                .human_normalised_score
                .map_or(String::new(), |h| format!(", HNS {h:.3}"));
            format!(
                "{:.2} ± {:.2} over {} at step {}{hns}",
                e.mean_return, e.std_return, e.episodes, e.env_steps
            )
        });
        let mut state_text = state.name().to_string();
        if let Some(code) = r.state.as_ref().and_then(|s| s.exit_code)
            && state == State::Failed
        {
            state_text.push_str(&format!(" (exit {code})"));
        }
        rows.push([
            r.spec.id.clone(),
            state_text,
            r.state
                .as_ref()
                .and_then(|s| s.job_id.clone())
                .unwrap_or_else(|| "-".into()),
            format!("{steps}/{}", r.spec.total_steps),
            eval,
        ]);
    }
    let widths: Vec<usize> = (0..5)
        .map(|c| rows.iter().map(|r| r[c].chars().count()).max().unwrap_or(0))
        .collect();
    let mut out = format!("suite {} ({} runs)\n", record.name, runs.len());
    for row in &rows {
        let mut line = String::new();
        for (c, cell) in row.iter().enumerate() {
            let pad = widths[c] - cell.chars().count();
            if c == 3 {
                let _ = write!(line, "{}{cell}  ", " ".repeat(pad));
            } else if c + 1 == row.len() {
                line.push_str(cell);
            } else {
                let _ = write!(line, "{cell}{}  ", " ".repeat(pad));
            }
        }
        out.push_str(line.trim_end());
        out.push('\n');
    }
    let summary: Vec<String> = counts.iter().map(|(s, n)| format!("{n} {s}")).collect();
    let _ = writeln!(out, "{}", summary.join(", "));
    out
}
