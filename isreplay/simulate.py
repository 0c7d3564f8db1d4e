"""Running a policy in a Gymnasium environment to produce trial histories."""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Any, Callable, Iterator

import gymnasium
import numpy as np

from isreplay.data import Trial, TrialBatch
from isreplay.errors import WorldError
from isreplay.evaluate import draw_rows
from isreplay.policies import Policy
from isreplay.worlds.model import FiniteModel


#: Tag of the worlds' random streams (:func:`world_seed`).
WORLD_STREAM = 0x776F726C64


def world_seed(seed: int) -> int:
    """The seed ``env.reset`` gets for the trial seeded with ``seed`` (and the store's
    ``seed`` column keeps): a 63-bit integer drawn from ``SeedSequence([seed,
    WORLD_STREAM])``, so the world's stream is never a policy's. Gymnasium seeds
    ``env.np_random`` with ``SeedSequence(seed)``, the stream of
    ``numpy.random.default_rng(seed)``; the learning loop's policy draws from
    ``default_rng(s)`` for the trial seeded ``s`` (and a seeded run's from
    ``default_rng(seed)``), so resetting the world with ``s`` itself handed the policy the
    world's own uniforms: each action was a function of the hidden draw behind the
    observation, and importance sampling, which assumes π(a | history), was silently
    wrong (a uniform tiger policy run that way averaged −432 over 20,000 trials; its true
    value is −303)."""
    state = np.random.SeedSequence([int(seed), WORLD_STREAM]).generate_state(1, np.uint64)
    return int(state[0]) >> 1


def run_trial(env, policy: Policy, rng: np.random.Generator, seed: int | None = None, max_steps: int = 1_000_000) -> Trial:
    """One trial: reset ``env`` (with :func:`world_seed` of ``seed``, kept as the trial's
    seed: ``env.reset(seed=trial.seed)`` replays its world), act with ``policy`` until the
    episode ends. ``rng`` is the policy's.

    Vector rewards (MO-Gymnasium convention) are kept per source; a scalar reward
    becomes a one-source vector.
    """
    seed = None if seed is None else world_seed(seed)
    obs, _ = env.reset(seed=seed)
    state = policy.initial_state(rng)
    observations, actions, rewards = [], [], []
    for _ in range(max_steps):
        action, state = policy.act(state, obs, rng)
        observations.append(obs)
        actions.append(action)
        obs, reward, terminated, truncated, _ = env.step(action)
        rewards.append(np.atleast_1d(np.asarray(reward, dtype=float)))
        if terminated or truncated:
            break
    else:
        raise WorldError(f"episode did not end within {max_steps} steps")
    obs_arr = np.asarray(observations)
    if obs_arr.dtype.kind in "iub":
        obs_arr = obs_arr.astype(np.int64)
    else:
        obs_arr = obs_arr.astype(np.float64)
    return Trial(obs_arr, np.asarray(actions, dtype=np.int64), np.stack(rewards), seed=seed)


def iter_trials(
    env,
    policy: Policy,
    n_trials: int,
    seed: int | None = None,
    progress: Callable[[int], None] | None = None,
) -> Iterator[Trial]:
    """The trials of :func:`run_trials`, one at a time (a caller interrupted part way
    keeps the finished ones)."""
    rng = np.random.default_rng(seed)
    for i in range(n_trials):
        yield run_trial(env, policy, rng, None if seed is None else seed + i)
        if progress is not None:
            progress(i + 1)


def run_trials(
    env,
    policy: Policy,
    n_trials: int,
    seed: int | None = None,
    progress: Callable[[int], None] | None = None,
) -> list[Trial]:
    """``n_trials`` trials; trial ``i`` resets the env with ``world_seed(seed + i)`` (if seeded).

    The policy's own randomness comes from a generator seeded with ``seed``, so a
    seeded run is reproducible.
    """
    return list(iter_trials(env, policy, n_trials, seed, progress))


class Interrupted(KeyboardInterrupt):
    """Ctrl-C during a run that appends trials to a store, with what was kept.

    ``kept``: trials this run appended; ``total``: trials the store holds now (``None``
    if it could not be counted). A ``KeyboardInterrupt``, so code that does not know
    it still stops.
    """

    def __init__(self, store: str | Path, kept: int, total: int | None):
        super().__init__(store, kept, total)
        self.store, self.kept, self.total = str(store), int(kept), total

    def kept_message(self) -> str:
        """E.g. ``12 trials from this run are in my-store (40 in all)``."""
        n = f"{self.kept} trial{'' if self.kept == 1 else 's'} from this run {'is' if self.kept == 1 else 'are'}"
        return f"{n} in {self.store}" + ("" if self.total is None else f" ({self.total} in all)")

    def __str__(self) -> str:
        return "interrupted: " + self.kept_message()


