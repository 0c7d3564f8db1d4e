"""Greedy policy search on the importance-sampling estimate (thesis §2.6, §3.3).

:func:`conjugate_gradient_ascent` maximises a function over a :class:`Constraints`
set: conjugate-gradient ascent that uses the gradient's direction but not its
magnitude (the estimate's derivative varies over orders of magnitude, thesis fig 2.4),
a golden-section line search, and active sets: for each probability distribution the
sum-to-one constraint is always active; a floor constraint (entry ≥ ε) becomes active
when a line search reaches it and is released when the gradient points back into the
feasible region; gradients are projected onto the active subspace; every point built
during a line search is projected into the feasible region. Box constraints
(Boltzmann weights) are handled the same way.

:func:`optimize_policy` applies it to the estimate of one policy class, starting from
the previously sampled policy with the best estimate, optionally restricted to the
region where the variance proxy Σ w̃² ≤ θ (controlled search, §3.3), on the
whole-history estimate (eqs. 2.1/2.2) or on the per-decision normalised one
(:mod:`isreplay.per_decision`), whose gradient takes one forward–backward pass per trial
(:func:`prefix_weighted_grad`).
"""

from __future__ import annotations

import math
import warnings
import weakref
from dataclasses import dataclass, field
from functools import cached_property
from typing import Callable, Sequence

import numpy as np

from isreplay.data import TrialBatch
from isreplay.errors import EstimationError, PolicyError
from isreplay.estimators import Estimate, MixtureEstimator, ReplayData, estimate_value_and_grad
from isreplay.policies.base import DEFAULT_FLOOR, Constraints, Policy

GOLDEN = (math.sqrt(5) - 1) / 2  # 0.618...

#: Relative tolerance at which the greedy policy search stops climbing (the gain per
#: conjugate-gradient step below ``SEARCH_FTOL · |estimate|``; ``optimize_policy(ftol=…)``,
#: ``learn(search_tol=…)``, ``--search-tol``). Climbing further lets the chosen policy
#: commit harder to the best trial while that trial carries all the weight. With
#: external memory on load-unload (benchmarks/fig3_4_loadunload.py --search-tol 1e-12)
#: that reaches 12 deliveries within 100 trials in 17 of 40 held-out runs against 12,
#: but none still uses such a policy at trial 100 (2 of 10 at 1e-6): the climb also leaves
#: well-supported good policies for regions one high-return trial dominates. Internal
#: memory does no better (5/10 within 50 against 8/10), and the fig 4.3 joint run on
#: seed 0 fell to (15.3, 20.4) at 1e-9, so the default stays here.
SEARCH_FTOL = 1e-6

#: Trust-region search (:func:`trust_region_ascent`): the length of each normalised
#: gradient step in natural coordinates, and the most steps one search takes (those of
#: ``benchmarks/fig5_5_trust_region.py``'s measured runs).
TRUST_STEP, TRUST_STEPS = 0.1, 30
#: How :func:`trust_region_ascent` measures its steps and its radius: ``whole``, one
#: normalised step and one ball for all coordinates; ``row``, one for each probability
#: block (a table's row, a controller's distribution) and one for the other coordinates
#: together, so that rows whose gradient is small still move (``--trust-geometry``).
TRUST_GEOMETRIES = ("whole", "row")


class ConvergenceWarning(UserWarning):
    """The search stopped at its iteration limit before converging."""


@dataclass(frozen=True)
class AscentResult:
    theta: np.ndarray
    value: float
    n_iterations: int
    n_evaluations: int
    converged: bool
    message: str


# --------------------------------------------------------------------------- active sets
def _at_lower(x: np.ndarray, c: Constraints, tol: float = 1e-12) -> np.ndarray:
    return x <= c.low + tol


def _box_mask(c: Constraints) -> np.ndarray:
    """Coordinates not in any simplex block."""
    m = np.ones(c.dim, dtype=bool)
    for s, e in c.blocks:
        m[s:e] = False
    return m


def _update_active(x: np.ndarray, g: np.ndarray, c: Constraints, box: np.ndarray) -> np.ndarray:
    """Bounds that are reached and that the gradient pushes against (active set)."""
    active = np.zeros(c.dim, dtype=bool)
    lo, hi = _at_lower(x, c), x >= c.high - 1e-12
    active[box] = (lo[box] & (g[box] <= 0)) | (hi[box] & (g[box] >= 0))
    for s, e in _blocks_to_release(lo, g, c, active):
        at_floor = lo[s:e].copy()
        # release floor constraints one by one while the gradient points inward
        while True:
            free = ~at_floor
            if not free.any():
                break
            mean_free = g[s:e][free].mean()
            candidates = np.flatnonzero(at_floor & (g[s:e] > mean_free + 1e-15))
            if len(candidates) == 0:
                break
            at_floor[candidates[np.argmax(g[s:e][candidates])]] = False
        active[s:e] = at_floor
    return active


