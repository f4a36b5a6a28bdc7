//! Layer norm, alone or followed by SiLU, as one operation on the CPU (burn-flex), with its own
//! backward registered with autodiff as a backend extension.
//!
//! burn-flex has a fused layer-norm forward, but autodiff does not: on the training device a
//! layer norm runs as burn's generic decomposition (mean, subtract, square, mean, add, square
//! root, divide, scale, shift), each op a single-threaded pass into a fresh allocation, and its
//! backward is as many again; the SiLU after it adds a sigmoid and a product. Every MLP unit in
//! the model (`Linear -> LayerNorm -> SiLU`: the actor and critic, the object VAE, the stems
//! and heads) and every transformer block pays that on each update.
//!
//! Here the forward is one pass per row (rows in parallel), the backward two, with the SiLU
//! folded into both. Each row's sums run in a fixed order, and the parameter gradients add a
//! fixed split of the rows in order, so results do not depend on the thread count.
//!
//! [`layer_norm`] and [`layer_norm_silu`] take burn's own [`LayerNorm`] (parameters and
//! checkpoints are unchanged) and compute what its forward computes: the biased variance, `ε`
//! inside the square root. burn keeps the module's `ε` private, so the caller passes the one
//! it built the module with. Other backends and dtypes, and modules without a bias, run burn's
//! own ops.

use super::autodiff::{NormState, norm_backward, norm_with_stats};
use super::flex::with_vector_pair;
use super::flex::{f32_data, on_flex_f32_with};
use super::simd::vectorised;
use super::vector::{MIN_TASK_VALUES, lane_dot, lane_sum, sigmoid};
use crate::alloc::uninit_f32;
use burn::backend::autodiff::checkpoint::base::Checkpointer;
use burn::backend::autodiff::checkpoint::strategy::CheckpointStrategy;
use burn::backend::autodiff::grads::Gradients;
use burn::backend::autodiff::ops::{Backward, Ops};
use burn::backend::flex::FlexTensor;
use burn::backend::tensor::FloatTensor;
use burn::backend::{Autodiff, Backend, Dispatch, Flex, TensorMetadata, backend_extension};
use burn::nn::LayerNorm;
use burn::tensor::Tensor;
use burn::tensor::activation::silu;
use rayon::prelude::*;

/// `layer_norm(x)` over the last axis, optionally followed by SiLU.
#[backend_extension(Flex, Autodiff)]
pub trait FusedLayerNorm: Backend {
    /// The output, and each row's mean and `1 / sqrt(var + ε)` (`[rows]`, for the backward).
    fn fused_layer_norm(
        x: FloatTensor<Self>,
        gamma: FloatTensor<Self>,
        beta: FloatTensor<Self>,
        epsilon: f64,
        silu: bool,
    ) -> (FloatTensor<Self>, FloatTensor<Self>, FloatTensor<Self>);
    /// The gradients of [`fused_layer_norm`](Self::fused_layer_norm)'s input, `gamma` and
    /// `beta` from the gradient of its output and the row statistics it returned.
    fn fused_layer_norm_backward(
        x: FloatTensor<Self>,
        gamma: FloatTensor<Self>,
        beta: FloatTensor<Self>,
        mean: FloatTensor<Self>,
        rstd: FloatTensor<Self>,
        silu: bool,
        grad: FloatTensor<Self>,
    ) -> (FloatTensor<Self>, FloatTensor<Self>, FloatTensor<Self>);
}

/// Most row blocks per call: the parameter gradients sum one partial per block.
const MAX_BLOCKS: usize = 16;

/// Rows per block for `rows` rows of `d` values (at least 1, and at least
/// [`MIN_TASK_VALUES`] values: the acting step's and the heads' inputs of tens of rows had
/// been split into 16 blocks of a row or two): a function of the shape alone, so the split,
/// and with it the summation order, does not depend on the thread count.
fn block_rows(rows: usize, d: usize) -> usize {
    rows.div_ceil(MAX_BLOCKS)
        .max(MIN_TASK_VALUES.div_ceil(d.max(1)))
        .max(1)
}

