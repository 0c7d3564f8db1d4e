"""The Parquet trial store (schema: ``schemas/``).

A store is a directory::

    STORE/
      store.json                 schema version, world, reward sources, spaces
      policies/<policy_id>.parquet   policy_id, spec (JSON text or null), created_at
      trials/<time>-<uuid>.parquet   one row per trial (see schemas/trials.md)
      .cache/                    derived data (mixture denominators); safe to delete

Every file is written to a temporary name in the same directory, flushed to disk
and renamed into place, so readers never see a partial file, a writer killed
mid-append leaves the store valid, and concurrent writers (each writing files of
unique names) lose nothing. A policy file is durable before any trial file that
references it. Policy ids are content hashes of the canonical spec, so writing the
same policy twice is harmless.

Analysts can read a store without isreplay::

    import polars as pl
    pl.scan_parquet("STORE/trials/*.parquet").group_by("policy_id").agg(pl.col("return_reward").mean())
"""

from __future__ import annotations

import hashlib
import json
import math
import os
import re
import tempfile
import uuid
from dataclasses import dataclass, field
from datetime import datetime, timezone
from pathlib import Path
from typing import Any, Iterator, Sequence

import numpy as np
import pyarrow as pa
import pyarrow.compute as pc
import pyarrow.parquet as pq

from isreplay.data import Trial, TrialBatch, segment_sum
from isreplay.errors import IsReplayError, PolicyError, StoreError
from isreplay.estimators import ReplayData
from isreplay.policies import Policy, policy_from_spec

SCHEMA_VERSION = 1
FORMAT_NAME = "isreplay-store"
SOURCE_NAME = re.compile(r"^[A-Za-z_][A-Za-z0-9_]*$")
TRIAL_FIXED_COLUMNS = ("trial_id", "policy_id", "seed", "n_steps", "created_at", "observations", "actions", "behavior_logp")


# --------------------------------------------------------------------------- spaces
@dataclass(frozen=True)
class SpaceInfo:
    """A JSON description of an observation or action space."""

    type: str  # "discrete" or "box"
    n: int | None = None
    shape: tuple[int, ...] | None = None
    low: tuple[float, ...] | None = None
    high: tuple[float, ...] | None = None

    @property
    def discrete(self) -> bool:
        return self.type == "discrete"

    @property
    def dim(self) -> int:
        return int(np.prod(self.shape)) if self.shape else 1

    def to_json(self) -> dict:
        if self.discrete:
            return {"type": "discrete", "n": self.n}
        return {"type": "box", "shape": list(self.shape), "low": list(self.low), "high": list(self.high)}

    @classmethod
    def from_json(cls, d: Any, where: str) -> "SpaceInfo":
        if not isinstance(d, dict) or d.get("type") not in ("discrete", "box"):
            raise StoreError(f"{where}: space must be an object with type 'discrete' or 'box'")
        if d["type"] == "discrete":
            n = d.get("n")
            if not isinstance(n, int) or n < 1:
                raise StoreError(f"{where}: a discrete space needs a positive integer 'n'")
            return cls("discrete", n=n)
        shape = d.get("shape")
        if not (isinstance(shape, list) and len(shape) == 1 and isinstance(shape[0], int) and shape[0] >= 1):
            raise StoreError(f"{where}: a box space needs a one-dimensional 'shape' such as [2]")
        low = tuple(_json_float(v) for v in d.get("low", [-math.inf] * shape[0]))
        high = tuple(_json_float(v) for v in d.get("high", [math.inf] * shape[0]))
        if len(low) != shape[0] or len(high) != shape[0]:
            raise StoreError(f"{where}: box 'low' and 'high' must have {shape[0]} entries")
        return cls("box", shape=tuple(shape), low=low, high=high)

    @classmethod
    def from_gym(cls, space: Any) -> "SpaceInfo":
        import gymnasium.spaces as gs

        if isinstance(space, gs.Discrete):
            if int(space.start) != 0:
                raise StoreError("discrete spaces must start at 0")
            return cls("discrete", n=int(space.n))
        if isinstance(space, gs.Box) and len(space.shape) == 1:
            return cls("box", shape=tuple(space.shape), low=tuple(map(float, space.low)), high=tuple(map(float, space.high)))
        raise StoreError(f"unsupported space {space}: isreplay stores Discrete spaces and 1-D Box observations")


