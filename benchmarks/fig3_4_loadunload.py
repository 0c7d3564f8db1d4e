"""Thesis fig 3.4 (§3.1.4): load-unload, external versus internal memory.

Three learners, 10 runs each (seeds 0..9), every policy used judged by its exact
expected deliveries (optimum 13):

* REINFORCE with external memory (k = 2: observations (cell, memory), 10 of them;
  actions (move, memory write), 4 of them), the factored table of the IS learner below,
  uniform start, 500 trials;
  step size / decay / baseline: the best of a small grid (``--reinforce-grid`` reruns
  the grid);
* normalised importance sampling with external memory: a factored table over the same
  encoding, π_a(x, m, a) π_m(x, m, m') (20 free parameters, the finite-state
  controller's factoring, so the two memory models differ only in whether the memory is
  logged), greedy, random start (as ``isreplay learn`` does for factored policies), 100
  trials;
* normalised importance sampling with internal memory (a 2-state finite-state
  controller, 20 free parameters), greedy, random start (as ``isreplay learn`` does
  for fsc policies), 50 trials.

Claims checked (issue): internal memory reaches ≥ 12 expected deliveries within 50
trials in ≥ 8 of 10 seeds; external memory within 100 trials in most seeds;
REINFORCE's result within 500 trials reported beside them (the thesis: 2 of 10 runs
near-optimal in about 500). "Within n" is read two ways: the best policy used in
trials 1..n, and the policy used at trial n.

    python benchmarks/fig3_4_loadunload.py [--quick] [--runs 10] [--parts reinforce,external,internal]
        [--trials-reinforce 500] [--trials-external 100] [--trials-internal 50]
        [--reinforce-grid] [--search-tol TOL] [--first-seed S] [--out DIR] [--json]

``--first-seed S`` runs seeds S..S+runs-1 instead of 0..runs-1, for figures on held-out
seeds (the "seeds 100..139" figures below: ``--first-seed 100 --runs 40``).

``--search-tol`` sets both IS learners' search tolerance (default: the library's,
``search.SEARCH_FTOL`` = 1e-6). A tighter one trades the two readings of "within n"
against each other for external memory (figures in the comment above ``spec``).
"""

from __future__ import annotations

import json
import math
import sys
import time

import _harness as H

ENV = "isreplay/LoadUnload-v0"
OPTIMUM = 13.0
TARGET = 12.0

#: The REINFORCE setting used by default: the best of REINFORCE_GRID (seeds 0..2, 500
#: trials, ranked by runs ending at ≥ 12 then by the mean exact return of the final
#: policy, on the factored table: 4.11 here against 2.96 to 3.78 for the other five;
#: ``--reinforce-grid --grid-runs 3``).
REINFORCE_DEFAULT = dict(step_size=0.003, step_decay=0.0, baseline=0.9)
REINFORCE_GRID = [
    dict(step_size=0.001, step_decay=0.0, baseline=0.9),
    dict(step_size=0.003, step_decay=0.0, baseline=0.9),
    dict(step_size=0.01, step_decay=0.0, baseline=0.9),
    dict(step_size=0.003, step_decay=0.0, baseline=0.99),
    dict(step_size=0.01, step_decay=0.0, baseline=0.99),
    dict(step_size=0.03, step_decay=0.01, baseline=0.9),
]

PARTS = ("reinforce", "external", "internal")

# What ``--search-tol`` did (seeds 0..9 unless stated; runs reaching ≥ 12, best policy
# used within the part's trials / the policy used at its last trial; median exact
# return at the last trial):
#
# * external memory, 1e-6 (default): 4/10, 2/10, median 6.25 at trial 100;
#   held-out seeds 100..139: 12/40 best-so-far.
# * external memory, 1e-12: 3/10, 0/10, median 4.28; held-out seeds 100..139: 17/40.
#   (With the neighbour trials before they were tried once each and could move a
#   whole observation's decision: 6/10, 0/10, median 3.50; 14/40 held out.)
#   The tighter climb commits further to the best trial while it alone carries the
#   weight (Σ w̃² ≈ 1), so it finds a ≥ 12 policy more often, but it then also leaves the
#   well-supported good policies for regions where one high-return trial dominates:
#   the policies used stop converging. Not adopted.
# * internal memory, 1e-12: 5/10 within 50 (default 8/10); held-out seeds 100..119:
#   13/20 for both.


