//! Checkpoints: everything a run needs to continue.
//!
//! A checkpoint is a directory `checkpoints/step-<N>/` with
//! - `meta.json`: format tag and version, counters, the resolved config, model and agent
//!   configs, the return normaliser and the RNG states;
//! - `world_model.safetensors`, `agent.safetensors` (actor, critic, slow critic);
//! - `world_model_optim.bpk`, `agent_optim.bpk` (Adam moments, burnpack);
//! - `session.json`: the open episode, the environment's and the extractor's state and the
//!   actor's history, so a resumed run continues the same episode ([`super::session`]);
//! - `replay.json` and `replay-tail.bin`: the replay's index and its open chunk; the complete
//!   chunks live in the run's `replay/` and are shared by checkpoints
//!   ([`crate::replay::chunks`]), so a checkpoint costs what is new, not the buffer's capacity.
//!   (Version-1 checkpoints held the whole buffer in `replay.bin`; they still load.)
//!
//! `meta.json` lists every other file with its size and SHA-256 and ends with the SHA-256 of
//! itself (computed with that value zeroed); loading checks them all, so a flipped byte anywhere
//! is an error naming the file.
//!
//! Writing is atomic: everything goes into a hidden temporary directory that is renamed into
//! place when complete, then `checkpoints/latest` (the name of the newest checkpoint) is
//! replaced by a rename. A process killed at any point leaves the previous checkpoint and
//! `latest` as they were.

use crate::agent::returns::ReturnNormalizer;
use crate::agent::{ActorCritic, AgentConfig};
use crate::model::{WorldModel, WorldModelConfig};
use crate::replay::chunks::ChunkStore;
use burn::module::Module;
use burn::store::{ModuleSnapshot, SafetensorsStore};
use rand_chacha::ChaCha8Rng;
use serde::{Deserialize, Serialize};
use std::path::{Path, PathBuf};

pub const FORMAT: &str = "octorm-checkpoint";
pub const VERSION: u32 = 2;
/// The oldest version this octorm reads (no file list, the replay in `replay.bin`).
pub const OLDEST_VERSION: u32 = 1;

/// Size and SHA-256 of one checkpoint file.
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize)]
pub struct FileSum {
    pub bytes: u64,
    pub sha256: String,
}

/// The small part of a checkpoint, as JSON.
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct Meta {
    pub format: String,
    pub version: u32,
    pub env_steps: u64,
    /// World-model updates.
    pub train_steps: u64,
    /// Imagination batches and actor-critic updates (0 in checkpoints from before they were
    /// counted).
    #[serde(default)]
    pub imaginations: u64,
    #[serde(default)]
    pub actor_critic_steps: u64,
    pub episodes: u64,
    /// The resolved config the run uses, as TOML.
    pub config: String,
    pub world_model: WorldModelConfig,
    pub agent: AgentConfig,
    pub normalizer: ReturnNormalizer,
    pub rng: ChaCha8Rng,
    /// Steps owed to the train ratio (fractional part carried between env steps).
    pub train_debt: f64,
    /// Every other file of the checkpoint (set when it is written).
    #[serde(default)]
    pub files: std::collections::BTreeMap<String, FileSum>,
    /// SHA-256 of this file with this value's 64 digits zeroed (set when it is written).
    #[serde(default)]
    pub self_sha256: String,
}

impl Meta {
    /// The record of a run that has not stepped yet.
    pub fn fresh(
        config: String,
        world_model: WorldModelConfig,
        agent: AgentConfig,
        normalizer: ReturnNormalizer,
        rng: ChaCha8Rng,
    ) -> Self {
        Self {
            format: FORMAT.into(),
            version: VERSION,
            env_steps: 0,
            train_steps: 0,
            imaginations: 0,
            actor_critic_steps: 0,
            episodes: 0,
            config,
            world_model,
            agent,
            normalizer,
            rng,
            train_debt: 0.0,
            files: Default::default(),
            self_sha256: String::new(),
        }
    }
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
    /// The replay and the run's chunk store it is persisted into.
    pub replay: Option<(&'a crate::replay::ReplayBuffer, &'a mut ChunkStore)>,
    /// The open episode and the environment's state ([`super::session`]).
    pub session: Option<&'a super::session::Session>,
}

/// The run's chunk directory for a checkpoint directory `RUN/checkpoints/step-N`.
pub fn chunks_dir(ckpt: &Path) -> PathBuf {
    ckpt.parent()
        .and_then(Path::parent)
        .unwrap_or(Path::new("."))
        .join("replay")
}

const SELF_KEY: &str = "\"self_sha256\": \"";

