//! SiLU, (log-)softmax over the last axis and the categorical latents' uniformly mixed
//! log-softmax as single operations on the CPU (burn-flex), with their own backward registered
//! with autodiff as a backend extension.
//!
//! burn builds these from generic tensor operations: SiLU as a sigmoid and a product, softmax
//! on the autodiff device as max, subtract, exp, sum and divide, each a single-threaded pass
//! into a fresh allocation with a scalar libm `expf` per element, and a backward of as many
//! passes again. They run on every feed-forward block (SiLU over 4 x d_model per token), every
//! attention score and every categorical latent, in training and at each imagined step.
//!
//! Here SiLU and softmax are each one pass forward and one backward (element chunks or rows in
//! parallel), with the vectorisable `exp` of [`norm_act`](super::norm_act). Rows are
//! independent and each row's sums run in a fixed order, so results do not depend on the
//! thread count. Other backends and dtypes run burn's own functions.
//!
//! The mixed log-softmax, `ln((1 - u) softmax(x) + u / n)`, was softmax and three more
//! single-threaded passes (scale, shift, log), each with its own backward; here it is the
//! softmax and one parallel pass forward, and one backward from the softmax's output.

use super::flex::{f32_data, on_flex_f32};
use super::simd::vectorised;
use super::vector::{exp, lane_sum, ln_positive, sigmoid};
use crate::alloc::uninit_f32;
use burn::backend::autodiff::NodeId;
use burn::backend::autodiff::checkpoint::base::Checkpointer;
use burn::backend::autodiff::checkpoint::strategy::CheckpointStrategy;
use burn::backend::autodiff::grads::Gradients;
use burn::backend::autodiff::ops::{Backward, Ops, OpsKind};
use burn::backend::flex::FlexTensor;
use burn::backend::tensor::FloatTensor;
use burn::backend::{Autodiff, Backend, Dispatch, Flex, TensorMetadata, backend_extension};
use burn::tensor::{Tensor, TensorData, activation};
use rayon::prelude::*;

/// SiLU, softmax over the last axis, and the latents' mixed log-softmax.
#[backend_extension(Flex, Autodiff)]
pub trait FusedActivation: Backend {
    /// `x σ(x)`.
    fn fused_silu(x: FloatTensor<Self>) -> FloatTensor<Self>;
    /// The gradient of [`fused_silu`](Self::fused_silu)'s input from that of its output.
    fn fused_silu_backward(x: FloatTensor<Self>, grad: FloatTensor<Self>) -> FloatTensor<Self>;
    /// Softmax (or, with `log`, log-softmax) over the last axis.
    fn fused_softmax(x: FloatTensor<Self>, log: bool) -> FloatTensor<Self>;
    /// The gradient of [`fused_softmax`](Self::fused_softmax)'s input from its output `y` and
    /// the gradient of that output.
    fn fused_softmax_backward(
        y: FloatTensor<Self>,
        grad: FloatTensor<Self>,
        log: bool,
    ) -> FloatTensor<Self>;
    /// `ln((1 - unimix) softmax(x) + unimix / n)` over a last axis of `n`: the log-probabilities
    /// of the categorical latents with their uniform mixing.
    fn fused_unimix_log_softmax(x: FloatTensor<Self>, unimix: f32) -> FloatTensor<Self>;
    /// `ln((1 - unimix) p + unimix / n)` of probabilities `p` (the second half of
    /// [`fused_unimix_log_softmax`](Self::fused_unimix_log_softmax)).
    fn fused_unimix_log(p: FloatTensor<Self>, unimix: f32) -> FloatTensor<Self>;
    /// The gradient of the logits under `ln((1 - unimix) softmax(x) + unimix / n)` from
    /// `p = softmax(x)` and the gradient of the output.
    fn fused_unimix_log_softmax_backward(
        p: FloatTensor<Self>,
        grad: FloatTensor<Self>,
        unimix: f32,
    ) -> FloatTensor<Self>;
}

/// Elements per parallel task of the element-wise kernels.
const CHUNK: usize = 1 << 14;

