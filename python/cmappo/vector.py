"""Many teams stepped in Rust in one call.

:class:`TeamVectorEnv` steps ``num_envs`` teams of any size; :class:`VectorEnv`
is its one-agent case with Gymnasium's ``VectorEnv`` API. Both release the GIL
while stepping and write every result into arrays allocated once.

Autoreset is Gymnasium's ``NEXT_STEP`` mode: after a step in which team ``i``
terminated or truncated, the next ``step`` ignores team ``i``'s action,
starts its next episode and returns that episode's first observation with
reward 0 and neither flag set. Team ``i`` starts the episode of ``seed + i``;
later episodes take ``seed + num_envs``, ``seed + num_envs + 1``, ... in the
order the teams finish (team order within one call).
"""

from __future__ import annotations

from typing import Any

import gymnasium
import numpy as np
from gymnasium import spaces
from gymnasium.vector import AutoresetMode

from . import _core

_STATS = ("amd", "success", "coverage", "team_steps")


class TeamVectorEnv:
    """``num_envs`` teams of ``agents`` robots.

    ``step(actions)`` takes ``(num_envs, agents)`` action ids and returns
    ``(obs, rewards, terminated, truncated, infos)``: ``obs``
    ``(num_envs, agents, 5, H, W)`` (uint8, or float32 with
    ``obs_type="float32"``), ``rewards`` ``(num_envs, agents)`` float32, the
    flags ``(num_envs,)`` bool, and ``infos`` with the AMD, success, coverage
    and team steps of the episodes that ended on this step (NaN elsewhere, and
    a boolean mask under ``"_amd"`` etc., Gymnasium's convention).

    With ``copy=False`` the returned arrays are the environment's own buffers,
    overwritten by the next call (the fast path); with ``copy=True`` (the
    default) they are copies.
    """

    def __init__(
        self,
        num_envs: int,
        map_kind: str = "maze",
        agents: int = 4,
        height: int = 20,
        width: int = 20,
        stage: int = 4,
        scan_range: int = 1,
        max_steps: int = 1000,
        seed: int = 0,
        obs_type: str = "uint8",
        copy: bool = True,
    ) -> None:
        if obs_type not in ("uint8", "float32"):
            raise ValueError(f"obs_type: {obs_type!r} is not 'uint8' or 'float32'")
        if isinstance(agents, bool) or not isinstance(agents, (int, np.integer)) or agents < 1:
            raise ValueError(f"agents: {agents!r} agents requested; at least 1 is needed")
        if isinstance(num_envs, bool) or not isinstance(num_envs, (int, np.integer)) or num_envs < 1:
            raise ValueError(f"num_envs: {num_envs!r}; at least 1 team is needed")
        self._core = _core.VecEnv(
            int(num_envs), map_kind, int(agents), height, width, stage, scan_range, max_steps, seed
        )
        self.num_envs = int(num_envs)
        self.agents = int(agents)
        self.height, self.width = height, width
        self.copy = copy
        dtype = np.uint8 if obs_type == "uint8" else np.float32
        self._obs = np.zeros((num_envs, agents, _core.CHANNELS, height, width), dtype)
        self._rewards = np.zeros((num_envs, agents), np.float32)
        self._terminated = np.zeros(num_envs, bool)
        self._truncated = np.zeros(num_envs, bool)
        self._stats = np.full((num_envs, _core.STATS), np.nan)
        self._actions = np.zeros((num_envs, agents), np.uint8)

    @property
    def seeds(self) -> list[int]:
        """The seed of every team's current episode."""
        return self._core.seeds

    def _out(self, x: np.ndarray) -> np.ndarray:
        return x.copy() if self.copy else x

    def _infos(self) -> dict[str, np.ndarray]:
        infos: dict[str, np.ndarray] = {}
        ended = self._terminated | self._truncated
        if ended.any():
            for j, name in enumerate(_STATS):
                infos[name] = self._stats[:, j].copy()
                infos["_" + name] = ended.copy()
        return infos

    def reset(self, seed: int | None = None) -> tuple[np.ndarray, dict[str, Any]]:
        """Every team starts again: team i the episode of ``seed + i``
        (without a seed, the episodes after the last ones handed out)."""
        if seed is not None:
            if seed < 0:
                raise ValueError(f"seed: {seed} is negative")
            self._core.start(int(seed))
        else:
            self._core.start(max(self._core.seeds) + 1)
        self._core.observe(self._obs, self._rewards, self._terminated, self._truncated, self._stats)
        return self._out(self._obs), {}

    def step(self, actions: np.ndarray):
        a = np.asarray(actions)
        if a.shape != self._actions.shape:
            raise ValueError(f"actions: shape {a.shape}, expected {self._actions.shape}")
        if a.dtype != np.uint8:
            if a.size and (a.min() < 0 or a.max() > 3):
                raise ValueError("actions: ids must be 0 up, 1 down, 2 left or 3 right")
            np.copyto(self._actions, a, casting="unsafe")
            a = self._actions
        self._core.step(
            np.ascontiguousarray(a),
            self._obs,
            self._rewards,
            self._terminated,
            self._truncated,
            self._stats,
        )
        return (
            self._out(self._obs),
            self._out(self._rewards),
            self._out(self._terminated),
            self._out(self._truncated),
            self._infos(),
        )

    def close(self) -> None:
        pass


