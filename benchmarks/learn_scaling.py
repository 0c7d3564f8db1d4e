"""Benchmark: `learn`'s time per iteration against the number of stored trials.

For each store size n (default 500, 1,000, 2,000, 4,000 left-right trials, each from
its own random tabular policy, as a learning run produces), time a few iterations
of the learning loop (optimise on all n trials, run one trial, append it to the
Parquet store, update the caches incrementally) and print the time per iteration
and the log-log slope of time against n (expected <= 1.2: linear, not quadratic).

Two figures per size: the steady iteration (median of the timed iterations) and the
amortised iteration, which adds the periodic full refresh of the sampled policies'
estimates (done when the store doubles, so its cost is spread over n/2 iterations).

    python benchmarks/learn_scaling.py [--quick] [--sizes 500,1000,2000,4000] [--iterations 5] [--json]
"""

from __future__ import annotations

import argparse
import json
import tempfile
import time
from pathlib import Path

import numpy as np

from isreplay.api import store_info_for_env
from isreplay.learn import SampledEstimates, learn
from isreplay.policies import TabularPolicy
from isreplay.simulate import run_trial
from isreplay.store import Store
from isreplay.worlds import make_env

LR = "isreplay/LeftRight-v0"


def build_store(path: Path, n: int, seed: int = 0) -> Store:
    env = make_env(LR)
    store = Store.create(path, store_info_for_env(env, LR, {}, None))
    rng = np.random.default_rng(seed)
    # trials in files of 500, each trial from its own policy (the learning loop's pattern)
    for start in range(0, n, 500):
        for k in range(start, min(n, start + 500)):
            p = TabularPolicy(rng.dirichlet([1, 1], size=2))
            store.append([run_trial(env, p, rng, seed=k)], p)
    return store


def time_size(n: int, iterations: int) -> dict:
    env = make_env(LR)
    with tempfile.TemporaryDirectory() as d:
        store = build_store(Path(d) / "s", n)
        stamps: list[float] = []
        t0 = time.perf_counter()
        learn(env, store, TabularPolicy.uniform(2, 2), n + iterations + 1, seed=1,
              progress=lambda it: stamps.append(time.perf_counter()))
        steps = np.diff(np.array([t0] + stamps))
        # the first iteration includes loading the store and the first full refresh
        steady = float(np.median(steps[1:]))
        data = store.load()
        t1 = time.perf_counter()
        SampledEstimates(0, True).refresh(data, list(range(len(data.policies))))
        full = time.perf_counter() - t1
    return {"n": n, "steady_s": steady, "full_refresh_s": full, "amortised_s": steady + full / (n / 2), "first_s": float(steps[0])}


def slope(ns, ts) -> float:
    return float(np.polyfit(np.log(ns), np.log(ts), 1)[0])


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--sizes", default="500,1000,2000,4000")
    ap.add_argument("--iterations", type=int, default=5)
    ap.add_argument("--json", action="store_true")
    ap.add_argument("--quick", action="store_true", help="the quick tier: sizes 100, 200, 400; 3 iterations "
                                                         "(options given still win)")
    args = ap.parse_args()
    if args.quick:
        ap.set_defaults(sizes="100,200,400", iterations=3)
        args = ap.parse_args()
    sizes = [int(s) for s in args.sizes.split(",")]
    rows = [time_size(n, args.iterations) for n in sizes]
    ns = [r["n"] for r in rows]
    out = {
        "rows": rows,
        "slope_steady": slope(ns, [r["steady_s"] for r in rows]),
        "slope_amortised": slope(ns, [r["amortised_s"] for r in rows]),
    }
    if args.json:
        print(json.dumps(out, indent=2))
        return
    print(f"{'trials':>8} {'steady s/iter':>14} {'amortised s/iter':>17} {'full refresh s':>15}")
    for r in rows:
        print(f"{r['n']:>8} {r['steady_s']:>14.4f} {r['amortised_s']:>17.4f} {r['full_refresh_s']:>15.3f}")
    print(f"log-log slope: steady {out['slope_steady']:.2f}, amortised {out['slope_amortised']:.2f}  (expected <= 1.2)")


if __name__ == "__main__":
    main()
