"""Learning on Gymnasium worlds isreplay does not ship, and on the tiger POMDP (issue 13).

Three learners at the same budget of episodes (100, 300 and 1,000):

* **isreplay** — ``isreplay learn`` with its defaults, through
  :func:`isreplay.api.learn_in_env` (what the CLI calls); the policy judged at budget n
  is the one ``learn --trials n --out p.json`` writes (``result.best``). The budgets are
  reached by continuing one store (``learn --trials 300`` on the store of the 100-trial
  run), which is what a user who extends a run gets;
* **reinforce** — ``isreplay learn --learner reinforce`` (same path, its default step
  size 0.01 and baseline 0.9), judged on its last parameters;
* **q-learning** — plain tabular Q-learning (:func:`isreplay.baselines.q_learning`,
  ε-greedy with ε = 0.1, α = 0.1, γ = 0.99, Q = 0 at the start) on the observation, judged
  as the deterministic greedy table. Not on CartPole (continuous observations).

Worlds and policy classes:

* ``FrozenLake-v1`` (slippery 4x4, T = 100): tabular policies; judged exactly on the model
  read from gymnasium's table ``P`` (:func:`isreplay.worlds.finite_model`);
* ``Taxi-v4`` (or ``Taxi-v3``, whichever gymnasium has; T = 200): tabular, judged exactly;
* ``CartPole-v1`` (T = 500): Boltzmann policies on ``--features linear`` (``linear:4:2``),
  judged by 10,000 trials of a vectorised copy of gymnasium's dynamics (checked against
  ``env.step`` at the start of every run, :func:`check_cartpole_simulator`);
* ``isreplay/Tiger-v0`` (the tiger POMDP, T = 10): isreplay and REINFORCE learn 2-state
  controllers (``--policy-class fsc --memory-states 2``); Q-learning learns a reactive
  table. Judged exactly. Reference values from :func:`best_controller` (many restarts of
  an exact optimisation): the best reactive policy −10 (always listen), the best 2-state
  controller −1.757.

Printed: the comparison table (world × method × budget: judged value as the mean over
seeds with the range, wall time to reach the budget), and the learning curves (mean
return per block of episodes). Saved: ``gym_worlds.png`` (one panel per world: the
judged value against the budget, and the trials' returns per block) and
``gym_worlds.json`` under ``--out``. A run not made says why in the table (e.g.
``--max-isreplay-trials``: isreplay's cost grows with the store, O(n) per trial).

Cost. isreplay's ``learn`` costs O(n) per trial on a store of n trials, so O(n²) for a
run; the other learners are linear. On this project's shared 2-core machine, one
isreplay run to 1,000 episodes took 114 s on FrozenLake and 348 s on the tiger (seed
0); to 300 episodes 50-60 s (FrozenLake), 90-210 s (Taxi), 115-160 s (CartPole).
Runs can be split and their tables joined with ``--merge``.

    python benchmarks/gym_worlds.py --quick                 # budgets 100, 300; 2 seeds
    python benchmarks/gym_worlds.py --seeds 0 1 2 --max-isreplay-trials taxi=300 cartpole=300
    python benchmarks/gym_worlds.py --worlds tiger --methods isreplay --seeds 3 --merge out/gym_worlds.json
    python benchmarks/gym_worlds.py --table-only --merge a/gym_worlds.json b/gym_worlds.json
"""

from __future__ import annotations

import os

for _var in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS", "NUMEXPR_NUM_THREADS"):
    os.environ.setdefault(_var, "1")

import argparse
import math
import sys
import tempfile
import time
import warnings
from concurrent.futures import ProcessPoolExecutor
from dataclasses import dataclass
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
import _harness as H  # noqa: E402

BUDGETS = (100, 300, 1000)
QUICK_BUDGETS = (100, 300)
METHODS = ("isreplay", "reinforce", "q-learning")
#: CartPole's judging trials, and the episodes per point of the printed learning curves.
MC_TRIALS = 10_000


