"""Benchmark: isreplay per target against its peers, on identical single-logger data (issue 15).

Left-right trials (T = 100 unless said) from one logger, the uniform tabular policy,
simulated with ``isreplay.api.simulate_to_store`` into a temporary store and read back
with ``Store.load()``. Every contender estimates the same targets (tabular, near
π(left) = (0.41, 0.9)) with the normalised estimator (thesis eq. 2.2, Σ wR / Σ w) from
the same arrays:

* **isreplay**: ``MixtureEstimator(normalized=True).estimate(target, data)`` on the
  loaded ``ReplayData``, warm (one estimate of another target first);
* **count limit**: what any implementation must at least do: a GEMV of the per-trial
  (observation, action) counts [n, 4] with log π − log b, then exp and two dot products;
* **numpy log-space**: a plain implementation, the per-step log ratio gathered for every
  step, summed per trial, exp with the maximum subtracted (blocks of 65,536 trials);
* **SCOPE-RL**: ``scope_rl.ope.discrete.SelfNormalizedTIS.estimate_policy_value``, run in
  a subprocess by the interpreter given with ``--scope-python`` (an environment with
  ``scope-rl`` installed, see benchmarks/README.md); where there is none, the script says
  so and compares the rest. Its inputs (the evaluation policy's action distribution at
  every step) are built outside the timing. Not run at n = 10⁶ (it needs ~10 GiB).

Per-target times are the median over the targets (9; SCOPE-RL the first 3) of the
fastest of ``--reps`` calls (3); isreplay's target policies are built before each timed
call, fresh for each, as the other contenders' arrays are. A value is
*wrong* when it differs from the reference by more than 1e-6 relative, or is NaN; the
reference is the same estimator computed in 40-digit decimal arithmetic from the counts
(the estimate on these trials, not the target's expected return, which
``isreplay.exact`` gives and the table prints beside it).

Printed: the per-size table (times, ratios to isreplay, values, wrong/NaN), the
long-horizon table at n = 1,000 for T = 100 ... 2,000 with the T at which each contender
first goes wrong or NaN, and isreplay's time per target at 65,536 vs 65,537 trials (one
more trial than a chunk). The claims of issue 15 are checked on them and printed
(isreplay ≥ 300x faster than SCOPE-RL at n = 10⁴ and 10⁵; within 3x of the count limit
at 10⁴, 10⁵, 10⁶; values equal to 1e-8 relative; < 10 % between 65,536 and 65,537).

    python benchmarks/peers.py [--quick] [--sizes 10000,100000,1000000]
        [--horizons 100,200,300,500,700,1000,1500,2000] [--targets 9] [--scope-python PATH] [--json]

``--quick``: sizes 10⁴ and 10⁵, 7 targets (the full run adds n = 10⁶ and times 9).
"""

from __future__ import annotations

import os

for _var in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS", "NUMEXPR_NUM_THREADS"):
    os.environ.setdefault(_var, "1")  # one core per process, for every contender alike

import argparse
import json
import math
import shutil
import subprocess
import sys
import tempfile
import time
from decimal import Decimal, getcontext
from pathlib import Path

import numpy as np

from isreplay import api
from isreplay.estimators import MixtureEstimator
from isreplay.exact import exact_returns
from isreplay.policies import TabularPolicy
from isreplay.store import Store
from isreplay.worlds import finite_model, make_env

ENV = "isreplay/LeftRight-v0"
BEHAVIOUR = np.array([[0.5, 0.5], [0.5, 0.5]])
TARGET = np.array([[0.41, 0.59], [0.9, 0.1]])
WRONG = 1e-6  # relative error against the 40-digit reference
SIZES = (10_000, 100_000, 1_000_000)
QUICK_SIZES = (10_000, 100_000)
HORIZONS = (100, 200, 300, 500, 700, 1000, 1500, 2000)
CHUNK = 65_536
SCOPE_MAX_STEPS = 2 * 10**7  # SCOPE-RL holds several float64 arrays per step: not beyond this
CONTENDERS = ("isreplay", "count limit", "numpy log-space", "SCOPE-RL")
SCOPE_TARGETS = 3  # SCOPE-RL is timed on the first 3 targets (seconds per call at 10^5)
EDGE_TARGETS = 15


