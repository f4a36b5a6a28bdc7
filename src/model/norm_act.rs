//! Batch norm followed by SiLU as one operation on the CPU (burn-flex), with its own backward
//! registered with autodiff as a backend extension.
//!
//! burn computes batch norm out of generic tensor operations (a channel transpose copied for
//! each reduction, then subtract, divide, multiply, add), and SiLU as a sigmoid and a product;
//! each is a single-threaded pass over the activation into a fresh allocation, and the
//! backward repeats that. At the visual VAE's shapes (512 frames, 32 x 32 x 32 after the first
//! convolution) the pair took 4.4 s of a 9 s world-model update on this project's 2-core
//! machine (`cargo bench --bench conv`), more than the convolutions themselves.
//!
//! Here one pass per channel (channels in parallel) computes the statistics, one more writes
//! `silu(γ x̂ + β)`; the backward is two passes. Each channel's sums run in a fixed order, so
//! results do not depend on the thread count.
//!
//! [`batch_norm_silu`] takes burn's own [`BatchNorm`] module (parameters, running statistics
//! and checkpoints are unchanged) and follows its forward exactly: training statistics with
//! the biased variance where the device is autodiff and the layer trains, the running
//! statistics otherwise, and the same momentum update. Other backends and dtypes, and inference
//! statistics on an autodiff device (a frozen layer), run burn's `silu(norm.forward(x))`.

use super::conv::{f32_data, on_flex_f32_with};
use super::simd::vectorised;
use crate::alloc::uninit_f32;
use burn::backend::autodiff::NodeId;
use burn::backend::autodiff::checkpoint::base::Checkpointer;
use burn::backend::autodiff::checkpoint::strategy::CheckpointStrategy;
use burn::backend::autodiff::grads::Gradients;
use burn::backend::autodiff::ops::{Backward, Ops, OpsKind};
use burn::backend::flex::FlexTensor;
use burn::backend::tensor::FloatTensor;
use burn::backend::{
    Autodiff, AutodiffBackend, Backend, Dispatch, Flex, TensorMetadata, backend_extension,
};
use burn::nn::BatchNorm;
use burn::tensor::activation::silu;
use burn::tensor::{Tensor, TensorData};
use rayon::prelude::*;

/// `silu(batch_norm(x))` for `[batch, channels, height, width]` activations.
#[backend_extension(Flex, Autodiff)]
pub trait FusedBatchNormSilu: Backend {
    /// Training mode: normalised with the batch's own statistics. Returns the output, the mean
    /// and the biased variance per channel (`[channels]`, what the running statistics take).
    fn batch_norm_silu_train(
        x: FloatTensor<Self>,
        gamma: FloatTensor<Self>,
        beta: FloatTensor<Self>,
        epsilon: f64,
    ) -> (FloatTensor<Self>, FloatTensor<Self>, FloatTensor<Self>);
    /// The gradients of [`batch_norm_silu_train`](Self::batch_norm_silu_train)'s input, `gamma`
    /// and `beta` from the gradient of its output and the statistics it returned.
    #[allow(clippy::too_many_arguments)]
    fn batch_norm_silu_train_backward(
        x: FloatTensor<Self>,
        gamma: FloatTensor<Self>,
        beta: FloatTensor<Self>,
        mean: FloatTensor<Self>,
        variance: FloatTensor<Self>,
        epsilon: f64,
        grad: FloatTensor<Self>,
    ) -> (FloatTensor<Self>, FloatTensor<Self>, FloatTensor<Self>);
    /// Inference mode: normalised with given (running) statistics; not differentiable.
    fn batch_norm_silu_eval(
        x: FloatTensor<Self>,
        gamma: FloatTensor<Self>,
        beta: FloatTensor<Self>,
        mean: FloatTensor<Self>,
        variance: FloatTensor<Self>,
        epsilon: f64,
    ) -> FloatTensor<Self>;
}

