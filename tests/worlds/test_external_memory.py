"""External memory (thesis §3.1.4): the encoding, the product model, and its equivalence
with internal memory (a finite-state controller on the bare world)."""

from __future__ import annotations

import numpy as np
import pytest

from isreplay.errors import WorldError
from isreplay.exact import exact_returns, exact_returns_env
from isreplay.policies import Controller, TabularPolicy
from isreplay.worlds import (
    ExternalMemory,
    LoadUnloadEnv,
    external_memory_model,
    finite_model,
    loadunload_model,
    make_env,
    reward_sources,
)


def test_encoding():
    """Observation x*k + m, action a*k + w: the world moves with a, the memory becomes w."""
    k = 3
    env = ExternalMemory(LoadUnloadEnv(), k)
    assert env.observation_space.n == 5 * k and env.action_space.n == 2 * k
    obs, info = env.reset(seed=0)
    assert obs == 0 * k + 0 and info["memory"] == 0
    obs, *_, info = env.step(1 * k + 2)  # right, write 2
    assert (obs // k, obs % k) == (1, 2) and info["memory"] == 2
    obs, *_, info = env.step(1 * k + 1)  # right, write 1
    assert (obs // k, obs % k) == (2, 1) and info["state"] == finite_model(LoadUnloadEnv()).state_names.index("2L")
    obs, *_ = env.step(0 * k + 0)  # left, write 0
    assert (obs // k, obs % k) == (1, 0)
    obs, _ = env.reset()
    assert obs == 0  # memory back to 0


def test_attributes_pass_through():
    env = make_env("isreplay/Cooperate-v0", external_memory=2)
    assert reward_sources(env) == env.reward_sources == ("source1", "source2")
    assert env.reward_space == env.unwrapped.reward_space
    model = finite_model(env)
    assert (model.n_states, model.n_observations, model.n_actions) == (14, 14, 6)


def test_product_model_describes_wrapper():
    """Every step through the wrapper has positive probability and the reward in the product model."""
    k = 2
    env = make_env("isreplay/LoadUnload-v0", external_memory=k)
    model = finite_model(env)
    env.action_space.seed(0)
    for seed in range(5):
        obs, info = env.reset(seed=seed)
        s = info["state"] * k + info["memory"]
        assert model.initial[s] == 1 and model.observations[s, obs] == 1
        done = False
        while not done:
            a = int(env.action_space.sample())
            obs, reward, _, done, info = env.step(a)
            s2 = info["state"] * k + info["memory"]
            assert model.transitions[s, a, s2] == 1
            assert model.observations[s2, obs] == 1
            np.testing.assert_array_equal(reward, model.rewards[s, a, s2])
            s = s2


def test_one_memory_state_is_the_world():
    base = loadunload_model()
    one = external_memory_model(base, 1)
    for name in ("initial", "transitions", "observations", "rewards"):
        np.testing.assert_array_equal(getattr(one, name), getattr(base, name))


def _encoded_policy(c: Controller) -> TabularPolicy:
    """The internal controller (π_a, π_m) as a reactive table over (x, m) → (a, w)."""
    x, k, a = c.action_probs.shape
    joint = np.einsum("xma,xmw->xmaw", c.action_probs, c.memory_probs)
    return TabularPolicy(joint.reshape(x * k, a * k))


@pytest.mark.parametrize("k", [2, 3])
@pytest.mark.parametrize("seed", [0, 1])
def test_external_equals_internal_memory(k, seed):
    """The same policy expressed with external memory and as a finite-state controller."""
    rng = np.random.default_rng(seed)
    base = LoadUnloadEnv()
    controller = Controller(
        rng.dirichlet(np.ones(2) * 0.5, size=(5, k)),
        rng.dirichlet(np.ones(k) * 0.5, size=(5, k)),
        np.eye(k)[0],  # external memory starts at 0
    )
    internal = exact_returns_env(base, controller)
    external = exact_returns_env(ExternalMemory(base, k), _encoded_policy(controller))
    assert internal[0] > 0.5  # not a trivial comparison
    np.testing.assert_allclose(external, internal, rtol=1e-12, atol=1e-12)


def test_external_memory_reaches_the_optimum():
    """The optimal 2-state controller of load-unload, as an external-memory table, delivers 13."""
    pa, pm = np.zeros((5, 2, 2)), np.zeros((5, 2, 2))
    for x in range(5):
        pa[x, 0, 0 if x == 4 else 1] = 1  # memory 0: heading right
        pa[x, 1, 1 if x == 0 else 0] = 1  # memory 1: heading left
        for m in range(2):
            pm[x, m, 1 if x == 4 else 0 if x == 0 else m] = 1
    policy = _encoded_policy(Controller(pa, pm, np.eye(2)[0]))
    assert exact_returns_env(make_env("isreplay/LoadUnload-v0", external_memory=2), policy)[0] == 13.0


def test_rejects_bad_worlds():
    import gymnasium

    with pytest.raises(WorldError, match="Discrete observation"):
        ExternalMemory(gymnasium.make("CartPole-v1"), 2)
    with pytest.raises(WorldError, match="positive integer"):
        ExternalMemory(LoadUnloadEnv(), 0)
    with pytest.raises(WorldError, match="no finite model"):
        ExternalMemory(gymnasium.make("FrozenLake-v1"), 2).model()
