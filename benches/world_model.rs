//! World-model timing: `cargo bench --bench world_model [-- CASE ...]`.
//!
//! Cases (default `small`): paper-both-k2, paper-both-k3, paper-visual, paper-objects-k2,
//! target-both-k2, small, or `all`. Environment: `OCTORM_BENCH_CASES` (comma-separated, used
//! when no case is named on the command line), `OCTORM_BENCH_REPS` (default 3),
//! `OCTORM_BENCH_WARMUP` (default 1), `OCTORM_BENCH_PARTS` (`all`, `train` or `imagine`).

use std::process::ExitCode;

use octorm::bench::world_model::{BenchOptions, BenchParts, run};

fn env_usize(name: &str, default: usize) -> Result<usize, String> {
    match std::env::var(name) {
        Ok(v) => v
            .parse()
            .map_err(|_| format!("{name}={v:?} is not a number")),
        Err(_) => Ok(default),
    }
}

fn options() -> Result<BenchOptions, String> {
    // cargo passes `--bench` to harness-less benches; flags are not case names.
    let mut cases: Vec<String> = std::env::args()
        .skip(1)
        .filter(|a| !a.starts_with("--"))
        .collect();
    if cases.is_empty() {
        cases = std::env::var("OCTORM_BENCH_CASES")
            .unwrap_or_else(|_| "small".into())
            .split(',')
            .map(|s| s.trim().to_string())
            .filter(|s| !s.is_empty())
            .collect();
    }
    let parts = match std::env::var("OCTORM_BENCH_PARTS").as_deref() {
        Err(_) | Ok("all") => BenchParts::All,
        Ok("train") => BenchParts::Train,
        Ok("imagine") => BenchParts::Imagine,
        Ok(other) => {
            return Err(format!(
                "OCTORM_BENCH_PARTS={other:?}: use all, train or imagine"
            ));
        }
    };
    Ok(BenchOptions {
        cases,
        reps: env_usize("OCTORM_BENCH_REPS", 3)?,
        warmup: env_usize("OCTORM_BENCH_WARMUP", 1)?,
        parts,
        ..BenchOptions::default()
    })
}

fn main() -> ExitCode {
    let result = options().and_then(|opts| {
        run(&opts, &mut std::io::stdout().lock())
            .map(|_| ())
            .map_err(|e| e.to_string())
    });
    match result {
        Ok(()) => ExitCode::SUCCESS,
        Err(e) => {
            eprintln!("world_model bench: {e}");
            ExitCode::FAILURE
        }
    }
}