impl FusedBatchNormSilu for Flex {
    fn batch_norm_silu_train(
        x: FloatTensor<Self>,
        gamma: FloatTensor<Self>,
        beta: FloatTensor<Self>,
        epsilon: f64,
    ) -> (FloatTensor<Self>, FloatTensor<Self>, FloatTensor<Self>) {
        let x = f32_data(&x);
        let shape = Planes::of(&x);
        let xs: &[f32] = x.storage();
        let stats: Vec<(f32, f32)> = shape
            .channel_tasks()
            .map(|c| {
                vectorised(
                    #[inline(always)]
                    || shape.mean_variance(xs, c),
                )
            })
            .collect();
        let (mean, variance): (Vec<f32>, Vec<f32>) = stats.into_iter().unzip();
        let y = shape.apply(xs, &gamma, &beta, &mean, &variance, epsilon);
        with_vector_pair(y, &x, mean, variance)
    }

    fn batch_norm_silu_train_backward(
        x: FloatTensor<Self>,
        gamma: FloatTensor<Self>,
        beta: FloatTensor<Self>,
        mean: FloatTensor<Self>,
        variance: FloatTensor<Self>,
        epsilon: f64,
        grad: FloatTensor<Self>,
    ) -> (FloatTensor<Self>, FloatTensor<Self>, FloatTensor<Self>) {
        let (x, grad) = (f32_data(&x), f32_data(&grad));
        let shape = Planes::of(&x);
        assert_eq!(
            grad.shape().as_slice(),
            x.shape().as_slice(),
            "the output gradient's shape differs from the input's"
        );
        let (xs, dy): (&[f32], &[f32]) = (x.storage(), grad.storage());
        let [gamma, beta, mean, variance] = [&gamma, &beta, &mean, &variance].map(channel_values);
        let n = xs.len();
        // SAFETY: pass 1 below writes every plane of every channel, all of `dx`.
        let mut dx = unsafe { uninit_f32(n) };
        let out = SendPtr(dx.as_mut_ptr());
        let sums: Vec<(f32, f32)> = shape
            .channel_tasks()
            .map(|c| {
                vectorised(
                    #[inline(always)]
                    || {
                        let (scale, shift, rstd32) =
                            affine(gamma[c], beta[c], mean[c], variance[c], epsilon);
                        let m = mean[c];
                        // Pass 1: the gradient at the norm's output (into dx) and its two
                        // sums, a block at a time: a map and then sums over what is still in
                        // L1 vectorise, where one loop doing both did not.
                        let (mut sum_dz, mut sum_dz_xhat) = (0f64, 0f64);
                        for range in shape.plane_ranges(c) {
                            // SAFETY: each channel's planes are disjoint from every other
                            // channel's, and `range` lies inside `dx` (same length as `xs`).
                            let dz = unsafe { out.slice(range.clone()) };
                            let blocks = dz
                                .chunks_mut(SUM_BLOCK)
                                .zip(xs[range.clone()].chunks(SUM_BLOCK));
                            for ((dz, xs), dy) in blocks.zip(dy[range].chunks(SUM_BLOCK)) {
                                for ((d, &x), &g) in dz.iter_mut().zip(xs).zip(dy) {
                                    let z = x * scale + shift;
                                    let s = sigmoid(z);
                                    *d = g * s * (1.0 + z * (1.0 - s));
                                }
                                sum_dz += lane_sum(dz, |v| v) as f64;
                                sum_dz_xhat += lane_dot(dz, xs, |v, x| v * (x - m) * rstd32) as f64;
                            }
                        }
                        // Pass 2: dx = γ rstd (dz - mean(dz) - x̂ mean(dz x̂)).
                        let count = shape.per_channel() as f64;
                        let (mean_dz, mean_dz_xhat) =
                            ((sum_dz / count) as f32, (sum_dz_xhat / count) as f32);
                        let k = gamma[c] * rstd32;
                        for range in shape.plane_ranges(c) {
                            // SAFETY: as above.
                            let dz = unsafe { out.slice(range.clone()) };
                            for (d, &x) in dz.iter_mut().zip(&xs[range]) {
                                let xhat = (x - m) * rstd32;
                                *d = k * (*d - mean_dz - xhat * mean_dz_xhat);
                            }
                        }
                        (sum_dz_xhat as f32, sum_dz as f32)
                    },
                )
            })
            .collect();
        let (dgamma, dbeta): (Vec<f32>, Vec<f32>) = sums.into_iter().unzip();
        with_vector_pair(dx, &x, dgamma, dbeta)
    }