def _blocks_to_release(lo: np.ndarray, g: np.ndarray, c: Constraints, active: np.ndarray) -> list[tuple[int, int]]:
    """The simplex blocks :func:`_update_active` must still release floor constraints in
    one by one; every other block's active set is written into ``active``.

    All blocks of one size at once: a block with no entry at its floor, or none free, or
    whose largest gradient entry at the floor is at most the mean of its free entries
    less a bound on that mean's rounding error (so at most the exact mean: nothing is
    released) keeps its floor entries active. The others, for blocks of fewer than
    :data:`_SEQUENTIAL_SUM` entries with finite gradients, run the release loop side by
    side; their means are the same sums, added left to right, that ``ndarray.mean``
    takes of so few entries, so the active sets are the loop's exactly. The rest (larger
    blocks, non-finite gradients) are returned for the loop."""
    eps = np.finfo(float).eps
    left = []
    for idx in c._block_groups:
        at, gb = lo[idx], g[idx]  # [blocks, k]
        k = idx.shape[1]
        free = ~at
        n_free = free.sum(axis=1)
        some = at.any(axis=1)
        finite = np.isfinite(gb).all(axis=1)
        with np.errstate(invalid="ignore", over="ignore"):
            mean = np.where(free, gb, 0.0).sum(axis=1) / np.maximum(n_free, 1)
            err = 4.0 * k * eps * np.where(free, np.abs(gb), 0.0).sum(axis=1) / np.maximum(n_free, 1)
            top = np.where(at, gb, -np.inf).max(axis=1)
            settled = ~some | (n_free == 0) | (finite & (top <= mean - err))
        rows = idx[settled & some]
        active[rows] = lo[rows]
        if k < _SEQUENTIAL_SUM:
            side = ~settled & finite
            if side.any():
                rows = idx[side]
                active[rows] = _release_rows(at[side], gb[side])
            left.extend((int(r[0]), int(r[-1]) + 1) for r in idx[~settled & ~finite])
        else:
            left.extend((int(r[0]), int(r[-1]) + 1) for r in idx[~settled])
    return left


#: ``ndarray.mean`` of fewer entries than this adds them left to right (numpy's pairwise
#: summation unrolls from 8 on), which :func:`_release_rows` repeats exactly.
_SEQUENTIAL_SUM = 8


def _release_rows(at: np.ndarray, gb: np.ndarray) -> np.ndarray:
    """The release loop of :func:`_update_active` for many blocks of one size (fewer than
    :data:`_SEQUENTIAL_SUM` entries, finite gradients) at once: each round every block
    whose largest-gradient entry at its floor exceeds the mean gradient of its free
    entries (+1e-15) releases that entry (the first such, as ``np.argmax``)."""
    at = at.copy()
    rows = np.arange(len(at))
    while True:
        free = ~at
        n_free = free.sum(axis=1)
        total = np.zeros(len(at))
        for col in range(at.shape[1]):  # left to right over the free entries, as ndarray.mean
            total = total + np.where(free[:, col], gb[:, col], 0.0)
        mean = total / np.maximum(n_free, 1)
        cand = at & (gb > (mean + 1e-15)[:, None]) & (n_free > 0)[:, None]
        hit = cand.any(axis=1)
        if not hit.any():
            return at
        j = np.argmax(np.where(cand, gb, -np.inf), axis=1)
        at[rows[hit], j[hit]] = False


def project_directions(G: np.ndarray, active: np.ndarray, c: Constraints) -> np.ndarray:
    """Project directions ``G`` [K, d] (or one, [d]) sharing one active set onto the
    subspace of the active constraints: active coordinates are zeroed, each simplex
    block keeps Σ = 0 over its free entries, and a block with at most one free entry
    cannot move."""
    D = np.where(active, 0.0, np.asarray(G, dtype=float))
    if not c.blocks:
        return D
    member = c.membership
    free = (~active).astype(float)
    block = c.block_index
    inside = block >= 0
    # the block sums of 0/1 entries and the spreading of one value per block over its
    # coordinates are exact without the [dim, blocks] products; the mean of D keeps them
    count = np.bincount(block[inside], weights=free[inside], minlength=len(c.blocks))
    mean = (D @ member) / np.maximum(count, 1.0)
    spread = np.zeros_like(D)
    spread[..., inside] = mean[..., block[inside]]
    D = D - spread * free
    D[..., inside & (count <= 1)[np.maximum(block, 0)]] = 0.0
    return D


# --------------------------------------------------------------------------- ascent
def conjugate_gradient_ascent(
    fun: Callable[[np.ndarray, bool], tuple[float, np.ndarray | None]],
    x0: np.ndarray,
    constraints: Constraints,
    *,
    max_iter: int = 100,
    ftol: float = 1e-6,
    line_search_tol: float = 1e-4,
    initial_step: float = 0.05,
    xtol: float = 1e-6,
) -> AscentResult:
    """Maximise ``fun`` over ``constraints`` (thesis §2.6).

    ``fun(theta, need_grad)`` returns ``(value, gradient or None)``; a value of
    ``-inf`` marks a point outside any extra feasible region (e.g. controlled search).
    Directions are Polak–Ribière conjugates of the *normalised* projected gradient;
    the step is chosen by bracketing and golden-section search along the projected
    path ``project(x + α d)``.
    """
    c = constraints
    box = _box_mask(c)
    x = c.project(np.asarray(x0, dtype=float))
    n_eval = 0

    def value(theta: np.ndarray) -> float:
        nonlocal n_eval
        n_eval += 1
        v, _ = fun(theta, False)
        return -math.inf if v is None or not np.isfinite(v) else float(v)

    n_eval += 1
    f, g = fun(x, True)
    if not np.isfinite(f):
        return AscentResult(x, float(f), 0, n_eval, False, "the starting point is infeasible")
    d_prev = u_prev = None
    prev_active = None
    scale = float(np.sqrt(len(c.blocks) * 2.0 + np.sum(np.minimum(c.high - c.low, 1e6)[box] ** 2))) or 1.0
    step = initial_step * scale
    message, converged = "iteration limit reached", False
    it = 0
    for it in range(1, max_iter + 1):
        active = _update_active(x, g, c, box)
        gp = project_directions(g, active, c)
        norm = float(np.linalg.norm(gp))
        if norm < 1e-14 or not np.isfinite(norm):
            message, converged = "projected gradient is zero", True
            break
        u = gp / norm
        d = u
        if d_prev is not None and prev_active is not None and np.array_equal(active, prev_active):
            beta = max(0.0, float(u @ (u - u_prev)))  # Polak–Ribière on unit gradients
            cand = project_directions(u + beta * d_prev, active, c)
            if float(cand @ u) > 0:
                d = cand / np.linalg.norm(cand)
        alpha, x_new, f_new = _line_search(value, x, f, d, c, step, scale, line_search_tol)
        if f_new <= f + ftol * abs(f) and d is not u:
            alpha, x_new, f_new = _line_search(value, x, f, u, c, step, scale, line_search_tol)
            d = u
        if f_new <= f + ftol * abs(f):
            message, converged = "no further improvement along the projected gradient", True
            break
        step = max(alpha, 1e-6 * scale)
        moved = float(np.linalg.norm(x_new - x))
        x, f = x_new, f_new
        if moved <= xtol * scale:
            n_eval += 1
            _, g = fun(x, True)
            message, converged = "steps fell below the tolerance", True
            break
        n_eval += 1
        f_chk, g = fun(x, True)
        d_prev, u_prev, prev_active = d, u, active
    if not converged:
        warnings.warn(f"policy search did not converge in {max_iter} iterations", ConvergenceWarning, stacklevel=2)
    return AscentResult(x, float(f), it, n_eval, converged, message)


