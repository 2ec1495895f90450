"""The vector environments: same episodes as the Team, next-step autoreset."""

from __future__ import annotations

import numpy as np
import pytest

import cmappo


def test_vector_observations_are_the_teams() -> None:
    v = cmappo.TeamVectorEnv(3, map_kind="office", agents=2, seed=10)
    obs, _ = v.reset(seed=10)
    assert obs.shape == (3, 2, 5, 20, 20) and obs.dtype == np.uint8
    for i in range(3):
        t = cmappo.Team("office", 2, seed=10 + i)
        assert (obs[i] == t.observation()).all()
    acts = np.array([[0, 1], [2, 3], [3, 3]], np.uint8)
    obs, rew, term, trunc, infos = v.step(acts)
    for i in range(3):
        t = cmappo.Team("office", 2, seed=10 + i)
        r, te, tr = t.step(list(acts[i]))
        assert (obs[i] == t.observation()).all()
        assert np.allclose(rew[i], r) and term[i] == te and trunc[i] == tr


def test_next_step_autoreset_and_seed_sequence() -> None:
    v = cmappo.TeamVectorEnv(2, agents=1, max_steps=3, seed=100)
    v.reset(seed=100)
    acts = np.zeros((2, 1), np.uint8)
    for _ in range(2):
        _, _, term, trunc, infos = v.step(acts)
        assert not trunc.any() and infos == {}
    _, _, term, trunc, infos = v.step(acts)
    assert trunc.all() and not term.any()
    assert (infos["amd"] == 3).all() and infos["_amd"].all() and (infos["team_steps"] == 3).all()
    obs, rew, term, trunc, infos = v.step(acts)
    # The reset step: actions ignored, reward 0, the next seeds in team order.
    assert not trunc.any() and not term.any() and (rew == 0).all()
    assert v.seeds == [102, 103]
    assert (obs[0] == cmappo.Team("maze", 1, max_steps=3, seed=102).observation()).all()


def test_gymnasium_vector_env_single_agent() -> None:
    import gymnasium

    v = cmappo.VectorEnv(4, map_kind="maze", seed=0)
    assert isinstance(v, gymnasium.vector.VectorEnv)
    assert v.metadata["autoreset_mode"] == gymnasium.vector.AutoresetMode.NEXT_STEP
    obs, _ = v.reset(seed=5)
    assert obs.shape == (4, 5, 20, 20) and obs in v.observation_space
    obs, rew, term, trunc, _ = v.step(v.action_space.sample())
    assert rew.shape == (4,) and rew.dtype == np.float32 and obs in v.observation_space
    with pytest.raises(ValueError, match="actions"):
        v.step(np.full(4, 7))


def test_float32_observations_and_bad_arguments() -> None:
    v = cmappo.TeamVectorEnv(2, agents=2, obs_type="float32")
    obs, _ = v.reset(seed=1)
    assert obs.dtype == np.float32 and set(np.unique(obs)) <= {0.0, 1.0}
    with pytest.raises(ValueError, match="num_envs"):
        cmappo.TeamVectorEnv(0)
    with pytest.raises(ValueError, match="agents"):
        cmappo.TeamVectorEnv(2, agents=0)
    with pytest.raises(ValueError, match="map_kind"):
        cmappo.TeamVectorEnv(2, map_kind="cave")
    with pytest.raises(ValueError, match="actions"):
        v.step(np.zeros((3, 2), np.uint8))
