"""Thesis fig 4.3: joint maximisation vs the weighted sum vs the mixture of optima (cooperate world).

Every learned policy is what ``isreplay learn`` gives: one run of the CLI's own learning,
``isreplay.api.learn_in_env``, from an empty store, per method, source-1 weight w and
seed, and the policy it writes (``--out``) is judged by its *exact* expected return on
both sources (dynamic programming on the world's finite model):

    isreplay learn isreplay/Cooperate-v0 --store S --policy-class tabular \\
        --joint --weights w,1-w --trials 150 --seed K --out p.json          # joint
    ... --method mixture --weights w,1-w --trials 150 ...                      # mixture
    ... --method sum --weights w,1-w --trials 60 ...                           # sum

* **joint** (§4.2, fig 4.1): the loop's phases, source 1 alone, then source 2 alone
  (single-source greedy learning, 30 % of the trials each: 45 + 45 of 150), then the
  joint climb from the α-mixture of the per-source optima for the rest (60).
* **mixture** (§4.2.3: "find the optimal policies for each source independently ...
  then compose a final policy that is a weighted mixture"): the same source phases,
  then each trial runs the w-mixture of the per-source optima estimated on the store.
  Its exact return is w R(π₁) + (1 − w) R(π₂), so it traces a straight line in w
  where the learned optima agree across w.
* **sum**: maximise w R₁ + (1 − w) R₂ (one objective, no phases), ``--sum-trials``.

The source phases depend on the seed and the trial count only (not on the weights or
the method), so the benchmark runs them once per seed (:func:`source_phase_store`) and
continues a copy of that store for each weight and method: a separate ``isreplay
learn`` run makes exactly those trials first (tests/test_learn_phases.py checks it),
then resumes in its own phase (phase boundaries are trial counts of the store).

Printed: the table of both sources' exact returns per weight per method, the claims of
the thesis (§4.2.3) checked on it, the per-seed pairs at w = 0.5, timings. Saved:
``fig4_3_cooperate.png`` (three panels, both sources against w) and
``fig4_3_cooperate.json`` under ``--out``.

Claims checked (exact returns of the learned policies):

* the weighted sum jumps from the right arm (0, 28) to the lower arm (21, 21) between
  w = 0.2 and 0.3 and from the lower arm to the left arm (28, 0) between 0.7 and 0.8
  (the exact switch points are 0.25 and 0.75, worlds.md);
* the mixture of the individual optima traces a straight line in w;
* joint maximisation at 0.5/0.5 reaches ≥ 18 on both sources and beats the 0.5/0.5
  mixture on both (issue 13's must-show: on at least 4 of seeds 0–4).

Measured (seeds 0–4, w = 0.5): joint (19.85, 17.83), (20.16, 18.98), (19.57, 19.57),
(20.03, 19.29), (19.80, 19.63): ≥ 18 on both on 4 of 5; mixture about (13.6, 13.3); sum
the lower arm. Seed 0 over every weight: the mixture is a line (largest residual 0.67),
but the sum does **not** switch at 0.25 and 0.75 from an empty store: it learns the
lower arm first and stays there at w = 0 and at 0.3–0.9 (right arm at 0.1–0.2, left
at 1; 120 trials change nothing), where the old protocol (per-source runs first, then
the sum on that store) switched as the thesis says.

Cost: source phases 3–5 s per seed (90 trials); a joint run's 60 joint trials 75–140 s
(about 2 s a trial); a mixture run 5 s, a sum run 1–2 s. ``--methods joint mixture sum
--weights 0.5 --seeds 0 1 2 3 4`` took 264 s on two processes, ``--methods mixture sum``
over the 11 weights of seed 0 41 s; the default (every weight, every method) about 10
minutes a seed.

The arm of a learned weighted-sum policy is the pure strategy its exact returns are
nearest to. With several ``--seeds`` the table and the claims are of the mean over
seeds; the claims are also checked seed by seed (``claims_per_seed`` in the JSON).

    python benchmarks/fig4_3_cooperate.py --methods joint --weights 0.5 --seeds 0 1 2 3 4   # the must-show
    python benchmarks/fig4_3_cooperate.py                    # the figure (every weight; long)
    python benchmarks/fig4_3_cooperate.py --quick            # weight 0.5; 30 and 20 trials
    python benchmarks/fig4_3_cooperate.py --methods mixture sum --seeds 0 1 2
"""

