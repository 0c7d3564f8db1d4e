"""Trade-off frontiers: sweep a constraint level or the source weights (thesis figs 4.3, 4.5).

Each point of a sweep is a policy chosen on the current estimates (bounded, joint,
weighted-sum or mixture maximisation, :mod:`isreplay.multi`) and then judged by the
truth: exact evaluation on a finite world, or Monte Carlo evaluation. The front marks
dominated points and reports the hypervolume of the judged points above a stated
reference point (the multi-objective RL literature's metric).

Each point also carries the mean importance weight of its policy over the store,
w̄ = (1/n) Σᵢ wᵢ (:func:`mean_weight`): near 1 when the trials cover what the policy
does, far below 1 when it puts most of its probability on histories no trial resembles,
so that its estimate describes only the part of its behaviour the store has seen.

Against a known front (MO-Gymnasium's ``pareto_front``): :func:`convex_hull_hypervolume`
(what expected-value methods over stochastic policies can reach at best),
:func:`epsilon_shortfall` and :func:`recovered` (which known points a front found).

With a confidence level, each point also carries per-source intervals on its estimate
(:func:`point_interval`): the interval ``estimate --ci`` gives for its policy, except
for a jointly chosen mixture under eq. 2.2, whose estimate is the componentwise
Σₖ αₖ R̂(θₖ) (thesis §4.2.1): its resampling intervals resample that combination
(:func:`componentwise_stats`), so that the interval belongs to the number shown.
"""

from __future__ import annotations

import itertools
from dataclasses import dataclass, field
from typing import Callable, Sequence

import numpy as np

from isreplay.errors import PolicyError
from isreplay.estimators import MixtureEstimator, ReplayData
from isreplay.multi import Bound, MultiResult, choose_policy, hypervolume, pareto_mask
from isreplay.policies import MixturePolicy, Policy


def parse_sweep(text: str) -> tuple[str, str, np.ndarray]:
    """``'SOURCE>=lo:hi:n'`` → (source, op, levels)."""
    try:
        head, grid = text.rsplit("=", 1)
        op = head[-1] + "="
        source = head[:-1]
        lo, hi, n = grid.split(":")
        levels = np.linspace(float(lo), float(hi), int(n))
        Bound.parse(f"{source}{op}0")
    except (ValueError, PolicyError):
        raise PolicyError(f"sweep {text!r} must look like 'SOURCE>=lo:hi:n' or 'SOURCE<=lo:hi:n'") from None
    if len(levels) < 1:
        raise PolicyError("a sweep needs at least one level")
    return source, op, levels


@dataclass
class FrontierPoint:
    label: str
    setting: dict
    estimate: dict[str, float]
    judged: dict[str, float]
    judged_stderr: dict[str, float] | None
    feasible: bool
    policy: dict
    dominated: bool = False
    #: w̄ = (1/n) Σ wᵢ of the policy over the store (:func:`mean_weight`); None when not computed
    mean_weight: float | None = None
    #: the estimate's intervals (:func:`point_interval`): level, method, reliable, notes and
    #: ``sources[s] = {"ci_low", "ci_high"}``; None without a confidence level
    ci: dict | None = None


@dataclass
class Frontier:
    sources: tuple[str, ...]
    points: list[FrontierPoint] = field(default_factory=list)
    judge: str = "exact"
    reference: np.ndarray | None = None
    hypervolume: float = float("nan")

    def finish(self, reference: Sequence[float] | None = None) -> "Frontier":
        vals = np.array([[p.judged[s] for s in self.sources] for p in self.points])
        mask = pareto_mask(vals)
        for p, keep in zip(self.points, mask):
            p.dominated = not bool(keep)
        if reference is None:  # default: 10% of each source's range below its worst judged value
            lo, hi = vals.min(axis=0), vals.max(axis=0)
            reference = lo - 0.1 * np.where(hi > lo, hi - lo, 1.0)
        self.reference = np.asarray(reference, float)
        self.hypervolume = hypervolume(vals, self.reference)
        return self

    def to_dict(self) -> dict:
        return {
            "sources": list(self.sources),
            "judge": self.judge,
            "reference_point": None if self.reference is None else self.reference.tolist(),
            "hypervolume": self.hypervolume,
            "points": [{k: v for k, v in vars(p).items() if k != "ci" or v is not None} for p in self.points],
        }