# --------------------------------------------------------------------------- vectorised trials
#: simulate_to_store seeds the policy's generator afresh every TRIAL_GROUP trials of a
#: run (with ``seed + k`` for the group's first trial k); the vectorised path does the same.
TRIAL_GROUP = 1_000
#: The vectorised path writes files of about this many steps (41,000 trials of T = 100),
#: a whole number of :data:`TRIAL_GROUP`\ s, at most :data:`MAX_TRIALS_PER_FILE` trials.
STEPS_PER_FILE = 1 << 22
MAX_TRIALS_PER_FILE = 100_000


def choice_rows(cdf: np.ndarray, index: Any, u: np.ndarray) -> np.ndarray:
    """``Generator.choice(K, p=p)`` for n rows at once: the number of entries of the row
    ``cdf[index[r]]`` that are ≤ ``u[r]``, where each row of ``cdf`` ``[..., K]`` is
    ``cumsum(p) / cumsum(p)[-1]`` (what ``choice`` computes before its
    ``searchsorted(side="right")``). ``index`` selects the rows (an index array or a
    tuple of them); counted column by column, which is faster than gathering rows."""
    index = index if isinstance(index, tuple) else (index,)
    count = np.zeros(len(u), dtype=np.int64)
    for k in range(cdf.shape[-1]):
        count += cdf[index + (k,)] <= u
    return count


def sample_index_rows(c: np.ndarray, index: Any, u: np.ndarray) -> np.ndarray:
    """:func:`isreplay.policies.boltzmann.sample_index` for n rows at once: with the row
    ``c[index[r]]`` of running sums, the number of its entries ≤ u·c[-1], clipped to K - 1."""
    index = index if isinstance(index, tuple) else (index,)
    k = c.shape[-1]
    return np.minimum(choice_rows(c, index, u * c[index + (k - 1,)]), k - 1)


@dataclass(frozen=True)
class ActionSampler:
    """A policy's ``initial_state``/``act`` for n trials at once, uniform for uniform.

    ``n_initial`` uniforms are drawn at the start of a trial and ``n_step`` at each
    step, in the order the policy's own ``act`` draws them from its generator, so that
    the rows of ``rng.random((n, n_initial + T·n_step))`` give exactly the actions of
    n trials run one after the other. ``start(u [n, n_initial])`` returns the state;
    ``act(observations, state, u [n, n_step])`` returns ``(actions [n], state)``.
    """

    n_initial: int
    n_step: int
    start: Callable[[np.ndarray], Any]
    act: Callable[[np.ndarray, Any, np.ndarray], tuple[np.ndarray, Any]]


def _normalised_cdf(p: np.ndarray) -> np.ndarray:
    cdf = np.cumsum(p, axis=-1)
    return cdf / cdf[..., -1:]


def _no_state(u: np.ndarray) -> None:
    return None


