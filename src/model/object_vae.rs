//! The object VAE: one MLP encoder and decoder shared by all object slots, with a categorical
//! latent per object.

use burn::module::Module;
use burn::nn::{Linear, LinearConfig};
use burn::tensor::{Device, Tensor};

use super::kernels::linear::linear;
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
        let logits = linear(&self.posterior_logits, embed);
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
        linear(&self.decoder_out, self.decoder.forward(latents))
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

    /// The VAE alone (no KL) must carry where an object is: features whose only varying values
    /// are a position among constant appearance values, as the built-in extractor emits.
    #[test]
    fn reconstructs_a_position_among_constant_values() {
        use crate::model::optim::ClippedAdam;
        let device = Device::flex().autodiff();
        device.seed(5);
        let cfg = ObjectVaeConfig {
            obj_dim: 20,
            hidden: 64,
            embed: 32,
            ffn_hidden: 64,
            categoricals: 8,
            classes: 8,
            unimix: 0.01,
            dropout: 0.0,
        };
        let mut vae = cfg.init(&device);
        let mut optim = ClippedAdam::new(1e-3, 1e-5, 0.9, 0.999, 1000.0);
        let batch = |device: &Device| {
            let pos = Tensor::<4>::random([64, 1, 1, 2], Distribution::Uniform(0.0, 1.0), device);
            let rest = Tensor::<4>::ones([64, 1, 1, 18], device);
            Tensor::cat(vec![pos, rest], 3)
        };
        let mut err = f32::NAN;
        // Straight-through samples need the posterior to sharpen before the decoder can use
        // them: about 1,000 steps at lr 1e-3 (at the paper's 1e-4, ten times as many).
        for _ in 0..1500 {
            let x = batch(&device);
            let z = straight_through_sample(vae.encode(x.clone())).reshape([64, 1, 1, 64]);
            let rec = vae.decode(z);
            let diff = rec - x;
            err = diff
                .clone()
                .slice([0..64, 0..1, 0..1, 0..2])
                .abs()
                .mean()
                .into_scalar::<f32>();
            let loss = diff.square().sum_dim(3).mean().reshape([1]);
            vae = optim.apply(vae, loss).0;
        }
        // Predicting the mean position gives 0.25.
        assert!(err < 0.1, "position error {err}");
    }
}
