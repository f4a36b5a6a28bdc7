//! `[objects]` and `[world_model]`: what the model reads and its sizes, ranges and weights.

use super::checker::Checker;
use crate::config::schema::{ExtractorKind, ObjectsSection, WorldModelSection};

pub(super) fn validate_objects(v: &mut Checker, o: &ObjectsSection) {
    if matches!(o.extractor, ExtractorKind::Cutie | ExtractorKind::Sam2) {
        v.check(o.model_dir.is_some(), "objects.model_dir", || {
            "is not set, but objects.extractor names an ONNX model; set it to the export folder \
             holding manifest.json (see models/README.md)"
                .to_string()
        });
    }
    for (i, name) in o.names.iter().enumerate() {
        v.check(!name.trim().is_empty(), "objects.names", || {
            format!("object {i} has an empty name")
        });
        v.check(!o.names[..i].contains(name), "objects.names", || {
            format!("object name `{name}` appears twice; names must be unique")
        });
    }
}

pub(super) fn validate_world_model(v: &mut Checker, wm: &WorldModelSection) {
    for (key, val, max) in [
        (
            "world_model.object_categoricals",
            wm.object_categoricals,
            1024,
        ),
        ("world_model.object_classes", wm.object_classes, 1024),
        ("world_model.object_hidden", wm.object_hidden, 65_536),
        ("world_model.object_embed", wm.object_embed, 65_536),
        (
            "world_model.visual_categoricals",
            wm.visual_categoricals,
            1024,
        ),
        ("world_model.visual_classes", wm.visual_classes, 1024),
        ("world_model.visual_channels", wm.visual_channels, 1024),
        ("world_model.visual_stages", wm.visual_stages, 8),
        ("world_model.d_model", wm.d_model, 8192),
        ("world_model.num_layers", wm.num_layers, 64),
        ("world_model.num_heads", wm.num_heads, 256),
        ("world_model.ffn_hidden", wm.ffn_hidden, 65_536),
        ("world_model.max_seq_len", wm.max_seq_len, 4096),
    ] {
        v.within(key, val, 1, max);
    }
    v.check(
        wm.num_heads == 0 || wm.d_model.is_multiple_of(wm.num_heads),
        "world_model.num_heads",
        || {
            format!(
                "must divide world_model.d_model = {} (got {})",
                wm.d_model, wm.num_heads
            )
        },
    );
    v.in_range("world_model.unimix", wm.unimix, 0.0, 1.0, true);
    v.in_range("world_model.dropout", wm.dropout, 0.0, 1.0, true);
    v.within("world_model.reward_bins", wm.reward_bins, 2, 4096);
    v.check(
        wm.reward_low < wm.reward_high,
        "world_model.reward_high",
        || {
            format!(
                "must be greater than world_model.reward_low = {} (got {})",
                wm.reward_low, wm.reward_high
            )
        },
    );
    v.non_negative("world_model.free_bits", wm.free_bits);
    for (key, val) in [
        (
            "world_model.reconstruction_weight",
            wm.reconstruction_weight,
        ),
        ("world_model.reward_weight", wm.reward_weight),
        ("world_model.termination_weight", wm.termination_weight),
        ("world_model.dynamics_weight", wm.dynamics_weight),
        (
            "world_model.representation_weight",
            wm.representation_weight,
        ),
    ] {
        v.non_negative(key, val);
    }
    v.positive("world_model.learning_rate", wm.learning_rate);
    v.positive("world_model.adam_epsilon", wm.adam_epsilon);
    v.positive("world_model.grad_clip", wm.grad_clip);
}
