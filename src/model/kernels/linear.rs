//! Linear layers on the CPU (burn-flex) as one gemm each, the bias written into the output
//! before the product, with their own backward registered with autodiff.
//!
//! burn 0.22's `linear` follows a matmul policy made for GPUs (`MatmulTransformPolicy` in
//! burn-std): a 3-d input whose rows per batch are a multiple of 32 (our batch length) stays a
//! batched matmul with the weight broadcast, which flex runs as one small gemm per batch element,
//! each packing the whole weight again; the input gradient goes through the same policy. Every
//! flex matmul output is also a zeroed byte vector that cubecl's `Bytes` copies to a wider
//! alignment, and the bias is added in one more pass. Here every linear is one
//! `[rows, d_in] · [d_in, d_out]` gemm into one `Vec<f32>`, prefilled with the bias where there
//! is one (the gemm accumulates onto it). Measured (`octorm bench world-model target-both-k2
//! --parts train --reps 2 --warmup 1 --device flex`, 2-core Xeon, alternated with the build
//! before, four pairs): a world-model gradient step 0.80-0.90 of before.
//!
//! The products, with `x` `[rows, d_in]` and the weight `W` `[d_in, d_out]` (burn's layout):
//! - forward: `Y = b + X · W`;
//! - input gradient: `dX = dY · Wᵀ`;
//! - weight gradient: `dW = Xᵀ · dY` (the sum over rows is the product's inner dimension);
//! - bias gradient: the column sums of `dY`, over fixed row blocks summed in a fixed order, so
//!   the result does not depend on the thread count.
//!
//! The gemm runs on the thread pool above flex's own threshold (192³ multiply-adds), as two
//! halves of the columns on two threads from 2²⁰ multiply-adds, and on the calling thread below
//! that. A forward of at most four rows (acting: one frame's K objects, one feature row) is no
//! gemm but [`few_rows_product`], which streams the weight in once. [`linear`] takes burn's own
//! module, so parameters, initialisation and checkpoints are unchanged; other backends and
//! dtypes run `Linear::forward`.

use super::conv::{Operand, SecondOrder, Strided, Threads, gemm_strided};
use super::flex::{f32_data, on_flex_f32_with};
use super::simd::vectorised;
use burn::backend::autodiff::NodeId;
use burn::backend::autodiff::checkpoint::base::Checkpointer;
use burn::backend::autodiff::checkpoint::strategy::CheckpointStrategy;
use burn::backend::autodiff::grads::Gradients;
use burn::backend::autodiff::ops::{Backward, Ops, OpsKind};
use burn::backend::flex::FlexTensor;
use burn::backend::tensor::FloatTensor;
use burn::backend::{Autodiff, Backend, Dispatch, Flex, TensorMetadata, backend_extension};
use burn::nn::Linear;
use burn::tensor::{Tensor, TensorData};
use rayon::prelude::*;

/// flex's threshold for a parallel product (multiply-adds).
const PARALLEL_OPS: usize = 192 * 192 * 192;

/// Below [`PARALLEL_OPS`], the smallest product run as two halves on the pool
/// ([`Threads::Halves`]); smaller ones stay on the calling thread.
const HALVES_OPS: usize = 1 << 20;

/// Rows per block of the bias gradient's column sums.
const SUM_ROWS: usize = 256;

/// Most input rows a forward takes through [`few_rows_product`] instead of the gemm.
const FEW_ROWS: usize = 4;

/// Weight floats per part of a [`few_rows_product`] (1 MiB).
const PART_FLOATS: usize = 1 << 18;

