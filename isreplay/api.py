"""High-level operations on paths, shared by the CLI and Python users.

Each function takes paths and plain values, returns plain data (dicts or result
objects) and raises :class:`isreplay.errors.IsReplayError` subclasses on bad input.
"""

from __future__ import annotations

import dataclasses
import os
import tempfile
from pathlib import Path
from typing import Callable, Sequence

import numpy as np

from isreplay.errors import IsReplayError, PolicyError, StoreError
from isreplay.estimators import Estimate, MixtureEstimator, ReplayData
from isreplay.policies import Policy, load_policy
from isreplay.simulate import Interrupted, iter_trial_batches, iter_trials, vector_rollout
from isreplay.store import SpaceInfo, Store, StoreInfo, policy_id_for

#: trials written per atomic file by :func:`simulate_to_store` when they run one by one.
TRIALS_PER_FILE = 1_000
#: How :func:`simulate_to_store` runs trials: vectorised where it can, or as asked.
SIMULATE_METHODS = ("auto", "vectorized", "env")
#: Seeds are stored in the trials' 64-bit signed ``seed`` column.
SEED_MAX = 2**63 - 1
#: The most memory states an fsc policy may have (``--memory-states``): the search's
#: cost grows with their square, and the thesis uses 2 to 4.
MAX_MEMORY_STATES = 256
#: The most parameters a searched policy class may have (checked before allocating).
MAX_TEMPLATE_PARAMS = 10_000_000


def check_seed(seed: int | None, n_trials: int, stride: int = 1) -> None:
    """Raise ``ValueError`` unless ``seed`` is in [0, 2⁶³) and every trial seed derived
    from it (trial k gets ``seed · stride + k``, k < ``n_trials``) fits the 64-bit
    ``seed`` column. Checked before anything is written."""
    if seed is None:
        return
    if isinstance(seed, bool) or not isinstance(seed, (int, np.integer)) or not 0 <= seed <= SEED_MAX:
        raise ValueError(f"Expect `seed` to be an integer from 0 to 2^63 - 1, actually: {seed!r}")
    top = (SEED_MAX - max(n_trials - 1, 0)) // stride
    if seed > top:
        raise ValueError(f"Expect `seed` at most {top} (trial seeds seed·{stride} + k for {n_trials} trials must "
                         f"fit in 64 bits), actually: {seed}")


def check_out_path(out: str | Path, option: str = "--out") -> None:
    """Raise :class:`IsReplayError` unless a file can be written at ``out``: not a
    directory, in a directory that exists and can be written. Long commands check
    this before their work, so that a bad ``--out`` fails at once, not at the end."""
    out = Path(out)
    if out.is_dir():
        raise IsReplayError(f"{option} {out}: is a directory")
    parent = out.parent
    if not parent.is_dir():
        raise IsReplayError(f"{option} {out}: directory {parent} does not exist")
    try:
        if out.exists():
            with open(out, "r+b"):  # writable, and left as it is
                pass
        else:
            fd, tmp = tempfile.mkstemp(prefix=".", suffix=".probe", dir=parent)
            os.close(fd)
            os.unlink(tmp)
    except OSError as e:
        raise IsReplayError(f"{option} {out}: cannot write ({_reason(e)})") from None


def _reason(e: OSError) -> str:
    if e.strerror:
        return e.strerror
    text = str(e).strip()
    return text.splitlines()[0] if text else type(e).__name__


def _check_writable(s: Store) -> None:
    """Raise :class:`StoreError` unless files can be created in the store (not read-only)."""
    for d in (s.trials_dir, s.policies_dir):
        try:
            fd, tmp = tempfile.mkstemp(prefix=".", suffix=".probe", dir=d)
            os.close(fd)
            os.unlink(tmp)
        except OSError as e:
            raise StoreError(f"{d}: cannot write to the store ({_reason(e)})") from None


def _save_out(policy: Policy, out: str | Path) -> None:
    from isreplay.policies import save_policy

    try:
        save_policy(policy, out)
    except OSError as e:
        raise IsReplayError(f"--out {out}: cannot write ({_reason(e)})") from None


def _policy_arg(policy: Policy | str | Path, default_features: str | None = None) -> Policy:
    if isinstance(policy, Policy):
        return policy
    return load_policy(policy, default_features=default_features)


def store_info_for_env(env, env_id: str | None, env_kwargs: dict | None, external_memory: int | None) -> StoreInfo:
    """The ``store.json`` description of trials gathered in ``env``."""
    from isreplay.worlds import grid_info, reward_sources

    return StoreInfo(
        sources=tuple(reward_sources(env)),
        observation_space=SpaceInfo.from_gym(env.observation_space, grid=grid_info(env)),
        action_space=SpaceInfo.from_gym(env.action_space),
        world_id=env_id,
        world_kwargs=dict(env_kwargs or {}),
        external_memory=external_memory,
        default_features=getattr(env.unwrapped, "default_features", None),
    )


def _store_grid(info: StoreInfo) -> str:
    """How a store read an integer-grid observation (``make_env``'s ``grid``): one
    discrete index, or the world's own box coordinates."""
    return "discrete" if info.observation_space.discrete else "box"


def _check_fits(policy: Policy, env) -> None:
    info = store_info_for_env(env, None, None, None)
    obs = info.observation_space
    policy.check_spaces(obs.n if obs.discrete else None, info.action_space.n)


