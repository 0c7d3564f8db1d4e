"""Streaming and Dask execution of the mixture estimators (issue 15).

Every quantity the estimators report is a function of sums over trials, and those
sums combine exactly across any split of the trials: :class:`WeightSums` for
eqs. 2.1/2.2 and their diagnostics, :class:`~isreplay.estimators.GradSums` for their
gradient. So a store can be read as *parts* (Parquet files, row groups or record
batches), each part reduced to its partial sums, and the partial sums combined, with
the same numbers as from the store loaded whole (to rounding: relative 1e-12).

What does not split is the mixture denominator p̄(hⁱ) = (1/n) Σ_j c_j A(hⁱ, π_j)
(thesis §2.4.2, §2.5): it needs every behaviour policy of the *whole store* and its
multiplicity c_j (trials per policy over the whole store), not a part's. A light scan
of the ``policy_id`` column of every file gives them (:func:`store_counts`), and each
part computes its trials' denominators from them (``ReplayData.mixture_counts``), at
O(K) per trial for K distinct behaviour policies.

Two engines apply a per-part function to every part and combine the results:

* :class:`StreamedEngine` (``--engine local`` when the store does not fit the memory
  limit): reads one batch of trials at a time, so peak memory is one batch plus
  8 bytes per trial (the denominators, kept for the next pass) whatever n is;
* :class:`DaskEngine` (``--engine dask``): loads each part once on a Dask worker,
  keeps it there, and runs each evaluation as one map-reduce; the client holds the
  policy specs, the mixture and the final combine.

:func:`plan_execution` chooses: loaded (the store in memory, as :meth:`Store.load`),
streamed, or distributed, from the store's size estimate (steps × bytes per step)
and ``--memory-limit``.
"""

from __future__ import annotations

import dataclasses
import math
import os
import re
import warnings
from contextlib import contextmanager
from dataclasses import dataclass
from functools import cached_property
from pathlib import Path
from typing import Any, Callable, Iterator, Sequence

import numpy as np

from isreplay.errors import EstimationError, IsReplayError, PolicyError, StoreError
from isreplay.estimators import (DEFAULT_BLOCK_ELEMENTS, Estimate, GradSums, MixtureEstimator, ReplayData,
                                 ValueAndGrad, WeightSums, behaviour_coverage, behaviour_log_likelihoods, check_support,
                                 grad_sums)
from isreplay.policies.base import DEFAULT_FLOOR, Policy

ENGINES = ("local", "dask")
#: the default memory limit: this fraction of the machine's memory (or of the cgroup's limit)
DEFAULT_MEMORY_FRACTION = 0.5
#: peak resident bytes per logged step while :meth:`Store.load` reads a store and one
#: estimate runs on it (Arrow table, compact arrays, count statistics), plus per step
#: and reward source: a 200,000 x 100 left-right store peaked at 638 MB (822 MB before
#: the compact layout), 133 MB of it the interpreter and libraries; rounded up
LOADED_BYTES_PER_STEP = 40
LOADED_BYTES_PER_SOURCE_STEP = 16
#: steps per batch when streaming: the 200,000 x 100 store streamed peaks at 266-283 MB
#: (about 140 MB over the interpreter's), 384 MB with batches of 1,000,000 steps
STREAM_CHUNK_STEPS = 250_000
#: what to install for ``--engine dask``
DASK_INSTALL = "pip install 'isreplay[dask]'"

_UNITS = {"": 1, "b": 1, "k": 2**10, "kb": 10**3, "kib": 2**10, "m": 2**20, "mb": 10**6, "mib": 2**20,
          "g": 2**30, "gb": 10**9, "gib": 2**30, "t": 2**40, "tb": 10**12, "tib": 2**40}


