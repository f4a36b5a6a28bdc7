//! `octorm extract`: run the configured extractor over random-policy episodes (or a folder of
//! frames), write an overlay GIF (each object's box and name) and print how often each object
//! was found — the check a person makes on tracking before training on it. `--features` writes
//! what the extractor returned, frame by frame, for comparing extractors (`models/*/check.py`).

use super::ConfigArgs;
use crate::config::{self, EnvSection};
use crate::env;
use crate::objects::extract::{self, Coverage, FrameFolder, FrameSource, Visit};
use crate::objects::{self, annotation, draw};
use crate::video::GifWriter;
use anyhow::{Context, bail};
use clap::Args;
use std::io::Write;
use std::path::{Path, PathBuf};
use std::process::ExitCode;

#[derive(Debug, Args)]
pub struct ExtractArgs {
    #[command(flatten)]
    pub config: ConfigArgs,
    /// Agent steps to run (random actions, resetting at episode ends).
    #[arg(long, default_value_t = 500)]
    pub steps: u64,
    /// Output directory for extract.gif.
    #[arg(long, value_name = "DIR", default_value = "runs/extract")]
    pub out: PathBuf,
    /// Seed for the environment and the random actions.
    #[arg(long, default_value_t = 0)]
    pub seed: u64,
    #[command(flatten)]
    pub folder: FramesArgs,
    /// Also write every frame used as DIR/00000.png, ... (to re-run the same frames elsewhere).
    #[arg(long, value_name = "DIR")]
    pub save_frames: Option<PathBuf>,
    /// Write the features as JSON lines, one per frame:
    /// `{"frame": i, "episode": e, "present": [..], "features": [[..], ..]}`.
    #[arg(long, value_name = "FILE")]
    pub features: Option<PathBuf>,
}

/// A folder of frames to run instead of the environment (`extract`, `bench extractor`).
#[derive(Debug, Args)]
pub struct FramesArgs {
    /// Read the frames from DIR/00000.png, 00001.png, ... instead of playing the environment
    /// (`--steps` is then ignored): one episode, or one per subfolder of DIR (each holding
    /// 00000.png, ...; in name order).
    #[arg(long, value_name = "DIR")]
    pub frames: Option<PathBuf>,
    /// With `--frames DIR` of frames: the frame indices where episodes start, e.g. `0,40` (0 is
    /// implied); the extractor is reset before each, as at an environment's episode start.
    #[arg(
        long,
        value_name = "I,J,...",
        value_delimiter = ',',
        requires = "frames"
    )]
    pub episode_starts: Option<Vec<usize>>,
}

impl FramesArgs {
    /// The folder `--frames` names, checked (frames there, episode starts valid), if any.
    pub fn open(&self) -> anyhow::Result<Option<FrameFolder>> {
        let Some(dir) = &self.frames else {
            return Ok(None);
        };
        let folder = FrameFolder::open(dir, self.episode_starts.as_deref())
            .context("cannot read the --frames folder")?;
        Ok(Some(folder))
    }
}

pub fn run(args: ExtractArgs) -> anyhow::Result<ExitCode> {
    let loaded = config::load(&args.config.config, &args.config.overrides)?;
    let cfg = &loaded.config;
    // Before the extractor: building and prompting Cutie or SAM2 takes seconds to minutes, too
    // long to wait for a typo in the folder's name.
    let folder = args.folder.open()?;
    let Some(mut extractor) =
        objects::build(&cfg.objects).context("cannot build the object extractor")?
    else {
        bail!("objects.extractor is \"none\": there is nothing to extract");
    };
    println!("config: {}", loaded.source_name);
    let mut source = open_source(&args, folder, &cfg.env)?;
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
    let mut starts = Vec::new();
    let coverage =
        extract::extract_frames(extractor.as_mut(), &mut source, |v| -> anyhow::Result<()> {
            if let Some(dir) = &args.save_frames {
                save_frame(dir, &v)?;
                if v.starts {
                    starts.push(v.index);
                }
            }
            if let Some(w) = features.as_mut() {
                write_features(w, &v, names.len())?;
            }
            gif.push(&draw::tracking_overlay(v.frame, v.objects, &names))
                .context("cannot write the GIF")
        })?;
    if let Some(mut w) = features {
        w.flush().context("cannot write the features")?;
    }
    print_coverage(&names, &coverage);
    if let Some(dir) = &args.save_frames {
        // What `--frames DIR --episode-starts` needs to run the same episodes again.
        println!(
            "wrote {} frames to {}; episodes start at {}",
            coverage.frames,
            dir.display(),
            list(&starts)
        );
    }
    if let Some(p) = &args.features {
        println!("wrote {}", p.display());
    }
    println!("wrote {}", gif_path.display());
    Ok(ExitCode::SUCCESS)
}

/// The frames `--frames` names, or else the environment played.
fn open_source(
    args: &ExtractArgs,
    folder: Option<FrameFolder>,
    env_cfg: &EnvSection,
) -> anyhow::Result<FrameSource> {
    Ok(match folder {
        Some(folder) => {
            let dir = args.folder.frames.as_deref().unwrap_or(Path::new("?"));
            println!(
                "frames: {} from {}, {} episode(s) starting at {}",
                folder.files.len(),
                dir.display(),
                folder.starts.len(),
                list(&folder.starts)
            );
            FrameSource::folder(folder)
        }
        None => {
            let env = env::make(env_cfg).context("cannot build the environment")?;
            let source = FrameSource::play(env, args.seed, args.steps)?;
            if let Some(env) = source.env() {
                println!("env: {}", env.describe());
            }
            source
        }
    })
}

fn list<T: std::fmt::Display>(items: &[T]) -> String {
    items
        .iter()
        .map(ToString::to_string)
        .collect::<Vec<_>>()
        .join(",")
}

fn save_frame(dir: &Path, v: &Visit<'_>) -> anyhow::Result<()> {
    let p = dir.join(format!("{}.png", annotation::stem(v.index as usize)));
    v.frame
        .save_png(&p)
        .with_context(|| format!("cannot write {}", p.display()))
}

/// One JSON line: `{"frame": i, "episode": e, "present": [..], "features": [[..], ..]}`.
fn write_features(w: &mut impl Write, v: &Visit<'_>, objects: usize) -> anyhow::Result<()> {
    let rows: Vec<&[f32]> = (0..objects).map(|k| v.objects.feature(k)).collect();
    let line = serde_json::json!({
        "frame": v.index,
        "episode": v.episode,
        "present": v.objects.present,
        "features": rows,
    });
    writeln!(w, "{line}").context("cannot write the features")
}

fn print_coverage(names: &[String], c: &Coverage) {
    let frames = c.frames;
    println!(
        "extracted {frames} frames over {} episode(s): {:.1} frames/s (extractor only)",
        c.episodes,
        frames as f64 / c.busy.as_secs_f64().max(1e-9)
    );
    println!("coverage (% of frames present):");
    for (name, &p) in names.iter().zip(&c.present) {
        println!(
            "  {name}: {:.1}% ({p}/{frames})",
            100.0 * p as f64 / frames as f64
        );
    }
}
