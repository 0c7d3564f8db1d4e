"""Conformance suite over every world: Gymnasium's checker, seeding, model = simulator.

Gymnasium runs one ``check_env`` over every registered environment (STYLE.md §3); so
does this file, plus the isreplay contract: vector rewards with named sources, exactly
T actions per trial, and a ``model()`` that describes what ``step`` does.
"""

from __future__ import annotations

import sys
import types
import warnings

import gymnasium
import numpy as np
import pytest
from gymnasium.utils.env_checker import check_env

from isreplay.errors import WorldError
from helpers import random_model
from isreplay.worlds import (
    FINITE_WORLDS,
    WORLDS,
    ExternalMemory,
    FiniteModel,
    FiniteWorldEnv,
    LoadUnloadEnv,
    default_features,
    finite_model,
    make_env,
    register_worlds,
    reward_sources,
)

# Gymnasium's passive checker wants scalar rewards; vector rewards are the MO-Gymnasium
# convention this project follows, so that one warning is expected.
VECTOR_REWARD_WARNING = "The reward returned by `step()` must be a float"
WRAPPER_WARNING = "is different from the unwrapped version"

EXPECTED_SOURCES = {
    "isreplay/LeftRight-v0": ("reward",),
    "isreplay/LeftRightFull-v0": ("reward",),
    "isreplay/LoadUnload-v0": ("deliveries",),
    "isreplay/BlindLoadUnload-v0": ("deliveries",),
    "isreplay/Cooperate-v0": ("source1", "source2"),
    "isreplay/Tiger-v0": ("reward",),
}
EXPECTED_HORIZON = {
    "isreplay/LeftRight-v0": 100,
    "isreplay/LeftRightFull-v0": 100,
    "isreplay/LoadUnload-v0": 100,
    "isreplay/BlindLoadUnload-v0": 100,
    "isreplay/Cooperate-v0": 20,
    "isreplay/Tiger-v0": 10,
}




def _check_quietly(env, allowed: tuple[str, ...]) -> None:
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        check_env(env)
    unexpected = [str(w.message) for w in caught if not any(a in str(w.message) for a in allowed)]
    assert not unexpected, unexpected


@pytest.mark.parametrize("env_id", list(WORLDS))
def test_check_env_registered(env_id):
    _check_quietly(gymnasium.make(env_id).unwrapped, (VECTOR_REWARD_WARNING,))


@pytest.mark.parametrize("env_id,k", [("isreplay/LoadUnload-v0", 2), ("isreplay/Cooperate-v0", 3)])
def test_check_env_external_memory(env_id, k):
    _check_quietly(make_env(env_id, external_memory=k), (VECTOR_REWARD_WARNING, WRAPPER_WARNING))


def test_check_env_stochastic_finite_world():
    _check_quietly(FiniteWorldEnv(random_model(np.random.default_rng(0))), (VECTOR_REWARD_WARNING, "render modes"))


@pytest.mark.parametrize("env_id", list(FINITE_WORLDS))
def test_spaces_sources_and_horizon(env_id):
    env = make_env(env_id)
    base = env.unwrapped
    model = finite_model(env)
    assert reward_sources(env) == EXPECTED_SOURCES[env_id] == base.reward_sources == model.sources
    assert model.horizon == EXPECTED_HORIZON[env_id]
    assert base.observation_space == gymnasium.spaces.Discrete(model.n_observations)
    assert base.action_space == gymnasium.spaces.Discrete(model.n_actions)
    assert base.reward_space.shape == (len(EXPECTED_SOURCES[env_id]),)
    assert env.spec.max_episode_steps is None
    obs, info = env.reset(seed=0)
    assert obs in env.observation_space and "state" in info
    for t in range(model.horizon):
        obs, reward, terminated, truncated, info = env.step(env.action_space.sample())
        assert isinstance(reward, np.ndarray) and reward.dtype == np.float64
        assert reward.shape == (model.n_sources,) and reward in base.reward_space
        assert terminated is False
        assert truncated is (t == model.horizon - 1)
    with pytest.raises(gymnasium.error.ResetNeeded):
        base.step(0)


@pytest.mark.parametrize("env_id", list(FINITE_WORLDS))
def test_model_describes_step(env_id):
    """Every transition the simulator makes has positive model probability and the model's reward."""
    env = make_env(env_id)
    model = finite_model(env)
    env.action_space.seed(1)
    for seed in range(5):
        obs, info = env.reset(seed=seed)
        s = info["state"]
        assert model.initial[s] > 0 and model.observations[s, obs] > 0
        done = False
        while not done:
            a = env.action_space.sample()
            obs, reward, _, done, info = env.step(a)
            s2 = info["state"]
            assert model.transitions[s, a, s2] > 0
            assert model.observations[s2, obs] > 0
            np.testing.assert_array_equal(reward, model.rewards[s, a, s2])
            s = s2


def _trajectory(env, seed: int, n_steps: int | None = None):
    env.action_space.seed(seed)
    obs, info = env.reset(seed=seed)
    out = [(obs, info["state"])]
    done, t = False, 0
    while not done and (n_steps is None or t < n_steps):
        a = env.action_space.sample()
        obs, r, _, done, info = env.step(a)
        out.append((a, obs, tuple(r), info["state"]))
        t += 1
    return out


@pytest.mark.parametrize("env_id", list(FINITE_WORLDS))
def test_seeded_determinism(env_id):
    assert _trajectory(make_env(env_id), 7) == _trajectory(make_env(env_id), 7)


