//! Timing of the world model's two hot paths, in the shape of the paper's runtime table B: one
//! gradient step on a training batch, and imagination (context pass plus a 16-step horizon).
//!
//! Used by `benches/world_model.rs`; the CLI can expose it as `octorm bench world-model`.

use std::io::Write;
use std::time::Instant;

use burn::module::{Module, ModuleVisitor, Param};
use burn::tensor::{Device, Distribution, Int, Tensor, TensorData};

use crate::model::config::{ModuleSelection, WorldModelConfig};
use crate::model::error::ModelError;
use crate::model::optim::WorldModelOptimizer;
use crate::model::world_model::{Observation, WorldModelBatch};

/// One configuration to time.
#[derive(Debug, Clone)]
pub struct BenchCase {
    /// Name used to select the case and to label its column.
    pub name: &'static str,
    /// The model.
    pub config: WorldModelConfig,
    /// Training sequences per gradient step.
    pub train_batch: usize,
    /// Steps per training sequence.
    pub train_len: usize,
    /// Imagined trajectories.
    pub imagine_batch: usize,
    /// Real context steps before imagining.
    pub context: usize,
    /// Imagined steps.
    pub horizon: usize,
}

impl BenchCase {
    fn paper(name: &'static str, modules: ModuleSelection, k: usize) -> Self {
        Self {
            name,
            config: WorldModelConfig::paper(modules, k, 2048, 18),
            train_batch: 32,
            train_len: 32,
            imagine_batch: 512,
            context: 4,
            horizon: 16,
        }
    }
}

/// All known cases: the paper's sizes (Cutie 2048-d objects, 18 actions) for K = 2 and 3 with
/// both modules, visual only (STORM) and objects only, the paper's K = 2 model at the training
/// issue's target shape, and a small configuration that runs in seconds on a CPU.
pub fn cases() -> Vec<BenchCase> {
    let small = WorldModelConfig {
        obj_dim: 128,
        object_hidden: 256,
        object_embed: 64,
        object_categoricals: 8,
        object_classes: 8,
        image_size: 32,
        visual_channels: 16,
        visual_categoricals: 16,
        visual_classes: 16,
        d_model: 64,
        ffn_hidden: 128,
        ..WorldModelConfig::paper(ModuleSelection::Both, 2, 128, 18)
    };
    vec![
        BenchCase::paper("paper-both-k2", ModuleSelection::Both, 2),
        BenchCase::paper("paper-both-k3", ModuleSelection::Both, 3),
        BenchCase::paper("paper-visual", ModuleSelection::Visual, 0),
        BenchCase::paper("paper-objects-k2", ModuleSelection::Objects, 2),
        // The shape of the training issue's speed target (docs/performance.md): a world-model
        // batch of 16 x 32 and a quarter of a 4 x 128 = 512-trajectory imagination, which is
        // how that target counts imagination into one amortised train step.
        BenchCase {
            train_batch: 16,
            imagine_batch: 128,
            ..BenchCase::paper("target-both-k2", ModuleSelection::Both, 2)
        },
        BenchCase {
            name: "small",
            config: small,
            train_batch: 8,
            train_len: 16,
            imagine_batch: 64,
            context: 4,
            horizon: 16,
        },
    ]
}

/// What to run.
#[derive(Debug, Clone)]
pub struct BenchOptions {
    /// Case names (see [`cases`]); `"all"` selects every case.
    pub cases: Vec<String>,
    /// Timed repetitions per measurement (the median is reported).
    pub reps: usize,
    /// Untimed repetitions before timing.
    pub warmup: usize,
    /// Which parts to time.
    pub parts: BenchParts,
    /// Where to run (without autodiff; the gradient step adds it).
    pub device: Device,
}

/// Which halves of the benchmark to run.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum BenchParts {
    /// Gradient step and imagination.
    All,
    /// Only the gradient step.
    Train,
    /// Only imagination.
    Imagine,
}

impl Default for BenchOptions {
    fn default() -> Self {
        Self {
            cases: vec!["small".into()],
            reps: 3,
            warmup: 1,
            parts: BenchParts::All,
            device: Device::flex(),
        }
    }
}

