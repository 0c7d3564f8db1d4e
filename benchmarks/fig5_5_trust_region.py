"""Issue 16, fig 5.5: can the normalised mixture estimate (eq. 2.2) drive the market table to
the best threshold if the search takes small steps? A diagnostic, not ``isreplay learn``.

``learn``'s greedy search maximises the estimate over the whole policy space (within
Σw̃² ≤ θ with ``--theta``) and so jumps to near-deterministic tables whose trials no
longer show the alternatives, or, with θ = 0.03, hardly moves from the uniform start.
Exact gradient ascent from the uniform start ends at the best threshold k = 1 at noise
0.2 (``fig5_5_basins.py``). This script follows the estimate the same way:

    start from the uniform table (the CLI's start); repeat until N trials:
      run B trials of the current table and keep them all;
      climb the normalised mixture estimate (eq. 2.2, every batch's table in the
      mixture denominator) by normalised gradient steps on the rows' logits, within a
      ball of radius r·√(D/(D + k)) (Frobenius norm of the logit change; k the tables run
      so far, D = 50 by default) around the current table, stopping when a step does not
      raise the estimate.

Probabilities are (1 − 3·floor)·softmax + floor, floor 1e-3 (the search's floor). The
estimate is computed here from each trial's (observation, action) counts and checked,
for the final table, against ``isreplay.estimators.MixtureEstimator`` on a store of the
same trials (they must agree to 1e-9). Each final table is judged exactly
(``isreplay.worlds.market_exact``) against the best threshold at its noise. Printed: the
table of exact profits and gaps, and how many are within 2 (issue 16's must-show).
Saved: ``fig5_5_trust_region.json`` under ``--out``.

    python benchmarks/fig5_5_trust_region.py              # noise 0.2 and 1.0, seeds 0-4, 4,000 trials
    python benchmarks/fig5_5_trust_region.py --quick      # noise 0.2, seed 0, 200 trials
    python benchmarks/fig5_5_trust_region.py --noises 1.0 --trials 8000
    python benchmarks/fig5_5_trust_region.py --radius 0.15 --decay 0 --trials 3000   # a constant radius
"""

from __future__ import annotations

import argparse
import sys
import tempfile
import time
import warnings
from pathlib import Path

import numpy as np
from scipy.special import logsumexp

sys.path.insert(0, str(Path(__file__).resolve().parent))
import _harness as H  # noqa: E402
import fig5_common as C  # noqa: E402

FLOOR = 1e-3
N_OBS, N_ACT = 7, 3
MUST_SHOW_GAP = 2.0
#: gradient steps per batch at most, and the length of each (logit units)
INNER_STEPS, STEP = 30, 0.1


def _probs(logits: np.ndarray) -> np.ndarray:
    return C.floored_softmax(logits, FLOOR)


def _counts(trial) -> np.ndarray:
    c = np.zeros((N_OBS, N_ACT))
    np.add.at(c, (np.asarray(trial.observations, dtype=int), np.asarray(trial.actions, dtype=int)), 1.0)
    return c


