//! Which config a run trains with, and the rules a resumed run obeys.
//!
//! A new run trains with its config file and `--set` overrides, the world model's backbone
//! resolved so that the run's `config.toml` says which model it trains. A resumed run trains
//! exactly as it started, with the config its checkpoint records: the only override it takes is
//! `train.total_steps`, to extend it (never to shorten it), and its checkpoint must have been
//! trained with the config the run recorded.

use super::checkpoint::{self, Meta};
use crate::config::{self, Backbone, Config};
use anyhow::bail;
use std::path::Path;

/// The config a run trains with.
#[derive(Debug, Clone)]
pub struct RunConfig {
    /// What this invocation trains with.
    pub config: Config,
    /// The config as the run records it ([`resolved_toml`]); it differs from `config` only in
    /// `train.total_steps` when a resumed run is extended.
    pub record: String,
    /// The run's name: the config file's stem, or the resumed run directory's name.
    pub name: String,
}

impl RunConfig {
    /// A new run from the config file `path` (or a shipped config's name) with `overrides`.
    pub fn new_run(path: &str, overrides: &[String]) -> Result<Self, config::ConfigError> {
        let mut config = config::load(path, overrides)?.config;
        let modules = config.world_model.modules;
        config
            .world_model
            .backbone
            .get_or_insert(Backbone::reference_for(modules));
        let name = Path::new(path)
            .file_stem()
            .map_or("run".into(), |s| s.to_string_lossy().into_owned());
        Ok(Self {
            record: resolved_toml(&config),
            config,
            name,
        })
    }

    /// The run in `resume` (a run directory or a checkpoint in one), continued from its latest
    /// checkpoint with its own config; `overrides` may only change `train.total_steps`.
    pub fn resume(resume: &Path, overrides: &[String]) -> anyhow::Result<Self> {
        let ckpt = checkpoint::resolve(resume)?;
        let meta = checkpoint::load_meta(&ckpt)?;
        let original = checkpoint::recorded_config(&ckpt, &meta, &[])?;
        let mut extended = checkpoint::recorded_config(&ckpt, &meta, overrides)?;
        let mut same = extended.clone();
        same.train.total_steps = original.train.total_steps;
        if same != original {
            bail!(
                "--resume continues a run with its own config; only --set train.total_steps=N (to extend it) may be given"
            );
        }
        // Fewer steps than the run has, or had planned, would end it at once or cut it short
        // without saying so.
        let total = extended.train.total_steps;
        if total < original.train.total_steps.max(meta.env_steps) {
            bail!(
                "--resume continues a run: train.total_steps={total} is below the run's {} (its checkpoint {} is at env step {}); give at least that many steps",
                original.train.total_steps,
                ckpt.display(),
                meta.env_steps
            );
        }
        // A run from before the key trains on with the backbone its checkpoint holds.
        extended
            .world_model
            .backbone
            .get_or_insert(meta.world_model.backbone);
        let name = resume
            .file_name()
            .map_or("run".into(), |n| n.to_string_lossy().into_owned());
        Ok(Self {
            config: extended,
            record: resolved_toml(&original),
            name,
        })
    }
}

/// The config as the run records it: every field, defaults included.
pub fn resolved_toml(config: &Config) -> String {
    toml::to_string_pretty(config).expect("a config serialises to TOML")
}

/// Refuses the checkpoint `ckpt` unless it was trained with `resolved_toml`, the config the
/// run recorded.
pub(crate) fn check_trained_with(
    ckpt: &Path,
    meta: &Meta,
    resolved_toml: &str,
) -> anyhow::Result<()> {
    let recorded = self::resolved_toml(&checkpoint::recorded_config(ckpt, meta, &[])?);
    if recorded != resolved_toml {
        bail!(
            "{} was trained with a different config; resume uses the run's own config.toml (differences are not applied)",
            ckpt.display()
        );
    }
    Ok(())
}
