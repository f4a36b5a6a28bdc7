//! The wgpu backend against flex, on whatever wgpu adapter the machine has: in CI that is
//! Mesa's lavapipe, a Vulkan driver on the CPU (`--device wgpu:cpu`), so the shapes are tiny.
//!
//! The world model samples its latents from the device's random generator, and flex and wgpu
//! draw different streams. The comparison therefore makes sampling deterministic instead of
//! sharing a stream: without the uniform mixture and with the posterior logits scaled by 1e6,
//! every posterior is one-hot to the last bit, so both devices draw the same classes and the
//! whole loss (decoders, transformer, heads, every KL) is a deterministic function of the
//! weights. The saturated posterior passes no gradient to the encoders, so their gradients are
//! compared on the unscaled model, through a fixed projection of the posterior log-probs.

mod common;

use burn::module::{Module, ModuleMapper, ModuleVisitor, Param};
use burn::optim::GradientsParams;
use burn::tensor::{Device, Distribution, Int, Tensor, TensorData};
use octorm::device::{DeviceChoice, WgpuAdapter};
use octorm::model::{
    ModuleSelection, Observation, WorldModel, WorldModelBatch, WorldModelConfig, WorldModelLosses,
};
use std::path::Path;
use std::time::Instant;

/// The adapter the tests compute on: a GPU where there is one, else the software adapter.
const WGPU: DeviceChoice = DeviceChoice::Wgpu(WgpuAdapter::Any);

/// Without `XDG_RUNTIME_DIR`, Mesa's device-select Vulkan layer prints "XDG_RUNTIME_DIR is
/// invalid or not set" at every instance wgpu creates; the child processes get a private one.
fn runtime_dir() -> tempfile::TempDir {
    tempfile::tempdir().unwrap()
}

/// The same for this process, before its first wgpu device.
fn set_runtime_dir() {
    static SET: std::sync::Once = std::sync::Once::new();
    SET.call_once(|| {
        let ok = std::env::var_os("XDG_RUNTIME_DIR").is_some_and(|d| Path::new(&d).is_dir());
        if !ok {
            let dir = runtime_dir().keep();
            // SAFETY: the other tests of this binary read the environment only through std
            // (Command), which takes the same lock as set_var; no C code runs on them.
            unsafe { std::env::set_var("XDG_RUNTIME_DIR", dir) };
        }
    });
}

/// Every part of the paper's structure at a size lavapipe runs in seconds.
fn tiny_config() -> WorldModelConfig {
    WorldModelConfig {
        modules: ModuleSelection::Both,
        num_objects: 2,
        obj_dim: 6,
        num_actions: 3,
        object_hidden: 16,
        object_embed: 8,
        object_categoricals: 4,
        object_classes: 4,
        image_size: 16,
        image_channels: 3,
        visual_channels: 4,
        vis_final_width: 4,
        visual_categoricals: 4,
        visual_classes: 5,
        d_model: 16,
        num_layers: 2,
        num_heads: 2,
        ffn_hidden: 32,
        // Dropout draws from the device's generator too.
        dropout: 0.0,
        max_seq_len: 8,
        reward_bins: 15,
        // Without free bits every KL term carries a gradient to the prior heads.
        free_bits: 0.0,
        ..WorldModelConfig::default()
    }
}

fn batch(cfg: &WorldModelConfig, b: usize, t: usize, device: &Device) -> WorldModelBatch {
    let s = cfg.image_size;
    let actions: Vec<i64> = (0..b * t).map(|i| (i % cfg.num_actions) as i64).collect();
    let terms: Vec<f32> = (0..b * t)
        .map(|i| if i % 5 == 4 { 1.0 } else { 0.0 })
        .collect();
    WorldModelBatch {
        observation: Observation {
            objects: Some(Tensor::random(
                [b, t, cfg.num_objects, cfg.obj_dim],
                Distribution::Normal(0.0, 1.0),
                device,
            )),
            frames: Some(Tensor::random(
                [b, t, cfg.image_channels, s, s],
                Distribution::Uniform(0.0, 1.0),
                device,
            )),
        },
        actions: Tensor::<2, Int>::from_data(TensorData::new(actions, [b, t]), device),
        rewards: Tensor::random([b, t], Distribution::Normal(0.0, 2.0), device),
        terminations: Tensor::from_data(TensorData::new(terms, [b, t]), device),
    }
}

