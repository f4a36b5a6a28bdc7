//! `octorm devices`: which backends this binary has, which device (and wgpu adapter) a
//! `--device` value opens, and a quick check that it computes.

use crate::device::{DeviceChoice, compiled_backends};
use anyhow::Context;
use burn::tensor::{Distribution, Tensor};
use clap::Args;
use std::process::ExitCode;
use std::time::Instant;

#[derive(Debug, Args)]
pub struct DevicesArgs {
    /// Device to check: auto, flex, cuda, cuda:N, wgpu, wgpu:gpu or wgpu:cpu.
    #[arg(long, default_value = "auto")]
    pub device: DeviceChoice,
}

pub fn run(args: DevicesArgs) -> anyhow::Result<ExitCode> {
    println!("built-in backends: {}", compiled_backends().join(", "));
    let (device, adapter) = args
        .device
        .open_with_adapter()
        .with_context(|| format!("cannot open device `{}`", args.device))?;
    let choice = args.device.concrete();
    println!("device: {choice} (asked for {})", args.device);
    if let Some(adapter) = &adapter {
        println!("adapter: {adapter}");
        if adapter.is_software() {
            println!("note: a software rasterizer, not a GPU: expect it to be slower than flex");
        }
    }
    // One warm-up, then a timed 1024^3 matmul: enough to show the device really runs.
    let n = 1024;
    let a = Tensor::<2>::random([n, n], Distribution::Uniform(-1.0, 1.0), &device);
    let b = Tensor::<2>::random([n, n], Distribution::Uniform(-1.0, 1.0), &device);
    let _: f32 = a.clone().matmul(b.clone()).sum().into_scalar();
    let start = Instant::now();
    let s: f32 = a.matmul(b).sum().into_scalar();
    let secs = start.elapsed().as_secs_f64();
    anyhow::ensure!(
        s.is_finite(),
        "device `{choice}` returned a non-finite result"
    );
    println!(
        "{choice}: ok, {n}x{n}x{n} matmul in {:.1} ms ({:.1} GFLOP/s)",
        secs * 1e3,
        2.0 * (n as f64).powi(3) / secs / 1e9
    );
    Ok(ExitCode::SUCCESS)
}
