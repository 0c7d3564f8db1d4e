"""The tiger POMDP (issue 13, item 5): which `learn` option makes 2-state controllers
learned in 100 trials never worse than always listening (−10 exactly)?

For each configuration and seed, what a user gets:

    isreplay learn isreplay/Tiger-v0 --store S --policy-class fsc --memory-states 2 \\
        --trials 100 --seed SEED --out p.json [OPTIONS]

from an empty store (:func:`_harness.cli_reading`, the CLI's own call), and the exact
expected return of the policy it writes. Configurations: the defaults (per-decision
normalised search, final pessimistic choice c = 1), variance control ``--theta``
(thesis §3.3), a pessimistic search ``--pessimism C`` (R̂ − C·σ̂·√Σw̃²) and
ε-exploration ``--explore-floor E`` (the greedy policy run softened to every probability
≥ E; the search and ``--out`` keep the 1e-3 floor, which alone costs always-listening
0.88: −10.88), and small steps from the last controller run, ``--trust-radius 1
--batch 5`` with the whole controller's step or one per distribution
(``--trust-geometry row``).

Printed: each configuration's exact values by seed, how many are ≥ −10 and > −10, and
their mean. Saved: ``tiger_options.json`` (``tiger_trust_grid.json`` with
``--trust-grid``) under ``--out``. One configuration over 5 seeds takes 2-4 minutes on
one core (a trust-region one, about 12 s).

    python benchmarks/tiger_options.py                       # every configuration, seeds 0-4
    python benchmarks/tiger_options.py --quick               # two configurations, seed 0, 20 trials
    python benchmarks/tiger_options.py --configs defaults explore-floor-0.02 --seeds 5 6 7 8 9
    python benchmarks/tiger_options.py --trust-grid          # 24 trust-region settings, ~5 min
"""

from __future__ import annotations

import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))

import _harness as H  # noqa: E402

WORLD = "isreplay/Tiger-v0"
ALWAYS_LISTEN = -10.0
BEST_2_STATE = -1.757

CONFIGS: dict[str, dict] = {
    "defaults": {},
    "theta-0.03": {"theta": 0.03},
    "theta-0.05": {"theta": 0.05},
    "theta-0.1": {"theta": 0.1},
    "theta-0.3": {"theta": 0.3},
    "pessimism-0.5": {"pessimism": 0.5},
    "pessimism-1": {"pessimism": 1.0},
    "pessimism-2": {"pessimism": 2.0},
    "explore-floor-0.01": {"explore_floor": 0.01},
    "explore-floor-0.02": {"explore_floor": 0.02},
    "explore-floor-0.05": {"explore_floor": 0.05},
    "trust-1-batch-5": {"trust_radius": 1.0, "batch": 5},
    "trust-row-1-batch-5": {"trust_radius": 1.0, "batch": 5, "trust_geometry": "row"},
}
#: ``--trust-grid``: ``--trust-radius R --batch B [--trust-geometry row]`` over these.
TRUST_GRID = {f"trust-{geo}-{r:g}-batch-{b}": {"trust_radius": r, "batch": b, "trust_geometry": geo}
              for geo in ("row", "whole") for r in (0.3, 0.5, 1.0, 2.0) for b in (1, 5, 10)}


def main(argv=None) -> int:
    p = H.base_parser(__doc__.splitlines()[0], runs=5, trials=100)
    p.add_argument("--seeds", type=int, nargs="+", default=None, help="seeds (default 0..runs-1)")
    p.add_argument("--configs", nargs="+", choices=list(CONFIGS), default=None,
                   help="configurations to run (default: all of them)")
    p.add_argument("--trust-grid", action="store_true",
                   help="instead of --configs: --trust-radius 0.3, 0.5, 1, 2 × --batch 1, 5, 10 × both geometries")
    p.add_argument("--quick", action="store_true", help="defaults and explore-floor-0.02, seed 0, 20 trials")
    a = p.parse_args(argv)
    if a.trust_grid and (a.configs is not None or a.quick):
        p.error("--trust-grid runs its own 24 configurations: drop --configs / --quick")
    configs = TRUST_GRID if a.trust_grid else CONFIGS
    a.configs = list(configs) if a.configs is None else a.configs
    if a.quick:
        configs, a.configs, a.seeds, a.trials = CONFIGS, ["defaults", "explore-floor-0.02"], [0], 20
    seeds = a.seeds if a.seeds is not None else list(range(a.runs))
    t0 = time.time()
    rows, out = [], {}
    for name in a.configs:
        t1 = time.time()
        got = H.cli_readings(WORLD, "fsc", seeds, [a.trials], workers=a.workers, memory_states=2, **configs[name])
        vals = [got[s][a.trials] for s in seeds]
        out[name] = {"options": configs[name], "values": dict(zip(seeds, vals)), "seconds": time.time() - t1}
        rows.append([name, " ".join(f"{v:.2f}" for v in vals), f"{sum(v >= ALWAYS_LISTEN for v in vals)}/{len(vals)}",
                     f"{sum(v > ALWAYS_LISTEN for v in vals)}/{len(vals)}", f"{sum(vals) / len(vals):.2f}",
                     f"{time.time() - t1:.0f}"])
        print(f"  {name}: done in {time.time() - t1:.0f} s", file=sys.stderr, flush=True)
    H.print_table(["configuration", f"exact, seeds {seeds[0]}..{seeds[-1]}", "≥ −10", "> −10", "mean", "s"], rows,
                  title=f"Tiger-v0, 2-state controllers, learn --trials {a.trials} --out (always listen −10, "
                        f"best 2-state {BEST_2_STATE})")
    path = H.write_json({"trials": a.trials, "seeds": seeds, "configs": out}, Path(a.out) / ("tiger_trust_grid.json" if configs is TRUST_GRID else "tiger_options.json"))
    print(f"wrote {path}; {time.time() - t0:.0f} s")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
