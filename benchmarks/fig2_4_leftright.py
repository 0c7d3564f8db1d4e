"""Thesis fig 2.4 (§2.7): learning on the left-right world with tabular policies.

Four settings: greedy policy choice (§2.6) or uniformly random policies, each with the
normalised (eq. 2.2) or the unnormalised (eq. 2.1) estimator. Every run starts from
the uniform policy (greedy) or a random one (random), learn seed = run index. Each
policy used is judged by its exact expected return (optimum 70.093 at (0.41, 1.00)).

For random exploration the policies used do not depend on the estimator (both see the
same data, as in the thesis), so what differs is the greedy optimum of each estimate:
its exact return after 5, 10 and 50 trials is reported for all four settings (for
greedy runs, the policy chosen for the next trial).

Claim checked (issue 13), by the CLI's own reading: ``isreplay learn
isreplay/LeftRight-v0 --policy-class tabular --trials n --seed S --out p.json`` from an
empty store writes a policy worth ≥ 95% of 70.093 (exactly) for at least 8 of seeds
0–9 at n = 10 and 9 of them at n = 20, 30 and 50. ``--first-seed 100 --runs 40`` gives
the held-out check. The curves also show the best policy tried in trials 1..10 and the
policy used at trial 10.

    python benchmarks/fig2_4_leftright.py [--quick] [--runs 10] [--first-seed 0] [--trials 50] [--out DIR] [--json]
"""

from __future__ import annotations

import json
import math
import sys
import time

import _harness as H

ENV = "isreplay/LeftRight-v0"
OPTIMUM = 70.093
TARGET = 0.95 * OPTIMUM
WITHIN = 10
#: the CLI reading's budgets and how many of 10 seeds must reach TARGET at each
CLI_BUDGETS = {10: 8, 20: 9, 30: 9, 50: 9}

SETTINGS = {
    "greedy, normalized": dict(explore="greedy", normalized=True),
    "greedy, unnormalized": dict(explore="greedy", normalized=False),
    "random": dict(explore="random", normalized=True),
}


def specs(runs: int, trials: int, first_seed: int = 0) -> list[H.RunSpec]:
    ck = tuple(n for n in (5, 10, 50) if n <= trials)
    out = []
    for label, kw in SETTINGS.items():
        est = (True, False) if kw["explore"] == "random" else (kw["normalized"],)
        for seed in range(first_seed, first_seed + runs):
            out.append(H.RunSpec(ENV, "tabular", trials, seed, init="cli", checkpoints=ck,
                                 checkpoint_estimators=est, label=label, **kw))
    return out


