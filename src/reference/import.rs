//! A reference checkpoint as an octorm checkpoint (`octorm import-reference`).

use super::{ImportError, ReferenceTensors, load_agent, load_world_model};
use crate::agent::Agent;
use crate::config::Config;
use crate::model::WorldModelOptimizer;
use crate::train::checkpoint::{self, Meta, Saving};
use crate::train::run_dir::RunDir;
use crate::train::{Perception, settings};
use anyhow::Context;
use burn::tensor::Device;
use rand::SeedableRng;
use std::path::{Path, PathBuf};

/// Where the reference's tensors come from.
#[derive(Debug, Clone)]
pub enum ReferenceFiles {
    /// One state dict of the reference's `Agent`, as its `train.py` saves it
    /// (`world_model.*` and `actor_critic.*`).
    Agent(PathBuf),
    /// The world model's and the actor-critic's state dicts apart (their own names, with or
    /// without the `world_model.` / `actor_critic.` prefix).
    Parts {
        world_model: PathBuf,
        actor_critic: PathBuf,
    },
}

impl ReferenceFiles {
    /// Every tensor under the names [`super::names`] maps from.
    pub fn read(&self) -> Result<ReferenceTensors, ImportError> {
        match self {
            ReferenceFiles::Agent(path) => {
                let t = ReferenceTensors::read(path)?;
                let known =
                    |n: &String| n.starts_with("world_model.") || n.starts_with("actor_critic.");
                if let Some(other) = t.tensors.keys().find(|n| !known(n)) {
                    return Err(ImportError::Read {
                        path: path.clone(),
                        why: format!(
                            "{other} is neither under world_model. nor actor_critic.: a whole agent's state dict is expected (or give --world-model and --agent apart)"
                        ),
                    });
                }
                Ok(t)
            }
            ReferenceFiles::Parts {
                world_model,
                actor_critic,
            } => {
                let mut all = ReferenceTensors::default();
                for (path, prefix) in [
                    (world_model, "world_model."),
                    (actor_critic, "actor_critic."),
                ] {
                    for (name, t) in ReferenceTensors::read(path)?.tensors {
                        let name = if name.starts_with(prefix) {
                            name
                        } else {
                            format!("{prefix}{name}")
                        };
                        all.tensors.insert(name, t);
                    }
                }
                Ok(all)
            }
        }
    }
}

/// Writes a run directory `out` (its `config.toml` and one checkpoint at step 0) holding the
/// reference's weights in the models `config` builds, which `octorm eval --checkpoint out`
/// plays. The environment and the extractor are built once to size the models as `train` does.
/// The return normaliser and the optimisers start fresh (the reference's state dict holds
/// neither).
pub fn import_reference(
    config: &Config,
    resolved_toml: &str,
    files: &ReferenceFiles,
    out: &Path,
) -> anyhow::Result<PathBuf> {
    let src = files.read()?;
    let env = crate::env::make(&config.env).context("cannot build the environment")?;
    let space = env.action_space();
    let obj_dim = Perception::new(config, env.as_ref())?.obj_dim;
    let wm_cfg = settings::world_model_config(config, space, obj_dim);
    wm_cfg.validate().context("invalid world-model settings")?;
    let agent_cfg = settings::agent_config(config, wm_cfg.feature_dim(), space);
    let device = Device::flex();
    let mut wm = wm_cfg.init(&device);
    load_world_model(&mut wm, &src).context("the world model's weights")?;
    let mut agent = Agent::new(agent_cfg.clone(), &device);
    load_agent(&mut agent.nets, &agent_cfg, &wm_cfg, &src).context("the actor-critic's weights")?;
    let run = RunDir::create(out, resolved_toml)?;
    let meta = Meta::fresh(
        resolved_toml.to_string(),
        wm_cfg.clone(),
        agent_cfg,
        agent.normalizer.clone(),
        rand_chacha::ChaCha8Rng::seed_from_u64(config.train.seed),
    );
    let wm_optim = WorldModelOptimizer::new(&wm_cfg);
    let saved = checkpoint::save(
        &run.checkpoints(),
        Saving {
            meta: &meta,
            world_model: &wm,
            agent: &agent.nets,
            world_model_optim: wm_optim.optimizer(),
            agent_optim: agent.optim.optimizer(),
            replay: None,
            session: None,
        },
        1,
    )?;
    Ok(saved)
}