def simulate_to_store(
    env_id: str,
    policy: Policy | str | Path,
    n_trials: int,
    store: str | Path,
    seed: int | None = None,
    env_kwargs: dict | None = None,
    external_memory: int | None = None,
    progress: Callable[[int], None] | None = None,
    grid: str = "discrete",
    method: str = "auto",
) -> dict:
    """Run ``policy`` for ``n_trials`` in a world and append the trials to ``store``.

    ``grid``: how an integer-grid observation is read (``make_env``): ``discrete`` (one
    row-major index, the shape in store.json) or ``box`` (the world's coordinates).

    ``method``: ``"auto"`` simulates all trials at once where
    :func:`~isreplay.simulate.vector_rollout` can (isreplay's finite worlds, the robot, the
    market worlds, FrozenLake/CliffWalking/Taxi with tabular, fsc, boltzmann, factored policies and
    their mixtures), in files of about 4 million steps, else trial by trial through
    ``env.step`` (``"env"`` forces that; ``"vectorized"`` refuses it). The trials are
    the same for a seed either way, except in the toy-text worlds, whose trials end
    early: there the vectorised trials differ from ``"env"``'s (same distribution).

    The store is created when missing; otherwise its world and spaces must match.
    Trials run one by one are appended in atomic files of :data:`TRIALS_PER_FILE`. Ctrl-C appends the
    trials finished so far and raises :class:`~isreplay.simulate.Interrupted`, which
    counts them; a full disk raises :class:`StoreError` saying what was kept.
    """
    from isreplay.learn import stored_trial_count
    from isreplay.worlds import make_env

    check_seed(seed, n_trials)
    env = make_env(env_id, env_kwargs, external_memory=external_memory, grid=grid)
    pol = _policy_arg(policy, getattr(env.unwrapped, "default_features", None))
    _check_fits(pol, env)
    if method not in SIMULATE_METHODS:
        raise ValueError(f"Expect `method` to be one of {SIMULATE_METHODS}, actually: {method!r}")
    rollout = None if method == "env" else vector_rollout(env, pol)
    if rollout is None and method == "vectorized":
        raise PolicyError(f"no vectorised simulator for a {type(pol).__name__} policy in {env_id}: it needs a finite "
                          "world, the robot, a market world or a toy-text world, and a tabular, fsc, boltzmann or factored policy "
                          "(or a mixture of them)")
    s = Store.create(store, store_info_for_env(env, env_id, env_kwargs, external_memory))
    _check_writable(s)
    returns = []
    pid = policy_id_for(pol.to_spec())
    done = 0
    chunk: list = []
    running = False  # True while trials run (not while they are appended)

    def append(trials: list) -> None:
        nonlocal done
        try:
            s.append(trials, pol)
        except OSError as e:
            raise StoreError(f"{store}: cannot append trials ({_reason(e)}); {done} trial(s) from this run are "
                             "in the store") from None
        done += len(trials)
        returns.extend(t.returns for t in trials)

    def append_batch(batch, seeds) -> None:
        nonlocal done
        try:
            s.append_batch(batch, pol, seeds)
        except OSError as e:
            raise StoreError(f"{store}: cannot append trials ({_reason(e)}); {done} trial(s) from this run are "
                             "in the store") from None
        done += batch.n_trials
        returns.append(batch.returns)

    try:
        if rollout is not None:  # all trials at once, in large files
            for batch, seeds in iter_trial_batches(rollout, n_trials, seed, progress):
                append_batch(batch, seeds)
                del batch  # not held while the next block is simulated
        for start in range(0, 0 if rollout is not None else n_trials, TRIALS_PER_FILE):  # one by one
            count = min(TRIALS_PER_FILE, n_trials - start)
            chunk, running = [], True
            for t in iter_trials(
                env, pol, count, seed=None if seed is None else seed + start,
                progress=None if progress is None else (lambda k, base=done: progress(base + k)),
            ):
                chunk.append(t)
            running = False
            append(chunk)
    except KeyboardInterrupt:
        if running and chunk:  # keep the trials that finished (an append cut short is not redone)
            append(chunk)
        raise Interrupted(store, done, stored_trial_count(s)) from None
    mean = np.mean(np.vstack(returns), axis=0)
    return {
        "store": str(store),
        "policy_id": pid,
        "n_appended": done,
        "method": "env" if rollout is None else rollout.method,
        "mean_return": {name: float(mean[k]) for k, name in enumerate(s.info.sources)},
    }


def estimate_from_store(
    store: str | Path, target: Policy | str | Path, normalized: bool = True, per_decision: bool = False,
    ci: float | None = None, ci_method: str = "bootstrap", return_range: Sequence[float] | None = None,
    plan=None,
) -> Estimate:
    """Estimate a target's return from every trial in ``store`` (thesis eqs. 2.1/2.2; with
    ``per_decision``, their per-decision forms, :mod:`isreplay.per_decision`). ``plan``
    (:func:`plan_for_store`) may stream the store or run on Dask (:mod:`isreplay.engine`);
    by default the store is loaded."""
    s = Store.open(store)
    pol = _policy_arg(target, s.info.default_features)
    obs = s.info.observation_space
    try:
        pol.check_spaces(obs.n if obs.discrete else None, s.info.action_space.n)
    except PolicyError as e:
        raise PolicyError(f"target does not fit the store: {e}") from None
    if plan is not None and plan.mode != "loaded":  # streamed, or on Dask workers
        from isreplay.engine import open_engine

        if per_decision or ci is not None:
            raise _needs_loading(plan, "--ci" if ci is not None else "a per-decision estimator")
        with open_engine(s, plan) as engine:
            return engine.estimate(pol, normalized)
    data = s.load()
    if data.n_trials == 0:
        raise StoreError(f"{store}: the store holds no trials")
    fresh = data._log_density is None
    if per_decision:
        from isreplay.per_decision import PerDecisionEstimator

        result = PerDecisionEstimator(normalized=normalized).estimate(pol, data)
    else:
        result = MixtureEstimator(normalized=normalized).estimate(pol, data)
    if fresh and data._log_density is not None:
        s.save_cache(data)
    if s.cache_notes:
        result = dataclasses.replace(result, remarks=tuple(s.cache_notes) + result.remarks)
    if ci is not None:  # an interval per source (isreplay.intervals); per-decision forms have none yet
        if per_decision:
            raise IsReplayError("--ci applies to the normalized and unnormalized estimators (eqs. 2.1/2.2)")
        result = with_interval(s, pol, data, result, ci, ci_method, return_range, normalized)
    return result


def plan_for_store(store: str | Path, engine: str = "local", scheduler: str | None = None,
                   memory_limit: str | int | None = None):
    """How ``estimate``, ``optimize`` and ``surface`` run on ``store``: loaded, streamed
    (its size estimate is over ``memory_limit``, default half the machine's memory) or
    on Dask (``engine="dask"``, at ``scheduler`` or on a LocalCluster); an
    :class:`isreplay.engine.Plan` for their ``plan`` argument, and for the output."""
    from isreplay.engine import plan_execution

    return plan_execution(Store.open(store), engine, scheduler, memory_limit)


def _needs_loading(plan, what: str) -> IsReplayError:
    """The refusal of something only the loaded store does, under a streamed or Dask plan."""
    from isreplay.engine import format_size

    if plan.engine == "dask":
        return IsReplayError(f"{what} runs on the loaded store only: use --engine local")
    return IsReplayError(
        f"{what} needs the store loaded, but its trials need about {format_size(plan.estimated_bytes)} loaded, over "
        f"the memory limit of {format_size(plan.memory_limit)}: raise --memory-limit")


def default_return_range(s: Store, data: ReplayData) -> tuple[np.ndarray, str | None]:
    """``([S, 2] ranges, note)``: every source's return range, for the interval methods
    that need one. From the world, when the store names it and the world declares a
    ``reward_space`` and a horizon: [min(0, low·T), max(0, high·T)] per source (no note);
    else the stored returns' min and max, with a note saying so (an assumption: a
    return outside them would void the bound)."""
    from isreplay.worlds import _reward_space, make_env

    if s.info.world_id:
        try:
            env = make_env(s.info.world_id, s.info.world_kwargs, external_memory=s.info.external_memory, grid=_store_grid(s.info))
            space = _reward_space(env)
            horizon = getattr(env.unwrapped, "horizon", None) or getattr(env.spec, "max_episode_steps", None)
            if space is not None and horizon:
                low = np.broadcast_to(np.asarray(space.low, float), (len(s.info.sources),))
                high = np.broadcast_to(np.asarray(space.high, float), (len(s.info.sources),))
                r = np.stack([np.minimum(0.0, low * horizon), np.maximum(0.0, high * horizon)], axis=1)
                if np.isfinite(r).all() and (r[:, 0] < r[:, 1]).all():
                    return r, None
        except IsReplayError:
            pass
    ret = data.batch.returns
    lo, hi = ret.min(axis=0), ret.max(axis=0)
    hi = np.where(hi > lo, hi, lo + 1.0)
    return np.stack([lo, hi], axis=1), (
        "return range taken from the stored returns (" + ", ".join(
            f"{k} [{a:g}, {b:g}]" for k, a, b in zip(s.info.sources, lo, hi)) + "): the world does not declare "
        "its reward_space and horizon; the bound assumes no return falls outside it (set --return-range)")


