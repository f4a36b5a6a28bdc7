//! One module per subcommand, each a function from parsed arguments to a result. Each module
//! defines its own arguments; the ones several commands share live here, below the commands, so
//! that no command imports from [`crate::cli`] (which imports the commands).

pub mod annotate;
pub mod bench;
pub mod devices;
pub mod env;
pub mod eval;
pub mod extract;
pub mod hk_bridge;
pub mod import_reference;
pub mod plot;
pub mod suite;
pub mod train;

use clap::Args;

/// The config file and its overrides, shared by every command that reads a config.
#[derive(Debug, Args)]
pub struct ConfigArgs {
    /// Config file: a path, or a shipped config such as `atari/pong.toml`.
    #[arg(long, short, value_name = "FILE")]
    pub config: String,
    /// Override a config value, e.g. `--set train.seed=3` (repeatable).
    #[arg(long = "set", value_name = "SECTION.KEY=VALUE")]
    pub overrides: Vec<String>,
}
