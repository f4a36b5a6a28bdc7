//! One train step, in the reference's order: update the world model on a replayed batch, then
//! on every `train.imagine_every`-th step imagine from replayed contexts and update the
//! actor-critic on the imagined trajectories.

use super::checkpoint::Meta;
use crate::agent::imagination::imagine;
use crate::agent::{Agent, AgentStats, Trajectories};
use crate::config::TrainSection;
use crate::model::{
    Observation, WorldModel, WorldModelBatch, WorldModelConfig, WorldModelOptimizer,
    WorldModelStats,
};
use crate::replay::{Batch, ReplayBuffer};
use burn::module::Module;
use burn::tensor::{Device, Int, Tensor, TensorData};
use rand_chacha::ChaCha8Rng;
use std::time::Instant;

/// Why a train step stopped.
pub(crate) enum StepFailure {
    /// This loss or actor-critic value is NaN or infinite.
    NonFinite(&'static str),
    Replay(anyhow::Error),
}

/// What one train step did.
pub(crate) struct StepReport {
    pub(crate) world_model: WorldModelStats,
    /// The last actor-critic update's stats, on the steps that update it.
    pub(crate) actor_critic: Option<AgentStats>,
    /// Seconds in the world-model update, imagination and the actor-critic updates.
    pub(crate) seconds: [f64; 3],
}

/// One train step per the schedule (`train.imagine_every` = n): a world-model update on a
/// replayed batch of `batch_size x batch_length`; on every n-th, `n x imagine_batch_size`
/// trajectories imagined in one batch from replayed contexts, then n actor-critic updates, one
/// per `imagine_batch_size` slice, each importance-weighted against the actor that imagined
/// the batch (the first update is on-policy, ratio 1). This is the reference's
/// `Agent.update` with `ppo_ratio` = n; n = 1 is one imagination and one REINFORCE update per
/// world-model update. Counts go into `meta`. The error names a non-finite loss.
#[allow(clippy::too_many_arguments)]
pub(crate) fn train_step(
    wm: WorldModel,
    wm_optim: &mut WorldModelOptimizer,
    agent: &mut Agent,
    replay: &ReplayBuffer,
    rng: &mut ChaCha8Rng,
    t: &TrainSection,
    meta: &mut Meta,
    inject_nan: bool,
    device: &Device,
) -> (WorldModel, Result<StepReport, StepFailure>) {
    let t0 = Instant::now();
    let (wm, stats) = update_world_model(wm, wm_optim, replay, rng, t, inject_nan, device);
    let stats = match stats {
        Ok(s) => s,
        Err(e) => return (wm, Err(e)),
    };
    meta.train_steps += 1;
    let t_wm = t0.elapsed().as_secs_f64();
    if let Some(name) = finite(&stats.losses) {
        return (wm, Err(StepFailure::NonFinite(name)));
    }
    let n = t.imagine_every.max(1);
    if !meta.train_steps.is_multiple_of(n as u64) {
        let report = StepReport {
            world_model: stats,
            actor_critic: None,
            seconds: [t_wm, 0.0, 0.0],
        };
        return (wm, Ok(report));
    }
    let traj = match imagine_from_replay(&wm, agent, replay, rng, t, device) {
        Ok(traj) => traj,
        Err(e) => return (wm, Err(e)),
    };
    meta.imaginations += 1;
    let t_imagine = t0.elapsed().as_secs_f64();
    let last = match update_actor_critic(agent, &traj, n, t.imagine_batch_size, meta) {
        Ok(last) => last,
        Err(e) => return (wm, Err(e)),
    };
    let t_all = t0.elapsed().as_secs_f64();
    let report = StepReport {
        world_model: stats,
        actor_critic: last,
        seconds: [t_wm, t_imagine - t_wm, t_all - t_imagine],
    };
    (wm, Ok(report))
}

/// The world-model update on a replayed `batch_size x batch_length` batch (its reward made NaN
/// with `inject_nan`, the NaN guard's test hook).
fn update_world_model(
    wm: WorldModel,
    wm_optim: &mut WorldModelOptimizer,
    replay: &ReplayBuffer,
    rng: &mut ChaCha8Rng,
    t: &TrainSection,
    inject_nan: bool,
    device: &Device,
) -> (WorldModel, Result<WorldModelStats, StepFailure>) {
    let batch = match replay.sample(t.batch_size, t.batch_length, rng) {
        Ok(b) => b,
        Err(e) => return (wm, Err(StepFailure::Replay(e.into()))),
    };
    let mut model_batch = to_model_batch(&batch, wm.config(), &device.clone().autodiff());
    if inject_nan {
        model_batch.rewards = model_batch.rewards.mul_scalar(f32::NAN);
    }
    let (wm, stats) = wm_optim.step(wm, &model_batch);
    (wm, Ok(stats))
}

/// `imagine_every x imagine_batch_size` trajectories of `imagine_horizon` steps, imagined in one
/// batch from replayed contexts of `imagine_context` steps, on the autodiff device for the
/// actor-critic's update.
fn imagine_from_replay(
    wm: &WorldModel,
    agent: &Agent,
    replay: &ReplayBuffer,
    rng: &mut ChaCha8Rng,
    t: &TrainSection,
    device: &Device,
) -> Result<Trajectories, StepFailure> {
    let n = t.imagine_every.max(1);
    let context = replay
        .sample(n * t.imagine_batch_size, t.imagine_context, rng)
        .map_err(|e| StepFailure::Replay(e.into()))?;
    let wm = wm.valid();
    let obs = to_observation(&context, wm.config(), device);
    let actions = Tensor::<2, Int>::from_data(
        TensorData::new(context.actions.clone(), [context.batch, context.len]),
        device,
    );
    let traj = imagine(
        &wm,
        &agent.nets.actor.valid(),
        agent.config.policy,
        &obs,
        actions,
        t.imagine_horizon,
    );
    Ok(Trajectories {
        features: traj.features.autodiff(),
        actions: traj.actions.autodiff(),
        rewards: traj.rewards.autodiff(),
        continues: traj.continues.autodiff(),
        // One update per imagination needs no ratio: it would be 1.
        behaviour_log_probs: traj
            .behaviour_log_probs
            .filter(|_| n > 1)
            .map(|p| p.autodiff()),
    })
}

/// `n` actor-critic updates, one on each `batch`-sized slice of `traj`; the last one's stats.
fn update_actor_critic(
    agent: &mut Agent,
    traj: &Trajectories,
    n: usize,
    batch: usize,
    meta: &mut Meta,
) -> Result<Option<AgentStats>, StepFailure> {
    let mut last = None;
    for i in 0..n {
        let ac = agent.update(&traj.slice(i * batch..(i + 1) * batch));
        meta.actor_critic_steps += 1;
        if let Some(name) = finite(&ac.values) {
            return Err(StepFailure::NonFinite(name));
        }
        last = Some(ac);
    }
    Ok(last)
}

/// The first of `stats` that is NaN or infinite.
fn finite(stats: &[(&'static str, f32)]) -> Option<&'static str> {
    stats.iter().find(|(_, v)| !v.is_finite()).map(|(n, _)| *n)
}

/// Host batch → model tensors on `device`.
pub fn to_model_batch(b: &Batch, cfg: &WorldModelConfig, device: &Device) -> WorldModelBatch {
    let (n, t) = (b.batch, b.len);
    WorldModelBatch {
        observation: to_observation(b, cfg, device),
        actions: Tensor::from_data(TensorData::new(b.actions.clone(), [n, t]), device),
        rewards: Tensor::from_data(TensorData::new(b.rewards.clone(), [n, t]), device),
        terminations: Tensor::from_data(TensorData::new(b.terminations.clone(), [n, t]), device),
    }
}

/// A host batch's observations as model tensors on `device`.
pub(crate) fn to_observation(b: &Batch, cfg: &WorldModelConfig, device: &Device) -> Observation {
    let (n, t, s) = (b.batch, b.len, cfg.image_size);
    Observation {
        objects: cfg.modules.has_objects().then(|| {
            Tensor::from_data(
                TensorData::new(b.objects.clone(), [n, t, cfg.num_objects, cfg.obj_dim]),
                device,
            )
        }),
        frames: cfg
            .modules
            .has_visual()
            .then(|| Tensor::from_data(TensorData::new(b.frames.clone(), [n, t, 3, s, s]), device)),
    }
}
