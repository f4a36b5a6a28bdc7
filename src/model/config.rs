//! The world model's configuration: every size, switch and loss weight in one plain struct whose
//! [`Default`] is the paper's setting (OC-STORM, both modules, Cutie features).

use serde::{Deserialize, Serialize};

use super::error::ModelError;
use super::heads::{
    MlpDecoderConfig, ObjectPriorHeadConfig, QueryHeadConfig, VisualPriorHeadConfig,
};
use super::layers::Activation;
use super::losses::TwoHot;
use super::object_vae::ObjectVaeConfig;
use super::stems::TokenStemConfig;
use super::transformer::SpatialTemporalTransformerConfig;
use super::visual_vae::VisualVaeConfig;

/// Which observation modules the world model uses. All three share one code path.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum ModuleSelection {
    /// Object tokens only (the paper's "object only" ablation).
    Objects,
    /// The visual token only: STORM, with [`Backbone::Storm`].
    Visual,
    /// K object tokens plus the visual token: OC-STORM.
    Both,
}

impl ModuleSelection {
    /// Whether object features are encoded and predicted.
    pub fn has_objects(self) -> bool {
        matches!(self, Self::Objects | Self::Both)
    }

    /// Whether the 64x64 frame is encoded and predicted.
    pub fn has_visual(self) -> bool {
        matches!(self, Self::Visual | Self::Both)
    }
}

/// The sequence model and the reward and termination heads.
///
/// The paper calls the visual-only model STORM, and the reference's visual-only agent
/// (`configs/atari_visual.py` builds `agents/visual`) is STORM's own, not the spatial-temporal
/// model with one token. Both are offered; [`Backbone::reference_for`] is each module
/// selection's default.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Backbone {
    /// OC-STORM's (the reference's `agents/vector_visual` and `agents/vector`): a spatial block
    /// across the step's tokens before each temporal block, learned slot and step embeddings,
    /// SiLU token stems, and reward and termination read by query-token attention heads.
    SpatialTemporal,
    /// STORM's (the reference's `agents/visual`), visual only: temporal blocks only, a step
    /// embedding, a ReLU token stem, and reward and termination from MLP decoders
    /// (`(Linear, LayerNorm, ReLU) x 2 -> Linear`) on the token's hidden state.
    Storm,
}

impl Backbone {
    /// The backbone the reference runs for `modules`: STORM for visual only, else OC-STORM's.
    pub fn reference_for(modules: ModuleSelection) -> Self {
        match modules {
            ModuleSelection::Visual => Self::Storm,
            ModuleSelection::Objects | ModuleSelection::Both => Self::SpatialTemporal,
        }
    }
}

/// How a multi-binary action (held keys) enters the world model's tokens
/// (`world_model.key_encoding`).
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum KeyEncoding {
    /// A one-hot pair per key, `[up, down]`, `2 x keys` inputs: the reference's
    /// `one_hot(action, 2)` over its `[2] * keys` action dimensions.
    #[default]
    Pairs,
    /// One 0/1 input per key (octorm's first encoding).
    Bits,
}

fn legacy_key_encoding() -> KeyEncoding {
    KeyEncoding::Bits
}

/// Weights of the terms of the world-model loss.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(default)]
pub struct LossWeights {
    /// Object-feature reconstruction.
    pub reconstruction_objects: f32,
    /// Frame reconstruction.
    pub reconstruction_visual: f32,
    /// Symlog two-hot reward cross-entropy.
    pub reward: f32,
    /// Termination binary cross-entropy.
    pub termination: f32,
    /// Dynamics KL, `KL(sg(post) || prior)` (reference code 0.5; the paper's appendix writes 1).
    pub dynamics: f32,
    /// Representation KL, `KL(post || sg(prior))` (reference code 0.1; the paper writes 0.5).
    pub representation: f32,
}

impl Default for LossWeights {
    fn default() -> Self {
        Self {
            reconstruction_objects: 1.0,
            reconstruction_visual: 1.0,
            reward: 1.0,
            termination: 1.0,
            dynamics: 0.5,
            representation: 0.1,
        }
    }
}

