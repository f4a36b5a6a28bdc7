//! `octorm annotate`: collect frames from the configured environment, propose a mask per frame
//! from the task's colour rules (or from colour clusters when it has none yet), and write the
//! annotation set with an overlay per frame for a person to check. Masks edited by hand since
//! the last run are kept, with their frames.

use crate::cli::AnnotateArgs;
use crate::config;
use crate::env::{self, Action, ActionSpace, Env, Frame};
use crate::objects::annotation::{self, AnnotatedFrame, AnnotationSet, Mask, ObjectsFile};
use crate::objects::draw;
use crate::objects::rules::{self, ColorRule};
use anyhow::{Context, bail};
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;
use sha2::{Digest, Sha256};
use std::path::{Path, PathBuf};
use std::process::ExitCode;

/// How frames are chosen.
#[derive(Debug, Clone, Copy, PartialEq, Eq, clap::ValueEnum)]
pub enum Policy {
    /// Uniformly random actions.
    Random,
    /// Every action in turn, each held for 8 steps (reproducible sweeps of the action set).
    Cycle,
}

pub fn run(args: AnnotateArgs) -> anyhow::Result<ExitCode> {
    let loaded = config::load(&args.config.config, &args.config.overrides)?;
    let cfg = &loaded.config;
    let names = cfg.objects.names.clone();
    if names.is_empty() {
        bail!("the config names no objects (objects.names); name them before annotating");
    }
    let out: PathBuf = match (&args.out, &cfg.objects.annotations) {
        (Some(o), _) => o.clone(),
        (None, Some(a)) => a.clone(),
        (None, None) => bail!("no output directory: pass --out DIR or set objects.annotations"),
    };
    let mut env = env::make(&cfg.env).context("cannot build the environment")?;
    let (width, height) = env.frame_size();

    let objects_path = out.join("objects.toml");
    let mut meta = if objects_path.is_file() {
        let m = ObjectsFile::load(&objects_path)?;
        if m.names != names {
            bail!(
                "{} names [{}] but the config names [{}]; fix one of them",
                objects_path.display(),
                m.names.join(", "),
                names.join(", ")
            );
        }
        m
    } else {
        ObjectsFile {
            names: names.clone(),
            width,
            height,
            made_with: String::new(),
            notes: String::new(),
            rules: Default::default(),
            generated: Default::default(),
        }
    };
    meta.width = width;
    meta.height = height;

    // Frames to keep: hand-edited ones always, the rest unless --recollect.
    let mut frames: Vec<Option<(Frame, Option<Mask>)>> = vec![None; args.frames];
    let mut kept_edited = 0;
    for (i, slot) in frames.iter_mut().enumerate() {
        let stem = annotation::stem(i);
        let fp = out.join("frames").join(format!("{stem}.png"));
        let mp = out.join("masks").join(format!("{stem}.png"));
        if !fp.is_file() {
            continue;
        }
        let edited = mp.is_file() && {
            let mask = Mask::load_png(&mp)?;
            meta.generated.get(&stem) != Some(&mask_digest(&mask))
        };
        if edited {
            let frame = annotation::load_frame(&fp)?;
            *slot = Some((frame, Some(Mask::load_png(&mp)?)));
            kept_edited += 1;
        } else if !args.recollect {
            *slot = Some((annotation::load_frame(&fp)?, None));
        }
    }
    let missing = frames.iter().filter(|f| f.is_none()).count();
    if missing > 0 {
        let rules: Vec<Option<ColorRule>> = meta
            .rules_in_order()
            .into_iter()
            .map(|r| r.cloned())
            .collect();
        let new = collect(env.as_mut(), &args, missing, &rules)?;
        let mut new = new.into_iter();
        for slot in frames.iter_mut().filter(|f| f.is_none()) {
            *slot = Some((new.next().expect("collected enough"), None));
        }
    }
    let frames: Vec<(Frame, Option<Mask>)> = frames.into_iter().map(|f| f.unwrap()).collect();

    if meta.rules.is_empty() {
        let refs: Vec<&Frame> = frames.iter().map(|(f, _)| f).collect();
        for (name, rule) in names.iter().zip(rules::cluster_rules(&refs, names.len())) {
            meta.rules.insert(name.clone(), rule);
        }
        println!(
            "no rules in {}: proposed one colour cluster per object; edit the rules and re-run",
            objects_path.display()
        );
    }
    if args.colors {
        let refs: Vec<&Frame> = frames.iter().map(|(f, _)| f).collect();
        println!("colours (pixels, frames, components, area range, extent x0,y0-x1,y1):");
        for s in rules::color_stats(&refs) {
            println!(
                "  [{:3}, {:3}, {:3}] {:6} px {:2} fr {:4} comp area {}..{} extent {},{}-{},{}",
                s.color[0],
                s.color[1],
                s.color[2],
                s.pixels,
                s.frames,
                s.components,
                s.min_area,
                s.max_area,
                s.extent.x0,
                s.extent.y0,
                s.extent.x1,
                s.extent.y1
            );
        }
    }

    let rules = meta.rules_in_order();
    let mut set_frames = Vec::with_capacity(frames.len());
    let mut generated = std::collections::BTreeMap::new();
    for (i, (frame, kept)) in frames.into_iter().enumerate() {
        let stem = annotation::stem(i);
        let mask = match kept {
            Some(m) => {
                if let Some(d) = meta.generated.get(&stem) {
                    generated.insert(stem.clone(), d.clone());
                }
                m
            }
            None => {
                let m = rules::propose_mask(&frame, &rules);
                generated.insert(stem.clone(), mask_digest(&m));
                m
            }
        };
        set_frames.push(AnnotatedFrame {
            name: stem,
            frame,
            mask,
        });
    }
    meta.generated = generated;
    meta.made_with = format!(
        "octorm annotate --config {} --frames {} --episodes {} --stride {} --seed {} --policy {} (masks from the colour rules below{})",
        args.config.config,
        args.frames,
        args.episodes,
        args.stride,
        args.seed,
        match args.policy {
            Policy::Random => "random",
            Policy::Cycle => "cycle",
        },
        if kept_edited > 0 {
            format!("; {kept_edited} edited by hand")
        } else {
            String::new()
        }
    );
    let set = AnnotationSet {
        dir: out.clone(),
        meta,
        frames: set_frames,
    };
    set.save(&out)
        .with_context(|| format!("cannot write the annotation set {}", out.display()))?;
    write_overlays(&set, &out)?;

    println!("wrote {} frames to {}", set.frames.len(), out.display());
    if kept_edited > 0 {
        println!("kept {kept_edited} hand-edited masks");
    }
    println!("pixels per object and frame (0 = not found):");
    for (k, name) in set.names().iter().enumerate() {
        let counts: Vec<String> = set
            .frames
            .iter()
            .map(|f| f.mask.count((k + 1) as u8).to_string())
            .collect();
        println!("  {name}: {}", counts.join(" "));
    }
    println!(
        "check the overlays in {} before using the set",
        out.join("overlays").display()
    );
    AnnotationSet::load(&out).with_context(|| {
        format!(
            "the annotation set {} was written but is not valid yet; adjust the rules in {} or edit the masks, and re-run",
            out.display(),
            objects_path.display()
        )
    })?;
    Ok(ExitCode::SUCCESS)
}

