//! The autodiff side that the fused normalisations (batch norm + SiLU, layer norm) share: an op
//! over `(x, gamma, beta)` that returns its output and two statistics. Where a gradient is
//! needed the three inputs are checkpointed and the statistics kept for the backward pass; the
//! statistics themselves are returned as new untracked leaves (they have no gradient).

use burn::backend::autodiff::NodeId;
use burn::backend::autodiff::checkpoint::base::Checkpointer;
use burn::backend::autodiff::checkpoint::strategy::CheckpointStrategy;
use burn::backend::autodiff::grads::Gradients;
use burn::backend::autodiff::ops::{Backward, Ops, OpsKind};
use burn::backend::tensor::FloatTensor;
use burn::backend::{Autodiff, AutodiffBackend, Backend};

/// What a normalisation's backward keeps: the input, gamma and beta as checkpoints, the two
/// statistics as the forward computed them, and the op's own setting `E` (epsilon, or whether
/// SiLU follows).
pub(crate) type NormState<B, E> = (NodeId, NodeId, NodeId, FloatTensor<B>, FloatTensor<B>, E);

/// Three tensors of one backend: an output and two statistics, or three gradients.
pub(crate) type Three<B> = (FloatTensor<B>, FloatTensor<B>, FloatTensor<B>);

/// Runs `forward` on the inner backend's `x`, `gamma` and `beta`, registering `op` as the
/// output's backward when any of the three is tracked.
pub(crate) fn norm_with_stats<B, C, O, E>(
    op: O,
    [x, gamma, beta]: [FloatTensor<Autodiff<B, C>>; 3],
    extra: E,
    forward: impl FnOnce(FloatTensor<B>, FloatTensor<B>, FloatTensor<B>) -> Three<B>,
) -> Three<Autodiff<B, C>>
where
    B: Backend,
    C: CheckpointStrategy,
    O: Backward<B, 3, State = NormState<B, E>>,
    E: Clone + Send + std::fmt::Debug + 'static,
{
    let leaf = Autodiff::<B, C>::from_inner;
    match op
        .prepare::<C>([x.node(), gamma.node(), beta.node()])
        .compute_bound()
        .stateful()
    {
        OpsKind::Tracked(mut prep) => {
            let xs = prep.checkpoint(&x);
            let gs = prep.checkpoint(&gamma);
            let bs = prep.checkpoint(&beta);
            let (y, a, b) = forward(
                x.into_primitive(),
                gamma.into_primitive(),
                beta.into_primitive(),
            );
            let y = prep.finish((xs, gs, bs, a.clone(), b.clone(), extra), y);
            (y, leaf(a), leaf(b))
        }
        OpsKind::UnTracked(prep) => {
            let (y, a, b) = forward(
                x.into_primitive(),
                gamma.into_primitive(),
                beta.into_primitive(),
            );
            (prep.finish(y), leaf(a), leaf(b))
        }
    }
}

/// The backward of a [`norm_with_stats`] op: restores the checkpointed inputs, calls the inner
/// backend's `backward(x, gamma, beta, stat_a, stat_b, extra, grad)` and registers the three
/// gradients where their inputs are tracked.
pub(crate) fn norm_backward<B: Backend, E>(
    ops: Ops<NormState<B, E>, 3>,
    grads: &mut Gradients,
    checkpointer: &mut Checkpointer,
    backward: impl FnOnce(
        FloatTensor<B>,
        FloatTensor<B>,
        FloatTensor<B>,
        FloatTensor<B>,
        FloatTensor<B>,
        E,
        FloatTensor<B>,
    ) -> Three<B>,
) {
    let [node_x, node_gamma, node_beta] = ops.parents;
    let grad = grads.consume::<B>(&ops.node);
    let (x_state, gamma_state, beta_state, a, b, extra) = ops.state;
    let x = checkpointer.retrieve_node_output::<B::FloatTensorPrimitive>(x_state);
    let gamma = checkpointer.retrieve_node_output::<B::FloatTensorPrimitive>(gamma_state);
    let beta = checkpointer.retrieve_node_output::<B::FloatTensorPrimitive>(beta_state);
    let (dx, dgamma, dbeta) = backward(x, gamma, beta, a, b, extra, grad);
    for (node, g) in [(node_x, dx), (node_gamma, dgamma), (node_beta, dbeta)] {
        if let Some(node) = node {
            grads.register::<B>(node.id, g);
        }
    }
}