/// `x · W + b` as one gemm per call (see the module doc).
#[backend_extension(Flex, Autodiff)]
pub trait FusedLinear: Backend {
    /// `[rows, d_in]` with weight `[d_in, d_out]` and bias `[d_out]` to `[rows, d_out]`.
    fn fused_linear(
        x: FloatTensor<Self>,
        weight: FloatTensor<Self>,
        bias: FloatTensor<Self>,
    ) -> FloatTensor<Self>;
    /// [`fused_linear`](Self::fused_linear) without a bias.
    fn fused_linear_no_bias(x: FloatTensor<Self>, weight: FloatTensor<Self>) -> FloatTensor<Self>;
    /// `grad · weightᵀ`: the input's gradient `[rows, d_in]` from the output's `[rows, d_out]`.
    fn fused_linear_input_grad(
        weight: FloatTensor<Self>,
        grad: FloatTensor<Self>,
    ) -> FloatTensor<Self>;
    /// `xᵀ · grad`: the weight's gradient `[d_in, d_out]`.
    fn fused_linear_weight_grad(x: FloatTensor<Self>, grad: FloatTensor<Self>)
    -> FloatTensor<Self>;
    /// The column sums of `grad` `[rows, d_out]`: the bias's gradient `[d_out]`.
    fn fused_linear_bias_grad(grad: FloatTensor<Self>) -> FloatTensor<Self>;
    /// Columns `start..start + len` of `x · weight` (no bias), `[rows, len]`, reading those
    /// columns of the weight in place. Off the autodiff graph only (no backward).
    fn fused_linear_columns(
        x: FloatTensor<Self>,
        weight: FloatTensor<Self>,
        start: usize,
        len: usize,
    ) -> FloatTensor<Self>;
}

impl FusedLinear for Flex {
    fn fused_linear(
        x: FloatTensor<Self>,
        weight: FloatTensor<Self>,
        bias: FloatTensor<Self>,
    ) -> FloatTensor<Self> {
        flex_forward(&x, &weight, Some(&bias))
    }

    fn fused_linear_no_bias(x: FloatTensor<Self>, weight: FloatTensor<Self>) -> FloatTensor<Self> {
        flex_forward(&x, &weight, None)
    }

    fn fused_linear_input_grad(
        weight: FloatTensor<Self>,
        grad: FloatTensor<Self>,
    ) -> FloatTensor<Self> {
        let (w, g) = (f32_data(&weight), f32_data(&grad));
        let ([d_in, d_out], [rows, gd]) = (dims2(&w), dims2(&g));
        assert_eq!(
            d_out, gd,
            "the gradient has {gd} features, the weight {d_out} columns"
        );
        let dx = product(
            rows,
            d_in,
            d_out,
            None,
            Operand::rows(g.storage(), d_out),
            Operand::columns(w.storage(), d_out),
        );
        FlexTensor::from_data(TensorData::new(dx, [rows, d_in]))
    }

    fn fused_linear_weight_grad(
        x: FloatTensor<Self>,
        grad: FloatTensor<Self>,
    ) -> FloatTensor<Self> {
        let (x, g) = (f32_data(&x), f32_data(&grad));
        let ([rows, d_in], [gr, d_out]) = (dims2(&x), dims2(&g));
        assert_eq!(rows, gr, "the input has {rows} rows, the gradient {gr}");
        let dw = product(
            d_in,
            d_out,
            rows,
            None,
            Operand::columns(x.storage(), d_in),
            Operand::rows(g.storage(), d_out),
        );
        FlexTensor::from_data(TensorData::new(dw, [d_in, d_out]))
    }

    fn fused_linear_bias_grad(grad: FloatTensor<Self>) -> FloatTensor<Self> {
        let g = f32_data(&grad);
        let [rows, d_out] = dims2(&g);
        let db = column_sums(g.storage(), rows, d_out);
        FlexTensor::from_data(TensorData::new(db, [d_out]))
    }

    fn fused_linear_columns(
        x: FloatTensor<Self>,
        weight: FloatTensor<Self>,
        start: usize,
        len: usize,
    ) -> FloatTensor<Self> {
        let (x, w) = (f32_data(&x), f32_data(&weight));
        let ([rows, d_in], [wd, d_out]) = (dims2(&x), dims2(&w));
        assert_eq!(
            d_in, wd,
            "the input has {d_in} features, the weight {wd} rows"
        );
        assert!(
            start + len <= d_out,
            "columns {start}..{} of a weight with {d_out}",
            start + len
        );
        // The weight's rows from column `start` on, with their full stride: the block of
        // columns as a strided matrix, no copy.
        let y = product(
            rows,
            len,
            d_in,
            None,
            Operand::rows(x.storage(), d_in),
            Operand::rows(&w.storage::<f32>()[start..], d_out),
        );
        FlexTensor::from_data(TensorData::new(y, [rows, len]))
    }
}

