//! Numerical parity with the reference (weipu-zhang/OC-STORM at 90a6c28).
//!
//! `tests/data/parity/<agent>.safetensors` holds what the reference's own classes computed,
//! in PyTorch on the CPU in float32, for its three agents at small shapes, recorded by
//! `scripts/reference/make_goldens.py` (see there for what each tensor is). Here octorm loads
//! the reference's weights through its name map (`octorm::reference`), takes the same batch and
//! the same uniform draws for every categorical sample, and must compute the same numbers:
//! the world model's forward values, losses, gradients and Adam step; imagination from the
//! updated model; the actor-critic update on the reference's imagination; the acting path's
//! policy. Every shape and setting is read from the manifest beside each file, so goldens made
//! at another seed or shape with the same script pass without a code change.
//!
//! Tolerances (`docs/parity.md` says why they are these): forward values and losses within
//! 1e-5 relative or 1e-6 absolute, gradients and updated parameters within 1e-4 relative or
//! 1e-6 absolute of the tensor's largest value. The test prints the largest differences per
//! quantity and writes them as Markdown to `$OCTORM_PARITY_REPORT` when that is set.

use burn::module::{Module, ModuleVisitor, Param, ParamId};
use burn::optim::GradientsParams;
use burn::tensor::{Device, Int, Tensor, TensorData};
use octorm::agent::imagination::imagine;
use octorm::agent::policy::PolicyKind;
use octorm::agent::{Agent, AgentConfig, Trajectories};
use octorm::config::ActingContext;
use octorm::model::{
    Backbone, ModuleSelection, Observation, WorldModel, WorldModelBatch, WorldModelConfig,
    WorldModelOptimizer, draws,
};
use octorm::reference::{self, OctormTensors, ReferenceTensors};
use octorm::train::{ActingHistory, Choice};
use rand::SeedableRng;
use std::collections::BTreeMap;
use std::fmt::Write as _;
use std::path::PathBuf;

struct Golden {
    t: ReferenceTensors,
    manifest: serde_json::Value,
}

impl Golden {
    fn load(agent: &str) -> Self {
        // Goldens made elsewhere (another seed or shape) with `OCTORM_PARITY_GOLDENS=DIR`.
        let dir = std::env::var_os("OCTORM_PARITY_GOLDENS")
            .map(PathBuf::from)
            .unwrap_or_else(|| PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("tests/data/parity"));
        let manifest: serde_json::Value = serde_json::from_str(
            &std::fs::read_to_string(dir.join(format!("{agent}.json"))).expect("a manifest"),
        )
        .expect("manifest JSON");
        let t = ReferenceTensors::read(&dir.join(format!("{agent}.safetensors"))).expect("goldens");
        Self { t, manifest }
    }

    fn shape(&self, key: &str) -> usize {
        self.manifest["shapes"][key]
            .as_u64()
            .unwrap_or_else(|| panic!("the manifest has no shapes.{key}")) as usize
    }

    /// Held keys (multi-binary actions), 0 for discrete actions.
    fn keys(&self) -> usize {
        self.manifest["shapes"]["keys"].as_u64().unwrap_or(0) as usize
    }

    /// Values per step of `batch/actions` and `imagine/actions`: 1, or one per key.
    fn action_width(&self) -> usize {
        self.keys().max(1)
    }

    /// Actions as octorm stores them: indices, or key states as bitmasks (bit `i` = key `i`).
    fn codes(&self, values: &[f32]) -> Vec<i64> {
        values
            .chunks_exact(self.action_width())
            .map(|step| {
                if self.keys() == 0 {
                    step[0] as i64
                } else {
                    step.iter().enumerate().map(|(i, &b)| (b as i64) << i).sum()
                }
            })
            .collect()
    }

    fn setting(&self, key: &str) -> f32 {
        self.manifest["agent_settings"][key]
            .as_f64()
            .expect("a setting") as f32
    }

    fn get(&self, name: &str) -> &(Vec<usize>, Vec<f32>) {
        self.t
            .tensors
            .get(name)
            .unwrap_or_else(|| panic!("the goldens have no {name}"))
    }

    fn values(&self, name: &str) -> &[f32] {
        &self.get(name).1
    }

    fn has(&self, name: &str) -> bool {
        self.t.tensors.contains_key(name)
    }