/// Everything that determines the world model and its update. Fields missing when
/// deserialising take the paper's value.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default)]
pub struct WorldModelConfig {
    /// Objects, visual, or both.
    pub modules: ModuleSelection,
    /// The sequence model and step heads. A configuration saved before there was a choice
    /// reads as [`Backbone::SpatialTemporal`], the model every such checkpoint holds.
    pub backbone: Backbone,
    /// Number of object slots K (ignored when objects are off).
    pub num_objects: usize,
    /// Size of one object feature (2048 for Cutie, 256 for SAM2).
    pub obj_dim: usize,
    /// Size of the discrete action set, or the number of keys when `multi_binary`; actions
    /// are one-hot (or multi-hot) encoded inside the model.
    pub num_actions: usize,
    /// Actions are bitmasks of `num_actions` held keys (Hollow Knight); otherwise action
    /// indices, one-hot.
    pub multi_binary: bool,
    /// How held keys enter the tokens (`multi_binary` only). A configuration saved before there
    /// was a choice reads as [`KeyEncoding::Bits`], what every such checkpoint holds.
    #[serde(default = "legacy_key_encoding")]
    pub key_encoding: KeyEncoding,

    /// Hidden width of the object encoder and decoder MLPs.
    #[serde(alias = "obj_hidden")]
    pub object_hidden: usize,
    /// Width of the object embedding before the posterior logits.
    #[serde(alias = "obj_embed")]
    pub object_embed: usize,
    /// Number of categorical variables per object latent.
    #[serde(alias = "obj_categoricals")]
    pub object_categoricals: usize,
    /// Classes per object categorical.
    #[serde(alias = "obj_classes")]
    pub object_classes: usize,

    /// Side of the square frame the visual module sees.
    pub image_size: usize,
    /// Input channels of the frame.
    pub image_channels: usize,
    /// Channels after the first convolution; each further convolution doubles them.
    #[serde(alias = "vis_stem_channels")]
    pub visual_channels: usize,
    /// Spatial side at which the convolutional encoder stops halving.
    pub vis_final_width: usize,
    /// Number of categorical variables of the visual latent.
    #[serde(alias = "vis_categoricals")]
    pub visual_categoricals: usize,
    /// Classes per visual categorical.
    #[serde(alias = "vis_classes")]
    pub visual_classes: usize,

    /// Transformer width D.
    pub d_model: usize,
    /// Number of [spatial, temporal] layer pairs.
    pub num_layers: usize,
    /// Attention heads.
    pub num_heads: usize,
    /// Feed-forward hidden width inside every attention block and head.
    pub ffn_hidden: usize,
    /// Dropout in attention and feed-forward blocks.
    pub dropout: f64,
    /// Largest number of steps a sequence (or context plus imagination horizon) may span.
    pub max_seq_len: usize,

    /// Uniform mixture weight of every categorical distribution.
    pub unimix: f32,
    /// Number of two-hot reward bins.
    pub reward_bins: usize,
    /// Lowest reward bin, in symlog space.
    pub reward_low: f32,
    /// Highest reward bin, in symlog space.
    pub reward_high: f32,
    /// KL free bits (applied per object for object latents).
    pub free_bits: f32,
    /// Loss term weights.
    pub loss_weights: LossWeights,

    /// Adam learning rate.
    #[serde(alias = "lr")]
    pub learning_rate: f64,
    /// Adam epsilon (PyTorch's default; burn's own default is 1e-5).
    #[serde(alias = "adam_eps")]
    pub adam_epsilon: f32,
    /// Adam beta 1.
    pub adam_beta1: f32,
    /// Adam beta 2.
    pub adam_beta2: f32,
    /// Global gradient-norm clip.
    pub grad_clip: f32,
}

