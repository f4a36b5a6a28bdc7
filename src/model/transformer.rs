//! The spatial-temporal transformer and its key/value cache.
//!
//! Each layer runs a spatial block (attention across the tokens of one step) and then a temporal
//! block (causal attention along each token slot's own stream of steps). Without spatial blocks
//! (STORM's backbone, [`SpatialTemporalTransformerConfig::spatial`]) it is a plain causal
//! transformer over each slot's stream. Blocks are post-norm, as
//! in the STORM reference, so a step's output depends only on the inputs of that step and earlier
//! ones. That is what makes the cache exact: the temporal blocks keep the projected keys and
//! values of every step seen so far, and a new step projects only its own tokens and attends over
//! the kept ones.

use burn::module::{Module, Param};
use burn::nn::{
    Dropout, DropoutConfig, Initializer, LayerNorm, LayerNormConfig, Linear, LinearConfig,
};
use burn::tensor::{Device, Tensor, TensorData};

use super::kernels::activation::softmax;
use super::kernels::decode_attention::decode_attention;
use super::kernels::layer_norm::layer_norm;
use super::kernels::linear::{linear, linear_columns};
use super::layers::{BLOCK_NORM_EPS, FeedForward};

/// Added to attention scores of masked positions; far below any real score, yet finite so that
/// a fully masked row could never turn into NaN.
const MASKED_SCORE: f32 = -1e9;

/// Sizes of one attention block.
#[derive(Debug, Clone, PartialEq)]
pub struct AttentionBlockConfig {
    /// Token width.
    pub d_model: usize,
    /// Attention heads (must divide `d_model`).
    pub num_heads: usize,
    /// Feed-forward hidden width.
    pub ffn_hidden: usize,
    /// Dropout on attention weights, the attention output and the feed-forward output.
    pub dropout: f64,
}

impl AttentionBlockConfig {
    /// Builds the block.
    pub fn init(&self, device: &Device) -> AttentionBlock {
        assert!(
            self.num_heads > 0 && self.d_model.is_multiple_of(self.num_heads),
            "num_heads ({}) must divide d_model ({})",
            self.num_heads,
            self.d_model
        );
        let d = self.d_model;
        AttentionBlock {
            // One fused projection: a single matmul instead of three.
            qkv: LinearConfig::new(d, 3 * d).with_bias(false).init(device),
            out: LinearConfig::new(d, d).with_bias(false).init(device),
            attn_dropout: DropoutConfig::new(self.dropout).init(),
            out_dropout: DropoutConfig::new(self.dropout).init(),
            norm: LayerNormConfig::new(d)
                .with_epsilon(BLOCK_NORM_EPS)
                .init(device),
            ffn: FeedForward::new(d, self.ffn_hidden, self.dropout, device),
            d_model: d,
            num_heads: self.num_heads,
        }
    }
}

/// Post-norm multi-head self-attention followed by a post-norm feed-forward block.
#[derive(Module, Debug)]
pub struct AttentionBlock {
    qkv: Linear,
    out: Linear,
    attn_dropout: Dropout,
    out_dropout: Dropout,
    norm: LayerNorm,
    ffn: FeedForward,
    d_model: usize,
    num_heads: usize,
}

/// Keys and values of one attention block: `[sequences, heads, positions, head_dim]` each.
pub type KeyValues = (Tensor<4>, Tensor<4>);

impl AttentionBlock {
    /// Self-attention within each sequence.
    ///
    /// # Shapes
    /// - `x`: `[sequences, len, d_model]`
    /// - `mask_bias`: `[len, len]`, added to the scores (0 or a large negative number)
    /// - output: `[sequences, len, d_model]`
    pub fn forward(&self, x: Tensor<3>, mask_bias: Option<Tensor<2>>) -> Tensor<3> {
        let [_, len, d] = x.dims();
        if len == 1 && mask_bias.is_none() && !x.device().is_autodiff() {
            // A single position (the spatial block over the visual-only model's one token)
            // attends only to itself: its softmax weight is exactly 1, and off the autodiff
            // device no dropout applies to it, so the attention's output is the position's
            // value. Only the value part of the projection is computed: no queries, keys,
            // scores or head split (about a third of a 512-row block's 5 ms in imagination).
            let v = linear_columns(&self.qkv, x.clone(), 2 * d..3 * d);
            return self.output(x, v);
        }
        self.forward_with_cache(x, |k, v| (k, v), mask_bias)
    }

