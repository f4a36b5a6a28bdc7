//! `[agent]`, `[train]`, `[eval]` and `[logging]`: the actor-critic, the schedule, scoring and
//! reporting.

use super::checker::Checker;
use super::cross;
use crate::config::schema::{
    AgentSection, EvalSection, LoggingSection, TrainSection, WorldModelSection,
};

pub(super) fn validate_agent(v: &mut Checker, a: &AgentSection) {
    v.within("agent.hidden", a.hidden, 1, 65_536);
    v.within("agent.layers", a.layers, 1, 64);
    v.within("agent.critic_bins", a.critic_bins, 2, 4096);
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
}

/// `wm` is for the windows' bounds ([`cross::check_windows`]), checked where the window keys
/// fall among the section's.
pub(super) fn validate_train(v: &mut Checker, t: &TrainSection, wm: &WorldModelSection) {
    v.at_least("train.total_steps", t.total_steps, 1);
    v.non_negative("train.train_ratio", t.train_ratio);
    v.within("train.batch_size", t.batch_size, 1, 4096);
    v.within("train.batch_length", t.batch_length, 2, 1024);
    v.within("train.imagine_batch_size", t.imagine_batch_size, 1, 65_536);
    v.within("train.imagine_context", t.imagine_context, 1, 1024);
    v.within("train.imagine_horizon", t.imagine_horizon, 1, 1024);
    v.within("train.imagine_every", t.imagine_every, 1, 64);
    v.at_least("train.env_context", t.env_context, 1);
    v.at_most("train.replay_capacity", t.replay_capacity, 100_000_000);
    cross::check_windows(v, t, wm);
    v.in_range("train.epsilon", t.epsilon, 0.0, 1.0, false);
    if let Some(b) = t.random_baseline {
        v.check(b.is_finite(), "train.random_baseline", || {
            format!("must be a finite return (got {b})")
        });
    }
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
}

pub(super) fn validate_eval(v: &mut Checker, e: &EvalSection) {
    v.at_least("eval.episodes", e.episodes, 1);
}

pub(super) fn validate_logging(v: &mut Checker, l: &LoggingSection) {
    v.at_least("logging.log_every", l.log_every, 1);
}
