"""Benchmark: coverage of the confidence intervals of isreplay.intervals (issue 14).

Left-right world (thesis §2.7), trials split equally among three tabular behaviour
policies (P(left | obs 0), P(left | obs 1)) = (0.3, 0.7), (0.5, 0.5), (0.2, 0.9);
n = 50, 200 and 1,000 trials; targets (0.35, 0.8) and (0.4, 0.7) near the data and
the optimum (0.41, 1.0) far from it. Each repetition draws a fresh data set with a
vectorised rollout (numpy, all trials at once, the dynamics of
``isreplay.worlds.leftright``), builds a :class:`~isreplay.estimators.ReplayData` in
memory, and computes each method's 95 % interval of the normalised estimate (eq. 2.2)
from one shared set of bootstrap resamples. Coverage is counted against the exact
value (``isreplay.exact``); for HCOPE (a lower bound) the rate at which the bound
holds. The table also gives the mean width (over the intervals with both ends), and
the share of repetitions whose interval output says it is unreliable (low ESS, weight
concentration, heavy Pareto tail).

    python benchmarks/ci_coverage.py [--reps 500] [--resamples 1000] [--quick] [--json]

``--quick``: 40 repetitions and 400 resamples (a smoke run of a minute or so).
"""

from __future__ import annotations

import os

for _var in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS", "NUMEXPR_NUM_THREADS"):
    os.environ.setdefault(_var, "1")

import argparse
import json
import time

import numpy as np

from isreplay.data import TrialBatch
from isreplay.estimators import MixtureEstimator, ReplayData
from isreplay.exact import exact_returns
from isreplay.intervals import (
    DEFAULT_BOOTSTRAP,
    IntervalInputs,
    bca_interval,
    bootstrap_stats,
    hcope_bounds,
    jackknife_estimates,
    m_out_of_n,
    pareto_khat,
    percentile_interval,
    reliability_notes,
    studentized_interval,
)
from isreplay.policies import TabularPolicy
from isreplay.worlds.leftright import leftright_model

BEHAVIOURS = ((0.3, 0.7), (0.5, 0.5), (0.2, 0.9))
TARGETS = {"near (0.35, 0.8)": (0.35, 0.8), "near (0.4, 0.7)": (0.4, 0.7), "far (0.41, 1.0)": (0.41, 1.0)}
SIZES = (50, 200, 1000)
METHODS = ("normal", "percentile", "studentized", "bca", "m-out-of-n", "bernstein", "hcope")
HORIZON, N_CELLS = 100, 8
#: every return of left-right lies in [0, T]: its reward_space is [0, 1] per step
RETURN_RANGE = (0.0, float(HORIZON))


def tabular(p: tuple[float, float]) -> TabularPolicy:
    return TabularPolicy([[p[0], 1 - p[0]], [p[1], 1 - p[1]]])