    /// The draws of a phase in the order the reference took them.
    fn draws(&self, phase: &str) -> Vec<(String, Vec<f32>)> {
        let p = format!("draw/{phase}/");
        self.t
            .tensors
            .iter()
            .filter(|(n, _)| n.starts_with(&p))
            .map(|(n, (_, v))| (n.clone(), v.clone()))
            .collect()
    }

    fn modules(&self) -> ModuleSelection {
        match self.manifest["agent"]
            .as_str()
            .expect("the manifest names its agent")
        {
            "agents/vector" => ModuleSelection::Objects,
            "agents/visual" => ModuleSelection::Visual,
            _ => ModuleSelection::Both,
        }
    }

    /// The reference's world model at the manifest's sizes, dropout off.
    fn world_model_config(&self) -> WorldModelConfig {
        let modules = self.modules();
        let s = |k| self.shape(k);
        WorldModelConfig {
            modules,
            backbone: if modules == ModuleSelection::Visual {
                Backbone::Storm
            } else {
                Backbone::SpatialTemporal
            },
            num_objects: s("objects").max(1),
            obj_dim: s("object_dim"),
            num_actions: if self.keys() > 0 {
                self.keys()
            } else {
                s("actions")
            },
            multi_binary: self.keys() > 0,
            key_encoding: octorm::model::KeyEncoding::Pairs,
            object_hidden: s("object_hidden"),
            object_embed: s("object_embed"),
            object_categoricals: s("object_latent"),
            object_classes: s("object_latent"),
            image_size: s("image"),
            image_channels: 3,
            visual_channels: s("stem_channels"),
            vis_final_width: 4,
            visual_categoricals: s("visual_latent"),
            visual_classes: s("visual_latent"),
            d_model: s("d_model"),
            num_layers: s("layers"),
            num_heads: s("heads"),
            ffn_hidden: 2 * s("d_model"),
            dropout: 0.0,
            max_seq_len: s("max_length"),
            ..WorldModelConfig::default()
        }
    }

    fn agent_config(&self, wm: &WorldModelConfig) -> AgentConfig {
        let policy = match self.keys() {
            0 => PolicyKind::Categorical(self.shape("actions")),
            keys => PolicyKind::KeyPairs(keys),
        };
        let mut a = AgentConfig::paper(wm.feature_dim(), policy);
        assert_eq!(a.feature_dim, self.shape("feature_dim"));
        a.hidden = self.shape("policy_hidden");
        a.layers = self.shape("policy_layers");
        a.gamma = self.setting("gamma");
        a.lambda = self.setting("lambda");
        a.entropy_coef = self.setting("entropy_coef");
        a
    }

    fn float<const D: usize>(&self, name: &str, device: &Device) -> Tensor<D> {
        let (shape, v) = self.get(name);
        Tensor::from_data(TensorData::new(v.clone(), shape.clone()), device)
    }

    fn int<const D: usize>(&self, name: &str, device: &Device) -> Tensor<D, Int> {
        let (shape, v) = self.get(name);
        let v: Vec<i64> = v.iter().map(|&x| x as i64).collect();
        Tensor::from_data(TensorData::new(v, shape.clone()), device)
    }

    fn batch(&self, device: &Device) -> WorldModelBatch {
        WorldModelBatch {
            observation: Observation {
                objects: self
                    .has("batch/objects")
                    .then(|| self.float("batch/objects", device)),
                frames: self
                    .has("batch/frames")
                    .then(|| self.float("batch/frames", device)),
            },
            actions: {
                let (shape, v) = self.get("batch/actions");
                Tensor::from_data(TensorData::new(self.codes(v), [shape[0], shape[1]]), device)
            },
            rewards: self.float("batch/rewards", device),
            terminations: self.float("batch/terminations", device),
        }
    }
}

fn host<const D: usize>(t: Tensor<D>) -> Vec<f32> {
    t.into_data()
        .convert::<f32>()
        .try_to_vec::<f32>()
        .expect("f32 values")
}

/// The largest differences of every compared quantity, and the ones out of tolerance.
#[derive(Default)]
struct Report {
    rows: Vec<(String, usize, f32, f32, f32)>,
    failures: Vec<String>,
}