fn flex_forward(x: &FlexTensor, weight: &FlexTensor, bias: Option<&FlexTensor>) -> FlexTensor {
    let (x, w) = (f32_data(x), f32_data(weight));
    let ([rows, d_in], [wd, d_out]) = (dims2(&x), dims2(&w));
    assert_eq!(
        d_in, wd,
        "the input has {d_in} features, the weight {wd} rows"
    );
    let bias = bias.map(f32_data);
    let bias = bias.as_ref().map(|b| b.storage::<f32>());
    if rows <= FEW_ROWS {
        let y = few_rows_product(rows, d_out, d_in, bias, x.storage(), w.storage());
        return FlexTensor::from_data(TensorData::new(y, [rows, d_out]));
    }
    let y = product(
        rows,
        d_out,
        d_in,
        bias,
        Operand::rows(x.storage(), d_in),
        Operand::rows(w.storage(), d_out),
    );
    FlexTensor::from_data(TensorData::new(y, [rows, d_out]))
}

#[derive(Debug)]
struct LinearBackward;

impl<B: Backend + FusedLinear> Backward<B, 3> for LinearBackward {
    type State = (NodeId, NodeId);

    fn backward(
        self,
        ops: Ops<Self::State, 3>,
        grads: &mut Gradients,
        checkpointer: &mut Checkpointer,
    ) {
        let [node_x, node_w, node_b] = ops.parents;
        let grad = grads.consume::<B>(&ops.node);
        if let Some(node) = node_b {
            grads.register::<B>(node.id, B::fused_linear_bias_grad(grad.clone()));
        }
        let nodes = [node_x.map(|n| n.id), node_w.map(|n| n.id)];
        input_and_weight_grads::<B>(nodes, ops.state, grad, grads, checkpointer);
    }
}

#[derive(Debug)]
struct LinearNoBiasBackward;

impl<B: Backend + FusedLinear> Backward<B, 2> for LinearNoBiasBackward {
    type State = (NodeId, NodeId);

    fn backward(
        self,
        ops: Ops<Self::State, 2>,
        grads: &mut Gradients,
        checkpointer: &mut Checkpointer,
    ) {
        let grad = grads.consume::<B>(&ops.node);
        let nodes = ops.parents.map(|p| p.map(|n| n.id));
        input_and_weight_grads::<B>(nodes, ops.state, grad, grads, checkpointer);
    }
}

/// Registers the gradients of a linear's input and weight (those tracked, `[x, weight]`) from
/// the gradient of its output and the checkpointed input and weight.
fn input_and_weight_grads<B: Backend + FusedLinear>(
    [node_x, node_w]: [Option<NodeId>; 2],
    (x_state, w_state): (NodeId, NodeId),
    grad: FloatTensor<B>,
    grads: &mut Gradients,
    checkpointer: &mut Checkpointer,
) {
    let x = checkpointer.retrieve_node_output::<B::FloatTensorPrimitive>(x_state);
    let weight = checkpointer.retrieve_node_output::<B::FloatTensorPrimitive>(w_state);
    if let Some(id) = node_x {
        grads.register::<B>(id, B::fused_linear_input_grad(weight, grad.clone()));
    }
    if let Some(id) = node_w {
        grads.register::<B>(id, B::fused_linear_weight_grad(x, grad));
    }
}

impl<B: Backend + FusedLinear, C: CheckpointStrategy> FusedLinear for Autodiff<B, C> {
    fn fused_linear(
        x: FloatTensor<Self>,
        weight: FloatTensor<Self>,
        bias: FloatTensor<Self>,
    ) -> FloatTensor<Self> {
        match LinearBackward
            .prepare::<C>([x.node(), weight.node(), bias.node()])
            .compute_bound()
            .stateful()
        {
            OpsKind::Tracked(mut prep) => {
                let (xs, ws) = (prep.checkpoint(&x), prep.checkpoint(&weight));
                let out = B::fused_linear(
                    x.into_primitive(),
                    weight.into_primitive(),
                    bias.into_primitive(),
                );
                prep.finish((xs, ws), out)
            }
            OpsKind::UnTracked(prep) => prep.finish(B::fused_linear(
                x.into_primitive(),
                weight.into_primitive(),
                bias.into_primitive(),
            )),
        }
    }

