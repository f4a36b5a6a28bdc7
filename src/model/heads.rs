//! Heads on the transformer's hidden states: dynamics priors, the query-token heads that read
//! reward and termination from the tokens of one step (OC-STORM), and STORM's MLP decoders that
//! read them from its one token.

use burn::module::{Module, Param};
use burn::nn::{Initializer, Linear, LinearConfig};
use burn::tensor::{Device, Tensor};

use super::kernels::linear::linear;
use super::latent::unimix_log_probs;
use super::layers::{Activation, FeedForward, Mlp};
use super::transformer::{AttentionBlock, AttentionBlockConfig};

/// Sizes of the per-object prior head.
#[derive(Debug, Clone, PartialEq)]
pub struct ObjectPriorHeadConfig {
    /// Hidden width D.
    pub d_model: usize,
    /// Feed-forward hidden width.
    pub ffn_hidden: usize,
    /// Categorical variables per object.
    pub categoricals: usize,
    /// Classes per categorical.
    pub classes: usize,
    /// Uniform mixture weight.
    pub unimix: f32,
    /// Dropout of the feed-forward block.
    pub dropout: f64,
}

impl ObjectPriorHeadConfig {
    /// Builds the head.
    pub fn init(&self, device: &Device) -> ObjectPriorHead {
        ObjectPriorHead {
            ffn: FeedForward::new(self.d_model, self.ffn_hidden, self.dropout, device),
            logits: LinearConfig::new(self.d_model, self.categoricals * self.classes).init(device),
            categoricals: self.categoricals,
            classes: self.classes,
            unimix: self.unimix,
        }
    }
}

/// Prior over each object's next latent from that object's hidden state.
#[derive(Module, Debug)]
pub struct ObjectPriorHead {
    ffn: FeedForward,
    logits: Linear,
    categoricals: usize,
    classes: usize,
    unimix: f32,
}

impl ObjectPriorHead {
    /// # Shapes
    /// - `hidden`: `[batch, time, objects, d_model]`
    /// - output: `[batch, time, objects, categoricals, classes]` (log-probabilities)
    pub fn forward(&self, hidden: Tensor<4>) -> Tensor<5> {
        let [b, t, k, _] = hidden.dims();
        let logits = linear(&self.logits, self.ffn.forward(hidden));
        unimix_log_probs(
            logits.reshape([b, t, k, self.categoricals, self.classes]),
            self.unimix,
        )
    }
}

/// Sizes of the visual prior head.
#[derive(Debug, Clone, PartialEq)]
pub struct VisualPriorHeadConfig {
    /// Hidden width D.
    pub d_model: usize,
    /// Categorical variables.
    pub categoricals: usize,
    /// Classes per categorical.
    pub classes: usize,
    /// Uniform mixture weight.
    pub unimix: f32,
}

impl VisualPriorHeadConfig {
    /// Builds the head.
    pub fn init(&self, device: &Device) -> VisualPriorHead {
        VisualPriorHead {
            logits: LinearConfig::new(self.d_model, self.categoricals * self.classes).init(device),
            categoricals: self.categoricals,
            classes: self.classes,
            unimix: self.unimix,
        }
    }
}

/// Prior over the next visual latent from the visual token's hidden state.
#[derive(Module, Debug)]
pub struct VisualPriorHead {
    logits: Linear,
    categoricals: usize,
    classes: usize,
    unimix: f32,
}

impl VisualPriorHead {
    /// # Shapes
    /// - `hidden`: `[batch, time, d_model]`
    /// - output: `[batch, time, categoricals, classes]` (log-probabilities)
    pub fn forward(&self, hidden: Tensor<3>) -> Tensor<4> {
        let [b, t, _] = hidden.dims();
        let logits = linear(&self.logits, hidden);
        unimix_log_probs(
            logits.reshape([b, t, self.categoricals, self.classes]),
            self.unimix,
        )
    }
}

/// Sizes of a query-token head.
#[derive(Debug, Clone, PartialEq)]
pub struct QueryHeadConfig {
    /// Hidden width D.
    pub d_model: usize,
    /// Attention heads.
    pub num_heads: usize,
    /// Feed-forward hidden width.
    pub ffn_hidden: usize,
    /// Dropout.
    pub dropout: f64,
    /// Outputs (255 reward bins, or 1 termination logit).
    pub d_output: usize,
}

impl QueryHeadConfig {
    /// Builds the head.
    pub fn init(&self, device: &Device) -> QueryHead {
        QueryHead {
            query: Initializer::Normal {
                mean: 0.0,
                std: 1.0,
            }
            .init([self.d_model], device),
            block: AttentionBlockConfig {
                d_model: self.d_model,
                num_heads: self.num_heads,
                ffn_hidden: self.ffn_hidden,
                dropout: self.dropout,
            }
            .init(device),
            out: LinearConfig::new(self.d_model, self.d_output).init(device),
            d_model: self.d_model,
        }
    }
}

