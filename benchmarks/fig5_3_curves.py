"""Thesis fig 5.3: learning curves of the four importance-sampling classes against SARSA (noise 0.2).

One run per class at noise 0.2 of the basic market world:

* the four classes of §5.2.3 through ``isreplay learn`` (θ = 0.03, the §5.2.3 stopping
  rule; see ``fig5_common.py``), rewarded only at the close;
* SARSA on the imbalance table (``isreplay.baselines.sarsa``, what ``isreplay learn
  --learner sarsa`` runs) with the per-step reward the thesis says it needed: the change
  in the true net worth, which uses the hidden true price; ε = 0.1, α_k = 0.05 /
  (1 + 0.002 k) (annealed).

For every ``--every``-th trial the exact expected profit of the policy that ran it (for
SARSA its ε-greedy behaviour table, and the greedy table of its Q) is computed by the
market chain, and the returns are smoothed over 50 trials; fig 5.4 (one day of the
table policies that ran trials 1, 500, 750 and the last, true price against quote) is
drawn from the table run. Printed: the exact profit at
trials 100, 250, 500, 1000, … per method, and how far SARSA's greedy table falls after
it first came within 2 of the best threshold (the thesis: SARSA "can become unstable
later"). Saved: ``fig5_3_curves.png``, ``fig5_4_trace.png`` and ``fig5_3_curves.json`` under
``--out``.

    python benchmarks/fig5_3_curves.py
    python benchmarks/fig5_3_curves.py --quick
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
import _harness as H  # noqa: E402
import fig5_common as C  # noqa: E402

NOISE = 0.2


def sarsa_job(job: C.Job) -> dict:
    """SARSA for ``job.trials`` episodes; the exact profit of its behaviour every ``curve_every``."""
    from isreplay.baselines import greedy_policy, sarsa
    from isreplay.worlds import make_env

    t0 = time.perf_counter()
    env = make_env(C.MARKET, {"noise": job.noise})
    curve, greedy = {}, {}
    every = max(job.curve_every, 1)

    def on_episode(k, policy, trial) -> None:
        if (k + 1) % every == 0 or k == 0:
            curve[k + 1] = C.judge(policy, job.noise, "imbalance")[0]

    returns = []
    res = sarsa(env, 0, seed=job.seed)
    q = res.q
    for start in range(0, job.trials, every):  # in blocks, to judge the greedy table between them
        n = min(every, job.trials - start)
        res = sarsa(env, n, alpha=0.05, alpha_decay=0.002, seed=job.seed, first_episode=start, q=q,
                    on_episode=on_episode)
        q = res.q
        returns.extend(float(r[0]) for r in res.returns)
        greedy[start + n] = C.judge(greedy_policy(q), job.noise, "imbalance")[0]
    return {"cls": "sarsa", "curve": curve, "greedy_curve": greedy, "returns": returns,
            "final_greedy": greedy[max(greedy)], "n_trials": job.trials, "seconds": time.perf_counter() - t0}


def is_job(job: C.Job) -> dict:
    r = C.run_job(job)
    return {"cls": job.cls, "curve": r.curve, "returns": r.returns, "final": r.exact, "n_trials": r.n_trials,
            "stopped_stable": r.stopped_stable, "seconds": r.seconds, "kept": r.kept}


def plot_traces(table: dict, path: Path, seed: int = 7) -> Path:
    """Thesis fig 5.4: one day (the same market, seed ``seed``) of the table policies that
    ran the kept trials, true price against the quote (:func:`isreplay.plots.plot_price_trace`)."""
    from isreplay.plots import plot_price_trace
    from isreplay.worlds import make_env
    from isreplay.worlds.market import episode_trace

    env = make_env(C.MARKET, {"noise": NOISE})
    traces = {f"table policy of trial {k}": episode_trace(env, C.policy_of(spec), seed=seed)
              for k, spec in sorted(table["kept"].items(), key=lambda kv: int(kv[0]))}
    return plot_price_trace(traces, path, "fig 5.4: true price and the market-maker's quote, noise 0.2")


def run(job: C.Job) -> dict:
    return sarsa_job(job) if job.cls == "sarsa" else is_job(job)


def smooth(x, w: int = 50) -> np.ndarray:
    x = np.asarray(x, dtype=float)
    if len(x) < w:
        return x
    c = np.cumsum(np.r_[0.0, x])
    return (c[w:] - c[:-w]) / w


def plot(results: list[dict], best: float, path: Path) -> Path:
    import matplotlib

    matplotlib.use("Agg")
    from matplotlib.figure import Figure

    fig = Figure(figsize=(11.0, 4.2))
    a1, a2 = fig.subplots(1, 2)
    for r in results:
        ks = sorted(int(k) for k in r["curve"])
        a1.plot(ks, [r["curve"][k] for k in ks], lw=1.1, label=r["cls"] + (" (behaviour)" if r["cls"] == "sarsa" else ""))
        if r["cls"] == "sarsa":
            gk = sorted(int(k) for k in r["greedy_curve"])
            a1.plot(gk, [r["greedy_curve"][k] for k in gk], ":", lw=1.0, label="sarsa (greedy table)")
        s = smooth(r["returns"])
        a2.plot(np.arange(len(s)) + 50, s, lw=0.9, label=r["cls"])
    for a in (a1, a2):
        a.axhline(best, color="k", lw=0.8, ls="--", label="best threshold")
        a.set_xlabel("trial")
        a.grid(alpha=0.3)
        a.legend(fontsize=7)
    a1.set_ylabel("exact expected profit of the policy run")
    a2.set_ylabel("return, mean of 50 trials")
    a1.set_ylim(max(a1.get_ylim()[0], best - 300), best + 20)
    a2.set_ylim(max(a2.get_ylim()[0], best - 300), best + 60)
    fig.suptitle("fig 5.3: importance sampling (profit only at the close) vs SARSA (per-step net-worth reward), "
                 "noise 0.2", fontsize=10)
    C.save_figure(fig, path)
    return path


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--trials", type=int, default=1500, help="table / Boltzmann trials (default 1500)")
    p.add_argument("--trials-memory", type=int, default=200, help="controller trials (default 200)")
    p.add_argument("--trials-sarsa", type=int, default=2000)
    p.add_argument("--every", type=int, default=25, help="judge the policy of every N-th trial (default 25)")
    p.add_argument("--init", choices=("hold", "cli"), default="hold",
                   help="first policy of the importance-sampling runs (fig5_5_learned.py --init)")
    p.add_argument("--quick", action="store_true", help="300 / 20 / 300 trials")
    p.add_argument("--workers", type=int, default=C.MAX_WORKERS)
    p.add_argument("--out", type=Path, default=H.DEFAULT_OUT)
    p.add_argument("--json", action="store_true")
    args = p.parse_args(argv)
    if args.quick:
        args.trials, args.trials_memory, args.trials_sarsa, args.every = 300, 20, 300, 10
    t0 = time.perf_counter()
    keep = tuple(k for k in (1, 500, 750) if k < args.trials)
    jobs = [C.Job("table", NOISE, args.seed, args.trials, curve_every=args.every, init=args.init, keep_at=keep),
            C.Job("boltzmann", NOISE, args.seed, args.trials, curve_every=args.every, init=args.init),
            C.Job("fsc2", NOISE, args.seed, args.trials_memory, curve_every=max(1, args.every // 5), init=args.init),
            C.Job("fsc3", NOISE, args.seed, args.trials_memory, curve_every=max(1, args.every // 5), init=args.init),
            C.Job("sarsa", NOISE, args.seed, args.trials_sarsa, curve_every=args.every)]

    def note(r: dict) -> None:
        print(f"  {r['cls']}: {r['n_trials']} trials ({r['seconds']:.0f} s)", file=sys.stderr, flush=True)

    results = C.run_all(jobs, args.workers, fn=run, note=note,
                        cost=lambda j: 3 * j.trials if j.cls == "sarsa" else C.job_cost(j))
    best = C.best_thresholds([NOISE])[NOISE][1]
    seconds = time.perf_counter() - t0
    sarsa = next(r for r in results if r["cls"] == "sarsa")
    g = sarsa["greedy_curve"]
    ks = sorted(int(k) for k in g)
    close = [k for k in ks if g[k] >= best - 2]
    drop, dips = None, []
    if close:
        after = [k for k in ks if k >= close[0]]
        drop = float(best - min(g[k] for k in after))
        dips = [k for k in after if g[k] < best - 20]
    record = {"results": results, "best_threshold": best, "sarsa_greedy_first_within_2": close[0] if close else None,
              "sarsa_greedy_worst_after": drop, "sarsa_greedy_dips_after": dips, "seconds": seconds}
    png = plot(results, best, args.out / "fig5_3_curves.png")
    trace_png = plot_traces(next(r for r in results if r["cls"] == "table"), args.out / "fig5_4_trace.png")
    H.write_json(record, args.out / "fig5_3_curves.json")
    if args.json:
        print(json.dumps(H.to_jsonable(record), indent=1))
    else:
        marks = [m for m in (100, 250, 500, 1000, 1500, 2000, 3000) if m <= max(r["n_trials"] for r in results)]
        rows = []
        for r in results:
            ks_r = sorted(int(k) for k in r["curve"])
            row = [r["cls"]]
            for m in marks:
                at = [k for k in ks_r if k <= m]
                row.append(f"{r['curve'][at[-1]]:.1f}" if at and m <= r["n_trials"] else "")
            row.append(f"{r.get('final', r.get('final_greedy')):.2f}")
            rows.append(row)
        H.print_table(["method"] + [f"trial {m}" for m in marks] + ["final (--out / greedy)"], rows,
                      title=f"fig 5.3: exact expected profit of the policy run (noise 0.2; best threshold {best:.2f})")
        if close:
            print(f"SARSA's greedy table first within 2 of the best at trial {close[0]}; after that its worst is "
                  f"{best - drop:.1f} ({drop:.1f} below the best), more than 20 below at {len(dips)} of "
                  f"{len([k for k in ks if k >= close[0]])} checkpoints (trials {dips[:8]}{' ...' if len(dips) > 8 else ''})")
        else:
            print("SARSA's greedy table never came within 2 of the best threshold")
        print(f"saved {png} and {trace_png}")
    print(f"run time {seconds:.1f} s")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
