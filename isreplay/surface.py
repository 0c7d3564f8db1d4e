"""Estimated return surfaces over one or two policy parameters (thesis figs 2.3/2.4, 3.6/3.7).

A surface fixes a template policy and varies one or two entries of its flat parameter
vector θ over a grid (:class:`Axis`). At every grid point it reports the importance
sampling estimate of each source's return (eq. 2.2, or eq. 2.1), the variance proxy
Σ w̃² of thesis §3.3, the effective sample size, and — on a finite world — the exact
return, so that the estimate's landscape can be compared with the truth.

Varying a coordinate of a simplex block (a row of a table, a distribution of a
controller) keeps the block a distribution: the other entries of the block are
rescaled proportionally to fill the remaining mass (for a 2-entry block, the other
entry is 1 − value). Coordinates of a box (Boltzmann weights) are just set.

With ``ci`` a level, every grid point also gets the confidence interval of each
source's estimate (:func:`isreplay.intervals.confidence_intervals`, the same call,
seed and resamples as ``estimate --ci`` at that policy) and a mark of whether the
interval can be trusted (low ESS, weight concentration, a heavy Pareto tail). The
resampling methods cost about ``resamples × n × K`` operations per grid point (n trials,
K distinct behaviour policies) against ``n`` for the estimate alone: the surface's
intervals take roughly as long as ``resamples`` surfaces without them.
"""

from __future__ import annotations

import csv
import dataclasses
import re
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable, Sequence

import numpy as np

from isreplay.errors import EstimationError, PolicyError
from isreplay.estimators import DEFAULT_BLOCK_ELEMENTS, Estimate, ReplayData, SourceEstimate, WeightSums
from isreplay.policies.base import Policy

_MASS_TOL = 1e-9


# --------------------------------------------------------------------------- axes
@dataclass(frozen=True, eq=False)
class Axis:
    """One varied coordinate: θ[``index``] takes each of ``values``; ``label`` names it in plots."""

    index: int
    values: np.ndarray
    label: str = ""

    def __post_init__(self) -> None:
        if isinstance(self.index, bool) or not isinstance(self.index, (int, np.integer)) or self.index < 0:
            raise PolicyError(f"an axis index must be a non-negative integer, got {self.index!r}")
        v = np.array(self.values, dtype=float).ravel()
        if v.size == 0 or not np.all(np.isfinite(v)):
            raise PolicyError(f"axis {self.label or self.index} needs a non-empty vector of finite values")
        v.setflags(write=False)
        object.__setattr__(self, "index", int(self.index))
        object.__setattr__(self, "values", v)
        object.__setattr__(self, "label", self.label or f"θ[{self.index}]")

    def to_dict(self) -> dict:
        return {"index": self.index, "label": self.label, "values": self.values.tolist()}


def _block_of(template: Policy) -> dict[int, tuple[int, int]]:
    """Coordinate → the (start, stop) simplex block it belongs to."""
    out = {}
    for s, e in template.constraints().blocks:
        for i in range(s, e):
            out[i] = (s, e)
    return out


def set_coordinates(theta: np.ndarray, blocks: dict[int, tuple[int, int]], indices: Sequence[int], values: Sequence[float]) -> np.ndarray | None:
    """θ with θ[indices] = values, each touched simplex block refilled to sum to 1.

    In a block, the coordinates not set keep their proportions and share the mass
    1 − Σ(set values) (equally if they were all zero). Returns ``None`` when a block
    cannot be a distribution (set values summing past 1, or every coordinate of a block
    set to values that do not sum to 1).
    """
    out = np.array(theta, dtype=float)
    for i, v in zip(indices, values):
        out[i] = v
    touched = {blocks[i] for i in indices if i in blocks}
    for s, e in touched:
        fixed = [i for i in indices if s <= i < e]
        free = [i for i in range(s, e) if i not in fixed]
        mass = 1.0 - sum(out[i] for i in fixed)
        if any(out[i] < -_MASS_TOL for i in fixed) or mass < -_MASS_TOL:
            return None
        if not free:
            if abs(mass) > 1e-6:
                return None
            continue
        mass = max(mass, 0.0)
        base = np.asarray(theta, dtype=float)[free]
        total = base.sum()
        out[free] = base * (mass / total) if total > 0 else mass / len(free)
        out[s:e] = np.clip(out[s:e], 0.0, 1.0)
    return out


