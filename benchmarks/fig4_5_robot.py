"""Thesis fig 4.5: bounded maximisation in the robot collision world (§4.3.2).

For each collision constraint c in 0.25, 0.5, …, 1.5 (the bound ``collisions>=-c``:
at most c expected collisions) and each seed, one learning run
(``isreplay.learn.learn`` with ``choose=PolicyChooser(info, template, maximize='goal',
constraints=[f'collisions>={-c}'])``, Boltzmann policies on the world's default
``robot`` features, weights in the box [-2, 2]) fills a fresh store; the policy chosen
on all the trials is judged by ``--eval-trials`` (default 10,000) Monte Carlo trials
(``isreplay.evaluate.evaluate_policy``).

Printed: per constraint and seed, the estimate the loop believed, the Monte Carlo goal
return (steps spent at the goal; the expected time to reach the goal is T minus it,
T = 20, for trials that stop there) and expected collisions; the checks that the true
expected collisions lie within 0.15 of each constraint and that the goal return grows
with the constraint. Saved: ``fig4_5_robot.png`` and ``fig4_5_robot.json`` under ``--out``.

NOTE: the world as implemented does not reproduce the worlds.md check figures
(see ``isreplay/worlds/robot.py``); the figures here are as measured.

    python benchmarks/fig4_5_robot.py                     # 6 constraints x 2 seeds, 100 trials
    python benchmarks/fig4_5_robot.py --trials 200 --seeds 0 1 2 --init random
"""

from __future__ import annotations

import os

for _var in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS", "NUMEXPR_NUM_THREADS"):
    os.environ.setdefault(_var, "1")

import argparse
import json
import sys
import tempfile
import time
import warnings
from concurrent.futures import ProcessPoolExecutor, as_completed
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np

ENV_ID = "isreplay/RobotCollision-v0"
DEFAULT_OUT = Path(__file__).resolve().parent / "out"
MAX_WORKERS = 2
HORIZON = 20
TOLERANCE = 0.15


@dataclass(frozen=True)
class Job:
    c: float
    trials: int
    seed: int
    init: str = "uniform"  # "uniform" (all-zero weights) | "random"
    eval_trials: int = 10_000
    explore_first: int = 0  # trials of random policies before the greedy loop


def run_job(job: Job) -> dict:
    from isreplay.api import PolicyChooser, policy_template, store_info_for_env
    from isreplay.evaluate import evaluate_policy
    from isreplay.learn import learn
    from isreplay.store import Store
    from isreplay.worlds import make_env

    warnings.simplefilter("ignore")
    t0 = time.perf_counter()
    env = make_env(ENV_ID, None)
    with tempfile.TemporaryDirectory(prefix="isreplay-fig45-") as tmp:
        store = Store.create(Path(tmp) / "store", store_info_for_env(env, ENV_ID, None, None))
        template, sampler = policy_template("boltzmann", store.info)
        choose = PolicyChooser(store.info, template, maximize="goal", constraints=[f"collisions>={-job.c}"])
        init = sampler(np.random.default_rng(job.seed)) if job.init == "random" else None
        if job.explore_first > 0:
            learn(env, store, template, min(job.explore_first, job.trials), seed=job.seed, init=init,
                  explore="random", random_policy=sampler)
        learn(env, store, template, job.trials, seed=job.seed, init=init, choose=choose, random_policy=sampler,
              flat_sources=choose.driving_sources)
        data = store.load()
        final = choose.run(data)
        sampled_goal = float(data.batch.returns[:, 0].mean())
    t_learn = time.perf_counter() - t0
    ev = evaluate_policy(env, final.policy, job.eval_trials, seed=10_000 + job.seed)
    s = ev["sources"]
    return {
        "job": asdict(job),
        "estimate": {k: v.value for k, v in final.estimate.sources.items()},
        "phase": final.phase,
        "feasible_by_estimate": final.feasible,
        "mc": {k: {"value": s[k]["value"], "stderr": s[k]["stderr"]} for k in s},
        "mean_sampled_goal": sampled_goal,
        "params": np.asarray(final.policy.params).round(4).tolist(),
        "learn_seconds": t_learn,
        "seconds": time.perf_counter() - t0,
    }


