"""Thesis fig 2.2 (§2.5): bias and variance of the return-difference estimators.

Data from one policy, (0.4, 0.6) in the left-right world (T = 100); the estimate of
R(0.3, 0.9) − R(0.4, 0.5) from the same n trials, by the normalised (eq. 2.2) and the
unnormalised (eq. 2.1) estimators; n = 5, 10, …, 100; 10,000 independent repetitions
for each n. Printed per n: the empirical mean and standard deviation of each difference
estimator, the exact difference, the normalised bias against the thesis's prediction
for one behaviour policy, E[D_N] = (n − 1)/n · (R_A − R_B) (bias −Δ/n), and n·bias and
√n·sd (constant when the bias falls as 1/n and the sd as 1/√n); then log-log slopes.

The simulation is vectorised: all repetitions' trials for one n are run at once with
numpy, keeping only what the estimators need of a trial of a reactive table, its
observation-action counts N_h(x, a) and its return. The weights are the library's
(:func:`isreplay.policies.tabular.counts_log_likelihood` of the target's and the
behaviour's tables: with one behaviour policy the mixture denominator is its
likelihood) and each repetition's estimates come from
:class:`isreplay.estimators.WeightSums`, the sums every estimate in isreplay uses.

    python benchmarks/fig2_2.py [--reps 10000] [--quick] [--seed 0] [--out DIR] [--json]

Writes ``fig2_2.json`` and ``fig2_2.png`` under ``benchmarks/out/`` (or ``--out``);
``--ns 100,200,500,1000`` runs other trial counts (to ``fig2_2_ns.*``).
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


def difference_estimates(counts: np.ndarray, returns: np.ndarray, reps: int, n: int
                         ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """``(D_N [reps], D_U [reps], ESS [reps, 2])``: R̂(A) − R̂(B) of each repetition's n
    trials, and the effective sample sizes of the weights of A and B."""
    b, ta, tb = table(*BEHAVIOUR), table(*TARGET_A), table(*TARGET_B)
    view = _Counts(counts)
    log_q = counts_log_likelihood(view, b.log_probs.ravel())  # one behaviour: p̄(h) = A(h, b)
    lw = {k: counts_log_likelihood(view, t.log_probs.ravel()) - log_q for k, t in (("A", ta), ("B", tb))}
    r = returns[:, None]
    dn, du, ess = np.empty(reps), np.empty(reps), np.empty((reps, 2))
    for i in range(reps):
        sl = slice(i * n, (i + 1) * n)
        sa = WeightSums.from_log_weights(lw["A"][sl], r[sl])
        sb = WeightSums.from_log_weights(lw["B"][sl], r[sl])
        dn[i] = sa.normalized()[0] - sb.normalized()[0]
        du[i] = sa.unnormalized()[0] - sb.unnormalized()[0]
        ess[i] = sa.ess(), sb.ess()
    return dn, du, ess


def slope(n: np.ndarray, y: np.ndarray) -> float:
    """Least-squares slope of log |y| against log n."""
    return float(np.polyfit(np.log(n), np.log(np.abs(y)), 1)[0])


def run(reps: int, ns: list[int], seed: int) -> dict:
    env = make_env(ENV)
    model = finite_model(env)
    ra, rb = (float(exact_returns(model, table(*p))[0]) for p in (TARGET_A, TARGET_B))
    delta = ra - rb
    rng = np.random.default_rng(seed)
    rows = []
    for n in ns:
        counts, ret = simulate_counts(model, table(*BEHAVIOUR), reps * n, rng)
        dn, du, ess = difference_estimates(counts, ret, reps, n)
        rows.append({
            "n": n,
            "normalized_mean": float(dn.mean()), "normalized_sd": float(dn.std(ddof=1)),
            "unnormalized_mean": float(du.mean()), "unnormalized_sd": float(du.std(ddof=1)),
            "normalized_bias": float(dn.mean() - delta), "predicted_bias": -delta / n,
            "normalized_bias_se": float(dn.std(ddof=1) / np.sqrt(reps)),
            "median_ess_a": float(np.median(ess[:, 0])), "median_ess_b": float(np.median(ess[:, 1])),
        })
    n_arr = np.array(ns, float)
    bias = np.array([r["normalized_bias"] for r in rows])
    sd_n = np.array([r["normalized_sd"] for r in rows])
    sd_u = np.array([r["unnormalized_sd"] for r in rows])
    return {
        "world": ENV, "behaviour": BEHAVIOUR, "target_a": TARGET_A, "target_b": TARGET_B,
        "exact": {"R_A": ra, "R_B": rb, "difference": delta}, "reps": reps, "seed": seed, "rows": rows,
        "slopes": {"normalized_bias": slope(n_arr, bias), "normalized_sd": slope(n_arr, sd_n),
                   "unnormalized_sd": slope(n_arr, sd_u)},
        "sd_ratio_unnormalized_to_normalized": {"min": float((sd_u / sd_n).min()), "median": float(np.median(sd_u / sd_n)),
                                                 "max": float((sd_u / sd_n).max())},
    }


def plot(result: dict, path: Path) -> None:
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    rows, delta = result["rows"], result["exact"]["difference"]
    n = np.array([r["n"] for r in rows], float)
    fig = Figure(figsize=(10, 7))
    FigureCanvasAgg(fig)
    axes = fig.subplots(2, 2)
    for col, (key, label) in enumerate((("normalized", "normalised (eq. 2.2)"), ("unnormalized", "unnormalised (eq. 2.1)"))):
        mean = np.array([r[f"{key}_mean"] for r in rows])
        sd = np.array([r[f"{key}_sd"] for r in rows])
        ax = axes[0, col]
        ax.plot(n, mean, "o-", label="empirical mean")
        ax.axhline(delta, ls="--", color="k", label=f"true difference {delta:.2f}")
        if key == "normalized":
            ax.plot(n, delta * (n - 1) / n, ":", color="C3", label="(n−1)/n · Δ (bias ∝ 1/n)")
        ax.set_title(f"{label}: mean of R̂(0.3, 0.9) − R̂(0.4, 0.5)")
        ax.set_xlabel("trials n")
        ax.legend(fontsize=8)
        ax = axes[1, col]
        ax.loglog(n, sd, "o-", label="empirical sd")
        ax.loglog(n, sd[0] * np.sqrt(n[0] / n), ":", color="C3", label="∝ 1/√n")
        ax.set_title(f"{label}: standard deviation")
        ax.set_xlabel("trials n")
        ax.legend(fontsize=8)
    fig.suptitle(f"Thesis fig 2.2: data from (0.4, 0.6), left-right world, {result['reps']} repetitions per n")
    fig.tight_layout()
    fig.savefig(path, dpi=110)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--reps", type=int, default=10_000)
    ap.add_argument("--quick", action="store_true", help="500 repetitions, n = 5, 10, 20, 50, 100")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--out", type=Path, default=DEFAULT_OUT)
    ap.add_argument("--json", action="store_true", help="print the JSON result instead of the table")
    ap.add_argument("--ns", type=lambda v: [int(x) for x in v.split(",")], default=None,
                    help="comma-separated trial counts instead of 5, 10, ..., 100 (e.g. 100,200,500,1000: where "
                         "the asymptotic 1/n and 1/sqrt(n) rates set in); results go to fig2_2_ns.json/.png")
    args = ap.parse_args(argv)
    ns = [5, 10, 20, 50, 100] if args.quick else list(range(5, 101, 5))
    stem = "fig2_2"
    if args.ns:
        ns, stem = args.ns, "fig2_2_ns"
    reps = 500 if args.quick and args.reps == 10_000 else args.reps
    t0 = time.perf_counter()
    result = run(reps, ns, args.seed)
    result["seconds"] = time.perf_counter() - t0
    args.out.mkdir(parents=True, exist_ok=True)
    (args.out / f"{stem}.json").write_text(json.dumps(result, indent=2))
    plot(result, args.out / f"{stem}.png")
    if args.json:
        print(json.dumps(result, indent=2))
        return 0
    ex = result["exact"]
    print(f"fig 2.2: data from {BEHAVIOUR}, difference R{TARGET_A} - R{TARGET_B} = {ex['R_A']:.4f} - {ex['R_B']:.4f} "
          f"= {ex['difference']:.4f} (exact); {reps} repetitions per n")
    print(f"{'n':>4} {'D_N mean':>9} {'D_N sd':>8} {'bias_N':>8} {'±se':>6} {'-Δ/n':>8} {'n·bias':>7} {'√n·sd_N':>8}"
          f" {'D_U mean':>9} {'D_U sd':>8} {'√n·sd_U':>8} {'sd_U/sd_N':>9} {'ESS A':>6} {'ESS B':>6}")
    for r in result["rows"]:
        n = r["n"]
        print(f"{n:4d} {r['normalized_mean']:9.3f} {r['normalized_sd']:8.3f} {r['normalized_bias']:8.3f} "
              f"{r['normalized_bias_se']:6.3f} {r['predicted_bias']:8.3f} {n * r['normalized_bias']:7.2f} "
              f"{np.sqrt(n) * r['normalized_sd']:8.2f} {r['unnormalized_mean']:9.1f} {r['unnormalized_sd']:8.1f} "
              f"{np.sqrt(n) * r['unnormalized_sd']:8.1f} {r['unnormalized_sd'] / r['normalized_sd']:9.0f} {r['median_ess_a']:6.1f} {r['median_ess_b']:6.1f}")
    s, q = result["slopes"], result["sd_ratio_unnormalized_to_normalized"]
    print(f"log-log slopes: normalised bias {s['normalized_bias']:.2f} (1/n: -1), normalised sd {s['normalized_sd']:.2f}"
          f" (1/√n: -0.5), unnormalised sd {s['unnormalized_sd']:.2f}")
    print(f"sd_U / sd_N: min {q['min']:.0f}, median {q['median']:.0f}, max {q['max']:.0f}")
    print(f"wrote {args.out / (stem + '.json')} and {args.out / (stem + '.png')}; {result['seconds']:.1f} s")
    return 0


if __name__ == "__main__":
    sys.exit(main())
