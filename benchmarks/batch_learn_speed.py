"""Benchmark: `learn --batch B` with each batch simulated at once, and one trial at a time.

``learn --batch B`` runs each chosen policy for B trials in a row. Where the world has a
vectorised simulator (``isreplay.simulate.vector_rollout``: isreplay's finite worlds,
the robot, the market worlds) the loop simulates those B trials in one step loop
(``isreplay.learn.batch_trials``) instead of B loops through ``env.step``; the trials are
the same. This script runs fig 5.5's learning at noise 1.0, as ``isreplay learn`` does
it,

    isreplay learn isreplay/Market-v0 --policy-class tabular --env-kwargs '{"noise": 1.0}' \\
        --trust-radius 0.3 --trust-geometry row --batch 20 --trials N --seed 0 --out p.json

twice side by side in one process, with the batches simulated at once and one by one
(the vectorised simulator switched off), and prints both wall times, their ratio, and
whether the two runs wrote the same policy from the same trials (they must); the record
goes to ``--out``/batch_learn_speed.json.

    python benchmarks/batch_learn_speed.py            # 4,000 trials (about 3 minutes)
    python benchmarks/batch_learn_speed.py --quick    # 400 trials (about 15 s)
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

import isreplay.learn as L  # noqa: E402
from isreplay.api import learn_in_env  # noqa: E402
from isreplay.store import Store  # noqa: E402


def run(trials: int, seed: int, batch: int, at_once: bool) -> dict:
    saved = L.vector_rollout
    if not at_once:
        L.vector_rollout = lambda env, policy: None
    try:
        with tempfile.TemporaryDirectory(prefix="isreplay-bts-") as tmp:
            t0 = time.perf_counter()
            result, _ = learn_in_env(C.MARKET, Path(tmp) / "store", "tabular", trials, env_kwargs={"noise": 1.0},
                                     seed=seed, trust_radius=0.3, trust_geometry="row", batch=batch)
            seconds = time.perf_counter() - t0
            returns = Store.open(Path(tmp) / "store").load().batch.returns[:, 0]
    finally:
        L.vector_rollout = saved
    return {"at_once": at_once, "seconds": seconds, "n_trials": result.n_trials,
            "policy": result.best.params.tolist(), "returns": returns.tolist()}


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--trials", type=H.positive_int, default=4000)
    p.add_argument("--batch", type=H.positive_int, default=20)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--quick", action="store_true", help="400 trials")
    p.add_argument("--out", type=Path, default=H.DEFAULT_OUT)
    p.add_argument("--json", action="store_true")
    args = p.parse_args(argv)
    if args.quick:
        args.trials = 400
    warnings.simplefilter("ignore")
    fast = run(args.trials, args.seed, args.batch, True)
    slow = run(args.trials, args.seed, args.batch, False)
    same = fast["returns"] == slow["returns"] and fast["policy"] == slow["policy"]
    record = {"trials": args.trials, "batch": args.batch, "seed": args.seed,
              "at_once": {k: v for k, v in fast.items() if k != "returns"},
              "one_by_one": {k: v for k, v in slow.items() if k != "returns"},
              "ratio": slow["seconds"] / fast["seconds"], "same_trials_and_policy": same}
    return H.report_side_by_side(
        record, args.out / "batch_learn_speed.json", args.json,
        f"fig 5.5 learning (noise 1.0, --trust-geometry row, --batch {args.batch}, seed {args.seed}), "
        f"{fast['n_trials']} trials:",
        [("each batch simulated at once", fast["seconds"]), ("one trial at a time", slow["seconds"])],
        same, "the same trials and policy")


if __name__ == "__main__":
    raise SystemExit(main())
