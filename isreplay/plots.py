"""Figures: return surfaces (thesis figs 2.3/2.4, 3.6/3.7) and learning curves (fig 3.4).

Drawn with matplotlib's object-oriented API on an Agg canvas: no display is needed
and pyplot's global state (and the user's chosen backend) is left alone. Every
function writes one PNG and returns its path.
"""

from __future__ import annotations

from pathlib import Path
from typing import Mapping

import numpy as np
from matplotlib import colors, ticker
from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.figure import Figure

from isreplay.errors import IsReplayError
from isreplay.surface import SurfaceResult

_PANEL = (5.2, 4.2)
_DPI = 120
_CMAP = "viridis"
_VAR_CMAP = "magma_r"


def _save(fig: Figure, path: str | Path) -> Path:
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    FigureCanvasAgg(fig)
    fig.savefig(path, dpi=_DPI)
    return path


def _finite_range(*arrays: np.ndarray) -> tuple[float, float] | None:
    vals = np.concatenate([np.ravel(a) for a in arrays if a is not None])
    vals = vals[np.isfinite(vals)]
    if vals.size == 0:
        return None
    lo, hi = float(vals.min()), float(vals.max())
    if hi - lo <= 1e-12 * max(1.0, abs(hi)):
        lo, hi = lo - 0.5, hi + 0.5
    return lo, hi


def _pick_source(result: SurfaceResult, source: str | None) -> str:
    if source is None:
        return result.sources[0]
    if source not in result.sources:
        raise IsReplayError(f"source {source!r} is not in the surface (sources: {', '.join(result.sources)})")
    return source


def _points(points, n_axes: int) -> np.ndarray | None:
    if points is None:
        return None
    pts = np.asarray(points, dtype=float)
    if pts.size == 0:
        return None
    pts = pts.reshape(-1, n_axes) if pts.ndim != 2 else pts
    if pts.shape[1] != n_axes:
        raise IsReplayError(f"points must have {n_axes} coordinate(s) each, got shape {list(pts.shape)}")
    return pts


def plot_surface(
    result: SurfaceResult,
    path: str | Path,
    source: str | None = None,
    points: np.ndarray | None = None,
    title: str | None = None,
) -> Path:
    """A PNG of a return surface: estimate | variance proxy Σw̃² (log scale) | exact return.

    Panels side by side, in the manner of thesis figs 2.3/2.4 (1-D and 2-D surfaces)
    and 3.6/3.7. 2-D surfaces are filled contours with the first axis horizontal; the
    estimate and the exact return share one colour scale. 1-D surfaces are lines (the
    estimate with a ±1 standard-error band and the exact return dashed on top); a surface
    with intervals (``estimate_surface(..., ci=LEVEL)``) shades each point's interval
    instead, hatched and marked with crosses where the interval is unreliable (low ESS,
    weight concentration), and a one-sided bound (HCOPE) as a shade from the bound up to
    the estimate.
    ``points`` ``[P, n_axes]`` (e.g. :func:`isreplay.surface.behaviour_points`) are
    marked as dots: the sampled behaviour policies. ``source`` defaults to the first.
    """
    source = _pick_source(result, source)
    pts = _points(points, len(result.axes))
    has_exact = result.exact is not None
    n_panels = 3 if has_exact else 2
    fig = Figure(figsize=(_PANEL[0] * n_panels, _PANEL[1]), layout="constrained")
    axs = fig.subplots(1, n_panels, squeeze=False)[0]
    est = result.values[source]
    exact = result.exact[source] if has_exact else None
    heading = title or f"{source}: {result.estimator} IS estimate from {result.n_trials} trials"
    fig.suptitle(heading)
    if len(result.axes) == 1:
        _surface_1d(axs, result, est, exact, result.stderr[source], pts, source)
    else:
        _surface_2d(fig, axs, result, est, exact, pts)
    return _save(fig, path)