def taxi_id() -> str:
    import gymnasium

    return "Taxi-v4" if "Taxi-v4" in gymnasium.envs.registry else "Taxi-v3"


@dataclass(frozen=True)
class World:
    key: str
    env_id: str
    policy_class: str
    methods: tuple[str, ...]
    memory_states: int | None = None
    features: str | None = None
    exact: bool = True


def worlds() -> dict[str, World]:
    return {
        "frozenlake": World("frozenlake", "FrozenLake-v1", "tabular", METHODS),
        "taxi": World("taxi", taxi_id(), "tabular", METHODS),
        "cartpole": World("cartpole", "CartPole-v1", "boltzmann", ("isreplay", "reinforce"), features="linear",
                          exact=False),
        "tiger": World("tiger", "isreplay/Tiger-v0", "fsc", METHODS, memory_states=2),
    }


# --------------------------------------------------------------------------- reference values
def finite_horizon_optimum(model) -> float:
    """The optimum of the fully observed finite model over T steps (backward induction;
    a time-dependent policy, so an upper bound on any stationary table's value)."""
    v = np.zeros(model.n_states)
    r = model.expected_rewards()[..., 0]
    for _ in range(model.horizon):
        v = (r + model.transitions @ v).max(axis=1)
    return float(model.initial @ v)


def _softmax(z: np.ndarray) -> np.ndarray:
    e = np.exp(z - z.max(axis=-1, keepdims=True))
    return e / e.sum(axis=-1, keepdims=True)


def controller_value(model, action: np.ndarray, memory: np.ndarray, initial: np.ndarray) -> float:
    """Exact return of a controller (the chain of :func:`isreplay.exact.exact_returns`,
    without its checks, for the optimiser's inner loop)."""
    kernel = np.einsum("sx,xma,xmn->sman", model.observations, action, memory)
    step = np.einsum("sman,sa->sm", kernel, model.expected_rewards()[..., 0]).ravel()
    q = np.einsum("sman,sat->smtn", kernel, model.transitions).reshape(len(step), -1)
    d, occ = np.outer(model.initial, initial).ravel(), np.zeros(len(step))
    for _ in range(model.horizon):
        occ += d
        d = d @ q
    return float(occ @ step)


def best_controller(model, n_memory: int, restarts: int, seed: int = 0, scale: float = 3.0) -> dict:
    """The best ``n_memory``-state controller found by ``restarts`` L-BFGS runs (scipy) of
    its exact return over softmax parameters from N(0, ``scale``²) starts. Checked with
    :func:`isreplay.exact.exact_returns`; returns the value, how many restarts came
    within 10⁻³ of it, the controller, and every restart's final value (``values``)."""
    from scipy.optimize import minimize

    from isreplay.exact import exact_returns
    from isreplay.policies import FSCPolicy

    x, a, m = model.n_observations, model.n_actions, n_memory
    sizes = (x * m * a, x * m * m, m)

    def split(z):
        return (_softmax(z[:sizes[0]].reshape(x, m, a)), _softmax(z[sizes[0]:sizes[0] + sizes[1]].reshape(x, m, m)),
                _softmax(z[sizes[0] + sizes[1]:]))

    rng = np.random.default_rng(seed)
    values, best = [], None
    for _ in range(restarts):
        res = minimize(lambda z: -controller_value(model, *split(z)), rng.normal(0, scale, sum(sizes)),
                       method="L-BFGS-B")
        values.append(-res.fun)
        if best is None or -res.fun > -best.fun:
            best = res
    policy = FSCPolicy(*split(best.x))
    value = float(exact_returns(model, policy)[0])
    return {"value": value, "restarts": restarts, "hits": int(np.sum(np.array(values) >= value - 1e-3)),
            "policy": policy.to_spec(), "values": [float(v) for v in values]}


