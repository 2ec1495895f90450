"""The simulator as a PettingZoo ``ParallelEnv`` and a single-agent Gymnasium env.

Both wrap :class:`cmappo._core.Team`, so the rules, the rewards (paper eq. 4:
+0.2 to an agent whose scan revealed an unknown cell, -0.001 per step, +1 to
every agent when the last target cell is seen), the maps and the starts are
exactly those of ``learner eval``: ``reset(seed=S)`` plays eval's episode of
seed S. Termination and truncation follow DESIGN.md: ``terminated`` when the
team knows every target cell, ``truncated`` when ``max_steps`` team steps pass
first; all agents end together.
"""

from __future__ import annotations

from typing import Any

import gymnasium
import numpy as np
from gymnasium import spaces
from pettingzoo import ParallelEnv

from . import _core

ACTIONS = ("up", "down", "left", "right")
OBS_TYPES = ("uint8", "float32", "compact")


def _observation_space(obs_type: str, agents: int, height: int, width: int) -> spaces.Space:
    if obs_type == "uint8":
        return spaces.Box(0, 1, (_core.CHANNELS, height, width), np.uint8)
    if obs_type == "float32":
        return spaces.Box(0.0, 1.0, (_core.CHANNELS, height, width), np.float32)
    # The compact form: the team map (0 unknown, 1 free, 2 wall) and every
    # agent's (row, col), this agent first.
    return spaces.Dict(
        {
            "map": spaces.Box(0, 2, (height, width), np.uint8),
            "positions": spaces.Box(
                0, max(height, width) - 1, (agents, 2), np.int64
            ),
        }
    )


class CmappoParallelEnv(ParallelEnv):
    """A team of robots exploring an unknown grid building (PettingZoo API).

    Agents are named ``"agent_0"``, ``"agent_1"``, ...; actions are
    ``Discrete(4)`` (0 up, 1 down, 2 left, 3 right; there is no stay action:
    a move into a wall or a team-mate leaves the agent in place). Observations
    are the five 0/1 planes of DESIGN.md (self, other agents, known walls,
    unknown, known free), ``(5, H, W)`` uint8 by default.
    """

    metadata = {"name": "cmappo_v0", "render_modes": ["rgb_array"], "is_parallelizable": True}

    def __init__(
        self,
        map_kind: str = "maze",
        agents: int = 4,
        height: int = 20,
        width: int = 20,
        stage: int = 4,
        scan_range: int = 1,
        max_steps: int = 1000,
        render_mode: str | None = None,
        obs_type: str = "uint8",
    ) -> None:
        if render_mode not in (None, "rgb_array"):
            raise ValueError(f"render_mode: {render_mode!r} is not None or 'rgb_array'")
        if obs_type not in OBS_TYPES:
            raise ValueError(f"obs_type: {obs_type!r} is not one of {OBS_TYPES}")
        if isinstance(agents, bool) or not isinstance(agents, (int, np.integer)):
            raise ValueError(f"agents: {agents!r} is not an integer")
        if agents < 1:
            raise ValueError(f"agents: {agents} agents requested; at least 1 is needed")
        self._team = _core.Team(
            map_kind, int(agents), height, width, stage, scan_range, max_steps, 0
        )
        self.render_mode = render_mode
        self.obs_type = obs_type
        self.possible_agents = [f"agent_{i}" for i in range(agents)]
        self.agents: list[str] = []
        self._next_seed = 0
        self._obs_space = _observation_space(obs_type, agents, height, width)
        self._act_space = spaces.Discrete(len(ACTIONS))
        self.observation_spaces = {a: self._obs_space for a in self.possible_agents}
        self.action_spaces = {a: self._act_space for a in self.possible_agents}

    def observation_space(self, agent: str) -> spaces.Space:
        return self.observation_spaces[agent]

    def action_space(self, agent: str) -> spaces.Space:
        return self.action_spaces[agent]

    @property
    def team(self) -> _core.Team:
        """The underlying :class:`cmappo._core.Team` (for planners and policies)."""
        return self._team

    def _observations(self) -> dict[str, Any]:
        if self.obs_type == "compact":
            team_map, pos = self._team.compact()
            pos = np.asarray(pos, dtype=np.int64)
            return {
                a: {"map": team_map, "positions": np.roll(pos, -i, axis=0)}
                for i, a in enumerate(self.possible_agents)
            }
        planes = self._team.observation(self.obs_type)
        return {a: planes[i] for i, a in enumerate(self.possible_agents)}

    def _infos(self) -> dict[str, dict[str, Any]]:
        moves = self._team.moves
        common = {"coverage": self._team.coverage, "team_steps": self._team.steps, "seed": self._team.seed}
        if self._team.done:
            m = self._team.metrics()
            common.update(amd=m["amd"], success=m["success"])
        return {a: {**common, "moves": moves[i]} for i, a in enumerate(self.possible_agents)}

    def reset(self, seed: int | None = None, options: dict | None = None):
        """Starts the episode of ``seed`` (``learner eval``'s episode of that
        seed); without a seed, the one after the previous episode's."""
        if seed is not None:
            if seed < 0:
                raise ValueError(f"seed: {seed} is negative")
            self._next_seed = int(seed)
        self._team.reset(self._next_seed)
        self._next_seed += 1
        self.agents = list(self.possible_agents)
        return self._observations(), self._infos()

    def step(self, actions: dict[str, int]):
        if not self.agents:
            raise RuntimeError("the episode is over; call reset() before stepping again")
        missing = [a for a in self.agents if a not in actions]
        if missing:
            raise ValueError(f"actions: no action for {missing}")
        ids = []
        for a in self.possible_agents:
            v = int(actions[a])
            if not 0 <= v < len(ACTIONS):
                raise ValueError(f"actions[{a!r}]: {v} is not one of 0 up, 1 down, 2 left, 3 right")
            ids.append(v)
        rewards, terminated, truncated = self._team.step(ids)
        obs = self._observations()
        infos = self._infos()
        rew = {a: float(rewards[i]) for i, a in enumerate(self.possible_agents)}
        terms = {a: bool(terminated) for a in self.possible_agents}
        truncs = {a: bool(truncated) for a in self.possible_agents}
        if terminated or truncated:
            self.agents = []
        return obs, rew, terms, truncs, infos

    def render(self) -> np.ndarray | None:
        """The picture of ``learner render`` for the current state, (h, w, 3) uint8."""
        if self.render_mode is None:
            gymnasium.logger.warn("render() called without render_mode='rgb_array'")
            return None
        return self._team.render()

    def state(self) -> np.ndarray:
        """The team map (0 unknown, 1 free, 2 wall), (H, W) uint8."""
        return self._team.compact()[0]

    def close(self) -> None:
        pass