def _json_float(v: Any) -> float:
    if v is None:
        return math.nan
    if isinstance(v, str):
        return float(v)  # "inf" / "-inf"
    return float(v)


def _space_json_value(x: float) -> Any:
    return x if math.isfinite(x) else ("inf" if x > 0 else "-inf")


@dataclass(frozen=True)
class StoreInfo:
    """The contents of ``store.json``."""

    sources: tuple[str, ...]
    observation_space: SpaceInfo
    action_space: SpaceInfo
    world_id: str | None = None
    world_kwargs: dict = field(default_factory=dict)
    external_memory: int | None = None
    default_features: str | None = None
    schema_version: int = SCHEMA_VERSION

    def __post_init__(self) -> None:
        if not self.sources:
            raise StoreError("a store needs at least one reward source")
        for s in self.sources:
            if not SOURCE_NAME.match(s):
                raise StoreError(f"reward source name {s!r} must be an identifier ([A-Za-z_][A-Za-z0-9_]*)")
        if len(set(self.sources)) != len(self.sources):
            raise StoreError(f"reward source names repeat: {list(self.sources)}")
        if not self.action_space.discrete:
            raise StoreError("actions must come from a discrete space")

    def to_json(self) -> dict:
        obs = self.observation_space.to_json()
        if obs["type"] == "box":
            obs["low"] = [_space_json_value(v) for v in obs["low"]]
            obs["high"] = [_space_json_value(v) for v in obs["high"]]
        return {
            "format": FORMAT_NAME,
            "schema_version": self.schema_version,
            "world": None if self.world_id is None else {
                "id": self.world_id, "kwargs": self.world_kwargs, "external_memory": self.external_memory,
            },
            "sources": list(self.sources),
            "observation_space": obs,
            "action_space": self.action_space.to_json(),
            "default_features": self.default_features,
        }

    @classmethod
    def from_json(cls, d: Any, where: str) -> "StoreInfo":
        if not isinstance(d, dict):
            raise StoreError(f"{where}: must hold a JSON object")
        version = d.get("schema_version")
        if not isinstance(version, int):
            raise StoreError(f"{where}: 'schema_version' is missing or not an integer")
        if version > SCHEMA_VERSION:
            raise StoreError(
                f"{where}: schema version {version} is newer than this isreplay supports ({SCHEMA_VERSION}); upgrade isreplay"
            )
        for key in ("sources", "observation_space", "action_space"):
            if key not in d:
                raise StoreError(f"{where}: '{key}' is missing")
        sources = d["sources"]
        if not isinstance(sources, list) or not all(isinstance(s, str) for s in sources):
            raise StoreError(f"{where}: 'sources' must be a list of names")
        world = d.get("world") or {}
        if not isinstance(world, dict):
            raise StoreError(f"{where}: 'world' must be an object or null")
        try:
            return cls(
                sources=tuple(sources),
                observation_space=SpaceInfo.from_json(d["observation_space"], f"{where}: observation_space"),
                action_space=SpaceInfo.from_json(d["action_space"], f"{where}: action_space"),
                world_id=world.get("id"),
                world_kwargs=world.get("kwargs") or {},
                external_memory=world.get("external_memory"),
                default_features=d.get("default_features"),
                schema_version=version,
            )
        except StoreError as e:
            msg = str(e)
            raise StoreError(msg if msg.startswith(where) else f"{where}: {msg}") from None

    def compatible_with(self, other: "StoreInfo") -> str | None:
        """A reason why trials described by ``other`` cannot join this store, or None."""
        if self.sources != other.sources:
            return f"reward sources {list(other.sources)} differ from the store's {list(self.sources)}"
        if self.observation_space.to_json() != other.observation_space.to_json():
            return "observation space differs from the store's"
        if self.action_space != other.action_space:
            return f"action space ({other.action_space.n} actions) differs from the store's ({self.action_space.n})"
        if self.world_id and other.world_id and (
            self.world_id, self.world_kwargs, self.external_memory
        ) != (other.world_id, other.world_kwargs, other.external_memory):
            return (
                f"world {other.world_id} {other.world_kwargs} (external memory {other.external_memory}) differs from "
                f"the store's {self.world_id} {self.world_kwargs} (external memory {self.external_memory})"
            )
        return None