def run_jobs(jobs: list[Job], workers: int) -> list[dict]:
    workers = max(1, min(workers, MAX_WORKERS, len(jobs)))
    out: list[dict | None] = [None] * len(jobs)

    def note(r: dict) -> None:
        j = r["job"]
        print(f"  c={j['c']:.2f} seed={j['seed']}: MC goal {r['mc']['goal']['value']:.2f}, "
              f"collisions {r['mc']['collisions']['value']:.3f}  ({r['seconds']:.1f} s)", file=sys.stderr, flush=True)

    if workers == 1:
        for i, j in enumerate(jobs):
            out[i] = run_job(j)
            note(out[i])
        return out  # type: ignore[return-value]
    with ProcessPoolExecutor(max_workers=workers) as pool:
        futs = {pool.submit(run_job, j): i for i, j in enumerate(jobs)}
        for f in as_completed(futs):
            out[futs[f]] = f.result()
            note(out[futs[f]])
    return out  # type: ignore[return-value]


def check(results: list[dict], constraints: list[float], tol: float = TOLERANCE) -> dict:
    """Per run: |E[collisions] - c| ≤ tol (true collisions = -E[source]); per seed: goal
    non-decreasing in c (allowing 2 standard errors of slack)."""
    rows = []
    for r in results:
        c = r["job"]["c"]
        coll = -r["mc"]["collisions"]["value"]
        rows.append({"c": c, "seed": r["job"]["seed"], "collisions": coll, "within_tol": abs(coll - c) <= tol,
                     "meets_bound": coll <= c + 2 * r["mc"]["collisions"]["stderr"]})
    seeds = sorted({r["job"]["seed"] for r in results})
    mono = {}
    for s in seeds:
        rs = sorted((r for r in results if r["job"]["seed"] == s), key=lambda r: r["job"]["c"])
        g = [r["mc"]["goal"]["value"] for r in rs]
        e = [r["mc"]["goal"]["stderr"] for r in rs]
        mono[s] = all(g[i + 1] >= g[i] - 2 * (e[i] + e[i + 1]) for i in range(len(g) - 1))
    return {"tolerance": tol, "runs": rows, "all_within_tol": all(r["within_tol"] for r in rows),
            "n_within_tol": sum(r["within_tol"] for r in rows), "n_runs": len(rows),
            "monotone_goal_by_seed": mono}


def plot(results: list[dict], path: Path, title: str) -> Path:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, 2, figsize=(10, 4))
    seeds = sorted({r["job"]["seed"] for r in results})
    for k, s in enumerate(seeds):
        rs = sorted((r for r in results if r["job"]["seed"] == s), key=lambda r: r["job"]["c"])
        coll = [-r["mc"]["collisions"]["value"] for r in rs]
        goal = [r["mc"]["goal"]["value"] for r in rs]
        cs = [r["job"]["c"] for r in rs]
        axes[0].plot(coll, goal, "o-", color=f"C{k}", label=f"seed {s} (MC)")
        axes[0].plot([-r["estimate"]["collisions"] for r in rs], [r["estimate"]["goal"] for r in rs], "x:",
                     color=f"C{k}", alpha=0.6, label=f"seed {s} (estimate)")
        for c, x, y in zip(cs, coll, goal):
            axes[0].annotate(f"{c:g}", (x, y), textcoords="offset points", xytext=(3, 3), fontsize=7)
        axes[1].plot(cs, coll, "o-", color=f"C{k}", label=f"seed {s}")
    cmax = max(r["job"]["c"] for r in results)
    xs = np.linspace(0, cmax, 2)
    axes[1].plot(xs, xs, "k-", lw=0.8, label="constraint")
    axes[1].fill_between(xs, xs - TOLERANCE, xs + TOLERANCE, color="0.85", label=f"±{TOLERANCE}")
    axes[0].set_xlabel("expected collisions")
    axes[0].set_ylabel("expected goal return (steps at the goal)")
    axes[1].set_xlabel("collision constraint c")
    axes[1].set_ylabel("true expected collisions (10k MC)")
    for ax in axes:
        ax.grid(alpha=0.3)
        ax.legend(fontsize=7)
    fig.suptitle(title, fontsize=10)
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