/// Rows per parallel task of the row kernels, for rows of `d` values: about [`CHUNK`] values.
fn rows_per_task(d: usize) -> usize {
    (CHUNK / d.max(1)).max(1)
}

impl FusedActivation for Flex {
    fn fused_silu(x: FloatTensor<Self>) -> FloatTensor<Self> {
        map_elements(
            &f32_data(&x),
            #[inline(always)]
            |x| x * sigmoid(x),
        )
    }

    fn fused_silu_backward(x: FloatTensor<Self>, grad: FloatTensor<Self>) -> FloatTensor<Self> {
        let (x, grad) = (f32_data(&x), f32_data(&grad));
        same_shape(&x, &grad);
        let (xs, dy): (&[f32], &[f32]) = (x.storage(), grad.storage());
        // SAFETY: the chunks below cover `dx` and write each float.
        let mut dx = unsafe { uninit_f32(xs.len()) };
        dx.par_chunks_mut(CHUNK)
            .zip(xs.par_chunks(CHUNK).zip(dy.par_chunks(CHUNK)))
            .for_each(|(dx, (x, dy))| {
                vectorised(
                    #[inline(always)]
                    || {
                        for ((dx, &x), &dy) in dx.iter_mut().zip(x).zip(dy) {
                            let s = sigmoid(x);
                            *dx = dy * s * (1.0 + x * (1.0 - s));
                        }
                    },
                )
            });
        like(dx, &x)
    }

    fn fused_softmax(x: FloatTensor<Self>, log: bool) -> FloatTensor<Self> {
        let x = f32_data(&x);
        let d = last_dim(&x);
        let xs: &[f32] = x.storage();
        // SAFETY: the chunks below cover `y` and write each float.
        let mut y = unsafe { uninit_f32(xs.len()) };
        let per = rows_per_task(d) * d;
        y.par_chunks_mut(per)
            .zip(xs.par_chunks(per))
            .for_each(|(y, x)| {
                vectorised(
                    #[inline(always)]
                    || {
                        for (y, x) in y.chunks_exact_mut(d).zip(x.chunks_exact(d)) {
                            let max = x.iter().fold(f32::NEG_INFINITY, |m, &v| m.max(v));
                            // A row of -inf (nothing to attend to) gives NaN, as burn's ops do.
                            for (y, &x) in y.iter_mut().zip(x) {
                                *y = exp(x - max);
                            }
                            let sum = lane_sum(y, |v| v);
                            if log {
                                let shift = max + sum.ln();
                                for (y, &x) in y.iter_mut().zip(x) {
                                    *y = x - shift;
                                }
                            } else {
                                let inv = 1.0 / sum;
                                y.iter_mut().for_each(|y| *y *= inv);
                            }
                        }
                    },
                )
            });
        like(y, &x)
    }

    fn fused_softmax_backward(
        y: FloatTensor<Self>,
        grad: FloatTensor<Self>,
        log: bool,
    ) -> FloatTensor<Self> {
        let (y, grad) = (f32_data(&y), f32_data(&grad));
        same_shape(&y, &grad);
        let d = last_dim(&y);
        let (ys, dy): (&[f32], &[f32]) = (y.storage(), grad.storage());
        // SAFETY: the chunks below cover `dx` and write each float.
        let mut dx = unsafe { uninit_f32(ys.len()) };
        let per = rows_per_task(d) * d;
        dx.par_chunks_mut(per)
            .zip(ys.par_chunks(per).zip(dy.par_chunks(per)))
            .for_each(|(dx, (ys, dy))| {
                vectorised(
                    #[inline(always)]
                    || {
                        let rows = dx.chunks_exact_mut(d).zip(ys.chunks_exact(d));
                        for ((dx, y), dy) in rows.zip(dy.chunks_exact(d)) {
                            if log {
                                // dx = dy - softmax · Σ dy
                                let total = lane_sum(dy, |v| v);
                                for ((dx, &y), &g) in dx.iter_mut().zip(y).zip(dy) {
                                    *dx = g - exp(y) * total;
                                }
                            } else {
                                // dx = y (dy - Σ dy y)
                                let dot: f32 = y.iter().zip(dy).map(|(&y, &g)| y * g).sum();
                                for ((dx, &y), &g) in dx.iter_mut().zip(y).zip(dy) {
                                    *dx = y * (g - dot);
                                }
                            }
                        }
                    },
                )
            });
        like(dx, &y)
    }