    fn fused_linear_no_bias(x: FloatTensor<Self>, weight: FloatTensor<Self>) -> FloatTensor<Self> {
        match LinearNoBiasBackward
            .prepare::<C>([x.node(), weight.node()])
            .compute_bound()
            .stateful()
        {
            OpsKind::Tracked(mut prep) => {
                let (xs, ws) = (prep.checkpoint(&x), prep.checkpoint(&weight));
                let out = B::fused_linear_no_bias(x.into_primitive(), weight.into_primitive());
                prep.finish((xs, ws), out)
            }
            OpsKind::UnTracked(prep) => prep.finish(B::fused_linear_no_bias(
                x.into_primitive(),
                weight.into_primitive(),
            )),
        }
    }

    // The gradients themselves are not differentiated again (see `SecondOrder`).
    fn fused_linear_input_grad(
        weight: FloatTensor<Self>,
        grad: FloatTensor<Self>,
    ) -> FloatTensor<Self> {
        let kind = SecondOrder
            .prepare::<C>([weight.node(), grad.node()])
            .compute_bound()
            .stateful();
        let out = B::fused_linear_input_grad(weight.into_primitive(), grad.into_primitive());
        match kind {
            OpsKind::Tracked(prep) => prep.finish((), out),
            OpsKind::UnTracked(prep) => prep.finish(out),
        }
    }

    fn fused_linear_weight_grad(
        x: FloatTensor<Self>,
        grad: FloatTensor<Self>,
    ) -> FloatTensor<Self> {
        let kind = SecondOrder
            .prepare::<C>([x.node(), grad.node()])
            .compute_bound()
            .stateful();
        let out = B::fused_linear_weight_grad(x.into_primitive(), grad.into_primitive());
        match kind {
            OpsKind::Tracked(prep) => prep.finish((), out),
            OpsKind::UnTracked(prep) => prep.finish(out),
        }
    }

    fn fused_linear_bias_grad(grad: FloatTensor<Self>) -> FloatTensor<Self> {
        let kind = SecondOrder
            .prepare::<C>([grad.node()])
            .compute_bound()
            .stateful();
        let out = B::fused_linear_bias_grad(grad.into_primitive());
        match kind {
            OpsKind::Tracked(prep) => prep.finish((), out),
            OpsKind::UnTracked(prep) => prep.finish(out),
        }
    }

    fn fused_linear_columns(
        x: FloatTensor<Self>,
        weight: FloatTensor<Self>,
        start: usize,
        len: usize,
    ) -> FloatTensor<Self> {
        let _ = (x, weight, start, len);
        // `linear_columns` takes the full product and a slice there: this kernel has no
        // backward, and wrapping its result untracked would cut the gradient silently.
        panic!("the column-block linear does not run on an autodiff device");
    }
}

/// `layer.forward(x)` as one fused gemm wherever the device and dtype allow.
///
/// # Shapes
/// - `x`: `[..., d_input]`
/// - output: `[..., d_output]`, as [`Linear::forward`]
pub fn linear<const D: usize>(layer: &Linear, x: Tensor<D>) -> Tensor<D> {
    let weight = layer.weight.val();
    let dims = x.dims();
    let rows: usize = dims[..D - 1].iter().product();
    if rows == 0 || !on_flex_f32_with(&x, &weight) {
        return layer.forward(x);
    }
    let [d_in, d_out] = weight.dims();
    assert_eq!(
        dims[D - 1],
        d_in,
        "a linear layer of {d_in} inputs got {} features",
        dims[D - 1]
    );
    let (x, weight) = (
        x.reshape([rows, d_in]).into_dispatch(),
        weight.into_dispatch(),
    );
    let y = Tensor::<2>::from_dispatch(match &layer.bias {
        Some(b) => <Dispatch as FusedLinear>::fused_linear(x, weight, b.val().into_dispatch()),
        None => <Dispatch as FusedLinear>::fused_linear_no_bias(x, weight),
    });
    let mut out = dims;
    out[D - 1] = d_out;
    y.reshape(out)
}

