"""Do the per-decision estimators reduce variance against eqs. 2.1/2.2? (issue 14)

On the seed worlds (left-right, load-unload, cooperate), for a few behaviour/target
pairs, n trials are drawn from the behaviour policies (split evenly when there are
several: the mixture denominators of thesis §2.4) and the target's return is estimated
by the four estimators of ``isreplay estimate``: eq. 2.1 (unnormalized), eq. 2.2
(normalized), per-decision unnormalised and per-decision normalised
(:mod:`isreplay.per_decision`). Over repetitions with fresh data this prints each
estimator's empirical standard deviation and its bias against the exact value
(``isreplay.exact``; the bias's Monte Carlo error is sd/√reps), and the ratio of each
per-decision sd to its eq. 2.1/2.2 counterpart (< 1: per-decision has less variance).

Trials are simulated by a vectorised run of the world's finite model (all n trials of
a repetition at once, any controller); the estimates are the library's
(:class:`MixtureEstimator`, :class:`PerDecisionEstimator` on a :class:`ReplayData`).

    python benchmarks/per_decision_variance.py [--reps 300] [--trials 100] [--quick] [--seed 0] [--out DIR] [--json]

Writes ``per_decision_variance.json`` under ``benchmarks/out/`` (or ``--out``).
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Callable

for _var in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(_var, "1")

import numpy as np

from isreplay.data import TrialBatch
from isreplay.estimators import MixtureEstimator, ReplayData
from isreplay.exact import exact_returns
from isreplay.per_decision import PerDecisionEstimator
from isreplay.policies import FSCPolicy, Policy, TabularPolicy
from isreplay.worlds import finite_model, make_env

DEFAULT_OUT = Path(__file__).resolve().parent / "out"

ESTIMATORS = {
    "eq2.1": MixtureEstimator(normalized=False),
    "eq2.2": MixtureEstimator(normalized=True),
    "pd-unnorm": PerDecisionEstimator(normalized=False),
    "pd-norm": PerDecisionEstimator(normalized=True),
}


def _rows(p: np.ndarray, rng: np.random.Generator) -> np.ndarray:
    """One draw from each row of ``p`` [n, k]."""
    return (rng.random(len(p))[:, None] > np.cumsum(p, axis=1)[:, :-1]).sum(axis=1)


def simulate(model, policy: Policy, n: int, rng: np.random.Generator) -> TrialBatch:
    """n trials of ``policy`` (through its controller) in a finite world, all at once, with
    the timing of ``shared/worlds.md``: x_t ~ O[s_t], a_t ~ π_a(x_t, m_t), m_{t+1} ~
    π_m(x_t, m_t), s_{t+1} ~ P[s_t, a_t], reward R(s_t, a_t, s_{t+1})."""
    c = policy.controller()
    t_n, k = model.horizon, len(model.sources)
    s = _rows(np.broadcast_to(model.initial, (n, len(model.initial))), rng)
    m = _rows(np.broadcast_to(c.initial_memory, (n, c.n_memory)), rng)
    obs, act = np.empty((n, t_n), np.int64), np.empty((n, t_n), np.int64)
    rew = np.empty((n, t_n, k))
    for t in range(t_n):
        x = _rows(model.observations[s], rng)
        a = _rows(c.action_probs[x, m], rng)
        m = _rows(c.memory_probs[x, m], rng)
        s2 = _rows(model.transitions[s, a], rng)
        obs[:, t], act[:, t], rew[:, t] = x, a, model.rewards[s, a, s2]
        s = s2
    return TrialBatch(obs.ravel(), act.ravel(), rew.reshape(-1, k), np.arange(n + 1) * t_n,
                      model.transitions.shape[1], model.observations.shape[1], tuple(model.sources))


def concat(batches: list[TrialBatch]) -> TrialBatch:
    b0 = batches[0]
    lengths = np.concatenate([b.lengths for b in batches])
    return TrialBatch(np.concatenate([b.observations for b in batches]), np.concatenate([b.actions for b in batches]),
                      np.concatenate([b.rewards for b in batches]), np.concatenate([[0], np.cumsum(lengths)]),
                      b0.n_actions, b0.n_observations, b0.sources)


def lr(p0: float, p1: float) -> TabularPolicy:
    return TabularPolicy([[p0, 1 - p0], [p1, 1 - p1]])


def _fsc(seed: int, concentration: float) -> FSCPolicy:
    return FSCPolicy.random(5, 2, 2, np.random.default_rng(seed), concentration=concentration)


def _tab(x: int, a: int, seed: int, concentration: float) -> TabularPolicy:
    return TabularPolicy(np.random.default_rng(seed).dirichlet(np.full(a, concentration), size=x))


def _blend(p: TabularPolicy, q: TabularPolicy, lam: float) -> TabularPolicy:
    return TabularPolicy((1 - lam) * p.probs + lam * q.probs)


@dataclass(frozen=True)
class Pair:
    label: str
    env_id: str
    behaviours: Callable[[], list[Policy]]
    target: Callable[[], Policy]


PAIRS = [
    Pair("left-right: (0.4,0.6) -> (0.3,0.9)", "isreplay/LeftRight-v0", lambda: [lr(0.4, 0.6)], lambda: lr(0.3, 0.9)),
    Pair("left-right: 3 behaviours -> (0.35,0.8)", "isreplay/LeftRight-v0",
         lambda: [lr(0.3, 0.7), lr(0.5, 0.5), lr(0.2, 0.9)], lambda: lr(0.35, 0.8)),
    Pair("load-unload: fsc -> fsc (2 memory states)", "isreplay/LoadUnload-v0",
         lambda: [_fsc(1, 5.0)], lambda: _fsc(2, 5.0)),
    Pair("load-unload: uniform table -> table", "isreplay/LoadUnload-v0",
         lambda: [TabularPolicy.uniform(5, 2)], lambda: _blend(TabularPolicy.uniform(5, 2), _tab(5, 2, 4, 1.0), 0.5)),
    Pair("cooperate: uniform table -> table", "isreplay/Cooperate-v0",
         lambda: [TabularPolicy.uniform(7, 3)], lambda: _blend(TabularPolicy.uniform(7, 3), _tab(7, 3, 3, 1.0), 0.5)),
    Pair("cooperate: 2 behaviours -> table", "isreplay/Cooperate-v0",
         lambda: [_tab(7, 3, 5, 2.0), _tab(7, 3, 6, 2.0)],
         lambda: _blend(_tab(7, 3, 5, 2.0), _tab(7, 3, 6, 2.0), 0.5)),
]


def run_pair(pair: Pair, reps: int, n: int, rng: np.random.Generator) -> dict:
    model = finite_model(make_env(pair.env_id))
    behaviours, target = pair.behaviours(), pair.target()
    exact = exact_returns(model, target)
    k = len(behaviours)
    sizes = [n // k + (1 if j < n % k else 0) for j in range(k)]
    index = np.repeat(np.arange(k), sizes)
    values = {name: np.empty((reps, len(model.sources))) for name in ESTIMATORS}
    for r in range(reps):
        batch = concat([simulate(model, b, sz, rng) for b, sz in zip(behaviours, sizes)])
        data = ReplayData(batch, behaviours, index)
        for name, est in ESTIMATORS.items():
            values[name][r] = [e.value for e in est.estimate(target, data).sources.values()]
    out = {"pair": pair.label, "world": pair.env_id, "n": n, "reps": reps, "sources": {}}
    for j, src in enumerate(model.sources):
        row = {"exact": float(exact[j])}
        for name, v in values.items():
            col = v[:, j]
            row[name] = {"mean": float(np.nanmean(col)), "bias": float(np.nanmean(col) - exact[j]),
                         "sd": float(np.nanstd(col, ddof=1)), "undefined": int(np.isnan(col).sum())}
        row["sd_ratio_pd_unnorm_to_eq2.1"] = row["pd-unnorm"]["sd"] / row["eq2.1"]["sd"]
        row["sd_ratio_pd_norm_to_eq2.2"] = row["pd-norm"]["sd"] / row["eq2.2"]["sd"]
        out["sources"][src] = row
    return out


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--reps", type=int, default=300)
    ap.add_argument("--trials", type=int, default=100, help="trials per data set (n)")
    ap.add_argument("--quick", action="store_true", help="40 repetitions of 50 trials")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--json", action="store_true")
    ap.add_argument("--out", type=Path, default=DEFAULT_OUT, help="folder for per_decision_variance.json")
    args = ap.parse_args(argv)
    reps, n = (40, 50) if args.quick else (args.reps, args.trials)
    rng = np.random.default_rng(args.seed)
    t0 = time.perf_counter()
    results = [run_pair(p, reps, n, rng) for p in PAIRS]
    seconds = time.perf_counter() - t0
    doc = {"reps": reps, "trials": n, "seed": args.seed, "results": results, "seconds": seconds}
    args.out.mkdir(parents=True, exist_ok=True)
    (args.out / "per_decision_variance.json").write_text(json.dumps(doc, indent=2))
    if args.json:
        print(json.dumps(doc, indent=2))
        return 0
    print(f"per-decision vs eqs. 2.1/2.2: {reps} repetitions of n = {n} trials; bias = mean - exact "
          f"(its Monte Carlo error is sd/sqrt({reps}))")
    head = f"{'pair / source':48} {'exact':>8} " + " ".join(f"{name + ' bias':>14} {name + ' sd':>12}" for name in ESTIMATORS)
    print(head + f" {'sdPDU/sd2.1':>11} {'sdPDN/sd2.2':>11}")
    for res in results:
        for src, row in res["sources"].items():
            label = res["pair"] + ("" if len(res["sources"]) == 1 else f" [{src}]")
            cells = " ".join(f"{row[name]['bias']:14.3f} {row[name]['sd']:12.3f}" for name in ESTIMATORS)
            print(f"{label:48} {row['exact']:8.3f} {cells} {row['sd_ratio_pd_unnorm_to_eq2.1']:11.3f} "
                  f"{row['sd_ratio_pd_norm_to_eq2.2']:11.3f}")
    print(f"wrote {args.out / 'per_decision_variance.json'}; {seconds:.1f} s")
    return 0


if __name__ == "__main__":
    sys.exit(main())