def mean_weight(policy: Policy, data: ReplayData) -> float:
    """w̄ = (1/n) Σᵢ A(hᵢ, π)/p̄(hᵢ): thesis eq. 2.1 with every return set to 1.

    Its expectation is 1 for any policy whose histories the behaviour policies can
    produce (Σ_h p̄(h) · π(h)/p̄(h) = 1). Far below 1 it says that most of π's probability
    lies on histories that no stored trial resembles: the normalised estimate (eq. 2.2)
    then describes only the part of π's behaviour the store has seen. Far above 1 it
    rests on a few trials with large weights (see the effective sample size).
    """
    sums = MixtureEstimator(normalized=False).weight_sums(policy, data)
    if sums.m == -np.inf or sums.n == 0:
        return 0.0
    return float(np.exp(sums.m) * sums.s0 / sums.n)


# --------------------------------------------------------------------------- intervals
#: the smallest mixture weight αₖ whose component's weight concentration makes a
#: componentwise interval unreliable (joint search floors α at 0.001)
MIN_JUDGED_ALPHA = 0.01


def componentwise_stats(
    log_targets: np.ndarray, alphas: np.ndarray, log_density: np.ndarray, counts: np.ndarray, returns: np.ndarray,
):
    """Σₖ αₖ R̂_b(θₖ) (eq. 2.2 per component, thesis §4.2.1) and its delta-method standard
    error on each resample b (:class:`~isreplay.intervals.WeightedStats`).

    With w̃_bik = c_bi A(hⁱ, θₖ)/p̄*_b(hⁱ) / Σ_j c_bj A(hʲ, θₖ)/p̄*_b(hʲ) per unit multiplicity,
    the combination's influence of trial i is φ_bi = Σₖ αₖ w̃_bik (Rⁱ − R̂_b(θₖ)) and
    se_b² = Σᵢ c_bi φ_bi²; with one component this is the standard error of
    :func:`~isreplay.intervals.weighted_estimates` (Σ c w̃² (R − R̂)²). ``log_targets`` is
    ``[C, n]``, ``log_density`` and ``counts`` ``[B, n]``, ``returns`` ``[n, S]``; ``ess`` is
    the smallest component's (Σ c w)²/Σ c w². A resample where a component with αₖ > 0
    has no positive weight has ``nan`` values.
    """
    from isreplay.intervals import WeightedStats

    counts = np.atleast_2d(counts)
    n_b, n_s = counts.shape[0], returns.shape[1]
    values = np.zeros((n_b, n_s))
    infl = np.zeros((n_b, counts.shape[1], n_s))
    ess = np.full(n_b, np.inf)
    for lt, a in zip(np.atleast_2d(log_targets), np.asarray(alphas, float)):
        if a == 0:
            continue
        with np.errstate(invalid="ignore"):
            lw = np.where(counts > 0, lt[None, :] - log_density, -np.inf)
        m = lw.max(axis=1)
        e = np.exp(lw - np.where(np.isfinite(m), m, 0.0)[:, None])
        ce = counts * e
        s0 = ce.sum(axis=1)
        with np.errstate(invalid="ignore", divide="ignore"):
            v = (ce @ returns) / s0[:, None]
            wt = e / s0[:, None]
            ess = np.minimum(ess, np.where(s0 > 0, s0**2 / (ce * e).sum(axis=1), 0.0))
        values += a * v
        infl += a * wt[:, :, None] * (returns[None, :, :] - v[:, None, :])
    se = np.sqrt(np.einsum("bi,bis->bs", counts, infl**2))
    return WeightedStats(values, np.where(np.isnan(values), np.nan, se), ess)