def _surface_1d(axs, result, est, exact, err, pts, source) -> None:
    axis = result.axes[0]
    x = axis.values
    ax = axs[0]
    ax.plot(x, est, color="C0", label="estimate")
    if result.ci is not None:
        yr = _interval_band(ax, x, est, exact, result.ci_low[source], result.ci_high[source], result.ci_reliable,
                            result.ci)
    else:
        yr = _finite_range(est, exact, est + err, est - err)
        ax.fill_between(x, est - err, est + err, color="C0", alpha=0.25, linewidth=0, label="±1 s.e.")
    if exact is not None:
        ax.plot(x, exact, color="k", linestyle="--", label="exact")
    ax.set_title("estimated return")
    ax.set_ylabel("expected return")
    ax2 = axs[1]
    ssq = np.where(result.sum_sq_weights > 0, result.sum_sq_weights, np.nan)
    ax2.plot(x, ssq, color="C3")
    if np.isfinite(ssq).any():
        ax2.set_yscale("log")
    ax2.set_title("variance proxy Σ w̃²")
    ax2.set_ylabel("Σ w̃² (log scale)")
    if exact is not None:
        ax3 = axs[2]
        ax3.plot(x, exact, color="k")
        ax3.set_title("exact return")
        ax3.set_ylabel("expected return")
        if yr:
            ax3.set_ylim(*yr)
    if yr:
        ax.set_ylim(*yr)
    for a in axs:
        a.set_xlabel(axis.label)
        a.grid(True, alpha=0.3)
        if pts is not None:
            a.plot(pts[:, 0], np.full(len(pts), 0.02), "o", color="k", markersize=5,
                   transform=a.get_xaxis_transform(), clip_on=False, label="behaviour policies")
    axs[0].legend(loc="best", fontsize="small")


def _interval_band(ax, x, est, exact, low, high, reliable, info) -> tuple[float, float] | None:
    """Shade the intervals of a 1-D surface: solid where reliable, hatched (with a cross
    on the estimate) where not; a one-sided bound shades from the bound to the estimate.
    Returns the y range to show: the estimate, the exact return and the reliable ends
    (the unreliable ends only when no point is reliable)."""
    one_sided = not np.isfinite(high).any() and np.isfinite(low).any()
    top = est if one_sided else high
    ok = reliable == 1.0
    bad = reliable == 0.0
    # a segment between two points is drawn in the style of its worse end
    bad_seg = bad | np.r_[bad[1:], False] | np.r_[False, bad[:-1]]
    name = f"{info['level']:g} {'lower bound' if one_sided else 'interval'} ({info['method']})"
    ax.fill_between(x, low, top, where=ok, color="C0", alpha=0.25, linewidth=0, label=name)
    if bad.any():
        ax.fill_between(x, low, top, where=bad_seg, facecolor="none", edgecolor="C1", hatch="///", linewidth=0,
                        alpha=0.6, label="interval unreliable (low ESS / weight concentration)")
        ax.plot(x[bad], est[bad], "x", color="C1", markersize=5)
    if one_sided:
        ax.plot(x, low, color="C0", linestyle=":", linewidth=1)
    ends = [low[ok], top[ok]] if ok.any() else [low, top]
    return _finite_range(est, exact, *ends)


def _surface_2d(fig, axs, result, est, exact, pts) -> None:
    ax_x, ax_y = result.axes
    x, y = ax_x.values, ax_y.values
    rng = _finite_range(est, exact)
    lo, hi = rng if rng else (0.0, 1.0)
    levels = ticker.MaxNLocator(nbins=20).tick_values(lo, hi)
    levels = levels[(levels >= lo - (levels[1] - levels[0])) & (levels <= hi + (levels[1] - levels[0]))]
    norm = colors.Normalize(levels[0], levels[-1])

    def filled(ax, z, title):
        zm = np.ma.masked_invalid(z.T)
        cs = ax.contourf(x, y, zm, levels=levels, cmap=_CMAP, norm=norm, extend="neither")
        if zm.count() and np.ptp(zm.compressed()) > 0:
            ax.contour(x, y, zm, levels=levels[::4], colors="k", linewidths=0.5, alpha=0.5, linestyles="solid")
        fig.colorbar(cs, ax=ax, label="expected return")
        ax.set_title(title)

    filled(axs[0], est, "estimated return")
    ssq = np.where(result.sum_sq_weights > 0, result.sum_sq_weights, np.nan)
    zr = _finite_range(np.log10(ssq))
    if zr is None:
        axs[1].text(0.5, 0.5, "no finite weights", ha="center", va="center", transform=axs[1].transAxes)
    else:
        vlo, vhi = 10 ** zr[0], 10 ** zr[1]
        cs = axs[1].contourf(x, y, np.ma.masked_invalid(ssq.T), levels=np.geomspace(vlo, vhi, 21),
                             norm=colors.LogNorm(vlo, vhi), cmap=_VAR_CMAP)
        cb = fig.colorbar(cs, ax=axs[1], label="Σ w̃² (log scale)")
        cb.set_ticks(_log_ticks(vlo, vhi))
        cb.set_ticklabels([f"{t:.3g}" for t in _log_ticks(vlo, vhi)])
    axs[1].set_title("variance proxy Σ w̃²")
    if exact is not None:
        filled(axs[2], exact, "exact return")
    for a in axs:
        a.set_xlabel(ax_x.label)
        a.set_ylabel(ax_y.label)
        if len(x) > 1:
            a.set_xlim(x.min(), x.max())
        if len(y) > 1:
            a.set_ylim(y.min(), y.max())
        if pts is not None:
            a.scatter(pts[:, 0], pts[:, 1], s=28, c="white", edgecolors="black", linewidths=1.0, zorder=5, clip_on=False)