/// Columns `cols` of `linear(layer, x)`, for a bias-free layer: on flex off the autodiff graph
/// only those columns' products are computed (a fused projection's part wanted alone); elsewhere,
/// and for the few rows of the acting step, the whole product is sliced.
///
/// # Shapes
/// - `x`: `[..., d_input]`
/// - output: `[..., cols.len()]`
pub fn linear_columns<const D: usize>(
    layer: &Linear,
    x: Tensor<D>,
    cols: std::ops::Range<usize>,
) -> Tensor<D> {
    assert!(
        layer.bias.is_none(),
        "linear_columns takes a layer without bias"
    );
    let weight = layer.weight.val();
    let dims = x.dims();
    let rows: usize = dims[..D - 1].iter().product();
    let [d_in, d_out] = weight.dims();
    assert!(
        cols.start <= cols.end && cols.end <= d_out,
        "columns {cols:?} of a layer with {d_out} outputs"
    );
    let plain_flex = !x.device().is_autodiff() && on_flex_f32_with(&x, &weight);
    if !plain_flex || rows <= FEW_ROWS {
        let y = linear(layer, x);
        let mut ranges: [std::ops::Range<usize>; D] = std::array::from_fn(|i| 0..dims[i]);
        ranges[D - 1] = cols;
        return y.slice(ranges);
    }
    assert_eq!(
        dims[D - 1],
        d_in,
        "a linear layer of {d_in} inputs got {} features",
        dims[D - 1]
    );
    let y = Tensor::<2>::from_dispatch(<Dispatch as FusedLinear>::fused_linear_columns(
        x.reshape([rows, d_in]).into_dispatch(),
        weight.into_dispatch(),
        cols.start,
        cols.len(),
    ));
    let mut out = dims;
    out[D - 1] = cols.len();
    y.reshape(out)
}

fn dims2(t: &FlexTensor) -> [usize; 2] {
    let s = t.shape();
    assert_eq!(s.num_dims(), 2, "the linear kernels take 2-d tensors");
    [s[0], s[1]]
}

/// A vector with room for a row-major `[m, n]`, holding `m` copies of `init` (the bias) where
/// there is one and nothing otherwise.
fn with_bias_rows(init: Option<&[f32]>, m: usize, n: usize) -> Vec<f32> {
    let mut y = Vec::with_capacity(m * n);
    if let Some(row) = init {
        assert_eq!(
            row.len(),
            n,
            "the bias has {} values for {n} outputs",
            row.len()
        );
        for _ in 0..m {
            y.extend_from_slice(row);
        }
    }
    y
}

/// `init + lhs [m, k] · rhs [k, n]` into a new row-major `[m, n]`, where `init` is a row added to
/// every row of the product (the bias) or nothing.
fn product(
    m: usize,
    n: usize,
    k: usize,
    init: Option<&[f32]>,
    lhs: Operand<'_>,
    rhs: Operand<'_>,
) -> Vec<f32> {
    let len = m * n;
    let mut y = with_bias_rows(init, m, n);
    if k == 0 {
        y.resize(len, 0.0);
        return y;
    }
    let ops = m.saturating_mul(n).saturating_mul(k);
    let accumulate = init.is_some();
    let dst = if accumulate {
        Strided::new(&mut y, n, 1)
    } else {
        Strided::spare(&mut y, n, 1)
    };
    let threads = if ops >= PARALLEL_OPS {
        Threads::Pool
    } else if ops >= HALVES_OPS {
        Threads::Halves
    } else {
        Threads::Calling
    };
    gemm_strided(m, n, k, dst, accumulate, lhs, rhs, threads);
    // SAFETY: the gemm wrote all `m x n` floats of the capacity (`gemm_strided` checked that
    // they fit); with a bias they were initialised already.
    unsafe { y.set_len(len) };
    y
}