# --------------------------------------------------------------------------- parsing
_VARY = re.compile(r"^\s*([A-Za-z_]\w*)\s*((?:\[\s*-?\d+\s*\]\s*)+)=\s*([^:=]+):([^:=]+):([^:=]+?)\s*$")


def _param_layout(template: Policy) -> dict[str, tuple[int, tuple[int, ...]]]:
    """Name → (offset in θ, shape) of the named parameter arrays of each policy class."""
    kind = getattr(template, "kind", None)
    spec = template.to_spec()
    if kind == "tabular":
        names = ["probs"]
    elif kind == "boltzmann":
        names = ["weights"]
    elif kind == "fsc":
        names = ["action_probs", "memory_probs", "initial_memory"]
    else:
        names = []
    layout, offset = {}, 0
    for name in names:
        arr = np.asarray(spec[name], dtype=float)
        layout[name] = (offset, arr.shape)
        offset += arr.size
    if kind == "mixture":
        w = np.asarray(spec["weights"], dtype=float)
        layout["weights"] = (template.n_params - w.size, w.shape)
    theta = template.params
    for name, (off, shape) in layout.items():  # guard against a class changing its θ layout
        size = int(np.prod(shape))
        if not np.allclose(np.ravel(spec[name]), theta[off : off + size]):
            raise PolicyError(f"cannot map {name!r} of a {kind} policy onto its parameter vector; use theta[k]")
    return layout


def _label(kind: str | None, name: str, idx: tuple[int, ...]) -> str:
    if kind == "tabular" and name == "probs":
        return f"P(a={idx[1]} | x={idx[0]})"
    if kind == "fsc" and name == "action_probs":
        return f"π_a(a={idx[2]} | x={idx[0]}, m={idx[1]})"
    if kind == "fsc" and name == "memory_probs":
        return f"π_m(m'={idx[2]} | x={idx[0]}, m={idx[1]})"
    if kind == "fsc" and name == "initial_memory":
        return f"p(m₀={idx[0]})"
    if name == "weights":
        return f"{'α' if kind == 'mixture' else 'w'}[{idx[0]}]"
    return f"θ[{idx[0]}]"


