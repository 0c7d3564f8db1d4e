"""MO-Gymnasium's own worlds, judged against their known Pareto fronts (issue 17).

deep-sea-treasure-v0 (sources treasure, time; 10 known points from (0.7, -1) to
(23.7, -19)) and resource-gathering-v0 (enemy, gold, diamond), made as a user types
them (``mo_gymnasium:deep-sea-treasure-v0``; the integer grid is read as one discrete
index, so tabular policies apply).

**The store** is logged exploration, what a user who can see the map would run: one
scripted explorer per route (deep-sea-treasure: right along the surface to the
treasure's column, then down, one per known point; resource-gathering: six routes to
gold, diamond or both, around or through the enemies), softened so that it takes its
route's move with probability 0.95 and each other move with 0.05/3 (every action has
support everywhere), ``--per-route`` trials each through ``isreplay.api.simulate_to_store``
(what ``isreplay simulate`` calls). Off its route an explorer heads back to the route.
A store from ``isreplay learn`` alone would hold trials near whatever the search found
first (a uniform walk reaches the deep treasures almost never), so the frontier search
would have no support for the rest of the front.

**The methods**, each through ``isreplay.api.frontier_from_store`` (what ``isreplay
frontier`` calls), tabular policies, controlled search (thesis §3.3) with
θ = 15 / n (Σ w̃² ≤ θ: every chosen policy rests on an effective sample of n/15 trials):

* bounded maximisation, maximise treasure sweeping ``time>=c`` over c = -25 … -1
  (resource-gathering: maximise gold, and diamond, sweeping ``enemy>=c``), and the same
  sweep without θ (uncontrolled), to show what θ buys;
* the weighted sum, sweeping the weights (resource-gathering: a simplex lattice over
  three sources, through ``isreplay.frontier.sweep``, since ``frontier --sweep-weights``
  takes two sources);
* joint maximisation (thesis fig 4.1), sweeping the weights α = β the same way.

**The judge**: every point by ``evaluate`` (Monte Carlo, ``--eval-trials``) and exactly,
by a finite model of the world built here from its map (:func:`finite_model_of`;
deep-sea-treasure is deterministic; resource-gathering's enemies kill with probability
0.1), through :func:`isreplay.exact.exact_returns`. The hypervolumes use the exact
values; the Monte Carlo ones are printed beside them.

**Printed**, per world and method: every point (estimate, Monte Carlo ± se, exact, the
mean importance weight w̄ of :func:`isreplay.frontier.mean_weight`, dominated or not),
which known points of ``env.unwrapped.pareto_front(gamma=1.0)`` it recovers (additive
ε ≤ 5 % of each source's span from the reference point to its best known value; the ε
of every known point is printed too), its hypervolume, the known front's and the ratio,
and the hypervolume of the convex hull of the known points, the most that
expected-value methods over stochastic policies can reach. Reference points:
(0, -25) for deep-sea-treasure (as the MORL literature uses), (-1, -0.1, -0.1) for
resource-gathering (enemy: one death at most; gold and diamond 0.1 below their worst,
so that the known points with no gold or no diamond count). Saved: ``mo_gymnasium.png``
and ``mo_gymnasium.json`` under ``--out``.

Honest limits: an expected-value constraint over stochastic policies reaches the convex
hull of the achievable returns, so a bounded point between two known points can lie
above the known (deterministic) front, and a weighted sum finds only the hull's
vertices whose supporting slopes fall on its weight grid. On deep-sea-treasure every
known point is a hull vertex ((20.3, -14) lies on the segment from (19.6, -13) to
(22.4, -17), so a weighted sum finds it only at one exact weight). resource-gathering's
``pareto_front(gamma=1.0)`` lists three points, all dominated by (0, 1, 1): the route
home by gold and diamond around both enemies (18 steps) risks nothing, and without
discounting its length costs nothing; the script checks this by dynamic programming on
the exact model (the true undiscounted front is that one point).

    python benchmarks/mo_gymnasium.py              # 100 trials per route, full sweeps (several minutes)
    python benchmarks/mo_gymnasium.py --quick      # 50/30 trials per route, coarse sweeps
    python benchmarks/mo_gymnasium.py --worlds dst --per-route 200
"""

