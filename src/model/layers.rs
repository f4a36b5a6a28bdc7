//! Small building blocks shared by the VAEs, stems and heads.

use burn::module::Module;
use burn::nn::{Dropout, DropoutConfig, LayerNorm, LayerNormConfig, Linear, LinearConfig};
use burn::tensor::activation::relu;
use burn::tensor::{Device, Tensor};

use super::kernels::activation::silu;
use super::kernels::layer_norm::{layer_norm, layer_norm_silu};
use super::kernels::linear::linear;

/// LayerNorm epsilon of the reference's attention and feed-forward blocks.
pub const BLOCK_NORM_EPS: f64 = 1e-6;

/// LayerNorm epsilon everywhere else (torch's and burn's default). burn keeps a module's
/// epsilon private, and the fused kernels of [`layer_norm`](super::kernels::layer_norm) need it, so every
/// layer norm is built from one of these two constants.
pub const NORM_EPS: f64 = 1e-5;

/// The activation after a layer norm: OC-STORM's modules use SiLU, STORM's stem and decoders
/// (the reference's `agents/visual`) ReLU.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Activation {
    Silu,
    Relu,
}

/// `activation(norm.forward(x))` for a `norm` built with `epsilon`; the SiLU is fused with the
/// norm on flex.
///
/// # Shapes
/// - `x`: `[..., d_model]`
/// - output: the same
pub fn layer_norm_act<const D: usize>(
    norm: &LayerNorm,
    epsilon: f64,
    x: Tensor<D>,
    activation: Activation,
) -> Tensor<D> {
    match activation {
        Activation::Silu => layer_norm_silu(norm, epsilon, x),
        Activation::Relu => relu(layer_norm(norm, epsilon, x)),
    }
}

/// `Linear(no bias) -> LayerNorm -> activation`, the unit of every MLP in the model.
#[derive(Module, Debug)]
pub struct LinearNormAct {
    linear: Linear,
    norm: LayerNorm,
    #[module(skip)]
    activation: Activation,
}

impl LinearNormAct {
    /// A unit from `d_input` to `d_output` features.
    pub fn new(d_input: usize, d_output: usize, activation: Activation, device: &Device) -> Self {
        Self {
            linear: LinearConfig::new(d_input, d_output)
                .with_bias(false)
                .init(device),
            norm: LayerNormConfig::new(d_output)
                .with_epsilon(NORM_EPS)
                .init(device),
            activation,
        }
    }

    /// # Shapes
    /// - `x`: `[..., d_input]`
    /// - output: `[..., d_output]`
    pub fn forward<const D: usize>(&self, x: Tensor<D>) -> Tensor<D> {
        layer_norm_act(
            &self.norm,
            NORM_EPS,
            linear(&self.linear, x),
            self.activation,
        )
    }
}

/// A stack of [`LinearNormAct`] units through the given widths (`widths[0]` is the input).
#[derive(Module, Debug)]
pub struct Mlp {
    layers: Vec<LinearNormAct>,
}

impl Mlp {
    /// `widths = [in, h1, ..., out]`; one SiLU unit per consecutive pair.
    pub fn new(widths: &[usize], device: &Device) -> Self {
        Self::with_activation(widths, Activation::Silu, device)
    }

    /// [`new`](Self::new) with another activation.
    pub fn with_activation(widths: &[usize], activation: Activation, device: &Device) -> Self {
        assert!(
            widths.len() >= 2,
            "an MLP needs an input and an output width"
        );
        Self {
            layers: widths
                .windows(2)
                .map(|w| LinearNormAct::new(w[0], w[1], activation, device))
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