def targets(k: int) -> list[np.ndarray]:
    """``k`` distinct tabular targets, the first :data:`TARGET`."""
    out = []
    for i in range(k):
        d = 0.01 * i
        out.append(np.array([[0.41 + d, 0.59 - d], [0.9 - d, 0.1 + d]]))
    return out


# --------------------------------------------------------------------------- data
def build_store(path: Path, n: int, horizon: int, seed: int) -> float:
    """Simulate ``n`` trials of the behaviour into a store; returns the seconds it took."""
    t0 = time.perf_counter()
    api.simulate_to_store(ENV, TabularPolicy(BEHAVIOUR), n, path, seed=seed,
                          env_kwargs=None if horizon == 100 else {"horizon": horizon})
    return time.perf_counter() - t0


class Arrays:
    """What the contenders other than isreplay read: flat steps and per-trial statistics,
    from the loaded data (so every contender sees the same trials)."""

    def __init__(self, data) -> None:
        b = data.batch
        self.n, self.T = b.n_trials, int(b.lengths.max())
        if not np.all(b.lengths == self.T):
            raise SystemExit("peers.py needs trials of one length")
        self.obs = np.asarray(b.observations)
        self.act = np.asarray(b.actions)
        self.returns = np.asarray(b.returns, dtype=np.float64)[:, 0]
        self.counts = np.empty((self.n, 4))
        for s in range(0, self.n, CHUNK):  # N_h(x, a) per trial, a block of trials at a time
            e = min(s + CHUNK, self.n)
            steps = slice(s * self.T, e * self.T)
            pair = self.obs[steps].astype(np.int64) * 2 + self.act[steps]
            trial = np.repeat(np.arange(e - s), self.T)
            self.counts[s:e] = np.bincount(trial * 4 + pair, minlength=4 * (e - s)).reshape(e - s, 4)


# --------------------------------------------------------------------------- contenders
def count_limit(a: Arrays, target: np.ndarray) -> float:
    """GEMV over the counts, exp, two dot products (the floor of the work)."""
    lw = a.counts @ (np.log(target) - np.log(BEHAVIOUR)).reshape(4)
    w = np.exp(lw - lw.max())
    return float(w @ a.returns / w.sum())


def numpy_log_space(a: Arrays, target: np.ndarray) -> float:
    """The plain per-step implementation in log space, in blocks of trials."""
    table = (np.log(target) - np.log(BEHAVIOUR)).reshape(4)
    lw = np.empty(a.n)
    for s in range(0, a.n, CHUNK):
        e = min(s + CHUNK, a.n)
        steps = slice(s * a.T, e * a.T)
        lr = table[a.obs[steps].astype(np.int64) * 2 + a.act[steps]]
        lw[s:e] = lr.reshape(e - s, a.T).sum(axis=1)
    w = np.exp(lw - lw.max())
    return float(w @ a.returns / w.sum())


def isreplay_estimate(data, target: TabularPolicy) -> float:
    return MixtureEstimator(normalized=True).estimate(target, data).value()


def timed(fn, items, reps: int = 1, make=lambda x: x) -> tuple[list[float], list[float]]:
    """``(values, seconds)``: per item, the fastest of ``reps`` calls ``fn(make(item))``,
    each on a fresh ``make(item)`` built before its timing (so nothing one call caches
    on its target serves the next)."""
    values, seconds = [], []
    for x in items:
        best = math.inf
        for _ in range(reps):
            arg = make(x)
            t0 = time.perf_counter()
            v = fn(arg)
            best = min(best, time.perf_counter() - t0)
        seconds.append(best)
        values.append(v)
    return values, seconds


