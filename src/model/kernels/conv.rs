//! Strided convolutions with their own backward pass on the CPU (burn-flex), registered with
//! autodiff as a backend extension.
//!
//! burn-flex computes a convolution's forward pass with im2col and gemm but has no backward of
//! its own: burn's generic fallback takes the weight gradient as a convolution whose kernel is
//! the whole output gradient (batch and channels swapped), and the input gradient as a
//! transposed convolution. At the visual VAE's shapes that made a world-model step several
//! times slower than PyTorch on the CPU.
//!
//! Here the forward pass and the two gradients are each one gemm per chunk of frames, with the
//! same `im2col` layout for all three (`[c_in * k * k, pixels]`, one row per kernel tap):
//!
//! - forward: `Y [c_out, pixels] = W [c_out, c_in k k] · im2col(X)`;
//! - weight gradient: `dW [c_out, c_in k k] += dY [c_out, pixels] · im2col(X)ᵀ`;
//! - input gradient: `cols = Wᵀ [c_in k k, c_out] · dY [c_out, pixels]`, then `col2im` adds
//!   each tap back onto the input pixel it read.
//!
//! A transposed convolution is the same three operations with the roles exchanged: its forward
//! pass is the input gradient above, its input gradient is the convolution forward, and its
//! weight gradient is the weight gradient above with input and output swapped. Both of those
//! build the columns of its output gradient, so its backward builds them once per chunk for the
//! two products (`forward_and_weight_grad`). Where a chunk is one frame (the 64 x 64 layers),
//! `[c_out, pixels]` is already that frame's layout, and the products read and write the
//! tensors in place of a gather or scatter copy.
//!
//! [`conv2d`] and [`conv_transpose2d`] take burn's own modules, so parameters, initialisation
//! and checkpoints are unchanged; other backends, other dtypes and shapes outside these
//! kernels (dilation, groups, asymmetric padding, output padding) run burn's own forward.
//!
//! Why chunks of frames: flex's forward runs one product per frame, which at the VAE's late
//! layers (4 x 4 and 8 x 8 outputs) is 16 or 64 columns against a weight packed anew each
//! time. Measured (`cargo bench --bench conv -- 512 2`, 512 frames, forward + backward of the
//! eight VAE layers, 2-core EPYC): 1.9 s here against burn's 4.1 s, 1.3x to 4.8x per layer.
//!
//! Why phase-split rows: at stride 2 each kernel tap reads every second input column, a gather
//! that did not vectorise (im2col was a tenth of a world-model update's samples in `perf`).
//! Splitting each input row once into its even and odd columns makes every tap's read a
//! contiguous run (`split_phases`); col2im adds into the split rows and interleaves them back.
//!
//! Why a gather path for narrow outputs: at the 8 x 8 and 4 x 4 layers those runs are 4 to 8
//! values, and the copy calls cost more than the data. There each plane is zero-padded once
//! and every tap gathers through an offset table (`im2col_small`, `col2im_small`; the same
//! sums in the same order, tested bit for bit). One chunk of the 128 -> 256 layer, one thread
//! (64 frames): im2col 4.2 -> 1.7 ms, col2im 3.0 -> 2.2 ms; 64 -> 128: 1.1 -> 0.6 ms and
//! 0.85 -> 0.76 ms. At 16 values a run the general path is as fast, so it stays there.

use super::flex::{channel_values, f32_data, on_flex_f32_with};
use super::norm_act::{affine, batch_norm_silu};
use super::simd::vectorised;
use super::vector::sigmoid;
use crate::alloc::uninit_f32;
use burn::backend::autodiff::NodeId;
use burn::backend::autodiff::checkpoint::base::Checkpointer;
use burn::backend::autodiff::checkpoint::strategy::CheckpointStrategy;
use burn::backend::autodiff::grads::Gradients;
use burn::backend::autodiff::ops::{Backward, Ops, OpsKind};
use burn::backend::flex::FlexTensor;
use burn::backend::tensor::FloatTensor;
use burn::backend::{Autodiff, Backend, Dispatch, Flex, TensorMetadata, backend_extension};
use burn::nn::conv::{Conv2d, ConvTranspose2d};
use burn::nn::{BatchNorm, PaddingConfig2d};
use burn::tensor::{Tensor, TensorData};
use rayon::prelude::*;

/// Convolutions whose gradients are gemms (see the module doc). Square kernels and strides,
/// symmetric padding, no dilation or groups, no bias (added outside, where autodiff has it).
#[backend_extension(Flex, Autodiff)]
pub trait GemmConv: Backend {
    /// `[b, c_in, h, w]` with weight `[c_out, c_in, k, k]` to `[b, c_out, h_out, w_out]`.
    fn gemm_conv2d(
        x: FloatTensor<Self>,
        weight: FloatTensor<Self>,
        stride: usize,
        padding: usize,
    ) -> FloatTensor<Self>;
    /// `[b, c_in, h, w]` with weight `[c_in, c_out, k, k]` to `[b, c_out, h_out, w_out]`.
    fn gemm_conv_transpose2d(
        x: FloatTensor<Self>,
        weight: FloatTensor<Self>,
        stride: usize,
        padding: usize,
    ) -> FloatTensor<Self>;
    /// [`gemm_conv2d`](Self::gemm_conv2d) followed by a batch norm with the given statistics
    /// (`gamma`, `beta`, `mean`, `variance`: `[c_out]`) and SiLU, applied in the pass that lays
    /// the product out (the norm folded into an affine per channel). Inference only (no
    /// backward).
    #[allow(clippy::too_many_arguments)]
    fn gemm_conv2d_norm_silu(
        x: FloatTensor<Self>,
        weight: FloatTensor<Self>,
        gamma: FloatTensor<Self>,
        beta: FloatTensor<Self>,
        mean: FloatTensor<Self>,
        variance: FloatTensor<Self>,
        epsilon: f64,
        stride: usize,
        padding: usize,
    ) -> FloatTensor<Self>;
    /// The gradient of a convolution's input `[b, c_in, height, width]` from the gradient of
    /// its output `grad` `[b, c_out, h_out, w_out]` and its weight `[c_out, c_in, k, k]`.
    fn gemm_conv_input_grad(
        weight: FloatTensor<Self>,
        grad: FloatTensor<Self>,
        height: usize,
        width: usize,
        stride: usize,
        padding: usize,
    ) -> FloatTensor<Self>;
    /// The gradient of a convolution's weight `[c_out, c_in, kernel, kernel]` from its input
    /// `x` `[b, c_in, h, w]` and the gradient of its output `grad` `[b, c_out, h_out, w_out]`.
    fn gemm_conv_weight_grad(
        x: FloatTensor<Self>,
        grad: FloatTensor<Self>,
        kernel: usize,
        stride: usize,
        padding: usize,
    ) -> FloatTensor<Self>;
    /// Both gradients of [`gemm_conv_transpose2d`](Self::gemm_conv_transpose2d) from its input
    /// `x` `[b, c_in, h, w]`, `weight` `[c_in, c_out, k, k]` and the gradient of its output
    /// `grad` `[b, c_out, h_out, w_out]`: `(dx, dweight)`, as `gemm_conv2d(grad, weight)` and
    /// `gemm_conv_weight_grad(grad, x)` give them, with one im2col of `grad` for the two.
    fn gemm_conv_transpose2d_grads(
        x: FloatTensor<Self>,
        weight: FloatTensor<Self>,
        grad: FloatTensor<Self>,
        stride: usize,
        padding: usize,
    ) -> (FloatTensor<Self>, FloatTensor<Self>);
}

impl GemmConv for Flex {
    fn gemm_conv2d(
        x: FloatTensor<Self>,
        weight: FloatTensor<Self>,
        stride: usize,
        padding: usize,
    ) -> FloatTensor<Self> {
        forward(&x, &weight, stride, padding, None)
    }

    fn gemm_conv2d_norm_silu(
        x: FloatTensor<Self>,
        weight: FloatTensor<Self>,
        gamma: FloatTensor<Self>,
        beta: FloatTensor<Self>,
        mean: FloatTensor<Self>,
        variance: FloatTensor<Self>,
        epsilon: f64,
        stride: usize,
        padding: usize,
    ) -> FloatTensor<Self> {
        let [gamma, beta, mean, variance] = [&gamma, &beta, &mean, &variance].map(channel_values);
        let (scale, shift) = (0..gamma.len())
            .map(|o| {
                let (scale, shift, _) = affine(gamma[o], beta[o], mean[o], variance[o], epsilon);
                (scale, shift)
            })
            .unzip();
        forward(&x, &weight, stride, padding, Some(&Affine { scale, shift }))
    }

    fn gemm_conv_transpose2d(
        x: FloatTensor<Self>,
        weight: FloatTensor<Self>,
        stride: usize,
        padding: usize,
    ) -> FloatTensor<Self> {
        let [_, _, h, w] = dims4(&x);
        let k = weight.shape()[2];
        let out_h = (h - 1) * stride + k - 2 * padding;
        let out_w = (w - 1) * stride + k - 2 * padding;
        input_grad(&weight, &x, out_h, out_w, stride, padding)
    }

    fn gemm_conv_input_grad(
        weight: FloatTensor<Self>,
        grad: FloatTensor<Self>,
        height: usize,
        width: usize,
        stride: usize,
        padding: usize,
    ) -> FloatTensor<Self> {
        input_grad(&weight, &grad, height, width, stride, padding)
    }

    fn gemm_conv_weight_grad(
        x: FloatTensor<Self>,
        grad: FloatTensor<Self>,
        kernel: usize,
        stride: usize,
        padding: usize,
    ) -> FloatTensor<Self> {
        weight_grad(&x, &grad, kernel, stride, padding)
    }

