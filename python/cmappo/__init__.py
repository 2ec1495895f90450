"""cmappo from Python: the simulator as PettingZoo and Gymnasium environments,
the planners and the trained policies of the Rust project.

>>> import cmappo
>>> env = cmappo.parallel_env(map_kind="maze", agents=2)
>>> obs, infos = env.reset(seed=2_000_000_000)
>>> planner = cmappo.planner("coordinated")
"""

from __future__ import annotations

from . import _core
from ._core import Team, VecEnv
from .env import CmappoParallelEnv, SingleAgentEnv, parallel_env
from .policy import Policy, planner, planners, run_episode
from .vector import TeamVectorEnv, VectorEnv

__all__ = [
    "CmappoParallelEnv",
    "Policy",
    "SingleAgentEnv",
    "Team",
    "TeamVectorEnv",
    "VecEnv",
    "VectorEnv",
    "parallel_env",
    "planner",
    "planners",
    "run_episode",
]
__version__ = "0.1.0"
