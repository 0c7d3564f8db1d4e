"""Logged steps from other systems, checked and written into a store.

A :class:`StepLog` holds the steps of an outside log (a long-format step table, a
Minari dataset) sorted by episode and step, as flat arrays with offsets like
:class:`~isreplay.data.TrialBatch`, together with where each step came from (its row
in the file) for messages. :func:`write_log` checks every episode against the store's
spaces and the behaviour policies, and only when everything is known good (or, with
``skip_bad``, after dropping the bad episodes) creates the store and appends.

Behaviour policies: an episode whose behaviour id has a spec (``--behaviour-policy``,
or the specs an isreplay export recorded) becomes a trial of that spec'd policy (the
mixture denominator, thesis eq. 2.1, with every spec'd policy); one with only logged
propensities becomes a trial of a spec-less policy row carrying ``behavior_logp``
(a per-trial importance weight; ``schemas/README.md``).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import Sequence

import numpy as np

from isreplay.data import Trial, TrialBatch
from isreplay.errors import IsReplayError, PolicyError, StoreError
from isreplay.policies import Policy, load_policy
from isreplay.store import POLICY_ID, SOURCE_NAME, SpaceInfo, Store, StoreInfo

#: trials written per atomic file.
TRIALS_PER_FILE = 1_000
#: |Σ logged log-probability − the spec's log-likelihood| allowed, relative to max(1, |ll|).
LOGP_TOLERANCE = 1e-9
#: the spec-less policy id of logged propensities without a behaviour-id column.
DEFAULT_LOGGED_ID = "logged"


@dataclass(frozen=True)
class Problem:
    """One bad value: where (``row`` of the file, or ``None``), which episode and column."""

    episode: str
    column: str
    message: str
    row: int | None = None
    step: int | None = None  # the step within the episode, named where there are no rows

    def line(self) -> str:
        where = f"row {self.row}, " if self.row is not None else ""
        at = f" step {self.step}" if self.row is None and self.step is not None else ""
        return f"{where}column '{self.column}', episode {self.episode}{at}: {self.message}"


@dataclass
class StepLog:
    """Steps of an outside log, sorted by episode then step.

    Attributes:
      source: what was read (a file name or ``minari:ID``), for messages.
      episodes: ``(n,)`` labels of the episodes, in order of first appearance.
      offsets: ``(n + 1,)``; episode ``i`` covers steps ``offsets[i]:offsets[i+1]``.
      observations: ``(N,)`` float64 (one value per step) or ``(N, d)`` float64.
      actions: ``(N,)`` float64 (checked to be integers by :func:`write_log`).
      rewards: ``(N, K)`` float64; ``sources`` names the columns.
      logp: ``(N,)`` logged log-probability of each action (NaN where not logged), or None.
      behaviour_ids: ``(n,)`` behaviour-policy id of each episode, or None.
      rows: ``(N,)`` 1-based row of each step in the file (None: messages name the step).
      columns: column names for messages: keys "obs", "action", "reward:<k>", "prob", "policy".
      problems: problems found while reading (missing or repeated steps, non-numbers).
      info: the store description the log carries (an isreplay export), or None.
      specs: behaviour specs the log carries by behaviour id (an isreplay export).
      observation_discrete: whether one integer column holds the observation (None: unknown).
    """

    source: str
    episodes: np.ndarray
    offsets: np.ndarray
    observations: np.ndarray
    actions: np.ndarray
    rewards: np.ndarray
    sources: tuple[str, ...]
    logp: np.ndarray | None = None
    behaviour_ids: np.ndarray | None = None
    rows: np.ndarray | None = None
    columns: dict = field(default_factory=dict)
    problems: list[Problem] = field(default_factory=list)
    info: StoreInfo | None = None
    specs: dict = field(default_factory=dict)
    observation_discrete: bool | None = None
    #: the logged probabilities as written (for messages), when the log has probabilities
    prob_values: np.ndarray | None = None
    world_id: str | None = None
    world_kwargs: dict = field(default_factory=dict)

    @property
    def n_episodes(self) -> int:
        return len(self.offsets) - 1

    @property
    def episode_of_step(self) -> np.ndarray:
        return np.repeat(np.arange(self.n_episodes), np.diff(self.offsets))

    def where(self, step: int) -> int | None:
        return None if self.rows is None else int(self.rows[step])

    def column(self, key: str) -> str:
        return self.columns.get(key, key)


def first_per_episode(log: StepLog, bad_steps: np.ndarray, column: str, message) -> list[Problem]:
    """One :class:`Problem` for the first bad step of each episode (``bad_steps``: a mask over steps).

    ``message(step)`` gives the text for a step index."""
    idx = np.flatnonzero(bad_steps)
    if not len(idx):
        return []
    ep = log.episode_of_step[idx]
    _, first = np.unique(ep, return_index=True)
    return [Problem(str(log.episodes[ep[k]]), column, message(int(idx[k])), log.where(int(idx[k])),
                    int(idx[k] - log.offsets[ep[k]])) for k in first]


# --------------------------------------------------------------------------- behaviour
@dataclass(frozen=True)
class Behaviour:
    """``--behaviour-policy`` values: one spec for every episode and/or specs by id."""

    every: Policy | None = None
    by_id: dict = field(default_factory=dict)

    def for_id(self, behaviour_id: str | None) -> Policy | None:
        if behaviour_id is not None and behaviour_id in self.by_id:
            return self.by_id[behaviour_id]
        return self.every


def parse_behaviour(values: Sequence[str], default_features: str | None = None) -> Behaviour:
    """``SPEC`` (a JSON file, for every episode) or ``ID=SPEC`` (the episodes of one
    behaviour id), each at most once; a :class:`PolicyError` names a bad value."""
    every, by_id = None, {}
    for text in values or ():
        bid, sep, path = text.partition("=")
        if not sep or Path(text).exists():
            if every is not None:
                raise PolicyError(f"--behaviour-policy {text}: a spec for every episode is given twice")
            every = load_policy(text, default_features=default_features)
            continue
        if not bid:
            raise PolicyError(f"--behaviour-policy {text}: expected ID=SPEC with a non-empty ID")
        if bid in by_id:
            raise PolicyError(f"--behaviour-policy {text}: behaviour id {bid!r} is given twice")
        by_id[bid] = load_policy(path, default_features=default_features)
    return Behaviour(every, by_id)


# --------------------------------------------------------------------------- store description
def observed_info(log: StepLog) -> StoreInfo:
    """The store description from the observed ranges: discrete n = max + 1 (one
    integer column), else a box with the observed bounds; actions n = max + 1."""
    obs = log.observations
    if obs.ndim == 1 and log.observation_discrete is not False and _all_integral(obs):
        n_obs = int(obs.max()) + 1 if len(obs) else 1
        obs_space = SpaceInfo("discrete", n=max(n_obs, 1))
    else:
        o = obs.reshape(len(obs), -1)
        d = o.shape[1]
        finite = np.where(np.isfinite(o), o, np.nan)
        low = np.nanmin(finite, axis=0) if len(o) else np.full(d, -math.inf)
        high = np.nanmax(finite, axis=0) if len(o) else np.full(d, math.inf)
        low = np.where(np.isnan(low), -math.inf, low)
        high = np.where(np.isnan(high), math.inf, high)
        obs_space = SpaceInfo("box", shape=(d,), low=tuple(map(float, low)), high=tuple(map(float, high)))
    acts = log.actions[np.isfinite(log.actions)]
    n_act = int(acts.max()) + 1 if len(acts) and acts.max() >= 0 else 1
    return StoreInfo(tuple(log.sources), obs_space, SpaceInfo("discrete", n=max(n_act, 1)),
                     world_id=log.world_id, world_kwargs=dict(log.world_kwargs))


def world_info(world: str, env_kwargs: dict | None, sources: Sequence[str]) -> StoreInfo:
    """The store description of a world (``--world``); its reward sources must number
    as many as the log's reward columns (the world's names are used)."""
    from isreplay.api import store_info_for_env
    from isreplay.worlds import make_env

    env = make_env(world, env_kwargs)
    info = store_info_for_env(env, world, env_kwargs, None)
    if len(info.sources) != len(sources):
        raise StoreError(
            f"world {world} has {len(info.sources)} reward source(s) {list(info.sources)}, but the log has "
            f"{len(sources)} reward column(s) {list(sources)}"
        )
    return info


def _all_integral(x: np.ndarray) -> bool:
    x = x[np.isfinite(x)]
    return bool(np.all(x == np.round(x)) and (not len(x) or x.min() >= 0))


def choose_info(log: StepLog, store: Path, world: str | None, env_kwargs: dict | None) -> StoreInfo:
    """The log's own description, else ``--world``, else an existing store's, else the observed ranges."""
    if log.info is not None:
        return log.info
    if world is not None:
        return world_info(world, env_kwargs, log.sources)
    if log.world_id is not None:
        try:
            return world_info(log.world_id, log.world_kwargs, log.sources)
        except IsReplayError:
            pass
    if (Path(store) / "store.json").exists():
        return Store.open(store).info
    return observed_info(log)


# --------------------------------------------------------------------------- checks
def value_problems(log: StepLog, info: StoreInfo) -> list[Problem]:
    """Actions outside the action space, observations outside the observation space,
    non-finite rewards, probabilities outside (0, 1] (vectorised over all steps)."""
    out: list[Problem] = []
    if len(log.sources) != len(info.sources):
        raise StoreError(f"the log has {len(log.sources)} reward column(s), the store {len(info.sources)} source(s) {list(info.sources)}")
    n_act = info.action_space.n
    a = log.actions
    bad = ~(np.isfinite(a) & (a == np.round(a)) & (a >= 0) & (a < n_act))
    out += first_per_episode(log, bad, log.column("action"),
                             lambda s: f"action {_num(a[s])} is outside the action space {{0, ..., {n_act - 1}}}")
    obs_space = info.observation_space
    o = log.observations
    if obs_space.discrete:
        if o.ndim != 1:
            raise StoreError(f"the store's observations are discrete, but the log has {o.shape[1]} observation columns")
        bad = ~(np.isfinite(o) & (o == np.round(o)) & (o >= 0) & (o < obs_space.n))
        out += first_per_episode(log, bad, log.column("obs"),
                                 lambda s: f"observation {_num(o[s])} is outside the observation space {{0, ..., {obs_space.n - 1}}}")
    else:
        o2 = o.reshape(len(o), -1)
        if o2.shape[1] != obs_space.dim:
            raise StoreError(f"the store's observations are vectors of {obs_space.dim}, the log's of {o2.shape[1]}")
        bad = ~np.isfinite(o2).all(axis=1)
        out += first_per_episode(log, bad, log.column("obs"), lambda s: "an observation entry is not a finite number")
    for k, src in enumerate(log.sources):
        r = log.rewards[:, k]
        out += first_per_episode(log, ~np.isfinite(r), log.column(f"reward:{k}"),
                                 lambda s, r=r: f"reward {_num(r[s])} is not a finite number")
    if log.logp is not None:
        lp = log.logp
        bad = ~np.isnan(lp) & ~(np.isfinite(lp) & (lp <= 1e-12))
        col = log.column("prob")
        shown = log.prob_values

        def msg(s: int) -> str:
            p = shown[s] if shown is not None else _prob(lp[s])
            return f"probability {_num(p)} is outside (0, 1]"

        out += first_per_episode(log, bad, col, msg)
    return out


def _prob(lp: float) -> float:
    return math.exp(lp) if lp < 700 else math.inf


def _num(x: float) -> str:
    return format(float(x), ".17g") if math.isfinite(x) else str(float(x))


@dataclass
class Plan:
    """What :func:`write_log` will append: per store policy, its policy (or None) and trials."""

    groups: dict = field(default_factory=dict)  # key -> [policy | None, policy_id | None, [episode indices]]
    problems: list[Problem] = field(default_factory=list)
    store_ids: dict = field(default_factory=dict)  # behaviour id -> store policy id


def plan_policies(log: StepLog, info: StoreInfo, behaviour: Behaviour) -> Plan:
    """Assign each episode to a spec'd policy or to a spec-less id with logged propensities."""
    from isreplay.store import policy_id_for

    plan = Plan()
    obs = info.observation_space
    spec_policies: dict[str, Policy] = {}
    for bid, spec in log.specs.items():
        if spec is not None:
            spec_policies[bid] = spec
    ids = log.behaviour_ids if log.behaviour_ids is not None else np.full(log.n_episodes, None, dtype=object)
    lengths = np.diff(log.offsets)
    has_lp = np.zeros(log.n_episodes, dtype=bool)
    missing_lp = np.zeros(log.n_episodes, dtype=bool)
    if log.logp is not None and len(log.logp):
        nan = np.isnan(log.logp).astype(np.int64)
        n_nan = np.add.reduceat(nan, log.offsets[:-1], axis=0) if log.n_episodes else nan[:0]
        n_nan = np.where(lengths > 0, n_nan, 0)
        has_lp = n_nan == 0
        missing_lp = (n_nan > 0) & (n_nan < lengths)
    checked: set[int] = set()
    for i in range(log.n_episodes):
        bid = None if ids[i] is None else str(ids[i])
        policy = behaviour.for_id(bid) or spec_policies.get(bid if bid is not None else "")
        if policy is not None:
            if id(policy) not in checked:
                try:
                    policy.check_spaces(obs.n if obs.discrete else None, info.action_space.n)
                except PolicyError as e:
                    raise PolicyError(f"behaviour policy for id {bid!r} does not fit the store: {e}") from None
                checked.add(id(policy))
            key = ("spec", policy_id_for(policy.to_spec()))
            plan.groups.setdefault(key, [policy, None, []])[2].append(i)
            if bid is not None:
                plan.store_ids[bid] = key[1]
            continue
        if missing_lp[i]:
            step = int(log.offsets[i] + np.flatnonzero(np.isnan(log.logp[log.offsets[i]:log.offsets[i + 1]]))[0])
            plan.problems.append(Problem(str(log.episodes[i]), log.column("prob"),
                                         "the behaviour probability is missing", log.where(step)))
            continue
        if not has_lp[i]:
            plan.problems.append(Problem(
                str(log.episodes[i]), log.column("prob"),
                f"no behaviour probability is logged and no --behaviour-policy is given"
                + (f" for behaviour id {bid!r}" if bid is not None else ""),
                log.where(int(log.offsets[i])) if lengths[i] else None,
            ))
            continue
        pid = bid if bid is not None else DEFAULT_LOGGED_ID
        if not POLICY_ID.fullmatch(pid):
            raise StoreError(f"behaviour id {pid!r} (column '{log.column('policy')}') cannot be a policy id: "
                             "use letters, digits, '_', '-' and '.' (not first)")
        plan.groups.setdefault(("logged", pid), [None, pid, []])[2].append(i)
        plan.store_ids[pid if bid is not None else DEFAULT_LOGGED_ID] = pid
    if behaviour.by_id:
        if log.behaviour_ids is None:
            hint = "" if log.source.startswith("minari:") else " (name its column with --policy-col)"
            raise PolicyError(f"--behaviour-policy ID=SPEC needs behaviour ids, and {log.source} has none{hint}")
        unknown = sorted(set(behaviour.by_id) - {str(b) for b in log.behaviour_ids})
        if unknown:
            raise PolicyError(f"--behaviour-policy: behaviour id {unknown[0]!r} is not in {log.source}")
    return plan


