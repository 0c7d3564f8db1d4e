"""Issue 16, fig 5.5: which start leads exact ascent of the table policy to the best threshold?

The must-show asks the table on the clipped imbalance, learned at noise 0.2 and 1.0, to
earn within 2 of the best threshold policy. This script asks the question without any
estimation noise: from each start, projected gradient ascent on the *exact* expected
profit (``isreplay.worlds.market_exact``; gradient by forward differences of the chain,
Adam on the logits of each row, every probability kept ≥ the search's floor 1e-3 by
p = (1 − 3·floor)·softmax + floor) until the profit gains less than 1e-3 over 5 steps, or for 150 steps.

Starts: tables that hold with probability h and move either way with (1 − h)/2, for
h = 1/3 (the CLI's uniform start), 0.5, 0.7, 0.9, and ``hold`` (h = 0.995: each move at
0.0035, next to the start of ``fig5_5_learned.py``, which moves only at the floor 0.001,
where the floored softmax has no gradient).

Printed: per noise and start, the start's exact profit and standard deviation of a day,
where ascent ends (exact profit and the table's most likely action per imbalance,
L / H / R for lower / hold / raise, imbalance −3 … 3), the threshold it equals if any,
and the gap to the best threshold. Saved: ``fig5_5_basins.json`` under ``--out``.
The default ten runs took 26 minutes on one core (1–3 minutes a run).

    python benchmarks/fig5_5_basins.py                    # noise 0.2 and 1.0, five starts
    python benchmarks/fig5_5_basins.py --noises 0.2 --starts 0.333 hold --workers 1
    python benchmarks/fig5_5_basins.py --quick            # noise 0.2, the uniform start, 5 steps
    python benchmarks/fig5_5_basins.py --gradient-check 2000   # the estimate's gradient at the uniform table
    python benchmarks/fig5_5_basins.py --geometry              # the trust region's step rule, exactly

``--geometry``: from the uniform table, exact ascent with the step rule of ``learn
--trust-radius`` (:func:`isreplay.search.trust_region_ascent`), normalised steps of 0.1
in the rows' logits for ``--max-steps`` steps (default 100 here), two ways: ``whole``,
one normalised step for the whole table (what the trust region does), and ``row``, each
row's logits along their own normalised gradient. Printed: where each ends, as above.
The whole-table step lets the rows where moving the quote clearly pays set the pace,
and at noise 1.0 the rows at imbalance ±1 keep their early sign (move) and end at
−42.97; row by row they turn back to holding (−29.95, k = 2). In ``learn`` the row-by-row
step is ``--trust-geometry row``; it did not hold both noises (README, "Fig 5.5: learning
the market table"): rarely visited rows step on noise.
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
import _harness as H  # noqa: E402
import fig5_common as C  # noqa: E402

FLOOR = 1e-3
STARTS = ("0.333", "0.5", "0.7", "0.9", "hold")
LR = 0.3
MAX_STEPS = 150
TOL = 1e-3
FD_STEP = 1e-4
CHAIN_TOL = 1e-4
#: ``hold``: each move at (1 − 3·floor)·(1 − h)/2 + floor = 0.0035, next to fig5_5_learned.py's hold start.
HOLD_H = 0.995


def _probs(logits: np.ndarray) -> np.ndarray:
    return C.floored_softmax(logits, FLOOR)


def _start_logits(start: str) -> np.ndarray:
    # the hold start itself sits on the floor, where the softmax has no gradient: start next to it
    h = HOLD_H if start == "hold" else float(start)
    return np.tile(np.log([(1 - h) / 2, h, (1 - h) / 2]), (7, 1))


def exact_gradient(f, x: np.ndarray, f0: float) -> np.ndarray:
    """Forward differences (step :data:`FD_STEP`) of ``f`` at the logits ``x``, ``f0 = f(x)``."""
    g = np.zeros_like(x)
    for i in range(x.shape[0]):
        for j in range(x.shape[1]):
            y = x.copy()
            y[i, j] += FD_STEP
            g[i, j] = (f(y) - f0) / FD_STEP
    return g


def gradient_check(noise: float, n_trials: int, seed: int = 0) -> dict:
    """At the uniform table: the gradient in the rows' logits of the normalised estimate
    (eq. 2.2) from ``n_trials`` of its own trials, against the exact one; their cosine."""
    import warnings

    from isreplay.data import TrialBatch
    from isreplay.estimators import ReplayData
    from isreplay.policies import TabularPolicy
    from isreplay.search import EstimateObjective, NaturalCoordinates
    from isreplay.simulate import run_trials
    from isreplay.worlds import make_env
    from isreplay.worlds.market_exact import market_exact

    t0 = time.time()
    env = make_env(C.MARKET, {"noise": noise})
    x = _start_logits("0.333")
    table = TabularPolicy(_probs(x))
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        trials = run_trials(env, table, n_trials, seed=seed)
    data = ReplayData(TrialBatch.from_trials(trials, 3, 7, ("profit",)), [table], np.zeros(n_trials, int))
    value, g_theta = EstimateObjective(data, table, 0, True)(table.params)
    nat = NaturalCoordinates(table.constraints(FLOOR))
    g_est = nat.grad(nat.to_z(table.params), g_theta).reshape(7, 3)

    def f(logits):
        return market_exact(TabularPolicy(_probs(logits)), noise, tol=CHAIN_TOL).profit

    f0 = f(x)
    g_ex = exact_gradient(f, x, f0)
    # a softmax row's logits move only up to a constant: compare with each row centred
    g_est, g_ex = g_est - g_est.mean(axis=1, keepdims=True), g_ex - g_ex.mean(axis=1, keepdims=True)
    cos = float((g_est * g_ex).sum() / (np.linalg.norm(g_est) * np.linalg.norm(g_ex)))
    return {"noise": noise, "trials": n_trials, "estimate": float(value), "exact": float(f0), "cosine": cos,
            "estimate_gradient": g_est.tolist(), "exact_gradient": g_ex.tolist(),
            "exact_prefers": C.table_label(g_ex), "estimate_prefers": C.table_label(g_est),
            "seconds": time.time() - t0}


def ascend(noise: float, start: str, max_steps: int = MAX_STEPS) -> dict:
    from isreplay.policies import TabularPolicy
    from isreplay.worlds.market_exact import market_exact

    def f(logits):
        return market_exact(TabularPolicy(_probs(logits)), noise, tol=CHAIN_TOL).profit

    t0 = time.time()
    x = _start_logits(start)
    first = market_exact(TabularPolicy(_probs(x)), noise)
    m, v = np.zeros_like(x), np.zeros_like(x)
    values = []
    for it in range(max_steps):
        f0 = f(x)
        values.append(f0)
        if len(values) > 5 and values[-1] - values[-6] < TOL:
            break
        g = exact_gradient(f, x, f0)
        m, v = 0.9 * m + 0.1 * g, 0.999 * v + 0.001 * g * g
        x = x + LR * (m / (1 - 0.9 ** (it + 1))) / (np.sqrt(v / (1 - 0.999 ** (it + 1))) + 1e-8)
    p = _probs(x)
    end = market_exact(TabularPolicy(p), noise)
    return {"noise": noise, "start": start, "start_profit": first.profit, "start_std": first.std,
            "end_profit": end.profit, "end_table": C.table_label(p), "equals": _equals(p), "steps": len(values),
            "max_prob_min": float(p.max(axis=1).min()), "seconds": time.time() - t0}


def geometry_ascent(noise: float, mode: str, steps: int = 100, step: float = 0.1) -> dict:
    """Exact ascent from the uniform table with normalised steps of ``step`` in the rows'
    logits: ``row`` each row along its own normalised gradient, ``whole`` the table's."""
    from isreplay.policies import TabularPolicy
    from isreplay.worlds.market_exact import market_exact

    def f(logits):
        return market_exact(TabularPolicy(_probs(logits)), noise, tol=CHAIN_TOL).profit

    t0 = time.time()
    x = _start_logits("0.333")
    first = market_exact(TabularPolicy(_probs(x)), noise)
    for _ in range(steps):
        g = exact_gradient(f, x, f(x))
        norm = np.linalg.norm(g, axis=1, keepdims=True) if mode == "row" else np.linalg.norm(g)
        x = x + step * g / np.maximum(norm, 1e-300)
    p = _probs(x)
    end = market_exact(TabularPolicy(p), noise)
    return {"noise": noise, "start": f"uniform, {mode}", "start_profit": first.profit, "start_std": first.std,
            "end_profit": end.profit, "end_table": C.table_label(p), "equals": _equals(p), "steps": steps,
            "hold_at_pm1": [float(p[2, 1]), float(p[4, 1])], "logits": x.tolist(), "seconds": time.time() - t0}


