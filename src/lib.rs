//! octorm: object-centric model-based reinforcement learning (OC-STORM) in Rust.
//!
//! Data flows one way: [`env`] → [`objects`] → [`replay`] → [`model`] (world model) →
//! [`agent`] (imagination, actor-critic) → [`env`]. [`train`] drives that loop (and scores a
//! trained agent); [`config`] holds every setting. The binary is a thin layer over [`cli`],
//! which dispatches to one file per subcommand in [`commands`]; [`bench`] holds what `octorm
//! bench` times. Around them: [`device`] (flex, wgpu, cuda), [`plot`] and [`video`] (curves and
//! GIFs), [`logging`], [`alloc`], and [`hk_bridge`], the game side of Hollow Knight.

pub mod agent;
pub mod alloc;
pub mod bench;
pub mod cli;
pub mod commands;
pub mod config;
pub mod device;
pub mod env;
pub mod hk_bridge;
pub mod logging;
pub mod model;
pub mod objects;
pub mod plot;
pub mod reference;
pub mod replay;
pub mod signals;
pub mod suite;
pub mod train;
pub mod video;

/// Runs the unit test `name` (its full path) alone in a child process of this test binary and
/// asserts that it passed there; returns true in that child, where the caller does its work.
///
/// For tests that replay burn-flex's random stream (seed, draw, seed again, draw the same
/// values): the stream is one global for the process, so another test drawing from it on a
/// second thread in between changed what such a test saw (it failed that way beside
/// `model::optim`'s training tests).
#[cfg(test)]
pub(crate) fn alone_in_a_process(name: &str) -> bool {
    const VAR: &str = "OCTORM_TEST_ALONE";
    if std::env::var_os(VAR).is_some() {
        return true;
    }
    let exe = std::env::current_exe().expect("the test binary's path");
    let out = std::process::Command::new(exe)
        .args([name, "--exact", "--test-threads=1"])
        .env(VAR, "1")
        .output()
        .expect("run the test binary");
    let stdout = String::from_utf8_lossy(&out.stdout);
    assert!(
        out.status.success() && stdout.contains("1 passed"),
        "{name}, alone:\n{stdout}\n{}",
        String::from_utf8_lossy(&out.stderr)
    );
    false
}
