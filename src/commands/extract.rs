//! `octorm extract`: run the configured extractor over random-policy episodes (or a folder of
//! frames), write an overlay GIF (each object's box and name) and print how often each object
//! was found — the check a person makes on tracking before training on it. `--features` writes
//! what the extractor returned, frame by frame, for comparing extractors (`models/*/check.py`).

use crate::cli::ExtractArgs;
use crate::config;
use crate::env::{self, Env, Frame};
use crate::objects::{self, annotation, draw};
use crate::video::GifWriter;
use anyhow::{Context, bail};
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;
use std::io::Write;
use std::path::PathBuf;
use std::process::ExitCode;
use std::time::{Duration, Instant};

/// Where the frames come from: the environment under a random policy, or a folder.
enum Source {
    Play {
        env: Box<dyn Env>,
        rng: Box<ChaCha8Rng>,
        steps: u64,
        done: u64,
        /// The seeded reset's frame, handed out first.
        first: Option<Frame>,
    },
    Folder {
        files: Vec<PathBuf>,
        next: usize,
    },
}

impl Source {
    /// The next frame and whether it starts an episode; `None` at the end.
    fn next(&mut self) -> anyhow::Result<Option<(Frame, bool)>> {
        match self {
            Source::Play {
                env,
                rng,
                steps,
                done,
                first,
            } => {
                if let Some(frame) = first.take() {
                    return Ok(Some((frame, true)));
                }
                if *done >= *steps {
                    return Ok(None);
                }
                *done += 1;
                let action = env.action_space().random(&mut *rng);
                let step = env.step(&action)?;
                if step.terminated || step.truncated {
                    return Ok(Some((env.reset(None)?.frame, true)));
                }
                Ok(Some((step.observation.frame, false)))
            }
            Source::Folder { files, next } => {
                let Some(path) = files.get(*next) else {
                    return Ok(None);
                };
                let frame = annotation::load_frame(path)
                    .with_context(|| format!("cannot read the frame {}", path.display()))?;
                *next += 1;
                Ok(Some((frame, *next == 1)))
            }
        }
    }
}

/// `DIR/00000.png, 00001.png, ...`, consecutive from 0.
fn frame_files(dir: &std::path::Path) -> anyhow::Result<Vec<PathBuf>> {
    let mut files = Vec::new();
    loop {
        let p = dir.join(format!("{}.png", annotation::stem(files.len())));
        if !p.is_file() {
            break;
        }
        files.push(p);
    }
    if files.is_empty() {
        bail!(
            "{}: no frames (expected 00000.png, 00001.png, ...)",
            dir.display()
        );
    }
    Ok(files)
}

pub fn run(args: ExtractArgs) -> anyhow::Result<ExitCode> {
    let loaded = config::load(&args.config.config, &args.config.overrides)?;
    let cfg = &loaded.config;
    let Some(mut extractor) =
        objects::build(&cfg.objects).context("cannot build the object extractor")?
    else {
        bail!("objects.extractor is \"none\": there is nothing to extract");
    };
    println!("config: {}", loaded.source_name);
    let mut source = match &args.frames {
        Some(dir) => {
            let files = frame_files(dir)?;
            println!("frames: {} from {}", files.len(), dir.display());
            Source::Folder { files, next: 0 }
        }
        None => {
            let mut env = env::make(&cfg.env).context("cannot build the environment")?;
            let first = env.reset(Some(args.seed))?.frame;
            println!("env: {}", env.describe());
            Source::Play {
                env,
                rng: Box::new(ChaCha8Rng::seed_from_u64(args.seed ^ 0x9e37_79b9_7f4a_7c15)),
                steps: args.steps,
                done: 0,
                first: Some(first),
            }
        }
    };
    std::fs::create_dir_all(&args.out)
        .with_context(|| format!("cannot create {}", args.out.display()))?;
    if let Some(dir) = &args.save_frames {
        std::fs::create_dir_all(dir).with_context(|| format!("cannot create {}", dir.display()))?;
    }
    let mut features = match &args.features {
        Some(p) => Some(std::io::BufWriter::new(
            std::fs::File::create(p).with_context(|| format!("cannot create {}", p.display()))?,
        )),
        None => None,
    };
    let gif_path = args.out.join("extract.gif");
    let mut gif = GifWriter::create(&gif_path, 67)
        .with_context(|| format!("cannot create {}", gif_path.display()))?;
    println!("extractor: {}", extractor.describe());

    let names = extractor.names().to_vec();
    let mut present = vec![0u64; names.len()];
    let mut frames = 0u64;
    let mut episodes = 0u64;
    let mut busy = Duration::ZERO;
    while let Some((frame, starts)) = source.next()? {
        if starts {
            extractor.reset();
            episodes += 1;
        }
        let t = Instant::now();
        let objs = extractor.extract(&frame)?;
        busy += t.elapsed();
        if let Some(dir) = &args.save_frames {
            let p = dir.join(format!("{}.png", annotation::stem(frames as usize)));
            frame
                .save_png(&p)
                .with_context(|| format!("cannot write {}", p.display()))?;
        }
        if let Some(w) = features.as_mut() {
            let rows: Vec<&[f32]> = (0..names.len()).map(|k| objs.feature(k)).collect();
            let line = serde_json::json!({
                "frame": frames,
                "episode": episodes - 1,
                "present": objs.present,
                "features": rows,
            });
            writeln!(w, "{line}").context("cannot write the features")?;
        }
        frames += 1;
        for (p, &here) in present.iter_mut().zip(&objs.present) {
            *p += u64::from(here);
        }
        gif.push(&draw::tracking_overlay(&frame, &objs, &names))
            .context("cannot write the GIF")?;
    }
    if let Some(mut w) = features {
        w.flush().context("cannot write the features")?;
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
    if let Some(p) = &args.features {
        println!("wrote {}", p.display());
    }
    println!("wrote {}", gif_path.display());
    Ok(ExitCode::SUCCESS)
}
