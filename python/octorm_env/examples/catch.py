"""Catch, octorm's toy game (``src/env/catch.rs``), as a Gymnasium environment.

A ball a few pixels wide falls from the top, drifting sideways and bouncing off the walls; the
paddle at the bottom catches it (+1) or misses it (-1), and the next ball starts. The
background is a band pattern that scrolls and changes colour every step, so most of a frame's
pixel variance is background while the decisive objects are tiny.

The port exists so the trainer's remote environment can be checked against a game whose
behaviour it already knows: the geometry, colours, rewards and actions are the Rust game's.
The random stream is numpy's, not ChaCha8, so a seed gives a different (but as
deterministic) episode than on the Rust side. octorm's object extractor finds the ball and
the paddle by their exact colours, which the background never produces (its channels stay in
40..169).
"""

from __future__ import annotations

from typing import Any, Dict, List, Optional, Tuple

import gymnasium
import numpy as np
from gymnasium import spaces

BALL_COLOUR = (255, 255, 255)
PADDLE_COLOUR = (255, 220, 0)
OBJECT_NAMES = ("ball", "paddle")


class CatchEnv(gymnasium.Env):
    """The catch game at ``env.catch``'s defaults (every setting can be changed, as in the
    ``[env.catch]`` section).

    ``keys=True`` makes the actions two held keys, LEFT and RIGHT (``MultiBinary(2)``; both or
    neither stay), instead of ``Discrete(3)`` NOOP/LEFT/RIGHT.
    """

    metadata = {"render_modes": ["rgb_array"], "render_fps": 15}

    def __init__(
        self,
        render_mode: Optional[str] = "rgb_array",
        *,
        size: int = 128,
        ball_size: int = 4,
        paddle_width: int = 20,
        paddle_height: int = 4,
        paddle_speed: int = 8,
        fall_speed: int = 8,
        max_drift: int = 2,
        balls: int = 10,
        background: bool = True,
        keys: bool = False,
    ) -> None:
        if render_mode not in (None, "rgb_array"):
            raise ValueError(f"catch renders only 'rgb_array', not {render_mode!r}")
        if not (ball_size <= size and paddle_width <= size and paddle_height + 2 <= size and balls >= 1):
            raise ValueError("catch settings do not fit the frame (or balls is 0)")
        self.render_mode = render_mode
        self.size = int(size)
        self.ball_size = int(ball_size)
        self.paddle_width = int(paddle_width)
        self.paddle_height = int(paddle_height)
        self.paddle_speed = int(paddle_speed)
        self.fall_speed = int(fall_speed)
        self.max_drift = int(max_drift)
        self.balls = int(balls)
        self.background = bool(background)
        self.keys = bool(keys)
        self.action_space = spaces.MultiBinary(2) if self.keys else spaces.Discrete(3)
        self.observation_space = spaces.Box(0, 255, (self.size, self.size, 3), dtype=np.uint8)
        n = self.size
        ys, xs = np.mgrid[0:n, 0:n]
        self._diag = xs + ys  # the band pattern is a function of x + y only
        self.ball = (0, 0)
        self.drift = 0
        self.paddle_x = 0
        self.balls_left = 0
        self.t = 0
        self.started = False

    def get_action_meanings(self) -> List[str]:
        return ["LEFT", "RIGHT"] if self.keys else ["NOOP", "LEFT", "RIGHT"]

    @property
    def paddle_y(self) -> int:
        return self.size - self.paddle_height - 2

    def _spawn_ball(self) -> None:
        max_x = self.size - self.ball_size
        d = self.max_drift
        self.ball = (int(self.np_random.integers(0, max_x + 1)), 0)
        self.drift = int(self.np_random.integers(-d, d + 1))

    def object_rect(self, which: int) -> Tuple[int, int, int, int]:
        """``(x, y, width, height)`` of object 1 (ball) or 2 (paddle), clipped to the frame."""
        n = self.size
        if which == 1:
            x, y, w, h = self.ball[0], self.ball[1], self.ball_size, self.ball_size
        else:
            x, y, w, h = self.paddle_x, self.paddle_y, self.paddle_width, self.paddle_height
        x0, y0 = min(max(x, 0), n), min(max(y, 0), n)
        x1, y1 = min(max(x + w, 0), n), min(max(y + h, 0), n)
        return x0, y0, x1 - x0, y1 - y0

    def _hue(self, k: int) -> Tuple[int, int, int]:
        a = (self.t * 2 + k * 40) % 160
        return 60 + a // 2, 40 + (160 - a) // 2, 90 + (a % 80)

    def render(self) -> np.ndarray:
        n = self.size
        frame = np.zeros((n, n, 3), dtype=np.uint8)
        if self.background:
            # Diagonal bands that scroll two pixels a step while their two colours cycle, so
            # consecutive frames differ almost everywhere.
            band = ((self._diag + 2 * self.t) // 12) % 2
            colours = np.array([self._hue(0), self._hue(2)], dtype=np.uint8)
            frame[:] = colours[band]
        for which, colour in ((1, BALL_COLOUR), (2, PADDLE_COLOUR)):
            x0, y0, w, h = self.object_rect(which)
            frame[y0 : y0 + h, x0 : x0 + w] = colour
        return frame

    def object_masks(self) -> np.ndarray:
        """Per-pixel object ids (0 background, 1 ball, 2 paddle), as the Rust game's."""
        mask = np.zeros((self.size, self.size), dtype=np.uint8)
        for which in (1, 2):
            x0, y0, w, h = self.object_rect(which)
            mask[y0 : y0 + h, x0 : x0 + w] = which
        return mask

    def reset(self, *, seed: Optional[int] = None, options: Optional[Dict[str, Any]] = None) -> Tuple[np.ndarray, Dict[str, Any]]:
        super().reset(seed=seed)
        self.paddle_x = (self.size - self.paddle_width) // 2
        self.balls_left = self.balls
        self.t = int(self.np_random.integers(0, 1000))
        self._spawn_ball()
        self.started = True
        return self.render(), {}

    def step(self, action: Any) -> Tuple[np.ndarray, float, bool, bool, Dict[str, Any]]:
        if not self.started:
            raise RuntimeError("catch: step before reset (or after the episode ended); call reset()")
        speed = self.paddle_speed
        if self.keys:
            bits = np.asarray(action).reshape(-1)
            if bits.shape != (2,) or not np.isin(bits, (0, 1)).all():
                raise ValueError(f"catch with keys=True takes two 0/1 keys (LEFT, RIGHT), got {action!r}")
            mask = int(bits[0]) | (int(bits[1]) << 1)
            # Bit 0 holds LEFT, bit 1 RIGHT; both cancel.
            dx = {1: -speed, 2: speed}.get(mask, 0)
        else:
            a = int(action)
            if a not in (0, 1, 2):
                raise ValueError(f"catch takes actions 0 (NOOP), 1 (LEFT), 2 (RIGHT), got {action!r}")
            dx = (0, -speed, speed)[a]
        n = self.size
        pw, bs = self.paddle_width, self.ball_size
        self.paddle_x = min(max(self.paddle_x + dx, 0), n - pw)
        x = self.ball[0] + self.drift
        if x < 0 or x > n - bs:
            self.drift = -self.drift
            x = min(max(x, 0), n - bs)
        self.ball = (x, self.ball[1] + self.fall_speed)
        self.t += 1

        reward = 0.0
        terminated = False
        if self.ball[1] + bs >= self.paddle_y:
            caught = self.ball[0] + bs > self.paddle_x and self.ball[0] < self.paddle_x + pw
            reward = 1.0 if caught else -1.0
            self.balls_left -= 1
            if self.balls_left == 0:
                terminated = True
                self.started = False
            else:
                self._spawn_ball()
        return self.render(), reward, terminated, False, {}