def action_sampler(policy: Policy) -> ActionSampler | None:
    """The :class:`ActionSampler` of a policy of a class whose ``act`` it reproduces
    exactly (tabular, fsc, boltzmann, factored, and mixtures of those whose components
    draw alike), or None."""
    from isreplay.policies import BoltzmannPolicy, FactoredPolicy, FSCPolicy, MixturePolicy, TabularPolicy

    kind = type(policy)
    if kind is TabularPolicy:  # rng.choice(A, p=π(x, ·)): one uniform per step
        cdf = _normalised_cdf(policy.probs)
        return ActionSampler(0, 1, _no_state, lambda x, s, u: (choice_rows(cdf, x, u[:, 0]), s))
    if kind is FactoredPolicy:  # one rng.choice per factor, the code built factor by factor
        cdfs = [_normalised_cdf(t) for t in policy.tables]

        def act_factored(x, s, u):
            code = np.zeros(len(x), dtype=np.int64)
            for f, cdf in enumerate(cdfs):
                code = code * cdf.shape[1] + choice_rows(cdf, x, u[:, f])
            return code, s

        return ActionSampler(0, len(cdfs), _no_state, act_factored)
    if kind is FSCPolicy:  # m_0, then per step a_t and m_{t+1}, each by sample_index
        ca, cm = np.cumsum(policy.action_probs, axis=-1), np.cumsum(policy.memory_probs, axis=-1)
        c0 = np.cumsum(policy.initial_memory)

        def act_fsc(x, m, u):
            return sample_index_rows(ca, (x, m), u[:, 0]), sample_index_rows(cm, (x, m), u[:, 1])

        def start_fsc(u):
            return sample_index_rows(c0[None, :], np.zeros(len(u), dtype=np.int64), u[:, 0])

        return ActionSampler(1, 2, start_fsc, act_fsc)
    if kind is BoltzmannPolicy:  # sample_index over π(x, ·) (discrete) or exp(z - max z)
        if policy.n_observations is not None:
            c = np.cumsum(policy.probabilities(np.arange(policy.n_observations)), axis=1)
            return ActionSampler(0, 1, _no_state, lambda x, s, u: (sample_index_rows(c, x, u[:, 0]), s))
        fm, w = policy.feature_map, policy.weights

        def act_boltzmann(x, s, u):
            z = fm.features(x) @ w
            c = np.cumsum(np.exp(z - z.max(axis=1, keepdims=True)), axis=1)
            return sample_index_rows(c, np.arange(len(c)), u[:, 0]), s

        return ActionSampler(0, 1, _no_state, act_boltzmann)
    if kind is MixturePolicy:  # k ~ α once per trial, then component k's own draws
        parts = [action_sampler(c) for c in policy.components]
        if any(p is None for p in parts) or len({(p.n_initial, p.n_step) for p in parts}) != 1:
            return None
        cw = np.cumsum(policy.weights)

        def start_mixture(u):
            k = sample_index_rows(cw[None, :], np.zeros(len(u), dtype=np.int64), u[:, 0])
            groups = [np.flatnonzero(k == j) for j in range(len(parts))]
            return groups, [p.start(u[g, 1:]) for p, g in zip(parts, groups)]

        def act_mixture(x, state, u):
            groups, inner = state
            actions = np.zeros(len(x), dtype=np.int64)
            for j, (p, g) in enumerate(zip(parts, groups)):
                if len(g):
                    actions[g], inner[j] = p.act(x[g], inner[j], u[g])
            return actions, (groups, inner)

        return ActionSampler(1 + parts[0].n_initial, parts[0].n_step, start_mixture, act_mixture)
    return None


@dataclass(frozen=True)
class Rollouts:
    """n trials simulated together: ``observations`` ``[n, T]`` (or
    ``[n, T, d]``), ``actions`` ``[n, T]``, ``rewards`` ``[n, T, K]``, and ``lengths``
    ``[n]`` (steps before the episode ended; entries past a trial's length are padding)."""

    observations: np.ndarray
    actions: np.ndarray
    rewards: np.ndarray
    lengths: np.ndarray

    def to_batch(self, n_actions: int, n_observations: int | None, sources: tuple[str, ...]) -> TrialBatch:
        """The trials as a :class:`TrialBatch` (padding dropped)."""
        n, T = self.actions.shape
        offsets = np.concatenate([[0], np.cumsum(self.lengths)]).astype(np.int64)
        if np.all(self.lengths == T):
            pick = slice(None)
        else:
            pick = np.arange(T)[None, :] < self.lengths[:, None]
        obs = self.observations.reshape(n, T, -1)[pick].reshape((-1,) + self.observations.shape[2:])
        acts = self.actions[pick].reshape(-1)
        rew = self.rewards[pick].reshape(-1, self.rewards.shape[-1])
        obs = obs.astype(np.int64) if n_observations is not None else obs.astype(np.float64)
        return TrialBatch(obs, acts.astype(np.int64), rew, offsets, n_actions, n_observations, sources)


