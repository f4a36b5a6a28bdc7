//! Fits a fresh world model to the replay buffer of a checkpoint, without the actor, and reports
//! what it learns: object reconstruction error per feature, and the reward probe. It separates
//! "the world model cannot learn this game" from "the actor-critic does not learn from it".
//!
//! `cargo run --release --example wm_probe -- CHECKPOINT [STEPS] [LR]` (a checkpoint or a run
//! directory; 2,000 steps and the run's learning rate by default). Every 100 steps it prints the
//! losses, the reward probe pooled over those steps (events, mean error, sign accuracy, false
//! alarms) and, per object, the mean absolute reconstruction error of the first 8 features
//! (presence, centre x, centre y, width, height, fill, velocity x, velocity y). A centre error
//! near 0.25 means positions are not encoded at all. `OCTORM_PROBE_KL_WEIGHT=W` sets both KL
//! weights and `OCTORM_PROBE_FREE_BITS=B` the free bits; `OCTORM_PROBE_SYNTH_REWARD=ball|paddle|rel`
//! replaces every reward event by a synthetic one (object 0 or object 1 in the left half, or the
//! two within 0.15 of each other), to tell single-object from relational reward learning apart.
//! `OCTORM_PROBE_SET=world_model.modules=objects,...` applies config overrides (as `--set`)
//! to the fresh world model, e.g. to fit another module selection to the same replay.
//!
//! To compare with another implementation on the very same batches:
//! `OCTORM_PROBE_METRICS=FILE` writes every 100 steps' losses and reward probe as
//! `metrics.jsonl` lines (`kind` "train", `step` the update), which `octorm plot` reads, and
//! `OCTORM_PROBE_EXPORT=DIR` writes the replay (`frames.npy` u8 `[N, S, S, 3]`,
//! `objects.npy` f32 `[N, K, D]`, `actions.npy`, `rewards.npy` (as relabelled),
//! `rewards_real.npy`, `terminations.npy`), `starts.npy` (`[steps, batch]`, the first replay
//! index of every sequence of every update, in order) and `probe.json` (the sizes and settings)
//! as NumPy files; `scripts/reference/fit_world_model.py` fits the PyTorch reference to them.

use burn::module::Module;
use burn::tensor::{Device, Tensor};
use octorm::model::{RewardProbe, WorldModelOptimizer};
use octorm::replay::Batch;
use octorm::train::step::to_model_batch;
use octorm::train::{checkpoint, settings};
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;
use std::io::Write;
use std::path::{Path, PathBuf};