/// How a quantity is compared.
#[derive(Clone, Copy)]
enum Tol {
    /// Element-wise: `|ours - theirs| <= rel |theirs| + abs`.
    Elementwise(f32, f32),
    /// Against the tensor's scale: `|ours - theirs| <= rel max|theirs| + abs` (gradients and
    /// updated parameters: an element that is a sum of cancelling terms has no relative
    /// precision of its own).
    Scaled(f32, f32),
}

const FORWARD: Tol = Tol::Elementwise(1e-5, 1e-6);
const EXACT: Tol = Tol::Elementwise(0.0, 0.0);
/// Values read out of two-hot bins (imagined rewards, and the returns and advantages made
/// from them and the critic's): `symexp(softmax(logits) . bins)` is a 255-term sum over bins in
/// [-20, 20] whose terms cancel to a small value, so its float32 rounding floor is absolute,
/// about 1e-6 of the terms' size (up to 2e-6 seen), not relative to the small result.
const DECODED: Tol = Tol::Elementwise(1e-5, 1e-5);
const GRADIENT: Tol = Tol::Scaled(1e-4, 0.0);

/// Updated parameters: as gradients, and within a thousandth of one step. Adam's first step
/// moves a parameter by `lr g / (|g| + eps)`, which for a gradient near `eps` carries the
/// gradient's own relative error (up to about 1e-3 in elements that are sums of cancelling
/// terms, see the table in docs/parity.md) into the step.
fn updated(lr: f64) -> Tol {
    Tol::Scaled(1e-4, 1e-3 * lr as f32)
}

impl Report {
    fn compare(&mut self, name: &str, ours: &[f32], theirs: &[f32], tol: Tol) {
        assert_eq!(
            ours.len(),
            theirs.len(),
            "{name}: octorm has {} values, the reference {}",
            ours.len(),
            theirs.len()
        );
        let scale = theirs.iter().fold(0f32, |m, x| m.max(x.abs()));
        let (mut max_abs, mut max_rel, mut worst) = (0f32, 0f32, None);
        for (i, (&a, &b)) in ours.iter().zip(theirs).enumerate() {
            let d = (a - b).abs();
            let allowed = match tol {
                Tol::Elementwise(rel, abs) => rel * b.abs() + abs,
                Tol::Scaled(rel, abs) => rel * scale + abs,
            };
            // NaN fails too.
            let within = d <= allowed;
            if !within && worst.is_none() {
                worst = Some((i, a, b));
            }
            max_abs = max_abs.max(d);
            if b.abs() > 1e-6 {
                max_rel = max_rel.max(d / b.abs());
            }
        }
        if let Some((i, a, b)) = worst {
            self.failures.push(format!(
                "{name}[{i}]: octorm {a:e}, reference {b:e} (largest |reference| {scale:e})"
            ));
        }
        let scaled = if scale > 0.0 {
            max_abs / scale
        } else {
            max_abs
        };
        self.rows
            .push((name.into(), ours.len(), max_abs, max_rel, scaled));
    }

    /// Every tensor of `theirs` against the same-named one of `ours`.
    fn compare_tensors(
        &mut self,
        what: &str,
        ours: &OctormTensors,
        theirs: &OctormTensors,
        skip: &[&str],
        tol: Tol,
    ) {
        let mut n = 0;
        for (name, (shape, v)) in theirs {
            if skip.iter().any(|s| name.contains(s)) {
                continue;
            }
            let (our_shape, ours) = ours
                .get(name)
                .unwrap_or_else(|| panic!("{what}: octorm has no {name}"));
            assert_eq!(our_shape, shape, "{what}: {name}");
            self.compare(&format!("{what} {name}"), ours, v, tol);
            n += 1;
        }
        assert!(n > 0, "{what}: nothing compared");
    }

    fn finish(self, agent: &str) {
        let mut md = format!(
            "\n### `agents/{agent}`\n\n| quantity | values | max abs diff | max rel diff | max diff / max abs |\n|---|---:|---:|---:|---:|\n"
        );
        for (name, n, a, r, s) in &self.rows {
            let _ = writeln!(md, "| {name} | {n} | {a:.1e} | {r:.1e} | {s:.1e} |");
        }
        println!("{md}");
        if let Ok(path) = std::env::var("OCTORM_PARITY_REPORT") {
            let mut old = std::fs::read_to_string(&path).unwrap_or_default();
            old.push_str(&md);
            std::fs::write(&path, old).expect("write the report");
        }
        assert!(
            self.failures.is_empty(),
            "{} quantities of agents/{agent} differ from the reference beyond tolerance:\n{}",
            self.failures.len(),
            self.failures.join("\n")
        );
    }
}