    fn fused_unimix_log_softmax(x: FloatTensor<Self>, unimix: f32) -> FloatTensor<Self> {
        Self::fused_unimix_log(Self::fused_softmax(x, false), unimix)
    }

    fn fused_unimix_log(p: FloatTensor<Self>, unimix: f32) -> FloatTensor<Self> {
        let p = f32_data(&p);
        let (keep, floor) = unimix_terms(&p, unimix);
        // `p keep + floor` >= floor > 0: inside `ln_positive`'s domain.
        map_elements(
            &p,
            #[inline(always)]
            move |p| ln_positive(p * keep + floor),
        )
    }

    fn fused_unimix_log_softmax_backward(
        p: FloatTensor<Self>,
        grad: FloatTensor<Self>,
        unimix: f32,
    ) -> FloatTensor<Self> {
        let (p, grad) = (f32_data(&p), f32_data(&grad));
        same_shape(&p, &grad);
        let d = last_dim(&p);
        let (keep, floor) = unimix_terms(&p, unimix);
        let (ps, dy): (&[f32], &[f32]) = (p.storage(), grad.storage());
        // SAFETY: the chunks below cover `dx` and write each float.
        let mut dx = unsafe { uninit_f32(ps.len()) };
        let per = rows_per_task(d) * d;
        dx.par_chunks_mut(per)
            .zip(ps.par_chunks(per).zip(dy.par_chunks(per)))
            .for_each(|(dx, (ps, dy))| {
                let rows = dx.chunks_exact_mut(d).zip(ps.chunks_exact(d));
                for ((dx, p), dy) in rows.zip(dy.chunks_exact(d)) {
                    // h = dL/dp = keep g / q with q = keep p + floor; then the softmax's
                    // backward: dx = p (h - Σ h p). `dx` holds h until Σ h p is known.
                    let mut dot = 0f32;
                    for ((h, &p), &g) in dx.iter_mut().zip(p).zip(dy) {
                        *h = keep * g / (p * keep + floor);
                        dot += *h * p;
                    }
                    for (dx, &p) in dx.iter_mut().zip(p) {
                        *dx = p * (*dx - dot);
                    }
                }
            });
        like(dx, &p)
    }
}

/// `f` of every element of `x`, in element chunks on the pool, each chunk's loop compiled for
/// AVX2 where the CPU has it (pass an `#[inline(always)]` closure, so that it is inlined there:
/// see [`vectorised`]). A closure that captures values takes them by value (`move`): captured by
/// reference, the latents' mixing loop stopped vectorising and ran 7x slower (4 M floats, 2.3
/// against 15.9 ms).
#[inline(always)]
fn map_elements(x: &FlexTensor, f: impl Fn(f32) -> f32 + Sync) -> FlexTensor {
    let xs: &[f32] = x.storage();
    // SAFETY: the chunks below cover `y` and write each float.
    let mut y = unsafe { uninit_f32(xs.len()) };
    y.par_chunks_mut(CHUNK)
        .zip(xs.par_chunks(CHUNK))
        .for_each(|(y, x)| {
            vectorised(
                #[inline(always)]
                || {
                    for (y, &x) in y.iter_mut().zip(x) {
                        *y = f(x);
                    }
                },
            )
        });
    like(y, x)
}

/// The mixture's `(1 - unimix, unimix / n)` for probabilities over a last axis of `n`.
fn unimix_terms(p: &FlexTensor, unimix: f32) -> (f32, f32) {
    (1.0 - unimix, unimix / last_dim(p) as f32)
}

#[derive(Debug)]
struct SiluBackward;

impl<B: Backend + FusedActivation> Backward<B, 1> for SiluBackward {
    type State = NodeId;

