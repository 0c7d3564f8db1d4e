"""Thesis fig 4.3: joint maximisation vs the weighted sum vs the mixture of optima (cooperate world).

Design (every learned policy is judged by its *exact* expected return on both sources,
dynamic programming on the world's finite model):

1. **Per-source runs** (step 1 of the mixture and of the joint method, thesis fig 4.1):
   per seed, single-source greedy learning of source 1 for ``--warmup`` trials, then of
   source 2 for as many more on the same store. The per-source optima are chosen on
   all of it. This store is the common start of every method's run.
2. **mixture** (§4.2.3: "find the optimal policies for each source independently ...
   then compose a final policy that is a weighted mixture"): the one pair of learned
   optima, mixed with weights (w, 1 − w) for every w. Its exact return is
   w R(π₁) + (1 − w) R(π₂), so the curve is a straight line by construction.
3. **joint** and **sum**: for each w a copy of the per-source store and a learning run
   of more trials (``isreplay.learn.learn`` with
   ``choose=PolicyChooser(..., method=M, weights=[w, 1 - w])``): ``--trials`` (20) for
   joint, ``--sum-trials`` (40) for the weighted sum; the policy the loop settles on
   (chosen on all trials) is judged.

Why the weighted sum gets more trials: it is cheap (≈ 3 s a run against 10–45 s for
joint), and with 20 trials it has not settled near w = 0.25. On seed 0 at w = 0.3 the
20-trial sum learner ended at exact (9.14, 23.56), between the right and the lower arm;
on that store the lower arm (floored) is estimated at (16.95, 12.42) against its exact
(19.96, 19.96), the right arm at (5.18, 24.07), so the estimated weighted sum prefers
the mixed policy, and a search started from the lower arm itself climbs to the same
point: the store held too few lower-arm trials (the search start was not the
problem). With 40
trials it ends at (19.94, 19.88) and the switch points hold on seeds 0, 1 and 2.

``--warmup 0`` runs every method (mixture included) as its own learning loop from an
empty store for ``--trials`` (sum: ``--sum-trials``) trials instead. With such short from-scratch runs the
importance weights are dominated by single trials (Σ w̃² ≈ 1): a per-source optimum
is often the lower arm (the right arm was never seen paying 28), the α-mixture start
is then already Pareto-optimal among mixtures, and joint maximisation cannot reach
the cooperative arm; the per-source runs give it accurate starting optima.

The floor is 0.02 by default: with floor ε the best lower-arm policy has exact returns
(18.6, 18.6) at ε = 0.05 and (19.96, 19.96) at ε = 0.02, so "≥ 18 on both" needs the
lower floor to be more than a hair's breadth from the ceiling.

Printed: the table of both sources' exact returns per weight per method, the claims of
the thesis (§4.2.3) checked on it, timings. Saved: ``fig4_3_cooperate.png`` (three
panels, both sources against w) and ``fig4_3_cooperate.json`` under ``--out``.

Claims checked (exact returns of the learned policies):

* the weighted sum jumps from the right arm (0, 28) to the lower arm (21, 21) between
  w = 0.2 and 0.3 and from the lower arm to the left arm (28, 0) between 0.7 and 0.8
  (the exact switch points are 0.25 and 0.75, worlds.md);
* the mixture of the individual optima traces a straight line in w;
* joint maximisation at 0.5/0.5 reaches ≥ 18 on both sources and beats the 0.5/0.5
  mixture on both.

The arm of a learned weighted-sum policy is the pure strategy its exact returns are
nearest to (the learned points near a switch are mixed policies, e.g. (11.6, 22.6) at
w = 0.3 on seed 2, classed as the lower arm).

With several ``--seeds`` the table and the claims are of the mean over seeds; the claims
are also checked seed by seed (printed, and ``claims_per_seed`` in the JSON).

Cost: the per-source runs take 2–5 s per seed; a joint run (20 trials on a store of
80) 3–45 s, a sum run (40 trials) 2–5 s; the default run (one seed) takes about
2–3 minutes on two processes (seeds 0, 1, 2: 151, 174, 112 s).

    python benchmarks/fig4_3_cooperate.py                    # the figure
    python benchmarks/fig4_3_cooperate.py --methods joint --weights 0.5 --seeds 0 1 2
    python benchmarks/fig4_3_cooperate.py --methods mixture sum --seeds 0 1 2   # ≈ 1.5 min
"""

from __future__ import annotations

import os

for _var in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS", "NUMEXPR_NUM_THREADS"):
    os.environ.setdefault(_var, "1")

