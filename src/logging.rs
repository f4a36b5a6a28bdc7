//! The run's messages go through `tracing`: to stderr at the level `--quiet` / `--verbose` or
//! `RUST_LOG` choose (default: warnings and errors), and, while a run directory is open, every
//! `info` and above of octorm's own (other crates': warnings and errors) into its `train.log`
//! whatever the terminal shows. Results a command prints for people (progress, tables,
//! summaries) stay on stdout; `metrics.jsonl` is separate.

use std::fs::File;
use std::io::Write;
use std::sync::Mutex;
use tracing_subscriber::EnvFilter;
use tracing_subscriber::fmt::MakeWriter;
use tracing_subscriber::layer::SubscriberExt;
use tracing_subscriber::util::SubscriberInitExt;
use tracing_subscriber::{Layer, filter::LevelFilter};

static RUN_LOG: Mutex<Option<File>> = Mutex::new(None);

/// Sends the run log's lines to `file` (`None`: nowhere).
pub fn set_run_log(file: Option<File>) {
    *RUN_LOG.lock().unwrap_or_else(|e| e.into_inner()) = file;
}

/// Writes into the open run's `train.log`, if any.
struct RunLog;

impl Write for RunLog {
    fn write(&mut self, buf: &[u8]) -> std::io::Result<usize> {
        match RUN_LOG.lock().unwrap_or_else(|e| e.into_inner()).as_mut() {
            Some(f) => {
                f.write_all(buf)?;
                f.flush()?;
                Ok(buf.len())
            }
            None => Ok(buf.len()),
        }
    }

    fn flush(&mut self) -> std::io::Result<()> {
        Ok(())
    }
}

struct RunLogMaker;

impl<'a> MakeWriter<'a> for RunLogMaker {
    type Writer = RunLog;
    fn make_writer(&'a self) -> RunLog {
        RunLog
    }
}

/// Installs the subscriber once per process. `verbosity`: -1 quiet (errors), 0 warnings,
/// 1 info, 2 debug, 3 trace; `RUST_LOG` overrides it for stderr.
pub fn init(verbosity: i8) {
    let level = match verbosity {
        i8::MIN..=-1 => LevelFilter::ERROR,
        0 => LevelFilter::WARN,
        1 => LevelFilter::INFO,
        2 => LevelFilter::DEBUG,
        _ => LevelFilter::TRACE,
    };
    let stderr_filter = match std::env::var("RUST_LOG") {
        Ok(spec) if !spec.is_empty() => EnvFilter::new(spec),
        _ => EnvFilter::default().add_directive(level.into()),
    };
    // Colours only for a terminal: a log captured to a file or a pipe stays plain text.
    let stderr = tracing_subscriber::fmt::layer()
        .with_writer(std::io::stderr)
        .with_ansi(std::io::IsTerminal::is_terminal(&std::io::stderr()))
        .with_target(false)
        .without_time()
        .with_filter(stderr_filter);
    // octorm's info and above; other crates' warnings and errors only (cubecl's autotune
    // reports and ort's session set-up are info lines, hundreds of them in a wgpu run).
    let file = tracing_subscriber::fmt::layer()
        .with_writer(RunLogMaker)
        .with_ansi(false)
        .with_target(false)
        .with_filter(EnvFilter::new(concat!(
            "warn,",
            env!("CARGO_CRATE_NAME"),
            "=info"
        )));
    let _ = tracing_subscriber::registry()
        .with(stderr)
        .with(file)
        .try_init();
}