    fn backward(
        self,
        ops: Ops<Self::State, 1>,
        grads: &mut Gradients,
        checkpointer: &mut Checkpointer,
    ) {
        let [node_x] = ops.parents;
        let grad = grads.consume::<B>(&ops.node);
        let x = checkpointer.retrieve_node_output::<B::FloatTensorPrimitive>(ops.state);
        if let Some(node) = node_x {
            grads.register::<B>(node.id, B::fused_silu_backward(x, grad));
        }
    }
}

#[derive(Debug)]
struct SoftmaxBackward;

impl<B: Backend + FusedActivation> Backward<B, 1> for SoftmaxBackward {
    /// The output, and whether it is the log-softmax.
    type State = (B::FloatTensorPrimitive, bool);

    fn backward(self, ops: Ops<Self::State, 1>, grads: &mut Gradients, _: &mut Checkpointer) {
        let [node_x] = ops.parents;
        let grad = grads.consume::<B>(&ops.node);
        let (y, log) = ops.state;
        if let Some(node) = node_x {
            grads.register::<B>(node.id, B::fused_softmax_backward(y, grad, log));
        }
    }
}

#[derive(Debug)]
struct UnimixLogSoftmaxBackward;

impl<B: Backend + FusedActivation> Backward<B, 1> for UnimixLogSoftmaxBackward {
    /// The softmax of the input, and the mixing weight.
    type State = (B::FloatTensorPrimitive, f32);

    fn backward(self, ops: Ops<Self::State, 1>, grads: &mut Gradients, _: &mut Checkpointer) {
        let [node_x] = ops.parents;
        let grad = grads.consume::<B>(&ops.node);
        let (p, unimix) = ops.state;
        if let Some(node) = node_x {
            grads.register::<B>(
                node.id,
                B::fused_unimix_log_softmax_backward(p, grad, unimix),
            );
        }
    }
}

impl<B: Backend + FusedActivation, C: CheckpointStrategy> FusedActivation for Autodiff<B, C> {
    fn fused_silu(x: FloatTensor<Self>) -> FloatTensor<Self> {
        match SiluBackward
            .prepare::<C>([x.node()])
            .compute_bound()
            .stateful()
        {
            OpsKind::Tracked(mut prep) => {
                let xs = prep.checkpoint(&x);
                prep.finish(xs, B::fused_silu(x.into_primitive()))
            }
            OpsKind::UnTracked(prep) => prep.finish(B::fused_silu(x.into_primitive())),
        }
    }

    fn fused_silu_backward(_x: FloatTensor<Self>, _grad: FloatTensor<Self>) -> FloatTensor<Self> {
        panic!("second-order gradients of the fused SiLU are not implemented");
    }

    fn fused_softmax(x: FloatTensor<Self>, log: bool) -> FloatTensor<Self> {
        match SoftmaxBackward
            .prepare::<C>([x.node()])
            .compute_bound()
            .stateful()
        {
            OpsKind::Tracked(prep) => {
                let y = B::fused_softmax(x.into_primitive(), log);
                prep.finish((y.clone(), log), y)
            }
            OpsKind::UnTracked(prep) => prep.finish(B::fused_softmax(x.into_primitive(), log)),
        }
    }

    fn fused_softmax_backward(
        _y: FloatTensor<Self>,
        _grad: FloatTensor<Self>,
        _log: bool,
    ) -> FloatTensor<Self> {
        panic!("second-order gradients of the fused softmax are not implemented");
    }

    // One backward for the pair, from the softmax's output.
    fn fused_unimix_log_softmax(x: FloatTensor<Self>, unimix: f32) -> FloatTensor<Self> {
        match UnimixLogSoftmaxBackward
            .prepare::<C>([x.node()])
            .compute_bound()
            .stateful()
        {
            OpsKind::Tracked(prep) => {
                let p = B::fused_softmax(x.into_primitive(), false);
                let y = B::fused_unimix_log(p.clone(), unimix);
                prep.finish((p, unimix), y)
            }
            OpsKind::UnTracked(prep) => {
                prep.finish(B::fused_unimix_log_softmax(x.into_primitive(), unimix))
            }
        }
    }

    fn fused_unimix_log(_p: FloatTensor<Self>, _unimix: f32) -> FloatTensor<Self> {
        panic!("the unimix log is differentiated with its softmax: use fused_unimix_log_softmax");
    }