    fn batch_norm_silu_eval(
        x: FloatTensor<Self>,
        gamma: FloatTensor<Self>,
        beta: FloatTensor<Self>,
        mean: FloatTensor<Self>,
        variance: FloatTensor<Self>,
        epsilon: f64,
    ) -> FloatTensor<Self> {
        let x = f32_data(&x);
        let shape = Planes::of(&x);
        let [mean, variance] = [&mean, &variance].map(channel_values);
        let y = shape.apply(x.storage(), &gamma, &beta, &mean, &variance, epsilon);
        FlexTensor::from_data(TensorData::new(y, x.shape().to_vec()))
    }
}

#[derive(Debug)]
struct BatchNormSiluBackward;

impl<B: Backend + FusedBatchNormSilu> Backward<B, 3> for BatchNormSiluBackward {
    /// Input, gamma and beta as checkpoints; the batch statistics as the forward computed them.
    type State = (
        NodeId,
        NodeId,
        NodeId,
        B::FloatTensorPrimitive,
        B::FloatTensorPrimitive,
        f64,
    );

    fn backward(
        self,
        ops: Ops<Self::State, 3>,
        grads: &mut Gradients,
        checkpointer: &mut Checkpointer,
    ) {
        let [node_x, node_gamma, node_beta] = ops.parents;
        let grad = grads.consume::<B>(&ops.node);
        let (x_state, gamma_state, beta_state, mean, variance, epsilon) = ops.state;
        let x = checkpointer.retrieve_node_output::<B::FloatTensorPrimitive>(x_state);
        let gamma = checkpointer.retrieve_node_output::<B::FloatTensorPrimitive>(gamma_state);
        let beta = checkpointer.retrieve_node_output::<B::FloatTensorPrimitive>(beta_state);
        let (dx, dgamma, dbeta) =
            B::batch_norm_silu_train_backward(x, gamma, beta, mean, variance, epsilon, grad);
        for (node, g) in [(node_x, dx), (node_gamma, dgamma), (node_beta, dbeta)] {
            if let Some(node) = node {
                grads.register::<B>(node.id, g);
            }
        }
    }
}

impl<B: Backend + FusedBatchNormSilu, C: CheckpointStrategy> FusedBatchNormSilu for Autodiff<B, C> {
    fn batch_norm_silu_train(
        x: FloatTensor<Self>,
        gamma: FloatTensor<Self>,
        beta: FloatTensor<Self>,
        epsilon: f64,
    ) -> (FloatTensor<Self>, FloatTensor<Self>, FloatTensor<Self>) {
        match BatchNormSiluBackward
            .prepare::<C>([x.node(), gamma.node(), beta.node()])
            .compute_bound()
            .stateful()
        {
            OpsKind::Tracked(mut prep) => {
                let xs = prep.checkpoint(&x);
                let gs = prep.checkpoint(&gamma);
                let bs = prep.checkpoint(&beta);
                let (y, mean, variance) = B::batch_norm_silu_train(
                    x.into_primitive(),
                    gamma.into_primitive(),
                    beta.into_primitive(),
                    epsilon,
                );
                let y = prep.finish((xs, gs, bs, mean.clone(), variance.clone(), epsilon), y);
                (y, Self::from_inner(mean), Self::from_inner(variance))
            }
            OpsKind::UnTracked(prep) => {
                let (y, mean, variance) = B::batch_norm_silu_train(
                    x.into_primitive(),
                    gamma.into_primitive(),
                    beta.into_primitive(),
                    epsilon,
                );
                (
                    prep.finish(y),
                    Self::from_inner(mean),
                    Self::from_inner(variance),
                )
            }
        }
    }

    fn batch_norm_silu_train_backward(
        _x: FloatTensor<Self>,
        _gamma: FloatTensor<Self>,
        _beta: FloatTensor<Self>,
        _mean: FloatTensor<Self>,
        _variance: FloatTensor<Self>,
        _epsilon: f64,
        _grad: FloatTensor<Self>,
    ) -> (FloatTensor<Self>, FloatTensor<Self>, FloatTensor<Self>) {
        panic!("second-order gradients of the fused batch norm + SiLU are not implemented");
    }

