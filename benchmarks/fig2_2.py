"""Thesis fig 2.2 (§2.5): bias and variance of the return-difference estimators.

Data from one policy, (0.4, 0.6) in the left-right world (T = 100); the estimate of
R(0.3, 0.9) − R(0.4, 0.5) from the same n trials, by the normalised (eq. 2.2) and the
unnormalised (eq. 2.1) estimators; n = 5, 10, …, 100; 10,000 independent repetitions
for each n. Printed per n: the empirical mean and standard deviation of each difference
estimator, the exact difference, the normalised bias with its Monte Carlo standard
error (sd/√reps) and n·bias (constant when the bias falls as 1/n), √n·sd (constant when
the sd falls as 1/√n), and the thesis's own statistic (below).

Which statistic has a 1/n bias. The thesis's derivation (§2.5, appendix) is of the
numerator of D_N = R̂_N(A) − R̂_N(B) scaled by 1/n², which has D_N's sign (the
denominator is positive):

    D = (1/n²) Σ_{i≠j} (r_Aⁱ w_Bʲ − r_Bⁱ w_Aʲ) = (w̄_A w̄_B) · D_N,  r_Xⁱ = w_Xⁱ Rⁱ, w̄_X = (1/n) Σ w_Xⁱ,

and for one behaviour policy E[D] = (n − 1)/n · (R_A − R_B) exactly: a bias of −Δ/n at
every n. D_N itself, a difference of ratio estimators, has the second-order bias

    E[D_N] − Δ ≈ −(1/n) (E_b[w_A² (R − R_A)] − E_b[w_B² (R − R_B)])   (n ≫ E_b[w²]),

computed here exactly (:func:`exact_moments`: the moments E_b[W Rᵏ] of W = Πₜ g(xₜ, aₜ)
by a forward recursion over the world's states, with no Monte Carlo), as is its
first-order variance n·var[D_N] → E_b[(w_A (R − R_A) − w_B (R − R_B))²] (thesis eq.
2.4's overlined terms). Both hold only once n is large against E_b[w_A²]; the printout
gives that scale, fits bias = c·n^p by weighted least squares with the biases' own
standard errors (:func:`fit_power`, with a 95 % interval for p and the fit's reduced
χ²), and tests n·bias for constancy (:func:`constancy`).

The simulation is vectorised: all repetitions' trials for one n are run at once with
numpy, keeping only what the estimators need of a trial of a reactive table, its
observation-action counts N_h(x, a) and its return. The weights are the library's
(:func:`isreplay.policies.tabular.counts_log_likelihood` of the target's and the
behaviour's tables: with one behaviour policy the mixture denominator is its
likelihood) and each repetition's estimates are the sums of
:class:`isreplay.estimators.WeightSums` (log-space, scaled by the largest weight), for
all repetitions at once (tests/test_per_decision.py checks them against
:class:`~isreplay.estimators.MixtureEstimator`).

    python benchmarks/fig2_2.py [--reps 10000] [--quick] [--seed 0] [--out DIR] [--json]

Writes ``fig2_2.json`` and ``fig2_2.png`` under ``benchmarks/out/`` (or ``--out``);
``--ns 100,200,400,800,1600`` runs other trial counts (to ``fig2_2_ns.*``).
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time
from pathlib import Path

for _var in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(_var, "1")

import numpy as np

from isreplay.estimators import WeightSums
from isreplay.exact import exact_returns
from isreplay.policies import TabularPolicy
from isreplay.policies.tabular import counts_log_likelihood
from isreplay.worlds import finite_model, make_env

ENV = "isreplay/LeftRight-v0"
BEHAVIOUR, TARGET_A, TARGET_B = (0.4, 0.6), (0.3, 0.9), (0.4, 0.5)
DEFAULT_OUT = Path(__file__).resolve().parent / "out"


def table(p_left_0: float, p_left_1: float) -> TabularPolicy:
    return TabularPolicy([[p_left_0, 1 - p_left_0], [p_left_1, 1 - p_left_1]])


class _Counts:
    """What :func:`counts_log_likelihood` reads of a batch: its ``[n, X·A]`` counts."""

    def __init__(self, counts: np.ndarray):
        self._c = counts

    def counts_matrix(self) -> np.ndarray:
        return self._c


def simulate_counts(model, behaviour: TabularPolicy, m: int, rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
    """``(counts [m, X·A], returns [m])`` of m trials of a reactive table in a world with
    deterministic moves and observations (the left-right world), all at once."""
    nxt = model.transitions.argmax(axis=2)  # [S, A]
    obs_of = model.observations.argmax(axis=1)  # [S]
    rew = np.take_along_axis(model.rewards[..., 0], nxt[:, :, None], axis=2)[..., 0]  # [S, A]
    assert np.all(model.transitions.max(axis=2) == 1) and np.all(model.observations.max(axis=1) == 1)
    x_n, a_n = behaviour.probs.shape
    cdf = np.cumsum(behaviour.probs, axis=1)
    s = np.full(m, int(model.initial.argmax()))
    counts = np.zeros((m, x_n * a_n))
    ret = np.zeros(m)
    rows = np.arange(m)
    for _ in range(model.horizon):
        x = obs_of[s]
        a = (rng.random(m)[:, None] > cdf[x][:, :-1]).sum(axis=1)
        counts[rows, x * a_n + a] += 1.0
        ret += rew[s, a]
        s = nxt[s, a]
    return counts, ret


def _rep_sums(counts: np.ndarray, returns: np.ndarray, reps: int, n: int) -> dict[str, tuple[np.ndarray, ...]]:
    """Per target X ∈ {A, B}: ``(m, s0, s1, s2)`` [reps] of each repetition's n trials, the
    weight sums of :class:`~isreplay.estimators.WeightSums` (w = e^m · e, s0 = Σ e,
    s1 = Σ e R, s2 = Σ e²), for all repetitions at once."""
    b = table(*BEHAVIOUR)
    view = _Counts(counts)
    log_q = counts_log_likelihood(view, b.log_probs.ravel())  # one behaviour: p̄(h) = A(h, b)
    r = returns.reshape(reps, n)
    out = {}
    for key, t in (("A", table(*TARGET_A)), ("B", table(*TARGET_B))):
        lw = (counts_log_likelihood(view, t.log_probs.ravel()) - log_q).reshape(reps, n)
        m = lw.max(axis=1)
        e = np.exp(lw - m[:, None])
        out[key] = (m, e.sum(axis=1), (e * r).sum(axis=1), (e * e).sum(axis=1))
    return out


def difference_estimates(counts: np.ndarray, returns: np.ndarray, reps: int, n: int
                         ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """``(D_N [reps], D_U [reps], ESS [reps, 2])``: R̂(A) − R̂(B) of each repetition's n
    trials by eq. 2.2 and eq. 2.1, and the effective sample sizes of the weights of A and B."""
    sums = _rep_sums(counts, returns, reps, n)
    (ma, s0a, s1a, s2a), (mb, s0b, s1b, s2b) = sums["A"], sums["B"]
    dn = s1a / s0a - s1b / s0b
    du = (np.exp(ma) * s1a - np.exp(mb) * s1b) / n
    return dn, du, np.stack([s0a**2 / s2a, s0b**2 / s2b], axis=1)


def thesis_difference(counts: np.ndarray, returns: np.ndarray, reps: int, n: int) -> np.ndarray:
    """``[reps]`` the statistic of the thesis's derivation (§2.5, appendix),
    D = (1/n²) Σ_{i≠j} (r_Aⁱ w_Bʲ − r_Bⁱ w_Aʲ) = (1/n²)(S₁(A) S₀(B) − S₁(B) S₀(A)), which has
    the sign of D_N (the i = j terms cancel: r_Aⁱ w_Bⁱ = Rⁱ w_Aⁱ w_Bⁱ = r_Bⁱ w_Aⁱ). With one
    behaviour policy E[D] = (n − 1)/n · (R_A − R_B) exactly."""
    sums = _rep_sums(counts, returns, reps, n)
    (ma, s0a, s1a, _), (mb, s0b, s1b, _) = sums["A"], sums["B"]
    return np.exp(ma + mb - 2 * np.log(n)) * (s1a * s0b - s1b * s0a)


def exact_moments(model, behaviour: TabularPolicy, g: np.ndarray) -> tuple[float, float, float]:
    """``(E_b[W], E_b[W R], E_b[W R²])`` for W = Πₜ g(xₜ, aₜ) over a trial of the reactive
    table ``behaviour`` (g = (π_A/π_b)² gives E_b[w_A²], E_b[w_A² R], E_b[w_A² R²]).

    With k(s, a, s') = Σ_x O(s, x) b(a | x) g(x, a) P(s' | s, a) and reward r(s, a, s'),
    the forward sums αᵏ_t(s) = E_b[W_{<t} R_{<t}ᵏ 1{s_t = s}] obey
        α⁰' = Σ k α⁰,   α¹' = Σ k (α¹ + r α⁰),   α²' = Σ k (α² + 2 r α¹ + r² α⁰),
    summed over s after T steps: exact, no sampling (g = 1 gives 1, R_b, E_b[R²]).
    """
    ker = np.einsum("sx,xa->sa", model.observations, behaviour.probs * g)[:, :, None] * model.transitions
    rew = model.rewards[..., 0]
    a0 = np.asarray(model.initial, float)
    a1, a2 = np.zeros_like(a0), np.zeros_like(a0)
    for _ in range(model.horizon):
        a0, a1, a2 = (np.einsum("s,sat->t", a0, ker),
                      np.einsum("s,sat->t", a1, ker) + np.einsum("s,sat,sat->t", a0, ker, rew),
                      np.einsum("s,sat->t", a2, ker) + 2 * np.einsum("s,sat,sat->t", a1, ker, rew)
                      + np.einsum("s,sat,sat->t", a0, ker, rew**2))
    return float(a0.sum()), float(a1.sum()), float(a2.sum())


def second_order(model) -> dict:
    """The exact large-n terms of D_N (delta method, n ≫ E_b[w_A²]): ``bias_coef``
    (n·bias → it), ``var_coef`` (n·var → it), and E_b[w_A²], E_b[w_B²], the scale of n they need."""
    b, ta, tb = table(*BEHAVIOUR), table(*TARGET_A), table(*TARGET_B)
    wa, wb = ta.probs / b.probs, tb.probs / b.probs
    ea, va, _ = exact_moments(model, b, wa)  # E_b[w_A] = 1 and E_b[w_A R] = R_A: eq. 2.1 is unbiased
    eb, vb, _ = exact_moments(model, b, wb)

    def centred(g, x, y):  # E_b[W (R − x)(R − y)]
        m0, m1, m2 = exact_moments(model, b, g)
        return m2 - (x + y) * m1 + x * y * m0

    aa0, aa1, _ = exact_moments(model, b, wa * wa)
    bb0, bb1, _ = exact_moments(model, b, wb * wb)
    bias_coef = -((aa1 - va * aa0) - (bb1 - vb * bb0))  # −(E[w_A²(R − R_A)] − E[w_B²(R − R_B)])
    var_coef = centred(wa * wa, va, va) - 2 * centred(wa * wb, va, vb) + centred(wb * wb, vb, vb)
    return {"E_wA": ea, "E_wB": eb, "E_wA2": aa0, "E_wB2": bb0, "bias_coef": bias_coef, "var_coef": var_coef,
            "R_A": va, "R_B": vb}


def fit_power(n: np.ndarray, y: np.ndarray, se: np.ndarray) -> dict:
    """Weighted least squares of y = c·nᵖ with the points' standard errors ``se`` (each
    point weighted 1/se², on the linear scale, so a bias within its noise of zero counts
    as such): ``p``, its standard error from the errors alone, the reduced χ², and a
    95 % interval for p with the error scaled by √(χ²/dof) when the points scatter more
    than their errors allow (the power law does not fit)."""
    from scipy.optimize import curve_fit

    start = np.polyfit(np.log(n), np.log(np.maximum(np.abs(y), 1e-12)), 1)
    sign = np.sign(np.sum(y / se**2)) or 1.0
    (c, p), cov = curve_fit(lambda x, c, p: c * x**p, n, y, p0=[sign * np.exp(start[1]), start[0]], sigma=se,
                            absolute_sigma=True, maxfev=20_000)
    chi2 = float(np.sum(((y - c * n**p) / se) ** 2))
    dof = max(len(n) - 2, 1)
    p_se = float(np.sqrt(cov[1, 1]))
    scale = max(1.0, np.sqrt(chi2 / dof))
    return {"p": float(p), "c": float(c), "p_se": p_se, "chi2_per_dof": chi2 / dof,
            "p_ci95": [float(p - 1.96 * p_se * scale), float(p + 1.96 * p_se * scale)]}


def constancy(n: np.ndarray, bias: np.ndarray, se: np.ndarray) -> dict:
    """Is n·bias constant (bias ∝ 1/n)? χ² of n·bias about its weighted mean, with its
    degrees of freedom and p-value."""
    from scipy.stats import chi2 as chi2_dist

    y, e = n * bias, n * se
    w = 1 / e**2
    mean = float(np.sum(w * y) / np.sum(w))
    chi2 = float(np.sum(((y - mean) / e) ** 2))
    dof = len(n) - 1
    return {"n_bias_mean": mean, "chi2": chi2, "dof": dof, "p_value": float(chi2_dist.sf(chi2, dof)) if dof else 1.0}


def slope(n: np.ndarray, y: np.ndarray) -> float:
    """Least-squares slope of log |y| against log n (unweighted: the figure's old reading)."""
    return float(np.polyfit(np.log(n), np.log(np.abs(y)), 1)[0])


#: the most trials simulated at once (memory: counts are [trials, 4] floats)
MAX_CHUNK_TRIALS = 2_000_000
#: the shorter horizons of the control study, where n >> E_b[w_A²] is within reach
CHECK_HORIZONS, CHECK_NS = (10, 20), (5, 20, 100, 400)


def _normalized_moments(model, reps: int, n: int, rng: np.random.Generator) -> tuple[float, float, float]:
    """``(mean, sd, s.e. of the mean)`` of D_N over ``reps`` repetitions of n trials."""
    dn = []
    step = max(1, MAX_CHUNK_TRIALS // n)
    for start in range(0, reps, step):
        k = min(step, reps - start)
        counts, ret = simulate_counts(model, table(*BEHAVIOUR), k * n, rng)
        dn.append(difference_estimates(counts, ret, k, n)[0])
    dn = np.concatenate(dn)
    return float(dn.mean()), float(dn.std(ddof=1)), float(dn.std(ddof=1) / np.sqrt(reps))


def horizon_check(reps: int, rng: np.random.Generator) -> list[dict]:
    """The same study in the left-right world cut to T = 10 and 20 steps, where E_b[w_A²]
    is 4.5 and 20 rather than 3.5·10⁶: does n·bias(D_N) approach the exact second-order
    coefficient, and n·var(D_N) the exact first-order one, once n ≫ E_b[w_A²]?"""
    out = []
    for horizon in CHECK_HORIZONS:
        model = finite_model(make_env(ENV, {"horizon": horizon}))
        so = second_order(model)
        delta = so["R_A"] - so["R_B"]
        rows = []
        for n in CHECK_NS:
            mean, sd, se = _normalized_moments(model, reps, n, rng)
            rows.append({"n": n, "n_bias": n * (mean - delta), "n_bias_se": n * se, "n_var": n * sd**2})
        out.append({"horizon": horizon, "reps": reps, "second_order": so, "difference": delta, "rows": rows})
    return out


def run(reps: int, ns: list[int], seed: int, check_reps: int = 0) -> dict:
    env = make_env(ENV)
    model = finite_model(env)
    ra, rb = (float(exact_returns(model, table(*p))[0]) for p in (TARGET_A, TARGET_B))
    delta = ra - rb
    second = second_order(model)
    rng = np.random.default_rng(seed)
    rows = []
    for n in ns:
        dn, du, dt, ess = [], [], [], []
        step = max(1, MAX_CHUNK_TRIALS // n)
        for start in range(0, reps, step):
            k = min(step, reps - start)
            counts, ret = simulate_counts(model, table(*BEHAVIOUR), k * n, rng)
            a, b, c = difference_estimates(counts, ret, k, n)
            dn.append(a), du.append(b), ess.append(c), dt.append(thesis_difference(counts, ret, k, n))
        dn, du, dt, ess = (np.concatenate(v) for v in (dn, du, dt, ess))
        rows.append({
            "n": n,
            "normalized_mean": float(dn.mean()), "normalized_sd": float(dn.std(ddof=1)),
            "unnormalized_mean": float(du.mean()), "unnormalized_sd": float(du.std(ddof=1)),
            "normalized_bias": float(dn.mean() - delta), "predicted_bias": -delta / n,
            "normalized_bias_se": float(dn.std(ddof=1) / np.sqrt(reps)),
            "second_order_bias": second["bias_coef"] / n,
            "thesis_D_mean": float(dt.mean()), "thesis_D_se": float(dt.std(ddof=1) / np.sqrt(reps)),
            "thesis_D_expected": (n - 1) / n * delta,
            "median_ess_a": float(np.median(ess[:, 0])), "median_ess_b": float(np.median(ess[:, 1])),
        })
    n_arr = np.array(ns, float)
    bias = np.array([r["normalized_bias"] for r in rows])
    bias_se = np.array([r["normalized_bias_se"] for r in rows])
    sd_n = np.array([r["normalized_sd"] for r in rows])
    sd_u = np.array([r["unnormalized_sd"] for r in rows])
    return {
        "world": ENV, "behaviour": BEHAVIOUR, "target_a": TARGET_A, "target_b": TARGET_B,
        "exact": {"R_A": ra, "R_B": rb, "difference": delta}, "reps": reps, "seed": seed, "rows": rows,
        "second_order": second,
        "slopes": {"normalized_bias": slope(n_arr, bias), "normalized_sd": slope(n_arr, sd_n),
                   "unnormalized_sd": slope(n_arr, sd_u)},
        "bias_fit": fit_power(n_arr, bias, bias_se) if len(ns) >= 3 else None,
        "one_over_n_test": constancy(n_arr, bias, bias_se) if len(ns) >= 2 else None,
        "sd_ratio_unnormalized_to_normalized": {"min": float((sd_u / sd_n).min()), "median": float(np.median(sd_u / sd_n)),
                                                 "max": float((sd_u / sd_n).max())},
        "horizon_check": horizon_check(check_reps, rng) if check_reps else None,
    }


def plot(result: dict, path: Path) -> None:
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    rows, delta = result["rows"], result["exact"]["difference"]
    n = np.array([r["n"] for r in rows], float)
    fig = Figure(figsize=(15, 7))
    FigureCanvasAgg(fig)
    axes = fig.subplots(2, 3)
    for col, (key, label) in enumerate((("normalized", "normalised (eq. 2.2)"), ("unnormalized", "unnormalised (eq. 2.1)"))):
        mean = np.array([r[f"{key}_mean"] for r in rows])
        sd = np.array([r[f"{key}_sd"] for r in rows])
        ax = axes[0, col]
        ax.plot(n, mean, "o-", label="empirical mean")
        ax.axhline(delta, ls="--", color="k", label=f"true difference {delta:.2f}")
        if key == "normalized":
            ax.plot(n, delta * (n - 1) / n, ":", color="C3", label="(n−1)/n · Δ (thesis: bias −Δ/n)")
        ax.set_title(f"{label}: mean of R̂(0.3, 0.9) − R̂(0.4, 0.5)", fontsize=9)
        ax.set_xlabel("trials n")
        ax.legend(fontsize=7)
        ax = axes[1, col]
        ax.loglog(n, sd, "o-", label="empirical sd")
        ax.loglog(n, sd[0] * np.sqrt(n[0] / n), ":", color="C3", label="∝ 1/√n")
        ax.set_title(f"{label}: standard deviation", fontsize=9)
        ax.set_xlabel("trials n")
        ax.legend(fontsize=7)
    bias = np.array([r["normalized_bias"] for r in rows])
    se = np.array([r["normalized_bias_se"] for r in rows])
    ax = axes[0, 2]
    ax.errorbar(n, n * bias, yerr=1.96 * n * se, fmt="o-", capsize=2, label="n · bias of D_N (± 1.96 s.e.)")
    ax.axhline(-delta, ls=":", color="C3", label=f"−Δ = {-delta:.1f} (thesis's D: n·bias exactly)")
    ax.axhline(0, color="0.6", lw=0.8)
    ax.set_xscale("log")
    ax.set_title("n · bias: constant if the bias falls as 1/n", fontsize=9)
    ax.set_xlabel("trials n")
    ax.legend(fontsize=7)
    ax = axes[1, 2]
    dt = np.array([r["thesis_D_mean"] for r in rows])
    dts = np.array([r["thesis_D_se"] for r in rows])
    ax.errorbar(n, dt, yerr=1.96 * dts, fmt="o", capsize=2, label="thesis's D: mean (± 1.96 s.e.)")
    ax.plot(n, delta * (n - 1) / n, "-", color="C3", label="(n−1)/n · Δ (exact)")
    ax.set_xscale("log")
    ax.set_title("D = (1/n²) Σ_{i≠j}(r_A^i w_B^j − r_B^i w_A^j), sign of D_N", fontsize=9)
    ax.set_xlabel("trials n")
    ax.legend(fontsize=7)
    fig.suptitle(f"Thesis fig 2.2: data from (0.4, 0.6), left-right world, {result['reps']} repetitions per n")
    fig.tight_layout()
    fig.savefig(path, dpi=110)


def summary(result: dict) -> list[str]:
    """What the figures say about the 1/n claim, in sentences."""
    rows, so = result["rows"], result["second_order"]
    fit, test = result["bias_fit"], result["one_over_n_test"]
    z = [abs(r["normalized_bias"]) / r["normalized_bias_se"] for r in rows]
    nb = [r["n"] * r["normalized_bias"] for r in rows]
    out = [f"bias of D_N over n = {rows[0]['n']}..{rows[-1]['n']}: |bias| / s.e. = {min(z):.1f}..{max(z):.1f}; "
           f"n·bias = {nb[0]:.1f} .. {nb[-1]:.1f}"]
    if test is not None:
        out.append(f"n·bias constant (bias ∝ 1/n)? chi2 = {test['chi2']:.1f} on {test['dof']} dof, p = {test['p_value']:.2g}")
    if fit is not None:
        out.append(f"weighted fit bias = c·n^p: p = {fit['p']:.3f} ± {fit['p_se']:.3f} (s.e. from the biases' errors), "
                   f"reduced chi2 {fit['chi2_per_dof']:.2f}, 95 % interval for p [{fit['p_ci95'][0]:.3f}, "
                   f"{fit['p_ci95'][1]:.3f}]")
    out.append(f"exact second-order term: n·bias(D_N) -> {so['bias_coef']:.4g} and n·var(D_N) -> {so['var_coef']:.4g} "
               f"(sd {np.sqrt(so['var_coef']):.4g}/√n), valid for n >> E_b[w_A²] = {so['E_wA2']:.4g} "
               f"(E_b[w_B²] = {so['E_wB2']:.4g})")
    ex = result["exact"]
    out.append(f"thesis's D = w̄_A·w̄_B·D_N: E[D] = (n−1)/n·Δ exactly, a bias of −Δ/n (E_b[w_A] − 1 = "
               f"{so['E_wA'] - 1:.1e}, E_b[w_A R] − R_A = {so['R_A'] - ex['R_A']:.1e}, exact); its sample means fall "
               f"short of it ({rows[-1]['thesis_D_mean']:.2f} ± {rows[-1]['thesis_D_se']:.2f} at n = {rows[-1]['n']}, "
               f"against {rows[-1]['thesis_D_expected']:.2f}) because, like eq. 2.1's, its mean rests on rare heavy "
               "weights that the repetitions seldom draw (its s.e. is then no guide)")
    return out


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--reps", type=int, default=10_000)
    ap.add_argument("--quick", action="store_true", help="500 repetitions, n = 5, 10, 20, 50, 100")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--out", type=Path, default=DEFAULT_OUT)
    ap.add_argument("--json", action="store_true", help="print the JSON result instead of the table")
    ap.add_argument("--check-reps", type=int, default=None,
                    help="repetitions of the T = 10, 20 control study (default 20,000; 2,000 with --quick; 0: skip)")
    ap.add_argument("--ns", type=lambda v: [int(x) for x in v.split(",")], default=None,
                    help="comma-separated trial counts instead of 5, 10, ..., 100 (e.g. 100,200,400,800,1600); "
                         "results go to fig2_2_ns.json/.png")
    args = ap.parse_args(argv)
    ns = [5, 10, 20, 50, 100] if args.quick else list(range(5, 101, 5))
    stem = "fig2_2"
    if args.ns:
        ns, stem = args.ns, "fig2_2_ns"
    reps = 500 if args.quick and args.reps == 10_000 else args.reps
    t0 = time.perf_counter()
    check = args.check_reps if args.check_reps is not None else (2_000 if args.quick else 20_000)
    result = run(reps, ns, args.seed, check)
    result["seconds"] = time.perf_counter() - t0
    result["summary"] = summary(result)
    args.out.mkdir(parents=True, exist_ok=True)
    (args.out / f"{stem}.json").write_text(json.dumps(result, indent=2))
    plot(result, args.out / f"{stem}.png")
    if args.json:
        print(json.dumps(result, indent=2))
        return 0
    ex = result["exact"]
    print(f"fig 2.2: data from {BEHAVIOUR}, difference R{TARGET_A} - R{TARGET_B} = {ex['R_A']:.4f} - {ex['R_B']:.4f} "
          f"= {ex['difference']:.4f} (exact); {reps} repetitions per n")
    print(f"{'n':>5} {'D_N mean':>9} {'D_N sd':>8} {'bias_N':>8} {'±se':>6} {'n·bias':>8} {'±n·se':>6} {'√n·sd_N':>8}"
          f" {'D_U mean':>9} {'D_U sd':>8} {'√n·sd_U':>8} {'sd_U/sd_N':>9} {'D mean':>8} {'±se':>6} {'(n-1)Δ/n':>8}"
          f" {'ESS A':>6} {'ESS B':>6}")
    for r in result["rows"]:
        n = r["n"]
        print(f"{n:5d} {r['normalized_mean']:9.3f} {r['normalized_sd']:8.3f} {r['normalized_bias']:8.3f} "
              f"{r['normalized_bias_se']:6.3f} {n * r['normalized_bias']:8.1f} {n * r['normalized_bias_se']:6.1f} "
              f"{np.sqrt(n) * r['normalized_sd']:8.2f} {r['unnormalized_mean']:9.1f} {r['unnormalized_sd']:8.1f} "
              f"{np.sqrt(n) * r['unnormalized_sd']:8.1f} {r['unnormalized_sd'] / r['normalized_sd']:9.0f} "
              f"{r['thesis_D_mean']:8.2f} {r['thesis_D_se']:6.2f} {r['thesis_D_expected']:8.2f} "
              f"{r['median_ess_a']:6.1f} {r['median_ess_b']:6.1f}")
    s, q = result["slopes"], result["sd_ratio_unnormalized_to_normalized"]
    print(f"unweighted log-log slopes: normalised bias {s['normalized_bias']:.2f} (1/n: -1), normalised sd "
          f"{s['normalized_sd']:.2f} (1/√n: -0.5), unnormalised sd {s['unnormalized_sd']:.2f}")
    print(f"sd_U / sd_N: min {q['min']:.0f}, median {q['median']:.0f}, max {q['max']:.0f}")
    for line in result["summary"]:
        print(line)
    for hc in result["horizon_check"] or ():
        so = hc["second_order"]
        print(f"control, T = {hc['horizon']} ({hc['reps']} repetitions; E_b[w_A²] = {so['E_wA2']:.3g}): "
              f"exact n·bias -> {so['bias_coef']:.3f}, n·var -> {so['var_coef']:.2f}; measured "
              + ", ".join(f"n = {r['n']}: n·bias {r['n_bias']:.2f} ± {r['n_bias_se']:.2f}, n·var {r['n_var']:.1f}"
                          for r in hc["rows"]))
    print(f"wrote {args.out / (stem + '.json')} and {args.out / (stem + '.png')}; {result['seconds']:.1f} s")
    return 0


if __name__ == "__main__":
    sys.exit(main())