def reference(a: Arrays, target: np.ndarray) -> float:
    """Σ wR / Σ w in 40-digit decimal arithmetic, over the distinct count vectors."""
    getcontext().prec = 40
    uniq, inv = np.unique(a.counts.astype(np.int64), axis=0, return_inverse=True)
    inv = inv.reshape(-1)
    r_sum = np.bincount(inv, weights=a.returns, minlength=len(uniq))
    m = np.bincount(inv, minlength=len(uniq))
    logr = [Decimal(float(p)).ln() - Decimal(float(q)).ln() for p, q in zip(target.reshape(4), BEHAVIOUR.reshape(4))]
    lw = [sum((int(c) * l for c, l in zip(row, logr)), Decimal(0)) for row in uniq]
    top = max(lw)
    num = den = Decimal(0)
    for l, r, k in zip(lw, r_sum, m):
        e = (l - top).exp()
        num += e * Decimal(float(r))
        den += e * int(k)
    return float(num / den)


# --------------------------------------------------------------------------- SCOPE-RL
SCOPE_SCRIPT = r"""
import json, sys, time, warnings
warnings.filterwarnings("ignore")
import numpy as np
from scope_rl.ope.discrete import SelfNormalizedTIS
est = SelfNormalizedTIS()
for path in sys.argv[1:]:  # one data set per file, one JSON line each
    d = np.load(path)
    obs, act, reward, T = d["obs"], d["act"], d["reward"], int(d["T"])
    pscore = d["behaviour"][obs, act]
    values, seconds = [], []
    for target in d["targets"]:
        dist = target[obs]
        best = float("inf")
        for _ in range(int(d["reps"])):  # the fastest of reps calls, as for the other contenders
            t0 = time.perf_counter()
            with np.errstate(all="ignore"):
                v = est.estimate_policy_value(step_per_trajectory=T, action=act, reward=reward, pscore=pscore,
                                              evaluation_policy_action_dist=dist, gamma=1.0)
            best = min(best, time.perf_counter() - t0)
        seconds.append(best)
        values.append(float(v))
    del d, obs, act, reward, pscore, dist
    print(json.dumps({"values": values, "seconds": seconds}), flush=True)
"""


def scope_available(python: str | None) -> tuple[str | None, str]:
    """``(interpreter, note)``: one that imports ``scope_rl``, or None and why not."""
    candidates = [python] if python else [sys.executable]
    for exe in candidates:
        if exe is None or not Path(exe).exists():
            return None, f"no interpreter at {exe}"
        r = subprocess.run([exe, "-c", "import scope_rl; print(scope_rl.__version__)"], capture_output=True, text=True)
        if r.returncode == 0:
            return exe, f"scope-rl {r.stdout.strip()} ({exe})"
    return None, ("scope-rl is not installed for " + candidates[0] + " (give --scope-python PATH; "
                  "benchmarks/README.md says how to make one)")


def scope_input(path: Path, a: Arrays, rewards_per_step: np.ndarray, items: list[np.ndarray], reps: int) -> Path:
    """The arrays SCOPE-RL reads for one data set (its per-step action, reward, pscore)."""
    np.savez(path, obs=a.obs.astype(np.int64), act=a.act.astype(np.int64), reward=rewards_per_step, T=a.T,
             behaviour=BEHAVIOUR, targets=np.stack(items), reps=reps)
    return path


def run_scope(python: str, jobs: list[tuple[dict, Path, list[float]]], tmp: Path) -> None:
    """SelfNormalizedTIS on every job's data set, in one subprocess (torch imports once);
    each job's result goes into its row (``res["contenders"]["SCOPE-RL"]``)."""
    if not jobs:
        return
    script = tmp / "scope_run.py"
    script.write_text(SCOPE_SCRIPT)
    r = subprocess.run([python, str(script)] + [str(path) for _, path, _ in jobs], capture_output=True, text=True)
    lines = [line for line in r.stdout.splitlines() if line.startswith("{")]
    for (res, path, ref), line in zip(jobs, lines):
        out = json.loads(line)
        res["contenders"]["SCOPE-RL"] = summarise(out["values"], out["seconds"], ref)
    for res, path, _ in jobs[len(lines):]:
        res["contenders"]["SCOPE-RL"] = {"skipped": "SCOPE-RL failed: " + (r.stderr.strip().splitlines() or ["?"])[-1]}
    for _, path, _ in jobs:
        path.unlink(missing_ok=True)