# --------------------------------------------------------------------------- CartPole, vectorised
def cartpole_returns(policy, n_trials: int, seed: int, horizon: int = 500, initial: np.ndarray | None = None,
                     actions: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
    """Returns of ``n_trials`` CartPole-v1 episodes at once: gymnasium's Euler step
    (``CartPoleEnv.step``) on float64 states, the policy shown float32 observations as
    the env does, reward 1 per step up to and including the terminating one, at most
    ``horizon`` steps. ``initial``/``actions`` override the draws (for the check
    against ``env.step``). Returns (returns, first observations of each step [T, n, 4])."""
    g, mc, mp, half, f, tau = 9.8, 1.0, 0.1, 0.5, 10.0, 0.02
    total, pml = mc + mp, mp * half
    th_max, x_max = 12 * 2 * math.pi / 360, 2.4
    rng = np.random.default_rng(seed)
    s = rng.uniform(-0.05, 0.05, size=(n_trials, 4)) if initial is None else np.array(initial, dtype=np.float64)
    alive = np.ones(n_trials, dtype=bool)
    ret = np.zeros(n_trials)
    trace = []
    for t in range(horizon):
        obs = s.astype(np.float32)
        trace.append(obs)
        if actions is None:
            p = policy.probabilities(obs.astype(np.float64))
            a = (rng.random(n_trials) >= p[:, 0]).astype(np.int64)
        else:
            a = actions[t]
        ret += alive
        force = np.where(a == 1, f, -f)
        x, x_dot, th, th_dot = s.T
        cos, sin = np.cos(th), np.sin(th)
        temp = (force + pml * np.square(th_dot) * sin) / total
        th_acc = (g * sin - cos * temp) / (half * (4.0 / 3.0 - mp * np.square(cos) / total))
        x_acc = temp - pml * th_acc * cos / total
        s = np.stack([x + tau * x_dot, x_dot + tau * x_acc, th + tau * th_dot, th_dot + tau * th_acc], axis=1)
        done = (s[:, 0] < -x_max) | (s[:, 0] > x_max) | (s[:, 2] < -th_max) | (s[:, 2] > th_max)
        alive &= ~done
        if not alive.any():
            break
    return ret, np.stack(trace)


def check_cartpole_simulator(n: int = 5, seed: int = 0) -> None:
    """The vectorised CartPole reproduces ``env.step``: same start, same random actions,
    same observations and episode lengths (raises AssertionError otherwise)."""
    import gymnasium

    rng = np.random.default_rng(seed)
    for i in range(n):
        env = gymnasium.make("CartPole-v1")
        obs, _ = env.reset(seed=seed + i)
        start = np.array(env.unwrapped.state, dtype=np.float64)[None]
        acts = rng.integers(0, 2, size=(500, 1))
        seen, length, done = [obs], 0, False
        while not done:
            obs, r, term, trunc, _ = env.step(int(acts[length, 0]))
            length += int(r)
            seen.append(obs)
            done = term or trunc
        ret, trace = cartpole_returns(None, 1, 0, initial=start, actions=acts)
        assert int(ret[0]) == length, (i, ret[0], length)
        np.testing.assert_allclose(trace[:, 0], np.array(seen[:len(trace)]), rtol=0, atol=1e-6)


# --------------------------------------------------------------------------- one run
@dataclass(frozen=True)
class Job:
    world: str
    method: str
    seed: int
    budgets: tuple[int, ...]


def _judge(world: World, model, policy, seed: int) -> float:
    if world.exact:
        from isreplay.exact import exact_returns

        return float(exact_returns(model, policy)[0])
    ret, _ = cartpole_returns(policy, MC_TRIALS, seed=10_000 + seed)
    return float(ret.mean())


def run_job(job: Job) -> dict:
    """One learner on one world and seed, judged at each budget (continuing one run)."""
    warnings.filterwarnings("ignore")
    from isreplay.api import learn_in_env
    from isreplay.baselines import greedy_policy, q_learning
    from isreplay.store import Store
    from isreplay.worlds import finite_model, make_env

    world = worlds()[job.world]
    env = make_env(world.env_id)
    model = finite_model(env) if world.exact else None
    if not world.exact:
        check_cartpole_simulator()
    out = {"world": job.world, "method": job.method, "seed": job.seed, "judged": {}, "seconds": {}}
    t0 = time.perf_counter()
    if job.method == "q-learning":
        res = q_learning(env, max(job.budgets), seed=job.seed, checkpoints=job.budgets)
        for n in job.budgets:
            out["judged"][n] = _judge(world, model, greedy_policy(res.snapshots[n]), job.seed)
        elapsed = time.perf_counter() - t0
        out["seconds"] = {n: elapsed * n / max(job.budgets) for n in job.budgets}  # one pass; time ∝ episodes
        out["returns"] = res.returns
        return out
    learner = "reinforce" if job.method == "reinforce" else "is"
    with tempfile.TemporaryDirectory(prefix="isreplay-gym-") as tmp:
        store = Path(tmp) / "store"
        for n in job.budgets:
            result, _ = learn_in_env(world.env_id, store, world.policy_class, n, memory_states=world.memory_states,
                                     features=world.features, seed=job.seed, learner=learner)
            out["seconds"][n] = time.perf_counter() - t0
            out["judged"][n] = _judge(world, model, result.best, job.seed)
        data = Store.open(store).load()
        out["returns"] = data.batch.returns[:, 0].tolist()
    return out


# --------------------------------------------------------------------------- report
def block_means(returns, block: int) -> list[float]:
    r = np.asarray(returns, dtype=float)
    return [float(r[i:i + block].mean()) for i in range(0, len(r) - block + 1, block)]


def summarise(results: list[dict], jobs_skipped: list[tuple[str, str, int, str]], budgets, refs,
              shown: list[str]) -> list[list]:
    rows = []
    by = {}
    for r in results:
        by.setdefault((r["world"], r["method"]), []).append(r)
    for key in shown:
        world = worlds()[key]
        for method in world.methods:
            runs = by.get((key, method), [])
            for n in budgets:
                have = [r for r in runs if n in r["judged"]]
                if not have:
                    why = next((w for (k, m, b, w) in jobs_skipped if k == key and m == method and b == n),
                               "not in --budgets/--seeds/--methods")
                    rows.append([world.env_id, method, n, "not run", why, "—"])
                    continue
                v = np.array([r["judged"][n] for r in have])
                t = np.array([r["seconds"][n] for r in have])
                rows.append([world.env_id, method, n, f"{v.mean():.3f}" if abs(v.mean()) < 10 else f"{v.mean():.1f}",
                             f"{v.min():.3g} – {v.max():.3g} ({len(v)} seeds)", f"{t.mean():.1f}"])
        ref = refs.get(key)
        if ref:
            rows.append([world.env_id, "reference", "", ref, "", ""])
    return rows


def plot(results: list[dict], budgets, path: Path, lines: dict[str, list[tuple[float, str]]] | None = None) -> Path:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    keys = [k for k in worlds() if any(r["world"] == k for r in results)]
    fig, axes = plt.subplots(2, len(keys), figsize=(4.2 * len(keys), 6.4), squeeze=False)
    colours = {"isreplay": "tab:blue", "reinforce": "tab:orange", "q-learning": "tab:green"}
    for j, key in enumerate(keys):
        world = worlds()[key]
        for method in world.methods:
            runs = [r for r in results if r["world"] == key and r["method"] == method]
            if not runs:
                continue
            ns = [n for n in budgets if all(n in r["judged"] for r in runs)]
            v = np.array([[r["judged"][n] for n in ns] for r in runs])
            axes[0][j].errorbar(ns, v.mean(axis=0), yerr=[v.mean(0) - v.min(0), v.max(0) - v.mean(0)], marker="o",
                                capsize=3, label=method, color=colours[method])
            n_min = min(len(r["returns"]) for r in runs)
            block = max(10, n_min // 30)
            curve = np.mean([block_means(r["returns"][:n_min], block) for r in runs], axis=0)
            axes[1][j].plot(np.arange(1, len(curve) + 1) * block, curve, color=colours[method], label=method)
        for value, text in (lines or {}).get(key, []):
            axes[0][j].axhline(value, color="0.4", lw=0.8, ls=":")
            axes[0][j].annotate(text, (budgets[0], value), fontsize=7, color="0.3", va="bottom")
        axes[0][j].set_xscale("log")
        axes[0][j].set_title(f"{world.env_id}: judged value", fontsize=9)
        axes[0][j].set_xlabel("episodes (budget)")
        axes[1][j].set_title("returns of the trials (mean per block)", fontsize=9)
        axes[1][j].set_xlabel("episode")
        for ax in axes[:, j]:
            ax.grid(alpha=0.3)
            ax.legend(fontsize=7)
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=100)
    plt.close(fig)
    return path


def merge_runs(results, skipped, budgets, seeds, shown, files):
    """This run's results joined with those of earlier gym_worlds.json ``files`` (this
    run's world/method/seed runs replace theirs); budgets, seeds and worlds are unions."""
    import json

    runs: dict[tuple, dict] = {}
    skipped = list(skipped)
    budgets, seeds, shown = set(budgets), set(seeds), list(shown)
    for f in files:  # a later file's run replaces an earlier one's
        d = json.loads(Path(f).read_text())
        for r in d["results"]:
            r["judged"] = {int(k): v for k, v in r["judged"].items()}
            r["seconds"] = {int(k): v for k, v in r["seconds"].items()}
            runs[(r["world"], r["method"], r["seed"])] = r
        skipped += [tuple(x) for x in d.get("skipped", [])]
    runs.update({(r["world"], r["method"], r["seed"]): r for r in results})
    results = list(runs.values())
    for r in results:
        seeds.add(r["seed"])
        budgets |= set(r["judged"])
        if r["world"] not in shown:
            shown.append(r["world"])
    done = {(r["world"], r["method"], n) for r in results for n in r["judged"]}
    skipped = list(dict.fromkeys(x for x in skipped if (x[0], x[1], x[2]) not in done))
    order = list(worlds())
    return results, skipped, tuple(sorted(budgets)), sorted(seeds), sorted(shown, key=order.index)


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--quick", action="store_true", help="budgets 100 and 300, seeds 0 and 1")
    p.add_argument("--seeds", type=int, nargs="+", default=None, help="seeds (default 0 1 2; --quick: 0 1)")
    p.add_argument("--budgets", type=int, nargs="+", default=None, help="episode budgets (default 100 300 1000)")
    p.add_argument("--worlds", nargs="+", choices=list(worlds()), default=list(worlds()))
    p.add_argument("--methods", nargs="+", choices=METHODS, default=list(METHODS))
    p.add_argument("--max-isreplay-trials", nargs="+", default=None, metavar="[WORLD=]N",
                   help="budgets above N are not run for isreplay (its cost grows with the store), in every world "
                   "or in the WORLD named (e.g. taxi=300 cartpole=300); default: all")
    p.add_argument("--merge", type=Path, nargs="+", default=(), metavar="JSON",
                   help="gym_worlds.json files of earlier runs: their runs join this one's in the table, plot and "
                   "JSON (a world/method/seed run here replaces theirs)")
    p.add_argument("--table-only", action="store_true", help="run nothing: the table of the --merge files")
    p.add_argument("--restarts", type=int, default=None, help="restarts of the tiger's best-controller search "
                   "(default 200; --quick 60)")
    p.add_argument("--workers", type=int, default=H.MAX_WORKERS)
    p.add_argument("--out", type=Path, default=H.DEFAULT_OUT)
    a = p.parse_args(argv)
    budgets = tuple(sorted(a.budgets or (QUICK_BUDGETS if a.quick else BUDGETS)))
    seeds = a.seeds if a.seeds is not None else ([0, 1] if a.quick else [0, 1, 2])
    caps = {}
    for item in a.max_isreplay_trials or ():
        key, _, n = item.rpartition("=")
        if key and key not in worlds():
            p.error(f"--max-isreplay-trials: unknown world {key!r} (one of {', '.join(worlds())})")
        caps[key or "*"] = int(n)
    jobs, skipped = [], []
    for key in a.worlds:
        world = worlds()[key]
        for method in world.methods:
            if method not in a.methods:
                continue
            bs = budgets
            cap = caps.get(key, caps.get("*"))
            if method == "isreplay" and cap is not None:
                bs = tuple(n for n in budgets if n <= cap)
                skipped += [(key, method, n, f"--max-isreplay-trials {cap}: cost grows with the store")
                            for n in budgets if n not in bs]
            if bs and not a.table_only:
                jobs += [Job(key, method, s, bs) for s in seeds]
    jobs.sort(key=lambda j: -(max(j.budgets) * (3 if j.method == "isreplay" else 1)))  # longest first
    t0 = time.perf_counter()
    results = []
    workers = max(1, min(a.workers, H.MAX_WORKERS, len(jobs)))
    with ProcessPoolExecutor(max_workers=workers) as pool:
        for r in pool.map(run_job, jobs):
            results.append(r)
            print(f"  {r['world']:<10} {r['method']:<10} seed {r['seed']}: "
                  + ", ".join(f"{n}: {v:.3f} ({r['seconds'][n]:.0f} s)" for n, v in r["judged"].items()), flush=True)
    if a.table_only:
        skipped, budgets, seeds = [], (), []
    results, skipped, budgets, seeds, shown = merge_runs(results, skipped, budgets, seeds,
                                                         [] if a.table_only else a.worlds, a.merge)
    refs, lines = {}, {}
    from isreplay.worlds import finite_model, make_env

    for key in shown:
        world = worlds()[key]
        if key == "tiger":
            model = finite_model(make_env(world.env_id))
            restarts = a.restarts or (60 if a.quick else 200)
            two = best_controller(model, 2, restarts)
            one = best_controller(model, 1, 10)
            refs[key] = (f"best reactive {one['value']:.3f}, best 2-state {two['value']:.3f} "
                         f"({two['hits']}/{restarts} restarts)")
            refs["tiger_controllers"] = {"reactive": one, "two_state": two}
            lines[key] = [(one["value"], "best reactive"), (two["value"], "best 2-state")]
        elif world.exact:
            best = finite_horizon_optimum(finite_model(make_env(world.env_id)))
            refs[key] = f"finite-horizon optimum {best:.3f}"
            lines[key] = [(best, "optimum")]
        else:
            refs[key] = "optimum 500"
    rows = summarise(results, skipped, budgets, refs, shown)
    H.print_table(["world", "method", "episodes", "judged", "range", "wall s"], rows,
                  title=f"Judged value of the learned policy (exact; CartPole: {MC_TRIALS} trials), seeds {seeds}")
    print("Learning curves (mean over seeds of the trials' returns per block of episodes):")
    for key in shown:
        for method in worlds()[key].methods:
            runs = [r for r in results if r["world"] == key and r["method"] == method]
            if runs:
                n_min = min(len(r["returns"]) for r in runs)
                block = max(10, n_min // 10)
                curve = np.mean([block_means(r["returns"][:n_min], block) for r in runs], axis=0)
                print(f"  {worlds()[key].env_id:<18} {method:<10} per {block}: " + " ".join(f"{c:.3g}" for c in curve))
    png = plot(results, budgets, a.out / "gym_worlds.png", lines)
    js = H.write_json({"budgets": budgets, "seeds": seeds, "results": results, "references": refs,
                       "skipped": skipped, "table": rows, "seconds": time.perf_counter() - t0}, a.out / "gym_worlds.json")
    print(f"saved {png} and {js} ({time.perf_counter() - t0:.0f} s)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