/// Gradients of a module's parameters by path.
fn gradients<M: Module>(module: &M, grads: &GradientsParams) -> OctormTensors {
    struct Visit<'a> {
        path: Vec<String>,
        grads: &'a GradientsParams,
        out: OctormTensors,
    }
    impl ModuleVisitor for Visit<'_> {
        fn enter_module(&mut self, name: &str, _container_type: &str) {
            self.path.push(name.to_string());
        }
        fn exit_module(&mut self, _name: &str, _container_type: &str) {
            self.path.pop();
        }
        fn visit_float<const D: usize>(&mut self, param: &Param<Tensor<D>>) {
            let id: ParamId = param.id;
            if let Some(g) = self.grads.get::<D>(id) {
                let shape = g.dims().to_vec();
                self.out.insert(self.path.join("."), (shape, host(g)));
            }
        }
    }
    let mut v = Visit {
        path: Vec::new(),
        grads,
        out: BTreeMap::new(),
    };
    module.visit(&mut v);
    v.out
}

/// The reference's gradients in octorm's layout; tensors without a gradient (batch-norm
/// statistics, the slow critic) are filled from `fill` so the map converts, and skipped.
fn reference_gradients(g: &Golden, prefix: &str, fill: &str) -> ReferenceTensors {
    let mut t = g.t.under(prefix);
    for (name, value) in g.t.under(fill).tensors {
        t.tensors.entry(name).or_insert(value);
    }
    t
}

fn check_update(g: &Golden, r: &mut Report) {
    let device = Device::flex().autodiff();
    let cfg = g.world_model_config();
    let mut wm = cfg.init(&device);
    reference::load_world_model(&mut wm, &g.t.under("param")).expect("the reference's weights");
    let batch = g.batch(&device);

    // The forward pass and the losses, then their gradients.
    let given = draws::give(g.draws("update"));
    let out = wm.forward(&batch);
    assert!(
        given.remaining().is_empty(),
        "draws left: {:?}",
        given.remaining()
    );
    drop(given);
    let losses = wm.losses(&batch, &out);
    let mut forward = |name: &str, ours: Vec<f32>| r.compare(name, &ours, g.values(name), FORWARD);
    for (part, logits, samples) in [
        (
            "objects",
            out.posterior.objects.clone().map(host),
            out.posterior.samples.objects.clone().map(host),
        ),
        (
            "visual",
            out.posterior.visual.clone().map(host),
            out.posterior.samples.visual.clone().map(host),
        ),
    ] {
        if let (Some(l), Some(s)) = (logits, samples) {
            forward(&format!("update/posterior_logits_{part}"), l);
            forward(&format!("update/posterior_sample_{part}"), s);
        }
    }
    if let Some(p) = out.priors.objects.clone() {
        forward("update/prior_logits_objects", host(p));
    }
    if let Some(p) = out.priors.visual.clone() {
        forward("update/prior_logits_visual", host(p));
    }
    forward("update/hidden", host(out.hidden.clone()));
    forward("update/reward_logits", host(out.reward_logits.clone()));
    forward(
        "update/termination_logits",
        host(out.termination_logits.clone()),
    );
    if let Some(x) = out.reconstructed_objects.clone() {
        forward("update/reconstruction_objects", host(x));
    }
    if let Some(x) = out.reconstructed_frames.clone() {
        forward("update/reconstruction_visual", host(x));
    }
    let scalars = [
        (
            "reconstruction_objects",
            losses.reconstruction_objects.clone(),
        ),
        (
            "reconstruction_visual",
            losses.reconstruction_visual.clone(),
        ),
        ("reward", losses.reward.clone()),
        ("termination", losses.termination.clone()),
        ("dynamics_objects", losses.dynamics_objects.clone()),
        (
            "representation_objects",
            losses.representation_objects.clone(),
        ),
        ("kl_objects", losses.kl_objects.clone()),
        ("dynamics_visual", losses.dynamics_visual.clone()),
        (
            "representation_visual",
            losses.representation_visual.clone(),
        ),
        ("kl_visual", losses.kl_visual.clone()),
    ];
    for (name, value) in scalars {
        let key = format!("update/loss/{name}");
        if g.has(&key) {
            forward(&key, host(value));
        }
    }
    forward("update/log/total_loss", host(losses.total.clone()));

    let grads = GradientsParams::from_grads(losses.total.backward(), &wm);
    let ours = gradients(&wm, &grads);
    let theirs =
        reference::world_model_tensors(&wm, &reference_gradients(g, "update/grad", "param"))
            .expect("the reference's gradients");
    r.compare_tensors(
        "gradient",
        &ours,
        &theirs,
        &["running_mean", "running_var"],
        GRADIENT,
    );

    // The update itself, on a model that has not run a forward pass (which moves the batch
    // norms' running statistics): the same forward pass, clipping and Adam.
    let mut wm = cfg.init(&device);
    reference::load_world_model(&mut wm, &g.t.under("param")).expect("the reference's weights");
    let given = draws::give(g.draws("update"));
    let mut optim = WorldModelOptimizer::new(&cfg);
    let (wm, stats) = optim.step(wm, &batch);
    drop(given);
    r.compare(
        "update/grad_norm",
        &[stats.grad_norm],
        g.values("update/grad_norm"),
        FORWARD,
    );
    let _ = wm.valid();
    let theirs = reference::world_model_tensors(&wm, &g.t.under("update/after")).expect("after");
    let tol = updated(cfg.learning_rate);
    r.compare_tensors(
        "after update",
        &reference::module_tensors(&wm),
        &theirs,
        &[],
        tol,
    );
}