/// `meta.json`'s bytes with its own checksum's digits zeroed (what that checksum covers), the
/// digits, and where they start.
fn zero_self_sum(bytes: &[u8]) -> Option<(Vec<u8>, String, usize)> {
    let text = std::str::from_utf8(bytes).ok()?;
    let at = text.rfind(SELF_KEY)? + SELF_KEY.len();
    let digits = text.get(at..at + 64)?.to_string();
    let mut zeroed = bytes.to_vec();
    zeroed[at..at + 64].fill(b'0');
    Some((zeroed, digits, at))
}

/// Writes a checkpoint into `checkpoints/step-<N>` atomically and points `latest` at it.
/// Keeps the newest `keep` checkpoints (and the replay chunks they name). Returns the
/// checkpoint's directory.
pub fn save(dir: &Path, s: Saving<'_>, keep: usize) -> Result<PathBuf, CheckpointError> {
    let name = format!("step-{:09}", s.meta.env_steps);
    sweep_leftovers(dir);
    let tmp = dir.join(format!(".tmp-{name}-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&tmp);
    let saved = write_checkpoint(dir, &name, &tmp, s, keep);
    if saved.is_err() {
        // A full disk is the likeliest cause: give back what the failed attempt took.
        let _ = std::fs::remove_dir_all(&tmp);
    }
    saved
}

fn write_checkpoint(
    dir: &Path,
    name: &str,
    tmp: &Path,
    s: Saving<'_>,
    keep: usize,
) -> Result<PathBuf, CheckpointError> {
    std::fs::create_dir_all(tmp).map_err(write_err(tmp))?;

    let corrupt = |path: &Path, why: String| CheckpointError::Corrupt {
        path: path.to_path_buf(),
        why,
    };
    let p = tmp.join(WORLD_MODEL_FILE);
    save_weights(s.world_model, &p)?;
    if let Some(ms) = std::env::var("OCTORM_TEST_CHECKPOINT_PAUSE_MS")
        .ok()
        .and_then(|v| v.parse().ok())
    {
        // Test hook: hold a half-written checkpoint long enough for a test to kill the process.
        std::thread::sleep(std::time::Duration::from_millis(ms));
    }
    let p = tmp.join(AGENT_FILE);
    save_weights(s.agent, &p)?;
    let p = tmp.join("world_model_optim.bpk");
    s.world_model_optim
        .save(&p)
        .map_err(|e| corrupt(&p, e.to_string()))?;
    let p = tmp.join("agent_optim.bpk");
    s.agent_optim
        .save(&p)
        .map_err(|e| corrupt(&p, e.to_string()))?;
    if let Some(session) = s.session {
        let p = tmp.join(super::session::SESSION_FILE);
        let json = serde_json::to_vec(session).expect("a session serialises");
        std::fs::write(&p, json).map_err(write_err(&p))?;
    }
    let mut store = None;
    if let Some((replay, chunks)) = s.replay {
        chunks
            .save(replay, tmp)
            .map_err(|e| CheckpointError::Corrupt {
                path: tmp.join(crate::replay::chunks::INDEX_FILE),
                why: error_chain(&e),
            })?;
        store = Some(chunks);
    }
    // The file list, then meta.json, which covers itself.
    let mut meta = s.meta.clone();
    meta.files.clear();
    let entries = std::fs::read_dir(tmp).map_err(read_err(tmp))?;
    for e in entries.flatten() {
        let name = e.file_name().to_string_lossy().into_owned();
        let bytes = std::fs::read(e.path()).map_err(read_err(&e.path()))?;
        meta.files.insert(
            name,
            FileSum {
                bytes: bytes.len() as u64,
                sha256: sha256_hex(&bytes),
            },
        );
    }
    meta.self_sha256 = "0".repeat(64);
    let json = serde_json::to_vec_pretty(&meta).expect("meta serialises");
    let (mut json, _, at) = zero_self_sum(&json).expect("meta.json has its checksum field");
    let sum = sha256_hex(&json);
    json[at..at + 64].copy_from_slice(sum.as_bytes());
    let meta_path = tmp.join("meta.json");
    std::fs::write(&meta_path, json).map_err(write_err(&meta_path))?;
    sync_dir(tmp);

    let final_dir = dir.join(name);
    discard(dir, &final_dir);
    std::fs::rename(tmp, &final_dir).map_err(write_err(&final_dir))?;
    let latest_tmp = dir.join(format!(".latest-{}", std::process::id()));
    std::fs::write(&latest_tmp, name).map_err(write_err(&latest_tmp))?;
    std::fs::rename(&latest_tmp, dir.join("latest")).map_err(write_err(&dir.join("latest")))?;
    sync_dir(dir);
    let kept = prune(dir, keep);
    if let Some(chunks) = store {
        let indexes: Vec<_> = kept
            .iter()
            .filter_map(|ck| crate::replay::chunks::read_index(ck).ok())
            .collect();
        chunks.remove_unreferenced(&indexes);
    }
    Ok(final_dir)
}

fn sha256_hex(bytes: &[u8]) -> String {
    crate::replay::chunks::sha256_hex(bytes)
}

fn error_chain(e: &dyn std::error::Error) -> String {
    let mut s = e.to_string();
    let mut cur = e.source();
    while let Some(c) = cur {
        s.push_str(": ");
        s.push_str(&c.to_string());
        cur = c.source();
    }
    s
}

/// Checks every file `meta` lists (and `meta.json` itself) against its size and checksum.
pub fn verify(ckpt: &Path, meta: &Meta) -> Result<(), CheckpointError> {
    verify_files(ckpt, meta, None)
}

/// [`verify`] for `meta.json` and the listed files only (`None`: all of them).
fn verify_files(ckpt: &Path, meta: &Meta, only: Option<&[&str]>) -> Result<(), CheckpointError> {
    if meta.version < 2 {
        return Ok(());
    }
    let path = ckpt.join("meta.json");
    let bytes = std::fs::read(&path).map_err(read_err(&path))?;
    let ok = zero_self_sum(&bytes).is_some_and(|(zeroed, digits, _)| sha256_hex(&zeroed) == digits);
    if !ok {
        return Err(CheckpointError::Corrupt {
            path,
            why: "its checksum does not match its contents: the file is damaged".into(),
        });
    }
    let wanted = |name: &str| only.is_none_or(|only| only.contains(&name));
    for (name, sum) in meta.files.iter().filter(|(n, _)| wanted(n)) {
        let p = ckpt.join(name);
        let bytes = std::fs::read(&p).map_err(read_err(&p))?;
        if bytes.len() as u64 != sum.bytes || sha256_hex(&bytes) != sum.sha256 {
            return Err(CheckpointError::Corrupt {
                path: p,
                why: format!(
                    "size or checksum differs from meta.json ({} bytes, expected {}): the file is damaged",
                    bytes.len(),
                    sum.bytes
                ),
            });
        }
    }
    Ok(())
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

/// Deletes all but the newest `keep` checkpoints; returns those kept.
fn prune(dir: &Path, keep: usize) -> Vec<PathBuf> {
    let Ok(entries) = std::fs::read_dir(dir) else {
        return Vec::new();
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
    let kept = steps.split_off(n.saturating_sub(keep));
    for old in steps {
        discard(dir, &old);
    }
    kept
}

/// Removes a checkpoint directory without ever exposing it half-deleted: it is first renamed
/// to a hidden name (atomic), so a process killed while deleting leaves a `.trash-*` directory
/// that no reader lists, never a `step-*` one without its `meta.json`.
fn discard(dir: &Path, ckpt: &Path) {
    // Only directories are checkpoints; anything else under the name is not ours to move.
    if !ckpt.is_dir() {
        return;
    }
    let name = ckpt.file_name().unwrap_or_default().to_string_lossy();
    let trash = dir.join(format!(".trash-{name}-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&trash);
    match std::fs::rename(ckpt, &trash) {
        Ok(()) => {
            let _ = std::fs::remove_dir_all(&trash);
        }
        Err(_) => {
            let _ = std::fs::remove_dir_all(ckpt);
        }
    }
}

/// Deletes what killed writers left behind (half-written `.tmp-*` checkpoints, `.trash-*`
/// directories caught mid-delete, `.latest-*` pointers): they hold disk space and nothing else.
/// One run directory has one writer, so nothing here belongs to a live process.
fn sweep_leftovers(dir: &Path) {
    let Ok(entries) = std::fs::read_dir(dir) else {
        return;
    };
    for e in entries.flatten() {
        let n = e.file_name().to_string_lossy().into_owned();
        if n.starts_with(".tmp-") || n.starts_with(".trash-") {
            let _ = std::fs::remove_dir_all(e.path());
        } else if n.starts_with(".latest-") {
            let _ = std::fs::remove_file(e.path());
        }
    }
}

/// Reads and checks `meta.json` of a checkpoint directory.
pub fn load_meta(ckpt: &Path) -> Result<Meta, CheckpointError> {
    let meta = read_meta(ckpt)?;
    verify(ckpt, &meta)?;
    Ok(meta)
}

/// The config a checkpoint's `meta` records, parsed again with `overrides` (its errors name the
/// checkpoint's `meta.json`). Parsed, not compared as text: a run recorded before a config key
/// existed reads with that key's default.
pub fn recorded_config(
    ckpt: &Path,
    meta: &Meta,
    overrides: &[String],
) -> Result<crate::config::Config, crate::config::ConfigError> {
    let source = ckpt.join("meta.json").display().to_string();
    crate::config::parse(&source, &meta.config, overrides)
}

/// The world model's weights in a checkpoint directory.
pub const WORLD_MODEL_FILE: &str = "world_model.safetensors";
/// The agent's weights (actor, critic, slow critic) in a checkpoint directory.
pub const AGENT_FILE: &str = "agent.safetensors";
/// The files that playing a checkpoint's policy reads (`octorm eval`).
pub const POLICY_FILES: [&str; 2] = [WORLD_MODEL_FILE, AGENT_FILE];

/// [`load_meta`] for a reader of [`POLICY_FILES`] only: the optimisers, the replay and the
/// session are neither checked nor needed, so a copy of a checkpoint without them (most of its
/// size is the replay) still evaluates.
pub fn load_policy_meta(ckpt: &Path) -> Result<Meta, CheckpointError> {
    let meta = read_meta(ckpt)?;
    verify_files(ckpt, &meta, Some(&POLICY_FILES))?;
    Ok(meta)
}

fn read_meta(ckpt: &Path) -> Result<Meta, CheckpointError> {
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
    if !version.is_some_and(|v| (u64::from(OLDEST_VERSION)..=u64::from(VERSION)).contains(&v)) {
        return Err(CheckpointError::Foreign {
            path,
            why: format!(
                "version {version:?}; this octorm reads versions {OLDEST_VERSION} to {VERSION}"
            ),
        });
    }
    serde_json::from_value(value).map_err(|e| CheckpointError::Corrupt {
        path,
        why: e.to_string(),
    })
}

/// The session of a checkpoint ([`super::session`]); `None` for checkpoints written before
/// octorm saved one.
pub fn load_session(ckpt: &Path) -> Result<Option<super::session::Session>, CheckpointError> {
    let path = ckpt.join(super::session::SESSION_FILE);
    if !path.is_file() {
        return Ok(None);
    }
    let bytes = std::fs::read(&path).map_err(read_err(&path))?;
    serde_json::from_slice(&bytes)
        .map(Some)
        .map_err(|e| CheckpointError::Corrupt {
            path,
            why: format!("not a session ({e})"),
        })
}

/// The replay of a checkpoint: its chunks and tail (version 2) or `replay.bin` (version 1).
pub fn load_replay(
    ckpt: &Path,
    cfg: crate::replay::ReplayConfig,
) -> Result<(crate::replay::ReplayBuffer, ChunkStore), CheckpointError> {
    let dir = chunks_dir(ckpt);
    if ckpt.join(crate::replay::chunks::INDEX_FILE).is_file() {
        let (buf, ix) =
            crate::replay::chunks::load(ckpt, &dir, cfg).map_err(|e| CheckpointError::Corrupt {
                path: ckpt.to_path_buf(),
                why: error_chain(&e),
            })?;
        return Ok((buf, ChunkStore::new(dir, Some(&ix))));
    }
    let p = ckpt.join("replay.bin");
    let buf = crate::replay::ReplayBuffer::load(&p, cfg).map_err(read_err(&p))?;
    Ok((buf, ChunkStore::new(dir, None)))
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
    // One metadata key: burn's default three sit in a hash map, written in a different order
    // at each save, so the same weights made files with different bytes (and checksums).
    let mut store = SafetensorsStore::from_file(path)
        .overwrite(true)
        .clear_metadata()
        .metadata("format", "safetensors");
    module
        .save_into(&mut store)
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
    if let Some(why) = apply_mismatch(&result) {
        return Err(CheckpointError::Corrupt {
            path: path.to_path_buf(),
            why: format!("weights do not match the model: {why}"),
        });
    }
    Ok(())
}

/// What of the tensors applied to a module did not fit it (`None`: all did), as
/// `N missing, M errors (first: ..)`.
pub(crate) fn apply_mismatch(result: &burn::store::ApplyResult) -> Option<String> {
    if result.errors.is_empty() && result.missing.is_empty() {
        return None;
    }
    Some(format!(
        "{} missing, {} errors (first: {})",
        result.missing.len(),
        result.errors.len(),
        result
            .missing
            .first()
            .map(|m| m.0.clone())
            .or_else(|| result.errors.first().map(|e| format!("{e:?}")))
            .unwrap_or_default()
    ))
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
    fn the_same_weights_save_to_the_same_bytes() {
        let device = Device::flex();
        device.seed(4);
        let model = tiny_config(ModuleSelection::Both).init(&device);
        let dir = tempfile::tempdir().unwrap();
        let files: Vec<Vec<u8>> = (0..4)
            .map(|i| {
                let path = dir.path().join(format!("wm-{i}.safetensors"));
                save_weights(&model, &path).unwrap();
                std::fs::read(&path).unwrap()
            })
            .collect();
        assert!(files.iter().all(|f| f == &files[0]));
    }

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

    /// Pruning and the leftover sweep leave only `step-*` directories that are whole: killed
    /// writers' temporaries go, a pruned checkpoint never stays half-deleted under its name.
    #[test]
    fn pruning_and_sweeping_leave_only_whole_checkpoints() {
        let dir = tempfile::tempdir().unwrap();
        let d = dir.path();
        for n in 1..=3 {
            let ck = d.join(format!("step-{n:09}"));
            std::fs::create_dir_all(ck.join("sub")).unwrap();
            std::fs::write(ck.join("meta.json"), "{}").unwrap();
            std::fs::write(ck.join("sub/x"), "x").unwrap();
        }
        for leftover in [".tmp-step-000000004-99", ".trash-step-000000000-98"] {
            std::fs::create_dir_all(d.join(leftover).join("sub")).unwrap();
            std::fs::write(d.join(leftover).join("sub/y"), "y").unwrap();
        }
        std::fs::write(d.join(".latest-97"), "step-000000004").unwrap();
        std::fs::write(d.join("latest"), "step-000000003").unwrap();
        sweep_leftovers(d);
        let kept = prune(d, 2);
        let mut names: Vec<String> = std::fs::read_dir(d)
            .unwrap()
            .flatten()
            .map(|e| e.file_name().to_string_lossy().into_owned())
            .collect();
        names.sort();
        assert_eq!(names, ["latest", "step-000000002", "step-000000003"]);
        assert_eq!(kept, [d.join("step-000000002"), d.join("step-000000003")]);
        assert!(d.join("step-000000003/sub/x").is_file());
    }

    /// Adam's moments survive the files: a model and optimiser rebuilt from them (new modules,
    /// as a resumed process builds them) take the step the originals take, bit for bit.
    #[test]
    fn a_reloaded_optimiser_continues_its_moments() {
        // Three steps with the same dropout masks and samples, drawn after the same seed.
        if !crate::alone_in_a_process(
            "train::checkpoint::tests::a_reloaded_optimiser_continues_its_moments",
        ) {
            return;
        }
        let device = Device::flex().autodiff();
        device.seed(4);
        let cfg = tiny_config(ModuleSelection::Objects);
        let mut model = cfg.init(&device);
        let mut optim = WorldModelOptimizer::new(&cfg);
        for _ in 0..3 {
            model = optim.step(model, &random_batch(&cfg, 2, 4, &device)).0;
        }
        let dir = tempfile::tempdir().unwrap();
        let (w, o) = (dir.path().join("wm.safetensors"), dir.path().join("o.bpk"));
        save_weights(&model, &w).unwrap();
        optim.optimizer().save(&o).unwrap();
        let mut loaded = cfg.init(&device);
        load_weights(&mut loaded, &w).unwrap();
        let mut loaded_optim = WorldModelOptimizer::new(&cfg);
        loaded_optim.set_optimizer(load_optimizer(loaded_optim.optimizer().clone(), &o).unwrap());
        // A fresh optimiser on the same weights: what a resume did before the ids were stable.
        let mut restarted = cfg.init(&device);
        load_weights(&mut restarted, &w).unwrap();
        let mut fresh_optim = WorldModelOptimizer::new(&cfg);

        let batch = random_batch(&cfg, 2, 4, &device);
        // The same dropout masks for each step.
        device.seed(5);
        let a = optim.step(model, &batch).0.valid();
        device.seed(5);
        let b = loaded_optim.step(loaded, &batch).0.valid();
        device.seed(5);
        let c = fresh_optim.step(restarted, &batch).0.valid();
        let probe = random_batch(&cfg, 2, 4, &Device::flex()).observation;
        let logits = |m: &WorldModel| m.encode(&probe).objects.unwrap();
        let (la, lb, lc) = (logits(&a), logits(&b), logits(&c));
        assert_eq!(
            max_abs_diff(la.clone(), lb),
            0.0,
            "the reloaded optimiser stepped differently"
        );
        assert!(
            max_abs_diff(la, lc) > 0.0,
            "a fresh optimiser should step differently"
        );
    }
}