def parse_vary(spec: str, template: Policy) -> Axis:
    """An :class:`Axis` from a string ``NAME[i][j]...=lo:hi:n`` (n evenly spaced values).

    Names: tabular ``probs[x][a]``; Boltzmann ``weights[i]``; finite-state controller
    ``action_probs[x][m][a]``, ``memory_probs[x][m][m']``, ``initial_memory[m]``;
    mixture ``weights[k]``; any class ``theta[k]`` (the flat index). Probabilities must
    lie in [0, 1].

    Raises:
      PolicyError: with a one-line message naming what is wrong in ``spec``.
    """
    if not isinstance(spec, str):
        raise PolicyError(f"a --vary spec must be a string like 'probs[0][0]=0:1:51', got {spec!r}")
    m = _VARY.match(spec)
    if not m:
        raise PolicyError(f"cannot parse vary spec {spec!r}: expected NAME[i]...=lo:hi:n, e.g. 'probs[0][0]=0:1:51'")
    name, idx_text, lo_s, hi_s, n_s = m.groups()
    idx = tuple(int(v) for v in re.findall(r"-?\d+", idx_text))
    try:
        lo, hi = float(lo_s), float(hi_s)
    except ValueError:
        raise PolicyError(f"vary spec {spec!r}: the range bounds {lo_s.strip()!r}:{hi_s.strip()!r} must be numbers") from None
    try:
        n = int(n_s)
    except ValueError:
        raise PolicyError(f"vary spec {spec!r}: the point count {n_s.strip()!r} must be an integer") from None
    if not (np.isfinite(lo) and np.isfinite(hi)):
        raise PolicyError(f"vary spec {spec!r}: the range bounds must be finite")
    if n < 1:
        raise PolicyError(f"vary spec {spec!r}: the point count must be at least 1, got {n}")
    kind = getattr(template, "kind", None)
    if name in ("theta", "params"):
        if len(idx) != 1:
            raise PolicyError(f"vary spec {spec!r}: theta takes one index, theta[k]")
        index, label = idx[0], f"θ[{idx[0]}]"
        if not 0 <= index < template.n_params:
            raise PolicyError(f"vary spec {spec!r}: theta index {index} is outside 0..{template.n_params - 1}")
    else:
        layout = _param_layout(template)
        if name not in layout:
            known = ", ".join(sorted(layout) + ["theta"])
            raise PolicyError(f"vary spec {spec!r}: a {kind} policy has no parameter {name!r} (known: {known})")
        offset, shape = layout[name]
        if len(idx) != len(shape):
            raise PolicyError(f"vary spec {spec!r}: {name} has {len(shape)} indices (shape {list(shape)}), got {len(idx)}")
        for i, (k, size) in enumerate(zip(idx, shape)):
            if not 0 <= k < size:
                raise PolicyError(f"vary spec {spec!r}: index {i} of {name} is {k}, outside 0..{size - 1}")
        index = offset + int(np.ravel_multi_index(idx, shape))
        label = _label(kind, name, idx)
    if index in _block_of(template) and (min(lo, hi) < 0 or max(lo, hi) > 1):
        raise PolicyError(f"vary spec {spec!r}: {label} is a probability, so the range must lie in [0, 1]")
    return Axis(index, np.linspace(lo, hi, n), label)


# --------------------------------------------------------------------------- surfaces
def _nested(a: np.ndarray) -> Any:
    """A JSON-able nested list with NaN as None."""
    return np.where(np.isnan(a), None, a.astype(object)).tolist()


