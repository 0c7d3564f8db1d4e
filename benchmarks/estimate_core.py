"""Benchmark: mixture denominators and one target estimate, vectorised vs a plain loop.

Builds 10,000 trials x 100 steps, each from its own tabular behaviour policy
(10,000 distinct policies) on left-right-sized spaces (2 observations x 2 actions),
then times

* the vectorised path: per-trial counts N_h(x, a), one sparse matrix product per
  block of behaviour policies and a streaming logsumexp (isreplay.estimators), and
  one normalised estimate of a target policy;
* a straightforward loop over (trial, behaviour policy) pairs summing per-step
  log-probabilities, on a subset of trials (all 10,000 policies each) small enough to
  finish in about a minute.

It prints both per-pair rates, their ratio (expected >= 100x) and the largest
difference between the two denominators on the subset (expected <= 1e-9).

    python benchmarks/estimate_core.py [--trials 10000] [--steps 100] [--loop-trials 100] [--json]
"""

from __future__ import annotations

import argparse
import json
import time

import numpy as np
from scipy.special import logsumexp

from isreplay.data import TrialBatch
from isreplay.estimators import MixtureEstimator, ReplayData
from isreplay.policies import TabularPolicy


def make_data(n_trials: int, n_steps: int, seed: int = 0) -> tuple[ReplayData, list[TabularPolicy]]:
    rng = np.random.default_rng(seed)
    probs = rng.uniform(0.05, 0.95, size=(n_trials, 2))  # P(left | obs) per policy
    policies = [TabularPolicy(np.stack([p, 1 - p], axis=1)) for p in probs]
    obs = rng.integers(0, 2, size=n_trials * n_steps)
    # actions drawn from each trial's own behaviour policy
    p_left = probs[np.repeat(np.arange(n_trials), n_steps), obs]
    act = (rng.random(n_trials * n_steps) >= p_left).astype(np.int64)
    rewards = rng.integers(0, 2, size=(n_trials * n_steps, 1)).astype(float)
    offsets = np.arange(0, (n_trials + 1) * n_steps, n_steps, dtype=np.int64)
    batch = TrialBatch(obs, act, rewards, offsets, n_actions=2, n_observations=2)
    return ReplayData(batch, policies, np.arange(n_trials)), policies


def loop_log_density(batch: TrialBatch, policies: list[TabularPolicy], trials: np.ndarray) -> np.ndarray:
    """The plain reference: for each (trial, policy) pair, sum the per-step log-probabilities."""
    logs = [np.log(p.probs) for p in policies]
    n = len(policies)
    out = np.empty(len(trials))
    for k, i in enumerate(trials):
        s, e = batch.offsets[i], batch.offsets[i + 1]
        x, a = batch.observations[s:e], batch.actions[s:e]
        terms = np.empty(n)
        for j, lp in enumerate(logs):
            terms[j] = lp[x, a].sum()
        out[k] = logsumexp(terms) - np.log(n)
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--trials", type=int, default=10_000)
    ap.add_argument("--steps", type=int, default=100)
    ap.add_argument("--loop-trials", type=int, default=100, help="trials in the plain-loop subset")
    ap.add_argument("--json", action="store_true")
    args = ap.parse_args()

    t0 = time.perf_counter()
    data, policies = make_data(args.trials, args.steps)
    t_make = time.perf_counter() - t0

    t0 = time.perf_counter()
    log_q = data.log_density  # counts + blocked matrix products + streaming logsumexp
    t_denominators = time.perf_counter() - t0

    target = TabularPolicy([[0.41, 0.59], [0.9, 0.1]])
    t0 = time.perf_counter()
    est = MixtureEstimator(normalized=True).estimate(target, data)
    t_target = time.perf_counter() - t0

    subset = np.linspace(0, args.trials - 1, args.loop_trials).astype(int)
    t0 = time.perf_counter()
    ref = loop_log_density(data.batch, policies, subset)
    t_loop = time.perf_counter() - t0
    max_diff = float(np.max(np.abs(ref - log_q[subset])))

    pairs_vec = args.trials * len(policies)
    pairs_loop = len(subset) * len(policies)
    rate_vec = pairs_vec / t_denominators
    rate_loop = pairs_loop / t_loop
    result = {
        "trials": args.trials,
        "steps": args.steps,
        "behaviour_policies": len(policies),
        "setup_s": t_make,
        "denominators_s": t_denominators,
        "one_target_estimate_s": t_target,
        "estimate": est.value(),
        "vectorised_pairs_per_s": rate_vec,
        "loop_trials": len(subset),
        "loop_s": t_loop,
        "loop_pairs_per_s": rate_loop,
        "speedup_per_pair": rate_vec / rate_loop,
        "max_abs_diff_log_density": max_diff,
    }
    if args.json:
        print(json.dumps(result, indent=2))
        return
    print(f"{args.trials} trials x {args.steps} steps x {len(policies)} distinct behaviour policies")
    print(f"  denominators (vectorised): {t_denominators:8.2f} s   {rate_vec:12.4g} (trial, policy) pairs/s")
    print(f"  one target estimate:       {t_target:8.3f} s   (value {est.value():.4f}, ESS {est.sources['reward'].ess:.1f})")
    print(f"  plain loop on {len(subset)} trials:  {t_loop:8.2f} s   {rate_loop:12.4g} pairs/s")
    print(f"  speed-up per pair:         {rate_vec / rate_loop:8.1f}x   (expected >= 100x)")
    print(f"  max |difference| of log p-bar on the subset: {max_diff:.3g}   (expected <= 1e-9)")


if __name__ == "__main__":
    main()
