//! Checks that read two sections: the frame against the encoder, the object module against
//! the objects named, and the training windows against the positions the model embeds.

use super::checker::Checker;
use crate::config::schema::{
    Backbone, EnvSection, ExtractorKind, Modules, ObjectsSection, TrainSection, WorldModelSection,
};

/// `env.image_size` must halve exactly `world_model.visual_stages` times.
pub(super) fn check_image_size(v: &mut Checker, e: &EnvSection, wm: &WorldModelSection) {
    let stages = wm.visual_stages.min(16) as u32;
    v.check(
        e.image_size >= 8 && e.image_size <= 512 && e.image_size.is_multiple_of(1 << stages),
        "env.image_size",
        || {
            format!(
                "must be in 8..=512 and divisible by 2^world_model.visual_stages = {} (got {})",
                1u32 << stages,
                e.image_size
            )
        },
    );
}

/// The modules the world model reads need their inputs: named objects and an extractor for
/// the object module, one visual token for the STORM backbone.
pub(super) fn check_modules(v: &mut Checker, o: &ObjectsSection, wm: &WorldModelSection) {
    if wm.modules.has_objects() {
        v.check(!o.names.is_empty(), "objects.names", || {
            format!(
                "the object module is on (world_model.modules = \"{}\") but no objects are named; \
                 name at least one object, or set world_model.modules = \"visual\"",
                modules_name(wm.modules)
            )
        });
        v.check(
            o.extractor != ExtractorKind::None,
            "objects.extractor",
            || {
                format!(
                    "is \"none\" but the object module is on (world_model.modules = \"{}\"); \
                 accepted: \"builtin\", \"cutie\", \"sam2\", or set world_model.modules = \"visual\"",
                    modules_name(wm.modules)
                )
            },
        );
    }
    if wm.backbone == Some(Backbone::Storm) {
        v.check(wm.modules == Modules::Visual, "world_model.backbone", || {
            format!(
                "is \"storm\", which reads one visual token per step, but world_model.modules = \"{}\"; \
                 set world_model.modules = \"visual\", or backbone = \"spatial_temporal\" (or leave it unset)",
                modules_name(wm.modules)
            )
        });
    }
}

fn modules_name(m: Modules) -> &'static str {
    match m {
        Modules::Both => "both",
        Modules::Objects => "objects",
        Modules::Visual => "visual",
    }
}

/// Training, imagination and acting windows must fit the model's positions.
pub(super) fn check_windows(v: &mut Checker, t: &TrainSection, wm: &WorldModelSection) {
    let max_len = wm.max_seq_len;
    v.check(t.batch_length <= max_len, "train.batch_length", || {
        format!(
            "must be at most world_model.max_seq_len = {max_len} (got {})",
            t.batch_length
        )
    });
    v.check(
        t.imagine_context + t.imagine_horizon <= max_len,
        "train.imagine_horizon",
        || {
            format!(
                "train.imagine_context + train.imagine_horizon must be at most world_model.max_seq_len = {max_len} (got {} + {})",
                t.imagine_context, t.imagine_horizon
            )
        },
    );
    // The world model trains on windows of batch_length steps that start at position 0, so
    // its learned temporal embedding has never seen later positions: imagination or acting
    // there runs on untrained rows (random rewards and continuations at the horizon's end).
    v.check(
        t.imagine_context + t.imagine_horizon > max_len
            || t.imagine_context + t.imagine_horizon <= t.batch_length,
        "train.imagine_horizon",
        || {
            format!(
                "train.imagine_context + train.imagine_horizon must be at most train.batch_length = {} (got {} + {}): the world model is trained on positions below batch_length only",
                t.batch_length, t.imagine_context, t.imagine_horizon
            )
        },
    );
    v.check(t.env_context <= t.batch_length, "train.env_context", || {
        format!(
            "must be at most train.batch_length = {} (got {}): the world model is trained on positions below batch_length only",
            t.batch_length, t.env_context
        )
    });
    v.check(t.env_context <= max_len, "train.env_context", || {
        format!(
            "must be at most world_model.max_seq_len = {max_len} (got {})",
            t.env_context
        )
    });
}
