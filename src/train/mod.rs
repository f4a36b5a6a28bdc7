//! The training loop (docs/method.md section 5), in the order it runs: act in the environment
//! and store the step; every `1 / train_ratio` steps take one train step
//! ([`step::train_step`]); checkpoint.
//!
//! A train step is a world-model update on `batch_size x batch_length` replayed steps. The
//! actor-critic follows the reference's code (`Agent.update`, `ppo_ratio` = 4) by default:
//! on every `train.imagine_every`-th world-model update (n = 4) it imagines
//! `n x imagine_batch_size` trajectories of `imagine_horizon` steps from replayed contexts of
//! `imagine_context` steps, in one batch, and runs n updates, one on each `imagine_batch_size`
//! slice, with the policy loss `-E[exp(log π - log π_old) · A]` (π_old: the actor that
//! imagined; ratio 1 on the first update, unclipped). docs/method.md and the paper's text
//! describe one imagination and one REINFORCE update per world-model update:
//! `train.imagine_every = 1`.
//! Both average one actor-critic update per world-model update; the reference's schedule
//! imagines four times fewer, four times larger batches.
//!
//! The files, by step:
//! - `trainer`: [`train`], the loop as a short driver over named steps in CleanRL's order (act,
//!   store, update the world model, imagine, update the actor-critic, log, checkpoint), and the
//!   state it holds between them;
//! - [`acting`]: act in the environment (perception, NOOP on an episode's first step, the
//!   policy, the history), the one path training, [`evaluate`] and the benchmark share;
//! - [`step`]: one train step (world-model update, imagination, actor-critic updates);
//! - [`resume`]: which config a new or resumed run trains with, and the rules a resume obeys;
//! - [`checkpoint`], [`session`], [`run_dir`]: what a run writes, and reads back on resume;
//! - [`settings`]: the TOML config turned into the model's, the agent's and the replay's;
//! - [`memory`]: the replay's memory checked against the machine's before a run starts;
//! - [`evaluate`]: full episodes with a trained agent (`octorm eval`).

pub mod acting;
pub mod checkpoint;
pub mod evaluate;
pub mod memory;
pub mod resume;
pub mod run_dir;
pub mod session;
pub mod settings;
pub mod step;
mod trainer;

pub use acting::{ActingHistory, Choice, Perceived, Perception, Player, Remembered};
pub use trainer::{TrainOptions, TrainSummary, train};
