//! The Slurm executor: one sbatch array script for the runs that are not done, written into the
//! suite's directory for people to read (and adapt), and submitted with `sbatch`.
//!
//! Each array task is one run: `octorm train` (resumed from the run's latest checkpoint when it
//! has one) then `octorm eval`, with `state.json` written as it goes. Two ways a task stops
//! early, both leaving a checkpoint:
//! - `scancel` (and preemption) sends SIGTERM to every process of the task: octorm checkpoints
//!   and exits 143, the task records `stopped`, and the next `suite run` resubmits it;
//! - `--signal=B:USR1@<secs>` sends USR1 to the script that long before the time limit: it
//!   passes SIGTERM on to octorm, waits for the checkpoint and requeues itself
//!   (`scontrol requeue`, which `--requeue` allows), so the task goes on where it stopped.
//!
//! octorm itself only handles SIGINT and SIGTERM ([`crate::signals`]); USR1 goes to the script
//! alone (`B:`) because otherwise octorm would see it as well as the script's SIGTERM, and a
//! second signal stops octorm without its checkpoint.

use super::executor::{Next, Planned, eval_flags, new_run_args};
use super::file::Suite;
use super::status::{RunState, State};
use std::collections::BTreeSet;
use std::fmt::Write as _;
use std::path::{Path, PathBuf};
use std::process::{Command, Stdio};
use std::time::{Duration, Instant};

/// The sbatch settings of the array.
#[derive(Debug, Clone, Default)]
pub struct SlurmOptions {
    pub partition: Option<String>,
    pub account: Option<String>,
    /// `--time`, as sbatch takes it (`24:00:00`, `2-00:00:00`).
    pub time: Option<String>,
    /// `--gres`, e.g. `gpu:1`.
    pub gres: Option<String>,
    pub cpus_per_task: u32,
    /// `--mem`, e.g. `32G`.
    pub mem: Option<String>,
    /// At most this many tasks at once (`--array=...%N`).
    pub max_parallel: Option<usize>,
    /// Seconds before the time limit at which the task checkpoints and requeues itself.
    pub signal_before: u32,
    /// `#SBATCH --requeue`.
    pub requeue: bool,
    /// More `#SBATCH` lines, as given (`--qos=high`, or the whole `#SBATCH --qos=high` line).
    pub extra: Vec<String>,
    pub device: String,
    /// The octorm binary the tasks run.
    pub octorm: PathBuf,
}

#[derive(Debug, thiserror::Error)]
pub enum SlurmError {
    #[error(
        "`{0}` is not on PATH, so this machine cannot submit to Slurm: run this on a login node of the cluster (check with `command -v sbatch`), or use --executor local"
    )]
    NotInstalled(&'static str),
    #[error(
        "the Slurm controller does not answer (`{command}`: {said}); check it with `scontrol ping` and `sinfo`, and that SLURM_CONF points at the cluster's slurm.conf"
    )]
    NoController { command: String, said: String },
    #[error("sbatch refused the script {script}: {said}")]
    Refused { script: PathBuf, said: String },
    #[error("cannot run `{command}`")]
    Spawn {
        command: String,
        #[source]
        source: std::io::Error,
    },
    #[error("cannot write {path}")]
    Io {
        path: PathBuf,
        #[source]
        source: std::io::Error,
    },
}

/// The path of the script in the suite's directory.
pub fn script_path(root: &Path, suite: &Suite) -> PathBuf {
    root.join(format!("{}.sbatch", suite.resolved.name))
}

/// Single-quotes `s` for bash where it needs it.
fn quote(s: &str) -> String {
    if !s.is_empty()
        && s.chars()
            .all(|c| c.is_ascii_alphanumeric() || "-_./=:,+@%".contains(c))
    {
        s.to_string()
    } else {
        format!("'{}'", s.replace('\'', r"'\''"))
    }
}

fn words(args: &[String]) -> String {
    args.iter().map(|a| quote(a)).collect::<Vec<_>>().join(" ")
}

