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
    python benchmarks/tiger_options.py --diagnose            # where the defaults fall short, ~2 min

``--diagnose`` asks where the defaults lose. It measures two things. First, exact local
ascent, as a learner with the true gradient would climb: L-BFGS on the exact return over
softmax parameters, from ``--restarts`` starts of N(0, 1) (near-uniform, like the CLI's
random first controller) and N(0, 3²). It counts how many end above −10 and how many at
the best 2-state value. Second, for each seed's default run, the store: the exact value of
the written controller and its estimate, and the best exact value among the stored
controllers, as run and with their floored entries set to zero. If no stored controller
beats −10, no final choice among them can either.
"""

from __future__ import annotations

import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))

import _harness as H  # noqa: E402
import gym_worlds as G  # noqa: E402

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


def zero_floored(policy, floor: float):
    """``policy`` with every entry of a distribution at the search's floor set to 0 and the
    distribution renormalised (what it does when it is not exploring)."""
    import numpy as np

    theta = np.array(policy.params, dtype=float)
    for a, b in policy.constraints().blocks:
        if b - a > 1:
            block = np.where(theta[a:b] <= floor * (1 + 1e-6), 0.0, theta[a:b])
            theta[a:b] = block / block.sum()
    return policy.with_params(theta)


def diagnose_seed(args) -> dict:
    """One default ``learn`` run (the CLI's call) and what its store holds, judged exactly."""
    import tempfile
    import warnings

    from isreplay.api import learn_in_env
    from isreplay.exact import exact_returns
    from isreplay.policies import DEFAULT_FLOOR
    from isreplay.store import Store
    from isreplay.worlds import finite_model, make_env

    seed, trials = args
    model = finite_model(make_env(WORLD))

    def exact(p) -> float:
        return float(exact_returns(model, p)[0])

    with tempfile.TemporaryDirectory(prefix="isreplay-tiger-") as tmp, warnings.catch_warnings():
        warnings.simplefilter("ignore")
        result, _ = learn_in_env(WORLD, Path(tmp) / "store", "fsc", trials, memory_states=2, seed=seed)
        stored = [p for p in Store.open(Path(tmp) / "store").load().policies if p is not None]
    as_run = [exact(p) for p in stored]
    zeroed = [exact(zero_floored(p, DEFAULT_FLOOR)) for p in stored]
    return {"seed": seed, "written": exact(result.best), "estimate": result.best_estimate,
            "written_zeroed": exact(zero_floored(result.best, DEFAULT_FLOOR)), "stored": len(stored),
            "best_stored": max(as_run), "best_stored_zeroed": max(zeroed),
            "stored_above": sum(v > ALWAYS_LISTEN for v in as_run),
            "stored_zeroed_above": sum(v > ALWAYS_LISTEN for v in zeroed)}


def diagnose(seeds, trials: int, restarts: int, workers: int) -> dict:
    """``--diagnose``: exact ascent from random starts, then each seed's store."""
    from concurrent.futures import ProcessPoolExecutor

    import numpy as np

    from isreplay.worlds import finite_model, make_env

    model = finite_model(make_env(WORLD))
    ascent, rows = {}, []
    for scale in (1.0, 3.0):
        t1 = time.time()
        v = np.array(G.best_controller(model, 2, restarts, scale=scale)["values"])
        ascent[scale] = {"above": int(np.sum(v > ALWAYS_LISTEN + 1e-6)), "best": int(np.sum(v >= BEST_2_STATE - 1e-3)),
                         "median": float(np.median(v)), "restarts": restarts, "seconds": time.time() - t1}
        rows.append([f"N(0, {scale:g}²)", restarts, ascent[scale]["above"], ascent[scale]["best"],
                     f"{np.median(v):.2f}"])
    H.print_table(["starts", "restarts", "end > −10", f"end at {BEST_2_STATE}", "median"], rows,
                  title="Tiger-v0: exact local ascent (L-BFGS on the exact return, softmax parameters)")
    jobs = [(s, trials) for s in seeds]
    workers = max(1, min(workers, H.MAX_WORKERS, len(jobs)))
    if workers == 1:
        runs = list(map(diagnose_seed, jobs))
    else:
        with ProcessPoolExecutor(workers) as pool:
            runs = list(pool.map(diagnose_seed, jobs))
    H.print_table(["seed", "written", "its estimate", "written, floor zeroed", "stored", "best stored",
                   "best stored, floor zeroed", "stored > −10 (zeroed)"],
                  [[r["seed"], f"{r['written']:.2f}", f"{r['estimate']:.2f}", f"{r['written_zeroed']:.2f}", r["stored"],
                    f"{r['best_stored']:.2f}", f"{r['best_stored_zeroed']:.2f}",
                    f"{r['stored_above']} ({r['stored_zeroed_above']})"] for r in runs],
                  title=f"learn --trials {trials} with the defaults: the written controller and the store, exact")
    return {"ascent": {str(k): v for k, v in ascent.items()}, "runs": runs}


def main(argv=None) -> int:
    p = H.base_parser(__doc__.splitlines()[0], runs=5, trials=100)
    p.add_argument("--seeds", type=int, nargs="+", default=None, help="seeds (default 0..runs-1)")
    p.add_argument("--configs", nargs="+", choices=list(CONFIGS), default=None,
                   help="configurations to run (default: all of them)")
    p.add_argument("--trust-grid", action="store_true",
                   help="instead of --configs: --trust-radius 0.3, 0.5, 1, 2 × --batch 1, 5, 10 × both geometries")
    p.add_argument("--quick", action="store_true", help="defaults and explore-floor-0.02, seed 0, 20 trials")
    p.add_argument("--diagnose", action="store_true",
                   help="instead of --configs: exact ascent from random starts, and each seed's default store")
    p.add_argument("--restarts", type=H.positive_int, default=100,
                   help="--diagnose: exact-ascent restarts per start scale")
    a = p.parse_args(argv)
    if a.diagnose:
        if a.trust_grid or a.configs is not None:
            p.error("--diagnose runs the defaults only: drop --configs / --trust-grid")
        if a.quick:
            a.seeds, a.trials, a.restarts = [0], 20, 5
        t0 = time.time()
        got = diagnose(a.seeds if a.seeds is not None else list(range(a.runs)), a.trials, a.restarts, a.workers)
        path = H.write_json({"trials": a.trials, **got}, Path(a.out) / "tiger_diagnose.json")
        print(f"wrote {path}; {time.time() - t0:.0f} s")
        return 0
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
