"""Thesis fig 3.7 (§3.2.2): fully observable left-right, Boltzmann policies.

P(right | cell x) = σ(w₁ x + w₂), features ``leftright_full``, weights in [-2, 2]²;
the exact optimum is 85.688 at (-1.16, 2.00). Greedy choice (start w = 0) and random
policies (uniform in the box); normalised estimator. Each policy used is judged by its
exact expected return; for both settings the greedy optimum of the estimate after 5,
10 and 50 trials is judged too (for greedy runs, the policy chosen for the next trial).

    python benchmarks/fig3_7_leftright_full.py [--quick] [--runs 10] [--trials 50] [--out DIR] [--json]
"""

from __future__ import annotations

import json
import sys
import time

import numpy as np

import _harness as H

ENV = "isreplay/LeftRightFull-v0"
OPTIMUM = 85.688
OPTIMUM_AT = (-1.16, 2.0)
SETTINGS = {"greedy": "greedy", "random": "random"}


def specs(runs: int, trials: int) -> list[H.RunSpec]:
    ck = tuple(n for n in (5, 10, 50) if n <= trials) + ((trials,) if trials not in (5, 10, 50) else ())
    return [H.RunSpec(ENV, "boltzmann", trials, seed, explore=explore, init="cli", checkpoints=ck, label=label)
            for label, explore in SETTINGS.items() for seed in range(runs)]


def main(argv=None) -> int:
    parser = H.base_parser(__doc__, runs=10, trials=50)
    parser.add_argument("--quick", action="store_true", help="the quick tier: 2 runs of 10 trials (options given still win)")
    args = parser.parse_args(argv)
    if args.quick:
        parser.set_defaults(runs=2, trials=10)
        args = parser.parse_args(argv)
    t0 = time.perf_counter()
    results = H.run_many(specs(args.runs, args.trials), args.workers)
    wall = time.perf_counter() - t0
    by = {label: [r for r in results if r.spec.label == label] for label in SETTINGS}
    curves = {f"{label} (policy used)": H.curves_of(rs) for label, rs in by.items()}
    ck = {}
    for label, rs in by.items():
        ns = sorted(rs[0].checkpoint_exact["normalized"])
        ck[label] = {n: [r.checkpoint_exact["normalized"][n] for r in rs] for n in ns}
    final = {label: {"exact": np.array([r.exact[-1] for r in rs]),
                     "weights": [r.final_policy.get("weights") for r in rs],
                     "best_used": np.array([r.exact.max() for r in rs])} for label, rs in by.items()}
    path = H.plot_curves(curves, args.out / "fig3_7_leftright_full.png",
                         f"fully observable left-right (fig 3.7): exact return (optimum {OPTIMUM})", "expected return")
    report = {
        "figure": "3.7", "env": ENV, "runs": args.runs, "trials": args.trials, "optimum": OPTIMUM,
        "optimum_at": OPTIMUM_AT, "wall_seconds": wall,
        "run_seconds": {label: [r.seconds for r in rs] for label, rs in by.items()},
        "at_trials": {name: H.summary_at(c, [1, 5, 10, 20, args.trials]) for name, c in curves.items()},
        "estimate_optimum_exact": ck, "final": final, "png": str(path),
        "runs_detail": [H.run_record(r) for r in results],
    }
    H.write_json(report, args.out / "fig3_7_leftright_full.json")
    if args.json:
        report.pop("runs_detail")
        print(json.dumps(H.to_jsonable(report), indent=1))
        return 0
    ts = [t for t in (1, 5, 10, 20, args.trials) if t <= args.trials]
    H.print_table(["setting"] + [f"trial {t}" for t in ts],
                  [[name] + [H.fmt_q(report["at_trials"][name][t]) for t in ts] for name in curves],
                  f"Fig 3.7 — exact return of the policy used, median [q1, q3] (min–max) over {args.runs} runs")
    ns = sorted(next(iter(ck.values())))
    H.print_table(["setting"] + [f"after {n}" for n in ns],
                  [[label] + [H.fmt_q(H.quantiles_of(ck[label][n]), 2) for n in ns] for label in SETTINGS],
                  f"Exact return of the greedy optimum of the estimate after n trials (optimum {OPTIMUM} at {OPTIMUM_AT})")
    rows = []
    for label in SETTINGS:
        for r in by[label]:
            w = r.final_policy.get("weights") or [float("nan")] * 2
            opt = r.checkpoint_exact["normalized"].get(args.trials, float("nan"))
            rows.append([label, r.spec.seed, f"{r.exact[-1]:.2f}", f"({w[0]:+.2f}, {w[1]:+.2f})",
                         f"{opt:.2f}", f"{opt / OPTIMUM:.1%}"])
    H.print_table(["setting", "seed", f"policy used at trial {args.trials}", "its weights",
                   f"estimate's optimum after {args.trials}", "of optimum"], rows, "Final policies")
    print(f"plot: {path}")
    print(f"wall time {wall:.1f} s; run times (s): "
          + ", ".join(f"{label} {sum(report['run_seconds'][label]):.1f}" for label in SETTINGS))
    return 0


if __name__ == "__main__":
    sys.exit(main())