/// The sbatch array script for the runs in `todo` (their suite indices are the array's task
/// ids); every run of the suite has its case, so the script can be resubmitted by hand with
/// another `--array`.
pub fn script(
    root: &Path,
    suite: &Suite,
    plan: &[Planned],
    todo: &[usize],
    opts: &SlurmOptions,
) -> String {
    let root_s = root.display().to_string();
    let mut s = String::new();
    let name = &suite.resolved.name;
    let _ = writeln!(s, "#!/bin/bash");
    let _ = writeln!(
        s,
        "# The suite `{name}` (from {}) as a Slurm job array, written by\n# `octorm suite run --executor slurm`: one array task per run, each `octorm train` (resumed\n# from the run's latest checkpoint when it has one) then `octorm eval`.\n# `octorm suite status {root_s}` reads what the tasks write. To resubmit by hand:\n# `sbatch --array=0-{} {}` (finished runs train no further).",
        suite.source_name,
        suite.runs.len().saturating_sub(1),
        quote(&script_path(root, suite).display().to_string()),
    );
    let array: Vec<String> = todo.iter().map(usize::to_string).collect();
    let mut array = array.join(",");
    if let Some(n) = opts.max_parallel {
        array.push_str(&format!("%{n}"));
    }
    let _ = writeln!(s, "#SBATCH --job-name=octorm-{name}");
    let _ = writeln!(s, "#SBATCH --array={array}");
    let _ = writeln!(s, "#SBATCH --output={root_s}/slurm/%A_%a.out");
    // A requeued task appends to its log instead of starting it again.
    let _ = writeln!(s, "#SBATCH --open-mode=append");
    let _ = writeln!(s, "#SBATCH --cpus-per-task={}", opts.cpus_per_task.max(1));
    for (flag, value) in [
        ("partition", &opts.partition),
        ("account", &opts.account),
        ("time", &opts.time),
        ("gres", &opts.gres),
        ("mem", &opts.mem),
    ] {
        if let Some(v) = value {
            let _ = writeln!(s, "#SBATCH --{flag}={v}");
        }
    }
    if opts.requeue {
        let _ = writeln!(
            s,
            "# A preempted or requeued task starts again and resumes from its checkpoint."
        );
        let _ = writeln!(s, "#SBATCH --requeue");
    }
    let _ = writeln!(
        s,
        "# USR1 to this script {} s before the time limit: octorm checkpoints and the task requeues.",
        opts.signal_before
    );
    let _ = writeln!(s, "#SBATCH --signal=B:USR1@{}", opts.signal_before);
    for line in &opts.extra {
        let line = line.trim();
        if line.starts_with("#SBATCH") {
            let _ = writeln!(s, "{line}");
        } else {
            let _ = writeln!(s, "#SBATCH {line}");
        }
    }
    let eval = eval_flags(&suite.resolved.eval);
    let _ = write!(
        s,
        r#"
set -u
OCTORM={octorm}
ROOT={root}
DEVICE={device}
# Each run's compute threads: the CPUs Slurm gave the task.
export RAYON_NUM_THREADS=${{SLURM_CPUS_PER_TASK:-1}}

# The suite's overrides, given to every new run.
SUITE=(
{suite_sets})

# The runs: ID, planned env steps, and the arguments of a new run's `octorm train`.
case "$SLURM_ARRAY_TASK_ID" in
"#,
        octorm = quote(&opts.octorm.display().to_string()),
        root = quote(&root_s),
        device = quote(&opts.device),
        suite_sets = suite
            .resolved
            .overrides
            .iter()
            .map(|o| format!("  --set {}\n", quote(o)))
            .collect::<String>(),
    );
    for p in plan {
        let _ = writeln!(
            s,
            "  {}) ID={} TOTAL={}\n     NEW=({}) ;;",
            p.index,
            quote(&p.spec.id),
            p.spec.total_steps,
            new_run_words(suite, &p.spec)
        );
    }
    let _ = write!(
        s,
        r#"  *) echo "octorm suite: no run for array task $SLURM_ARRAY_TASK_ID" >&2; exit 1 ;;
esac
RUN=$ROOT/runs/$ID
JOB=${{SLURM_ARRAY_JOB_ID}}_${{SLURM_ARRAY_TASK_ID}}
EVAL=({eval})

# runs/$ID/state.json, which `octorm suite status` reads.
state() {{
  printf '{{"state": "%s", "executor": "slurm", "job_id": "%s", "host": "%s", "updated": %s, "exit_code": %s, "message": "%s"}}\n' \
    "$1" "$JOB" "$(hostname)" "$(date +%s)" "${{2:-null}}" "${{3:-}}" >"$RUN/.state.json.$$" &&
    mv "$RUN/.state.json.$$" "$RUN/state.json"
}}

# octorm runs in the background so that this script can take USR1 and pass it on as SIGTERM,
# then wait for the checkpoint. scancel's SIGTERM reaches octorm itself, so the script only
# waits then (passing it on would be a second signal, which stops octorm without a checkpoint).
requeue=0
pid=
run() {{
  "$OCTORM" "$@" &
  pid=$!
  while :; do wait "$pid"; code=$?; kill -0 "$pid" 2>/dev/null || break; done
  wait "$pid" 2>/dev/null; again=$?
  [ "$again" -ne 127 ] && code=$again
  return "$code"
}}
trap 'requeue=1; [ -n "$pid" ] && kill -TERM "$pid" 2>/dev/null' USR1
trap 'echo "octorm suite: SIGTERM, waiting for octorm to write its checkpoint"' TERM

mkdir -p "$RUN"
state running
echo "octorm suite: run $ID, task $JOB on $(hostname), restart ${{SLURM_RESTART_COUNT:-0}}"
latest=$(cat "$RUN/checkpoints/latest" 2>/dev/null || true)
code=0
if [ -n "$latest" ]; then
  steps=$((10#${{latest#step-}}))
  if [ "$steps" -lt "$TOTAL" ]; then
    echo "octorm suite: resuming from $latest"
    run train --resume "$RUN" --set "train.total_steps=$TOTAL" --device "$DEVICE"; code=$?
  fi
else
  # A task killed before the run's first checkpoint left nothing to resume from.
  rm -f "$RUN/config.toml" "$RUN/metrics.jsonl"
  run train "${{NEW[@]}}" --run-dir "$RUN" --device "$DEVICE"; code=$?
fi
if [ "$code" -eq 0 ] && [ "$requeue" -eq 0 ]; then
  run eval --checkpoint "$RUN" "${{EVAL[@]}}" --device "$DEVICE"; code=$?
fi
if [ "$code" -eq 0 ] && [ "$requeue" -eq 0 ]; then
  latest=$(cat "$RUN/checkpoints/latest")
  cp "$RUN/checkpoints/$latest/eval.json" "$RUN/.eval.json.$$" && mv "$RUN/.eval.json.$$" "$RUN/eval.json"
  state done 0
elif [ "$requeue" -eq 1 ]; then
  state queued "$code" "checkpointed before the time limit and requeued"
  scontrol requeue "$JOB"
elif [ "$code" -eq 130 ] || [ "$code" -eq 143 ]; then
  state stopped "$code" "stopped by a signal; the next suite run resumes it"
else
  state failed "$code" "octorm exited with $code; see $ROOT/slurm/$JOB.out"
fi
exit "$code"
"#,
        eval = words(&eval)
    );
    s
}

/// A new run's `octorm train` arguments in the script: the suite's overrides as `${SUITE[@]}`,
/// then the run's own.
fn new_run_words(suite: &Suite, spec: &super::file::RunSpec) -> String {
    let common = &suite.resolved.overrides;
    if !common.is_empty() && spec.overrides.starts_with(common) {
        let mut own = vec!["--config".to_string(), spec.config.clone()];
        let mut text = words(&own);
        text.push_str(" \"${SUITE[@]}\"");
        own.clear();
        for o in &spec.overrides[common.len()..] {
            own.extend(["--set".into(), o.clone()]);
        }
        if !own.is_empty() {
            text.push(' ');
            text.push_str(&words(&own));
        }
        text
    } else {
        words(&new_run_args(spec))
    }
}

/// `name`'s path on PATH, if it is there.
pub fn on_path(name: &str) -> Option<PathBuf> {
    let path = std::env::var_os("PATH")?;
    std::env::split_paths(&path)
        .map(|d| d.join(name))
        .find(|p| p.is_file())
}

/// Runs a Slurm client command with a deadline (a client retries an absent controller for its
/// MessageTimeout and more); `Err(said)` when it fails or takes too long.
fn client(program: &str, args: &[&str], deadline: Duration) -> Result<String, String> {
    let mut child = Command::new(program)
        .args(args)
        .stdin(Stdio::null())
        .stdout(Stdio::piped())
        .stderr(Stdio::piped())
        .spawn()
        .map_err(|e| e.to_string())?;
    let start = Instant::now();
    loop {
        if let Some(status) = child.try_wait().map_err(|e| e.to_string())? {
            let out = child.wait_with_output().map_err(|e| e.to_string())?;
            let text = |b: &[u8]| String::from_utf8_lossy(b).trim().to_string();
            return if status.success() {
                Ok(text(&out.stdout))
            } else {
                let said = [text(&out.stderr), text(&out.stdout)].join(" ");
                Err(format!("{} ({status})", said.trim()))
            };
        }
        if start.elapsed() > deadline {
            let _ = child.kill();
            let _ = child.wait();
            return Err(format!("no answer in {} s", deadline.as_secs()));
        }
        std::thread::sleep(Duration::from_millis(100));
    }
}

/// Checks that sbatch is there and the controller answers.
pub fn check_cluster() -> Result<(), SlurmError> {
    for tool in ["sbatch", "scontrol", "squeue"] {
        if on_path(tool).is_none() {
            return Err(SlurmError::NotInstalled(tool));
        }
    }
    client("scontrol", &["ping"], Duration::from_secs(30))
        .and_then(|out| {
            if out.contains("DOWN") {
                Err(out)
            } else {
                Ok(())
            }
        })
        .map_err(|said| SlurmError::NoController {
            command: "scontrol ping".into(),
            said,
        })
}

/// The job ids (`<array job>_<task>`, and plain ones) Slurm still has queued or running for
/// this user; `None` where squeue cannot say.
pub fn active_jobs() -> Option<BTreeSet<String>> {
    on_path("squeue")?;
    let out = client(
        "squeue",
        &["--me", "-h", "-r", "-o", "%i"],
        Duration::from_secs(30),
    )
    .ok()?;
    Some(out.lines().map(|l| l.trim().to_string()).collect())
}

/// Whether a run's Slurm task is alive, for the status table: `None` where unknown.
pub fn alive(active: &Option<BTreeSet<String>>, s: &RunState) -> Option<bool> {
    let job = s.job_id.as_ref()?;
    active.as_ref().map(|a| a.contains(job))
}

/// The runs to submit: not done, and not queued or running in Slurm already.
pub fn to_submit(plan: &[Planned], active: &Option<BTreeSet<String>>) -> Vec<usize> {
    plan.iter()
        .filter(|p| p.next != Next::Skip)
        .filter(|p| {
            let busy = p.state.as_ref().is_some_and(|s| {
                matches!(s.state, State::Queued | State::Running) && alive(active, s) == Some(true)
            });
            !busy
        })
        .map(|p| p.index)
        .collect()
}

/// Writes the script and submits it held, records each task as queued with its job id, then
/// releases the array (so no task can start before its state says queued and overwrite a
/// later `running`). Returns the array's job id.
pub fn submit(
    root: &Path,
    suite: &Suite,
    plan: &[Planned],
    todo: &[usize],
    script_text: &str,
) -> Result<String, SlurmError> {
    let io = |path: &Path| {
        let path = path.to_path_buf();
        move |source| SlurmError::Io { path, source }
    };
    let path = script_path(root, suite);
    std::fs::create_dir_all(root.join("slurm")).map_err(io(&root.join("slurm")))?;
    std::fs::write(&path, script_text).map_err(io(&path))?;
    let path_s = path.display().to_string();
    let out = client(
        "sbatch",
        &["--parsable", "--hold", &path_s],
        Duration::from_secs(60),
    )
    .map_err(|said| SlurmError::Refused {
        script: path.clone(),
        said,
    })?;
    let job = out.split(';').next().unwrap_or("").trim().to_string();
    for p in plan.iter().filter(|p| todo.contains(&p.index)) {
        let dir = super::status::run_dir(root, &p.spec.id);
        let mut s = RunState::new(State::Queued, "slurm");
        s.job_id = Some(format!("{job}_{}", p.index));
        s.write(&dir).map_err(io(&dir))?;
    }
    client("scontrol", &["release", &job], Duration::from_secs(30)).map_err(|said| {
        SlurmError::NoController {
            command: format!("scontrol release {job}"),
            said,
        }
    })?;
    Ok(job)
}