def finite_rollout(
    model: FiniteModel, horizon: int, sampler: ActionSampler, u_policy: np.ndarray, u_env: np.ndarray | None
) -> Rollouts:
    """n trials of a :class:`~isreplay.worlds.FiniteWorldEnv`, step by step for all at once.

    Exactly the draws of the environment's ``reset``/``step`` (``shared/worlds.md``):
    s_0 from ``initial`` (always one uniform), x_t ~ O[s_t] and s_{t+1} ~ P[s_t, a_t]
    by inverse CDF, each taking the trial's next uniform of ``u_env`` ``[n, k]`` only
    where its row is random; r_t = R[s_t, a_t, s_{t+1}]. ``u_env`` may be None when no
    draw of the world matters (certain start, deterministic moves and observations).
    """
    n, T = u_policy.shape[0], horizon
    sure_next = np.where(model.transitions.max(axis=-1) == 1.0, model.transitions.argmax(axis=-1), -1)
    sure_obs = np.where(model.observations.max(axis=-1) == 1.0, model.observations.argmax(axis=-1), -1)
    cum_next, cum_obs = np.cumsum(model.transitions, axis=-1), np.cumsum(model.observations, axis=-1)
    ptr = np.ones(n, dtype=np.int64)

    def drawn(outcome: np.ndarray, cum_of: Callable[[np.ndarray], np.ndarray]) -> np.ndarray:
        """``outcome`` with its -1 entries (random rows) drawn from the trials' next uniforms."""
        random = np.flatnonzero(outcome < 0)
        if len(random):
            outcome[random] = draw_rows(cum_of(random), u_env[random, ptr[random]])
            ptr[random] += 1
        return outcome

    if u_env is None:
        s = np.full(n, int(np.argmax(model.initial)), dtype=np.int64)
    else:
        cum_init = np.cumsum(model.initial)
        s = draw_rows(np.broadcast_to(cum_init, (n, len(cum_init))), u_env[:, 0])
    obs = np.empty((T, n), dtype=np.int32)  # widened to int64 by Rollouts.to_batch
    acts = np.empty((T, n), dtype=np.int32)
    rew = np.empty((T, n, model.n_sources))
    x = drawn(sure_obs[s], lambda i: cum_obs[s[i]])
    state = sampler.start(u_policy[:, : sampler.n_initial])
    for t in range(T):
        lo = sampler.n_initial + t * sampler.n_step
        a, state = sampler.act(x, state, u_policy[:, lo : lo + sampler.n_step])
        s_next = drawn(sure_next[s, a], lambda i: cum_next[s[i], a[i]])
        obs[t], acts[t], rew[t] = x, a, model.rewards[s, a, s_next]
        s = s_next
        x = drawn(sure_obs[s], lambda i: cum_obs[s[i]])
    return Rollouts(obs.T, acts.T, rew.transpose(1, 0, 2), np.full(n, T, dtype=np.int64))


def finite_env_draws(model: FiniteModel, horizon: int) -> int:
    """The most uniforms one trial takes from the world's generator (0: none matters)."""
    random_obs = bool((model.observations.max(axis=-1) < 1.0).any())
    random_next = bool((model.transitions.max(axis=-1) < 1.0).any())
    if model.initial.max() == 1.0 and not random_obs and not random_next:
        return 0
    return 1 + (horizon + 1) * random_obs + horizon * random_next


def robot_trials(
    horizon: int, count_arrival: bool, sampler: ActionSampler, u_policy: np.ndarray, u_env: np.ndarray
) -> Rollouts:
    """n trials of the robot collision world: each step is
    :func:`~isreplay.worlds.robot.robot_step` with the trial's next uniform of ``u_env``
    ``[n, T]`` (one per step, as ``RobotCollisionEnv.step`` draws)."""
    from isreplay.worlds.robot import DISTANCE_TOLERANCE, END, RADIUS, START, robot_step

    n, T = u_policy.shape[0], horizon
    end = np.asarray(END, dtype=float)
    position = np.tile(np.asarray(START, dtype=float), (n, 1))
    stopped = np.hypot(*(position - end).T) <= RADIUS + DISTANCE_TOLERANCE
    obs, acts, rew = np.empty((T, n, 2)), np.empty((T, n), dtype=np.int64), np.empty((T, n, 2))
    state = sampler.start(u_policy[:, : sampler.n_initial])
    for t in range(T):
        lo = sampler.n_initial + t * sampler.n_step
        obs[t] = position
        a, state = sampler.act(position.copy(), state, u_policy[:, lo : lo + sampler.n_step])
        acts[t] = a
        position, stopped, rew[t] = robot_step(position, stopped, a, u_env[:, t], end, RADIUS, count_arrival)
    return Rollouts(obs.transpose(1, 0, 2), acts.T, rew.transpose(1, 0, 2), np.full(n, T, dtype=np.int64))


