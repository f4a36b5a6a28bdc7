//! Checkpoints: everything a run needs to continue.
//!
//! A checkpoint is a directory `checkpoints/step-<N>/` with
//! - `meta.json`: format tag and version, counters, the resolved config, model and agent
//!   configs, the return normaliser and the RNG states;
//! - `world_model.safetensors`, `agent.safetensors` (actor, critic, slow critic);
//! - `world_model_optim.bpk`, `agent_optim.bpk` (Adam moments, burnpack);
//! - `replay.bin` (the replay buffer).
//!
//! Writing is atomic: everything goes into a hidden temporary directory that is renamed into
//! place when complete, then `checkpoints/latest` (the name of the newest checkpoint) is
//! replaced by a rename. A process killed at any point leaves the previous checkpoint and
//! `latest` as they were.

use crate::agent::returns::ReturnNormalizer;
use crate::agent::{ActorCritic, AgentConfig};
use crate::model::{WorldModel, WorldModelConfig};
use burn::module::Module;
use burn::store::{ModuleSnapshot, SafetensorsStore};
use rand_chacha::ChaCha8Rng;
use serde::{Deserialize, Serialize};
use std::path::{Path, PathBuf};

pub const FORMAT: &str = "octorm-checkpoint";
pub const VERSION: u32 = 1;

/// The small part of a checkpoint, as JSON.
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct Meta {
    pub format: String,
    pub version: u32,
    pub env_steps: u64,
    pub train_steps: u64,
    pub episodes: u64,
    /// The resolved config the run uses, as TOML.
    pub config: String,
    pub world_model: WorldModelConfig,
    pub agent: AgentConfig,
    pub normalizer: ReturnNormalizer,
    pub rng: ChaCha8Rng,
    /// Steps owed to the train ratio (fractional part carried between env steps).
    pub train_debt: f64,
}

#[derive(Debug, thiserror::Error)]
pub enum CheckpointError {
    #[error(
        "no checkpoint at {0}: expected a checkpoint directory (with meta.json), a run directory or its checkpoints/ directory"
    )]
    NotFound(PathBuf),
    #[error("cannot read {path}")]
    Read {
        path: PathBuf,
        #[source]
        source: std::io::Error,
    },
    #[error("cannot write {path}")]
    Write {
        path: PathBuf,
        #[source]
        source: std::io::Error,
    },
    #[error("{path} is not an octorm checkpoint ({why})")]
    Foreign { path: PathBuf, why: String },
    #[error("{path}: {why}")]
    Corrupt { path: PathBuf, why: String },
}

fn read_err(path: &Path) -> impl FnOnce(std::io::Error) -> CheckpointError {
    let path = path.to_path_buf();
    move |source| CheckpointError::Read { path, source }
}

fn write_err(path: &Path) -> impl FnOnce(std::io::Error) -> CheckpointError {
    let path = path.to_path_buf();
    move |source| CheckpointError::Write { path, source }
}

/// Resolves a path given by a user to a checkpoint directory.
pub fn resolve(path: &Path) -> Result<PathBuf, CheckpointError> {
    if path.join("meta.json").is_file() {
        return Ok(path.to_path_buf());
    }
    for dir in [path.join("checkpoints"), path.to_path_buf()] {
        let latest = dir.join("latest");
        if latest.is_file() {
            let name = std::fs::read_to_string(&latest).map_err(read_err(&latest))?;
            let step = dir.join(name.trim());
            if step.join("meta.json").is_file() {
                return Ok(step);
            }
            return Err(CheckpointError::Corrupt {
                path: latest,
                why: format!("names `{}`, which has no meta.json", name.trim()),
            });
        }
    }
    Err(CheckpointError::NotFound(path.to_path_buf()))
}

/// What a checkpoint holds, borrowed for saving.
pub struct Saving<'a> {
    pub meta: &'a Meta,
    pub world_model: &'a WorldModel,
    pub agent: &'a ActorCritic,
    pub world_model_optim: &'a burn::optim::ModuleOptimizer,
    pub agent_optim: &'a burn::optim::ModuleOptimizer,
    pub replay: Option<&'a crate::replay::ReplayBuffer>,
}

