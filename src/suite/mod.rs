//! Benchmark suites: many runs (games x seeds) of one protocol, run locally or on a Slurm
//! cluster, resumed after preemption, and reported with the field's aggregate statistics.
//!
//! A suite's root directory `DIR` holds:
//! - `suite.toml`: the suite as resolved (every default filled in), and `suite.json`: its name,
//!   the suite file it came from and its runs (`id`, `game` (the ROM name, e.g. `pong`),
//!   `config`, `seed`, overrides, `total_steps`) and its evaluation, which marks the directory
//!   as this suite's ([`file::SuiteRecord`]);
//! - `runs/<id>/`: one octorm run directory per (config, seed), `id` = `<config stem>-s<seed>`
//!   (config.toml, metrics.jsonl, train.log, checkpoints/), plus `state.json` (the run's state:
//!   pending, queued, running, stopped, done or failed, with the Slurm job id where there is one;
//!   [`status::RunState`]), `eval.json` (its final evaluation, as `octorm eval` writes it) once
//!   it is done, and for the local executor `suite.log` (its train and eval output);
//! - for Slurm, the sbatch array script the suite submitted (`<name>.sbatch`) and the tasks'
//!   logs (`slurm/<job>_<task>.out`).
//!
//! The files, by role: [`file`] (suite files: parse and validate), [`executor`] (local runs),
//! [`slurm`] (the sbatch array), [`status`] (the table of runs), [`stats`] (aggregates and
//! stratified-bootstrap intervals), [`paper`] (the paper's scores), [`report`] (Markdown, CSV,
//! JSON and PNG).

pub mod executor;
pub mod file;
pub mod paper;
pub mod report;
pub mod slurm;
pub mod stats;
pub mod status;