class NaturalCoordinates:
    """Unconstrained coordinates z of a :class:`Constraints` set: each probability block
    θ = ε + (1 − kε)·softmax(z) (its logits; ε the floor, k the block's size), so every
    z is feasible and a block near a vertex moves slowly; every other coordinate is
    itself, clipped to its box."""

    def __init__(self, constraints: Constraints):
        self.c = constraints
        self.blocks = [(a, b) for a, b in constraints.blocks if 1.0 - (b - a) * constraints.floor > 0]

    def to_z(self, theta: np.ndarray) -> np.ndarray:
        z = np.array(theta, dtype=float)
        f = self.c.floor
        for a, b in self.blocks:
            soft = (z[a:b] - f) / (1.0 - (b - a) * f)
            z[a:b] = np.log(np.maximum(soft, 1e-12))
        return z

    def to_theta(self, z: np.ndarray) -> np.ndarray:
        theta = np.clip(z, self.c.low, self.c.high)
        f = self.c.floor
        for a, b in self.blocks:
            e = np.exp(z[a:b] - z[a:b].max())
            theta[a:b] = f + (1.0 - (b - a) * f) * e / e.sum()
        return theta

    def grad(self, z: np.ndarray, g_theta: np.ndarray) -> np.ndarray:
        """The gradient in z of a function whose gradient in θ = to_theta(z) is ``g_theta``."""
        g = np.array(g_theta, dtype=float)
        f = self.c.floor
        for a, b in self.blocks:
            e = np.exp(z[a:b] - z[a:b].max())
            soft = e / e.sum()
            sg = soft * g[a:b]
            g[a:b] = (1.0 - (b - a) * f) * (sg - soft * sg.sum())
        return g


def trust_region_ascent(
    fun: Callable[[np.ndarray, bool], tuple[float, np.ndarray | None]],
    x0: np.ndarray,
    constraints: Constraints,
    radius: float,
    *,
    step: float = TRUST_STEP,
    max_steps: int = TRUST_STEPS,
    geometry: str = "whole",
) -> AscentResult:
    """Climb ``fun`` a little from ``x0``: normalised gradient steps of length ``step`` in
    :class:`NaturalCoordinates` z, within ‖z − z₀‖ ≤ ``radius`` (a step that leaves the
    ball ends on its surface), stopping at the first step that does not raise the value
    (or that the ball leaves no room for), or after ``max_steps``. ``fun`` as for
    :func:`conjugate_gradient_ascent` (−inf: infeasible).

    ``geometry`` (:data:`TRUST_GEOMETRIES`): ``whole`` normalises the step and bounds the
    distance over all of z; ``row`` does both for each probability block on its own and
    for the other coordinates together, so each block with a non-zero gradient moves by
    ``step`` and stays within ``radius`` of its start."""
    if not (np.isfinite(radius) and radius > 0):
        raise ValueError(f"the trust radius must be a positive number, got {radius}")
    if geometry not in TRUST_GEOMETRIES:
        raise ValueError(f"unknown trust geometry {geometry!r} ({' or '.join(TRUST_GEOMETRIES)})")
    nat = NaturalCoordinates(constraints)
    z0 = nat.to_z(constraints.project(np.asarray(x0, dtype=float)))
    groups = _trust_groups(nat, z0.size) if geometry == "row" else [np.arange(z0.size)]
    z = z0
    f, g = fun(nat.to_theta(z), True)
    n_eval, n = 1, 0
    if not np.isfinite(f):
        return AscentResult(nat.to_theta(z), float(f), 0, n_eval, False, "the starting point is infeasible")
    message = "step limit reached"
    for n in range(1, max_steps + 1):
        gz = nat.grad(z, g)
        if not np.all(np.isfinite(gz)) or float(np.linalg.norm(gz)) <= 1e-14:
            message = "gradient is zero"
            break
        nxt = z.copy()
        for idx in groups:
            norm = float(np.linalg.norm(gz[idx]))
            if norm <= 1e-14:
                continue
            moved = z[idx] + step * gz[idx] / norm
            d = moved - z0[idx]
            dn = float(np.linalg.norm(d))
            nxt[idx] = z0[idx] + d * (radius / dn) if dn > radius else moved
        if np.linalg.norm(nxt - z) <= 1e-9 * step:
            message = "on the trust region's surface"
            break
        f2, g2 = fun(nat.to_theta(nxt), True)
        n_eval += 1
        if not (np.isfinite(f2) and f2 > f) or g2 is None:
            message = "a step did not raise the value"
            break
        z, f, g = nxt, float(f2), g2
    return AscentResult(nat.to_theta(z), float(f), n, n_eval, True, message)


