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

/// `--set` overrides that make the toy game's model small enough for a few hundred steps to
/// train in seconds (each test adds its run length, checkpoint interval and log interval).
pub const TINY_TOY: &[&str] = &[
    "--set",
    "train.warmup_steps=100",
    "--set",
    "train.batch_size=4",
    "--set",
    "train.batch_length=8",
    "--set",
    "train.imagine_batch_size=8",
    "--set",
    "train.imagine_context=2",
    "--set",
    "train.imagine_horizon=4",
    "--set",
    "train.env_context=4",
    "--set",
    "train.train_ratio=0.25",
    "--set",
    "train.replay_capacity=1000",
    "--set",
    "world_model.d_model=32",
    "--set",
    "world_model.ffn_hidden=64",
    "--set",
    "world_model.num_heads=2",
    "--set",
    "world_model.object_hidden=32",
    "--set",
    "world_model.object_embed=16",
    "--set",
    "world_model.visual_channels=4",
    "--set",
    "world_model.max_seq_len=16",
    "--set",
    "agent.hidden=32",
    "--set",
    "agent.layers=1",
];
