//! Forward + backward of the visual VAE's convolutions: burn's modules against the gemm
//! kernels in `octorm::model::kernels::conv` (forward and gradients by gemm), layer by layer at a
//! world-model batch of frames.
//!
//! `cargo bench --bench conv [-- FRAMES [REPEATS [STEM]]]` (default 512 frames, the reference's
//! "cpu" world-model batch of 16 x 32, 3 repeats after one warm-up, and the paper's 32 channels
//! after the first convolution; the toy config has 4).

use std::time::Instant;

use burn::nn::PaddingConfig2d;
use burn::nn::conv::{Conv2dConfig, ConvTranspose2dConfig};
use burn::tensor::{Device, Distribution, Tensor};
use octorm::model::kernels::conv;

fn time<F: FnMut()>(repeats: usize, mut f: F) -> f64 {
    f();
    let t = Instant::now();
    for _ in 0..repeats {
        f();
    }
    t.elapsed().as_secs_f64() / repeats as f64
}

fn main() {
    let args: Vec<String> = std::env::args()
        .skip(1)
        .filter(|a| a != "--bench")
        .collect();
    let frames: usize = args.first().and_then(|a| a.parse().ok()).unwrap_or(512);
    let repeats: usize = args.get(1).and_then(|a| a.parse().ok()).unwrap_or(3);
    let stem: usize = args.get(2).and_then(|a| a.parse().ok()).unwrap_or(32);
    // The allocator settings the binary runs with, so freed activations are reused as in training.
    octorm::alloc::keep_freed_memory();
    let (c1, c2, c3, c4) = (stem, 2 * stem, 4 * stem, 8 * stem);
    let device = Device::flex().autodiff();
    device.seed(0);
    // The gemm throughput everything below rests on.
    let plain = Device::flex();
    let a = Tensor::<2>::random([4096, 512], Distribution::Normal(0.0, 1.0), &plain);
    let b = Tensor::<2>::random([512, 512], Distribution::Normal(0.0, 1.0), &plain);
    let mm = time(repeats, || {
        let _ = a.clone().matmul(b.clone()).slice([0..1, 0..1]).into_data();
    });
    println!(
        "matmul 4096x512 . 512x512: {:.1} ms, {:.1} GFLOP/s",
        mm * 1e3,
        2.0 * 4096.0 * 512.0 * 512.0 / mm / 1e9
    );
    println!("{frames} frames, forward + backward, mean of {repeats} (seconds)");
    println!(
        "{:<24} {:>9} {:>9} {:>9} {:>9} {:>7}",
        "layer", "burn fwd", "gemm fwd", "burn all", "gemm all", "ratio"
    );
    let (mut total_burn, mut total_gemm) = (0.0, 0.0);
    // The paper's 64x64 encoder (3 -> 32 -> 64 -> 128 -> 256) and its mirrored decoder.
    for (c_in, c_out, side) in [(3, c1, 64), (c1, c2, 32), (c2, c3, 16), (c3, c4, 8)] {
        let layer = Conv2dConfig::new([c_in, c_out], [4, 4])
            .with_stride([2, 2])
            .with_padding(PaddingConfig2d::Explicit(1, 1, 1, 1))
            .with_bias(false)
            .init(&device);
        let x = Tensor::<4>::random(
            [frames, c_in, side, side],
            Distribution::Normal(0.0, 1.0),
            &device,
        )
        .require_grad();
        let burn_fwd = time(repeats, || {
            let _ = layer.forward(x.clone()).sum().into_scalar::<f32>();
        });
        let gemm_fwd = time(repeats, || {
            let _ = conv::conv2d(&layer, x.clone()).sum().into_scalar::<f32>();
        });
        let burn = time(repeats, || {
            let _ = layer.forward(x.clone()).sum().backward();
        });
        let gemm = time(repeats, || {
            let _ = conv::conv2d(&layer, x.clone()).sum().backward();
        });
        total_burn += burn;
        total_gemm += gemm;
        let name = format!("conv {c_in}->{c_out} @{side}");
        println!(
            "{name:<24} {burn_fwd:>9.3} {gemm_fwd:>9.3} {burn:>9.3} {gemm:>9.3} {:>6.1}x",
            burn / gemm
        );
    }
    for (c_in, c_out, side, bias) in [
        (c4, c3, 4, false),
        (c3, c2, 8, false),
        (c2, c1, 16, false),
        (c1, 3, 32, true),
    ] {
        let layer = ConvTranspose2dConfig::new([c_in, c_out], [4, 4])
            .with_stride([2, 2])
            .with_padding([1, 1])
            .with_bias(bias)
            .init(&device);
        let x = Tensor::<4>::random(
            [frames, c_in, side, side],
            Distribution::Normal(0.0, 1.0),
            &device,
        )
        .require_grad();
        let burn_fwd = time(repeats, || {
            let _ = layer.forward(x.clone()).sum().into_scalar::<f32>();
        });
        let gemm_fwd = time(repeats, || {
            let _ = conv::conv_transpose2d(&layer, x.clone())
                .sum()
                .into_scalar::<f32>();
        });
        let burn = time(repeats, || {
            let _ = layer.forward(x.clone()).sum().backward();
        });
        let gemm = time(repeats, || {
            let _ = conv::conv_transpose2d(&layer, x.clone()).sum().backward();
        });
        total_burn += burn;
        total_gemm += gemm;
        let name = format!("deconv {c_in}->{c_out} @{side}");
        println!(
            "{name:<24} {burn_fwd:>9.3} {gemm_fwd:>9.3} {burn:>9.3} {gemm:>9.3} {:>6.1}x",
            burn / gemm
        );
    }
    println!(
        "{:<24} {:>9} {:>9} {total_burn:>9.3} {total_gemm:>9.3} {:>6.1}x",
        "total",
        "",
        "",
        total_burn / total_gemm
    );
}
