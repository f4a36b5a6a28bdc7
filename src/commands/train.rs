//! `octorm train`: train an agent as a config says, or continue a run with `--resume`.

use crate::cli::TrainArgs;
use crate::config::{self, Config, Progress};
use crate::train::{self, TrainOptions, checkpoint};
use anyhow::Context;
use std::io::IsTerminal;
use std::path::Path;
use std::process::ExitCode;
use std::sync::Arc;
use std::sync::atomic::{AtomicBool, Ordering};

pub fn run(args: TrainArgs) -> anyhow::Result<ExitCode> {
    // `record` is the config as the run records it; `config` what this invocation trains with
    // (they differ only in train.total_steps when a resumed run is extended).
    let (config, record, name) = match (&args.resume, &args.config) {
        (Some(resume), _) => {
            // The run's own resolved config: a resumed run must train exactly as it started.
            let ckpt = checkpoint::resolve(resume)?;
            let meta = checkpoint::load_meta(&ckpt)?;
            let source = ckpt.join("meta.json").display().to_string();
            let original = config::parse(&source, &meta.config, &[])?;
            let extended = config::parse(&source, &meta.config, &args.overrides)?;
            let mut same = extended.clone();
            same.train.total_steps = original.train.total_steps;
            if same != original {
                anyhow::bail!(
                    "--resume continues a run with its own config; only --set train.total_steps=N (to extend it) may be given"
                );
            }
            let name = resume
                .file_name()
                .map_or("run".into(), |n| n.to_string_lossy().into_owned());
            let mut extended = extended;
            // A run from before the key trains on with the backbone its checkpoint holds.
            extended
                .world_model
                .backbone
                .get_or_insert(meta.world_model.backbone);
            (extended, resolved_toml(&original), name)
        }
        (None, Some(path)) => {
            let loaded = config::load(path, &args.overrides)?;
            let name = Path::new(path)
                .file_stem()
                .map_or("run".into(), |s| s.to_string_lossy().into_owned());
            let mut config = loaded.config;
            // Written out, so the run's config.toml says which model it trains.
            let modules = config.world_model.modules;
            config
                .world_model
                .backbone
                .get_or_insert(config::Backbone::reference_for(modules));
            let record = resolved_toml(&config);
            (config, record, name)
        }
        (None, None) => unreachable!("clap requires --config without --resume"),
    };
    let (device, adapter) = args
        .device
        .open_with_adapter()
        .with_context(|| format!("cannot open device `{}`", args.device))?;
    let mut config = config;
    config.objects.onnx.gpu_device = Some(args.device.is_gpu());
    let interrupted = Arc::new(AtomicBool::new(false));
    {
        let flag = interrupted.clone();
        // A second Ctrl-C while the checkpoint is written is left to the default handler's
        // successor: the flag is already set, so the loop stops at its next step regardless.
        let _ = ctrlc::set_handler(move || flag.store(true, Ordering::SeqCst));
    }
    let progress_bar = match config.logging.progress {
        Progress::Bar => true,
        Progress::Plain => false,
        Progress::Auto => std::io::stdout().is_terminal(),
    };
    let opts = TrainOptions {
        device,
        device_name: args.device.describe(adapter.as_ref()),
        run_dir: args.run_dir.clone(),
        resume: args.resume.clone(),
        name,
        progress_bar,
        inject_nan_at: args.inject_nan_at,
        interrupted,
    };
    println!(
        "training on {} for {} env steps (train ratio {}, {} world model)",
        opts.device_name,
        config.train.total_steps,
        config.train.train_ratio,
        match (config.world_model.modules, config.world_model.backbone) {
            (config::Modules::Both, _) => "objects + visual",
            (config::Modules::Objects, _) => "objects-only",
            (config::Modules::Visual, Some(config::Backbone::SpatialTemporal)) =>
                "visual-only spatial-temporal",
            (config::Modules::Visual, _) => "visual-only (STORM)",
        }
    );
    let summary = train::train(&config, &record, &opts)?;
    println!(
        "{} after {} env steps, {} train steps, {} episodes",
        if summary.interrupted {
            "interrupted"
        } else {
            "finished"
        },
        summary.env_steps,
        summary.train_steps,
        summary.episodes
    );
    println!("run directory: {}", summary.run_dir.display());
    if let Some(c) = &summary.last_checkpoint {
        println!("checkpoint: {}", c.display());
    }
    Ok(if summary.interrupted {
        ExitCode::from(130)
    } else {
        ExitCode::SUCCESS
    })
}

/// The config as the run records it: every field, defaults included.
pub fn resolved_toml(config: &Config) -> String {
    toml::to_string_pretty(config).expect("a config serialises to TOML")
}
