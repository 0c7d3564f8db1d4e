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
from isreplay.simulate import world_seed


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
    :func:`q_update`. Episode k starts with ``env.reset(seed=world_seed(seed))`` for k = 0
    and ``env.reset()`` after, so a seeded run is reproducible; the exploration draws come
    from ``numpy.random.default_rng(seed)``, a stream apart from the world's
    (:func:`isreplay.simulate.world_seed`).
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
        x, _ = env.reset(seed=None if seed is None else world_seed(seed)) if k == 0 else env.reset()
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


# --------------------------------------------------------------------------- SARSA (thesis §5.2.3)
#: SARSA's per-step rewards: ``"net_worth"``, the change in ``info["net_worth"]`` (the
#: market's true net worth, cash + inventory · p*, which uses the hidden true price: the
#: reward the thesis's SARSA needed, §5.2.3), or ``"env"``, the world's own reward.
SARSA_REWARDS = ("net_worth", "env")


def sarsa_update(q: np.ndarray, x: int, a: int, r: float, x_next: int, a_next: int, last: bool, alpha: float,
                 gamma: float) -> None:
    """One SARSA step, in place (Rummery & Niranjan 1994; Sutton & Barto 2018, §6.4):

        Q(x, a) ← Q(x, a) + α [r + γ Q(x', a') − Q(x, a)],

    with no bootstrap term on the last step of the episode (its time limit ends the
    return: the worlds of the thesis have fixed horizons and undiscounted returns)."""
    target = r if last else r + gamma * float(q[x_next, a_next])
    q[x, a] += alpha * (target - q[x, a])


def epsilon_greedy(q: np.ndarray, epsilon: float) -> TabularPolicy:
    """The table that takes a uniformly random action with probability ``epsilon``, else a
    greedy one (ties split evenly): π(x, a) = ε/A + (1 − ε)·[a ∈ argmax Q(x, ·)]/|argmax|."""
    q = np.asarray(q, dtype=float)
    best = q == q.max(axis=1, keepdims=True)
    greedy = best / best.sum(axis=1, keepdims=True)
    return TabularPolicy(epsilon / q.shape[1] + (1.0 - epsilon) * greedy)


@dataclass
class SarsaResult:
    """``q`` ``[X, A]`` after the last episode; per episode, the behaviour table it ran
    (``policies``: ε-greedy in the Q of the episode's start), its trial and its return."""

    q: np.ndarray
    policies: list[TabularPolicy] = field(default_factory=list)
    trials: list = field(default_factory=list)
    returns: list[np.ndarray] = field(default_factory=list)


def sarsa_step_size(alpha: float, decay: float, episode: int) -> float:
    """α_k = α / (1 + decay · k) for episode k (annealed, as the thesis's SARSA needed)."""
    return alpha / (1.0 + decay * episode)