# --------------------------------------------------------------------------- arrow schemas
def trial_schema(info: StoreInfo) -> pa.Schema:
    if info.observation_space.discrete:
        obs_type = pa.list_(pa.int64())
    else:
        obs_type = pa.list_(pa.list_(pa.float64(), info.observation_space.dim))
    fields = [
        pa.field("trial_id", pa.string(), nullable=False),
        pa.field("policy_id", pa.string(), nullable=False),
        pa.field("seed", pa.int64()),
        pa.field("n_steps", pa.int32(), nullable=False),
        pa.field("created_at", pa.timestamp("us", tz="UTC"), nullable=False),
        pa.field("observations", obs_type, nullable=False),
        pa.field("actions", pa.list_(pa.int64()), nullable=False),
    ]
    fields += [pa.field(f"rewards_{s}", pa.list_(pa.float64()), nullable=False) for s in info.sources]
    fields += [pa.field(f"return_{s}", pa.float64(), nullable=False) for s in info.sources]
    fields.append(pa.field("behavior_logp", pa.list_(pa.float64())))
    return pa.schema(fields, metadata={"isreplay_schema_version": str(SCHEMA_VERSION)})


POLICY_SCHEMA = pa.schema(
    [
        pa.field("policy_id", pa.string(), nullable=False),
        pa.field("spec", pa.string()),
        pa.field("created_at", pa.timestamp("us", tz="UTC"), nullable=False),
    ],
    metadata={"isreplay_schema_version": str(SCHEMA_VERSION)},
)


def canonical_spec(spec: dict) -> str:
    return json.dumps(spec, sort_keys=True, separators=(",", ":"))


def policy_id_for(spec: dict | None, name: str | None = None) -> str:
    """Content hash of a spec (``p-`` + 16 hex digits); spec-less policies need a name."""
    if spec is None:
        if not name:
            raise StoreError("a policy without a spec needs an explicit policy id")
        return name
    return "p-" + hashlib.sha256(canonical_spec(spec).encode()).hexdigest()[:16]


# --------------------------------------------------------------------------- atomic writes
def _fsync_dir(path: Path) -> None:
    try:
        fd = os.open(path, os.O_RDONLY)
    except OSError:
        return
    try:
        os.fsync(fd)
    except OSError:
        pass
    finally:
        os.close(fd)


def _atomic_write(final: Path, write) -> None:
    """Write via ``write(tmp_path)`` to a temporary file, fsync, then rename to ``final``."""
    fd, tmp = tempfile.mkstemp(prefix=".", suffix=".tmp", dir=final.parent)
    os.close(fd)
    try:
        write(tmp)
        with open(tmp, "rb+") as f:
            os.fsync(f.fileno())
        os.replace(tmp, final)
    except BaseException:
        try:
            os.unlink(tmp)
        except OSError:
            pass
        raise
    _fsync_dir(final.parent)


def _now() -> datetime:
    return datetime.now(timezone.utc)