fn batch_to(batch: &WorldModelBatch, device: &Device) -> WorldModelBatch {
    let obs = &batch.observation;
    WorldModelBatch {
        observation: Observation {
            objects: obs.objects.clone().map(|o| o.to_device(device)),
            frames: obs.frames.clone().map(|f| f.to_device(device)),
        },
        actions: batch.actions.clone().to_device(device),
        rewards: batch.rewards.clone().to_device(device),
        terminations: batch.terminations.clone().to_device(device),
    }
}

/// Multiplies the posterior-logit layers (weight and bias) by `scale`.
struct ScalePosteriorLogits {
    scale: f32,
    path: Vec<String>,
}

impl ModuleMapper for ScalePosteriorLogits {
    fn enter_module(&mut self, name: &str, _: &str) {
        self.path.push(name.to_string());
    }
    fn exit_module(&mut self, _: &str, _: &str) {
        self.path.pop();
    }
    fn map_float<const D: usize>(&mut self, param: Param<Tensor<D>>) -> Param<Tensor<D>> {
        if !self.path.iter().any(|p| p == "posterior_logits") {
            return param;
        }
        let scale = self.scale;
        // On the inner tensor, so the scaled parameter is a new leaf rather than a product.
        param.map(|t| Tensor::from_inner(t.inner().mul_scalar(scale)).require_grad())
    }
}

/// Every trainable parameter's path and gradient (on flex), in visiting order.
struct Grads<'a> {
    grads: &'a GradientsParams,
    path: Vec<String>,
    out: Vec<(String, Vec<f32>)>,
}

impl ModuleVisitor for Grads<'_> {
    fn enter_module(&mut self, name: &str, _: &str) {
        self.path.push(name.to_string());
    }
    fn exit_module(&mut self, _: &str, _: &str) {
        self.path.pop();
    }
    fn visit_float<const D: usize>(&mut self, param: &Param<Tensor<D>>) {
        if !param.val().is_require_grad() {
            return;
        }
        let g = self.grads.get::<D>(param.id).map_or_else(Vec::new, values);
        self.out.push((self.path.join("."), g));
    }
}

fn values<const D: usize>(t: Tensor<D>) -> Vec<f32> {
    t.into_data().convert::<f32>().try_to_vec::<f32>().unwrap()
}

fn param_grads(model: &WorldModel, loss: Tensor<1>) -> Vec<(String, Vec<f32>)> {
    let grads = GradientsParams::from_grads(loss.backward(), model);
    let mut v = Grads {
        grads: &grads,
        path: Vec::new(),
        out: Vec::new(),
    };
    model.visit(&mut v);
    v.out
}

/// The largest difference between two gradient sets relative to the largest flex gradient of
/// the same parameter, and how many parameters had a nonzero gradient.
fn compare_grads(flex: &[(String, Vec<f32>)], wgpu: &[(String, Vec<f32>)], what: &str) -> usize {
    assert_eq!(flex.len(), wgpu.len(), "{what}: parameter lists differ");
    let (mut nonzero, mut worst, mut worst_at) = (0, 0.0f32, String::new());
    for ((name, f), (name_w, w)) in flex.iter().zip(wgpu) {
        assert_eq!(name, name_w);
        assert_eq!(
            f.len(),
            w.len(),
            "{what}: {name} has a gradient on one device only"
        );
        let scale = f.iter().fold(0.0f32, |m, x| m.max(x.abs()));
        if scale > 0.0 {
            nonzero += 1;
        }
        let diff = f
            .iter()
            .zip(w)
            .fold(0.0f32, |m, (a, b)| m.max((a - b).abs()));
        assert!(diff.is_finite(), "{what}: {name}: non-finite gradient");
        // A gradient that is zero on flex is zero up to rounding on wgpu.
        let rel = diff / scale.max(1e-6);
        if rel > worst {
            (worst, worst_at) = (rel, name.clone());
        }
        assert!(
            rel < 1e-3,
            "{what}: {name}: gradients differ by {diff} (largest flex gradient {scale})"
        );
    }
    println!(
        "{what}: {} parameters, {nonzero} with a nonzero gradient, largest relative difference {worst:.2e} ({worst_at})",
        flex.len()
    );
    nonzero
}