def _log_ticks(lo: float, hi: float) -> np.ndarray:
    """1-2-5 ticks within [lo, hi] (at least the two ends)."""
    decades = np.arange(np.floor(np.log10(lo)), np.ceil(np.log10(hi)) + 1)
    ticks = np.array([m * 10.0**d for d in decades for m in (1, 2, 5)])
    ticks = ticks[(ticks >= lo * (1 - 1e-9)) & (ticks <= hi * (1 + 1e-9))]
    return ticks if len(ticks) >= 2 else np.array([lo, hi])


def _frontier_error_bars(ax, pts, x, y, ex, ey) -> None:
    """Error bars of each point's interval on sources x and y around its estimate (a
    missing end, as HCOPE's upper one, draws no bar on that side)."""
    def ends(src, centre):
        lo = np.array([np.nan if p.ci is None or p.ci["sources"][src]["ci_low"] is None else p.ci["sources"][src]["ci_low"]
                       for p in pts], float)
        hi = np.array([np.nan if p.ci is None or p.ci["sources"][src]["ci_high"] is None else p.ci["sources"][src]["ci_high"]
                       for p in pts], float)
        return np.vstack([np.nan_to_num(np.maximum(centre - lo, 0.0)), np.nan_to_num(np.maximum(hi - centre, 0.0))])

    xerr, yerr = ends(x, ex), ends(y, ey)
    ok = np.array([p.ci is not None and p.ci["reliable"] for p in pts])
    info = next(p.ci for p in pts if p.ci is not None)
    for mask, color, label in ((ok, "0.45", f"{info['level']:g} interval ({info['method']})"),
                               (~ok, "C1", "interval unreliable (low ESS / weight concentration)")):
        if mask.any():
            ax.errorbar(ex[mask], ey[mask], xerr=xerr[:, mask], yerr=yerr[:, mask], fmt="none", ecolor=color,
                        elinewidth=0.9, capsize=2.5, zorder=2, label=label)


def plot_learning_curves(
    curves: Mapping[str, np.ndarray],
    path: str | Path,
    title: str = "",
    ylabel: str = "expected return",
    xlabel: str = "trials",
    x: np.ndarray | None = None,
) -> Path:
    """A PNG with one panel per named curve: max, quartiles, median and min across runs.

    Each ``curves[name]`` is ``[runs, points]`` (e.g. the true return of the learned
    policy after each trial, for each independent run), drawn against ``x`` (default
    1..points) in the style of thesis fig 3.4.
    """
    if not curves:
        raise IsReplayError("plot_learning_curves needs at least one curve")
    arrays = {}
    for name, c in curves.items():
        a = np.asarray(c, dtype=float)
        if a.ndim == 1:
            a = a[None, :]
        if a.ndim != 2 or a.shape[1] == 0:
            raise IsReplayError(f"curve {name!r} must be an array [runs, points], got shape {list(np.shape(c))}")
        arrays[name] = a
    n = len(arrays)
    fig = Figure(figsize=(_PANEL[0] * n, _PANEL[1]), layout="constrained")
    axs = fig.subplots(1, n, squeeze=False, sharey=True)[0]
    for ax, (name, a) in zip(axs, arrays.items()):
        xs = np.arange(1, a.shape[1] + 1) if x is None else np.asarray(x, dtype=float)
        if len(xs) != a.shape[1]:
            raise IsReplayError(f"curve {name!r} has {a.shape[1]} points but x has {len(xs)}")
        q = np.nanpercentile(a, [0, 25, 50, 75, 100], axis=0)
        ax.fill_between(xs, q[1], q[3], color="C0", alpha=0.2, linewidth=0)
        ax.plot(xs, q[4], color="C0", linestyle=":", linewidth=1, label="max")
        ax.plot(xs, q[3], color="C0", linestyle="--", linewidth=1, label="upper quartile")
        ax.plot(xs, q[2], color="C0", linewidth=2, label="median")
        ax.plot(xs, q[1], color="C0", linestyle="--", linewidth=1, label="lower quartile")
        ax.plot(xs, q[0], color="C0", linestyle=":", linewidth=1, label="min")
        ax.set_title(f"{name} ({a.shape[0]} run{'s' if a.shape[0] != 1 else ''})")
        ax.set_xlabel(xlabel)
        ax.grid(True, alpha=0.3)
    axs[0].set_ylabel(ylabel)
    axs[0].legend(loc="best", fontsize="small")
    if title:
        fig.suptitle(title)
    return _save(fig, path)