# --------------------------------------------------------------------------- the store
class Store:
    """A trial store directory. Open with :meth:`open`, create with :meth:`create`."""

    def __init__(self, path: Path, info: StoreInfo):
        self.path = Path(path)
        self.info = info

    # ---------------------------------------------------------------- paths
    @property
    def policies_dir(self) -> Path:
        return self.path / "policies"

    @property
    def trials_dir(self) -> Path:
        return self.path / "trials"

    @property
    def cache_dir(self) -> Path:
        return self.path / ".cache"

    def trial_files(self) -> list[Path]:
        return sorted(p for p in self.trials_dir.glob("*.parquet") if not p.name.startswith("."))

    def policy_files(self) -> list[Path]:
        return sorted(p for p in self.policies_dir.glob("*.parquet") if not p.name.startswith("."))

    # ---------------------------------------------------------------- open / create
    @classmethod
    def open(cls, path: str | Path) -> "Store":
        path = Path(path)
        meta = path / "store.json"
        if not path.is_dir():
            raise StoreError(f"{path}: no such store directory")
        if not meta.is_file():
            raise StoreError(f"{meta}: missing (not an isreplay store?)")
        try:
            d = json.loads(meta.read_text())
        except json.JSONDecodeError as e:
            raise StoreError(f"{meta}: not valid JSON ({e.msg} at line {e.lineno})") from None
        except OSError as e:
            raise StoreError(f"{meta}: cannot read ({e.strerror})") from None
        if isinstance(d, dict) and d.get("format", FORMAT_NAME) != FORMAT_NAME:
            raise StoreError(f"{meta}: format {d.get('format')!r} is not {FORMAT_NAME!r}")
        return cls(path, StoreInfo.from_json(d, str(meta)))

    @classmethod
    def create(cls, path: str | Path, info: StoreInfo) -> "Store":
        """Create a store, or open an existing one if it is compatible with ``info``."""
        path = Path(path)
        if path.exists() and not path.is_dir():
            raise StoreError(f"{path}: exists and is not a directory")
        meta = path / "store.json"
        if not meta.exists():
            if path.is_dir() and any(p.name != ".cache" for p in path.iterdir()):
                raise StoreError(f"{path}: directory is not empty and holds no store.json")
            path.mkdir(parents=True, exist_ok=True)
            text = json.dumps(info.to_json(), indent=2) + "\n"
            fd, tmp = tempfile.mkstemp(prefix=".", suffix=".tmp", dir=path)
            with os.fdopen(fd, "w") as f:
                f.write(text)
                f.flush()
                os.fsync(f.fileno())
            try:
                os.link(tmp, meta)  # atomic create-if-absent: a concurrent creator wins cleanly
            except FileExistsError:
                pass
            finally:
                os.unlink(tmp)
            _fsync_dir(path)
        store = cls.open(path)
        reason = store.info.compatible_with(info)
        if reason:
            raise StoreError(f"{path}: {reason}")
        (path / "policies").mkdir(exist_ok=True)
        (path / "trials").mkdir(exist_ok=True)
        return store

    # ---------------------------------------------------------------- writing
    def add_policy(self, policy: Policy | None, policy_id: str | None = None) -> str:
        """Make a policy row durable; returns its id. Idempotent for the same spec."""
        spec = None if policy is None else policy.to_spec()
        if policy is not None:
            self._check_policy(policy)
        pid = policy_id or policy_id_for(spec)
        final = self.policies_dir / f"{_safe_name(pid)}.parquet"
        if final.exists():
            existing = self._read_policy_file(final)
            if existing.get(pid, "missing") != (None if spec is None else canonical_spec(spec)):
                raise StoreError(f"{final}: policy id {pid!r} is already stored with a different spec")
            return pid
        table = pa.table(
            {"policy_id": [pid], "spec": [None if spec is None else canonical_spec(spec)], "created_at": [_now()]},
            schema=POLICY_SCHEMA,
        )
        self.policies_dir.mkdir(exist_ok=True)
        _atomic_write(final, lambda tmp: pq.write_table(table, tmp))
        return pid

    def _check_policy(self, policy: Policy) -> None:
        obs = self.info.observation_space
        try:
            policy.check_spaces(obs.n if obs.discrete else None, self.info.action_space.n)
        except PolicyError as e:
            raise PolicyError(f"policy does not fit the store: {e}") from None

    def append(
        self,
        trials: Sequence[Trial],
        policy: Policy | None,
        policy_id: str | None = None,
    ) -> list[str]:
        """Append trials gathered under ``policy`` as one atomic file; returns their ids.

        ``policy`` may be ``None`` for trials whose behaviour policy is known only through
        logged per-step log-probabilities (``Trial.behavior_logp``); then name it with
        ``policy_id``. Everything is validated before anything is written.
        """
        if not trials:
            return []
        for i, t in enumerate(trials):
            problem = self._trial_problem(t, need_logp=policy is None)
            if problem:
                raise StoreError(f"trial {i} of the append: {problem}")
        pid = self.add_policy(policy, policy_id)
        table, ids = self._trials_table(trials, pid)
        name = f"{_now().strftime('%Y%m%dT%H%M%S%fZ')}-{uuid.uuid4().hex[:12]}.parquet"
        self.trials_dir.mkdir(exist_ok=True)
        _atomic_write(self.trials_dir / name, lambda tmp: pq.write_table(table, tmp))
        return ids

    def _trial_problem(self, t: Trial, need_logp: bool) -> str | None:
        obs_space, n_act = self.info.observation_space, self.info.action_space.n
        T = len(t.actions)
        acts = np.asarray(t.actions)
        obs = np.asarray(t.observations)
        rew = np.asarray(t.rewards, dtype=float)
        if obs.shape[0] != T:
            return f"{obs.shape[0]} observations for {T} actions"
        if rew.shape != (T, len(self.info.sources)):
            return f"rewards have shape {list(rew.shape)}, expected [{T}, {len(self.info.sources)}]"
        if T and (acts.min() < 0 or acts.max() >= n_act):
            return f"action out of range [0, {n_act})"
        if obs_space.discrete:
            if obs.ndim != 1 or (T and (obs.min() < 0 or obs.max() >= obs_space.n)):
                return f"observation out of range [0, {obs_space.n})"
        elif obs.shape[1:] != (obs_space.dim,) or not np.all(np.isfinite(obs)):
            return f"observations must be finite vectors of length {obs_space.dim}"
        if np.isnan(rew).any():
            return "a reward is NaN"
        if t.behavior_logp is not None:
            lp = np.asarray(t.behavior_logp, dtype=float)
            if lp.shape != (T,) or np.isnan(lp).any() or (lp > 1e-12).any():
                return "behavior_logp must hold one log-probability (≤ 0) per step"
        elif need_logp:
            return "a trial without a behaviour policy spec needs behavior_logp"
        return None

    def _trials_table(self, trials: Sequence[Trial], pid: str) -> tuple[pa.Table, list[str]]:
        ids = [uuid.uuid4().hex for _ in trials]
        now = _now()
        cols: dict[str, Any] = {
            "trial_id": ids,
            "policy_id": [pid] * len(trials),
            "seed": [t.seed for t in trials],
            "n_steps": [t.n_steps for t in trials],
            "created_at": [now] * len(trials),
            "observations": [np.asarray(t.observations).tolist() for t in trials],
            "actions": [np.asarray(t.actions, dtype=np.int64).tolist() for t in trials],
        }
        for k, s in enumerate(self.info.sources):
            cols[f"rewards_{s}"] = [np.asarray(t.rewards, dtype=float)[:, k].tolist() for t in trials]
        for k, s in enumerate(self.info.sources):
            cols[f"return_{s}"] = [float(np.asarray(t.rewards, dtype=float)[:, k].sum()) for t in trials]
        cols["behavior_logp"] = [
            None if t.behavior_logp is None else np.asarray(t.behavior_logp, dtype=float).tolist() for t in trials
        ]
        return pa.table(cols, schema=trial_schema(self.info)), ids

    # ---------------------------------------------------------------- reading
    def _read_policy_file(self, path: Path) -> dict[str, str | None]:
        try:
            table = pq.read_table(path)
        except Exception as e:  # pyarrow raises several types for corrupt files
            raise StoreError(f"{path}: unreadable Parquet file ({_first_line(e)})") from None
        for name in ("policy_id", "spec"):
            if name not in table.column_names:
                raise StoreError(f"{path}: column '{name}' is missing")
        if not pa.types.is_string(table.schema.field("policy_id").type) and not pa.types.is_large_string(table.schema.field("policy_id").type):
            raise StoreError(f"{path}: column 'policy_id' must be a string")
        out = {}
        for pid, spec in zip(table.column("policy_id").to_pylist(), table.column("spec").to_pylist()):
            if pid is None:
                raise StoreError(f"{path}: a policy_id is null")
            out[pid] = spec
        return out

    def load_policies(self) -> dict[str, Policy | None]:
        """Every stored policy by id (``None`` for policies known only by propensities)."""
        specs: dict[str, tuple[str | None, Path]] = {}
        for path in self.policy_files():
            for pid, spec in self._read_policy_file(path).items():
                if pid in specs and specs[pid][0] != spec:
                    raise StoreError(f"{path}: policy id {pid!r} also appears in {specs[pid][1].name} with another spec")
                specs[pid] = (spec, path)
        out: dict[str, Policy | None] = {}
        for pid, (spec, path) in specs.items():
            if spec is None:
                out[pid] = None
                continue
            try:
                policy = policy_from_spec(json.loads(spec), default_features=self.info.default_features)
                self._check_policy(policy)
            except json.JSONDecodeError as e:
                raise StoreError(f"{path}: spec of policy {pid!r} is not valid JSON ({e.msg})") from None
            except PolicyError as e:
                raise StoreError(f"{path}: policy {pid!r}: {e}") from None
            out[pid] = policy
        return out

    def iter_trial_tables(self) -> Iterator[tuple[Path, pa.Table]]:
        for path in self.trial_files():
            yield path, self._read_trial_file(path)

    def _read_trial_file(self, path: Path) -> pa.Table:
        try:
            table = pq.read_table(path)
        except Exception as e:
            raise StoreError(f"{path}: unreadable Parquet file ({_first_line(e)})") from None
        return self._check_trial_table(path, table)

    def _check_trial_table(self, path: Path, table: pa.Table) -> pa.Table:
        expected = trial_schema(self.info)
        for f in expected:
            if f.name not in table.column_names:
                if f.name in ("seed", "behavior_logp"):  # optional columns
                    table = table.append_column(f, pa.nulls(table.num_rows, f.type))
                    continue
                raise StoreError(f"{path}: column '{f.name}' is missing")
            actual = table.schema.field(f.name).type
            if actual != f.type:
                try:
                    col = table.column(f.name).cast(f.type)
                except (pa.ArrowInvalid, pa.ArrowNotImplementedError):
                    raise StoreError(f"{path}: column '{f.name}' has type {actual}, expected {f.type}") from None
                if not _cast_is_lossless(actual, f.type):
                    raise StoreError(f"{path}: column '{f.name}' has type {actual}, expected {f.type}")
                table = table.set_column(table.column_names.index(f.name), f.name, col)
        table = table.select([f.name for f in expected])
        for name in ("trial_id", "policy_id", "n_steps", "observations", "actions"):
            if table.column(name).null_count:
                raise StoreError(f"{path}: column '{name}' has a null value")
        n_steps = table.column("n_steps").to_numpy(zero_copy_only=False).astype(np.int64)
        obs_space, n_act = self.info.observation_space, self.info.action_space.n
        list_cols = ["observations", "actions"] + [f"rewards_{s}" for s in self.info.sources]
        for name in list_cols:
            col = table.column(name)
            if col.null_count:
                raise StoreError(f"{path}: column '{name}' has a null value")
            lengths = pc.list_value_length(col).to_numpy(zero_copy_only=False)
            bad = np.flatnonzero(lengths != n_steps)
            if len(bad):
                tid = table.column("trial_id")[int(bad[0])].as_py()
                raise StoreError(f"{path}: trial {tid}: '{name}' has {lengths[bad[0]]} entries but n_steps is {n_steps[bad[0]]}")
        acts = pc.list_flatten(table.column("actions")).to_numpy(zero_copy_only=False)
        if len(acts) and (acts.min() < 0 or acts.max() >= n_act):
            raise StoreError(f"{path}: an action is out of range [0, {n_act})")
        obs_flat = pc.list_flatten(table.column("observations"))
        if obs_space.discrete:
            obs = obs_flat.to_numpy(zero_copy_only=False)
            if len(obs) and (obs.min() < 0 or obs.max() >= obs_space.n):
                raise StoreError(f"{path}: an observation is out of range [0, {obs_space.n})")
        else:
            obs = pc.list_flatten(obs_flat).to_numpy(zero_copy_only=False)
            if obs_flat.null_count or not np.all(np.isfinite(obs)):
                raise StoreError(f"{path}: an observation vector has a null or non-finite entry")
        offsets = np.concatenate([[0], np.cumsum(n_steps)])
        for s in self.info.sources:
            r = pc.list_flatten(table.column(f"rewards_{s}")).to_numpy(zero_copy_only=False).astype(float)
            if np.isnan(r).any():
                raise StoreError(f"{path}: a reward of source '{s}' is NaN")
            ret = table.column(f"return_{s}").to_numpy(zero_copy_only=False).astype(float)
            if np.isnan(ret).any():
                raise StoreError(f"{path}: a return of source '{s}' is NaN or null")
            sums = segment_sum(r, offsets)
            bad = np.flatnonzero(np.abs(sums - ret) > 1e-6 * np.maximum(1.0, np.abs(ret)))
            if len(bad):
                tid = table.column("trial_id")[int(bad[0])].as_py()
                raise StoreError(f"{path}: trial {tid}: return_{s} = {ret[bad[0]]:g} is not the sum of its rewards ({sums[bad[0]]:g})")
        lp = table.column("behavior_logp")
        present = ~lp.is_null().to_numpy(zero_copy_only=False)
        if present.any():
            lengths = pc.list_value_length(lp).to_numpy(zero_copy_only=False)
            bad = np.flatnonzero(present & (lengths != n_steps))
            if len(bad):
                raise StoreError(f"{path}: behavior_logp of a trial has {lengths[bad[0]]} entries but n_steps is {n_steps[bad[0]]}")
            vals = pc.list_flatten(lp).to_numpy(zero_copy_only=False).astype(float)
            if np.isnan(vals).any() or (vals > 1e-12).any():
                raise StoreError(f"{path}: behavior_logp holds a NaN or a positive log-probability")
        return table

    def load(self, policies: dict[str, Policy | None] | None = None) -> ReplayData:
        """Read and validate every trial; returns :class:`ReplayData` for estimation."""
        policies = self.load_policies() if policies is None else policies
        tables = []
        seen: dict[str, Path] = {}
        for path, table in self.iter_trial_tables():
            for pid in pc.unique(table.column("policy_id")).to_pylist():
                if pid not in policies:
                    raise StoreError(f"{path}: policy_id {pid!r} is not in {self.policies_dir}")
            ids = table.column("trial_id").to_pylist()
            for tid in ids:
                if tid in seen:
                    raise StoreError(f"{path}: trial_id {tid} also appears in {seen[tid].name}")
                seen[tid] = path
            tables.append(table)
        schema = trial_schema(self.info)
        table = pa.concat_tables(tables) if tables else schema.empty_table()
        return self._replay_data(table, policies)

    def _replay_data(self, table: pa.Table, policies: dict[str, Policy | None]) -> ReplayData:
        info = self.info
        n_steps = table.column("n_steps").to_numpy(zero_copy_only=False).astype(np.int64)
        offsets = np.concatenate([[0], np.cumsum(n_steps)]).astype(np.int64)
        obs_flat = pc.list_flatten(table.column("observations"))
        if info.observation_space.discrete:
            obs = obs_flat.to_numpy(zero_copy_only=False).astype(np.int64)
        else:
            obs = pc.list_flatten(obs_flat).to_numpy(zero_copy_only=False).astype(float).reshape(-1, info.observation_space.dim)
        acts = pc.list_flatten(table.column("actions")).to_numpy(zero_copy_only=False).astype(np.int64)
        rewards = np.stack(
            [pc.list_flatten(table.column(f"rewards_{s}")).to_numpy(zero_copy_only=False).astype(float) for s in info.sources],
            axis=1,
        ) if len(acts) else np.zeros((0, len(info.sources)))
        returns = np.stack([table.column(f"return_{s}").to_numpy(zero_copy_only=False).astype(float) for s in info.sources], axis=1)
        batch = TrialBatch(
            obs, acts, rewards.reshape(-1, len(info.sources)), offsets, info.action_space.n,
            info.observation_space.n if info.observation_space.discrete else None, info.sources, returns,
        )
        ids = sorted(policies)
        lookup = {pid: j for j, pid in enumerate(ids)}
        policy_index = np.array([lookup[p] for p in table.column("policy_id").to_pylist()], dtype=np.int64)
        lp = table.column("behavior_logp")
        logged = None
        if lp.null_count < table.num_rows:
            logged = np.full(table.num_rows, np.nan)
            present = ~lp.is_null().to_numpy(zero_copy_only=False)
            vals = pc.list_flatten(lp).to_numpy(zero_copy_only=False).astype(float)
            lp_offsets = np.concatenate([[0], np.cumsum(np.where(present, n_steps, 0))])
            logged[present] = segment_sum(vals, lp_offsets)[present]
        data = ReplayData(
            batch, [policies[p] for p in ids], policy_index, logged, ids, table.column("trial_id").to_pylist()
        )
        cached = self._cached_log_density(data)
        if cached is not None:
            data._log_density = cached
        return data

    # ---------------------------------------------------------------- denominators cache
    def _fingerprint(self) -> str:
        h = hashlib.sha256()
        for p in self.policy_files() + self.trial_files():
            st = p.stat()
            h.update(f"{p.parent.name}/{p.name}:{st.st_size}\n".encode())
        return h.hexdigest()

    def _cached_log_density(self, data: ReplayData) -> np.ndarray | None:
        path = self.cache_dir / "log_density.npz"
        try:
            with np.load(path, allow_pickle=False) as z:
                if str(z["fingerprint"]) != self._fingerprint() or len(z["log_density"]) != data.n_trials:
                    return None
                return np.asarray(z["log_density"])
        except (OSError, KeyError, ValueError):
            return None

    def save_cache(self, data: ReplayData) -> None:
        """Persist the mixture denominators of ``data`` (cheap to recompute; best effort)."""
        try:
            self.cache_dir.mkdir(exist_ok=True)
            ld = data.log_density
            fp = self._fingerprint()
            _atomic_write(self.cache_dir / "log_density.npz", lambda tmp: _save_npz(tmp, fingerprint=np.array(fp), log_density=ld))
        except OSError:
            pass

    # ---------------------------------------------------------------- validation
    def validate(self) -> list[str]:
        """Check every file; returns the problems found (empty when the store is valid)."""
        problems: list[str] = []
        policies: dict[str, Policy | None] = {}
        try:
            policies = self.load_policies()
        except IsReplayError as e:
            problems.append(str(e))
        seen: dict[str, Path] = {}
        for path in self.trial_files():
            try:
                table = self._read_trial_file(path)
            except IsReplayError as e:
                problems.append(str(e))
                continue
            for pid in pc.unique(table.column("policy_id")).to_pylist():
                if pid not in policies:
                    problems.append(f"{path}: policy_id {pid!r} is not in {self.policies_dir}")
            for tid in table.column("trial_id").to_pylist():
                if tid in seen:
                    problems.append(f"{path}: trial_id {tid} also appears in {seen[tid].name}")
                seen[tid] = path
        if not problems:
            try:
                data = self.load(policies)
                data._log_density = None
                _ = data.log_density  # trials impossible under their own behaviour policy
            except IsReplayError as e:
                problems.append(f"{self.path}: {e}")
        return problems


