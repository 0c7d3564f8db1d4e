"""The tiger POMDP (issue 13, item 5): a variance bound that tightens as the store grows.

Thesis §3.3's controlled search with θ set afresh on every store of n trials to
θₙ = 1/(κ·n), i.e. only policies with an effective sample size of at least κ·n (a trust
region that grows with the data). ``isreplay learn`` has no such option: this script
patches the search ``learn`` calls (``isreplay.learn.optimize_policy``) in its own process
and otherwise runs what a user gets,

    isreplay learn isreplay/Tiger-v0 --store S --policy-class fsc --memory-states 2 \\
        --trials 100 --seed SEED --out p.json

judging the written policy exactly (always listen −10, best 2-state controller −1.757).
Not adopted (issue 13): κ = 0.3, the best, keeps 3/5 of seeds 0-4 at −10 or above and
2/5 of seeds 5-9. Printed: each κ's exact values by seed, the count ≥ −10 and the mean.
About 15 s a seed on one core.

    python benchmarks/tiger_ess_schedule.py                          # κ 0.1 ... 0.5, seeds 0-4
    python benchmarks/tiger_ess_schedule.py --kappas 0.3 --seeds 5 6 7 8 9
    python benchmarks/tiger_ess_schedule.py --quick                  # κ 0.3, seed 0, 20 trials
"""

from __future__ import annotations

import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))

import _harness as H  # noqa: E402

WORLD = "isreplay/Tiger-v0"


def patch_search(kappa: float) -> None:
    """Make every greedy search of ``learn`` controlled with θ = 1/(κ·n) on an n-trial store."""
    import isreplay.learn as L

    real = getattr(L.optimize_policy, "__wrapped__", L.optimize_policy)

    def controlled(data, template, **kw):
        kw["theta_max"] = 1.0 / (kappa * max(data.n_trials, 1))
        return real(data, template, **kw)

    controlled.__wrapped__ = real
    L.optimize_policy = controlled


def main(argv=None) -> int:
    p = H.base_parser(__doc__.splitlines()[0], runs=5, trials=100)
    p.add_argument("--kappas", type=float, nargs="+", default=[0.1, 0.2, 0.3, 0.4, 0.5])
    p.add_argument("--seeds", type=int, nargs="+", default=None, help="seeds (default 0..runs-1)")
    p.add_argument("--quick", action="store_true", help="κ 0.3, seed 0, 20 trials")
    a = p.parse_args(argv)
    if a.quick:
        a.kappas, a.seeds, a.trials = [0.3], [0], 20
    seeds = a.seeds if a.seeds is not None else list(range(a.runs))
    t0 = time.time()
    rows, out = [], {}
    for kappa in a.kappas:
        patch_search(kappa)
        vals = [H.cli_reading(WORLD, "fsc", s, [a.trials], memory_states=2)[a.trials] for s in seeds]
        out[str(kappa)] = dict(zip(seeds, vals))
        rows.append([f"{kappa:g}", " ".join(f"{v:.2f}" for v in vals),
                     f"{sum(v >= -10 for v in vals)}/{len(vals)}", f"{sum(vals) / len(vals):.2f}"])
    H.print_table(["κ", f"exact, seeds {seeds[0]}..{seeds[-1]}", "≥ −10", "mean"], rows,
                  title=f"Tiger-v0, 2-state controllers, learn --trials {a.trials} --out, search θ = 1/(κ n)")
    path = H.write_json({"trials": a.trials, "seeds": seeds, "kappas": out}, Path(a.out) / "tiger_ess_schedule.json")
    print(f"wrote {path}; {time.time() - t0:.0f} s")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