from __future__ import annotations

import importlib
import os
import sys
from pathlib import Path

# This file shares its name with the package it benchmarks. Run as a script, its folder
# leads sys.path, and imported with benchmarks/ on sys.path (as tests do) it would be
# found first: in both cases, make ``import mo_gymnasium`` reach the package.
_HERE = Path(__file__).resolve().parent


def _without_here(paths: list[str]) -> list[str]:
    return [p for p in paths if Path(p or ".").resolve() != _HERE]


if __name__ == "__main__":
    sys.path[:] = _without_here(sys.path)
elif __name__ == "mo_gymnasium":  # imported in the package's place: hand the name to the package
    _saved = list(sys.path)
    del sys.modules["mo_gymnasium"]
    try:
        sys.path[:] = _without_here(_saved)
        sys.modules["mo_gymnasium"] = importlib.import_module("mo_gymnasium")
    finally:
        sys.path[:] = _saved

for _var in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS", "NUMEXPR_NUM_THREADS"):
    os.environ.setdefault(_var, "1")

import argparse
import json
import tempfile
import time
import warnings
from collections import deque
from dataclasses import dataclass
from typing import Callable

import numpy as np

from isreplay.policies import TabularPolicy
from isreplay.worlds import grid_info, reward_sources
from isreplay.worlds.grid import encode_grid
from isreplay.worlds.model import FiniteModel

DEFAULT_OUT = _HERE / "out"

DST = "mo_gymnasium:deep-sea-treasure-v0"
RG = "mo_gymnasium:resource-gathering-v0"

#: MO-Gymnasium's action numbering in both worlds: 0 up, 1 down, 2 left, 3 right.
MOVES = {"U": 0, "D": 1, "L": 2, "R": 3}

#: One scripted route per known deep-sea-treasure point: right along the surface to the
#: treasure's column, then down (c + r steps = the point's time cost).
DST_ROUTES = {
    "0.7": "D",
    "8.2": "RDD",
    "11.5": "RRDDD",
    "14.0": "RRRDDDD",
    "15.1": "RRRRDDDD",
    "16.1": "RRRRRDDDD",
    "19.6": "RRRRRRDDDDDDD",
    "20.3": "RRRRRRRDDDDDDD",
    "22.4": "RRRRRRRRDDDDDDDDD",
    "23.7": "RRRRRRRRRDDDDDDDDDD",
}

#: Scripted resource-gathering routes from home (4, 2); R1 gold (0, 2), R2 diamond (1, 4),
#: enemies E1 (1, 2) and E2 (0, 3) (each kills with probability 0.1 on entry).
RG_ROUTES = {
    "diamond": "RRUUUDDDLL",                 # 10 steps, no enemy: (0, 0, 1)
    "gold-safe": "UULUURLDDRDD",             # 12 steps around E1: (0, 1, 0)
    "gold-via-E1": "UUUUDDDD",               # 8 steps, E1 twice
    "both-via-E2": "UULUURRRDDDDLL",         # 14 steps, E2 once: (-0.1, 0.9, 0.9)
    "both-via-E1-E2": "UUUURRDDDDLL",        # 12 steps, E1 then E2
    "both-safe": "UULUURLDDRRRUDDDLL",       # 18 steps, no enemy: (0, 1, 1)
}

#: MO-Gymnasium's resource-gathering enemy: an entry kills with this probability.
RG_ENEMY_KILL = 0.1


# --------------------------------------------------------------------------- finite models
def _dst_dynamics(world) -> tuple[tuple, Callable]:
    """Deep-sea-treasure as (start, step): a move into rock or off the map stays put, a
    treasure cell ends the trial with (treasure, -1), any other step pays (0, -1)."""
    start = tuple(int(v) for v in world.reset()[0])

    def step(state, action):
        nxt = np.array(state) + world.dir[action]
        pos = tuple(int(v) for v in (nxt if world._is_valid_state(nxt) else state))
        value = float(world._get_map_value(pos))
        if value in (0.0, -10.0):
            return [(1.0, pos, (0.0, -1.0))]
        return [(1.0, None, (float(np.float32(value)), -1.0))]

    return start, step