    fn gemm_conv_transpose2d_grads(
        x: FloatTensor<Self>,
        weight: FloatTensor<Self>,
        grad: FloatTensor<Self>,
        stride: usize,
        padding: usize,
    ) -> (FloatTensor<Self>, FloatTensor<Self>) {
        forward_and_weight_grad(&grad, &weight, &x, stride, padding)
    }
}

#[derive(Debug)]
struct ConvBackward;

impl<B: Backend + GemmConv> Backward<B, 2> for ConvBackward {
    type State = (NodeId, NodeId, usize, usize);

    fn backward(
        self,
        ops: Ops<Self::State, 2>,
        grads: &mut Gradients,
        checkpointer: &mut Checkpointer,
    ) {
        let [node_x, node_w] = ops.parents;
        let grad = grads.consume::<B>(&ops.node);
        let (x_state, w_state, stride, padding) = ops.state;
        let x = checkpointer.retrieve_node_output::<B::FloatTensorPrimitive>(x_state);
        let weight = checkpointer.retrieve_node_output::<B::FloatTensorPrimitive>(w_state);
        if let Some(node) = node_x {
            let shape = x.shape();
            let g = B::gemm_conv_input_grad(
                weight.clone(),
                grad.clone(),
                shape[2],
                shape[3],
                stride,
                padding,
            );
            grads.register::<B>(node.id, g);
        }
        if let Some(node) = node_w {
            let k = weight.shape()[2];
            grads.register::<B>(
                node.id,
                B::gemm_conv_weight_grad(x, grad, k, stride, padding),
            );
        }
    }
}

#[derive(Debug)]
struct ConvTransposeBackward;

impl<B: Backend + GemmConv> Backward<B, 2> for ConvTransposeBackward {
    type State = (NodeId, NodeId, usize, usize);

    fn backward(
        self,
        ops: Ops<Self::State, 2>,
        grads: &mut Gradients,
        checkpointer: &mut Checkpointer,
    ) {
        let [node_x, node_w] = ops.parents;
        let grad = grads.consume::<B>(&ops.node);
        let (x_state, w_state, stride, padding) = ops.state;
        let x = checkpointer.retrieve_node_output::<B::FloatTensorPrimitive>(x_state);
        let weight = checkpointer.retrieve_node_output::<B::FloatTensorPrimitive>(w_state);
        if let (Some(nx), Some(nw)) = (&node_x, &node_w) {
            let (dx, dw) = B::gemm_conv_transpose2d_grads(x, weight, grad, stride, padding);
            grads.register::<B>(nx.id, dx);
            grads.register::<B>(nw.id, dw);
            return;
        }
        if let Some(node) = node_x {
            // The transposed convolution's input gradient is the convolution of its output
            // gradient with the same weight.
            grads.register::<B>(
                node.id,
                B::gemm_conv2d(grad.clone(), weight.clone(), stride, padding),
            );
        }
        if let Some(node) = node_w {
            let k = weight.shape()[2];
            // Input and output exchange roles: the taps read the output gradient.
            grads.register::<B>(
                node.id,
                B::gemm_conv_weight_grad(grad, x, k, stride, padding),
            );
        }
    }
}

impl<B: Backend + GemmConv, C: CheckpointStrategy> GemmConv for Autodiff<B, C> {
    fn gemm_conv2d(
        x: FloatTensor<Self>,
        weight: FloatTensor<Self>,
        stride: usize,
        padding: usize,
    ) -> FloatTensor<Self> {
        match ConvBackward
            .prepare::<C>([x.node(), weight.node()])
            .compute_bound()
            .stateful()
        {
            OpsKind::Tracked(mut prep) => {
                let xs = prep.checkpoint(&x);
                let ws = prep.checkpoint(&weight);
                let out =
                    B::gemm_conv2d(x.into_primitive(), weight.into_primitive(), stride, padding);
                prep.finish((xs, ws, stride, padding), out)
            }
            OpsKind::UnTracked(prep) => prep.finish(B::gemm_conv2d(
                x.into_primitive(),
                weight.into_primitive(),
                stride,
                padding,
            )),
        }
    }

    fn gemm_conv2d_norm_silu(
        x: FloatTensor<Self>,
        weight: FloatTensor<Self>,
        gamma: FloatTensor<Self>,
        beta: FloatTensor<Self>,
        mean: FloatTensor<Self>,
        variance: FloatTensor<Self>,
        epsilon: f64,
        stride: usize,
        padding: usize,
    ) -> FloatTensor<Self> {
        let _ = (
            x, weight, gamma, beta, mean, variance, epsilon, stride, padding,
        );
        // `conv2d_batch_norm_silu` takes the unfused ops there: this kernel has no backward,
        // and wrapping its result untracked would cut the gradient silently.
        panic!("the fused inference convolution does not run on an autodiff device");
    }

    fn gemm_conv_transpose2d(
        x: FloatTensor<Self>,
        weight: FloatTensor<Self>,
        stride: usize,
        padding: usize,
    ) -> FloatTensor<Self> {
        match ConvTransposeBackward
            .prepare::<C>([x.node(), weight.node()])
            .compute_bound()
            .stateful()
        {
            OpsKind::Tracked(mut prep) => {
                let xs = prep.checkpoint(&x);
                let ws = prep.checkpoint(&weight);
                let out = B::gemm_conv_transpose2d(
                    x.into_primitive(),
                    weight.into_primitive(),
                    stride,
                    padding,
                );
                prep.finish((xs, ws, stride, padding), out)
            }
            OpsKind::UnTracked(prep) => prep.finish(B::gemm_conv_transpose2d(
                x.into_primitive(),
                weight.into_primitive(),
                stride,
                padding,
            )),
        }
    }

    // The gradients themselves are not differentiated again (see `SecondOrder`).
    fn gemm_conv_input_grad(
        weight: FloatTensor<Self>,
        grad: FloatTensor<Self>,
        height: usize,
        width: usize,
        stride: usize,
        padding: usize,
    ) -> FloatTensor<Self> {
        let kind = SecondOrder
            .prepare::<C>([weight.node(), grad.node()])
            .compute_bound()
            .stateful();
        let out = B::gemm_conv_input_grad(
            weight.into_primitive(),
            grad.into_primitive(),
            height,
            width,
            stride,
            padding,
        );
        match kind {
            OpsKind::Tracked(prep) => prep.finish((), out),
            OpsKind::UnTracked(prep) => prep.finish(out),
        }
    }

    fn gemm_conv_weight_grad(
        x: FloatTensor<Self>,
        grad: FloatTensor<Self>,
        kernel: usize,
        stride: usize,
        padding: usize,
    ) -> FloatTensor<Self> {
        let kind = SecondOrder
            .prepare::<C>([x.node(), grad.node()])
            .compute_bound()
            .stateful();
        let out = B::gemm_conv_weight_grad(
            x.into_primitive(),
            grad.into_primitive(),
            kernel,
            stride,
            padding,
        );
        match kind {
            OpsKind::Tracked(prep) => prep.finish((), out),
            OpsKind::UnTracked(prep) => prep.finish(out),
        }
    }

    fn gemm_conv_transpose2d_grads(
        x: FloatTensor<Self>,
        weight: FloatTensor<Self>,
        grad: FloatTensor<Self>,
        stride: usize,
        padding: usize,
    ) -> (FloatTensor<Self>, FloatTensor<Self>) {
        let _ = (x, weight, grad, stride, padding);
        // Called by `ConvTransposeBackward` on the inner backend only; on this one it would be
        // a second-order gradient.
        panic!("second-order gradients of octorm's gemm kernels are not implemented");
    }
}

/// The backward of the gradient kernels themselves (here and in `model::kernels::linear`): octorm never
/// takes second-order gradients, so reaching it is a bug to report rather than a silently wrong
/// zero.
#[derive(Debug)]
pub(crate) struct SecondOrder;

impl<B: Backend, const N: usize> Backward<B, N> for SecondOrder {
    type State = ();

    fn backward(self, _: Ops<Self::State, N>, _: &mut Gradients, _: &mut Checkpointer) {
        panic!("second-order gradients of octorm's gemm kernels are not implemented");
    }
}

/// `conv.forward(x)` with the gemm backward wherever the module, device and dtype allow.
///
/// # Shapes
/// - `x`: `[batch, channels_in, height, width]`
/// - output: `[batch, channels_out, out_height, out_width]`, as [`Conv2d::forward`]
pub fn conv2d(conv: &Conv2d, x: Tensor<4>) -> Tensor<4> {
    let Some(padding) = supported_conv(conv, &x) else {
        return conv.forward(x);
    };
    let y = Tensor::<4>::from_dispatch(<Dispatch as GemmConv>::gemm_conv2d(
        x.into_dispatch(),
        conv.weight.val().into_dispatch(),
        conv.stride[0],
        padding,
    ));
    with_bias(y, conv.bias.as_ref())
}

/// `batch_norm_silu(norm, conv2d(conv, x))` (see [`batch_norm_silu`]), with the batch norm and
/// SiLU applied as the convolution lays its output out where the norm uses its running
/// statistics ([`fused_padding`]). There the norm is an affine per channel, and folding it
/// into the convolution's last pass saves a pass over the output (the visual encoder in
/// imagination). The same bits as the unfused pair.
///
/// # Shapes
/// - `x`: `[batch, channels_in, height, width]`
/// - output: `[batch, channels_out, out_height, out_width]`
pub fn conv2d_batch_norm_silu(conv: &Conv2d, norm: &BatchNorm, x: Tensor<4>) -> Tensor<4> {
    let Some(padding) = fused_padding(conv, norm, &x) else {
        return batch_norm_silu(norm, conv2d(conv, x));
    };
    let stats = |s: &burn::module::RunningState<Tensor<1>>| s.value().to_device(&x.device());
    let (mean, variance) = (stats(&norm.running_mean), stats(&norm.running_var));
    Tensor::<4>::from_dispatch(<Dispatch as GemmConv>::gemm_conv2d_norm_silu(
        x.into_dispatch(),
        conv.weight.val().into_dispatch(),
        norm.gamma.val().into_dispatch(),
        norm.beta.val().into_dispatch(),
        mean.into_dispatch(),
        variance.into_dispatch(),
        norm.epsilon,
        conv.stride[0],
        padding,
    ))
}