    /// Self-attention of `len` new positions over earlier keys/values followed by their own:
    /// `store` takes the new positions' keys and values and returns those of every position to
    /// attend over (earlier and new), as a cache holds them.
    ///
    /// # Shapes
    /// - `x`: `[sequences, len, d_model]`
    /// - `store`: takes `[sequences, heads, len, head_dim]` twice, returns
    ///   `[sequences, heads, past_len + len, head_dim]` twice
    /// - `mask_bias`: `[len, past_len + len]`
    /// - output: `[sequences, len, d_model]`
    pub fn forward_with_cache(
        &self,
        x: Tensor<3>,
        store: impl FnOnce(Tensor<4>, Tensor<4>) -> KeyValues,
        mask_bias: Option<Tensor<2>>,
    ) -> Tensor<3> {
        let (q, k, v) = self.project(x.clone());
        let (k, v) = store(k, v);
        self.attend(x, q, k, v, mask_bias)
    }

    /// Outputs of the first `n_out` positions only, each attending over all positions (no
    /// mask). Equal to `forward(x, None)` cut to those positions, without the query,
    /// output-projection and feed-forward work for the others; a query-token head reads one.
    ///
    /// # Shapes
    /// - `x`: `[sequences, len, d_model]`
    /// - output: `[sequences, n_out, d_model]`
    pub fn forward_leading(&self, x: Tensor<3>, n_out: usize) -> Tensor<3> {
        let [s, l, d] = x.dims();
        assert!(n_out <= l, "{n_out} outputs asked of {l} positions");
        let (q, k, v) = self.project(x.clone());
        let h = self.num_heads;
        let q = q.slice([0..s, 0..h, 0..n_out]);
        self.attend(x.slice([0..s, 0..n_out, 0..d]), q, k, v, None)
    }

    /// [`forward_leading`](Self::forward_leading)`(cat([query, tokens]), 1)` for one `query` shared
    /// by every sequence (a query-token head's learned token), off the autodiff device: the
    /// query's projections are computed once instead of once per sequence, the tokens' queries
    /// not at all, and its scores and weighted sum are per-head dot products and sums instead
    /// of one tiny matmul per sequence and head. The same products up to their rounding.
    ///
    /// # Shapes
    /// - `query`: `[d_model]`
    /// - `tokens`: `[sequences, len, d_model]`
    /// - output: `[sequences, 1, d_model]`
    ///
    /// # Panics
    /// On the autodiff device, where this path would skip the attention weights' dropout.
    pub fn forward_shared_query(&self, query: Tensor<1>, tokens: Tensor<3>) -> Tensor<3> {
        assert!(
            !tokens.device().is_autodiff(),
            "forward_shared_query runs off the autodiff device only"
        );
        let [s, n, d] = tokens.dims();
        let (h, dk) = (self.num_heads, d / self.num_heads);
        let scale = 1.0 / (dk as f32).sqrt();
        let own = linear(&self.qkv, query.clone().reshape([1, d]));
        let q = own.clone().slice([0..1, 0..d]).reshape([1, 1, h, dk]);
        let k0 = own.clone().slice([0..1, d..2 * d]).reshape([1, 1, h, dk]);
        let v0 = own.slice([0..1, 2 * d..3 * d]).reshape([1, 1, h, dk]);
        let kv = linear_columns(&self.qkv, tokens, d..3 * d);
        let k = kv.clone().slice([0..s, 0..n, 0..d]).reshape([s, n, h, dk]);
        let v = kv.slice([0..s, 0..n, d..2 * d]).reshape([s, n, h, dk]);
        // Scores `[s, 1 + n, h]`: the query's own, the same for every sequence, then the tokens'.
        let own_score = (q.clone() * k0)
            .sum_dim(3)
            .reshape([1, 1, h])
            .expand([s, 1, h]);
        let scores = (k * q).sum_dim(3).reshape([s, n, h]);
        let scores = Tensor::cat(vec![own_score, scores], 1).mul_scalar(scale);
        let weights = softmax(scores.swap_dims(1, 2)).swap_dims(1, 2);
        let w0 = weights
            .clone()
            .slice([0..s, 0..1, 0..h])
            .reshape([s, 1, h, 1]);
        let wt = weights.slice([0..s, 1..1 + n, 0..h]).reshape([s, n, h, 1]);
        let context = (w0 * v0 + (wt * v).sum_dim(1)).reshape([s, 1, d]);
        let residual = query.reshape([1, 1, d]).expand([s, 1, d]);
        self.output(residual, context)
    }

