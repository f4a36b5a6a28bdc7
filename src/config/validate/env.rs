//! `[env]`: the game each kind plays, and the protocol every kind shares.

use super::checker::Checker;
use crate::config::schema::{CatchSection, EnvKind, EnvSection};

pub(super) fn validate_env(v: &mut Checker, e: &EnvSection) {
    match e.kind {
        EnvKind::Atari => validate_atari(v, e),
        EnvKind::Catch => validate_catch(v, &e.catch),
        EnvKind::HollowKnight => {
            validate_link(v, e);
            validate_hollow_knight(v, e);
        }
        EnvKind::Remote => {
            validate_link(v, e);
            validate_remote(v, e);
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
}

#[cfg(feature = "atari")]
fn validate_atari(v: &mut Checker, e: &EnvSection) {
    use crate::env::games;
    v.check(games::is_known_game(&e.game), "env.game", || {
        format!(
            "unknown Atari game `{}`; accepted: {}",
            e.game,
            games::known_games().join(", ")
        )
    });
}

/// Without ALE no game can run, so the kind itself is the problem, whatever the game.
#[cfg(not(feature = "atari"))]
fn validate_atari(v: &mut Checker, _: &EnvSection) {
    v.check(false, "env.kind", || {
        "this octorm was built without the `atari` feature (no ALE), so it has no Atari games"
            .to_string()
    });
}

fn validate_catch(v: &mut Checker, k: &CatchSection) {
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

/// The connection settings Hollow Knight and remote games share.
fn validate_link(v: &mut Checker, e: &EnvSection) {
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
    v.positive("env.connect_timeout_secs", e.connect_timeout_secs);
    v.positive("env.step_timeout_secs", e.step_timeout_secs);
    v.positive("env.reset_timeout_secs", e.reset_timeout_secs);
    v.non_negative("env.reconnect_backoff_secs", e.reconnect_backoff_secs);
    v.non_negative("env.reconnect_max_secs", e.reconnect_max_secs);
}

fn validate_hollow_knight(v: &mut Checker, e: &EnvSection) {
    v.positive("env.nail_damage", e.nail_damage);
    v.non_negative("env.minor_enemy_weight", e.minor_enemy_weight);
    v.non_negative("env.heal_reward", e.heal_reward);
    v.check(!e.hub_scene.trim().is_empty(), "env.hub_scene", || {
        "must name a scene (the reference: `GG_Workshop`)".to_string()
    });
}

fn validate_remote(v: &mut Checker, e: &EnvSection) {
    let r = &e.remote;
    if let Some(space) = &r.action_space {
        v.check(
            ["discrete", "multi_binary", "multi_discrete"].contains(&space.as_str()),
            "env.remote.action_space",
            || format!("must be `discrete`, `multi_binary` or `multi_discrete` (got `{space}`)"),
        );
    }
    if let Some(n) = r.actions {
        v.check(n >= 1, "env.remote.actions", || {
            "must be at least 1".to_string()
        });
    }
    for (key, side) in [
        ("env.remote.width", r.width),
        ("env.remote.height", r.height),
    ] {
        if let Some(side) = side {
            v.check((1..=16_384).contains(&side), key, || {
                format!("must be 1..=16384 pixels (got {side})")
            });
        }
    }
}
