//! A run's directory: the resolved config, `metrics.jsonl`, a human-readable `train.log` and
//! `checkpoints/`.

use serde_json::{Map, Value};
use std::fs::{File, OpenOptions};
use std::io::{BufWriter, Write};
use std::path::{Path, PathBuf};

/// An open run directory.
pub struct RunDir {
    pub path: PathBuf,
    metrics: BufWriter<File>,
    log: BufWriter<File>,
}

#[derive(Debug, thiserror::Error)]
#[error("run directory {path}: {what}")]
pub struct RunDirError {
    pub path: PathBuf,
    pub what: String,
    #[source]
    pub source: Option<std::io::Error>,
}

fn io_err(path: &Path, what: &str) -> impl FnOnce(std::io::Error) -> RunDirError {
    let path = path.to_path_buf();
    let what = what.to_string();
    move |source| RunDirError {
        path,
        what,
        source: Some(source),
    }
}

/// `YYYYmmdd-HHMMSS` in UTC, for run names.
pub fn timestamp() -> String {
    let secs = std::time::SystemTime::now()
        .duration_since(std::time::UNIX_EPOCH)
        .map_or(0, |d| d.as_secs());
    let (days, rem) = (secs / 86_400, secs % 86_400);
    // Civil date from days since 1970-01-01 (Howard Hinnant's algorithm).
    let z = days as i64 + 719_468;
    let era = z.div_euclid(146_097);
    let doe = z - era * 146_097;
    let yoe = (doe - doe / 1460 + doe / 36_524 - doe / 146_096) / 365;
    let doy = doe - (365 * yoe + yoe / 4 - yoe / 100);
    let mp = (5 * doy + 2) / 153;
    let d = doy - (153 * mp + 2) / 5 + 1;
    let m = if mp < 10 { mp + 3 } else { mp - 9 };
    let y = yoe + era * 400 + i64::from(m <= 2);
    format!(
        "{y:04}{m:02}{d:02}-{:02}{:02}{:02}",
        rem / 3600,
        rem % 3600 / 60,
        rem % 60
    )
}

/// Claims a new directory under `root` for a run named `base`: `root/base`, or where another
/// run took that already (two seeds started in the same second), `root/base-2`, `base-3`, ...
/// Each name is claimed by creating the directory, which only one process can do, so runs
/// started together never share one.
pub fn claim_new(root: &Path, base: &str) -> Result<PathBuf, RunDirError> {
    std::fs::create_dir_all(root).map_err(io_err(root, "cannot create"))?;
    for n in 1u32.. {
        let path = if n == 1 {
            root.join(base)
        } else {
            root.join(format!("{base}-{n}"))
        };
        match std::fs::create_dir(&path) {
            Ok(()) => return Ok(path),
            Err(e) if e.kind() == std::io::ErrorKind::AlreadyExists => continue,
            Err(e) => return Err(io_err(&path, "cannot create")(e)),
        }
    }
    unreachable!("some suffix is free")
}

/// Drops the lines of `run`'s `metrics.jsonl` after env step `step` (those a run wrote after
/// its last checkpoint before it was killed, which its resume writes again) and a torn last
/// line; returns how many lines went. The file is replaced whole, by a rename, so a crash here
/// leaves either file.
pub fn truncate_metrics(run: &Path, step: u64) -> Result<usize, RunDirError> {
    let path = run.join("metrics.jsonl");
    let Ok(text) = std::fs::read_to_string(&path) else {
        return Ok(0);
    };
    let mut kept = String::with_capacity(text.len());
    let mut dropped = 0;
    for line in text.split_inclusive('\n') {
        let torn = !line.ends_with('\n');
        let later = serde_json::from_str::<Value>(line.trim_end())
            .ok()
            .and_then(|v| v.get("step").and_then(Value::as_u64))
            .is_some_and(|s| s > step);
        if torn || later {
            dropped += 1;
        } else {
            kept.push_str(line);
        }
    }
    if dropped > 0 {
        write_replacing(&path, &kept).map_err(io_err(run, "cannot rewrite metrics.jsonl"))?;
    }
    Ok(dropped)
}

/// Writes `text` to `path` through a temporary file and a rename.
fn write_replacing(path: &Path, text: &str) -> std::io::Result<()> {
    let tmp = path.with_extension("tmp");
    std::fs::write(&tmp, text)?;
    std::fs::rename(&tmp, path)
}

impl RunDir {
    /// Creates a new run directory (failing if it already holds a run) and writes the resolved
    /// config into it. The config file is created only if absent, so of two runs given the same
    /// directory at once one fails instead of both writing into it.
    pub fn create(path: &Path, resolved_config: &str) -> Result<Self, RunDirError> {
        let taken = || RunDirError {
            path: path.to_path_buf(),
            what: "already holds a run; use --resume to continue it, or another --run-dir".into(),
            source: None,
        };
        if path.join("config.toml").exists() {
            return Err(taken());
        }
        std::fs::create_dir_all(path.join("checkpoints")).map_err(io_err(path, "cannot create"))?;
        let mut file = match OpenOptions::new()
            .write(true)
            .create_new(true)
            .open(path.join("config.toml"))
        {
            Ok(f) => f,
            Err(e) if e.kind() == std::io::ErrorKind::AlreadyExists => return Err(taken()),
            Err(e) => return Err(io_err(path, "cannot write config.toml")(e)),
        };
        file.write_all(resolved_config.as_bytes())
            .map_err(io_err(path, "cannot write config.toml"))?;
        Self::open(path)
    }

