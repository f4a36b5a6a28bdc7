//! Token stems: a latent sample concatenated with the one-hot action, mapped to width D.

use burn::module::Module;
use burn::nn::{LayerNorm, LayerNormConfig, Linear, LinearConfig};
use burn::tensor::{Device, Tensor};

use super::kernels::layer_norm::layer_norm;
use super::kernels::linear::linear;
use super::layers::{Activation, NORM_EPS, layer_norm_act};

/// Sizes of one token stem.
#[derive(Debug, Clone, PartialEq)]
pub struct TokenStemConfig {
    /// Latent size plus number of actions.
    pub d_input: usize,
    /// Token width D.
    pub d_model: usize,
    /// After the first norm: SiLU in OC-STORM's stems, ReLU in STORM's.
    pub activation: Activation,
}

impl TokenStemConfig {
    /// `Linear(no bias) -> LayerNorm -> activation -> Linear(no bias) -> LayerNorm`.
    pub fn init(&self, device: &Device) -> TokenStem {
        TokenStem {
            linear1: LinearConfig::new(self.d_input, self.d_model)
                .with_bias(false)
                .init(device),
            norm1: LayerNormConfig::new(self.d_model)
                .with_epsilon(NORM_EPS)
                .init(device),
            linear2: LinearConfig::new(self.d_model, self.d_model)
                .with_bias(false)
                .init(device),
            norm2: LayerNormConfig::new(self.d_model)
                .with_epsilon(NORM_EPS)
                .init(device),
            d_input: self.d_input,
            activation: self.activation,
        }
    }
}

/// Maps `concat(latent, onehot(action))` to one token.
#[derive(Module, Debug)]
pub struct TokenStem {
    linear1: Linear,
    norm1: LayerNorm,
    linear2: Linear,
    norm2: LayerNorm,
    d_input: usize,
    #[module(skip)]
    activation: Activation,
}

impl TokenStem {
    /// # Shapes
    /// - `latent_and_action`: `[..., d_input]`
    /// - output: `[..., d_model]`
    pub fn forward<const D: usize>(&self, latent_and_action: Tensor<D>) -> Tensor<D> {
        let d = latent_and_action.dims()[D - 1];
        assert_eq!(
            d, self.d_input,
            "stem input has {d} features, expected {}",
            self.d_input
        );
        let x = layer_norm_act(
            &self.norm1,
            NORM_EPS,
            linear(&self.linear1, latent_and_action),
            self.activation,
        );
        layer_norm(&self.norm2, NORM_EPS, linear(&self.linear2, x))
    }
}
