//! The visual VAE of STORM: a strided-convolution encoder to a categorical latent and a
//! transposed-convolution decoder from the latent sample.

use burn::module::Module;
use burn::nn::conv::{Conv2d, Conv2dConfig, ConvTranspose2d, ConvTranspose2dConfig};
use burn::nn::{BatchNorm, BatchNormConfig, Linear, LinearConfig, PaddingConfig2d};
use burn::tensor::{Device, Tensor};

use super::error::ModelError;
use super::kernels::linear::linear;
use super::kernels::norm_act::batch_norm_silu;
use super::latent::unimix_log_probs;

/// Sizes of the visual VAE.
#[derive(Debug, Clone, PartialEq)]
pub struct VisualVaeConfig {
    /// Side of the square input frame (64).
    pub image_size: usize,
    /// Input channels (3).
    pub channels: usize,
    /// Channels after the first convolution (32); each later convolution doubles them.
    pub stem_channels: usize,
    /// Side at which the encoder stops halving (4).
    pub final_width: usize,
    /// Categorical variables (32).
    pub categoricals: usize,
    /// Classes per categorical (32).
    pub classes: usize,
    /// Uniform mixture weight of the posterior.
    pub unimix: f32,
}

impl VisualVaeConfig {
    /// Size of the flattened latent sample.
    pub fn latent_dim(&self) -> usize {
        self.categoricals * self.classes
    }

    /// Output channels of each encoder convolution: `stem, 2 stem, ...` until the side reaches
    /// `final_width` (each convolution halves the side).
    pub fn conv_widths(&self) -> Result<Vec<usize>, ModelError> {
        let mut side = self.image_size;
        let mut widths = Vec::new();
        let mut channels = self.stem_channels;
        if self.final_width == 0 || self.stem_channels == 0 || self.channels == 0 {
            return Err(ModelError::InvalidConfig(
                "visual VAE sizes must be positive".into(),
            ));
        }
        while side > self.final_width {
            if !side.is_multiple_of(2) {
                break;
            }
            side /= 2;
            widths.push(channels);
            channels *= 2;
        }
        if side != self.final_width || widths.is_empty() {
            return Err(ModelError::InvalidConfig(format!(
                "image_size {} must be final_width {} times a positive power of two",
                self.image_size, self.final_width
            )));
        }
        Ok(widths)
    }

    /// Channels of the last encoder feature map.
    pub fn last_channels(&self) -> usize {
        *self
            .conv_widths()
            .expect("invalid visual VAE config")
            .last()
            .unwrap()
    }

    /// Builds the encoder and decoder.
    ///
    /// # Panics
    /// If [`conv_widths`](Self::conv_widths) refuses the sizes.
    pub fn init(&self, device: &Device) -> VisualVae {
        let widths = self.conv_widths().expect("invalid visual VAE config");
        let conv = |c_in: usize, c_out: usize| {
            Conv2dConfig::new([c_in, c_out], [4, 4])
                .with_stride([2, 2])
                .with_padding(PaddingConfig2d::Explicit(1, 1, 1, 1))
                .with_bias(false)
                .init(device)
        };
        let deconv = |c_in: usize, c_out: usize, bias: bool| {
            ConvTranspose2dConfig::new([c_in, c_out], [4, 4])
                .with_stride([2, 2])
                .with_padding([1, 1])
                .with_bias(bias)
                .init(device)
        };
        let mut encoder_convs = Vec::new();
        let mut encoder_norms = Vec::new();
        let mut c_in = self.channels;
        for &c in &widths {
            encoder_convs.push(conv(c_in, c));
            encoder_norms.push(BatchNormConfig::new(c).init(device));
            c_in = c;
        }
        let last = c_in;
        let flat = last * self.final_width * self.final_width;

        // The decoder mirrors the encoder: widths reversed, the last layer back to the image.
        let mut decoder_convs = Vec::new();
        let mut decoder_norms = Vec::new();
        for pair in widths.windows(2).rev() {
            decoder_convs.push(deconv(pair[1], pair[0], false));
            decoder_norms.push(BatchNormConfig::new(pair[0]).init(device));
        }
        VisualVae {
            encoder_convs,
            encoder_norms,
            posterior_logits: LinearConfig::new(flat, self.latent_dim()).init(device),
            decoder_in: LinearConfig::new(self.latent_dim(), flat)
                .with_bias(false)
                .init(device),
            decoder_in_norm: BatchNormConfig::new(last).init(device),
            decoder_convs,
            decoder_norms,
            decoder_out: deconv(widths[0], self.channels, true),
            image_size: self.image_size,
            channels: self.channels,
            last_channels: last,
            final_width: self.final_width,
            categoricals: self.categoricals,
            classes: self.classes,
            unimix: self.unimix,
        }
    }
}

