"""Multiple objectives (thesis chapter 4): bounded maximisation, joint maximisation, baselines.

Every reward source has its own estimate from one shared set of importance weights,
so a policy's whole return vector and its gradients come from one pass
(:func:`isreplay.estimators.estimate_value_and_grad`).

* **Bounded maximisation** (§4.3): maximise one source (or jointly several) only
  where the constrained sources' estimates meet their bounds; when no sampled policy
  meets them, first maximise the first constrained source whose constraint no sampled
  policy meets together with all earlier ones, subject to the earlier ones.
* **Joint maximisation** (§4.2, fig 4.1): optimise each source alone, form the
  α-mixture of those optima, then climb along Δ = Σ βᵢ Δ̄ᵢ, where Δ̄ᵢ is the unit
  vector with the largest dot product with source i's gradient among those with a
  non-negative dot product with every source's gradient (found by searching the
  combinations of active constraints), halving the step when a move would lower any
  source. Only directions and signs of dot products are used, so the result does not
  change when a source's rewards are multiplied by a positive constant. A mixture's
  returns are estimated component by component, Σₖ αₖ R̂(θₖ) (its true return is that
  weighted average, §4.2.1), and the step grows back towards η after each accepted step.
* **Baselines** (fig 4.3): weighted-sum maximisation and the α-mixture of the
  individually optimal policies.
"""

from __future__ import annotations

import itertools
import math
import re
import warnings
from dataclasses import dataclass, field
from typing import Sequence

import numpy as np

from isreplay.errors import EstimationError, PolicyError
from isreplay.estimators import (Estimate, MixtureEstimator, ReplayData, WeightSums, behaviour_log_likelihoods,
                                 column_sums, estimate_value_and_grad)
from isreplay.policies import MixturePolicy, Policy
from isreplay.policies.base import DEFAULT_FLOOR
from isreplay.search import (
    ConvergenceWarning,
    _box_mask,
    _update_active,
    conjugate_gradient_ascent,
    project_directions,
    sampled_starts,
)

_CONSTRAINT = re.compile(r"^\s*([A-Za-z_][A-Za-z0-9_]*)\s*(>=|<=)\s*([-+]?(\d+\.?\d*|\.\d+)([eE][-+]?\d+)?)\s*$")


# --------------------------------------------------------------------------- constraints
@dataclass(frozen=True)
class Bound:
    """A constraint on one source's estimated return: ``source >= value`` or ``source <= value``."""

    source: str
    op: str
    value: float

    @classmethod
    def parse(cls, text: str) -> "Bound":
        m = _CONSTRAINT.match(text)
        if not m:
            raise PolicyError(f"constraint {text!r} must look like 'SOURCE>=VALUE' or 'SOURCE<=VALUE'")
        return cls(m.group(1), m.group(2), float(m.group(3)))

    def margin(self, value: float) -> float:
        """Positive when met: value − bound for ``>=``, bound − value for ``<=``."""
        return value - self.value if self.op == ">=" else self.value - value

    @property
    def sign(self) -> float:
        """+1 when meeting the bound means raising the source, −1 when lowering it."""
        return 1.0 if self.op == ">=" else -1.0

    def __str__(self) -> str:
        return f"{self.source}{self.op}{self.value:g}"


#: A bound counts as met down to this margin below it (the search ends on its bounds).
MET_TOL = 1e-9


def constraint_row(bound: Bound, source) -> dict:
    """One constraint of a reported policy: ``bound``'s estimate (``source``, a
    :class:`isreplay.estimators.SourceEstimate`, or ``None`` where the estimate is
    degenerate), its standard error, margin (≥ 0: met) and the margin in standard
    errors; ``None`` where undefined (JSON ``null``)."""
    from isreplay.estimators import _finite_or_none

    value = None if source is None else _finite_or_none(source.value)
    se = None if source is None else _finite_or_none(source.stderr)
    margin = None if value is None else float(bound.margin(value))
    return {"constraint": str(bound), "estimate": value, "stderr": se, "margin": margin,
            "met": None if margin is None else margin >= -MET_TOL,
            "margin_stderrs": None if margin is None or not se else margin / se}


def _index(sources: Sequence[str], name: str) -> int:
    if name not in sources:
        raise EstimationError(f"unknown source {name!r} (sources: {', '.join(sources)})")
    return list(sources).index(name)


# --------------------------------------------------------------------------- objective
@dataclass(frozen=True)
class VectorValues:
    """Estimated returns ``values`` [K] of every source, their gradients ``grads`` [K, d]
    (``None`` for a value-only evaluation) and the variance proxy Σ w̃² ``sum_sq``."""

    values: np.ndarray
    grads: np.ndarray | None
    sum_sq: float