import argparse
import json
import math
import sys
import tempfile
import time
import warnings
from concurrent.futures import ProcessPoolExecutor, as_completed
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np

ENV_ID = "isreplay/Cooperate-v0"
METHODS = ("joint", "mixture", "sum")
DEFAULT_OUT = Path(__file__).resolve().parent / "out"
MAX_WORKERS = 2
#: The exact returns of the three pure strategies (worlds.md check figures).
ARMS = {"right": (0.0, 28.0), "lower": (21.0, 21.0), "left": (28.0, 0.0)}
#: Default budgets: trials of each per-source run, of each joint run, of each weighted-sum run.
WARMUP, TRIALS, SUM_TRIALS = 40, 20, 40


@dataclass(frozen=True)
class Job:
    method: str
    weight: float
    trials: int  # trials this method's own learning loop adds after the warm-up
    seed: int
    floor: float
    init: str = "uniform"  # "uniform" | "random"
    warmup: str | None = None  # a store holding the per-source learning runs, copied as the start


def _tools():
    from isreplay.api import PolicyChooser, policy_template, store_info_for_env
    from isreplay.exact import exact_returns
    from isreplay.learn import learn
    from isreplay.store import Store
    from isreplay.worlds import finite_model, make_env

    return PolicyChooser, policy_template, store_info_for_env, exact_returns, learn, Store, finite_model, make_env


def per_source_runs(path: Path, per_source: int, seed: int, floor: float, init: str = "uniform") -> dict:
    """Step 1 of the mixture and joint methods, as a learning run: single-source greedy
    learning of source 1 for ``per_source`` trials, then of source 2 for as many more on
    the same store (each source's search sees every trial so far). The store is the
    common start of every method's run; the per-source optima are chosen on all of it."""
    PolicyChooser, policy_template, store_info_for_env, exact_returns, learn, Store, finite_model, make_env = _tools()
    warnings.simplefilter("ignore")
    t0 = time.perf_counter()
    env = make_env(ENV_ID, None)
    model = finite_model(env)
    store = Store.create(path, store_info_for_env(env, ENV_ID, None, None))
    template, sampler = policy_template("tabular", store.info)
    init_pol = sampler(np.random.default_rng(seed)) if init == "random" else None
    for i, name in enumerate(store.info.sources):
        choose = PolicyChooser(store.info, template, maximize=name, floor=floor)
        learn(env, store, template, per_source * (i + 1), source=i, seed=seed + 7919 * i, init=init_pol,
              choose=choose, floor=floor, random_policy=sampler, flat_sources=[i])
    data = store.load()
    optima = [PolicyChooser(store.info, template, maximize=name, floor=floor)(data)[0] for name in store.info.sources]
    return {"store": str(path), "optima": [o.to_spec() for o in optima],
            "optima_exact": [[float(v) for v in exact_returns(model, o)] for o in optima],
            "seconds": time.perf_counter() - t0}


def run_job(job: Job) -> dict:
    """One learning run; the exact returns of the final choice and of every used policy."""
    import shutil

    PolicyChooser, policy_template, store_info_for_env, exact_returns, learn, Store, finite_model, make_env = _tools()
    warnings.simplefilter("ignore")
    t0 = time.perf_counter()
    env = make_env(ENV_ID, None)
    model = finite_model(env)
    stamps: list[float] = []
    with tempfile.TemporaryDirectory(prefix="isreplay-fig43-") as tmp:
        if job.warmup:
            shutil.copytree(job.warmup, Path(tmp) / "store")
            store = Store.open(Path(tmp) / "store")
        else:
            store = Store.create(Path(tmp) / "store", store_info_for_env(env, ENV_ID, None, None))
        start = store.load().n_trials
        template, sampler = policy_template("tabular", store.info)
        choose = PolicyChooser(store.info, template, method=job.method, weights=[job.weight, 1.0 - job.weight],
                              floor=job.floor)
        init = sampler(np.random.default_rng(job.seed)) if job.init == "random" else None
        res = learn(env, store, template, start + job.trials, seed=job.seed, init=init, choose=choose,
                    floor=job.floor, random_policy=sampler, flat_sources=choose.driving_sources,
                    progress=lambda it: stamps.append(time.perf_counter()))
        # the policy the loop settles on: chosen on all the trials (learn's final best is
        # the choice made for the last trial, on n - 1 trials)
        final = choose(store.load())[0]
    exact = [float(v) for v in exact_returns(model, final)]
    used = [[float(v) for v in exact_returns(model, it.policy)] for it in res.iterations]
    dt = np.diff([t0] + stamps)
    return {
        "job": asdict(job),
        "exact": exact,
        "used_exact": used,
        "estimate": res.best_estimate,
        "seconds": time.perf_counter() - t0,
        "sec_per_trial_last10": float(dt[-10:].mean()) if len(dt) else math.nan,
        "final_policy": final.to_spec(),
    }


