"""The policy contract shared by every policy class (thesis §2.1, §3.1, §3.2, §4.2.1).

Every policy is an immutable object holding a flat parameter vector θ. It offers:

* ``log_likelihood(batch)``: log A(h, π) for each trial of a :class:`TrialBatch`,
  the agent's factor of the history probability (thesis §2.4.1; the world's factor
  W(h) cancels in every importance ratio);
* ``log_likelihood_grad(batch)``: the same with ∂ log A / ∂θ, shape ``(n, d)``;
* ``constraints()``: the set θ lives in during search (:class:`Constraints`);
* ``initial_state(rng)`` and ``act(state, observation, rng)``: acting, carrying any
  internal state (memory, mixture component) from step to step;
* ``to_spec()`` / ``from_spec()``: a JSON-able dict, ``{"class": ..., ...}``;
* ``controller()``: for policies over discrete observations, the equivalent
  finite-state controller ``(action_probs [X, M, A], memory_probs [X, M, M],
  initial_memory [M])`` used by exact evaluation (a reactive policy is a controller
  with one memory state).
"""

from __future__ import annotations

import abc
from dataclasses import dataclass
from functools import cached_property
from typing import Any, ClassVar, Sequence

import numpy as np

from isreplay.data import TrialBatch
from isreplay.errors import PolicyError

DEFAULT_FLOOR = 1e-3


@dataclass(frozen=True)
class Controller:
    """A finite-state controller in array form (thesis §3.1.2).

    ``action_probs[x, m, a]`` = π_a(x, m, a), ``memory_probs[x, m, m']`` = π_m(x, m, m'),
    ``initial_memory[m]`` = p(m_0 = m). Timing: at step t the agent sees x_t, picks
    a_t ~ π_a(x_t, m_t, ·) and m_{t+1} ~ π_m(x_t, m_t, ·).
    """

    action_probs: np.ndarray
    memory_probs: np.ndarray
    initial_memory: np.ndarray

    @property
    def n_memory(self) -> int:
        return self.initial_memory.shape[0]


@dataclass(frozen=True, eq=False)
class Constraints:
    """The feasible set of a parameter vector, for search.

    ``blocks`` are ``(start, stop)`` ranges of θ that must each be a probability
    distribution with every entry ≥ ``floor``; every coordinate also lies in
    ``[low, high]`` (for simplex coordinates, ``[floor, 1]``; ±inf where free).
    """

    blocks: tuple[tuple[int, int], ...]
    floor: float
    low: np.ndarray
    high: np.ndarray

    @property
    def dim(self) -> int:
        return len(self.low)

    @classmethod
    def simplex(cls, n_blocks: int, block_size: int, floor: float = DEFAULT_FLOOR) -> "Constraints":
        if floor * block_size > 1:
            raise PolicyError(f"floor {floor} is infeasible for distributions over {block_size} values")
        blocks = tuple((i * block_size, (i + 1) * block_size) for i in range(n_blocks))
        d = n_blocks * block_size
        return cls(blocks, floor, np.full(d, floor), np.ones(d))

    @classmethod
    def box(cls, low: np.ndarray, high: np.ndarray) -> "Constraints":
        return cls((), 0.0, np.asarray(low, dtype=float), np.asarray(high, dtype=float))

    @classmethod
    def concat(cls, parts: Sequence["Constraints"]) -> "Constraints":
        blocks, offset = [], 0
        floors = {p.floor for p in parts if p.blocks}
        for p in parts:
            blocks.extend((s + offset, e + offset) for s, e in p.blocks)
            offset += p.dim
        floor = min(floors) if floors else 0.0
        low = np.concatenate([p.low for p in parts]) if parts else np.zeros(0)
        high = np.concatenate([p.high for p in parts]) if parts else np.zeros(0)
        return cls(tuple(blocks), floor, low, high)

    def contains(self, theta: np.ndarray, tol: float = 1e-9) -> bool:
        theta = np.asarray(theta, dtype=float)
        if theta.shape != (self.dim,):
            return False
        if np.any(theta < self.low - tol) or np.any(theta > self.high + tol):
            return False
        return all(abs(theta[s:e].sum() - 1.0) <= 1e-6 for s, e in self.blocks)

    @cached_property
    def _block_groups(self) -> list[np.ndarray]:
        """The simplex blocks grouped by size, each group an index array [blocks, size]."""
        by_size: dict[int, list[np.ndarray]] = {}
        for s, e in self.blocks:
            by_size.setdefault(e - s, []).append(np.arange(s, e))
        return [np.stack(rows) for rows in by_size.values()]

    @cached_property
    def block_index(self) -> np.ndarray:
        """[dim] int: the simplex block of each coordinate, −1 for a coordinate in none."""
        b = np.full(self.dim, -1, dtype=np.int64)
        for j, (s, e) in enumerate(self.blocks):
            b[s:e] = j
        return b

    @cached_property
    def membership(self) -> np.ndarray:
        """[dim, blocks] 0/1 matrix: entry (i, j) is 1 when coordinate i is in simplex block j."""
        m = np.zeros((self.dim, len(self.blocks)))
        for j, (s, e) in enumerate(self.blocks):
            m[s:e, j] = 1.0
        return m

    def project_many(self, thetas: np.ndarray) -> np.ndarray:
        """:meth:`project` of every row of ``thetas`` ``[m, dim]``, all at once (the
        projection works row by row, so each row is exactly its own projection)."""
        t = np.asarray(thetas, dtype=float)
        out = np.clip(t, self.low, self.high)
        for idx in self._block_groups:
            rows = t[:, idx]
            out[:, idx] = project_floored_simplex_rows(rows.reshape(-1, idx.shape[1]), self.floor).reshape(rows.shape)
        return out

    def project(self, theta: np.ndarray) -> np.ndarray:
        """Euclidean projection onto the feasible set (each block: simplex with floor);
        blocks of one size are projected together."""
        return self.project_many(np.asarray(theta, dtype=float)[None, :])[0]


