"""Thesis fig 5.5: the expected profit of the policies learned by the four classes of §5.2.3.

For each noise level 0, 0.1, …, 1.5 of the basic market world and each class (a table on
the clipped imbalance, a Boltzmann policy on the imbalance with the four features of
§5.2.3, controllers with 2 and 3 memory states on the raw orders), one run of

    isreplay learn isreplay/Market-v0 --store S --policy-class C [--memory-states K] \\
        --env-kwargs '{"noise": N, "observation": ...}' --theta 0.03 --until-stable \\
        --trials MAX --seed SEED --init hold.json --out p.json

from an empty store (θ = 0.03 and the stopping rule of §5.2.3: 20 trials in a row with
no parameter moving more than 0.01 and the estimate moving at most 0.1; otherwise the
run stops at MAX trials). The policy it writes is judged exactly (the market chain of
``isreplay.worlds.market_exact``; the thesis used 10,000 trials) and compared with the
best threshold policy at that noise (fig 5.1's solid line). Printed: the table of
exact profits, trials used and whether the stopping rule fired; the must-show of issue
16 (the table learned at noise 0.2 and 1.0 within 2 profit units of the best
threshold). Saved: ``fig5_5_learned.png`` and ``.json`` (with every learned policy,
which ``fig5_6_transfer.py --from`` reuses) under ``--out``.

The first policy (``--init``): by default one that holds its quote and moves it only
with the search's floor probability (``fig5_common.hold_start``; the thesis does not say
what its runs started from). At noise 0.2 exact gradient ascent from this start ends at
the k = 2 table, 4.0 below the best threshold, while from the uniform start it ends at
k = 1 (``fig5_5_basins.py``). The CLI's own start (``--init cli``: a uniform table or
Boltzmann policy, a random controller) loses about 260 a day at noise 0.2 with a
standard deviation near 190, and from there the θ-limited search barely moves in 1,500
trials (measured: the table's exact profit −276 → −249 in 400 trials while its
estimate climbed from −207 to −115 on lucky trials).

Budgets: at most 1,000 trials for the reactive classes (``--trials``; a table run of
1,500 takes about 45 s, one of 3,000 about 3-4 minutes on a free core) and 200 for
the controllers (``--trials-memory``), whose likelihoods need a forward pass over every
step of every stored trial for each policy the search looks at; the default run is
sized to finish on 2 cores within 30 minutes. The reactive classes' likelihoods come
from the trials' (observation, action) counts (a Boltzmann policy on a discrete
feature map is scored like a table), which is what makes 32 reactive runs affordable.

    python benchmarks/fig5_5_learned.py                     # 16 noises x 4 classes
    python benchmarks/fig5_5_learned.py --quick             # noise 0.2, 1.0; short runs
    python benchmarks/fig5_5_learned.py --classes table --noises 0.2 1.0 --trials 2000
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
import _harness as H  # noqa: E402
import fig5_common as C  # noqa: E402

#: Must-show of issue 16: the reactive table within this many profit units of the best threshold.
MUST_SHOW_GAP = 2.0
MUST_SHOW_NOISES = (0.2, 1.0)


def check(runs: list, bounds: dict) -> dict:
    """The must-show: the table's exact profit at noise 0.2 and 1.0 against the best threshold."""
    rows = {}
    for r in runs:
        if r.job.cls == "table" and r.job.noise in MUST_SHOW_NOISES:
            gap = bounds[r.job.noise][1] - r.exact
            rows.setdefault(r.job.noise, []).append({"seed": r.job.seed, "exact": r.exact, "gap": gap,
                                                     "met": gap <= MUST_SHOW_GAP})
    return {"gap_allowed": MUST_SHOW_GAP, "rows": rows,
            "met": bool(rows) and all(x["met"] for v in rows.values() for x in v)}