@dataclass(frozen=True, eq=False)
class SurfaceResult:
    """Grid values of a return surface; every array has shape :attr:`shape` (one entry per axis value).

    ``values[source]`` the estimate, ``stderr[source]`` its standard error,
    ``sum_sq_weights`` Σ w̃² (the §3.3 variance proxy; for eq. 2.1, Σ (w/n)²),
    ``ess`` (Σw)²/Σw², ``exact[source]`` the exact return (``None`` without a model).
    Grid points where no policy exists (probabilities of a row summing past 1) and
    points where every weight is zero hold NaN.

    With intervals (``estimate_surface(..., ci=LEVEL)``): ``ci_low[source]`` and
    ``ci_high[source]`` (NaN where a method gives no such side: HCOPE's upper end),
    ``ci_reliable`` 1.0 where the point's interval can be trusted, 0.0 where
    :func:`isreplay.intervals.reliability_notes` says it cannot (NaN at infeasible
    points), and ``ci`` what produced them (level, method, seed, resamples, return range).
    """

    axes: tuple[Axis, ...]
    sources: tuple[str, ...]
    estimator: str
    n_trials: int
    values: dict[str, np.ndarray]
    stderr: dict[str, np.ndarray]
    sum_sq_weights: np.ndarray
    ess: np.ndarray
    exact: dict[str, np.ndarray] | None = None
    template: dict = field(default_factory=dict)
    ci_low: dict[str, np.ndarray] | None = None
    ci_high: dict[str, np.ndarray] | None = None
    ci_reliable: np.ndarray | None = None
    ci: dict | None = None

    @property
    def shape(self) -> tuple[int, ...]:
        return tuple(len(a.values) for a in self.axes)

    def argmax(self, source: str | None = None, exact: bool = False) -> tuple[float, ...]:
        """The axis coordinates of the largest estimated (or exact) value of ``source``."""
        source = source or self.sources[0]
        if exact and self.exact is None:
            raise EstimationError("this surface has no exact values (give exact_model)")
        grid = (self.exact if exact else self.values)[source]
        if not np.isfinite(grid).any():
            raise EstimationError(f"every grid point of source {source!r} is undefined")
        flat = int(np.nanargmax(grid))
        pos = np.unravel_index(flat, self.shape)
        return tuple(float(a.values[i]) for a, i in zip(self.axes, pos))

    def to_dict(self) -> dict:
        d = {
            "axes": [a.to_dict() for a in self.axes],
            "estimator": self.estimator,
            "n_trials": self.n_trials,
            "template": self.template,
            "sources": {
                s: {"value": _nested(self.values[s]), "stderr": _nested(self.stderr[s])} for s in self.sources
            },
            "sum_sq_weights": _nested(self.sum_sq_weights),
            "ess": _nested(self.ess),
            "exact": None if self.exact is None else {s: _nested(v) for s, v in self.exact.items()},
        }
        if self.ci is not None:
            for s in self.sources:
                d["sources"][s]["ci_low"] = _nested(self.ci_low[s])
                d["sources"][s]["ci_high"] = _nested(self.ci_high[s])
            rel = self.ci_reliable
            d["ci"] = {**self.ci, "reliable": np.where(np.isnan(rel), None, rel == 1.0).tolist(),
                       "n_unreliable": int(np.sum(rel == 0.0))}
        return d

    def rows(self) -> list[dict]:
        """One dict per grid point, row-major: each axis's value (by its label), then per
        source its value, stderr, interval and exact return, then ESS, Σw̃² and the
        interval's reliability; undefined numbers are ``None``."""
        def num(a: np.ndarray, pos) -> float | None:
            v = float(a[pos])
            return v if np.isfinite(v) else None

        out = []
        for pos in np.ndindex(*self.shape):
            row: dict[str, Any] = {a.label: float(a.values[i]) for a, i in zip(self.axes, pos)}
            for s in self.sources:
                row[f"{s}_value"] = num(self.values[s], pos)
                row[f"{s}_stderr"] = num(self.stderr[s], pos)
                if self.ci is not None:
                    row[f"{s}_ci_low"] = num(self.ci_low[s], pos)
                    row[f"{s}_ci_high"] = num(self.ci_high[s], pos)
                if self.exact is not None:
                    row[f"{s}_exact"] = num(self.exact[s], pos)
            row["ess"] = num(self.ess, pos)
            row["sum_sq_weights"] = num(self.sum_sq_weights, pos)
            if self.ci is not None:
                r = self.ci_reliable[pos]
                row["ci_reliable"] = None if np.isnan(r) else bool(r == 1.0)
            out.append(row)
        return out

    def write_csv(self, path: str | Path) -> Path:
        """The grid as a CSV file, one line per point (:meth:`rows`; an undefined number
        is an empty field)."""
        path = Path(path)
        rows = self.rows()
        with path.open("w", newline="") as f:
            w = csv.DictWriter(f, fieldnames=list(rows[0]))
            w.writeheader()
            w.writerows({k: ("" if v is None else v) for k, v in r.items()} for r in rows)
        return path


def _check_axes(axes: Sequence[Axis] | Axis, template: Policy) -> tuple[Axis, ...]:
    axes = (axes,) if isinstance(axes, Axis) else tuple(axes)
    if not 1 <= len(axes) <= 2 or not all(isinstance(a, Axis) for a in axes):
        raise PolicyError(f"a surface needs 1 or 2 Axis objects, got {len(axes)}")
    for a in axes:
        if a.index >= template.n_params:
            raise PolicyError(f"axis {a.label} varies θ[{a.index}] but the policy has {template.n_params} parameters")
    if len({a.index for a in axes}) != len(axes):
        raise PolicyError(f"both axes vary θ[{axes[0].index}]")
    return axes