def project_floored_simplex_rows(v: np.ndarray, floor: float) -> np.ndarray:
    """Project every row of ``v`` [m, k] onto {p : Σ p = 1, p ≥ floor} (sort-based
    simplex projection, all rows at once)."""
    m, k = v.shape
    u = v - floor
    srt = -np.sort(-u, axis=1)
    css = np.cumsum(srt, axis=1) - (1.0 - floor * k)
    ok = srt - css / np.arange(1, k + 1) > 0
    rho = k - 1 - np.argmax(ok[:, ::-1], axis=1)  # the last index where ok holds
    tau = css[np.arange(m), rho] / (rho + 1)
    return np.maximum(u - tau[:, None], 0.0) + floor


# ---------------------------------------------------------------------- support
#: Largest boolean block (policies x observations x memory x actions) held at once by
#: :func:`controller_union_support`.
SUPPORT_BLOCK_ELEMENTS = 1 << 22


def reachable_memory(initial: np.ndarray, steps: np.ndarray) -> np.ndarray:
    """``[P, M]`` bool: the memory states each of P controllers can be in.

    ``initial`` ``[P, M]`` marks p(m_0) > 0; ``steps`` ``[P, M, M]`` marks the moves
    m → m' with π_m(x, m, m') > 0 at some observation x the agent may see. The
    closure R = ∪_k initial · stepsᵏ takes at most M − 1 rounds of boolean products.
    """
    reach = np.asarray(initial, dtype=bool).copy()
    step = np.asarray(steps, dtype=np.float64)
    for _ in range(max(reach.shape[1] - 1, 0)):
        nxt = reach | (np.einsum("pm,pmn->pn", reach.astype(np.float64), step) > 0)
        if (nxt == reach).all():
            break
        reach = nxt
    return reach