# --------------------------------------------------------------------------- sizes and plans
def parse_size(text: str | int) -> int:
    """Bytes from ``2GiB``, ``500MB``, ``1.5G`` (K/M/G/T alone are binary) or a plain number."""
    if isinstance(text, (int, np.integer)) and not isinstance(text, bool):
        value, unit = float(text), ""
    else:
        m = re.fullmatch(r"\s*([0-9]*\.?[0-9]+(?:[eE][+-]?[0-9]+)?)\s*([A-Za-z]*)\s*", str(text))
        if not m or m.group(2).lower() not in _UNITS:
            raise ValueError(f"Expect a size such as 2GiB, 500MB or 1.5G, actually: {text!r}")
        value, unit = float(m.group(1)), m.group(2).lower()
    size = value * _UNITS[unit]
    if not math.isfinite(size) or size < 1:
        raise ValueError(f"Expect a positive size, actually: {text!r}")
    return int(size)


def format_size(n: float) -> str:
    for unit, scale in (("TiB", 2**40), ("GiB", 2**30), ("MiB", 2**20), ("KiB", 2**10)):
        if n >= scale:
            return f"{n / scale:.3g} {unit}"
    return f"{int(n)} B"


def machine_memory() -> int:
    """The memory this process may use: the machine's RAM, or the cgroup's limit if lower."""
    total = os.sysconf("SC_PAGE_SIZE") * os.sysconf("SC_PHYS_PAGES")
    for path in ("/sys/fs/cgroup/memory.max", "/sys/fs/cgroup/memory/memory.limit_in_bytes"):
        try:
            text = Path(path).read_text().strip()
        except OSError:
            continue
        if text.isdigit() and 0 < int(text) < total:
            total = int(text)
    return int(total)


def default_memory_limit() -> int:
    """:data:`DEFAULT_MEMORY_FRACTION` of :func:`machine_memory`."""
    return int(DEFAULT_MEMORY_FRACTION * machine_memory())


def loaded_bytes(n_steps: int, n_sources: int = 1) -> int:
    """The peak resident memory of loading ``n_steps`` logged steps and estimating on them."""
    return int(n_steps * (LOADED_BYTES_PER_STEP + LOADED_BYTES_PER_SOURCE_STEP * n_sources))


@dataclass(frozen=True)
class Plan:
    """How a command runs: ``engine`` local or dask; ``mode`` loaded (the store in
    memory), streamed (one batch at a time) or distributed (parts on Dask workers)."""

    engine: str
    mode: str
    memory_limit: int
    estimated_bytes: int
    n_trials: int
    n_steps: int
    n_files: int
    scheduler: str | None = None

    def to_dict(self) -> dict:
        return {
            "engine": self.engine, "mode": self.mode, "scheduler": self.scheduler,
            "memory_limit_bytes": self.memory_limit, "estimated_bytes": self.estimated_bytes,
            "n_trials": self.n_trials, "n_steps": self.n_steps, "n_files": self.n_files,
        }

    def describe(self) -> str:
        """One line for the text output: which engine and mode, and why."""
        size = f"the trials need about {format_size(self.estimated_bytes)} loaded"
        if self.engine == "dask":
            return f"engine dask ({self.scheduler or 'a LocalCluster'}): {self.n_files} files as parts on the workers"
        rel = "within" if self.mode == "loaded" else "over"
        return f"engine local, {self.mode}: {size}, {rel} the memory limit of {format_size(self.memory_limit)}"


def require_dask():
    """``dask.distributed``, or an :class:`IsReplayError` saying how to install it."""
    try:
        import distributed
    except ImportError:
        raise IsReplayError(f"--engine dask needs Dask, an optional extra: {DASK_INSTALL}") from None
    return distributed


