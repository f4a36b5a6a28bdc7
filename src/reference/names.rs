//! The name map: for each octorm parameter, the reference's tensor(s) it comes from and how.
//!
//! The reference is weipu-zhang/OC-STORM at 90a6c28: `agents/vector` for objects only,
//! `agents/vector_visual` for objects + frames, `agents/visual` (STORM) for frames only. Its
//! state-dict names are prefixed here with `world_model.` and `actor_critic.`, as
//! `scripts/reference/pth_to_safetensors.py` writes them.
//!
//! What the map does besides renaming:
//! - torch stores a Linear's weight as `[out, in]`, burn as `[in, out]`: transposed;
//! - the reference projects queries, keys and values with three Linears (`w_qs`, `w_ks`,
//!   `w_vs`), octorm with one (`qkv`, queries first): the three, transposed, side by side;
//! - LayerNorm and BatchNorm call their scale and shift `weight`/`bias`, burn `gamma`/`beta`;
//! - the actor-critic reads the world model's features in another order (see
//!   [`feature_order`]): the rows of its first layers are permuted.

use crate::agent::AgentConfig;
use crate::model::{Backbone, ModuleSelection, WorldModelConfig};

/// How one octorm tensor is made from the reference's.
#[derive(Debug, Clone, PartialEq)]
pub enum Source {
    /// The same values in the same layout.
    Same(String),
    /// A Linear's weight: `[out, in]` -> `[in, out]`.
    Transposed(String),
    /// A fused query/key/value weight from the three projections, each transposed, side by side.
    Qkv([String; 3]),
    /// A first layer's weight, transposed, with its input rows in octorm's feature order:
    /// octorm's row `j` is the reference's input `order[j]`.
    TransposedRows(String, Vec<usize>),
}

impl Source {
    /// The reference tensors it reads.
    pub fn inputs(&self) -> Vec<&str> {
        match self {
            Source::Same(n) | Source::Transposed(n) | Source::TransposedRows(n, _) => vec![n],
            Source::Qkv(names) => names.iter().map(String::as_str).collect(),
        }
    }
}

/// The reference's agent (directory under `agents/`) that a world model corresponds to.
pub fn reference_agent(cfg: &WorldModelConfig) -> Result<&'static str, String> {
    match (cfg.modules, cfg.backbone) {
        (ModuleSelection::Objects, Backbone::SpatialTemporal) => Ok("vector"),
        (ModuleSelection::Both, Backbone::SpatialTemporal) => Ok("vector_visual"),
        (ModuleSelection::Visual, Backbone::Storm) => Ok("visual"),
        (ModuleSelection::Visual, Backbone::SpatialTemporal) => Err(
            "the reference has no visual-only model with the spatial-temporal backbone \
             (world_model.backbone = \"spatial_temporal\"); its agents/visual is STORM's \
             (backbone = \"storm\")"
                .into(),
        ),
        (_, Backbone::Storm) => Err("STORM's backbone is for visual only".into()),
    }
}

struct Map {
    pairs: Vec<(String, Source)>,
}

impl Map {
    fn same(&mut self, o: String, r: String) {
        self.pairs.push((o, Source::Same(r)));
    }

    fn linear(&mut self, o: &str, r: &str, bias: bool) {
        self.pairs.push((
            format!("{o}.weight"),
            Source::Transposed(format!("{r}.weight")),
        ));
        if bias {
            self.same(format!("{o}.bias"), format!("{r}.bias"));
        }
    }

    fn layer_norm(&mut self, o: &str, r: &str) {
        self.same(format!("{o}.gamma"), format!("{r}.weight"));
        self.same(format!("{o}.beta"), format!("{r}.bias"));
    }

    fn batch_norm(&mut self, o: &str, r: &str) {
        self.layer_norm(o, r);
        self.same(format!("{o}.running_mean"), format!("{r}.running_mean"));
        self.same(format!("{o}.running_var"), format!("{r}.running_var"));
    }

    fn conv(&mut self, o: &str, r: &str, bias: bool) {
        self.same(format!("{o}.weight"), format!("{r}.weight"));
        if bias {
            self.same(format!("{o}.bias"), format!("{r}.bias"));
        }
    }

    /// `units` (Linear, LayerNorm, activation) triples of an `nn.Sequential` from index `from`.
    fn mlp(&mut self, o: &str, r: &str, units: usize, from: usize) {
        for i in 0..units {
            self.linear(
                &format!("{o}.layers.{i}.linear"),
                &format!("{r}.{}", from + 3 * i),
                false,
            );
            self.layer_norm(
                &format!("{o}.layers.{i}.norm"),
                &format!("{r}.{}", from + 3 * i + 1),
            );
        }
    }

    /// The reference's `PositionwiseFeedForward`.
    fn ffn(&mut self, o: &str, r: &str) {
        self.linear(&format!("{o}.w1"), &format!("{r}.w_1"), true);
        self.linear(&format!("{o}.w2"), &format!("{r}.w_2"), true);
        self.layer_norm(&format!("{o}.norm"), &format!("{r}.layer_norm"));
    }

