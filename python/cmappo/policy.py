"""Planners and trained policies as callables on an environment.

A :class:`Policy` acts on a :class:`cmappo.CmappoParallelEnv` (or a
:class:`cmappo.Team`): ``policy.begin(env)`` at the start of an episode,
``policy(env)`` for the team's actions as a dict (or ``policy.act(team)`` for
a list of ids). ``begin`` seeds the policy's own randomness as ``learner
eval`` does, so an episode played from Python is eval's episode move for move.
"""

from __future__ import annotations

from typing import Any

import numpy as np

from . import _core
from .env import CmappoParallelEnv


def _team(env: CmappoParallelEnv | _core.Team) -> _core.Team:
    if isinstance(env, _core.Team):
        return env
    if isinstance(env, CmappoParallelEnv):
        return env.team
    team = getattr(env, "team", None)
    if isinstance(team, _core.Team):
        return team
    raise TypeError(f"env: expected a cmappo environment or Team, got {type(env).__name__}")


class Policy:
    """A built-in planner (:func:`planner`) or a trained policy (:meth:`load`)."""

    def __init__(self, core: _core.Policy) -> None:
        self._core = core

    @classmethod
    def load(cls, path: str, height: int = 20, width: int = 20, greedy: bool = False) -> "Policy":
        """A trained policy from a checkpoint, run or model directory (such as
        ``models/table1``), for maps of ``height`` x ``width``. The features
        its kind needs (the centred window, the frontier-progress plane of a
        hybrid) are computed for it from the team map."""
        return cls(_core.Policy.load(str(path), height, width, greedy))

    @property
    def name(self) -> str:
        return self._core.name

    @property
    def kind(self) -> str:
        """planner, learned, hybrid, goal-level or oracle (DESIGN.md section 10)."""
        return self._core.kind

    def describe(self) -> str:
        return self._core.describe()

    def begin(self, env: CmappoParallelEnv | _core.Team, seed: int | None = None) -> None:
        """Call after every reset: rebuilds the policy for the episode (with
        eval's seed for it unless ``seed`` is given)."""
        self._core.begin(_team(env), seed)

    def act(self, env: CmappoParallelEnv | _core.Team) -> list[int]:
        """One action id per agent for the current state."""
        return self._core.act(_team(env))

    def logits(self, env: CmappoParallelEnv | _core.Team) -> np.ndarray:
        """A trained policy's logits, (agents, 4) float32."""
        return self._core.logits(_team(env))

    def __call__(self, env: CmappoParallelEnv) -> dict[str, int]:
        ids = self.act(env)
        return {f"agent_{i}": a for i, a in enumerate(ids)}

    def __repr__(self) -> str:
        return f"Policy({self.name!r}, kind={self.kind!r})"


def planner(name: str, **params: Any) -> Policy:
    """A built-in planner by its ``learner eval --policy`` name (see
    :func:`planners`), with the ``--planner-*`` parameters as keywords:
    ``beta``, ``range``, ``cluster``, ``tie_break`` ("order", "gain" or "gain+M"),
    ``leftover`` ("wait" or "share")."""
    unknown = set(params) - {"beta", "range", "cluster", "tie_break", "leftover"}
    if unknown:
        raise ValueError(
            f"{sorted(unknown)}: not a planner parameter (beta, range, cluster, tie_break, leftover)"
        )
    return Policy(_core.Policy.planner(name, **params))


def planners() -> list[str]:
    """The names of the built-in planners."""
    return _core.planners()


def run_episode(env: CmappoParallelEnv, policy: Policy, seed: int | None = None) -> dict[str, Any]:
    """Plays one episode of ``env`` with ``policy`` to its end; returns the
    episode's metrics (``learner eval``'s fields: ``amd``, ``success``, ...)
    and its actions (one list per team step)."""
    env.reset(seed=seed)
    policy.begin(env)
    actions = []
    while env.agents:
        ids = policy.act(env)
        actions.append(ids)
        env.step({f"agent_{i}": a for i, a in enumerate(ids)})
    metrics = dict(env.team.metrics())
    metrics["seed"] = env.team.seed
    metrics["moves"] = env.team.moves
    metrics["actions"] = actions
    return metrics