def _save_npz(tmp: str, **arrays: Any) -> None:
    with open(tmp, "wb") as f:
        np.savez(f, **arrays)


def _cast_is_lossless(src: pa.DataType, dst: pa.DataType) -> bool:
    """Integer widths and large/small list variants may differ; floats must not become ints."""
    def base(t: pa.DataType) -> pa.DataType:
        while pa.types.is_list(t) or pa.types.is_large_list(t) or pa.types.is_fixed_size_list(t):
            t = t.value_type
        return t

    s, d = base(src), base(dst)
    if pa.types.is_integer(d):
        return pa.types.is_integer(s)
    if pa.types.is_floating(d):
        return pa.types.is_floating(s) or pa.types.is_integer(s)
    if pa.types.is_string(d):
        return pa.types.is_string(s) or pa.types.is_large_string(s)
    if pa.types.is_timestamp(d):
        return pa.types.is_timestamp(s)
    return False


def _safe_name(pid: str) -> str:
    if not re.match(r"^[A-Za-z0-9_.-]+$", pid) or pid.startswith("."):
        raise StoreError(f"policy id {pid!r} must use only letters, digits, '_', '-' and '.'")
    return pid


def _first_line(e: BaseException) -> str:
    return (str(e).strip().splitlines() or [type(e).__name__])[0]