def _rg_dynamics(world) -> tuple[tuple, Callable]:
    """Resource-gathering as (start, step) over (row, column, gold, diamond): R1/R2 set
    their flag, an enemy cell kills with probability 0.1 (reward (-1, 0, 0)), home
    ends the trial with (0, gold, diamond)."""
    start = tuple(int(v) for v in world.reset()[0])

    def step(state, action):
        r, c, gold, gem = state
        nxt = np.array([r, c]) + world.dir[action]
        pos = tuple(int(v) for v in (nxt if world.is_valid_state(nxt) else (r, c)))
        cell = world.get_map_value(pos)
        if cell == "R1":
            gold = 1
        elif cell == "R2":
            gem = 1
        elif cell in ("E1", "E2"):
            live = (*pos, gold, gem)
            return [(RG_ENEMY_KILL, None, (-1.0, 0.0, 0.0)), (1.0 - RG_ENEMY_KILL, live, (0.0, 0.0, 0.0))]
        elif cell == "H":
            return [(1.0, None, (0.0, float(gold), float(gem)))]
        return [(1.0, (*pos, gold, gem), (0.0, 0.0, 0.0))]

    return start, step


_DYNAMICS = {"DeepSeaTreasure": _dst_dynamics, "ResourceGathering": _rg_dynamics}


def finite_model_of(env) -> FiniteModel:
    """The exact :class:`FiniteModel` of a deep-sea-treasure or resource-gathering world made
    by ``make_env`` (integer grid read as one index).

    States: the grid positions reachable from the start, plus one absorbing end state
    (zero reward). Observation of a state: its row-major grid index (the end state shows
    the start's index; nothing follows it). Horizon: the world's ``TimeLimit`` (100).
    """
    world = env.unwrapped
    kind = type(world).__name__
    if kind not in _DYNAMICS:
        raise ValueError(f"no finite model for {kind}")
    grid = grid_info(env)
    if grid is None:
        raise ValueError("the world must be made with its grid read as one index (make_env's default)")
    start, step = _DYNAMICS[kind](world)
    index = {start: 0}
    order, edges = [start], {}
    queue = deque([start])
    while queue:
        s = queue.popleft()
        for a in range(env.action_space.n):
            edges[s, a] = step(s, a)
            for _, nxt, _ in edges[s, a]:
                if nxt is not None and nxt not in index:
                    index[nxt] = len(order)
                    order.append(nxt)
                    queue.append(nxt)
    n, end = len(order) + 1, len(order)
    n_actions, k = env.action_space.n, len(reward_sources(env))
    transitions = np.zeros((n, n_actions, n))
    rewards = np.zeros((n, n_actions, n, k))
    transitions[end, :, end] = 1.0
    for (s, a), outcomes in edges.items():
        i = index[s]
        for p, nxt, r in outcomes:
            j = end if nxt is None else index[nxt]
            transitions[i, a, j] += p
            rewards[i, a, j] = r
    obs_index = encode_grid(np.array(order), grid["shape"], grid["low"])
    observations = np.zeros((n, int(np.prod(grid["shape"]))))
    observations[np.arange(len(order)), obs_index] = 1.0
    observations[end, obs_index[0]] = 1.0
    initial = np.zeros(n)
    initial[0] = 1.0
    return FiniteModel(initial, transitions, observations, rewards, int(env.spec.max_episode_steps),
                       tuple(reward_sources(env)), tuple(map(str, order)) + ("end",))