@dataclass
class VectorObjective:
    """θ ↦ estimated returns of every source for ``template.with_params(θ)`` and their gradients.

    ``bounds`` turn points that miss any bound into −inf (thesis §4.3.1); ``theta_max``
    does the same for Σ w̃² > θ (controlled search, §3.3).

    With ``componentwise`` and a :class:`MixturePolicy` template, a mixture's return is
    estimated as the α-weighted average of its components' estimates,
    R̂ᵢ(Φ) = Σₖ αₖ R̂ᵢ(θₖ), which is what a mixture's true return is (thesis §4.2.1:
    "the expected return of a mixture policy is a weighted average of the expected
    returns of its components"); its gradient is αₖ ∂R̂ᵢ(θₖ)/∂θₖ for component k and
    R̂ᵢ(θₖ) for αₖ, and Σ w̃² is the largest of the components'. Estimating the mixture
    directly with the normalised estimator instead weights each component by the sum
    of its importance weights, so the component whose weights happen to sum highest
    dominates the estimate.
    """

    data: ReplayData
    template: Policy
    normalized: bool = True
    bounds: Sequence[Bound] = ()
    theta_max: float | None = None
    componentwise: bool = False
    #: per-source C·σ̂ₖ (:func:`constraint_slack`): a bound counts as met only by
    #: R̂ₖ ∓ C·σ̂ₖ·√Σw̃² (``None``: by the estimate itself)
    slack: np.ndarray | None = None

    def _policy(self, theta: np.ndarray) -> Policy | None:
        try:
            return self.template.with_params(theta)
        except PolicyError:
            return None

    def _split(self, pol: Policy) -> bool:
        return self.componentwise and isinstance(pol, MixturePolicy)

    def values(self, theta: np.ndarray, need_grad: bool = True) -> VectorValues | None:
        pol = self._policy(theta)
        if pol is None:
            return None
        if self._split(pol):
            alpha = np.asarray(pol.weights, float)
            if need_grad:
                parts = [estimate_value_and_grad(c, self.data, self.normalized) for c in pol.components]
                comp_v = np.stack([vg.values for vg in parts])  # [m, K]
                grads = np.concatenate([a * vg.grads for a, vg in zip(alpha, parts)] + [comp_v.T], axis=1)
                ssq = max(float(vg.sum_sq) for vg in parts)
            else:
                parts = [_all_values(c, self.data, self.normalized) for c in pol.components]
                comp_v = np.stack([v for v, _ in parts])
                grads, ssq = None, max(q for _, q in parts)
            out = VectorValues(alpha @ comp_v, grads, ssq)
        elif need_grad:
            vg = estimate_value_and_grad(pol, self.data, self.normalized)
            out = VectorValues(vg.values, vg.grads, float(vg.sum_sq))
        else:
            v, ssq = _all_values(pol, self.data, self.normalized)
            out = VectorValues(v, None, ssq)
        if not np.all(np.isfinite(out.values)):
            return None
        return out

    def values_many(self, thetas: Sequence[np.ndarray]) -> list[VectorValues | None]:
        """:meth:`values` without gradients for many parameter vectors at once: one
        ``[n, P]`` block of log-likelihoods (:func:`_many_values`) instead of P passes.
        ``None`` where θ is not a valid policy or an estimate is not finite."""
        pols = self.template.with_params_many(thetas)
        if any(p is not None and self._split(p) for p in pols):
            return [self.values(t, need_grad=False) for t in thetas]
        valid = [j for j, p in enumerate(pols) if p is not None]
        out: list[VectorValues | None] = [None] * len(pols)
        values, sum_sqs = _many_values([pols[j] for j in valid], self.data, self.normalized)
        for j, v, ssq in zip(valid, values, sum_sqs):
            if np.all(np.isfinite(v)):
                out[j] = VectorValues(v, None, float(ssq))
        return out

    def feasible(self, vg) -> bool:
        if vg is None:
            return False
        if self.theta_max is not None and vg.sum_sq > self.theta_max:
            return False
        srcs = self.data.batch.sources
        return _meets(vg.values, self.bounds, srcs, vg.sum_sq, self.slack)

    def scalar(self, weights: np.ndarray):
        """A function for :func:`conjugate_gradient_ascent`: weights · R(θ), −inf if infeasible."""

        def fun(theta: np.ndarray, need_grad: bool = True):
            vg = self.values(theta, need_grad)
            if not self.feasible(vg):
                return -math.inf, None
            return float(weights @ vg.values), (weights @ vg.grads if need_grad else None)

        return fun


def _all_values(policy: Policy, data: ReplayData, normalized: bool) -> tuple[np.ndarray, float]:
    sums = MixtureEstimator(normalized).weight_sums(policy, data)
    if sums.degenerate:
        return np.full(len(data.batch.sources), np.nan), float("nan")
    v = sums.normalized() if normalized else sums.unnormalized()
    return v, float(sums.sum_sq_normalized())