def sarsa(
    env: gymnasium.Env,
    n_episodes: int,
    *,
    alpha: float = 0.05,
    alpha_decay: float = 0.002,
    gamma: float = 1.0,
    epsilon: float = 0.1,
    reward: str = "net_worth",
    source: int = 0,
    seed: int | None = None,
    first_episode: int = 0,
    q: np.ndarray | None = None,
    on_episode=None,
) -> SarsaResult:
    """Tabular SARSA on the observation with ε-greedy exploration, the thesis's TD baseline
    (§5.2.3; Chan & Shelton 2001).

    Each episode runs the ε-greedy table of the Q it starts with (so every trial has one
    behaviour policy, which the store records); the SARSA updates (:func:`sarsa_update`,
    step size :func:`sarsa_step_size`) are applied along the way to Q, which the next
    episode acts on. Per-step rewards: ``reward="net_worth"`` uses the change in
    ``info["net_worth"]`` from one step to the next (in the market worlds, cash +
    inventory · p*: it needs the hidden true price, which the thesis's importance
    sampler never sees); the first step's change is measured from the net worth after
    ``reset``. ``reward="env"`` uses source ``source`` of the world's own reward. Episode
    k resets with ``seed + k`` when seeded (``first_episode`` offsets k, so a rerun
    continues the seeds); the policy's draws come from ``default_rng([seed, k])``.
    ``on_episode(k, policy, trial)`` is called after each episode.
    """
    from isreplay.data import Trial

    if isinstance(n_episodes, bool) or not isinstance(n_episodes, (int, np.integer)) or n_episodes < 0:
        raise PolicyError(f"Expect `n_episodes` to be a non-negative integer, actually: {n_episodes!r}")
    for name, value, lo, hi in (("alpha", alpha, 0, 1), ("gamma", gamma, 0, 1), ("epsilon", epsilon, 0, 1)):
        if not (lo <= value <= hi):
            raise PolicyError(f"Expect `{name}` in [{lo}, {hi}], actually: {value!r}")
    if not alpha_decay >= 0:
        raise PolicyError(f"Expect `alpha_decay` >= 0, actually: {alpha_decay!r}")
    if reward not in SARSA_REWARDS:
        raise PolicyError(f"Expect `reward` to be one of {', '.join(SARSA_REWARDS)}, actually: {reward!r}")
    n_obs = _discrete_size(env.observation_space, "observation")
    n_act = _discrete_size(env.action_space, "action")
    q = np.zeros((n_obs, n_act)) if q is None else np.array(q, dtype=float)
    if q.shape != (n_obs, n_act):
        raise PolicyError(f"Q table of shape {list(q.shape)} for {n_obs} observations x {n_act} actions")
    result = SarsaResult(q)
    for j in range(n_episodes):
        k = first_episode + j
        policy = epsilon_greedy(q, epsilon)
        rng = np.random.default_rng(None if seed is None else [seed, k])
        lr = sarsa_step_size(alpha, alpha_decay, k)
        x, info = env.reset(seed=None if seed is None else seed + k)
        x = int(x)
        if reward == "net_worth" and "net_worth" not in info:
            raise WorldError(f"SARSA's net-worth reward needs info['net_worth'] from the world; {env} has none "
                             "(use reward='env')")
        worth = info.get("net_worth")
        a = int(policy.act(None, x, rng)[0])
        xs, acts, rewards, done = [], [], [], False
        while not done:
            x2, r_env, terminated, truncated, info = env.step(a)
            done = bool(terminated or truncated)
            r_env = np.atleast_1d(np.asarray(r_env, dtype=float))
            if reward == "net_worth":
                r = float(info["net_worth"] - worth)
                worth = info["net_worth"]
            else:
                r = float(r_env[source])
            x2 = int(x2)
            a2 = int(policy.act(None, x2, rng)[0]) if not done else 0
            sarsa_update(q, x, a, r, x2, a2, bool(done), lr, gamma)
            xs.append(x)
            acts.append(a)
            rewards.append(r_env)
            x, a = x2, a2
        trial = Trial(np.asarray(xs, dtype=np.int64), np.asarray(acts, dtype=np.int64), np.stack(rewards),
                      seed=None if seed is None else seed + k)
        result.policies.append(policy)
        result.trials.append(trial)
        result.returns.append(trial.returns)
        if on_episode is not None:
            on_episode(k, policy, trial)
    return result


def learn_sarsa(env, store, n_trials: int, *, seed: int | None = None, progress=None, **options):
    """SARSA through a store, as ``isreplay learn --learner sarsa`` runs it: each episode's
    trial is appended with its behaviour table (ε-greedy in the Q of the episode's start),
    until the store holds ``n_trials``; returns a :class:`isreplay.learn.LearnResult`
    whose ``best`` is the greedy table of the final Q.

    The Q table is not stored, so a store that already holds trials is refused (start
    from an empty store). ``options``: those of :func:`sarsa`.
    """
    from isreplay.errors import StoreError
    from isreplay.learn import Iteration, LearnResult, _append, _counting_interrupts, learner_lock
    from isreplay.store import policy_id_for

    with learner_lock(store), _counting_interrupts(store, 0, lambda: len(out.iterations)):
        first = len(store.load().batch.returns)
        if first:
            raise StoreError(f"{store.path}: --learner sarsa starts from an empty store (its Q table is not "
                             f"stored), and this one holds {first} trials")
        out = LearnResult(n_trials=0)

        def on_episode(k: int, policy: TabularPolicy, trial) -> None:
            _append(store, trial, policy, first, len(out.iterations))
            it = Iteration(k + 1, policy, policy_id_for(policy.to_spec()), trial.returns, None, None, None)
            out.iterations.append(it)
            out.n_trials = k + 1
            if progress is not None:
                progress(it)

        res = sarsa(env, n_trials, seed=seed, on_episode=on_episode, **options)
        out.best = greedy_policy(res.q)
        return out


def learn_sarsa_in_env(
    env_id: str,
    store,
    n_trials: int,
    *,
    seed: int | None = None,
    env_kwargs: dict | None = None,
    out=None,
    progress=None,
    **options,
):
    """``isreplay learn ENV --learner sarsa``: :func:`learn_sarsa` from an empty store in a
    world with discrete observations and actions (the market worlds: the net-worth
    reward); ``--out`` gets the greedy table of the final Q. Returns ``(LearnResult,
    sources)`` like :func:`isreplay.api.learn_in_env`."""
    from isreplay.api import _check_writable, _save_out, check_out_path, check_seed, store_info_for_env
    from isreplay.store import Store
    from isreplay.worlds import make_env

    check_seed(seed, n_trials, 1)
    if out is not None:
        check_out_path(out)
    env = make_env(env_id, env_kwargs)
    _discrete_size(env.observation_space, "observation")
    _discrete_size(env.action_space, "action")
    s = Store.create(store, store_info_for_env(env, env_id, env_kwargs, None))
    _check_writable(s)
    result = learn_sarsa(env, s, n_trials, seed=seed, progress=progress, **options)
    if out is not None and result.best is not None:
        _save_out(result.best, out)
    return result, s.info.sources