    /// The reference's `AttentionBlockKVCache`.
    fn attention(&mut self, o: &str, r: &str) {
        let a = format!("{r}.slf_attn");
        self.pairs.push((
            format!("{o}.qkv.weight"),
            Source::Qkv(["w_qs", "w_ks", "w_vs"].map(|p| format!("{a}.{p}.weight"))),
        ));
        self.linear(&format!("{o}.out"), &format!("{a}.fc"), false);
        self.layer_norm(&format!("{o}.norm"), &format!("{a}.layer_norm"));
        self.ffn(&format!("{o}.ffn"), &format!("{r}.pos_ffn"));
    }

    fn stem(&mut self, o: &str, r: &str) {
        self.linear(&format!("{o}.linear1"), &format!("{r}.0"), false);
        self.layer_norm(&format!("{o}.norm1"), &format!("{r}.1"));
        self.linear(&format!("{o}.linear2"), &format!("{r}.3"), false);
        self.layer_norm(&format!("{o}.norm2"), &format!("{r}.4"));
    }

    /// The reference's `EncoderBN`/`DecoderBN` and its visual posterior head.
    fn visual_vae(&mut self, cfg: &WorldModelConfig, enc: &str, dec: &str, post: &str) {
        let convs = cfg.visual_vae().conv_widths().map(|w| w.len()).unwrap_or(0);
        for i in 0..convs {
            self.conv(
                &format!("visual_vae.encoder_convs.{i}"),
                &format!("{enc}.backbone.{}", 3 * i),
                false,
            );
            self.batch_norm(
                &format!("visual_vae.encoder_norms.{i}"),
                &format!("{enc}.backbone.{}", 3 * i + 1),
            );
        }
        self.linear("visual_vae.posterior_logits", post, true);
        // Linear, Rearrange, BatchNorm, SiLU, then (ConvTranspose, BatchNorm, SiLU) per width.
        self.linear("visual_vae.decoder_in", &format!("{dec}.backbone.0"), false);
        self.batch_norm("visual_vae.decoder_in_norm", &format!("{dec}.backbone.2"));
        for i in 0..convs.saturating_sub(1) {
            self.conv(
                &format!("visual_vae.decoder_convs.{i}"),
                &format!("{dec}.backbone.{}", 4 + 3 * i),
                false,
            );
            self.batch_norm(
                &format!("visual_vae.decoder_norms.{i}"),
                &format!("{dec}.backbone.{}", 5 + 3 * i),
            );
        }
        let last = 4 + 3 * convs.saturating_sub(1);
        self.conv(
            "visual_vae.decoder_out",
            &format!("{dec}.backbone.{last}"),
            true,
        );
    }

    fn object_vae(&mut self, enc: &str, dec: &str, dist: &str) {
        self.mlp("object_vae.encoder", &format!("{enc}.mlp"), 3, 0);
        self.ffn("object_vae.posterior_ffn", &format!("{dist}.post_head.0"));
        self.linear(
            "object_vae.posterior_logits",
            &format!("{dist}.post_head.1"),
            true,
        );
        self.mlp("object_vae.decoder", &format!("{dec}.mlp"), 3, 0);
        self.linear("object_vae.decoder_out", &format!("{dec}.mlp.9"), true);
        self.ffn("object_prior.ffn", &format!("{dist}.prior_head.0"));
        self.linear("object_prior.logits", &format!("{dist}.prior_head.1"), true);
    }

    fn query_heads(&mut self) {
        for (o, r, token) in [
            ("reward_head", "reward_decoder", "reward_token"),
            (
                "termination_head",
                "termination_decoder",
                "termination_token",
            ),
        ] {
            self.same(format!("{o}.query"), format!("{r}.{token}"));
            self.attention(&format!("{o}.block"), &format!("{r}.attention_block"));
            self.linear(&format!("{o}.out"), &format!("{r}.head"), true);
        }
    }

    fn prefixed(self, octorm: &str, reference: &str) -> Vec<(String, Source)> {
        let p = |n: &String| format!("{reference}.{n}");
        self.pairs
            .into_iter()
            .map(|(o, s)| {
                let s = match s {
                    Source::Same(n) => Source::Same(p(&n)),
                    Source::Transposed(n) => Source::Transposed(p(&n)),
                    Source::Qkv(ns) => Source::Qkv(ns.map(|n| p(&n))),
                    Source::TransposedRows(n, order) => Source::TransposedRows(p(&n), order),
                };
                (format!("{octorm}{o}"), s)
            })
            .collect()
    }
}

