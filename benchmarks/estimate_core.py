"""Benchmark: the estimator core (issue 15): denominators, per-target cost, memory.

1. Many loggers. 10,000 trials x 100 steps, each from its own tabular behaviour policy
   (10,000 distinct policies) on left-right-sized spaces (2 observations x 2 actions):

   * the vectorised denominators: per-trial counts N_h(x, a), one matrix product per
     block of behaviour policies and a streaming logsumexp (isreplay.estimators);
   * a plain loop over (trial, behaviour policy) pairs on a subset of trials (all
     10,000 policies each), and the largest difference between the two (<= 1e-9);
   * one target's estimate, and the support check alone per estimate (the behaviour
     policies' union support is computed once per data set).

2. Per target, one logger. n trials x 100 steps (n = 10^4, 65,536, 65,537, 10^5; 10^6
   with --full), in memory as Store.load() holds them (compact types): the first
   estimate (it counts the steps once), the warm per-target time (median of --reps), and
   the count-statistics limit (a GEMV over the per-trial counts, exp and two dot
   products on precomputed arrays) with the ratio. The 65,536 / 65,537 pair is timed
   interleaved and its ratio printed: with the chunks and their counts kept across
   calls it is ~1 (issue 15: < 10 %; before, 0.6 ms vs 218 ms).

3. With --store PATH: ``isreplay estimate PATH --target data/target.json`` in fresh
   processes, cold (no .cache) and with the cache it wrote, each with its peak resident
   memory (getrusage of the child); and the resident bytes per logged step after
   Store.load() (VmRSS after the load minus before it, in a child).

BLAS runs one thread (OPENBLAS_NUM_THREADS=1, unless set): on a shared 2-core machine a
threaded GEMV of a few hundred thousand rows waits on busy cores and the medians mean
little.

    python benchmarks/estimate_core.py [--quick] [--full] [--store PATH] [--reps 30] [--json]
        [--trials 10000] [--steps 100] [--loop-trials 100]
"""

from __future__ import annotations

import os

os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")

import argparse  # noqa: E402
import json  # noqa: E402
import platform  # noqa: E402
import shutil  # noqa: E402
import subprocess  # noqa: E402
import sys  # noqa: E402
import tempfile  # noqa: E402
import time  # noqa: E402
from pathlib import Path  # noqa: E402

import numpy as np  # noqa: E402
from scipy.special import logsumexp  # noqa: E402

from isreplay.data import TrialBatch  # noqa: E402
from isreplay.estimators import MixtureEstimator, ReplayData, check_support  # noqa: E402
from isreplay.policies import TabularPolicy  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]
TARGET = TabularPolicy([[0.41, 0.59], [0.9, 0.1]])


def machine() -> str:
    model = platform.processor() or "unknown CPU"
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.lower().startswith("model name"):
                model = line.split(":", 1)[1].strip()
                break
    except OSError:
        pass
    return f"{os.cpu_count()} CPUs, {model}, Python {platform.python_version()}, numpy {np.__version__}"


# --------------------------------------------------------------------------- 1: many loggers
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


def many_loggers(n_trials: int, n_steps: int, loop_trials: int, reps: int) -> dict:
    t0 = time.perf_counter()
    data, policies = make_data(n_trials, n_steps)
    t_make = time.perf_counter() - t0
    t0 = time.perf_counter()
    log_q = data.log_density  # counts + blocked matrix products + streaming logsumexp
    t_denominators = time.perf_counter() - t0
    est = MixtureEstimator(normalized=True)
    t0 = time.perf_counter()
    first = est.estimate(TARGET, data)  # also builds the behaviour policies' union support
    t_first = time.perf_counter() - t0
    t_target = _median(lambda: est.estimate(TARGET, data), reps)
    t_support = _median(lambda: check_support(TARGET, data), reps)

    subset = np.linspace(0, n_trials - 1, loop_trials).astype(int)
    t0 = time.perf_counter()
    ref = loop_log_density(data.batch, policies, subset)
    t_loop = time.perf_counter() - t0
    rate_vec = n_trials * len(policies) / t_denominators
    rate_loop = len(subset) * len(policies) / t_loop
    return {
        "trials": n_trials, "steps": n_steps, "behaviour_policies": len(policies), "setup_s": t_make,
        "denominators_s": t_denominators, "first_estimate_s": t_first, "one_target_estimate_s": t_target,
        "support_check_s": t_support, "estimate": first.value(), "ess": first.sources["reward"].ess,
        "vectorised_pairs_per_s": rate_vec, "loop_trials": len(subset), "loop_s": t_loop,
        "loop_pairs_per_s": rate_loop, "speedup_per_pair": rate_vec / rate_loop,
        "max_abs_diff_log_density": float(np.max(np.abs(ref - log_q[subset]))),
    }