def market_trials(
    world: tuple[float, bool, str], horizon: int, sampler: ActionSampler, u_policy: np.ndarray,
    u_env: np.ndarray,
) -> Rollouts:
    """n trials of a market world (``isreplay/Market-v0``, ``isreplay/MarketSpread-v0``),
    as ``reset``/``step`` run them: :func:`~isreplay.worlds.market.market_rollout` with
    step t's events from the trials' uniforms t of ``u_env`` ``[n, T]`` (the environment
    draws one at ``reset`` and one in each step but the last) and the policy's actions
    from ``u_policy``. ``world`` is (noise, spread model, observation). Rewards: profit
    (cash + inventory · p*) at the last step, and in the spread model −(the spread in
    force at each event)."""
    from isreplay.worlds.market import market_rollout

    noise, spread, observation = world
    n, T = u_policy.shape[0], horizon
    state = [sampler.start(u_policy[:, : sampler.n_initial])]

    def choose(t: int, x: np.ndarray, _rng) -> np.ndarray:
        lo = sampler.n_initial + t * sampler.n_step
        a, state[0] = sampler.act(x, state[0], u_policy[:, lo : lo + sampler.n_step])
        return a

    record: dict = {}
    returns = market_rollout(choose, n, None, noise=noise, horizon=T, spread=spread, observation=observation,
                             record=record, event_uniforms=u_env)
    rew = np.zeros((n, T, 2 if spread else 1))
    rew[:, T - 1, 0] = returns[:, 0]
    if spread:
        rew[:, :, 1] = (record["bid"] - record["ask"]).T
    return Rollouts(record["observation"].T, record["action"].T, rew, np.full(n, T, dtype=np.int64))


@dataclass(frozen=True)
class ToyTextTable:
    """Gymnasium's toy-text table ``P[s][a]`` as padded arrays over its entries j:
    ``cum`` ``[S, A, E]`` running sums of the probabilities, ``next``, ``reward``,
    ``terminated``, and ``n_entries`` ``[S, A]``; ``cum_initial`` for the start."""

    cum: np.ndarray
    next: np.ndarray
    reward: np.ndarray
    terminated: np.ndarray
    n_entries: np.ndarray
    cum_initial: np.ndarray

    @classmethod
    def from_env(cls, base: Any) -> "ToyTextTable":
        table, n_actions = base.P, int(base.action_space.n)
        n_states = len(table)
        width = max(len(table[s][a]) for s in range(n_states) for a in range(n_actions))
        prob = np.zeros((n_states, n_actions, width))
        nxt = np.zeros((n_states, n_actions, width), dtype=np.int64)
        reward = np.zeros((n_states, n_actions, width))
        term = np.zeros((n_states, n_actions, width), dtype=bool)
        count = np.zeros((n_states, n_actions), dtype=np.int64)
        for s in range(n_states):
            for a in range(n_actions):
                entries = table[s][a]
                count[s, a] = len(entries)
                for j, (p, s_next, r, t) in enumerate(entries):
                    prob[s, a, j], nxt[s, a, j], reward[s, a, j], term[s, a, j] = p, s_next, r, t
        cum = np.cumsum(prob, axis=-1)
        return cls(cum, nxt, reward, term, count, np.cumsum(np.asarray(base.initial_state_distrib, dtype=float)))


def categorical_rows(cum: np.ndarray, u: np.ndarray, n_entries: np.ndarray | int) -> np.ndarray:
    """Gymnasium's ``categorical_sample`` for n rows: ``argmax(cum[r] > u[r])`` over the
    row's ``n_entries`` first entries (0 when none exceeds u)."""
    idx = (cum <= u[:, None]).sum(axis=1)
    return np.where(idx >= n_entries, 0, idx)