from __future__ import annotations

import os

for _var in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS", "NUMEXPR_NUM_THREADS"):
    os.environ.setdefault(_var, "1")

import argparse
import json
import math
import shutil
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
#: The methods whose runs learn in phases (source 1, source 2, then their own).
PHASED = ("joint", "mixture")
DEFAULT_OUT = Path(__file__).resolve().parent / "out"
MAX_WORKERS = 2
#: The exact returns of the three pure strategies (worlds.md check figures).
ARMS = {"right": (0.0, 28.0), "lower": (21.0, 21.0), "left": (28.0, 0.0)}
#: Default budgets: trials of each joint and mixture run (its source phases included),
#: of each weighted-sum run.
TRIALS, SUM_TRIALS = 150, 60


@dataclass(frozen=True)
class Job:
    """One ``isreplay learn`` run: ``method`` with weights (w, 1 − w), ``trials`` in all."""

    method: str
    weight: float
    trials: int
    seed: int
    floor: float | None = None  # --floor (None: the CLI's default)
    phase_trials: int | None = None  # --phase-trials (None: the CLI's default)
    start: str | None = None  # a store of this run's source phases (same seed, trials, phases): continued


def learn_args(job: Job) -> dict:
    """The keyword arguments of ``learn_in_env`` that the CLI passes for this run."""
    return dict(method=job.method, weights=[job.weight, 1.0 - job.weight], seed=job.seed, floor=job.floor,
                phase_trials=job.phase_trials if job.method in PHASED else None)


def source_phase_store(path: Path, trials: int, seed: int, floor: float | None = None,
                       phase_trials: int | None = None) -> dict:
    """The source phases of a ``trials``-trial joint or mixture run (they depend on the
    seed and the trial count only), as ``learn_in_env`` runs them, in ``path``."""
    from isreplay.api import learn_in_env
    from isreplay.exact import exact_returns
    from isreplay.learn import source_phase_trials
    from isreplay.worlds import finite_model, make_env

    warnings.simplefilter("ignore")
    t0 = time.perf_counter()
    per = phase_trials or source_phase_trials(trials, 2)
    res, _ = learn_in_env(ENV_ID, path, "tabular", min(trials, 2 * per), method="joint", weights=[0.5, 0.5],
                          seed=seed, floor=floor, phase_trials=per)
    model = finite_model(make_env(ENV_ID, None))
    optima = [it.policy for it in res.iterations if it.trial_number in (per, 2 * per)]
    return {"store": str(path), "per_source": per, "n_trials": res.n_trials,
            "phases": [it.phase for it in res.iterations],
            "last_source_policies_exact": [[float(v) for v in exact_returns(model, p)] for p in optima],
            "seconds": time.perf_counter() - t0}


def run_job(job: Job) -> dict:
    """One learning run (``isreplay learn``); the exact returns of the policy it writes."""
    from isreplay.api import learn_in_env
    from isreplay.exact import exact_returns
    from isreplay.policies import load_policy
    from isreplay.worlds import finite_model, make_env

    warnings.simplefilter("ignore")
    t0 = time.perf_counter()
    model = finite_model(make_env(ENV_ID, None))
    stamps: list[float] = []
    with tempfile.TemporaryDirectory(prefix="isreplay-fig43-") as tmp:
        store, out = Path(tmp) / "store", Path(tmp) / "p.json"
        if job.start:
            shutil.copytree(job.start, store)
        res, _ = learn_in_env(ENV_ID, store, "tabular", job.trials, out=out,
                              progress=lambda it: stamps.append(time.perf_counter()), **learn_args(job))
        final = load_policy(out)
    exact = [float(v) for v in exact_returns(model, final)]
    dt = np.diff([t0] + stamps)
    spans = {}
    for it in res.iterations:
        spans[it.phase] = spans.get(it.phase, 0) + 1
    return {
        "job": asdict(job),
        "exact": exact,
        "estimate": res.best_estimate,
        "new_trials_by_phase": spans,
        "seconds": time.perf_counter() - t0,
        "sec_per_trial_last10": float(dt[-10:].mean()) if len(dt) else math.nan,
        "final_policy": final.to_spec(),
    }


