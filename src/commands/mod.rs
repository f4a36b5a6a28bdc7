//! One module per subcommand, each a function from parsed arguments to a result.

pub mod annotate;
pub mod bench;
pub mod devices;
pub mod env;
pub mod eval;
pub mod extract;
pub mod hk_bridge;
pub mod plot;
pub mod train;
