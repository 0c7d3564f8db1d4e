"""Long-format step logs (CSV or Parquet, one row per step), read and written.

The columns are RLlib's by default (``eps_id``, ``t``, ``obs``, ``actions``,
``rewards``, ``action_prob`` / ``action_logp``); :class:`StepColumns` maps others.
Reading is vectorised (polars, then NumPy over all rows): rows are sorted by episode
(in order of first appearance) and step, and every check works on whole columns.
Rows are numbered from 1, not counting a CSV header.

An export (:func:`export_steps`) writes a store back in this format with RLlib's
names, one ``policy_id`` column, and the store's description and behaviour specs as
JSON (Parquet key-value metadata ``isreplay``, or a ``FILE.isreplay.json`` beside a
CSV file), so that importing the export gives the same store back.
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path
from typing import Sequence

import numpy as np
import polars as pl

from isreplay.errors import StoreError
from isreplay.io.log import Problem, StepLog, first_per_episode, source_name
from isreplay.store import StoreInfo, parse_json_text

#: Parquet key-value metadata key (and CSV side-car suffix) of an export's description.
META_KEY = "isreplay"
SIDECAR_SUFFIX = ".isreplay.json"
#: Policy classes whose action probability at a step depends only on that step's
#: observation, so that an export can log per-step probabilities.
REACTIVE_KINDS = ("tabular", "boltzmann", "factored")


@dataclass(frozen=True)
class StepColumns:
    """Which column holds what. ``None`` for ``obs``/``rewards``: RLlib's names
    (``obs``, else ``obs_0``, ``obs_1``...; ``rewards``, else every ``rewards_<source>``);
    ``prob``/``logp`` None: ``action_logp`` if present, else ``action_prob``;
    ``policy`` None: ``policy_id`` if present."""

    episode: str = "eps_id"
    step: str = "t"
    obs: tuple[str, ...] | None = None
    action: str = "actions"
    rewards: tuple[str, ...] | None = None
    prob: str | None = None
    logp: str | None = None
    policy: str | None = None
    first_step: int = 0


def read_table(path: Path) -> tuple[pl.DataFrame, dict | None]:
    """The log as a DataFrame (a CSV's columns as text, to find non-numbers) and the
    export description it carries, if any."""
    if not path.is_file():
        raise StoreError(f"{path}: no such file")
    suffix = path.suffix.lower()
    meta = None
    try:
        if suffix in (".parquet", ".pq"):
            import pyarrow.parquet as pq

            table = pq.read_table(path)
            raw = (table.schema.metadata or {}).get(META_KEY.encode())
            if raw is not None:
                meta = parse_json_text(raw.decode("utf-8", "replace"), f"{path}: metadata '{META_KEY}'")
            df = pl.from_arrow(table)
        elif suffix in (".csv", ".tsv", ".txt"):
            df = pl.read_csv(path, infer_schema=False, separator="\t" if suffix == ".tsv" else ",")
        else:
            raise StoreError(f"{path}: a step log is a .csv or .parquet file")
    except StoreError:
        raise
    except Exception as e:  # polars and pyarrow raise several types for malformed files
        msg = (str(e).strip().splitlines() or [type(e).__name__])[0]
        raise StoreError(f"{path}: cannot read ({msg})") from None
    side = path.with_name(path.name + SIDECAR_SUFFIX)
    if meta is None and side.is_file():
        from isreplay.store import read_json_file

        meta = read_json_file(side)
    return df, meta


def _resolve(df: pl.DataFrame, cols: StepColumns, path: Path) -> dict:
    names = df.columns

    def need(name: str, option: str) -> str:
        if name not in names:
            raise StoreError(f"{path}: column '{name}' ({option}) is not in the log (columns: {', '.join(names[:20])})")
        return name

    out = {"episode": need(cols.episode, "--episode-col"), "step": need(cols.step, "--step-col"),
           "action": need(cols.action, "--action-col")}
    if cols.obs:
        out["obs"] = [need(c, "--obs-col") for c in cols.obs]
    elif "obs" in names:
        out["obs"] = ["obs"]
    else:
        vec = []
        while f"obs_{len(vec)}" in names:
            vec.append(f"obs_{len(vec)}")
        if not vec:
            raise StoreError(f"{path}: no observation column ('obs' or obs_0, obs_1, ...; or --obs-col)")
        out["obs"] = vec
    if cols.rewards:
        out["rewards"] = [need(c, "--reward-col") for c in cols.rewards]
    elif "rewards" in names:
        out["rewards"] = ["rewards"]
    else:
        out["rewards"] = [c for c in names if c.startswith("rewards_")]
        if not out["rewards"]:
            raise StoreError(f"{path}: no reward column ('rewards' or rewards_<source>; or --reward-col)")
    if cols.logp:
        out["logp"] = need(cols.logp, "--logp-col")
    elif cols.prob:
        out["prob"] = need(cols.prob, "--prob-col")
    elif "action_logp" in names:
        out["logp"] = "action_logp"
    elif "action_prob" in names:
        out["prob"] = "action_prob"
    if cols.policy:
        out["policy"] = need(cols.policy, "--policy-col")
    elif "policy_id" in names:
        out["policy"] = "policy_id"
    return out


def _numbers(df: pl.DataFrame, name: str) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """``(values as float64, missing mask, not-a-number mask)`` of a column (NaN where bad)."""
    col = df.get_column(name)
    missing = col.is_null().to_numpy()
    if col.dtype == pl.String:
        stripped = col.str.strip_chars()
        missing = missing | (stripped == "").fill_null(True).to_numpy()
        num = stripped.cast(pl.Float64, strict=False)
    elif col.dtype.is_numeric() or col.dtype == pl.Boolean:
        num = col.cast(pl.Float64)
    else:
        num = pl.Series(name, [None] * len(col), dtype=pl.Float64)
    bad = num.is_null().to_numpy() & ~missing
    return num.fill_null(np.nan).to_numpy().astype(np.float64), missing, bad


def _vector_column(df: pl.DataFrame, name: str) -> np.ndarray | None:
    """A list-typed observation column (RLlib's vector ``obs`` in Parquet) as ``(N, d)``."""
    col = df.get_column(name)
    if not isinstance(col.dtype, (pl.List, pl.Array)):
        return None
    lengths = col.list.len().to_numpy()
    if len(lengths) and (lengths.min() != lengths.max()):
        raise StoreError(f"column '{name}': observation vectors differ in length")
    d = int(lengths[0]) if len(lengths) else 1
    flat = col.explode().cast(pl.Float64).fill_null(np.nan).to_numpy()
    return flat.reshape(len(col), d)


def read_steps(path: str | Path, cols: StepColumns = StepColumns()) -> StepLog:
    """Read a long-format step log into a :class:`StepLog` (problems recorded, not raised)."""
    path = Path(path)
    df, meta = read_table(path)
    names = _resolve(df, cols, path)
    n = df.height
    rows = np.arange(1, n + 1)
    problems: list[Problem] = []
    ep_raw = df.get_column(names["episode"])
    ep_missing = ep_raw.is_null().to_numpy()
    labels = ep_raw.cast(pl.String).fill_null("").to_numpy().astype(str)
    if ep_missing.any():
        r = int(np.flatnonzero(ep_missing)[0])
        raise StoreError(f"{path}: row {r + 1}, column '{names['episode']}': the episode id is missing; nothing was imported")
    uniq, first, inverse = np.unique(labels, return_index=True, return_inverse=True)
    rank = np.empty(len(uniq), dtype=np.int64)
    rank[np.argsort(first, kind="stable")] = np.arange(len(uniq))
    code = rank[inverse]
    episodes = uniq[np.argsort(first, kind="stable")]
    t, t_missing, t_bad = _numbers(df, names["step"])
    t_key = np.where(np.isfinite(t), t, -np.inf)
    order = np.lexsort((t_key, code))
    code, t, t_missing, t_bad = code[order], t[order], t_missing[order], t_bad[order]
    rows = rows[order]
    counts = np.bincount(code, minlength=len(uniq))
    offsets = np.concatenate([[0], np.cumsum(counts)]).astype(np.int64)

    def sorted_numbers(name):
        v, miss, bad = _numbers(df, name)
        return v[order], miss[order], bad[order]

    log = StepLog(source=str(path), episodes=episodes, offsets=offsets, observations=np.zeros(n),
                  actions=np.zeros(n), rewards=np.zeros((n, 0)), sources=(), rows=rows)
    log.columns = {"obs": ",".join(names["obs"]), "action": names["action"], "policy": names.get("policy", "policy_id"),
                   "prob": names.get("logp", names.get("prob", "action_prob"))}
    for k, c in enumerate(names["rewards"]):
        log.columns[f"reward:{k}"] = c

    def number_problems(column, miss, bad, what):
        problems.extend(first_per_episode(log, miss, column, lambda s: f"the {what} is missing"))
        problems.extend(first_per_episode(log, bad, column, lambda s: f"the {what} is not a number"))

    # steps: integers, first_step, first_step + 1, ... in each episode
    number_problems(names["step"], t_missing, t_bad, "step index")
    start = np.zeros(n, dtype=bool)
    start[offsets[:-1][counts > 0]] = True
    ok_t = np.isfinite(t)
    ep_bad_t = np.zeros(len(uniq), dtype=bool)
    ep_bad_t[code[~ok_t]] = True
    ok_t &= ~ep_bad_t[code]  # an episode with a step index that is not a number: that is its problem
    prev = np.concatenate([[np.nan], t[:-1]])
    expected = np.where(start, cols.first_step, prev + 1)  # each step follows the one before
    repeated = ok_t & ~start & (t == prev)
    problems += first_per_episode(log, repeated, names["step"], lambda s: f"step {_int(t[s])} is repeated")
    gap = ok_t & ~repeated & (t != expected)
    problems += first_per_episode(
        log, gap, names["step"],
        lambda s: (f"step {_int(expected[s])} is missing (the next step logged is {_int(t[s])})"
                   if t[s] > expected[s] and t[s] == int(t[s])
                   else f"step {_int(t[s])} is not an integer step index from {cols.first_step}"),
    )
    # observations
    vec = _vector_column(df, names["obs"][0]) if len(names["obs"]) == 1 else None
    if vec is not None:
        obs = vec[order]
        log.observation_discrete = False
        problems += first_per_episode(log, ~np.isfinite(obs).all(axis=1), names["obs"][0],
                                      lambda s: "an observation entry is missing or not a number")
    else:
        parts = []
        for c in names["obs"]:
            v, miss, bad = sorted_numbers(c)
            number_problems(c, miss, bad, "observation")
            parts.append(v)
        obs = parts[0] if len(parts) == 1 else np.stack(parts, axis=1)
        log.observation_discrete = None if len(parts) == 1 else False
        if len(parts) == 1:
            dtype = df.get_column(names["obs"][0]).dtype
            if dtype.is_float():
                log.observation_discrete = False
    log.observations = obs
    a, miss, bad = sorted_numbers(names["action"])
    number_problems(names["action"], miss, bad, "action")
    log.actions = a
    rewards = []
    for c in names["rewards"]:
        v, miss, bad = sorted_numbers(c)
        number_problems(c, miss, bad, "reward")
        rewards.append(v)
    log.rewards = np.stack(rewards, axis=1) if rewards else np.zeros((n, 0))
    log.sources = tuple(source_name(c) for c in names["rewards"])
    if "logp" in names or "prob" in names:
        col = names.get("logp") or names["prob"]
        v, miss, bad = sorted_numbers(col)
        problems.extend(first_per_episode(log, bad, col, lambda s: "the behaviour probability is not a number"))
        if "logp" in names:
            lp = v
            log.prob_values = None
        else:
            with np.errstate(divide="ignore", invalid="ignore"):
                lp = np.where(v > 0, np.log(np.where(v > 0, v, 1.0)), -np.inf)
            log.prob_values = v
        lp = np.where(bad, -np.inf, lp)  # not a number: the episode is bad, not "unlogged"
        lp = np.where(miss, np.nan, lp)
        log.logp = lp
    if "policy" in names:
        pcol = df.get_column(names["policy"])
        pmiss = pcol.is_null().to_numpy()[order]
        pid = pcol.cast(pl.String).fill_null("").to_numpy().astype(object)[order]
        problems += first_per_episode(log, pmiss, names["policy"], lambda s: "the behaviour id is missing")
        starts = np.repeat(offsets[:-1], counts)
        split = pid != pid[starts] if n else np.zeros(0, dtype=bool)
        problems += first_per_episode(
            log, split, names["policy"],
            lambda s: f"the episode is split across two behaviour ids ({pid[int(starts[s])]!r} and {pid[s]!r})")
        log.behaviour_ids = pid[offsets[:-1]] if len(uniq) else np.zeros(0, dtype=object)
    log.problems = problems
    if meta is not None:
        _apply_meta(log, meta, path)
    return log


def _apply_meta(log: StepLog, meta, path: Path) -> None:
    """An isreplay export's description: the store's spaces and sources, the specs by id."""
    from isreplay.policies import policy_from_spec

    if not isinstance(meta, dict) or "store" not in meta:
        return
    info = StoreInfo.from_json(meta["store"], f"{path}: metadata '{META_KEY}'")
    log.info = info
    if tuple(info.sources) != tuple(log.sources):
        if len(info.sources) != len(log.sources):
            raise StoreError(f"{path}: metadata names sources {list(info.sources)}, the log has {list(log.sources)}")
        log.sources = tuple(info.sources)
    for pid, spec in (meta.get("policies") or {}).items():
        if spec is not None:
            log.specs[pid] = policy_from_spec(
                parse_json_text(spec, f"{path}: spec of {pid}") if isinstance(spec, str) else spec,
                default_features=info.default_features)


def _int(x: float) -> str:
    return str(int(x)) if np.isfinite(x) and x == int(x) else format(float(x), "g")


def _fmt(x: float) -> str:
    return format(float(x), ".17g")


# --------------------------------------------------------------------------- export
def store_steps(store: str | Path) -> tuple[pl.DataFrame, dict]:
    """A store's trials as one long-format table (RLlib's names), and its description."""
    from isreplay.data import TrialBatch
    from isreplay.store import Store, canonical_spec
    import pyarrow as pa
    import pyarrow.compute as pc

    s = Store.open(store)
    policies = s.load_policies()
    data = s.load(policies)
    tables = [t for _, t in s.iter_trial_tables()]
    batch = data.batch
    n_steps = batch.lengths
    N = batch.n_steps_total
    trial_ids = np.asarray(data.trial_ids, dtype=object)
    step_trial = batch.trial_index
    cols: dict = {"eps_id": trial_ids[step_trial] if N else np.zeros(0, dtype=object)}
    cols["t"] = (np.arange(N) - np.repeat(batch.offsets[:-1], n_steps)).astype(np.int64)
    if batch.is_discrete:
        cols["obs"] = batch.observations.astype(np.int64)
    else:
        for j in range(batch.observations.shape[1]):
            cols[f"obs_{j}"] = batch.observations[:, j].astype(np.float64)
    cols["actions"] = batch.actions.astype(np.int64)
    for k, src in enumerate(s.info.sources):
        cols["rewards" if len(s.info.sources) == 1 else f"rewards_{src}"] = np.asarray(batch.rewards[:, k], dtype=np.float64)
    logp = np.full(N, np.nan)
    if tables:
        lp = pa.concat_arrays([c for t in tables for c in t.column("behavior_logp").chunks]) if N else None
        if lp is not None and lp.null_count < len(lp):
            present = ~lp.is_null().to_numpy(zero_copy_only=False)
            vals = pc.list_flatten(lp).to_numpy(zero_copy_only=False).astype(float)
            logp[np.repeat(present, n_steps)] = vals
    pid_of_trial = np.asarray(data.policy_ids, dtype=object)[data.policy_index]
    for j, policy in enumerate(data.policies):
        if policy is None or policy.kind not in REACTIVE_KINDS:
            continue
        trials = np.flatnonzero(data.policy_index == j)
        steps = np.flatnonzero(np.isin(step_trial, trials) & np.isnan(logp))
        if len(steps):  # each step as a trial of one step: its own log-probability
            one = TrialBatch(batch.observations[steps], batch.actions[steps], batch.rewards[steps],
                             np.arange(len(steps) + 1, dtype=np.int64), batch.n_actions, batch.n_observations, batch.sources)
            logp[steps] = policy.log_likelihood(one)
    cols["action_logp"] = logp
    with np.errstate(over="ignore"):
        cols["action_prob"] = np.exp(logp)
    cols["policy_id"] = pid_of_trial[step_trial] if N else np.zeros(0, dtype=object)
    df = pl.DataFrame({k: (v.tolist() if v.dtype == object else v) for k, v in cols.items()})
    df = df.with_columns(pl.col("action_logp").fill_nan(None), pl.col("action_prob").fill_nan(None))
    specs = {pid: (None if p is None else canonical_spec(p.to_spec())) for pid, p in policies.items()}
    meta = {"format": "isreplay-steps", "store": s.info.to_json(), "policies": specs}
    return df, meta


def export_steps(store: str | Path, out: str | Path) -> dict:
    """Write a store as a long-format step log (``.parquet`` or ``.csv``)."""
    import pyarrow.parquet as pq

    out = Path(out)
    suffix = out.suffix.lower()
    if suffix not in (".parquet", ".pq", ".csv"):
        raise StoreError(f"--out {out}: a step log is written as .parquet or .csv")
    from isreplay.api import check_out_path

    check_out_path(out)
    df, meta = store_steps(store)
    text = json.dumps(meta, sort_keys=True)
    if suffix == ".csv":
        df.write_csv(out, float_precision=None)
        out.with_name(out.name + SIDECAR_SUFFIX).write_text(text + "\n", encoding="utf-8")
    else:
        table = df.to_arrow()
        table = table.replace_schema_metadata({META_KEY: text})
        pq.write_table(table, out)
    return {
        "store": str(store), "out": str(out), "format": "steps", "n_trials": int(df.get_column("eps_id").n_unique()),
        "n_steps": df.height, "sources": list(meta["store"]["sources"]),
        "columns": df.columns,
    }
