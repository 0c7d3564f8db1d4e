"""Benchmark: what the reliability checks of issue 12 cost ``isreplay estimate``.

Builds (once, cached under ``benchmarks/out/``) a left-right store of N trials x T
steps (default 200,000 x 100) from a few tabular behaviour policies, by vectorised
rollouts of the world's own model arrays written as a few large Parquet files through
the store's schema and atomic write; then extracts the baseline code
(``git archive REF isreplay``, default the commit before the work) and times, for the
baseline and the current tree side by side, alternating, several repetitions:

* cold, no cache: a fresh ``python -m isreplay.cli estimate`` with ``.cache/`` removed
  (it computes the mixture denominators and writes the cache);
* cold, warm cache: a fresh process that finds its own valid cache;
* warm: ``api.estimate_from_store`` repeated in one process (cache present);
* the cache key alone (``Store._fingerprint``) in the current tree, and the baseline's.

Each version works on its own hard-linked copy of the store, so each keeps its own
``.cache``. It prints medians and the ratio current / baseline per measurement.

    python benchmarks/reliability_overhead.py [--quick] [--trials N] [--steps T]
        [--reps K] [--baseline-ref REF] [--json]

``--quick`` is 20,000 trials and 3 repetitions.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import shutil
import statistics
import subprocess
import sys
import tempfile
import time
import uuid
from datetime import datetime, timezone
from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq

ROOT = Path(__file__).resolve().parents[1]
OUT = ROOT / "benchmarks" / "out"
TARGET = ROOT / "data" / "target.json"
#: P(left | obs) and P(right | obs) for obs 0 (left half) and 1 (right half).
BEHAVIOURS = (
    [[0.5, 0.5], [0.5, 0.5]],
    [[0.6, 0.4], [0.9, 0.1]],
    [[0.3, 0.7], [0.8, 0.2]],
    [[0.45, 0.55], [0.7, 0.3]],
)
#: trials per Parquet file of the built store.
FILE_TRIALS = 50_000
BUILD_VERSION = 1


# --------------------------------------------------------------------------- machine
def machine() -> str:
    model = "unknown CPU"
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.lower().startswith("model name"):
                model = line.split(":", 1)[1].strip()
                break
    except OSError:
        model = platform.processor() or model
    return f"{os.cpu_count()} CPUs (nproc {len(os.sched_getaffinity(0))}), {model}, Python {platform.python_version()}"


# --------------------------------------------------------------------------- the store
def rollout(probs: np.ndarray, n: int, steps: int, rng: np.random.Generator):
    """Vectorised left-right trials from the world's model: ``[n, T]`` obs, actions, rewards."""
    from isreplay.evaluate import draw_rows
    from isreplay.worlds.leftright import leftright_model

    model = leftright_model(horizon=steps)
    if not (np.all(model.transitions.max(-1) == 1) and np.all(model.observations.max(-1) == 1)):
        raise SystemExit("the left-right model is no longer deterministic; this builder assumes it is")
    nxt = model.transitions.argmax(-1)  # [S, A]
    obs_of = model.observations.argmax(-1)  # [S]
    cum = np.cumsum(probs, axis=1)
    s = np.full(n, int(model.initial.argmax()))
    obs = np.empty((n, steps), np.int64)
    act = np.empty((n, steps), np.int64)
    rew = np.empty((n, steps))
    for t in range(steps):
        x = obs_of[s]
        a = draw_rows(cum[x], rng.random(n))
        s2 = nxt[s, a]
        obs[:, t], act[:, t], rew[:, t] = x, a, model.rewards[s, a, s2, 0]
        s = s2
    return obs, act, rew


def trial_table(info, pid: str, obs, act, rew) -> pa.Table:
    from isreplay.store import trial_schema

    n, steps = act.shape
    offsets = pa.array(np.arange(0, (n + 1) * steps, steps, dtype=np.int32))
    def lists(values):
        return pa.ListArray.from_arrays(offsets, pa.array(values.ravel()))
    now = np.datetime64(datetime.now(timezone.utc).replace(tzinfo=None), "us")
    cols = {
        "trial_id": pa.array([uuid.uuid4().hex for _ in range(n)]),
        "policy_id": pa.array([pid] * n),
        "seed": pa.nulls(n, pa.int64()),
        "n_steps": pa.array(np.full(n, steps, np.int32)),
        "created_at": pa.array(np.full(n, now), pa.timestamp("us", tz="UTC")),
        "observations": lists(obs),
        "actions": lists(act),
        "rewards_reward": lists(rew),
        "return_reward": pa.array(rew.sum(axis=1)),
        "behavior_logp": pa.nulls(n, pa.list_(pa.float64())),
    }
    schema = trial_schema(info)
    return pa.Table.from_arrays([cols[f.name].cast(f.type) for f in schema], schema=schema)