# --------------------------------------------------------------------------- 2: per target
def single_logger(n: int, n_steps: int = 100, seed: int = 0) -> ReplayData:
    """n left-right-sized trials from one uniform logger, in the compact types of a loaded store."""
    rng = np.random.default_rng(seed)
    steps = n * n_steps
    obs = np.empty(steps, np.int8)
    act = np.empty(steps, np.int8)
    rew = np.empty((steps, 1), np.float32)
    block = 10_000_000
    for s in range(0, steps, block):
        e = min(steps, s + block)
        obs[s:e] = rng.integers(0, 2, size=e - s)
        act[s:e] = rng.random(e - s) >= 0.5
        rew[s:e, 0] = rng.integers(0, 2, size=e - s)
    offsets = np.arange(0, (n + 1) * n_steps, n_steps, dtype=np.int64)
    batch = TrialBatch(obs, act, rew, offsets, n_actions=2, n_observations=2)
    return ReplayData(batch, [TabularPolicy.uniform(2, 2)], np.zeros(n, np.int64))


def _median(fn, reps: int) -> float:
    times = []
    for _ in range(reps):
        t0 = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t0)
    return float(np.median(times))


def limit_fn(data: ReplayData):
    """The count-statistics limit: a GEMV over precomputed per-trial counts, then exp and
    two dot products (normalised estimate), with nothing else."""
    counts = np.ascontiguousarray(data.batch.counts_dense)
    log_q = data.log_density
    returns = np.ascontiguousarray(data.batch.returns[:, 0])
    lp = TARGET.log_probs.ravel()

    def run() -> float:
        lw = counts @ lp - log_q
        e = np.exp(lw - lw.max())
        return float(e @ returns / e.sum())

    return run


def per_target(sizes: list[int], n_steps: int, reps: int) -> dict:
    est = MixtureEstimator()
    rows, datasets = [], {}
    for n in sizes:
        t0 = time.perf_counter()
        data = single_logger(n, n_steps)
        data.log_density
        t_setup = time.perf_counter() - t0
        t0 = time.perf_counter()
        value = est.estimate(TARGET, data).value()  # counts the steps once
        t_first = time.perf_counter() - t0
        limit = limit_fn(data)
        t_warm = _median(lambda: est.estimate(TARGET, data), reps)
        t_limit = _median(limit, reps)
        rows.append({"n": n, "setup_s": t_setup, "first_s": t_first, "warm_s": t_warm, "limit_s": t_limit,
                     "ratio_to_limit": t_warm / t_limit, "value": value, "limit_value": limit()})
        if n in (65_536, 65_537):
            datasets[n] = data
        del data
    pair = None
    if len(datasets) == 2:  # interleaved, so load on the machine hits both alike
        times = {65_536: [], 65_537: []}
        for _ in range(max(reps, 100)):  # ~1 ms a call: many, for a steady median
            for n, d in datasets.items():
                t0 = time.perf_counter()
                est.estimate(TARGET, d)
                times[n].append(time.perf_counter() - t0)
        a, b = (float(np.median(times[n])) for n in (65_536, 65_537))
        pair = {"ms_65536": a * 1e3, "ms_65537": b * 1e3, "ratio": b / a}
    return {"rows": rows, "cliff": pair}


# --------------------------------------------------------------------------- 3: a store
CHILD_ESTIMATE = r"""
import resource, sys
from isreplay.cli import main
try:
    main(["estimate", sys.argv[1], "--target", sys.argv[2], "--json"])
except SystemExit as e:
    code = e.code
print("PEAK_KB", resource.getrusage(resource.RUSAGE_SELF).ru_maxrss, file=sys.stderr)
"""

CHILD_LOAD = r"""
import gc, sys
def rss():
    for line in open("/proc/self/status"):
        if line.startswith("VmRSS"):
            return int(line.split()[1]) * 1024
from isreplay.store import Store
s = Store.open(sys.argv[1])
gc.collect()
before = rss()
data = s.load()
gc.collect()
print("LOAD", rss() - before, data.batch.n_steps_total, file=sys.stderr)
"""


def _child(code: str, *args: str) -> tuple[float, str, str]:
    t0 = time.perf_counter()
    p = subprocess.run([sys.executable, "-c", code, *args], capture_output=True, text=True, cwd=ROOT)
    if p.returncode not in (0, 1):
        raise SystemExit(f"child failed ({p.returncode}): {p.stderr.strip()[-500:]}")
    return time.perf_counter() - t0, p.stdout, p.stderr


def _tag(err: str, tag: str) -> list[str]:
    for line in err.splitlines():
        if line.startswith(tag):
            return line.split()[1:]
    raise SystemExit(f"child printed no {tag}: {err.strip()[-500:]}")