fn main() -> anyhow::Result<()> {
    let args: Vec<String> = std::env::args().skip(1).collect();
    let Some(path) = args.first() else {
        anyhow::bail!("usage: wm_probe CHECKPOINT [STEPS] [LR]");
    };
    let ckpt = checkpoint::resolve(std::path::Path::new(path))?;
    let steps: usize = args.get(1).map_or(Ok(2000), |s| s.parse())?;
    let meta = checkpoint::load_meta(&ckpt)?;
    // OCTORM_PROBE_SET="a.b=v,c.d=w": config overrides, as `--set`, for the fresh world model.
    let overrides: Vec<String> = std::env::var("OCTORM_PROBE_SET")
        .map(|s| s.split(',').map(str::to_owned).collect())
        .unwrap_or_default();
    let config = octorm::config::parse("config.toml", &meta.config, &overrides)?;
    let mut wm_cfg = if overrides.is_empty() {
        meta.world_model.clone()
    } else {
        let w = &meta.world_model;
        let space = if w.multi_binary {
            octorm::env::ActionSpace::MultiBinary(w.num_actions)
        } else {
            octorm::env::ActionSpace::Discrete(w.num_actions)
        };
        settings::world_model_config(&config, space, w.obj_dim)
    };
    if let Some(lr) = args.get(2) {
        wm_cfg.learning_rate = lr.parse()?;
    }
    if let Ok(w) = std::env::var("OCTORM_PROBE_KL_WEIGHT") {
        let w: f32 = w.parse()?;
        wm_cfg.loss_weights.dynamics = w;
        wm_cfg.loss_weights.representation = w;
    }
    if let Ok(u) = std::env::var("OCTORM_PROBE_FREE_BITS") {
        wm_cfg.free_bits = u.parse()?;
    }
    let (replay, _) =
        checkpoint::load_replay(&ckpt, settings::replay_config(&config, wm_cfg.obj_dim))?;
    println!(
        "replay: {} steps; lr {}",
        replay.len(),
        wm_cfg.learning_rate
    );
    let device = Device::flex().autodiff();
    let mut wm = wm_cfg.init(&device);
    let mut optim = WorldModelOptimizer::new(&wm_cfg);
    let mut rng = ChaCha8Rng::seed_from_u64(1);
    let (b, t) = (config.train.batch_size, config.train.batch_length);
    let mut probes = Vec::new();
    // OCTORM_PROBE_SYNTH_REWARD (module doc): the kind of synthetic reward events, if any.
    let synth = std::env::var("OCTORM_PROBE_SYNTH_REWARD").ok();
    let (d, k) = (wm_cfg.obj_dim, wm_cfg.num_objects);
    let export = std::env::var_os("OCTORM_PROBE_EXPORT").map(PathBuf::from);
    let mut metrics = match std::env::var_os("OCTORM_PROBE_METRICS") {
        Some(p) => Some(std::io::BufWriter::new(std::fs::File::create(p)?)),
        None => None,
    };
    // Every update's sequences are drawn first (nothing else draws from `rng`), so the export
    // is there for another implementation to fit while this one does.
    let all_starts = (0..steps)
        .map(|_| replay.sample_starts(b, t, &mut rng))
        .collect::<Result<Vec<_>, _>>()?;
    if let Some(dir) = &export {
        let mut whole = replay.gather(&[0], replay.len());
        let real = whole.rewards.clone();
        if let Some(kind) = synth.as_deref() {
            relabel(&mut whole, kind, k, d);
        }
        let flat: Vec<i64> = all_starts.iter().flatten().map(|&s| s as i64).collect();
        write_export(
            dir,
            &whole,
            &real,
            &flat,
            (steps, b, t),
            &wm_cfg,
            synth.as_deref(),
        )?;
        println!(
            "exported the replay and {steps} x {b} sequence starts to {}",
            dir.display()
        );
    }

    for (step, starts) in (1..=steps).zip(&all_starts) {
        let mut batch = replay.gather(starts, t);
        if let Some(kind) = synth.as_deref() {
            relabel(&mut batch, kind, k, d);
        }
        let mb = to_model_batch(&batch, &wm_cfg, &device);
        let (w, stats) = optim.step(wm, &mb);
        wm = w;
        probes.extend(stats.reward_probe);
        if step % 100 == 0 {
            let loss = |n: &str| {
                stats
                    .losses
                    .iter()
                    .find(|(k, _)| *k == n)
                    .map_or(0.0, |p| p.1)
            };
            let p = RewardProbe::pool(&probes);
            probes.clear();
            if let Some(w) = metrics.as_mut() {
                let mut line = serde_json::Map::new();
                line.insert("kind".into(), "train".into());
                line.insert("step".into(), step.into());
                let mut scalars = stats.losses.clone();
                scalars.extend(p.iter().flat_map(RewardProbe::to_scalars));
                for (name, v) in scalars {
                    line.insert(name.into(), serde_json::json!(v));
                }
                writeln!(w, "{}", serde_json::Value::Object(line))?;
                w.flush()?;
            }
            print!(
                "{step:5} total {:.3} rec_obj {:.4} rew {:.3} kl {:.2}",
                loss("world_model/total_loss"),
                loss("world_model/reconstruction_objects_loss"),
                loss("world_model/reward_loss"),
                loss("world_model/kl_objects"),
            );
            if let Some(p) = p {
                print!(
                    " | events {} err {:.2} sign {:.2} quiet {:.3}",
                    p.events, p.event_error, p.sign_accuracy, p.quiet_magnitude
                );
            }
            if wm_cfg.modules.has_objects() {
                let host_batch = to_model_batch(&batch, &wm_cfg, &Device::flex());
                let out = wm.valid().forward(&host_batch);
                let rec = out.reconstructed_objects.expect("objects on");
                let real = host_batch.observation.objects.expect("objects on");
                let [_, _, k, d] = rec.dims();
                let err: Tensor<2> = (rec - real)
                    .abs()
                    .reshape([b * t, k * d])
                    .mean_dim(0)
                    .reshape([k, d]);
                let e = err
                    .into_data()
                    .convert::<f32>()
                    .try_to_vec::<f32>()
                    .expect("f32");
                for o in 0..k {
                    let f = &e[o * d..o * d + 8];
                    print!(" | obj{o} ");
                    for x in f {
                        print!("{x:.3} ");
                    }
                }
            }
            println!();
        }
    }
    Ok(())
}