def build_store(n_trials: int, steps: int, seed: int) -> Path:
    """The cached store for these parameters (built into a temporary directory, then renamed)."""
    from isreplay.api import store_info_for_env
    from isreplay.policies import TabularPolicy
    from isreplay.store import Store, _atomic_write
    from isreplay.worlds import make_env

    final = OUT / f"reliability-store-n{n_trials}-T{steps}-s{seed}-v{BUILD_VERSION}"
    if (final / "store.json").is_file():
        return final
    OUT.mkdir(parents=True, exist_ok=True)
    tmp = Path(tempfile.mkdtemp(prefix=".build-", dir=OUT))
    t0 = time.perf_counter()
    env = make_env("isreplay/LeftRight-v0", {"horizon": steps})
    info = store_info_for_env(env, "isreplay/LeftRight-v0", {"horizon": steps}, None)
    store = Store.create(tmp / "store", info)
    rng = np.random.default_rng(seed)
    per_policy = np.diff(np.linspace(0, n_trials, len(BEHAVIOURS) + 1).astype(int))
    for probs, count in zip(BEHAVIOURS, per_policy):
        pid = store.add_policy(TabularPolicy(np.array(probs)))
        for start in range(0, count, FILE_TRIALS):
            m = min(FILE_TRIALS, count - start)
            table = trial_table(info, pid, *rollout(np.array(probs), m, steps, rng))
            name = f"{datetime.now(timezone.utc).strftime('%Y%m%dT%H%M%S%fZ')}-{uuid.uuid4().hex[:12]}.parquet"  # as Store.append names them
            _atomic_write(store.trials_dir / name, lambda p, t=table: pq.write_table(t, p))
    problems = store.validate()
    if problems:
        raise SystemExit(f"the built store is invalid: {problems[0]}")
    os.replace(tmp / "store", final)
    shutil.rmtree(tmp, ignore_errors=True)
    print(f"built {final.name} in {time.perf_counter() - t0:.1f} s")
    return final


def linked_copy(src: Path, dst: Path) -> Path:
    """A copy of ``src`` whose Parquet files are hard links (no ``.cache``)."""
    shutil.rmtree(dst, ignore_errors=True)
    shutil.copytree(src, dst, copy_function=os.link, ignore=shutil.ignore_patterns(".cache"))
    return dst


# --------------------------------------------------------------------------- timing
WARM_DRIVER = r"""
import json, statistics, sys, time, isreplay
from isreplay import api
from isreplay.store import Store
store, target, reps, expect = sys.argv[1], sys.argv[2], int(sys.argv[3]), sys.argv[4]
assert isreplay.__file__.startswith(expect), (isreplay.__file__, expect)
api.estimate_from_store(store, target)  # writes the cache if it is missing
times = []
for _ in range(reps):
    t0 = time.perf_counter(); est = api.estimate_from_store(store, target); times.append(time.perf_counter() - t0)
s = Store.open(store)
keys = []
for _ in range(max(3, reps)):
    t0 = time.perf_counter(); s._fingerprint(); keys.append(time.perf_counter() - t0)
print(json.dumps({"warm": statistics.median(times), "key": statistics.median(keys),
                  "value": est.value()}))
"""


def run_cli(env: dict, store: Path, cwd: Path) -> float:
    cmd = [sys.executable, "-m", "isreplay.cli", "estimate", str(store), "--target", str(TARGET), "--json"]
    t0 = time.perf_counter()
    r = subprocess.run(cmd, env=env, cwd=cwd, capture_output=True, text=True)
    dt = time.perf_counter() - t0
    if r.returncode != 0:
        raise SystemExit(f"estimate failed ({env.get('PYTHONPATH')}): {r.stderr.strip()[-500:]}")
    return dt