    fn batch_norm_silu_eval(
        x: FloatTensor<Self>,
        gamma: FloatTensor<Self>,
        beta: FloatTensor<Self>,
        mean: FloatTensor<Self>,
        variance: FloatTensor<Self>,
        epsilon: f64,
    ) -> FloatTensor<Self> {
        let _ = (x, gamma, beta, mean, variance, epsilon);
        // `batch_norm_silu` takes burn's ops there: this kernel has no backward, and wrapping
        // its result untracked would cut the gradient silently.
        panic!("the fused inference batch norm does not run on an autodiff device");
    }
}

/// `silu(norm.forward(x))`, fused on flex (see the module doc); burn's own ops elsewhere.
///
/// # Shapes
/// - `x`: `[batch, channels, height, width]`
/// - output: the same
pub fn batch_norm_silu(norm: &BatchNorm, x: Tensor<4>) -> Tensor<4> {
    let device = x.device();
    let [_, channels, _, _] = x.dims();
    if !on_flex_f32_with(&x, &norm.gamma.val()) || channels != norm.gamma.dims()[0] {
        return silu(norm.forward(x));
    }
    let train = device.is_autodiff() && norm.training.is_enabled();
    if train {
        let (y, mean, variance) = <Dispatch as FusedBatchNormSilu>::batch_norm_silu_train(
            x.into_dispatch(),
            norm.gamma.val().into_dispatch(),
            norm.beta.val().into_dispatch(),
            norm.epsilon,
        );
        let (mean, variance) = (
            Tensor::<1>::from_dispatch(mean),
            Tensor::<1>::from_dispatch(variance),
        );
        // The running statistics move as burn's `BatchNorm::forward_train` moves them.
        let m = norm.momentum;
        let update = |state: &burn::module::RunningState<Tensor<1>>, batch: Tensor<1>| {
            let running = state.value_sync().to_device(&device);
            state.update(
                running
                    .mul_scalar(1.0 - m)
                    .add(batch.detach().mul_scalar(m))
                    .detach(),
            );
        };
        update(&norm.running_mean, mean);
        update(&norm.running_var, variance);
        return Tensor::<4>::from_dispatch(y);
    }
    if device.is_autodiff() {
        // Inference statistics on the training device (a frozen layer): whether a gradient
        // flows through cannot be read off the input (`is_require_grad` is false for tracked
        // intermediates), so burn's ops carry it. octorm's layers never freeze.
        return silu(norm.forward(x));
    }
    let stats = |s: &burn::module::RunningState<Tensor<1>>| s.value().to_device(&device);
    Tensor::<4>::from_dispatch(<Dispatch as FusedBatchNormSilu>::batch_norm_silu_eval(
        x.into_dispatch(),
        norm.gamma.val().into_dispatch(),
        norm.beta.val().into_dispatch(),
        stats(&norm.running_mean).into_dispatch(),
        stats(&norm.running_var).into_dispatch(),
        norm.epsilon,
    ))
}

/// A tensor shaped like `like` and two 1-d vectors (per channel, per row), as the kernels
/// return them.
pub(super) fn with_vector_pair(
    values: Vec<f32>,
    like: &FlexTensor,
    a: Vec<f32>,
    b: Vec<f32>,
) -> (FlexTensor, FlexTensor, FlexTensor) {
    let c = a.len();
    (
        FlexTensor::from_data(TensorData::new(values, like.shape().to_vec())),
        FlexTensor::from_data(TensorData::new(a, [c])),
        FlexTensor::from_data(TensorData::new(b, [c])),
    )
}

/// A per-channel vector's values (`[channels]`), as f32.
pub(super) fn channel_values(t: &FlexTensor) -> Vec<f32> {
    f32_data(t).storage::<f32>().to_vec()
}

/// `(scale, shift, 1 / sqrt(var + ε))` of one channel, with `γ x̂ + β = scale x + shift`: the
/// norm and its affine folded into one product.
pub(super) fn affine(
    gamma: f32,
    beta: f32,
    mean: f32,
    variance: f32,
    epsilon: f64,
) -> (f32, f32, f32) {
    let rstd = 1.0 / (variance as f64 + epsilon).sqrt();
    let scale = gamma as f64 * rstd;
    (
        scale as f32,
        (beta as f64 - mean as f64 * scale) as f32,
        rstd as f32,
    )
}

