"""Baseline learners that do not use the store: tabular Q-learning.

Used by ``benchmarks/gym_worlds.py`` beside isreplay's ``learn`` and REINFORCE
(:func:`isreplay.learn.reinforce`), at the same budget of episodes. Q-learning
(Watkins 1989; Sutton & Barto 2018, §6.5) learns action values of the *observation*,
so in a POMDP it learns a reactive policy at best.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Sequence

import gymnasium
import numpy as np

from isreplay.errors import PolicyError, WorldError
from isreplay.policies import TabularPolicy


@dataclass
class QLearningResult:
    """``q`` ``[X, A]`` after the last episode; ``returns`` the undiscounted return of each
    episode; ``snapshots`` the table after each requested episode count."""

    q: np.ndarray
    returns: list[float] = field(default_factory=list)
    snapshots: dict[int, np.ndarray] = field(default_factory=dict)


def q_update(q: np.ndarray, x: int, a: int, r: float, x_next: int, terminated: bool, alpha: float,
             gamma: float) -> None:
    """One Q-learning step, in place:

        Q(x, a) ← Q(x, a) + α [r + γ max_a' Q(x', a') − Q(x, a)],

    with no bootstrap term when the transition ``terminated`` the episode (a time-limit
    truncation does bootstrap: the state it leaves is not terminal)."""
    target = r if terminated else r + gamma * float(q[x_next].max())
    q[x, a] += alpha * (target - q[x, a])


def _discrete_size(space, what: str) -> int:
    if not isinstance(space, gymnasium.spaces.Discrete) or int(space.start) != 0:
        raise WorldError(f"tabular Q-learning needs Discrete {what}s starting at 0, got {space}")
    return int(space.n)


def _scalar(reward) -> float:
    r = np.asarray(reward, dtype=float).reshape(-1)
    if r.size != 1:
        raise WorldError(f"tabular Q-learning maximises one reward source, got a reward of {r.size} entries")
    return float(r[0])


def q_learning(
    env: gymnasium.Env,
    n_episodes: int,
    *,
    alpha: float = 0.1,
    gamma: float = 0.99,
    epsilon: float = 0.1,
    seed: int | None = None,
    checkpoints: Sequence[int] = (),
) -> QLearningResult:
    """Tabular Q-learning with ε-greedy exploration for ``n_episodes`` episodes.

    Q starts at 0. Each step takes a uniformly random action with probability
    ``epsilon``, else a greedy one (ties broken uniformly at random), and applies
    :func:`q_update`. Episode k starts with ``env.reset(seed=seed)`` for k = 0 and
    ``env.reset()`` after, so a seeded run is reproducible; the exploration draws come
    from ``numpy.random.default_rng(seed)``.
    """
    if isinstance(n_episodes, bool) or not isinstance(n_episodes, (int, np.integer)) or n_episodes < 0:
        raise PolicyError(f"Expect `n_episodes` to be a non-negative integer, actually: {n_episodes!r}")
    for name, value, lo, hi in (("alpha", alpha, 0, 1), ("gamma", gamma, 0, 1), ("epsilon", epsilon, 0, 1)):
        if not (lo <= value <= hi):
            raise PolicyError(f"Expect `{name}` in [{lo}, {hi}], actually: {value!r}")
    n_obs = _discrete_size(env.observation_space, "observation")
    n_act = _discrete_size(env.action_space, "action")
    rng = np.random.default_rng(seed)
    q = np.zeros((n_obs, n_act))
    result = QLearningResult(q)
    wanted = set(int(c) for c in checkpoints)
    for k in range(n_episodes):
        x, _ = env.reset(seed=seed) if k == 0 else env.reset()
        x, total, done = int(x), 0.0, False
        while not done:
            if rng.random() < epsilon:
                a = int(rng.integers(n_act))
            else:
                best = np.flatnonzero(q[x] == q[x].max())
                a = int(best[rng.integers(len(best))])
            x2, r, terminated, truncated, _ = env.step(a)
            r = _scalar(r)
            q_update(q, x, a, r, int(x2), bool(terminated), alpha, gamma)
            total += r
            x, done = int(x2), bool(terminated or truncated)
        result.returns.append(total)
        if k + 1 in wanted:
            result.snapshots[k + 1] = q.copy()
    return result


def greedy_policy(q: np.ndarray) -> TabularPolicy:
    """The deterministic table that takes argmax_a Q(x, a) (the lowest action on ties)."""
    q = np.asarray(q, dtype=float)
    if q.ndim != 2 or 0 in q.shape:
        raise PolicyError(f"Expect a Q table [observations, actions], got shape {list(q.shape)}")
    return TabularPolicy(np.eye(q.shape[1])[q.argmax(axis=1)])