def with_interval(s: Store, pol: Policy, data: ReplayData, result: Estimate, level: float, method: str,
                  return_range: Sequence[float] | None, normalized: bool) -> Estimate:
    """``result`` as an :class:`~isreplay.intervals.IntervalEstimate` with its ``level`` interval."""
    from isreplay.intervals import IntervalEstimate, confidence_intervals

    note = None
    if return_range is None:
        return_range, note = default_return_range(s, data)
        if method not in ("hcope", "bernstein"):
            note = None  # only the bounds use the range
    iv = confidence_intervals(pol, data, level=level, method=method, normalized=normalized,
                              return_range=return_range, estimate=result)
    fields = {f.name: getattr(result, f.name) for f in dataclasses.fields(Estimate)}
    return IntervalEstimate(**fields, interval=iv, range_note=note)


def store_summary(store: str | Path) -> dict:
    """Counts, sources and a summary of returns of a store (validated on read)."""
    s = Store.open(store)
    policies = s.load_policies()
    data = s.load(policies)
    returns = data.batch.returns
    lengths = data.batch.lengths
    per_policy = np.bincount(data.policy_index, minlength=len(data.policies)) if data.n_trials else np.zeros(0, int)

    def stats(col: np.ndarray) -> dict:
        if len(col) == 0:  # no trials: these do not exist (null in JSON, "undefined" in text)
            return {"mean": None, "std": None, "min": None, "max": None}
        return {"mean": float(col.mean()), "std": float(col.std()), "min": float(col.min()), "max": float(col.max())}

    info = s.info.to_json()
    return {
        "store": str(store),
        "schema_version": info["schema_version"],
        "world": info["world"],
        "sources": list(s.info.sources),
        "observation_space": info["observation_space"],
        "action_space": info["action_space"],
        "n_trials": data.n_trials,
        "n_policies": len(policies),
        "n_policies_without_spec": sum(p is None for p in policies.values()),
        "n_trial_files": len(s.trial_files()),
        "steps": {
            "min": int(lengths.min()) if len(lengths) else 0,
            "max": int(lengths.max()) if len(lengths) else 0,
            "total": int(lengths.sum()),
        },
        "returns": {name: stats(returns[:, k]) for k, name in enumerate(s.info.sources)},
        "trials_per_policy": {pid: int(c) for pid, c in zip(data.policy_ids or [], per_policy)},
    }


def exact_for_env(
    env_id: str, policy: Policy | str | Path, env_kwargs: dict | None = None, external_memory: int | None = None,
    grid: str = "discrete",
) -> dict:
    """Exact expected return per source of a policy on a finite world (Markov chain), or on
    a world with its own exact evaluator (``env.unwrapped.exact_returns``: the robot's
    enumeration of its lattice of positions)."""
    from isreplay.exact import exact_returns
    from isreplay.worlds import finite_model, make_env, reward_sources

    env = make_env(env_id, env_kwargs, external_memory=external_memory, grid=grid)
    pol = _policy_arg(policy, getattr(env.unwrapped, "default_features", None))
    _check_fits(pol, env)
    own = getattr(env.unwrapped, "exact_returns", None)  # e.g. the robot's lattice enumeration
    full = getattr(env.unwrapped, "exact_evaluation", None)  # values with details (the market's sd, truncation)
    details = None
    if callable(full) and external_memory is None:
        evaluation = full(pol)
        values, details = evaluation.returns, evaluation.to_dict()
    else:
        values = own(pol) if callable(own) and external_memory is None else exact_returns(finite_model(env), pol)
    out = {
        "env": env_id,
        "env_kwargs": dict(env_kwargs or {}),
        "external_memory": external_memory,
        "sources": {name: {"value": float(values[k])} for k, name in enumerate(reward_sources(env))},
    }
    if details is not None:
        out["details"] = details
    return out


# --------------------------------------------------------------------------- policy classes
POLICY_CLASS_NAMES = ("tabular", "factored", "fsc", "boltzmann")
#: Classes with memory (internal, or external memory writes): their first policy is drawn
#: at random, since a uniform one makes the memory a coin flip that carries nothing.
MEMORY_CLASSES = ("fsc", "factored")


