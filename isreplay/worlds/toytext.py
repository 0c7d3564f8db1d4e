"""Finite models of Gymnasium's toy-text worlds, read from their transition table ``P``.

FrozenLake, Taxi and CliffWalking publish their dynamics as ``env.unwrapped.P``:
``P[s][a]`` is a list of ``(probability, next state, reward, terminated)``, and
``env.unwrapped.initial_state_distrib`` is the start distribution. The observation is
the state itself. :func:`model_from_table` turns that table into a
:class:`~isreplay.worlds.model.FiniteModel`, so exact evaluation (:mod:`isreplay.exact`)
works on these worlds with their time limit as the horizon.

Episode end. A transition flagged ``terminated`` ends the trial, so in a store such a
trial has fewer than T steps. The model sends every such transition to one extra
absorbing state ⊥ (index S) that pays nothing, so the T-step sum of exact evaluation
counts exactly the rewards that the environment pays before it stops:

    P'(s' | s, a) = Σ_{(p, s', r, False) ∈ P[s][a]} p,    P'(⊥ | s, a) = Σ_{(p, ·, r, True)} p,
    R'(s, a, s') = Σ p r / Σ p over the same entries,      P'(⊥ | ⊥, a) = 1, R'(⊥, a, ⊥) = 0.

(⊥ is observed as observation 0; nothing is paid there, so the value never depends on
what a policy does in ⊥.) Truncation by the ``TimeLimit`` wrapper is the horizon T; a
world without a time limit has no finite horizon, and one must be given
(``max_episode_steps``).
"""

from __future__ import annotations

from typing import Any

import gymnasium
import numpy as np
from gymnasium import spaces

from isreplay.errors import WorldError
from isreplay.worlds.model import FiniteModel

#: Wrappers that change neither observations, actions nor rewards: the table of the
#: unwrapped world still describes the wrapped one.
TRANSPARENT_WRAPPERS: tuple[type, ...] = (
    gymnasium.wrappers.TimeLimit,
    gymnasium.wrappers.OrderEnforcing,
    gymnasium.wrappers.PassiveEnvChecker,
)


def has_table(env: gymnasium.Env) -> bool:
    """Whether the unwrapped world publishes a transition table ``P``."""
    return getattr(env.unwrapped, "P", None) is not None


def time_limit(env: gymnasium.Env) -> int | None:
    """The smallest ``max_episode_steps`` of the ``TimeLimit`` wrappers around ``env``, or None."""
    limits = []
    e = env
    while isinstance(e, gymnasium.Wrapper):
        if isinstance(e, gymnasium.wrappers.TimeLimit):
            limits.append(int(e._max_episode_steps))
        e = e.env
    return min(limits) if limits else None


