"""Shared builders for the policy tests: random ragged batches and random policies."""

from __future__ import annotations

import itertools
from typing import Callable

import numpy as np
from scipy.special import logsumexp

from isreplay.data import Trial, TrialBatch
from isreplay.policies import (
    BoltzmannPolicy,
    Constraints,
    FactoredPolicy,
    FSCPolicy,
    MixturePolicy,
    Policy,
    TabularPolicy,
)

ROBOT_LOW = np.array([0.0, -7.0])
ROBOT_HIGH = np.array([3.0, 1.0])


def random_batch(
    rng: np.random.Generator,
    n_observations: int | None,
    n_actions: int,
    n_trials: int = 12,
    min_len: int = 0,
    max_len: int = 9,
) -> TrialBatch:
    """Ragged trials (lengths min_len..max_len) of uniform random observations and actions.

    Continuous observations are robot-world positions (x, y) in a box.
    """
    trials = []
    for _ in range(n_trials):
        t = int(rng.integers(min_len, max_len + 1))
        if n_observations is None:
            obs = rng.uniform(ROBOT_LOW, ROBOT_HIGH, size=(t, 2))
        else:
            obs = rng.integers(0, n_observations, size=t)
        trials.append(Trial(obs, rng.integers(0, n_actions, size=t), np.zeros((t, 1))))
    return TrialBatch.from_trials(trials, n_actions, n_observations)


def fixed_batch(observations, actions, n_observations: int | None, n_actions: int) -> TrialBatch:
    """A batch of trials given as lists of observation and action sequences."""
    trials = []
    for obs, act in zip(observations, actions):
        obs = np.asarray(obs, dtype=np.int64 if n_observations is not None else np.float64)
        if n_observations is None:
            obs = obs.reshape(-1, 2)
        trials.append(Trial(obs, np.asarray(act, dtype=np.int64), np.zeros((len(act), 1))))
    return TrialBatch.from_trials(trials, n_actions, n_observations)


def soften(policy: Policy, keep: float = 0.7) -> Policy:
    """Mix every simplex block of θ with the uniform distribution (entries ≥ (1-keep)/size)."""
    theta = policy.params
    for s, e in policy.constraints().blocks:
        theta[s:e] = keep * theta[s:e] + (1 - keep) / (e - s)
    return policy.with_params(theta)


def tangent_direction(constraints: Constraints, rng: np.random.Generator) -> np.ndarray:
    """A random unit direction that keeps every simplex block summing to 1."""
    v = rng.normal(size=constraints.dim)
    for s, e in constraints.blocks:
        v[s:e] -= v[s:e].mean()
    return v / np.linalg.norm(v)


def all_action_sequences(n_actions: int, length: int) -> list[tuple[int, ...]]:
    return list(itertools.product(range(n_actions), repeat=length))


# ---------------------------------------------------------------------- brute force
def brute_force_fsc_likelihood(action_probs, memory_probs, initial_memory, obs, act) -> float:
    """A(h, π) = Σ_{m_0..m_{T-1}} p(m_0) Π_t π_a(x_t, m_t, a_t) Π_{t<T-1} π_m(x_t, m_t, m_{t+1}).

    The definition of thesis §3.1.2 by enumeration of all |M|^T memory sequences; the
    arrays need not be normalised (so finite differences can move single entries).
    """
    m_n = len(initial_memory)
    t_n = len(act)
    if t_n == 0:
        return 1.0
    total = 0.0
    for ms in itertools.product(range(m_n), repeat=t_n):
        p = initial_memory[ms[0]]
        for t in range(t_n):
            p *= action_probs[obs[t], ms[t], act[t]]
            if t + 1 < t_n:
                p *= memory_probs[obs[t], ms[t], ms[t + 1]]
        total += p
    return total


def log_space_fsc_forward(action_probs, memory_probs, initial_memory, obs, act) -> float:
    """The forward recursion of thesis §3.1.3 for one trial in log space (logsumexp)."""
    la, lm = np.log(action_probs), np.log(memory_probs)
    log_alpha = np.log(initial_memory) + la[obs[0], :, act[0]]
    for t in range(1, len(act)):
        z = log_alpha[:, None] + lm[obs[t - 1]]
        top = z.max(axis=0)
        log_alpha = la[obs[t], :, act[t]] + top + np.log(np.exp(z - top).sum(axis=0))
    return float(logsumexp(log_alpha))


# ---------------------------------------------------------------------- the cases
# Each case builds a random, floored (softened) policy and names its spaces.
Case = Callable[[np.random.Generator], Policy]


def _tabular(rng):
    return TabularPolicy.random(5, 3, rng)


def _factored(rng):
    return FactoredPolicy.random(4, (3, 2), rng)


def _fsc1(rng):
    return FSCPolicy.random(4, 3, 1, rng)


def _fsc3(rng):
    return FSCPolicy.random(4, 3, 3, rng)


def _bz_leftright(rng):
    return BoltzmannPolicy.random("leftright_full", rng, bound=0.5)


def _bz_robot(rng):
    return BoltzmannPolicy.random("robot", rng, bound=0.5)


def _bz_onehot(rng):
    return BoltzmannPolicy.random("onehot:4:3", rng)


def _mixture(rng):
    inner = MixturePolicy([FSCPolicy.random(4, 3, 3, rng), TabularPolicy.random(4, 3, rng)], rng.dirichlet([1, 1]))
    comps = [
        TabularPolicy.random(4, 3, rng),
        FSCPolicy.random(4, 3, 2, rng),
        BoltzmannPolicy.random("onehot:4:3", rng),
        inner,
    ]
    return MixturePolicy(comps, rng.dirichlet(np.ones(4)))


def _mixture_robot(rng):
    return MixturePolicy([_bz_robot(rng), _bz_robot(rng)], rng.dirichlet([1, 1]))


CASES: dict[str, Case] = {
    "tabular": _tabular,
    "factored": _factored,
    "fsc-1": _fsc1,
    "fsc-3": _fsc3,
    "boltzmann-leftright_full": _bz_leftright,
    "boltzmann-robot": _bz_robot,
    "boltzmann-onehot": _bz_onehot,
    "boltzmann-linear": lambda rng: BoltzmannPolicy.random("linear:2:2", rng, bound=0.5),
    "mixture": _mixture,
    "mixture-robot": _mixture_robot,
}


def make_case(name: str, seed: int = 0) -> Policy:
    return soften(CASES[name](np.random.default_rng(seed)))


def spaces(policy: Policy) -> tuple[int | None, int]:
    """(n_observations, n_actions) of a test policy."""
    if isinstance(policy, MixturePolicy):
        return spaces(policy.components[0])
    if isinstance(policy, BoltzmannPolicy):
        return policy.n_observations, policy.n_actions
    return policy.n_observations, policy.n_actions


def probe_observations(n_observations: int | None) -> list:
    """Two observations to probe acting with (near the origin for robot features)."""
    if n_observations is None:
        return [np.array([0.5, -0.5]), np.array([1.0, -1.5])]
    return [1, min(2, n_observations - 1)]
