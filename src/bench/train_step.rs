//! `octorm bench train-step`: the amortised train step exactly as the training loop runs it
//! ([`train_step`] on a replay of random steps), per part and in total, and the policy's sample
//! step as acting runs it ([`ActingHistory::step`]), in the shape of the paper's runtime table. The sample step is
//! timed twice: with the case's acting context (re-encoding it every step, as the reference)
//! and with cached posteriors (one frame encoded a step).
//!
//! One amortised step is one world-model update plus `1 / imagine_every` of an imagination and
//! of its `imagine_every` actor-critic updates: the mean over whole schedule cycles.

use std::io::Write;
use std::time::Instant;

use anyhow::Context;
use burn::module::Module;
use burn::tensor::Device;
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

use super::world_model::materialize_params;
use crate::agent::Agent;
use crate::config::{ActingContext, Config, Modules, TrainSection};
use crate::env::ActionSpace;
use crate::model::{WorldModel, WorldModelOptimizer};
use crate::replay::{ReplayBuffer, Transition};
use crate::train::acting::{ActingHistory, Choice, Perceived, single_observation};
use crate::train::checkpoint::Meta;
use crate::train::settings;
use crate::train::step::{StepFailure, train_step};

/// One configuration to time: the paper's model on a synthetic replay.
#[derive(Debug, Clone)]
pub struct TrainStepCase {
    pub name: &'static str,
    pub description: &'static str,
    pub config: Config,
    /// Feature length of each object (2048: the paper's Cutie features).
    pub obj_dim: usize,
    pub actions: usize,
}

fn paper_case(
    name: &'static str,
    description: &'static str,
    modules: Modules,
    objects: usize,
    batch: usize,
    imagine: usize,
) -> TrainStepCase {
    let mut config = Config::default();
    config.world_model.modules = modules;
    config.objects.names = (0..objects).map(|i| format!("object{i}")).collect();
    config.train.batch_size = batch;
    config.train.imagine_batch_size = imagine;
    TrainStepCase {
        name,
        description,
        config,
        obj_dim: 2048,
        actions: 18,
    }
}

/// A shipped config as it trains, with the built-in extractor's feature length for its
/// objects and `actions` actions (the game's).
fn shipped_case(
    name: &'static str,
    description: &'static str,
    config: &str,
    actions: usize,
) -> TrainStepCase {
    // Shipped configs and their annotation sets are embedded and loaded by the tests, so a
    // failure here is a broken build, not bad input.
    let config = crate::config::load(config, &[])
        .unwrap_or_else(|e| panic!("the shipped config {config}: {e}"))
        .config;
    let obj_dim = crate::objects::build(&config.objects)
        .unwrap_or_else(|e| panic!("the extractor of {name}: {e}"))
        .map_or(0, |e| e.feature_dim());
    TrainStepCase {
        name,
        description,
        config,
        obj_dim,
        actions,
    }
}

/// The known cases: the reference's "cpu" shape (world-model batch 16 x 32, imagination
/// 4 x 128) for both modules, visual only and objects only, the paper's shape (32 x 32,
/// 4 x 512), the shipped CPU config for Boxing as it trains (`atari-cpu/boxing.toml`: the
/// built-in extractor's 2 x 72 features, 18 actions), and a tiny one that runs in seconds
/// (for tests).
pub fn cases() -> Vec<TrainStepCase> {
    let mut small = paper_case("small", "a tiny model (test size)", Modules::Both, 2, 4, 8);
    let c = &mut small.config;
    c.train.batch_length = 8;
    c.train.imagine_context = 2;
    c.train.imagine_horizon = 4;
    c.train.env_context = 4;
    c.world_model.d_model = 32;
    c.world_model.ffn_hidden = 64;
    c.world_model.num_heads = 2;
    c.world_model.object_hidden = 32;
    c.world_model.object_embed = 16;
    c.world_model.visual_channels = 4;
    c.world_model.max_seq_len = 16;
    c.agent.hidden = 32;
    c.agent.layers = 1;
    small.obj_dim = 16;
    vec![
        paper_case(
            "cpu-both-k2",
            "the reference's cpu shape, objects + visual, K = 2",
            Modules::Both,
            2,
            16,
            128,
        ),
        paper_case(
            "cpu-visual",
            "the reference's cpu shape, visual only (STORM)",
            Modules::Visual,
            0,
            16,
            128,
        ),
        paper_case(
            "cpu-objects-k2",
            "the reference's cpu shape, objects only, K = 2",
            Modules::Objects,
            2,
            16,
            128,
        ),
        paper_case(
            "paper-both-k2",
            "the paper's shape, objects + visual, K = 2",
            Modules::Both,
            2,
            32,
            512,
        ),
        shipped_case(
            "atari-cpu-boxing",
            "atari-cpu/boxing.toml as it trains, objects only, built-in extractor",
            "atari-cpu/boxing.toml",
            18,
        ),
        small,
    ]
}

