"""Benchmark: bounded `learn` with and without its kept stored-policy weights.

Bounded maximisation (thesis §4.3.1) starts each trial's search from the stored
policies: every one of them is scored on every stored trial, an ``[n, P]`` pass per
trial (P ≈ n in a learning run). Past ``STORED_WEIGHTS_MIN`` (trial, policy) pairs the
learning loop keeps every stored trial's likelihood under every stored policy
(``isreplay.estimators.StoredWeights``) and scores them by two matrix-vector products.
This script runs fig 5.8's learning, as ``isreplay learn`` does it,

    isreplay learn isreplay/MarketSpread-v0 --policy-class tabular --maximize spread \\
        --constraint 'profit>=0' --constraint-pessimism 2 --theta 0.03 --until-stable \\
        --env-kwargs '{"noise": 0.2}' --trials N --seed 1 --out p.json

twice side by side in one process, with the kept weights and with them switched off
(``STORED_WEIGHTS_MIN`` = ∞), and prints both wall times, their ratio, and whether the
two runs wrote the same policy (they should: the kept weights change only the rounding);
the record goes to ``--out``/bounded_learn_speed.json.

    python benchmarks/bounded_learn_speed.py            # up to 3,000 trials, as fig5_8_spread.py (about 7 minutes)
    python benchmarks/bounded_learn_speed.py --quick    # 300 trials, weights kept from 2^14 pairs (about 15 s)
"""

from __future__ import annotations

import argparse
import sys
import tempfile
import time
import warnings
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
import _harness as H  # noqa: E402  (one BLAS thread, before numpy loads)
import fig5_common as C  # noqa: E402
import numpy as np  # noqa: E402

import isreplay.learn as L  # noqa: E402
from isreplay.api import learn_in_env  # noqa: E402


def run(trials: int, seed: int, kept: bool, min_pairs: int | None = None) -> dict:
    saved = L.STORED_WEIGHTS_MIN
    L.STORED_WEIGHTS_MIN = (min_pairs or saved) if kept else float("inf")
    try:
        with tempfile.TemporaryDirectory(prefix="isreplay-bls-") as tmp:
            t0 = time.perf_counter()
            result, _ = learn_in_env(C.SPREAD, Path(tmp) / "store", "tabular", trials, maximize="spread",
                                     constraints=["profit>=0"], theta=C.THETA, seed=seed,
                                     until_stable=C.STABLE_WINDOW, env_kwargs={"noise": 0.2},
                                     constraint_pessimism=2.0)
            seconds = time.perf_counter() - t0
    finally:
        L.STORED_WEIGHTS_MIN = saved
    return {"kept_weights": kept, "seconds": seconds, "n_trials": result.n_trials,
            "policy": result.best.params.tolist()}


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--trials", type=int, default=3000)
    p.add_argument("--seed", type=int, default=1)
    p.add_argument("--min-pairs", type=int, default=None,
                   help=f"keep the weights from this many (trial, policy) pairs (default {L.STORED_WEIGHTS_MIN:,})")
    p.add_argument("--quick", action="store_true", help="300 trials, --min-pairs 16384")
    p.add_argument("--out", type=Path, default=H.DEFAULT_OUT)
    p.add_argument("--json", action="store_true")
    args = p.parse_args(argv)
    if args.quick:
        args.trials, args.min_pairs = 300, 1 << 14
    if args.trials < 1 or (args.min_pairs is not None and args.min_pairs < 1):
        p.error("--trials and --min-pairs must be positive")
    warnings.simplefilter("ignore")
    kept = run(args.trials, args.seed, True, args.min_pairs)
    fresh = run(args.trials, args.seed, False)
    same = kept["n_trials"] == fresh["n_trials"] and bool(np.allclose(kept["policy"], fresh["policy"], atol=1e-9))
    record = {"trials": args.trials, "seed": args.seed, "min_pairs": args.min_pairs or L.STORED_WEIGHTS_MIN,
              "kept": kept, "fresh": fresh,
              "ratio": fresh["seconds"] / kept["seconds"], "same_policy": same}
    return H.report_side_by_side(
        record, args.out / "bounded_learn_speed.json", args.json,
        f"fig 5.8 learning (profit >= 0, seed {args.seed}), {kept['n_trials']} trials, "
        f"weights kept from {record['min_pairs']:,} (trial, policy) pairs:",
        [("stored-policy weights kept", kept["seconds"]), ("every stored policy rescored", fresh["seconds"])],
        same, "the same policy written")


if __name__ == "__main__":
    raise SystemExit(main())
