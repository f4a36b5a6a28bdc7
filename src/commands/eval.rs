//! `octorm eval`: play full episodes with a trained agent and report its score (eval.json and a
//! histogram of the returns, eval-returns.png, beside the checkpoint).

use crate::agent::Agent;
use crate::cli::EvalArgs;
use crate::config::{self, EnvKind};
use crate::env;
use crate::model::WorldModel;
use crate::objects::draw;
use crate::train::{Actor, Perception, checkpoint, single_observation};
use crate::video::GifWriter;
use anyhow::Context;
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;
use std::process::ExitCode;

static SCORES: &str = include_str!("../../data/atari100k_scores.csv");

/// `(random, human)` scores of an Atari 100k game.
pub fn reference_scores(rom: &str) -> Option<(f64, f64)> {
    SCORES
        .lines()
        .filter(|l| !l.starts_with('#'))
        .skip(1)
        .find_map(|l| {
            let mut f = l.split(',');
            (f.next()? == rom).then(|| Some((f.next()?.parse().ok()?, f.next()?.parse().ok()?)))?
        })
}

pub fn run(args: EvalArgs) -> anyhow::Result<ExitCode> {
    let ckpt = checkpoint::resolve(&args.checkpoint)?;
    let meta = checkpoint::load_policy_meta(&ckpt)?;
    let mut cfg = config::parse(
        &ckpt.join("meta.json").display().to_string(),
        &meta.config,
        &[],
    )?;
    cfg.objects.onnx.gpu_device = Some(args.device.is_gpu());
    let device = args
        .device
        .open()
        .with_context(|| format!("cannot open device `{}`", args.device))?;
    let mut wm: WorldModel = meta.world_model.init(&device);
    checkpoint::load_weights(&mut wm, &ckpt.join(checkpoint::WORLD_MODEL_FILE))?;
    let wm = {
        use burn::module::Module;
        wm.valid()
    };
    let mut agent = Agent::new(meta.agent.clone(), &device);
    checkpoint::load_weights(&mut agent.nets, &ckpt.join(checkpoint::AGENT_FILE))?;

    let mut env = env::make(&cfg.env).context("cannot build the environment")?;
    let mut perception = Perception::new(&cfg, env.as_ref())?;
    let episodes = args.episodes.unwrap_or(cfg.eval.episodes).max(1);
    let seed = args.seed.unwrap_or(cfg.eval.seed);
    let greedy = args.greedy || (cfg.eval.greedy && !args.sampled);
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    let mut gif = args
        .video
        .as_deref()
        .map(|p| GifWriter::create(p, 67).with_context(|| format!("cannot create {}", p.display())))
        .transpose()?;
    let names = cfg.objects.names.clone();
    let wcfg = wm.config().clone();
    let mut actor = Actor::new(cfg.train.env_context, cfg.train.acting_context);

    println!(
        "evaluating {} over {episodes} episodes ({})",
        ckpt.display(),
        if greedy { "greedy" } else { "sampled actions" }
    );
    let mut returns = Vec::new();
    for ep in 0..episodes {
        let mut frame = env.reset(Some(seed.wrapping_add(u64::from(ep))))?.frame;
        perception.reset();
        actor.clear();
        // The latents are samples from the device's stream: seeded per episode, the same
        // checkpoint and seed score the same.
        device.seed(crate::train::session::device_seed(seed, u64::from(ep)));
        let (mut ret, mut len) = (0f64, 0u64);
        loop {
            let p = perception.perceive(&frame)?;
            if ep == 0
                && let Some(g) = gif.as_mut()
            {
                let shown = match perception.last_objects() {
                    Some(o) => draw::tracking_overlay(&frame, o, &names),
                    None => frame.clone(),
                };
                g.push(&shown).context("cannot write the video")?;
            }
            let obs = single_observation(&p, &wcfg, &device);
            let (action, latents) = if actor.is_empty() {
                // Every episode starts with NOOP, as in training.
                (0, None)
            } else {
                actor.act(&wm, &agent, &obs, &mut rng, greedy)
            };
            actor.record(&wm, obs, latents, action as i64);
            let step = env.step(&env.action_space().action(action))?;
            ret += f64::from(step.reward);
            len += 1;
            frame = step.observation.frame;
            // Full episodes: a life loss goes on; only game over or the time limit ends one.
            if step.terminated || step.truncated {
                break;
            }
        }
        println!("episode {}: return {ret} ({len} steps)", ep + 1);
        returns.push(ret);
    }
    let n = returns.len() as f64;
    let mean = returns.iter().sum::<f64>() / n;
    let std = (returns.iter().map(|r| (r - mean).powi(2)).sum::<f64>() / n).sqrt();
    println!(
        "mean return {mean:.2} ± {std:.2} over {} episodes",
        returns.len()
    );
    let hns = (cfg.env.kind == EnvKind::Atari)
        .then(|| reference_scores(&cfg.env.game))
        .flatten()
        .map(|(random, human)| (mean - random) / (human - random));
    if let Some(h) = hns {
        println!("human-normalised score {h:.3}");
    }
    let report = serde_json::json!({
        "checkpoint": ckpt.display().to_string(),
        "env_steps": meta.env_steps,
        "episodes": returns.len(),
        "seed": seed,
        "greedy": greedy,
        "returns": returns,
        "mean_return": mean,
        "std_return": std,
        "human_normalised_score": hns,
    });
    let out = ckpt.join("eval.json");
    std::fs::write(&out, serde_json::to_vec_pretty(&report)?)
        .with_context(|| format!("cannot write {}", out.display()))?;
    println!("wrote {}", out.display());
    let hist = ckpt.join("eval-returns.png");
    let title = format!(
        "returns of {} episodes at step {} ({})",
        returns.len(),
        meta.env_steps,
        if greedy { "greedy" } else { "sampled" }
    );
    crate::plot::return_histogram(&returns, &title, &hist)?;
    println!("wrote {}", hist.display());
    if let Some(p) = &args.video {
        println!("wrote {}", p.display());
    }
    Ok(ExitCode::SUCCESS)
}

#[cfg(test)]
mod tests {
    #[test]
    fn reference_scores_are_read() {
        assert_eq!(super::reference_scores("pong"), Some((-21.0, 15.0)));
        assert_eq!(super::reference_scores("ms_pacman"), Some((307.0, 6952.0)));
        assert_eq!(super::reference_scores("nope"), None);
    }
}