    /// One new position per sequence over the positions `store` holds (incremental decoding
    /// off the autodiff device): `store` takes the new keys and values and returns the whole
    /// cache buffers and how many positions they hold. On flex the attention is one fused pass
    /// over the buffers in place ([`decode_attention`]); elsewhere burn's ops over the held
    /// positions, as [`forward_with_cache`](Self::forward_with_cache) runs them.
    ///
    /// # Shapes
    /// - `x`: `[sequences, 1, d_model]`
    /// - `store`: takes `[sequences, heads, 1, head_dim]` twice, returns
    ///   `[sequences, heads, capacity, head_dim]` twice and the positions held
    /// - output: `[sequences, 1, d_model]`
    pub fn forward_decode(
        &self,
        x: Tensor<3>,
        store: impl FnOnce(Tensor<4>, Tensor<4>) -> (Tensor<4>, Tensor<4>, usize),
    ) -> Tensor<3> {
        let [s, l, d] = x.dims();
        assert_eq!(l, 1, "decoding takes one new position per sequence");
        let qkv = linear(&self.qkv, x.clone());
        let k = self.split_heads(qkv.clone().slice([0..s, 0..l, d..2 * d]));
        let v = self.split_heads(qkv.clone().slice([0..s, 0..l, 2 * d..3 * d]));
        let (keys, values, len) = store(k, v);
        if let Some(context) = decode_attention(&qkv, &keys, &values, len) {
            return self.output(x, context);
        }
        let q = self.split_heads(qkv.slice([0..s, 0..l, 0..d]));
        let held = [0..s, 0..self.num_heads, 0..len, 0..d / self.num_heads];
        self.attend(x, q, keys.slice(held.clone()), values.slice(held), None)
    }

    /// Queries, keys and values, `[sequences, heads, len, head_dim]` each.
    fn project(&self, x: Tensor<3>) -> (Tensor<4>, Tensor<4>, Tensor<4>) {
        let [_, _, d] = x.dims();
        assert_eq!(
            d, self.d_model,
            "attention input has width {d}, expected {}",
            self.d_model
        );
        let mut qkv = linear(&self.qkv, x).chunk(3, 2);
        let v = self.split_heads(qkv.pop().unwrap());
        let k = self.split_heads(qkv.pop().unwrap());
        let q = self.split_heads(qkv.pop().unwrap());
        (q, k, v)
    }

    /// `[sequences, len, d_model]` as `[sequences, heads, len, head_dim]`.
    fn split_heads(&self, t: Tensor<3>) -> Tensor<4> {
        let [s, l, d] = t.dims();
        let h = self.num_heads;
        t.reshape([s, l, h, d / h]).swap_dims(1, 2)
    }

    /// Attention of `q` over `k`/`v`, output projection, residual with `residual`, norm and
    /// feed-forward.
    fn attend(
        &self,
        residual: Tensor<3>,
        q: Tensor<4>,
        k: Tensor<4>,
        v: Tensor<4>,
        mask_bias: Option<Tensor<2>>,
    ) -> Tensor<3> {
        let [s, h, l, dk] = q.dims();
        let total = k.dims()[2];
        let mut scores = q.matmul(k.swap_dims(2, 3)).div_scalar((dk as f32).sqrt());
        if let Some(bias) = mask_bias {
            assert_eq!(
                bias.dims(),
                [l, total],
                "attention mask does not fit the positions"
            );
            scores = scores + bias.reshape([1, 1, l, total]);
        }
        let weights = self.attn_dropout.forward(softmax(scores));
        let context = weights.matmul(v).swap_dims(1, 2).reshape([s, l, h * dk]);
        self.output(residual, context)
    }

    /// Output projection of the attention's `context`, residual with `residual`, norm and
    /// feed-forward.
    ///
    /// # Shapes
    /// - `residual`, `context`, output: `[sequences, len, d_model]`
    fn output(&self, residual: Tensor<3>, context: Tensor<3>) -> Tensor<3> {
        let y = self.out_dropout.forward(linear(&self.out, context));
        self.ffn
            .forward(layer_norm(&self.norm, BLOCK_NORM_EPS, residual + y))
    }
}

/// Scores bias for `len` new positions starting at absolute position `offset`, attending to all
/// `offset + len` positions: position `offset + i` may see `j <= offset + i`.
///
/// # Shapes
/// - output: `[len, offset + len]`
pub fn causal_mask_bias(len: usize, offset: usize, device: &Device) -> Tensor<2> {
    let total = offset + len;
    let values: Vec<f32> = (0..len)
        .flat_map(|i| (0..total).map(move |j| if j <= offset + i { 0.0 } else { MASKED_SCORE }))
        .collect();
    Tensor::from_data(TensorData::new(values, [len, total]), device)
}