/// Every world-model parameter (and batch-norm statistic) of `cfg`, by octorm path, with its
/// source under the reference's names (`world_model.` prefixed).
pub fn world_model_map(cfg: &WorldModelConfig) -> Result<Vec<(String, Source)>, String> {
    let agent = reference_agent(cfg)?;
    let mut m = Map { pairs: Vec::new() };
    let t = "storm_transformer";
    match agent {
        "vector" => {
            m.object_vae("encoder", "state_decoder", "dist_head");
            m.stem("object_stem", &format!("{t}.stem"));
        }
        "vector_visual" => {
            m.object_vae("state_encoder", "state_decoder", "state_dist_head");
            m.stem("object_stem", &format!("{t}.state_stem"));
            m.visual_vae(
                cfg,
                "visual_encoder",
                "visual_decoder",
                "visual_dist_head.post_head",
            );
            m.stem("visual_stem", &format!("{t}.visual_stem"));
            m.linear("visual_prior.logits", "visual_dist_head.prior_head", true);
        }
        _ => {
            m.visual_vae(cfg, "encoder", "state_decoder", "dist_head.post_head");
            m.stem("visual_stem", &format!("{t}.stem"));
            m.linear("visual_prior.logits", "dist_head.prior_head", true);
        }
    }
    m.layer_norm("transformer.input_norm", &format!("{t}.layer_norm"));
    if agent == "visual" {
        m.same(
            "transformer.temporal_embedding".into(),
            format!("{t}.position_encoding.pos_emb.weight"),
        );
        for i in 0..cfg.num_layers {
            m.attention(
                &format!("transformer.layers.{i}.temporal"),
                &format!("{t}.layer_stack.{i}"),
            );
        }
        for (o, r) in [
            ("reward_decoder", "reward_decoder"),
            ("termination_decoder", "termination_decoder"),
        ] {
            m.mlp(&format!("{o}.body"), &format!("{r}.backbone"), 2, 0);
        }
        m.linear("reward_decoder.out", "reward_decoder.head", true);
        m.linear(
            "termination_decoder.out",
            "termination_decoder.head.0",
            true,
        );
    } else {
        m.same(
            "transformer.spatial_embedding".into(),
            format!("{t}.position_encoding.spatial_emb.weight"),
        );
        m.same(
            "transformer.temporal_embedding".into(),
            format!("{t}.position_encoding.temporal_emb.weight"),
        );
        for i in 0..cfg.num_layers {
            m.attention(
                &format!("transformer.layers.{i}.spatial"),
                &format!("{t}.layer_stack.{}", 2 * i),
            );
            m.attention(
                &format!("transformer.layers.{i}.temporal"),
                &format!("{t}.layer_stack.{}", 2 * i + 1),
            );
        }
        m.query_heads();
    }
    Ok(m.prefixed("", "world_model"))
}

/// For each of octorm's actor-critic inputs (its world-model features, [`WorldModel::features`]:
/// object latents, object hidden states, visual latent, visual hidden state), the index of the
/// same value in the reference's input: per object its latent then its hidden state
/// (`agents/vector`); the object latents, the visual latent, then every token's hidden state
/// (`agents/vector_visual`); the latent then the hidden state (`agents/visual`, the same order).
///
/// [`WorldModel::features`]: crate::model::WorldModel::features
pub fn feature_order(cfg: &WorldModelConfig) -> Result<Vec<usize>, String> {
    let agent = reference_agent(cfg)?;
    let (k, z, d, v) = (
        cfg.object_tokens(),
        cfg.obj_latent_dim(),
        cfg.d_model,
        cfg.vis_latent_dim(),
    );
    let order = match agent {
        "vector" => {
            let latents = (0..k * z).map(|j| (j / z) * (z + d) + j % z);
            let hidden = (0..k * d).map(|j| (j / d) * (z + d) + z + j % d);
            latents.chain(hidden).collect()
        }
        "vector_visual" => {
            let object_latents = 0..k * z;
            let object_hidden = (0..k * d).map(|j| k * z + v + j);
            let visual_latent = (0..v).map(|j| k * z + j);
            let visual_hidden = (0..d).map(|j| k * z + v + k * d + j);
            object_latents
                .chain(object_hidden)
                .chain(visual_latent)
                .chain(visual_hidden)
                .collect()
        }
        _ => (0..v + d).collect(),
    };
    Ok(order)
}

/// Every actor-critic parameter of `agent` (reading features of `wm`), by octorm path, with its
/// source under the reference's names (`actor_critic.` prefixed).
pub fn agent_map(
    agent: &AgentConfig,
    wm: &WorldModelConfig,
) -> Result<Vec<(String, Source)>, String> {
    let order = feature_order(wm)?;
    let mut m = Map { pairs: Vec::new() };
    for head in ["actor", "critic", "slow_critic"] {
        m.mlp(
            &format!("{head}.body"),
            &format!("{head}.mlp"),
            agent.layers,
            0,
        );
        // The first layer reads the features: its rows in octorm's order.
        let first = format!("{head}.body.layers.0.linear.weight");
        let slot = m
            .pairs
            .iter_mut()
            .find(|(o, _)| *o == first)
            .expect("a first layer");
        slot.1 = Source::TransposedRows(format!("{head}.mlp.0.weight"), order.clone());
        m.linear(
            &format!("{head}.out"),
            &format!("{head}.mlp.{}", 3 * agent.layers),
            true,
        );
    }
    Ok(m.prefixed("", "actor_critic"))
}