# --------------------------------------------------------------------------- one data set
def run_size(n: int, horizon: int, items: list[np.ndarray], scope_python: str | None, tmp: Path, seed: int,
             scope_jobs: list, reps: int = 1) -> dict:
    """One data set: every contender but SCOPE-RL timed here; SCOPE-RL's input saved as a
    job of ``scope_jobs`` (run later by :func:`run_scope`)."""
    store = tmp / f"store-{n}-{horizon}"
    build_s = build_store(store, n, horizon, seed)
    t0 = time.perf_counter()
    data = Store.open(store).load()
    load_s = time.perf_counter() - t0
    a = Arrays(data)
    isreplay_estimate(data, TabularPolicy(targets(len(items) + 1)[-1]))  # warm: denominators, counts, caches
    res = {"n": n, "T": horizon, "build_s": build_s, "load_s": load_s, "reps": reps, "contenders": {}}
    ref = [reference(a, t) for t in items]
    res["reference"] = ref
    runs = {  # isreplay's targets are policies built before each timed call, as the others' arrays are
        "isreplay": lambda: timed(lambda t: isreplay_estimate(data, t), items, reps, TabularPolicy),
        "count limit": lambda: timed(lambda t: count_limit(a, t), items, reps),
        "numpy log-space": lambda: timed(lambda t: numpy_log_space(a, t), items, reps),
    }
    for name, go in runs.items():
        values, seconds = go()
        res["contenders"][name] = summarise(values, seconds, ref)
    if scope_python is None:
        res["contenders"]["SCOPE-RL"] = {"skipped": "not available"}
    elif n * horizon > SCOPE_MAX_STEPS:
        res["contenders"]["SCOPE-RL"] = {"skipped": f"not run at {n * horizon:,} steps (memory)"}
    else:
        rewards = np.asarray(data.batch.rewards, dtype=np.float64)[:, 0]
        k = min(len(items), SCOPE_TARGETS)
        scope_jobs.append((res, scope_input(tmp / f"scope-{n}-{horizon}.npz", a, rewards, items[:k], reps), ref[:k]))
    del data, a
    shutil.rmtree(store, ignore_errors=True)
    return res


def summarise(values: list[float], seconds: list[float], ref: list[float]) -> dict:
    v, r = np.asarray(values, dtype=float), np.asarray(ref, dtype=float)
    with np.errstate(invalid="ignore", divide="ignore"):
        rel = np.abs(v - r) / np.abs(r)
    nan = bool(np.isnan(v).any())
    return {"values": values, "seconds": seconds, "median_s": float(np.median(seconds)),
            "max_rel_error": None if nan else float(rel.max()), "nan": nan,
            "wrong": nan or bool((rel > WRONG).any())}


def chunk_edge(tmp: Path, seed: int) -> dict:
    """isreplay's time per target at 65,536 trials and at the same store with one more
    (median over :data:`EDGE_TARGETS` targets of the fastest of 3 calls, the two stores
    timed alternately)."""
    a, b = tmp / "edge-a", tmp / "edge-b"
    build_store(a, CHUNK, 100, seed)
    shutil.copytree(a, b)
    api.simulate_to_store(ENV, TabularPolicy(BEHAVIOUR), 1, b, seed=seed + CHUNK)
    items = targets(EDGE_TARGETS + 1)
    data = {"65536": Store.open(a).load(), "65537": Store.open(b).load()}
    seconds = {name: [] for name in data}
    for d in data.values():
        isreplay_estimate(d, TabularPolicy(items[-1]))  # warm
    for t in items[:-1]:
        for name, d in data.items():
            _, s = timed(lambda p: isreplay_estimate(d, p), [t], 3, TabularPolicy)
            seconds[name] += s
    out = {name: float(np.median(s)) for name, s in seconds.items()}
    del data
    shutil.rmtree(a, ignore_errors=True)
    shutil.rmtree(b, ignore_errors=True)
    out["difference"] = abs(out["65537"] - out["65536"]) / out["65536"]
    return out


