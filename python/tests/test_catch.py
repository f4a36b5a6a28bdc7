"""The catch port against src/env/catch.rs: geometry, colours, rewards, actions."""

from __future__ import annotations

import gymnasium
import numpy as np
import pytest
from conftest import running

import octorm_env
from octorm_env.client import GameClient
from octorm_env.examples.catch import BALL_COLOUR, PADDLE_COLOUR, CatchEnv


def _count(frame: np.ndarray, colour) -> int:
    return int((frame == np.array(colour, dtype=np.uint8)).all(axis=-1).sum())


def test_registered_on_import_with_the_rust_defaults():
    assert octorm_env.CATCH_ID == "octorm_env/Catch-v0"
    env = gymnasium.make("octorm_env/Catch-v0")
    assert env.render_mode == "rgb_array"
    assert env.action_space == gymnasium.spaces.Discrete(3)
    assert env.observation_space == gymnasium.spaces.Box(0, 255, (128, 128, 3), np.uint8)
    assert env.unwrapped.get_action_meanings() == ["NOOP", "LEFT", "RIGHT"]
    keys = gymnasium.make("octorm_env/Catch-v0", keys=True)
    assert keys.action_space == gymnasium.spaces.MultiBinary(2)
    assert keys.unwrapped.get_action_meanings() == ["LEFT", "RIGHT"]


def test_masks_match_the_drawn_objects():
    env = CatchEnv()
    frame, _ = env.reset(seed=3)
    assert frame.shape == (128, 128, 3) and frame.dtype == np.uint8
    mask = env.object_masks()
    assert (mask == 1).sum() == 16 and (mask == 2).sum() == 20 * 4
    assert (frame[mask == 1] == BALL_COLOUR).all()
    assert (frame[mask == 2] == PADDLE_COLOUR).all()
    # The paddle starts centred on the row the Rust game puts it on.
    ys, xs = np.nonzero(mask == 2)
    assert (ys.min(), ys.max(), xs.min(), xs.max()) == (122, 125, 54, 73)
    assert _count(frame, BALL_COLOUR) == 16 and _count(frame, PADDLE_COLOUR) == 80
    np.testing.assert_array_equal(env.render(), frame)


def test_the_background_never_uses_the_object_colours():
    env = CatchEnv()
    env.reset(seed=0)
    seen = set()
    for t in range(160):  # the hues repeat every 80 steps; the bands every 6
        env.t = t
        for k in (0, 2):
            seen.add(env._hue(k))
        frame = env.render()
        mask = env.object_masks()
        bg = frame[mask == 0]
        assert not (bg == BALL_COLOUR).all(axis=-1).any()
        assert not (bg == PADDLE_COLOUR).all(axis=-1).any()
    for colour in seen:
        assert 40 <= min(colour) and max(colour) <= 169
    plain = CatchEnv(background=False)
    frame, _ = plain.reset(seed=1)
    assert (frame[plain.object_masks() == 0] == 0).all()


def test_the_background_moves():
    env = CatchEnv()
    a, _ = env.reset(seed=9)
    b, *_ = env.step(1)
    assert (a != b).any(axis=-1).sum() > 128 * 128 / 4


def _play(env: CatchEnv, seed: int, policy) -> tuple:
    env.reset(seed=seed)
    ret, steps = 0.0, 0
    while True:
        _, r, terminated, truncated, _ = env.step(policy(env))
        ret += r
        steps += 1
        assert not truncated
        if terminated:
            return ret, steps


def test_tracking_the_ball_wins_and_standing_still_loses():
    env = CatchEnv()

    def track(e: CatchEnv) -> int:
        centre = e.paddle_x + e.paddle_width // 2
        ball = e.ball[0] + e.ball_size // 2
        return 1 if ball < centre - 2 else 2 if ball > centre + 2 else 0

    ret, steps = _play(env, 1, track)
    assert ret == 10.0
    per_ball = (env.paddle_y - env.ball_size) // env.fall_speed
    assert steps >= 10 * per_ball
    still = np.mean([_play(env, seed, lambda e: 0)[0] for seed in range(20)])
    assert still < -3.0
    with pytest.raises(RuntimeError, match="after the episode ended"):
        env.step(0)


def test_deterministic_per_seed():
    a, b = CatchEnv(), CatchEnv()
    np.testing.assert_array_equal(a.reset(seed=9)[0], b.reset(seed=9)[0])
    for i in range(40):
        sa, sb = a.step(i % 3), b.step(i % 3)
        np.testing.assert_array_equal(sa[0], sb[0])
        assert sa[1:4] == sb[1:4]


def test_keys_move_the_paddle_and_both_cancel():
    env = CatchEnv(keys=True)
    env.reset(seed=2)
    x = env.paddle_x
    env.step(np.array([1, 0], dtype=np.int8))
    assert env.paddle_x == x - 8
    env.step(np.array([0, 1], dtype=np.int8))
    env.step(np.array([1, 1], dtype=np.int8))
    env.step(np.array([0, 0], dtype=np.int8))
    assert env.paddle_x == x
    with pytest.raises(ValueError):
        env.step(np.array([2, 0]))


def test_catch_is_served_with_its_names():
    with running(lambda: gymnasium.make("octorm_env/Catch-v0", keys=True), objects=["ball", "paddle"]) as srv:
        with GameClient(srv.address) as c:
            env = c.env
            assert env["name"] == "octorm_env/Catch-v0"
            assert env["action_space"] == {"type": "multi_binary", "n": 2, "names": ["LEFT", "RIGHT"]}
            assert (env["width"], env["height"], env["objects"]) == (128, 128, ["ball", "paddle"])
            o = c.reset(seed=5)
            assert _count(o.frame, BALL_COLOUR) == 16 and _count(o.frame, PADDLE_COLOUR) == 80
            total = 0.0
            while True:
                o = c.step([0, 0])
                total += o.reward
                if o.terminated:
                    break
            assert o.frame_index >= 140 and -10 <= total <= 10 and total != 0