def trials_of(log: StepLog, info: StoreInfo, episodes: Sequence[int], with_logp: bool) -> list[Trial]:
    """The :class:`Trial` objects of some episodes (types as the store wants them)."""
    discrete = info.observation_space.discrete
    out = []
    for i in episodes:
        s, e = int(log.offsets[i]), int(log.offsets[i + 1])
        obs = log.observations[s:e]
        obs = obs.astype(np.int64) if discrete else obs.reshape(e - s, -1).astype(np.float64)
        lp = None
        if with_logp and log.logp is not None and not np.isnan(log.logp[s:e]).any():
            lp = np.minimum(log.logp[s:e], 0.0)
        out.append(Trial(obs, log.actions[s:e].astype(np.int64), log.rewards[s:e], behavior_logp=lp))
    return out


def spec_problems(log: StepLog, info: StoreInfo, plan: Plan) -> list[Problem]:
    """Episodes impossible under their spec'd behaviour policy, or whose logged
    propensities disagree with it (Σₜ log π vs log A(h, π), to 1e-9)."""
    out = []
    for (kind, _), (policy, _, eps) in plan.groups.items():
        if kind != "spec" or not eps:
            continue
        trials = trials_of(log, info, eps, with_logp=True)
        batch = TrialBatch.from_trials(trials, info.action_space.n,
                                       info.observation_space.n if info.observation_space.discrete else None, info.sources)
        ll = np.asarray(policy.log_likelihood(batch), dtype=float)
        for k, i in enumerate(eps):
            if not np.isfinite(ll[k]):
                out.append(Problem(str(log.episodes[i]), log.column("action"),
                                   "impossible under its behaviour policy (an action of probability zero)",
                                   log.where(int(log.offsets[i]))))
            elif trials[k].behavior_logp is not None:
                got = float(np.sum(trials[k].behavior_logp))
                if not abs(got - ll[k]) <= LOGP_TOLERANCE * max(1.0, abs(ll[k])):
                    out.append(Problem(str(log.episodes[i]), log.column("prob"),
                                       f"the logged probabilities give log-likelihood {got:.12g}, but the behaviour "
                                       f"policy's spec gives {ll[k]:.12g}", log.where(int(log.offsets[i]))))
    return out