# --------------------------------------------------------------------------- results
@dataclass(frozen=True)
class MultiResult:
    """A chosen policy with its estimate, how it was found, and the state of every bound."""

    policy: Policy
    estimate: Estimate
    method: str
    bounds: tuple[Bound, ...] = ()
    phase: str = "maximise"
    converged: bool = True
    message: str = ""
    details: dict = field(default_factory=dict)

    @property
    def margins(self) -> dict[str, float]:
        return {str(b): b.margin(self.estimate.sources[b.source].value) for b in self.bounds}

    @property
    def feasible(self) -> bool:
        return all(m >= -MET_TOL for m in self.margins.values())

    def to_dict(self) -> dict:
        d = self.estimate.to_dict()
        d.update(
            method=self.method,
            phase=self.phase,
            converged=self.converged,
            message=self.message,
            feasible=self.feasible,
            constraints=[constraint_row(b, self.estimate.sources[b.source]) for b in self.bounds],
            policy=self.policy.to_spec(),
            **self.details,
        )
        return d


# --------------------------------------------------------------------------- single-source with bounds
def candidate_starts(data: ReplayData, template: Policy) -> list[Policy]:
    """Previously sampled policies of ``template``'s class: stored behaviour policies and
    the components of stored mixtures (a mixture's trial ran one of its components)."""
    return _candidates(data, template)[0]


def _candidates(data: ReplayData, template: Policy) -> tuple[list[Policy], list[int]]:
    """:func:`candidate_starts`, and the indices into ``data.policies`` of its first ones
    (the stored behaviour policies; the mixture components follow)."""
    idx = sampled_starts(data, template)
    out = [data.policies[j] for j in idx]
    mixtures = [p for p in data.policies if isinstance(p, MixturePolicy)]
    if not mixtures:
        return out, idx
    key = template.constraints().blocks
    seen = {p.params.tobytes() for p in out}
    for p in mixtures:
        for comp in p.components:
            if type(comp) is type(template) and comp.n_params == template.n_params and comp.constraints().blocks == key:
                b = comp.params.tobytes()
                if b not in seen:
                    seen.add(b)
                    out.append(comp)
    return out, idx


#: Pairs (feasible start, better infeasible start) searched by :func:`boundary_start`, per side.
BOUNDARY_PAIRS = 3
#: Bisection steps along each segment of :func:`boundary_start`.
BOUNDARY_STEPS = 20


def boundary_start(
    obj: "VectorObjective",
    weights: np.ndarray,
    constraints,
    feasible: Sequence[Policy],
    feasible_values: np.ndarray,
    better: Sequence[Policy],
    better_values: np.ndarray,
    *,
    pairs: int = BOUNDARY_PAIRS,
    steps: int = BOUNDARY_STEPS,
) -> np.ndarray:
    """A starting point for the bounded search (§4.3.1) on the edge of the feasible region.

    The best feasible sampled policy θ_f can sit on a plateau: where the trials that
    score on the maximised source weigh e⁻⁴⁰ against the others (they broke a bound),
    its estimate and gradient vanish and the ascent stops where it starts. Sampled
    policies that score better but break a bound (θ_g) show the way: along each segment
    θ_f + t (θ_g − θ_f) the last feasible t is found by bisection (``steps`` halvings;
    a single crossing is assumed), for the ``pairs`` best feasible and the ``pairs``
    best infeasible starts by ``weights · R̂`` (``feasible_values``, ``better_values``:
    their estimates, ``[F, K]`` and ``[G, K]``). Returns the point with the highest
    ``weights · R̂`` among θ_f's and those edge points. All segments are bisected at
    once: one batch of policies per step (:meth:`VectorObjective.values_many`).
    """
    w = np.asarray(weights, float)
    f_scores, g_scores = np.asarray(feasible_values, float) @ w, np.asarray(better_values, float) @ w
    fs = np.argsort(-f_scores, kind="stable")[:pairs]
    gs = np.argsort(-g_scores, kind="stable")[:pairs]
    best_x, best_v = feasible[fs[0]].params, float(f_scores[fs[0]])
    xf = np.array([feasible[f].params for f in fs for _ in gs])
    xg = np.array([better[g].params for _ in fs for g in gs])
    lo, hi = np.zeros(len(xf)), np.ones(len(xf))
    at: list[tuple[np.ndarray, float] | None] = [None] * len(xf)
    for _ in range(steps):
        mid = 0.5 * (lo + hi)
        xs = constraints.project_many(xf + mid[:, None] * (xg - xf))
        for s, (x, vg) in enumerate(zip(xs, obj.values_many(xs))):
            if obj.feasible(vg):
                lo[s], at[s] = mid[s], (x, float(w @ vg.values))
            else:
                hi[s] = mid[s]
    for a in at:
        if a is not None and a[1] > best_v:
            best_x, best_v = a
    return best_x