/// `init + x [m, k] · w [k, n]` (both row-major) for a handful of rows `m`, into a new
/// row-major `[m, n]`: the acting step's layers, one frame's K objects or one feature row.
///
/// With so few rows a product reads each weight once and does little else with it, so its
/// speed is the speed the weights stream in at, mostly from memory: the acting step's weights
/// (about 47 MB at the paper's sizes) do not stay in cache from one step to the next. gemm packs
/// the weight into panels first and runs such a product on one thread (below [`PARALLEL_OPS`]).
/// Here the weight's rows are cut into parts of [`PART_FLOATS`], each part runs on the pool and
/// reads its rows once, front to back, four at a time, adding them scaled into its own `[m, n]`
/// partial sum, and the partial sums are added in order. The parts depend on the shape only, so
/// the result does not depend on the thread count. Measured in the acting step
/// (`octorm bench train-step paper-both-k2 --policy-only`, 2-core Xeon @ 2.6 GHz, each product
/// timed): the visual encoder's `1 x 4096 -> 1024` 0.96 ms against 1.28 ms, the actor's first
/// layer 0.37 against 0.43 ms; the products of two rows gained little. A scratch benchmark
/// of the same shapes from cache: 23-31 GB/s against gemm's 9 at one row.
fn few_rows_product(
    m: usize,
    n: usize,
    k: usize,
    init: Option<&[f32]>,
    x: &[f32],
    w: &[f32],
) -> Vec<f32> {
    assert!(
        x.len() >= m * k && w.len() >= k * n,
        "a product past its operands"
    );
    let mut y = with_bias_rows(init, m, n);
    y.resize(m * n, 0.0);
    if m == 0 || n == 0 || k == 0 {
        return y;
    }
    let part_rows = (PART_FLOATS / n).next_multiple_of(4).max(4);
    let part = |start: usize| {
        let end = (start + part_rows).min(k);
        vectorised(
            #[inline(always)]
            || {
                let mut acc = vec![0f32; m * n];
                let mut i = start;
                while i + 4 <= end {
                    let rows = &w[i * n..(i + 4) * n];
                    let (w0, rest) = rows.split_at(n);
                    let (w1, rest) = rest.split_at(n);
                    let (w2, w3) = rest.split_at(n);
                    for (r, out) in acc.chunks_exact_mut(n).enumerate() {
                        let a = &x[r * k + i..r * k + i + 4];
                        let (a0, a1, a2, a3) = (a[0], a[1], a[2], a[3]);
                        for ((((o, v0), v1), v2), v3) in
                            out.iter_mut().zip(w0).zip(w1).zip(w2).zip(w3)
                        {
                            *o = *o + a0 * v0 + a1 * v1 + a2 * v2 + a3 * v3;
                        }
                    }
                    i += 4;
                }
                for i in i..end {
                    let row = &w[i * n..(i + 1) * n];
                    for (r, out) in acc.chunks_exact_mut(n).enumerate() {
                        let a = x[r * k + i];
                        for (o, v) in out.iter_mut().zip(row) {
                            *o += a * v;
                        }
                    }
                }
                acc
            },
        )
    };
    let starts: Vec<usize> = (0..k).step_by(part_rows).collect();
    let partials: Vec<Vec<f32>> = if starts.len() == 1 {
        vec![part(0)]
    } else {
        starts.par_iter().map(|&s| part(s)).collect()
    };
    for p in &partials {
        vectorised(
            #[inline(always)]
            || {
                for (o, v) in y.iter_mut().zip(p) {
                    *o += v;
                }
            },
        );
    }
    y
}

/// Column sums of a row-major `[rows, cols]`: per block of [`SUM_ROWS`] rows on the pool, then
/// the blocks' sums in order.
fn column_sums(g: &[f32], rows: usize, cols: usize) -> Vec<f32> {
    let block_sums = |block: &[f32]| {
        vectorised(
            #[inline(always)]
            || {
                let mut acc = vec![0f32; cols];
                for row in block.chunks_exact(cols) {
                    for (a, v) in acc.iter_mut().zip(row) {
                        *a += v;
                    }
                }
                acc
            },
        )
    };
    if cols == 0 || rows == 0 {
        return vec![0.0; cols];
    }
    let partial: Vec<Vec<f32>> = g[..rows * cols]
        .par_chunks(SUM_ROWS * cols)
        .map(block_sums)
        .collect();
    let mut out = vec![0f32; cols];
    for p in &partial {
        for (o, v) in out.iter_mut().zip(p) {
            *o += v;
        }
    }
    out
}