# --------------------------------------------------------------------------- claims and tables
def claims(sizes: list[dict], edge: dict | None) -> list[tuple[str, bool | None, str]]:
    out = []
    by = {r["n"]: r["contenders"] for r in sizes}
    for n in (10_000, 100_000):
        c = by.get(n)
        if c is None or "median_s" not in c.get("SCOPE-RL", {}):
            out.append((f"isreplay >= 300x faster than SCOPE-RL at n = {n:,}", None, "not measured"))
            continue
        ratio = c["SCOPE-RL"]["median_s"] / c["isreplay"]["median_s"]
        out.append((f"isreplay >= 300x faster than SCOPE-RL at n = {n:,}", ratio >= 300, f"{ratio:,.0f}x"))
    for n in (10_000, 100_000, 1_000_000):
        c = by.get(n)
        if c is None:
            out.append((f"isreplay within 3x of the count limit at n = {n:,}", None, "not measured"))
            continue
        ratio = c["isreplay"]["median_s"] / c["count limit"]["median_s"]
        out.append((f"isreplay within 3x of the count limit at n = {n:,}", ratio <= 3, f"{ratio:.2f}x"))
    for r in sizes:
        c = r["contenders"]
        vals = {k: np.asarray(v["values"]) for k, v in c.items() if "values" in v}
        base = vals["isreplay"]
        worst = max(float(np.max(np.abs(v - base[: len(v)]) / np.abs(base[: len(v)]))) for v in vals.values())
        out.append((f"equal values (rel 1e-8) at n = {r['n']:,}: {', '.join(vals)}", worst <= 1e-8, f"max rel diff {worst:.2g}"))
    if edge is not None:
        out.append(("time per target at 65,536 vs 65,537 trials differs by < 10 %", edge["difference"] < 0.10,
                    f"{edge['65536'] * 1e3:.3f} ms vs {edge['65537'] * 1e3:.3f} ms ({100 * edge['difference']:.1f} %)"))
    return out


def mark(c: dict) -> str:
    if "skipped" in c:
        return ""
    return " NaN" if c["nan"] else (" WRONG" if c["wrong"] else "")


def print_sizes(sizes: list[dict], exact: float) -> None:
    print(f"per-target time (median over {len(sizes[0]['reference'])} targets, SCOPE-RL {SCOPE_TARGETS}, of the fastest "
          f"of {sizes[0]['reps']} calls each), single logger, "
          "left-right T = 100; "
          f"target's expected return (isreplay.exact) {exact:.6g}")
    head = f"{'n':>10}  {'contender':<16} {'ms/target':>11} {'x isreplay':>11}  {'value (target 1)':>18}  {'max rel err':>11}"
    print(head)
    for r in sizes:
        base = r["contenders"]["isreplay"]["median_s"]
        for name in CONTENDERS:
            c = r["contenders"][name]
            if "skipped" in c:
                print(f"{r['n']:>10,}  {name:<16} {'—':>11} {'':>11}  {c['skipped']}")
                continue
            err = "nan" if c["max_rel_error"] is None else f"{c['max_rel_error']:.2g}"
            print(f"{r['n']:>10,}  {name:<16} {c['median_s'] * 1e3:>11.3f} {c['median_s'] / base:>11.1f}  "
                  f"{c['values'][0]:>18.12g}  {err:>11}{mark(c)}")
        print(f"{r['n']:>10,}  {'reference':<16} {'':>11} {'':>11}  {r['reference'][0]:>18.12g}  "
              f"(40-digit; store built in {r['build_s']:.1f} s, loaded in {r['load_s']:.1f} s)")