# --------------------------------------------------------------------------- explorers
def route_explorer(env, model: FiniteModel, route: str, p: float) -> TabularPolicy:
    """A tabular policy that follows ``route`` (a string of U/D/L/R) with probability ``p``
    and takes each other action with probability (1 - p)/3.

    On the route's states it takes the route's move; anywhere else, the move that
    brings it closest (fewest moves, surviving every enemy) back to a state of the route.
    """
    n_states, n_actions = model.n_states, model.n_actions
    likely = model.transitions.argmax(axis=2)  # the surviving outcome of each move
    s = int(model.initial.argmax())
    move = {}
    for ch in route:
        if s in move:
            raise ValueError(f"route {route!r} visits state {model.state_names[s]} twice")
        move[s] = MOVES[ch]
        s = int(likely[s, MOVES[ch]])
    dist = np.full(n_states, np.inf)
    for s in move:
        dist[s] = 0
    for _ in range(n_states):  # Bellman-Ford on unit costs: distance back to the route
        best = 1 + dist[likely].min(axis=1)
        changed = best < dist
        if not changed.any():
            break
        dist = np.where(changed, best, dist)
    obs = model.observations.argmax(axis=1)
    probs = np.full((model.n_observations, n_actions), 1.0 / n_actions)
    for s in range(n_states - 1):  # the last state is the end state
        a = move.get(s)
        if a is None:
            a = int(np.argmin(dist[likely[s]])) if np.isfinite(dist[s]) else 0
        probs[obs[s]] = (1.0 - p) / (n_actions - 1)
        probs[obs[s], a] = p
    return TabularPolicy(probs)


# --------------------------------------------------------------------------- exact fronts
def deterministic_front(model: FiniteModel) -> np.ndarray:
    """The Pareto front of a deterministic world whose trials end on a rewarded move:
    for each such move, its reward with the time source replaced by −(fewest steps to
    make it) (breadth-first from the start). Used to check deep-sea-treasure's known front."""
    likely = model.transitions.argmax(axis=2)
    end = model.n_states - 1
    steps = np.full(model.n_states, -1)
    steps[int(model.initial.argmax())] = 0
    queue = deque([int(model.initial.argmax())])
    points = []
    while queue:
        s = queue.popleft()
        for a in range(model.n_actions):
            t = int(likely[s, a])
            if t == end:
                r = model.rewards[s, a, t].copy()
                r[-1] = -(steps[s] + 1)
                points.append(r)
            elif steps[t] < 0:
                steps[t] = steps[s] + 1
                queue.append(t)
    from isreplay.multi import pareto_mask

    pts = np.unique(np.array(points), axis=0)
    return pts[pareto_mask(pts)]


def best_values(model: FiniteModel) -> np.ndarray:
    """Each source's largest expected return over all policies (finite-horizon dynamic
    programming on the model, one source at a time): the ideal point."""
    out = np.empty(model.n_sources)
    expected = model.expected_rewards()  # [S, A, K]
    for k in range(model.n_sources):
        v = np.zeros(model.n_states)
        for _ in range(model.horizon):
            v = (expected[:, :, k] + model.transitions @ v).max(axis=1)
        out[k] = float(model.initial @ v)
    return out


# --------------------------------------------------------------------------- settings
#: Controlled search: θ = THETA_TRIALS / n, so every chosen policy rests on ESS ≥ n / THETA_TRIALS.
THETA_TRIALS = 15.0
#: An explorer takes its route's move with this probability.
ROUTE_PROBABILITY = 0.95
#: A known point counts as recovered at an additive ε of this share of each source's span,
#: from the reference point to the best known value (deep-sea-treasure: 1.2 treasure, 1.2 steps).
RECOVER_TOL = 0.05


@dataclass(frozen=True)
class WorldSetup:
    key: str
    env_id: str
    routes: dict
    reference: tuple
    bounded: tuple  # (maximise, sweep) pairs
    n_weights: int  # settings per axis of the weight sweeps (sum and joint)