    fn fused_unimix_log_softmax_backward(
        _p: FloatTensor<Self>,
        _grad: FloatTensor<Self>,
        _unimix: f32,
    ) -> FloatTensor<Self> {
        panic!("second-order gradients of the fused unimix softmax are not implemented");
    }
}

/// `x σ(x)`, fused on flex (see the module doc).
///
/// # Shapes
/// - `x`, output: any
pub fn silu<const D: usize>(x: Tensor<D>) -> Tensor<D> {
    if !on_flex_f32(&x) {
        return activation::silu(x);
    }
    Tensor::from_dispatch(<Dispatch as FusedActivation>::fused_silu(x.into_dispatch()))
}

/// Softmax over the last axis, fused on flex (see the module doc).
///
/// # Shapes
/// - `x`, output: `[..., n]`
pub fn softmax<const D: usize>(x: Tensor<D>) -> Tensor<D> {
    if !on_flex_f32(&x) {
        return activation::softmax(x, D - 1);
    }
    Tensor::from_dispatch(<Dispatch as FusedActivation>::fused_softmax(
        x.into_dispatch(),
        false,
    ))
}

/// Log-softmax over the last axis, fused on flex (see the module doc).
///
/// # Shapes
/// - `x`, output: `[..., n]`
pub fn log_softmax<const D: usize>(x: Tensor<D>) -> Tensor<D> {
    if !on_flex_f32(&x) {
        return activation::log_softmax(x, D - 1);
    }
    Tensor::from_dispatch(<Dispatch as FusedActivation>::fused_softmax(
        x.into_dispatch(),
        true,
    ))
}

/// `ln((1 - unimix) softmax(x) + unimix / n)` over the last axis (of `n`), fused on flex:
/// the log-probabilities of a categorical latent with its uniform floor (see
/// [`unimix_log_probs`](crate::model::latent::unimix_log_probs)).
///
/// # Shapes
/// - `x`, output: `[..., n]`
pub fn unimix_log_softmax<const D: usize>(x: Tensor<D>, unimix: f32) -> Tensor<D> {
    if !on_flex_f32(&x) {
        let classes = x.dims()[D - 1] as f32;
        return activation::softmax(x, D - 1)
            .mul_scalar(1.0 - unimix)
            .add_scalar(unimix / classes)
            .log();
    }
    Tensor::from_dispatch(<Dispatch as FusedActivation>::fused_unimix_log_softmax(
        x.into_dispatch(),
        unimix,
    ))
}

fn like(values: Vec<f32>, t: &FlexTensor) -> FlexTensor {
    FlexTensor::from_data(TensorData::new(values, t.shape().to_vec()))
}

fn same_shape(a: &FlexTensor, b: &FlexTensor) {
    assert_eq!(
        a.shape().as_slice(),
        b.shape().as_slice(),
        "the output gradient's shape differs from the input's"
    );
}

fn last_dim(t: &FlexTensor) -> usize {
    *t.shape()
        .as_slice()
        .last()
        .expect("a softmax needs at least one axis")
}

#[cfg(test)]
mod tests {
    use super::*;
    use burn::tensor::{Device, Distribution};

    fn rel_err<const D: usize>(a: Tensor<D>, b: Tensor<D>) -> f32 {
        let scale = b.clone().abs().max().into_scalar::<f32>().max(1e-6);
        (a - b).abs().max().into_scalar::<f32>() / scale
    }

    /// Ours and burn's on the same input: forward values and the input's gradient under a
    /// weighting (so the gradient differs per element).
    fn check<const D: usize>(x: Tensor<D>, name: &str, ours: fn(Tensor<D>) -> Tensor<D>) {
        let theirs = |x: Tensor<D>| match name {
            "silu" => activation::silu(x),
            "softmax" => activation::softmax(x, D - 1),
            _ => activation::log_softmax(x, D - 1),
        };
        let x = x.require_grad();
        let w = Tensor::<D>::random(x.dims(), Distribution::Normal(0.0, 1.0), &x.device());
        let (y, want) = (ours(x.clone()), theirs(x.clone()));
        let err = rel_err(y.clone().inner(), want.clone().inner());
        // 1e-4: over a 40,000-wide row the two f32 normalisers, summed in different orders,
        // differ by about 1.4e-5 relative.
        assert!(err < 1e-4, "{name} {:?} forward: {err}", x.dims());
        let g = x
            .grad(&(y * w.clone()).sum().backward())
            .expect("our gradient");
        let g_want = x.grad(&(want * w).sum().backward()).expect("burn's");
        let err = rel_err(g, g_want);
        assert!(err < 1e-4, "{name} {:?} gradient: {err}", x.dims());
    }