def componentwise_interval(
    mixture: MixturePolicy, data: ReplayData, *, level: float, method: str, return_range=None,
    n_resamples: int | None = None, seed: int | None = 0,
):
    """The interval (:class:`~isreplay.intervals.Interval`) of the componentwise estimate
    Σₖ αₖ R̂(θₖ) of a mixture under eq. 2.2, by the resampling methods of
    :func:`~isreplay.intervals.confidence_intervals` (each resample's mixture
    denominators recomputed, all components on the same resamples, with the same
    draws as that function) or ``normal``. Unreliable when any component with
    αₖ ≥ :data:`MIN_JUDGED_ALPHA` is (:func:`~isreplay.intervals.reliability_notes`): a
    lighter one moves the estimate by at most αₖ times the return range."""
    from scipy.special import ndtri

    from isreplay.intervals import (
        BOOTSTRAP_BLOCK_ELEMENTS, DEFAULT_BOOTSTRAP, DEFAULT_RESAMPLES, Interval, IntervalInputs, bca_interval, check_level,
        check_return_range, jackknife_estimates, m_out_of_n, pareto_khat, percentile_interval, reliability_notes,
        resample_counts, studentized_interval,
    )

    level = check_level(level)
    method = DEFAULT_BOOTSTRAP if method == "bootstrap" else method
    if method not in ("m-out-of-n", "percentile", "studentized", "bca", "normal"):
        raise PolicyError(f"the componentwise interval is a resampling or normal interval, not {method!r}")
    n_resamples = DEFAULT_RESAMPLES if n_resamples is None else int(n_resamples)
    rr = check_return_range(return_range, len(data.batch.sources))
    inputs = IntervalInputs.from_data(data)
    alphas = np.asarray(mixture.weights, float)
    lts = np.stack([np.asarray(c.log_likelihood(data.batch), float) for c in mixture.components])
    ones = np.ones((1, inputs.n))
    base = inputs.log_density(ones)
    full = componentwise_stats(lts, alphas, base, ones, inputs.returns)
    theta, se = full.values[0], full.stderr[0]
    notes: list[str] = []
    for k, (comp, a) in enumerate(zip(mixture.components, alphas)):
        if a >= MIN_JUDGED_ALPHA:
            est = MixtureEstimator(True).estimate(comp, data)
            why = reliability_notes(est, pareto_khat(lts[k] - base[0]), inputs.n)
            notes.extend(f"component {k} (α = {a:.3g}): {w.removeprefix('the interval is unreliable: ')}"
                         for w in why)
    if notes:
        notes.insert(0, "the interval is unreliable: a component of the mixture rests on a few trials")
    alpha = 1.0 - level
    if not np.isfinite(theta).all():
        nan = np.full(len(theta), np.nan)
        return Interval(method, level, nan, nan.copy(), False, tuple(notes) + (
            "no interval: every importance weight of a component is zero",), rr)
    if method == "normal":
        z = ndtri(1 - alpha / 2)
        lo, hi = theta - z * se, theta + z * se
    else:
        rng = np.random.default_rng(seed)
        m = m_out_of_n(inputs.n) if method == "m-out-of-n" else None
        block = max(1, BOOTSTRAP_BLOCK_ELEMENTS // max(inputs.n * max(inputs.log_lik.shape[1], 1), 1))
        parts = []
        for start in range(0, n_resamples, block):
            counts = resample_counts(inputs.n, min(block, n_resamples - start), rng, m)
            parts.append(componentwise_stats(lts, alphas, inputs.log_density(counts), counts, inputs.returns))
        boot_v = np.concatenate([q.values for q in parts])
        boot_se = np.concatenate([q.stderr for q in parts])
        dropped = int(np.isnan(boot_v[:, 0]).sum())
        if dropped:
            notes.append(f"{dropped} of {n_resamples} resamples held no trial a component could produce and were "
                         "left out")
        if method == "percentile":
            lo, hi = percentile_interval(boot_v, alpha)
        elif method in ("studentized", "m-out-of-n"):
            lo, hi = studentized_interval(theta, se, boot_v, boot_se, alpha)
        else:
            jack = sum(a * jackknife_estimates(inputs.log_lik, inputs.policy_of, lt, inputs.returns, True, inputs.fixed)
                       for lt, a in zip(lts, alphas) if a > 0)
            lo, hi = bca_interval(theta, boot_v, jack, alpha)
    if rr is not None:
        lo, hi = np.maximum(lo, rr[:, 0]), np.minimum(hi, rr[:, 1])
    return Interval(method, level, np.asarray(lo, float), np.asarray(hi, float),
                    reliable=not any(n.startswith("the interval is unreliable") for n in notes),
                    notes=tuple(notes), return_range=rr)


def point_interval(
    policy: Policy, data: ReplayData, *, level: float, method: str = "bootstrap", normalized: bool = True,
    return_range=None, componentwise: bool = False, n_resamples: int | None = None, seed: int | None = 0,
) -> dict:
    """A frontier point's intervals: ``{"level", "method", "reliable", "notes", "sources":
    {s: {"ci_low", "ci_high"}}}`` (``None`` where a method gives no such side).

    The interval of ``estimate --ci`` for ``policy``
    (:func:`~isreplay.intervals.confidence_intervals`, seed ``seed``), except for a
    ``componentwise`` mixture under eq. 2.2 with a resampling or normal method:
    :func:`componentwise_interval`, the interval of the estimate the point shows. (Under
    eq. 2.1 the componentwise estimate is the mixture's own, and HCOPE or
    Bernstein bounds bound the mixture's true return Σₖ αₖ R(θₖ) directly.)
    """
    from isreplay.intervals import DEFAULT_RESAMPLES, confidence_intervals

    if componentwise and normalized and isinstance(policy, MixturePolicy) and method not in ("hcope", "bernstein"):
        iv = componentwise_interval(policy, data, level=level, method=method, return_range=return_range,
                                    n_resamples=n_resamples, seed=seed)
    else:
        est = MixtureEstimator(normalized).estimate(policy, data)
        iv = confidence_intervals(policy, data, level=level, method=method, normalized=normalized,
                                  return_range=return_range, estimate=est,
                                  n_resamples=DEFAULT_RESAMPLES if n_resamples is None else n_resamples, seed=seed)

    def num(v) -> float | None:
        v = float(v)
        return v if np.isfinite(v) else None

    return {"level": iv.level, "method": iv.method, "reliable": bool(iv.reliable), "notes": list(iv.notes),
            "sources": {s: {"ci_low": num(iv.low[k]), "ci_high": num(iv.high[k])}
                        for k, s in enumerate(data.batch.sources)}}


def simplex_weights(k: int, n: int) -> np.ndarray:
    """The weight vectors ``[m, k]`` of a k-source weight sweep with n settings per axis.

    Every w with entries wᵢ ∈ {0, 1/(n−1), …, 1} and Σ wᵢ = 1, m = C(n + k − 2, k − 1)
    of them, ordered by w₀, then w₁, …; the last entry is 1 − Σ of the others. For
    k = 2 these are the pairs (w, 1 − w), w = ``np.linspace(0, 1, n)``.
    """
    if k < 1 or n < 2:
        raise PolicyError(f"a weight sweep needs k >= 1 sources and n >= 2 settings, got k={k}, n={n}")
    grid = np.linspace(0.0, 1.0, n)
    rows = []
    for counts in itertools.product(range(n), repeat=k - 1):
        if sum(counts) <= n - 1:
            head = [float(grid[c]) for c in counts]
            rows.append(head + [1.0 - sum(head)])
    return np.array(sorted(rows), dtype=float).reshape(-1, k)


def _clipped_segment_area(a: float, ya: float, b: float, yb: float, floor: float) -> float:
    """∫ₐᵇ max(y(x) − floor, 0) dx for y linear from (a, ya) to (b, yb)."""
    if b <= a:
        return 0.0
    da, db = ya - floor, yb - floor
    if da >= 0 and db >= 0:
        return 0.5 * (da + db) * (b - a)
    if da <= 0 and db <= 0:
        return 0.0
    cross = a + (b - a) * da / (da - db)  # where y(x) = floor
    return 0.5 * da * (cross - a) if da > 0 else 0.5 * db * (b - cross)


def convex_hull_hypervolume(points: np.ndarray, reference: Sequence[float], resolution: int = 20) -> float:
    """The hypervolume (above ``reference``) of the region dominated by the convex hull of ``points``.

    Expected-value methods over stochastic policies (a policy that randomises between
    two routes, or a mixture) reach any convex combination of achievable return vectors,
    so this is what they can reach at best. Two sources: exact, by integrating the
    upper hull's piecewise-linear boundary f over the first source,
    ∫ max(f(x) − r₂, 0) dx from x = r₁ (f is the second source of the Pareto point with
    the smallest first source to the left of it). More sources: a lower bound, the
    hypervolume of the mixtures of the Pareto points on a simplex lattice with
    ``resolution`` steps (exact as ``resolution`` grows).
    """
    p = np.asarray(points, float)
    r = np.asarray(reference, float)
    if p.ndim != 2 or p.shape[1] != len(r) or len(p) == 0:
        raise PolicyError(f"points must be [n, {len(r)}] for a {len(r)}-source reference, got shape {list(p.shape)}")
    p = np.unique(p[pareto_mask(p)], axis=0)
    if p.shape[1] == 1:
        return float(max(p[:, 0].max() - r[0], 0.0))
    if p.shape[1] > 2:
        mix = simplex_weights(len(p), resolution + 1) @ p if len(p) > 1 else p
        return hypervolume(mix, r)
    p = p[np.argsort(p[:, 0])]  # first source up, second down
    hull: list[np.ndarray] = []
    for q in p:  # the upper (concave) chain
        while len(hull) >= 2:
            (x1, y1), (x2, y2) = hull[-2], hull[-1]
            if (x2 - x1) * (q[1] - y1) - (y2 - y1) * (q[0] - x1) >= 0:
                hull.pop()  # hull[-1] lies on or below the segment hull[-2] → q
            else:
                break
        hull.append(q)
    area = 0.0
    x0, y0 = hull[0]
    if x0 > r[0]:
        area += (x0 - r[0]) * max(y0 - r[1], 0.0)
    for (a, ya), (b, yb) in zip(hull[:-1], hull[1:]):
        if b <= r[0]:
            continue
        if a < r[0]:
            ya = ya + (yb - ya) * (r[0] - a) / (b - a)
            a = r[0]
        area += _clipped_segment_area(a, ya, b, yb, r[1])
    return float(area)


def epsilon_shortfall(found: np.ndarray, known: np.ndarray, scale: Sequence[float] | None = None) -> np.ndarray:
    """For each known point q, min over the found points p of maxᵢ (qᵢ − pᵢ)/scaleᵢ.

    The additive ε-indicator of each known point: the found front ε-dominates q at
    ε = that value (≤ 0 when some found point weakly dominates q). ``scale``
    defaults to each source's range over the known points (1 where it is zero).
    """
    f = np.asarray(found, float)
    q = np.asarray(known, float)
    if scale is None:
        span = q.max(axis=0) - q.min(axis=0)
        scale = np.where(span > 0, span, 1.0)
    scale = np.asarray(scale, float)
    if len(f) == 0:
        return np.full(len(q), np.inf)
    gaps = ((q[:, None, :] - f[None, :, :]) / scale).max(axis=2)  # [known, found]
    return gaps.min(axis=1)


def recovered(found: np.ndarray, known: np.ndarray, tol: float = 0.025, scale: Sequence[float] | None = None) -> np.ndarray:
    """Which known points the found ones recover: ε-shortfall ≤ ``tol`` (default 2.5 % of each source's range)."""
    return epsilon_shortfall(found, known, scale) <= tol


def _search_values(r: MultiResult, sources: Sequence[str]) -> dict[str, float]:
    """The estimate the search chose the policy by: for joint maximisation of a mixture,
    Σₖ αₖ R̂(θₖ) (its ``details["values"]``, thesis §4.2.1), not the normalised estimate
    of the mixture as one policy, which weights each component by the sum of its
    importance weights (a component with α = 0.001 can dominate it); else the estimate."""
    values = r.details.get("values") if r.details.get("componentwise") else None
    if values is not None:
        return {s: float(values[s]) for s in sources}
    return {s: r.estimate.sources[s].value for s in sources}


def sweep(
    data: ReplayData,
    template: Policy,
    settings: Sequence[dict],
    judge: Callable[[Policy], tuple[np.ndarray, np.ndarray | None]],
    *,
    judge_name: str = "exact",
    reference: Sequence[float] | None = None,
    progress: Callable[[int], None] | None = None,
    interval: Callable[[MultiResult], dict] | None = None,
    **choose_kw,
) -> Frontier:
    """Choose a policy for each setting (kwargs of :func:`choose_policy`) and judge it;
    ``interval(result)`` (e.g. :func:`point_interval`) gives each point its ``ci``."""
    sources = data.batch.sources
    front = Frontier(tuple(sources), judge=judge_name)
    for i, setting in enumerate(settings):
        kw = {**choose_kw, **setting}
        r: MultiResult = choose_policy(data, template, **kw)
        value, err = judge(r.policy)
        label = ", ".join(str(b) for b in kw.get("bounds", ())) or f"weights {list(map(float, kw.get('weights') or []))}"
        front.points.append(FrontierPoint(
            label=label,
            setting={k: ([str(b) for b in v] if k == "bounds" else (list(map(float, v)) if isinstance(v, (list, tuple, np.ndarray)) else v))
                     for k, v in setting.items()},
            estimate=_search_values(r, sources),
            judged={s: float(value[k]) for k, s in enumerate(sources)},
            judged_stderr=None if err is None else {s: float(err[k]) for k, s in enumerate(sources)},
            feasible=r.feasible,
            policy=r.policy.to_spec(),
            mean_weight=mean_weight(r.policy, data),
            ci=None if interval is None else interval(r),
        ))
        if progress is not None:
            progress(i + 1)
    return front.finish(reference)