def setups(quick: bool) -> dict[str, WorldSetup]:
    if quick:
        return {
            "dst": WorldSetup("dst", DST, DST_ROUTES, (0.0, -25.0), (("treasure", "time>=-25:-1:13"),), 11),
            "rg": WorldSetup("rg", RG, RG_ROUTES, (-1.0, -0.1, -0.1), (("gold", "enemy>=-0.2:-0.01:3"),), 3),
        }
    return {
        "dst": WorldSetup("dst", DST, DST_ROUTES, (0.0, -25.0), (("treasure", "time>=-25:-1:25"),), 21),
        "rg": WorldSetup("rg", RG, RG_ROUTES, (-1.0, -0.1, -0.1),
                         (("gold", "enemy>=-0.2:-0.01:5"), ("diamond", "enemy>=-0.2:-0.01:5")), 4),
    }


# --------------------------------------------------------------------------- the store
def build_store(setup: WorldSetup, env, model: FiniteModel, store: Path, per_route: int, seed: int,
                p: float = ROUTE_PROBABILITY) -> list[dict]:
    """Logged exploration: ``per_route`` trials of each route's explorer (its move with
    probability ``p``; seeds ``seed·10⁶ + 1000·k + i``), appended through ``simulate_to_store``."""
    from isreplay.api import simulate_to_store
    from isreplay.exact import exact_returns

    rows = []
    for k, (name, route) in enumerate(setup.routes.items()):
        pol = route_explorer(env, model, route, p)
        res = simulate_to_store(setup.env_id, pol, per_route, store, seed=seed * 1_000_000 + 1000 * k)
        rows.append({"route": name, "moves": route, "trials": per_route,
                     "exact": exact_returns(model, pol).tolist(),
                     "mean_return": list(res["mean_return"].values())})
    return rows


# --------------------------------------------------------------------------- methods
def _mc_judge(env, sources, trials: int, seed: int):
    from isreplay.evaluate import evaluate_policy

    def judge(pol):
        r = evaluate_policy(env, pol, trials, seed=seed)["sources"]
        return np.array([r[n]["value"] for n in sources]), np.array([r[n]["stderr"] for n in sources])

    return judge


def weight_sweep_k(store: Path, env, method: str, weights: np.ndarray, theta: float | None, trials: int,
                   seed: int, reference) -> object:
    """A weight sweep over any number of sources: ``frontier_from_store``'s weight sweep
    (which takes exactly two) by way of :func:`isreplay.frontier.sweep`."""
    from isreplay.api import policy_template
    from isreplay.frontier import sweep
    from isreplay.store import Store

    s = Store.open(store)
    data = s.load()
    template, _ = policy_template("tabular", s.info)
    settings = [{"method": method, "weights": [float(v) for v in w], "bounds": ()} for w in weights]
    return sweep(data, template, settings, _mc_judge(env, s.info.sources, trials, seed),
                 judge_name=f"evaluate ({trials} trials)", reference=reference, theta_max=theta)


def run_method(name: str, setup: WorldSetup, store: Path, env, theta: float | None, trials: int, seed: int) -> list:
    """The frontiers of one method (several sweeps for the bounded method on three sources)."""
    from isreplay.api import frontier_from_store
    from isreplay.frontier import simplex_weights

    common = dict(judge="evaluate", trials=trials, seed=seed, reference=setup.reference, theta=theta)
    k = len(setup.reference)
    if name in ("bounded", "bounded (no θ)"):
        return [frontier_from_store(store, "tabular", sweep_constraint=sw, maximize=mx, **common)
                for mx, sw in setup.bounded]
    method = "sum" if name == "weighted sum" else "joint"
    if k == 2:
        return [frontier_from_store(store, "tabular", sweep_weights=setup.n_weights, method=method, **common)]
    return [weight_sweep_k(store, env, method, simplex_weights(k, setup.n_weights), theta, trials, seed,
                           setup.reference)]


METHODS = ("bounded", "bounded (no θ)", "weighted sum", "joint")