/// Writes a checkpoint into `checkpoints/step-<N>` atomically and points `latest` at it.
/// Keeps the newest `keep` checkpoints. Returns the checkpoint's directory.
pub fn save(dir: &Path, s: &Saving<'_>, keep: usize) -> Result<PathBuf, CheckpointError> {
    let name = format!("step-{:09}", s.meta.env_steps);
    let tmp = dir.join(format!(".tmp-{name}-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&tmp);
    std::fs::create_dir_all(&tmp).map_err(write_err(&tmp))?;

    let meta_path = tmp.join("meta.json");
    let json = serde_json::to_vec_pretty(s.meta).expect("meta serialises");
    std::fs::write(&meta_path, json).map_err(write_err(&meta_path))?;
    let corrupt = |path: &Path, why: String| CheckpointError::Corrupt {
        path: path.to_path_buf(),
        why,
    };
    let p = tmp.join("world_model.safetensors");
    save_weights(s.world_model, &p)?;
    if let Some(ms) = std::env::var("OCTORM_TEST_CHECKPOINT_PAUSE_MS")
        .ok()
        .and_then(|v| v.parse().ok())
    {
        // Test hook: hold a half-written checkpoint long enough for a test to kill the process.
        std::thread::sleep(std::time::Duration::from_millis(ms));
    }
    let p = tmp.join("agent.safetensors");
    save_weights(s.agent, &p)?;
    let p = tmp.join("world_model_optim.bpk");
    s.world_model_optim
        .save(&p)
        .map_err(|e| corrupt(&p, e.to_string()))?;
    let p = tmp.join("agent_optim.bpk");
    s.agent_optim
        .save(&p)
        .map_err(|e| corrupt(&p, e.to_string()))?;
    if let Some(replay) = s.replay {
        let p = tmp.join("replay.bin");
        replay.save(&p).map_err(write_err(&p))?;
    }
    sync_dir(&tmp);

    let final_dir = dir.join(&name);
    let _ = std::fs::remove_dir_all(&final_dir);
    std::fs::rename(&tmp, &final_dir).map_err(write_err(&final_dir))?;
    let latest_tmp = dir.join(format!(".latest-{}", std::process::id()));
    std::fs::write(&latest_tmp, &name).map_err(write_err(&latest_tmp))?;
    std::fs::rename(&latest_tmp, dir.join("latest")).map_err(write_err(&dir.join("latest")))?;
    sync_dir(dir);
    prune(dir, keep);
    Ok(final_dir)
}

/// Flushes a directory's entries to disk (a rename is only durable once its directory is).
fn sync_dir(dir: &Path) {
    if let Ok(entries) = std::fs::read_dir(dir) {
        for e in entries.flatten() {
            if let Ok(f) = std::fs::File::open(e.path()) {
                let _ = f.sync_all();
            }
        }
    }
    if let Ok(f) = std::fs::File::open(dir) {
        let _ = f.sync_all();
    }
}

fn prune(dir: &Path, keep: usize) {
    let Ok(entries) = std::fs::read_dir(dir) else {
        return;
    };
    let mut steps: Vec<PathBuf> = entries
        .flatten()
        .map(|e| e.path())
        .filter(|p| {
            p.file_name()
                .and_then(|n| n.to_str())
                .is_some_and(|n| n.starts_with("step-"))
        })
        .collect();
    steps.sort();
    let n = steps.len();
    for old in steps.into_iter().take(n.saturating_sub(keep)) {
        let _ = std::fs::remove_dir_all(old);
    }
}

/// Reads and checks `meta.json` of a checkpoint directory.
pub fn load_meta(ckpt: &Path) -> Result<Meta, CheckpointError> {
    let path = ckpt.join("meta.json");
    let bytes = std::fs::read(&path).map_err(read_err(&path))?;
    let value: serde_json::Value =
        serde_json::from_slice(&bytes).map_err(|e| CheckpointError::Corrupt {
            path: path.clone(),
            why: format!("not valid JSON ({e}); the file may be truncated"),
        })?;
    if value.get("format").and_then(|f| f.as_str()) != Some(FORMAT) {
        return Err(CheckpointError::Foreign {
            path,
            why: format!("its format field is not \"{FORMAT}\""),
        });
    }
    let version = value.get("version").and_then(|v| v.as_u64());
    if version != Some(u64::from(VERSION)) {
        return Err(CheckpointError::Foreign {
            path,
            why: format!("version {version:?}; this octorm reads version {VERSION}"),
        });
    }
    serde_json::from_value(value).map_err(|e| CheckpointError::Corrupt {
        path,
        why: e.to_string(),
    })
}

/// Writes a module's weights and running statistics (batch norm) to a safetensors file; the
/// counterpart of [`load_weights`].
pub fn save_weights<M: Module + ModuleSnapshot>(
    module: &M,
    path: &Path,
) -> Result<(), CheckpointError> {
    // burn saves a running statistic as last folded, one update behind the value the model
    // uses; `valid()` folds the pending update in (the statistics are shared, so `module` sees
    // it).
    let _ = module.valid();
    module
        .save_into(&mut SafetensorsStore::from_file(path).overwrite(true))
        .map_err(|e| CheckpointError::Corrupt {
            path: path.to_path_buf(),
            why: e.to_string(),
        })
}

/// Loads module weights from a safetensors file into `module`, which must have the same
/// structure (built from the checkpoint's own config).
pub fn load_weights<M: ModuleSnapshot>(module: &mut M, path: &Path) -> Result<(), CheckpointError> {
    if !path.is_file() {
        return Err(CheckpointError::Corrupt {
            path: path.to_path_buf(),
            why: "missing".into(),
        });
    }
    let result = module
        .load_from(&mut SafetensorsStore::from_file(path))
        .map_err(|e| CheckpointError::Corrupt {
            path: path.to_path_buf(),
            why: format!("cannot read weights ({e}); the file may be truncated or foreign"),
        })?;
    if !result.errors.is_empty() || !result.missing.is_empty() {
        return Err(CheckpointError::Corrupt {
            path: path.to_path_buf(),
            why: format!(
                "weights do not match the model: {} missing, {} errors (first: {})",
                result.missing.len(),
                result.errors.len(),
                result
                    .missing
                    .first()
                    .map(|m| m.0.clone())
                    .or_else(|| result.errors.first().map(|e| format!("{e:?}")))
                    .unwrap_or_default()
            ),
        });
    }
    Ok(())
}

/// Loads an optimiser state saved by [`save`].
pub fn load_optimizer(
    optim: burn::optim::ModuleOptimizer,
    path: &Path,
) -> Result<burn::optim::ModuleOptimizer, CheckpointError> {
    if !path.is_file() {
        return Err(CheckpointError::Corrupt {
            path: path.to_path_buf(),
            why: "missing".into(),
        });
    }
    optim.load(path).map_err(|e| CheckpointError::Corrupt {
        path: path.to_path_buf(),
        why: format!("cannot read optimiser state ({e})"),
    })
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::model::WorldModelOptimizer;
    use crate::model::config::ModuleSelection;
    use crate::model::world_model::tests::{max_abs_diff, random_batch, tiny_config};
    use burn::tensor::{Device, Distribution, Tensor};

    #[test]
    fn a_trained_model_saved_and_loaded_encodes_and_predicts_the_same() {
        let device = Device::flex().autodiff();
        device.seed(9);
        let cfg = tiny_config(ModuleSelection::Both);
        let mut model = cfg.init(&device);
        let mut optim = WorldModelOptimizer::new(&cfg);
        // Training moves the weights and the batch-norm running statistics away from their
        // initial values; both must survive the file.
        for _ in 0..3 {
            let batch = random_batch(&cfg, 2, 4, &device);
            model = optim.step(model, &batch).0;
        }
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("wm.safetensors");
        save_weights(&model, &path).unwrap();
        let mut loaded = cfg.init(&device);
        load_weights(&mut loaded, &path).unwrap();

        let plain = Device::flex();
        let (a, b) = (model.valid(), loaded.valid());
        let fresh = cfg.init(&plain);
        let batch = random_batch(&cfg, 2, 4, &plain);
        let (pa, pb) = (a.encode(&batch.observation), b.encode(&batch.observation));
        let (va, vb) = (pa.visual.unwrap(), pb.visual.unwrap());
        assert!(
            max_abs_diff(va.clone(), vb) < 1e-6,
            "visual posteriors differ"
        );
        let vf = fresh.encode(&batch.observation).visual.unwrap();
        assert!(max_abs_diff(va, vf) > 1e-3, "training changed nothing");
        assert!(max_abs_diff(pa.objects.unwrap(), pb.objects.unwrap()) < 1e-6);
        let hidden = Tensor::<4>::random(
            [2, 4, cfg.tokens_per_step(), cfg.d_model],
            Distribution::Normal(0.0, 1.0),
            &plain,
        );
        let (ha, hb) = (a.reward_logits(hidden.clone()), b.reward_logits(hidden));
        assert!(max_abs_diff(ha, hb) < 1e-5, "reward predictions differ");
    }
}
