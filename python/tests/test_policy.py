"""Planners and trained policies from Python."""

from __future__ import annotations

import numpy as np
import pytest

import cmappo

from conftest import ROOT


def test_every_planner_finishes_a_small_office() -> None:
    env = cmappo.parallel_env(map_kind="office", agents=2, height=10, width=10, max_steps=400)
    for name in cmappo.planners():
        m = cmappo.run_episode(env, cmappo.planner(name), seed=5)
        if name != "random":
            assert m["success"], name


def test_planner_parameters_and_errors() -> None:
    p = cmappo.planner("coordinated", beta=0.1, range=3)
    assert p.kind == "planner" and "0.1" in p.name
    assert cmappo.planner("oracle").kind == "oracle"
    with pytest.raises(ValueError, match="name"):
        cmappo.planner("teleport")
    with pytest.raises(ValueError, match="tie_break"):
        cmappo.planner("nearest", tie_break="coin")
    assert "leftover share" in cmappo.planner("assignment", leftover="share").name
    with pytest.raises(ValueError, match="leftover"):
        cmappo.planner("assignment", leftover="stay")
    with pytest.raises(ValueError, match="speed"):
        cmappo.planner("nearest", speed=2)


@pytest.mark.parametrize(
    "model,kind", [("table1", "hybrid"), ("table1-ego", "learned"), ("table1-raw", "learned")]
)
def test_trained_policies_give_logits_and_actions(model: str, kind: str) -> None:
    policy = cmappo.Policy.load(ROOT / "models" / model, greedy=True)
    assert policy.kind == kind
    env = cmappo.parallel_env(map_kind="maze", agents=3)
    env.reset(seed=11)
    policy.begin(env)
    logits = policy.logits(env)
    assert logits.shape == (3, 4) and logits.dtype == np.float32 and np.isfinite(logits).all()
    acts = policy(env)
    assert acts == {f"agent_{i}": int(np.argmax(logits[i])) for i in range(3)}


def test_a_trained_policy_plays_an_episode() -> None:
    policy = cmappo.Policy.load(ROOT / "models" / "table1")
    env = cmappo.parallel_env(map_kind="office", agents=2)
    m = cmappo.run_episode(env, policy, seed=2_000_000_000)
    assert m["success"] and m["amd"] < 1000


def test_load_errors() -> None:
    with pytest.raises(OSError, match="path"):
        cmappo.Policy.load("no/such/model")
    with pytest.raises(ValueError, match="path"):
        cmappo.Policy.load(ROOT / "docs")
    with pytest.raises(ValueError):
        cmappo.planner("coordinated").logits(cmappo.Team())


def test_the_goal_level_model_plays_as_eval_does() -> None:
    """`models/table1-goals` (kind goal-level) plays an episode from Python;
    greedy, seeded like eval, it matches `learner eval --split test --policy
    models/table1-goals --action greedy` on that episode (office, 2 agents,
    test seed 2,000,000,003: 122 team steps, AMD 109.0, from its
    episodes.jsonl: an agent waiting behind a team-mate moves less than
    the team steps). It scores goals, not moves: no move logits."""
    policy = cmappo.Policy.load(ROOT / "models" / "table1-goals", greedy=True)
    assert policy.kind == "goal-level"
    env = cmappo.parallel_env(map_kind="office", agents=2)
    m = cmappo.run_episode(env, policy, seed=2_000_000_003)
    assert m["success"] and m["team_steps"] == 122 and m["amd"] == 109.0
    with pytest.raises(ValueError):
        policy.logits(env)