impl FusedLayerNorm for Flex {
    fn fused_layer_norm(
        x: FloatTensor<Self>,
        gamma: FloatTensor<Self>,
        beta: FloatTensor<Self>,
        epsilon: f64,
        silu: bool,
    ) -> (FloatTensor<Self>, FloatTensor<Self>, FloatTensor<Self>) {
        let x = f32_data(&x);
        let d = last_dim(&x);
        let [gamma, beta] = [&gamma, &beta].map(|t| row_values(t, d));
        let xs: &[f32] = x.storage();
        let rows = xs.len() / d.max(1);
        // SAFETY: the blocks below cover `y`, and each row's values are written.
        let mut y = unsafe { uninit_f32(xs.len()) };
        let mut stats = vec![(0f32, 0f32); rows];
        let per = block_rows(rows, d);
        y.par_chunks_mut(per * d)
            .zip(xs.par_chunks(per * d))
            .zip(stats.par_chunks_mut(per))
            .for_each(|((y, xs), stats)| {
                vectorised(
                    #[inline(always)]
                    || {
                        for ((y, x), stat) in
                            y.chunks_exact_mut(d).zip(xs.chunks_exact(d)).zip(stats)
                        {
                            let mean = lane_sum(x, |v| v) / d as f32;
                            let var = lane_sum(x, |v| (v - mean) * (v - mean)) / d as f32;
                            let rstd = (1.0 / (var as f64 + epsilon).sqrt()) as f32;
                            *stat = (mean, rstd);
                            for (((y, &x), &g), &b) in y.iter_mut().zip(x).zip(&gamma).zip(&beta) {
                                let z = (x - mean) * rstd * g + b;
                                *y = if silu { z * sigmoid(z) } else { z };
                            }
                        }
                    },
                )
            });
        let (mean, rstd): (Vec<f32>, Vec<f32>) = stats.into_iter().unzip();
        with_vector_pair(y, &x, mean, rstd)
    }

    fn fused_layer_norm_backward(
        x: FloatTensor<Self>,
        gamma: FloatTensor<Self>,
        beta: FloatTensor<Self>,
        mean: FloatTensor<Self>,
        rstd: FloatTensor<Self>,
        silu: bool,
        grad: FloatTensor<Self>,
    ) -> (FloatTensor<Self>, FloatTensor<Self>, FloatTensor<Self>) {
        let (x, grad) = (f32_data(&x), f32_data(&grad));
        assert_eq!(
            grad.shape().as_slice(),
            x.shape().as_slice(),
            "the output gradient's shape differs from the input's"
        );
        let d = last_dim(&x);
        let [gamma, beta] = [&gamma, &beta].map(|t| row_values(t, d));
        let (xs, dy): (&[f32], &[f32]) = (x.storage(), grad.storage());
        let rows = xs.len() / d.max(1);
        let [mean, rstd] = [&mean, &rstd].map(|t| row_values(t, rows));
        // SAFETY: the blocks below cover `dx`; pass 1 writes each row before pass 2 reads it.
        let mut dx = unsafe { uninit_f32(xs.len()) };
        let per = block_rows(rows, d);
        // Per block: (dgamma, dbeta) over its rows.
        let partial: Vec<(Vec<f32>, Vec<f32>)> = dx
            .par_chunks_mut(per * d)
            .zip(xs.par_chunks(per * d))
            .zip(dy.par_chunks(per * d))
            .zip(mean.par_chunks(per).zip(rstd.par_chunks(per)))
            .map(|(((dx, xs), dy), (mean, rstd))| {
                vectorised(
                    #[inline(always)]
                    || {
                        let (mut dgamma, mut dbeta) = (vec![0f32; d], vec![0f32; d]);
                        let rows = dx.chunks_exact_mut(d).zip(xs.chunks_exact(d));
                        for (((dx, x), dy), (&m, &r)) in
                            rows.zip(dy.chunks_exact(d)).zip(mean.iter().zip(rstd))
                        {
                            // Pass 1: the gradient at the norm's output, dz, gives the parameter
                            // gradients; g = γ dz goes into dx.
                            let columns = dx.iter_mut().zip(x).zip(dy).zip(&gamma).zip(&beta);
                            let params = dgamma.iter_mut().zip(dbeta.iter_mut());
                            for (((((dx, &x), &dy), &g), &b), (dg, db)) in columns.zip(params) {
                                let xhat = (x - m) * r;
                                let dz = if silu {
                                    let z = xhat * g + b;
                                    let s = sigmoid(z);
                                    dy * s * (1.0 + z * (1.0 - s))
                                } else {
                                    dy
                                };
                                *db += dz;
                                *dg += dz * xhat;
                                *dx = dz * g;
                            }
                            // Pass 2: dx = rstd (g - mean(g) - x̂ mean(g x̂)).
                            let mean_g = lane_sum(dx, |v| v) / d as f32;
                            let mean_gx = lane_dot(dx, x, |g, x| g * (x - m) * r) / d as f32;
                            for (dx, &x) in dx.iter_mut().zip(x) {
                                *dx = r * (*dx - mean_g - (x - m) * r * mean_gx);
                            }
                        }
                        (dgamma, dbeta)
                    },
                )
            })
            .collect();
        let (mut dgamma, mut dbeta) = (vec![0f32; d], vec![0f32; d]);
        for (g, b) in partial {
            dgamma.iter_mut().zip(g).for_each(|(a, v)| *a += v);
            dbeta.iter_mut().zip(b).for_each(|(a, v)| *a += v);
        }
        with_vector_pair(dx, &x, dgamma, dbeta)
    }
}