def parallel_env(**kwargs: Any) -> CmappoParallelEnv:
    """The PettingZoo ``ParallelEnv`` (see :class:`CmappoParallelEnv` for the arguments)."""
    return CmappoParallelEnv(**kwargs)


class SingleAgentEnv(gymnasium.Env):
    """One robot exploring alone, as a Gymnasium ``Env`` (the one-agent team)."""

    metadata = {"render_modes": ["rgb_array"]}

    def __init__(
        self,
        map_kind: str = "maze",
        height: int = 20,
        width: int = 20,
        stage: int = 4,
        scan_range: int = 1,
        max_steps: int = 1000,
        render_mode: str | None = None,
        obs_type: str = "uint8",
    ) -> None:
        if obs_type == "compact":
            raise ValueError("obs_type: the single-agent env takes 'uint8' or 'float32'")
        self._env = CmappoParallelEnv(
            map_kind, 1, height, width, stage, scan_range, max_steps, render_mode, obs_type
        )
        self.render_mode = render_mode
        self.observation_space = self._env.observation_space("agent_0")
        self.action_space = self._env.action_space("agent_0")

    @property
    def team(self) -> _core.Team:
        return self._env.team

    def reset(self, *, seed: int | None = None, options: dict | None = None):
        super().reset(seed=seed)
        obs, infos = self._env.reset(seed=seed, options=options)
        return obs["agent_0"], infos["agent_0"]

    def step(self, action: int):
        obs, rew, term, trunc, infos = self._env.step({"agent_0": int(action)})
        return obs["agent_0"], rew["agent_0"], term["agent_0"], trunc["agent_0"], infos["agent_0"]

    def render(self) -> np.ndarray | None:
        return self._env.render()
