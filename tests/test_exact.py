"""Exact evaluation (isreplay.exact): against brute force, against long simulations, and
at the boundary (mixtures, mismatched controllers)."""

from __future__ import annotations

import itertools
from dataclasses import dataclass

import numpy as np
import pytest

import isreplay.exact as exact_module
from isreplay.errors import PolicyError
from isreplay.exact import exact_returns, exact_returns_env
from isreplay.policies import Controller, TabularPolicy
from helpers import random_model
from isreplay.worlds import (
    ExternalMemory,
    FiniteModel,
    FiniteWorldEnv,
    LeftRightEnv,
    LoadUnloadEnv,
    finite_model,
    leftright_model,
    loadunload_model,
    make_env,
)




def random_controller(rng: np.random.Generator, X: int, A: int, M: int) -> Controller:
    return Controller(
        rng.dirichlet(np.ones(A), size=(X, M)),
        rng.dirichlet(np.ones(M), size=(X, M)),
        rng.dirichlet(np.ones(M)),
    )


# ---------------------------------------------------------------- brute force
def brute_force_returns(model: FiniteModel, c: Controller) -> np.ndarray:
    """Σ over every history (s, m, x, a, m', s')_{t<T} of its probability times its return."""
    S, A, X, M = model.n_states, model.n_actions, model.n_observations, c.n_memory
    total = np.zeros(model.n_sources)
    for s0, m0 in itertools.product(range(S), range(M)):
        stack = [(0, s0, m0, model.initial[s0] * c.initial_memory[m0], np.zeros(model.n_sources))]
        while stack:
            t, s, m, p, ret = stack.pop()
            if t == model.horizon:
                total += p * ret
                continue
            for x, a, m2, s2 in itertools.product(range(X), range(A), range(M), range(S)):
                q = p * model.observations[s, x] * c.action_probs[x, m, a] * c.memory_probs[x, m, m2]
                q *= model.transitions[s, a, s2]
                if q > 0:
                    stack.append((t + 1, s2, m2, q, ret + model.rewards[s, a, s2]))
    return total


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_exact_equals_brute_force(seed):
    rng = np.random.default_rng(seed)
    model = random_model(rng, S=3, A=2, X=2, K=2, T=3)
    c = random_controller(rng, X=2, A=2, M=2)
    np.testing.assert_allclose(exact_returns(model, c), brute_force_returns(model, c), rtol=1e-10, atol=1e-12)


@pytest.mark.parametrize("seed", [0, 1])
def test_joint_matrix_and_stepwise_chain_agree(seed, monkeypatch):
    rng = np.random.default_rng(seed)
    model = random_model(rng, S=6, A=3, X=4, K=2, T=30)
    c = random_controller(rng, X=4, A=3, M=3)
    joint = exact_returns(model, c)
    monkeypatch.setattr(exact_module, "_JOINT_MATRIX_LIMIT", 0)
    np.testing.assert_allclose(exact_returns(model, c), joint, rtol=1e-12)


# ---------------------------------------------------------------- Monte Carlo
def _draw_rows(cum: np.ndarray, rng: np.random.Generator) -> np.ndarray:
    """One index per row of the cumulative distributions ``cum`` [n, k]."""
    u = rng.random(cum.shape[0])
    return np.minimum((u[:, None] >= cum).sum(axis=1), cum.shape[1] - 1)


def simulate_model(model: FiniteModel, c: Controller, n: int, rng: np.random.Generator) -> np.ndarray:
    """``[n, K]`` returns of n trials sampled from the model's arrays, vectorised over trials."""
    cum = lambda p: np.cumsum(p, axis=-1)  # noqa: E731
    P, O, PA, PM = cum(model.transitions), cum(model.observations), cum(c.action_probs), cum(c.memory_probs)
    s = _draw_rows(np.tile(cum(model.initial), (n, 1)), rng)
    m = _draw_rows(np.tile(cum(c.initial_memory), (n, 1)), rng)
    returns = np.zeros((n, model.n_sources))
    for _ in range(model.horizon):
        x = _draw_rows(O[s], rng)
        a = _draw_rows(PA[x, m], rng)
        m_next = _draw_rows(PM[x, m], rng)
        s_next = _draw_rows(P[s, a], rng)
        returns += model.rewards[s, a, s_next]
        s, m = s_next, m_next
    return returns


def simulate_env(env, c: Controller, n: int, seed: int) -> np.ndarray:
    """``[n, K]`` returns of n trials run through ``env.step`` with a plain loop."""
    rng = np.random.default_rng(seed)
    cum_a, cum_m, cum_0 = (np.cumsum(p, axis=-1) for p in (c.action_probs, c.memory_probs, c.initial_memory))

    def draw(cum: np.ndarray) -> int:
        return min(int(np.searchsorted(cum, rng.random(), side="right")), len(cum) - 1)

    returns = []
    env.reset(seed=seed)
    for _ in range(n):
        obs, _ = env.reset()
        m, total, done = draw(cum_0), 0.0, False
        while not done:
            a, m_next = draw(cum_a[obs, m]), draw(cum_m[obs, m])
            obs, reward, terminated, truncated, _ = env.step(a)
            total = total + reward
            m, done = m_next, terminated or truncated
        returns.append(total)
    return np.array(returns)