#[derive(Debug)]
struct LayerNormBackward;

impl<B: Backend + FusedLayerNorm> Backward<B, 3> for LayerNormBackward {
    /// Input, gamma and beta as checkpoints; the row statistics as the forward computed them;
    /// whether SiLU follows.
    type State = NormState<B, bool>;

    fn backward(
        self,
        ops: Ops<Self::State, 3>,
        grads: &mut Gradients,
        checkpointer: &mut Checkpointer,
    ) {
        norm_backward::<B, _>(ops, grads, checkpointer, B::fused_layer_norm_backward);
    }
}

impl<B: Backend + FusedLayerNorm, C: CheckpointStrategy> FusedLayerNorm for Autodiff<B, C> {
    fn fused_layer_norm(
        x: FloatTensor<Self>,
        gamma: FloatTensor<Self>,
        beta: FloatTensor<Self>,
        epsilon: f64,
        silu: bool,
    ) -> (FloatTensor<Self>, FloatTensor<Self>, FloatTensor<Self>) {
        norm_with_stats::<B, C, _, _>(
            LayerNormBackward,
            [x, gamma, beta],
            silu,
            |x, gamma, beta| B::fused_layer_norm(x, gamma, beta, epsilon, silu),
        )
    }

    fn fused_layer_norm_backward(
        _x: FloatTensor<Self>,
        _gamma: FloatTensor<Self>,
        _beta: FloatTensor<Self>,
        _mean: FloatTensor<Self>,
        _rstd: FloatTensor<Self>,
        _silu: bool,
        _grad: FloatTensor<Self>,
    ) -> (FloatTensor<Self>, FloatTensor<Self>, FloatTensor<Self>) {
        panic!("second-order gradients of the fused layer norm are not implemented");
    }
}

fn fused<const D: usize>(norm: &LayerNorm, epsilon: f64, x: Tensor<D>, act: bool) -> Tensor<D> {
    let beta = norm.beta.as_ref().expect("checked by the caller").val();
    let (y, _, _) = <Dispatch as FusedLayerNorm>::fused_layer_norm(
        x.into_dispatch(),
        norm.gamma.val().into_dispatch(),
        beta.into_dispatch(),
        epsilon,
        act,
    );
    Tensor::from_dispatch(y)
}

fn fusable<const D: usize>(norm: &LayerNorm, x: &Tensor<D>) -> bool {
    on_flex_f32_with(x, &norm.gamma.val())
        && norm.beta.is_some()
        && x.dims()[D - 1] == norm.gamma.dims()[0]
}

/// `norm.forward(x)` for a `norm` built with `epsilon`, fused on flex (see the module doc).
///
/// # Shapes
/// - `x`: `[..., d_model]`
/// - output: the same
pub fn layer_norm<const D: usize>(norm: &LayerNorm, epsilon: f64, x: Tensor<D>) -> Tensor<D> {
    if fusable(norm, &x) {
        fused(norm, epsilon, x, false)
    } else {
        norm.forward(x)
    }
}

/// `silu(norm.forward(x))` for a `norm` built with `epsilon`, fused on flex (see the module
/// doc).
///
/// # Shapes
/// - `x`: `[..., d_model]`
/// - output: the same
pub fn layer_norm_silu<const D: usize>(norm: &LayerNorm, epsilon: f64, x: Tensor<D>) -> Tensor<D> {
    if fusable(norm, &x) {
        fused(norm, epsilon, x, true)
    } else {
        silu(norm.forward(x))
    }
}

fn last_dim(t: &FlexTensor) -> usize {
    *t.shape()
        .as_slice()
        .last()
        .expect("a layer norm needs at least one axis")
}

/// A `[n]` tensor's values, checked to hold `n`.
fn row_values(t: &FlexTensor, n: usize) -> Vec<f32> {
    let v = f32_data(t).storage::<f32>().to_vec();
    assert_eq!(
        v.len(),
        n,
        "a per-feature or per-row vector has {} values, not {n}",
        v.len()
    );
    v
}

#[cfg(test)]
mod tests {
    use super::*;
    use burn::nn::LayerNormConfig;
    use burn::tensor::{Device, Distribution};

    fn rel_err<const D: usize>(a: Tensor<D>, b: Tensor<D>) -> f32 {
        let scale = b.clone().abs().max().into_scalar::<f32>().max(1e-6);
        (a - b).abs().max().into_scalar::<f32>() / scale
    }

    /// A norm with non-trivial parameters (gradients tracked on an autodiff device).
    fn norm(d: usize, epsilon: f64, device: &Device) -> LayerNorm {
        let mut norm = LayerNormConfig::new(d).with_epsilon(epsilon).init(device);
        let p = |lo: f64| {
            let t = Tensor::<1>::random([d], Distribution::Uniform(lo, lo + 1.0), device);
            if device.is_autodiff() {
                t.require_grad()
            } else {
                t
            }
        };
        norm.gamma = norm.gamma.map(|_| p(0.5));
        norm.beta = norm.beta.map(|b| b.map(|_| p(-1.0)));
        norm
    }