class VectorEnv(gymnasium.vector.VectorEnv):
    """``num_envs`` single robots (Gymnasium ``VectorEnv``, ``NEXT_STEP`` autoreset).

    Observations ``(num_envs, 5, H, W)`` uint8 (or float32), actions
    ``(num_envs,)`` in 0..3, rewards ``(num_envs,)`` float32.
    """

    metadata = {"autoreset_mode": AutoresetMode.NEXT_STEP, "render_modes": []}

    def __init__(
        self,
        num_envs: int,
        map_kind: str = "maze",
        height: int = 20,
        width: int = 20,
        stage: int = 4,
        scan_range: int = 1,
        max_steps: int = 1000,
        seed: int = 0,
        obs_type: str = "uint8",
        copy: bool = True,
    ) -> None:
        self._team = TeamVectorEnv(
            num_envs, map_kind, 1, height, width, stage, scan_range, max_steps, seed, obs_type, copy=False
        )
        self.copy = copy
        self.num_envs = int(num_envs)
        dtype = np.uint8 if obs_type == "uint8" else np.float32
        self.single_observation_space = spaces.Box(0, 1, (_core.CHANNELS, height, width), dtype)
        self.single_action_space = spaces.Discrete(4)
        self.observation_space = gymnasium.vector.utils.batch_space(
            self.single_observation_space, self.num_envs
        )
        self.action_space = gymnasium.vector.utils.batch_space(self.single_action_space, self.num_envs)
        self._actions = np.zeros((self.num_envs, 1), np.uint8)

    def _out(self, x: np.ndarray) -> np.ndarray:
        return x.copy() if self.copy else x

    def reset(self, *, seed: int | list[int] | None = None, options: dict | None = None):
        if isinstance(seed, (list, tuple)):
            seed = seed[0] if seed else None
        obs, infos = self._team.reset(seed=seed)
        return self._out(obs[:, 0]), infos

    def step(self, actions: np.ndarray):
        a = np.asarray(actions)
        if a.shape != (self.num_envs,):
            raise ValueError(f"actions: shape {a.shape}, expected ({self.num_envs},)")
        if a.size and (a.min() < 0 or a.max() > 3):
            raise ValueError("actions: ids must be 0 up, 1 down, 2 left or 3 right")
        self._actions[:, 0] = a
        obs, rewards, term, trunc, infos = self._team.step(self._actions)
        return (
            self._out(obs[:, 0]),
            self._out(rewards[:, 0]),
            self._out(term),
            self._out(trunc),
            infos,
        )

    def close_extras(self, **kwargs: Any) -> None:
        pass