def test_seeded_determinism_stochastic_world():
    model = random_model(np.random.default_rng(3), T=50)
    a, b, c = (_trajectory(FiniteWorldEnv(model), seed) for seed in (11, 11, 12))
    assert a == b
    assert a != c  # the stochastic world does depend on the seed


def test_default_features():
    assert make_env("isreplay/LeftRightFull-v0").unwrapped.default_features == "leftright_full"
    assert default_features(make_env("isreplay/LeftRightFull-v0")) == "leftright_full"
    assert default_features(make_env("isreplay/LeftRight-v0")) is None
    assert default_features(make_env("isreplay/LeftRightFull-v0", external_memory=2)) is None


def test_render_ansi():
    env = make_env("isreplay/LoadUnload-v0", {"render_mode": "ansi"})
    env.reset(seed=0)
    env.step(1)
    assert env.render() == "t=1/100 state=1L\n"


# ---------------------------------------------------------------- registration and make_env
def test_registration_is_idempotent():
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        register_worlds()
        register_worlds()
    for env_id in WORLDS:
        assert env_id in gymnasium.envs.registry


def test_make_env_kwargs_and_callable():
    env = make_env("isreplay/LoadUnload-v0", {"horizon": 10, "n_cells": 3})
    assert finite_model(env).horizon == 10 and finite_model(env).n_observations == 3
    env = make_env("isreplay.worlds.loadunload:BlindLoadUnloadEnv", {"horizon": 7})
    assert isinstance(env, FiniteWorldEnv) and finite_model(env).horizon == 7


def test_make_env_user_world(monkeypatch):
    module = types.ModuleType("my_user_worlds")
    module.make = lambda horizon=5: LoadUnloadEnv(horizon=horizon)
    monkeypatch.setitem(sys.modules, "my_user_worlds", module)
    env = make_env("my_user_worlds:make", {"horizon": 3}, external_memory=2)
    assert isinstance(env, ExternalMemory) and finite_model(env).horizon == 3


@pytest.mark.parametrize(
    "env_id,kwargs,external_memory,message",
    [
        ("isreplay/LeftRite-v0", None, None, "did you mean 'isreplay/LeftRight-v0'"),
        ("LoadUnload-v0", None, None, "did you mean 'isreplay/LoadUnload-v0'"),
        ("isreplay/LoadUnload-v0", {"horizn": 3}, None, "horizn"),
        ("isreplay/LoadUnload-v0", {"horizon": 0}, None, "horizon"),
        ("isreplay/LeftRight-v0", {"n_cells": 7}, None, "n_cells"),
        ("no_such_module_xyz:make", None, None, "cannot import module"),
        ("isreplay.worlds:no_such_thing", None, None, "has no attribute"),
        ("isreplay.worlds:WORLDS", None, None, "not callable"),
        ("builtins:dict", None, None, "not a gymnasium.Env"),
        ("CartPole-v1", None, 2, "Discrete observation space"),
        ("isreplay/LoadUnload-v0", None, 0, "positive integer"),
    ],
)
def test_make_env_errors(env_id, kwargs, external_memory, message):
    with pytest.raises(WorldError) as err:
        make_env(env_id, kwargs, external_memory=external_memory)
    text = str(err.value)
    assert message in text and "\n" not in text


def test_reward_sources_fallbacks():
    assert reward_sources(gymnasium.make("CartPole-v1")) == ("reward",)

    class TwoSource(gymnasium.Env):
        observation_space = gymnasium.spaces.Discrete(1)
        action_space = gymnasium.spaces.Discrete(1)
        reward_space = gymnasium.spaces.Box(-1.0, 1.0, shape=(2,))

    class OneSource(TwoSource):
        reward_space = gymnasium.spaces.Box(-1.0, 1.0, shape=(1,))

    assert reward_sources(TwoSource()) == ("reward0", "reward1")  # numbered like the vector (issue 17)
    assert reward_sources(OneSource()) == ("reward",)


def test_finite_model_missing():
    with pytest.raises(WorldError, match="no finite model"):
        finite_model(gymnasium.make("CartPole-v1"))


# ---------------------------------------------------------------- FiniteModel validation
def _lu_arrays():
    m = finite_model(LoadUnloadEnv())
    return dict(
        initial=m.initial, transitions=m.transitions, observations=m.observations,
        rewards=m.rewards, horizon=m.horizon, sources=m.sources,
    )


@pytest.mark.parametrize(
    "change,message",
    [
        ({"initial": np.full(8, 0.2)}, "initial sums to 1.6"),
        ({"initial": np.ones(3) / 3}, "transitions must have shape"),
        ({"transitions": np.zeros((8, 2, 8))}, "transitions[0, 0] sums to 0"),
        ({"observations": -np.eye(8, 5)}, "negative"),
        ({"rewards": np.zeros((8, 2, 8))}, "rewards must have shape"),
        ({"rewards": np.full((8, 2, 8, 1), np.nan)}, "non-finite"),
        ({"horizon": 0}, "horizon"),
        ({"horizon": 2.5}, "horizon"),
        ({"sources": ("a", "b")}, "2 source names"),
    ],
)
def test_model_validation(change, message):
    with pytest.raises(WorldError) as err:
        FiniteModel(**{**_lu_arrays(), **change})
    assert message in str(err.value)


def test_model_arrays_are_read_only():
    m = finite_model(LoadUnloadEnv())
    with pytest.raises(ValueError):
        m.transitions[0, 0, 0] = 0.5