/// Median milliseconds per part of one case.
#[derive(Debug, Clone)]
pub struct BenchResult {
    /// The case.
    pub case: &'static str,
    /// `(part, milliseconds)`, parts named as in the paper's table B.
    pub parts: Vec<(&'static str, f64)>,
}

fn median(mut v: Vec<f64>) -> f64 {
    v.sort_by(f64::total_cmp);
    v[v.len() / 2]
}

fn random_observation(cfg: &WorldModelConfig, b: usize, t: usize, device: &Device) -> Observation {
    let s = cfg.image_size;
    Observation {
        objects: cfg.modules.has_objects().then(|| {
            Tensor::random(
                [b, t, cfg.num_objects, cfg.obj_dim],
                Distribution::Normal(0.0, 1.0),
                device,
            )
        }),
        frames: cfg.modules.has_visual().then(|| {
            Tensor::random(
                [b, t, cfg.image_channels, s, s],
                Distribution::Uniform(0.0, 1.0),
                device,
            )
        }),
    }
}

fn random_actions<const D: usize>(
    cfg: &WorldModelConfig,
    shape: [usize; D],
    seed: usize,
    device: &Device,
) -> Tensor<D, Int> {
    let n: usize = shape.iter().product();
    let values: Vec<i64> = (0..n)
        .map(|i| ((i * 7919 + seed * 31) % cfg.num_actions) as i64)
        .collect();
    Tensor::from_data(TensorData::new(values, shape), device)
}

fn random_batch(case: &BenchCase, device: &Device) -> WorldModelBatch {
    let (b, t) = (case.train_batch, case.train_len);
    let cfg = &case.config;
    WorldModelBatch {
        observation: random_observation(cfg, b, t, device),
        actions: random_actions(cfg, [b, t], 0, device),
        rewards: Tensor::random([b, t], Distribution::Normal(0.0, 1.0), device),
        terminations: Tensor::random([b, t], Distribution::Bernoulli(0.05), device),
    }
}

/// Draws every parameter of `module` now. burn initialises a parameter on its first use, so
/// in a fresh model the first forward pass also drew the initial weights (in `perf`, burn's
/// per-element sampler was 6 % of a one-step `bench world-model target-both-k2`; that first
/// step took 0.3-1.1 s less with this, in two alternated pairs), which a bench with
/// `--warmup 0` timed as part of its first step. The PyTorch reference initialises at
/// construction, outside its timing.
pub fn materialize_params<M: Module>(module: &M) {
    struct Touch;
    impl ModuleVisitor for Touch {
        fn visit_float<const D: usize>(&mut self, param: &Param<Tensor<D>>) {
            let _ = param.val();
        }
    }
    module.visit(&mut Touch);
}

/// Times one case.
pub fn run_case(case: &BenchCase, opts: &BenchOptions) -> BenchResult {
    let device = opts.device.clone();
    device.seed(0);
    let train_device = device.clone().autodiff();
    let reps = opts.reps.max(1);
    let mut model = case.config.init(&train_device);
    materialize_params(&model);
    let mut parts = Vec::new();

    if opts.parts != BenchParts::Imagine {
        let batch = random_batch(case, &train_device);
        let mut optim = WorldModelOptimizer::new(&case.config);
        let mut times = Vec::new();
        for i in 0..opts.warmup + reps {
            let start = Instant::now();
            // The step reads the losses back to the host, so the work is done when it returns.
            let (next, _) = optim.step(model, &batch);
            model = next;
            if i >= opts.warmup {
                times.push(start.elapsed().as_secs_f64() * 1e3);
            }
        }
        parts.push(("world_model_gradient_step", median(times)));
    }

    if opts.parts != BenchParts::Train {
        let model = model.valid();
        let cfg = &case.config;
        let b = case.imagine_batch;
        let context = random_observation(cfg, b, case.context, &device);
        let context_actions = random_actions(cfg, [b, case.context], 1, &device);
        let mut total = Vec::new();
        let mut first = Vec::new();
        let mut last = Vec::new();
        for i in 0..opts.warmup + reps {
            let start = Instant::now();
            let mut state =
                model.start_imagination(&context, context_actions.clone(), case.horizon);
            let mut step_times = Vec::with_capacity(case.horizon);
            for h in 0..case.horizon {
                let step_start = Instant::now();
                let actions = random_actions(cfg, [b], h, &device);
                let step = model.imagine_step(&mut state, actions);
                // Reading the outputs back makes sure the step has been computed.
                let _ = step.reward.into_data();
                let _ = model.state_features(&state).slice(0..1).into_data();
                step_times.push(step_start.elapsed().as_secs_f64() * 1e3);
            }
            if i >= opts.warmup {
                total.push(start.elapsed().as_secs_f64() * 1e3);
                first.push(step_times[0]);
                last.push(*step_times.last().unwrap());
            }
        }
        parts.push(("world_model_imagination", median(total)));
        parts.push(("first_step_imagination", median(first)));
        parts.push(("last_step_imagination_16_steps", median(last)));
    }
    BenchResult {
        case: case.name,
        parts,
    }
}

/// Runs the selected cases and writes a table (`part,<case>,...`, milliseconds) to `out`.
pub fn run(opts: &BenchOptions, out: &mut impl Write) -> Result<Vec<BenchResult>, ModelError> {
    let all = cases();
    let selected: Vec<BenchCase> = if opts.cases.iter().any(|c| c == "all") {
        all
    } else {
        opts.cases
            .iter()
            .map(|name| {
                all.iter().find(|c| c.name == name).cloned().ok_or_else(|| {
                    let known: Vec<&str> = all.iter().map(|c| c.name).collect();
                    ModelError::InvalidInput(format!(
                        "unknown bench case {name:?} (known: {})",
                        known.join(", ")
                    ))
                })
            })
            .collect::<Result<_, _>>()?
    };
    let mut results = Vec::new();
    for case in &selected {
        let r = run_case(case, opts);
        let _ = writeln!(
            out,
            "# {}: train {}x{}, imagine {}x{} after {} context steps, {} reps (median ms)",
            case.name,
            case.train_batch,
            case.train_len,
            case.imagine_batch,
            case.horizon,
            case.context,
            opts.reps
        );
        for (part, ms) in &r.parts {
            let _ = writeln!(out, "#   {part}: {ms:.1} ms");
        }
        results.push(r);
    }
    if let Some(first) = results.first() {
        let header: Vec<&str> = results.iter().map(|r| r.case).collect();
        let _ = writeln!(out, "part,{}", header.join(","));
        for (i, (part, _)) in first.parts.iter().enumerate() {
            let row: Vec<String> = results
                .iter()
                .map(|r| {
                    r.parts
                        .get(i)
                        .map_or(String::new(), |p| format!("{:.1}", p.1))
                })
                .collect();
            let _ = writeln!(out, "{part},{}", row.join(","));
        }
    }
    Ok(results)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn every_case_is_a_valid_config_and_unknown_names_are_refused() {
        for case in cases() {
            case.config.validate().unwrap();
            assert!(case.context + case.horizon <= case.config.max_seq_len);
        }
        let opts = BenchOptions {
            cases: vec!["nope".into()],
            ..BenchOptions::default()
        };
        assert!(run(&opts, &mut Vec::new()).is_err());
    }
}
