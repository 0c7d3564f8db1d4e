"""Benchmark: finite-state controller likelihood + gradient, vectorised vs a per-trial loop.

A 3-memory-state controller on load-unload-sized spaces (5 observations, 2 actions,
thesis §3.1.4) scores ``--trials`` synthetic trials of ``--steps`` steps with
:meth:`FSCPolicy.log_likelihood_grad` (one forward–backward over all trials at once,
a loop over time steps). The baseline is the plain forward–backward of thesis §3.1.3
written for one trial at a time; it is timed on a subset (``--loop-trials``) and
extrapolated per trial. Both must agree to 1e-9 (the exit status is 1 otherwise).

    python benchmarks/fsc_likelihood.py [--quick] [--trials 10000] [--steps 100] [--json]
"""

from __future__ import annotations

import argparse
import json
import sys
import time

import numpy as np

from isreplay.data import TrialBatch
from isreplay.policies import FSCPolicy


def per_trial_forward_backward(ap, pm, p0, obs, act):
    """log A and ∂ log A / ∂θ for one trial: the scaled forward–backward of thesis §3.1.3,
    one step at a time over length-M vectors."""
    t_n = len(act)
    m_n = len(p0)
    alpha = np.empty((t_n, m_n))
    c = np.empty(t_n)
    a = p0 * ap[obs[0], :, act[0]]
    c[0] = a.sum()
    alpha[0] = a / c[0]
    for t in range(1, t_n):
        a = ap[obs[t], :, act[t]] * (alpha[t - 1] @ pm[obs[t - 1]])
        c[t] = a.sum()
        alpha[t] = a / c[t]
    d_ap, d_pm = np.zeros_like(ap), np.zeros_like(pm)
    beta = np.ones(m_n)
    for t in range(t_n - 1, 0, -1):
        pred = alpha[t - 1] @ pm[obs[t - 1]]
        d_ap[obs[t], :, act[t]] += pred * beta / c[t]
        eb = ap[obs[t], :, act[t]] * beta / c[t]
        d_pm[obs[t - 1]] += np.outer(alpha[t - 1], eb)
        beta = pm[obs[t - 1]] @ eb
    d_ap[obs[0], :, act[0]] += p0 * beta / c[0]
    d_p0 = ap[obs[0], :, act[0]] * beta / c[0]
    return np.log(c).sum(), np.concatenate([d_ap.ravel(), d_pm.ravel(), d_p0])


def synthetic_batch(rng, n_trials, n_steps, n_obs, n_actions) -> TrialBatch:
    n = n_trials * n_steps
    return TrialBatch(
        observations=rng.integers(0, n_obs, n),
        actions=rng.integers(0, n_actions, n),
        rewards=np.zeros((n, 1)),
        offsets=np.arange(0, n + 1, n_steps, dtype=np.int64),
        n_actions=n_actions,
        n_observations=n_obs,
    )


def _best_of(repeat: int, f):
    best, out = np.inf, None
    for _ in range(repeat):
        start = time.perf_counter()
        out = f()
        best = min(best, time.perf_counter() - start)
    return best, out


def run(n_trials: int, n_steps: int, loop_trials: int, n_memory: int = 3, seed: int = 0, repeat: int = 3) -> dict:
    rng = np.random.default_rng(seed)
    policy = FSCPolicy.random(5, 2, n_memory, rng)
    batch = synthetic_batch(rng, n_trials, n_steps, 5, 2)
    # the padded view is cached on the batch, built once per data set: timed apart
    padded_s, _ = _best_of(1, lambda: batch.padded)
    vec_s, (loglik, grad) = _best_of(repeat, lambda: policy.log_likelihood_grad(batch))

    k = min(loop_trials, n_trials)
    ap, pm, p0 = policy.action_probs, policy.memory_probs, policy.initial_memory
    trials = [_trial(batch, i) for i in range(k)]
    loop_s, ref = _best_of(repeat, lambda: [per_trial_forward_backward(ap, pm, p0, o, a) for o, a in trials])
    ref_ll = np.array([r[0] for r in ref])
    ref_grad = np.stack([r[1] for r in ref])
    err_ll = float(np.max(np.abs(ref_ll - loglik[:k]) / np.maximum(1.0, np.abs(ref_ll))))
    err_grad = float(np.max(np.abs(ref_grad - grad[:k]) / np.maximum(1.0, np.abs(ref_grad))))
    vec_per = vec_s / n_trials
    loop_per = loop_s / k
    return {
        "trials": n_trials,
        "steps": n_steps,
        "memory_states": n_memory,
        "loop_trials_timed": k,
        "repeat": repeat,
        "padded_view_build_s": padded_s,
        "vectorised_total_s": vec_s,
        "vectorised_per_trial_us": vec_per * 1e6,
        "loop_per_trial_us": loop_per * 1e6,
        "loop_extrapolated_total_s": loop_per * n_trials,
        "speedup": loop_per / vec_per,
        "max_rel_err_loglik": err_ll,
        "max_rel_err_grad": err_grad,
        "agree_1e-9": bool(err_ll <= 1e-9 and err_grad <= 1e-9),
    }


def _trial(batch, i):
    s, e = batch.offsets[i], batch.offsets[i + 1]
    return batch.observations[s:e], batch.actions[s:e]


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--trials", type=int, default=10_000)
    ap.add_argument("--steps", type=int, default=100)
    ap.add_argument("--loop-trials", type=int, default=200, help="trials timed with the per-trial loop")
    ap.add_argument("--memory", type=int, default=3, help="memory states")
    ap.add_argument("--repeat", type=int, default=3, help="timings are the best of this many runs")
    ap.add_argument("--json", action="store_true", help="print the results as JSON")
    ap.add_argument("--quick", action="store_true", help="the quick tier: 2,000 trials, 50 loop trials, best of 1 "
                                                         "(options given still win)")
    args = ap.parse_args(argv)
    if args.quick:
        ap.set_defaults(trials=2_000, loop_trials=50, repeat=1)
        args = ap.parse_args(argv)
    if min(args.trials, args.steps, args.loop_trials, args.memory, args.repeat) < 1:
        ap.error("--trials, --steps, --loop-trials, --memory and --repeat must be positive")
    r = run(args.trials, args.steps, args.loop_trials, args.memory, repeat=args.repeat)
    if args.json:
        print(json.dumps(r, indent=2))
    else:
        print(f"FSC likelihood + gradient: {r['memory_states']} memory states, 5 observations, 2 actions, "
              f"{r['trials']} trials x {r['steps']} steps")
        print(f"  vectorised      {r['vectorised_per_trial_us']:9.1f} us/trial   ({r['vectorised_total_s']:.3f} s total)")
        print(f"  per-trial loop  {r['loop_per_trial_us']:9.1f} us/trial   (timed on {r['loop_trials_timed']} trials, "
              f"~{r['loop_extrapolated_total_s']:.1f} s extrapolated)")
        print(f"  speed-up        {r['speedup']:9.1f}x   (best of {r['repeat']}; building batch.padded once: "
              f"{r['padded_view_build_s']:.3f} s)")
        print(f"  max rel. error  loglik {r['max_rel_err_loglik']:.1e}, gradient {r['max_rel_err_grad']:.1e} "
              f"({'agree' if r['agree_1e-9'] else 'DISAGREE'} to 1e-9)")
    return 0 if r["agree_1e-9"] else 1


if __name__ == "__main__":
    sys.exit(main())