def plan_execution(store, engine: str = "local", scheduler: str | None = None,
                   memory_limit: str | int | None = None) -> Plan:
    """Choose how to run on ``store`` (a :class:`~isreplay.store.Store`): loaded when its
    size estimate (:func:`loaded_bytes`) is within ``memory_limit`` (default
    :func:`default_memory_limit`), else streamed; distributed with ``engine="dask"``."""
    from isreplay.store import scan_trial_files

    if engine not in ENGINES:
        raise IsReplayError(f"unknown engine {engine!r} (choose from {', '.join(ENGINES)})")
    if scheduler is not None and engine != "dask":
        raise IsReplayError("--scheduler applies to --engine dask")
    limit = default_memory_limit() if memory_limit is None else parse_size(memory_limit)
    if engine == "dask":
        require_dask()
    try:
        scans = scan_trial_files(store, counts=False)
    except StoreError:  # a broken file: the command's own read says so, after its other checks
        return Plan(engine, "distributed" if engine == "dask" else "loaded", limit, 0, 0, 0, 0, scheduler)
    n_trials, n_steps = sum(s.n_trials for s in scans), sum(s.n_steps for s in scans)
    need = loaded_bytes(n_steps, len(store.info.sources))
    mode = "distributed" if engine == "dask" else ("loaded" if need <= limit else "streamed")
    return Plan(engine, mode, limit, need, n_trials, n_steps, len(scans), scheduler)


# --------------------------------------------------------------------------- parts of the whole mixture
def store_counts(policy_ids: Sequence[str], scans: Sequence[Any]) -> np.ndarray:
    """``[P]`` trials per policy (in ``policy_ids`` order) over the whole store: the
    multiplicities c_j of its mixture p̄ (thesis §2.5), from the files' light scans."""
    counts = dict.fromkeys(policy_ids, 0)
    for s in scans:
        for pid, c in s.policy_counts.items():
            if pid in counts:
                counts[pid] += c
    return np.array([counts[p] for p in policy_ids], dtype=np.int64)


def as_part(data: ReplayData, counts: np.ndarray, where: Any, log_density: np.ndarray | None = None) -> ReplayData:
    """``data`` (some of a store's trials) as a part of the whole store: its
    ``mixture_counts`` are the store's, so its denominators p̄(hⁱ) are the whole
    mixture's (:func:`isreplay.estimators.compute_log_density`, computed here unless
    ``log_density`` gives them) and its partial sums combine into the whole's."""
    part = dataclasses.replace(data, mixture_counts=counts, _log_density=log_density)
    try:
        part.log_density
    except EstimationError as e:  # name the file: the trial index is the part's
        raise EstimationError(f"{where}: {e}") from None
    return part


# --------------------------------------------------------------------------- per-part work
def _combine(a, b):
    return b if a is None else a.combine(b)


def _combine_lists(a, b):
    return b if a is None else [x.combine(y) for x, y in zip(a, b)]


@dataclass(frozen=True)
class PartFacts:
    """What the support check needs of a part: its trial count, its propensity-only
    trials, and the observations it visits (``[X]`` bool for a discrete space, the
    distinct rows for a continuous one)."""

    n_trials: int
    n_propensity: int
    visited: np.ndarray

    def combine(self, other: "PartFacts") -> "PartFacts":
        if self.visited.dtype == bool:
            visited = self.visited | other.visited
        else:
            visited = np.unique(np.concatenate([self.visited, other.visited]), axis=0)
        return PartFacts(self.n_trials + other.n_trials, self.n_propensity + other.n_propensity, visited)


def part_facts(data: ReplayData, visits: bool = True) -> PartFacts:
    """A part's :class:`PartFacts`; without ``visits``, no continuous observations are
    kept (:func:`needs_visits`: the support check will not look at them)."""
    b = data.batch
    if b.is_discrete:
        visited = np.bincount(b.observations, minlength=b.n_observations)[: b.n_observations] > 0
    elif visits:
        visited = np.unique(b.observations, axis=0)
    else:
        visited = np.zeros((0,) + b.observations.shape[1:])
    return PartFacts(data.n_trials, int(data.propensity_trials.sum()), visited)


def needs_visits(info, policies: Sequence[Policy | None], counts: np.ndarray) -> bool:
    """Whether the support check reads the visited observations: always for a discrete
    space (a bool per observation); for a continuous one only when no behaviour policy
    with trials has full support (else every distinct observation vector would be kept,
    as many as the steps)."""
    if info.observation_space.discrete:
        return True
    try:
        return not any(p.has_full_support() for p, c in zip(policies, counts) if p is not None and c > 0)
    except PolicyError:  # the support check says it cannot check
        return False


