//! One module per subcommand, each a function from parsed arguments to a result.

pub mod devices;
pub mod env;