#[cfg(test)]
mod tests {
    use super::*;
    use burn::module::Param;
    use burn::nn::LinearConfig;
    use burn::tensor::{Device, Distribution};

    fn max_rel(a: &Tensor<2>, b: &Tensor<2>) -> f32 {
        let (a, b) = (
            a.to_data().try_to_vec::<f32>().unwrap(),
            b.to_data().try_to_vec::<f32>().unwrap(),
        );
        assert_eq!(a.len(), b.len());
        let scale = b.iter().fold(1e-6f32, |m, v| m.max(v.abs()));
        a.iter()
            .zip(&b)
            .fold(0f32, |m, (x, y)| m.max((x - y).abs()))
            / scale
    }

    fn flat<const D: usize>(t: Tensor<D>) -> Tensor<2> {
        let n = t.dims().iter().product::<usize>();
        t.reshape([1, n])
    }

    /// Forward and every gradient against burn's own `Linear`, on shapes below and above the
    /// parallel threshold, with and without bias, 2-d and 3-d inputs.
    #[test]
    fn forward_and_gradients_match_burns_linear() {
        let device = Device::flex().autodiff();
        for (lead, d_in, d_out, bias) in [
            (vec![1usize], 3usize, 5usize, true),
            (vec![7, 5], 17, 9, true),
            (vec![300], 200, 192, false),
            (vec![4, 130], 257, 190, true),
            (vec![2, 3], 1, 1, false),
            // The few-rows product: more than one part, rows not a multiple of four.
            (vec![2], 1030, 300, true),
            (vec![1, 8], 2049, 257, false),
            // Every product of this one in two halves on the pool.
            (vec![24], 256, 200, true),
        ] {
            let layer = LinearConfig::new(d_in, d_out).with_bias(bias).init(&device);
            // Non-zero bias (burn may initialise it to zero-like values).
            let layer = Linear {
                bias: layer.bias.map(|b| {
                    Param::from_tensor(b.val().random_like(Distribution::Normal(0.0, 1.0)))
                }),
                ..layer
            };
            let mut shape = lead.clone();
            shape.push(d_in);
            let x_data = Tensor::<2>::random(
                [lead.iter().product::<usize>(), d_in],
                Distribution::Normal(0.0, 1.0),
                &device,
            );
            // Otherwise both sides below would be burn's.
            assert!(on_flex_f32_with(&x_data, &layer.weight.val()));
            let run = |fused: bool| {
                let x = x_data.clone().detach().require_grad();
                let y = if lead.len() == 1 {
                    let y = if fused {
                        linear(&layer, x.clone())
                    } else {
                        layer.forward(x.clone())
                    };
                    flat(y)
                } else {
                    let x3 = x.clone().reshape([lead[0], lead[1], d_in]);
                    let y = if fused {
                        linear(&layer, x3)
                    } else {
                        layer.forward(x3)
                    };
                    flat(y)
                };
                // A loss whose gradient differs per element.
                let weights = Tensor::<2>::ones_like(&y).cumsum(1) * 0.01;
                let grads = (y.clone() * weights).sum().backward();
                let dx = x.grad(&grads).unwrap();
                let dw = layer.weight.grad(&grads).unwrap();
                let db = layer.bias.as_ref().map(|b| b.grad(&grads).unwrap());
                (y, dx, dw, db)
            };
            let (y1, dx1, dw1, db1) = run(true);
            let (y0, dx0, dw0, db0) = run(false);
            let what = format!("{lead:?} x {d_in} -> {d_out}, bias {bias}");
            assert!(max_rel(&y1, &y0) < 1e-5, "forward {what}");
            assert!(max_rel(&dx1, &dx0) < 1e-5, "input gradient {what}");
            assert!(max_rel(&dw1, &dw0) < 1e-5, "weight gradient {what}");
            if let (Some(a), Some(b)) = (db1, db0) {
                assert!(max_rel(&flat(a), &flat(b)) < 1e-5, "bias gradient {what}");
            }
        }
    }