/// The convolution's padding where [`conv2d_batch_norm_silu`] folds the norm into it, `None`
/// where it takes the unfused pair. It folds off autodiff (the norm uses its running
/// statistics), on flex, for a convolution the kernels take and that has no bias, and for at
/// least [`MIN_CHUNKS`] frames. With fewer frames the convolution makes fewer chunks than there are
/// threads, so the affine would run on fewer cores than the separate norm pass may take, for
/// activations too small for the saved pass to matter. That keeps the acting step (one frame)
/// on the path its 5 ms target was measured on: fused, six alternated pairs of its cached
/// step at `cpu-visual` gave 3.7-4.9 ms against 3.3-4.0 ms, not clearly apart.
fn fused_padding(conv: &Conv2d, norm: &BatchNorm, x: &Tensor<4>) -> Option<usize> {
    let fuses = !x.device().is_autodiff()
        && conv.bias.is_none()
        && norm.gamma.dims()[0] == conv.weight.dims()[0]
        && x.dims()[0] >= MIN_CHUNKS
        && on_flex_f32_with(x, &norm.gamma.val());
    supported_conv(conv, x).filter(|_| fuses)
}

/// `deconv.forward(x)` computed by the gemm kernels wherever the module, device and dtype
/// allow.
///
/// # Shapes
/// - `x`: `[batch, channels_in, height, width]`
/// - output: `[batch, channels_out, out_height, out_width]`, as [`ConvTranspose2d::forward`]
pub fn conv_transpose2d(deconv: &ConvTranspose2d, x: Tensor<4>) -> Tensor<4> {
    let Some(padding) = supported_deconv(deconv, &x) else {
        return deconv.forward(x);
    };
    let y = Tensor::<4>::from_dispatch(<Dispatch as GemmConv>::gemm_conv_transpose2d(
        x.into_dispatch(),
        deconv.weight.val().into_dispatch(),
        deconv.stride[0],
        padding,
    ));
    with_bias(y, deconv.bias.as_ref())
}

/// `y` plus a per-channel bias, where the layer has one (autodiff takes its gradient).
fn with_bias(y: Tensor<4>, bias: Option<&burn::module::Param<Tensor<1>>>) -> Tensor<4> {
    match bias {
        Some(b) => y + b.val().reshape([1, b.dims()[0], 1, 1]),
        None => y,
    }
}

fn square_plain(
    stride: [usize; 2],
    kernel: [usize; 2],
    dilation: [usize; 2],
    groups: usize,
) -> bool {
    stride[0] == stride[1]
        && stride[0] >= 1
        && kernel[0] == kernel[1]
        && dilation == [1, 1]
        && groups == 1
}

fn supported_conv(conv: &Conv2d, x: &Tensor<4>) -> Option<usize> {
    let padding = match conv.padding {
        PaddingConfig2d::Explicit(top, left, bottom, right)
            if top == left && top == bottom && top == right =>
        {
            top
        }
        PaddingConfig2d::Valid => 0,
        _ => return None,
    };
    let [_, _, h, w] = x.dims();
    let fits = h + 2 * padding >= conv.kernel_size[0] && w + 2 * padding >= conv.kernel_size[1];
    (fits
        && on_flex_f32_with(x, &conv.weight.val())
        && square_plain(conv.stride, conv.kernel_size, conv.dilation, conv.groups))
    .then_some(padding)
}

fn supported_deconv(deconv: &ConvTranspose2d, x: &Tensor<4>) -> Option<usize> {
    let [_, _, h, _] = x.dims();
    let p = deconv.padding[0];
    let square = square_plain(
        deconv.stride,
        deconv.kernel_size,
        deconv.dilation,
        deconv.groups,
    );
    let fits = h >= 1 && (h - 1) * deconv.stride[0] + deconv.kernel_size[0] > 2 * p;
    let plain = deconv.padding[1] == p && deconv.padding_out == [0, 0];
    (square && fits && plain && on_flex_f32_with(x, &deconv.weight.val())).then_some(p)
}

fn dims4(t: &FlexTensor) -> [usize; 4] {
    let s = t.shape();
    assert_eq!(s.num_dims(), 4, "a convolution takes 4-d tensors");
    [s[0], s[1], s[2], s[3]]
}

/// Output pixels per gemm: frames are grouped until a chunk has about this many, so small
/// late layers (4 x 4 outputs) still make one large product.
const CHUNK_PIXELS: usize = 1024;

/// Chunks per call at least (batch permitting): the acting step's 17 frames at the 8 x 8 and
/// 4 x 4 layers had made two chunks (16 frames and 1) and one, leaving a core idle.
const MIN_CHUNKS: usize = 8;

/// Partial weight gradients summed at the end (enough to keep both cores busy).
const WEIGHT_GRAD_GROUPS: usize = 8;

/// Shapes of one convolution as the kernels see it.
#[derive(Clone, Copy)]
struct Geometry {
    c_in: usize,
    h: usize,
    w: usize,
    ho: usize,
    wo: usize,
    k: usize,
    s: usize,
    p: usize,
}

impl Geometry {
    /// A `k x k` kernel at `stride` and `padding` reading `c_in` channels of `[h, w]` into
    /// `[ho, wo]` outputs.
    fn new(
        c_in: usize,
        [h, w]: [usize; 2],
        [ho, wo]: [usize; 2],
        k: usize,
        stride: usize,
        padding: usize,
    ) -> Self {
        Self {
            c_in,
            h,
            w,
            ho,
            wo,
            k,
            s: stride,
            p: padding,
        }
    }
    fn taps(&self) -> usize {
        self.c_in * self.k * self.k
    }
    fn out_pixels(&self) -> usize {
        self.ho * self.wo
    }
    /// Frames per chunk: about [`CHUNK_PIXELS`] output pixels, but at least [`MIN_CHUNKS`]
    /// chunks of even size where the batch has that many frames. A function of the shape
    /// alone, so the split (and the weight gradient's summation order) does not depend on the
    /// thread count.
    fn frames_per_chunk(&self, batch: usize) -> usize {
        let batch = batch.max(1);
        let by_size = (CHUNK_PIXELS / self.out_pixels()).clamp(1, batch);
        let chunks = batch.div_ceil(by_size).max(MIN_CHUNKS.min(batch));
        batch.div_ceil(chunks)
    }
}

/// The output columns `ow` whose tap `kw` reads inside the row (`0 <= ow s + kw - p < w`), as
/// a range, so the copies below need no per-element bounds test.
fn valid_columns(g: &Geometry, kw: usize) -> std::ops::Range<usize> {
    // ow s + kw >= p  <=>  ow >= ceil((p - kw) / s)
    let lo = g.p.saturating_sub(kw).div_ceil(g.s);
    // ow s + kw - p <= w - 1  <=>  ow <= (w - 1 + p - kw) / s
    let hi = if g.w + g.p > kw {
        ((g.w - 1 + g.p - kw) / g.s + 1).min(g.wo)
    } else {
        0
    };
    lo.min(hi)..hi
}

/// Length of one column phase of an input row: every `s`-th column from the phase on.
fn phase_len(g: &Geometry) -> usize {
    g.w.div_ceil(g.s)
}

/// Where tap `kw` reads, as `(phase, shift)`: output column `ow` reads input column
/// `ow s + kw - p`, which is element `ow + shift` of that row's `phase` (see [`split_phases`]).
fn tap_phase(g: &Geometry, kw: usize) -> (usize, isize) {
    let offset = kw as isize - g.p as isize;
    let s = g.s as isize;
    (offset.rem_euclid(s) as usize, offset.div_euclid(s))
}

/// Each input row of `x` (`[frames, c_in, h, w]`) split into its `s` column phases,
/// `split[(row s + phase) wp + j] = x[row w + j s + phase]` (`wp` = [`phase_len`]), so that every
/// tap of a strided kernel reads a contiguous run: [`im2col`] and [`col2im`] become copies and
/// adds of whole runs, which vectorise, where a stride-2 gather did not. Unused tail elements
/// of a short phase are left as they are (never read).
fn split_phases(g: &Geometry, x: &[f32], split: &mut [f32]) {
    let (s, wp) = (g.s, phase_len(g));
    for (row, src) in x.chunks_exact(g.w).enumerate() {
        let dst = &mut split[row * s * wp..(row + 1) * s * wp];
        if s == 2 {
            let (even, odd) = dst.split_at_mut(wp);
            for ((e, o), pair) in even.iter_mut().zip(odd.iter_mut()).zip(src.chunks_exact(2)) {
                *e = pair[0];
                *o = pair[1];
            }
            if g.w % 2 == 1 {
                even[wp - 1] = src[g.w - 1];
            }
        } else {
            for (iw, &v) in src.iter().enumerate() {
                dst[(iw % s) * wp + iw / s] = v;
            }
        }
    }
}

/// The inverse of [`split_phases`]: the phases of each row interleaved back into `x`.
fn merge_phases(g: &Geometry, split: &[f32], x: &mut [f32]) {
    let (s, wp) = (g.s, phase_len(g));
    for (row, dst) in x.chunks_exact_mut(g.w).enumerate() {
        let src = &split[row * s * wp..(row + 1) * s * wp];
        if s == 2 {
            let (even, odd) = src.split_at(wp);
            for ((e, o), pair) in even.iter().zip(odd).zip(dst.chunks_exact_mut(2)) {
                pair[0] = *e;
                pair[1] = *o;
            }
            if g.w % 2 == 1 {
                dst[g.w - 1] = even[wp - 1];
            }
        } else {
            for (iw, v) in dst.iter_mut().enumerate() {
                *v = src[(iw % s) * wp + iw / s];
            }
        }
    }
}