def _rf_key(kw: dict) -> str:
    return f"step_size={kw['step_size']:g} step_decay={kw['step_decay']:g} baseline={kw['baseline']}"


def spec(part: str, seed: int, trials: int, rf: dict | None = None, search_tol: float | None = None) -> H.RunSpec:
    if part == "reinforce":
        return H.RunSpec(ENV, "factored", trials, seed, learner="reinforce", external_memory=2, init="uniform",
                         reinforce=tuple(sorted((rf or REINFORCE_DEFAULT).items())),
                         label=f"REINFORCE, external memory ({_rf_key(rf or REINFORCE_DEFAULT)})")
    if part == "external":
        return H.RunSpec(ENV, "factored", trials, seed, external_memory=2, init="random", search_tol=search_tol,
                         label="IS, external memory")
    if part == "internal":
        return H.RunSpec(ENV, "fsc", trials, seed, memory_states=2, init="random", search_tol=search_tol,
                         label="IS, internal memory")
    raise ValueError(part)


def main(argv=None) -> int:
    p = H.base_parser(__doc__, runs=10, trials=0)
    p.set_defaults(trials=None)
    p.add_argument("--parts", default=",".join(PARTS), help="comma-separated subset of " + ",".join(PARTS))
    p.add_argument("--trials-reinforce", type=int, default=500)
    p.add_argument("--trials-external", type=int, default=100)
    p.add_argument("--trials-internal", type=int, default=50)
    p.add_argument("--reinforce-grid", action="store_true",
                   help=f"first run REINFORCE with each of {len(REINFORCE_GRID)} settings and use the best")
    p.add_argument("--grid-runs", type=int, default=None, help="seeds per grid setting (default --runs)")
    p.add_argument("--search-tol", type=float, default=None,
                   help="the IS learners' search tolerance (default: search.SEARCH_FTOL)")
    p.add_argument("--first-seed", type=int, default=0,
                   help="the first run's seed (runs use seeds first..first+runs-1; default 0)")
    p.add_argument("--quick", action="store_true", help="the quick tier: 2 runs; 60 REINFORCE, 20 external, "
                                                        "15 internal trials (options given still win)")
    args = p.parse_args(argv)
    if args.quick:
        p.set_defaults(runs=2, trials_reinforce=60, trials_external=20, trials_internal=15)
        args = p.parse_args(argv)
    if args.first_seed < 0:
        p.error("--first-seed must be >= 0")
    if args.search_tol is not None and not 0.0 < args.search_tol < 1.0:
        p.error("--search-tol must be in (0, 1)")  # before any run (the REINFORCE grid included)
    parts = [s.strip() for s in args.parts.split(",") if s.strip()]
    bad = [s for s in parts if s not in PARTS]
    if bad:
        p.error(f"unknown part(s) {', '.join(bad)}")
    trials = {"reinforce": args.trials_reinforce, "external": args.trials_external, "internal": args.trials_internal}
    if args.trials is not None:
        trials = {k: args.trials for k in trials}
    t0 = time.perf_counter()

    grid_rows, rf, grid_report = [], dict(REINFORCE_DEFAULT), None
    if args.reinforce_grid and "reinforce" in parts:
        g_runs = args.grid_runs or args.runs
        specs = [spec("reinforce", s, trials["reinforce"], kw) for kw in REINFORCE_GRID for s in range(g_runs)]
        res = H.run_many(specs, args.workers)
        grid_report = []
        for kw in REINFORCE_GRID:
            rs = [r for r in res if dict(r.spec.reinforce) == kw]
            c = H.curves_of(rs)
            grid_report.append({**kw, "final_mean": float(c[:, -1].mean()), "final_median": float(H.np.median(c[:, -1])),
                                "runs_reaching": H.count_reaching(c, TARGET, c.shape[1]),
                                "seconds": sum(r.seconds for r in rs)})
        best = max(grid_report, key=lambda d: (d["runs_reaching"]["at"], d["final_mean"]))
        rf = {k: best[k] for k in ("step_size", "step_decay", "baseline")}
        grid_rows = [[_rf_key(d), f"{d['final_mean']:.2f}", f"{d['final_median']:.2f}",
                      f"{d['runs_reaching']['best']}/{d['runs_reaching']['runs']}",
                      f"{d['runs_reaching']['at']}/{d['runs_reaching']['runs']}"] for d in grid_report]

    seeds = range(args.first_seed, args.first_seed + args.runs)
    specs = [spec(part, s, trials[part], rf, args.search_tol) for part in parts for s in seeds]
    results = H.run_many(specs, args.workers)
    wall = time.perf_counter() - t0
    by = {part: [r for r in results if r.spec.label == spec(part, 0, 1, rf).label] for part in parts}
    labels = {part: spec(part, 0, 1, rf).label for part in parts}
    curves = {labels[part]: H.curves_of(rs) for part, rs in by.items()}

    claims = {}
    for part in parts:
        c = curves[labels[part]]
        n = c.shape[1]
        med, firsts = H.median_trials_to(c, TARGET)
        claims[part] = {"within": n, **H.count_reaching(c, TARGET, n), "median_first_trial": med,
                        "first_trial_per_seed": firsts, "final_per_seed": c[:, -1],
                        "best_per_seed": c.max(axis=1)}
    need = {"internal": (math.ceil(0.8 * args.runs), f"≥ {math.ceil(0.8 * args.runs)} of {args.runs}"),
            "external": (args.runs // 2 + 1, f"most (≥ {args.runs // 2 + 1} of {args.runs})"),
            "reinforce": (None, "reported")}
    short = {"reinforce": "REINFORCE, external memory", "external": "IS, external memory",
             "internal": "IS, internal memory"}
    path = H.plot_curves({short[part]: curves[labels[part]] for part in parts}, args.out / "fig3_4_loadunload.png",
                         f"load-unload (fig 3.4): exact expected deliveries of the policy used (optimum {OPTIMUM:g})",
                         "expected deliveries")
    report = {
        "figure": "3.4", "env": ENV, "runs": args.runs, "seeds": [seeds.start, seeds.stop - 1], "trials": trials, "optimum": OPTIMUM, "target": TARGET,
        "wall_seconds": wall, "reinforce_setting": rf, "reinforce_grid": grid_report, "search_tol": args.search_tol,
        "run_seconds": {part: [r.seconds for r in rs] for part, rs in by.items()},
        "at_trials": {labels[part]: H.summary_at(curves[labels[part]], _checkpoints(trials[part])) for part in parts},
        "claims": {part: {**claims[part], "required": need[part][0], "claim": need[part][1]} for part in parts},
        "png": str(path), "runs_detail": [H.run_record(r) for r in results],
    }
    H.write_json(report, args.out / "fig3_4_loadunload.json")
    if args.json:
        report.pop("runs_detail")
        print(json.dumps(H.to_jsonable(report), indent=1))
        return 0
    if grid_rows:
        H.print_table(["REINFORCE setting", "final mean", "final median", "≥12 ever", "≥12 at end"], grid_rows,
                      f"REINFORCE grid ({args.grid_runs or args.runs} seeds, {trials['reinforce']} trials)")
    for part in parts:
        ts = _checkpoints(trials[part])
        H.print_table([f"trial {t}" for t in ts], [[H.fmt_q(report["at_trials"][labels[part]][t], 2) for t in ts]],
                      f"{labels[part]}: exact expected deliveries, median [q1, q3] (min–max) over {args.runs} runs")
    rows = []
    for part in parts:
        c = claims[part]
        req, desc = need[part]
        verdict = "-" if req is None else ("holds" if c["best"] >= req else "NOT met")
        rows.append([labels[part], c["within"], f"{c['best']}/{c['runs']}", f"{c['at']}/{c['runs']}",
                     "never" if c["median_first_trial"] == float("inf") else f"{c['median_first_trial']:g}",
                     desc, verdict])
    H.print_table(["learner", "within", "≥12 best-so-far", "≥12 at last trial", "median first trial", "claim",
                   "verdict (best-so-far)"], rows, f"Claims: exact expected deliveries ≥ {TARGET:g}")
    for part in parts:
        c = claims[part]
        print(f"{labels[part]}: per seed best " + " ".join(f"{v:.1f}" for v in c["best_per_seed"])
              + " | final " + " ".join(f"{v:.1f}" for v in c["final_per_seed"]))
    print(f"plot: {path}")
    print(f"wall time {wall:.1f} s; run times (s): "
          + ", ".join(f"{part} {sum(report['run_seconds'][part]):.1f}" for part in parts))
    return 0


def _checkpoints(n: int) -> list[int]:
    return sorted({t for t in (1, 10, 25, 50, 100, 200, 300, 500, n) if t <= n})


if __name__ == "__main__":
    sys.exit(main())