# --------------------------------------------------------------------------- writing
def write_log(
    log: StepLog,
    store: str | Path,
    behaviour: Behaviour,
    info: StoreInfo,
    skip_bad: bool = False,
) -> dict:
    """Check every episode of ``log``; then create ``store`` (if needed) and append.

    Without ``skip_bad`` the first problem (by row) is a :class:`StoreError` naming its
    row, column and episode, and nothing is written; with it the bad episodes are left
    out and listed in the result's ``skipped``.
    """
    store = Path(store)
    align_sources(log, info)
    if (store / "store.json").exists():
        reason = Store.open(store).info.compatible_with(info)
        if reason:
            raise StoreError(f"{store}: {reason}")
    problems = list(log.problems) + value_problems(log, info)
    bad_eps = {p.episode for p in problems}
    plan = plan_policies(log, info, behaviour)
    problems += plan.problems
    bad_eps |= {p.episode for p in plan.problems}
    # likelihoods only over episodes whose values are sound
    for g in plan.groups.values():
        g[2] = [i for i in g[2] if str(log.episodes[i]) not in bad_eps]
    problems += spec_problems(log, info, plan)
    problems = _first_per_column(problems)
    if problems and not skip_bad:
        more = f" (and {len(problems) - 1} more problem{'s' if len(problems) > 2 else ''})" if len(problems) > 1 else ""
        raise StoreError(f"{log.source}: {problems[0].line()}{more}; nothing was imported")
    bad_eps = {p.episode for p in problems}
    skipped = []
    seen = set()
    for p in problems:
        if p.episode not in seen:
            seen.add(p.episode)
            skipped.append({"episode": p.episode, "row": p.row, "column": p.column, "problem": p.message})
    groups = []
    for (kind, key), (policy, pid, eps) in plan.groups.items():
        eps = [i for i in eps if str(log.episodes[i]) not in bad_eps]
        if eps:
            groups.append((kind, key, policy, pid, eps))
    n_trials = sum(len(g[4]) for g in groups)
    if n_trials == 0:
        raise StoreError(f"{log.source}: no episode could be imported" + (f" ({len(skipped)} skipped)" if skipped else ""))
    s = Store.create(store, info)
    per_policy: dict[str, int] = {}
    n_steps = 0
    for kind, key, policy, pid, eps in groups:
        for start in range(0, len(eps), TRIALS_PER_FILE):
            trials = trials_of(log, info, eps[start:start + TRIALS_PER_FILE], with_logp=True)
            s.append(trials, policy, pid)
            n_steps += sum(t.n_steps for t in trials)
        per_policy[key] = per_policy.get(key, 0) + len(eps)
    return {
        "store": str(store),
        "source": log.source,
        "n_trials": n_trials,
        "n_steps": n_steps,
        "sources": list(info.sources),
        "world": None if info.world_id is None else info.world_id,
        "trials_per_policy": per_policy,
        "policy_ids": dict(plan.store_ids),
        "n_skipped": len(skipped),
        "skipped": skipped,
    }