def learn(noise: float, seed: int, n_trials: int, batch: int, radius: float, decay: float | None) -> dict:
    from isreplay.api import store_info_for_env
    from isreplay.estimators import MixtureEstimator
    from isreplay.policies import TabularPolicy
    from isreplay.simulate import run_trials
    from isreplay.store import Store
    from isreplay.worlds import make_env
    from isreplay.worlds.market_exact import market_exact

    t0 = time.time()
    env_kwargs = {"noise": noise}
    env = make_env(C.MARKET, env_kwargs, None)
    store = Store.create(Path(tempfile.mkdtemp(prefix="isreplay-tr-")) / "store",
                         store_info_for_env(env, C.MARKET, env_kwargs, None))
    logits = np.zeros((N_OBS, N_ACT))
    counts, returns, tables = [], [], []
    k = 0
    while len(returns) < n_trials:
        p = _probs(logits)
        policy = TabularPolicy(p)
        trials = run_trials(env, policy, min(batch, n_trials - len(returns)), seed=seed * 1_000_003 + k * batch)
        store.append(trials, policy)
        counts += [_counts(t) for t in trials]
        returns += [float(t.returns[0]) for t in trials]
        tables.append((np.log(p).reshape(-1), len(trials)))
        k += 1
        cn = np.array(counts)  # [n, 7, 3]
        flat = cn.reshape(len(cn), -1)
        r = np.array(returns)
        logp = np.array([t[0] for t in tables])  # [P, 21]
        share = np.log(np.array([t[1] for t in tables], dtype=float) / len(r))
        log_q = logsumexp(flat @ logp.T + share, axis=1)  # mixture density of each trial

        def estimate(x):
            lw = flat @ np.log(_probs(x)).reshape(-1) - log_q
            w = np.exp(lw - lw.max())
            w /= w.sum()
            return float(w @ r), w

        start, x = logits.copy(), logits.copy()
        rad = radius if decay is None else radius * (decay / (decay + k)) ** 0.5  # k tables run so far
        value, w = estimate(x)
        for _ in range(INNER_STEPS):
            q = _probs(x)
            soft = (q - FLOOR) / (1 - N_ACT * FLOOR)
            # d/dlogit of the normalised estimate: Σ_i w_i (R_i − v) ∂ log π(τ_i)/∂logit
            a = np.einsum("i,ioa->oa", w * (r - value), cn * (soft / q)[None])
            g = (1 - N_ACT * FLOOR) * (a - soft * a.sum(axis=1, keepdims=True))
            nxt = x + STEP * g / (np.linalg.norm(g) + 1e-12)
            d = nxt - start
            if np.linalg.norm(d) > rad:
                nxt = start + d * rad / np.linalg.norm(d)
            v2, w2 = estimate(nxt)
            if v2 <= value:
                break
            x, value, w = nxt, v2, w2
        logits = x
    final = TabularPolicy(_probs(logits))
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        lib = MixtureEstimator(normalized=True).estimate(final, store.load()).sources["profit"].value
    mine = estimate(logits)[0]
    if abs(lib - mine) > 1e-9 * max(1.0, abs(lib)):
        raise AssertionError(f"the script's eq. 2.2 ({mine}) differs from MixtureEstimator's ({lib})")
    exact = market_exact(final, noise).profit
    return {"noise": noise, "seed": seed, "trials": len(returns), "estimate": lib, "exact": exact,
            "table": C.table_label(final.params),
            "probs": np.asarray(final.params).reshape(N_OBS, N_ACT).tolist(), "seconds": time.time() - t0}


def _job(args):
    return learn(*args)


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--noises", type=float, nargs="+", default=[0.2, 1.0])
    p.add_argument("--seeds", type=int, nargs="+", default=[0, 1, 2, 3, 4])
    p.add_argument("--trials", type=int, default=4000)
    p.add_argument("--batch", type=int, default=20, help="trials run per table (default %(default)s)")
    p.add_argument("--radius", type=float, default=0.3, help="trust-region radius in logits (default %(default)s)")
    p.add_argument("--decay", type=float, default=50.0,
                   help="the radius after k tables is radius·√(D/(D + k)) (default %(default)s); 0: constant")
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
    t0 = time.time()
    jobs = [(n, s, a.trials, a.batch, a.radius, a.decay or None) for n in a.noises for s in a.seeds]
    runs = C.run_all(jobs, a.workers, fn=_job)
    C.add_gaps(runs, "exact")
    rows = []
    for r in runs:
        k, b = r["best_threshold"], r["best_profit"]
        rows.append([f"{r['noise']:g}", str(r["seed"]), f"{r['estimate']:.2f}", f"{r['exact']:.2f}", r["table"],
                     f"{k} {b:.2f}", f"{r['gap']:.2f}", f"{r['seconds']:.0f}"])
    H.print_table(["noise", "seed", "estimate", "exact", "table (imbalance -3..3)", "best threshold", "gap", "s"],
                  rows, title=f"Market-v0 table, trust-region ascent on eq. 2.2 ({a.trials} trials, batch {a.batch}, "
                              f"radius {a.radius}, decay {a.decay:g})")
    for n in a.noises:
        got = [r for r in runs if r["noise"] == n]
        print(f"noise {n:g}: within {MUST_SHOW_GAP:g} of the best threshold on "
              f"{sum(r['gap'] <= MUST_SHOW_GAP for r in got)}/{len(got)} seeds")
    path = H.write_json({"runs": runs, "batch": a.batch, "radius": a.radius, "decay": a.decay, "trials": a.trials},
                        Path(a.out) / "fig5_5_trust_region.json")
    print(f"wrote {path}; {time.time() - t0:.0f} s")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