def store_figures(store: Path) -> dict:
    target = str(ROOT / "data" / "target.json")
    work = Path(tempfile.mkdtemp(prefix="estimate-core-"))
    try:
        copy = work / "store"  # a copy: the benchmark removes and writes its .cache
        shutil.copytree(store, copy, ignore=shutil.ignore_patterns(".cache"))
        out = {"store": str(store)}
        for label in ("cold_no_cache", "cold_cached"):
            wall, stdout, err = _child(CHILD_ESTIMATE, str(copy), target)
            out[label] = {"wall_s": wall, "peak_rss_mib": int(_tag(err, "PEAK_KB")[0]) / 1024,
                          "value": json.loads(stdout)["sources"]} if stdout.strip() else {"wall_s": wall, "error": err.strip()}
        _, _, err = _child(CHILD_LOAD, str(copy))
        grown, steps = (int(v) for v in _tag(err, "LOAD"))
        out["loaded_bytes_per_step"] = grown / max(1, steps)
        out["steps"] = steps
        return out
    finally:
        shutil.rmtree(work, ignore_errors=True)


# --------------------------------------------------------------------------- main
def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--trials", type=int, default=10_000, help="trials (= distinct policies) of part 1")
    ap.add_argument("--steps", type=int, default=100)
    ap.add_argument("--loop-trials", type=int, default=100, help="trials in the plain-loop subset")
    ap.add_argument("--reps", type=int, default=30, help="repetitions per median")
    ap.add_argument("--full", action="store_true", help="also n = 10^6 in part 2")
    ap.add_argument("--quick", action="store_true", help="2,000 policies in part 1, 10 repetitions")
    ap.add_argument("--store", type=Path, help="also part 3 on this store (left-right, for data/target.json)")
    ap.add_argument("--json", action="store_true")
    args = ap.parse_args()
    if args.quick:
        args.trials, args.loop_trials, args.reps = min(args.trials, 2_000), min(args.loop_trials, 20), min(args.reps, 10)
    sizes = [10_000, 65_536, 65_537, 100_000] + ([1_000_000] if args.full else [])

    result = {"machine": machine(), "blas_threads": os.environ.get("OPENBLAS_NUM_THREADS"),
              "many_loggers": many_loggers(args.trials, args.steps, args.loop_trials, args.reps),
              "per_target": per_target(sizes, args.steps, args.reps)}
    if args.store is not None:
        result["store"] = store_figures(args.store)
    if args.json:
        print(json.dumps(result, indent=2))
        return

    r = result["many_loggers"]
    print(f"machine: {result['machine']}; BLAS threads {result['blas_threads']}")
    print(f"\n1. {r['trials']} trials x {r['steps']} steps x {r['behaviour_policies']} distinct behaviour policies")
    print(f"  denominators (vectorised): {r['denominators_s']:8.2f} s   {r['vectorised_pairs_per_s']:12.4g} (trial, policy) pairs/s")
    print(f"  first estimate:            {r['first_estimate_s'] * 1e3:8.2f} ms  (builds the behaviour policies' union support once)")
    print(f"  one target estimate:       {r['one_target_estimate_s'] * 1e3:8.3f} ms  (value {r['estimate']:.4f}, ESS {r['ess']:.1f})")
    print(f"  of which the support check:{r['support_check_s'] * 1e3:8.4f} ms")
    print(f"  plain loop on {r['loop_trials']} trials:  {r['loop_s']:8.2f} s   {r['loop_pairs_per_s']:12.4g} pairs/s")
    print(f"  speed-up per pair:         {r['speedup_per_pair']:8.1f}x   (expected >= 100x)")
    print(f"  max |difference| of log p-bar on the subset: {r['max_abs_diff_log_density']:.3g}   (expected <= 1e-9)")

    p = result["per_target"]
    print(f"\n2. per target, one logger, {args.steps} steps (median of {args.reps}; limit = GEMV + exp + 2 dots)")
    print(f"  {'n':>9} {'first ms':>9} {'warm ms':>9} {'limit ms':>9} {'ratio':>6} {'ns/trial':>9}  value")
    for row in p["rows"]:
        print(f"  {row['n']:>9,} {row['first_s'] * 1e3:9.2f} {row['warm_s'] * 1e3:9.3f} {row['limit_s'] * 1e3:9.3f} "
              f"{row['ratio_to_limit']:6.2f} {row['warm_s'] / row['n'] * 1e9:9.1f}  {row['value']:.6f} "
              f"(limit {row['limit_value']:.6f})")
    if p["cliff"]:
        c = p["cliff"]
        print(f"  65,536 vs 65,537 trials, interleaved: {c['ms_65536']:.3f} ms vs {c['ms_65537']:.3f} ms, "
              f"ratio {c['ratio']:.3f}   (issue 15: within 10 %)")
    if "store" in result:
        s = result["store"]
        print(f"\n3. `isreplay estimate` on {s['store']} ({s['steps']:,} steps)")
        for label in ("cold_no_cache", "cold_cached"):
            f = s[label]
            print(f"  {label.replace('_', ' '):14} {f['wall_s']:6.2f} s   peak resident {f.get('peak_rss_mib', float('nan')):7.0f} MiB")
        print(f"  resident after Store.load(): {s['loaded_bytes_per_step']:.1f} bytes per logged step   (issue 15: <= 40)")


if __name__ == "__main__":
    main()