def assert_within_4_se(exact: np.ndarray, samples: np.ndarray) -> None:
    mean = samples.mean(axis=0)
    se = samples.std(axis=0, ddof=1) / np.sqrt(len(samples))
    assert np.all(se > 0), "degenerate simulation"
    assert np.all(np.abs(mean - exact) <= 4 * se), (exact, mean, se)


@pytest.mark.parametrize(
    "world,n_memory,seed",
    [("loadunload", 2, 0), ("loadunload", 3, 1), ("leftright", 2, 2), ("leftright", 3, 3)],
)
def test_exact_equals_long_simulation(world, n_memory, seed):
    model = loadunload_model() if world == "loadunload" else leftright_model()
    rng = np.random.default_rng(seed)
    c = random_controller(rng, model.n_observations, model.n_actions, n_memory)
    assert_within_4_se(exact_returns(model, c), simulate_model(model, c, 20_000, rng))


@pytest.mark.parametrize("env_factory", [LoadUnloadEnv, LeftRightEnv])
def test_exact_equals_simulation_through_env(env_factory):
    env = env_factory()
    model = finite_model(env)
    c = random_controller(np.random.default_rng(5), model.n_observations, model.n_actions, 2)
    assert_within_4_se(exact_returns(model, c), simulate_env(env, c, 2_000, seed=5))


def test_exact_equals_simulation_stochastic_world():
    """Stochastic starts, moves and observations: the env's sampling matches its model."""
    rng = np.random.default_rng(8)
    model = random_model(rng, S=5, A=3, X=3, K=2, T=8)
    c = random_controller(rng, 3, 3, 2)
    assert_within_4_se(exact_returns(model, c), simulate_env(FiniteWorldEnv(model), c, 5_000, seed=8))


def test_external_memory_exact_equals_simulation_through_wrapper():
    env = ExternalMemory(LoadUnloadEnv(), 2)
    policy = TabularPolicy.random(10, 4, np.random.default_rng(9))
    assert_within_4_se(exact_returns_env(env, policy), simulate_env(env, policy.controller(), 2_000, seed=9))


# ---------------------------------------------------------------- mixtures
@dataclass
class Mixture:
    components: list
    weights: list


def test_mixture_is_weighted_average_of_components():
    """A mixture picks one component per trial (thesis §4.2.1): R = Σ α_k R(π_k)."""
    model = finite_model(make_env("isreplay/Cooperate-v0"))
    left, right = np.zeros((7, 3)), np.zeros((7, 3))
    left[:, 2], left[0] = 1, [1, 0, 0]
    right[:, 2], right[0] = 1, [0, 1, 0]
    mix = Mixture([TabularPolicy(left), TabularPolicy(right)], [0.25, 0.75])
    np.testing.assert_allclose(exact_returns(model, mix), [7.0, 21.0])
    nested = Mixture([mix, TabularPolicy(left)], [0.5, 0.5])
    np.testing.assert_allclose(exact_returns(model, nested), [17.5, 10.5])


@pytest.mark.parametrize("weights", [[0.5, 0.6], [1.0], [-0.5, 1.5]])
def test_mixture_bad_weights(weights):
    p = TabularPolicy.uniform(7, 3)
    with pytest.raises(PolicyError):
        exact_returns(finite_model(make_env("isreplay/Cooperate-v0")), Mixture([p, p], weights))


# ---------------------------------------------------------------- validation
def test_exact_returns_env_through_wrappers():
    env = make_env("isreplay/LeftRight-v0")  # OrderEnforcing around the world
    policy = TabularPolicy([[0.41, 0.59], [1.0, 0.0]])
    assert exact_returns_env(env, policy)[0] == pytest.approx(70.0934, abs=1e-4)
    assert exact_returns_env(env, policy).shape == (1,)


@pytest.mark.parametrize(
    "controller,message",
    [
        (TabularPolicy.uniform(3, 2), "3 observations x 2 actions, but the world has 5 observations x 2 actions"),
        (TabularPolicy.uniform(5, 3), "5 observations x 3 actions, but the world has 5 observations x 2 actions"),
        (Controller(np.full((5, 2, 2), 0.5), np.full((5, 3, 3), 1 / 3), np.ones(2) / 2), "controller arrays disagree"),
        (Controller(np.full((5, 1, 2), 0.7), np.ones((5, 1, 1)), np.ones(1)), "sums to 1.4"),
        (object(), "needs a Controller"),
    ],
)
def test_mismatched_policy(controller, message):
    with pytest.raises(PolicyError) as err:
        exact_returns(loadunload_model(), controller)
    assert message in str(err.value)