def main(argv=None) -> int:
    parser = H.base_parser(__doc__, runs=10, trials=50)
    parser.add_argument("--first-seed", type=int, default=0, help="first seed (default 0; 100 for the held-out check)")
    parser.add_argument("--quick", action="store_true", help="the quick tier: 2 runs of 10 trials (options given still win)")
    args = parser.parse_args(argv)
    if args.quick:
        parser.set_defaults(runs=2, trials=10)
        args = parser.parse_args(argv)
    t0 = time.perf_counter()
    seeds = list(range(args.first_seed, args.first_seed + args.runs))
    budgets = [n for n in CLI_BUDGETS if n <= args.trials]
    cli = H.cli_readings(ENV, "tabular", seeds, budgets, args.workers)
    cli_wall = time.perf_counter() - t0
    results = H.run_many(specs(args.runs, args.trials, args.first_seed), args.workers)
    wall = time.perf_counter() - t0
    by = {label: [r for r in results if r.spec.label == label] for label in SETTINGS}
    curves = {label: H.curves_of(rs) for label, rs in by.items()}

    # the greedy optimum of each estimate after n trials
    ck_rows, ck = [], {}
    for label, rs in by.items():
        for est in ("normalized", "unnormalized"):
            if not all(est in r.checkpoint_exact for r in rs):
                continue
            name = f"{label}" if label.startswith("greedy") else f"random, {est}"
            ns = sorted(rs[0].checkpoint_exact[est])
            vals = {n: [r.checkpoint_exact[est][n] for r in rs] for n in ns}
            ck[name] = vals
            ck_rows.append([name] + [H.fmt_q(H.quantiles_of(vals[n])) for n in ns])
    reach = H.count_reaching(curves["greedy, normalized"], TARGET, min(WITHIN, args.trials))
    per_seed = [
        {"seed": r.spec.seed, "best_within_10": float(r.exact[:WITHIN].max()),
         "at_trial_10": float(r.exact[min(WITHIN, len(r.exact)) - 1]),
         "first_trial_reaching": H.first_reaching(r.exact, TARGET), "final": float(r.exact[-1])}
        for r in by["greedy, normalized"]
    ]
    path = H.plot_curves(curves, args.out / "fig2_4_leftright.png",
                         f"left-right (fig 2.4): exact return of the policy used, {args.runs} runs", "expected return",
                         optimum=OPTIMUM)
    report = {
        "figure": "2.4", "env": ENV, "runs": args.runs, "trials": args.trials, "optimum": OPTIMUM,
        "target": TARGET, "wall_seconds": wall,
        "run_seconds": {label: [r.seconds for r in rs] for label, rs in by.items()},
        "at_trials": {label: H.summary_at(c, [1, 5, 10, 20, args.trials]) for label, c in curves.items()},
        "estimate_optimum_exact": ck,
        "claim_greedy_normalized_95pct_within_10": {**reach, "required": math.ceil(0.8 * args.runs), "per_seed": per_seed},
        "cli_reading": {"budgets": budgets, "exact_of_out": {s: cli[s] for s in seeds},
                        "reaching": {n: sum(cli[s][n] >= TARGET for s in seeds) for n in budgets},
                        "required_of_10": {n: CLI_BUDGETS[n] for n in budgets}, "wall_seconds": cli_wall},
        "png": str(path),
        "runs_detail": [H.run_record(r) for r in results],
    }
    H.write_json(report, args.out / "fig2_4_leftright.json")
    if args.json:
        report.pop("runs_detail")
        print(json.dumps(H.to_jsonable(report), indent=1))
        return 0
    ts = [t for t in (1, 5, 10, 20, args.trials) if t <= args.trials]
    H.print_table(["setting"] + [f"trial {t}" for t in ts],
                  [[label] + [H.fmt_q(report["at_trials"][label][t]) for t in ts] for label in SETTINGS],
                  f"Fig 2.4 — exact return of the policy used: median [q1, q3] (min–max) over {args.runs} runs "
                  f"(optimum {OPTIMUM})")
    if ck_rows:
        ns = sorted(next(iter(ck.values())))
        H.print_table(["estimate"] + [f"after {n}" for n in ns], ck_rows,
                      "Exact return of the greedy optimum of the estimate after n trials")
    H.print_table(["seed", "best in 1..10", "at trial 10", "first ≥ target", "final"],
                  [[d["seed"], f"{d['best_within_10']:.2f}", f"{d['at_trial_10']:.2f}",
                    d["first_trial_reaching"] or "never", f"{d['final']:.2f}"] for d in per_seed],
                  f"Greedy, normalized: per seed (target {TARGET:.2f} = 95% of {OPTIMUM})")
    H.print_table(["seed"] + [f"learn --trials {n} --out" for n in budgets],
                  [[s] + [f"{cli[s][n]:.2f}" for n in budgets] for s in seeds],
                  "CLI reading: exact return of the policy `isreplay learn --trials n --out` writes (empty store)")
    for n in budgets:
        got = report["cli_reading"]["reaching"][n]
        need_n = math.ceil(CLI_BUDGETS[n] * len(seeds) / 10)
        print(f"claim (CLI reading, --trials {n}): {got}/{len(seeds)} reach {TARGET:.2f} "
              f"(need ≥ {need_n}) -> {'holds' if got >= need_n else 'NOT met'}")
    need = math.ceil(0.8 * reach["runs"])
    ok = reach["best"] >= need
    print(f"claim (≥ {need}/{reach['runs']} reach {TARGET:.2f} within {WITHIN} trials): "
          f"best-within reading {reach['best']}/{reach['runs']}, at-trial-{WITHIN} reading "
          f"{reach['at']}/{reach['runs']} -> {'holds' if ok else 'NOT met'} (best-within reading)")
    print(f"plot: {path}")
    print(f"wall time {wall:.1f} s; run times (s): "
          + ", ".join(f"{label} {sum(report['run_seconds'][label]):.1f}" for label in SETTINGS))
    return 0


if __name__ == "__main__":
    sys.exit(main())
