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
//! and checkpoints are unchanged) and follows its forward: training statistics with the biased
//! variance where the device is autodiff and the layer trains, the running statistics
//! otherwise, and the same momentum update, except that the running variance takes the
//! unbiased variance as torch does (see [`batch_norm_silu`]). Other backends and dtypes train
//! through burn's `batch_norm_train` with the same update; inference elsewhere, and inference
//! statistics on an autodiff device (a frozen layer), run burn's `silu(norm.forward(x))`.

use super::autodiff::{NormState, norm_backward, norm_with_stats};
use super::flex::{channel_values, f32_data, on_flex_f32_with, with_vector_pair};
use super::simd::vectorised;
use super::vector::{MIN_TASK_VALUES, SUM_BLOCK, lane_dot, lane_sum, sigmoid};
use crate::alloc::uninit_f32;
use burn::backend::autodiff::checkpoint::base::Checkpointer;
use burn::backend::autodiff::checkpoint::strategy::CheckpointStrategy;
use burn::backend::autodiff::grads::Gradients;
use burn::backend::autodiff::ops::{Backward, Ops};
use burn::backend::flex::FlexTensor;
use burn::backend::tensor::FloatTensor;
use burn::backend::{Autodiff, Backend, Dispatch, Flex, TensorMetadata, backend_extension};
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
    /// Input, gamma and beta as checkpoints; the batch statistics as the forward computed
    /// them; epsilon.
    type State = NormState<B, f64>;

    fn backward(
        self,
        ops: Ops<Self::State, 3>,
        grads: &mut Gradients,
        checkpointer: &mut Checkpointer,
    ) {
        norm_backward::<B, _>(ops, grads, checkpointer, B::batch_norm_silu_train_backward);
    }
}

impl<B: Backend + FusedBatchNormSilu, C: CheckpointStrategy> FusedBatchNormSilu for Autodiff<B, C> {
    fn batch_norm_silu_train(
        x: FloatTensor<Self>,
        gamma: FloatTensor<Self>,
        beta: FloatTensor<Self>,
        epsilon: f64,
    ) -> (FloatTensor<Self>, FloatTensor<Self>, FloatTensor<Self>) {
        norm_with_stats::<B, C, _, _>(
            BatchNormSiluBackward,
            [x, gamma, beta],
            epsilon,
            |x, gamma, beta| B::batch_norm_silu_train(x, gamma, beta, epsilon),
        )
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
/// In training the running variance moves towards the batch's unbiased variance (`n / (n - 1)`
/// times the biased one that normalises, `n` values per channel), as torch's `BatchNorm2d` and
/// so the reference do; burn's `BatchNorm` takes the biased one, a difference the parity test
/// (`tests/parity.rs`) found in the statistics imagination and acting normalise with.
///
/// # Shapes
/// - `x`: `[batch, channels, height, width]`
/// - output: the same
pub fn batch_norm_silu(norm: &BatchNorm, x: Tensor<4>) -> Tensor<4> {
    let device = x.device();
    let [b, channels, h, w] = x.dims();
    let fused = on_flex_f32_with(&x, &norm.gamma.val()) && channels == norm.gamma.dims()[0];
    let train = device.is_autodiff() && norm.training.is_enabled();
    if train {
        let (y, mean, variance) = if fused {
            let (y, mean, variance) = <Dispatch as FusedBatchNormSilu>::batch_norm_silu_train(
                x.into_dispatch(),
                norm.gamma.val().into_dispatch(),
                norm.beta.val().into_dispatch(),
                norm.epsilon,
            );
            (
                Tensor::<4>::from_dispatch(y),
                Tensor::<1>::from_dispatch(mean),
                Tensor::<1>::from_dispatch(variance),
            )
        } else {
            let r = burn::tensor::module::batch_norm_train(
                x,
                norm.gamma.val(),
                norm.beta.val(),
                norm.epsilon,
            );
            (silu(r.output), r.mean, r.variance)
        };
        let n = b * h * w;
        let unbiased = if n > 1 {
            variance.mul_scalar(n as f64 / (n - 1) as f64)
        } else {
            variance
        };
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
        update(&norm.running_var, unbiased);
        return y;
    }
    if !fused || device.is_autodiff() {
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
    /// planes, batch 1 and a larger batch, and planes of one pixel. burn's running variance
    /// moves towards the biased variance, ours (torch's) the unbiased one.
    #[test]
    fn training_mode_matches_burn() {
        let device = Device::flex().autodiff();
        device.seed(3);
        for [b, c, h, w] in [[1, 3, 5, 7], [6, 8, 4, 4], [33, 4, 1, 1], [2, 16, 9, 8]] {
            let norm = layer(c, &device);
            // A clone shares the running statistics: burn's copy gets its own.
            let mut reference = norm.clone();
            reference.running_mean =
                burn::module::RunningState::new(norm.running_mean.value_sync());
            reference.running_var = burn::module::RunningState::new(norm.running_var.value_sync());
            let var0 = norm.running_var.value_sync();
            let x = Tensor::<4>::random([b, c, h, w], Distribution::Normal(0.7, 2.0), &device)
                .require_grad();
            // A weighting so the gradient is not the same everywhere.
            let weights = Tensor::<4>::random([b, c, h, w], Distribution::Default, &device);
            let ours = batch_norm_silu(&norm, x.clone());
            let theirs = silu(reference.forward(x.clone()));
            let err = rel_err(ours.clone().inner(), theirs.clone().inner());
            assert!(err < 1e-5, "forward {b}x{c}x{h}x{w}: {err}");
            let (m, n) = (norm.momentum, b * h * w);
            let kept = var0.mul_scalar(1.0 - m);
            let burn_var = reference.running_var.value_sync();
            let correction = if n > 1 {
                n as f64 / (n - 1) as f64
            } else {
                1.0
            };
            let unbiased = kept.clone() + (burn_var - kept).mul_scalar(correction);
            for (a, r) in [
                (
                    norm.running_mean.value_sync(),
                    reference.running_mean.value_sync(),
                ),
                (norm.running_var.value_sync(), unbiased),
            ] {
                let err = rel_err(a, r);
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