impl Default for WorldModelConfig {
    fn default() -> Self {
        Self {
            modules: ModuleSelection::Both,
            backbone: Backbone::SpatialTemporal,
            num_objects: 2,
            obj_dim: 2048,
            num_actions: 18,
            multi_binary: false,
            key_encoding: KeyEncoding::default(),
            object_hidden: 1024,
            object_embed: 256,
            object_categoricals: 16,
            object_classes: 16,
            image_size: 64,
            image_channels: 3,
            visual_channels: 32,
            vis_final_width: 4,
            visual_categoricals: 32,
            visual_classes: 32,
            d_model: 256,
            num_layers: 2,
            num_heads: 4,
            ffn_hidden: 512,
            dropout: 0.1,
            max_seq_len: 64,
            unimix: 0.01,
            reward_bins: 255,
            reward_low: -20.0,
            reward_high: 20.0,
            free_bits: 1.0,
            loss_weights: LossWeights::default(),
            learning_rate: 1e-4,
            adam_epsilon: 1e-8,
            adam_beta1: 0.9,
            adam_beta2: 0.999,
            grad_clip: 1000.0,
        }
    }
}

impl WorldModelConfig {
    /// The paper's model for the given modules, object count, feature size and action count,
    /// with the reference's backbone for the modules.
    pub fn paper(
        modules: ModuleSelection,
        num_objects: usize,
        obj_dim: usize,
        num_actions: usize,
    ) -> Self {
        Self {
            modules,
            backbone: Backbone::reference_for(modules),
            num_objects,
            obj_dim,
            num_actions,
            ..Self::default()
        }
    }

    /// Number of object tokens per step (0 without the object module).
    pub fn object_tokens(&self) -> usize {
        if self.modules.has_objects() {
            self.num_objects
        } else {
            0
        }
    }

    /// Tokens per step: K objects (if on) plus one visual token (if on).
    pub fn tokens_per_step(&self) -> usize {
        self.object_tokens() + usize::from(self.modules.has_visual())
    }

    /// Size of one flattened object latent sample.
    pub fn obj_latent_dim(&self) -> usize {
        self.object_categoricals * self.object_classes
    }

    /// Size of the flattened visual latent sample.
    pub fn vis_latent_dim(&self) -> usize {
        self.visual_categoricals * self.visual_classes
    }

    /// Size of the actor-critic feature per step: object latents, object hidden states, visual
    /// latent, visual hidden state, concatenated in that order.
    pub fn feature_dim(&self) -> usize {
        let objects = self.object_tokens() * (self.obj_latent_dim() + self.d_model);
        let visual = if self.modules.has_visual() {
            self.vis_latent_dim() + self.d_model
        } else {
            0
        };
        objects + visual
    }

    /// Checks that the sizes fit together; [`WorldModelConfig::init`] panics on what this refuses.
    pub fn validate(&self) -> Result<(), ModelError> {
        let bad = |msg: String| Err(ModelError::InvalidConfig(msg));
        if self.modules.has_objects() && (self.num_objects == 0 || self.obj_dim == 0) {
            return bad(format!(
                "the object module needs num_objects > 0 and obj_dim > 0 (got {} and {})",
                self.num_objects, self.obj_dim
            ));
        }
        if self.num_actions == 0 {
            return bad("num_actions must be positive".into());
        }
        if self.backbone == Backbone::Storm && self.modules != ModuleSelection::Visual {
            return bad(
                "the storm backbone reads one visual token; objects need the spatial_temporal one"
                    .into(),
            );
        }
        if self.d_model == 0 || self.num_heads == 0 || !self.d_model.is_multiple_of(self.num_heads)
        {
            return bad(format!(
                "d_model ({}) must be a positive multiple of num_heads ({})",
                self.d_model, self.num_heads
            ));
        }
        if self.num_layers == 0 || self.ffn_hidden == 0 || self.max_seq_len == 0 {
            return bad("num_layers, ffn_hidden and max_seq_len must be positive".into());
        }
        if !(0.0..1.0).contains(&self.dropout) {
            return bad(format!("dropout must be in [0, 1), got {}", self.dropout));
        }
        if !(0.0..1.0).contains(&self.unimix) {
            return bad(format!("unimix must be in [0, 1), got {}", self.unimix));
        }
        if self.reward_bins < 2 || self.reward_high <= self.reward_low {
            return bad(format!(
                "reward bins need at least 2 bins over a non-empty range (got {} over [{}, {}])",
                self.reward_bins, self.reward_low, self.reward_high
            ));
        }
        if self.modules.has_objects()
            && (self.object_categoricals == 0 || self.object_classes < 2 || self.object_hidden == 0)
        {
            return bad("object latents need categoricals > 0, classes >= 2, hidden > 0".into());
        }
        if self.modules.has_visual() {
            if self.visual_categoricals == 0 || self.visual_classes < 2 {
                return bad("visual latents need categoricals > 0 and classes >= 2".into());
            }
            self.visual_vae().conv_widths()?;
        }
        Ok(())
    }