def run_jobs(jobs: list[Job], workers: int, verbose: bool = True) -> list[dict]:
    workers = max(1, min(workers, MAX_WORKERS, len(jobs)))
    cost = {"joint": 5.0, "mixture": 1.0, "sum": 0.3}
    order = sorted(range(len(jobs)), key=lambda i: -cost.get(jobs[i].method, 1) * jobs[i].trials ** 2)
    out: list[dict | None] = [None] * len(jobs)

    def note(r: dict) -> None:
        if verbose:
            j = r["job"]
            print(f"  {j['method']:7s} w={j['weight']:.2f} seed={j['seed']} floor={j['floor']} init={j['init']}: "
                  f"exact ({r['exact'][0]:.2f}, {r['exact'][1]:.2f})  {r['seconds']:.1f} s", file=sys.stderr, flush=True)

    if workers == 1:
        for i in order:
            out[i] = run_job(jobs[i])
            note(out[i])
        return out  # type: ignore[return-value]
    with ProcessPoolExecutor(max_workers=workers) as pool:
        futs = {pool.submit(run_job, jobs[i]): i for i in order}
        for f in as_completed(futs):
            out[futs[f]] = f.result()
            note(out[futs[f]])
    return out  # type: ignore[return-value]


# --------------------------------------------------------------------------- claims
def nearest_arm(point) -> str:
    p = np.asarray(point, float)
    return min(ARMS, key=lambda a: float(np.linalg.norm(p - np.asarray(ARMS[a]))))


def sum_jumps(weights: np.ndarray, values: np.ndarray) -> dict:
    """Where the weighted-sum policy changes arm: the arm nearest each learned point,
    and the weight intervals where it changes."""
    arms = [nearest_arm(v) for v in values]
    changes = [(float(weights[i]), float(weights[i + 1]), arms[i], arms[i + 1])
               for i in range(len(arms) - 1) if arms[i] != arms[i + 1]]
    expected = ["right" if w < 0.25 else "left" if w > 0.75 else "lower" for w in weights]
    holds = all(a == e for a, e, w in zip(arms, expected, weights) if abs(w - 0.25) > 1e-9 and abs(w - 0.75) > 1e-9)
    return {"arms": arms, "expected_arms": expected, "changes": changes, "holds": bool(holds)}


def linearity(weights: np.ndarray, values: np.ndarray) -> dict:
    """Least-squares line of each source against w; the largest residual and R²."""
    out = {}
    for k in range(values.shape[1]):
        y = values[:, k]
        A = np.stack([weights, np.ones_like(weights)], axis=1)
        coef, *_ = np.linalg.lstsq(A, y, rcond=None)
        r = y - A @ coef
        ss = float(np.sum((y - y.mean()) ** 2))
        out[f"source{k + 1}"] = {"slope": float(coef[0]), "intercept": float(coef[1]),
                                 "max_abs_residual": float(np.abs(r).max()),
                                 "r2": float(1 - np.sum(r ** 2) / ss) if ss > 0 else 1.0}
    return out


def check_claims(weights: np.ndarray, table: dict[str, np.ndarray], line_tol: float = 1.5) -> dict:
    claims = {}
    if "sum" in table:
        claims["sum_jumps_at_0.25_and_0.75"] = sum_jumps(weights, table["sum"])
    if "mixture" in table and len(weights) >= 3:
        lin = linearity(weights, table["mixture"])
        claims["mixture_straight_line"] = {
            "fit": lin, "tolerance": line_tol,
            "holds": all(v["max_abs_residual"] <= line_tol for v in lin.values())}
    half = np.flatnonzero(np.isclose(weights, 0.5))
    if len(half) and "joint" in table:
        j = table["joint"][half[0]]
        c = {"joint": j.tolist(), "reaches_18_both": bool(np.all(j >= 18))}
        if "mixture" in table:
            m = table["mixture"][half[0]]
            c["mixture"] = m.tolist()
            c["beats_mixture_both"] = bool(np.all(j > m))
        c["holds"] = c["reaches_18_both"] and c.get("beats_mixture_both", True)
        claims["joint_0.5_reaches_18_both_and_beats_mixture"] = c
    return claims


