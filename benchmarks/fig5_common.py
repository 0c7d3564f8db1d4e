"""Shared pieces of the chapter-5 benchmarks (the market-maker worlds, shared/worlds.md).

One learning run is what ``isreplay learn`` does (set up as ``isreplay.api.learn_in_env``
does, run by ``isreplay.learn.learn`` on the whole-history normalised estimate of eq.
2.1) from an empty store in a temporary folder (in ``/dev/shm`` when it exists: the
store's fsyncs then cost nothing, the learning is the same), with θ = 0.03
and the stopping rule of thesis §5.2.3 (20 stable trials) as the thesis ran it; its
``--out`` policy (the final choice on the whole store) is judged exactly by the market
chain (``isreplay.worlds.market_exact``). Runs are spread over at most two processes.

The four policy classes of §5.2.3:

* ``table``: a reactive table on the clipped imbalance (7 × 3);
* ``boltzmann``: a Boltzmann policy on the imbalance with the four features of §5.2.3
  (``market``: 1 and the imbalance for "lower", 1 and the imbalance for "raise");
* ``fsc2``, ``fsc3``: finite-state controllers with 2 or 3 memory states on the raw
  orders (``observation="orders"``).
"""

from __future__ import annotations

import os

for _var in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS", "NUMEXPR_NUM_THREADS"):
    os.environ.setdefault(_var, "1")

import tempfile
import time
import warnings
from concurrent.futures import ProcessPoolExecutor, as_completed
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any, Callable, Sequence

import numpy as np

MARKET = "isreplay/Market-v0"
SPREAD = "isreplay/MarketSpread-v0"
MAX_WORKERS = 2
THETA = 0.03
STABLE_WINDOW = 20
NOISES = tuple(round(0.1 * i, 1) for i in range(16))
#: class name → (policy class, memory states, observation of the basic world)
CLASSES: dict[str, tuple[str, int | None, str]] = {
    "table": ("tabular", None, "imbalance"),
    "boltzmann": ("boltzmann", None, "imbalance"),
    "fsc2": ("fsc", 2, "orders"),
    "fsc3": ("fsc", 3, "orders"),
}


def scratch_dir() -> str | None:
    """``/dev/shm`` where it exists and is writable (no disk syncs), else the default."""
    return "/dev/shm" if os.path.isdir("/dev/shm") and os.access("/dev/shm", os.W_OK) else None


@dataclass(frozen=True)
class Job:
    cls: str
    noise: float
    seed: int
    trials: int
    theta: float | None = THETA
    stable: int | None = STABLE_WINDOW
    curve_every: int = 0  # record the exact profit of the policy used every k trials (0: none)
    init: str = "cli"  # "cli": the CLI's first policy (uniform; random for controllers); "hold": see hold_start
    keep_at: tuple[int, ...] = ()  # keep the specs of the policies that ran these trials (and the last)


@dataclass
class Run:
    job: Job
    policy: dict  # the --out policy (the final choice)
    exact: float  # its exact expected profit
    std: float  # the sd of its daily profit
    n_trials: int
    stopped_stable: bool
    estimate: float | None
    seconds: float
    curve: dict[int, float] = field(default_factory=dict)  # trial -> exact profit of the policy used
    returns: list[float] = field(default_factory=list)
    kept: dict[int, dict] = field(default_factory=dict)  # trial -> spec of the policy that ran it


def judge(policy: Any, noise: float, observation: str) -> tuple[float, float]:
    """Exact expected profit and sd of a day (the market chain, truncation error < 1e-6)."""
    from isreplay.worlds.market_exact import market_exact

    ex = market_exact(policy, noise, observation=observation)
    return ex.profit, ex.std


#: The probability of each move in a "hold" start: the search's floor (1e-3) for a table,
#: a logit of -7 (about 9e-4) for the Boltzmann features.
HOLD_LOGIT = -7.0


