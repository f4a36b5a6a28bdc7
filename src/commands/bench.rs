//! `octorm bench`: timings in the shape of the paper's runtime table.

use crate::cli::WorldModelBenchArgs;
use crate::model::bench::{BenchOptions, BenchParts, run};
use anyhow::Context;
use std::process::ExitCode;

pub fn world_model(args: WorldModelBenchArgs) -> anyhow::Result<ExitCode> {
    let device = args
        .device
        .open()
        .with_context(|| format!("cannot open device `{}`", args.device))?;
    println!("device: {}", args.device.concrete());
    let opts = BenchOptions {
        cases: args.cases,
        reps: args.reps,
        warmup: args.warmup,
        parts: match args.parts.as_str() {
            "train" => BenchParts::Train,
            "imagine" => BenchParts::Imagine,
            _ => BenchParts::All,
        },
        device,
    };
    run(&opts, &mut std::io::stdout().lock())?;
    Ok(ExitCode::SUCCESS)
}
