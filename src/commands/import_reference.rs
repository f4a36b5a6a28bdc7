//! `octorm import-reference`: the reference's (weipu-zhang/OC-STORM) trained weights as an
//! octorm checkpoint that `octorm eval` plays.

use super::ConfigArgs;
use crate::reference::import::{ReferenceFiles, import_reference};
use crate::train::resume::RunConfig;
use clap::Args;
use std::path::PathBuf;
use std::process::ExitCode;

#[derive(Debug, Args)]
pub struct ImportReferenceArgs {
    #[command(flatten)]
    pub config: ConfigArgs,
    /// The reference's whole agent (`world_model.*` and `actor_critic.*`, as its train.py saves
    /// `agent_<step>.pth`), converted by scripts/reference/pth_to_safetensors.py.
    #[arg(long, value_name = "FILE", conflicts_with_all = ["world_model", "agent"], required_unless_present_all = ["world_model", "agent"])]
    pub reference: Option<PathBuf>,
    /// The world model's state dict alone (with --agent).
    #[arg(long, value_name = "FILE", requires = "agent")]
    pub world_model: Option<PathBuf>,
    /// The actor-critic's state dict alone (with --world-model).
    #[arg(long, value_name = "FILE", requires = "world_model")]
    pub agent: Option<PathBuf>,
    /// The run directory to write (must not hold a run): its config.toml and a checkpoint.
    #[arg(long, value_name = "DIR")]
    pub out: PathBuf,
}

pub fn run(args: ImportReferenceArgs) -> anyhow::Result<ExitCode> {
    let run = RunConfig::new_run(&args.config.config, &args.config.overrides)?;
    let files = match (args.reference, args.world_model, args.agent) {
        (Some(path), _, _) => ReferenceFiles::Agent(path),
        (None, Some(world_model), Some(actor_critic)) => ReferenceFiles::Parts {
            world_model,
            actor_critic,
        },
        _ => unreachable!("clap requires --reference or both parts"),
    };
    let saved = import_reference(&run.config, &run.record, &files, &args.out)?;
    println!("wrote {}", saved.display());
    println!(
        "score it with: octorm eval --checkpoint {}",
        args.out.display()
    );
    Ok(ExitCode::SUCCESS)
}