/// Rows of `[n, f]` values in the reference's feature order -> octorm's.
fn to_octorm_features(values: &[f32], f: usize, order: &[usize]) -> Vec<f32> {
    values
        .chunks_exact(f)
        .flat_map(|row| order.iter().map(move |&j| row[j]))
        .collect()
}

fn inference_models(g: &Golden) -> (WorldModel, Agent) {
    let device = Device::flex();
    let cfg = g.world_model_config();
    let mut wm = cfg.init(&device);
    reference::load_world_model(&mut wm, &g.t.under("update/after")).expect("updated weights");
    let acfg = g.agent_config(&cfg);
    let mut agent = Agent::new(acfg.clone(), &device);
    reference::load_agent(&mut agent.nets, &acfg, &cfg, &g.t.under("param")).expect("agent");
    (wm, agent)
}

fn check_imagination(g: &Golden, r: &mut Report) {
    let (wm, agent) = inference_models(g);
    let cfg = wm.config().clone();
    let device = Device::flex();
    let (c, h) = (g.shape("imagine_context"), g.shape("imagine_horizon"));
    let windows: Vec<(usize, usize)> = g
        .values("imagine/context_windows")
        .chunks_exact(2)
        .map(|w| (w[0] as usize, w[1] as usize))
        .collect();
    let n = windows.len();
    let t = g.shape("length");
    let gather = |name: &str, width: usize| -> Vec<f32> {
        let v = g.values(name);
        windows
            .iter()
            .flat_map(|&(b, s)| v[(b * t + s) * width..(b * t + s + c) * width].to_vec())
            .collect()
    };
    let obj = cfg.num_objects * cfg.obj_dim;
    let px = 3 * cfg.image_size * cfg.image_size;
    let s = cfg.image_size;
    let obs = Observation {
        objects: g.has("batch/objects").then(|| {
            Tensor::from_data(
                TensorData::new(
                    gather("batch/objects", obj),
                    [n, c, cfg.num_objects, cfg.obj_dim],
                ),
                &device,
            )
        }),
        frames: g.has("batch/frames").then(|| {
            Tensor::from_data(
                TensorData::new(gather("batch/frames", px), [n, c, 3, s, s]),
                &device,
            )
        }),
    };
    let actions = g.codes(&gather("batch/actions", g.action_width()));
    let actions = Tensor::<2, Int>::from_data(TensorData::new(actions, [n, c]), &device);

    // The reference draws: the context's posteriors, the priors of every context step (octorm
    // samples only the last one's), then per imagined step the action and the priors.
    let all = g.draws("imagine");
    let posteriors = usize::from(cfg.modules.has_objects()) + usize::from(cfg.modules.has_visual());
    let priors = posteriors;
    let mut given: Vec<(String, Vec<f32>)> = all[..posteriors].to_vec();
    let context_end = posteriors + c * priors;
    given.extend_from_slice(&all[context_end - priors..context_end]);
    given.extend_from_slice(&all[context_end..]);
    assert_eq!(
        all.len(),
        context_end + h * (1 + priors),
        "the reference's draws"
    );
    let guard = draws::give(given);
    let traj = imagine(
        &wm,
        &agent.nets.actor,
        agent.config.policy,
        &obs,
        actions,
        h,
    );
    assert!(
        guard.remaining().is_empty(),
        "draws left: {:?}",
        guard.remaining()
    );
    drop(guard);

    let f = cfg.feature_dim();
    let order = reference::names::feature_order(&cfg).expect("an order");
    let theirs = to_octorm_features(g.values("imagine/features"), f, &order);
    r.compare(
        "imagine/features",
        &host(traj.features.clone()),
        &theirs,
        FORWARD,
    );
    let acts: Vec<f32> = host(traj.actions.clone().float());
    r.compare("imagine/actions", &acts, g.values("imagine/actions"), EXACT);
    r.compare(
        "imagine/rewards",
        &host(traj.rewards.clone()),
        g.values("imagine/rewards"),
        DECODED,
    );
    let ends: Vec<f32> = host(traj.continues.clone())
        .iter()
        .map(|c| 1.0 - c)
        .collect();
    r.compare(
        "imagine/terminations",
        &ends,
        g.values("imagine/terminations"),
        EXACT,
    );
    let lp = host(traj.behaviour_log_probs.clone().expect("log-probabilities"));
    r.compare(
        "imagine/log_probs",
        &lp,
        g.values("imagine/log_probs"),
        FORWARD,
    );
}

