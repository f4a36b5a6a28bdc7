//! Running the real `octorm` binary from integration tests.

#![allow(dead_code)]

use std::path::Path;
use std::process::{Command, Output};

pub struct Run {
    pub code: i32,
    pub stdout: String,
    pub stderr: String,
}

pub fn octorm_in(dir: &Path, args: &[&str]) -> Run {
    octorm_env(dir, args, &[])
}

/// [`octorm_in`] with extra environment variables.
pub fn octorm_env(dir: &Path, args: &[&str], vars: &[(&str, &str)]) -> Run {
    let out: Output = Command::new(env!("CARGO_BIN_EXE_octorm"))
        .args(args)
        .current_dir(dir)
        .env_remove("RUST_BACKTRACE")
        .envs(vars.iter().copied())
        .output()
        .expect("run octorm");
    Run {
        code: out.status.code().unwrap_or(-1),
        stdout: String::from_utf8_lossy(&out.stdout).into_owned(),
        stderr: String::from_utf8_lossy(&out.stderr).into_owned(),
    }
}

pub fn octorm(args: &[&str]) -> Run {
    octorm_in(Path::new(env!("CARGO_MANIFEST_DIR")), args)
}

/// The value after `prefix` on the first line that has it.
pub fn line_value<'a>(text: &'a str, prefix: &str) -> Option<&'a str> {
    text.lines()
        .find_map(|l| l.find(prefix).map(|i| l[i + prefix.len()..].trim()))
}

/// The Xvfb test window and bridge process the Hollow Knight bridge's tests and benchmark
/// share (X11 only).
#[cfg(unix)]
pub mod hk_game;