def hold_start(cls: str, seed: int) -> Any:
    """A first policy that holds its quote (fig 5.2's baseline), moving it only with the
    floor probability: a table at the floor, Boltzmann weights (−7, 0, −7, 0), or a
    controller that holds in every memory state with the CLI's random memory moves."""
    from isreplay.policies import BoltzmannPolicy, FSCPolicy, TabularPolicy
    from isreplay.policies.base import DEFAULT_FLOOR

    policy_class, memory, observation = CLASSES[cls]
    n_obs = 7 if observation == "imbalance" else 3
    hold = np.array([DEFAULT_FLOOR, 1.0 - 2 * DEFAULT_FLOOR, DEFAULT_FLOOR])
    if policy_class == "tabular":
        return TabularPolicy(np.tile(hold, (n_obs, 1)))
    if policy_class == "boltzmann":
        from isreplay.policies.features import MARKET

        return BoltzmannPolicy([HOLD_LOGIT, 0.0, HOLD_LOGIT, 0.0], "market", MARKET.weight_bound)
    rand = FSCPolicy.random(n_obs, 3, memory, np.random.default_rng(seed))
    return FSCPolicy(np.tile(hold, (n_obs, memory, 1)), rand.memory_probs, rand.initial_memory)


def whole_history_options() -> dict:
    """``learn``'s options that keep its search on the whole-history normalised estimate
    (thesis eq. 2.1, what chapter 5 used). With the profit paid only at the close, the
    per-decision estimate equals it, but costs a prefix likelihood for every step."""
    import inspect

    from isreplay.learn import learn

    return {"per_decision": False} if "per_decision" in inspect.signature(learn).parameters else {}


def learn_run(env_id: str, env_kwargs: dict, policy_class: str, n_trials: int, *, memory_states=None, theta=THETA,
              seed: int = 0, until_stable=STABLE_WINDOW, init=None, progress=None):
    """``isreplay learn ENV --policy-class C --theta θ --until-stable --trials N --seed S``
    from an empty store, as ``isreplay.api.learn_in_env`` sets it up (the class's
    template; a random first controller), through
    :func:`isreplay.learn.learn` on the whole-history estimate
    (:func:`whole_history_options`). Returns the :class:`~isreplay.learn.LearnResult`;
    its ``best`` is what ``--out`` writes."""
    from isreplay.api import MEMORY_CLASSES, policy_template, store_info_for_env
    from isreplay.learn import learn
    from isreplay.store import Store
    from isreplay.worlds import make_env

    env = make_env(env_id, env_kwargs)
    with tempfile.TemporaryDirectory(prefix="isreplay-fig5-", dir=scratch_dir()) as tmp:
        store = Store.create(Path(tmp) / "store", store_info_for_env(env, env_id, env_kwargs, None))
        template, sampler = policy_template(policy_class, store.info, memory_states, None)
        if init is None and policy_class in MEMORY_CLASSES:
            init = sampler(np.random.default_rng(seed))
        # no random_policy: learn would draw a random policy for trial 2 (one stored return is
        # "flat"), and a random table loses ~570 a day here; the market's returns are never all equal
        return learn(env, store, template, n_trials, theta_max=theta, seed=seed, init=init,
                     until_stable=until_stable, progress=progress, **whole_history_options())


def run_job(job: Job) -> Run:
    """One learning run from an empty store (:func:`learn_run`), judged exactly."""
    warnings.simplefilter("ignore")
    policy_class, memory, observation = CLASSES[job.cls]
    t0 = time.perf_counter()
    iterations = []
    result = learn_run(MARKET, {"noise": job.noise, "observation": observation}, policy_class, job.trials,
                       memory_states=memory, theta=job.theta, seed=job.seed, until_stable=job.stable,
                       init=hold_start(job.cls, job.seed) if job.init == "hold" else None,
                       progress=iterations.append)
    seconds = time.perf_counter() - t0
    exact, std = judge(result.best, job.noise, observation)
    curve = {}
    if job.curve_every:
        for it in iterations:
            if it.trial_number % job.curve_every == 0 or it.trial_number == 1:
                curve[it.trial_number] = judge(it.policy, job.noise, observation)[0]
    kept = {it.trial_number: it.policy.to_spec() for it in iterations
            if it.trial_number in job.keep_at or it is iterations[-1]} if job.keep_at else {}
    return Run(job, result.best.to_spec(), exact, std, result.n_trials, result.stopped_stable,
               result.best_estimate, seconds, curve, [float(it.returns[0]) for it in iterations], kept)


