"""Thesis fig 3.5: blind load-unload, internal versus external memory (normalised IS).

Blind load-unload (3 cells, one observation, optimum 25 deliveries in 100 steps):

* internal memory: a 4-state finite-state controller, greedy, random start;
* external memory: k = 4 (observations = the 4 memory states, actions = (move, write),
  8 of them), a factored table π_a(m, a) π_m(m, m') (the controller's factoring),
  greedy, random start.

Each policy used is judged by its exact expected deliveries. Printed: the number of
trials each needs to reach ≥ 20 deliveries (median over runs; a run that never gets
there within its trials counts as beyond the horizon) and the ratio external /
internal (the thesis reports about 10x).

    python benchmarks/fig3_5_blind.py [--quick] [--runs 10] [--trials-internal 40] [--trials-external 100]
        [--out DIR] [--json]
"""

from __future__ import annotations

import json
import math
import sys
import time

import _harness as H

ENV = "isreplay/BlindLoadUnload-v0"
OPTIMUM = 25.0
TARGET = 20.0
PARTS = ("internal", "external")


def spec(part: str, seed: int, trials: int) -> H.RunSpec:
    if part == "internal":
        return H.RunSpec(ENV, "fsc", trials, seed, memory_states=4, init="random", label="IS, internal memory (4 states)")
    return H.RunSpec(ENV, "factored", trials, seed, external_memory=4, init="random", label="IS, external memory (k=4)")


def main(argv=None) -> int:
    p = H.base_parser(__doc__, runs=10, trials=0)
    p.set_defaults(trials=None)
    p.add_argument("--parts", default=",".join(PARTS))
    p.add_argument("--trials-internal", type=int, default=40)
    p.add_argument("--trials-external", type=int, default=100)
    p.add_argument("--quick", action="store_true", help="the quick tier: 2 runs; 10 internal, 20 external trials "
                                                        "(options given still win)")
    args = p.parse_args(argv)
    if args.quick:
        p.set_defaults(runs=2, trials_internal=10, trials_external=20)
        args = p.parse_args(argv)
    parts = [s.strip() for s in args.parts.split(",") if s.strip()]
    if any(s not in PARTS for s in parts):
        p.error(f"parts must be among {', '.join(PARTS)}")
    trials = {"internal": args.trials_internal, "external": args.trials_external}
    if args.trials is not None:
        trials = {k: args.trials for k in trials}
    t0 = time.perf_counter()
    results = H.run_many([spec(part, s, trials[part]) for part in parts for s in range(args.runs)], args.workers)
    wall = time.perf_counter() - t0
    labels = {part: spec(part, 0, 1).label for part in parts}
    by = {part: [r for r in results if r.spec.label == labels[part]] for part in parts}
    curves = {labels[part]: H.curves_of(rs) for part, rs in by.items()}
    reach = {}
    for part in parts:
        c = curves[labels[part]]
        med, firsts = H.median_trials_to(c, TARGET)
        reach[part] = {"median_first_trial": med, "first_trial_per_seed": firsts, "trials": c.shape[1],
                       "runs_reaching": sum(f is not None for f in firsts), "runs": c.shape[0],
                       "final_per_seed": c[:, -1], "best_per_seed": c.max(axis=1)}
    ratio = None
    if set(parts) == set(PARTS):
        mi, me = reach["internal"]["median_first_trial"], reach["external"]["median_first_trial"]
        ratio = me / mi if math.isfinite(mi) and math.isfinite(me) else None
    path = H.plot_curves(curves, args.out / "fig3_5_blind.png",
                         f"blind load-unload (fig 3.5): exact expected deliveries of the policy used (optimum {OPTIMUM:g})",
                         "expected deliveries")
    report = {
        "figure": "3.5", "env": ENV, "runs": args.runs, "trials": trials, "optimum": OPTIMUM, "target": TARGET,
        "wall_seconds": wall, "run_seconds": {part: [r.seconds for r in rs] for part, rs in by.items()},
        "at_trials": {labels[part]: H.summary_at(curves[labels[part]], _checkpoints(trials[part])) for part in parts},
        "reach": reach, "ratio_external_over_internal": ratio, "png": str(path),
        "runs_detail": [H.run_record(r) for r in results],
    }
    H.write_json(report, args.out / "fig3_5_blind.json")
    if args.json:
        report.pop("runs_detail")
        print(json.dumps(H.to_jsonable(report), indent=1))
        return 0
    for part in parts:
        ts = _checkpoints(trials[part])
        H.print_table([f"trial {t}" for t in ts], [[H.fmt_q(report["at_trials"][labels[part]][t], 2) for t in ts]],
                      f"{labels[part]}: exact expected deliveries, median [q1, q3] (min–max) over {args.runs} runs")
    rows = []
    for part in parts:
        r = reach[part]
        med = r["median_first_trial"]
        rows.append([labels[part], r["trials"], f"{r['runs_reaching']}/{r['runs']}",
                     f"> {r['trials']}" if med == math.inf else f"{med:g}",
                     " ".join("-" if f is None else str(f) for f in r["first_trial_per_seed"])])
    H.print_table(["learner", "trials", "runs reaching ≥20", "median trials to ≥20", "per seed"], rows,
                  f"Trials to reach ≥ {TARGET:g} expected deliveries")
    if set(parts) == set(PARTS):
        if ratio is not None:
            print(f"ratio external / internal (medians): {ratio:.1f}x (thesis: about 10x)")
        else:
            e = reach["external"]
            print("ratio external / internal: not measurable, a median is beyond its horizon "
                  f"(external: {e['runs_reaching']}/{e['runs']} runs reach {TARGET:g} within {e['trials']} trials; "
                  f"lower bound {e['trials'] / reach['internal']['median_first_trial']:.1f}x)"
                  if math.isfinite(reach["internal"]["median_first_trial"]) else
                  "ratio external / internal: internal memory's median is beyond its horizon")
    print(f"plot: {path}")
    print(f"wall time {wall:.1f} s; run times (s): "
          + ", ".join(f"{part} {sum(report['run_seconds'][part]):.1f}" for part in parts))
    return 0


def _checkpoints(n: int) -> list[int]:
    return sorted({t for t in (1, 5, 10, 20, 40, 100, 200, 300, n) if t <= n})


if __name__ == "__main__":
    sys.exit(main())