/// `cols[tap, f * pixels + pixel]` for frames whose rows [`split_phases`] split (`split`, or
/// the frames themselves at stride 1): the input value each kernel tap reads for each output
/// pixel (0 in the padding).
fn im2col(g: &Geometry, split: &[f32], frames: usize, cols: &mut [f32]) {
    let (row_in, px) = (g.s * phase_len(g), g.out_pixels());
    let row_len = frames * px;
    for c in 0..g.c_in {
        for kh in 0..g.k {
            for kw in 0..g.k {
                let tap = (c * g.k + kh) * g.k + kw;
                let row = &mut cols[tap * row_len..(tap + 1) * row_len];
                let valid = valid_columns(g, kw);
                let (phase, shift) = tap_phase(g, kw);
                let first = (valid.start as isize + shift).max(0) as usize;
                for f in 0..frames {
                    let plane = (f * g.c_in + c) * g.h;
                    for oh in 0..g.ho {
                        let dst = &mut row[f * px + oh * g.wo..f * px + (oh + 1) * g.wo];
                        let ih = (oh * g.s + kh) as isize - g.p as isize;
                        if ih < 0 || ih >= g.h as isize || valid.is_empty() {
                            dst.fill(0.0);
                            continue;
                        }
                        dst[..valid.start].fill(0.0);
                        dst[valid.end..].fill(0.0);
                        let src = (plane + ih as usize) * row_in + phase * phase_len(g) + first;
                        dst[valid.clone()].copy_from_slice(&split[src..src + valid.len()]);
                    }
                }
            }
        }
    }
}

/// Adds each tap of `cols` (laid out as [`im2col`] writes it) onto the input pixel it reads,
/// in phase-split rows (`split`, zeroed by the caller; [`merge_phases`] turns it into frames).
/// The one copy loop here with arithmetic, so the one that runs wider with AVX2.
fn col2im(g: &Geometry, cols: &[f32], frames: usize, split: &mut [f32]) {
    vectorised(
        #[inline(always)]
        || {
            let (row_in, px) = (g.s * phase_len(g), g.out_pixels());
            let row_len = frames * px;
            for c in 0..g.c_in {
                for kh in 0..g.k {
                    for kw in 0..g.k {
                        let tap = (c * g.k + kh) * g.k + kw;
                        let row = &cols[tap * row_len..(tap + 1) * row_len];
                        let valid = valid_columns(g, kw);
                        if valid.is_empty() {
                            continue;
                        }
                        let (phase, shift) = tap_phase(g, kw);
                        let first = (valid.start as isize + shift).max(0) as usize;
                        for f in 0..frames {
                            let plane = (f * g.c_in + c) * g.h;
                            for oh in 0..g.ho {
                                let ih = (oh * g.s + kh) as isize - g.p as isize;
                                if ih < 0 || ih >= g.h as isize {
                                    continue;
                                }
                                let src = &row[f * px + oh * g.wo..f * px + (oh + 1) * g.wo];
                                let at =
                                    (plane + ih as usize) * row_in + phase * phase_len(g) + first;
                                for (d, &v) in split[at..at + valid.len()]
                                    .iter_mut()
                                    .zip(&src[valid.clone()])
                                {
                                    *d += v;
                                }
                            }
                        }
                    }
                }
            }
        },
    )
}

/// The frames' rows split into column phases for [`im2col`] (at stride 1, the frames
/// themselves), in `buf`.
fn phases<'a>(g: &Geometry, x: &'a [f32], buf: &'a mut Vec<f32>) -> &'a [f32] {
    if g.s == 1 {
        return x;
    }
    let n = x.len() / g.w * g.s * phase_len(g);
    buf.resize(n, 0.0);
    split_phases(g, x, &mut buf[..n]);
    &buf[..n]
}

/// [`col2im`] of `cols` into frames `dx` (every float written), through the phase-split `buf`
/// at stride 2 and above.
fn col2im_frames(g: &Geometry, cols: &[f32], frames: usize, buf: &mut Vec<f32>, dx: &mut [f32]) {
    if g.s == 1 {
        dx.fill(0.0);
        return col2im(g, cols, frames, dx);
    }
    let n = dx.len() / g.w * g.s * phase_len(g);
    buf.clear();
    buf.resize(n, 0.0);
    col2im(g, cols, frames, &mut buf[..n]);
    merge_phases(g, &buf[..n], dx);
}

/// Output rows at most this wide take the gather path ([`im2col_small`], [`col2im_small`]).
/// There the general path's row copies are a handful of values each (4 at the VAE's 4 x 4
/// outputs), and the calls cost more than the data: im2col wrote 8 MB a chunk at 2.2 GB/s.
const SMALL_WIDTH: usize = 8;

/// Offsets into a frame-channel plane padded by `p` on every side ([`pad_planes`]) of the
/// value each kernel tap reads for each output pixel: `[k * k][pixels]`, the same for every
/// channel and frame. Every read is inside the padded plane, so no test is needed.
fn tap_offsets(g: &Geometry) -> Vec<Vec<usize>> {
    let wp = g.w + 2 * g.p;
    (0..g.k * g.k)
        .map(|tap| {
            let (kh, kw) = (tap / g.k, tap % g.k);
            (0..g.ho)
                .flat_map(|oh| (0..g.wo).map(move |ow| (oh * g.s + kh) * wp + ow * g.s + kw))
                .collect()
        })
        .collect()
}

/// Values in one padded `[h + 2p, w + 2p]` plane.
fn padded_plane(g: &Geometry) -> usize {
    (g.h + 2 * g.p) * (g.w + 2 * g.p)
}

/// Where row `row` of a `[h, w]` plane starts in its padded copy.
fn padded_row(g: &Geometry, row: usize) -> usize {
    (row + g.p) * (g.w + 2 * g.p) + g.p
}

/// Each `[h, w]` plane of `x` copied into a zeroed `[h + 2p, w + 2p]` plane, in `buf`.
fn pad_planes<'a>(g: &Geometry, x: &[f32], buf: &'a mut Vec<f32>) -> &'a [f32] {
    let plane = padded_plane(g);
    buf.clear();
    buf.resize(x.len() / (g.h * g.w) * plane, 0.0);
    for (src, dst) in x.chunks_exact(g.h * g.w).zip(buf.chunks_exact_mut(plane)) {
        for (row, line) in src.chunks_exact(g.w).enumerate() {
            let at = padded_row(g, row);
            dst[at..at + g.w].copy_from_slice(line);
        }
    }
    buf
}

/// [`im2col`] for narrow outputs: every tap gathers its values from the padded planes.
fn im2col_small(g: &Geometry, x: &[f32], frames: usize, cols: &mut [f32], buf: &mut Vec<f32>) {
    let padded = pad_planes(g, x, buf);
    let offsets = tap_offsets(g);
    let (plane, px) = (padded_plane(g), g.out_pixels());
    let row_len = frames * px;
    for c in 0..g.c_in {
        for (kk, at) in offsets.iter().enumerate() {
            let tap = c * g.k * g.k + kk;
            let row = &mut cols[tap * row_len..(tap + 1) * row_len];
            for (f, dst) in row.chunks_exact_mut(px).enumerate() {
                let src = &padded[(f * g.c_in + c) * plane..(f * g.c_in + c + 1) * plane];
                for (d, &i) in dst.iter_mut().zip(at) {
                    *d = src[i];
                }
            }
        }
    }
}

/// [`col2im_frames`] for narrow outputs: every tap adds its values into padded planes (in the
/// same tap order as [`col2im`], so each pixel's sum is the same), which are then cut back
/// into `dx`.
fn col2im_small(g: &Geometry, cols: &[f32], frames: usize, buf: &mut Vec<f32>, dx: &mut [f32]) {
    let offsets = tap_offsets(g);
    let (plane, px) = (padded_plane(g), g.out_pixels());
    let row_len = frames * px;
    buf.clear();
    buf.resize(frames * g.c_in * plane, 0.0);
    for c in 0..g.c_in {
        for (kk, at) in offsets.iter().enumerate() {
            let tap = c * g.k * g.k + kk;
            let row = &cols[tap * row_len..(tap + 1) * row_len];
            for (f, src) in row.chunks_exact(px).enumerate() {
                let dst = &mut buf[(f * g.c_in + c) * plane..(f * g.c_in + c + 1) * plane];
                for (&v, &i) in src.iter().zip(at) {
                    dst[i] += v;
                }
            }
        }
    }
    for (src, dst) in buf.chunks_exact(plane).zip(dx.chunks_exact_mut(g.h * g.w)) {
        for (row, line) in dst.chunks_exact_mut(g.w).enumerate() {
            let at = padded_row(g, row);
            line.copy_from_slice(&src[at..at + g.w]);
        }
    }
}

/// `cols` = im2col of the chunk's frames `x`, by whichever path suits the geometry.
fn fill_cols(g: &Geometry, x: &[f32], frames: usize, cols: &mut [f32], buf: &mut Vec<f32>) {
    if g.wo <= SMALL_WIDTH {
        im2col_small(g, x, frames, cols, buf);
    } else {
        im2col(g, phases(g, x, buf), frames, cols);
    }
}

/// `dx` = col2im of `cols`, by whichever path suits the geometry; every float of `dx` is
/// written, whatever it held (the paths sum into zeroed scratch and copy out, or zero `dx`).
fn add_cols(g: &Geometry, cols: &[f32], frames: usize, buf: &mut Vec<f32>, dx: &mut [f32]) {
    if g.wo <= SMALL_WIDTH {
        col2im_small(g, cols, frames, buf, dx);
    } else {
        col2im_frames(g, cols, frames, buf, dx);
    }
}

