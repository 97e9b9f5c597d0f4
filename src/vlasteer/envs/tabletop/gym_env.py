"""A gymnasium single-environment view of the tabletop (for tools that expect ``gymnasium.Env``).

The episode's task, condition and perturbation come from the constructor or ``reset(options=...)``,
and ``reset(seed=s)`` makes the initial state a function of ``s``. Every state entry lies in [-1, 1]
(its layout is in ``env.py``). Reward is 1 on the step the task succeeds (then ``terminated``);
running out of steps is ``truncated``.
"""

from __future__ import annotations

from typing import Any
from typing import ClassVar

import gymnasium as gym
import numpy as np
from gymnasium import spaces

from vlasteer.environment import EpisodeSpec
from vlasteer.envs.tabletop.env import ACTION_DIM
from vlasteer.envs.tabletop.env import STATE_DIM
from vlasteer.envs.tabletop.env import TabletopConfig
from vlasteer.envs.tabletop.env import TabletopEnv
from vlasteer.errors import VlasteerError


class TabletopGymEnv(gym.Env):
    metadata: ClassVar[dict] = {"render_modes": ["rgb_array"], "render_fps": 20}

    def __init__(
        self,
        task: str = "cube_sort",
        condition: str = "nominal",
        perturbation: str = "nominal",
        config: TabletopConfig | None = None,
        render_mode: str | None = None,
    ) -> None:
        self.config = config or TabletopConfig()
        self.env = TabletopEnv(1, self.config)
        self.spec_defaults = {"task": task, "condition": condition, "perturbation": perturbation}
        # Validate names now rather than at the first reset.
        self.env.reset([EpisodeSpec(**self.spec_defaults)])
        S = self.config.image_size
        image = spaces.Box(0, 255, (S, S, 3), np.uint8)
        self.observation_space = spaces.Dict(
            {
                "agent_image": image,
                "wrist_image": image,
                "state": spaces.Box(-1.0, 1.0, (STATE_DIM,), np.float32),
            }
        )
        self.action_space = spaces.Box(-1.0, 1.0, (ACTION_DIM,), np.float32)
        self.render_mode = render_mode
        self._last: dict[str, np.ndarray] | None = None

    def _obs(self) -> dict[str, np.ndarray]:
        obs = self.env.observe()
        self._last = {k: v[0] for k, v in obs.items()}
        return self._last

    def _info(self) -> dict[str, Any]:
        info = self.env.info(0)
        return {
            "instruction": info.instruction,
            "subtask": self.env.current_subtask([0])[0],
            "success": bool(self.env.success()[0]),
            "max_steps": info.max_steps,
        }

    def reset(self, *, seed: int | None = None, options: dict[str, Any] | None = None):
        super().reset(seed=seed)
        unknown = sorted(set(options or {}) - set(self.spec_defaults))
        if unknown:
            raise VlasteerError(
                f"unknown reset options {unknown}; valid options: {sorted(self.spec_defaults)}"
            )
        fields = {**self.spec_defaults, **(options or {})}
        episode_seed = int(seed) if seed is not None else int(self.np_random.integers(0, 2**31 - 1))
        self.env.reset([EpisodeSpec(seed=episode_seed, **fields)])
        return self._obs(), self._info()

    def step(self, action):
        result = self.env.step(np.asarray(action, dtype=np.float32).reshape(1, ACTION_DIM))
        success = bool(result.success[0])
        done = bool(result.done[0])
        return self._obs(), float(success), success, done and not success, self._info()

    def render(self):
        if self._last is None:
            self._obs()
        return self._last["agent_image"]
