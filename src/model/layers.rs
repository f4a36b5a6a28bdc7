//! Small building blocks shared by the VAEs, stems and heads.

use burn::module::Module;
use burn::nn::{Dropout, DropoutConfig, LayerNorm, LayerNormConfig, Linear, LinearConfig};
use burn::tensor::Device;
use burn::tensor::Tensor;

use super::activation::silu;
use super::layer_norm::{layer_norm, layer_norm_silu};
use super::linear::linear;

/// LayerNorm epsilon of the reference's attention and feed-forward blocks.
pub const BLOCK_NORM_EPS: f64 = 1e-6;

/// LayerNorm epsilon everywhere else (torch's and burn's default). burn keeps a module's
/// epsilon private, and the fused kernels of [`layer_norm`](super::layer_norm) need it, so every
/// layer norm is built from one of these two constants.
pub const NORM_EPS: f64 = 1e-5;

/// `Linear(no bias) -> LayerNorm -> SiLU`, the unit of every MLP in the model.
#[derive(Module, Debug)]
pub struct LinearNormSilu {
    linear: Linear,
    norm: LayerNorm,
}

impl LinearNormSilu {
    /// A unit from `d_input` to `d_output` features.
    pub fn new(d_input: usize, d_output: usize, device: &Device) -> Self {
        Self {
            linear: LinearConfig::new(d_input, d_output)
                .with_bias(false)
                .init(device),
            norm: LayerNormConfig::new(d_output)
                .with_epsilon(NORM_EPS)
                .init(device),
        }
    }

    /// # Shapes
    /// - `x`: `[..., d_input]`
    /// - output: `[..., d_output]`
    pub fn forward<const D: usize>(&self, x: Tensor<D>) -> Tensor<D> {
        layer_norm_silu(&self.norm, NORM_EPS, linear(&self.linear, x))
    }
}

/// A stack of [`LinearNormSilu`] units through the given widths (`widths[0]` is the input).
#[derive(Module, Debug)]
pub struct Mlp {
    layers: Vec<LinearNormSilu>,
}

impl Mlp {
    /// `widths = [in, h1, ..., out]`; one unit per consecutive pair.
    pub fn new(widths: &[usize], device: &Device) -> Self {
        assert!(
            widths.len() >= 2,
            "an MLP needs an input and an output width"
        );
        Self {
            layers: widths
                .windows(2)
                .map(|w| LinearNormSilu::new(w[0], w[1], device))
                .collect(),
        }
    }

    /// # Shapes
    /// - `x`: `[..., widths[0]]`
    /// - output: `[..., widths.last()]`
    pub fn forward<const D: usize>(&self, x: Tensor<D>) -> Tensor<D> {
        self.layers.iter().fold(x, |x, layer| layer.forward(x))
    }
}

/// Post-norm residual feed-forward block: `LN(x + dropout(W2 silu(W1 x)))`.
#[derive(Module, Debug)]
pub struct FeedForward {
    w1: Linear,
    w2: Linear,
    dropout: Dropout,
    norm: LayerNorm,
}

impl FeedForward {
    /// A block of width `d_model` with `d_hidden` hidden units.
    pub fn new(d_model: usize, d_hidden: usize, dropout: f64, device: &Device) -> Self {
        Self {
            w1: LinearConfig::new(d_model, d_hidden).init(device),
            w2: LinearConfig::new(d_hidden, d_model).init(device),
            dropout: DropoutConfig::new(dropout).init(),
            norm: LayerNormConfig::new(d_model)
                .with_epsilon(BLOCK_NORM_EPS)
                .init(device),
        }
    }

    /// # Shapes
    /// - `x`: `[..., d_model]`
    /// - output: `[..., d_model]`
    pub fn forward<const D: usize>(&self, x: Tensor<D>) -> Tensor<D> {
        let y = self
            .dropout
            .forward(linear(&self.w2, silu(linear(&self.w1, x.clone()))));
        layer_norm(&self.norm, BLOCK_NORM_EPS, x + y)
    }
}