def judge_exactly(fronts: list, model: FiniteModel) -> list[dict]:
    """Every point of ``fronts`` with its exact value added."""
    from isreplay.exact import exact_returns
    from isreplay.policies import policy_from_spec

    rows = []
    for front in fronts:
        for p in front.points:
            pol = policy_from_spec(p.policy)
            w = p.setting.get("weights")
            rows.append({
                "label": p.label if w is None else "w " + "/".join(f"{v:.2f}" for v in w),
                "estimate": [p.estimate[s] for s in front.sources],
                "mc": [p.judged[s] for s in front.sources],
                "mc_stderr": [p.judged_stderr[s] for s in front.sources] if p.judged_stderr else None,
                "exact": exact_returns(model, pol).tolist(),
                "mean_weight": p.mean_weight,
                "feasible": p.feasible,
                "policy": p.policy,
            })
    return rows


def score(rows: list[dict], known: np.ndarray, reference) -> dict:
    """Hypervolumes (exact and Monte Carlo judgements), recovered known points, dominance."""
    from isreplay.frontier import epsilon_shortfall
    from isreplay.multi import hypervolume, pareto_mask

    ref = np.asarray(reference, float)
    exact = np.array([r["exact"] for r in rows])
    mc = np.array([r["mc"] for r in rows])
    for r, keep in zip(rows, pareto_mask(exact)):
        r["dominated"] = not bool(keep)
    gaps = epsilon_shortfall(exact, known, scale=known.max(axis=0) - ref)
    return {
        "hypervolume": hypervolume(exact, ref),
        "hypervolume_mc": hypervolume(mc, ref),
        "shortfall": gaps.tolist(),
        "recovered": [bool(g <= RECOVER_TOL) for g in gaps],
    }


# --------------------------------------------------------------------------- output
def _vec(v, spec=".3f") -> str:
    return "(" + ", ".join(format(x, spec) for x in v) + ")"


def format_world(w: dict) -> list[str]:
    lines = [f"== {w['env_id']}: sources {', '.join(w['sources'])}; store {w['n_trials']} trials "
             f"({w['per_route']} per route, {len(w['explorers'])} routes); θ = {w['theta']:.4g}; "
             f"reference {_vec(w['reference'], 'g')}"]
    lines.append(f"   known front (pareto_front(gamma=1.0)): {', '.join(_vec(q, 'g') for q in w['known'])}")
    lines.append(f"   {w['front_check']}")
    for m in w["methods"]:
        lines.append(f"-- {m['method']} ({m['seconds']:.1f} s)")
        lines.append(f"   {'setting':<26} {'estimate':>24} {'evaluate (MC)':>24} {'exact':>24} {'w̄':>7}")
        for r in m["points"]:
            lines.append(f"   {r['label'][:26]:<26} {_vec(r['estimate']):>24} {_vec(r['mc']):>24} "
                         f"{_vec(r['exact']):>24} {r['mean_weight']:7.3g}" + ("  dominated" if r["dominated"] else ""))
        got = [i for i, ok in enumerate(m["recovered"]) if ok]
        lines.append(f"   recovers {len(got)}/{len(w['known'])} known points (ε <= {RECOVER_TOL:.0%}): "
                     f"{', '.join(_vec(w['known'][i], 'g') for i in got) or 'none'}")
        lines.append("   ε by known point: " + ", ".join(f"{g:.1%}" for g in m["shortfall"]))
    lines.append(f"   {'method':<16} {'points':>6} {'recovered':>9} {'HV':>9} {'HV (MC)':>9} {'known HV':>9} "
                 f"{'ratio':>7} {'hull HV':>9} {'/hull':>7}")
    for m in w["methods"]:
        lines.append(f"   {m['method']:<16} {len(m['points']):>6} {sum(m['recovered']):>5}/{len(w['known']):<3} "
                     f"{m['hypervolume']:9.4g} {m['hypervolume_mc']:9.4g} {w['known_hv']:9.4g} "
                     f"{m['hypervolume'] / w['known_hv']:7.1%} {w['hull_hv']:9.4g} {m['hypervolume'] / w['hull_hv']:7.1%}")
    if w.get("true_front") is not None:
        lines.append(f"   true front (exact model, no discounting): {', '.join(_vec(q, 'g') for q in w['true_front'])}, "
                     f"HV {w['true_hv']:.4g}")
    return lines