def toytext_trials(table: ToyTextTable, horizon: int, sampler: ActionSampler, u_policy: np.ndarray, u_env: np.ndarray) -> Rollouts:
    """n trials of a toy-text world (FrozenLake, CliffWalking, Taxi): ``reset`` draws
    s_0 from the start distribution, each ``step`` one entry of ``P[s][a]`` (one
    uniform each, ``u_env`` ``[n, 1 + T]``); a trial ends at a terminating entry or
    after ``horizon`` steps (the ``TimeLimit``)."""
    n, T = u_policy.shape[0], horizon
    s = categorical_rows(np.broadcast_to(table.cum_initial, (n, len(table.cum_initial))), u_env[:, 0], len(table.cum_initial))
    obs, acts, rew = np.zeros((T, n), dtype=np.int64), np.zeros((T, n), dtype=np.int64), np.zeros((T, n, 1))
    lengths = np.full(n, T, dtype=np.int64)
    alive = np.ones(n, dtype=bool)
    state = sampler.start(u_policy[:, : sampler.n_initial])
    for t in range(T):
        lo = sampler.n_initial + t * sampler.n_step
        a, state = sampler.act(s, state, u_policy[:, lo : lo + sampler.n_step])
        j = categorical_rows(table.cum[s, a], u_env[:, 1 + t], table.n_entries[s, a])
        obs[t], acts[t] = s, a
        rew[t, :, 0] = np.where(alive, table.reward[s, a, j], 0.0)
        ended = alive & table.terminated[s, a, j]
        lengths[ended] = t + 1
        alive &= ~ended
        s = np.where(alive, table.next[s, a, j], s)
        if not alive.any():
            break
    return Rollouts(obs.T, acts.T, rew.transpose(1, 0, 2), lengths)


def _env_uniforms(seeds: list[int] | None, n: int, k: int, rng: np.random.Generator) -> np.ndarray | None:
    """``[n, k]`` uniforms: row i from a generator seeded with ``seeds[i]`` (what
    ``env.reset(seed=seeds[i])`` gives the world; in a seeded run, :func:`world_seed` values),
    or from ``rng`` when unseeded."""
    if k == 0:
        return None
    if seeds is None:
        return rng.random((n, k))
    out = np.empty((n, k))
    for i, s in enumerate(seeds):
        out[i] = np.random.default_rng(s).random(k)
    return out


