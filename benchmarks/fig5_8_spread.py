"""Thesis fig 5.8: spread against profit in the spread market model at noise 0.2.

For each profit constraint c = −15, −10, …, 15, one run of bounded maximisation
(thesis §4.3; §5.3.2) from an empty store, as ``isreplay learn`` does it:

    isreplay learn isreplay/MarketSpread-v0 --store S --policy-class tabular \\
        --maximize spread --constraint 'profit>=c' --constraint-pessimism 2 --theta 0.03 \\
        --until-stable --env-kwargs '{"noise": 0.2}' --trials MAX --seed SEED --out p.json

(the agent observes the spread, clipped at 4, and only narrows, keeps or widens it; the
midquote follows the built-in reflex of fig 5.7). ``--constraint-pessimism 2`` (the
default here; ``--constraint-pessimism 0`` for the bound on the estimate alone) counts the
bound as met only by the profit estimate less 2·σ̂·√Σw̃²: maximising the spread picks,
among the policies whose profit estimates meet c, those whose estimates happen to be
high, and without it every policy's true profit fell 2-9 below its constraint (seed 0). The policy it writes is judged by
10,000 separate trials (vectorised; the thesis's judgement): its expected profit and
its average spread per step (−spread return / T). Printed: the table, the estimate
each run ended with, and issue 16's must-show: the spread falls monotonically as the
constraint is relaxed (c decreasing; two standard errors of slack) and each policy's
true profit is near its constraint (within ``--near``, default 3 profit units, or
above it where the constraint does not bind). Saved: ``fig5_8_spread.png`` and
``.json`` under ``--out``.

    python benchmarks/fig5_8_spread.py             # 7 constraints, up to 3,000 trials each (11-12 min)
    python benchmarks/fig5_8_spread.py --quick     # constraints -10, 0, 10; 200 trials; 2,000 judging trials
"""

from __future__ import annotations

import argparse
import json
import sys
import tempfile
import time
import warnings
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
import _harness as H  # noqa: E402
import fig5_common as C  # noqa: E402

NOISE = 0.2
CONSTRAINTS = (-15, -10, -5, 0, 5, 10, 15)
NEAR = 3.0
#: ``learn --constraint-pessimism`` of the runs. Measured after the seed fix (seed 0,
#: c = -15 ... 15, up to 3,000 trials, each run ended by the stopping rule after 1,510-2,488;
#: true profit less c): 2: +1.6 ... +2.6 (7/7 within 3; seed 1: +1.0 ... +1.8, 7/7); 3: +2.4 ... +3.3 (5/7). Before the
#: fix (biased trials, 1,500 trials, every run cut at the cap): 0: -9.0 ... -2.2 (2/7); 1:
#: -7.9 ... -1.3 (3/7); 3: -5.1 ... +1.7 (5/7); 4: -4.0 ... +3.2 (5/7).
CONSTRAINT_PESSIMISM = 2.0
#: ``--trials``: the cap of each run. The thesis's runs "numbered only about 2000" trials;
#: with 1,500 every run ended at the cap, before the stopping rule of §5.2.3.
MAX_TRIALS = 3000


@dataclass(frozen=True)
class Job:
    c: float
    seed: int
    trials: int
    eval_trials: int = 10_000
    theta: float | None = C.THETA
    constraint_pessimism: float | None = CONSTRAINT_PESSIMISM


def run_job(job: Job) -> dict:
    from isreplay.api import learn_in_env
    from isreplay.worlds import make_env

    warnings.simplefilter("ignore")
    t0 = time.perf_counter()
    with tempfile.TemporaryDirectory(prefix="isreplay-fig58-", dir=C.scratch_dir()) as tmp:
        result, _ = learn_in_env(C.SPREAD, Path(tmp) / "store", "tabular", job.trials, maximize="spread",
                                 constraints=[f"profit>={job.c:g}"], theta=job.theta, seed=job.seed,
                                 until_stable=C.STABLE_WINDOW, env_kwargs={"noise": NOISE},
                                 constraint_pessimism=job.constraint_pessimism)
    learn_seconds = time.perf_counter() - t0
    env = make_env(C.SPREAD, {"noise": NOISE})
    r = env.unwrapped.controller_returns(result.best.controller(), job.eval_trials,
                                         np.random.default_rng(10_000 + job.seed))
    se = r.std(axis=0, ddof=1) / np.sqrt(len(r))
    horizon = env.unwrapped.horizon
    return {"job": asdict(job), "policy": result.best.to_spec(), "n_trials": result.n_trials,
            "stopped_stable": result.stopped_stable, "estimate_spread": result.best_estimate,
            "profit": float(r[:, 0].mean()), "profit_se": float(se[0]),
            "spread": float(-r[:, 1].mean() / horizon), "spread_se": float(se[1] / horizon),
            "learn_seconds": learn_seconds, "seconds": time.perf_counter() - t0}


