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

use burn::module::Module;
use burn::tensor::{Device, Tensor};
use octorm::model::{RewardProbe, WorldModelOptimizer};
use octorm::replay::ReplayBuffer;
use octorm::train::{checkpoint, settings, to_model_batch};
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;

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
        wm_cfg.lr = lr.parse()?;
    }
    if let Ok(w) = std::env::var("OCTORM_PROBE_KL_WEIGHT") {
        let w: f32 = w.parse()?;
        wm_cfg.loss_weights.dynamics = w;
        wm_cfg.loss_weights.representation = w;
    }
    if let Ok(u) = std::env::var("OCTORM_PROBE_FREE_BITS") {
        wm_cfg.free_bits = u.parse()?;
    }
    let replay = ReplayBuffer::load(
        &ckpt.join("replay.bin"),
        settings::replay_config(&config, wm_cfg.obj_dim),
    )?;
    println!("replay: {} steps; lr {}", replay.len(), wm_cfg.lr);
    let device = Device::flex().autodiff();
    let mut wm = wm_cfg.init(&device);
    let mut optim = WorldModelOptimizer::new(&wm_cfg);
    let mut rng = ChaCha8Rng::seed_from_u64(1);
    let (b, t) = (config.train.batch_size, config.train.batch_length);
    let mut probes = Vec::new();
    // OCTORM_PROBE_SYNTH_REWARD (module doc): the kind of synthetic reward events, if any.
    let synth = std::env::var("OCTORM_PROBE_SYNTH_REWARD").ok();
    let d = wm_cfg.obj_dim;
    let k = wm_cfg.num_objects;

    for step in 1..=steps {
        let mut batch = replay.sample(b, t, &mut rng)?;
        if let Some(kind) = synth.as_deref() {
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
