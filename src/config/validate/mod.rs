//! Range and cross-field checks. Each problem is `(dotted key, what is wrong and what is
//! accepted)`; [`super::parse`] locates the key in the file or the `--set` that set it.
//!
//! One function per section, in the file's section order, and the checks that read two
//! sections in [`cross`], called where their keys fall in that order, so the problems come out
//! in a stable order a reader can follow.

mod checker;
mod cross;
mod env;
mod model;
mod training;

use super::schema::*;
use checker::Checker;

/// Every problem in `config`, in section order. Empty means valid.
pub fn validate(c: &Config) -> Vec<(String, String)> {
    let mut v = Checker {
        problems: Vec::new(),
    };
    env::validate_env(&mut v, &c.env);
    cross::check_image_size(&mut v, &c.env, &c.world_model);
    cross::check_modules(&mut v, &c.objects, &c.world_model);
    model::validate_objects(&mut v, &c.objects);
    model::validate_world_model(&mut v, &c.world_model);
    training::validate_agent(&mut v, &c.agent);
    training::validate_train(&mut v, &c.train, &c.world_model);
    training::validate_eval(&mut v, &c.eval);
    training::validate_logging(&mut v, &c.logging);
    v.problems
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