def model_from_table(
    table: Any,
    initial: Any,
    horizon: int,
    n_actions: int,
    sources: tuple[str, ...] = ("reward",),
    where: str = "world",
) -> FiniteModel:
    """The :class:`FiniteModel` of a toy-text table ``P`` (see the module docstring).

    Args:
        table: ``P[s][a]`` = list of ``(probability, next state, reward, terminated)``
            for states ``0..S-1`` (a dict or a list) and actions ``0..A-1``.
        initial: the start distribution over the S states.
        horizon: T, the time limit.
        n_actions: A.
        sources: the name of the one reward source.
        where: the world, for error messages.

    Returns a model with S + 1 states (⊥ last), A actions, S observations and one source.
    """
    n_states = len(table)
    bottom = n_states
    transitions = np.zeros((n_states + 1, n_actions, n_states + 1))
    paid = np.zeros((n_states + 1, n_actions, n_states + 1))
    for s in range(n_states):
        try:
            row = table[s]
        except (KeyError, IndexError):
            raise WorldError(f"{where}: P has no entry for state {s} of {n_states}") from None
        if len(row) != n_actions:
            raise WorldError(f"{where}: P[{s}] has {len(row)} actions, the action space has {n_actions}")
        for a in range(n_actions):
            try:
                outcomes = row[a]
            except (KeyError, IndexError):
                raise WorldError(f"{where}: P[{s}] has no entry for action {a}") from None
            for entry in outcomes:
                try:
                    p, s_next, r, terminated = entry
                    p, s_next, r = float(p), int(s_next), float(r)
                except (TypeError, ValueError):
                    raise WorldError(
                        f"{where}: P[{s}][{a}] holds {entry!r}, not (probability, next state, reward, terminated)"
                    ) from None
                if not 0 <= s_next < n_states:
                    raise WorldError(f"{where}: P[{s}][{a}] leads to state {s_next}, outside 0..{n_states - 1}")
                target = bottom if terminated else s_next
                transitions[s, a, target] += p
                paid[s, a, target] += p * r
    transitions[bottom, :, bottom] = 1.0
    rewards = np.divide(paid, transitions, out=np.zeros_like(paid), where=transitions > 0)
    observations = np.zeros((n_states + 1, n_states))
    observations[np.arange(n_states), np.arange(n_states)] = 1.0
    observations[bottom, 0] = 1.0
    start = np.zeros(n_states + 1)
    try:
        start[:n_states] = np.asarray(initial, dtype=float).reshape(n_states)
    except (TypeError, ValueError):
        raise WorldError(f"{where}: its initial state distribution is not a vector of {n_states} probabilities") from None
    names = tuple(str(s) for s in range(n_states)) + ("end",)
    try:
        return FiniteModel(start, transitions, observations, rewards[..., None], horizon, sources, names)
    except WorldError as e:
        raise WorldError(f"{where}: its table P is not a model: {e}") from None


def toytext_model(env: gymnasium.Env, sources: tuple[str, ...] = ("reward",)) -> FiniteModel:
    """The :class:`FiniteModel` of a world whose unwrapped env has a table ``P``.

    The world needs ``Discrete`` observation and action spaces starting at 0, with the
    observation equal to the state, a start distribution ``initial_state_distrib``
    (or ``isd``), a ``TimeLimit`` (its ``max_episode_steps`` is the horizon) and no
    wrapper but those of :data:`TRANSPARENT_WRAPPERS`.

    Raises:
        WorldError: naming what is missing.
    """
    base = env.unwrapped
    where = f"world {env}"
    table = getattr(base, "P", None)
    if table is None:
        raise WorldError(f"world {env} has no finite model (exact evaluation needs a `model()` method or a table `P`)")
    e = env
    while isinstance(e, gymnasium.Wrapper):
        if not isinstance(e, TRANSPARENT_WRAPPERS):
            raise WorldError(
                f"{where}: cannot read its table P through the wrapper {type(e).__name__} "
                f"(exact evaluation reads P only through {', '.join(w.__name__ for w in TRANSPARENT_WRAPPERS)})"
            )
        e = e.env
    obs_space, act_space = base.observation_space, base.action_space
    for name, space in (("observation", obs_space), ("action", act_space)):
        if not isinstance(space, spaces.Discrete) or int(space.start) != 0:
            raise WorldError(f"{where}: a table P needs a Discrete {name} space starting at 0, the world has {space}")
    if len(table) != int(obs_space.n):
        raise WorldError(f"{where}: P has {len(table)} states but the observation space is {obs_space}")
    initial = getattr(base, "initial_state_distrib", None)
    if initial is None:
        initial = getattr(base, "isd", None)
    if initial is None:
        raise WorldError(f"{where}: its table P comes without a start distribution (initial_state_distrib)")
    horizon = time_limit(env)
    if horizon is None:
        raise WorldError(
            f"{where} has no time limit, so exact evaluation has no horizon; give it one with the world "
            "keyword max_episode_steps (e.g. --env-kwargs '{\"max_episode_steps\": 100}')"
        )
    return model_from_table(table, initial, horizon, int(act_space.n), sources, where)


__all__ = ["TRANSPARENT_WRAPPERS", "has_table", "model_from_table", "time_limit", "toytext_model"]