/// Sizes of the sequence model.
#[derive(Debug, Clone, PartialEq)]
pub struct SpatialTemporalTransformerConfig {
    /// Token width D.
    pub d_model: usize,
    /// Number of [spatial, temporal] layer pairs (of temporal blocks, without spatial ones).
    pub num_layers: usize,
    /// Attention heads.
    pub num_heads: usize,
    /// Feed-forward hidden width.
    pub ffn_hidden: usize,
    /// Dropout.
    pub dropout: f64,
    /// Steps covered by the learned temporal embedding.
    pub max_seq_len: usize,
    /// Tokens per step (K objects and/or one visual token).
    pub num_slots: usize,
    /// Whether each layer starts with a spatial block, and the tokens get a learned slot
    /// embedding (OC-STORM). Without them the slots' streams never meet: STORM's backbone, a
    /// 1-D (step) position embedding and temporal blocks only.
    pub spatial: bool,
}

impl SpatialTemporalTransformerConfig {
    /// Builds the transformer.
    pub fn init(&self, device: &Device) -> SpatialTemporalTransformer {
        let block = AttentionBlockConfig {
            d_model: self.d_model,
            num_heads: self.num_heads,
            ffn_hidden: self.ffn_hidden,
            dropout: self.dropout,
        };
        // Learned embeddings start as N(0, 1), like torch.nn.Embedding in the reference.
        let embedding = Initializer::Normal {
            mean: 0.0,
            std: 1.0,
        };
        SpatialTemporalTransformer {
            spatial_embedding: self
                .spatial
                .then(|| embedding.init([self.num_slots, self.d_model], device)),
            temporal_embedding: embedding.init([self.max_seq_len, self.d_model], device),
            input_norm: LayerNormConfig::new(self.d_model)
                .with_epsilon(BLOCK_NORM_EPS)
                .init(device),
            layers: (0..self.num_layers)
                .map(|_| SpatialTemporalLayer {
                    spatial: self.spatial.then(|| block.init(device)),
                    temporal: block.init(device),
                })
                .collect(),
            d_model: self.d_model,
            num_slots: self.num_slots,
            max_seq_len: self.max_seq_len,
        }
    }
}

/// One spatial block (if the transformer has them) and one temporal block.
#[derive(Module, Debug)]
pub struct SpatialTemporalLayer {
    spatial: Option<AttentionBlock>,
    temporal: AttentionBlock,
}

/// Learned slot and step embeddings, an input LayerNorm and the layer stack.
#[derive(Module, Debug)]
pub struct SpatialTemporalTransformer {
    spatial_embedding: Option<Param<Tensor<2>>>,
    temporal_embedding: Param<Tensor<2>>,
    input_norm: LayerNorm,
    layers: Vec<SpatialTemporalLayer>,
    d_model: usize,
    num_slots: usize,
    max_seq_len: usize,
}

/// Keys and values of every temporal block for the steps seen so far, per token stream.
///
/// The spatial blocks run within one step and need no cache. Incremental decoding writes each
/// step's keys and values in place into buffers sized for `max_seq_len` steps, allocated on the
/// first step: appending by concatenation would copy the whole cache every step.
#[derive(Debug, Clone)]
pub struct KvCache {
    /// Per layer: keys and values `[sequences, heads, capacity, head_dim]`, the first `len`
    /// positions written.
    layers: Vec<Option<KeyValues>>,
    len: usize,
    room: Room,
}

/// What a [`KvCache`] allocates on its first step.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum Room {
    /// Buffers for the transformer's `max_seq_len` steps (incremental decoding).
    MaxSeqLen,
    /// Buffers for this many steps in all (incremental decoding of a known length).
    Steps(usize),
    /// No buffers: the keys and values of one full causal pass, where nothing follows.
    OnePass,
}

impl KvCache {
    /// An empty cache for a transformer with `num_layers` layers, for incremental decoding of
    /// up to the transformer's `max_seq_len` steps.
    pub fn new(num_layers: usize) -> Self {
        Self {
            layers: vec![None; num_layers],
            len: 0,
            room: Room::MaxSeqLen,
        }
    }

    /// An empty cache for incremental decoding of at most `steps` steps in all. Imagination
    /// knows its length (context + horizon, 20 in the reference) and the buffers are zeroed
    /// when allocated: sized for `max_seq_len` (64) they had been 400 MB per imagination of
    /// 512 trajectories, most of it never written.
    pub fn with_capacity(num_layers: usize, steps: usize) -> Self {
        Self {
            room: Room::Steps(steps),
            ..Self::new(num_layers)
        }
    }