def bounded_maximize(
    data: ReplayData,
    template: Policy,
    weights: np.ndarray,
    bounds: Sequence[Bound] = (),
    *,
    normalized: bool = True,
    theta_max: float | None = None,
    floor: float = DEFAULT_FLOOR,
    max_iter: int = 100,
    label: str = "maximise",
    constraint_pessimism: float = 0.0,
) -> MultiResult:
    """Maximise ``weights · R`` subject to ``bounds`` (thesis §4.3.1).

    ``constraint_pessimism`` C: a bound counts as met only by the estimate less C times
    its standard error (:func:`constraint_slack`), in the search, in the choice of its
    start and in the choice of the bound to push.

    If no sampled policy of the class meets every bound, the bounds are taken in the
    order given: with i the first bound that no sampled policy meets together with all
    earlier ones, source i is pushed towards its bound (maximised for ``>=``, minimised
    for ``<=``) subject to the earlier bounds, and the result says so (``phase``, and
    ``details["pushing"]``: the bound pushed, ``None`` when a sampled policy met them all).
    The ascent starts from the best sampled policy that meets the bounds in force, or
    from the edge of their feasible region towards better ones (:func:`boundary_start`).
    """
    sources = data.batch.sources
    bounds = tuple(bounds)
    starts, keys, values, sum_sqs = start_values(data, template, normalized, theta_max)
    slack = constraint_slack(data, constraint_pessimism)

    def meeting(upto: int) -> np.ndarray:
        """Positions in ``keys`` of the starts meeting ``bounds[:upto]``."""
        return np.flatnonzero(_meets_many(values, sum_sqs, bounds[:upto], sources, slack))

    target_w, active, phase = np.asarray(weights, float), bounds, label
    feasible_starts = meeting(len(bounds))
    i = pushed_bound(bounds, values, sources, sum_sqs, slack)
    if i is not None:
        b = bounds[i]
        target_w = np.zeros(len(sources))
        target_w[_index(sources, b.source)] = b.sign
        active = bounds[:i]
        phase = f"seek feasibility: pushing {b} subject to {', '.join(map(str, active)) or 'nothing'}"
        feasible_starts = meeting(i)
    obj = VectorObjective(data, template, normalized, active, theta_max, slack=slack)
    constraints = template.constraints(floor)
    if len(feasible_starts):
        scores = values @ target_w
        j = feasible_starts[np.argmax(scores[feasible_starts])]
        x0 = starts[keys[j]].params
        others = np.ones(len(keys), bool)
        others[feasible_starts] = False
        better = np.flatnonzero(others & (scores > scores[j]))
        if len(better):
            x0 = boundary_start(obj, target_w, constraints, [starts[keys[k]] for k in feasible_starts],
                                values[feasible_starts], [starts[keys[k]] for k in better], values[better])
    else:
        x0 = template.params
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always", ConvergenceWarning)
        res = conjugate_gradient_ascent(obj.scalar(target_w), constraints.project(x0), constraints, max_iter=max_iter)
    for w in caught:
        warnings.warn(w.message, w.category, stacklevel=2)
    best = template.with_params(res.theta)
    est = MixtureEstimator(normalized).estimate(best, data)
    details = {"pushing": None if i is None else str(bounds[i])} if bounds else {}
    if bounds and slack is not None:
        details["constraint_pessimism"] = float(constraint_pessimism)
    out = MultiResult(best, est, "bounded" if bounds else "single", bounds, phase, res.converged, res.message, details)
    if bounds and not out.feasible:
        out = MultiResult(best, est, out.method, bounds, phase, res.converged,
                          "infeasible: no policy found meets every constraint; margins show the best found", details)
    return out


def _meets(values: np.ndarray, bounds: Sequence[Bound], sources: Sequence[str], sum_sq: float = 0.0,
           slack: np.ndarray | None = None) -> bool:
    """Every bound met by ``values``, or, with ``slack``, by the pessimistic values
    R̂ₖ − sign·slackₖ·√Σw̃² (:func:`constraint_slack`; never where Σw̃² is undefined)."""
    return bool(_meets_many(np.asarray(values, float)[None, :], np.array([sum_sq], float), bounds, sources, slack)[0])


def _meets_many(values: np.ndarray, sum_sqs: np.ndarray, bounds: Sequence[Bound], sources: Sequence[str],
                slack: np.ndarray | None = None) -> np.ndarray:
    """:func:`_meets` for many policies at once: ``values`` ``[P, K]``, ``sum_sqs`` ``[P]``
    → ``[P]`` bool."""
    values = np.asarray(values, float).reshape(-1, len(sources))
    ok = np.ones(len(values), bool)
    if not bounds:
        return ok
    if slack is not None:
        q = np.asarray(sum_sqs, float)
        ok &= np.isfinite(q)
        root = np.sqrt(np.maximum(np.where(ok, q, 0.0), 0.0))
    for b in bounds:
        k = _index(sources, b.source)
        v = values[:, k] if slack is None else values[:, k] - b.sign * slack[k] * root
        with np.errstate(invalid="ignore"):
            ok &= b.margin(v) >= 0
    return ok


