"""Small environments whose every behaviour a test can choose: the action space, where frames
come from, and each way an environment can fail."""

from __future__ import annotations

from typing import Any, Callable, Dict, List, Optional, Tuple

import gymnasium
import numpy as np
from gymnasium import spaces


class ToyEnv(gymnasium.Env):
    """Frames of ``height x width`` filled from the env's random stream (so a seed fixes every
    frame), an episode of ``episode_len`` steps; ``render()`` gives ``255 - observation`` so a
    test can tell which source a frame came from."""

    metadata = {"render_modes": ["rgb_array"], "render_fps": 30}

    def __init__(
        self,
        render_mode: Optional[str] = "rgb_array",
        *,
        action_space: Optional[spaces.Space] = None,
        height: int = 6,
        width: int = 8,
        obs: str = "image",  # image | grey | grey2d | vector | dict | dict2
        episode_len: int = 5,
        truncate: bool = False,
        lives: Optional[int] = None,
        reward: Optional[Callable[[int], Any]] = None,
        step_raises_at: Optional[int] = None,
        resets_ok: Optional[int] = None,
        resize_at: Optional[int] = None,
        float_frame_at: Optional[int] = None,
        drop_lives_at: Optional[int] = None,
    ) -> None:
        self.render_mode = render_mode
        self.action_space = action_space if action_space is not None else spaces.Discrete(3)
        self.h, self.w = height, width
        self.kind = obs
        img = spaces.Box(0, 255, (height, width, 3), dtype=np.uint8)
        if obs == "image":
            self.observation_space = img
        elif obs == "grey":
            self.observation_space = spaces.Box(0, 255, (height, width, 1), dtype=np.uint8)
        elif obs == "grey2d":
            self.observation_space = spaces.Box(0, 255, (height, width), dtype=np.uint8)
        elif obs == "vector":
            self.observation_space = spaces.Box(-1.0, 1.0, (4,), dtype=np.float32)
        elif obs == "dict":
            self.observation_space = spaces.Dict({"image": img, "pos": spaces.Discrete(4)})
        elif obs == "dict2":
            self.observation_space = spaces.Dict({"image": img, "pixels": img})
        else:
            raise ValueError(obs)
        self.episode_len = episode_len
        self.truncate = truncate
        self.lives = lives
        self.reward_fn = reward
        self.step_raises_at = step_raises_at
        self.resets_ok = resets_ok
        self.resize_at = resize_at
        self.float_frame_at = float_frame_at
        self.drop_lives_at = drop_lives_at
        self.actions: List[Any] = []
        self.resets = 0
        self.seeds: List[Optional[int]] = []
        self.t = 0
        self.base = np.zeros((height, width, 3), dtype=np.uint8)
        self.closed = False

    def _image(self) -> np.ndarray:
        h, w = self.h, self.w
        if self.resize_at is not None and self.t >= self.resize_at:
            h += 1
        img = np.roll(self.base, self.t, axis=1)[:h] if h <= self.h else np.zeros((h, w, 3), np.uint8)
        if self.float_frame_at is not None and self.t >= self.float_frame_at:
            return img.astype(np.float32)
        return img

    def _obs(self) -> Any:
        img = self._image()
        if self.kind == "image":
            return img
        if self.kind == "grey":
            return img[:, :, :1]
        if self.kind == "grey2d":
            return img[:, :, 0]
        if self.kind == "vector":
            return np.zeros(4, dtype=np.float32)
        if self.kind == "dict":
            return {"image": img, "pos": 0}
        return {"image": img, "pixels": img}

    def render(self) -> Any:
        if self.render_mode != "rgb_array":
            return None
        img = self._image()
        return 255 - img if img.dtype == np.uint8 else img

    def _info(self) -> Dict[str, Any]:
        if self.lives is None:
            return {}
        if self.drop_lives_at is not None and self.t >= self.drop_lives_at:
            return {}
        return {"lives": max(self.lives - self.t // 2, 0)}

    def reset(self, *, seed: Optional[int] = None, options: Optional[Dict[str, Any]] = None) -> Tuple[Any, Dict[str, Any]]:
        super().reset(seed=seed)
        self.resets += 1
        self.seeds.append(seed)
        if self.resets_ok is not None and self.resets > self.resets_ok:
            raise RuntimeError("the game crashed while resetting")
        self.t = 0
        self.base = self.np_random.integers(0, 256, size=(self.h, self.w, 3), dtype=np.uint8)
        return self._obs(), self._info()

    def step(self, action: Any) -> Tuple[Any, Any, bool, bool, Dict[str, Any]]:
        self.actions.append(action)
        self.t += 1
        if self.step_raises_at is not None and self.t >= self.step_raises_at:
            raise ValueError("boom in step")
        reward = self.reward_fn(self.t) if self.reward_fn else float(self.t)
        end = self.t >= self.episode_len
        return self._obs(), reward, end and not self.truncate, end and self.truncate, self._info()

    def close(self) -> None:
        self.closed = True