def rollout(probs: np.ndarray, rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """``(observations, actions, rewards)`` ``[n, T]`` of left-right trials, trial i under
    the tabular policy ``probs[i]`` = (P(left | obs 0), P(left | obs 1)): start in cell 3,
    deterministic moves clipped at the ends, +1 for entering cell 1, 2 or 3."""
    n = len(probs)
    half = N_CELLS // 2
    pos = np.full(n, half - 1)
    obs = np.empty((n, HORIZON), np.int64)
    act = np.empty((n, HORIZON), np.int64)
    rew = np.zeros((n, HORIZON))
    rows = np.arange(n)
    for t in range(HORIZON):
        x = (pos >= half).astype(np.int64)
        left = rng.random(n) < probs[rows, x]
        nxt = np.clip(np.where(left, pos - 1, pos + 1), 0, N_CELLS - 1)
        rew[:, t] = (nxt != pos) & (nxt >= 1) & (nxt <= half - 1)
        obs[:, t], act[:, t] = x, np.where(left, 0, 1)
        pos = nxt
    return obs, act, rew


def make_data(n: int, rng: np.random.Generator) -> ReplayData:
    """n trials split equally (in turn) among :data:`BEHAVIOURS`, as in-memory ReplayData."""
    which = np.arange(n) % len(BEHAVIOURS)
    obs, act, rew = rollout(np.array(BEHAVIOURS)[which], rng)
    offsets = np.arange(n + 1, dtype=np.int64) * HORIZON
    batch = TrialBatch(obs.ravel(), act.ravel(), rew.reshape(-1, 1), offsets, 2, 2, ("reward",))
    return ReplayData(batch, [tabular(p) for p in BEHAVIOURS], which)


def one_rep(n: int, targets: dict, rng: np.random.Generator, resamples: int, level: float) -> dict:
    """Every method's interval for every target on one fresh data set."""
    data = make_data(n, rng)
    inputs = IntervalInputs.from_data(data)
    alpha = 1 - level
    from scipy.special import ndtri

    z = ndtri(1 - alpha / 2)
    out = {}
    for name, pol in targets.items():
        lt = pol.log_likelihood(data.batch)
        est = MixtureEstimator().estimate(pol, data)
        theta = np.array([est.value()])
        se = np.array([est.sources["reward"].stderr])
        lw = lt - data.log_density
        unreliable = bool(reliability_notes(est, pareto_khat(lw), n))
        res = {"unreliable": unreliable, "undefined": bool(est.degenerate), "ess": est.sources["reward"].ess}
        lo, _ = hcope_bounds(inputs, lt, RETURN_RANGE, alpha / 2, rng)
        hi, _ = hcope_bounds(inputs, lt, RETURN_RANGE, alpha / 2, rng, upper=True)
        res["bernstein"] = (float(lo[0]), float(hi[0]))
        lb, _ = hcope_bounds(inputs, lt, RETURN_RANGE, alpha, rng)
        res["hcope"] = (float(lb[0]), np.inf)
        if not np.isfinite(theta).all():  # every weight zero: no estimate, so no bootstrap interval
            for m in ("normal", "percentile", "studentized", "bca", "m-out-of-n"):
                res[m] = (np.nan, np.nan)
            out[name] = res
            continue
        res["normal"] = (theta[0] - z * se[0], theta[0] + z * se[0])
        boot = bootstrap_stats(inputs, lt, True, resamples, rng)
        res["percentile"] = tuple(float(v[0]) for v in percentile_interval(boot.values, alpha))
        res["studentized"] = tuple(float(v[0]) for v in studentized_interval(theta, se, boot.values, boot.stderr, alpha))
        jack = jackknife_estimates(inputs.log_lik, inputs.policy_of, lt, inputs.returns, True, inputs.fixed)
        res["bca"] = tuple(float(v[0]) for v in bca_interval(theta, boot.values, jack, alpha))
        boot_m = bootstrap_stats(inputs, lt, True, resamples, rng, m_out_of_n(n))
        res["m-out-of-n"] = tuple(float(v[0]) for v in studentized_interval(theta, se, boot_m.values, boot_m.stderr,
                                                                            alpha))
        out[name] = res
    return out


def run(reps: int, resamples: int, sizes=SIZES, level: float = 0.95, seed: int = 0) -> dict:
    model = leftright_model(N_CELLS, HORIZON)
    targets = {k: tabular(p) for k, p in TARGETS.items()}
    truth = {k: float(exact_returns(model, pol)[0]) for k, pol in targets.items()}
    rng = np.random.default_rng(seed)
    table = {}
    for n in sizes:
        t0 = time.perf_counter()
        reps_out = [one_rep(n, targets, rng, resamples, level) for _ in range(reps)]
        for name in targets:
            v = truth[name]
            row = {"n": n, "target": name, "exact": v, "reps": reps,
                   "unreliable": float(np.mean([r[name]["unreliable"] for r in reps_out])),
                   "undefined": float(np.mean([r[name]["undefined"] for r in reps_out])),
                   "mean_ess": float(np.mean([r[name]["ess"] for r in reps_out]))}
            for m in METHODS:
                lo = np.array([r[name][m][0] for r in reps_out], float)
                hi = np.array([r[name][m][1] for r in reps_out], float)
                fin = np.isfinite(lo) & np.isfinite(hi)  # widths of the finite intervals
                cover = (lo <= v) & (v <= hi)
                row[m] = {"coverage": float(np.mean(cover)),
                          "width": float(np.mean((hi - lo)[fin])) if m != "hcope" and fin.any() else None,
                          "holds": float(np.mean(lo <= v)),
                          "mean_low": float(np.nanmean(lo))}
            table[(n, name)] = row
        print(f"  n = {n}: {reps} repetitions in {time.perf_counter() - t0:.1f} s", flush=True)
    return {"truth": truth, "rows": list(table.values()), "level": level}


def _fmt(x: float | None) -> str:
    return "-" if x is None else f"{x:.2f}"


def print_table(result: dict) -> None:
    lvl = result["level"]
    print(f"\ncoverage of the {lvl:.0%} intervals of the normalised estimate (eq. 2.2); HCOPE: rate its lower "
          f"bound holds; width: mean high - low")
    head = (f"{'target':<18} {'exact':>7} {'n':>5} {'ESS':>6} {'undef.':>6} {'unrel.':>6} "
            + " ".join(f"{m:>17}" for m in METHODS))
    print(head)
    print(" " * 52 + " ".join(f"{'cover   width':>17}" for _ in METHODS))
    for r in result["rows"]:
        cells = []
        for m in METHODS:
            c = r[m]
            if m == "hcope":
                cells.append(f"{c['holds']:>6.1%} {'lb ' + format(c['mean_low'], '.1f'):>10}")
            else:
                cells.append(f"{c['coverage']:>6.1%} {_fmt(c['width']):>10}")
        print(f"{r['target']:<18} {r['exact']:>7.3f} {r['n']:>5} {r['mean_ess']:>6.1f} {r['undefined']:>6.0%} "
              f"{r['unreliable']:>6.0%} "
              + " ".join(f"{c:>17}" for c in cells))
    print(f"\nthe default (--ci-method bootstrap) is the {DEFAULT_BOOTSTRAP} bootstrap (studentized, resamples of "
          "n^0.8 trials); 'undef.': share of repetitions where every weight is zero, so there is no estimate and "
          "only the bounds (bernstein, hcope) give an interval (counted as not covering); 'unrel.': share whose "
          "interval output says it is unreliable (low ESS, weight concentration, Pareto k > 0.7); widths are means "
          "over the finite intervals")


def print_checks(result: dict) -> None:
    """The issue's must-shows, read off the table."""
    rows = result["rows"]
    near = [r for r in rows if r["target"].startswith("near")]
    big = [r for r in near if r["n"] >= 1000]
    d = DEFAULT_BOOTSTRAP
    print(f"check: default ({d}) covers >= 93% at n >= 1000 for both near targets: "
          + ("yes" if big and all(r[d]["coverage"] >= 0.93 for r in big) else "NO")
          + " (" + ", ".join(f"{r[d]['coverage']:.1%}" for r in big) + ")")
    print(f"check: default beats +-1.96 stderr at every n (near targets): "
          + ("yes" if all(r[d]["coverage"] > r["normal"]["coverage"] for r in near) else "NO")
          + " (" + ", ".join(f"n={r['n']}: {r[d]['coverage']:.1%} vs {r['normal']['coverage']:.1%}" for r in near) + ")")
    print("check: HCOPE's lower bound holds >= 95% at every n and target: "
          + ("yes" if all(r["hcope"]["holds"] >= 0.95 for r in rows) else "NO")
          + f" (lowest {min(r['hcope']['holds'] for r in rows):.1%})")
    far = [r for r in rows if r["target"].startswith("far")]
    print("check: far target flagged (unreliable or undefined) in "
          + ", ".join(f"n={r['n']}: {r['unreliable'] + r['undefined']:.0%}" for r in far) + " of repetitions")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--reps", type=int, default=500)
    ap.add_argument("--resamples", type=int, default=1000)
    ap.add_argument("--sizes", type=str, default=",".join(map(str, SIZES)))
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--quick", action="store_true", help="40 repetitions, 400 resamples")
    ap.add_argument("--json", action="store_true")
    args = ap.parse_args()
    reps, resamples = (40, 400) if args.quick else (args.reps, args.resamples)
    t0 = time.perf_counter()
    result = run(reps, resamples, tuple(int(v) for v in args.sizes.split(",")), seed=args.seed)
    if args.json:
        print(json.dumps(result, indent=2))
    else:
        print_table(result)
        print_checks(result)
    print(f"run time {time.perf_counter() - t0:.1f} s ({reps} repetitions, {resamples} resamples each)")


if __name__ == "__main__":
    main()