def constraint_slack(data: ReplayData, pessimism: float) -> np.ndarray | None:
    """``[K]`` C·σ̂ₖ, with σ̂ₖ the standard deviation of the stored returns of source k:
    a bound on source k is then met only when R̂ₖ − C·σ̂ₖ·√Σw̃² ≥ c (``<=``:
    R̂ₖ + C·σ̂ₖ·√Σw̃² ≤ c), the estimate less C times its standard error were the
    returns' spread the same everywhere (σ̂√Σw̃² = σ̂/√ESS; the score of
    :func:`isreplay.learn.final_choice`). Maximising one source subject to bounds on
    others picks, among the policies whose estimates meet them, those whose estimates
    happen to be high, so a policy that meets a bound by its estimate alone misses it
    in truth (fig 5.8, issue 16). ``None`` for C = 0."""
    if not pessimism:
        return None
    r = data.batch.returns
    return pessimism * (r.std(axis=0) if len(r) > 1 else np.zeros(r.shape[1]))


def start_values(
    data: ReplayData, template: Policy, normalized: bool = True, theta_max: float | None = None,
) -> tuple[list[Policy], np.ndarray, np.ndarray, np.ndarray]:
    """The sampled policies that can start a search of ``template``'s class
    (:func:`candidate_starts`) and, for those with a finite estimate (and Σ w̃² ≤
    ``theta_max``): their indices into that list ``[P]``, estimated returns ``[P, K]``
    and Σ w̃² ``[P]``."""
    starts, stored = _candidates(data, template)
    values, sum_sqs = _many_values(starts, data, normalized, stored)
    ok = np.all(np.isfinite(values), axis=1)
    if theta_max is not None:
        with np.errstate(invalid="ignore"):
            ok &= sum_sqs <= theta_max
    keys = np.flatnonzero(ok)
    return starts, keys, values[keys], sum_sqs[keys]


#: Policies scored at once by :func:`_many_values` (an [n, P] block of log-likelihoods).
MANY_CHUNK = 256


def _many_values(policies: Sequence[Policy], data: ReplayData, normalized: bool,
                 stored: Sequence[int] | None = None) -> tuple[np.ndarray, np.ndarray]:
    """:func:`_all_values` of every policy: ``[P, K]`` estimates and ``[P]`` Σ w̃² (NaN
    rows where every weight is zero), from one ``[n, P]`` block of log-likelihoods per
    :data:`MANY_CHUNK` policies (:func:`behaviour_log_likelihoods`: one feature pass
    for many Boltzmann weights, one matrix product for many tables) and its
    :func:`~isreplay.estimators.column_sums`.

    ``stored``: the first ``len(stored)`` policies are ``data.policies[stored]``; where
    the learning loop keeps ``data``'s :class:`~isreplay.estimators.StoredWeights`, those
    are scored from it (two matrix-vector products) instead."""
    n_sources = len(data.batch.sources)
    values, sum_sqs = np.full((len(policies), n_sources), np.nan), np.full(len(policies), np.nan)
    if not policies or data.n_trials == 0:
        return values, sum_sqs
    log_q, returns = data.log_density, data.batch.returns

    def put(at: int, log_scale: np.ndarray, s0: np.ndarray, s1: np.ndarray, s2: np.ndarray) -> None:
        """Rows ``at:`` from weight sums scaled by e^{−log_scale}; degenerate where every
        weight is zero (eq. 2.2 is 0/0, :attr:`WeightSums.degenerate`): left NaN."""
        live = (log_scale != -np.inf) & (s0 != 0.0)
        rows, s0 = at + np.flatnonzero(live), s0[live]
        values[rows] = (s1[live] / s0[:, None] if normalized
                        else np.exp(log_scale[live])[:, None] * s1[live] / data.n_trials)
        sum_sqs[rows] = s2[live] / s0**2

    done = 0
    sw = data._stored_weights
    if stored is not None and len(stored) and sw is not None and (sw.n, sw.p) == (data.n_trials, len(data.policies)):
        got = sw.sums(log_q, returns)
        if got is not None:
            idx = np.asarray(stored, dtype=np.int64)
            s0, s1, s2, log_scale = (a[idx] for a in got)
            put(0, log_scale, s0, s1, s2)
            done = len(idx)
    for start in range(done, len(policies), MANY_CHUNK):
        block = behaviour_log_likelihoods(data.batch, list(policies[start:start + MANY_CHUNK])) - log_q[:, None]
        m, s0, s1, s2 = column_sums(block, returns, second_order=False)
        put(start, m, s0, s1, s2)
    return values, sum_sqs


def pushed_bound(bounds: Sequence[Bound], values: Sequence[np.ndarray], sources: Sequence[str],
                 sum_sqs: Sequence[float] | None = None, slack: np.ndarray | None = None) -> int | None:
    """The bound that §4.3.1 pushes: ``None`` when some sampled policy's estimates
    (``values``, one [K] vector each) meet every bound, else the index i of the first
    bound that no sampled policy meets together with all earlier ones (0 when there
    are none). With ``slack``, met by their pessimistic values (``sum_sqs``: each
    policy's Σw̃²; :func:`_meets`)."""
    bounds = tuple(bounds)
    values = np.asarray(values, float).reshape(-1, len(sources))
    sum_sqs = np.zeros(len(values)) if sum_sqs is None else np.asarray(sum_sqs, float)

    def ok(upto: int) -> bool:
        return bool(_meets_many(values, sum_sqs, bounds[:upto], sources, slack).any())

    if not bounds or ok(len(bounds)):
        return None
    return next(i for i in range(len(bounds)) if not ok(i + 1))