def run_jobs(jobs: list[Job], workers: int, verbose: bool = True) -> list[dict]:
    workers = max(1, min(workers, MAX_WORKERS, len(jobs)))
    cost = {"joint": 5.0, "mixture": 1.0, "sum": 0.3}
    order = sorted(range(len(jobs)), key=lambda i: -cost.get(jobs[i].method, 1) * jobs[i].trials)
    out: list[dict | None] = [None] * len(jobs)

    def note(r: dict) -> None:
        if verbose:
            j = r["job"]
            print(f"  {j['method']:7s} w={j['weight']:.2f} seed={j['seed']} trials={j['trials']}: "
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


def mixture_rows(weights: np.ndarray, optima: list[dict]) -> np.ndarray:
    """Exact returns of the w-mixture of one pair of policies (specs), per weight: the
    weighted average of theirs, a straight line in w."""
    from isreplay.exact import exact_returns
    from isreplay.policies import MixturePolicy, policy_from_spec
    from isreplay.worlds import finite_model, make_env

    model = finite_model(make_env(ENV_ID, None))
    comps = [policy_from_spec(o) for o in optima]
    return np.array([exact_returns(model, MixturePolicy(comps, [w, 1.0 - w])) for w in weights])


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
    p.add_argument("--trials", type=int, default=TRIALS,
                   help=f"--trials of each joint and mixture run, source phases included (default {TRIALS})")
    p.add_argument("--sum-trials", type=int, default=SUM_TRIALS,
                   help=f"--trials of each weighted-sum run (default {SUM_TRIALS})")
    p.add_argument("--phase-trials", type=int, default=None,
                   help="--phase-trials of the joint and mixture runs (default: the CLI's, 30%% of --trials each)")
    p.add_argument("--floor", type=float, default=None, help="--floor of every run (default: the CLI's)")
    p.add_argument("--methods", nargs="+", choices=METHODS, default=list(METHODS))
    p.add_argument("--weights", nargs="+", type=float, default=[round(0.1 * i, 1) for i in range(11)],
                   help="source-1 weights (default 0, 0.1, …, 1)")
    p.add_argument("--seeds", nargs="+", type=int, default=[0],
                   help="one run per seed; the table shows the mean exact return over seeds (default 0)")
    p.add_argument("--no-shared-phases", action="store_true",
                   help="run every joint and mixture run from an empty store (default: each seed's source phases "
                        "once, continued for every weight and method; the same trials)")
    p.add_argument("--workers", type=int, default=MAX_WORKERS, help=f"processes (at most {MAX_WORKERS})")
    p.add_argument("--out", type=Path, default=DEFAULT_OUT, help="folder for the PNG and JSON")
    p.add_argument("--json", action="store_true", help="print the results as JSON")
    p.add_argument("--quick", action="store_true", help="the quick tier: weight 0.5; 30 joint/mixture and "
                                                        "20 sum trials (options given still win)")
    args = p.parse_args(argv)
    if args.quick:
        p.set_defaults(weights=[0.5], trials=30, sum_trials=20)
        args = p.parse_args(argv)
    return args


def main(argv=None) -> dict:
    a = parse_args(argv)
    weights = np.asarray(a.weights, float)
    t0 = time.perf_counter()
    tmp = tempfile.TemporaryDirectory(prefix="isreplay-fig43-phases-")
    shared = {}
    if any(m in PHASED for m in a.methods) and not a.no_shared_phases:
        for s in a.seeds:
            shared[s] = source_phase_store(Path(tmp.name) / f"seed{s}", a.trials, s, a.floor, a.phase_trials)
            print(f"  source phases seed={s}: {shared[s]['n_trials']} trials ({shared[s]['per_source']} per source) "
                  f"{shared[s]['seconds']:.1f} s", file=sys.stderr, flush=True)
    jobs = [Job(m, float(w), a.sum_trials if m == "sum" else a.trials, s, a.floor,
                a.phase_trials if m in PHASED else None,
                shared[s]["store"] if m in PHASED and s in shared else None)
            for m in a.methods for w in weights for s in a.seeds]
    results = run_jobs(jobs, a.workers)
    tmp.cleanup()
    wall = time.perf_counter() - t0
    per = {}
    for r in results:
        per.setdefault((r["job"]["method"], r["job"]["weight"]), []).append(r["exact"])
    table = {m: np.array([np.mean(per[(m, float(w))], axis=0) for w in weights]) for m in a.methods}
    claims = check_claims(weights, table)
    per_seed = {}
    if len(a.seeds) > 1:
        for s in a.seeds:
            t = {m: np.array([next(r["exact"] for r in results if r["job"]["seed"] == s
                                   and r["job"]["method"] == m and r["job"]["weight"] == float(w)) for w in weights])
                 for m in a.methods}
            per_seed[s] = check_claims(weights, t)
    half = {s: {m: next((r["exact"] for r in results if r["job"]["seed"] == s and r["job"]["method"] == m
                         and math.isclose(r["job"]["weight"], 0.5)), None) for m in a.methods} for s in a.seeds}
    secs = {m: [r["seconds"] for r in results if r["job"]["method"] == m] for m in a.methods}
    per_trial = {m: [r["sec_per_trial_last10"] for r in results if r["job"]["method"] == m] for m in a.methods}
    title = (f"Cooperate world (thesis fig 4.3): exact returns of `isreplay learn` policies from an empty store; "
             f"{a.trials} trials per joint/mixture run, {a.sum_trials} per sum run; seeds {a.seeds}")
    png = plot(weights, table, a.out / "fig4_3_cooperate.png", title)
    summary = {
        "source_phases": {str(k): {kk: vv for kk, vv in v.items() if kk != "store"} for k, v in shared.items()},
        "settings": {"trials": a.trials, "sum_trials": a.sum_trials, "phase_trials": a.phase_trials, "floor": a.floor,
                     "seeds": a.seeds, "weights": weights.tolist(), "methods": a.methods, "workers": a.workers,
                     "shared_phases": not a.no_shared_phases},
        "table": {m: {f"{w:g}": table[m][i].tolist() for i, w in enumerate(weights)} for m in a.methods},
        "claims": claims,
        "claims_per_seed": {str(k): v for k, v in per_seed.items()},
        "at_half_per_seed": {str(k): v for k, v in half.items()},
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
    if any(v for h in half.values() for v in h.values()):
        print("at w = 0.5, exact (source 1, source 2) per seed:")
        for s_, h in half.items():
            print(f"   seed {s_}: " + ", ".join(f"{m} ({v[0]:.2f}, {v[1]:.2f})" for m, v in h.items() if v is not None))
        if "joint" in a.methods:
            ok = sum(1 for h in half.values() if h.get("joint") is not None and min(h["joint"]) >= 18)
            print(f"   joint >= 18 on both sources: {ok} of {len(half)} seeds")
    print()
    for s_, w_ in shared.items():
        print(f"time source phases (seed {s_}): {w_['seconds']:.1f} s for {w_['n_trials']} trials")
    for m in a.methods:
        print(f"time {m}: {np.mean(secs[m]):.1f} s per run, {np.mean(per_trial[m]):.2f} s per trial (last 10)")
    print(f"run time (wall) {wall:.1f} s on {min(a.workers, MAX_WORKERS)} processes; plot {png}")
    return summary


if __name__ == "__main__":
    main()