def run_all(jobs: Sequence[Job], workers: int = MAX_WORKERS, fn: Callable = run_job,
            note: Callable[[Any], None] | None = None, cost: Callable[[Job], float] | None = None) -> list:
    """``fn`` over ``jobs`` in at most :data:`MAX_WORKERS` processes (costliest first); results in job order."""
    workers = max(1, min(int(workers), MAX_WORKERS, len(jobs)))
    out: list = [None] * len(jobs)
    if workers == 1:
        for i, j in enumerate(jobs):
            out[i] = fn(j)
            if note:
                note(out[i])
        return out
    order = sorted(range(len(jobs)), key=lambda i: -(cost(jobs[i]) if cost else 0.0))
    with ProcessPoolExecutor(max_workers=workers) as pool:
        futs = {pool.submit(fn, jobs[i]): i for i in order}
        for f in as_completed(futs):
            out[futs[f]] = f.result()
            if note:
                note(out[futs[f]])
    return out


def job_cost(job: Job) -> float:
    """A rough relative cost, to start the slow runs first (controllers cost ~20x a table)."""
    per = {"table": 1.0, "boltzmann": 1.0, "fsc2": 15.0, "fsc3": 20.0}.get(job.cls, 1.0)
    return per * job.trials


def best_thresholds(noises: Sequence[float]) -> dict[float, tuple[str, float]]:
    """The best of thresholds 1, 2, 3 at each noise, with its exact profit (the bound of fig 5.1)."""
    from isreplay.worlds.market import threshold_policy
    from isreplay.worlds.market_exact import market_exact

    out = {}
    for n in noises:
        vals = {k: market_exact(threshold_policy(k), n).profit for k in (1, 2, 3)}
        k = max(vals, key=vals.get)
        out[n] = (f"k={k}", vals[k])
    return out


def floored_softmax(logits: np.ndarray, floor: float = 1e-3) -> np.ndarray:
    """Each row of ``logits`` [X, A] as a distribution (1 − A·floor)·softmax + floor: every
    probability at least ``floor`` (the search's floor by default) and smooth in the logits."""
    e = np.exp(logits - logits.max(axis=1, keepdims=True))
    return (1 - logits.shape[1] * floor) * e / e.sum(axis=1, keepdims=True) + floor


def table_label(probs: np.ndarray) -> str:
    """A market table's most likely action per imbalance −3 … 3: L / H / R (lower, hold, raise)."""
    return " ".join("LHR"[a] for a in np.asarray(probs).reshape(-1, 3).argmax(axis=1))


def add_gaps(runs: Sequence[dict], value: str) -> None:
    """Give each run (a dict with ``noise`` and the exact profit under ``value``) its noise's
    best threshold (``best_threshold``, ``best_profit``) and its ``gap`` below it."""
    best = best_thresholds(sorted({r["noise"] for r in runs}))
    for r in runs:
        r["best_threshold"], r["best_profit"] = best[r["noise"]]
        r["gap"] = r["best_profit"] - r[value]


def policy_of(spec: dict | str) -> Any:
    """A policy from its spec, or from the spec's JSON text (full precision, as
    :func:`run_record` keeps it). A spec whose numbers were rounded (the benchmarks'
    JSON keeps 6 digits) has its distributions renormalised first."""
    import json

    from isreplay.policies import policy_from_spec

    if isinstance(spec, str):
        return policy_from_spec(json.loads(spec))
    spec = dict(spec)
    for key in ("probs", "action_probs", "memory_probs", "initial_memory"):
        if key in spec:
            a = np.asarray(spec[key], dtype=float)
            spec[key] = (a / a.sum(axis=-1, keepdims=True)).tolist()
    return policy_from_spec(spec)


def run_record(r: Run) -> dict:
    """The JSON form of a run; ``policy_json`` is the policy's spec as JSON text, so that
    its numbers keep every digit through the benchmarks' rounding JSON writer."""
    import json

    d = asdict(r)
    d["job"] = asdict(r.job)
    d["policy_json"] = json.dumps(r.policy)
    return d


def save_figure(fig, path: Path) -> None:
    """Lay out ``fig`` and save it as a PNG at ``path`` (its folder made if needed)."""
    from matplotlib.backends.backend_agg import FigureCanvasAgg

    fig.tight_layout()
    Path(path).parent.mkdir(parents=True, exist_ok=True)
    FigureCanvasAgg(fig)
    fig.savefig(path, dpi=110)