/// The runs of `px` values that one frame's channel `c` occupies in a chunk's two layouts,
/// frame by frame and channel by channel within each: `(c, range in [c_out, frames * px],
/// range in [frames, c_out, px])`.
fn channel_runs(
    frames: usize,
    c_out: usize,
    px: usize,
) -> impl Iterator<Item = (usize, std::ops::Range<usize>, std::ops::Range<usize>)> {
    (0..frames).flat_map(move |f| {
        (0..c_out).map(move |c| {
            let (by_channel, by_frame) = (c * frames * px + f * px, (f * c_out + c) * px);
            (c, by_channel..by_channel + px, by_frame..by_frame + px)
        })
    })
}

/// `[frames, c_out, pixels]` to `[c_out, frames * pixels]`, so a chunk of frames is one matrix.
fn gather_channels(dy: &[f32], frames: usize, c_out: usize, px: usize, out: &mut [f32]) {
    for (_, by_channel, by_frame) in channel_runs(frames, c_out, px) {
        out[by_channel].copy_from_slice(&dy[by_frame]);
    }
}

/// A chunk's `[frames, c_out, pixels]` as `[c_out, frames * pixels]`: gathered into `buf`, or
/// `dy` itself for one frame, whose layout that already is (a copy the size of the tensor saved
/// at the one-frame chunks of the 64 x 64 layers).
fn by_channel<'a>(
    dy: &'a [f32],
    frames: usize,
    c_out: usize,
    px: usize,
    buf: &'a mut [f32],
) -> &'a [f32] {
    if frames == 1 {
        return dy;
    }
    gather_channels(dy, frames, c_out, px, buf);
    &buf[..c_out * frames * px]
}

/// The inverse of [`gather_channels`]: `[c_out, frames * pixels]` to `[frames, c_out, pixels]`.
fn scatter_channels(y: &[f32], frames: usize, c_out: usize, px: usize, out: &mut [f32]) {
    for (_, by_channel, by_frame) in channel_runs(frames, c_out, px) {
        out[by_frame].copy_from_slice(&y[by_channel]);
    }
}

/// [`scatter_channels`] through `affine` (`silu(scale[o] v + shift[o])` for each value `v` of
/// channel `o`): the same products as `norm_act`'s inference batch norm + SiLU, so the same
/// bits, without a second pass over the output.
fn scatter_channels_affine_silu(y: &[f32], frames: usize, px: usize, a: &Affine, out: &mut [f32]) {
    vectorised(
        #[inline(always)]
        || {
            for (c, by_channel, by_frame) in channel_runs(frames, a.scale.len(), px) {
                let (scale, shift) = (a.scale[c], a.shift[c]);
                for (d, &v) in out[by_frame].iter_mut().zip(&y[by_channel]) {
                    let z = v * scale + shift;
                    *d = z * sigmoid(z);
                }
            }
        },
    )
}

/// [`scatter_channels_affine_silu`] of one frame, whose `[c_out, pixels]` is its own layout:
/// the same products in place.
fn affine_silu_in_place(y: &mut [f32], px: usize, a: &Affine) {
    vectorised(
        #[inline(always)]
        || {
            for (c, plane) in y.chunks_exact_mut(px).enumerate() {
                let (scale, shift) = (a.scale[c], a.shift[c]);
                for v in plane {
                    let z = *v * scale + shift;
                    *v = z * sigmoid(z);
                }
            }
        },
    )
}

/// `dst[m x n] (+)= lhs[m x k] · rhs[k x n]`, all row-major with the given row lengths.
#[allow(clippy::too_many_arguments)]
fn gemm_rm(
    m: usize,
    n: usize,
    k: usize,
    dst: &mut [f32],
    accumulate: bool,
    lhs: &[f32],
    lhs_rs: usize,
    lhs_cs: usize,
    rhs: &[f32],
    rhs_rs: usize,
    rhs_cs: usize,
) {
    let dst = Strided::new(dst, n, 1);
    let (lhs, rhs) = (
        Operand {
            data: lhs,
            rs: lhs_rs,
            cs: lhs_cs,
        },
        Operand {
            data: rhs,
            rs: rhs_rs,
            cs: rhs_cs,
        },
    );
    gemm_strided(m, n, k, dst, accumulate, lhs, rhs, Threads::Calling);
}

/// The matrix a gemm writes: `len` floats at `ptr` borrowed for `'a`, element `(i, j)` at
/// `i * rs + j * cs`.
pub(crate) struct Strided<'a> {
    ptr: *mut f32,
    len: usize,
    /// Whether the floats are initialised, so that the gemm may read them (accumulate).
    init: bool,
    rs: usize,
    cs: usize,
    _borrow: std::marker::PhantomData<&'a mut [f32]>,
}

impl<'a> Strided<'a> {
    pub(crate) fn new(data: &'a mut [f32], rs: usize, cs: usize) -> Self {
        Self {
            ptr: data.as_mut_ptr(),
            len: data.len(),
            init: true,
            rs,
            cs,
            _borrow: std::marker::PhantomData,
        }
    }

    /// The spare capacity of `v`: written, never read, so an output needs no zeroing first.
    /// `v`'s length is unchanged; the caller sets it once the gemm has written.
    pub(crate) fn spare(v: &'a mut Vec<f32>, rs: usize, cs: usize) -> Self {
        let spare = v.spare_capacity_mut();
        Self {
            ptr: spare.as_mut_ptr().cast(),
            len: spare.len(),
            init: false,
            rs,
            cs,
            _borrow: std::marker::PhantomData,
        }
    }

    fn holds(&self, rows: usize, cols: usize) -> bool {
        holds(self.len, self.rs, self.cs, rows, cols)
    }
}

/// A matrix a gemm reads, in a slice: element `(i, j)` at `i * rs + j * cs`.
#[derive(Clone, Copy)]
pub(crate) struct Operand<'a> {
    data: &'a [f32],
    rs: usize,
    cs: usize,
}

impl<'a> Operand<'a> {
    /// Row-major with rows of `len`.
    pub(crate) fn rows(data: &'a [f32], len: usize) -> Self {
        Self {
            data,
            rs: len,
            cs: 1,
        }
    }

    /// The transpose of a row-major matrix with rows of `len`.
    pub(crate) fn columns(data: &'a [f32], len: usize) -> Self {
        Self {
            data,
            rs: 1,
            cs: len,
        }
    }

    fn holds(&self, rows: usize, cols: usize) -> bool {
        holds(self.data.len(), self.rs, self.cs, rows, cols)
    }
}

/// Whether a `rows x cols` matrix with strides `rs`, `cs` fits in `len` floats (an empty one
/// reads nothing).
fn holds(len: usize, rs: usize, cs: usize, rows: usize, cols: usize) -> bool {
    rows == 0 || cols == 0 || len > (rows - 1) * rs + (cols - 1) * cs
}

/// Where a [`gemm_strided`] runs.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub(crate) enum Threads {
    /// On the calling thread.
    Calling,
    /// As two products of about half the columns each, run by [`rayon::join`]: for products
    /// too small for gemm's own parallelism (below 192³ multiply-adds it runs on one thread) but
    /// worth two threads, like the acting step's transformer layers (24 rows): 0.58 of one
    /// gemm's time for those (a scratch benchmark, 2-core Xeon @ 2.6 GHz). Each half writes its
    /// own columns, so the result has the same bits on any thread count.
    Halves,
    /// On the pool, as gemm splits it.
    Pool,
}

/// `dst[m x n] (+)= lhs[m x k] · rhs[k x n]` for any strides.
#[allow(clippy::too_many_arguments)]
pub(crate) fn gemm_strided(
    m: usize,
    n: usize,
    k: usize,
    dst: Strided,
    accumulate: bool,
    lhs: Operand,
    rhs: Operand,
    threads: Threads,
) {
    assert!(dst.holds(m, n) && lhs.holds(m, k) && rhs.holds(k, n));
    assert!(
        dst.init || !accumulate,
        "a gemm accumulating onto unwritten memory"
    );
    let h = (n / 2).next_multiple_of(16).min(n);
    if threads == Threads::Halves && 0 < h && h < n {
        // The second half starts `h` columns in; `holds` above keeps both inside the buffers.
        let right = Strided {
            ptr: dst.ptr.wrapping_add(h * dst.cs),
            len: dst.len - h * dst.cs,
            ..dst
        };
        let rhs_right = Operand {
            data: &rhs.data[h * rhs.cs..],
            ..rhs
        };
        let (left, right) = (SendStrided(dst), SendStrided(right));
        let one = Threads::Calling;
        rayon::join(
            move || gemm_strided(m, h, k, left.get(), accumulate, lhs, rhs, one),
            move || gemm_strided(m, n - h, k, right.get(), accumulate, lhs, rhs_right, one),
        );
        return;
    }
    let parallelism = match threads {
        Threads::Pool => gemm::Parallelism::Rayon(0),
        Threads::Calling | Threads::Halves => gemm::Parallelism::None,
    };
    // SAFETY: every index the product reads or writes is inside the buffers (checked above),
    // `dst` is borrowed mutably for its lifetime, and it is read only where initialised.
    unsafe {
        gemm::gemm(
            m,
            n,
            k,
            dst.ptr,
            dst.cs as isize,
            dst.rs as isize,
            accumulate,
            lhs.data.as_ptr(),
            lhs.cs as isize,
            lhs.rs as isize,
            rhs.data.as_ptr(),
            rhs.cs as isize,
            rhs.rs as isize,
            1.0,
            1.0,
            false,
            false,
            false,
            parallelism,
        );
    }
}