    /// Opens an existing run directory to append to it (resume).
    pub fn open(path: &Path) -> Result<Self, RunDirError> {
        let append = |name: &str| {
            OpenOptions::new()
                .create(true)
                .append(true)
                .open(path.join(name))
                .map(BufWriter::new)
                .map_err(io_err(path, &format!("cannot open {name}")))
        };
        let log = append("train.log")?;
        // Every `info` and above of the process goes into train.log while the run is open.
        if let Ok(f) = log.get_ref().try_clone() {
            crate::logging::set_run_log(Some(f));
        }
        Ok(Self {
            path: path.to_path_buf(),
            metrics: append("metrics.jsonl")?,
            log,
        })
    }

    /// Replaces the run's `config.toml` with `resolved`, the config a resume trains with.
    pub fn rewrite_config(&self, resolved: &str) -> Result<(), RunDirError> {
        write_replacing(&self.path.join("config.toml"), resolved)
            .map_err(io_err(&self.path, "cannot rewrite config.toml"))
    }

    pub fn checkpoints(&self) -> PathBuf {
        self.path.join("checkpoints")
    }

    /// Appends one JSON line `{"step": .., "kind": .., <values>}` to metrics.jsonl.
    pub fn metrics(&mut self, step: u64, kind: &str, values: &[(&str, f64)]) {
        let mut m = Map::new();
        m.insert("step".into(), Value::from(step));
        m.insert("kind".into(), Value::from(kind));
        for (k, v) in values {
            // JSON has no NaN: a non-finite value is written as null.
            let v = serde_json::Number::from_f64(*v).map_or(Value::Null, Value::Number);
            m.insert((*k).to_string(), v);
        }
        let _ = writeln!(self.metrics, "{}", Value::Object(m));
        let _ = self.metrics.flush();
    }

    /// Logs a line of the run (`info`): into train.log, and on stderr with `--verbose`. Without
    /// a `tracing` subscriber (octorm used as a library), it is written to train.log directly.
    pub fn log(&mut self, line: &str) {
        if tracing::dispatcher::has_been_set() {
            tracing::info!("{line}");
        } else {
            let _ = writeln!(self.log, "{line}");
            let _ = self.log.flush();
        }
    }

    /// [`log`](Self::log) at warning level (shown on the terminal unless `--quiet`).
    pub fn warn(&mut self, line: &str) {
        if tracing::dispatcher::has_been_set() {
            tracing::warn!("{line}");
        } else {
            let _ = writeln!(self.log, "warning: {line}");
            let _ = self.log.flush();
        }
    }
}

impl Drop for RunDir {
    fn drop(&mut self) {
        crate::logging::set_run_log(None);
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn metrics_are_json_lines_and_refuses_to_overwrite() {
        let dir = tempfile::tempdir().unwrap();
        let run = dir.path().join("r");
        let mut rd = RunDir::create(&run, "x = 1").unwrap();
        rd.metrics(3, "episode", &[("return", 2.5), ("bad", f64::NAN)]);
        let text = std::fs::read_to_string(run.join("metrics.jsonl")).unwrap();
        let v: Value = serde_json::from_str(text.trim()).unwrap();
        assert_eq!(v["step"], 3);
        assert_eq!(v["return"], 2.5);
        assert!(v["bad"].is_null());
        assert!(RunDir::create(&run, "x = 1").is_err());
        assert_eq!(timestamp().len(), 15);
    }

    #[test]
    fn metrics_after_the_checkpoint_and_a_torn_line_are_dropped() {
        let dir = tempfile::tempdir().unwrap();
        let run = dir.path();
        let lines = [
            r#"{"step":100,"kind":"episode"}"#,
            r#"{"step":150,"kind":"train"}"#,
            r#"{"step":151,"kind":"episode"}"#,
            r#"{"step":190,"kind":"train"}"#,
        ];
        let text = format!("{}\n{}", lines.join("\n"), r#"{"step":20"#);
        std::fs::write(run.join("metrics.jsonl"), text).unwrap();
        assert_eq!(truncate_metrics(run, 150).unwrap(), 3);
        let kept = std::fs::read_to_string(run.join("metrics.jsonl")).unwrap();
        assert_eq!(kept, format!("{}\n{}\n", lines[0], lines[1]));
        assert_eq!(truncate_metrics(run, 150).unwrap(), 0);
        assert_eq!(truncate_metrics(&run.join("none"), 0).unwrap(), 0);
    }

    #[test]
    fn runs_claiming_one_name_at_once_get_a_directory_each() {
        let dir = tempfile::tempdir().unwrap();
        let root = dir.path().join("runs");
        let claimed: Vec<PathBuf> = std::thread::scope(|s| {
            let handles: Vec<_> = (0..8)
                .map(|_| s.spawn(|| claim_new(&root, "catch-s0-20261224-101500").unwrap()))
                .collect();
            handles.into_iter().map(|h| h.join().unwrap()).collect()
        });
        let mut names: Vec<String> = claimed
            .iter()
            .map(|p| p.file_name().unwrap().to_string_lossy().into_owned())
            .collect();
        names.sort();
        names.dedup();
        assert_eq!(names.len(), 8, "{names:?}");
        assert!(names.contains(&"catch-s0-20261224-101500".to_string()));
        assert!(names.contains(&"catch-s0-20261224-101500-8".to_string()));
    }
}