    #[test]
    fn forward_and_gradients_match_burn() {
        let device = Device::flex().autodiff();
        device.seed(13);
        for shape in [
            [1, 1, 1],
            [3, 5, 7],
            [4, 33, 16],
            [2, 700, 32],
            [1, 1, 40_000],
        ] {
            let x = Tensor::<3>::random(shape, Distribution::Normal(0.5, 4.0), &device);
            check(x.clone(), "silu", silu);
            check(x.clone(), "softmax", softmax);
            check(x, "log_softmax", log_softmax);
        }
        // Masked attention scores: a large negative bias on part of each row.
        let scores = Tensor::<4>::random([2, 3, 5, 5], Distribution::Normal(0.0, 1.0), &device);
        let mask = crate::model::transformer::causal_mask_bias(5, 0, &device);
        check(scores + mask.reshape([1, 1, 5, 5]), "softmax", softmax);
    }

    #[test]
    fn the_unimix_log_softmax_matches_its_unfused_ops() {
        let device = Device::flex().autodiff();
        device.seed(19);
        for (shape, unimix) in [
            ([1, 1, 1], 0.01),
            ([3, 5, 7], 0.01),
            ([64, 32, 32], 0.01),
            ([2, 9, 16], 0.3),
        ] {
            let x =
                Tensor::<3>::random(shape, Distribution::Normal(0.0, 3.0), &device).require_grad();
            let w = Tensor::<3>::random(shape, Distribution::Normal(0.0, 1.0), &device);
            let unfused = |x: Tensor<3>| {
                activation::softmax(x, 2)
                    .mul_scalar(1.0 - unimix)
                    .add_scalar(unimix / shape[2] as f32)
                    .log()
            };
            let (y, want) = (unimix_log_softmax(x.clone(), unimix), unfused(x.clone()));
            let err = rel_err(y.clone().inner(), want.clone().inner());
            assert!(err < 1e-5, "{shape:?} forward: {err}");
            let g = x
                .grad(&(y * w.clone()).sum().backward())
                .expect("our gradient");
            let g_want = x.grad(&(want * w).sum().backward()).expect("burn's");
            let err = rel_err(g, g_want);
            assert!(err < 1e-4, "{shape:?} gradient: {err}");
            // Off the graph: the same values.
            let plain = x.clone().inner();
            let err = rel_err(unimix_log_softmax(plain.clone(), unimix), unfused(plain));
            assert!(err < 1e-5, "{shape:?} without autodiff: {err}");
        }
    }

    #[test]
    fn without_autodiff_the_results_match_burn() {
        let device = Device::flex();
        device.seed(17);
        let x = Tensor::<2>::random([129, 18], Distribution::Normal(-1.0, 3.0), &device);
        let pairs = [
            (silu(x.clone()), activation::silu(x.clone())),
            (softmax(x.clone()), activation::softmax(x.clone(), 1)),
            (
                log_softmax(x.clone()),
                activation::log_softmax(x.clone(), 1),
            ),
        ];
        for (ours, theirs) in pairs {
            let err = rel_err(ours, theirs);
            assert!(err < 1e-5, "{err}");
        }
        // NaN stays NaN (the train step's non-finite guard reads it).
        let nan = Tensor::<1>::from_floats([0.0, f32::NAN, 1.0], &device);
        let data = softmax(nan.clone())
            .into_data()
            .try_to_vec::<f32>()
            .unwrap();
        assert!(data.iter().all(|v| v.is_nan()), "{data:?}");
        assert!(silu(nan).into_data().try_to_vec::<f32>().unwrap()[1].is_nan());
    }
}