    /// Without autodiff (acting, imagination) the same values as burn's forward.
    #[test]
    fn inference_matches_burns_linear() {
        let device = Device::flex();
        let layer = LinearConfig::new(64, 48).init(&device);
        let x = Tensor::<3>::random([3, 11, 64], Distribution::Normal(0.0, 1.0), &device);
        assert!(on_flex_f32_with(&x, &layer.weight.val()));
        let (ours, theirs) = (linear(&layer, x.clone()), layer.forward(x));
        assert_eq!(ours.dims(), [3, 11, 48]);
        assert!(max_rel(&flat(ours), &flat(theirs)) < 1e-5);
    }

    /// A block of columns computed alone equals that block of the whole product, on flex
    /// (gemm rows and the few rows of acting) and on the autodiff device (the sliced product).
    #[test]
    fn column_blocks_match_the_whole_product() {
        for device in [Device::flex(), Device::flex().autodiff()] {
            let layer = LinearConfig::new(24, 48).with_bias(false).init(&device);
            for lead in [[37, 1], [3, 1], [5, 7]] {
                let x = Tensor::<3>::random(
                    [lead[0], lead[1], 24],
                    Distribution::Normal(0.0, 1.0),
                    &device,
                );
                let whole = linear(&layer, x.clone());
                for cols in [0..16, 32..48, 5..29] {
                    let part = linear_columns(&layer, x.clone(), cols.clone());
                    let expected = whole.clone().slice([0..lead[0], 0..lead[1], cols.clone()]);
                    assert_eq!(part.dims(), expected.dims());
                    let e = max_rel(&flat(part), &flat(expected));
                    assert!(e < 1e-6, "{lead:?} {cols:?} on {device:?}: {e}");
                }
            }
        }
    }

    /// The few-rows product's parts are summed in one order whatever the thread count, and the
    /// AVX2 path gives the baseline's bits.
    #[test]
    fn few_rows_product_does_not_depend_on_the_pool_or_the_vector_width() {
        let (m, k, n) = (3, 4 * (PART_FLOATS / 96) + 5, 96);
        let value = |i: usize| ((i * 7919) % 1000) as f32 * 1e-3 - 0.5;
        let x: Vec<f32> = (0..m * k).map(value).collect();
        let w: Vec<f32> = (0..k * n).map(|i| value(i + 11)).collect();
        let b: Vec<f32> = (0..n).map(|i| value(i + 3)).collect();
        let pooled = few_rows_product(m, n, k, Some(&b), &x, &w);
        let single = rayon::ThreadPoolBuilder::new()
            .num_threads(1)
            .build()
            .unwrap()
            .install(|| few_rows_product(m, n, k, Some(&b), &x, &w));
        assert_eq!(pooled, single);
        let baseline = crate::model::kernels::simd::baseline_only(|| {
            few_rows_product(m, n, k, Some(&b), &x, &w)
        });
        assert_eq!(pooled, baseline);
        for r in 0..m {
            for c in 0..n {
                let exact = b[c] as f64
                    + (0..k)
                        .map(|i| x[r * k + i] as f64 * w[i * n + c] as f64)
                        .sum::<f64>();
                let got = pooled[r * n + c] as f64;
                assert!(
                    (got - exact).abs() < 1e-3,
                    "[{r}, {c}]: {got} against {exact}"
                );
            }
        }
    }

    /// The bias gradient's blocks are summed in one order whatever the thread count.
    #[test]
    fn column_sums_do_not_depend_on_the_pool() {
        let (rows, cols) = (3 * SUM_ROWS + 17, 13);
        let g: Vec<f32> = (0..rows * cols)
            .map(|i| ((i * 7919) % 1000) as f32 * 1e-3 - 0.5)
            .collect();
        let pooled = column_sums(&g, rows, cols);
        let single = rayon::ThreadPoolBuilder::new()
            .num_threads(1)
            .build()
            .unwrap()
            .install(|| column_sums(&g, rows, cols));
        assert_eq!(pooled, single);
        let exact: Vec<f64> = (0..cols)
            .map(|c| (0..rows).map(|r| g[r * cols + c] as f64).sum())
            .collect();
        for (p, e) in pooled.iter().zip(&exact) {
            assert!((*p as f64 - e).abs() < 1e-3, "{p} against {e}");
        }
    }
}