@dataclass(frozen=True)
class VectorRollout:
    """A world and a policy whose trials can be simulated all at once, exactly as
    :func:`iter_trials` runs them one by one. Made by :func:`vector_rollout`."""

    kind: str  # "finite", "robot", "toytext" or "market"
    sampler: ActionSampler
    horizon: int
    env_draws: int  # uniforms per trial from the world's generator (0: none matters)
    n_actions: int
    n_observations: int | None
    sources: tuple[str, ...]
    world: Any  # the FiniteModel, the robot's count_arrival, the ToyTextTable, or the market's (noise, spread, observation)

    @property
    def method(self) -> str:
        return f"vectorized-{self.kind}"

    @property
    def same_as_env(self) -> bool:
        """Whether trial i is exactly what ``env.step`` gives for the same seeds and policy
        uniforms: every kind but the toy-text worlds, whose trials end early and draw
        otherwise (the same distribution, other trials)."""
        return self.kind != "toytext"

    def trials(self, n: int, u_policy: np.ndarray, seeds: list[int] | None, rng: np.random.Generator) -> TrialBatch:
        """n trials from the policy's uniforms ``u_policy`` ``[n, n_initial + T·n_step]``;
        trial i's world is seeded with ``seeds[i]`` (or draws from ``rng``)."""
        u_env = _env_uniforms(seeds, n, self.env_draws, rng)
        if self.kind == "finite":
            r = finite_rollout(self.world, self.horizon, self.sampler, u_policy, u_env)
        elif self.kind == "robot":
            r = robot_trials(self.horizon, self.world, self.sampler, u_policy, u_env)
        elif self.kind == "market":
            r = market_trials(self.world, self.horizon, self.sampler, u_policy, u_env)
        else:
            r = toytext_trials(self.world, self.horizon, self.sampler, u_policy, u_env)
        return r.to_batch(self.n_actions, self.n_observations, self.sources)

    @property
    def uniforms_per_trial(self) -> int:
        return self.sampler.n_initial + self.horizon * self.sampler.n_step

    @property
    def trials_per_file(self) -> int:
        n = (STEPS_PER_FILE // self.horizon) // TRIAL_GROUP * TRIAL_GROUP
        return int(min(max(n, TRIAL_GROUP), MAX_TRIALS_PER_FILE))


_TOYTEXT_CLASSES = ("FrozenLakeEnv", "CliffWalkingEnv", "TaxiEnv")


def _transparent_limit(env: Any) -> tuple[bool, int | None]:
    """``(only transparent wrappers, smallest TimeLimit)`` around the world."""
    from isreplay.worlds.toytext import TRANSPARENT_WRAPPERS, time_limit

    e = env
    while isinstance(e, gymnasium.Wrapper):
        if not isinstance(e, TRANSPARENT_WRAPPERS):
            return False, None
        e = e.env
    return True, time_limit(env)


def vector_rollout(env: Any, policy: Policy) -> VectorRollout | None:
    """The vectorised simulator of ``policy`` in ``env``, or None where trials must run
    one by one through ``env.step``.

    Worlds: a :class:`~isreplay.worlds.FiniteWorldEnv` (every finite world of
    isreplay), the robot collision world, the market worlds (with no time limit shorter
    than their day), and Gymnasium's FrozenLake, CliffWalking and
    Taxi (not fickle) through their table ``P``, each unwrapped or behind the
    wrappers of :data:`~isreplay.worlds.toytext.TRANSPARENT_WRAPPERS` only (a
    ``TimeLimit`` shortens the trials as it does in the environment). Policies: those
    of :func:`action_sampler`. Each reproduces the environment's own ``reset``/``step``
    draws, so the trials are those of :func:`iter_trials` for the same seed.
    """
    from isreplay.worlds import reward_sources
    from isreplay.worlds.market import MarketEnv, MarketSpreadEnv
    from isreplay.worlds.model import FiniteWorldEnv
    from isreplay.worlds.robot import RobotCollisionEnv

    transparent, limit = _transparent_limit(env)
    if not transparent:
        return None
    sampler = action_sampler(policy)
    if sampler is None:
        return None
    base, kind = env.unwrapped, type(env.unwrapped)
    n_actions = int(getattr(base.action_space, "n", 0))
    sources = tuple(reward_sources(env))
    if isinstance(base, FiniteWorldEnv) and all(
        getattr(kind, m) is getattr(FiniteWorldEnv, m) for m in ("reset", "step", "_observe", "_draw")
    ):
        model = base.model()
        horizon = model.horizon if limit is None else min(limit, model.horizon)
        return VectorRollout("finite", sampler, horizon, finite_env_draws(model, horizon), n_actions,
                             model.n_observations, sources, model)
    if kind is RobotCollisionEnv:
        horizon = base.horizon if limit is None else min(limit, base.horizon)
        return VectorRollout("robot", sampler, horizon, horizon, n_actions, None, sources, bool(base.count_arrival))
    if kind in (MarketEnv, MarketSpreadEnv) and (limit is None or limit >= base.horizon):
        # (a shorter limit would end the day before its profit is paid: those run one by one)
        world = (base.noise, kind is MarketSpreadEnv, base.observation)
        return VectorRollout("market", sampler, base.horizon, base.horizon, n_actions,
                             int(base.observation_space.n), sources, world)
    if (
        kind.__name__ in _TOYTEXT_CLASSES and kind.__module__.startswith("gymnasium.envs.toy_text")
        and limit is not None and not getattr(base, "fickle_passenger", False) and len(sources) == 1
    ):
        table = ToyTextTable.from_env(base)
        return VectorRollout("toytext", sampler, limit, 1 + limit, n_actions, int(base.observation_space.n),
                             sources, table)
    return None


def iter_trial_batches(
    rollout: VectorRollout,
    n_trials: int,
    seed: int | None = None,
    progress: Callable[[int], None] | None = None,
) -> Iterator[tuple[TrialBatch, list[int] | None]]:
    """The trials of a run of ``simulate_to_store`` in blocks of
    :attr:`VectorRollout.trials_per_file`, as ``(batch, seeds)``.

    Trial k of the run (k from 0) is the trial :func:`iter_trials` gives: its world is
    seeded with ``world_seed(seed + k)`` (the seeds yielded), and the policy draws from a generator seeded with
    ``seed + g`` for the first trial g of its group of :data:`TRIAL_GROUP` trials,
    trial after trial. Unseeded, all draws come from one fresh generator.
    """
    rng = np.random.default_rng()  # draws only when unseeded
    d = rollout.uniforms_per_trial
    block = rollout.trials_per_file
    for start in range(0, n_trials, block):
        n = min(block, n_trials - start)
        if seed is None:
            u_policy, seeds = rng.random((n, d)), None
        else:
            u_policy = np.concatenate([
                np.random.default_rng(seed + g).random((min(TRIAL_GROUP, start + n - g), d))
                for g in range(start, start + n, TRIAL_GROUP)
            ])
            seeds = [world_seed(s) for s in range(seed + start, seed + start + n)]
        yield rollout.trials(n, u_policy, seeds, rng), seeds
        if progress is not None:
            progress(start + n)