def plot(worlds: list[dict], path: Path) -> Path:
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    fig = Figure(figsize=(6.0 * len(worlds), 5.0), layout="constrained")
    axes = fig.subplots(1, len(worlds), squeeze=False)[0]
    for ax, w in zip(axes, worlds):
        known = np.array(w["known"])
        if len(w["sources"]) == 2:
            x, y = (lambda a: a[:, 1]), (lambda a: a[:, 0])
            ax.set_xlabel(w["sources"][1])
            ax.set_ylabel(w["sources"][0])
            order = np.argsort(known[:, 1])
            ax.step(known[order, 1], known[order, 0], where="pre", color="0.3", label="known front")
            ax.plot(known[order, 1], known[order, 0], ":", color="0.5", label="its convex hull")
        else:
            x, y = (lambda a: a[:, 0]), (lambda a: a[:, 1] + a[:, 2])
            ax.set_xlabel(w["sources"][0])
            ax.set_ylabel(f"{w['sources'][1]} + {w['sources'][2]}")
            if w.get("true_front") is not None:
                tf = np.array(w["true_front"])
                ax.scatter(x(tf), y(tf), marker="*", s=200, color="gold", edgecolor="k", label="true front", zorder=4)
        ax.scatter(x(known), y(known), marker="s", s=50, facecolor="none", edgecolor="k", label="known points", zorder=3)
        for i, m in enumerate(w["methods"]):
            pts = np.array([r["exact"] for r in m["points"]])
            ax.scatter(x(pts), y(pts), s=22, color=f"C{i}", alpha=0.8,
                       label=f"{m['method']} (HV {m['hypervolume'] / w['known_hv']:.0%} of known)")
        ax.set_title(f"{w['env_id'].split(':')[-1]}: exact values of the chosen policies", fontsize=10)
        ax.legend(fontsize=7)
    FigureCanvasAgg(fig)
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=110)
    return path


# --------------------------------------------------------------------------- main
def parse_args(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--quick", action="store_true", help="fewer trials per route and coarser sweeps")
    ap.add_argument("--worlds", nargs="+", choices=("dst", "rg"), default=["dst", "rg"])
    ap.add_argument("--per-route", type=int, default=None,
                    help="trials per route explorer (default 100; --quick: 50 deep-sea-treasure, 30 resource-gathering)")
    ap.add_argument("--eval-trials", type=int, default=None, help="Monte Carlo trials per point (default 1000; --quick 200)")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--route-probability", type=float, default=ROUTE_PROBABILITY,
                    help=f"probability of an explorer's route move (default {ROUTE_PROBABILITY})")
    ap.add_argument("--theta-trials", type=float, default=THETA_TRIALS,
                    help=f"controlled search θ = this / trials in the store (default {THETA_TRIALS:g})")
    ap.add_argument("--methods", nargs="+", choices=METHODS, default=list(METHODS))
    ap.add_argument("--out", type=Path, default=DEFAULT_OUT)
    ap.add_argument("--json", action="store_true", help="print the JSON summary instead of the tables")
    a = ap.parse_args(argv)
    if a.eval_trials is None:
        a.eval_trials = 200 if a.quick else 1000
    return a