def main(argv: list[str] | None = None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true", help="20,000 trials, 3 repetitions")
    ap.add_argument("--trials", type=int, default=None)
    ap.add_argument("--steps", type=int, default=100)
    ap.add_argument("--reps", type=int, default=None)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--baseline-ref", default="4e697d3")
    ap.add_argument("--json", action="store_true", help="also write benchmarks/out/reliability_overhead.json")
    args = ap.parse_args(argv)
    n = args.trials or (20_000 if args.quick else 200_000)
    reps = args.reps or (3 if args.quick else 7)

    print(f"machine: {machine()}")
    head = subprocess.run(["git", "rev-parse", "--short", "HEAD"], cwd=ROOT, capture_output=True, text=True).stdout.strip()
    dirty = subprocess.run(["git", "status", "--porcelain", "isreplay"], cwd=ROOT, capture_output=True, text=True).stdout.strip()
    print(f"current: working tree at {head}{' (modified)' if dirty else ''}; baseline: {args.baseline_ref}")
    src = build_store(n, args.steps, args.seed)
    size = sum(p.stat().st_size for p in src.rglob("*.parquet"))
    print(f"store: {n:,} trials x {args.steps} steps, {len(BEHAVIOURS)} behaviour policies, "
          f"{len(list((src / 'trials').glob('*.parquet')))} trial files, {size / 1e6:.1f} MB")

    work = Path(tempfile.mkdtemp(prefix="reliability-", dir=OUT))
    try:
        base_code = work / "baseline"
        base_code.mkdir()
        archive = subprocess.run(["git", "archive", args.baseline_ref, "isreplay"], cwd=ROOT, capture_output=True, check=True).stdout
        subprocess.run(["tar", "-x", "-C", str(base_code)], input=archive, check=True)
        versions = {
            "baseline": (str(base_code), linked_copy(src, work / "store-baseline")),
            "current": (str(ROOT), linked_copy(src, work / "store-current")),
        }
        envs = {name: {**os.environ, "PYTHONPATH": code} for name, (code, _) in versions.items()}
        cold: dict[str, list[float]] = {v: [] for v in versions}
        cached: dict[str, list[float]] = {v: [] for v in versions}
        for rep in range(reps):
            order = list(versions) if rep % 2 == 0 else list(reversed(versions))
            for v in order:  # cold, no cache
                shutil.rmtree(versions[v][1] / ".cache", ignore_errors=True)
                cold[v].append(run_cli(envs[v], versions[v][1], work))
            for v in order:  # cold, the cache the run above wrote
                cached[v].append(run_cli(envs[v], versions[v][1], work))
        warm: dict[str, dict] = {}
        for v in versions:
            r = subprocess.run([sys.executable, "-c", WARM_DRIVER, str(versions[v][1]), str(TARGET), str(reps), versions[v][0]],
                               env=envs[v], cwd=work, capture_output=True, text=True)
            if r.returncode != 0:
                raise SystemExit(f"warm driver failed for {v}: {r.stderr.strip()[-800:]}")
            warm[v] = json.loads(r.stdout.strip().splitlines()[-1])
    finally:
        shutil.rmtree(work, ignore_errors=True)

    rows = [
        ("cold, no cache (s)", {v: statistics.median(cold[v]) for v in cold}),
        ("cold, warm cache (s)", {v: statistics.median(cached[v]) for v in cached}),
        ("warm, in-process (s)", {v: warm[v]["warm"] for v in warm}),
        ("cache key alone (s)", {v: warm[v]["key"] for v in warm}),
    ]
    print(f"\nmedians of {reps} alternating repetitions")
    print(f"{'':24s} {'baseline':>10s} {'current':>10s} {'ratio':>7s}")
    for label, t in rows:
        print(f"{label:24s} {t['baseline']:10.4f} {t['current']:10.4f} {t['current'] / t['baseline']:7.3f}")
    print(f"cache key / warm estimate (current): {warm['current']['key'] / warm['current']['warm']:.1%}")
    print(f"estimate: baseline {warm['baseline']['value']}, current {warm['current']['value']}")
    if args.json:
        OUT.mkdir(parents=True, exist_ok=True)
        out = {"machine": machine(), "trials": n, "steps": args.steps, "reps": reps, "baseline_ref": args.baseline_ref,
               "results": {label: t for label, t in rows}, "raw": {"cold": cold, "cached": cached, "warm": warm}}
        (OUT / "reliability_overhead.json").write_text(json.dumps(out, indent=2) + "\n")


if __name__ == "__main__":
    main()
