"""Benchmark: a 10⁶ × 100 left-right store from 100 loggers (issue 15): simulate's
throughput, and ``isreplay estimate``'s wall time and peak memory, loaded, streamed and on Dask.

1. Times one ``simulate_to_store`` call of ``--throughput-trials`` trials of one logger
   (default 200,000): trials per second, wall and per CPU second of this process (the
   rollout runs on one core).
2. Builds the store in a temporary folder (or ``--store DIR``, kept; an existing store
   of the right size there is reused): ``--n`` trials (default 10⁶) of T = 100 from 100
   tabular behaviour policies, n/100 trials each, through ``isreplay.api.simulate_to_store``
   (the vectorised rollout, large files), with its rate (100 calls, each with its
   set-up: world, store, policy file, fsyncs).
3. Runs ``isreplay estimate STORE --target T --json`` as a subprocess, each time cold
   (the store's ``.cache`` removed first), and prints its wall time, its peak resident
   memory (the process's VmHWM, read at its exit) and the peak summed over the process
   tree (the LocalCluster's workers are processes of their own; sampled every 50 ms):
   * local, loaded (``--memory-limit 64GiB``), then once more warm (the
     denominators cached in the store by the first run);
   * local, streamed (``--memory-limit`` a quarter of what loading needs, at most 512 MiB);
   * Dask (``--engine dask``: a LocalCluster of 2 workers).
   The engine options are read from ``isreplay estimate --help``; those missing are
   skipped with a message. Values are compared (relative 1e-9).

Claims checked (issue 15): simulate ≥ 20,000 trials/s; at 10⁶ × 100, estimate
completes loaded and streamed, streaming peaks under 4 GiB, and Dask gives the same
value. With ``--n 200000``: the loaded estimate peaks under 1 GiB.

    python benchmarks/scale.py [--quick] [--n 1000000] [--throughput-trials 200000] [--store DIR]
        [--skip-dask] [--json]

``--quick``: n = 20,000 (200 trials per logger) and a 50,000-trial throughput call.
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

import numpy as np

from isreplay import api
from isreplay.policies import TabularPolicy
from isreplay.store import Store

ENV = "isreplay/LeftRight-v0"
LOGGERS = 100
TARGET = [[0.45, 0.55], [0.6, 0.4]]
GiB = 1024**3


def loggers(k: int = LOGGERS, seed: int = 0) -> list[TabularPolicy]:
    """``k`` distinct tabular behaviour policies, P(left | observation) in [0.2, 0.8]."""
    p = np.random.default_rng(seed).uniform(0.2, 0.8, size=(k, 2))
    return [TabularPolicy(np.stack([q, 1 - q], axis=1)) for q in p]


def build(store: Path, n: int) -> dict:
    """The store of n trials from :data:`LOGGERS` policies (reused when it is there)."""
    if (store / "store.json").exists():
        have = Store.open(store).load_policies()
        count = api.store_summary(store)["n_trials"]
        if count == n and len(have) == LOGGERS:
            return {"reused": True, "n_trials": n}
        raise SystemExit(f"{store} holds {count} trials of {len(have)} policies, not {n} of {LOGGERS}: remove it")
    per = n // LOGGERS
    if per < 1:
        raise SystemExit(f"--n must be at least {LOGGERS}")
    t0, c0 = time.perf_counter(), time.process_time()
    method = None
    for k, policy in enumerate(loggers()):
        count = per + (1 if k < n - per * LOGGERS else 0)
        method = api.simulate_to_store(ENV, policy, count, store, seed=1_000_000 * k)["method"]
    wall, cpu = time.perf_counter() - t0, time.process_time() - c0
    files = len(list((store / "trials").glob("*.parquet")))
    return {"reused": False, "n_trials": n, "method": method, "wall_s": wall, "cpu_s": cpu,
            "trials_per_s": n / wall, "trials_per_cpu_s": n / cpu, "files": files,
            "bytes": sum(p.stat().st_size for p in (store / "trials").glob("*.parquet"))}


def throughput(path: Path, n: int) -> dict:
    """One ``simulate_to_store`` call of n trials of one logger (the rate without the
    per-call set-up that 100 small calls pay)."""
    t0, c0 = time.perf_counter(), time.process_time()
    method = api.simulate_to_store(ENV, loggers(1)[0], n, path, seed=7)["method"]
    wall, cpu = time.perf_counter() - t0, time.process_time() - c0
    shutil.rmtree(path, ignore_errors=True)
    return {"n_trials": n, "method": method, "wall_s": wall, "cpu_s": cpu, "trials_per_s": n / wall,
            "trials_per_cpu_s": n / cpu}


def _tree_rss(pid: int) -> int:
    import psutil

    try:
        root = psutil.Process(pid)
        procs = [root] + root.children(recursive=True)
    except psutil.Error:
        return 0
    total = 0
    for p in procs:
        try:
            total += p.memory_info().rss
        except psutil.Error:
            pass
    return total


#: Runs the CLI in a fresh interpreter and writes its VmHWM (peak resident kB) at exit:
#: wait4's ru_maxrss of a child would count the pages of this (large) process it was
#: forked from.
CLI_WITH_PEAK = r"""
import atexit, sys
path = sys.argv[1]
def peak():
    with open("/proc/self/status") as f:
        kb = next((line.split()[1] for line in f if line.startswith("VmHWM:")), "0")
    with open(path, "w") as out:
        out.write(kb)