def feasibility_phase(
    data: ReplayData, template: Policy, bounds: Sequence[Bound], normalized: bool = True,
    theta_max: float | None = None, constraint_pessimism: float = 0.0,
) -> int | None:
    """:func:`pushed_bound` on the store's sampled policies: which bound
    :func:`bounded_maximize` would push on ``data`` (``None``: none, it maximises)."""
    _, _, values, sum_sqs = start_values(data, template, normalized, theta_max)
    return pushed_bound(bounds, values, data.batch.sources, sum_sqs, constraint_slack(data, constraint_pessimism))


# --------------------------------------------------------------------------- joint maximisation
def constrained_unit_direction(i: int, grads: np.ndarray, tol: float = 1e-6) -> np.ndarray | None:
    """Δ̄ᵢ: the unit vector maximising v·Δᵢ subject to v·Δⱼ ≥ 0 for every j (fig 4.1 step 4).

    Searches the combinations of active constraints: for each subset S of the other
    gradients, v ∝ Δᵢ − Σ_{j∈S} λⱼ Δⱼ with v·Δⱼ = 0 on S (least squares); a candidate
    is valid when λ ≥ 0 (KKT) and every other constraint holds. Returns ``None`` when no
    direction gains on source i more than ``tol`` |Δᵢ| (a relative threshold, so
    rescaling a source changes nothing; at a Pareto-stationary point, e.g. two
    anti-parallel gradients, the remaining gain is rounding noise).
    """
    gi = grads[i]
    scale = float(np.linalg.norm(gi))
    if scale <= 0 or not np.isfinite(scale):
        return None
    others = [j for j in range(len(grads)) if j != i]
    best, best_val = None, tol * scale  # relative: invariant to rescaling any source
    for r in range(len(others) + 1):
        for subset in itertools.combinations(others, r):
            if subset:
                G = grads[list(subset)]  # [s, d]
                gram = G @ G.T
                try:
                    lam = np.linalg.lstsq(gram, G @ gi, rcond=None)[0]
                except np.linalg.LinAlgError:
                    continue
                if np.any(lam > 1e-12):  # v ∝ gᵢ + μ G with multipliers μ = −λ ≥ 0
                    continue
                v = gi - lam @ G
            else:
                v = gi.copy()
            norm = np.linalg.norm(v)
            if norm <= tol * scale:
                continue
            v = v / norm
            if np.all(grads @ v >= -1e-10 * np.linalg.norm(grads, axis=1)) and v @ gi > best_val:
                best, best_val = v, float(v @ gi)
        if best is not None:
            return best  # the smallest active set that works is optimal (KKT)
    return best


def min_norm_direction(grads: np.ndarray) -> np.ndarray:
    """The minimum-norm point of the gradients' convex hull (Désidéri's MGDA): a direction
    with a non-negative dot product with every gradient (zero at a Pareto-stationary point)."""
    m = len(grads)
    best, best_norm = None, math.inf
    for r in range(1, m + 1):
        for subset in itertools.combinations(range(m), r):
            G = grads[list(subset)]
            # min |Σ c G|² s.t. Σ c = 1 on the affine hull, then check c ≥ 0
            K = np.block([[G @ G.T, np.ones((r, 1))], [np.ones((1, r)), np.zeros((1, 1))]])
            rhs = np.concatenate([np.zeros(r), [1.0]])
            try:
                sol = np.linalg.lstsq(K, rhs, rcond=None)[0]
            except np.linalg.LinAlgError:
                continue
            c = sol[:r]
            if np.any(c < -1e-12):
                continue
            v = c @ G
            n = float(np.linalg.norm(v))
            if n < best_norm:
                best, best_norm = v, n
    return best if best is not None else np.zeros(grads.shape[1])


#: Largest step of the joint climb (fig 4.1's η). 0.5 overshot into the corner of the
#: floor on a covered cooperate store (tests/test_multi.py's, seed 2): the climb stalled at
#: the 0.5/0.5 mixture's (13.9, 14.0) where the cooperative direction gains 0.03 per unit
#: step; with 0.1, 6 of 6 such stores (that one and five built alike from other seeds, a
#: scratch check) reach ≥ 18 on both sources; the test keeps the first.
JOINT_ETA = 0.1