def print_horizons(rows: list[dict]) -> dict:
    print(f"\nlong horizons, n = {rows[0]['n']:,}: value of target 1 (WRONG: > {WRONG:g} relative from the "
          "40-digit reference; NaN)")
    print(f"{'T':>6}  {'reference':>14}  " + "  ".join(f"{c:>22}" for c in CONTENDERS))
    first = {c: None for c in CONTENDERS}
    for r in rows:
        cells = []
        for name in CONTENDERS:
            c = r["contenders"][name]
            if "skipped" in c:
                cells.append(f"{'—':>22}")
                continue
            cells.append(f"{c['values'][0]:>16.6g}{mark(c):>6}")
            if c["wrong"] and first[name] is None:
                first[name] = f"T = {r['T']}" + (" (NaN)" if c["nan"] else "")
        print(f"{r['T']:>6}  {r['reference'][0]:>14.6g}  " + "  ".join(cells))
    tested = {c: any("skipped" not in r["contenders"][c] for r in rows) for c in CONTENDERS}
    firsts = {c: (first[c] or (f"right up to T = {rows[-1]['T']}" if tested[c] else "not run")) for c in CONTENDERS}
    print("first wrong or NaN: " + "; ".join(f"{c}: {v}" for c, v in firsts.items()))
    nan_first = {}
    for name in CONTENDERS:
        for r in rows:
            c = r["contenders"][name]
            if "skipped" not in c and c["nan"]:
                nan_first[name] = r["T"]
                break
    return {"first_wrong": firsts, "first_nan": nan_first}


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--quick", action="store_true", help="sizes 10^4 and 10^5, 7 targets")
    p.add_argument("--sizes", type=lambda s: [int(x) for x in s.split(",")], default=None,
                   help="trial counts at T = 100 (default 10000,100000,1000000; --quick 10000,100000)")
    p.add_argument("--horizons", type=lambda s: [int(x) for x in s.split(",")], default=list(HORIZONS),
                   help="horizons of the long-horizon table at n = 1,000 (default 100,...,2000)")
    p.add_argument("--horizon-trials", type=int, default=1_000)
    p.add_argument("--reps", type=int, default=3, help="calls per target; its time is the fastest (default 3)")
    p.add_argument("--targets", type=int, default=None,
                   help="timed targets per contender (default 9; --quick 7); SCOPE-RL: the first 3")
    p.add_argument("--scope-python", default=os.environ.get("SCOPE_RL_PYTHON"),
                   help="a Python with scope-rl installed (default $SCOPE_RL_PYTHON, else this one)")
    p.add_argument("--no-edge", action="store_true", help="skip the 65,536 vs 65,537 timing")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--json", action="store_true", help="also print the results as JSON")
    args = p.parse_args(argv)
    sizes = args.sizes or list(QUICK_SIZES if args.quick else SIZES)
    items = targets(args.targets or (7 if args.quick else 9))
    scope_python, note = scope_available(args.scope_python)
    print(f"SCOPE-RL: {note}", flush=True)
    exact = float(exact_returns(finite_model(make_env(ENV)), TabularPolicy(TARGET))[0])
    t0 = time.perf_counter()
    with tempfile.TemporaryDirectory(prefix="isreplay-peers-") as d:
        tmp = Path(d)
        size_rows, jobs = [], []
        for n in sizes:
            size_rows.append(run_size(n, 100, items, scope_python, tmp, args.seed, jobs, args.reps))
            run_scope(scope_python, jobs, tmp)  # one data set of this size on disk at a time
            jobs = []
            print(f"  n = {n:,} done ({time.perf_counter() - t0:.0f} s)", file=sys.stderr, flush=True)
        horizon_rows = [run_size(args.horizon_trials, T, items[:1], scope_python, tmp, args.seed, jobs)
                        for T in args.horizons]
        run_scope(scope_python, jobs, tmp)
        edge = None if args.no_edge else chunk_edge(tmp, args.seed)
    print()
    print_sizes(size_rows, exact)
    long = print_horizons(horizon_rows) if horizon_rows else {}
    if edge is not None:
        print(f"\nisreplay per target at 65,536 trials {edge['65536'] * 1e3:.3f} ms, at 65,537 {edge['65537'] * 1e3:.3f} ms "
              f"({100 * edge['difference']:.1f} % apart)")
    checked = claims(size_rows, edge)
    print("\nclaims (issue 15):")
    for text, ok, fig in checked:
        print(f"  [{'ok' if ok else ('--' if ok is None else 'NOT MET')}] {text}: {fig}")
    print(f"\nwall {time.perf_counter() - t0:.0f} s; machine: {os.cpu_count()} cores, one BLAS thread per process")
    if args.json:
        print(json.dumps({"sizes": size_rows, "horizons": horizon_rows, "long_horizon": long, "edge": edge,
                          "claims": [{"claim": t, "met": ok, "figure": f} for t, ok, f in checked],
                          "scope_rl": note, "exact_value": exact}, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
