"""Thesis fig 5.6: the policies learned at noise 0.1 and 1.2, evaluated at every noise level.

For each of the four policy classes of §5.2.3 (see ``fig5_common.py``), the policy that
``isreplay learn`` writes after learning at noise 0.1 and at noise 1.2 (θ = 0.03, the
§5.2.3 stopping rule, as ``fig5_5_learned.py`` runs it; ``--from FIG5_5.json`` reuses
that script's learned policies instead of learning again) is judged exactly at noise
0, 0.1, …, 1.5 (the market chain of ``isreplay.worlds.market_exact``). Printed: each
policy's exact profit across the noise levels with the best threshold policy for
reference, and, per class, whether the two solutions differ (the thesis's point: "the
solutions found for noise 0.1 are different than those at 1.2"): the noise-0.1 policy
better at noise 0.1, the noise-1.2 policy better at 1.2. Saved: ``fig5_6_transfer.png``
(2 × 2 panels as the thesis's, the training points boxed) and ``.json`` under ``--out``.

    python benchmarks/fig5_6_transfer.py
    python benchmarks/fig5_6_transfer.py --from benchmarks/out/fig5_5_learned.json
    python benchmarks/fig5_6_transfer.py --quick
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

TRAIN = (0.1, 1.2)


def learned_policies(args) -> dict:
    """(class, training noise) → policy spec: read from fig5_5's JSON, or learned here."""
    out = {}
    if args.from_:
        rec = json.loads(Path(args.from_).read_text())
        for r in rec["runs"]:
            key = (r["job"]["cls"], round(float(r["job"]["noise"]), 1))
            if key[1] in TRAIN and key[0] in args.classes and key not in out:
                out[key] = r.get("policy_json") or r["policy"]
        missing = [(c, n) for c in args.classes for n in TRAIN if (c, n) not in out]
        if missing:
            raise SystemExit(f"{args.from_} has no run for {missing}")
        return out
    jobs = [C.Job(c, n, args.seed, args.trials if C.CLASSES[c][2] == "imbalance" else args.trials_memory,
                  init=args.init) for c in args.classes for n in TRAIN]

    def note(r) -> None:
        print(f"  learned {r.job.cls} at noise {r.job.noise}: exact {r.exact:.2f} after {r.n_trials} trials "
              f"({r.seconds:.0f} s)", file=sys.stderr, flush=True)

    for r in C.run_all(jobs, args.workers, note=note, cost=C.job_cost):
        out[(r.job.cls, r.job.noise)] = r.policy
    return out


def _spec(policy) -> dict:
    import json

    return json.loads(policy) if isinstance(policy, str) else policy


def plot(table: dict, bounds: dict, path: Path) -> Path:
    import matplotlib

    matplotlib.use("Agg")
    from matplotlib.figure import Figure

    classes = sorted({c for c, _ in table}, key=list(C.CLASSES).index)
    fig = Figure(figsize=(10.0, 7.2))
    axs = fig.subplots(2, 2, squeeze=False).ravel()
    xs = sorted(bounds)
    for ax, cls in zip(axs, classes):
        ax.plot(xs, [bounds[n][1] for n in xs], "-", color="0.6", lw=1.2, label="best threshold")
        for train, style in zip(TRAIN, ("o-", "s--")):
            ys = table[(cls, train)]
            ax.plot(xs, [ys[n] for n in xs], style, ms=3, lw=1.0, label=f"learned at noise {train}")
            ax.plot([train], [ys[train]], "s", ms=10, mfc="none", mec="k")
        ax.set_title(cls, fontsize=9)
        ax.set_xlabel("noise")
        ax.set_ylabel("expected profit (exact)")
        ax.grid(alpha=0.3)
        ax.legend(fontsize=7)
    for ax in axs[len(classes):]:
        ax.set_visible(False)
    fig.suptitle("fig 5.6: policies learned at noise 0.1 and 1.2, across the noise levels", fontsize=10)
    C.save_figure(fig, path)
    return path


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--classes", nargs="+", default=list(C.CLASSES), choices=list(C.CLASSES))
    p.add_argument("--from", dest="from_", type=Path, default=None, help="fig5_5_learned.json to take the policies from")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--trials", type=int, default=1000)
    p.add_argument("--trials-memory", type=int, default=200)
    p.add_argument("--init", choices=("hold", "cli"), default="hold", help="first policy (fig5_5_learned.py --init)")
    p.add_argument("--quick", action="store_true", help="200 / 20 trials")
    p.add_argument("--workers", type=int, default=C.MAX_WORKERS)
    p.add_argument("--out", type=Path, default=H.DEFAULT_OUT)
    p.add_argument("--json", action="store_true")
    args = p.parse_args(argv)
    if args.quick:
        args.trials, args.trials_memory = 200, 20
    t0 = time.perf_counter()
    policies = learned_policies(args)
    table = {}
    for (cls, train), spec in policies.items():
        pol = C.policy_of(spec)
        table[(cls, train)] = {n: C.judge(pol, n, C.CLASSES[cls][2])[0] for n in C.NOISES}
    bounds = C.best_thresholds(C.NOISES)
    seconds = time.perf_counter() - t0
    differs = {}
    for cls in args.classes:
        a, b = table[(cls, TRAIN[0])], table[(cls, TRAIN[1])]
        differs[cls] = {"low_policy_better_at_low": a[TRAIN[0]] > b[TRAIN[0]],
                        "high_policy_better_at_high": b[TRAIN[1]] > a[TRAIN[1]],
                        "identical": _spec(policies[(cls, TRAIN[0])]) == _spec(policies[(cls, TRAIN[1])])}
    record = {"profits": {f"{c}@{n}": v for (c, n), v in table.items()},
              "policies": {f"{c}@{n}": _spec(v) for (c, n), v in policies.items()}, "best_threshold": bounds, "differs": differs, "seconds": seconds,
              "source": str(args.from_) if args.from_ else "learned here"}
    png = plot(table, bounds, args.out / "fig5_6_transfer.png")
    H.write_json(record, args.out / "fig5_6_transfer.json")
    if args.json:
        print(json.dumps(H.to_jsonable(record), indent=1))
    else:
        keys = sorted(table, key=lambda k: (list(C.CLASSES).index(k[0]), k[1]))
        H.print_table(["noise", "best threshold"] + [f"{c}@{n}" for c, n in keys],
                      [[f"{n:.1f}", f"{bounds[n][1]:.2f}"] + [f"{table[k][n]:.2f}" for k in keys] for n in C.NOISES],
                      title="fig 5.6: exact expected profit of the policy learned at noise 0.1 / 1.2 (column), by noise (row)")
        for cls, d in differs.items():
            print(f"{cls}: learned-at-0.1 better at 0.1: {'yes' if d['low_policy_better_at_low'] else 'no'}; "
                  f"learned-at-1.2 better at 1.2: {'yes' if d['high_policy_better_at_high'] else 'no'}")
        print(f"saved {png}")
    print(f"run time {seconds:.1f} s")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
