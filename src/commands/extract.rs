//! `octorm extract`: run the configured extractor over random-policy episodes, write an overlay
//! GIF (each object's box and name) and print how often each object was found — the check a
//! person makes on tracking before training on it.

use crate::cli::ExtractArgs;
use crate::config;
use crate::env::{self, Action, ActionSpace};
use crate::objects::{self, draw};
use crate::video::GifWriter;
use anyhow::{Context, bail};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use std::process::ExitCode;
use std::time::{Duration, Instant};

pub fn run(args: ExtractArgs) -> anyhow::Result<ExitCode> {
    let loaded = config::load(&args.config.config, &args.config.overrides)?;
    let cfg = &loaded.config;
    let Some(mut extractor) =
        objects::build(&cfg.objects).context("cannot build the object extractor")?
    else {
        bail!("objects.extractor is \"none\": there is nothing to extract");
    };
    let mut env = env::make(&cfg.env).context("cannot build the environment")?;
    std::fs::create_dir_all(&args.out)
        .with_context(|| format!("cannot create {}", args.out.display()))?;
    let gif_path = args.out.join("extract.gif");
    let mut gif = GifWriter::create(&gif_path, 67)
        .with_context(|| format!("cannot create {}", gif_path.display()))?;
    println!("config: {}", loaded.source_name);
    println!("env: {}", env.describe());
    println!("extractor: {}", extractor.describe());

    let names = extractor.names().to_vec();
    let k = names.len();
    let mut rng = ChaCha8Rng::seed_from_u64(args.seed ^ 0x9e37_79b9_7f4a_7c15);
    let space = env.action_space();
    let mut frame = env.reset(Some(args.seed))?.frame;
    extractor.reset();
    let mut present = vec![0u64; k];
    let mut frames = 0u64;
    let mut episodes = 1u64;
    let mut busy = Duration::ZERO;
    for step_i in 0..=args.steps {
        let t = Instant::now();
        let objs = extractor.extract(&frame)?;
        busy += t.elapsed();
        frames += 1;
        for (p, &here) in present.iter_mut().zip(&objs.present) {
            *p += u64::from(here);
        }
        gif.push(&draw::tracking_overlay(&frame, &objs, &names))
            .context("cannot write the GIF")?;
        if step_i == args.steps {
            break;
        }
        let action = match space {
            ActionSpace::Discrete(n) => Action::Discrete(rng.random_range(0..n)),
            ActionSpace::MultiBinary(n) => {
                Action::MultiBinary(rng.random::<u64>() & ((1 << n) - 1))
            }
        };
        let step = env.step(&action)?;
        frame = step.observation.frame;
        if step.terminated || step.truncated {
            frame = env.reset(None)?.frame;
            extractor.reset();
            episodes += 1;
        }
    }
    println!(
        "extracted {frames} frames over {episodes} episode(s): {:.0} frames/s (extractor only)",
        frames as f64 / busy.as_secs_f64().max(1e-9)
    );
    println!("coverage (% of frames present):");
    for (name, &p) in names.iter().zip(&present) {
        println!(
            "  {name}: {:.1}% ({p}/{frames})",
            100.0 * p as f64 / frames as f64
        );
    }
    println!("wrote {}", gif_path.display());
    Ok(ExitCode::SUCCESS)
}
