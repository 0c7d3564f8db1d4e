"""Issue 16, fig 5.5: the market table learned by ``learn --trust-radius``, judged exactly.

``learn``'s default greedy search maximises the estimate over the whole policy space
(within Σw̃² ≤ θ with ``--theta``) and so jumps to near-deterministic tables whose trials
no longer show the alternatives, or, with θ = 0.03, hardly moves from its start. Exact
gradient ascent from the uniform start ends at the best threshold k = 1 at noise 0.2
(``fig5_5_basins.py``). ``--trust-radius R --batch B`` follows the estimate the same way
(:func:`isreplay.search.trust_region_ascent`): B trials of each table, then normalised
gradient steps (0.1) on the rows' logits of the normalised mixture estimate (eq. 2.2,
every table run in the denominator), within R·√(D/(D + k/B)) of the last table (k
trials stored, D = ``--trust-decay``), stopping at the first step that does not raise it.
For each noise and seed, what a user gets:

    isreplay learn isreplay/Market-v0 --store S --policy-class tabular \\
        --env-kwargs '{"noise": N}' --trials T --seed SEED --trust-radius R --batch B \\
        [--trust-decay D] [--trust-geometry row] --out p.json

from an empty store (the uniform table; ``api.learn_in_env``, the CLI's own call), and the
exact profit of the table it writes (``isreplay.worlds.market_exact``) against the best
threshold at that noise. Printed: the table of exact profits and gaps, and how many are
within 2 (issue 16's must-show). Saved: ``fig5_5_trust_region.json`` under ``--out``
(``fig5_5_trust_region_row.json`` with ``--geometry row``).

    python benchmarks/fig5_5_trust_region.py              # noise 0.2 and 1.0, seeds 0-4, 4,000 trials
    python benchmarks/fig5_5_trust_region.py --quick      # noise 0.2, seed 0, 200 trials
    python benchmarks/fig5_5_trust_region.py --noises 1.0 --trials 8000 --decay 200
    python benchmarks/fig5_5_trust_region.py --geometry row --trials 8000   # a step per row
"""

from __future__ import annotations

import argparse
import sys
import tempfile
import time
import warnings
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
import _harness as H  # noqa: E402
import fig5_common as C  # noqa: E402

MUST_SHOW_GAP = 2.0


def learn(noise: float, seed: int, n_trials: int, batch: int, radius: float, decay: float,
          floor: float | None = None, geometry: str = "whole", explore_floor: float | None = None) -> dict:
    from isreplay.api import learn_in_env
    from isreplay.worlds.market_exact import market_exact

    t0 = time.time()
    with tempfile.TemporaryDirectory(prefix="isreplay-tr-") as d, warnings.catch_warnings():
        warnings.simplefilter("ignore")
        result, _ = learn_in_env(C.MARKET, Path(d) / "store", "tabular", n_trials, env_kwargs={"noise": noise},
                                 seed=seed, trust_radius=radius, trust_decay=decay, batch=batch, floor=floor,
                                 explore_floor=explore_floor,
                                 trust_geometry=geometry)
    final = result.best
    return {"noise": noise, "seed": seed, "trials": result.n_trials, "estimate": result.best_estimate,
            "exact": market_exact(final, noise).profit, "table": C.table_label(final.params),
            "probs": final.probs.tolist(), "seconds": time.time() - t0}


def _job(args):
    return learn(*args)


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--noises", type=float, nargs="+", default=[0.2, 1.0])
    p.add_argument("--seeds", type=int, nargs="+", default=[0, 1, 2, 3, 4])
    p.add_argument("--trials", type=int, default=4000)
    p.add_argument("--batch", type=int, default=20, help="--batch B: trials run per table (default %(default)s)")
    p.add_argument("--radius", type=float, default=0.3, help="--trust-radius R, in logits (default %(default)s)")
    p.add_argument("--decay", type=float, default=50.0,
                   help="--trust-decay D: the radius after k tables is radius·√(D/(D + k)) (default %(default)s); "
                        "0: constant")
    p.add_argument("--floor", type=float, default=None,
                   help="learn --floor: the least probability of every table entry (default: the CLI's, 1e-3)")
    p.add_argument("--explore-floor", type=float, default=None,
                   help="learn --explore-floor: each table run mixed with the uniform one so that every entry is at "
                        "least this (the search and --out keep --floor; default off)")
    p.add_argument("--geometry", choices=["whole", "row"], default="whole",
                   help="--trust-geometry: one step for the whole table, or one per row (default %(default)s)")
    p.add_argument("--quick", action="store_true", help="noise 0.2, seed 0, 200 trials")
    p.add_argument("--workers", type=int, default=C.MAX_WORKERS)
    p.add_argument("--out", default=str(Path(__file__).resolve().parent / "out"))
    a = p.parse_args(argv)
    if a.quick:
        a.noises, a.seeds, a.trials = [0.2], [0], 200
    if a.trials < 1 or a.batch < 1 or not a.radius > 0 or not a.decay >= 0:
        p.error("--trials and --batch must be at least 1, --radius positive and --decay at least 0")
    if any(not n >= 0 for n in a.noises) or any(s < 0 for s in a.seeds):
        p.error("--noises and --seeds must be at least 0")
    if a.floor is not None and not 0 < a.floor < 1 / 3:
        p.error("--floor must lie in (0, 1/3): a table row has three entries")
    if a.explore_floor is not None and not 0 < a.explore_floor < 1 / 3:
        p.error("--explore-floor must lie in (0, 1/3): a table row has three entries")
    t0 = time.time()
    jobs = [(n, s, a.trials, a.batch, a.radius, a.decay, a.floor, a.geometry, a.explore_floor)
            for n in a.noises for s in a.seeds]
    runs = C.run_all(jobs, a.workers, fn=_job)
    C.add_gaps(runs, "exact")
    rows = []
    for r in runs:
        k, b = r["best_threshold"], r["best_profit"]
        rows.append([f"{r['noise']:g}", str(r["seed"]), f"{r['estimate']:.2f}", f"{r['exact']:.2f}", r["table"],
                     f"{k} {b:.2f}", f"{r['gap']:.2f}", f"{r['seconds']:.0f}"])
    H.print_table(["noise", "seed", "estimate", "exact", "table (imbalance -3..3)", "best threshold", "gap", "s"],
                  rows, title=f"Market-v0 table, learn --trust-radius {a.radius} --batch {a.batch} --trust-decay {a.decay:g} "
                              f"--trust-geometry {a.geometry} --trials {a.trials}"
                              + ("" if a.floor is None else f" --floor {a.floor:g}")
                              + ("" if a.explore_floor is None else f" --explore-floor {a.explore_floor:g}"))
    for n in a.noises:
        got = [r for r in runs if r["noise"] == n]
        print(f"noise {n:g}: within {MUST_SHOW_GAP:g} of the best threshold on "
              f"{sum(r['gap'] <= MUST_SHOW_GAP for r in got)}/{len(got)} seeds")
    path = H.write_json({"runs": runs, "batch": a.batch, "radius": a.radius, "decay": a.decay, "trials": a.trials,
                         "floor": a.floor, "geometry": a.geometry, "explore_floor": a.explore_floor},
                        Path(a.out) / f"fig5_5_trust_region{'' if a.geometry == 'whole' else '_' + a.geometry}.json")
    print(f"wrote {path}; {time.time() - t0:.0f} s")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