# --------------------------------------------------------------------------- output
def plot(weights: np.ndarray, table: dict[str, np.ndarray], path: Path, title: str) -> Path:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    names = list(table)
    fig, axes = plt.subplots(1, len(names), figsize=(4.2 * len(names), 3.6), sharey=True, squeeze=False)
    for ax, name in zip(axes[0], names):
        v = table[name]
        ax.plot(weights, v[:, 0], "o-", color="C0", label="source 1")
        ax.plot(weights, v[:, 1], "s--", color="C3", label="source 2")
        ax.set_title({"joint": "joint maximisation", "mixture": "mixture of optima",
                      "sum": "weighted-sum maximisation"}.get(name, name), fontsize=10)
        ax.set_xlabel("weight of source 1")
        ax.grid(alpha=0.3)
        ax.set_xlim(-0.02, 1.02)
    axes[0][0].set_ylabel("exact expected return")
    axes[0][0].legend(fontsize=8, loc="center left")
    fig.suptitle(title, fontsize=10)
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


def parse_args(argv=None):
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--warmup", type=int, default=WARMUP,
                   help="trials of each per-source learning run (step 1 of the mixture and joint methods), the "
                        f"common start of every method; 0 = every method learns from an empty store (default {WARMUP})")
    p.add_argument("--trials", type=int, default=TRIALS,
                   help=f"trials each joint learning run adds after the warm-up (default {TRIALS})")
    p.add_argument("--sum-trials", type=int, default=SUM_TRIALS,
                   help=f"trials each weighted-sum learning run adds after the warm-up (default {SUM_TRIALS})")
    p.add_argument("--floor", type=float, default=0.02, help="probability floor of the searches (default 0.02)")
    p.add_argument("--init", choices=("uniform", "random"), default="uniform",
                   help="first policy: the uniform table or a random one seeded by --seeds (default uniform)")
    p.add_argument("--methods", nargs="+", choices=METHODS, default=list(METHODS))
    p.add_argument("--weights", nargs="+", type=float, default=[round(0.1 * i, 1) for i in range(11)],
                   help="source-1 weights (default 0, 0.1, …, 1)")
    p.add_argument("--seeds", nargs="+", type=int, default=[0],
                   help="one run per seed; the table shows the mean exact return over seeds (default 0)")
    p.add_argument("--workers", type=int, default=MAX_WORKERS, help=f"processes (at most {MAX_WORKERS})")
    p.add_argument("--out", type=Path, default=DEFAULT_OUT, help="folder for the PNG and JSON")
    p.add_argument("--json", action="store_true", help="print the results as JSON")
    return p.parse_args(argv)


def mixture_rows(weights: np.ndarray, optima: list[dict]) -> np.ndarray:
    """Exact returns of the w-mixture of one learned pair of per-source optima, per weight
    (thesis §4.2.3: "find the optimal policies for each source independently ... then
    compose a final policy that is a weighted mixture"). A mixture's exact return is
    the weighted average of its components', so the curve is a straight line in w."""
    from isreplay.exact import exact_returns
    from isreplay.policies import MixturePolicy, policy_from_spec
    from isreplay.worlds import finite_model, make_env

    model = finite_model(make_env(ENV_ID, None))
    comps = [policy_from_spec(o) for o in optima]
    return np.array([exact_returns(model, MixturePolicy(comps, [w, 1.0 - w])) for w in weights])