fn golden_trajectories(g: &Golden, cfg: &WorldModelConfig, device: &Device) -> Trajectories {
    let (shape, _) = g.get("imagine/features");
    let (n, l1, f) = (shape[0], shape[1], shape[2]);
    let order = reference::names::feature_order(cfg).expect("an order");
    let features = to_octorm_features(g.values("imagine/features"), f, &order);
    let continues: Vec<f32> = g
        .values("imagine/terminations")
        .iter()
        .map(|x| 1.0 - x)
        .collect();
    Trajectories {
        features: Tensor::from_data(TensorData::new(features, [n, l1, f]), device),
        actions: g
            .int::<3>("imagine/actions", device)
            .reshape([n, (l1 - 1) * g.action_width()]),
        rewards: g.float("imagine/rewards", device),
        continues: Tensor::from_data(TensorData::new(continues, [n, l1 - 1]), device),
        behaviour_log_probs: Some(g.float("imagine/log_probs", device)),
    }
}

fn check_actor_critic(g: &Golden, r: &mut Report) {
    let device = Device::flex().autodiff();
    let cfg = g.world_model_config();
    let acfg = g.agent_config(&cfg);
    let fresh = || {
        let mut agent = Agent::new(acfg.clone(), &device);
        reference::load_agent(&mut agent.nets, &acfg, &cfg, &g.t.under("param")).expect("agent");
        agent
    };
    let traj = golden_trajectories(g, &cfg, &device);
    let before = g.values("actor_critic/normaliser_before");
    let mut probe = fresh();
    let o = probe.objective(&traj);
    r.compare(
        "actor_critic/lambda_returns",
        &host(o.returns.clone()),
        g.values("actor_critic/lambda_returns"),
        DECODED,
    );
    r.compare(
        "actor_critic/slow_lambda_returns",
        &host(o.slow_target.clone()),
        g.values("actor_critic/slow_lambda_returns"),
        DECODED,
    );
    r.compare(
        "actor_critic/advantages",
        &host(o.advantages.clone()),
        g.values("actor_critic/advantages"),
        DECODED,
    );
    r.compare(
        "actor_critic/log/norm_ratio",
        &[o.scale],
        g.values("actor_critic/log/norm_ratio"),
        FORWARD,
    );
    let state = |n: &octorm::agent::returns::ReturnNormalizer| {
        vec![n.low.unwrap_or(0.0), n.high.unwrap_or(0.0)]
    };
    assert_eq!(before, [0.0, 0.0], "the reference's normaliser starts at 0");
    r.compare(
        "actor_critic/normaliser_after",
        &state(&probe.normalizer),
        g.values("actor_critic/normaliser_after"),
        FORWARD,
    );
    r.compare(
        "actor_critic/log/total_loss",
        &host(o.loss.clone()),
        g.values("actor_critic/log/total_loss"),
        FORWARD,
    );
    let grads = GradientsParams::from_grads(o.loss.backward(), &probe.nets);
    let ours = gradients(&probe.nets, &grads);
    let theirs = reference::agent_tensors(
        &probe.nets,
        &acfg,
        &cfg,
        &reference_gradients(g, "actor_critic/grad", "param"),
    )
    .expect("the reference's gradients");
    r.compare_tensors("gradient", &ours, &theirs, &["slow_critic"], GRADIENT);

    let mut agent = fresh();
    let stats = agent.update(&traj);
    for (ours, theirs) in [
        ("actor/policy_loss", "policy_loss"),
        ("critic/value_loss", "value_loss"),
        ("actor/entropy", "entropy_loss"),
        ("actor_critic/total_loss", "total_loss"),
        ("actor_critic/grad_norm", "grad_norm"),
    ] {
        let key = if theirs == "grad_norm" {
            "actor_critic/grad_norm".to_string()
        } else {
            format!("actor_critic/log/{theirs}")
        };
        let v = stats
            .get(ours)
            .unwrap_or_else(|| panic!("octorm logs no {ours}"));
        r.compare(&key, &[v], g.values(&key), FORWARD);
    }
    let theirs =
        reference::agent_tensors(&agent.nets, &acfg, &cfg, &g.t.under("actor_critic/after"))
            .expect("after");
    let tol = updated(acfg.learning_rate);
    r.compare_tensors(
        "after update",
        &reference::module_tensors(&agent.nets),
        &theirs,
        &[],
        tol,
    );
}