/// A learned query token prepended to the tokens of one step; one attention block (no mask) runs
/// over them and the query's output is mapped to the head's outputs. Reading all K+1 tokens this
/// way lets reward and termination depend on every object and the frame at once. Off the
/// autodiff device (imagination, acting) the block takes the query as one token shared by every
/// sequence ([`AttentionBlock::forward_shared_query`]): the same outputs, without projecting the
/// query once per sequence or the tokens' unused queries (0.92-0.94 of an imagination's time).
#[derive(Module, Debug)]
pub struct QueryHead {
    query: Param<Tensor<1>>,
    block: AttentionBlock,
    out: Linear,
    d_model: usize,
}

impl QueryHead {
    /// # Shapes
    /// - `hidden`: `[batch, time, slots, d_model]`
    /// - output: `[batch, time, d_output]`
    pub fn forward(&self, hidden: Tensor<4>) -> Tensor<3> {
        let [b, t, n, d] = hidden.dims();
        if !hidden.device().is_autodiff() {
            // Imagination and acting: the query's projections once, not once per sequence.
            let own = self
                .block
                .forward_shared_query(self.query.val(), hidden.reshape([b * t, n, d]));
            return linear(&self.out, own.reshape([b, t, d]));
        }
        let query = self.query.val().reshape([1, 1, d]).expand([b * t, 1, d]);
        let tokens = Tensor::cat(vec![query, hidden.reshape([b * t, n, d])], 1);
        let own = self.block.forward_leading(tokens, 1).reshape([b, t, d]);
        linear(&self.out, own)
    }
}

/// Sizes of an MLP decoder.
#[derive(Debug, Clone, PartialEq)]
pub struct MlpDecoderConfig {
    /// Hidden width D (also the MLP's width, as in the reference).
    pub d_model: usize,
    /// Outputs (255 reward bins, or 1 termination logit).
    pub d_output: usize,
}

impl MlpDecoderConfig {
    /// `(Linear(no bias) -> LayerNorm -> ReLU) x 2 -> Linear`.
    pub fn init(&self, device: &Device) -> MlpDecoder {
        let d = self.d_model;
        MlpDecoder {
            body: Mlp::with_activation(&[d, d, d], Activation::Relu, device),
            out: LinearConfig::new(d, self.d_output).init(device),
        }
    }
}

/// STORM's reward and termination decoders (the reference's `agents/visual`): an MLP on the
/// hidden state of the step's one token.
#[derive(Module, Debug)]
pub struct MlpDecoder {
    body: Mlp,
    out: Linear,
}

impl MlpDecoder {
    /// # Shapes
    /// - `hidden`: `[batch, time, d_model]`
    /// - output: `[batch, time, d_output]`
    pub fn forward(&self, hidden: Tensor<3>) -> Tensor<3> {
        linear(&self.out, self.body.forward(hidden))
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use burn::tensor::Distribution;

    /// Off the autodiff device the head takes the shared-query path; it reads what the block
    /// over `[query, tokens]` reads.
    #[test]
    fn the_inference_path_reads_what_the_whole_block_reads() {
        let device = Device::flex();
        device.seed(8);
        let head = QueryHeadConfig {
            d_model: 16,
            num_heads: 4,
            ffn_hidden: 32,
            dropout: 0.1,
            d_output: 5,
        }
        .init(&device);
        let [b, t, n, d] = [3, 2, 3, 16];
        let hidden = Tensor::<4>::random([b, t, n, d], Distribution::Normal(0.0, 1.0), &device);
        let query = head.query.val().reshape([1, 1, d]).expand([b * t, 1, d]);
        let tokens = Tensor::cat(vec![query, hidden.clone().reshape([b * t, n, d])], 1);
        let whole = linear(
            &head.out,
            head.block.forward_leading(tokens, 1).reshape([b, t, d]),
        );
        let diff = (head.forward(hidden) - whole)
            .abs()
            .max()
            .into_scalar::<f32>();
        assert!(diff < 1e-5, "max abs diff {diff}");
    }

    /// The decoder has the reference's parameters, and its body ends in a ReLU (SiLU would
    /// leave negative values).
    #[test]
    fn the_mlp_decoder_has_storms_shape() {
        let device = Device::flex();
        device.seed(3);
        let decoder = MlpDecoderConfig {
            d_model: 16,
            d_output: 5,
        }
        .init(&device);
        // Two bias-free linears with their norms (gamma, beta), then the output linear.
        assert_eq!(decoder.num_params(), 2 * (16 * 16 + 2 * 16) + 16 * 5 + 5);
        let hidden = Tensor::<3>::random([2, 3, 16], Distribution::Normal(0.0, 1.0), &device);
        let body = decoder.body.forward(hidden.clone());
        assert!(body.clone().min().into_scalar::<f32>() >= 0.0);
        let zeros = body.equal_elem(0.0).int().sum().into_scalar::<i64>();
        assert!(zeros > 0, "no unit was cut at zero");
        assert_eq!(decoder.forward(hidden).dims(), [2, 3, 5]);
    }
}