/// A [`Strided`] sent to another thread of the pool.
struct SendStrided<'a>(Strided<'a>);

impl<'a> SendStrided<'a> {
    /// The matrix, taken by a closure as a whole (a field access would capture only the
    /// field, which is not `Send`).
    fn get(self) -> Strided<'a> {
        self.0
    }
}

// SAFETY: a `Strided` is a mutable borrow of floats; `Threads::Halves` gives each thread
// its own columns of it (disjoint elements) and joins both before the borrow ends.
unsafe impl Send for SendStrided<'_> {}

/// A per-channel affine followed by SiLU, applied to a convolution's output as it is laid out
/// (`silu(scale[o] y + shift[o])`).
struct Affine {
    scale: Vec<f32>,
    shift: Vec<f32>,
}

/// The convolution: per chunk of frames (about [`CHUNK_PIXELS`] columns, see the module doc)
/// `Y [c_out, n] = W [c_out, taps] · im2col(X) [taps, n]`, scattered back to
/// `[frames, c_out, pixels]`, through `affine` where one is given.
fn forward(
    x: &FlexTensor,
    weight: &FlexTensor,
    stride: usize,
    padding: usize,
    affine: Option<&Affine>,
) -> FlexTensor {
    let [b, c_in, h, w] = dims4(x);
    let [c_out, wc, k, _] = dims4(weight);
    assert_eq!(wc, c_in, "the input has {c_in} channels, the weight {wc}");
    let ho = (h + 2 * padding - k) / stride + 1;
    let wo = (w + 2 * padding - k) / stride + 1;
    let g = Geometry::new(c_in, [h, w], [ho, wo], k, stride, padding);
    let (x, weight) = (f32_data(x), f32_data(weight));
    let (xs, wt): (&[f32], &[f32]) = (x.storage(), weight.storage());
    let fpc = g.frames_per_chunk(b);
    let (taps, px) = (g.taps(), g.out_pixels());
    if let Some(a) = affine {
        assert!(
            a.scale.len() == c_out && a.shift.len() == c_out,
            "the affine has {} scales and {} shifts for {c_out} channels",
            a.scale.len(),
            a.shift.len()
        );
    }
    // SAFETY: every chunk scatters all `c_out * px` outputs of each of its frames.
    let mut y = unsafe { uninit_f32(b * c_out * px) };
    y.par_chunks_mut(fpc * c_out * px)
        .zip(xs.par_chunks(fpc * c_in * h * w))
        .for_each_init(
            || {
                (
                    vec![0f32; taps * fpc * px],
                    // SAFETY: the product writes the `c_out * n` floats the scatter reads.
                    unsafe { uninit_f32(c_out * fpc * px) },
                    Vec::new(),
                )
            },
            |(cols, out, split), (y, x)| {
                let frames = y.len() / (c_out * px);
                fill_cols(&g, x, frames, cols, split);
                product_into_frames(wt, cols, [c_out, taps, px], frames, out, affine, y);
            },
        );
    FlexTensor::from_data(TensorData::new(y, [b, c_out, ho, wo]))
}

/// One chunk's forward product `Y [c_out, n] = W [c_out, taps] · cols [taps, n]` laid out into
/// its `frames` of `y` (`[frames, c_out, px]`), through `affine` where one is given: via the
/// scratch `out` and a scatter, or for one frame, whose `[c_out, px]` is already its place in
/// `y`, written there (the scatter, a copy as large as the output, goes).
#[allow(clippy::too_many_arguments)]
fn product_into_frames(
    wt: &[f32],
    cols: &[f32],
    [c_out, taps, px]: [usize; 3],
    frames: usize,
    out: &mut [f32],
    affine: Option<&Affine>,
    y: &mut [f32],
) {
    let n = frames * px;
    if frames == 1 {
        gemm_rm(c_out, n, taps, y, false, wt, taps, 1, cols, n, 1);
        if let Some(a) = affine {
            affine_silu_in_place(y, px, a);
        }
        return;
    }
    gemm_rm(c_out, n, taps, out, false, wt, taps, 1, cols, n, 1);
    match affine {
        Some(a) => scatter_channels_affine_silu(&out[..c_out * n], frames, px, a, y),
        None => scatter_channels(&out[..c_out * n], frames, c_out, px, y),
    }
}

/// `dW [c_out, taps] += dY [c_out, n] · colsᵀ [n, taps]` into the column-major `acc`
/// (`acc[tap * c_out + o]`): gemm then keeps dY as its left operand and packs it, where a
/// row-major dW had it transpose the problem and pack cols, 8 to 16 times larger. One 64-frame
/// chunk, one thread: 59 -> 81 GFLOP/s at 32 -> 64, 73 -> 91 at 64 -> 128, 25 -> 38 at the
/// first layer; the same bits.
fn add_weight_grad(acc: &mut [f32], dy: &[f32], cols: &[f32], c_out: usize, taps: usize, n: usize) {
    let dst = Strided::new(acc, 1, c_out);
    let lhs = Operand {
        data: dy,
        rs: n,
        cs: 1,
    };
    let rhs = Operand {
        data: cols,
        rs: 1,
        cs: n,
    };
    gemm_strided(c_out, taps, n, dst, true, lhs, rhs, Threads::Calling);
}

fn input_grad(
    weight: &FlexTensor,
    grad: &FlexTensor,
    height: usize,
    width: usize,
    stride: usize,
    padding: usize,
) -> FlexTensor {
    let [c_out, c_in, k, _] = dims4(weight);
    let [b, gc, ho, wo] = dims4(grad);
    assert_eq!(
        gc, c_out,
        "the output gradient has {gc} channels, the weight {c_out}"
    );
    let g = Geometry::new(c_in, [height, width], [ho, wo], k, stride, padding);
    let (weight, grad) = (f32_data(weight), f32_data(grad));
    let (wt, dy): (&[f32], &[f32]) = (weight.storage(), grad.storage());
    // SAFETY: `add_cols` writes all of each chunk's `dx`.
    let mut dx = unsafe { uninit_f32(b * c_in * height * width) };
    let fpc = g.frames_per_chunk(b);
    let (taps, px) = (g.taps(), g.out_pixels());
    dx.par_chunks_mut(fpc * c_in * height * width)
        .zip(dy.par_chunks(fpc * c_out * px))
        .for_each_init(
            || {
                // SAFETY: the gather writes the `c_out * n` floats the product reads, and the
                // product the `taps * n` that `add_cols` reads.
                unsafe {
                    (
                        uninit_f32(c_out * fpc * px),
                        uninit_f32(taps * fpc * px),
                        Vec::new(),
                    )
                }
            },
            |(gathered, cols, split), (dx, dy)| {
                let frames = dy.len() / (c_out * px);
                let n = frames * px;
                let dy = by_channel(dy, frames, c_out, px, gathered);
                // cols [taps, n] = Wᵀ [taps, c_out] · dY [c_out, n]
                gemm_rm(taps, n, c_out, cols, false, wt, 1, taps, dy, n, 1);
                add_cols(&g, &cols[..taps * n], frames, split, dx);
            },
        );
    FlexTensor::from_data(TensorData::new(dx, [b, c_in, height, width]))
}

fn weight_grad(
    x: &FlexTensor,
    grad: &FlexTensor,
    k: usize,
    stride: usize,
    padding: usize,
) -> FlexTensor {
    let [b, c_in, h, w] = dims4(x);
    let [gb, c_out, ho, wo] = dims4(grad);
    assert_eq!(gb, b, "input and output gradient hold different batches");
    let g = Geometry::new(c_in, [h, w], [ho, wo], k, stride, padding);
    let (x, grad) = (f32_data(x), f32_data(grad));
    let (xs, dy): (&[f32], &[f32]) = (x.storage(), grad.storage());
    let fpc = g.frames_per_chunk(b);
    let (taps, px) = (g.taps(), g.out_pixels());
    // A fixed split into groups of consecutive chunks, summed in order: the result does not
    // depend on the thread count or on work stealing (bit-exact resumes rely on that).
    let chunks = b.div_ceil(fpc);
    let per_group = chunks.div_ceil(WEIGHT_GRAD_GROUPS).max(1);
    let (x_chunk, dy_chunk) = (fpc * c_in * h * w, fpc * c_out * px);
    let partial: Vec<Vec<f32>> = (0..chunks.div_ceil(per_group))
        .into_par_iter()
        .map(|group| {
            // dW column-major (`acc[tap * c_out + o]`), see the comment at the product.
            let mut acc = vec![0f32; c_out * taps];
            let mut gathered = vec![0f32; c_out * fpc * px];
            let mut cols = vec![0f32; taps * fpc * px];
            let mut split = Vec::new();
            for chunk in group * per_group..((group + 1) * per_group).min(chunks) {
                let x = &xs[chunk * x_chunk..((chunk + 1) * x_chunk).min(xs.len())];
                let dy = &dy[chunk * dy_chunk..((chunk + 1) * dy_chunk).min(dy.len())];
                let frames = dy.len() / (c_out * px);
                let n = frames * px;
                let dy = by_channel(dy, frames, c_out, px, &mut gathered);
                fill_cols(&g, x, frames, &mut cols, &mut split);
                add_weight_grad(&mut acc, dy, &cols, c_out, taps, n);
            }
            acc
        })
        .collect();
    let dw = sum_weight_grads(partial, c_out, taps);
    FlexTensor::from_data(TensorData::new(dw, [c_out, c_in, k, k]))
}