#[inline(always)]
pub(super) fn sigmoid(z: f32) -> f32 {
    1.0 / (1.0 + exp(-z))
}

/// `e^x` for f32 to about 2e-7 relative (degree-6 polynomial on `x - n ln 2`, `|x - n ln 2|
/// <= ln 2 / 2`), without branches or a libm call, so the loops above vectorise: libm's
/// scalar `expf` was the largest single cost of burn's SiLU here. Saturates below -87.3
/// (to about 1e-38) and above 88.3; NaN stays NaN.
#[inline(always)]
pub(super) fn exp(x: f32) -> f32 {
    const LOG2E: f32 = std::f32::consts::LOG2_E;
    // ln 2 split so that n · LN2_HI is exact for the n that occur.
    const LN2_HI: f32 = 0.693_145_75;
    const LN2_LO: f32 = 1.428_606_8e-6;
    // Adding and subtracting 1.5 · 2^23 rounds to the nearest integer.
    const ROUND: f32 = 12_582_912.0;
    let x = x.clamp(-87.3, 88.3);
    let t = x * LOG2E + ROUND;
    let n = t - ROUND;
    let r = x - n * LN2_HI - n * LN2_LO;
    let p = 1.0
        + r * (1.0
            + r * (0.5
                + r * (1.0 / 6.0 + r * (1.0 / 24.0 + r * (1.0 / 120.0 + r * (1.0 / 720.0))))));
    // The low bits of `t` hold n in two's complement: 2^n is their sum with the exponent
    // bias, shifted into the exponent field (no float-to-int conversion, which vectorises
    // badly).
    p * f32::from_bits(t.to_bits().wrapping_add(127) << 23)
}

/// `ln x` for positive normal f32 `x` to about 2e-7 (absolute below 1, relative above),
/// without branches or a libm call, so the loops that call it vectorise as [`exp`]'s do: libm's
/// scalar `logf` was most of the latents' mixed log-softmax. `x = m 2^e` with `m` in
/// `[√½, √2)` from the float's bits, then Cephes' `logf` polynomial in `m - 1`. NaN stays NaN;
/// zero, negative, subnormal and infinite `x` are outside its domain.
#[inline(always)]
pub(super) fn ln_positive(x: f32) -> f32 {
    let bits = x.to_bits();
    // The mantissa as a float in [1, 2), and the unbiased exponent.
    let m = f32::from_bits((bits & 0x007f_ffff) | 0x3f80_0000);
    let e = ((bits >> 23) & 0xff) as i32 - 127;
    let big = m >= std::f32::consts::SQRT_2;
    let (m, e) = if big { (m * 0.5, e + 1) } else { (m, e) };
    let e = e as f32;
    let f = m - 1.0;
    let z = f * f;
    let p = 7.037_683_6e-2;
    let p = p * f - 1.151_461e-1;
    let p = p * f + 1.167_699_9e-1;
    let p = p * f - 1.242_014_1e-1;
    let p = p * f + 1.424_932_3e-1;
    let p = p * f - 1.666_805_8e-1;
    let p = p * f + 2.000_071_4e-1;
    let p = p * f - 2.499_999_4e-1;
    let p = p * f + 3.333_333e-1;
    // ln 2 split as in `exp`, so e · 0.693359375 is exact.
    let y = p * f * z + e * -2.121_944_4e-4 - 0.5 * z;
    let ln = f + y + e * 0.693_359_4;
    if x.is_nan() { x } else { ln }
}

/// Lanes of partial sums: a float sum in one accumulator is a serial chain the compiler may
/// not reorder, so it would not vectorise.
pub(super) const LANES: usize = 8;

/// Elements per block where a loop writes values and then sums them (1 KiB, in L1).
const SUM_BLOCK: usize = 256;