fn mask_digest(mask: &Mask) -> String {
    let mut h = Sha256::new();
    h.update((mask.width as u64).to_le_bytes());
    h.update((mask.height as u64).to_le_bytes());
    h.update(&mask.data);
    format!("{:x}", h.finalize())
}

fn write_overlays(set: &AnnotationSet, out: &Path) -> anyhow::Result<()> {
    let dir = out.join("overlays");
    std::fs::create_dir_all(&dir).with_context(|| format!("cannot create {}", dir.display()))?;
    for f in &set.frames {
        let p = dir.join(format!("{}.png", f.name));
        draw::annotation_overlay(&f.frame, &f.mask, set.names())
            .save_png(&p)
            .with_context(|| format!("cannot write {}", p.display()))?;
    }
    Ok(())
}

/// Plays the environment and picks `n` frames spread over `args.episodes` episodes: after
/// every `stride` steps the next frame in which every rule finds its object is taken, or, when
/// none does within another `stride` steps, the one in which the most objects were found.
fn collect(
    env: &mut dyn Env,
    args: &AnnotateArgs,
    n: usize,
    rules: &[Option<ColorRule>],
) -> anyhow::Result<Vec<Frame>> {
    let space = env.action_space();
    let mut rng = ChaCha8Rng::seed_from_u64(args.seed ^ 0x5eed_a11a_7e00_0001);
    let episodes = args.episodes.max(1);
    let per_episode = n.div_ceil(episodes);
    let found = |f: &Frame| {
        rules
            .iter()
            .filter(|r| r.as_ref().is_some_and(|r| r.find(f).is_some()))
            .count()
    };
    let want = rules.iter().filter(|r| r.is_some()).count();
    let mut out = Vec::with_capacity(n);
    env.reset(Some(args.seed))?;
    let mut t = 0u64;
    let mut since = 0usize;
    let mut taken_in_episode = 0;
    let mut best: Option<(usize, Frame)> = None;
    while out.len() < n {
        let action = match (args.policy, space) {
            (Policy::Random, _) => space.random(&mut rng),
            (Policy::Cycle, ActionSpace::Discrete(a)) => Action::Discrete((t as usize / 8) % a),
            (Policy::Cycle, ActionSpace::MultiBinary(a)) => {
                Action::MultiBinary(1 << ((t as usize / 8) % a))
            }
        };
        t += 1;
        let step = env.step(&action)?;
        let frame = step.observation.frame;
        since += 1;
        if since >= args.stride {
            let got = found(&frame);
            if got == want {
                out.push(frame);
                best = None;
                since = 0;
                taken_in_episode += 1;
            } else {
                if best.as_ref().is_none_or(|(b, _)| got > *b) {
                    best = Some((got, frame));
                }
                if since >= 2 * args.stride {
                    out.push(best.take().expect("a best frame").1);
                    since = 0;
                    taken_in_episode += 1;
                }
            }
        }
        if step.terminated || step.truncated || taken_in_episode >= per_episode {
            env.reset(None)?;
            taken_in_episode = 0;
            since = 0;
            best = None;
        }
    }
    Ok(out)
}