/// Replaces every reward event by a synthetic one (module doc): object 0 or object 1 in the
/// left half, or the two within 0.15 of each other. Per step, so a batch and the whole replay
/// relabel alike.
fn relabel(batch: &mut Batch, kind: &str, k: usize, d: usize) {
    for (i, r) in batch.rewards.iter_mut().enumerate() {
        if *r != 0.0 {
            let x = |o: usize| batch.objects[(i * k + o) * d + 1];
            let good = match kind {
                "ball" => x(0) < 0.5,
                "paddle" => x(1) < 0.5,
                // Relational: the ball over the paddle.
                _ => (x(0) - x(1)).abs() < 0.15,
            };
            *r = if good { 1.0 } else { -1.0 };
        }
    }
}

/// The replay as one sequence (`whole`), the starts drawn and the settings, as NumPy files.
fn write_export(
    dir: &Path,
    whole: &Batch,
    real_rewards: &[f32],
    starts: &[i64],
    (steps, b, t): (usize, usize, usize),
    cfg: &octorm::model::WorldModelConfig,
    synth: Option<&str>,
) -> anyhow::Result<()> {
    std::fs::create_dir_all(dir)?;
    let (n, s, k, d) = (whole.len, cfg.image_size, cfg.num_objects, cfg.obj_dim);
    // The batch holds frames CHW in [0, 1], from u8; back to u8 HWC, exactly.
    let mut frames = vec![0u8; n * s * s * 3];
    for i in 0..n {
        for c in 0..3 {
            for p in 0..s * s {
                let v = whole.frames[(i * 3 + c) * s * s + p];
                frames[(i * s * s + p) * 3 + c] = (v * 255.0).round() as u8;
            }
        }
    }
    npy(&dir.join("frames.npy"), "|u1", &[n, s, s, 3], &frames)?;
    let f32s = |v: &[f32]| v.iter().flat_map(|x| x.to_le_bytes()).collect::<Vec<u8>>();
    let i64s = |v: &[i64]| v.iter().flat_map(|x| x.to_le_bytes()).collect::<Vec<u8>>();
    npy(
        &dir.join("objects.npy"),
        "<f4",
        &[n, k, d],
        &f32s(&whole.objects),
    )?;
    npy(&dir.join("actions.npy"), "<i8", &[n], &i64s(&whole.actions))?;
    npy(&dir.join("rewards.npy"), "<f4", &[n], &f32s(&whole.rewards))?;
    npy(
        &dir.join("rewards_real.npy"),
        "<f4",
        &[n],
        &f32s(real_rewards),
    )?;
    npy(
        &dir.join("terminations.npy"),
        "<f4",
        &[n],
        &f32s(&whole.terminations),
    )?;
    npy(&dir.join("starts.npy"), "<i8", &[steps, b], &i64s(starts))?;
    let probe = serde_json::json!({
        "steps": steps, "batch_size": b, "batch_length": t, "replay_steps": n,
        "num_objects": k, "obj_dim": d, "image_size": s, "num_actions": cfg.num_actions,
        "multi_binary": cfg.multi_binary, "modules": format!("{:?}", cfg.modules),
        "learning_rate": cfg.learning_rate, "synthetic_reward": synth,
    });
    std::fs::write(
        dir.join("probe.json"),
        serde_json::to_string_pretty(&probe)?,
    )?;
    Ok(())
}

/// A NumPy `.npy` file (format 1.0) of little-endian `data` with the dtype `descr`.
fn npy(path: &Path, descr: &str, shape: &[usize], data: &[u8]) -> std::io::Result<()> {
    let dims: Vec<String> = shape.iter().map(usize::to_string).collect();
    let shape = if dims.len() == 1 {
        format!("({},)", dims[0])
    } else {
        format!("({})", dims.join(", "))
    };
    let mut header = format!("{{'descr': '{descr}', 'fortran_order': False, 'shape': {shape}, }}");
    // Magic, version and length take 10 bytes; the header ends in a newline at a multiple of 64.
    let pad = 64 - (10 + header.len() + 1) % 64;
    header.push_str(&" ".repeat(pad % 64));
    header.push('\n');
    let mut f = std::io::BufWriter::new(std::fs::File::create(path)?);
    f.write_all(b"\x93NUMPY\x01\x00")?;
    f.write_all(&(header.len() as u16).to_le_bytes())?;
    f.write_all(header.as_bytes())?;
    f.write_all(data)?;
    f.flush()
}
