//! Learning curves from runs' `metrics.jsonl`, and the return histogram of `octorm eval`.
//!
//! Reading and smoothing live in [`data`]; drawing (plotters on an in-memory bitmap, written with
//! `image`) lives in [`draw`]; [`sheets`] puts the two together into the files `octorm plot`
//! writes. Text is drawn with DejaVu Sans, embedded in the binary, so no system font or
//! fontconfig is needed at run time.

pub mod data;
pub mod draw;
pub mod sheets;

pub use data::*;
pub use draw::{
    HISTOGRAM_SIZE, LOSS_COLUMNS, LOSS_HEADER, LOSS_PANEL, RETURNS_SIZE, return_histogram,
};
pub use sheets::{Written, write_sheets};