    fn burn_ops<const D: usize>(norm: &LayerNorm, x: Tensor<D>, act: bool) -> Tensor<D> {
        let y = norm.forward(x);
        if act { silu(y) } else { y }
    }

    fn ours<const D: usize>(norm: &LayerNorm, eps: f64, x: Tensor<D>, act: bool) -> Tensor<D> {
        if act {
            layer_norm_silu(norm, eps, x)
        } else {
            layer_norm(norm, eps, x)
        }
    }

    /// Forward and the gradients of input, gamma and beta against burn's ops, with and
    /// without the SiLU: odd and even widths, one row and many (more rows than blocks, and a
    /// count that does not divide into them), inputs far from zero mean, both epsilons.
    #[test]
    fn forward_and_every_gradient_match_burn() {
        let device = Device::flex().autodiff();
        device.seed(7);
        let shapes: [[usize; 3]; 5] = [[1, 1, 8], [3, 5, 7], [2, 33, 64], [1, 2, 1], [4, 17, 256]];
        for ([a, b, d], eps) in shapes.into_iter().zip([1e-5, 1e-6, 1e-5, 1e-6, 1e-5]) {
            for act in [false, true] {
                let norm = norm(d, eps, &device);
                let x = Tensor::<3>::random([a, b, d], Distribution::Normal(3.0, 2.0), &device)
                    .require_grad();
                let weights = Tensor::<3>::random([a, b, d], Distribution::Default, &device);
                let y = ours(&norm, eps, x.clone(), act);
                let want = burn_ops(&norm, x.clone(), act);
                let case = format!("{a}x{b}x{d} eps {eps} silu {act}");
                let err = rel_err(y.clone().inner(), want.clone().inner());
                assert!(err < 1e-5, "forward {case}: {err}");
                let g = (y * weights.clone()).sum().backward();
                let g_want = (want * weights).sum().backward();
                let beta = norm.beta.as_ref().unwrap().val();
                let pairs = [
                    (x.grad(&g), x.grad(&g_want), "x"),
                    (
                        norm.gamma.val().grad(&g).map(|t| t.unsqueeze::<3>()),
                        norm.gamma.val().grad(&g_want).map(|t| t.unsqueeze::<3>()),
                        "gamma",
                    ),
                    (
                        beta.grad(&g).map(|t| t.unsqueeze::<3>()),
                        beta.grad(&g_want).map(|t| t.unsqueeze::<3>()),
                        "beta",
                    ),
                ];
                for (got, want, name) in pairs {
                    let err = rel_err(got.expect("our gradient"), want.expect("burn's"));
                    assert!(err < 1e-4, "d{name} {case}: {err}");
                }
            }
        }
    }

    #[test]
    fn without_autodiff_and_without_a_bias_the_results_match_burn() {
        let device = Device::flex();
        device.seed(9);
        for act in [false, true] {
            let n = norm(48, 1e-5, &device);
            let x = Tensor::<2>::random([37, 48], Distribution::Normal(-2.0, 5.0), &device);
            let err = rel_err(ours(&n, 1e-5, x.clone(), act), burn_ops(&n, x, act));
            assert!(err < 1e-5, "inference, silu {act}: {err}");
        }
        // No beta: burn's own ops (the kernels take one).
        let n = LayerNormConfig::new(8).with_bias(false).init(&device);
        let x = Tensor::<2>::random([3, 8], Distribution::Default, &device);
        let got = layer_norm_silu(&n, 1e-5, x.clone());
        assert_eq!(got.into_data(), silu(n.forward(x)).into_data());
    }

    /// The same call gives bit-identical results with one thread and with several (the
    /// resumed-run equality tests rely on it).
    #[test]
    fn results_do_not_depend_on_the_thread_count() {
        let device = Device::flex().autodiff();
        device.seed(11);
        let n = norm(96, 1e-5, &device);
        let x =
            Tensor::<2>::random([301, 96], Distribution::Normal(0.5, 1.5), &device).require_grad();
        let run = || {
            let y = layer_norm_silu(&n, 1e-5, x.clone());
            let g = y.clone().sum().backward();
            let gamma = n.gamma.val().grad(&g).unwrap();
            (
                y.inner().into_data(),
                x.grad(&g).unwrap().into_data(),
                gamma.into_data(),
            )
        };
        let many = run();
        let one = rayon::ThreadPoolBuilder::new()
            .num_threads(1)
            .build()
            .unwrap()
            .install(run);
        assert_eq!(many, one);
    }
}
