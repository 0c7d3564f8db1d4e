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
"""

from __future__ import annotations

import itertools
from dataclasses import dataclass, field
from typing import Callable, Sequence

import numpy as np

from isreplay.errors import PolicyError
from isreplay.estimators import MixtureEstimator, ReplayData
from isreplay.multi import Bound, MultiResult, choose_policy, hypervolume, pareto_mask
from isreplay.policies import Policy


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
            "points": [vars(p).copy() for p in self.points],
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
    **choose_kw,
) -> Frontier:
    """Choose a policy for each setting (kwargs of :func:`choose_policy`) and judge it."""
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
        ))
        if progress is not None:
            progress(i + 1)
    return front.finish(reference)
