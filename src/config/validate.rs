//! Range and cross-field checks. Each problem is `(dotted key, what is wrong and what is
//! accepted)`; [`super::parse`] locates the key in the file or the `--set` that set it.

use super::schema::*;

struct Checker {
    problems: Vec<(String, String)>,
}

impl Checker {
    fn check(&mut self, ok: bool, key: &str, message: impl FnOnce() -> String) {
        if !ok {
            self.problems.push((key.to_string(), message()));
        }
    }

    fn at_least<T: PartialOrd + std::fmt::Display + Copy>(&mut self, key: &str, v: T, min: T) {
        self.check(v >= min, key, || {
            format!("must be at least {min} (got {v})")
        });
    }

    fn positive(&mut self, key: &str, v: f64) {
        self.check(v.is_finite() && v > 0.0, key, || {
            format!("must be a positive number (got {v})")
        });
    }

    fn non_negative(&mut self, key: &str, v: f64) {
        self.check(v.is_finite() && v >= 0.0, key, || {
            format!("must be zero or positive (got {v})")
        });
    }

    /// `lo <= v <= hi` (or `< hi` when `hi_open`).
    fn in_range(&mut self, key: &str, v: f64, lo: f64, hi: f64, hi_open: bool) {
        let ok = v >= lo && if hi_open { v < hi } else { v <= hi };
        let close = if hi_open { ')' } else { ']' };
        self.check(ok, key, || {
            format!("must be in [{lo}, {hi}{close} (got {v})")
        });
    }
}

