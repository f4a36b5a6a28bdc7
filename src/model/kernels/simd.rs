//! The fused CPU kernels' inner loops, compiled a second time for AVX2 and chosen at run time.
//!
//! octorm is built for the baseline x86-64 target, so that one binary runs on any x86-64 CPU;
//! there the compiler vectorises the kernels' loops (the polynomial `exp`, the lane sums) four
//! floats wide with SSE2. [`vectorised`] runs a loop body inside a function compiled with AVX2
//! enabled, where the CPU has it (almost every x86-64 CPU since 2013), so the same loops run
//! eight wide. The arithmetic is the same IEEE operations in the same order (the code keeps its
//! own accumulator lanes and never asks for fused multiply-adds), so both paths give the same
//! bits; a test checks that. gemm and burn-flex pick their own SIMD level at run time already.

#[cfg(test)]
use std::sync::Mutex;
#[cfg(test)]
use std::sync::atomic::{AtomicBool, Ordering};

/// Tests set this to run the baseline path and compare it with the AVX2 one.
#[cfg(test)]
static BASELINE_ONLY: AtomicBool = AtomicBool::new(false);

/// One [`baseline_only`] at a time, so that one caller's reset cannot end another's window.
#[cfg(test)]
static BASELINE_CALLERS: Mutex<()> = Mutex::new(());

/// Runs `f`, compiled with AVX2 where this CPU has it.
///
/// Code only gains the wider vectors where it is inlined into the AVX2 function, so:
/// - `f` must be the loop itself, not a call into rayon or another thread: each parallel task
///   calls this around its own body;
/// - pass an `#[inline(always)]` closure (`vectorised(#[inline(always)] || ...)`): `f` is
///   called from both paths, and without the attribute LLVM left the larger bodies out of line,
///   compiled for the baseline only.
#[inline(always)]
pub(crate) fn vectorised<R>(f: impl FnOnce() -> R) -> R {
    #[cfg(target_arch = "x86_64")]
    {
        #[cfg(test)]
        let allowed = !BASELINE_ONLY.load(Ordering::Relaxed);
        #[cfg(not(test))]
        let allowed = true;
        if allowed && std::arch::is_x86_feature_detected!("avx2") {
            // SAFETY: the CPU supports AVX2, checked just above.
            return unsafe { with_avx2(f) };
        }
    }
    f()
}

/// `f()` with AVX2 code generation for whatever of `f` is inlined here.
///
/// # Safety
/// The CPU must support AVX2.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2")]
unsafe fn with_avx2<R>(f: impl FnOnce() -> R) -> R {
    f()
}

/// Runs `f` with every [`vectorised`] call taking the baseline path, and restores the default
/// afterwards (also when `f` panics). Tests that compare the two paths use it; other tests
/// running meanwhile only run slower, since both paths give the same results.
#[cfg(test)]
pub(crate) fn baseline_only<R>(f: impl FnOnce() -> R) -> R {
    struct Restore;
    impl Drop for Restore {
        fn drop(&mut self) {
            BASELINE_ONLY.store(false, Ordering::Relaxed);
        }
    }
    let _one = BASELINE_CALLERS.lock().unwrap_or_else(|e| e.into_inner());
    BASELINE_ONLY.store(true, Ordering::Relaxed);
    let _restore = Restore;
    f()
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::model::kernels::{activation, conv, layer_norm, norm_act};
    use crate::model::optim::ClippedAdam;
    use burn::module::Module;
    use burn::nn::conv::{Conv2d, Conv2dConfig, ConvTranspose2d, ConvTranspose2dConfig};
    use burn::nn::{BatchNorm, BatchNormConfig, LayerNorm, LayerNormConfig, PaddingConfig2d};
    use burn::tensor::{Device, Distribution, Tensor, TensorData};

    /// One of each fused kernel: convolution, batch norm + SiLU, transposed convolution, layer
    /// norm + SiLU, SiLU, softmax, log-softmax, and Adam's step.
    #[derive(Module, Debug)]
    struct Net {
        conv: Conv2d,
        norm: BatchNorm,
        deconv: ConvTranspose2d,
        rows: LayerNorm,
    }

    /// A net and two input batches, drawn once: the device's random generator is shared with
    /// the tests running beside this one, so each run drawing its own was not reproducible.
    fn setup() -> (Net, Vec<Tensor<4>>) {
        let device = Device::flex().autodiff();
        device.seed(3);
        let net = Net {
            conv: Conv2dConfig::new([3, 8], [4, 4])
                .with_stride([2, 2])
                .with_padding(PaddingConfig2d::Explicit(1, 1, 1, 1))
                .init(&device),
            norm: BatchNormConfig::new(8).init(&device),
            deconv: ConvTranspose2dConfig::new([8, 3], [4, 4])
                .with_stride([2, 2])
                .with_padding([1, 1])
                .init(&device),
            rows: LayerNormConfig::new(26).init(&device),
        };
        // 13 x 13 planes and 26-wide rows: every loop has a tail after its 8-wide lanes.
        let batches = (0..2)
            .map(|_| Tensor::random([5, 3, 26, 26], Distribution::Normal(0.0, 1.0), &device))
            .collect();
        (net, batches)
    }

    /// A training step per batch; the losses and the parameters after them.
    fn train(mut net: Net, batches: &[Tensor<4>]) -> (Vec<f32>, Vec<TensorData>) {
        let mut optim = ClippedAdam::new(1e-2, 1e-5, 0.9, 0.999, 1000.0);
        let mut losses = Vec::new();
        for x in batches {
            let h = norm_act::batch_norm_silu(&net.norm, conv::conv2d(&net.conv, x.clone()));
            let r = conv::conv_transpose2d(&net.deconv, h).reshape([5 * 3 * 26, 26]);
            let z = layer_norm::layer_norm_silu(&net.rows, 1e-5, r);
            let p = activation::softmax(activation::silu(z.clone()));
            let loss = (p * activation::log_softmax(z)).sum().reshape([1]);
            losses.push(loss.clone().into_scalar::<f32>());
            net = optim.apply(net, loss).0;
        }
        let params = vec![
            net.conv.weight.val().inner().into_data(),
            net.norm.gamma.val().inner().into_data(),
            net.deconv.weight.val().inner().into_data(),
            net.rows.gamma.val().inner().into_data(),
        ];
        (losses, params)
    }

    /// The AVX2 path and the baseline one give the same bits, forward, backward and in Adam.
    #[test]
    fn avx2_and_baseline_agree_bit_for_bit() {
        let (net, batches) = setup();
        let wide = train(net.clone(), &batches);
        assert!(wide.0.iter().all(|l| l.is_finite()), "{:?}", wide.0);
        assert_eq!(baseline_only(|| train(net, &batches)), wide);
    }
}