    /// Width of an action's input vector: the action set's size (one-hot), or per key one
    /// input ([`KeyEncoding::Bits`]) or two ([`KeyEncoding::Pairs`]).
    pub fn action_inputs(&self) -> usize {
        match (self.multi_binary, self.key_encoding) {
            (true, KeyEncoding::Pairs) => 2 * self.num_actions,
            _ => self.num_actions,
        }
    }

    /// The object VAE's configuration.
    pub fn object_vae(&self) -> ObjectVaeConfig {
        ObjectVaeConfig {
            obj_dim: self.obj_dim,
            hidden: self.object_hidden,
            embed: self.object_embed,
            ffn_hidden: self.object_embed * 2,
            categoricals: self.object_categoricals,
            classes: self.object_classes,
            unimix: self.unimix,
            dropout: self.dropout,
        }
    }

    /// The visual VAE's configuration.
    pub fn visual_vae(&self) -> VisualVaeConfig {
        VisualVaeConfig {
            image_size: self.image_size,
            channels: self.image_channels,
            stem_channels: self.visual_channels,
            final_width: self.vis_final_width,
            categoricals: self.visual_categoricals,
            classes: self.visual_classes,
            unimix: self.unimix,
        }
    }

    /// The activation of the token stems: ReLU in STORM's, SiLU in OC-STORM's.
    fn stem_activation(&self) -> Activation {
        match self.backbone {
            Backbone::SpatialTemporal => Activation::Silu,
            Backbone::Storm => Activation::Relu,
        }
    }

    /// The object token stem (latent sample plus one-hot action -> D).
    pub fn object_stem(&self) -> TokenStemConfig {
        TokenStemConfig {
            d_input: self.obj_latent_dim() + self.action_inputs(),
            d_model: self.d_model,
            activation: self.stem_activation(),
        }
    }

    /// The visual token stem (latent sample plus one-hot action -> D).
    pub fn visual_stem(&self) -> TokenStemConfig {
        TokenStemConfig {
            d_input: self.vis_latent_dim() + self.action_inputs(),
            d_model: self.d_model,
            activation: self.stem_activation(),
        }
    }

    /// The sequence model.
    pub fn transformer(&self) -> SpatialTemporalTransformerConfig {
        SpatialTemporalTransformerConfig {
            d_model: self.d_model,
            num_layers: self.num_layers,
            num_heads: self.num_heads,
            ffn_hidden: self.ffn_hidden,
            dropout: self.dropout,
            max_seq_len: self.max_seq_len,
            num_slots: self.tokens_per_step(),
            spatial: self.backbone == Backbone::SpatialTemporal,
        }
    }

    /// The per-object dynamics prior head.
    pub fn object_prior(&self) -> ObjectPriorHeadConfig {
        ObjectPriorHeadConfig {
            d_model: self.d_model,
            ffn_hidden: self.ffn_hidden,
            categoricals: self.object_categoricals,
            classes: self.object_classes,
            unimix: self.unimix,
            dropout: self.dropout,
        }
    }

    /// The visual dynamics prior head.
    pub fn visual_prior(&self) -> VisualPriorHeadConfig {
        VisualPriorHeadConfig {
            d_model: self.d_model,
            categoricals: self.visual_categoricals,
            classes: self.visual_classes,
            unimix: self.unimix,
        }
    }

    /// A query-token head over the tokens of one step with `d_output` outputs.
    pub fn query_head(&self, d_output: usize) -> QueryHeadConfig {
        QueryHeadConfig {
            d_model: self.d_model,
            num_heads: self.num_heads,
            ffn_hidden: self.ffn_hidden,
            dropout: self.dropout,
            d_output,
        }
    }

    /// STORM's MLP decoder of the step's one token with `d_output` outputs.
    pub fn mlp_decoder(&self, d_output: usize) -> MlpDecoderConfig {
        MlpDecoderConfig {
            d_model: self.d_model,
            d_output,
        }
    }