/// Frame encoder to categorical posterior, and decoder from a latent sample.
#[derive(Module, Debug)]
pub struct VisualVae {
    encoder_convs: Vec<Conv2d>,
    encoder_norms: Vec<BatchNorm>,
    posterior_logits: Linear,
    decoder_in: Linear,
    decoder_in_norm: BatchNorm,
    decoder_convs: Vec<ConvTranspose2d>,
    decoder_norms: Vec<BatchNorm>,
    decoder_out: ConvTranspose2d,
    image_size: usize,
    channels: usize,
    last_channels: usize,
    final_width: usize,
    categoricals: usize,
    classes: usize,
    unimix: f32,
}

impl VisualVae {
    /// Posterior log-probabilities (unimixed) of the frame's latent.
    ///
    /// # Shapes
    /// - `frames`: `[batch, time, channels, image_size, image_size]`, values in [0, 1]
    /// - output: `[batch, time, categoricals, classes]`
    pub fn encode(&self, frames: Tensor<5>) -> Tensor<4> {
        let [b, t, c, h, w] = frames.dims();
        assert_eq!(
            [c, h, w],
            [self.channels, self.image_size, self.image_size],
            "frames must be {}x{}x{}",
            self.channels,
            self.image_size,
            self.image_size
        );
        let mut x = frames.reshape([b * t, c, h, w]);
        for (conv, norm) in self.encoder_convs.iter().zip(&self.encoder_norms) {
            x = super::kernels::conv::conv2d_batch_norm_silu(conv, norm, x);
        }
        let flat = self.last_channels * self.final_width * self.final_width;
        let logits = linear(&self.posterior_logits, x.reshape([b * t, flat]));
        unimix_log_probs(
            logits.reshape([b, t, self.categoricals, self.classes]),
            self.unimix,
        )
    }

    /// Reconstructed frames from flattened latent samples (no output activation).
    ///
    /// # Shapes
    /// - `latents`: `[batch, time, categoricals * classes]`
    /// - output: `[batch, time, channels, image_size, image_size]`
    pub fn decode(&self, latents: Tensor<3>) -> Tensor<5> {
        let [b, t, _] = latents.dims();
        let fw = self.final_width;
        let x = linear(&self.decoder_in, latents).reshape([b * t, self.last_channels, fw, fw]);
        let mut x = batch_norm_silu(&self.decoder_in_norm, x);
        for (conv, norm) in self.decoder_convs.iter().zip(&self.decoder_norms) {
            x = batch_norm_silu(norm, super::kernels::conv::conv_transpose2d(conv, x));
        }
        let s = self.image_size;
        super::kernels::conv::conv_transpose2d(&self.decoder_out, x).reshape([
            b,
            t,
            self.channels,
            s,
            s,
        ])
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::model::latent::straight_through_sample;
    use burn::tensor::Distribution;

    #[test]
    fn paper_sizes_derive_storm_channels() {
        let cfg = VisualVaeConfig {
            image_size: 64,
            channels: 3,
            stem_channels: 32,
            final_width: 4,
            categoricals: 32,
            classes: 32,
            unimix: 0.01,
        };
        assert_eq!(cfg.conv_widths().unwrap(), vec![32, 64, 128, 256]);
        assert_eq!(cfg.last_channels() * 4 * 4, 4096);
        let bad = VisualVaeConfig {
            image_size: 40,
            ..cfg
        };
        assert!(bad.conv_widths().is_err());
    }

    #[test]
    fn shapes_round_trip() {
        let device = Device::flex();
        let cfg = VisualVaeConfig {
            image_size: 16,
            channels: 3,
            stem_channels: 4,
            final_width: 4,
            categoricals: 3,
            classes: 5,
            unimix: 0.01,
        };
        assert_eq!(cfg.conv_widths().unwrap(), vec![4, 8]);
        let vae = cfg.init(&device);
        let frames =
            Tensor::<5>::random([2, 3, 3, 16, 16], Distribution::Uniform(0.0, 1.0), &device);
        let post = vae.encode(frames);
        assert_eq!(post.dims(), [2, 3, 3, 5]);
        let z = straight_through_sample(post).reshape([2, 3, 15]);
        assert_eq!(vae.decode(z).dims(), [2, 3, 3, 16, 16]);
    }
}
