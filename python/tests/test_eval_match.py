"""Python plays `learner eval`'s episodes: the same seed gives the same episode.

The fixtures in tests/data were written by the learner binary:
- episodes.jsonl: `learner eval --policy P --maps maze,office --agents 2
  --episodes 2 --seed 1000000000 --out DIR` for P = coordinated and random
  (see tests/data/README.md for the exact commands);
- cell_summary.json: `learner eval --policy minpos --maps office --agents 3
  --episodes 10 --seed 2000000000 --out DIR` (its summary.json).
"""

from __future__ import annotations

import json

import pytest

import cmappo

from conftest import DATA


def _records(policy: str) -> list[dict]:
    path = DATA / f"{policy}-episodes.jsonl"
    return [json.loads(line) for line in path.read_text().splitlines() if line.strip()]


@pytest.mark.parametrize("policy", ["coordinated", "random"])
def test_same_seed_same_episode_as_learner_eval(policy: str) -> None:
    for rec in _records(policy):
        env = cmappo.parallel_env(
            map_kind=rec["map_kind"],
            agents=rec["agents"],
            stage=rec["stage"],
            scan_range=rec["scan_range"],
            max_steps=rec["max_steps"],
        )
        obs, _ = env.reset(seed=rec["seed"])
        # The true map is what eval recorded; the team map starts as a part of it.
        assert env.team.positions == [tuple(s) for s in rec["starts"]]
        played = cmappo.run_episode(env, cmappo.planner(policy), seed=rec["seed"])
        assert played["actions"] == rec["actions"], f"seed {rec['seed']}"
        assert played["moves"] == rec["moves"]
        for key in ("amd", "success", "team_steps", "steps_to_90", "overlap", "lower_bound_amd"):
            assert played[key] == pytest.approx(rec[key]), key


def test_a_table1_cell_from_python_equals_learner_eval() -> None:
    summary = json.loads((DATA / "cell_summary.json").read_text())
    cell = summary["cells"][0]
    spec = summary["spec"]
    env = cmappo.parallel_env(map_kind=cell["map_kind"], agents=cell["agents"])
    policy = cmappo.planner(spec["policy"])
    amds, wins = [], 0
    for j in range(spec["episodes"]):
        m = cmappo.run_episode(env, policy, seed=spec["seed"] + j)
        amds.append(m["amd"])
        wins += m["success"]
    assert sum(amds) / len(amds) == pytest.approx(cell["amd"]["mean"])
    assert wins / len(amds) == pytest.approx(cell["success_rate"])