fn check_acting(g: &Golden, r: &mut Report) {
    let (wm, agent) = inference_models(g);
    let cfg = wm.config().clone();
    let device = Device::flex();
    let n = g.shape("env_context");
    let t = g.shape("length");
    let step = |i: usize| Observation {
        objects: g.has("batch/objects").then(|| {
            let w = cfg.num_objects * cfg.obj_dim;
            let v = g.values("batch/objects")[i * w..(i + 1) * w].to_vec();
            Tensor::from_data(
                TensorData::new(v, [1, 1, cfg.num_objects, cfg.obj_dim]),
                &device,
            )
        }),
        frames: g.has("batch/frames").then(|| {
            let s = cfg.image_size;
            let w = 3 * s * s;
            let v = g.values("batch/frames")[i * w..(i + 1) * w].to_vec();
            Tensor::from_data(TensorData::new(v, [1, 1, 3, s, s]), &device)
        }),
    };
    assert!(n < t, "the acting context fits the batch's first sequence");
    let actions = g.codes(g.values("batch/actions"));
    let mut history = ActingHistory::new(n, ActingContext::Reencode);
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(0);
    for (i, &a) in actions.iter().enumerate().take(n) {
        // The first step of an episode is NOOP whatever is chosen, as the goldens record it.
        let a = a as u64;
        history.step(&wm, &agent, step(i), &mut rng, |_| Choice::Given(a));
    }
    // The reference's acting draws: the context's and the current step's posteriors, then the
    // action (octorm samples the action on the host from the logits compared here).
    let all = g.draws("act");
    let posteriors = all.len() - 1;
    let guard = draws::give(all[..posteriors].to_vec());
    let (logits, _) = history.policy_logits(&wm, &agent, &step(n));
    assert!(guard.remaining().is_empty());
    drop(guard);
    r.compare(
        "act/policy_logits",
        &logits,
        g.values("act/policy_logits"),
        FORWARD,
    );
}

fn check(agent: &str) {
    let g = Golden::load(agent);
    let mut r = Report::default();
    check_update(&g, &mut r);
    check_imagination(&g, &mut r);
    check_actor_critic(&g, &mut r);
    check_acting(&g, &mut r);
    r.finish(agent);
}

#[test]
fn objects_only_matches_the_reference_vector_agent() {
    check("vector");
}

#[test]
fn held_keys_match_the_reference_vector_agent_with_multi_binary_actions() {
    check("vector_keys");
}

#[test]
fn visual_only_matches_the_reference_visual_agent() {
    check("visual");
}

#[test]
fn objects_and_visual_match_the_reference_vector_visual_agent() {
    check("vector_visual");
}