atexit.register(peak)
sys.argv = ["isreplay"] + sys.argv[2:]
from isreplay.cli import main
main()
"""


def measure(args: list[str]) -> dict:
    """Run ``isreplay ARGS`` in a fresh process: wall time, exit status, output, its own
    peak resident memory (VmHWM) and the polled peak of its process tree."""
    peak_file = Path(tempfile.mkstemp(prefix="isreplay-scale-peak-")[1])
    cmd = [sys.executable, "-c", CLI_WITH_PEAK, str(peak_file)] + args
    out_f, err_f = tempfile.TemporaryFile("w+"), tempfile.TemporaryFile("w+")
    t0 = time.perf_counter()
    proc = subprocess.Popen(cmd, stdout=out_f, stderr=err_f, text=True)
    peak = [0]
    done = threading.Event()

    def poll() -> None:
        try:
            import psutil  # noqa: F401
        except ImportError:
            return
        while not done.is_set():
            peak[0] = max(peak[0], _tree_rss(proc.pid))
            done.wait(0.05)

    watcher = threading.Thread(target=poll, daemon=True)
    watcher.start()
    proc.wait()
    wall = time.perf_counter() - t0
    done.set()
    watcher.join()
    out_f.seek(0), err_f.seek(0)
    out, err = out_f.read(), err_f.read()
    out_f.close(), err_f.close()
    kb = peak_file.read_text().strip() or "0"
    peak_file.unlink()
    return {"wall_s": wall, "rc": proc.returncode, "stdout": out, "stderr": err,
            "max_rss_bytes": int(kb) * 1024, "tree_peak_bytes": peak[0] or None}


def estimate_options() -> str:
    return subprocess.run([sys.executable, "-m", "isreplay.cli", "estimate", "--help"], capture_output=True,
                          text=True).stdout


def run_estimate(store: Path, target: Path, extra: list[str], cold: bool = True) -> dict:
    if cold:
        shutil.rmtree(store / ".cache", ignore_errors=True)
    r = measure(["estimate", str(store), "--target", str(target), "--json"] + extra)
    if r["rc"] != 0:
        return {"error": (r["stderr"].strip().splitlines() or [f"exit {r['rc']}"])[-1], **_figures(r)}
    d = json.loads(r["stdout"])
    return {"value": d["sources"]["reward"]["value"], "engine": d.get("engine"), "mode": d.get("mode"),
            "estimated_bytes": (d.get("execution") or {}).get("estimated_bytes"), **_figures(r)}


def _figures(r: dict) -> dict:
    return {"wall_s": r["wall_s"], "max_rss_bytes": r["max_rss_bytes"], "tree_peak_bytes": r["tree_peak_bytes"]}


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--quick", action="store_true", help="n = 20,000")
    p.add_argument("--n", type=int, default=None, help="trials (default 1,000,000; --quick 20,000)")
    p.add_argument("--store", type=Path, default=None, help="build (or reuse) the store here and keep it")
    p.add_argument("--throughput-trials", type=int, default=None,
                   help="trials of the one-call simulate timing (default 200,000; --quick 50,000)")
    p.add_argument("--skip-dask", action="store_true")
    p.add_argument("--json", action="store_true", help="also print the results as JSON")
    args = p.parse_args(argv)
    n = args.n or (20_000 if args.quick else 1_000_000)
    tmp = None
    if args.store is None:
        tmp = tempfile.TemporaryDirectory(prefix="isreplay-scale-")
        store = Path(tmp.name) / "store"
    else:
        store = args.store
    target = Path(tempfile.mkdtemp(prefix="isreplay-scale-target-")) / "target.json"
    target.write_text(json.dumps({"class": "tabular", "probs": TARGET}))
    report: dict = {"n_trials": n, "steps_per_trial": 100, "loggers": LOGGERS, "machine": f"{os.cpu_count()} cores"}
    try:
        report["simulate"] = b = build(store, n)
        if not b["reused"]:
            print(f"simulate ({b['method']}): {n:,} trials x 100 steps from {LOGGERS} loggers in {b['wall_s']:.1f} s: "
                  f"{b['trials_per_s']:,.0f} trials/s ({b['trials_per_cpu_s']:,.0f} per CPU second), "
                  f"{b['files']} files, {b['bytes'] / 2**20:.0f} MiB", flush=True)
        else:
            print(f"simulate: reused the store at {store}", flush=True)
        scratch = Path(tempfile.mkdtemp(prefix="isreplay-scale-rate-"))
        report["simulate_one_call"] = t = throughput(scratch / "s", args.throughput_trials or (50_000 if args.quick else 200_000))
        shutil.rmtree(scratch, ignore_errors=True)
        print(f"simulate, one call ({t['method']}): {t['n_trials']:,} trials in {t['wall_s']:.1f} s: "
              f"{t['trials_per_s']:,.0f} trials/s wall, {t['trials_per_cpu_s']:,.0f} per CPU second", flush=True)
        help_text = estimate_options()
        runs: dict[str, dict] = {}
        has_limit, has_engine = "--memory-limit" in help_text, "--engine" in help_text
        if has_limit:
            runs["local, loaded (cold)"] = run_estimate(store, target, ["--memory-limit", "64GiB"])
            runs["local, loaded (cached)"] = run_estimate(store, target, ["--memory-limit", "64GiB"], cold=False)
            need = runs["local, loaded (cold)"].get("estimated_bytes") or 64 * 2**20
            limit = max(min(512 * 2**20, need // 4), 2**20)  # well under what loading needs
            runs["local, streamed (cold)"] = run_estimate(store, target, ["--memory-limit", f"{limit // 2**20}MiB"])
            runs["local, streamed (cold)"]["memory_limit_bytes"] = limit
        else:
            print("estimate has no --memory-limit yet: local default only, streaming skipped")
            runs["local (cold)"] = run_estimate(store, target, [])
        if not has_engine:
            print("estimate has no --engine yet: Dask skipped")
        elif args.skip_dask:
            print("Dask skipped (--skip-dask)")
        else:
            runs["dask, LocalCluster (cold)"] = run_estimate(store, target, ["--engine", "dask"])
        report["estimate"] = runs
        base = next((r["value"] for r in runs.values() if "value" in r), None)
        print(f"\nisreplay estimate on {n:,} x 100 ({LOGGERS} loggers):")
        print(f"{'run':<28} {'engine/mode':<16} {'wall s':>8} {'peak RSS':>10} {'tree peak':>10}  {'value':>20}  rel diff")
        for name, r in runs.items():
            tree = "" if not r.get("tree_peak_bytes") else f"{r['tree_peak_bytes'] / GiB:.2f} GiB"
            if "error" in r:
                print(f"{name:<28} {'':<16} {r['wall_s']:>8.1f} {r['max_rss_bytes'] / GiB:>6.2f} GiB {tree:>10}  error: {r['error']}")
                continue
            rel = abs(r["value"] - base) / abs(base)
            r["rel_diff"] = rel
            print(f"{name:<28} {str(r['engine']) + '/' + str(r['mode']):<16} {r['wall_s']:>8.1f} "
                  f"{r['max_rss_bytes'] / GiB:>6.2f} GiB {tree:>10}  {r['value']:>20.15g}  {rel:.1e}")
        checks = [("simulate >= 20,000 left-right trials per second on one core (per CPU second of the one call)",
                   t["trials_per_cpu_s"] >= 20_000,
                   f"{t['trials_per_cpu_s']:,.0f}/CPU-s, {t['trials_per_s']:,.0f}/s wall")]
        streamed = runs.get("local, streamed (cold)")
        if streamed and "value" in streamed:
            checks.append((f"streamed estimate peaks under 4 GiB at {n:,} x 100",
                           streamed["max_rss_bytes"] < 4 * GiB and streamed["mode"] == "streamed",
                           f"{streamed['max_rss_bytes'] / GiB:.2f} GiB, mode {streamed['mode']}, --memory-limit "
                           f"{streamed['memory_limit_bytes'] // 2**20} MiB"))
        loaded = runs.get("local, loaded (cold)")
        if n <= 200_000 and loaded and "value" in loaded:
            checks.append((f"loaded estimate peaks under 1 GiB at {n:,} x 100", loaded["max_rss_bytes"] < GiB,
                           f"{loaded['max_rss_bytes'] / GiB:.2f} GiB"))
        for name, r in runs.items():
            checks.append((f"{name} completes", "value" in r, "ok" if "value" in r else r.get("error", "?")))
            if "value" in r and name != next(iter(runs)):
                checks.append((f"{name} equals the first run (rel 1e-9)", r["rel_diff"] <= 1e-9, f"{r['rel_diff']:.1e}"))
        report["claims"] = [{"claim": c, "met": ok, "figure": f} for c, ok, f in checks]
        print("\nclaims (issue 15):")
        for c, ok, f in checks:
            print(f"  [{'ok' if ok else 'NOT MET'}] {c}: {f}")
        if args.json:
            print(json.dumps(report, indent=1))
    finally:
        shutil.rmtree(target.parent, ignore_errors=True)
        if tmp is not None:
            tmp.cleanup()
    return 0


if __name__ == "__main__":
    sys.exit(main())
