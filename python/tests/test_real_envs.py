"""Real games served and stepped: MiniGrid and ALE Pong (skipped where not installed)."""

from __future__ import annotations

import gymnasium
import numpy as np
import pytest
from conftest import running

from octorm_env.client import GameClient


def test_minigrid_empty_5x5():
    pytest.importorskip("minigrid")
    with running(lambda: gymnasium.make("MiniGrid-Empty-5x5-v0", render_mode="rgb_array")) as srv:
        with GameClient(srv.address) as c:
            env = c.env
            assert env["name"] == "MiniGrid-Empty-5x5-v0"
            assert env["action_space"] == {
                "type": "discrete",
                "n": 7,
                "names": ["left", "right", "forward", "pickup", "drop", "toggle", "done"],
            }
            assert (env["width"], env["height"], env["lives"]) == (160, 160, False)
            a = c.reset(seed=1)
            b = c.reset(seed=1)
            np.testing.assert_array_equal(a.frame, b.frame)
            assert a.frame.shape == (160, 160, 3)
            seen = [c.step(action) for action in (2, 1, 2, 2)]
            assert all(o.frame.shape == (160, 160, 3) and "lives" not in o.header for o in seen)
            assert not np.array_equal(seen[0].frame, a.frame)  # forward moved the agent


def test_ale_pong():
    ale_py = pytest.importorskip("ale_py")
    gymnasium.register_envs(ale_py)
    make = lambda: gymnasium.make("ALE/Pong-v5", render_mode="rgb_array")  # noqa: E731
    with running(make, encoding="png") as srv:
        with GameClient(srv.address) as c:
            env = c.env
            assert env["name"] == "ALE/Pong-v5"
            assert env["action_space"] == {
                "type": "discrete",
                "n": 6,
                "names": ["NOOP", "FIRE", "RIGHT", "LEFT", "RIGHTFIRE", "LEFTFIRE"],
            }
            assert (env["width"], env["height"], env["lives"], env["encoding"]) == (160, 210, True, "png")
            first = c.reset(seed=2**64 - 1)
            assert first.frame.shape == (210, 160, 3) and first.lives == 0
            for action in (1, 2, 3, 0, 5):
                o = c.step(action)
                assert o.frame.shape == (210, 160, 3) and o.lives == 0
                assert isinstance(o.header["reward"], float)
            again = c.reset(seed=2**64 - 1)
            np.testing.assert_array_equal(again.frame, first.frame)