#[test]
fn world_model_losses_and_gradients_match_flex() {
    let start = Instant::now();
    set_runtime_dir();
    let (wgpu, adapter) = WGPU.open_with_adapter().expect("open wgpu");
    println!("wgpu adapter: {}", adapter.unwrap());
    let wgpu = wgpu.autodiff();
    let flex = Device::flex().autodiff();
    flex.seed(7);
    let (b, t) = (2, 4);

    // The whole loss, with one-hot posteriors.
    let cfg = WorldModelConfig {
        unimix: 0.0,
        ..tiny_config()
    };
    let model = cfg.init(&flex).map(&mut ScalePosteriorLogits {
        scale: 1e6,
        path: Vec::new(),
    });
    let on_wgpu = model.clone().fork(&wgpu);
    let data = batch(&cfg, b, t, &flex);
    let loss_f = model.loss(&data);
    let loss_w = on_wgpu.loss(&batch_to(&data, &wgpu));
    let terms_f = loss_f.to_scalars();
    let terms_w = loss_w.to_scalars();
    let mut worst = 0.0f32;
    for ((name, f), (_, w)) in terms_f.iter().zip(&terms_w) {
        println!("{name}: flex {f:.6} wgpu {w:.6}");
        assert!(f.is_finite() && w.is_finite(), "{name}: {f} / {w}");
        let rel = (f - w).abs() / f.abs().max(1e-3);
        worst = worst.max(rel);
        assert!(rel < 1e-3, "{name}: flex {f}, wgpu {w}");
    }
    println!("losses: largest relative difference {worst:.2e}");
    let get = |n: &str| terms_f.iter().find(|(k, _)| *k == n).unwrap().1;
    assert_eq!(terms_f.len(), WorldModelLosses::NAMES.len());
    // Every term is really computed, so agreeing on it means something.
    for name in WorldModelLosses::NAMES {
        assert!(get(name) > 0.0, "{name} is {}", get(name));
    }
    let grads_f = param_grads(&model, loss_f.total);
    let grads_w = param_grads(&on_wgpu, loss_w.total);
    let nonzero = compare_grads(&grads_f, &grads_w, "total loss");
    assert!(
        nonzero > 40,
        "only {nonzero} parameters had a gradient: the comparison says little"
    );

    // The encoders (the visual one's first layer is octorm's gemm convolution on flex and
    // burn's on wgpu), through a fixed projection of the unsaturated posterior.
    let cfg = tiny_config();
    let model = cfg.init(&flex);
    let on_wgpu = model.clone().fork(&wgpu);
    let data = batch(&cfg, b, t, &flex);
    let post_f = model.encode(&data.observation);
    let post_w = on_wgpu.encode(&batch_to(&data, &wgpu).observation);
    let (obj_f, vis_f) = (post_f.objects.unwrap(), post_f.visual.unwrap());
    let (obj_w, vis_w) = (post_w.objects.unwrap(), post_w.visual.unwrap());
    let proj_o = Tensor::<5>::random(obj_f.dims(), Distribution::Normal(0.0, 1.0), &flex);
    let proj_v = Tensor::<4>::random(vis_f.dims(), Distribution::Normal(0.0, 1.0), &flex);
    let diff = |a: Vec<f32>, b: Vec<f32>| {
        a.iter()
            .zip(&b)
            .fold(0.0f32, |m, (x, y)| m.max((x - y).abs()))
    };
    let d_obj = diff(values(obj_f.clone()), values(obj_w.clone()));
    let d_vis = diff(values(vis_f.clone()), values(vis_w.clone()));
    println!("posterior log-probs: max abs difference {d_obj:.2e} (objects), {d_vis:.2e} (visual)");
    assert!(d_obj < 1e-4 && d_vis < 1e-4, "{d_obj} / {d_vis}");
    let loss =
        |o: Tensor<5>, v: Tensor<4>, po: Tensor<5>, pv: Tensor<4>| (o * po).sum() + (v * pv).sum();
    let enc_f = loss(obj_f, vis_f, proj_o.clone(), proj_v.clone());
    let enc_w = loss(
        obj_w,
        vis_w,
        proj_o.to_device(&wgpu),
        proj_v.to_device(&wgpu),
    );
    let nonzero = compare_grads(
        &param_grads(&model, enc_f),
        &param_grads(&on_wgpu, enc_w),
        "encoders",
    );
    assert!(
        nonzero >= 10,
        "only {nonzero} encoder parameters had a gradient"
    );
    println!("took {:.1} s", start.elapsed().as_secs_f64());
}

fn ok(run: &common::Run) {
    assert_eq!(
        run.code, 0,
        "stdout:\n{}\nstderr:\n{}",
        run.stdout, run.stderr
    );
}