/// What one case measured (milliseconds, medians over cycles).
#[derive(Debug, Clone)]
pub struct TrainStepResult {
    pub case: &'static str,
    /// `(part, ms)`: per world-model update, per imagination, per actor-critic update, the
    /// amortised train step and the policy's sample step.
    pub parts: Vec<(&'static str, f64)>,
}

fn median(mut v: Vec<f64>) -> f64 {
    v.sort_by(f64::total_cmp);
    v[v.len() / 2]
}

/// A replay of `steps` random transitions in episodes of 200 steps.
fn random_replay(c: &Config, obj_dim: usize, actions: usize, steps: usize) -> ReplayBuffer {
    let cfg = settings::replay_config(c, obj_dim);
    let mut rng = ChaCha8Rng::seed_from_u64(1);
    let mut replay = ReplayBuffer::new(cfg.clone());
    let s = cfg.image_size;
    for i in 0..steps {
        let frame: Vec<u8> = (0..s * s * 3).map(|_| rng.random::<u8>()).collect();
        let objects: Vec<f32> = (0..cfg.num_objects * cfg.obj_dim)
            .map(|_| rng.random::<f32>() - 0.5)
            .collect();
        let presence = vec![true; cfg.num_objects];
        replay
            .push(Transition {
                frame: &frame,
                objects: &objects,
                presence: &presence,
                action: rng.random_range(0..actions as u32),
                reward: if rng.random::<f64>() < 0.05 { 1.0 } else { 0.0 },
                terminated: i % 200 == 199,
                life_lost: false,
                first: i % 200 == 0,
            })
            .expect("random transitions fit the replay");
    }
    replay
}

/// Timed policy sample steps, at least.
const POLICY_STEPS: usize = 30;

/// Times one case: `warmup` untimed and `reps` timed schedule cycles (none with
/// `policy_only`), and `reps` (at least [`POLICY_STEPS`]) policy steps after filling the acting
/// context.
pub fn run_case(
    case: &TrainStepCase,
    device: &Device,
    warmup: usize,
    reps: usize,
    policy_only: bool,
) -> anyhow::Result<TrainStepResult> {
    let c = &case.config;
    let t = &c.train;
    let space = ActionSpace::Discrete(case.actions);
    let wm_cfg = settings::world_model_config(c, space, case.obj_dim);
    wm_cfg
        .validate()
        .with_context(|| format!("bench case {}", case.name))?;
    let agent_cfg = settings::agent_config(c, wm_cfg.feature_dim(), space);
    device.seed(0);
    let train_device = device.clone().autodiff();
    let mut wm = wm_cfg.init(&train_device);
    let mut agent = Agent::new(agent_cfg, &train_device);
    materialize_params(&wm);
    materialize_params(&agent.nets);
    let mut parts = Vec::new();
    if !policy_only {
        // On a worker of rayon's pool, as training runs (`train::train`).
        let agent = &mut agent;
        (wm, parts) = rayon::scope(move |_| time_schedule(case, wm, agent, device, warmup, reps))?;
    }

    // The policy's sample step as acting runs it: the acting context through the world model,
    // then the actor; with the configured context (the reference's re-encoding by default)
    // and with cached posteriors, which encode one frame a step.
    let wm_v = wm.valid();
    let agent_v = Agent {
        nets: agent.nets.valid(),
        ..Agent::new(agent.config.clone(), device)
    };
    let policy = |mode| time_policy(&wm_v, &agent_v, t, mode, warmup, reps, device);
    let policy_ms = policy(t.acting_context);
    let cached_ms = if t.acting_context == ActingContext::Cached {
        policy_ms
    } else {
        policy(ActingContext::Cached)
    };
    parts.push(("policy_sample_step", policy_ms));
    parts.push(("policy_sample_step_cached", cached_ms));
    Ok(TrainStepResult {
        case: case.name,
        parts,
    })
}

/// `warmup` untimed and `reps` timed schedule cycles of [`train_step`] (per
/// `train.imagine_every` world-model updates, one imagination and that many actor-critic
/// updates) on a replay of random steps; returns the trained world model and the parts'
/// medians in milliseconds.
fn time_schedule(
    case: &TrainStepCase,
    mut wm: WorldModel,
    agent: &mut Agent,
    device: &Device,
    warmup: usize,
    reps: usize,
) -> anyhow::Result<(WorldModel, Vec<(&'static str, f64)>)> {
    let c = &case.config;
    let t = &c.train;
    let mut wm_optim = WorldModelOptimizer::new(wm.config());
    let steps = (t.batch_length * 4).max(1000);
    let replay = random_replay(c, case.obj_dim, case.actions, steps);
    let mut rng = ChaCha8Rng::seed_from_u64(2);
    let mut meta = Meta::fresh(
        String::new(),
        wm.config().clone(),
        agent.config.clone(),
        agent.normalizer.clone(),
        rng.clone(),
    );
    let n = t.imagine_every.max(1);
    let (mut wm_ms, mut imagine_ms, mut ac_ms, mut cycle_ms) =
        (Vec::new(), Vec::new(), Vec::new(), Vec::new());
    for cycle in 0..warmup + reps.max(1) {
        let mut total = [0f64; 3];
        let started = Instant::now();
        for _ in 0..n {
            let (w, report) = train_step(
                wm,
                &mut wm_optim,
                agent,
                &replay,
                &mut rng,
                t,
                &mut meta,
                false,
                device,
            );
            wm = w;
            let report = match report {
                Ok(r) => r,
                Err(StepFailure::NonFinite(name)) => {
                    anyhow::bail!("{name} is not finite in bench case {}", case.name)
                }
                Err(StepFailure::Replay(e)) => return Err(e),
            };
            for (sum, s) in total.iter_mut().zip(report.seconds) {
                *sum += s;
            }
        }
        if cycle >= warmup {
            cycle_ms.push(started.elapsed().as_secs_f64() * 1e3 / n as f64);
            wm_ms.push(total[0] * 1e3 / n as f64);
            imagine_ms.push(total[1] * 1e3);
            ac_ms.push(total[2] * 1e3 / n as f64);
        }
    }
    Ok((
        wm,
        vec![
            ("world_model_update", median(wm_ms)),
            ("imagination", median(imagine_ms)),
            ("actor_critic_update", median(ac_ms)),
            ("amortised_train_step", median(cycle_ms)),
        ],
    ))
}

/// The median of at least [`POLICY_STEPS`] timed policy steps with acting context `mode`,
/// after `warmup` untimed ones and a full context, on random frames and object features.
fn time_policy(
    wm: &WorldModel,
    agent: &Agent,
    t: &TrainSection,
    mode: ActingContext,
    warmup: usize,
    reps: usize,
    device: &Device,
) -> f64 {
    let wm_cfg = wm.config();
    let mut history = ActingHistory::new(t.env_context, mode);
    let mut ms = Vec::new();
    let mut rng = ChaCha8Rng::seed_from_u64(3);
    let side = wm_cfg.image_size;
    let k = if wm_cfg.modules.has_objects() {
        wm_cfg.num_objects
    } else {
        0
    };
    // At least POLICY_STEPS timed steps: a step takes milliseconds, and the median of two
    // (as many as `reps`) swung by 30 % between runs.
    for i in 0..(t.env_context + 4 + warmup + reps.max(POLICY_STEPS)) {
        let perceived = Perceived {
            frame: (0..side * side * 3).map(|_| rng.random::<u8>()).collect(),
            objects: (0..k * wm_cfg.obj_dim)
                .map(|_| rng.random::<f32>() - 0.5)
                .collect(),
            presence: vec![true; k],
        };
        let obs = single_observation(&perceived, wm_cfg, device);
        // An episode's first step is a NOOP, as in training: there is no history yet. The
        // step is timed with its recording into the history, as acting runs it.
        let start = Instant::now();
        history.step(wm, agent, obs, &mut rng, |_| Choice::Policy {
            greedy: false,
        });
        let elapsed = start.elapsed().as_secs_f64() * 1e3;
        if i >= t.env_context + 4 + warmup {
            ms.push(elapsed);
        }
    }
    median(ms)
}

/// Runs the named cases (`"all"`: every case but `small`), all parts or with `policy_only`
/// the policy sample steps alone, and writes each case's figures and then a
/// `part,<case>,...` table in milliseconds to `out`.
pub fn run(
    names: &[String],
    device: &Device,
    warmup: usize,
    reps: usize,
    policy_only: bool,
    out: &mut impl Write,
) -> anyhow::Result<Vec<TrainStepResult>> {
    let all = cases();
    let selected: Vec<&TrainStepCase> = if names.iter().any(|n| n == "all") {
        all.iter().filter(|c| c.name != "small").collect()
    } else {
        names
            .iter()
            .map(|name| {
                all.iter().find(|c| c.name == name).ok_or_else(|| {
                    let known: Vec<&str> = all.iter().map(|c| c.name).collect();
                    anyhow::anyhow!(
                        "unknown bench case {name:?} (known: {}, all)",
                        known.join(", ")
                    )
                })
            })
            .collect::<anyhow::Result<_>>()?
    };
    let mut results = Vec::new();
    for case in selected {
        let t = &case.config.train;
        writeln!(
            out,
            "# {}: {}; world model {}x{}, imagination {} x {}x{} every {} updates after {} context steps; acting context {}; {} (median ms)",
            case.name,
            case.description,
            t.batch_size,
            t.batch_length,
            t.imagine_every,
            t.imagine_batch_size,
            t.imagine_horizon,
            t.imagine_every,
            t.imagine_context,
            t.env_context,
            if policy_only {
                "policy sample steps only".to_string()
            } else {
                format!("{} timed cycles", reps.max(1))
            }
        )?;
        let r = run_case(case, device, warmup, reps, policy_only)?;
        for (part, ms) in &r.parts {
            writeln!(out, "#   {part}: {ms:.1} ms")?;
        }
        out.flush()?;
        results.push(r);
    }
    if let Some(first) = results.first() {
        let header: Vec<&str> = results.iter().map(|r| r.case).collect();
        writeln!(out, "part,{}", header.join(","))?;
        for (i, (part, _)) in first.parts.iter().enumerate() {
            let row: Vec<String> = results
                .iter()
                .map(|r| format!("{:.1}", r.parts[i].1))
                .collect();
            writeln!(out, "{part},{}", row.join(","))?;
        }
    }
    Ok(results)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_small_case_times_every_part_and_unknown_names_are_refused() {
        let mut out = Vec::new();
        let r = run(&["small".into()], &Device::flex(), 0, 1, false, &mut out).unwrap();
        let parts: Vec<&str> = r[0].parts.iter().map(|p| p.0).collect();
        assert_eq!(
            parts,
            [
                "world_model_update",
                "imagination",
                "actor_critic_update",
                "amortised_train_step",
                "policy_sample_step",
                "policy_sample_step_cached"
            ]
        );
        assert!(r[0].parts.iter().all(|p| p.1 > 0.0), "{:?}", r[0].parts);
        let text = String::from_utf8(out).unwrap();
        assert!(text.contains("part,small"), "{text}");
        assert!(
            run(
                &["nope".into()],
                &Device::flex(),
                0,
                1,
                false,
                &mut Vec::new()
            )
            .is_err()
        );
    }

    #[test]
    fn policy_only_times_the_sample_steps_alone() {
        let mut out = Vec::new();
        let r = run(&["small".into()], &Device::flex(), 0, 1, true, &mut out).unwrap();
        let parts: Vec<&str> = r[0].parts.iter().map(|p| p.0).collect();
        assert_eq!(parts, ["policy_sample_step", "policy_sample_step_cached"]);
        assert!(r[0].parts.iter().all(|p| p.1 > 0.0), "{:?}", r[0].parts);
        let text = String::from_utf8(out).unwrap();
        assert!(
            text.contains("; policy sample steps only (median ms)"),
            "{text}"
        );
    }

    #[test]
    fn every_case_is_a_valid_model_inside_its_trained_positions() {
        for case in cases() {
            let space = ActionSpace::Discrete(case.actions);
            let wm = settings::world_model_config(&case.config, space, case.obj_dim);
            wm.validate().unwrap();
            let t = &case.config.train;
            assert!(
                t.imagine_context + t.imagine_horizon <= t.batch_length,
                "{}",
                case.name
            );
            assert!(t.batch_length <= wm.max_seq_len, "{}", case.name);
        }
    }
}
