"""Exact expected returns in the robot collision world, by enumerating its lattice.

Every move of the robot (shared/worlds.md) is a unit step along an axis or a diagonal,
so from S = (0.5, 0) every reachable position is

    x = (a + b √2) / 2,   y = (c + d √2) / 2,   a, b, c, d integers

(a diagonal component ±h = ±√½ is b ± 1, an axis component ±1 is a ± 2, and the wall
puts x back to 0, i.e. a = b = 0). A trial is then a Markov chain on the finite set
of integer keys (a, b, c, d): the distribution over the keys of the robots not yet
stopped is pushed forward one step at a time, all keys at once (numpy), merging equal
keys with ``np.unique``; a robot that stops leaves the chain and is credited, there
and then, the goal it will collect for the rest of the trial. The policy's action
probabilities are evaluated once per distinct position and step.

The wall test (x' < 0) and the stop test (|p' - E| ≤ 1) are decided exactly, on the
integers: the sign of p + q √2 for integers p, q is the sign of p, q or p² - 2q². This
is the limit the simulator's float tests (``x' < -1e-9``, ``|p' - E| ≤ 1 + 1e-9``)
stand for; no reachable position lies within their tolerance of a threshold
without being on it (tests/worlds/test_robot.py checks that on every reachable key).

    E[goal] = Σ_t P(stopped before step t),   E[collisions] = -Σ_t P(step t hits the wall)

with the robot still moving at step t in the second sum (thesis §4.3.2; the timing of
shared/worlds.md: goal pays +1 for every step that starts within 1 of E).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any, Callable, Sequence

import numpy as np

from isreplay.errors import PolicyError, WorldError
from isreplay.worlds.model import check_horizon
from isreplay.worlds.robot import END, MOVES, RADIUS, START, TURN_PROBS

_SQRT2 = float(np.sqrt(2.0))
_H = float(np.sqrt(0.5))


def _move_keys(moves: np.ndarray) -> np.ndarray:
    """``[3, 3, 4]`` integer key steps (da, db, dc, dd) of :data:`~isreplay.worlds.robot.MOVES`."""
    out = np.zeros(moves.shape[:2] + (4,), dtype=np.int64)
    for idx in np.ndindex(moves.shape[:2]):
        for axis in range(2):
            v = moves[idx + (axis,)]
            if abs(abs(v) - 1.0) < 1e-12:
                out[idx + (2 * axis,)] = 2 * int(np.sign(v))
            elif abs(abs(v) - _H) < 1e-12:
                out[idx + (2 * axis + 1,)] = int(np.sign(v))
            elif abs(v) > 1e-12:
                raise WorldError(f"move component {v} is not 0, ±1 or ±√½")
    return out


#: MOVE_KEYS[action, turn] is the key step of MOVES[action, turn].
MOVE_KEYS = _move_keys(MOVES)
MOVE_KEYS.setflags(write=False)


def surd_sign(p: np.ndarray, q: np.ndarray) -> np.ndarray:
    """The sign (-1, 0, 1) of p + q √2 for integer arrays p, q, exactly.

    Where p and q have opposite signs, p + q √2 has the sign of p times that of
    p² - 2 q² (√2 is irrational, so p² = 2 q² only at p = q = 0).
    """
    p, q = np.asarray(p, dtype=np.int64), np.asarray(q, dtype=np.int64)
    sp, sq = np.sign(p), np.sign(q)
    mixed = sp * sq < 0
    return np.where(mixed, sp * np.sign(p * p - 2 * q * q), np.where(sp != 0, sp, sq))


def half_units(point: Sequence[float], name: str) -> tuple[int, int]:
    """``(2 x, 2 y)`` as integers, or :class:`WorldError` where a coordinate is not a multiple of ½."""
    out = []
    for v in point:
        k = round(2.0 * float(v))
        if abs(2.0 * float(v) - k) > 1e-12:
            raise WorldError(f"exact robot evaluation needs {name} on the half-integer grid, got {tuple(point)}")
        out.append(int(k))
    return out[0], out[1]


def key_positions(keys: np.ndarray) -> np.ndarray:
    """``[n, 2]`` float positions (x, y) of ``[n, 4]`` keys (a, b, c, d): x = (a + b√2)/2, y = (c + d√2)/2."""
    k = keys.astype(float)
    return np.stack([(k[:, 0] + k[:, 1] * _SQRT2) / 2.0, (k[:, 2] + k[:, 3] * _SQRT2) / 2.0], axis=1)


def wall_hit(keys: np.ndarray) -> np.ndarray:
    """``[n]`` True where the key's x is below 0 (the move would cross the wall), exactly."""
    return surd_sign(keys[:, 0], keys[:, 1]) < 0