def align_sources(log: StepLog, info: StoreInfo) -> None:
    """Put the log's reward columns in the store's source order where they carry the
    same names (``rewards_<source>``); otherwise they are taken in order."""
    if tuple(log.sources) == tuple(info.sources) or set(log.sources) != set(info.sources):
        return
    perm = [log.sources.index(src) for src in info.sources]
    log.rewards = log.rewards[:, perm]
    cols = {f"reward:{k}": log.columns.get(f"reward:{j}", f"reward:{j}") for k, j in enumerate(perm)}
    log.columns.update(cols)
    log.sources = tuple(info.sources)


def _first_per_column(problems: list[Problem]) -> list[Problem]:
    """The problems sorted by row, one per (episode, column): the first."""
    problems = sorted(problems, key=lambda p: (p.row is None, p.row or 0))
    seen, out = set(), []
    for p in problems:
        if (p.episode, p.column) not in seen:
            seen.add((p.episode, p.column))
            out.append(p)
    return out


def source_name(column: str) -> str:
    """A reward column's source name: ``rewards`` → ``reward``, ``rewards_X`` → ``X``."""
    if column == "rewards":
        return "reward"
    if column.startswith("rewards_") and SOURCE_NAME.match(column[8:]):
        return column[8:]
    if SOURCE_NAME.match(column):
        return column
    raise StoreError(f"reward column {column!r} cannot name a source: rename it to an identifier")