def _equals(p: np.ndarray) -> str | None:
    from isreplay.worlds.market import threshold_policy

    label = C.table_label(p)
    return next((f"k={k}" for k in (1, 2, 3) if C.table_label(threshold_policy(k).params) == label), None)


def _job(args):
    return ascend(*args)


def _geometry_job(args):
    return geometry_ascent(*args)


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--out", default=str(Path(__file__).resolve().parent / "out"))
    p.add_argument("--noises", type=float, nargs="+", default=[0.2, 1.0])
    p.add_argument("--starts", nargs="+", default=None,
                   help=f"hold probabilities h in (0, 1), or 'hold' (default: {' '.join(STARTS)})")
    p.add_argument("--max-steps", type=int, default=None,
                   help=f"ascent steps at most (default {MAX_STEPS}; 100 with --geometry)")
    p.add_argument("--gradient-check", type=int, default=None, metavar="N",
                   help="instead of the ascents: at the uniform table, the eq. 2.2 gradient from N of its trials "
                        "against the exact gradient, per noise")
    p.add_argument("--geometry", action="store_true",
                   help="instead: exact ascent from the uniform table with the trust region's step rule, "
                        "row by row and for the whole table (--max-steps, default 100)")
    p.add_argument("--quick", action="store_true", help="noise 0.2, the uniform start, 5 steps (with --geometry: both step rules)")
    p.add_argument("--workers", type=int, default=C.MAX_WORKERS)
    a = p.parse_args(argv)
    if a.geometry and (a.gradient_check is not None or a.starts is not None):
        p.error("--geometry starts from the uniform table and runs no gradient check: "
                "drop --starts / --gradient-check")
    if a.gradient_check is not None:
        if a.gradient_check < 2 or any(not n >= 0 for n in a.noises):
            p.error("--gradient-check needs at least 2 trials and --noises at least 0")
        t0 = time.time()
        checks = [gradient_check(n, a.gradient_check) for n in a.noises]
        H.print_table(["noise", "trials", "estimate", "exact", "cosine", "estimate prefers", "exact prefers", "s"],
                      [[f"{r['noise']:g}", str(r["trials"]), f"{r['estimate']:.2f}", f"{r['exact']:.2f}",
                        f"{r['cosine']:.3f}", r["estimate_prefers"], r["exact_prefers"], f"{r['seconds']:.0f}"]
                       for r in checks],
                      title="Market-v0, uniform table: eq. 2.2 gradient (its own trials) vs exact, in the rows' logits")
        path = H.write_json({"gradient_checks": checks}, Path(a.out) / "fig5_5_gradient_check.json")
        print(f"wrote {path}; {time.time() - t0:.0f} s")
        return 0
    if a.max_steps is None:
        a.max_steps = 100 if a.geometry else MAX_STEPS
    a.starts = ["row", "whole"] if a.geometry else (a.starts or list(STARTS))
    for s in ([] if a.geometry else a.starts):
        try:
            ok = s == "hold" or 0 < float(s) < 1
        except ValueError:
            ok = False
        if not ok:
            p.error(f"--starts: {s!r} is neither 'hold' nor a probability in (0, 1)")
    if any(not n >= 0 for n in a.noises) or a.max_steps < 1:
        p.error("--noises must be at least 0 and --max-steps at least 1")
    if a.quick:
        a.noises, a.max_steps = [0.2], 5
        if not a.geometry:
            a.starts = ["0.333"]
    t0 = time.time()
    jobs = [(n, s, a.max_steps) for n in a.noises for s in a.starts]
    runs = C.run_all(jobs, a.workers, fn=_geometry_job if a.geometry else _job)
    C.add_gaps(runs, "end_profit")
    rows = []
    for r in runs:
        k, b = r["best_threshold"], r["best_profit"]
        rows.append([f"{r['noise']:g}", r["start"], f"{r['start_profit']:.1f} (sd {r['start_std']:.0f})",
                     f"{r['end_profit']:.2f}", r["end_table"], r["equals"] or "-", f"{k} {b:.2f}",
                     f"{r['gap']:.2f}", str(r["steps"])])
    H.print_table(["noise", "start h", "start profit", "ascent ends", "table (imbalance -3..3)", "equals",
                   "best threshold", "gap", "steps"], rows,
                  title=("Market-v0 table: exact ascent from the uniform table, normalised steps of 0.1 by row / whole "
                         "(floor 1e-3)" if a.geometry else
                         "Market-v0 table: projected exact gradient ascent from each start (floor 1e-3)"))
    name = "fig5_5_geometry.json" if a.geometry else "fig5_5_basins.json"
    path = H.write_json({"runs": runs, "floor": FLOOR, "lr": LR, "tol": TOL}, Path(a.out) / name)
    print(f"wrote {path}; {time.time() - t0:.0f} s")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