    /// A cache for one causal pass over whole sequences with nothing appended after it
    /// (training, the acting step): it holds that pass's keys and values as they are, with no
    /// buffer to copy them into.
    pub fn single_pass(num_layers: usize) -> Self {
        Self {
            room: Room::OnePass,
            ..Self::new(num_layers)
        }
    }

    /// Number of steps held.
    pub fn len(&self) -> usize {
        self.len
    }

    /// Whether no step is held yet.
    pub fn is_empty(&self) -> bool {
        self.len == 0
    }

    /// Keys and values of layer `layer`, `[batch * slots, heads, steps, head_dim]` each.
    pub fn layer(&self, layer: usize) -> Option<KeyValues> {
        let (k, v) = self.layers.get(layer).and_then(Option::as_ref)?;
        let [s, h, _, dk] = k.dims();
        let held = [0..s, 0..h, 0..self.len, 0..dk];
        Some((k.clone().slice(held.clone()), v.clone().slice(held)))
    }

    /// The same cache with every tensor cut from the autodiff graph.
    pub fn detach(self) -> Self {
        Self {
            layers: self
                .layers
                .into_iter()
                .map(|kv| kv.map(|(k, v)| (k.detach(), v.detach())))
                .collect(),
            len: self.len,
            room: self.room,
        }
    }

    /// Writes `k`, `v` of `t` new steps of one layer after the `len` held ones and returns the
    /// keys and values of all `len + t` steps; `max_seq_len` is the room made where the cache
    /// was not given a capacity.
    fn append(
        &mut self,
        layer: usize,
        k: Tensor<4>,
        v: Tensor<4>,
        max_seq_len: usize,
    ) -> KeyValues {
        let (ck, cv, held) = self.append_buffers(layer, k, v, max_seq_len);
        let [s, h, _, dk] = ck.dims();
        let held = [0..s, 0..h, 0..held, 0..dk];
        (ck.slice(held.clone()), cv.slice(held))
    }

    /// [`append`](Self::append), returning the whole buffers and the positions they hold (for
    /// the fused decode attention, which reads them in place).
    fn append_buffers(
        &mut self,
        layer: usize,
        k: Tensor<4>,
        v: Tensor<4>,
        max_seq_len: usize,
    ) -> (Tensor<4>, Tensor<4>, usize) {
        let [s, h, t, dk] = k.dims();
        let start = self.len;
        let capacity = match self.room {
            Room::Steps(steps) => steps,
            Room::MaxSeqLen | Room::OnePass => max_seq_len,
        };
        assert!(
            start + t <= capacity,
            "the cache has room for {capacity} steps, {} are asked",
            start + t
        );
        let slot = &mut self.layers[layer];
        let (ck, cv) = match slot.take() {
            None if self.room == Room::OnePass => (k, v),
            None => {
                let device = k.device();
                let empty = || Tensor::<4>::zeros([s, h, capacity, dk], &device);
                let at = [0..s, 0..h, 0..t, 0..dk];
                (
                    empty().slice_assign(at.clone(), k),
                    empty().slice_assign(at, v),
                )
            }
            Some((pk, pv)) => {
                assert_eq!(
                    pk.dims()[0],
                    s,
                    "cached keys belong to {} sequences, not {s}",
                    pk.dims()[0]
                );
                assert!(
                    pk.dims()[2] >= start + t,
                    "the cache holds {} steps, {} are asked",
                    pk.dims()[2],
                    start + t
                );
                // In place while the buffers have no other owner (the views below are gone
                // by the next step).
                let at = [0..s, 0..h, start..start + t, 0..dk];
                (pk.slice_assign(at.clone(), k), pv.slice_assign(at, v))
            }
        };
        *slot = Some((ck.clone(), cv.clone()));
        (ck, cv, start + t)
    }
}

impl SpatialTemporalTransformer {
    /// Number of layer pairs.
    pub fn num_layers(&self) -> usize {
        self.layers.len()
    }

    /// A causal pass over whole sequences.
    ///
    /// # Shapes
    /// - `tokens`: `[batch, time, slots, d_model]`
    /// - output: `[batch, time, slots, d_model]`
    pub fn forward(&self, tokens: Tensor<4>) -> Tensor<4> {
        self.forward_cached(tokens, &mut KvCache::single_pass(self.layers.len()))
    }