/// Every problem in `config`, in section order. Empty means valid.
pub fn validate(c: &Config) -> Vec<(String, String)> {
    let mut v = Checker {
        problems: Vec::new(),
    };

    // [env]
    let e = &c.env;
    match e.kind {
        #[cfg(feature = "atari")]
        EnvKind::Atari => {
            let known = crate::env::atari::is_known_game(&e.game);
            v.check(known, "env.game", || {
                format!(
                    "unknown Atari game `{}`; accepted: {}",
                    e.game,
                    crate::env::atari::known_games().join(", ")
                )
            });
        }
        #[cfg(not(feature = "atari"))]
        EnvKind::Atari => v.check(false, "env.kind", || {
            "this octorm was built without the `atari` feature (no ALE), so it has no Atari games"
                .to_string()
        }),
        EnvKind::Catch => {
            let k = &e.catch;
            v.at_least("env.catch.size", k.size, 16);
            v.check(k.size <= 1024, "env.catch.size", || {
                format!("must be at most 1024 (got {})", k.size)
            });
            for (key, val) in [
                ("env.catch.ball_size", k.ball_size),
                ("env.catch.paddle_width", k.paddle_width),
                ("env.catch.paddle_height", k.paddle_height),
                ("env.catch.paddle_speed", k.paddle_speed),
                ("env.catch.fall_speed", k.fall_speed),
                ("env.catch.balls", k.balls),
            ] {
                v.at_least(key, val, 1);
            }
            v.check(k.ball_size < k.size / 2, "env.catch.ball_size", || {
                format!(
                    "must be less than half of env.catch.size = {} (got {})",
                    k.size, k.ball_size
                )
            });
            v.check(k.paddle_width < k.size, "env.catch.paddle_width", || {
                format!(
                    "must be less than env.catch.size = {} (got {})",
                    k.size, k.paddle_width
                )
            });
            v.check(
                k.paddle_height < k.size / 2,
                "env.catch.paddle_height",
                || {
                    format!(
                        "must be less than half of env.catch.size = {} (got {})",
                        k.size, k.paddle_height
                    )
                },
            );
        }
        EnvKind::HollowKnight => {
            let port_ok = e
                .address
                .rsplit_once(':')
                .is_some_and(|(host, port)| !host.is_empty() && port.parse::<u16>().is_ok());
            v.check(port_ok, "env.address", || {
                format!(
                    "must be `host:port` (for example `192.168.1.20:7799`), got `{}`",
                    e.address
                )
            });
            v.check(
                !(e.token.is_some() && e.token_file.is_some()),
                "env.token_file",
                || "set either env.token or env.token_file, not both".to_string(),
            );
            v.positive("env.nail_damage", e.nail_damage);
            v.non_negative("env.minor_enemy_weight", e.minor_enemy_weight);
            v.non_negative("env.heal_reward", e.heal_reward);
            v.check(!e.hub_scene.trim().is_empty(), "env.hub_scene", || {
                "must name a scene (the reference: `GG_Workshop`)".to_string()
            });
            v.positive("env.connect_timeout_secs", e.connect_timeout_secs);
            v.positive("env.step_timeout_secs", e.step_timeout_secs);
            v.positive("env.reset_timeout_secs", e.reset_timeout_secs);
            v.non_negative("env.reconnect_backoff_secs", e.reconnect_backoff_secs);
            v.non_negative("env.reconnect_max_secs", e.reconnect_max_secs);
        }
    }
    v.in_range(
        "env.repeat_action_probability",
        e.repeat_action_probability,
        0.0,
        1.0,
        true,
    );
    v.at_least("env.frame_skip", e.frame_skip, 1);
    v.check(e.noop_max <= 1000, "env.noop_max", || {
        format!("must be at most 1000 raw frames (got {})", e.noop_max)
    });
    v.check(
        e.max_episode_frames >= u64::from(e.frame_skip.max(1)),
        "env.max_episode_frames",
        || {
            format!(
                "must be at least one agent step, env.frame_skip = {} frames (got {})",
                e.frame_skip, e.max_episode_frames
            )
        },
    );
    let stages = c.world_model.visual_stages.min(16) as u32;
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

    // [objects]
    let o = &c.objects;
    let wm = &c.world_model;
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

    // [world_model]
    for (key, val) in [
        ("world_model.object_categoricals", wm.object_categoricals),
        ("world_model.object_classes", wm.object_classes),
        ("world_model.object_hidden", wm.object_hidden),
        ("world_model.object_embed", wm.object_embed),
        ("world_model.visual_categoricals", wm.visual_categoricals),
        ("world_model.visual_classes", wm.visual_classes),
        ("world_model.visual_channels", wm.visual_channels),
        ("world_model.visual_stages", wm.visual_stages),
        ("world_model.d_model", wm.d_model),
        ("world_model.num_layers", wm.num_layers),
        ("world_model.num_heads", wm.num_heads),
        ("world_model.ffn_hidden", wm.ffn_hidden),
        ("world_model.max_seq_len", wm.max_seq_len),
    ] {
        v.at_least(key, val, 1);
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
    v.at_least("world_model.reward_bins", wm.reward_bins, 2);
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

    // [agent]
    let a = &c.agent;
    v.at_least("agent.hidden", a.hidden, 1);
    v.at_least("agent.layers", a.layers, 1);
    v.at_least("agent.critic_bins", a.critic_bins, 2);
    v.check(a.gamma > 0.0 && a.gamma <= 1.0, "agent.gamma", || {
        format!("must be in (0, 1] (got {})", a.gamma)
    });
    v.in_range("agent.lambda", a.lambda, 0.0, 1.0, false);
    v.non_negative("agent.entropy_coef", a.entropy_coef);
    v.positive("agent.learning_rate", a.learning_rate);
    v.positive("agent.adam_epsilon", a.adam_epsilon);
    v.positive("agent.grad_clip", a.grad_clip);
    v.in_range(
        "agent.slow_critic_decay",
        a.slow_critic_decay,
        0.0,
        1.0,
        true,
    );
    v.in_range(
        "agent.return_norm_decay",
        a.return_norm_decay,
        0.0,
        1.0,
        true,
    );
    v.in_range(
        "agent.return_percentile_low",
        a.return_percentile_low,
        0.0,
        1.0,
        false,
    );
    v.check(
        a.return_percentile_high > a.return_percentile_low && a.return_percentile_high <= 1.0,
        "agent.return_percentile_high",
        || {
            format!(
                "must be in (agent.return_percentile_low = {}, 1] (got {})",
                a.return_percentile_low, a.return_percentile_high
            )
        },
    );

    // [train]
    let t = &c.train;
    v.at_least("train.total_steps", t.total_steps, 1);
    v.non_negative("train.train_ratio", t.train_ratio);
    v.at_least("train.batch_size", t.batch_size, 1);
    v.at_least("train.batch_length", t.batch_length, 2);
    v.at_least("train.imagine_batch_size", t.imagine_batch_size, 1);
    v.at_least("train.imagine_context", t.imagine_context, 1);
    v.at_least("train.imagine_horizon", t.imagine_horizon, 1);
    v.at_least("train.imagine_every", t.imagine_every, 1);
    v.at_least("train.env_context", t.env_context, 1);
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
    v.in_range("train.epsilon", t.epsilon, 0.0, 1.0, false);
    v.at_least("train.max_episode_steps", t.max_episode_steps, 1);
    v.check(
        t.replay_capacity >= t.batch_length as u64,
        "train.replay_capacity",
        || {
            format!(
                "must hold at least one sequence of train.batch_length = {} steps (got {})",
                t.batch_length, t.replay_capacity
            )
        },
    );
    v.in_range(
        "train.recency_fraction",
        t.recency_fraction,
        0.0,
        1.0,
        false,
    );
    v.check(
        t.recency_base.is_finite() && t.recency_base >= 1.0,
        "train.recency_base",
        || format!("must be at least 1 (got {})", t.recency_base),
    );
    v.at_least("train.checkpoint_every", t.checkpoint_every, 1);

    // [eval], [logging]
    v.at_least("eval.episodes", c.eval.episodes, 1);
    v.at_least("logging.log_every", c.logging.log_every, 1);

    v.problems
}

fn modules_name(m: Modules) -> &'static str {
    match m {
        Modules::Both => "both",
        Modules::Objects => "objects",
        Modules::Visual => "visual",
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn keys(c: &Config) -> Vec<String> {
        validate(c).into_iter().map(|(k, _)| k).collect()
    }

    fn pong() -> Config {
        let mut c = Config::default();
        c.objects.names = vec!["player".into(), "ball".into(), "opponent".into()];
        c
    }

    #[test]
    fn named_pong_is_valid() {
        assert!(validate(&pong()).is_empty(), "{:?}", validate(&pong()));
    }

    #[test]
    fn objects_module_needs_objects() {
        let mut c = pong();
        c.objects.names.clear();
        assert_eq!(keys(&c), ["objects.names"]);
        c.world_model.modules = Modules::Visual;
        assert!(keys(&c).is_empty());
        c.world_model.modules = Modules::Objects;
        c.objects.names = vec!["a".into()];
        c.objects.extractor = ExtractorKind::None;
        assert_eq!(keys(&c), ["objects.extractor"]);
    }

    #[test]
    fn storm_reads_the_visual_token_only() {
        let mut c = pong();
        c.world_model.backbone = Some(Backbone::Storm);
        assert_eq!(keys(&c), ["world_model.backbone"]);
        c.world_model.modules = Modules::Visual;
        assert!(keys(&c).is_empty());
        c.world_model.backbone = Some(Backbone::SpatialTemporal);
        assert!(keys(&c).is_empty());
    }

    #[test]
    fn ranges() {
        let mut c = pong();
        c.world_model.learning_rate = -1e-4;
        c.agent.gamma = 1.5;
        c.env.repeat_action_probability = 1.0;
        c.world_model.num_heads = 3;
        c.train.imagine_horizon = 100;
        c.objects.names.push("ball".into());
        c.env.game = "pongg".into();
        let k = keys(&c);
        for expected in [
            "env.game",
            "env.repeat_action_probability",
            "objects.names",
            "world_model.num_heads",
            "world_model.learning_rate",
            "agent.gamma",
            "train.imagine_horizon",
        ] {
            assert!(
                k.contains(&expected.to_string()),
                "{expected} missing from {k:?}"
            );
        }
        assert_eq!(k.len(), 7, "{k:?}");
    }

    #[test]
    fn imagination_and_acting_stay_inside_the_trained_positions() {
        let mut c = pong();
        c.train.batch_length = 20;
        c.train.imagine_context = 4;
        c.train.imagine_horizon = 16;
        assert!(keys(&c).is_empty());
        c.train.imagine_horizon = 17;
        assert_eq!(keys(&c), ["train.imagine_horizon"]);
        c.train.imagine_horizon = 16;
        c.train.env_context = 21;
        assert_eq!(keys(&c), ["train.env_context"]);
    }

    #[test]
    fn nan_is_rejected() {
        let mut c = pong();
        c.agent.learning_rate = f64::NAN;
        assert_eq!(keys(&c), ["agent.learning_rate"]);
    }
}