def joint_maximize(
    data: ReplayData,
    template: Policy,
    alpha: Sequence[float],
    beta: Sequence[float] | None = None,
    bounds: Sequence[Bound] = (),
    *,
    normalized: bool = True,
    theta_max: float | None = None,
    floor: float = DEFAULT_FLOOR,
    eta: float = JOINT_ETA,
    eta_min: float = 1e-4,
    max_steps: int = 500,
    grow: float = 2.0,
    componentwise: bool = True,
    rel_tol: float = 1e-9,
) -> MultiResult:
    """The joint maximisation search of thesis fig 4.1 (α-mixture start, β-weighted climb).

    ``eta`` is the largest step (fig 4.1's η); a step that would lower any source is
    halved (step 10) down to ``eta_min``. After an accepted step the step is multiplied
    by ``grow`` again, up to ``eta`` (``grow=1`` keeps fig 4.1's literal rule, where η
    only ever shrinks, so one hard step slows the rest of the climb). ``componentwise``
    estimates the mixture's returns as Σₖ αₖ R̂(θₖ) (see :class:`VectorObjective`).
    A step counts as lowering a source when it loses more than ``rel_tol`` of its value
    and as raising one when it gains more (relative, so rescaling a source changes
    nothing; rounding-level changes decide nothing).
    """
    sources = data.batch.sources
    k = len(sources)
    alpha = np.asarray(alpha, float)
    beta = alpha if beta is None else np.asarray(beta, float)
    for name, w in (("alpha", alpha), ("beta", beta)):
        if w.shape != (k,) or np.any(w < 0) or not np.isclose(w.sum(), 1.0):
            raise PolicyError(f"{name} must be {k} non-negative weights summing to 1, got {w.tolist()}")
    # step 1: each source alone (under the bounds, if any)
    optima = []
    for i in range(k):
        e = np.zeros(k)
        e[i] = 1.0
        optima.append(bounded_maximize(data, template, e, bounds, normalized=normalized, theta_max=theta_max, floor=floor).policy)
    # step 2: the α-mixture
    mix = MixturePolicy(optima, alpha)
    obj = VectorObjective(data, mix, normalized, tuple(bounds), theta_max, componentwise)
    c = mix.constraints(floor)
    box = _box_mask(c)
    phi = c.project(mix.params)
    vg = obj.values(phi)
    if vg is None:
        raise EstimationError("the mixture of the individual optima has no estimate (every weight is zero)")
    steps, message = 0, "step size fell below its minimum"
    start_values = vg.values.copy()
    eta_max, n_eval = eta, 1
    while steps < max_steps:
        # step 3: gradients, projected on one common subspace of feasible directions:
        # sum-to-one always; a reached floor starts active only if every source pushes
        # against it, and becomes active when the combined direction would cross it
        at_low, at_high = phi <= c.low + 1e-12, box & (phi >= c.high - 1e-12)
        active = np.logical_and.reduce([_update_active(phi, g, c, box) for g in vg.grads])
        while True:
            grads = project_directions(vg.grads, active, c)
            # step 4-5: the constrained unit directions Δ̄ᵢ
            dirs = [constrained_unit_direction(i, grads) for i in range(k)]
            if any(d is None for d, b in zip(dirs, beta) if b > 0):
                delta = None
                break
            delta = sum(b * d for b, d in zip(beta, dirs) if d is not None)
            outward = np.where(at_low, -delta, np.where(at_high, delta, 0.0))
            crossing = ~active & (outward > 1e-12)
            if not crossing.any():
                break
            active[np.flatnonzero(crossing)[np.argmax(outward[crossing])]] = True
        if delta is None:
            message = "no direction improves every source (local joint optimum)"
            break
        norm = float(np.linalg.norm(delta))
        if norm < 1e-12:  # step 6
            message = "the combined direction is zero"
            break
        delta /= norm  # step 7
        moved = False
        while eta >= eta_min:  # steps 8-10
            cand = c.project(phi + eta * delta)
            cvg = obj.values(cand, need_grad=False)
            n_eval += 1
            tol = rel_tol * np.abs(vg.values)  # relative: invariant to rescaling a source
            if obj.feasible(cvg) and np.all(cvg.values >= vg.values - tol) and np.any(cvg.values > vg.values + tol):
                cvg = obj.values(cand)
                n_eval += 1
                if obj.feasible(cvg):
                    phi, vg, moved = cand, cvg, True
                    break
            eta /= 2
        if not moved:
            break
        steps += 1
        eta = min(eta * grow, eta_max)
    else:
        message = f"stopped after max_steps = {max_steps} climb steps"
    best = mix.with_params(phi)
    est = MixtureEstimator(normalized).estimate(best, data)
    details = {"alpha": alpha.tolist(), "beta": beta.tolist(), "climb_steps": steps, "evaluations": n_eval,
               "componentwise": componentwise,
               "start_values": dict(zip(sources, map(float, start_values))),
               "values": dict(zip(sources, map(float, vg.values)))}
    return MultiResult(best, est, "joint", tuple(bounds), "maximise", True, message, details)


