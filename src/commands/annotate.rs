//! `octorm annotate`: collect frames from the configured environment, propose a mask per frame
//! from the task's colour rules (or from colour clusters when it has none yet), and write the
//! annotation set with an overlay per frame for a person to check. Masks edited by hand since
//! the last run are kept, with their frames.

use super::ConfigArgs;
use crate::config;
use crate::env::{self, Frame};
use crate::objects::AnnotationSet;
use crate::objects::annotate::{self, Collect, Draft};
use crate::objects::rules;
use anyhow::{Context, bail};
use clap::Args;
use std::path::{Path, PathBuf};
use std::process::ExitCode;

#[derive(Debug, Args)]
pub struct AnnotateArgs {
    #[command(flatten)]
    pub config: ConfigArgs,
    /// Output directory (default: the config's objects.annotations).
    #[arg(long, value_name = "DIR")]
    pub out: Option<PathBuf>,
    /// Frames to annotate.
    #[arg(long, default_value_t = 6)]
    pub frames: usize,
    /// Episodes to spread the frames over.
    #[arg(long, default_value_t = 3)]
    pub episodes: usize,
    /// Agent steps between collected frames.
    #[arg(long, default_value_t = 40)]
    pub stride: usize,
    /// Seed for the environment and the policy.
    #[arg(long, default_value_t = 0)]
    pub seed: u64,
    /// How actions are chosen while collecting.
    #[arg(long, value_enum, default_value_t = Policy::Random)]
    pub policy: Policy,
    /// Collect new frames even where frames exist (hand-edited masks and their frames stay).
    #[arg(long)]
    pub recollect: bool,
    /// Print every colour in the frames with its pixel count, components and extent (for
    /// writing rules).
    #[arg(long)]
    pub colors: bool,
}

/// How frames are chosen.
#[derive(Debug, Clone, Copy, PartialEq, Eq, clap::ValueEnum)]
pub enum Policy {
    /// Uniformly random actions.
    Random,
    /// Every action in turn, each held for 8 steps (reproducible sweeps of the action set).
    Cycle,
}

impl Policy {
    fn name(self) -> &'static str {
        match self {
            Policy::Random => "random",
            Policy::Cycle => "cycle",
        }
    }
}

impl From<Policy> for annotate::Policy {
    fn from(p: Policy) -> Self {
        match p {
            Policy::Random => annotate::Policy::Random,
            Policy::Cycle => annotate::Policy::Cycle,
        }
    }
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
    let objects_path = out.join("objects.toml");
    let mut draft = Draft::open(&out, &names, env.frame_size(), args.frames, args.recollect)?;
    let how = Collect {
        episodes: args.episodes,
        stride: args.stride,
        seed: args.seed,
        policy: args.policy.into(),
    };
    draft.collect(env.as_mut(), &how)?;
    if draft.propose_rules() {
        println!(
            "no rules in {}: proposed one colour cluster per object; edit the rules and re-run",
            objects_path.display()
        );
    }
    if args.colors {
        print_colors(&draft.frames());
    }
    let kept_edited = draft.kept_edited;
    let mut set = draft.into_set(out.clone());
    set.meta.made_with = made_with(&args, kept_edited);
    set.save(&out)
        .with_context(|| format!("cannot write the annotation set {}", out.display()))?;
    annotate::write_overlays(&set, &out)?;
    print_summary(&set, &out, kept_edited);
    AnnotationSet::load(&out).with_context(|| {
        format!(
            "the annotation set {} was written but is not valid yet; adjust the rules in {} or edit the masks, and re-run",
            out.display(),
            objects_path.display()
        )
    })?;
    Ok(ExitCode::SUCCESS)
}

/// The command line that made the set, as `objects.toml` records it.
fn made_with(args: &AnnotateArgs, kept_edited: usize) -> String {
    format!(
        "octorm annotate --config {} --frames {} --episodes {} --stride {} --seed {} --policy {} (masks from the colour rules below{})",
        args.config.config,
        args.frames,
        args.episodes,
        args.stride,
        args.seed,
        args.policy.name(),
        if kept_edited > 0 {
            format!("; {kept_edited} edited by hand")
        } else {
            String::new()
        }
    )
}

fn print_colors(frames: &[&Frame]) {
    println!("colours (pixels, frames, components, area range, extent x0,y0-x1,y1):");
    for s in rules::color_stats(frames) {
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

fn print_summary(set: &AnnotationSet, out: &Path, kept_edited: usize) {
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
}