def plot_frontier(front, path: str | Path, x: str | None = None, y: str | None = None, title: str = "") -> Path:
    """A PNG of a trade-off frontier: judged returns of each swept policy, source x vs source y.

    Non-dominated points are joined in order of x; dominated points are drawn as
    crosses; the hypervolume and its reference point are given in the title; each point
    is labelled with its setting (constraint level or weights), estimated value as a
    faint marker beside it. Points with intervals (``frontier --ci``) draw them as error
    bars on the estimated marker, in orange where the interval is unreliable (a
    one-sided bound as a bar on its side only).
    """
    sources = list(front.sources)
    if len(sources) < 2:
        raise IsReplayError("a frontier plot needs two sources")
    x = x or sources[0]
    y = y or sources[1]
    pts = front.points
    fig = Figure(figsize=(6.4, 5.0), layout="constrained")
    ax = fig.subplots()
    jx = np.array([p.judged[x] for p in pts])
    jy = np.array([p.judged[y] for p in pts])
    ex = np.array([p.estimate[x] for p in pts])
    ey = np.array([p.estimate[y] for p in pts])
    dom = np.array([p.dominated for p in pts])
    ax.scatter(ex, ey, s=18, color="0.7", label="estimated", zorder=1)
    if any(getattr(p, "ci", None) for p in pts):
        _frontier_error_bars(ax, pts, x, y, ex, ey)
    for a, b, c, d in zip(ex, ey, jx, jy):
        ax.plot([a, c], [b, d], color="0.85", linewidth=0.8, zorder=0)
    keep = np.flatnonzero(~dom)
    order = keep[np.argsort(jx[keep])]
    ax.plot(jx[order], jy[order], "o-", color="C0", label=f"judged ({front.judge}), non-dominated", zorder=3)
    if dom.any():
        ax.scatter(jx[dom], jy[dom], marker="x", s=50, color="C3", label="judged, dominated", zorder=3)
    for p, a, b in zip(pts, jx, jy):
        ax.annotate(p.label, (a, b), textcoords="offset points", xytext=(4, 4), fontsize=7)
    ax.set_xlabel(f"{x} (expected return)")
    ax.set_ylabel(f"{y} (expected return)")
    ax.grid(True, alpha=0.3)
    ax.legend(loc="best", fontsize="small")
    ref = ", ".join(f"{v:.3g}" for v in front.reference) if front.reference is not None else "?"
    fig.suptitle((title + "\n" if title else "") + f"hypervolume {front.hypervolume:.4g} (reference point ({ref}))", fontsize=10)
    return _save(fig, path)


__all__ = ["plot_frontier", "plot_learning_curves", "plot_surface"]


def plot_price_trace(traces: Mapping[str, Mapping[str, np.ndarray]], path: str | Path, title: str = "") -> Path:
    """The true price and the market-maker's quotes over a day, one panel per trace
    (thesis fig 5.4). Each trace is :func:`isreplay.worlds.market.episode_trace`'s dict:
    ``[T]`` ``true_price``, ``bid``, ``ask`` (equal in the basic model: one quote line)
    and ``profit``; the panel's title is its key with the day's profit."""
    if not traces:
        raise IsReplayError("plot_price_trace needs at least one trace")
    n = len(traces)
    cols = min(n, 2)
    rows = (n + cols - 1) // cols
    fig = Figure(figsize=(_PANEL[0] * cols, 3.2 * rows))
    axs = np.atleast_1d(fig.subplots(rows, cols, squeeze=False)).ravel()
    for ax, (name, tr) in zip(axs, traces.items()):
        true = np.asarray(tr["true_price"], dtype=float)
        bid, ask = np.asarray(tr["bid"], dtype=float), np.asarray(tr["ask"], dtype=float)
        t = np.arange(len(true))
        ax.step(t, true, where="post", color="k", lw=1.4, label="true price")
        if np.array_equal(bid, ask):
            ax.step(t, bid, where="post", color="C0", lw=1.2, label="quote")
        else:
            ax.fill_between(t, bid, ask, step="post", color="C0", alpha=0.25, lw=0)
            ax.step(t, bid, where="post", color="C0", lw=1.0, label="bid")
            ax.step(t, ask, where="post", color="C3", lw=1.0, label="ask")
        profit = tr.get("profit")
        ax.set_title(str(name) + ("" if profit is None else f" (profit {float(profit):g})"), fontsize=9)
        ax.set_xlabel("step")
        ax.set_ylabel("price")
        ax.grid(alpha=0.3)
    for ax in axs[n:]:
        ax.set_visible(False)
    axs[0].legend(fontsize=7, loc="best")
    if title:
        fig.suptitle(title, fontsize=10)
    fig.tight_layout()
    return _save(fig, path)
