//! The attention of one new step over a key/value cache as one parallel pass on the CPU
//! (burn-flex), for incremental decoding off the autodiff device (imagination, acting).
//!
//! Through burn's ops an imagined step's temporal block was: the new step's queries split into
//! heads (a strided copy on one thread), `q · kᵀ` and `weights · v` as batched matmuls, which
//! flex runs as one tiny product per sequence and head on one thread (512 x 4 of them for 512
//! trajectories), the softmax, and the context's head merge (one more copy). At 512 streams of
//! width 256 with 12 cached steps that attention core took about 1.4 ms of a 7-8 ms block.
//!
//! Here each sequence's heads are one task: the scores are dot products of the query, read in
//! place from the fused q/k/v product's output, with the cached keys, then the softmax as
//! `model::kernels::activation`'s (max, `exp`, sum, one reciprocal), then the weighted sum of the cached
//! values, written straight into the `[sequences, d_model]` context. Rows are independent and
//! each row's sums run in a fixed order, so results do not depend on the thread count; they
//! match burn's ops up to the products' rounding (a test checks < 1e-5). Other backends, and the
//! autodiff device (whose attention weights take dropout), run burn's ops.

use super::flex::{f32_data, on_flex_f32_with};
use super::simd::vectorised;
use super::vector::{exp, lane_dot, lane_sum};
use crate::alloc::uninit_f32;
use burn::backend::autodiff::checkpoint::strategy::CheckpointStrategy;
use burn::backend::flex::FlexTensor;
use burn::backend::tensor::FloatTensor;
use burn::backend::{Autodiff, Backend, Dispatch, Flex, TensorMetadata, backend_extension};
use burn::tensor::{DType, Tensor, TensorData};
use rayon::prelude::*;

/// One query per sequence attending over the first `len` cached positions.
#[backend_extension(Flex, Autodiff)]
pub trait FusedDecodeAttention: Backend {
    /// `qkv` `[sequences, 3 d]` (queries in its first `d` columns, `d = heads * head_dim`),
    /// `keys` and `values` `[sequences, heads, capacity, head_dim]`, the first `len` positions
    /// held: the context `[sequences, d]`, heads side by side.
    fn fused_decode_attention(
        qkv: FloatTensor<Self>,
        keys: FloatTensor<Self>,
        values: FloatTensor<Self>,
        len: usize,
    ) -> FloatTensor<Self>;
}

/// Sequences per parallel task.
const ROWS_PER_TASK: usize = 16;

impl FusedDecodeAttention for Flex {
    fn fused_decode_attention(
        qkv: FloatTensor<Self>,
        keys: FloatTensor<Self>,
        values: FloatTensor<Self>,
        len: usize,
    ) -> FloatTensor<Self> {
        let (qkv, keys, values) = (f32_data(&qkv), f32_data(&keys), f32_data(&values));
        let kshape = keys.shape().to_vec();
        assert_eq!(
            kshape.len(),
            4,
            "keys must be [sequences, heads, capacity, head_dim]"
        );
        let [s, h, cap, dk] = [kshape[0], kshape[1], kshape[2], kshape[3]];
        assert_eq!(
            values.shape().as_slice(),
            kshape.as_slice(),
            "keys and values differ in shape"
        );
        let d = h * dk;
        assert_eq!(
            qkv.shape().as_slice(),
            [s, 3 * d].as_slice(),
            "the projection must be [sequences, 3 d] for these keys"
        );
        assert!(
            0 < len && len <= cap,
            "{len} positions asked of a cache of {cap}"
        );
        let (q, k, v): (&[f32], &[f32], &[f32]) = (qkv.storage(), keys.storage(), values.storage());
        let scale = (dk as f32).sqrt();
        let block = cap * dk;
        // SAFETY: every task writes all `d` context values of each of its rows.
        let mut out = unsafe { uninit_f32(s * d) };
        out.par_chunks_mut(ROWS_PER_TASK * d)
            .enumerate()
            .for_each(|(task, out)| {
                vectorised(
                    #[inline(always)]
                    || {
                        let mut weights = vec![0f32; len];
                        for (i, out) in out.chunks_exact_mut(d).enumerate() {
                            let row = task * ROWS_PER_TASK + i;
                            let query = &q[row * 3 * d..row * 3 * d + d];
                            for head in 0..h {
                                let qh = &query[head * dk..(head + 1) * dk];
                                let at = (row * h + head) * block;
                                let (kh, vh) = (&k[at..at + len * dk], &v[at..at + len * dk]);
                                for (w, key) in weights.iter_mut().zip(kh.chunks_exact(dk)) {
                                    *w = lane_dot(qh, key, |a, b| a * b) / scale;
                                }
                                let max = weights.iter().fold(f32::NEG_INFINITY, |m, &x| m.max(x));
                                for w in weights.iter_mut() {
                                    *w = exp(*w - max);
                                }
                                let inv = 1.0 / lane_sum(&weights, |x| x);
                                let ctx = &mut out[head * dk..(head + 1) * dk];
                                ctx.fill(0.0);
                                for (&w, value) in weights.iter().zip(vh.chunks_exact(dk)) {
                                    let w = w * inv;
                                    for (c, &x) in ctx.iter_mut().zip(value) {
                                        *c += w * x;
                                    }
                                }
                            }
                        }
                    },
                )
            });
        FlexTensor::from_data(TensorData::new(out, [s, d]))
    }
}

impl<B: Backend + FusedDecodeAttention, C: CheckpointStrategy> FusedDecodeAttention
    for Autodiff<B, C>
{
    fn fused_decode_attention(
        qkv: FloatTensor<Self>,
        keys: FloatTensor<Self>,
        values: FloatTensor<Self>,
        len: usize,
    ) -> FloatTensor<Self> {
        let _ = (qkv, keys, values, len);
        // `decode_attention` declines the autodiff device: this kernel has no backward and no
        // dropout on the weights, so wrapping its result would change training silently.
        panic!("the fused decode attention does not run on an autodiff device");
    }
}

/// The context of one new position per sequence over the first `len` positions of the cached
/// `keys`/`values`, heads side by side, where the fused kernel runs (flex, f32, off the
/// autodiff device); `None` elsewhere, for the caller to take burn's ops.
///
/// # Shapes
/// - `qkv`: `[sequences, 1, 3 d]`, the fused projection of the new positions (queries first)
/// - `keys`, `values`: `[sequences, heads, capacity, d / heads]`
/// - output: `[sequences, 1, d]`
pub fn decode_attention(
    qkv: &Tensor<3>,
    keys: &Tensor<4>,
    values: &Tensor<4>,
    len: usize,
) -> Option<Tensor<3>> {
    let runs = !qkv.device().is_autodiff()
        && on_flex_f32_with(keys, qkv)
        && on_flex_f32_with(values, qkv)
        && qkv.dtype() == DType::F32;
    if !runs {
        return None;
    }
    let [s, l, three_d] = qkv.dims();
    assert_eq!(l, 1, "decode attention takes one new position per sequence");
    let context =
        Tensor::<2>::from_dispatch(<Dispatch as FusedDecodeAttention>::fused_decode_attention(
            qkv.clone().reshape([s, three_d]).into_dispatch(),
            keys.clone().into_dispatch(),
            values.clone().into_dispatch(),
            len,
        ));
    Some(context.reshape([s, 1, three_d / 3]))
}
