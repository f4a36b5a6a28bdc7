//! The object VAE: one MLP encoder and decoder shared by all object slots, with a categorical
//! latent per object.

use burn::module::Module;
use burn::nn::{Linear, LinearConfig};
use burn::tensor::{Device, Tensor};

use super::latent::unimix_log_probs;
use super::layers::{FeedForward, Mlp};

/// Sizes of the object VAE.
#[derive(Debug, Clone, PartialEq)]
pub struct ObjectVaeConfig {
    /// Size of one object feature.
    pub obj_dim: usize,
    /// Hidden width of the encoder and decoder MLPs (1024).
    pub hidden: usize,
    /// Width of the embedding that the posterior logits are read from (256).
    pub embed: usize,
    /// Hidden width of the residual feed-forward block before the logits (2 * embed).
    pub ffn_hidden: usize,
    /// Categorical variables per object (16).
    pub categoricals: usize,
    /// Classes per categorical (16).
    pub classes: usize,
    /// Uniform mixture weight of the posterior.
    pub unimix: f32,
    /// Dropout of the feed-forward block.
    pub dropout: f64,
}

impl ObjectVaeConfig {
    /// Size of one flattened latent sample.
    pub fn latent_dim(&self) -> usize {
        self.categoricals * self.classes
    }

    /// Builds the encoder and decoder.
    pub fn init(&self, device: &Device) -> ObjectVae {
        let h = self.hidden;
        ObjectVae {
            encoder: Mlp::new(&[self.obj_dim, h, h, self.embed], device),
            posterior_ffn: FeedForward::new(self.embed, self.ffn_hidden, self.dropout, device),
            posterior_logits: LinearConfig::new(self.embed, self.latent_dim()).init(device),
            decoder: Mlp::new(&[self.latent_dim(), h, h, h], device),
            decoder_out: LinearConfig::new(h, self.obj_dim).init(device),
            obj_dim: self.obj_dim,
            categoricals: self.categoricals,
            classes: self.classes,
            unimix: self.unimix,
        }
    }
}

/// Per-object encoder to categorical posterior, and decoder from a latent sample.
#[derive(Module, Debug)]
pub struct ObjectVae {
    encoder: Mlp,
    posterior_ffn: FeedForward,
    posterior_logits: Linear,
    decoder: Mlp,
    decoder_out: Linear,
    obj_dim: usize,
    categoricals: usize,
    classes: usize,
    unimix: f32,
}

impl ObjectVae {
    /// Posterior log-probabilities (unimixed) of each object's latent.
    ///
    /// # Shapes
    /// - `objects`: `[batch, time, objects, obj_dim]`
    /// - output: `[batch, time, objects, categoricals, classes]`
    pub fn encode(&self, objects: Tensor<4>) -> Tensor<5> {
        let [b, t, k, d] = objects.dims();
        assert_eq!(
            d, self.obj_dim,
            "object features have {d} values, the model expects {}",
            self.obj_dim
        );
        let embed = self.posterior_ffn.forward(self.encoder.forward(objects));
        let logits = self.posterior_logits.forward(embed);
        unimix_log_probs(
            logits.reshape([b, t, k, self.categoricals, self.classes]),
            self.unimix,
        )
    }

    /// Reconstructed object features from flattened latent samples.
    ///
    /// # Shapes
    /// - `latents`: `[batch, time, objects, categoricals * classes]`
    /// - output: `[batch, time, objects, obj_dim]`
    pub fn decode(&self, latents: Tensor<4>) -> Tensor<4> {
        self.decoder_out.forward(self.decoder.forward(latents))
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::model::latent::straight_through_sample;
    use burn::tensor::Distribution;

    #[test]
    fn shapes_and_normalised_posterior() {
        let device = Device::flex();
        let cfg = ObjectVaeConfig {
            obj_dim: 10,
            hidden: 12,
            embed: 8,
            ffn_hidden: 16,
            categoricals: 3,
            classes: 4,
            unimix: 0.01,
            dropout: 0.1,
        };
        let vae = cfg.init(&device);
        let x = Tensor::<4>::random([2, 3, 5, 10], Distribution::Normal(0.0, 1.0), &device);
        let post = vae.encode(x);
        assert_eq!(post.dims(), [2, 3, 5, 3, 4]);
        let sums = post
            .clone()
            .exp()
            .sum_dim(4)
            .into_data()
            .try_to_vec::<f32>()
            .unwrap();
        assert!(sums.iter().all(|s| (s - 1.0).abs() < 1e-5));
        let min_prob = post.clone().exp().min().into_scalar::<f32>();
        assert!(min_prob >= 0.01 / 4.0 - 1e-6);
        let z = straight_through_sample(post).reshape([2, 3, 5, 12]);
        assert_eq!(vae.decode(z).dims(), [2, 3, 5, 10]);
    }
}
