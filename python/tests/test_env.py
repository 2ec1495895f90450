"""The PettingZoo and Gymnasium interfaces: API checks, seeds, observations, errors."""

from __future__ import annotations

import numpy as np
import pytest
from gymnasium.utils.env_checker import check_env
from pettingzoo.test import parallel_api_test

import cmappo


@pytest.mark.parametrize("map_kind,agents", [("maze", 1), ("office", 3)])
def test_pettingzoo_parallel_api(map_kind: str, agents: int) -> None:
    env = cmappo.parallel_env(map_kind=map_kind, agents=agents, max_steps=200)
    parallel_api_test(env, num_cycles=300)


def test_gymnasium_check_env_single_agent() -> None:
    check_env(cmappo.SingleAgentEnv(max_steps=100), skip_render_check=True)


def test_reset_seed_gives_the_episode_and_later_resets_continue() -> None:
    env = cmappo.parallel_env(map_kind="office", agents=2)
    env.reset(seed=7)
    first = env.state().copy(), env.team.positions
    env.reset()
    assert env.team.seed == 8
    env.reset(seed=7)
    assert env.team.seed == 7
    assert (env.state() == first[0]).all() and env.team.positions == first[1]


def test_observation_planes_and_types() -> None:
    env = cmappo.parallel_env(map_kind="maze", agents=3)
    obs, infos = env.reset(seed=3)
    o = obs["agent_1"]
    assert o.dtype == np.uint8 and o.shape == (5, 20, 20)
    # One self cell, two others, every cell in exactly one of the map planes.
    assert o[0].sum() == 1 and o[1].sum() == 2
    assert (o[2:].sum(axis=0) == 1).all()
    r, c = env.team.positions[1]
    assert o[0, r, c] == 1
    f32 = cmappo.parallel_env(map_kind="maze", agents=3, obs_type="float32")
    of, _ = f32.reset(seed=3)
    assert of["agent_1"].dtype == np.float32 and (of["agent_1"] == o).all()
    compact = cmappo.parallel_env(map_kind="maze", agents=3, obs_type="compact")
    oc, _ = compact.reset(seed=3)
    assert (oc["agent_1"]["positions"][0] == np.array(env.team.positions[1])).all()
    assert set(np.unique(oc["agent_0"]["map"])) <= {0, 1, 2}
    assert infos["agent_0"]["coverage"] > 0 and infos["agent_0"]["moves"] == 0


def test_step_rewards_terminations_and_final_infos() -> None:
    env = cmappo.parallel_env(map_kind="office", agents=2, max_steps=5)
    env.reset(seed=1)
    for t in range(5):
        obs, rew, term, trunc, infos = env.step({a: 3 for a in env.agents})
        assert set(rew) == {"agent_0", "agent_1"}
    assert not any(term.values()) and all(trunc.values())
    assert env.agents == []
    assert infos["agent_0"]["amd"] == 5 and infos["agent_0"]["success"] is False
    with pytest.raises(RuntimeError):
        env.step({"agent_0": 0, "agent_1": 0})


def test_render_is_learner_renders_picture() -> None:
    env = cmappo.parallel_env(agents=2, render_mode="rgb_array")
    env.reset(seed=0)
    img = env.render()
    assert img.dtype == np.uint8 and img.shape[2] == 3
    assert img.shape[1] == 20 * 16 and img.shape[0] > 20 * 16
    assert cmappo.parallel_env(agents=2).render() is None


@pytest.mark.parametrize(
    "kwargs,word",
    [
        ({"agents": 0}, "agents"),
        ({"map_kind": "castle"}, "map_kind"),
        ({"agents": 10, "height": 6, "width": 6, "stage": 1}, "agents"),
        ({"height": 3}, "height"),
        ({"stage": 9}, "stage"),
        ({"scan_range": 0}, "scan_range"),
        ({"max_steps": 0}, "max_steps"),
        ({"render_mode": "human"}, "render_mode"),
        ({"obs_type": "rgb"}, "obs_type"),
    ],
)
def test_bad_arguments_raise_value_error_naming_them(kwargs: dict, word: str) -> None:
    with pytest.raises(ValueError, match=word):
        cmappo.parallel_env(**kwargs)


def test_bad_actions_raise_value_error() -> None:
    env = cmappo.parallel_env(agents=2)
    env.reset(seed=0)
    with pytest.raises(ValueError, match="actions"):
        env.step({"agent_0": 4, "agent_1": 0})
    with pytest.raises(ValueError, match="actions"):
        env.step({"agent_0": 1})
    with pytest.raises(ValueError, match="seed"):
        env.reset(seed=-1)