/// The groups' column-major partial weight gradients summed in group order, as the row-major
/// `[c_out, taps]` weight gradient.
fn sum_weight_grads(partial: Vec<Vec<f32>>, c_out: usize, taps: usize) -> Vec<f32> {
    let mut sum = vec![0f32; c_out * taps];
    for p in partial {
        sum.iter_mut().zip(p).for_each(|(x, y)| *x += y);
    }
    let mut dw = vec![0f32; c_out * taps];
    for (tap, column) in sum.chunks_exact(c_out).enumerate() {
        for (o, &v) in column.iter().enumerate() {
            dw[o * taps + tap] = v;
        }
    }
    dw
}

/// [`forward`] of `x` with `weight` and [`weight_grad`] of `x` with `other` as the output
/// gradient, chunk by chunk from one im2col of `x`: a transposed convolution's two gradients
/// (`x` its output gradient, `other` its input), where the two had each built the columns. The
/// chunks, groups and products are those of the two functions, so the same bits.
fn forward_and_weight_grad(
    x: &FlexTensor,
    weight: &FlexTensor,
    other: &FlexTensor,
    stride: usize,
    padding: usize,
) -> (FlexTensor, FlexTensor) {
    let [b, c_in, h, w] = dims4(x);
    let [c_out, wc, k, _] = dims4(weight);
    assert_eq!(wc, c_in, "the input has {c_in} channels, the weight {wc}");
    let ho = (h + 2 * padding - k) / stride + 1;
    let wo = (w + 2 * padding - k) / stride + 1;
    assert_eq!(
        dims4(other),
        [b, c_out, ho, wo],
        "the gradient's other operand does not fit the product"
    );
    let g = Geometry::new(c_in, [h, w], [ho, wo], k, stride, padding);
    let (x, weight, other) = (f32_data(x), f32_data(weight), f32_data(other));
    let (xs, wt, os): (&[f32], &[f32], &[f32]) = (x.storage(), weight.storage(), other.storage());
    let fpc = g.frames_per_chunk(b);
    let (taps, px) = (g.taps(), g.out_pixels());
    let chunks = b.div_ceil(fpc);
    let per_group = chunks.div_ceil(WEIGHT_GRAD_GROUPS).max(1);
    let (x_chunk, y_chunk) = (fpc * c_in * h * w, fpc * c_out * px);
    // SAFETY: every chunk of every group writes all `c_out * px` outputs of each of its frames.
    let mut y = unsafe { uninit_f32(b * c_out * px) };
    let partial: Vec<Vec<f32>> = y
        .par_chunks_mut(per_group * y_chunk)
        .enumerate()
        .map(|(group, y)| {
            let mut acc = vec![0f32; c_out * taps];
            let mut gathered = vec![0f32; y_chunk];
            let mut out = vec![0f32; y_chunk];
            let mut cols = vec![0f32; taps * fpc * px];
            let mut split = Vec::new();
            let first = group * per_group;
            for (i, y) in y.chunks_mut(y_chunk).enumerate() {
                let chunk = first + i;
                let x = &xs[chunk * x_chunk..((chunk + 1) * x_chunk).min(xs.len())];
                let o = &os[chunk * y_chunk..((chunk + 1) * y_chunk).min(os.len())];
                let frames = y.len() / (c_out * px);
                let n = frames * px;
                fill_cols(&g, x, frames, &mut cols, &mut split);
                product_into_frames(wt, &cols, [c_out, taps, px], frames, &mut out, None, y);
                let o = by_channel(o, frames, c_out, px, &mut gathered);
                add_weight_grad(&mut acc, o, &cols, c_out, taps, n);
            }
            acc
        })
        .collect();
    let dw = sum_weight_grads(partial, c_out, taps);
    (
        FlexTensor::from_data(TensorData::new(y, [b, c_out, ho, wo])),
        FlexTensor::from_data(TensorData::new(dw, [c_out, c_in, k, k])),
    )
}

#[cfg(test)]
mod tests {
    use super::*;
    use burn::nn::conv::{Conv2dConfig, ConvTranspose2dConfig};
    use burn::tensor::Device;
    use burn::tensor::Distribution;

    fn rel_err<const D: usize>(a: Tensor<D>, b: Tensor<D>) -> f32 {
        let scale = b.clone().abs().max().into_scalar::<f32>().max(1e-6);
        (a - b).abs().max().into_scalar::<f32>() / scale
    }

    struct Case {
        batch: usize,
        c_in: usize,
        c_out: usize,
        side: [usize; 2],
        k: usize,
        s: usize,
        p: usize,
        bias: bool,
    }

    #[allow(clippy::too_many_arguments)]
    const fn case(
        batch: usize,
        c_in: usize,
        c_out: usize,
        side: [usize; 2],
        k: usize,
        s: usize,
        p: usize,
        bias: bool,
    ) -> Case {
        Case {
            batch,
            c_in,
            c_out,
            side,
            k,
            s,
            p,
            bias,
        }
    }

    /// The VAE's shape (k 4, s 2, p 1), odd and even sides, batch 1 and a batch that spans
    /// several chunks, and other kernels and strides; outputs narrow enough for the gather
    /// path (`SMALL_WIDTH`) and wider ones.
    const CASES: [Case; 9] = [
        case(1, 3, 8, [16, 16], 4, 2, 1, false),
        case(2, 3, 4, [20, 23], 4, 2, 1, false),
        case(1, 2, 3, [12, 13], 3, 1, 1, true),
        case(9, 8, 16, [8, 8], 4, 2, 1, true),
        case(70, 4, 8, [4, 4], 4, 2, 1, false),
        case(2, 3, 5, [7, 9], 4, 2, 1, true),
        case(3, 2, 4, [11, 10], 6, 3, 2, false),
        case(2, 4, 3, [5, 6], 3, 2, 0, true),
        case(1, 2, 3, [6, 5], 3, 1, 1, true),
    ];

    fn random_input(c: &Case, device: &Device) -> Tensor<4> {
        Tensor::<4>::random(
            [c.batch, c.c_in, c.side[0], c.side[1]],
            Distribution::Normal(0.0, 1.0),
            device,
        )
        .require_grad()
    }

    /// Our output and burn's agree, and so do the gradients of a random projection of them
    /// with respect to the input, the weight and the bias.
    fn assert_same(
        x: &Tensor<4>,
        ours: Tensor<4>,
        theirs: Tensor<4>,
        weight: &burn::module::Param<Tensor<4>>,
        bias: Option<&burn::module::Param<Tensor<1>>>,
        what: &str,
    ) {
        assert_eq!(ours.dims(), theirs.dims(), "{what}");
        assert!(
            rel_err(ours.clone(), theirs.clone()) < 1e-5,
            "{what}: outputs differ"
        );
        // A fixed random cotangent, so every output element's gradient path counts.
        let cot = Tensor::<4>::random(
            theirs.dims(),
            Distribution::Normal(0.0, 1.0),
            &theirs.device(),
        );
        let go = (ours * cot.clone()).sum().backward();
        let gt = (theirs * cot).sum().backward();
        let e = rel_err(x.grad(&go).unwrap(), x.grad(&gt).unwrap());
        assert!(e < 1e-4, "{what}: input gradient differs by {e}");
        let e = rel_err(weight.grad(&go).unwrap(), weight.grad(&gt).unwrap());
        assert!(e < 1e-4, "{what}: weight gradient differs by {e}");
        if let Some(bias) = bias {
            let e = rel_err(bias.grad(&go).unwrap(), bias.grad(&gt).unwrap());
            assert!(e < 1e-4, "{what}: bias gradient differs by {e}");
        }
    }

    /// The gather path for narrow outputs computes the same bits as the general one, for
    /// even and odd sides, strides 1 to 3 and paddings 0 to 2.
    #[test]
    fn narrow_im2col_and_col2im_match_the_general_path_bit_for_bit() {
        for (c_in, [h, w], k, s, p) in [
            (3, [8, 8], 4, 2, 1),
            (2, [7, 9], 4, 2, 1),
            (2, [11, 10], 6, 3, 2),
            (3, [5, 6], 3, 2, 0),
            (2, [6, 5], 3, 1, 1),
        ] {
            let (ho, wo) = ((h + 2 * p - k) / s + 1, (w + 2 * p - k) / s + 1);
            let g = Geometry::new(c_in, [h, w], [ho, wo], k, s, p);
            let frames = 3;
            let x: Vec<f32> = (0..frames * c_in * h * w)
                .map(|i| ((i * 37) % 101) as f32 / 7.0 - 6.0)
                .collect();
            let n = g.taps() * frames * g.out_pixels();
            let (mut general, mut narrow) = (vec![0f32; n], vec![1f32; n]);
            let mut buf = Vec::new();
            im2col(&g, phases(&g, &x, &mut buf), frames, &mut general);
            im2col_small(&g, &x, frames, &mut narrow, &mut buf);
            assert_eq!(general, narrow, "im2col at {h}x{w}, k {k}, s {s}, p {p}");
            let cols: Vec<f32> = (0..n).map(|i| ((i * 53) % 97) as f32 / 9.0 - 5.0).collect();
            // Different contents on entry: both paths must write every float of `dx`.
            let (mut general, mut narrow) = (vec![f32::NAN; x.len()], vec![3f32; x.len()]);
            col2im_frames(&g, &cols, frames, &mut buf, &mut general);
            col2im_small(&g, &cols, frames, &mut buf, &mut narrow);
            assert_eq!(general, narrow, "col2im at {h}x{w}, k {k}, s {s}, p {p}");
        }
    }