    /// The reward bins.
    pub fn two_hot(&self) -> TwoHot {
        TwoHot::new(self.reward_bins, self.reward_low, self.reward_high)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn default_is_valid_and_sizes_follow_modules() {
        let cfg = WorldModelConfig::default();
        cfg.validate().unwrap();
        assert_eq!(cfg.tokens_per_step(), 3);
        assert_eq!(cfg.feature_dim(), 2 * (256 + 256) + 1024 + 256);

        let visual = WorldModelConfig::paper(ModuleSelection::Visual, 5, 2048, 6);
        assert_eq!(visual.tokens_per_step(), 1);
        assert_eq!(visual.feature_dim(), 1024 + 256);

        let objects = WorldModelConfig::paper(ModuleSelection::Objects, 3, 256, 6);
        assert_eq!(objects.tokens_per_step(), 3);
        assert_eq!(objects.feature_dim(), 3 * (256 + 256));
    }

    #[test]
    fn missing_fields_take_paper_values() {
        let cfg: WorldModelConfig =
            serde_json::from_str(r#"{"modules": "visual", "num_actions": 6}"#).unwrap();
        assert_eq!(cfg.modules, ModuleSelection::Visual);
        assert_eq!(cfg.num_actions, 6);
        assert_eq!(cfg.d_model, 256);
        assert_eq!(cfg.loss_weights.dynamics, 0.5);
        // Saved before the backbone was a choice: the model such a file was written with.
        assert_eq!(cfg.backbone, Backbone::SpatialTemporal);
        let round: WorldModelConfig =
            serde_json::from_str(&serde_json::to_string(&cfg).unwrap()).unwrap();
        assert_eq!(round, cfg);
    }

    /// Checkpoints from before the renames to the TOML names (issue 35) hold the old keys in
    /// their `meta.json`; every value must still arrive, none fall back to its default.
    #[test]
    fn old_field_names_still_load() {
        let cfg = WorldModelConfig {
            object_hidden: 64,
            object_embed: 32,
            object_categoricals: 8,
            object_classes: 4,
            visual_channels: 16,
            visual_categoricals: 12,
            visual_classes: 6,
            learning_rate: 3e-4,
            adam_epsilon: 1e-6,
            ..WorldModelConfig::default()
        };
        let mut json = serde_json::to_value(&cfg).unwrap();
        let fields = json.as_object_mut().unwrap();
        for (new, old) in [
            ("object_hidden", "obj_hidden"),
            ("object_embed", "obj_embed"),
            ("object_categoricals", "obj_categoricals"),
            ("object_classes", "obj_classes"),
            ("visual_channels", "vis_stem_channels"),
            ("visual_categoricals", "vis_categoricals"),
            ("visual_classes", "vis_classes"),
            ("learning_rate", "lr"),
            ("adam_epsilon", "adam_eps"),
        ] {
            let value = fields.remove(new).unwrap();
            fields.insert(old.to_string(), value);
        }
        let old: WorldModelConfig = serde_json::from_value(json).unwrap();
        assert_eq!(old, cfg);
    }

    #[test]
    fn validate_refuses_bad_sizes() {
        let cfg = WorldModelConfig {
            num_heads: 3,
            ..WorldModelConfig::default()
        };
        assert!(cfg.validate().is_err());
        let cfg = WorldModelConfig {
            modules: ModuleSelection::Objects,
            num_objects: 0,
            ..WorldModelConfig::default()
        };
        assert!(cfg.validate().is_err());
        let cfg = WorldModelConfig {
            image_size: 48,
            ..WorldModelConfig::default()
        };
        assert!(cfg.validate().is_err());
        let storm = WorldModelConfig::paper(ModuleSelection::Visual, 2, 2048, 6);
        assert_eq!(storm.backbone, Backbone::Storm);
        storm.validate().unwrap();
        let cfg = WorldModelConfig {
            modules: ModuleSelection::Both,
            ..storm
        };
        let e = cfg.validate().unwrap_err().to_string();
        assert!(e.contains("storm backbone"), "{e}");
    }
}