def parse_args(argv=None):
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--trials", type=int, default=100, help="trials per learning run (default 100)")
    p.add_argument("--constraints", nargs="+", type=float, default=[0.25, 0.5, 0.75, 1.0, 1.25, 1.5])
    p.add_argument("--seeds", nargs="+", type=int, default=[0, 1])
    p.add_argument("--init", choices=("uniform", "random"), default="uniform")
    p.add_argument("--eval-trials", type=int, default=10_000)
    p.add_argument("--explore-first", type=int, default=0,
                   help="run this many trials of random Boltzmann policies before the greedy loop (default 0)")
    p.add_argument("--workers", type=int, default=MAX_WORKERS)
    p.add_argument("--out", type=Path, default=DEFAULT_OUT)
    p.add_argument("--json", action="store_true")
    return p.parse_args(argv)


def main(argv=None) -> dict:
    a = parse_args(argv)
    jobs = [Job(float(c), a.trials, s, a.init, a.eval_trials, a.explore_first) for s in a.seeds for c in a.constraints]
    t0 = time.perf_counter()
    results = run_jobs(jobs, a.workers)
    wall = time.perf_counter() - t0
    checks = check(results, a.constraints)
    title = (f"Robot collision world (thesis fig 4.5): {a.trials} trials ({a.explore_first} random first), "
             f"init {a.init}, {a.eval_trials} MC trials")
    png = plot(results, a.out / "fig4_5_robot.png", title)
    summary = {"settings": vars(a) | {"out": str(a.out)}, "checks": checks, "runs": results, "wall": wall, "png": str(png)}
    a.out.mkdir(parents=True, exist_ok=True)
    (a.out / "fig4_5_robot.json").write_text(json.dumps(summary, indent=1, default=float) + "\n")
    if a.json:
        print(json.dumps(summary, indent=1, default=float))
        return summary
    print(title)
    head = (f"{'c':>5s} {'seed':>4s} {'est goal':>8s} {'est coll':>8s} {'MC goal':>8s} {'±':>5s} {'MC coll':>8s} {'±':>5s} "
            f"{'time-to-goal':>12s} {'|coll-c|<=.15':>13s}  phase")
    print(head)
    print("-" * len(head))
    for r, row in zip(results, checks["runs"]):
        g, cl = r["mc"]["goal"], r["mc"]["collisions"]
        print(f"{r['job']['c']:5.2f} {r['job']['seed']:4d} {r['estimate']['goal']:8.2f} {-r['estimate']['collisions']:8.3f} "
              f"{g['value']:8.2f} {g['stderr']:5.2f} {-cl['value']:8.3f} {cl['stderr']:5.3f} {HORIZON - g['value']:12.2f} "
              f"{str(row['within_tol']):>13s}  {r['phase'][:40]}")
    print()
    print(f"true collisions within {TOLERANCE} of the constraint: {checks['n_within_tol']}/{checks['n_runs']} runs")
    print(f"goal return monotone in c (2-stderr slack), by seed: {checks['monotone_goal_by_seed']}")
    print(f"learn time per run: {np.mean([r['learn_seconds'] for r in results]):.1f} s mean; wall {wall:.1f} s; plot {png}")
    print("(time-to-goal column = T - goal return, T = 20: exact only for trials that reach the goal)")
    return summary


if __name__ == "__main__":
    main()