def part_weight_sums(data: ReplayData, target: Policy) -> WeightSums:
    """A part's :class:`WeightSums` for ``target`` (its denominators already set)."""
    return MixtureEstimator().weight_sums(target, data)


def part_grad_sums(data: ReplayData, target: Policy) -> GradSums:
    """A part's :class:`~isreplay.estimators.GradSums` for ``target``."""
    return grad_sums(target, data)


def part_many_weight_sums(data: ReplayData, policies: Sequence[Policy]) -> list[WeightSums]:
    """A part's :class:`WeightSums` for each of ``policies`` (blocks of log-likelihoods)."""
    log_q, returns = data.log_density, data.batch.returns
    out: list[WeightSums] = []
    step = max(1, DEFAULT_BLOCK_ELEMENTS // max(1, data.n_trials))
    for s in range(0, len(policies), step):
        ll = behaviour_log_likelihoods(data.batch, list(policies[s:s + step])) - log_q[:, None]
        out += WeightSums.from_log_weight_columns(ll, returns)
    return out


def part_surface_sums(data: ReplayData, template: Policy, policies: Sequence[Policy]) -> list[WeightSums]:
    """A part's :class:`WeightSums` at every grid policy of a surface (as
    :func:`isreplay.surface.estimate_surface` scores them)."""
    from isreplay.surface import _grid_log_likelihoods

    log_q, returns = data.log_density, data.batch.returns
    out: list[WeightSums] = [None] * len(policies)  # type: ignore[list-item]
    for js, ll in _grid_log_likelihoods(template, list(policies), list(range(len(policies))), data.batch):
        for j, sums in zip(js, WeightSums.from_log_weight_columns(ll - log_q[:, None], returns)):
            out[j] = sums
    return out


# --------------------------------------------------------------------------- the whole store, without its trials
class StoreSummary:
    """The target-independent facts of a store that the estimate's report needs, without
    its trials: the attributes of :class:`ReplayData` that
    :func:`~isreplay.estimators.behaviour_coverage`, :func:`~isreplay.estimators.check_support`,
    :func:`isreplay.search.sampled_starts` and :func:`isreplay.surface.behaviour_points`
    read (``batch.observations`` are the distinct visited observations, and
    ``propensity_trials.sum()`` is the number of propensity-only trials)."""

    def __init__(self, info, policy_ids: Sequence[str], policies: Sequence[Policy | None], counts: np.ndarray,
                 facts: PartFacts):
        obs = info.observation_space
        self.policy_ids, self.policies = list(policy_ids), list(policies)
        spec_known = np.array([p is not None for p in self.policies], dtype=bool)
        self.behaviour_indices = np.flatnonzero((counts > 0) & spec_known)
        self.n_trials = facts.n_trials
        self.propensity_trials = np.int64(facts.n_propensity)
        self.batch = _VisitedBatch(
            np.flatnonzero(facts.visited) if obs.discrete else facts.visited,
            info.action_space.n, obs.n if obs.discrete else None, tuple(info.sources))

    @cached_property
    def coverage(self):
        return behaviour_coverage(self)  # type: ignore[arg-type]


@dataclass(frozen=True)
class _VisitedBatch:
    observations: np.ndarray
    n_actions: int
    n_observations: int | None
    sources: tuple[str, ...]

    @property
    def is_discrete(self) -> bool:
        return self.n_observations is not None


# --------------------------------------------------------------------------- engines
class Engine:
    """A store's trials as parts with the whole store's denominators; subclasses apply a
    per-part function to every part and combine the results (:meth:`map_reduce`)."""

    plan: Plan
    sources: tuple[str, ...]

    @property
    def summary(self) -> StoreSummary:
        raise NotImplementedError

    def map_reduce(self, fn: Callable, args: tuple, combine: Callable) -> Any:
        raise NotImplementedError

    def close(self) -> None:
        pass

    # ------------------------------------------------------------ operations
    def weight_sums(self, target: Policy) -> WeightSums:
        return self.map_reduce(part_weight_sums, (target,), _combine)

    def weight_sums_many(self, policies: Sequence[Policy]) -> list[WeightSums]:
        if not policies:
            return []
        return self.map_reduce(part_many_weight_sums, (list(policies),), _combine_lists)

    def value_and_grad(self, target: Policy, normalized: bool = True) -> ValueAndGrad:
        """:func:`isreplay.estimators.estimate_value_and_grad` over every part."""
        return self.map_reduce(part_grad_sums, (target,), _combine).value_and_grad(normalized)

    def estimate(self, target: Policy, normalized: bool = True) -> Estimate:
        """:meth:`MixtureEstimator.estimate` over every part, support check and notes included."""
        sums = self.weight_sums(target)
        summary = self.summary
        violations, unchecked = check_support(target, summary)  # type: ignore[arg-type]
        return MixtureEstimator(normalized).estimate_from_sums(
            sums, self.sources, n_propensity_trials=int(summary.propensity_trials),
            support_violations=violations, unchecked=unchecked)

    def surface_sums(self, template: Policy, policies: Sequence[Policy]) -> list[WeightSums]:
        if not policies:
            return []
        return self.map_reduce(part_surface_sums, (template, list(policies)), _combine_lists)


def _store_setup(store) -> tuple[list, dict, list[str], list, np.ndarray]:
    """The files' scans, the policies by id, the sorted ids (the loaded store's
    ``policy_index`` order), the policies in that order, and the store's multiplicities;
    a repeated trial id is the :class:`StoreError` :meth:`Store.load` gives."""
    from isreplay.store import duplicate_trial_id, scan_trial_files

    policies = store.load_policies()
    scans = scan_trial_files(store, ids=True)
    dup = duplicate_trial_id(store, scans)
    if dup:
        raise StoreError(dup)
    if not sum(s.n_trials for s in scans):
        raise StoreError(f"{store.path}: the store holds no trials")
    ids = sorted(policies)
    return scans, policies, ids, [policies[p] for p in ids], store_counts(ids, scans)


class StreamedEngine(Engine):
    """Every pass reads the store one batch of at most ``chunk_trials`` trials at a time
    (default: about :data:`STREAM_CHUNK_STEPS` steps); the first pass checks each batch
    as :meth:`Store.load` does and keeps its denominators (8 bytes per trial) for the
    later passes, which only read."""

    def __init__(self, store, plan: Plan, chunk_trials: int | None = None):
        self.store, self.plan = store, plan
        self.sources = tuple(store.info.sources)
        self._scans, self._policies, self._ids, self._ordered, self._counts = _store_setup(store)
        self._visits = needs_visits(store.info, self._ordered, self._counts)
        if chunk_trials is None:
            mean_steps = max(1.0, plan.n_steps / max(1, plan.n_trials))
            chunk_trials = max(1, int(STREAM_CHUNK_STEPS / mean_steps))
        self.chunk_trials = int(chunk_trials)
        self._densities: list[np.ndarray] | None = None
        self._facts: PartFacts | None = None

    def _parts(self) -> Iterator[tuple[ReplayData, PartFacts | None]]:
        from isreplay.store import iter_trial_chunks

        first = self._densities is None
        densities: list[np.ndarray] = []
        k = 0
        for scan in self._scans:
            for data in iter_trial_chunks(self.store, scan.path, self._policies, self.chunk_trials, validate=first):
                cached = None if first else self._densities[k]
                if cached is not None and len(cached) != data.n_trials:
                    raise StoreError(f"{scan.path}: changed while it was read")
                part = as_part(data, self._counts, scan.path, cached)
                if first:
                    densities.append(part.log_density)
                yield part, (part_facts(part, self._visits) if first else None)
                k += 1
        if first:
            self._densities = densities

    def map_reduce(self, fn: Callable, args: tuple, combine: Callable) -> Any:
        acc, facts = None, None
        for part, f in self._parts():
            acc = combine(acc, fn(part, *args))
            if f is not None:
                facts = _combine(facts, f)
        if facts is not None:
            self._facts = facts
        return acc

    @property
    def summary(self) -> StoreSummary:
        if self._facts is None:
            self.map_reduce(_nothing, (), _combine_nothing)
        return StoreSummary(self.store.info, self._ids, self._ordered, self._counts, self._facts)


def _nothing(part: ReplayData) -> None:
    return None


def _combine_nothing(a: None, b: None) -> None:
    return None


# ---- functions run on Dask workers (module level, so that workers can import them)
class _Args:
    """Arguments scattered to the workers as one object (a bare list would be split)."""

    def __init__(self, args: tuple):
        self.args = args


def _load_part(spec: tuple[str, tuple[int, ...] | None], store_path: str, shared: _Args) -> ReplayData:
    """A worker reads its part (a file, or some of its row groups) and computes its
    denominators under the whole store's mixture."""
    from isreplay.store import Store, read_trial_part

    path, groups = spec
    policies, counts = shared.args
    data = read_trial_part(Store.open(store_path), Path(path), policies, groups)
    return as_part(data, counts, path)


def _apply(part: ReplayData, fn: Callable, boxed: _Args):
    return fn(part, *boxed.args)


class DaskEngine(Engine):
    """Each part (a file, or each row group of a large file that has several) is read
    once by a Dask worker and kept there as :class:`ReplayData` with the whole store's
    denominators; each evaluation is one map-reduce: the per-part function on the
    workers, the combine on the client, in part order. The client holds the policy
    specs and the multiplicities (sent once), and the combined sums."""

    def __init__(self, store, plan: Plan, client):
        self.store, self.plan, self.client = store, plan, client
        self.sources = tuple(store.info.sources)
        scans, policies, self._ids, self._ordered, self._counts = _store_setup(store)
        specs = []
        for s in scans:
            if len(s.row_groups) > 1 and s.n_steps > STREAM_CHUNK_STEPS:
                specs += [(str(s.path), (g,)) for g in range(len(s.row_groups))]
            else:
                specs.append((str(s.path), None))
        self._shared = client.scatter(_Args((policies, self._counts)), hash=False)
        self._futures = client.map(_load_part, specs, store_path=str(store.path), shared=self._shared, pure=False)
        _gather_in_order(client, self._futures)  # a part's error is raised here, the first in file order
        facts = self.map_reduce(part_facts, (needs_visits(store.info, self._ordered, self._counts),), _combine)
        self._summary = StoreSummary(store.info, self._ids, self._ordered, self._counts, facts)

    @property
    def summary(self) -> StoreSummary:
        return self._summary

    def map_reduce(self, fn: Callable, args: tuple, combine: Callable) -> Any:
        boxed = self.client.scatter(_Args(args), hash=False)
        results = _gather_in_order(self.client, self.client.map(_apply, self._futures, fn=fn, boxed=boxed, pure=False))
        acc = None
        for r in results:
            acc = combine(acc, r)
        return acc

    def close(self) -> None:
        for f in getattr(self, "_futures", ()):
            f.release()


def _gather_in_order(client, futures: list) -> list:
    """The results of ``futures``; where some fail, the error of the first in list order
    (the one :meth:`Store.load` would meet first), not of whichever failed first."""
    import concurrent.futures

    import distributed

    try:
        distributed.wait(futures)
        for f in futures:
            if f.status == "error":
                f.result()  # raises the task's own exception (an IsReplayError is a one-line error)
        return client.gather(futures)
    except (distributed.KilledWorker, concurrent.futures.CancelledError) as e:  # a worker died (memory?) or left
        raise IsReplayError(f"the Dask cluster lost the work: {type(e).__name__}: {_first_line(e)}") from None


#: the LocalCluster started when ``--engine dask`` names no scheduler
LOCAL_CLUSTER = {"n_workers": 2, "threads_per_worker": 1, "processes": True}


@contextmanager
def dask_client(scheduler: str | None = None):
    """A ``dask.distributed`` client of the scheduler at ``scheduler`` (e.g.
    ``tcp://host:8786``), or of a :data:`LOCAL_CLUSTER` started for the command (its
    workers' memory limits are Dask's default, the machine's memory shared among them)."""
    import logging

    distributed = require_dask()
    if scheduler is not None:
        try:
            client = distributed.Client(scheduler, timeout="10s")
        except (OSError, TimeoutError, ValueError) as e:  # unreachable, or not an address
            raise IsReplayError(f"--scheduler {scheduler}: cannot connect ({e})") from None
        try:
            yield client
        finally:
            client.close()
        return
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        # the workers' logs stay quiet: a part's error comes back to the client as its exception
        cluster = distributed.LocalCluster(dashboard_address=":0", silence_logs=logging.CRITICAL, **LOCAL_CLUSTER)
    try:
        with distributed.Client(cluster) as client:
            yield client
    finally:
        cluster.close()


@contextmanager
def open_engine(store, plan: Plan, client=None) -> Iterator[Engine]:
    """The engine ``plan`` names on ``store`` (a :class:`~isreplay.store.Store`);
    ``client``: a ``dask.distributed`` client to use instead of the plan's scheduler."""
    if plan.mode == "streamed":
        yield StreamedEngine(store, plan)
        return
    if plan.mode != "distributed":
        raise IsReplayError(f"no engine runs mode {plan.mode!r}: a loaded store is estimated by Store.load")
    if client is not None:
        engine = DaskEngine(store, plan, client)
        try:
            yield engine
        finally:
            engine.close()
        return
    with dask_client(plan.scheduler) as c:
        engine = DaskEngine(store, plan, c)
        try:
            yield engine
        finally:
            engine.close()


def _first_line(e: BaseException) -> str:
    return (str(e).strip().splitlines() or [type(e).__name__])[0]


# --------------------------------------------------------------------------- commands on an engine
@dataclass
class EngineObjective:
    """:class:`isreplay.search.EstimateObjective` on an engine: θ ↦ one source's estimate
    and its gradient, one map-reduce per evaluation; with ``theta_max``, −inf where
    Σ w̃² exceeds it (thesis §3.3)."""

    engine: Engine
    template: Policy
    source: int = 0
    normalized: bool = True
    theta_max: float | None = None

    def __call__(self, theta: np.ndarray, need_grad: bool = True) -> tuple[float, np.ndarray | None]:
        try:
            pol = self.template.with_params(theta)
        except PolicyError:
            return -math.inf, None
        if not need_grad:
            sums = self.engine.weight_sums(pol)
            if sums.degenerate or (self.theta_max is not None and sums.sum_sq_normalized() > self.theta_max):
                return -math.inf, None
            f = float((sums.normalized() if self.normalized else sums.unnormalized())[self.source])
            return (f if np.isfinite(f) else -math.inf), None
        vg = self.engine.value_and_grad(pol, self.normalized)
        f, g = float(vg.values[self.source]), vg.grads[self.source]
        if not np.isfinite(f) or (self.theta_max is not None and vg.sum_sq > self.theta_max):
            return -math.inf, None
        return f, g


def optimize_on(engine: Engine, template: Policy, *, source: int = 0, normalized: bool = True,
                theta_max: float | None = None, floor: float = DEFAULT_FLOOR, max_iter: int = 100,
                ftol: float | None = None):
    """:func:`isreplay.search.optimize_policy` on an engine: the same start (the stored
    behaviour policy of the template's class with the best estimate, all scored in one
    pass), the same conjugate-gradient ascent (§2.6), each evaluation one map-reduce."""
    from isreplay.search import (SEARCH_FTOL, ConvergenceWarning, SearchResult, conjugate_gradient_ascent,
                                 sampled_starts)

    summary = engine.summary
    constraints = template.constraints(floor)
    cands = sampled_starts(summary, template)
    vals = {}
    for j, sums in zip(cands, engine.weight_sums_many([summary.policies[j] for j in cands])):
        if not sums.degenerate:
            v = (sums.normalized() if normalized else sums.unnormalized())[source]
            if np.isfinite(v):
                vals[j] = (float(v), float(sums.sum_sq_normalized()))
    ok = {j: v for j, v in vals.items() if theta_max is None or v[1] <= theta_max}
    label = "initial policy"
    start, reuse = template, None
    if ok:
        j = max(ok, key=lambda k: ok[k][0])
        start, label = summary.policies[j], f"sampled policy {summary.policy_ids[j]}"
    elif vals:
        j = max(vals, key=lambda k: vals[k][0])
        reuse, label = summary.policies[j], f"sampled policy {summary.policy_ids[j]}"
    if reuse is not None:
        est = engine.estimate(reuse, normalized)
        return SearchResult(reuse, est, est.sources[engine.sources[source]].value, True, 0, 0,
                            "no sampled policy meets the variance bound; reusing the best sampled policy",
                            label, reused_sampled_policy=True)
    objective = EngineObjective(engine, template, source, normalized, theta_max)
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always", ConvergenceWarning)
        res = conjugate_gradient_ascent(objective, constraints.project(start.params), constraints, max_iter=max_iter,
                                        ftol=SEARCH_FTOL if ftol is None else ftol)
    for w in caught:
        warnings.warn(w.message, w.category, stacklevel=2)
    best = template.with_params(res.theta)
    est = engine.estimate(best, normalized)
    return SearchResult(best, est, res.value, res.converged, res.n_iterations, res.n_evaluations, res.message, label)


def surface_on(engine: Engine, template: Policy, axes, normalized: bool = True, exact_model: Any = None):
    """:func:`isreplay.surface.estimate_surface` on an engine: the weight sums of every grid
    policy in one pass over the parts."""
    from isreplay.surface import SurfaceResult, _check_axes, _summaries, grid_policies

    axes = _check_axes(axes, template)
    policies = grid_policies(template, axes)
    shape = tuple(len(a.values) for a in axes)
    sources, summary = engine.sources, engine.summary
    k, n_points = len(sources), len(policies)
    vals, errs = np.full((n_points, k), np.nan), np.full((n_points, k), np.nan)
    ssq, ess = np.full(n_points, np.nan), np.full(n_points, np.nan)
    live = [j for j, p in enumerate(policies) if p is not None]
    template.check_spaces(summary.batch.n_observations, summary.batch.n_actions)
    for j, sums in zip(live, engine.surface_sums(template, [policies[j] for j in live])):
        vals[j], errs[j], ssq[j], ess[j] = _summaries(sums, normalized, k)
    exact = None
    if exact_model is not None:
        from isreplay.exact import exact_returns

        ex = np.full((n_points, k), np.nan)
        for j in live:
            ex[j] = exact_returns(exact_model, policies[j])
        exact = {s: ex[:, i].reshape(shape) for i, s in enumerate(sources)}
    return SurfaceResult(
        axes=axes, sources=sources, estimator="normalized" if normalized else "unnormalized",
        n_trials=summary.n_trials,
        values={s: vals[:, i].reshape(shape) for i, s in enumerate(sources)},
        stderr={s: errs[:, i].reshape(shape) for i, s in enumerate(sources)},
        sum_sq_weights=ssq.reshape(shape), ess=ess.reshape(shape), exact=exact, template=template.to_spec(),
    )


__all__ = [
    "DaskEngine", "Engine", "EngineObjective", "PartFacts", "Plan", "StoreSummary", "StreamedEngine", "as_part",
    "dask_client", "default_memory_limit", "loaded_bytes", "open_engine", "optimize_on", "parse_size",
    "plan_execution", "require_dask", "store_counts", "surface_on",
]