def _trust_groups(nat: NaturalCoordinates, size: int) -> list[np.ndarray]:
    """The coordinate groups of the ``row`` geometry: each probability block, then every
    other coordinate together (if any)."""
    groups = [np.arange(a, b) for a, b in nat.blocks]
    rest = np.ones(size, dtype=bool)
    for a, b in nat.blocks:
        rest[a:b] = False
    if rest.any():
        groups.append(np.flatnonzero(rest))
    return groups


def _line_search(value, x, f0, d, c: Constraints, step, scale, tol):
    """Bracket then golden-section search of φ(α) = value(project(x + α d)), α ≥ 0."""
    cap = 2.0 * scale

    def point(a):
        return c.project(x + a * d)

    def phi(a):
        return value(point(a))

    a, b = 0.0, min(step, cap)
    fb = phi(b)
    shrink = 0
    while fb <= f0 and shrink < 30:  # no improvement: shrink towards 0
        b /= 4.0
        fb = phi(b)
        shrink += 1
        if b < 1e-12 * scale:
            return 0.0, x, f0
    if fb <= f0:
        return 0.0, x, f0
    fa = f0
    # expand while improving
    cpt = b + (1 + GOLDEN) * (b - a)
    fc = phi(min(cpt, cap))
    cpt = min(cpt, cap)
    while fc > fb and cpt < cap:
        a, fa, b, fb = b, fb, cpt, fc
        cpt = min(b + (1 + GOLDEN) * (b - a), cap)
        fc = phi(cpt)
    if fc > fb:  # improving up to the cap
        return cpt, point(cpt), fc
    # golden-section on [a, cpt] with interior b
    lo, hi = a, cpt
    x1 = hi - GOLDEN * (hi - lo)
    x2 = lo + GOLDEN * (hi - lo)
    f1, f2 = phi(x1), phi(x2)
    best_a, best_f = (b, fb)
    while hi - lo > tol * max(scale, 1e-12):
        if f1 >= f2:
            hi, x2, f2 = x2, x1, f1
            x1 = hi - GOLDEN * (hi - lo)
            f1 = phi(x1)
        else:
            lo, x1, f1 = x1, x2, f2
            x2 = lo + GOLDEN * (hi - lo)
            f2 = phi(x2)
        for aa, ff in ((x1, f1), (x2, f2)):
            if ff > best_f:
                best_a, best_f = aa, ff
    return best_a, point(best_a), best_f


# --------------------------------------------------------------------------- policies
@dataclass(frozen=True)
class SearchResult:
    """The outcome of :func:`optimize_policy`."""

    policy: Policy
    estimate: Estimate
    objective: float
    converged: bool
    n_iterations: int
    n_evaluations: int
    message: str
    start: str
    reused_sampled_policy: bool = False

    def to_dict(self) -> dict:
        d = self.estimate.to_dict()
        d.update(
            objective=self.objective,
            converged=self.converged,
            n_iterations=self.n_iterations,
            n_evaluations=self.n_evaluations,
            message=self.message,
            start=self.start,
            reused_sampled_policy=self.reused_sampled_policy,
            policy=self.policy.to_spec(),
        )
        return d