def within(keys: np.ndarray, end: tuple[int, int], four_r2: int) -> np.ndarray:
    """``[n]`` True where |position - E| ≤ r, exactly; ``end`` in half units, ``four_r2`` = 4 r².

    With α = a - 2eₓ, γ = c - 2e_y: 4 |p - E|² = α² + 2b² + γ² + 2d² + 2√2 (αb + γd).
    """
    al = keys[:, 0] - end[0]
    ga = keys[:, 2] - end[1]
    b, d = keys[:, 1], keys[:, 3]
    p = al * al + 2 * b * b + ga * ga + 2 * d * d - four_r2
    q = 2 * (al * b + ga * d)
    return surd_sign(p, q) <= 0


def _merge(keys: np.ndarray, weights: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Equal keys merged (their weights summed): one mixed-radix int64 code per key, ``np.unique``."""
    if len(keys) == 0:
        return keys, weights
    lo = keys.min(axis=0)
    span = keys.max(axis=0) - lo + 1
    code = np.zeros(len(keys), dtype=np.int64)
    for j in range(4):
        code = code * span[j] + (keys[:, j] - lo[j])
    _, first, inverse = np.unique(code, return_index=True, return_inverse=True)
    return keys[first], np.bincount(inverse.ravel(), weights=weights, minlength=len(first))


@dataclass(frozen=True)
class RobotExact:
    """Exact expected returns, and the size of the chain that gave them.

    ``returns``: ``[2]`` expected (goal, collisions) per source (collisions ≤ 0);
    ``states``: the number of distinct positions of still-moving robots before each
    step (summed over the components of a mixture).
    """

    returns: np.ndarray
    states: tuple[int, ...]

    @property
    def max_states(self) -> int:
        return max(self.states, default=0)


ActionProbs = Callable[[int, np.ndarray], np.ndarray]


def robot_exact_chain(
    action_probs: ActionProbs,
    horizon: int = 20,
    *,
    start: tuple[float, float] = START,
    end: tuple[float, float] = END,
    radius: float = RADIUS,
    count_arrival: bool = False,
    record: list | None = None,
) -> RobotExact:
    """Push the distribution over lattice keys forward ``horizon`` steps.

    ``action_probs(t, positions [n, 2])`` returns the ``[n, 3]`` action probabilities
    of step t (0-based) at each distinct position of a still-moving robot. With a list
    ``record``, the ``[n, 4]`` keys before each step are appended to it.
    """
    horizon = check_horizon(horizon)
    four_r2 = 4.0 * float(radius) ** 2
    if abs(four_r2 - round(four_r2)) > 1e-12:
        raise WorldError(f"exact robot evaluation needs 4 r² to be an integer, got radius {radius}")
    four_r2 = int(round(four_r2))
    s, e = half_units(start, "the start"), half_units(end, "the end")
    keys = np.array([[s[0], 0, s[1], 0]], dtype=np.int64)
    prob = np.ones(1)
    goal = collisions = 0.0
    if within(keys, e, four_r2)[0]:  # starts inside: every step pays goal
        return RobotExact(np.array([float(horizon), 0.0]), ())
    turn = np.asarray(TURN_PROBS, dtype=float)
    states = []
    for t in range(horizon):
        if len(keys) == 0:
            break
        states.append(len(keys))
        if record is not None:
            record.append(keys.copy())
        pa = np.asarray(action_probs(t, key_positions(keys)), dtype=float)
        if pa.shape != (len(keys), 3) or not np.all(np.isfinite(pa)) or np.any(pa < 0) \
                or np.any(np.abs(pa.sum(axis=1) - 1.0) > 1e-6):
            raise PolicyError(f"action probabilities must be [n, 3] rows summing to 1, got shape {list(pa.shape)}")
        new = (keys[:, None, None, :] + MOVE_KEYS[None]).reshape(-1, 4)  # [n * 3 actions * 3 turns, 4]
        w = (prob[:, None, None] * pa[:, :, None] * turn[None, None, :]).ravel()
        live = w > 0
        new, w = new[live], w[live]
        hit = wall_hit(new)
        collisions -= float(w[hit].sum())
        new[hit, :2] = 0  # ends at x = 0, keeps its y component
        inside = within(new, e, four_r2)
        arrived = float(w[inside].sum())
        goal += arrived * (horizon - (t + 1) + (1 if count_arrival else 0))
        keys, prob = _merge(new[~inside], w[~inside])
    return RobotExact(np.array([goal, collisions]), tuple(states))


def _policy_probs(policy: Any) -> ActionProbs:
    probabilities = getattr(policy, "probabilities", None)
    if not getattr(policy, "reactive", False) or not callable(probabilities):
        raise PolicyError(
            "exact robot evaluation needs a reactive policy with probabilities(observations) (e.g. boltzmann on "
            f"the robot features), a mixture of such policies, or actions_by_step; got {type(policy).__name__}"
        )
    return lambda t, positions: probabilities(positions)


def robot_exact(
    policy: Any = None,
    horizon: int = 20,
    *,
    actions_by_step: Sequence[int] | None = None,
    count_arrival: bool = False,
    **geometry: Any,
) -> RobotExact:
    """Exact expected (goal, collisions) of a policy, or of a fixed action per step.

    ``policy``: a reactive policy with ``probabilities(observations [n, 2]) -> [n, 3]``
    (a Boltzmann policy over the ``robot`` features), or a mixture of such policies
    (component k drawn once per trial with probability α_k, so its value is
    Σ_k α_k V(π_k), thesis §4.2.1). ``actions_by_step``: instead of a policy, the
    action of every step t = 0..T-1 (an open-loop plan). ``geometry``: ``start``,
    ``end``, ``radius`` of :func:`robot_exact_chain`.
    """
    if (policy is None) == (actions_by_step is None):
        raise PolicyError("give exactly one of a policy and actions_by_step")
    if actions_by_step is not None:
        plan = np.asarray(actions_by_step)
        if plan.shape != (check_horizon(horizon),) or not np.issubdtype(plan.dtype, np.integer) \
                or plan.min() < 0 or plan.max() > 2:
            raise PolicyError(f"actions_by_step must be {horizon} actions in 0..2, got {plan.tolist()}")
        eye = np.eye(3)
        return robot_exact_chain(lambda t, positions: np.tile(eye[plan[t]], (len(positions), 1)), horizon,
                                 count_arrival=count_arrival, **geometry)
    if getattr(policy, "kind", None) == "mixture":
        parts = [robot_exact(c, horizon, count_arrival=count_arrival, **geometry) for c in policy.components]
        alpha = np.asarray(policy.weights, dtype=float)
        n = max(len(p.states) for p in parts)
        states = tuple(sum(p.states[t] for p in parts if t < len(p.states)) for t in range(n))
        return RobotExact(sum(a * p.returns for a, p in zip(alpha, parts)), states)
    return robot_exact_chain(_policy_probs(policy), horizon, count_arrival=count_arrival, **geometry)


def robot_exact_returns(policy: Any = None, horizon: int = 20, **kwargs: Any) -> np.ndarray:
    """``[2]`` exact expected returns (goal, collisions) per source; see :func:`robot_exact`."""
    return robot_exact(policy, horizon, **kwargs).returns


__all__ = ["RobotExact", "robot_exact", "robot_exact_chain", "robot_exact_returns", "surd_sign", "MOVE_KEYS"]