    /// The transposed convolution's two gradients from one im2col have the bits of the two
    /// passes they replace, at one-frame and many-frame chunks, one and several groups, even and
    /// odd sides and a short last chunk.
    #[test]
    fn shared_im2col_gradients_match_the_separate_passes_bit_for_bit() {
        let values = |n: usize, seed: usize| -> Vec<f32> {
            (0..n)
                .map(|i| (((i + seed) * 37) % 101) as f32 / 17.0 - 3.0)
                .collect()
        };
        // (batch, c_in, c_out, [h, w]): 64 x 64 inputs chunk one frame at a time, 8 x 8 ones
        // many; 70 frames at 8 x 8 make several groups and a short last chunk.
        for (b, c_in, c_out, [h, w]) in [
            (1, 3, 4, [32, 32]),
            (9, 3, 2, [64, 64]),
            (70, 4, 3, [8, 8]),
            (5, 2, 3, [7, 9]),
        ] {
            let (k, s, p) = (4, 2, 1);
            let (ho, wo) = ((h + 2 * p - k) / s + 1, (w + 2 * p - k) / s + 1);
            let tensor = |shape: [usize; 4], seed| {
                let n = shape.iter().product();
                FlexTensor::from_data(TensorData::new(values(n, seed), shape))
            };
            let x = tensor([b, c_in, h, w], 1);
            let weight = tensor([c_out, c_in, k, k], 2);
            let other = tensor([b, c_out, ho, wo], 3);
            let (y, dw) = forward_and_weight_grad(&x, &weight, &other, s, p);
            let y_alone = forward(&x, &weight, s, p, None);
            let dw_alone = weight_grad(&x, &other, k, s, p);
            let bits = |t: &FlexTensor| f32_data(t).storage::<f32>().to_vec();
            assert_eq!(bits(&y), bits(&y_alone), "output, batch {b} at {h}x{w}");
            assert_eq!(
                bits(&dw),
                bits(&dw_alone),
                "weight gradient, batch {b} at {h}x{w}"
            );
        }
    }

    /// Training batches keep about `CHUNK_PIXELS` columns per gemm; the acting step's 17
    /// frames split into chunks of at most 3 frames at every layer, so both cores get work.
    #[test]
    fn chunks_are_large_for_training_and_many_for_acting() {
        let layer = |side: usize| Geometry::new(32, [2 * side, 2 * side], [side, side], 4, 2, 1);
        for (side, frames) in [(32, 1), (16, 4), (8, 16), (4, 64)] {
            assert_eq!(layer(side).frames_per_chunk(512), frames, "{side} x {side}");
        }
        for side in [32, 16, 8, 4] {
            let fpc = layer(side).frames_per_chunk(17);
            assert!(
                (1..=3).contains(&fpc),
                "{side} x {side}: {fpc} frames per chunk"
            );
        }
        assert_eq!(layer(4).frames_per_chunk(1), 1);
        assert_eq!(layer(4).frames_per_chunk(0), 1);
    }

    #[test]
    fn conv_forward_and_every_gradient_match_burn() {
        let device = Device::flex().autodiff();
        for (i, c) in CASES.iter().enumerate() {
            let conv = Conv2dConfig::new([c.c_in, c.c_out], [c.k, c.k])
                .with_stride([c.s, c.s])
                .with_padding(PaddingConfig2d::Explicit(c.p, c.p, c.p, c.p))
                .with_bias(c.bias)
                .init(&device);
            let x = random_input(c, &device);
            assert!(
                supported_conv(&conv, &x).is_some(),
                "case {i} must take the gemm path"
            );
            let (ours, theirs) = (conv2d(&conv, x.clone()), conv.forward(x.clone()));
            assert_same(
                &x,
                ours,
                theirs,
                &conv.weight,
                conv.bias.as_ref(),
                &format!("conv case {i}"),
            );
        }
    }

    #[test]
    fn conv_transpose_forward_and_every_gradient_match_burn() {
        let device = Device::flex().autodiff();
        for (i, c) in CASES.iter().enumerate() {
            let deconv = ConvTranspose2dConfig::new([c.c_in, c.c_out], [c.k, c.k])
                .with_stride([c.s, c.s])
                .with_padding([c.p, c.p])
                .with_bias(c.bias)
                .init(&device);
            let x = random_input(c, &device);
            assert!(
                supported_deconv(&deconv, &x).is_some(),
                "case {i} must take the gemm path"
            );
            let (ours, theirs) = (
                conv_transpose2d(&deconv, x.clone()),
                deconv.forward(x.clone()),
            );
            let what = format!("transposed conv case {i}");
            assert_same(
                &x,
                ours,
                theirs,
                &deconv.weight,
                deconv.bias.as_ref(),
                &what,
            );
        }
    }

    #[test]
    fn without_autodiff_the_forward_passes_match_burn() {
        let device = Device::flex();
        let conv = Conv2dConfig::new([3, 4], [4, 4])
            .with_stride([2, 2])
            .with_padding(PaddingConfig2d::Explicit(1, 1, 1, 1))
            .init(&device);
        let deconv = ConvTranspose2dConfig::new([4, 3], [4, 4])
            .with_stride([2, 2])
            .with_padding([1, 1])
            .init(&device);
        let x = Tensor::<4>::random([2, 3, 8, 8], Distribution::Normal(0.0, 1.0), &device);
        let y = conv2d(&conv, x.clone());
        assert!(rel_err(y.clone(), conv.forward(x)) < 1e-5);
        assert!(rel_err(conv_transpose2d(&deconv, y.clone()), deconv.forward(y)) < 1e-5);
    }

    /// The fused inference path gives the unfused pair's bits: the general and the narrow
    /// im2col paths, one frame a chunk and several, a layer whose running statistics and
    /// affine are far from the defaults. Small batches, a layer with a bias and the autodiff
    /// device take the unfused pair.
    #[test]
    fn conv_with_inference_batch_norm_and_silu_matches_the_unfused_pair_bit_for_bit() {
        use burn::nn::BatchNormConfig;
        let device = Device::flex();
        let uniform = |n: usize, lo: f32, hi: f32, device: &Device| {
            Tensor::<1>::random([n], Distribution::Uniform(lo as f64, hi as f64), device)
        };
        let layers = |c_in: usize, c_out: usize, bias: bool, device: &Device| {
            let conv = Conv2dConfig::new([c_in, c_out], [4, 4])
                .with_stride([2, 2])
                .with_padding(PaddingConfig2d::Explicit(1, 1, 1, 1))
                .with_bias(bias)
                .init(device);
            let mut norm = BatchNormConfig::new(c_out).init(device);
            norm.gamma = norm.gamma.map(|_| uniform(c_out, -1.5, 1.5, device));
            norm.beta = norm.beta.map(|_| uniform(c_out, -1.0, 1.0, device));
            norm.running_mean.update(uniform(c_out, -0.5, 0.5, device));
            norm.running_var.update(uniform(c_out, 0.2, 3.0, device));
            (conv, norm)
        };
        // The general path at one frame a chunk and several, the narrow path, an odd side, and
        // a batch too small to fuse.
        for (batch, c_in, c_out, side) in [
            (8, 3, 5, 64),
            (9, 3, 5, 34),
            (70, 4, 6, 8),
            (8, 6, 7, 9),
            (1, 3, 5, 16),
        ] {
            let (conv, norm) = layers(c_in, c_out, false, &device);
            let x = Tensor::<4>::random(
                [batch, c_in, side, side],
                Distribution::Normal(0.0, 1.0),
                &device,
            );
            assert_eq!(
                fused_padding(&conv, &norm, &x).is_some(),
                batch >= MIN_CHUNKS
            );
            let fused = conv2d_batch_norm_silu(&conv, &norm, x.clone());
            let unfused = batch_norm_silu(&norm, conv2d(&conv, x.clone()));
            assert_eq!(fused.dims(), unfused.dims());
            assert_eq!(
                fused.into_data().try_into_vec::<f32>().unwrap(),
                unfused.clone().into_data().try_into_vec::<f32>().unwrap(),
                "batch {batch}, {c_in} -> {c_out} at {side}"
            );
            // And the pair is what burn's own modules compute.
            let burn = burn::tensor::activation::silu(norm.forward(conv.forward(x)));
            assert!(rel_err(unfused, burn) < 1e-4, "batch {batch} at {side}");
        }
        let (conv, norm) = layers(3, 5, true, &device);
        let x = Tensor::<4>::random([8, 3, 8, 8], Distribution::Normal(0.0, 1.0), &device);
        assert!(fused_padding(&conv, &norm, &x).is_none());
        let with_bias = conv2d_batch_norm_silu(&conv, &norm, x.clone());
        let burn = burn::tensor::activation::silu(norm.forward(conv.forward(x)));
        assert!(rel_err(with_bias, burn) < 1e-4);
        // On autodiff the norm trains on batch statistics, which the fused path cannot take.
        let train = Device::flex().autodiff();
        let (conv, norm) = layers(3, 5, false, &train);
        let x = Tensor::<4>::random([8, 3, 8, 8], Distribution::Normal(0.0, 1.0), &train);
        assert!(fused_padding(&conv, &norm, &x).is_none());
        let y = conv2d_batch_norm_silu(&conv, &norm, x.clone());
        let expected = batch_norm_silu(&norm, conv2d(&conv, x));
        assert!(rel_err(y, expected) < 1e-6);
    }

    #[test]
    fn shapes_outside_the_kernels_fall_back_to_burn() {
        let device = Device::flex();
        let dilated = Conv2dConfig::new([2, 3], [3, 3])
            .with_dilation([2, 2])
            .init(&device);
        let x = Tensor::<4>::random([1, 2, 9, 9], Distribution::Normal(0.0, 1.0), &device);
        assert!(supported_conv(&dilated, &x).is_none());
        assert!(rel_err(conv2d(&dilated, x.clone()), dilated.forward(x)) < 1e-6);
        let padded_out = ConvTranspose2dConfig::new([2, 3], [3, 3])
            .with_stride([2, 2])
            .with_padding_out([1, 1])
            .init(&device);
        let x = Tensor::<4>::random([1, 2, 4, 4], Distribution::Normal(0.0, 1.0), &device);
        assert!(supported_deconv(&padded_out, &x).is_none());
    }
}
