"""Finite POMDP models and the Gymnasium environment built from one (thesis §1.2.1).

A :class:`FiniteModel` holds the arrays of a finite, episodic POMDP with vector
rewards; :class:`FiniteWorldEnv` runs it as a :class:`gymnasium.Env`. Exact evaluation
(:mod:`isreplay.exact`) reads the same arrays, so the simulated world and the exact
value can never disagree about the dynamics.

Timing convention (``shared/worlds.md``): at step t the agent sees x_t ~ O[s_t], picks
a_t, the world moves to s_{t+1} ~ P[s_t, a_t], and the reward of that transition is
r_t = R[s_t, a_t, s_{t+1}]. A trial has exactly T actions.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any, ClassVar, Sequence

import gymnasium
import numpy as np
from gymnasium import spaces

from isreplay.errors import WorldError


def _distribution_array(name: str, value: Any, ndim: int, shape_desc: str) -> np.ndarray:
    """Validate an array whose last axis holds probability distributions (a read-only copy)."""
    try:
        a = np.array(value, dtype=np.float64)
    except (TypeError, ValueError):
        raise WorldError(f"{name} must be a numeric array {shape_desc}") from None
    if a.ndim != ndim or 0 in a.shape:
        raise WorldError(f"{name} must be a non-empty array {shape_desc}, got shape {list(a.shape)}")
    if not np.all(np.isfinite(a)):
        raise WorldError(f"{name} contains a non-finite value")
    if np.any(a < 0):
        idx = tuple(int(i) for i in np.argwhere(a < 0)[0])
        raise WorldError(f"{name}{list(idx)} is negative ({a[idx]:g})")
    sums = a.sum(axis=-1, keepdims=True)
    bad = np.argwhere(np.abs(sums - 1.0) > 1e-6)
    if len(bad):
        idx = tuple(int(i) for i in bad[0][:-1])
        where = f"{name}{list(idx)}" if idx else name
        raise WorldError(f"{where} sums to {float(sums[idx][0]):.6g}, not 1")
    a /= sums
    a.setflags(write=False)
    return a


@dataclass(frozen=True, eq=False)
class FiniteModel:
    """A finite episodic POMDP with named vector rewards.

    Attributes:
        initial: ``[S]``, the distribution of the start state s_0.
        transitions: ``[S, A, S']``, P(s' | s, a).
        observations: ``[S, X]``, P(x | s) (deterministic in every world of the thesis).
        rewards: ``[S, A, S', K]``, the reward of the transition s -a-> s' for each of the
            K sources.
        horizon: T, the number of actions in a trial.
        sources: the K source names.
        state_names: optional names of the S states (for ``info`` and rendering).

    Arrays are copied to read-only float64 on construction; the shapes and every
    distribution are checked, and :class:`~isreplay.errors.WorldError` names the
    first problem.
    """

    initial: np.ndarray
    transitions: np.ndarray
    observations: np.ndarray
    rewards: np.ndarray
    horizon: int
    sources: tuple[str, ...]
    state_names: tuple[str, ...] | None = None

    def __post_init__(self) -> None:
        initial = _distribution_array("initial", self.initial, 1, "[state]")
        n_states = initial.shape[0]
        transitions = _distribution_array("transitions", self.transitions, 3, "[state][action][next state]")
        if transitions.shape[0] != n_states or transitions.shape[2] != n_states:
            raise WorldError(
                f"transitions must have shape [{n_states}, A, {n_states}] to match initial, "
                f"got {list(transitions.shape)}"
            )
        observations = _distribution_array("observations", self.observations, 2, "[state][observation]")
        if observations.shape[0] != n_states:
            raise WorldError(f"observations must have {n_states} rows (one per state), got {observations.shape[0]}")
        try:
            rewards = np.array(self.rewards, dtype=np.float64)
        except (TypeError, ValueError):
            raise WorldError("rewards must be a numeric array [state][action][next state][source]") from None
        n_actions = transitions.shape[1]
        if rewards.ndim != 4 or rewards.shape[:3] != transitions.shape or rewards.shape[3] == 0:
            raise WorldError(
                f"rewards must have shape [{n_states}, {n_actions}, {n_states}, K] with K >= 1, "
                f"got {list(rewards.shape)}"
            )
        if not np.all(np.isfinite(rewards)):
            raise WorldError("rewards contains a non-finite value")
        rewards.setflags(write=False)
        horizon = check_horizon(self.horizon)
        sources = tuple(self.sources) if not isinstance(self.sources, str) else (self.sources,)
        if len(sources) != rewards.shape[3]:
            raise WorldError(f"{len(sources)} source names {list(sources)} for {rewards.shape[3]} reward sources")
        if not all(isinstance(s, str) and s for s in sources) or len(set(sources)) != len(sources):
            raise WorldError(f"source names must be distinct non-empty strings, got {list(sources)}")
        names = self.state_names
        if names is not None:
            names = tuple(str(n) for n in names)
            if len(names) != n_states:
                raise WorldError(f"{len(names)} state names for {n_states} states")
        for field, value in [
            ("initial", initial),
            ("transitions", transitions),
            ("observations", observations),
            ("rewards", rewards),
            ("horizon", horizon),
            ("sources", sources),
            ("state_names", names),
        ]:
            object.__setattr__(self, field, value)

    @property
    def n_states(self) -> int:
        return self.transitions.shape[0]

    @property
    def n_actions(self) -> int:
        return self.transitions.shape[1]

    @property
    def n_observations(self) -> int:
        return self.observations.shape[1]

    @property
    def n_sources(self) -> int:
        return self.rewards.shape[3]

    def expected_rewards(self) -> np.ndarray:
        """``[S, A, K]``: E[r | s, a] = Σ_s' P(s' | s, a) R[s, a, s']."""
        return np.einsum("sat,satk->sak", self.transitions, self.rewards)


def deterministic_model(
    next_state: np.ndarray,
    observation: Sequence[int],
    rewards: np.ndarray,
    *,
    start: int,
    horizon: int,
    n_observations: int,
    sources: Sequence[str],
    state_names: Sequence[str] | None = None,
) -> FiniteModel:
    """A :class:`FiniteModel` with deterministic moves and observations.

    ``next_state[s, a]`` is the successor state, ``observation[s]`` the observation of
    state s and ``rewards[s, a, k]`` the reward of taking a in s (placed on the one
    possible transition).
    """
    next_state = np.asarray(next_state, dtype=np.int64)
    n_states, n_actions = next_state.shape
    s_idx, a_idx = np.meshgrid(np.arange(n_states), np.arange(n_actions), indexing="ij")
    transitions = np.zeros((n_states, n_actions, n_states))
    transitions[s_idx, a_idx, next_state] = 1.0
    rewards = np.asarray(rewards, dtype=np.float64)
    full_rewards = np.zeros((n_states, n_actions, n_states, rewards.shape[-1]))
    full_rewards[s_idx, a_idx, next_state] = rewards
    obs = np.zeros((n_states, n_observations))
    obs[np.arange(n_states), np.asarray(observation, dtype=np.int64)] = 1.0
    initial = np.zeros(n_states)
    initial[start] = 1.0
    return FiniteModel(initial, transitions, obs, full_rewards, horizon, tuple(sources), state_names)


def _sure_outcome(probs: np.ndarray) -> np.ndarray:
    """The certain outcome of each distribution on the last axis, or -1 where it is random."""
    certain = probs.max(axis=-1) == 1.0
    return np.where(certain, probs.argmax(axis=-1), -1)


def check_horizon(horizon: Any) -> int:
    """Validate a world's ``horizon`` keyword argument."""
    if isinstance(horizon, bool) or not isinstance(horizon, (int, np.integer)) or horizon < 1:
        raise WorldError(f"Expect `horizon` to be a positive integer, actually: {horizon!r}")
    return int(horizon)


def check_action(space: spaces.Space, n: int, action: Any) -> None:
    """Gymnasium's ``InvalidAction`` unless ``action`` is in ``space`` (``Discrete(n)``;
    plain integers are checked against ``n`` without the space's slower test)."""
    fast = isinstance(action, (int, np.integer)) and not isinstance(action, bool)
    if not (0 <= action < n if fast else space.contains(action)):
        raise gymnasium.error.InvalidAction(f"Expect an action in {space}, actually: {action!r}")


def check_step(env: gymnasium.Env, started: bool, t: int, horizon: int, n_actions: int, action: Any) -> None:
    """The checks every isreplay world makes before a step: ``reset()`` came first, the
    episode has not run its ``horizon`` steps, and ``action`` is valid (:func:`check_action`)."""
    if not started:
        raise gymnasium.error.ResetNeeded("Cannot call `step()` before `reset()`")
    if t >= horizon:
        raise gymnasium.error.ResetNeeded(f"The episode ended after {horizon} steps; call `reset()` before `step()`")
    check_action(env.action_space, n_actions, action)


class FiniteWorldEnv(gymnasium.Env):
    """A Gymnasium environment that runs a :class:`FiniteModel`.

    ## Description
    A finite, episodic POMDP with vector rewards (thesis §1.2.1). Subclasses build
    their model in ``__init__`` and pass it here; any ``FiniteModel`` can also be run
    directly with ``FiniteWorldEnv(model)``.

    ## Action Space
    ``Discrete(A)``.

    ## Observation Space
    ``Discrete(X)``; the observation of state s is drawn from ``observations[s]``.

    ## Reward
    A float64 array of shape ``(K,)``, one entry per source named in
    :attr:`reward_sources` (MO-Gymnasium convention; :attr:`reward_space` bounds it).
    The reward of step t is ``rewards[s_t, a_t, s_{t+1}]``.

    ## Starting State
    Drawn from ``initial``.

    ## Episode End
    Never terminates; truncates after exactly ``horizon`` actions.

    ## Information
    ``info["state"]`` is the hidden state index, ``info["t"]`` the number of actions
    taken so far.

    ## References
    Shelton (2001), §1.2.1 (POMDP model); ``shared/worlds.md`` (timing convention).
    """

    metadata: ClassVar[dict[str, Any]] = {"render_modes": ["ansi"], "render_fps": 4}
    #: The name of the default Boltzmann feature map of this world (None: tabular only).
    default_features: ClassVar[str | None] = None

    def __init__(self, model: FiniteModel, render_mode: str | None = None):
        if not isinstance(model, FiniteModel):
            raise WorldError(f"FiniteWorldEnv needs a FiniteModel, got {type(model).__name__}")
        if render_mode is not None and render_mode not in self.metadata["render_modes"]:
            raise WorldError(f"render_mode must be one of {self.metadata['render_modes']} or None, got {render_mode!r}")
        self._model = model
        self.render_mode = render_mode
        self.observation_space = spaces.Discrete(model.n_observations)
        self.action_space = spaces.Discrete(model.n_actions)
        flat = model.rewards.reshape(-1, model.n_sources)
        self.reward_space = spaces.Box(low=flat.min(axis=0), high=flat.max(axis=0), dtype=np.float64)
        self.reward_sources: tuple[str, ...] = model.sources
        # inverse-CDF sampling from self.np_random; deterministic rows skip the draw
        self._cum_initial = np.cumsum(model.initial)
        self._cum_transitions = np.cumsum(model.transitions, axis=-1)
        self._cum_observations = np.cumsum(model.observations, axis=-1)
        self._sure_next = _sure_outcome(model.transitions).tolist()
        self._sure_obs = _sure_outcome(model.observations).tolist()
        self._state: int | None = None
        self._t = 0

    # ------------------------------------------------------------------ model
    def model(self) -> FiniteModel:
        """The finite model this environment runs (for exact evaluation)."""
        return self._model

    @property
    def horizon(self) -> int:
        return self._model.horizon

    # ------------------------------------------------------------------ dynamics
    def _draw(self, cum: np.ndarray) -> int:
        i = int(np.searchsorted(cum, self.np_random.random(), side="right"))
        return min(i, cum.shape[0] - 1)

    def _observe(self) -> int:
        x = self._sure_obs[self._state]
        return x if x >= 0 else self._draw(self._cum_observations[self._state])

    def _info(self) -> dict[str, Any]:
        return {"state": self._state, "t": self._t}

    def reset(self, *, seed: int | None = None, options: dict[str, Any] | None = None):
        super().reset(seed=seed)
        self._state = self._draw(self._cum_initial)
        self._t = 0
        return self._observe(), self._info()

    def step(self, action):
        check_step(self, self._state is not None, self._t, self._model.horizon, self._model.n_actions, action)
        s, a = self._state, int(action)
        s_next = self._sure_next[s][a]
        if s_next < 0:
            s_next = self._draw(self._cum_transitions[s, a])
        reward = self._model.rewards[s, a, s_next].copy()
        self._state = s_next
        self._t += 1
        truncated = self._t >= self._model.horizon
        return self._observe(), reward, False, bool(truncated), self._info()

    def render(self) -> str | None:
        if self.render_mode != "ansi":
            return None
        s = self._state
        name = "?" if s is None else (self._model.state_names[s] if self._model.state_names else str(s))
        return f"t={self._t}/{self._model.horizon} state={name}\n"
