"""Run every benchmark of benchmarks/ one after the other, each in its own process.

``--quick`` runs each script's own quick tier (its ``--quick`` flag; every script has
one), narrowed by :data:`QUICK_EXTRA` for two whose quick tier alone takes minutes
(gym_worlds: seed 0, 100 episodes; fig4_5_robot: seed 0, 50 trials, 1,000 Monte Carlo
trials) and replaced by :data:`QUICK_INSTEAD` for the chapter-5 market scripts, whose
``--quick`` fixes trial counts that take 5 minutes or more each (40 trials a run; fig
5.6 the table class only);
without it each runs its full tier (hours in all). Scripts that take ``--out``
write their figures and JSON to ``--out``/<script> (default a temporary folder), so a
quick run never replaces the figures in benchmarks/out/ that benchmarks/README.md
quotes. Each script's output goes to <out>/<script>.log; the table at the end gives
its exit status and wall time, and the total. ``--scope-python PATH`` is passed on to
peers.py (the interpreter with SCOPE-RL).

    python benchmarks/run_all.py --quick [--only peers,scale] [--out DIR] [--scope-python PATH]

Exit status 0 when every script exited 0 (and, with ``--quick``, the whole run took
under :data:`QUICK_BUDGET_S`), else 1.
"""

from __future__ import annotations

import argparse
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

HERE = Path(__file__).resolve().parent
#: The quick tier of all benchmarks must finish within this (issue 15: 10 minutes).
QUICK_BUDGET_S = 600
#: Run first: the scripts whose figures the issue asks for.
FIRST = ("peers", "scale")
#: With ``--quick``, these scripts' own quick tier is narrowed further (their ``--quick``
#: alone takes minutes: one seed, the smallest budget), so that all fit the budget.
QUICK_EXTRA = {
    "gym_worlds": ["--seeds", "0", "--budgets", "100"],
    "fig4_5_robot": ["--seeds", "0", "--trials", "50", "--eval-trials", "1000"],
}
#: With ``--quick``, these scripts run with these options instead of their ``--quick``
#: (which sets its trial counts over any given, and takes 5 minutes or more each).
QUICK_INSTEAD = {
    "fig5_3_curves": ["--trials", "40", "--trials-memory", "10", "--trials-sarsa", "100", "--every", "10"],
    "fig5_5_learned": ["--noises", "0.2", "--trials", "40", "--trials-memory", "10"],
    "fig5_6_transfer": ["--classes", "table", "--trials", "40"],
    "fig5_8_spread": ["--constraints", "0", "--trials", "40", "--eval-trials", "1000"],
}


def scripts() -> list[Path]:
    """Every benchmark script (a file with a ``__main__`` block; not the shared helpers,
    not this runner), peers and scale first."""
    found = sorted(p for p in HERE.glob("*.py") if not p.name.startswith("_") and p.name != Path(__file__).name
                   and 'if __name__ == "__main__"' in p.read_text(encoding="utf-8"))
    return sorted(found, key=lambda p: (p.stem not in FIRST, FIRST.index(p.stem) if p.stem in FIRST else 0, p.stem))


def command(script: Path, quick: bool, out: Path, scope_python: str | None) -> list[str] | None:
    """The command line of one script's run (None: it has no ``--quick``)."""
    help_text = subprocess.run([sys.executable, str(script), "--help"], capture_output=True, text=True).stdout
    cmd = [sys.executable, str(script)]
    if quick:
        if "--quick" not in help_text:
            return None
        cmd += QUICK_INSTEAD.get(script.stem) or ["--quick"] + QUICK_EXTRA.get(script.stem, [])
    if "--out" in help_text:
        cmd += ["--out", str(out / script.stem)]
    if script.stem == "peers" and scope_python:
        cmd += ["--scope-python", scope_python]
    return cmd


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--quick", action="store_true", help="each script's quick tier (under 10 minutes in all)")
    p.add_argument("--only", type=lambda s: [x.strip() for x in s.split(",") if x.strip()], default=None,
                   help="comma-separated script names (without .py)")
    p.add_argument("--out", type=Path, default=None, help="folder for logs and figures (default: a temporary one)")
    p.add_argument("--scope-python", default=os.environ.get("SCOPE_RL_PYTHON"),
                   help="the interpreter with scope-rl, for peers.py (default $SCOPE_RL_PYTHON)")
    args = p.parse_args(argv)
    out = args.out or Path(tempfile.mkdtemp(prefix="isreplay-benchmarks-"))
    out.mkdir(parents=True, exist_ok=True)
    todo = [s for s in scripts() if args.only is None or s.stem in args.only]
    if args.only:
        missing = set(args.only) - {s.stem for s in todo}
        if missing:
            p.error(f"no benchmark named {', '.join(sorted(missing))}")
    rows, t0 = [], time.perf_counter()
    for script in todo:
        cmd = command(script, args.quick, out, args.scope_python)
        log = out / f"{script.stem}.log"
        if cmd is None:
            rows.append((script.stem, "no --quick", 0.0))
            print(f"{script.name:<28} has no --quick flag: not run", flush=True)
            continue
        print(f"{script.name:<28} ", end="", flush=True)
        t = time.perf_counter()
        with open(log, "w") as f:
            f.write("$ " + " ".join(cmd) + "\n")
            f.flush()
            rc = subprocess.run(cmd, stdout=f, stderr=subprocess.STDOUT, cwd=HERE.parent).returncode
        wall = time.perf_counter() - t
        rows.append((script.stem, rc, wall))
        print(f"exit {rc:<3} {wall:7.1f} s   {log}", flush=True)
    total = time.perf_counter() - t0
    print(f"\n{'benchmark':<28} {'exit':>4} {'wall s':>8}")
    for name, rc, wall in rows:
        print(f"{name:<28} {rc!s:>4} {wall:>8.1f}")
    print(f"{'total':<28} {'':>4} {total:>8.1f}" + (f"   (budget {QUICK_BUDGET_S} s)" if args.quick else ""))
    failed = [name for name, rc, _ in rows if rc != 0]
    if failed:
        print(f"failed: {', '.join(failed)} (see their logs in {out})")
    over = args.quick and total > QUICK_BUDGET_S
    if over:
        print(f"the quick tier took {total:.0f} s, over its budget of {QUICK_BUDGET_S} s")
    return 1 if failed or over else 0


if __name__ == "__main__":
    sys.exit(main())