def controller_union_support(
    action_probs: np.ndarray, memory_probs: np.ndarray, initial_memory: np.ndarray, observations: np.ndarray
) -> np.ndarray:
    """``[N, A]`` bool: can any of P controllers take action a at ``observations[i]``?

    ``action_probs`` ``[P, X, M, A]``, ``memory_probs`` ``[P, X, M, M]``,
    ``initial_memory`` ``[P, M]`` (thesis §3.1.2), ``observations`` ``[N]`` the
    distinct observations the agent may see. A controller can take a at x when
    π_a(x, m, a) > 0 in some memory state m reachable from p(m_0) through moves
    π_m(x', m, m') > 0 at the observations x' given (:func:`reachable_memory`).
    Policies are processed in blocks of :data:`SUPPORT_BLOCK_ELEMENTS`.
    """
    obs = np.asarray(observations, dtype=np.int64)
    p_n, _, m_n, a_n = action_probs.shape
    out = np.zeros((len(obs), a_n), dtype=bool)
    step = max(1, SUPPORT_BLOCK_ELEMENTS // max(1, len(obs) * m_n * max(a_n, m_n)))
    for s in range(0, p_n, step):
        sl = slice(s, s + step)
        moves = (memory_probs[sl][:, obs] > 0).any(axis=1)  # [p, M, M]
        reach = reachable_memory(initial_memory[sl] > 0, moves)  # [p, M]
        can = (action_probs[sl][:, obs] > 0) & reach[:, None, :, None]  # [p, N, M, A]
        out |= can.any(axis=(0, 2))
    return out


def support_of(policies: Sequence["Policy"], observations: np.ndarray, n_actions: int | None = None) -> np.ndarray:
    """``[N, A]`` bool: can some policy of ``policies`` take action a at ``observations[i]``?

    Each policy is split into :meth:`Policy.support_components` (a mixture into its
    components of positive weight); the components are grouped by class and each
    class scores its group at once (:meth:`Policy.union_support`). ``observations``
    are the distinct observations the data visits (``[N]`` int, or ``[N, d]`` for a
    continuous space); ``n_actions`` sizes the result when ``policies`` is empty.
    """
    atoms = [c for p in policies for c in p.support_components()]
    groups: dict[type, list[Policy]] = {}
    for c in atoms:
        groups.setdefault(type(c), []).append(c)
    out = None
    for cls, members in groups.items():
        s = cls.union_support(members, observations)
        out = s if out is None else (out | s)
    if out is None:
        if n_actions is None:
            raise PolicyError("the support of no policy needs the number of actions")
        out = np.zeros((len(observations), n_actions), dtype=bool)
    return out


class Policy(abc.ABC):
    """Abstract base of every policy class. Subclasses are immutable."""

    kind: ClassVar[str]
    #: True when the policy's probabilities depend only on the current observation.
    reactive: ClassVar[bool] = True

    # ------------------------------------------------------------- parameters
    @property
    @abc.abstractmethod
    def params(self) -> np.ndarray:
        """The flat parameter vector θ (a copy)."""

    @abc.abstractmethod
    def with_params(self, theta: np.ndarray) -> "Policy":
        """A policy of the same class and shape with parameters ``theta``."""

    def with_params_many(self, thetas: Sequence[np.ndarray]) -> list["Policy | None"]:
        """:meth:`with_params` of each θ, ``None`` where θ is not a valid policy (a
        :class:`PolicyError`); classes may build them together."""
        out: list[Policy | None] = []
        for theta in thetas:
            try:
                out.append(self.with_params(theta))
            except PolicyError:
                out.append(None)
        return out

    @abc.abstractmethod
    def constraints(self, floor: float = DEFAULT_FLOOR) -> Constraints:
        """The feasible set of θ used by search."""

    @property
    def n_params(self) -> int:
        return len(self.params)

    def decisions(self) -> tuple[tuple[int, ...], ...]:
        """The simplex blocks of :meth:`constraints` grouped into decisions: the
        distributions that together choose what happens in one context (for a table,
        each row alone). The learning loop's neighbour trials move one decision at a
        time (:func:`isreplay.learn.neighbours`)."""
        return tuple((b,) for b in range(len(self.constraints().blocks)))

    # ------------------------------------------------------------- likelihood
    @abc.abstractmethod
    def log_likelihood(self, batch: TrialBatch) -> np.ndarray:
        """log A(h, π) for each trial, shape ``(n,)``; ``-inf`` where impossible."""

    @abc.abstractmethod
    def log_likelihood_grad(self, batch: TrialBatch) -> tuple[np.ndarray, np.ndarray]:
        """``(log A [n], ∂ log A / ∂θ [n, d])``."""

    @classmethod
    def log_likelihood_many(cls, policies: Sequence["Policy"], batch: TrialBatch) -> np.ndarray:
        """``[n, P]`` log-likelihoods of the batch under each of ``policies`` (all of this class).

        Subclasses override this where many policies can be scored at once
        (tables: one matrix product).
        """
        return np.stack([p.log_likelihood(batch) for p in policies], axis=1)

    def prefix_log_likelihood(self, batch: TrialBatch) -> np.ndarray:
        """log A_t(h, π) for every step t of every trial, flat ``(N,)`` as the batch's steps:
        the agent's factor of the history's first t + 1 steps (per-decision importance
        sampling, :mod:`isreplay.per_decision`); the last step of a trial gives
        :meth:`log_likelihood`. Classes without it raise :class:`PolicyError`."""
        raise PolicyError(f"policy class {self.kind!r} has no prefix likelihoods (per-decision estimators need them)")

    # ------------------------------------------------------------- acting
    def initial_state(self, rng: np.random.Generator) -> Any:
        """Internal state at the start of a trial (``None`` for reactive policies)."""
        return None

    @abc.abstractmethod
    def act(self, state: Any, observation: Any, rng: np.random.Generator) -> tuple[int, Any]:
        """Sample an action; return ``(action, next_state)``."""

    # ------------------------------------------------------------- spaces
    @abc.abstractmethod
    def check_spaces(self, n_observations: int | None, n_actions: int) -> None:
        """Raise :class:`PolicyError` unless the policy fits these spaces."""

    def controller(self) -> Controller:
        """The equivalent finite-state controller over discrete observations."""
        raise PolicyError(f"policy class {self.kind!r} has no finite-state controller form")

    def action_support(self) -> np.ndarray | None:
        """Boolean ``[X, A]``: can action a be taken after observation x (under some memory)?

        ``None`` when every action always has positive probability.
        """
        c = self.controller()
        return (c.action_probs > 0).any(axis=1)

    def support_components(self) -> tuple["Policy", ...]:
        """Policies whose supports together make up this one's: ``(self,)``; a mixture
        gives its components of positive weight (flattened)."""
        return (self,)

    def has_full_support(self) -> bool:
        """True when every action has positive probability at every observation in every
        memory state (no support check is needed). Default: from :meth:`controller`."""
        try:
            return bool((self.controller().action_probs > 0).all())
        except PolicyError:
            return False

    def support_at(self, observations: np.ndarray) -> np.ndarray:
        """Boolean ``[N, A]``: can action a be taken at ``observations[i]``, in some memory
        state reachable when the agent sees only these observations?"""
        return support_of([self], observations)

    @classmethod
    def union_support(cls, policies: Sequence["Policy"], observations: np.ndarray) -> np.ndarray:
        """Boolean ``[N, A]``: :meth:`support_at` of ``policies`` (all of this class) OR-ed.

        The default goes through :meth:`controller`, stacking controllers of equal
        shape (:func:`controller_union_support`); classes without a controller form
        override it.
        """
        by_shape: dict[tuple[int, ...], list[Controller]] = {}
        for p in policies:
            c = p.controller()
            by_shape.setdefault(c.action_probs.shape, []).append(c)
        out = None
        for cs in by_shape.values():
            s = controller_union_support(
                np.stack([c.action_probs for c in cs]),
                np.stack([c.memory_probs for c in cs]),
                np.stack([c.initial_memory for c in cs]),
                observations,
            )
            out = s if out is None else (out | s)
        return out

    # ------------------------------------------------------------- specs
    @abc.abstractmethod
    def to_spec(self) -> dict:
        """A JSON-able dict with at least ``{"class": self.kind}``."""

    @classmethod
    @abc.abstractmethod
    def from_spec(cls, spec: dict, **context: Any) -> "Policy":
        """Build from a spec; raise :class:`PolicyError` naming the problem."""

    def __repr__(self) -> str:
        return f"{type(self).__name__}({self.to_spec()})"


def check_distribution_array(name: str, arr: Any, shape_desc: str, ndim: int, tol: float = 1e-6) -> np.ndarray:
    """Validate an array whose last axis holds probability distributions."""
    try:
        a = np.asarray(arr, dtype=float)
    except (TypeError, ValueError):
        raise PolicyError(f"{name} must be a numeric array {shape_desc}") from None
    if a.ndim != ndim or 0 in a.shape:
        raise PolicyError(f"{name} must be a non-empty array {shape_desc}, got shape {list(a.shape)}")
    if not np.all(np.isfinite(a)):
        raise PolicyError(f"{name} contains a non-finite value")
    if np.any(a < 0):
        idx = tuple(int(i) for i in np.argwhere(a < 0)[0])
        raise PolicyError(f"{name}{list(idx)} is negative ({a[idx]:g})")
    sums = a.sum(axis=-1)
    bad = np.argwhere(np.abs(sums - 1) > tol)
    if len(bad):
        idx = tuple(int(i) for i in bad[0])
        raise PolicyError(f"{name}{list(idx)} sums to {sums[idx]:.6g}, not 1")
    return a / sums[..., None]