# --------------------------------------------------------------------------- per-decision objective
def prefix_index(offsets: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """``(steps, prefix_offsets)``: the flat step indices of every prefix of every trial,
    trial by trial and shortest first (prefix t of trial i is its steps 0..t), and the
    offsets of those prefixes as trials of a batch; prefix k ends at flat step k."""
    lengths = np.diff(offsets).astype(np.int64)
    plen = np.concatenate([np.arange(1, n + 1) for n in lengths]) if len(lengths) else np.zeros(0, np.int64)
    poff = np.concatenate([[0], np.cumsum(plen)]).astype(np.int64)
    starts = np.repeat(offsets[:-1], lengths)
    steps = np.repeat(starts, plen) + (np.arange(int(poff[-1])) - np.repeat(poff[:-1], plen))
    return steps, poff


def prefix_batch(batch: TrialBatch) -> TrialBatch:
    """Every prefix of every trial of ``batch`` as a trial of its own (one per step, in the
    batch's step order), for the gradients ∂ log A_t(h, π)/∂θ of per-decision weights."""
    steps, poff = prefix_index(batch.offsets)
    return TrialBatch(batch.observations[steps], batch.actions[steps], batch.rewards[steps], poff,
                      batch.n_actions, batch.n_observations, batch.sources)


def per_decision_normalized_grad(log_w: np.ndarray, rewards: np.ndarray, offsets: np.ndarray,
                                 log_d1: np.ndarray | None = None) -> np.ndarray:
    """``[N]`` ∂R̂/∂ log w_{i,t} of the per-decision normalised estimate
    R̂ = Σ_t Σ_i w_{i,t} r_{i,t} / D_t, D_t = Σ_i w_{i,t} (ended trials keep their last
    weight in D_t; :func:`isreplay.per_decision.per_decision_normalized`), one source
    (``rewards`` ``[N]``): w̃_{i,t} (r_{i,t} − μ_t) for a live step, with μ_t the step's
    normalised mean reward, and at a trial's last step also −w̃ Σ_{t' ≥ T_i} μ_t'/D_t'·w.
    ``log_d1``: log D_t where already known (:func:`_per_decision_value_parts` of the same
    ``log_w``)."""
    from isreplay.per_decision import absorbed_log_totals, final_log_weights, step_positions

    if log_d1 is None:
        log_d1, _ = absorbed_log_totals(log_w, offsets, 1.0)
    pos = step_positions(offsets)
    t_max = len(log_d1)
    with np.errstate(invalid="ignore", over="ignore"):
        wt = np.exp(log_w - log_d1[pos])
    wt = np.where(np.isfinite(wt), wt, 0.0)
    mu = np.bincount(pos, weights=wt * rewards, minlength=t_max)
    coef = wt * (rewards - mu[pos])
    lengths = np.diff(offsets)
    ended = np.flatnonzero((lengths < t_max) & (lengths > 0))
    if len(ended):
        with np.errstate(over="ignore", invalid="ignore"):
            tail = np.concatenate([np.cumsum((mu * np.exp(-log_d1))[::-1])[::-1], [0.0]])  # Σ_{t' ≥ t} μ/D
        f = final_log_weights(log_w, offsets)[ended]
        last = offsets[1:][ended] - 1
        coef[last] -= np.exp(f) * tail[lengths[ended]]
    return np.where(np.isfinite(coef), coef, 0.0)


def per_decision_normalized_value(log_w: np.ndarray, rewards: np.ndarray, offsets: np.ndarray,
                                  sum_sq: bool = False) -> tuple[float, float]:
    """(R̂, Σ w̃² at the worst step or NaN) of the per-decision normalised estimate of one
    source, the value alone (:func:`isreplay.per_decision.per_decision_normalized` without
    its standard error): R̂ = Σ_t Σ_i w_{i,t} r_{i,t} / D_t; NaN where every whole-history
    weight is zero."""
    value, ssq, _ = _per_decision_value_parts(log_w, rewards, offsets, sum_sq)
    return value, ssq


def _per_decision_value_parts(log_w: np.ndarray, rewards: np.ndarray, offsets: np.ndarray,
                              sum_sq: bool = False) -> tuple[float, float, np.ndarray | None]:
    """:func:`per_decision_normalized_value` and the log D_t it computed (``None`` where
    none), for :func:`per_decision_normalized_grad` of the same weights."""
    from isreplay.per_decision import absorbed_log_totals, step_positions

    if int(offsets[-1]) == 0:
        return 0.0, float(1.0 / max(len(offsets) - 1, 1)), None
    log_d1, _ = absorbed_log_totals(log_w, offsets, 1.0)
    if log_d1[-1] == -np.inf:
        return float("nan"), float("nan"), log_d1
    with np.errstate(invalid="ignore", over="ignore"):
        value = float(np.exp(log_w - log_d1[step_positions(offsets)]) @ rewards)
    ssq = float("nan")
    if sum_sq:
        log_d2, _ = absorbed_log_totals(log_w, offsets, 2.0)
        ssq = float(np.exp(np.max(log_d2 - 2 * log_d1)))
    return value, ssq, log_d1


def pessimistic_penalty(log_weights: np.ndarray, offsets: np.ndarray, scale: float) -> tuple[float, np.ndarray]:
    """(scale·√S, ``[N]`` its partials ∂/∂ log A_{i,t} at each trial's last step) with
    S = Σ_i w̃_i² the sum of squared normalised whole-history weights (``log_weights``
    ``[n]``, one per trial), 1/ESS: the penalty of a pessimistic search, the estimate less
    a multiple of its standard error were the returns' spread the same everywhere
    (:func:`isreplay.learn.pessimistic_score`). ∂S/∂ log w_i = 2 w̃_i (w̃_i − S); a trial of
    no steps has no partial."""
    coef = np.zeros(int(offsets[-1]))
    if scale <= 0 or not len(log_weights) or not np.isfinite(log_weights.max()):
        return 0.0, coef
    wt = np.exp(log_weights - log_weights.max())
    wt /= wt.sum()
    s = float(wt @ wt)
    d = scale / np.sqrt(s) * wt * (wt - s)
    live = np.diff(offsets) > 0
    coef[offsets[1:][live] - 1] = d[live]
    return scale * float(np.sqrt(s)), coef


def per_decision_value(policy: Policy, data: ReplayData, source: int) -> tuple[float, float]:
    """(per-decision normalised estimate of one source, Σ w̃² at its worst step); NaNs if
    degenerate (:class:`isreplay.per_decision.PerDecisionEstimator`)."""
    from isreplay.per_decision import PerDecisionEstimator, per_decision_normalized_point

    lw = PerDecisionEstimator(True).log_weights(policy, data)
    if np.isnan(lw).any():
        raise EstimationError("the target's importance weights are not numbers (NaN log-likelihood)")
    value, sum_sq, degenerate = per_decision_normalized_point(lw, data.batch.rewards, data.batch.offsets)
    if degenerate or not np.isfinite(value[source]):
        return (float("nan"), float("nan"))
    return (float(value[source]), float(sum_sq))


def fsc_prefix_weighted_grad(policy, batch: TrialBatch, coef: np.ndarray) -> np.ndarray:
    """``[d]`` Σ_i Σ_t coef_{i,t} ∂ log A_t(hⁱ, π)/∂θ for a finite-state controller, in one
    forward–backward pass per trial (``coef`` flat ``[N]`` as the batch's steps).

    The scaled forward variables of a prefix are those of the whole history, and the
    backward recursion of thesis §3.1.3 is linear in its start, so the backward
    variables of the weighted sum of prefixes start from 0 and take coef_t·1 at each
    step t on the way down: β_t = coef_t + Σ_{m'} π_m(x_t, m, m') π_a(x_{t+1}, m', a_{t+1})
    β_{t+1}(m') / c_{t+1}; the partials are then those of
    :func:`isreplay.policies.fsc.fsc_log_likelihood_grad` with these β."""
    from isreplay.policies.fsc import _Transitions, _chunks, _safe, fsc_forward

    ap, pm, p0 = policy.action_probs, policy.memory_probs, policy.initial_memory
    x_n, m_n, a_n = ap.shape
    mm = m_n * m_n
    obs, act, mask = batch.padded
    g_a, g_m, g_0 = np.zeros((x_n, a_n, m_n)), np.zeros((x_n, mm)), np.zeros(m_n)
    for idx in _chunks(batch.lengths, m_n * m_n + m_n):
        n = len(idx)
        t_max = int(batch.lengths[idx].max(initial=0))
        if t_max == 0:
            continue
        o, a, k = (v[idx, :t_max].T for v in (obs, act, mask))  # [T, n]
        w = np.zeros((t_max, n))
        tt, jj = np.nonzero(k)
        w[tt, jj] = coef[batch.offsets[idx][jj] + tt]
        emis = ap[o, :, a]
        pred, alpha, c = fsc_forward(np.broadcast_to(p0, (n, m_n)), emis, pm, o, k)
        with np.errstate(divide="ignore"):
            possible = np.isfinite(np.log(c).sum(axis=0))
        trans = _Transitions(pm, n)
        beta = np.zeros((n, m_n))
        bc = beta
        for t in range(t_max - 1, -1, -1):
            live = k[t] & possible
            beta = beta + np.where(live, w[t], 0.0)[:, None]
            bc = np.where(live[:, None], beta / _safe(c[t])[:, None], 0.0)
            np.add.at(g_a, (o[t], a[t]), pred[t] * bc)
            if t > 0:
                eb = emis[t] * bc
                xi = alpha[t - 1][:, :, None] * eb[:, None, :]
                np.add.at(g_m, o[t - 1], xi.reshape(n, mm))
                beta = trans.backward(eb, o[t - 1])
        g_0 += (emis[0] * bc).sum(axis=0)
    return np.concatenate([g_a.transpose(0, 2, 1).ravel(), g_m.ravel(), g_0])


def prefix_weighted_grad(policy: Policy, data: ReplayData, coef: np.ndarray) -> np.ndarray:
    """``[d]`` Σ_i Σ_t coef_{i,t} ∂ log A_t(hⁱ, π)/∂θ: for a controller in one
    forward–backward pass (:func:`fsc_prefix_weighted_grad`); for a reactive policy
    (tables, factored tables, Boltzmann) from per-step gradients, each step weighted by
    the coefficients of every prefix that contains it (Σ_{t' ≥ t} coef_{i,t'});
    otherwise from every prefix as a trial of its own (:func:`prefix_batch`)."""
    from isreplay.policies import BoltzmannPolicy, FactoredPolicy, FSCPolicy, TabularPolicy

    batch = data.batch
    if isinstance(policy, FSCPolicy):
        return fsc_prefix_weighted_grad(policy, batch, coef)
    if isinstance(policy, (TabularPolicy, FactoredPolicy, BoltzmannPolicy)):
        total = np.cumsum(coef[::-1])[::-1]
        ends = np.repeat(batch.offsets[1:], batch.lengths)  # the end of each step's trial
        per_step = total - np.concatenate([total, [0.0]])[ends]  # Σ_{t' ≥ t} coef_{i,t'}
        if isinstance(policy, TabularPolicy):  # ∂ log π(x, a)/∂π(x, a) = 1/π(x, a): one bincount, O(N)
            probs = policy.params.ravel()
            cell = batch.cells
            if cell is None:
                cell = batch.observations.astype(np.int64) * batch.n_actions + batch.actions
            w = np.bincount(cell, weights=per_step, minlength=probs.size)
            return np.divide(w, probs, out=np.zeros_like(w), where=w != 0)
        steps = TrialBatch(batch.observations, batch.actions, batch.rewards,
                           np.arange(batch.n_steps_total + 1, dtype=np.int64), batch.n_actions,
                           batch.n_observations, batch.sources)
        _, g = policy.log_likelihood_grad(steps)
        return per_step @ g
    _, g = policy.log_likelihood_grad(_cached_prefix_batch(data))
    return coef @ g


def per_decision_applies(data: ReplayData, template: Policy) -> bool:
    """Whether a search of ``template``'s class can use the per-decision estimate on
    ``data``: the class has prefix likelihoods and every trial its behaviour policy's spec
    (the store keeps only whole-trial sums of logged propensities)."""
    has_prefix = type(template).prefix_log_likelihood is not Policy.prefix_log_likelihood
    if not (has_prefix and not np.any(data.propensity_trials)):
        return False
    return not terminal_rewards_only(data.batch)


def terminal_rewards_only(batch: TrialBatch) -> bool:
    """True when every trial earns only at its last step (or not at all). With trials of
    one length the per-decision normalised estimate is then eq. 2.2 exactly (its only
    non-zero term is the last step's, weighted by the whole history: the market worlds,
    whose profit is paid at the close); with trials of several lengths (episodes that
    end at a goal, e.g. FrozenLake) its numerator is still eq. 2.2's and only its
    denominators differ (the prefix weights of the trials still running). Eq. 2.2 serves
    both, the cheaper and, where lengths differ, the better one measured: FrozenLake-v1,
    ``learn --trials 300`` (continuing the 100-trial store), seeds 0-2, exact success
    0.537, 0.260, 0.436 on eq. 2.2 against 0.219, 0.181, 0.290 per decision (issue 13)."""
    if batch.n_trials == 0:
        return False
    last = np.zeros(batch.n_steps_total, dtype=bool)
    last[batch.offsets[1:][batch.lengths > 0] - 1] = True
    return not np.any(np.asarray(batch.rewards)[~last] != 0)


_PREFIX_BATCHES: "dict[int, tuple[object, TrialBatch]]" = {}


def _cached_prefix_batch(data: ReplayData) -> TrialBatch:
    import weakref

    key = id(data)
    hit = _PREFIX_BATCHES.get(key)
    if hit is not None and hit[0]() is data:
        return hit[1]
    _PREFIX_BATCHES.clear()  # one store at a time (the learning loop's latest)
    pb = prefix_batch(data.batch)
    _PREFIX_BATCHES[key] = (weakref.ref(data), pb)
    return pb


@dataclass
class EstimateObjective:
    """θ ↦ the estimate of one source for ``template.with_params(θ)`` (and its gradient).

    With ``theta_max`` set, points whose variance proxy Σ w̃² exceeds it score −inf
    (controlled search, thesis §3.3).
    """

    data: ReplayData
    template: Policy
    source: int = 0
    normalized: bool = True
    theta_max: float | None = None
    weights: np.ndarray | None = None  # optional weights over sources (weighted sum)
    per_decision: bool = False  # the per-decision normalised estimate (one source, no weights)
    #: per-decision only: maximise R̂ − pessimism·σ̂·√Σw̃² (Σw̃² of the whole-history
    #: weights, σ̂ the stored returns' standard deviation), see :func:`pessimistic_penalty`
    pessimism: float = 0.0

    def __call__(self, theta: np.ndarray, need_grad: bool = True) -> tuple[float, np.ndarray | None]:
        try:
            pol = self.template.with_params(theta)
        except PolicyError:
            return -math.inf, None
        if self.per_decision:
            return self._per_decision(pol, need_grad)
        if not need_grad:  # line-search points: the value alone, from the weight sums
            sums = MixtureEstimator(self.normalized).weight_sums(pol, self.data)
            if sums.degenerate or (self.theta_max is not None and sums.sum_sq_normalized() > self.theta_max):
                return -math.inf, None
            values = sums.normalized() if self.normalized else sums.unnormalized()
            f = float(self.weights @ values) if self.weights is not None else float(values[self.source])
            return (self._less_penalty(pol, f, None) if np.isfinite(f) else (-math.inf, None))
        vg = estimate_value_and_grad(pol, self.data, self.normalized)
        if self.weights is not None:
            f, g = float(self.weights @ vg.values), self.weights @ vg.grads
        else:
            f, g = float(vg.values[self.source]), vg.grads[self.source]
        if not np.isfinite(f) or (self.theta_max is not None and vg.sum_sq > self.theta_max):
            return -math.inf, None
        return self._less_penalty(pol, f, g)

    def _less_penalty(self, pol: Policy, f: float, g: np.ndarray | None) -> tuple[float, np.ndarray | None]:
        """Eq. 2.2 or 2.1 of one source (value ``f``, gradient ``g`` or None) less
        :func:`pessimistic_penalty` when ``pessimism`` is set."""
        if not (self.pessimism > 0 and self.weights is None):
            return f, g
        batch = self.data.batch
        log_w = pol.log_likelihood(batch) - self.data.log_density
        pen, coef = pessimistic_penalty(log_w, batch.offsets, self.pessimism * self._sigma())
        return f - pen, (None if g is None else g - prefix_weighted_grad(pol, self.data, coef))

    def _per_decision(self, pol: Policy, need_grad: bool) -> tuple[float, np.ndarray | None]:
        from isreplay.per_decision import prefix_log_density

        batch = self.data.batch
        density = prefix_log_density(self.data)
        log_w = pol.prefix_log_likelihood(batch) - density
        rewards = self._step_rewards
        f, ssq, log_d1 = _per_decision_value_parts(log_w, rewards, batch.offsets, self.theta_max is not None)
        if not np.isfinite(f) or (self.theta_max is not None and ssq > self.theta_max):
            return -math.inf, None
        pen = None
        if self.pessimism > 0:
            from isreplay.per_decision import final_log_weights

            pen = pessimistic_penalty(final_log_weights(log_w, batch.offsets), batch.offsets,
                                      self.pessimism * self._sigma())
            f -= pen[0]
        if not need_grad:
            return f, None
        coef = per_decision_normalized_grad(log_w, rewards, batch.offsets, log_d1)
        if pen is not None:
            coef = coef - pen[1]
        return f, prefix_weighted_grad(pol, self.data, coef)

    @cached_property
    def _step_rewards(self) -> np.ndarray:
        """``[N]`` the maximised source's per-step rewards (the same for every θ)."""
        return np.asarray(self.data.batch.rewards[:, self.source], dtype=float)

    def _sigma(self) -> float:
        r = self.data.batch.returns[:, self.source]
        return float(r.std()) if len(r) > 1 else 0.0


def sampled_value(policy: Policy, data: ReplayData, source: int, normalized: bool = True,
                  per_decision: bool = False) -> tuple[float, float]:
    """(estimate of one source, Σ w̃² of the normalised weights) for a policy; NaNs if degenerate.
    ``per_decision``: the per-decision normalised estimate (:func:`per_decision_value`)."""
    if per_decision:
        return per_decision_value(policy, data, source)
    sums = MixtureEstimator(normalized).weight_sums(policy, data)
    if sums.degenerate:
        return (float("nan"), float("nan"))
    value = sums.normalized() if normalized else sums.unnormalized()
    return (float(value[source]), float(sums.sum_sq_normalized()))


def sampled_starts(data: ReplayData, template: Policy) -> list[int]:
    """Indices of the stored behaviour policies that can start a search of ``template``'s class."""
    blocks = template.constraints().blocks
    blocks = _CANONICAL_BLOCKS.setdefault(blocks, blocks)
    n_params = template.n_params
    return [
        j for j, p in enumerate(data.policies)
        if p is not None and type(p) is type(template) and p.n_params == n_params
        and _blocks(p) is blocks
    ]


_BLOCKS: "weakref.WeakKeyDictionary[Policy, tuple]" = weakref.WeakKeyDictionary()
_CANONICAL_BLOCKS: dict[tuple, tuple] = {}  # one object per distinct block layout


def _blocks(policy: Policy) -> tuple:
    """``policy.constraints().blocks`` as the one object kept for equal layouts (so equal
    layouts are the same object), kept per policy (policies do not change; the learning
    loop asks for every stored policy's on every trial)."""
    try:
        return _BLOCKS[policy]
    except (KeyError, TypeError):
        pass
    b = policy.constraints().blocks
    b = _CANONICAL_BLOCKS.setdefault(b, b)
    try:
        _BLOCKS[policy] = b
    except TypeError:  # not weakly referable or not hashable
        pass
    return b


def optimize_policy(
    data: ReplayData,
    template: Policy,
    *,
    source: int | str = 0,
    normalized: bool = True,
    theta_max: float | None = None,
    floor: float = DEFAULT_FLOOR,
    start: Policy | None = None,
    sampled_values: dict[int, tuple[float, float]] | None = None,
    max_iter: int = 100,
    ftol: float = SEARCH_FTOL,
    per_decision: bool = False,
    pessimism: float = 0.0,
    radius: float | None = None,
    trust_geometry: str = "whole",
) -> SearchResult:
    """Greedy search (§2.6) of ``template``'s class on the estimate of one source.

    The search starts from ``start`` or else from the previously sampled policy of the
    same class with the best estimate (``sampled_values`` may supply those estimates,
    ``{policy index: (value, Σ w̃²)}``, e.g. kept up to date by the learning loop);
    with ``theta_max`` only policies with Σ w̃² ≤ θ count, and when no sampled policy
    qualifies the best sampled policy is reused as is (§3.3). ``per_decision``: search the
    per-decision normalised estimate (``normalized`` is then ignored; Σ w̃² is the worst
    step's, :class:`isreplay.per_decision.PerDecisionEstimator`). ``radius``: instead, a
    few small steps from ``start`` (which must then be given) within that radius of it
    in natural coordinates (:func:`trust_region_ascent`, with ``trust_geometry``).
    """
    if radius is not None and start is None:
        raise EstimationError("a trust-region search needs the policy it starts from (start=...)")
    if isinstance(source, str):
        if source not in data.batch.sources:
            raise EstimationError(f"unknown source {source!r} (sources: {', '.join(data.batch.sources)})")
        source = data.batch.sources.index(source)
    if per_decision:
        from isreplay.per_decision import PerDecisionEstimator

        estimator = PerDecisionEstimator(True)
    else:
        estimator = MixtureEstimator(normalized=normalized)
    objective = EstimateObjective(data, template, source, normalized, theta_max, per_decision=per_decision,
                                  pessimism=pessimism)
    constraints = template.constraints(floor)
    start_label = "given policy"
    reuse = None
    if start is None:
        cands = sampled_starts(data, template)
        if sampled_values is None:
            sampled_values = {j: sampled_value(data.policies[j], data, source, normalized, per_decision) for j in cands}
        allowed = set(cands)
        vals = {j: v for j, v in sampled_values.items() if j in allowed and np.isfinite(v[0])}
        ok = {j: v for j, v in vals.items() if theta_max is None or v[1] <= theta_max}
        if ok and pessimism > 0:
            r = data.batch.returns[:, source]
            sig = pessimism * (float(r.std()) if len(r) > 1 else 0.0)
            j = max(ok, key=lambda k: ok[k][0] - sig * math.sqrt(max(ok[k][1], 0.0)) if np.isfinite(ok[k][1])
                    else -math.inf)
            start = data.policies[j]
            start_label = f"sampled policy {data.policy_ids[j] if data.policy_ids else j}"
        elif ok:
            j = max(ok, key=lambda k: ok[k][0])
            start = data.policies[j]
            start_label = f"sampled policy {data.policy_ids[j] if data.policy_ids else j}"
        elif vals:  # controlled search with no qualifying region: reuse the best sampled policy
            j = max(vals, key=lambda k: vals[k][0])
            reuse = data.policies[j]
            start_label = f"sampled policy {data.policy_ids[j] if data.policy_ids else j}"
        else:
            start = template
            start_label = "initial policy"
    if reuse is not None:
        est = estimator.estimate(reuse, data)
        name = data.batch.sources[source]
        return SearchResult(reuse, est, est.sources[name].value, True, 0, 0,
                            "no sampled policy meets the variance bound; reusing the best sampled policy",
                            start_label, reused_sampled_policy=True)
    x0 = constraints.project(start.params)
    if radius is not None:
        res = trust_region_ascent(objective, x0, constraints, radius, geometry=trust_geometry)
        best = template.with_params(res.theta)
        return SearchResult(best, estimator.estimate(best, data), res.value, res.converged, res.n_iterations,
                            res.n_evaluations, res.message, start_label)
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always", ConvergenceWarning)
        res = conjugate_gradient_ascent(objective, x0, constraints, max_iter=max_iter, ftol=ftol)
    for w in caught:
        warnings.warn(w.message, w.category, stacklevel=2)
    best = template.with_params(res.theta)
    est = estimator.estimate(best, data)
    return SearchResult(best, est, res.value, res.converged, res.n_iterations, res.n_evaluations, res.message, start_label)