/// Sums of `f(x)` over `xs` in [`LANES`] interleaved accumulators.
#[inline(always)]
pub(super) fn lane_sum<F: Fn(f32) -> f32>(xs: &[f32], f: F) -> f32 {
    let mut s = [0f32; LANES];
    let whole = xs.len() / LANES * LANES;
    for chunk in xs[..whole].chunks_exact(LANES) {
        for i in 0..LANES {
            s[i] += f(chunk[i]);
        }
    }
    for &x in &xs[whole..] {
        s[0] += f(x);
    }
    s.iter().sum()
}

/// `Σ f(a_i, b_i)` in [`LANES`] interleaved accumulators (a fixed order).
#[inline(always)]
pub(super) fn lane_dot<F: Fn(f32, f32) -> f32>(a: &[f32], b: &[f32], f: F) -> f32 {
    let mut s = [0f32; LANES];
    let whole = a.len() / LANES * LANES;
    for (a, b) in a[..whole].chunks_exact(LANES).zip(b.chunks_exact(LANES)) {
        for i in 0..LANES {
            s[i] += f(a[i], b[i]);
        }
    }
    for (&a, &b) in a[whole..].iter().zip(&b[whole..]) {
        s[0] += f(a, b);
    }
    s.iter().sum()
}

/// A pointer into the output that the channel tasks write at disjoint places.
#[derive(Clone, Copy)]
struct SendPtr(*mut f32);
// SAFETY: the tasks that share it write disjoint ranges (one channel's planes each).
unsafe impl Send for SendPtr {}
unsafe impl Sync for SendPtr {}

impl SendPtr {
    /// # Safety
    /// `range` must lie in the allocation and no other live slice may overlap it.
    #[allow(clippy::mut_from_ref)]
    unsafe fn slice(&self, range: std::ops::Range<usize>) -> &mut [f32] {
        unsafe { std::slice::from_raw_parts_mut(self.0.add(range.start), range.len()) }
    }
}

/// Fewest values per parallel task of the normalisation kernels: handing work to the thread
/// pool from outside it costs about 11 µs a call here (2-core EPYC, measured with a bare
/// `par_chunks_mut`), more than normalising a few rows or one frame's small planes (the
/// acting step). A single task runs on the calling thread.
pub(super) const MIN_TASK_VALUES: usize = 1 << 14;

/// An NCHW activation seen as `batch x channels` planes of `height x width`.
#[derive(Clone, Copy)]
struct Planes {
    batch: usize,
    channels: usize,
    plane: usize,
}

impl Planes {
    fn of(x: &FlexTensor) -> Self {
        let s = x.shape();
        assert!(
            s.num_dims() >= 2,
            "batch norm takes [batch, channels, ...], got {} dims",
            s.num_dims()
        );
        let (batch, channels) = (s[0], s[1]);
        let plane = s.as_slice()[2..].iter().product();
        Self {
            batch,
            channels,
            plane,
        }
    }

    fn per_channel(&self) -> usize {
        self.batch * self.plane
    }

    /// The channel indices as parallel work, at least [`MIN_TASK_VALUES`] values a task.
    /// Channels are computed alike whichever task takes them, so this changes no result.
    fn channel_tasks(&self) -> impl IndexedParallelIterator<Item = usize> {
        let min = MIN_TASK_VALUES.div_ceil(self.per_channel().max(1));
        (0..self.channels).into_par_iter().with_min_len(min)
    }

    #[inline(always)]
    fn plane_ranges(&self, c: usize) -> impl Iterator<Item = std::ops::Range<usize>> {
        let (channels, plane) = (self.channels, self.plane);
        (0..self.batch).map(move |b| {
            let start = (b * channels + c) * plane;
            start..start + plane
        })
    }

    /// Mean and biased variance of channel `c` (two passes, f64 sums of f32 plane sums).
    #[inline(always)]
    fn mean_variance(&self, xs: &[f32], c: usize) -> (f32, f32) {
        let count = self.per_channel() as f64;
        // Plain loops rather than iterator sums: LLVM left those out of line, outside the
        // AVX2 function (see `simd`).
        let mut sum = 0f64;
        for r in self.plane_ranges(c) {
            sum += lane_sum(&xs[r], |x| x) as f64;
        }
        let mean = sum / count;
        let m = mean as f32;
        let mut squares = 0f64;
        for r in self.plane_ranges(c) {
            squares += lane_sum(&xs[r], |x| (x - m) * (x - m)) as f64;
        }
        (m, (squares / count) as f32)
    }

