"""Thesis figs 5.1 and 5.2: exact expected profit of the imbalance-threshold policies.

For noise 0, 0.1, …, 1.5 in the basic market world (``isreplay/Market-v0``,
shared/worlds.md), the exact expected profit of a day (T = 100) of the threshold
policies k = 1, 2, 3 (raise the quote when the imbalance is ≥ k, lower it when ≤ −k)
and of the hold policy (never move the quote), with the hold policy's ±1 standard
deviation of daily profit (fig 5.2's band), all by the Markov chain over
(quote − true price, imbalance) of ``isreplay.worlds.market_exact`` (truncation error
bound printed: below 1e-6 for every number). Also printed: the stationary per-step
profit of threshold 1 against the closed form −2(a+u)(a+u+1)/(2a+2u+1)² of
shared/worlds.md, and which threshold is best at each noise (they cross: k = 1 at low
noise, larger k at high noise). Saved: ``fig5_1_thresholds.png`` (fig 5.1 left, fig 5.2
right) and ``.json`` under ``--out``.

    python benchmarks/fig5_1_thresholds.py            # 16 noise levels (about a minute)
    python benchmarks/fig5_1_thresholds.py --quick    # noise 0, 0.5, 1.0, 1.5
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

NOISES = tuple(round(0.1 * i, 1) for i in range(16))
QUICK_NOISES = (0.0, 0.5, 1.0, 1.5)


def threshold_table(noises) -> dict:
    """Per noise: exact profit (and sd) of thresholds 1, 2, 3 and hold; the truncation bound."""
    from isreplay.worlds.market import hold_policy, threshold_policy
    from isreplay.worlds.market_exact import market_exact, stationary_profit_per_step, threshold_one_closed_form

    policies = {"k=1": threshold_policy(1), "k=2": threshold_policy(2), "k=3": threshold_policy(3),
                "hold": hold_policy()}
    rows = {}
    for noise in noises:
        row = {}
        for name, p in policies.items():
            ex = market_exact(p, noise)
            row[name] = {"profit": ex.profit, "std": ex.std, "error_bound": ex.error_bound}
        row["best"] = max(("k=1", "k=2", "k=3"), key=lambda k: row[k]["profit"])
        row["k1_stationary"] = stationary_profit_per_step(policies["k=1"], noise)
        row["k1_closed_form"] = threshold_one_closed_form(noise)
        rows[noise] = row
    return rows


def plot(rows: dict, path: Path) -> Path:
    import matplotlib

    matplotlib.use("Agg")
    from matplotlib.figure import Figure

    x = np.array(sorted(rows))
    fig = Figure(figsize=(10.4, 4.0))
    a1, a2 = fig.subplots(1, 2)
    for name, style in (("k=1", "-"), ("k=2", "--"), ("k=3", ":")):
        y = [rows[n][name]["profit"] for n in x]
        a1.plot(x, y, style, color="k", label=f"threshold {name[-1]}")
        a2.plot(x, y, style, color="k", lw=0.8)
    hold = np.array([rows[n]["hold"]["profit"] for n in x])
    sd = np.array([rows[n]["hold"]["std"] for n in x])
    a2.plot(x, hold, "--", color="C3", label="hold")
    a2.plot(x, hold + sd, ":", color="C3", label="hold ± 1 sd")
    a2.plot(x, hold - sd, ":", color="C3")
    a1.set_title("fig 5.1: exact expected profit, threshold policies", fontsize=9)
    a2.set_title("fig 5.2: with the hold policy and its ±1 sd band", fontsize=9)
    for a in (a1, a2):
        a.set_xlabel("noise")
        a.set_ylabel("expected profit per day")
        a.grid(alpha=0.3)
        a.legend(fontsize=7)
    C.save_figure(fig, path)
    return path


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--quick", action="store_true", help="noise 0, 0.5, 1.0, 1.5 only")
    p.add_argument("--out", type=Path, default=H.DEFAULT_OUT)
    p.add_argument("--json", action="store_true", help="print the figures as JSON")
    args = p.parse_args(argv)
    t0 = time.perf_counter()
    rows = threshold_table(QUICK_NOISES if args.quick else NOISES)
    seconds = time.perf_counter() - t0
    worst_bound = max(r[k]["error_bound"] for r in rows.values() for k in ("k=1", "k=2", "k=3", "hold"))
    worst_cf = max(abs(r["k1_stationary"] - r["k1_closed_form"]) for r in rows.values())
    record = {"rows": rows, "seconds": seconds, "worst_truncation_bound": worst_bound,
              "worst_stationary_vs_closed_form": worst_cf}
    png = plot(rows, args.out / "fig5_1_thresholds.png")
    H.write_json(record, args.out / "fig5_1_thresholds.json")
    if args.json:
        import json

        print(json.dumps(H.to_jsonable(record), indent=1))
    else:
        H.print_table(
            ["noise", "k=1", "k=2", "k=3", "best", "hold", "hold sd", "k=1 per step (chain / closed form)"],
            [[f"{n:.1f}", f"{r['k=1']['profit']:.2f}", f"{r['k=2']['profit']:.2f}", f"{r['k=3']['profit']:.2f}",
              r["best"], f"{r['hold']['profit']:.2f}", f"{r['hold']['std']:.2f}",
              f"{r['k1_stationary']:.6f} / {r['k1_closed_form']:.6f}"] for n, r in rows.items()],
            title="figs 5.1/5.2: exact expected profit per day (T = 100)")
        crossings = [f"{n:.1f}: {r['best']}" for n, r in rows.items()]
        print("best threshold by noise:", ", ".join(crossings))
        print(f"largest truncation error bound {worst_bound:.3g}; largest |stationary - closed form| {worst_cf:.3g}")
        print(f"saved {png}")
    print(f"run time {seconds:.1f} s")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