    /// A causal pass over `time` new steps that follow the steps held in `cache`; their keys and
    /// values are appended to it. With an empty cache this is [`forward`](Self::forward); with one
    /// step at a time it is incremental decoding, and the two agree.
    ///
    /// # Shapes
    /// - `tokens`: `[batch, time, slots, d_model]`
    /// - output: `[batch, time, slots, d_model]`
    ///
    /// # Panics
    /// If the shapes do not fit the model or the cache, or if the cache plus the new steps run
    /// past `max_seq_len`.
    pub fn forward_cached(&self, tokens: Tensor<4>, cache: &mut KvCache) -> Tensor<4> {
        let [b, t, n, d] = tokens.dims();
        assert_eq!(
            [n, d],
            [self.num_slots, self.d_model],
            "transformer input must have {} slots of width {}",
            self.num_slots,
            self.d_model
        );
        assert_eq!(
            cache.layers.len(),
            self.layers.len(),
            "cache made for another transformer"
        );
        let offset = cache.len;
        assert!(
            offset + t <= self.max_seq_len,
            "{offset} cached + {t} new steps exceed max_seq_len {}",
            self.max_seq_len
        );
        let device = tokens.device();
        let temporal = self
            .temporal_embedding
            .val()
            .slice(offset..offset + t)
            .reshape([1, t, 1, d]);
        let embedded = match &self.spatial_embedding {
            Some(spatial) => tokens + spatial.val().reshape([1, 1, n, d]) + temporal,
            None => tokens + temporal,
        };
        let mut x = layer_norm(&self.input_norm, BLOCK_NORM_EPS, embedded);

        // A single new step may see every cached step: no mask needed.
        let mask = (t > 1).then(|| causal_mask_bias(t, offset, &device));
        for (i, layer) in self.layers.iter().enumerate() {
            if let Some(spatial) = &layer.spatial {
                x = spatial
                    .forward(x.reshape([b * t, n, d]), None)
                    .reshape([b, t, n, d]);
            }
            let streams = x.swap_dims(1, 2).reshape([b * n, t, d]);
            let y = if t == 1 && !device.is_autodiff() {
                layer.temporal.forward_decode(streams, |k, v| {
                    cache.append_buffers(i, k, v, self.max_seq_len)
                })
            } else {
                layer.temporal.forward_with_cache(
                    streams,
                    |k, v| cache.append(i, k, v, self.max_seq_len),
                    mask.clone(),
                )
            };
            x = y.reshape([b, n, t, d]).swap_dims(1, 2);
        }
        cache.len += t;
        x
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use burn::tensor::Distribution;

    fn config() -> SpatialTemporalTransformerConfig {
        SpatialTemporalTransformerConfig {
            d_model: 16,
            num_layers: 2,
            num_heads: 4,
            ffn_hidden: 32,
            dropout: 0.1,
            max_seq_len: 12,
            num_slots: 3,
            spatial: true,
        }
    }

    fn max_abs_diff(a: Tensor<4>, b: Tensor<4>) -> f32 {
        (a - b).abs().max().into_scalar::<f32>()
    }

    /// An attention block of width 16 with 4 heads, the tests' size.
    fn small_block(device: &Device) -> AttentionBlock {
        AttentionBlockConfig {
            d_model: 16,
            num_heads: 4,
            ffn_hidden: 32,
            dropout: 0.1,
        }
        .init(device)
    }

    #[test]
    fn mask_bias_is_causal_with_offset() {
        let device = Device::flex();
        let m = causal_mask_bias(2, 3, &device)
            .into_data()
            .try_to_vec::<f32>()
            .unwrap();
        let allowed: Vec<bool> = m.iter().map(|v| *v == 0.0).collect();
        assert_eq!(
            allowed,
            vec![true, true, true, true, false, true, true, true, true, true]
        );
    }

    /// Decoding one position over a cache's buffers (the fused pass on flex) gives what the
    /// block over the held keys and values gives, for a cache just started and one with room
    /// left after the held positions.
    #[test]
    fn decoding_over_the_cache_buffers_matches_the_block() {
        let device = Device::flex();
        device.seed(9);
        let block = small_block(&device);
        let (s, h, dk, cap) = (19, 4, 4, 7);
        for held in [0, 3, 6] {
            let random =
                || Tensor::<4>::random([s, h, cap, dk], Distribution::Normal(0.0, 1.0), &device);
            let (keys, values) = (random(), random());
            let x = Tensor::<3>::random([s, 1, 16], Distribution::Normal(0.0, 1.0), &device);
            let before = [0..s, 0..h, 0..held, 0..dk];
            let (pk, pv) = (
                keys.clone().slice(before.clone()),
                values.clone().slice(before),
            );
            let whole = block.forward_with_cache(
                x.clone(),
                |k, v| (Tensor::cat(vec![pk, k], 2), Tensor::cat(vec![pv, v], 2)),
                None,
            );
            let at = [0..s, 0..h, held..held + 1, 0..dk];
            let decoded = block.forward_decode(x, |k, v| {
                (
                    keys.slice_assign(at.clone(), k),
                    values.slice_assign(at, v),
                    held + 1,
                )
            });
            let diff = (whole - decoded).abs().max().into_scalar::<f32>();
            assert!(diff < 1e-5, "{held} held: max abs diff {diff}");
        }
    }

    /// One query shared by every sequence, off the autodiff device, gives what the leading
    /// output of the block over `[query, tokens]` gives.
    #[test]
    fn a_shared_query_matches_the_leading_output() {
        let device = Device::flex();
        device.seed(5);
        let block = small_block(&device);
        let query = Tensor::<1>::random([16], Distribution::Normal(0.0, 1.0), &device);
        for (s, n) in [(7, 1), (5, 3)] {
            let tokens = Tensor::<3>::random([s, n, 16], Distribution::Normal(0.0, 1.0), &device);
            let all = Tensor::cat(
                vec![
                    query.clone().reshape([1, 1, 16]).expand([s, 1, 16]),
                    tokens.clone(),
                ],
                1,
            );
            let leading = block.forward_leading(all, 1);
            let shared = block.forward_shared_query(query.clone(), tokens);
            assert_eq!(shared.dims(), [s, 1, 16]);
            let diff = (leading - shared).abs().max().into_scalar::<f32>();
            assert!(diff < 1e-5, "{s} x {n}: max abs diff {diff}");
        }
    }

    #[test]
    fn leading_outputs_match_the_full_block() {
        let device = Device::flex();
        device.seed(4);
        let block = small_block(&device);
        let x = Tensor::<3>::random([5, 4, 16], Distribution::Normal(0.0, 1.0), &device);
        let full = block.forward(x.clone(), None).slice([0..5, 0..1]);
        let leading = block.forward_leading(x, 1);
        assert_eq!(leading.dims(), [5, 1, 16]);
        let diff = (full - leading).abs().max().into_scalar::<f32>();
        assert!(diff < 1e-5, "max abs diff {diff}");
    }

    /// A block over a single position (off the autodiff device: only the value product) gives
    /// what the whole attention gives, its weight being exactly 1; on the autodiff device the
    /// block runs the whole attention, so every projection still gets its gradient.
    #[test]
    fn a_single_position_block_matches_the_whole_attention() {
        let device = Device::flex();
        device.seed(6);
        let block = small_block(&device);
        for rows in [2, 9] {
            let x = Tensor::<3>::random([rows, 1, 16], Distribution::Normal(0.0, 1.0), &device);
            let short = block.forward(x.clone(), None);
            let whole = block.forward_with_cache(x, |k, v| (k, v), None);
            let diff = (short - whole).abs().max().into_scalar::<f32>();
            assert!(diff < 1e-6, "{rows} rows: max abs diff {diff}");
        }
        let train = Device::flex().autodiff();
        let block = AttentionBlockConfig {
            d_model: 16,
            num_heads: 4,
            ffn_hidden: 32,
            dropout: 0.0,
        }
        .init(&train);
        let x = Tensor::<3>::random([9, 1, 16], Distribution::Normal(0.0, 1.0), &train);
        let grads = block.forward(x, None).sum().backward();
        assert!(
            block.qkv.weight.grad(&grads).is_some(),
            "the projection got no gradient on the training device"
        );
    }

    #[test]
    fn cached_decoding_matches_full_causal_pass() {
        // Inference device: dropout is off.
        let device = Device::flex();
        device.seed(7);
        let model = config().init(&device);
        let tokens = Tensor::<4>::random([2, 7, 3, 16], Distribution::Normal(0.0, 1.0), &device);
        let full = model.forward(tokens.clone());

        let mut cache = KvCache::new(model.num_layers());
        let incremental = decode(&model, &tokens, 3, &mut cache);
        assert_eq!(cache.len(), 7);
        // Keys and values are kept per token stream (batch x slots), per head, per step.
        let (k, v) = cache.layer(1).unwrap();
        assert_eq!(k.dims(), [2 * 3, 4, 7, 4]);
        // Written in place into buffers with room for max_seq_len steps.
        let buffer = cache.layers[1].as_ref().unwrap().0.dims();
        assert_eq!(buffer[2], model.max_seq_len);
        assert_eq!(v.dims(), [2 * 3, 4, 7, 4]);
        let diff = max_abs_diff(full.clone(), incremental);
        assert!(diff < 1e-4, "max abs diff {diff}");

        // The future must not leak into the past: changing step 5 leaves steps 0..5 unchanged.
        let mut changed = tokens.clone();
        changed = changed.slice_assign(
            [0..2, 5..6],
            Tensor::random([2, 1, 3, 16], Distribution::Normal(0.0, 1.0), &device),
        );
        let other = model.forward(changed);
        let early = max_abs_diff(
            full.clone().slice([0..2, 0..5]),
            other.clone().slice([0..2, 0..5]),
        );
        assert!(early < 1e-5, "causality broken: {early}");
        let late = max_abs_diff(full.slice([0..2, 5..7]), other.slice([0..2, 5..7]));
        assert!(late > 1e-3, "step 5 did not change the output");
    }

    /// STORM's backbone: no spatial blocks or slot embedding, so the slots' streams never meet,
    /// and the cache still matches the full pass.
    #[test]
    fn without_spatial_blocks_the_streams_stay_apart_and_the_cache_is_exact() {
        let device = Device::flex();
        device.seed(11);
        let with = config().init(&device);
        let model = SpatialTemporalTransformerConfig {
            spatial: false,
            ..config()
        }
        .init(&device);
        let block = small_block(&device).num_params();
        assert_eq!(
            with.num_params() - model.num_params(),
            model.num_layers() * block + 3 * 16,
            "the spatial blocks and the slot embedding should be gone"
        );

        let tokens = Tensor::<4>::random([2, 6, 3, 16], Distribution::Normal(0.0, 1.0), &device);
        let full = model.forward(tokens.clone());
        let mut cache = KvCache::with_capacity(model.num_layers(), 6);
        let incremental = decode(&model, &tokens, 2, &mut cache);
        let diff = max_abs_diff(full.clone(), incremental);
        assert!(diff < 1e-4, "max abs diff {diff}");

        // Slot 2 changed at every step: slots 0 and 1 read nothing of it.
        let changed = tokens.clone().slice_assign(
            [0..2, 0..6, 2..3],
            Tensor::random([2, 6, 1, 16], Distribution::Normal(0.0, 1.0), &device),
        );
        let other = model.forward(changed.clone());
        let kept = max_abs_diff(
            full.clone().slice([0..2, 0..6, 0..2]),
            other.clone().slice([0..2, 0..6, 0..2]),
        );
        assert!(kept < 1e-6, "a stream read another slot: {kept}");
        let moved = max_abs_diff(
            full.slice([0..2, 0..6, 2..3]),
            other.slice([0..2, 0..6, 2..3]),
        );
        assert!(moved > 1e-3, "the changed slot did not change");
        // With spatial blocks the same change reaches the other slots.
        let a = with.forward(tokens).slice([0..2, 0..6, 0..2]);
        let b = with.forward(changed).slice([0..2, 0..6, 0..2]);
        assert!(
            max_abs_diff(a, b) > 1e-3,
            "the spatial blocks mixed nothing"
        );
    }

    /// `tokens` through `model` as decoding runs: the first `first` steps in one pass, then one
    /// step at a time, all into `cache`; the outputs concatenated along time.
    fn decode(
        model: &SpatialTemporalTransformer,
        tokens: &Tensor<4>,
        first: usize,
        cache: &mut KvCache,
    ) -> Tensor<4> {
        let [b, t, _, _] = tokens.dims();
        let mut parts = vec![model.forward_cached(tokens.clone().slice([0..b, 0..first]), cache)];
        for step in first..t {
            let one = tokens.clone().slice([0..b, step..step + 1]);
            parts.push(model.forward_cached(one, cache));
        }
        Tensor::cat(parts, 1)
    }

    #[test]
    fn a_cache_sized_for_its_steps_decodes_the_same_and_refuses_more() {
        let device = Device::flex();
        device.seed(8);
        let model = config().init(&device);
        let tokens = Tensor::<4>::random([2, 6, 3, 16], Distribution::Normal(0.0, 1.0), &device);
        let full = model.forward(tokens.clone());
        let mut cache = KvCache::with_capacity(model.num_layers(), 6);
        let incremental = decode(&model, &tokens, 2, &mut cache);
        // Buffers of exactly the asked steps, not max_seq_len.
        assert_eq!(cache.layers[0].as_ref().unwrap().0.dims()[2], 6);
        let diff = max_abs_diff(full, incremental);
        assert!(diff < 1e-4, "max abs diff {diff}");
        let next = tokens.slice([0..2, 5..6]);
        let more = std::panic::catch_unwind(std::panic::AssertUnwindSafe(|| {
            model.forward_cached(next, &mut cache)
        }));
        let message = more.unwrap_err();
        let text = message
            .downcast_ref::<String>()
            .cloned()
            .unwrap_or_default();
        assert!(text.contains("room for 6 steps, 7 are asked"), "{text}");
    }
}