def main(argv=None) -> dict:
    a = parse_args(argv)
    weights = np.asarray(a.weights, float)
    t0 = time.perf_counter()
    tmp = tempfile.TemporaryDirectory(prefix="isreplay-fig43-warmup-")
    warm = {}
    if a.warmup > 0:
        for s in a.seeds:
            warm[s] = per_source_runs(Path(tmp.name) / f"seed{s}", a.warmup, s, a.floor, a.init)
            print(f"  per-source runs seed={s}: optima exact {np.round(warm[s]['optima_exact'], 2).tolist()} "
                  f"{warm[s]['seconds']:.1f} s", file=sys.stderr, flush=True)
    learned = [m for m in a.methods if not (m == "mixture" and warm)]
    own = {"sum": a.sum_trials}  # each method's own trials after the per-source runs
    jobs = [Job(m, float(w), own.get(m, a.trials) + (0 if warm else 2 * a.warmup), s, a.floor, a.init,
                warm[s]["store"] if warm else None)
            for m in learned for w in weights for s in a.seeds]
    results = run_jobs(jobs, a.workers)
    tmp.cleanup()
    wall = time.perf_counter() - t0
    per = {(r["job"]["method"], r["job"]["weight"]): [] for r in results}
    for r in results:
        per[(r["job"]["method"], r["job"]["weight"])].append(r["exact"])
    table = {m: np.array([np.mean(per[(m, float(w))], axis=0) for w in weights]) for m in learned}
    if "mixture" in a.methods and warm:
        table["mixture"] = np.mean([mixture_rows(weights, warm[s]["optima"]) for s in a.seeds], axis=0)
    table = {m: table[m] for m in a.methods}
    claims = check_claims(weights, table)
    per_seed = {}
    if len(a.seeds) > 1:
        for s in a.seeds:
            t = {m: np.array([next(r["exact"] for r in results if r["job"]["seed"] == s
                                   and r["job"]["method"] == m and r["job"]["weight"] == float(w)) for w in weights])
                 for m in learned}
            if "mixture" in a.methods and warm:
                t["mixture"] = mixture_rows(weights, warm[s]["optima"])
            per_seed[s] = check_claims(weights, t)
    secs = {m: [r["seconds"] for r in results if r["job"]["method"] == m] for m in learned}
    per_trial = {m: [r["sec_per_trial_last10"] for r in results if r["job"]["method"] == m] for m in learned}
    title = (f"Cooperate world (thesis fig 4.3): exact returns of learned policies; per-source runs "
             f"{a.warmup} trials each, then {a.trials} trials per joint run, {a.sum_trials} per sum run; "
             f"floor {a.floor}, seeds {a.seeds}")
    png = plot(weights, table, a.out / "fig4_3_cooperate.png", title)
    summary = {
        "warmup": {str(k): {kk: vv for kk, vv in v.items() if kk != "store"} for k, v in warm.items()},
        "settings": {"warmup": a.warmup, "trials": a.trials, "sum_trials": a.sum_trials, "floor": a.floor, "init": a.init, "seeds": a.seeds, "weights": weights.tolist(),
                     "methods": a.methods, "workers": a.workers},
        "table": {m: {f"{w:g}": table[m][i].tolist() for i, w in enumerate(weights)} for m in a.methods},
        "claims": claims,
        "claims_per_seed": {str(k): v for k, v in per_seed.items()},
        "seconds": {"wall": wall, **{m: {"per_run_mean": float(np.mean(s)), "per_trial_last10_mean": float(np.mean(per_trial[m]))}
                                     for m, s in secs.items()}},
        "runs": results,
        "png": str(png),
    }
    a.out.mkdir(parents=True, exist_ok=True)
    (a.out / "fig4_3_cooperate.json").write_text(json.dumps(summary, indent=1, default=float) + "\n")
    if a.json:
        print(json.dumps({k: v for k, v in summary.items() if k != "runs"}, indent=1, default=float))
        return summary
    head = "weight  " + "  ".join(f"{m + ' s1':>10s} {m + ' s2':>10s}" for m in a.methods)
    print(title)
    print(head)
    print("-" * len(head))
    for i, w in enumerate(weights):
        print(f"{w:6.2f}  " + "  ".join(f"{table[m][i, 0]:10.2f} {table[m][i, 1]:10.2f}" for m in a.methods))
    print()
    for name, c in claims.items():
        print(f"claim {name}: {'HOLDS' if c['holds'] else 'FAILS'}")
        if name.startswith("sum"):
            print(f"   arms by weight: {' '.join(c['arms'])}")
            print(f"   changes: {c['changes']}")
        elif name.startswith("mixture"):
            for s, f in c["fit"].items():
                print(f"   {s}: slope {f['slope']:.2f}, max |residual| {f['max_abs_residual']:.2f}, R² {f['r2']:.4f}")
        else:
            print(f"   joint {np.round(c['joint'], 2).tolist()}"
                  + (f" vs mixture {np.round(c['mixture'], 2).tolist()}" if "mixture" in c else ""))
    for s_, cs in per_seed.items():
        print(f"seed {s_}: " + ", ".join(f"{n} {'HOLDS' if c['holds'] else 'FAILS'}" for n, c in cs.items()))
    print()
    for s_, w_ in warm.items():
        print(f"time per-source runs (seed {s_}): {w_['seconds']:.1f} s for 2 x {a.warmup} trials")
    for m in learned:
        print(f"time {m}: {np.mean(secs[m]):.1f} s per run, {np.mean(per_trial[m]):.2f} s per trial (last 10)")
    print(f"wall {wall:.1f} s on {min(a.workers, MAX_WORKERS)} processes; plot {png}")
    return summary


if __name__ == "__main__":
    main()