def grid_policies(template: Policy, axes: Sequence[Axis]) -> list[Policy | None]:
    """The policy at every grid point, row-major over :attr:`SurfaceResult.shape` (None if infeasible)."""
    axes = _check_axes(axes, template)
    blocks = _block_of(template)
    theta = template.params
    indices = [a.index for a in axes]
    out: list[Policy | None] = []
    for point in np.ndindex(*(len(a.values) for a in axes)):
        th = set_coordinates(theta, blocks, indices, [a.values[i] for a, i in zip(axes, point)])
        if th is None:
            out.append(None)
            continue
        try:
            out.append(template.with_params(th))
        except PolicyError:
            out.append(None)
    return out


def _reactive_table(policy: Policy) -> np.ndarray | None:
    """π(x, a) of a reactive policy over discrete observations, or None."""
    if not getattr(policy, "reactive", False):
        return None
    try:
        c = policy.controller()
    except PolicyError:
        return None
    return c.action_probs[:, 0, :] if c.n_memory == 1 else None


def _grid_log_likelihoods(template: Policy, policies: list[Policy], ids: list[int], batch):
    """Yield ``(ids of a block, [n, block] log A)`` for all grid policies, block by block.

    Reactive policies over discrete observations are scored as tables from the
    batch's observation-action counts (log A = Σ N(x, a) log π(x, a), one matrix
    product for the whole block); others through their class's ``log_likelihood_many``
    with blocks sized to its ``[steps, actions, block]`` intermediates.
    """
    from isreplay.policies.tabular import counts_log_likelihood

    tables = [_reactive_table(p) for p in policies] if batch.is_discrete else [None]
    if all(t is not None for t in tables):
        step = max(1, DEFAULT_BLOCK_ELEMENTS // max(1, batch.n_trials))
        for start in range(0, len(policies), step):
            with np.errstate(divide="ignore"):
                logp = np.log(np.stack([t.ravel() for t in tables[start : start + step]], axis=1))
            yield ids[start : start + step], np.asarray(counts_log_likelihood(batch, logp), dtype=float)
        return
    cls = type(template)
    per_policy = max(batch.n_trials, batch.n_steps_total * batch.n_actions)
    step = max(1, DEFAULT_BLOCK_ELEMENTS // max(1, per_policy))
    for start in range(0, len(policies), step):
        block = policies[start : start + step]
        yield ids[start : start + step], np.asarray(cls.log_likelihood_many(block, batch), dtype=float)


def _summaries(sums: WeightSums, normalized: bool, k: int) -> tuple[np.ndarray, np.ndarray, float, float]:
    """(values, stderrs, Σw̃², ess) as :meth:`MixtureEstimator.estimate` reports them."""
    if sums.degenerate:
        nan = np.full(k, np.nan)
        return (nan if normalized else np.zeros(k)), nan, np.nan, 0.0
    if normalized:
        return sums.normalized(), sums.stderr_normalized(), sums.sum_sq_normalized(), sums.ess()
    return sums.unnormalized(), sums.stderr_unnormalized(), sums.sum_sq_unnormalized(), sums.ess()


def _point_estimate(sums: WeightSums, normalized: bool, n: int, sources: Sequence[str]) -> Estimate:
    """The :class:`Estimate` of one grid point from its weight sums, as
    :meth:`MixtureEstimator.estimate` reports it (its low-ESS rules judge the interval)."""
    k = len(sources)
    vals, errs, ssq, ess = _summaries(sums, normalized, k)
    if sums.degenerate:
        share, ress = float("nan"), np.full(k, np.nan)
    else:
        share, ress = sums.max_weight_share(), sums.return_ess()
    return Estimate("normalized" if normalized else "unnormalized", n, {
        name: SourceEstimate(float(vals[i]), float(errs[i]), float(ess), float(ssq), float(share), float(ress[i]))
        for i, name in enumerate(sources)}, degenerate=sums.degenerate)


def estimate_surface(
    data: ReplayData,
    template: Policy,
    axes: Sequence[Axis] | Axis,
    normalized: bool = True,
    exact_model: Any = None,
    *,
    ci: float | None = None,
    ci_method: str = "bootstrap",
    return_range: Sequence[float] | None = None,
    ci_resamples: int | None = None,
    ci_seed: int | None = 0,
    progress: Callable[[int], None] | None = None,
) -> SurfaceResult:
    """The estimated return surface of ``template`` varied along ``axes`` (thesis figs 2.3/2.4, 3.6/3.7).

    At each grid point θ the estimate is eq. 2.2 (``normalized``) or eq. 2.1 with the
    balance-heuristic weights wⁱ = A(hⁱ, π_θ) / p̄(hⁱ) of :class:`MixtureEstimator`;
    the denominators p̄ are computed once, and the log-likelihoods of a block of grid
    policies come from one ``log_likelihood_many`` call (one matrix product for tables,
    one feature array for Boltzmann policies). ``exact_model`` (a
    :class:`~isreplay.worlds.FiniteModel`) adds the exact return of every grid policy.

    ``ci`` (a level, e.g. 0.95) adds every feasible point's interval by ``ci_method``
    (:func:`isreplay.intervals.confidence_intervals` with ``ci_resamples`` resamples,
    default :data:`~isreplay.intervals.DEFAULT_RESAMPLES`, and ``ci_seed``: the interval
    ``estimate --ci`` gives at that policy), judged reliable or not by the point's own
    estimate; the likelihoods under the behaviour policies are computed once for the
    grid. ``progress(k)`` is called after the k-th interval.
    """
    axes = _check_axes(axes, template)
    policies = grid_policies(template, axes)
    shape = tuple(len(a.values) for a in axes)
    sources = tuple(data.batch.sources)
    k, n_points = len(sources), len(policies)
    vals = np.full((n_points, k), np.nan)
    errs = np.full((n_points, k), np.nan)
    ssq = np.full(n_points, np.nan)
    ess = np.full(n_points, np.nan)
    live = [j for j, p in enumerate(policies) if p is not None]
    template.check_spaces(data.batch.n_observations, data.batch.n_actions)
    point_sums: dict[int, WeightSums] = {}
    if data.n_trials and live:
        log_q = data.log_density
        returns = data.batch.returns
        for js, ll in _grid_log_likelihoods(template, [policies[j] for j in live], live, data.batch):
            for j, sums in zip(js, WeightSums.from_log_weight_columns(ll - log_q[:, None], returns)):
                vals[j], errs[j], ssq[j], ess[j] = _summaries(sums, normalized, k)
                if ci is not None:
                    point_sums[j] = sums
    intervals = None
    if ci is not None:
        intervals = _grid_intervals(data, policies, point_sums, normalized, ci, ci_method, return_range,
                                    ci_resamples, ci_seed, progress)
    exact = None
    if exact_model is not None:
        from isreplay.exact import exact_returns

        ex = np.full((n_points, k), np.nan)
        for j in live:
            ex[j] = exact_returns(exact_model, policies[j])
        exact = {s: ex[:, i].reshape(shape) for i, s in enumerate(sources)}
    return SurfaceResult(
        axes=axes,
        sources=sources,
        estimator="normalized" if normalized else "unnormalized",
        n_trials=data.n_trials,
        values={s: vals[:, i].reshape(shape) for i, s in enumerate(sources)},
        stderr={s: errs[:, i].reshape(shape) for i, s in enumerate(sources)},
        sum_sq_weights=ssq.reshape(shape),
        ess=ess.reshape(shape),
        exact=exact,
        template=template.to_spec(),
        **({} if intervals is None else _reshape_intervals(intervals, sources, shape)),
    )


def _grid_intervals(data, policies, point_sums, normalized, level, method, return_range, n_resamples, seed,
                    progress) -> dict:
    """``{"low": [P, K], "high": [P, K], "reliable": [P], "ci": {...}}``: the interval of
    every feasible grid point (:func:`isreplay.intervals.confidence_intervals`, the
    behaviour likelihoods shared)."""
    from isreplay.intervals import (
        CI_METHODS, DEFAULT_RESAMPLES, IntervalInputs, check_level, check_return_range, confidence_intervals,
    )

    level = check_level(level)
    if method not in CI_METHODS:
        raise EstimationError(f"unknown interval method {method!r} (choose from {', '.join(CI_METHODS)})")
    k, n_points = len(data.batch.sources), len(policies)
    n_resamples = DEFAULT_RESAMPLES if n_resamples is None else int(n_resamples)
    if n_resamples < 10:
        raise EstimationError(f"Expect at least 10 resamples for a bootstrap interval, actually: {n_resamples}")
    low, high = np.full((n_points, k), np.nan), np.full((n_points, k), np.nan)
    reliable = np.full(n_points, np.nan)
    inputs = IntervalInputs.from_data(data) if point_sums else None
    resolved, notes = method, []
    for count, j in enumerate(sorted(point_sums), start=1):
        est = _point_estimate(point_sums[j], normalized, data.n_trials, data.batch.sources)
        iv = confidence_intervals(policies[j], data, level=level, method=method, normalized=normalized,
                                  return_range=return_range, estimate=est, n_resamples=n_resamples, seed=seed,
                                  inputs=inputs)
        low[j], high[j], reliable[j], resolved = iv.low, iv.high, 1.0 if iv.reliable else 0.0, iv.method
        notes.extend(n for n in iv.notes if not n.startswith("the interval is unreliable") and n not in notes)
        if progress is not None:
            progress(count)
    n_bad = int(np.sum(reliable == 0.0))
    if n_bad:
        notes.append(f"{n_bad} of {len(point_sums)} grid points have an unreliable interval (low ESS, weight "
                     "concentration or a heavy Pareto tail of the weights): the data cannot say how far their "
                     "estimates may be off")
    rr = check_return_range(return_range, k)
    info = {"level": level, "method": resolved, "seed": seed,
            "resamples": n_resamples if resolved in ("m-out-of-n", "percentile", "studentized", "bca") else None,
            "return_range": None if rr is None else rr.tolist(), "notes": notes}
    return {"low": low, "high": high, "reliable": reliable, "ci": info}


def _reshape_intervals(iv: dict, sources: Sequence[str], shape: tuple[int, ...]) -> dict:
    return {"ci_low": {s: iv["low"][:, i].reshape(shape) for i, s in enumerate(sources)},
            "ci_high": {s: iv["high"][:, i].reshape(shape) for i, s in enumerate(sources)},
            "ci_reliable": iv["reliable"].reshape(shape), "ci": iv["ci"]}


def behaviour_points(data: ReplayData, template: Policy, axes: Sequence[Axis] | Axis) -> np.ndarray:
    """``[P, len(axes)]``: the coordinates on ``axes`` of the stored behaviour policies.

    Only policies of the template's class and parameter count are placed (others have
    no position in this parameter space); use them as ``points`` of
    :func:`isreplay.plots.plot_surface`.
    """
    axes = _check_axes(axes, template)
    idx = [a.index for a in axes]
    pts = [
        p.params[idx]
        for p in data.policies
        if p is not None and type(p) is type(template) and p.n_params == template.n_params
    ]
    return np.array(pts, dtype=float).reshape(-1, len(axes))


__all__ = [
    "Axis",
    "SurfaceResult",
    "behaviour_points",
    "estimate_surface",
    "grid_policies",
    "parse_vary",
    "set_coordinates",
]
