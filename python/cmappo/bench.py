"""Agent-steps per second from Python, beside MiniGrid in the same run.

    python -m cmappo.bench [--seconds 3] [--json]

Measures, one after the other on one thread with random actions (drawn
before the timed loop, one fresh batch per step):
- ``parallel_env``: the PettingZoo ParallelEnv (dicts in and out), 4 agents.
- ``vector_team``: :class:`cmappo.TeamVectorEnv`, 64 teams of 4 agents, uint8
  observations written into the preallocated array (``copy=False``).
- ``vector_single``: :class:`cmappo.VectorEnv` (Gymnasium API), 256 single
  robots, uint8, ``copy=False``.
- ``minigrid``: MiniGrid's ``MiniGrid-Empty-16x16-v0`` stepped from Python
  (its own observation, a 7 x 7 x 3 view), if minigrid is installed.
All on 20 x 20 mazes at stage 4, 1000-step episodes with autoreset.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import time

import numpy as np

import cmappo


def _timed(step, seconds: float, per_call: int) -> float:
    # One warm-up call, then as many as fit in `seconds`.
    step()
    n = 0
    start = time.perf_counter()
    deadline = start + seconds
    while True:
        for _ in range(16):
            step()
        n += 16
        now = time.perf_counter()
        if now >= deadline:
            return n * per_call / (now - start)


def bench_parallel(seconds: float, agents: int = 4) -> float:
    env = cmappo.parallel_env(map_kind="maze", agents=agents)
    env.reset(seed=0)
    rng = np.random.default_rng(0)
    names = env.possible_agents

    def step() -> None:
        if not env.agents:
            env.reset()
        a = rng.integers(0, 4, len(names))
        env.step({n: int(x) for n, x in zip(names, a)})

    return _timed(step, seconds, agents)


def bench_team_vector(seconds: float, teams: int = 64, agents: int = 4) -> float:
    env = cmappo.TeamVectorEnv(teams, map_kind="maze", agents=agents, copy=False)
    env.reset(seed=0)
    rng = np.random.default_rng(0)
    pool = rng.integers(0, 4, (64, teams, agents), dtype=np.uint8)
    i = [0]

    def step() -> None:
        env.step(pool[i[0] % 64])
        i[0] += 1

    return _timed(step, seconds, teams * agents)


def bench_single_vector(seconds: float, envs: int = 256) -> float:
    env = cmappo.VectorEnv(envs, map_kind="maze", copy=False)
    env.reset(seed=0)
    rng = np.random.default_rng(0)
    pool = rng.integers(0, 4, (64, envs), dtype=np.uint8)
    i = [0]

    def step() -> None:
        env.step(pool[i[0] % 64])
        i[0] += 1

    return _timed(step, seconds, envs)


def bench_minigrid(seconds: float) -> float | None:
    try:
        import gymnasium
        import minigrid  # noqa: F401  (registers the MiniGrid envs)
    except ImportError:
        return None
    env = gymnasium.make("MiniGrid-Empty-16x16-v0")
    env.reset(seed=0)
    rng = np.random.default_rng(0)

    def step() -> None:
        _, _, term, trunc, _ = env.step(int(rng.integers(0, 3)))
        if term or trunc:
            env.reset()

    return _timed(step, seconds, 1)


def main() -> None:
    p = argparse.ArgumentParser(description="cmappo agent-steps/s from Python, beside MiniGrid")
    p.add_argument("--seconds", type=float, default=3.0)
    p.add_argument("--json", action="store_true", help="print one JSON object")
    a = p.parse_args()
    results = {
        "parallel_env": bench_parallel(a.seconds),
        "vector_team": bench_team_vector(a.seconds),
        "vector_single": bench_single_vector(a.seconds),
        "minigrid": bench_minigrid(a.seconds),
    }
    out = {
        "agent_steps_per_s": results,
        "vector_team_over_minigrid": (
            results["vector_team"] / results["minigrid"] if results["minigrid"] else None
        ),
        "vector_single_over_minigrid": (
            results["vector_single"] / results["minigrid"] if results["minigrid"] else None
        ),
        "machine": f"{platform.processor() or platform.machine()}, {os.cpu_count()} cores, Python {platform.python_version()}",
    }
    if a.json:
        print(json.dumps(out))
        return
    print(f"{'benchmark':<16} {'agent-steps/s':>14}")
    for k, v in results.items():
        print(f"{k:<16} {'-' if v is None else f'{v:,.0f}':>14}")
    if results["minigrid"]:
        print(f"vector_team / minigrid: {out['vector_team_over_minigrid']:.0f}x")
        print(f"vector_single / minigrid: {out['vector_single_over_minigrid']:.0f}x")


if __name__ == "__main__":
    main()