    /// `silu(γ (x - mean) / sqrt(var + ε) + β)` per channel.
    fn apply(
        &self,
        xs: &[f32],
        gamma: &FlexTensor,
        beta: &FlexTensor,
        mean: &[f32],
        variance: &[f32],
        epsilon: f64,
    ) -> Vec<f32> {
        let [gamma, beta] = [gamma, beta].map(channel_values);
        assert_eq!(gamma.len(), self.channels, "gamma has the wrong length");
        // SAFETY: every plane of every channel, all of `y`, is written below.
        let mut y = unsafe { uninit_f32(xs.len()) };
        let out = SendPtr(y.as_mut_ptr());
        self.channel_tasks().for_each(|c| {
            vectorised(
                #[inline(always)]
                || {
                    let (scale, shift, _) =
                        affine(gamma[c], beta[c], mean[c], variance[c], epsilon);
                    for range in self.plane_ranges(c) {
                        // SAFETY: each channel's planes are disjoint and inside `y`.
                        let dst = unsafe { out.slice(range.clone()) };
                        for (d, &x) in dst.iter_mut().zip(&xs[range]) {
                            let z = x * scale + shift;
                            *d = z * sigmoid(z);
                        }
                    }
                },
            )
        });
        y
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use burn::module::Module;
    use burn::nn::BatchNormConfig;
    use burn::tensor::{Device, Distribution};

    fn rel_err<const D: usize>(a: Tensor<D>, b: Tensor<D>) -> f32 {
        let scale = b.clone().abs().max().into_scalar::<f32>().max(1e-6);
        (a - b).abs().max().into_scalar::<f32>() / scale
    }

    /// A layer with non-trivial parameters and running statistics.
    fn layer(channels: usize, device: &Device) -> BatchNorm {
        let mut norm = BatchNormConfig::new(channels).init(device);
        let p = |shift: f32| {
            Tensor::<1>::random([channels], Distribution::Uniform(0.5, 1.5), device)
                .add_scalar(shift)
        };
        let grad = |t: Tensor<1>| {
            if device.is_autodiff() {
                t.require_grad()
            } else {
                t
            }
        };
        norm.gamma = norm.gamma.map(|_| grad(p(0.0)));
        norm.beta = norm.beta.map(|_| grad(p(-1.0)));
        norm.running_mean.update(p(-1.0));
        norm.running_var.update(p(0.0));
        norm
    }

    /// Forward, running statistics and every gradient against burn's ops, for odd and even
    /// planes, batch 1 and a larger batch, and planes of one pixel.
    #[test]
    fn training_mode_matches_burn() {
        let device = Device::flex().autodiff();
        device.seed(3);
        for [b, c, h, w] in [[1, 3, 5, 7], [6, 8, 4, 4], [33, 4, 1, 1], [2, 16, 9, 8]] {
            let norm = layer(c, &device);
            let reference = norm.clone();
            let x = Tensor::<4>::random([b, c, h, w], Distribution::Normal(0.7, 2.0), &device)
                .require_grad();
            // A weighting so the gradient is not the same everywhere.
            let weights = Tensor::<4>::random([b, c, h, w], Distribution::Default, &device);
            let ours = batch_norm_silu(&norm, x.clone());
            let theirs = silu(reference.forward(x.clone()));
            let err = rel_err(ours.clone().inner(), theirs.clone().inner());
            assert!(err < 1e-5, "forward {b}x{c}x{h}x{w}: {err}");
            for (a, r) in [
                (&norm.running_mean, &reference.running_mean),
                (&norm.running_var, &reference.running_var),
            ] {
                let err = rel_err(a.value_sync(), r.value_sync());
                assert!(err < 1e-5, "running statistics {b}x{c}x{h}x{w}: {err}");
            }
            let g_ours = (ours * weights.clone()).sum().backward();
            let g_theirs = (theirs * weights).sum().backward();
            let pairs = [
                (x.grad(&g_ours), x.grad(&g_theirs), "x"),
                (
                    norm.gamma.val().grad(&g_ours).map(|g| g.unsqueeze::<4>()),
                    reference
                        .gamma
                        .val()
                        .grad(&g_theirs)
                        .map(|g| g.unsqueeze::<4>()),
                    "gamma",
                ),
                (
                    norm.beta.val().grad(&g_ours).map(|g| g.unsqueeze::<4>()),
                    reference
                        .beta
                        .val()
                        .grad(&g_theirs)
                        .map(|g| g.unsqueeze::<4>()),
                    "beta",
                ),
            ];
            for (a, r, name) in pairs {
                let (a, r) = (a.expect("our gradient"), r.expect("burn's gradient"));
                let err = rel_err(a, r);
                assert!(err < 1e-4, "d{name} {b}x{c}x{h}x{w}: {err}");
            }
        }
    }

    #[test]
    fn ln_is_close_to_libm() {
        use std::f32::consts::SQRT_2;
        let mut worst = 0f32;
        let mut x = 1.2e-38f32;
        while x < 3.0e38 {
            for y in [
                x,
                x * 1.000_123,
                x * SQRT_2 * 0.999_99,
                x * SQRT_2 * 1.000_01,
                x * 1.999_9,
            ] {
                let want = y.ln();
                worst = worst.max((ln_positive(y) - want).abs() / want.abs().max(1.0));
            }
            x *= 1.37;
        }
        for i in 1..20_000 {
            let y = i as f32 * 1e-4;
            let want = y.ln();
            worst = worst.max((ln_positive(y) - want).abs() / want.abs().max(1.0));
        }
        assert!(worst < 3e-7, "worst error {worst}");
        assert_eq!(ln_positive(1.0), 0.0);
        assert!(ln_positive(f32::NAN).is_nan());
    }

    #[test]
    fn exp_is_close_to_libm() {
        let mut worst = 0f32;
        for i in -8700..=8800 {
            let x = i as f32 * 0.01 + 0.003;
            let want = x.exp();
            worst = worst.max(((exp(x) - want) / want).abs());
        }
        assert!(worst < 1e-6, "worst relative error {worst}");
        assert_eq!(exp(0.0), 1.0);
        assert!(exp(-1000.0) >= 0.0 && exp(-1000.0) < 1e-37);
        assert!(exp(1000.0).is_finite());
        // A NaN stays NaN, so the train step's non-finite guard still sees it.
        assert!(exp(f32::NAN).is_nan() && sigmoid(f32::NAN).is_nan());
    }

    #[test]
    fn inference_mode_matches_burn_and_leaves_the_statistics() {
        let device = Device::flex();
        device.seed(5);
        let norm = layer(6, &device);
        let mean = norm.running_mean.value();
        for shape in [[1, 6, 3, 3], [7, 6, 2, 5]] {
            let x = Tensor::<4>::random(shape, Distribution::Normal(0.0, 3.0), &device);
            let err = rel_err(batch_norm_silu(&norm, x.clone()), silu(norm.forward(x)));
            assert!(err < 1e-5, "{shape:?}: {err}");
        }
        assert_eq!(norm.running_mean.value().to_data(), mean.to_data());
        // A frozen layer on the training device takes the running statistics too.
        let device = device.autodiff();
        let mut frozen = layer(6, &device).no_grad();
        frozen.training = frozen.training.with_value(false);
        let x = Tensor::<4>::random([4, 6, 3, 3], Distribution::Default, &device);
        let err = rel_err(batch_norm_silu(&frozen, x.clone()), silu(frozen.forward(x)));
        assert!(err < 1e-5, "frozen: {err}");
        // Trained through: the gradient reaches what feeds the frozen layer.
        let leaf = Tensor::<4>::random([4, 6, 3, 3], Distribution::Default, &device).require_grad();
        let grads = batch_norm_silu(&frozen, leaf.clone().mul_scalar(2.0))
            .sum()
            .backward();
        let want = silu(frozen.forward(leaf.clone().mul_scalar(2.0)))
            .sum()
            .backward();
        let err = rel_err(
            leaf.grad(&grads).expect("a gradient"),
            leaf.grad(&want).unwrap(),
        );
        assert!(err < 1e-5, "frozen, trained through: {err}");
    }
}