def check(rows: list[dict], near: float = NEAR) -> dict:
    """Spread non-increasing as c decreases (2 se slack); profit within ``near`` of c or above it."""
    by_c = sorted(rows, key=lambda r: -r["job"]["c"])  # strictest first: relaxing = moving down the list
    mono = []
    for a, b in zip(by_c, by_c[1:]):
        slack = 2 * np.hypot(a["spread_se"], b["spread_se"])
        mono.append({"from": a["job"]["c"], "to": b["job"]["c"], "spread": (a["spread"], b["spread"]),
                     "ok": bool(b["spread"] <= a["spread"] + slack)})
    near_rows = [{"c": r["job"]["c"], "profit": r["profit"], "off": r["profit"] - r["job"]["c"],
                  "ok": bool(r["profit"] >= r["job"]["c"] - near)} for r in rows]
    tight = [abs(x["off"]) <= near for x in near_rows]
    return {"monotone": all(m["ok"] for m in mono), "steps": mono, "near": near_rows,
            "all_feasible_within": all(x["ok"] for x in near_rows), "within_near_both_sides": int(sum(tight)),
            "runs": len(rows)}


def plot(rows: list[dict], path: Path) -> Path:
    import matplotlib

    matplotlib.use("Agg")
    from matplotlib.figure import Figure

    fig = Figure(figsize=(6.0, 4.2))
    ax = fig.subplots()
    rs = sorted(rows, key=lambda r: r["profit"])
    ax.errorbar([r["profit"] for r in rs], [r["spread"] for r in rs],
                xerr=[r["profit_se"] for r in rs], yerr=[r["spread_se"] for r in rs], fmt="o-", color="k", ms=4)
    for r in rs:
        ax.annotate(f"c={r['job']['c']:g}", (r["profit"], r["spread"]), fontsize=7, xytext=(3, 3),
                    textcoords="offset points")
    ax.set_xlabel("expected profit per day (10,000 trials)")
    ax.set_ylabel("average spread per step")
    ax.set_title("fig 5.8: max spread source s.t. profit >= c, noise 0.2", fontsize=9)
    ax.grid(alpha=0.3)
    C.save_figure(fig, path)
    return path


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--constraints", nargs="+", type=float, default=list(CONSTRAINTS))
    p.add_argument("--seeds", nargs="+", type=int, default=[0])
    p.add_argument("--trials", type=int, default=MAX_TRIALS)
    p.add_argument("--eval-trials", type=int, default=10_000)
    p.add_argument("--near", type=float, default=NEAR)
    p.add_argument("--constraint-pessimism", type=float, default=CONSTRAINT_PESSIMISM, metavar="C",
                   help="learn --constraint-pessimism C: the bound is met only by R̂ − C·σ̂·√Σw̃² "
                        f"(default {CONSTRAINT_PESSIMISM:g}; 0: by the estimate)")
    p.add_argument("--quick", action="store_true", help="constraints -10, 0, 10; 200 trials; 2,000 judging trials")
    p.add_argument("--workers", type=int, default=C.MAX_WORKERS)
    p.add_argument("--out", type=Path, default=H.DEFAULT_OUT)
    p.add_argument("--json", action="store_true")
    args = p.parse_args(argv)
    if args.quick:
        args.constraints, args.trials, args.eval_trials = [-10.0, 0.0, 10.0], 200, 2000
    t0 = time.perf_counter()
    jobs = [Job(c, s, args.trials, args.eval_trials, constraint_pessimism=args.constraint_pessimism)
            for c in args.constraints for s in args.seeds]

    def note(r: dict) -> None:
        print(f"  c={r['job']['c']:+g} seed {r['job']['seed']}: profit {r['profit']:.2f}, spread {r['spread']:.3f} "
              f"after {r['n_trials']} trials  ({r['seconds']:.0f} s)", file=sys.stderr, flush=True)

    rows = C.run_all(jobs, args.workers, fn=run_job, note=note)
    seconds = time.perf_counter() - t0
    verdict = {s: check([r for r in rows if r["job"]["seed"] == s], args.near) for s in args.seeds}
    record = {"rows": rows, "check": verdict, "seconds": seconds, "noise": NOISE,
              "constraint_pessimism": args.constraint_pessimism}
    png = plot(rows, args.out / "fig5_8_spread.png")
    H.write_json(record, args.out / "fig5_8_spread.json")
    if args.json:
        print(json.dumps(H.to_jsonable(record), indent=1))
    else:
        H.print_table(["c", "seed", f"profit ({args.eval_trials:,} trials)", "spread per step", "trials", "estimate (spread source)"],
                      [[f"{r['job']['c']:g}", r["job"]["seed"], f"{r['profit']:.2f} ± {r['profit_se']:.2f}",
                        f"{r['spread']:.3f} ± {r['spread_se']:.3f}",
                        f"{r['n_trials']}{' (stable)' if r['stopped_stable'] else ''}",
                        "undefined" if r["estimate_spread"] is None else f"{r['estimate_spread']:.1f}"]
                       for r in sorted(rows, key=lambda r: (r["job"]["seed"], r["job"]["c"]))],
                      title="fig 5.8: maximise the spread source subject to profit >= c (noise 0.2, "
                            f"--constraint-pessimism {args.constraint_pessimism:g})")
        for s, v in verdict.items():
            print(f"seed {s}: spread monotone as the constraint is relaxed: {'yes' if v['monotone'] else 'NO'}; "
                  f"profit >= c - {args.near:g} on {sum(x['ok'] for x in v['near'])}/{v['runs']}, within "
                  f"±{args.near:g} of c on {v['within_near_both_sides']}/{v['runs']}")
        print(f"saved {png}")
    print(f"run time {seconds:.1f} s")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