def policy_template(
    policy_class: str,
    info: StoreInfo,
    memory_states: int | None = None,
    features: str | None = None,
) -> tuple[Policy, Callable[[np.random.Generator], Policy]]:
    """A uniform policy of a class fitting the store's spaces, and a sampler of random ones."""
    from isreplay.policies import BoltzmannPolicy, FactoredPolicy, FSCPolicy, TabularPolicy, get_feature_map

    obs, n_act = info.observation_space, info.action_space.n
    if policy_class in ("tabular", "factored", "fsc") and not obs.discrete:
        raise PolicyError(f"a {policy_class} policy needs a discrete observation space; use --policy-class boltzmann")
    if policy_class == "tabular":
        if memory_states not in (None, 1):
            raise PolicyError("--memory-states applies to fsc policies (a table has none)")
        return TabularPolicy.uniform(obs.n, n_act), lambda rng: TabularPolicy.random(obs.n, n_act, rng)
    if policy_class == "factored":
        if memory_states not in (None, 1):
            raise PolicyError("--memory-states applies to fsc policies (a factored table's memory is external)")
        if not info.external_memory:
            raise PolicyError("a factored policy needs a product action space: a world with --external-memory K "
                              "(factors: the world's action and the memory write)")
        sizes = (n_act // info.external_memory, info.external_memory)
        return (FactoredPolicy.uniform(obs.n, sizes),
                lambda rng: FactoredPolicy.random(obs.n, sizes, rng))
    if policy_class == "fsc":
        k = memory_states or 2
        if not 1 <= k <= MAX_MEMORY_STATES:
            raise PolicyError(f"--memory-states must be from 1 to {MAX_MEMORY_STATES}, got {k}")
        n_params = obs.n * k * (n_act + k) + k
        if n_params > MAX_TEMPLATE_PARAMS:
            raise PolicyError(f"an fsc policy with {k} memory states has {n_params} parameters here, more than "
                              f"the {MAX_TEMPLATE_PARAMS} allowed; use fewer --memory-states")
        return FSCPolicy.uniform(obs.n, n_act, k), lambda rng: FSCPolicy.random(obs.n, n_act, k, rng)
    if policy_class == "boltzmann":
        from isreplay.policies.features import resolve_feature_name

        # the world's default; else one-hot indicators (discrete) or linear features (box observations)
        name = features or info.default_features or ("onehot" if obs.discrete else "linear")
        name = resolve_feature_name(name, obs.n if obs.discrete else None, None if obs.discrete else obs.dim, n_act)
        fmap = get_feature_map(name)
        from isreplay.policies.boltzmann import DEFAULT_BOUND

        bound = getattr(fmap, "weight_bound", None) or DEFAULT_BOUND  # the features' own box, else [-2, 2]
        BoltzmannPolicy.zeros(fmap, bound).check_spaces(obs.n if obs.discrete else None, n_act)
        return BoltzmannPolicy.zeros(fmap, bound), lambda rng: BoltzmannPolicy.random(fmap, rng, bound)
    raise PolicyError(f"unknown policy class {policy_class!r} (choose from {', '.join(POLICY_CLASS_NAMES)})")


def optimize_store(
    store: str | Path,
    policy_class: str,
    *,
    memory_states: int | None = None,
    features: str | None = None,
    maximize: str | None = None,
    theta: float | None = None,
    normalized: bool = True,
    floor: float | None = None,
    constraints: Sequence[str] = (),
    method: str | None = None,
    weights: Sequence[float] | None = None,
    beta: Sequence[float] | None = None,
    out: str | Path | None = None,
    search_tol: float | None = None,
    confidence: float | None = None,
    ci_method: str = "hcope",
    return_range: Sequence[float] | None = None,
    seed: int | None = 0,
    plan=None,
    constraint_pessimism: float | None = None,
):
    """Search on the estimate from every trial in ``store``; ``plan`` (:func:`plan_for_store`)
    may stream the store or run on Dask, for one-source search (:func:`isreplay.engine.optimize_on`).

    With ``confidence`` and ``constraints``, the safety test (:func:`safety_tested_optimum`):
    a :class:`~isreplay.intervals.SafetyResult`, whose ``policy`` is ``None`` (and no
    ``out`` is written) unless every constraint's bound on the held-out trials meets it.

    One source: greedy search (thesis §2.6, §3.3); with ``constraints`` (``'SOURCE>=V'``)
    bounded maximisation (§4.3); ``method`` ``joint``/``sum``/``mixture`` with ``weights``
    for several sources (§4.2, fig 4.3). Returns a :class:`~isreplay.search.SearchResult`
    or a :class:`~isreplay.multi.MultiResult` (both have ``.policy`` and ``.to_dict()``).
    """
    from isreplay.policies import DEFAULT_FLOOR

    if out is not None:
        check_out_path(out)  # before the search, not after it
    s = Store.open(store)
    on_engine = plan is not None and plan.mode != "loaded"  # streamed, or on Dask workers
    data = None if on_engine else s.load()
    if data is not None and data.n_trials == 0:
        raise StoreError(f"{store}: the store holds no trials")
    template, _ = policy_template(policy_class, s.info, memory_states, features)
    choose = PolicyChooser(s.info, template, maximize=maximize, theta=theta, normalized=normalized,
                          floor=DEFAULT_FLOOR if floor is None else floor, constraints=constraints,
                          method=method, weights=weights, beta=beta, search_tol=search_tol,
                          constraint_pessimism=constraint_pessimism)
    if on_engine:
        from isreplay.engine import open_engine, optimize_on

        if confidence is not None or not choose.simple:
            raise _needs_loading(plan, "the safety test (--confidence)" if confidence is not None else
                                 "bounded or several-source search (--constraint, --method, --weights)")
        with open_engine(s, plan) as engine:
            result = optimize_on(engine, template, source=choose.source, normalized=normalized,
                                 theta_max=choose.theta, floor=choose.floor, ftol=choose.search_tol)
        if out is not None:
            _save_out(result.policy, out)
        return result
    if confidence is not None:
        tested = safety_tested_optimum(s, data, choose, confidence, ci_method, return_range, normalized, seed)
        if out is not None and tested.policy is not None:
            _save_out(tested.policy, out)
        return tested
    result = choose.run(data)
    if data._log_density is not None:
        s.save_cache(data)
    if out is not None:
        _save_out(result.policy, out)
    return result


def safety_tested_optimum(s: Store, data: ReplayData, choose: "PolicyChooser", confidence: float, ci_method: str,
                          return_range: Sequence[float] | None, normalized: bool, seed: int | None):
    """The Seldonian pattern (Thomas et al., Science 2019) on mixture importance sampling:
    split the trials (:func:`~isreplay.intervals.split_for_safety`) and choose a candidate
    on one part: the best of the searches under the variance controls of
    :data:`SAFETY_THETAS` (thesis §3.3, Σw̃² ≤ θ; far-reaching optima rest on a few
    trials and cannot pass) whose bounds on that part already meet every constraint, else
    the one nearest to meeting them. Accept it only if, on the held-out part, the lower
    bound of every ``>=`` constraint's source (the upper bound of a ``<=`` one) at
    ``confidence`` meets the constraint."""
    import copy

    from isreplay.intervals import SafetyResult, check_level, safety_test, split_for_safety, subset_data

    check_level(confidence)
    if not choose.bounds:
        raise PolicyError("--confidence needs at least one --constraint to test")
    notes = []
    if return_range is None and ci_method in ("hcope", "bernstein"):
        return_range, note = default_return_range(s, data)
        if note:
            notes.append(note)
    cand_idx, safe_idx = split_for_safety(data.n_trials, np.random.default_rng(seed))
    cand, safe = subset_data(data, cand_idx), subset_data(data, safe_idx)

    def test(result, part):
        return safety_test(result.policy, part, choose.bounds, s.info.sources, confidence, method=ci_method,
                           return_range=return_range, normalized=normalized, seed=seed)

    def objective(result) -> float:
        srcs = result.estimate.sources
        if choose.method == "single":
            return srcs[s.info.sources[choose.source]].value
        w = np.asarray(choose.weights, float)
        return float(sum(wi * srcs[n].value for wi, n in zip(w / w.sum(), s.info.sources)))

    best = None
    for theta in SAFETY_THETAS:
        if theta is not None and theta * len(cand_idx) < 2.0:
            continue  # Σw̃² ≥ 1/n always: no room to search
        c = copy.copy(choose)
        if theta is not None:
            c.theta = theta if choose.theta is None else min(theta, choose.theta)
        r = c.run(cand)
        tests, _ = test(r, cand)
        margin = min(b.margin(t["bound"]) if np.isfinite(t["bound"]) else -np.inf for b, t in zip(choose.bounds, tests))
        passes = all(t["met"] for t in tests)
        key = (passes, objective(r) if passes else margin)
        if best is None or key > best[0]:
            best = (key, r)
    tests, more = test(best[1], safe)
    return SafetyResult(best[1], tests, confidence, ci_method, len(cand_idx), len(safe_idx), tuple(notes) + more)


#: variance controls Σw̃² ≤ θ (thesis §3.3) tried for the safety test's candidate (None: the search as asked)
SAFETY_THETAS = (None, 0.1, 0.03, 0.01)


#: :meth:`PolicyChooser._at_floor`: an estimate within this fraction of the range of the
#: stored returns above the lowest counts as sitting on it.
FLOOR_TOL = 1e-6


class PolicyChooser:
    """The next-policy rule of ``optimize`` and ``learn``: one source, bounded, or several.

    Bounded maximisation in the loop (thesis §4.3.1), with a ``sampler`` of random
    policies: while no stored policy meets the constraints, the first unmet one is
    pushed (its source maximised, or minimised for ``<=``, subject to the earlier ones);
    then the maximised source is maximised subject to them all. Each trial is labelled
    with its phase (:meth:`phase_label`: ``push SOURCE``, else the loop's phase name).
    While every stored return of the source being pushed or maximised is the same, its
    estimate gives no direction, so a random policy from ``sampler`` is run instead
    (``seed`` makes it reproducible; trial k draws from the seed S · 1000003 + k);
    so too where the maximisation ends on an estimate at the lowest stored return of
    the maximised source while some trials scored more (:meth:`_at_floor`: those
    trials weigh nothing there). Both only on a store of fewer than ``explore_below``
    trials (set by :func:`isreplay.learn.learn_phased`), never for the final choice.
    """

    def __init__(self, info: StoreInfo, template: Policy, *, maximize=None, theta=None, normalized=True,
                 floor=None, constraints=(), method=None, weights=None, beta=None, search_tol=None,
                 sampler=None, seed=None, constraint_pessimism=None):
        from isreplay.multi import Bound
        from isreplay.policies import DEFAULT_FLOOR
        from isreplay.search import SEARCH_FTOL

        if search_tol is not None and not (0.0 < search_tol < 1.0):
            raise PolicyError(f"--search-tol must be in (0, 1), got {search_tol:g}")
        self.search_tol = SEARCH_FTOL if search_tol is None else float(search_tol)

        self.template, self.theta, self.normalized = template, theta, normalized
        self.floor = DEFAULT_FLOOR if floor is None else floor
        self.bounds = tuple(Bound.parse(c) for c in constraints)
        for b in self.bounds:
            _source_index(info, b.source)
        if method is None:
            method = "joint" if weights is not None and maximize is None else "single"
        self.method = method
        self.weights, self.beta = weights, beta
        if method == "single":
            self.source = _source_index(info, maximize if maximize is not None else (
                None if len(info.sources) == 1 else _first_unconstrained(info, self.bounds)))
        else:
            if weights is None:
                raise PolicyError(f"--method {method} needs --weights (one per source: {', '.join(info.sources)})")
            if len(weights) != len(info.sources):
                raise PolicyError(f"--weights needs {len(info.sources)} numbers ({', '.join(info.sources)}), got {len(weights)}")
            if beta is not None and len(beta) != len(info.sources):
                raise PolicyError(f"--beta needs {len(info.sources)} numbers, got {len(beta)}")
            self.source = 0
        self.sources = info.sources
        if search_tol is not None and not self.simple:
            raise PolicyError("--search-tol applies to one-source search (no --constraint, --method or --weights)")
        self.sampler, self.seed = sampler, seed
        if constraint_pessimism is not None and not (np.isfinite(constraint_pessimism) and constraint_pessimism >= 0):
            raise PolicyError(f"--constraint-pessimism must be a finite number ≥ 0, got {constraint_pessimism}")
        if constraint_pessimism and not self.bounds:
            raise PolicyError("--constraint-pessimism applies to bounded search: give a --constraint")
        if constraint_pessimism and method not in ("single", "sum"):
            raise PolicyError(f"--constraint-pessimism applies to bounded single-source or weighted-sum search "
                              f"(not --method {method})")
        self.constraint_pessimism = float(constraint_pessimism or 0.0)
        self.explore_below: int | None = None
        #: whether the last call drew its policy at random (for the loop's ``random_trials``)
        self.last_random = False
        self._labels: dict[int, str | None] = {}

    @property
    def driving_sources(self) -> list[int]:
        """Sources whose estimates decide the choice (for flat-estimate exploration)."""
        if self.method == "single":
            return [self.source]
        return [i for i, w in enumerate(self.weights) if w > 0]

    @property
    def simple(self) -> bool:
        return self.method == "single" and not self.bounds

    def run(self, data: ReplayData):
        from isreplay.multi import choose_policy
        from isreplay.search import optimize_policy

        if self.simple:
            return optimize_policy(data, self.template, source=self.source, normalized=self.normalized,
                                   theta_max=self.theta, floor=self.floor, ftol=self.search_tol)
        return choose_policy(data, self.template, method=self.method, maximize=self.source, weights=self.weights,
                             beta=self.beta, bounds=self.bounds, normalized=self.normalized, theta_max=self.theta,
                             floor=self.floor, constraint_pessimism=self.constraint_pessimism)

    @property
    def explores(self) -> bool:
        """True where the chooser explores flat estimates itself (bounded one-source or
        weighted-sum search with a sampler), so the loop's own flat rule must stay off."""
        return self.sampler is not None and bool(self.bounds) and self.method in ("single", "sum")

    def phase_label(self, n: int) -> str | None:
        """The phase of the trial chosen on a store of ``n`` trials: ``push SOURCE`` while
        §4.3.1 pushes that source's constraint (from an empty store, the first one);
        ``None`` otherwise (the loop's phase name applies)."""
        if n == 0:
            return f"push {self.bounds[0].source}" if self.bounds else None
        return self._labels.get(n)

    def _driver(self, pushing: int | None) -> list[int]:
        if pushing is not None:
            return [self.sources.index(self.bounds[pushing].source)]
        return self.driving_sources

    def _explore(self, data: ReplayData):
        """A random policy where the source that drives this choice is flat, else ``None``."""
        from isreplay.multi import feasibility_phase

        n = data.n_trials
        if not self.explores or n == 0 or (self.explore_below is not None and n >= self.explore_below):
            return None
        r = data.batch.returns
        flat = [bool(np.all(r[:, k] == r[0, k])) for k in range(r.shape[1])]
        candidates = set(self.driving_sources) | {self.sources.index(b.source) for b in self.bounds}
        if not any(flat[k] for k in candidates):
            return None
        pushing = feasibility_phase(data, self.template, self.bounds, self.normalized, self.theta,
                                    self.constraint_pessimism)
        if not all(flat[k] for k in self._driver(pushing)):
            return None
        self._labels[n] = None if pushing is None else f"push {self.bounds[pushing].source}"
        return self._random(n)

    def _random(self, n: int):
        """The random policy for the trial chosen on a store of ``n`` trials."""
        from isreplay.learn import SEED_STRIDE

        seed = None if self.seed is None else self.seed * SEED_STRIDE + n
        return self.sampler(np.random.default_rng(seed))

    def _at_floor(self, data: ReplayData, est: float) -> bool:
        """True where the maximised estimate ``est`` sits at the lowest stored return of
        what it maximises, while some stored trial scored more: the trials that did carry
        no weight where the search ended, so it gives no direction (the robot's feasible
        policies going right, goal estimate ~1e-19, issue 13). In the loop only."""
        n = data.n_trials
        if not self.explores or n == 0 or (self.explore_below is not None and n >= self.explore_below):
            return False
        r = data.batch.returns
        if self.method == "single":
            v = r[:, self.source]
        else:
            w = np.asarray(self.weights, float)
            v = r @ (w / w.sum())
        lo, hi = float(v.min()), float(v.max())
        return hi > lo and est <= lo + FLOOR_TOL * (hi - lo)

    def __call__(self, data: ReplayData):
        """For :func:`isreplay.learn.learn`: ``(policy, estimate, Σw̃², converged)``."""
        import warnings

        from isreplay.search import ConvergenceWarning

        self.last_random = False
        explore = self._explore(data)
        if explore is not None:
            self.last_random = True
            return explore, None, None, None
        with warnings.catch_warnings():  # in the loop, as for one source: the trial runs what was found
            warnings.simplefilter("ignore", ConvergenceWarning)
            r = self.run(data)
        pushing = getattr(r, "details", {}).get("pushing")
        pushed = next((b for b in self.bounds if str(b) == pushing), None)
        self._labels[data.n_trials] = None if pushed is None else f"push {pushed.source}"
        srcs = r.estimate.sources
        if pushed is not None:  # the estimate of what the search maximised: the pushed source
            est = srcs[pushed.source].value
        elif self.method == "single":
            est = srcs[self.sources[self.source]].value
        else:
            w = np.asarray(self.weights, float)
            est = float(sum(wi * srcs[n].value for wi, n in zip(w / w.sum(), self.sources)))
        if pushed is None and est is not None and np.isfinite(est) and self._at_floor(data, est):
            self.last_random = True
            return self._random(data.n_trials), None, None, None
        ssq = next(iter(srcs.values())).sum_sq_weights
        return r.policy, est, ssq, r.converged


def _first_unconstrained(info: StoreInfo, bounds) -> str:
    free = [s for s in info.sources if s not in {b.source for b in bounds}]
    if len(free) != 1:
        raise StoreError(f"the store has several sources ({', '.join(info.sources)}): choose one with --maximize")
    return free[0]


def _source_index(info: StoreInfo, name: str | None) -> int:
    if name is None:
        if len(info.sources) > 1:
            raise StoreError(f"the store has several sources ({', '.join(info.sources)}): choose one with --maximize")
        return 0
    if name not in info.sources:
        raise StoreError(f"unknown source {name!r} (sources: {', '.join(info.sources)})")
    return info.sources.index(name)


def learn_in_env(
    env_id: str,
    store: str | Path,
    policy_class: str,
    n_trials: int,
    *,
    memory_states: int | None = None,
    features: str | None = None,
    maximize: str | None = None,
    theta: float | None = None,
    normalized: bool = True,
    seed: int | None = None,
    explore: str = "greedy",
    init: Policy | str | Path | None = None,
    learner: str = "is",
    until_stable: int | None = None,
    env_kwargs: dict | None = None,
    external_memory: int | None = None,
    out: str | Path | None = None,
    progress=None,
    grid: str = "discrete",
    floor: float | None = None,
    constraints: Sequence[str] = (),
    method: str | None = None,
    weights: Sequence[float] | None = None,
    beta: Sequence[float] | None = None,
    reinforce_options: dict | None = None,
    stall_window: int | None = None,
    search_tol: float | None = None,
    phase_trials: int | None = None,
    explore_floor: float | None = None,
    pessimism: float | None = None,
    constraint_pessimism: float | None = None,
    trust_radius: float | None = None,
    trust_decay: float | None = None,
    batch: int = 1,
    trust_geometry: str | None = None,
):
    """The live loop: optimise on the store, run one trial, append, repeat (``isreplay learn``).

    Several sources (``method`` joint or mixture, thesis §4.2) learn in phases
    (:func:`isreplay.learn.learn_phased`): each source alone first, by single-source
    greedy learning, for ``phase_trials`` trials each (default
    :func:`isreplay.learn.source_phase_trials`: 30 % of ``n_trials`` each of two
    sources, at least 10), then the joint climb from the α-mixture of their optima for
    the rest. Phase boundaries are trial counts of the store (source i ends when it
    holds (i + 1) · ``phase_trials``), so a rerun with the same options continues in
    the right phase; their ``floor`` defaults to :data:`isreplay.learn.JOINT_FLOOR`
    (0.02): the climb sees a compromise only in trials that stray from the optima. Bounded maximisation (``constraints``, §4.3.1) pushes the first
    unmet constraint while no stored policy meets them all (phase ``push SOURCE``),
    then maximises subject to them (phase ``bounded``). Each trial's phase is
    :attr:`isreplay.learn.Iteration.phase`. ``--out`` gets the last phase's choice on the
    final store.

    ``stall_window``: see :func:`isreplay.learn.learn` (default
    :data:`isreplay.learn.STALL_WINDOW`; 0 disables neighbour trials). ``search_tol``:
    the greedy search's relative stopping tolerance (default
    :data:`isreplay.search.SEARCH_FTOL`). ``explore_floor`` and ``pessimism``: one-source
    greedy learning only, see :func:`isreplay.learn.learn` (``explore_floor``,
    ``search_pessimism``); off by default. ``trust_radius`` and ``trust_decay`` (default
    :data:`isreplay.learn.TRUST_DECAY`) and ``trust_geometry`` (default ``whole``, one
    step for the whole table; ``row``, one for each row): one-source greedy learning
    only, the trust-region search of :func:`isreplay.learn.learn`; ``batch``: trials run of each chosen policy
    (importance-sampling learning, one source).
    """
    from isreplay.learn import (JOINT_FLOOR, SEED_STRIDE, STALL_WINDOW, TRUST_DECAY, Phase, learn, learn_phased,
                                reinforce, source_phase_trials, source_phases)
    from isreplay.search import TRUST_GEOMETRIES
    from isreplay.worlds import make_env

    check_seed(seed, n_trials, SEED_STRIDE)
    if out is not None:
        check_out_path(out)  # before the first trial, not after the last
    env = make_env(env_id, env_kwargs, external_memory=external_memory, grid=grid)
    info = store_info_for_env(env, env_id, env_kwargs, external_memory)
    template, sampler = policy_template(policy_class, info, memory_states, features)  # checked before any store is made
    chooser = PolicyChooser(info, template, maximize=maximize, theta=theta, normalized=normalized, floor=floor,
                           constraints=constraints, method=method, weights=weights, beta=beta,
                           search_tol=search_tol, sampler=sampler, seed=seed,
                           constraint_pessimism=constraint_pessimism)
    phased = learner == "is" and chooser.method in ("joint", "mixture") and len(info.sources) > 1
    if phased and floor is None:
        floor = chooser.floor = JOINT_FLOOR
    if phase_trials is not None and not phased:
        raise PolicyError("--phase-trials applies to joint or mixture learning of several sources (--joint, "
                          "--method mixture)")
    if phase_trials is not None and phase_trials < 1:
        raise PolicyError(f"--phase-trials must be at least 1, got {phase_trials}")
    init_policy = None
    if init is not None:
        init_policy = _policy_arg(init, info.default_features)
        _check_fits(init_policy, env)
        if type(init_policy) is not type(template) or init_policy.n_params != template.n_params:
            raise PolicyError("--init must be a policy of the searched class and shape")
    elif explore == "random" or policy_class in MEMORY_CLASSES:
        init_policy = sampler(np.random.default_rng(seed))
    if learner not in ("is", "reinforce"):
        raise PolicyError(f"unknown learner {learner!r} (is or reinforce)")
    if learner == "reinforce" and not chooser.simple:
        raise PolicyError("--learner reinforce maximises one source; it takes no constraints or weights")
    if learner == "reinforce" and search_tol is not None:
        raise PolicyError("--learner reinforce does no policy search; it takes no --search-tol")
    given = [name for name, v in (("--explore-floor", explore_floor), ("--pessimism", pessimism),
                                  ("--trust-radius", trust_radius), ("--trust-decay", trust_decay is not None),
                                  ("--trust-geometry", trust_geometry is not None),
                                  ("--batch", batch != 1)) if v]
    if given and (learner != "is" or not chooser.simple or explore != "greedy"):
        raise PolicyError(f"{' and '.join(given)} {'applies' if len(given) == 1 else 'apply'} to one-source greedy "
                          "learning (no --learner reinforce, "
                          "--explore random, --constraint, --joint or --method)")
    if explore_floor and not (0 < explore_floor < 0.5):
        raise PolicyError(f"--explore-floor must lie in (0, 0.5), got {explore_floor}")
    if pessimism is not None and not (np.isfinite(pessimism) and pessimism >= 0):
        raise PolicyError(f"--pessimism must be a finite number ≥ 0, got {pessimism}")
    if trust_radius is not None and not (np.isfinite(trust_radius) and trust_radius > 0):
        raise PolicyError(f"--trust-radius must be a positive number, got {trust_radius}")
    if trust_decay is not None and trust_radius is None:
        raise PolicyError("--trust-decay shapes --trust-radius's shrink; give --trust-radius too")
    if trust_geometry is not None and trust_radius is None:
        raise PolicyError("--trust-geometry shapes --trust-radius's steps; give --trust-radius too")
    if trust_geometry is not None and trust_geometry not in TRUST_GEOMETRIES:
        raise PolicyError(f"unknown --trust-geometry {trust_geometry!r} ({' or '.join(TRUST_GEOMETRIES)})")
    if trust_decay is not None and not (np.isfinite(trust_decay) and trust_decay >= 0):
        raise PolicyError(f"--trust-decay must be a finite number ≥ 0, got {trust_decay}")
    if isinstance(batch, bool) or not isinstance(batch, (int, np.integer)) or batch < 1:
        raise PolicyError(f"--batch must be a whole number ≥ 1, got {batch}")
    s = Store.create(store, info)  # every option is checked: only now is a store made
    _check_writable(s)
    source = chooser.source
    if learner == "reinforce":
        result = reinforce(env, s, init_policy or template, n_trials, source=source, seed=seed, progress=progress,
                           **(reinforce_options or {}))
    elif chooser.simple:
        result = learn(env, s, template, n_trials, source=source, normalized=normalized, theta_max=theta, seed=seed,
                       explore=explore, init=init_policy, random_policy=sampler, until_stable=until_stable,
                       progress=progress, floor=chooser.floor, flat_sources=chooser.driving_sources,
                       stall_window=STALL_WINDOW if stall_window is None else stall_window,
                       search_tol=chooser.search_tol, explore_floor=explore_floor or None,
                       search_pessimism=pessimism or 0.0, batch=int(batch), trust_radius=trust_radius,
                       trust_decay=TRUST_DECAY if trust_decay is None else trust_decay,
                       trust_geometry=trust_geometry or "whole")
    else:
        if phased:
            per = phase_trials or source_phase_trials(n_trials, len(info.sources))
            phases = source_phases(info.sources, per) + [
                Phase(chooser.method, choose=chooser, flat_sources=tuple(chooser.driving_sources))]
            for ph in phases[:-1]:  # under constraints, each source alone is itself bounded (§4.3.1)
                if chooser.bounds:
                    phases[ph.source] = Phase(ph.name, ph.end, choose=PolicyChooser(
                        info, template, maximize=ph.name, theta=theta, normalized=normalized, floor=floor,
                        constraints=constraints, sampler=sampler, seed=seed,
                        constraint_pessimism=constraint_pessimism), flat_sources=())
        else:
            phases = [Phase("bounded" if chooser.method == "single" else chooser.method, choose=chooser,
                            flat_sources=() if chooser.explores else tuple(chooser.driving_sources))]
        result = learn_phased(env, s, template, n_trials, phases, progress=progress, until_stable=until_stable,
                              normalized=normalized, theta_max=theta, seed=seed, explore=explore, init=init_policy,
                              random_policy=sampler, floor=chooser.floor,
                              stall_window=STALL_WINDOW if stall_window is None else stall_window,
                              search_tol=chooser.search_tol)
    if result.best is not None and result.best_estimate is not None:
        result.best_support = estimate_support(s, result.best, normalized, constraints, data=result.data)
    if out is not None and result.best is not None:
        _save_out(result.best, out)
    return result, s.info.sources


#: :func:`estimate_support`: a constraint met by its estimate by fewer standard errors
#: than this is reported as not established by the data.
CONSTRAINT_MARGIN_STDERRS = 2.0


def estimate_support(store: Store, policy: Policy, normalized: bool = True, constraints: Sequence = (),
                     data: ReplayData | None = None) -> dict:
    """How far the trials in ``store`` support an estimate of ``policy``'s return: the
    effective sample size of its whole-history importance weights (``ess`` = 1/Σw̃²;
    ``None`` where every weight is zero), the largest weight's share of the total, and the
    estimator's notes (low effective sample size, support violations). ``learn`` reports
    it for the policy ``--out`` writes: a greedy choice can rest on one lucky trial.

    With ``constraints`` (:class:`isreplay.multi.Bound` or their text), ``constraints``
    lists each one's estimate, standard error and margin (≥ 0: met by the estimate), and
    a note names each that the estimate breaks or meets by fewer than
    :data:`CONSTRAINT_MARGIN_STDERRS` standard errors: a bounded search ends on its
    bound, where the estimate errs as often high as low (fig 4.5: collisions estimated
    at 1.25 ± 0.16, on a bound of 1.25, were 1.59 in truth).

    ``data``: the store's trials as the caller holds them already (``learn``'s final
    :attr:`~isreplay.learn.LearnResult.data`), instead of reading every file again."""
    from isreplay.estimators import _finite_or_none
    from isreplay.multi import MET_TOL, Bound, constraint_row

    est = MixtureEstimator(normalized).estimate(policy, store.load() if data is None else data)
    first = None if est.degenerate else next(iter(est.sources.values()), None)
    out = {"ess": None if first is None else _finite_or_none(first.ess),
           "max_weight_share": None if first is None else _finite_or_none(first.max_weight_share),
           "notes": est.notes()}
    if constraints:
        rows = []
        for b in (c if isinstance(c, Bound) else Bound.parse(c) for c in constraints):
            row = constraint_row(b, None if est.degenerate else est.sources.get(b.source))
            rows.append(row)
            value, se, margin = row["estimate"], row["stderr"], row["margin"]
            if margin is None:
                out["notes"].append(f"constraint {b}: no estimate (the trials give the policy no weight)")
            elif margin < -MET_TOL:
                out["notes"].append(f"constraint {b}: not met by the estimate ({value:.4g} ± {se or 0:.3g})")
            elif se and margin < CONSTRAINT_MARGIN_STDERRS * se:
                out["notes"].append(
                    f"constraint {b}: met by the estimate ({value:.4g} ± {se:.3g}) by less than "
                    f"{CONSTRAINT_MARGIN_STDERRS:g} standard errors, so the policy's true value may break it; "
                    "--constraint-pessimism C asks the search for C standard errors of margin")
        out["constraints"] = rows
    return out


def evaluate_in_env(
    env_id: str, policy: Policy | str | Path, n_trials: int, *, seed: int | None = None,
    env_kwargs: dict | None = None, external_memory: int | None = None, progress=None, grid: str = "discrete",
) -> dict:
    """Monte Carlo evaluation: the mean return per source over ``n_trials`` separate trials."""
    from isreplay.evaluate import evaluate_policy
    from isreplay.worlds import make_env

    check_seed(seed, 1)
    env = make_env(env_id, env_kwargs, external_memory=external_memory, grid=grid)
    pol = _policy_arg(policy, getattr(env.unwrapped, "default_features", None))
    _check_fits(pol, env)
    result = evaluate_policy(env, pol, n_trials, seed=seed, progress=progress)
    return {"env": env_id, **result}


def surface_from_store(
    store: str | Path,
    target: Policy | str | Path,
    vary: Sequence[str],
    *,
    normalized: bool = True,
    exact: bool = False,
    out: str | Path | None = None,
    source: str | None = None,
    ci: float | None = None,
    ci_method: str = "bootstrap",
    return_range: Sequence[float] | None = None,
    ci_resamples: int | None = None,
    csv: str | Path | None = None,
    progress=None,
    plan=None,
):
    """The estimated return surface of ``target`` over one or two of its parameters (and a plot);
    ``plan`` (:func:`plan_for_store`) may stream the store or run on Dask (no ``ci`` there).

    ``vary`` holds one or two strings such as ``probs[0][0]=0:1:51`` (see
    :func:`isreplay.surface.parse_vary`); with ``exact`` the world's exact surface is added.
    ``ci`` adds every grid point's interval, the one :func:`estimate_from_store` gives
    there (same method, seed 0, resamples, and default return range); ``csv`` writes the
    grid, one line per point.
    """
    from isreplay.surface import behaviour_points, estimate_surface, parse_vary

    if out is not None:
        check_out_path(out)
    if csv is not None:
        check_out_path(csv, "--csv")
    s = Store.open(store)
    pol = _policy_arg(target, s.info.default_features)
    obs = s.info.observation_space
    try:
        pol.check_spaces(obs.n if obs.discrete else None, s.info.action_space.n)
    except PolicyError as e:
        raise PolicyError(f"target does not fit the store: {e}") from None
    if not 1 <= len(vary) <= 2:
        raise PolicyError("give one or two --vary axes")
    axes = [parse_vary(v, pol) for v in vary]
    if plan is not None and plan.mode != "loaded":  # streamed, or on Dask workers
        if ci is not None:
            raise _needs_loading(plan, "--ci")
        return _surface_on_engine(s, plan, pol, axes, normalized, exact, out, source, csv)
    data = s.load()
    if data.n_trials == 0:
        raise StoreError(f"{store}: the store holds no trials")
    model = None
    if exact:
        from isreplay.worlds import finite_model, make_env

        if not s.info.world_id:
            raise StoreError(f"{store}: the store does not name its world, so --exact cannot build it")
        model = finite_model(make_env(s.info.world_id, s.info.world_kwargs, external_memory=s.info.external_memory, grid=_store_grid(s.info)))
    if source is not None and source not in s.info.sources:
        raise StoreError(f"unknown source {source!r} (sources: {', '.join(s.info.sources)})")
    range_note = None
    if ci is not None and return_range is None:  # as estimate --ci (with_interval): the world's range
        return_range, range_note = default_return_range(s, data)
    result = estimate_surface(data, pol, axes, normalized=normalized, exact_model=model, ci=ci, ci_method=ci_method,
                              return_range=return_range, ci_resamples=ci_resamples, progress=progress)
    if range_note is not None and ci_method in ("hcope", "bernstein"):
        result.ci["notes"].append(range_note)
    if out is not None:
        from isreplay.plots import plot_surface

        plot_surface(result, out, source=source, points=behaviour_points(data, pol, axes))
    if csv is not None:
        result.write_csv(csv)
    return result


def _surface_on_engine(s: Store, plan, pol: Policy, axes, normalized: bool, exact: bool, out, source, csv):
    """:func:`surface_from_store` on a streamed or Dask engine (:func:`isreplay.engine.surface_on`)."""
    from isreplay.engine import open_engine, surface_on
    from isreplay.surface import behaviour_points

    model = None
    if exact:
        from isreplay.worlds import finite_model, make_env

        if not s.info.world_id:
            raise StoreError(f"{s.path}: the store does not name its world, so --exact cannot build it")
        model = finite_model(make_env(s.info.world_id, s.info.world_kwargs, external_memory=s.info.external_memory, grid=_store_grid(s.info)))
    if source is not None and source not in s.info.sources:
        raise StoreError(f"unknown source {source!r} (sources: {', '.join(s.info.sources)})")
    with open_engine(s, plan) as engine:
        result = surface_on(engine, pol, axes, normalized=normalized, exact_model=model)
        points = behaviour_points(engine.summary, pol, axes)
    if out is not None:
        from isreplay.plots import plot_surface

        plot_surface(result, out, source=source, points=points)
    if csv is not None:
        result.write_csv(csv)
    return result


def frontier_from_store(
    store: str | Path,
    policy_class: str,
    *,
    sweep_constraint: str | None = None,
    sweep_weights: int | None = None,
    method: str = "joint",
    maximize: str | None = None,
    constraints: Sequence[str] = (),
    memory_states: int | None = None,
    features: str | None = None,
    judge: str = "exact",
    trials: int = 10_000,
    seed: int | None = 0,
    reference: Sequence[float] | None = None,
    normalized: bool = True,
    theta: float | None = None,
    floor: float | None = None,
    out: str | Path | None = None,
    progress=None,
    ci: float | None = None,
    ci_method: str = "bootstrap",
    return_range: Sequence[float] | None = None,
):
    """Sweep a constraint level (``'SOURCE>=lo:hi:n'``) or ``sweep_weights`` weight settings of a
    two-source store, choose a policy at each on the store's estimates and judge it by
    ``exact`` evaluation or ``evaluate`` (Monte Carlo, ``trials``). ``ci`` gives each
    point's estimate per-source intervals (:func:`isreplay.frontier.point_interval`: those
    of :func:`estimate_from_store` for its policy, seed 0, the same default return range)."""
    from isreplay.frontier import parse_sweep, point_interval, sweep
    from isreplay.multi import Bound
    from isreplay.policies import DEFAULT_FLOOR
    from isreplay.worlds import finite_model, make_env

    check_seed(seed, 1)
    if out is not None:
        check_out_path(out)
    s = Store.open(store)
    data = s.load()
    if data.n_trials == 0:
        raise StoreError(f"{store}: the store holds no trials")
    if (sweep_constraint is None) == (sweep_weights is None):
        raise PolicyError("give exactly one of --sweep-constraint or --sweep-weights")
    template, _ = policy_template(policy_class, s.info, memory_states, features)
    fixed = tuple(Bound.parse(c) for c in constraints)
    srcs = s.info.sources
    if sweep_constraint is not None:
        source, op, levels = parse_sweep(sweep_constraint)
        _source_index(s.info, source)
        target = _source_index(s.info, maximize) if maximize else _source_index(s.info, _first_unconstrained(s.info, [Bound(source, op, 0.0)]))
        settings = [{"method": "single", "maximize": target, "bounds": fixed + (Bound(source, op, float(v)),)} for v in levels]
    else:
        if len(srcs) != 2:
            raise PolicyError("--sweep-weights needs a store with exactly two sources")
        if sweep_weights < 2:
            raise PolicyError("--sweep-weights needs at least 2 settings")
        if method not in ("joint", "sum", "mixture"):
            raise PolicyError("--method for a weight sweep is joint, sum or mixture")
        settings = [{"method": method, "weights": [float(w), float(1 - w)], "bounds": fixed}
                    for w in np.linspace(0, 1, sweep_weights)]
    if not s.info.world_id:
        raise StoreError(f"{store}: the store does not name its world, so its policies cannot be judged")
    env = make_env(s.info.world_id, s.info.world_kwargs, external_memory=s.info.external_memory, grid=_store_grid(s.info))
    if judge == "exact":
        model = finite_model(env)
        from isreplay.exact import exact_returns

        def judge_fn(pol):
            return exact_returns(model, pol), None
    elif judge == "evaluate":
        from isreplay.evaluate import evaluate_policy

        def judge_fn(pol):
            r = evaluate_policy(env, pol, trials, seed=seed)["sources"]
            return np.array([r[n]["value"] for n in srcs]), np.array([r[n]["stderr"] for n in srcs])
    else:
        raise PolicyError(f"unknown judge {judge!r} (exact or evaluate)")
    interval = None
    if ci is not None:
        from isreplay.intervals import check_level

        check_level(ci)
        rr, range_note = (return_range, None) if return_range is not None else default_return_range(s, data)
        keep_note = range_note is not None and ci_method in ("hcope", "bernstein")

        def interval(r):
            d = point_interval(r.policy, data, level=ci, method=ci_method, normalized=normalized, return_range=rr,
                               componentwise=bool(r.details.get("componentwise")))
            if keep_note:
                d["notes"].append(range_note)
            return d
    front = sweep(data, template, settings, judge_fn, judge_name=judge if judge == "exact" else f"evaluate ({trials} trials)",
                  reference=reference, progress=progress, normalized=normalized, theta_max=theta,
                  floor=DEFAULT_FLOOR if floor is None else floor, interval=interval)
    if out is not None:
        from isreplay.plots import plot_frontier

        plot_frontier(front, out, title=f"{s.info.world_id}: {sweep_constraint or f'{method} weight sweep'}")
    return front