def mixture_of_optima(
    data: ReplayData, template: Policy, alpha: Sequence[float], bounds: Sequence[Bound] = (), *,
    normalized: bool = True, theta_max: float | None = None, floor: float = DEFAULT_FLOOR,
) -> MultiResult:
    """Baseline of fig 4.3: the α-mixture of the individually optimal policies."""
    k = len(data.batch.sources)
    optima = []
    for i in range(k):
        e = np.zeros(k)
        e[i] = 1.0
        optima.append(bounded_maximize(data, template, e, bounds, normalized=normalized, theta_max=theta_max, floor=floor).policy)
    mix = MixturePolicy(optima, np.asarray(alpha, float))
    est = MixtureEstimator(normalized).estimate(mix, data)
    return MultiResult(mix, est, "mixture", tuple(bounds), details={"alpha": list(map(float, alpha))})


def weighted_sum_maximize(
    data: ReplayData, template: Policy, weights: Sequence[float], bounds: Sequence[Bound] = (), **kw
) -> MultiResult:
    """Baseline of fig 4.3: maximise Σ wᵢ Rᵢ (sensitive to reward restructuring)."""
    res = bounded_maximize(data, template, np.asarray(weights, float), bounds, label="maximise weighted sum", **kw)
    return MultiResult(res.policy, res.estimate, "sum", res.bounds, res.phase, res.converged, res.message,
                       {**res.details, "weights": list(map(float, weights))})


# --------------------------------------------------------------------------- one entry point
METHODS = ("single", "joint", "sum", "mixture")


def choose_policy(
    data: ReplayData,
    template: Policy,
    *,
    method: str = "single",
    maximize: int = 0,
    weights: Sequence[float] | None = None,
    beta: Sequence[float] | None = None,
    bounds: Sequence[Bound] = (),
    normalized: bool = True,
    theta_max: float | None = None,
    floor: float = DEFAULT_FLOOR,
    constraint_pessimism: float = 0.0,
) -> MultiResult:
    """The policy chosen by one of the chapter-4 methods on the current estimates.

    ``single``: maximise source ``maximize`` (bounded by ``bounds``); ``joint``: fig 4.1
    with α = ``weights`` and β = ``beta`` (default α); ``sum``: maximise Σ wᵢ Rᵢ;
    ``mixture``: the α-mixture of the individually optimal policies.
    """
    k = len(data.batch.sources)
    kw = dict(normalized=normalized, theta_max=theta_max, floor=floor)
    if constraint_pessimism and method not in ("single", "sum"):
        raise PolicyError(f"constraint pessimism applies to bounded single-source or weighted-sum search, not {method!r}")
    if method == "single":
        e = np.zeros(k)
        e[maximize] = 1.0
        return bounded_maximize(data, template, e, bounds, constraint_pessimism=constraint_pessimism, **kw)
    if weights is None:
        raise PolicyError(f"method {method!r} needs weights over the {k} sources")
    w = np.asarray(weights, float)
    if w.shape != (k,) or np.any(w < 0) or w.sum() <= 0:
        raise PolicyError(f"weights must be {k} non-negative numbers, got {list(weights)}")
    if method == "sum":
        return weighted_sum_maximize(data, template, w, bounds, constraint_pessimism=constraint_pessimism, **kw)
    w = w / w.sum()
    if method == "mixture":
        return mixture_of_optima(data, template, w, bounds, **kw)
    if method == "joint":
        b = None if beta is None else np.asarray(beta, float) / np.sum(beta)
        return joint_maximize(data, template, w, b, bounds, **kw)
    raise PolicyError(f"unknown method {method!r} (choose from {', '.join(METHODS)})")


# --------------------------------------------------------------------------- fronts
def pareto_mask(points: np.ndarray) -> np.ndarray:
    """True for the points no other point dominates (≥ on every source, > on one)."""
    p = np.asarray(points, float)
    keep = np.ones(len(p), dtype=bool)
    for i in range(len(p)):
        dominated = np.all(p >= p[i], axis=1) & np.any(p > p[i], axis=1)
        keep[i] = not dominated.any()
    return keep


def hypervolume(points: np.ndarray, reference: np.ndarray) -> float:
    """The volume dominated by ``points`` and bounded below by ``reference`` (maximisation).

    Exact, by recursive slicing along the last objective (fine for the few points of a
    frontier sweep). Points not above the reference on every source add nothing.
    """
    p = np.asarray(points, float)
    r = np.asarray(reference, float)
    p = p[np.all(p > r, axis=1)]
    if len(p) == 0:
        return 0.0
    if p.shape[1] == 1:
        return float(p[:, 0].max() - r[0])
    p = p[pareto_mask(p)]
    order = np.argsort(-p[:, -1])
    p = p[order]
    vol = 0.0
    for i in range(len(p)):
        top = p[i, -1]
        bottom = p[i + 1, -1] if i + 1 < len(p) else r[-1]
        if top > bottom:
            vol += (top - bottom) * hypervolume(p[: i + 1, :-1], r[:-1])
    return vol
