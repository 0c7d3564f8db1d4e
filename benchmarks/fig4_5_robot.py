"""Thesis fig 4.5: bounded maximisation in the robot collision world (§4.3.2).

For each bound c in 0.25, 0.5, …, 1.5 on the expected number of collisions and each
seed, one learning run from an empty store through the CLI's own learning,
``isreplay.api.learn_in_env`` (what ``isreplay learn`` calls):

    isreplay learn isreplay/RobotCollision-v0 --store S --policy-class boltzmann \\
        --maximize goal --constraint 'collisions>=-c' --trials N --seed SEED --out p.json

The policy it writes (``p.json``) is judged by ``--eval-trials`` (default 10,000)
separate Monte Carlo trials (``isreplay.evaluate.evaluate_policy``) and exactly, by
enumerating the lattice of reachable positions (``isreplay.worlds.robot_exact``).

Printed: per bound and seed, the learned policy's expected collisions and goal (Monte
Carlo ± se, and exact), the reference frontier of shared/worlds.md (max E[goal]
s.t. E[collisions] ≤ c over Boltzmann policies with |w| ≤ 20, exact, SLSQP; and, at
c = 0.5 and 1.0, the same within the box |w| ≤ 2 that ``learn`` searches), and the
claims of fig 4.5 (issue 13), for bounds 0.5–1.5: measured collisions within 0.15 of
the bound, goal monotone in the bound, and goal ≥ 0.75 × the reference row. The goal
return is the number of steps spent at the goal; the expected time to reach it is
T - E[goal], T = 20. Saved: ``fig4_5_robot.png`` and ``fig4_5_robot.json`` under ``--out``.

    python benchmarks/fig4_5_robot.py                   # 6 bounds x seeds 0 1, 300 trials each
    python benchmarks/fig4_5_robot.py --quick           # bounds 0.5 1.0, 100 trials, 2,000 MC trials
    python benchmarks/fig4_5_robot.py --seeds 0 1 2 3 4 --bounds 0.5 --trials 300
    python benchmarks/fig4_5_robot.py --constraint-pessimism 1   # learn --constraint-pessimism 1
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
GOAL_SHARE = 0.75
BOUNDS = (0.25, 0.5, 0.75, 1.0, 1.25, 1.5)
#: The bounds the claims are checked on (issue 13: "bounds 0.5–1.5").
CLAIM_BOUNDS = (0.5, 0.75, 1.0, 1.25, 1.5)
#: shared/worlds.md's reference frontier: max E[goal] s.t. E[collisions] ≤ c, exact.
REFERENCE = {
    20: {0.25: 3.10, 0.5: 4.34, 0.75: 5.23, 1.0: 6.90, 1.25: 7.66, 1.5: 8.24},
    100: {0.25: 4.25, 0.5: 5.24, 0.75: 6.14, 1.0: 7.72, 1.25: 8.30, 1.5: 8.88},
}
#: The same optimum inside the box |w| ≤ 2 that ``learn``'s Boltzmann class searches by
#: default (``policies.boltzmann.DEFAULT_BOUND``): exact evaluation, SLSQP with finite
#: differences, 5 starts, measured 2026-12-16 (w = (-2, -2, 2, 2, -1.40, 1.55) at 0.5,
#: (-2, -2, 2, 0.99, -2, 2) at 1.0). A one-sided reference like the rows above.
REFERENCE_BOX2 = {0.5: 1.55, 1.0: 2.75}


@dataclass(frozen=True)
class Job:
    c: float
    trials: int
    seed: int
    eval_trials: int = 10_000
    exact: bool = True
    constraint_pessimism: float = 0.0


def run_job(job: Job) -> dict:
    """One ``isreplay learn`` run from an empty store, its policy judged by MC and exactly."""
    from isreplay.api import learn_in_env
    from isreplay.evaluate import evaluate_policy
    from isreplay.policies import load_policy
    from isreplay.worlds import make_env
    from isreplay.worlds.robot_exact import robot_exact

    warnings.simplefilter("ignore")
    t0 = time.perf_counter()
    with tempfile.TemporaryDirectory(prefix="isreplay-fig45-") as tmp:
        out = Path(tmp) / "p.json"
        result, _ = learn_in_env(ENV_ID, Path(tmp) / "store", "boltzmann", job.trials, maximize="goal",
                                 constraints=[f"collisions>={-job.c:g}"], seed=job.seed, out=out,
                                 constraint_pessimism=job.constraint_pessimism or None)
        policy = load_policy(out)
        returns = np.stack([it.returns for it in result.iterations])
    t_learn = time.perf_counter() - t0
    ev = evaluate_policy(make_env(ENV_ID, None), policy, job.eval_trials, seed=10_000 + job.seed)
    s = ev["sources"]
    row = {
        "job": asdict(job),
        "estimate_goal": result.best_estimate,
        "mc": {k: {"value": s[k]["value"], "stderr": s[k]["stderr"]} for k in s},
        "mean_trial_returns": returns.mean(axis=0).tolist(),
        "weights": np.asarray(policy.params).round(4).tolist(),
        "learn_seconds": t_learn,
    }
    if job.exact:
        t1 = time.perf_counter()
        ex = robot_exact(policy, HORIZON)
        row["exact"] = {"goal": float(ex.returns[0]), "collisions": float(ex.returns[1]),
                        "max_states": ex.max_states, "seconds": time.perf_counter() - t1}
    row["seconds"] = time.perf_counter() - t0
    return row


def run_jobs(jobs: list[Job], workers: int) -> list[dict]:
    workers = max(1, min(workers, MAX_WORKERS, len(jobs)))
    out: list[dict | None] = [None] * len(jobs)

    def note(r: dict) -> None:
        j = r["job"]
        print(f"  c={j['c']:.2f} seed={j['seed']}: MC goal {r['mc']['goal']['value']:.2f}, "
              f"collisions {-r['mc']['collisions']['value']:.3f}  ({r['seconds']:.1f} s)", file=sys.stderr, flush=True)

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


def collisions_of(r: dict) -> float:
    """Expected collisions (a count, ≥ 0) of a run, by its Monte Carlo judgement."""
    return -r["mc"]["collisions"]["value"]


def check(results: list[dict], tol: float = TOLERANCE, share: float = GOAL_SHARE) -> dict:
    """The claims of fig 4.5, by the Monte Carlo judgement of each run.

    Per run: |E[collisions] - c| ≤ ``tol``; E[goal] ≥ ``share`` × the |w| ≤ 20 reference.
    Per seed: goal non-decreasing in c (2 standard errors of slack). Each claim is
    decided on the bounds of :data:`CLAIM_BOUNDS` the run covers.
    """
    rows = []
    for r in results:
        c = r["job"]["c"]
        ref = REFERENCE[20].get(c)
        rows.append({
            "c": c, "seed": r["job"]["seed"], "collisions": collisions_of(r), "goal": r["mc"]["goal"]["value"],
            "within_tol": abs(collisions_of(r) - c) <= tol,
            "goal_vs_reference": None if ref is None else r["mc"]["goal"]["value"] / ref,
            "goal_ok": None if ref is None else r["mc"]["goal"]["value"] >= share * ref,
            "claimed": c in CLAIM_BOUNDS,
        })
    claimed = [x for x in rows if x["claimed"]]
    seeds = sorted({r["job"]["seed"] for r in results})
    mono = {}
    for s in seeds:
        rs = sorted((r for r in results if r["job"]["seed"] == s and r["job"]["c"] in CLAIM_BOUNDS),
                    key=lambda r: r["job"]["c"])
        g = [r["mc"]["goal"]["value"] for r in rs]
        e = [r["mc"]["goal"]["stderr"] for r in rs]
        mono[s] = all(g[i + 1] >= g[i] - 2 * (e[i] + e[i + 1]) for i in range(len(g) - 1))
    return {
        "tolerance": tol, "goal_share": share, "runs": rows,
        "n_runs": len(rows), "n_claimed": len(claimed),
        "n_within_tol": sum(x["within_tol"] for x in claimed),
        "n_goal_ok": sum(bool(x["goal_ok"]) for x in claimed),
        "monotone_goal_by_seed": mono,
        "holds": bool(claimed) and all(x["within_tol"] and x["goal_ok"] for x in claimed) and all(mono.values()),
    }


def plot(results: list[dict], path: Path, title: str) -> Path:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, 2, figsize=(10, 4))
    for w, style in ((20, "k--"), (100, "k:")):
        cs = sorted(REFERENCE[w])
        axes[0].plot(cs, [REFERENCE[w][c] for c in cs], style, lw=1, label=f"reference, |w| ≤ {w}")
    axes[0].plot(list(REFERENCE_BOX2), list(REFERENCE_BOX2.values()), "ks", ms=4, mfc="none",
                 label="optimum in the default box |w| ≤ 2")
    seeds = sorted({r["job"]["seed"] for r in results})
    for k, s in enumerate(seeds):
        rs = sorted((r for r in results if r["job"]["seed"] == s), key=lambda r: r["job"]["c"])
        coll = [collisions_of(r) for r in rs]
        goal = [r["mc"]["goal"]["value"] for r in rs]
        cs = [r["job"]["c"] for r in rs]
        axes[0].plot(coll, goal, "o-", color=f"C{k}", label=f"seed {s} (10k MC)")
        for c, x, y in zip(cs, coll, goal):
            axes[0].annotate(f"{c:g}", (x, y), textcoords="offset points", xytext=(3, 3), fontsize=7)
        axes[1].plot(cs, coll, "o-", color=f"C{k}", label=f"seed {s}")
    cmax = max(max(BOUNDS), max(r["job"]["c"] for r in results))
    xs = np.linspace(0, cmax, 2)
    axes[1].plot(xs, xs, "k-", lw=0.8, label="bound")
    axes[1].fill_between(xs, xs - TOLERANCE, xs + TOLERANCE, color="0.85", label=f"±{TOLERANCE}")
    axes[0].set_xlabel("expected collisions")
    axes[0].set_ylabel("expected goal (steps at the goal)")
    axes[1].set_xlabel("collision bound c")
    axes[1].set_ylabel("expected collisions of the learned policy")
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
    p.add_argument("--trials", type=int, default=None, help="trials per learning run (default 300; --quick 100)")
    p.add_argument("--bounds", "--constraints", dest="bounds", nargs="+", type=float, default=None,
                   help="collision bounds c (default 0.25 0.5 ... 1.5; --quick 0.5 1.0)")
    p.add_argument("--seeds", nargs="+", type=int, default=[0, 1])
    p.add_argument("--eval-trials", type=int, default=None, help="Monte Carlo trials per policy (default 10,000; --quick 2,000)")
    p.add_argument("--no-exact", action="store_true", help="skip the exact evaluation (≈ 1 s per policy)")
    p.add_argument("--quick", action="store_true", help="bounds 0.5 1.0, 100 trials, 2,000 MC trials (each overridable)")
    p.add_argument("--constraint-pessimism", type=float, default=0.0, metavar="C",
                   help="learn --constraint-pessimism C: the bound met only by the estimate less C·σ̂·√Σw̃² (default 0)")
    p.add_argument("--workers", type=int, default=MAX_WORKERS)
    p.add_argument("--out", type=Path, default=DEFAULT_OUT)
    p.add_argument("--json", action="store_true")
    a = p.parse_args(argv)
    a.trials = a.trials or (100 if a.quick else 300)
    a.bounds = a.bounds or ([0.5, 1.0] if a.quick else list(BOUNDS))
    a.eval_trials = a.eval_trials or (2_000 if a.quick else 10_000)
    return a


def fmt_table(results: list[dict], checks: dict) -> list[str]:
    head = (f"{'c':>5s} {'seed':>4s} {'coll MC':>8s} {'±':>5s} {'coll ex':>7s} {'goal MC':>7s} {'±':>5s} "
            f"{'goal ex':>7s} {'ref|w|<=20':>10s} {'ref|w|<=2':>9s} {'|coll-c|<=.15':>13s} {'goal>=.75ref':>12s}")
    lines = [head, "-" * len(head)]
    for r, row in zip(results, checks["runs"]):
        g, cl = r["mc"]["goal"], r["mc"]["collisions"]
        ex = r.get("exact")
        ref = REFERENCE[20].get(r["job"]["c"])
        ref2 = REFERENCE_BOX2.get(r["job"]["c"])
        lines.append(
            f"{r['job']['c']:5.2f} {r['job']['seed']:4d} {-cl['value']:8.3f} {cl['stderr']:5.3f} "
            f"{'-' if ex is None else format(-ex['collisions'], '.3f'):>7s} {g['value']:7.2f} {g['stderr']:5.2f} "
            f"{'-' if ex is None else format(ex['goal'], '.2f'):>7s} {'-' if ref is None else format(ref, '.2f'):>10s} "
            f"{'-' if ref2 is None else format(ref2, '.2f'):>9s} "
            f"{str(row['within_tol']):>13s} {str(row['goal_ok']):>12s}")
    return lines


def main(argv=None) -> dict:
    a = parse_args(argv)
    jobs = [Job(float(c), a.trials, s, a.eval_trials, not a.no_exact, a.constraint_pessimism)
            for s in a.seeds for c in a.bounds]
    t0 = time.perf_counter()
    results = run_jobs(jobs, a.workers)
    wall = time.perf_counter() - t0
    checks = check(results)
    title = (f"Robot collision world (thesis fig 4.5): isreplay learn, {a.trials} trials from an empty store, "
             f"{a.eval_trials} MC trials")
    png = plot(results, a.out / "fig4_5_robot.png", title)
    summary = {"settings": vars(a) | {"out": str(a.out)},
               "reference": {str(k): v for k, v in REFERENCE.items()} | {"box2": REFERENCE_BOX2},
               "checks": checks, "runs": results, "wall": wall, "png": str(png)}
    a.out.mkdir(parents=True, exist_ok=True)
    (a.out / "fig4_5_robot.json").write_text(json.dumps(summary, indent=1, default=float) + "\n")
    if a.json:
        print(json.dumps(summary, indent=1, default=float))
        return summary
    print(title)
    print("\n".join(fmt_table(results, checks)))
    print()
    n = checks["n_claimed"]
    print(f"bounds 0.5-1.5: collisions within {TOLERANCE} of the bound {checks['n_within_tol']}/{n}; "
          f"goal >= {GOAL_SHARE} x reference {checks['n_goal_ok']}/{n}; "
          f"goal monotone in c by seed {checks['monotone_goal_by_seed']}; all hold: {checks['holds']}")
    print(f"learn time per run: {np.mean([r['learn_seconds'] for r in results]):.1f} s mean; wall {wall:.1f} s; plot {png}")
    return summary


if __name__ == "__main__":
    main()