def plot(runs: list, bounds: dict, path: Path) -> Path:
    import matplotlib

    matplotlib.use("Agg")
    from matplotlib.figure import Figure

    fig = Figure(figsize=(6.4, 4.4))
    ax = fig.subplots()
    xs = sorted(bounds)
    ax.plot(xs, [bounds[n][1] for n in xs], "-", color="k", lw=1.8, label="best threshold (exact)")
    markers = {"table": "o", "boltzmann": "s", "fsc2": "^", "fsc3": "v"}
    for cls in C.CLASSES:
        pts = sorted((r.job.noise, r.exact) for r in runs if r.job.cls == cls)
        if pts:
            x, y = zip(*pts)
            ax.plot(x, y, markers[cls] + "--", ms=4, lw=0.8, label=cls)
    ax.set_xlabel("noise")
    ax.set_ylabel("expected profit per day (exact)")
    ax.set_title("fig 5.5: policies learned by isreplay learn (θ = 0.03, §5.2.3 stopping rule)", fontsize=9)
    ax.grid(alpha=0.3)
    ax.legend(fontsize=7)
    C.save_figure(fig, path)
    return path


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--classes", nargs="+", default=list(C.CLASSES), choices=list(C.CLASSES))
    p.add_argument("--noises", nargs="+", type=float, default=list(C.NOISES))
    p.add_argument("--seeds", nargs="+", type=int, default=[0])
    p.add_argument("--trials", type=int, default=1000, help="most trials of a table or Boltzmann run (default 1000)")
    p.add_argument("--trials-memory", type=int, default=200, help="most trials of a controller run (default 200)")
    p.add_argument("--init", choices=("hold", "cli"), default="hold",
                   help="first policy: hold the quote (moves at the floor probability; default), or the CLI's "
                        "(uniform; random for controllers)")
    p.add_argument("--quick", action="store_true", help="noise 0.2 and 1.0, 200 / 20 trials (CI scale)")
    p.add_argument("--workers", type=int, default=C.MAX_WORKERS)
    p.add_argument("--out", type=Path, default=H.DEFAULT_OUT)
    p.add_argument("--json", action="store_true")
    args = p.parse_args(argv)
    if args.quick:
        args.noises, args.trials, args.trials_memory = [0.2, 1.0], 200, 20
    t0 = time.perf_counter()
    jobs = [C.Job(cls, round(n, 1), s, args.trials if C.CLASSES[cls][2] == "imbalance" else args.trials_memory,
                  init=args.init)
            for cls in args.classes for n in args.noises for s in args.seeds]

    def note(r) -> None:
        print(f"  {r.job.cls:9s} noise {r.job.noise:.1f} seed {r.job.seed}: exact {r.exact:8.2f} after "
              f"{r.n_trials} trials{' (stable)' if r.stopped_stable else ''}  ({r.seconds:.0f} s)",
              file=sys.stderr, flush=True)

    runs = C.run_all(jobs, args.workers, note=note, cost=C.job_cost)
    bounds = C.best_thresholds(sorted({j.noise for j in jobs}))
    seconds = time.perf_counter() - t0
    verdict = check(runs, bounds)
    record = {"runs": [C.run_record(r) for r in runs], "best_threshold": bounds, "must_show": verdict,
              "seconds": seconds, "args": {k: (str(v) if isinstance(v, Path) else v) for k, v in vars(args).items()}}
    png = plot(runs, bounds, args.out / "fig5_5_learned.png")
    H.write_json(record, args.out / "fig5_5_learned.json")
    if args.json:
        print(json.dumps(H.to_jsonable(record), indent=1))
    else:
        cols = [c for c in C.CLASSES if c in args.classes]
        rows = []
        for n in sorted(bounds):
            row = [f"{n:.1f}", f"{bounds[n][1]:.2f} ({bounds[n][0]})"]
            for c in cols:
                mine = [r for r in runs if r.job.cls == c and r.job.noise == n]
                row.append(", ".join(f"{r.exact:.2f} [{r.n_trials}{'s' if r.stopped_stable else ''}]" for r in mine))
            rows.append(row)
        H.print_table(["noise", "best threshold"] + cols, rows,
                      title="fig 5.5: exact expected profit of the learned policy [trials used; s = stopping rule fired]")
        for n, v in verdict["rows"].items():
            for x in v:
                print(f"must-show, table at noise {n:.1f} seed {x['seed']}: {x['exact']:.2f} vs best threshold "
                      f"{bounds[n][1]:.2f}: gap {x['gap']:.2f} -> {'met' if x['met'] else 'NOT met'} "
                      f"(allowed {MUST_SHOW_GAP:g})")
        print(f"saved {png}")
    print(f"run time {seconds:.1f} s")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