def run_world(setup: WorldSetup, a, workdir: Path) -> dict:
    from isreplay.frontier import convex_hull_hypervolume
    from isreplay.multi import hypervolume
    from isreplay.worlds import make_env

    env = make_env(setup.env_id)
    model = finite_model_of(env)
    sources = list(reward_sources(env))
    known = np.array(env.unwrapped.pareto_front(gamma=1.0), dtype=float)
    known = known[np.lexsort(known.T[::-1])]
    per_route = a.per_route or ((50 if setup.key == "dst" else 30) if a.quick else 100)
    store = workdir / f"{setup.key}-store"
    t0 = time.perf_counter()
    explorers = build_store(setup, env, model, store, per_route, a.seed, a.route_probability)
    n_trials = per_route * len(setup.routes)
    theta = a.theta_trials / n_trials
    ref = np.asarray(setup.reference, float)
    w = {"key": setup.key, "env_id": setup.env_id, "sources": sources, "reference": list(setup.reference),
         "per_route": per_route, "n_trials": n_trials, "theta": theta, "explorers": explorers,
         "store_seconds": time.perf_counter() - t0, "known": known.tolist(),
         "known_hv": hypervolume(known, ref), "hull_hv": convex_hull_hypervolume(known, ref), "methods": []}
    if setup.key == "dst":
        front = deterministic_front(model)
        same = len(front) == len(known) and np.allclose(front[np.lexsort(front.T[::-1])], known, atol=1e-5)
        w["front_check"] = (f"breadth-first search on the exact model: {len(front)} Pareto points, "
                            f"{'the same as' if same else 'NOT the same as'} the known front")
        w["true_front"] = None
    else:
        ideal = best_values(model)
        from isreplay.exact import exact_returns

        safe = exact_returns(model, route_explorer(env, model, setup.routes["both-safe"], 1.0))
        w["true_front"] = [safe.tolist()] if np.allclose(safe, ideal) else None
        w["true_hv"] = hypervolume(safe[None, :], ref)
        w["front_check"] = (f"dynamic programming on the exact model: best {', '.join(sources)} = {_vec(ideal, 'g')}; "
                            f"the route 'both-safe' reaches {_vec(safe, 'g')}"
                            + (" = the ideal point, so the undiscounted front is that one point, which dominates "
                               "every known point" if w["true_front"] else ""))
    for name in a.methods:
        t = time.perf_counter()
        fronts = run_method(name, setup, store, env, None if name == "bounded (no θ)" else theta,
                            a.eval_trials, a.seed)
        rows = judge_exactly(fronts, model)
        w["methods"].append({"method": name, "seconds": time.perf_counter() - t, "points": rows,
                             **score(rows, known, ref)})
    return w


def main(argv=None) -> dict:
    a = parse_args(argv)
    warnings.filterwarnings("ignore", message=r".*(precision lowered by casting|reward returned by `step\(\)`)")
    t0 = time.perf_counter()
    conf = setups(a.quick)
    worlds = []
    with tempfile.TemporaryDirectory(prefix="isreplay-mo-") as tmp:
        for key in a.worlds:
            worlds.append(run_world(conf[key], a, Path(tmp)))
    wall = time.perf_counter() - t0
    claims = {}
    dst = next((w for w in worlds if w["key"] == "dst"), None)
    if dst is not None:
        b = next((m for m in dst["methods"] if m["method"] == "bounded"), None)
        if b is not None:
            ratio = b["hypervolume"] / dst["known_hv"]
            claims["dst_bounded_hv_ratio"] = ratio
            claims["dst_bounded_hv_ratio_at_least_0.9"] = bool(ratio >= 0.9)
    for w in worlds:
        for m in w["methods"]:
            for r in m["points"]:
                r.pop("policy")  # keep the JSON small; the settings regenerate them
    png = plot(worlds, a.out / "mo_gymnasium.png")
    summary = {"settings": vars(a) | {"out": str(a.out)}, "recover_tol": RECOVER_TOL, "worlds": worlds, "claims": claims,
               "wall": wall, "png": str(png)}
    a.out.mkdir(parents=True, exist_ok=True)
    (a.out / "mo_gymnasium.json").write_text(json.dumps(summary, indent=1, default=float) + "\n")
    if a.json:
        print(json.dumps(summary, indent=1, default=float))
        return summary
    for w in worlds:
        print("\n".join(format_world(w)))
        print()
    if "dst_bounded_hv_ratio" in claims:
        print(f"claim: the bounded frontier reaches >= 90% of deep-sea-treasure's known hypervolume: "
              f"{claims['dst_bounded_hv_ratio']:.1%} ({'met' if claims['dst_bounded_hv_ratio_at_least_0.9'] else 'NOT met'})")
    print(f"run time {wall:.1f} s; wrote {png} and {a.out / 'mo_gymnasium.json'}")
    return summary


if __name__ == "__main__":
    main()