/// `octorm devices` says which adapter it opened, and `wgpu:gpu` and `auto` never settle for
/// a software adapter.
#[test]
fn devices_names_the_adapter() {
    let xdg = runtime_dir();
    let vars = [("XDG_RUNTIME_DIR", xdg.path().to_str().unwrap())];
    let here = Path::new(env!("CARGO_MANIFEST_DIR"));
    let run = common::octorm_env(here, &["devices", "--device", "wgpu"], &vars);
    ok(&run);
    let adapter = common::line_value(&run.stdout, "adapter: ").expect("an adapter line");
    assert!(run.stdout.contains("matmul in"), "{}", run.stdout);
    assert!(!run.stderr.contains("XDG_RUNTIME_DIR"), "{}", run.stderr);
    let software = adapter.contains("(Cpu,");

    let gpu = common::octorm_env(here, &["devices", "--device", "wgpu:gpu"], &vars);
    let auto = common::octorm_env(here, &["devices", "--device", "auto"], &vars);
    ok(&auto);
    if software {
        assert_eq!(gpu.code, 1, "{}", gpu.stdout);
        assert!(
            gpu.stderr.contains("wgpu found no GPU adapter") && gpu.stderr.contains("(Cpu)"),
            "{}",
            gpu.stderr
        );
        assert!(
            auto.stdout.contains("device: flex (asked for auto)"),
            "{}",
            auto.stdout
        );
    } else {
        ok(&gpu);
        assert!(auto.stdout.contains("device: wgpu:gpu"), "{}", auto.stdout);
    }
}

/// 50 env steps of the toy game with the tiny model, the last 10 after warm-up: two or three
/// train steps, each a world-model update, an imagination and an actor-critic update on wgpu.
/// Nearly all of its time is wgpu compiling and autotuning kernels on first use.
#[test]
fn toy_training_runs_on_wgpu() {
    let dir = tempfile::tempdir().unwrap();
    let xdg = runtime_dir();
    let run_dir = dir.path().join("run");
    let mut args = vec![
        "train",
        "--config",
        "toy/catch.toml",
        "--device",
        "wgpu",
        "--run-dir",
        run_dir.to_str().unwrap(),
        "--set",
        "train.total_steps=50",
    ];
    args.extend_from_slice(common::TINY_TOY);
    // After TINY_TOY, so these win (TINY_TOY's train ratio is 0.25).
    args.extend_from_slice(&[
        "--set",
        "train.warmup_steps=40",
        "--set",
        "train.imagine_every=1",
        "--set",
        "train.checkpoint_every=50",
        "--set",
        "logging.log_every=1",
    ]);
    let start = Instant::now();
    let run = common::octorm_env(
        Path::new(env!("CARGO_MANIFEST_DIR")),
        &args,
        &[("XDG_RUNTIME_DIR", xdg.path().to_str().unwrap())],
    );
    println!(
        "50 toy steps on wgpu: {:.1} s",
        start.elapsed().as_secs_f64()
    );
    ok(&run);
    assert!(run.stdout.contains("training on wgpu"), "{}", run.stdout);
    // The run's log names the adapter it ran on (here lavapipe's llvmpipe, a "Cpu" adapter).
    let log = std::fs::read_to_string(run_dir.join("train.log")).unwrap();
    let start_line = log
        .lines()
        .find(|l| l.contains(" start "))
        .unwrap_or_default();
    assert!(
        start_line.contains("device wgpu on ") && start_line.contains(", Vulkan, driver "),
        "{start_line}"
    );
    assert!(
        run.stdout.contains("finished after 50 env steps"),
        "{}",
        run.stdout
    );
    let metrics = std::fs::read_to_string(run_dir.join("metrics.jsonl")).unwrap();
    let train: Vec<serde_json::Value> = metrics
        .lines()
        .map(|l| serde_json::from_str::<serde_json::Value>(l).unwrap())
        .filter(|m| m["kind"] == "train")
        .collect();
    assert!(train.len() >= 2, "{metrics}");
    let last = train.last().unwrap();
    for key in ["world_model/total_loss", "critic/value_loss"] {
        let v = last[key].as_f64().unwrap_or(f64::NAN);
        assert!(v.is_finite(), "{key} = {v} in {last}");
    }
    assert!(
        last["train/actor_critic_steps"].as_f64().unwrap_or(0.0) > 0.0,
        "no actor-critic update ran: {last}"
    );
    let checkpoints = run_dir.join("checkpoints");
    let latest = std::fs::read_to_string(checkpoints.join("latest")).expect("a latest checkpoint");
    assert!(latest.trim().ends_with("50"), "latest is {latest}");
    assert!(
        checkpoints
            .join(latest.trim())
            .join("world_model.safetensors")
            .exists(),
        "{latest} has no world model"
    );
}
