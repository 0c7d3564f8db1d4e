"""The Parquet trial store (schema: ``schemas/``).

A store is a directory::

    STORE/
      store.json                 schema version, world, reward sources, spaces
      policies/<policy_id>.parquet   policy_id, spec (JSON text or null), created_at
      trials/<time>-<uuid>.parquet   one row per trial (see schemas/v1/trials.columns.json)
      .cache/                    derived data (mixture denominators); safe to delete

Every file is written to a temporary name in the same directory, flushed to disk
and renamed into place, so readers never see a partial file, a writer killed
mid-append leaves the store valid, and concurrent writers (each writing files of
unique names) lose nothing. A policy file is durable before any trial file that
references it. Policy ids are content hashes of the canonical spec, so writing the
same policy twice is harmless. Creating a store is atomic as well (built in a hidden
sibling directory, then renamed), file modes follow the umask, and a store holds no
symbolic links (refused by the reader and by :meth:`Store.validate`, naming the path).
The ``.cache`` is keyed on the bytes of every file (:mod:`isreplay.cache`).

Analysts can read a store without isreplay::

    import polars as pl
    pl.scan_parquet("STORE/trials/*.parquet").group_by("policy_id").agg(pl.col("return_reward").mean())
"""

from __future__ import annotations

import errno
import functools
import hashlib
import json
import math
import os
import re
import shutil
import uuid
from dataclasses import dataclass, field
from functools import cached_property
from datetime import datetime, timezone
from pathlib import Path
from typing import Any, Collection, Iterator, Sequence

import numpy as np
import pyarrow as pa
import pyarrow.compute as pc
import pyarrow.parquet as pq

from isreplay.cache import DensityCache, content_key
from isreplay.data import Trial, TrialBatch, TrialIds, compact_rewards, segment_sum, smallest_int_dtype
from isreplay.errors import IsReplayError, PolicyError, StoreError
from isreplay.estimators import ReplayData
from isreplay.policies import Policy, policy_from_spec

SCHEMA_VERSION = 1
FORMAT_NAME = "isreplay-store"
SOURCE_NAME = re.compile(r"^[A-Za-z_][A-Za-z0-9_]*$")
POLICY_ID = re.compile(r"^[A-Za-z0-9_-][A-Za-z0-9_.-]*$")  # also a file name: no leading "."
FILE_VERSION_KEY = b"isreplay_schema_version"  # Parquet key-value metadata; the value is the string "1"
LOGP_TOLERANCE = 1e-9  # logged Σ behavior_logp vs the spec's log-likelihood (validate)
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
    #: an integer grid stored as one row-major index: (shape, low) per dimension
    grid: tuple[tuple[int, ...], tuple[int, ...]] | None = None

    @property
    def discrete(self) -> bool:
        return self.type == "discrete"

    @property
    def dim(self) -> int:
        return int(np.prod(self.shape)) if self.shape else 1

    def to_json(self) -> dict:
        if self.discrete:
            d = {"type": "discrete", "n": self.n}
            if self.grid is not None:
                d["grid"] = {"shape": list(self.grid[0]), "low": list(self.grid[1])}
            return d
        return {"type": "box", "shape": list(self.shape), "low": list(self.low), "high": list(self.high)}

    @classmethod
    def from_json(cls, d: Any, where: str) -> "SpaceInfo":
        if not isinstance(d, dict) or d.get("type") not in ("discrete", "box"):
            raise StoreError(f"{where}: space must be an object with type 'discrete' or 'box'")
        if d["type"] == "discrete":
            n = d.get("n")
            if not _is_int(n) or n < 1:
                raise StoreError(f"{where}: a discrete space needs a positive integer 'n'")
            grid = d.get("grid")
            if grid is None:
                return cls("discrete", n=n)
            shape, low = (grid.get("shape"), grid.get("low")) if isinstance(grid, dict) else (None, None)
            if not (isinstance(shape, list) and isinstance(low, list) and shape and len(shape) == len(low)
                    and all(_is_int(v) and v >= 1 for v in shape) and all(_is_int(v) for v in low)):
                raise StoreError(f"{where}: 'grid' needs 'shape' (positive integers) and 'low' (integers) of one length")
            if math.prod(shape) != n:
                raise StoreError(f"{where}: grid shape {shape} holds {math.prod(shape)} cells, but n is {n}")
            return cls("discrete", n=n, grid=(tuple(shape), tuple(low)))
        shape = d.get("shape")
        if not (isinstance(shape, list) and len(shape) == 1 and _is_int(shape[0]) and shape[0] >= 1):
            raise StoreError(f"{where}: a box space needs a one-dimensional 'shape' such as [2]")
        bounds = {}
        for key, default in (("low", -math.inf), ("high", math.inf)):
            values = d.get(key, [default] * shape[0])
            if not isinstance(values, list) or len(values) != shape[0]:
                raise StoreError(f"{where}: box '{key}' must be a list of {shape[0]} entries")
            bounds[key] = tuple(_json_float(v, f"{where}: {key}[{i}]") for i, v in enumerate(values))
        if any(lo > hi for lo, hi in zip(bounds["low"], bounds["high"])):
            raise StoreError(f"{where}: box 'low' exceeds 'high'")
        return cls("box", shape=tuple(shape), low=bounds["low"], high=bounds["high"])

    @classmethod
    def from_gym(cls, space: Any, grid: dict | None = None) -> "SpaceInfo":
        """The description of a Gymnasium space; ``grid`` (``{"shape", "low"}``, from
        :func:`isreplay.worlds.grid_info`) marks a discrete space that indexes an integer grid."""
        import gymnasium.spaces as gs

        if isinstance(space, gs.Discrete):
            if int(space.start) != 0:
                raise StoreError("discrete spaces must start at 0")
            g = None if grid is None else (tuple(int(v) for v in grid["shape"]), tuple(int(v) for v in grid["low"]))
            return cls("discrete", n=int(space.n), grid=g)
        if isinstance(space, gs.Box) and len(space.shape) == 1:
            return cls("box", shape=tuple(space.shape), low=tuple(map(float, space.low)), high=tuple(map(float, space.high)))
        raise StoreError(f"unsupported space {space}: isreplay stores Discrete spaces and 1-D Box observations")


def _is_int(v: Any) -> bool:
    return isinstance(v, int) and not isinstance(v, bool)


def _json_float(v: Any, where: str) -> float:
    """A box bound: a finite JSON number, or the string "inf" / "-inf" (JSON has no infinity)."""
    if isinstance(v, str) and v in ("inf", "-inf"):
        return float(v)
    if isinstance(v, (int, float)) and not isinstance(v, bool):
        try:
            x = float(v)
        except OverflowError:
            x = math.inf
        if math.isfinite(x):
            return x
    raise StoreError(f"{where}: {_short(v)} is not a finite number or the string 'inf' / '-inf'")


def _short(v: Any, limit: int = 60) -> str:
    """``repr(v)`` cut to ``limit`` characters, for one-line messages about hostile values."""
    try:
        r = repr(v)
    except (RecursionError, ValueError):
        r = f"<{type(v).__name__}>"
    return r if len(r) <= limit else r[: limit - 3] + "..."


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
        """Parse ``store.json``: the version first, then ``schemas/v1/store.schema.json``."""
        if not isinstance(d, dict):
            raise StoreError(f"{where}: must hold a JSON object")
        if d.get("format", FORMAT_NAME) != FORMAT_NAME:
            raise StoreError(f"{where}: format {_short(d.get('format'))} is not {FORMAT_NAME!r}")
        version = d.get("schema_version")
        if not _is_int(version):
            raise StoreError(f"{where}: 'schema_version' is missing or not an integer")
        if version > SCHEMA_VERSION:
            raise StoreError(
                f"{where}: schema version {version} is newer than this isreplay supports ({SCHEMA_VERSION}); upgrade isreplay"
            )
        _check_store_json_schema(d, where)
        world = d.get("world") or {}
        if not isinstance(world, dict):
            raise StoreError(f"{where}: 'world' must be an object or null")
        sources = d.get("sources")
        if not isinstance(sources, list) or not all(isinstance(s, str) for s in sources):
            raise StoreError(f"{where}: 'sources' must be a list of names")
        kwargs, memory, features = world.get("kwargs", {}), world.get("external_memory"), d.get("default_features")
        if not isinstance(world.get("id", ""), str) or not isinstance(kwargs, dict):
            raise StoreError(f"{where}: world 'id' must be a string and 'kwargs' an object")
        if memory is not None and not (_is_int(memory) and memory >= 1):
            raise StoreError(f"{where}: world 'external_memory' must be a positive integer or null")
        if features is not None and not isinstance(features, str):
            raise StoreError(f"{where}: 'default_features' must be a string or null")
        try:
            return cls(
                sources=tuple(sources),
                observation_space=SpaceInfo.from_json(d.get("observation_space"), f"{where}: observation_space"),
                action_space=SpaceInfo.from_json(d.get("action_space"), f"{where}: action_space"),
                world_id=world.get("id"),
                world_kwargs=kwargs,
                external_memory=memory,
                default_features=features,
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


SCHEMA_DIR = Path(__file__).resolve().parents[1] / "schemas" / f"v{SCHEMA_VERSION}"


@functools.lru_cache(maxsize=1)
def _store_json_validator() -> Any:
    """A JSON Schema validator for ``store.json`` (``schemas/v1/store.schema.json``).

    ``None`` where isreplay is installed without its ``schemas/`` directory; then
    :meth:`StoreInfo.from_json`'s own checks (which are at least as strict) still apply.
    """
    import jsonschema

    try:
        schema = json.loads((SCHEMA_DIR / "store.schema.json").read_text(encoding="utf-8"))
    except OSError:
        return None
    return jsonschema.Draft202012Validator(schema)


def _check_store_json_schema(d: dict, where: str) -> None:
    """Raise a one-line :class:`StoreError` naming the first key that breaks the schema."""
    from jsonschema.exceptions import best_match

    validator = _store_json_validator()
    if validator is None:
        return
    try:
        err = best_match(validator.iter_errors(d))
    except RecursionError:
        raise StoreError(f"{where}: JSON nested too deeply") from None
    if err is None:
        return
    key = "/".join(str(p) for p in err.absolute_path)
    msg = " ".join(err.message.split())
    if len(msg) > 160:
        msg = msg[:157] + "..."
    at = f"'{key}': " if key else ""
    raise StoreError(f"{where}: {at}{msg} (see schemas/v{SCHEMA_VERSION}/store.schema.json)")


def read_json_file(path: Path) -> Any:
    """Parse a small JSON file strictly: UTF-8, standard JSON (no NaN/Infinity), bounded depth.

    Every failure is a one-line :class:`StoreError` naming the file.
    """
    try:
        raw = path.read_bytes()
    except OSError as e:
        raise StoreError(f"{path}: cannot read ({e.strerror})") from None
    try:
        text = raw.decode("utf-8")
    except UnicodeDecodeError as e:
        raise StoreError(f"{path}: not UTF-8 (byte {raw[e.start]:#04x} at offset {e.start})") from None
    return parse_json_text(text, str(path))


def parse_json_text(text: str, where: str) -> Any:
    """``json.loads`` refusing NaN/Infinity and deep nesting with a one-line :class:`StoreError`."""
    def no_constant(name: str) -> Any:
        raise ValueError(f"{name} is not JSON")

    try:
        return json.loads(text, parse_constant=no_constant)
    except json.JSONDecodeError as e:
        raise StoreError(f"{where}: not valid JSON ({e.msg} at line {e.lineno})") from None
    except ValueError as e:
        raise StoreError(f"{where}: not valid JSON ({e})") from None
    except RecursionError:
        raise StoreError(f"{where}: JSON nested too deeply") from None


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


def _temp_name(final: Path) -> Path:
    """A fresh hidden name beside ``final`` (readers skip names that start with a dot)."""
    return final.parent / f".{final.name}.{uuid.uuid4().hex[:16]}.tmp"


def _atomic_write(final: Path, write) -> None:
    """Write via ``write(tmp_path)`` to a temporary file, fsync, then rename to ``final``.

    The temporary file is created exclusively with mode 0666 less the umask (so a
    store written under umask 022 is readable by other users, as the README's DuckDB
    and polars queries need), not with ``mkstemp``'s 0600.
    """
    tmp = _temp_name(final)
    os.close(os.open(tmp, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o666))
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


def _write_new_file(path: Path, text: str) -> None:
    """Create ``path`` exclusively (mode 0666 less the umask) holding ``text``, flushed to disk."""
    fd = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o666)
    with os.fdopen(fd, "w", encoding="utf-8") as f:
        f.write(text)
        f.flush()
        os.fsync(f.fileno())


def _create_by_rename(path: Path, text: str) -> None:
    """Build a store in a hidden sibling directory and rename it to ``path``.

    If ``path`` appeared meanwhile (a concurrent creator won, or someone made a
    directory), the rename fails, the sibling is discarded, and the caller goes on with
    whatever ``path`` now holds.
    """
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.parent / f".{path.name}.{uuid.uuid4().hex[:16]}.new-store"
    os.mkdir(tmp)  # mode 0777 less the umask
    try:
        _write_new_file(tmp / "store.json", text)
        (tmp / "policies").mkdir()
        (tmp / "trials").mkdir()
        _fsync_dir(tmp)
        try:
            os.rename(tmp, path)  # atomic; onto a missing path or an empty directory only
        except OSError as e:
            if e.errno not in (errno.EEXIST, errno.ENOTEMPTY, errno.EISDIR):
                raise
        else:
            _fsync_dir(path.parent)
    finally:
        shutil.rmtree(tmp, ignore_errors=True)


def _create_in_place(path: Path, text: str) -> None:
    """Give the existing directory ``path`` a ``store.json`` unless it has one (or holds other files).

    An advisory ``flock`` on the directory serialises concurrent creators where the file
    system supports it; without one the check still ignores creators' own temporaries,
    and the final ``os.link`` is an atomic create-if-absent.
    """
    meta = path / "store.json"
    fd = os.open(path, os.O_RDONLY | getattr(os, "O_DIRECTORY", 0))
    try:
        try:
            import fcntl

            fcntl.flock(fd, fcntl.LOCK_EX)
        except (ImportError, OSError):
            pass
        if os.path.lexists(meta):
            return
        if any(not _creation_leftover(p) for p in path.iterdir()):
            raise StoreError(f"{path}: directory is not empty and holds no store.json")
        tmp = _temp_name(meta)
        _write_new_file(tmp, text)
        try:
            os.link(tmp, meta)  # atomic create-if-absent
        except FileExistsError:
            pass
        finally:
            os.unlink(tmp)
        _fsync_dir(path)
    finally:
        os.close(fd)


def _creation_leftover(p: Path) -> bool:
    """Entries a directory may hold and still become a store: ``.cache``, creators' temporaries."""
    return p.name == ".cache" or (p.name.startswith(".store.json.") and p.name.endswith(".tmp"))


def _link_message(p: Path, root: Path) -> str:
    """The refusal of a symbolic link ``p`` inside the store ``root``."""
    try:
        target = os.readlink(p)
        inside = (p.parent / target).resolve().is_relative_to(root.resolve())
    except (OSError, RuntimeError):
        target, inside = "?", False
    where = "inside the store" if inside else "outside the store"
    return f"{p}: is a symbolic link (to {target}, {where}); a store may hold no symbolic links"


def _store_files(directory: Path, root: Path) -> list[Path]:
    """The ``*.parquet`` files of a store directory (names starting with '.' are temporaries).

    Refuses, naming the path, a directory that is a symbolic link and an entry that is a
    symbolic link or not a regular file (pyarrow would read a directory as a data set).
    """
    if directory.is_symlink():
        raise StoreError(_link_message(directory, root))
    try:
        entries = list(os.scandir(directory))
    except FileNotFoundError:
        return []
    except NotADirectoryError:
        raise StoreError(f"{directory}: is not a directory") from None
    out = []
    for e in entries:
        if e.name.startswith(".") or not e.name.endswith(".parquet"):
            continue
        if e.is_symlink():
            raise StoreError(_link_message(Path(e.path), root))
        if not e.is_file(follow_symlinks=False):
            raise StoreError(f"{e.path}: is not a regular file")
        out.append(Path(e.path))
    return sorted(out)


def _now() -> datetime:
    return datetime.now(timezone.utc)


# --------------------------------------------------------------------------- the store
class Store:
    """A trial store directory. Open with :meth:`open`, create with :meth:`create`."""

    def __init__(self, path: Path, info: StoreInfo):
        self.path = Path(path)
        self.info = info
        #: policy ids this object has written or checked against their file (files are
        #: written once, atomically, and never changed), with the canonical spec: a
        #: learning loop that runs one policy for a batch of trials checks its file once
        self._known_policies: dict[str, str | None] = {}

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
        """The trial files, sorted; a symbolic link or a non-file among them is a :class:`StoreError`."""
        return _store_files(self.trials_dir, self.path)

    def policy_files(self) -> list[Path]:
        """The policy files, sorted; a symbolic link or a non-file among them is a :class:`StoreError`."""
        return _store_files(self.policies_dir, self.path)

    # ---------------------------------------------------------------- open / create
    @classmethod
    def open(cls, path: str | Path) -> "Store":
        path = Path(path)
        meta = path / "store.json"
        if not path.is_dir():
            raise StoreError(f"{path}: no such store directory")
        for p in (meta, path / "policies", path / "trials"):
            if p.is_symlink():
                raise StoreError(_link_message(p, path))
        if not meta.is_file():
            raise StoreError(f"{meta}: missing (not an isreplay store?)")
        d = read_json_file(meta)  # one-line StoreError for unreadable, non-UTF-8, deep or non-standard JSON
        if isinstance(d, dict) and d.get("format", FORMAT_NAME) != FORMAT_NAME:
            raise StoreError(f"{meta}: format {d.get('format')!r} is not {FORMAT_NAME!r}")
        return cls(path, StoreInfo.from_json(d, str(meta)))

    @classmethod
    def create(cls, path: str | Path, info: StoreInfo) -> "Store":
        """Create a store, or open an existing one if it is compatible with ``info``.

        Creation is atomic, so concurrent creators all succeed: a missing store is
        built (``store.json``, ``policies/``, ``trials/``) in a hidden sibling directory
        that is then renamed into place; one creator's rename wins, the others discard
        theirs and open the winner's store. An existing empty directory (or one with
        only ``.cache``) gets its ``store.json`` in place, under an advisory lock on the
        directory, by an atomic create-if-absent.
        """
        path = Path(path)
        if os.path.lexists(path) and not path.is_dir():  # a file, or a dangling symbolic link
            raise StoreError(f"{path}: exists and is not a directory")
        meta = path / "store.json"
        if not os.path.lexists(meta):
            text = json.dumps(info.to_json(), indent=2) + "\n"
            if not path.is_dir():
                _create_by_rename(path, text)
            if not os.path.lexists(meta):
                _create_in_place(path, text)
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
        if spec is not None and policy_id is not None and policy_id != policy_id_for(spec):
            raise StoreError(
                f"policy id {policy_id!r} given for a policy with a spec: a spec'd policy's id is the hash "
                f"of its spec ({policy_id_for(spec)})"
            )
        pid = policy_id or policy_id_for(spec)
        final = self.policies_dir / f"{_safe_name(pid)}.parquet"
        want = None if spec is None else canonical_spec(spec)
        if pid in self._known_policies and self._known_policies[pid] == want and final.exists():
            return pid
        if final.exists():
            existing = self._read_policy_file(final)
            if existing.get(pid, "missing") != want:
                raise StoreError(f"{final}: policy id {pid!r} is already stored with a different spec")
            self._known_policies[pid] = want
            return pid
        table = pa.table(
            {"policy_id": [pid], "spec": [want], "created_at": [_now()]},
            schema=POLICY_SCHEMA,
        )
        self.policies_dir.mkdir(exist_ok=True)
        _atomic_write(final, lambda tmp: pq.write_table(table, tmp))
        self._known_policies[pid] = want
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

    def append_batch(self, batch: TrialBatch, policy: Policy, seeds: Sequence[int] | None = None) -> int:
        """Append the trials of ``batch``, gathered under ``policy`` (with a spec), as one
        atomic file, built from its flat arrays (the vectorised ``simulate``); ``seeds``:
        one per trial, or None. Checked as :meth:`append` checks (vectorised) before
        anything is written; returns the number of trials appended."""
        n = batch.n_trials
        if n == 0:
            return 0
        if seeds is not None and len(seeds) != n:
            raise StoreError(f"{len(seeds)} seeds for {n} trials")
        problem = self._batch_problem(batch)
        if problem:
            raise StoreError(f"trials of the append: {problem}")
        pid = self.add_policy(policy)
        table = self._batch_table(batch, pid, seeds)
        name = f"{_now().strftime('%Y%m%dT%H%M%S%fZ')}-{uuid.uuid4().hex[:12]}.parquet"
        self.trials_dir.mkdir(exist_ok=True)
        _atomic_write(self.trials_dir / name, lambda tmp: pq.write_table(table, tmp))
        return n

    def _batch_problem(self, batch: TrialBatch) -> str | None:
        """:meth:`_trial_problem` over a whole batch at once (no logged probabilities)."""
        obs_space, n_act, k = self.info.observation_space, self.info.action_space.n, len(self.info.sources)
        n_steps = batch.n_steps_total
        if batch.actions.shape != (n_steps,) or batch.rewards.shape != (n_steps, k):
            return f"actions {list(batch.actions.shape)} / rewards {list(batch.rewards.shape)} for {n_steps} steps and {k} sources"
        if n_steps and (batch.actions.min() < 0 or batch.actions.max() >= n_act):
            return f"action out of range [0, {n_act})"
        obs = batch.observations
        if obs_space.discrete:
            if obs.shape != (n_steps,) or (n_steps and (obs.min() < 0 or obs.max() >= obs_space.n)):
                return f"observation out of range [0, {obs_space.n})"
        elif obs.shape != (n_steps, obs_space.dim) or not np.all(np.isfinite(obs)):
            return f"observations must be finite vectors of length {obs_space.dim}"
        if not np.all(np.isfinite(batch.rewards)):
            return "a reward is NaN or infinite (rewards must be finite)"
        return None

    def _batch_table(self, batch: TrialBatch, pid: str, seeds: Sequence[int] | None) -> pa.Table:
        """The Arrow table of :func:`trial_schema` for ``batch``, list columns built on its arrays."""
        n = batch.n_trials
        offsets = pa.array(batch.offsets.astype(np.int32 if batch.n_steps_total < 2**31 else np.int64))
        lists = pa.ListArray.from_arrays if offsets.type == pa.int32() else pa.LargeListArray.from_arrays
        obs = batch.observations
        if self.info.observation_space.discrete:
            obs_values = pa.array(np.ascontiguousarray(obs, dtype=np.int64))
        else:
            flat = pa.array(np.ascontiguousarray(obs, dtype=np.float64).reshape(-1))
            obs_values = pa.FixedSizeListArray.from_arrays(flat, self.info.observation_space.dim)
        rewards = np.asarray(batch.rewards, dtype=np.float64)
        returns = segment_sum(rewards, batch.offsets)
        columns: dict[str, Any] = {
            "trial_id": pa.array(_random_trial_ids(n), pa.string()),
            "policy_id": pa.array([pid] * n, pa.string()),
            "seed": pa.array(list(seeds) if seeds is not None else [None] * n, pa.int64()),
            "n_steps": pa.array(np.diff(batch.offsets).astype(np.int32)),
            "created_at": pa.array([_now()] * n, pa.timestamp("us", tz="UTC")),
            "observations": lists(offsets, obs_values),
            "actions": lists(offsets, pa.array(np.ascontiguousarray(batch.actions, dtype=np.int64))),
        }
        for k, s in enumerate(self.info.sources):
            columns[f"rewards_{s}"] = lists(offsets, pa.array(np.ascontiguousarray(rewards[:, k])))
        for k, s in enumerate(self.info.sources):
            columns[f"return_{s}"] = pa.array(returns[:, k])
        columns["behavior_logp"] = pa.nulls(n, pa.list_(pa.float64()))
        schema = trial_schema(self.info)
        return pa.Table.from_arrays([columns[f.name].cast(f.type) for f in schema], schema=schema)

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
        if not np.all(np.isfinite(rew)):
            return "a reward is NaN or infinite (rewards must be finite)"
        if t.behavior_logp is not None:
            lp = np.asarray(t.behavior_logp, dtype=float)
            if lp.shape != (T,) or not np.all(np.isfinite(lp)) or (lp > 1e-12).any():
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
        """The one row of ``policies/<policy_id>.parquet`` as ``{policy_id: spec}``."""
        table = _read_parquet(path)
        _check_file_version(path, table.schema)
        table = _conform(path, table, POLICY_SCHEMA, optional=())
        if table.num_rows != 1:
            raise StoreError(f"{path}: holds {table.num_rows} rows; a policy file holds exactly one policy")
        for f in POLICY_SCHEMA:
            if not f.nullable and table.column(f.name).null_count:
                raise StoreError(f"{path}: column '{f.name}' is null")
        pid, spec = _strings(path, table, "policy_id")[0], _strings(path, table, "spec")[0]
        if not POLICY_ID.fullmatch(pid):
            raise StoreError(f"{path}: policy id {_short(pid)} must use only letters, digits, '_', '-' and '.'")
        if path.name != f"{pid}.parquet":
            raise StoreError(f"{path}: holds policy {_short(pid)}; the file of a policy is named <policy_id>.parquet")
        return {pid: spec}

    def _policy_specs(self) -> dict[str, tuple[str | None, Path]]:
        """``{policy_id: (spec text or None, file)}``; one id never has two specs."""
        specs: dict[str, tuple[str | None, Path]] = {}
        for path in self.policy_files():
            for pid, spec in self._read_policy_file(path).items():
                if pid in specs and specs[pid][0] != spec:
                    raise StoreError(f"{path}: policy id {pid!r} also appears in {specs[pid][1].name} with another spec")
                specs[pid] = (spec, path)
        return specs

    def _policy_from_text(self, pid: str, spec: str | None, path: Path) -> Policy | None:
        if spec is None:
            return None
        parsed = parse_json_text(spec, f"{path}: spec of policy {pid!r}")
        try:
            policy = policy_from_spec(parsed, default_features=self.info.default_features)
            self._check_policy(policy)
        except PolicyError as e:
            raise StoreError(f"{path}: policy {pid!r}: {e}") from None
        except (TypeError, ValueError, KeyError, RecursionError) as e:  # a hostile spec the parser did not foresee
            raise StoreError(f"{path}: policy {pid!r}: malformed spec ({type(e).__name__}: {_first_line(e)})") from None
        return policy

    def load_policies(self) -> dict[str, Policy | None]:
        """Every stored policy by id (``None`` for policies known only by propensities)."""
        return {pid: self._policy_from_text(pid, spec, path) for pid, (spec, path) in self._policy_specs().items()}

    def iter_trial_tables(self) -> Iterator[tuple[Path, pa.Table]]:
        for path in self.trial_files():
            yield path, self._read_trial_file(path)

    def _read_trial_file(self, path: Path) -> pa.Table:
        return self._check_trial_table(path, _read_parquet(path))

    def _check_trial_table(self, path: Path, table: pa.Table, first_row: int = 0) -> pa.Table:
        """``table`` cast losslessly to :func:`trial_schema`, after every check of
        ``schemas/v1/trials.columns.json``; a :class:`StoreError` names the file, the
        trial and the column of the first problem (``table`` may be the rows of a file
        from ``first_row`` on)."""
        _check_file_version(path, table.schema)
        table = _conform(path, table, trial_schema(self.info), optional=("seed", "behavior_logp"))
        at = functools.partial(_trial_at, path, table, first_row=first_row)
        for f in table.schema:
            if not f.nullable and table.column(f.name).null_count:
                raise StoreError(f"{at(_first_true(table.column(f.name).is_null()))}: column '{f.name}' is null")
        n_steps = table.column("n_steps").to_numpy(zero_copy_only=False).astype(np.int64)
        sources = self.info.sources
        lp = table.column("behavior_logp")
        logged = ~lp.is_null().to_numpy(zero_copy_only=False)
        for name in ["observations", "actions"] + [f"rewards_{s}" for s in sources] + ["behavior_logp"]:
            col = table.column(name)
            present = logged if name == "behavior_logp" else np.ones(table.num_rows, dtype=bool)
            lengths = pc.list_value_length(col).fill_null(0).to_numpy(zero_copy_only=False)
            bad = np.flatnonzero(present & (lengths != n_steps))
            if len(bad):
                i = int(bad[0])
                raise StoreError(f"{at(i)}: '{name}' has {int(lengths[i])} entries but n_steps is {n_steps[i]}")
            rows = _element_rows(np.where(present, n_steps, 0))
            flat = pc.list_flatten(col)
            if flat.null_count:
                raise StoreError(f"{at(rows(_first_true(flat.is_null())))}: column '{name}' has a null element")
            if pa.types.is_fixed_size_list(flat.type):
                d = flat.type.list_size
                inner = pc.list_flatten(flat)
                if inner.null_count:
                    raise StoreError(f"{at(rows(_first_true(inner.is_null()) // d))}: column '{name}' has a null element")
        rows = _element_rows(n_steps)
        obs_space, n_act = self.info.observation_space, self.info.action_space.n
        acts = pc.list_flatten(table.column("actions")).to_numpy(zero_copy_only=False)
        if len(acts) and (acts.min() < 0 or acts.max() >= n_act):
            bad = np.flatnonzero((acts < 0) | (acts >= n_act))
            raise StoreError(f"{at(rows(bad[0]))}: an action is out of range [0, {n_act}): {acts[bad[0]]}")
        obs_flat = pc.list_flatten(table.column("observations"))
        if obs_space.discrete:
            obs = obs_flat.to_numpy(zero_copy_only=False)
            if len(obs) and (obs.min() < 0 or obs.max() >= obs_space.n):
                bad = np.flatnonzero((obs < 0) | (obs >= obs_space.n))
                raise StoreError(f"{at(rows(bad[0]))}: an observation is out of range [0, {obs_space.n}): {obs[bad[0]]}")
        else:
            obs = pc.list_flatten(obs_flat).to_numpy(zero_copy_only=False)
            bad = np.flatnonzero(~np.isfinite(obs))
            if len(bad):
                raise StoreError(f"{at(rows(bad[0] // obs_space.dim))}: an observation vector has a non-finite entry ({obs[bad[0]]})")
        offsets = np.concatenate([[0], np.cumsum(n_steps)])
        for s in sources:
            r = pc.list_flatten(table.column(f"rewards_{s}")).to_numpy(zero_copy_only=False).astype(float)
            bad = np.flatnonzero(~np.isfinite(r))
            if len(bad):
                raise StoreError(f"{at(rows(bad[0]))}: rewards_{s} holds {r[bad[0]]}; rewards must be finite (not NaN or ±inf)")
            ret = table.column(f"return_{s}").to_numpy(zero_copy_only=False).astype(float)
            bad = np.flatnonzero(~np.isfinite(ret))
            if len(bad):
                raise StoreError(f"{at(int(bad[0]))}: return_{s} is {ret[bad[0]]}; returns must be finite (not NaN or ±inf)")
            sums = segment_sum(r, offsets)
            bad = np.flatnonzero(~(np.abs(sums - ret) <= 1e-6 * np.maximum(1.0, np.abs(ret))))
            if len(bad):
                i = int(bad[0])
                raise StoreError(f"{at(i)}: return_{s} = {ret[i]:g} is not the sum of its rewards ({sums[i]:g})")
        if logged.any():
            rows = _element_rows(np.where(logged, n_steps, 0))
            vals = pc.list_flatten(lp).to_numpy(zero_copy_only=False).astype(float)
            bad = np.flatnonzero(~(np.isfinite(vals) & (vals <= LOGP_ROUNDING)))
            if len(bad):
                raise StoreError(
                    f"{at(rows(bad[0]))}: behavior_logp holds {vals[bad[0]]}; a log-probability must be finite and ≤ 0 "
                    "(NaN, -inf and positive values are not)"
                )
        return table

    def _reference_problems(
        self, path: Path, table: pa.Table, policies: dict[str, Policy | None], broken: Collection[str] = ()
    ) -> list[str]:
        """Trials whose policy_id has no policy row, or whose spec-less policy lacks
        behavior_logp (ids in ``broken``, whose policy file has a problem already said, pass)."""
        out = []
        for pid in pc.unique(table.column("policy_id")).to_pylist():
            if pid not in policies and pid not in broken:
                out.append(f"{path}: policy_id {pid!r} is not in {self.policies_dir}")
        unlogged = table.column("behavior_logp").is_null().to_numpy(zero_copy_only=False)
        if unlogged.any():
            specless = pa.array([pid for pid, p in policies.items() if p is None], pa.string())
            bad = unlogged & pc.is_in(table.column("policy_id"), value_set=specless).to_numpy(zero_copy_only=False)
            if bad.any():
                i = int(np.argmax(bad))
                out.append(
                    f"{_trial_at(path, table, i)}: policy {table.column('policy_id')[i].as_py()!r} has no spec, "
                    "so the trial needs behavior_logp"
                )
        return out

    def _read_trials(
        self, policies: dict[str, Policy | None], problems: list[str] | None = None, broken: Collection[str] = ()
    ) -> tuple[list["_TrialPart"], list[Path]]:
        """Every trial file checked and read into compact arrays (:class:`_TrialPart`, a
        few per file), with each trial's file.

        A file is read in record batches of at most :data:`READ_BATCH_STEPS` steps, each
        checked and made compact before the next is read, so a load peaks at the compact
        trials plus one batch. With ``problems`` given, problems are collected there
        (every file is read; see :meth:`_reference_problems` for ``broken``); otherwise
        the first one raises.
        """
        def report(msgs: list[str]) -> None:
            if msgs and problems is None:
                raise StoreError(msgs[0])
            if problems is not None:
                problems.extend(msgs)

        ids = sorted(policies)
        parts: list[_TrialPart] = []
        files: list[Path] = []
        seen: dict[str, Path] = {}
        for path in self.trial_files():
            file_parts, light = [], []
            try:
                for first_row, table in _trial_batches(path):
                    table = self._check_trial_table(path, table, first_row)
                    file_parts.append(_TrialPart.from_table(table, self.info, ids))
                    light.append(_light_columns(table))
            except IsReplayError as e:
                report([str(e)])
                continue
            table = pa.concat_tables(light) if light else _light_columns(trial_schema(self.info).empty_table())
            msgs = self._reference_problems(path, table, policies, broken)
            for tid in table.column("trial_id").to_pylist():
                if tid in seen:
                    msgs.append(f"{path}: trial_id {tid} also appears in {seen[tid].name}")
                seen[tid] = path
            report(msgs[:1] + ([f"{path}: ... and {len(msgs) - 1} more problems"] if len(msgs) > 1 else []))
            parts += file_parts
            files += [path] * table.num_rows
        return parts, files

    def load(self, policies: dict[str, Policy | None] | None = None) -> ReplayData:
        """Read and validate every trial; returns :class:`ReplayData` for estimation.

        The trials are compact (issue 15): observations and actions in the smallest
        integer types, rewards in float32 where exact, trial ids in one Arrow array
        (:class:`~isreplay.data.TrialIds`); the store's cache, when valid, supplies the
        denominators and the count statistics in one read."""
        policies = self.load_policies() if policies is None else policies
        parts, _ = self._read_trials(policies)
        return self._data_from_parts(parts, policies)

    def _replay_data(self, table: pa.Table, policies: dict[str, Policy | None]) -> ReplayData:
        """:class:`ReplayData` of the trials of one checked table (cast to :func:`trial_schema`)."""
        return self._data_from_parts([_TrialPart.from_table(table, self.info, sorted(policies))], policies)

    def _data_from_parts(self, parts: Sequence["_TrialPart"], policies: dict[str, Policy | None]) -> ReplayData:
        info = self.info
        ids = sorted(policies)
        batch, policy_index, logged, trial_ids = _TrialPart.concatenate(parts, info)
        data = ReplayData(batch, [policies[p] for p in ids], policy_index, logged, ids, trial_ids)
        cached = self._cached_log_density(data)
        if cached is not None:
            data._log_density = cached
        return data

    # ---------------------------------------------------------------- denominators cache
    @cached_property
    def _density_cache(self) -> DensityCache:
        return DensityCache(self.cache_dir, self._fingerprint)

    @property
    def cache_notes(self) -> list[str]:
        """One-line notes from the last :meth:`load`: a cache found corrupt and discarded
        (its denominators recomputed), or a ``.cache`` that is a symbolic link. Empty when
        the cache was valid, stale (the store changed) or missing. For callers to show."""
        return self._density_cache.notes

    def _fingerprint(self) -> str:
        """The cache key: SHA-256 over ``store.json`` and every policy and trial file's
        name and bytes (:func:`isreplay.cache.content_key`), so any edit is seen."""
        return content_key(self.path / "store.json", self.policy_files() + self.trial_files())

    def _cached_log_density(self, data: ReplayData) -> np.ndarray | None:
        """The cached denominators of ``data`` (None: missing, stale or corrupt); cached
        count statistics are adopted by ``data.batch`` on the way."""
        return self._density_cache.read(data.n_trials, data.batch)

    def save_cache(self, data: ReplayData) -> None:
        """Persist the mixture denominators of ``data``, and the per-trial count statistics
        its batch has computed (cheap to recompute; best effort).

        Saved only if the store's files are unchanged since ``data`` was loaded."""
        self._density_cache.write(data.log_density, _atomic_write, counts=data.batch.known_counts())

    def _link_problems(self) -> list[str]:
        """Every symbolic link (and non-file trial or policy entry) in the store, as problems."""
        problems = []
        for p in (self.path / "store.json", self.policies_dir, self.trials_dir, self.cache_dir, self.cache_dir / "log_density.npz"):
            if p.is_symlink():
                problems.append(_link_message(p, self.path))
        for d in (self.policies_dir, self.trials_dir):
            if d.is_dir() and not d.is_symlink():
                for e in sorted(os.scandir(d), key=lambda e: e.name):
                    if e.name.startswith(".") or not e.name.endswith(".parquet"):
                        continue
                    if e.is_symlink():
                        problems.append(_link_message(Path(e.path), self.path))
                    elif not e.is_file(follow_symlinks=False):
                        problems.append(f"{e.path}: is not a regular file")
        return problems

    # ---------------------------------------------------------------- validation
    def validate(self) -> list[str]:
        """Check every file against ``schemas/``; returns the problems found (empty when valid).

        Beyond what every read checks (:meth:`load`): each spec'd policy id is the hash
        of its canonical spec (:func:`policy_id_for`), and each trial is possible under
        its own behaviour policy, whose spec agrees with any ``behavior_logp`` logged.
        """
        if links := self._link_problems():
            return links
        problems: list[str] = []
        specs: dict[str, tuple[str | None, Path]] = {}
        broken: set[str] = set()  # ids (file names) of policy files with a problem
        for path in self.policy_files():
            try:
                ((pid, spec),) = self._read_policy_file(path).items()
            except IsReplayError as e:
                problems.append(str(e))
                broken.add(path.stem)
                continue
            if pid in specs and specs[pid][0] != spec:
                problems.append(f"{path}: policy id {pid!r} also appears in {specs[pid][1].name} with another spec")
            specs[pid] = (spec, path)
        policies: dict[str, Policy | None] = {}
        for pid, (spec, path) in specs.items():
            try:
                policies[pid] = self._policy_from_text(pid, spec, path)
            except IsReplayError as e:
                problems.append(str(e))
                broken.add(pid)
                continue
            problem = None if spec is None else _policy_id_problem(pid, spec)
            if problem:
                problems.append(f"{path}: {problem}")
        parts, files = self._read_trials(policies, problems, broken)
        if not problems:
            try:
                data = self._data_from_parts(parts, policies)
            except IsReplayError as e:
                problems.append(f"{self.path}: {e}")
            else:
                problems += _own_policy_problems(data, files)
        return problems


def _policy_id_problem(pid: str, spec: str) -> str | None:
    """Why ``pid`` is not the id of the stored spec text ``spec``, or None."""
    canonical = canonical_spec(json.loads(spec))
    if spec != canonical:
        return (
            f"spec of policy {pid!r} is not in canonical form (sorted keys, no spaces, "
            f"Python's number format; see schemas/README.md): expected {_short(canonical)}"
        )
    expected = policy_id_for(json.loads(spec))
    if pid != expected:
        return f"policy id {pid!r} is not the hash of its spec ({expected}; see schemas/README.md)"
    return None


def _own_policy_problems(data: ReplayData, files: Sequence[Path]) -> list[str]:
    """Trials impossible under their own behaviour policy, or whose logged
    ``behavior_logp`` disagrees with its spec (Σₜ log π(aₜ|…) vs log A(h, π), to 1e-9).

    One ``log_likelihood`` call per policy on its own trials: O(total steps).
    """
    out = []
    for j, policy in enumerate(data.policies):
        idx = np.flatnonzero(data.policy_index == j)
        if policy is None or not len(idx):
            continue
        ll = np.asarray(policy.log_likelihood(data.batch.subset(idx)), dtype=float)
        pid = data.policy_ids[j]

        def name(k: int) -> str:
            i = int(idx[k])
            return f"{files[i]}: trial {data.trial_ids[i]}"

        def more(bad: np.ndarray) -> str:
            return f" (and {len(bad) - 1} more trials of this policy)" if len(bad) > 1 else ""

        bad = np.flatnonzero(~np.isfinite(ll))
        if len(bad):
            out.append(
                f"{name(bad[0])}: impossible under its own behaviour policy {pid} "
                f"(a logged action has probability zero){more(bad)}"
            )
        if data.logged_logp is not None:
            logged = data.logged_logp[idx]
            diff = np.abs(logged - ll)
            bad = np.flatnonzero(~np.isnan(logged) & np.isfinite(ll) & ~(diff <= LOGP_TOLERANCE * np.maximum(1.0, np.abs(ll))))
            if len(bad):
                k = bad[0]
                out.append(
                    f"{name(k)}: behavior_logp sums to {logged[k]:.12g} but its policy {pid} gives "
                    f"{ll[k]:.12g} (tolerance {LOGP_TOLERANCE:g}){more(bad)}"
                )
    return out


def _cast_is_lossless(src: pa.DataType, dst: pa.DataType) -> bool:
    """Whether a column of type ``src`` may be cast to ``dst`` (the values then decide).

    List layouts (list, large_list, fixed_size_list, list views), string layouts
    (string, large_string, string_view, dictionary-encoded, UTF-8 binary), integer
    widths and signedness, float widths, and integers into doubles may differ: the
    cast is pyarrow's safe cast, which fails on any value it would change. Floats
    never become integers, nor lists scalars; a column of nulls takes any type.
    """
    if pa.types.is_null(src):
        return True
    if pa.types.is_dictionary(src):
        src = src.value_type
    src_list, dst_list = _is_list_like(src), _is_list_like(dst)
    if src_list or dst_list:
        return src_list and dst_list and _cast_is_lossless(src.value_type, dst.value_type)
    if pa.types.is_integer(dst):
        return pa.types.is_integer(src)
    if pa.types.is_floating(dst):
        return pa.types.is_floating(src) or pa.types.is_integer(src)
    if pa.types.is_string(dst):
        return any(
            check(src)
            for check in (
                pa.types.is_string, pa.types.is_large_string, pa.types.is_binary, pa.types.is_large_binary,
                getattr(pa.types, "is_string_view", _never), getattr(pa.types, "is_binary_view", _never),
            )
        )
    if pa.types.is_timestamp(dst):
        return pa.types.is_timestamp(src)
    return False


def _never(t: pa.DataType) -> bool:
    return False


def _is_list_like(t: pa.DataType) -> bool:
    return any(
        check(t)
        for check in (
            pa.types.is_list, pa.types.is_large_list, pa.types.is_fixed_size_list,
            getattr(pa.types, "is_list_view", _never), getattr(pa.types, "is_large_list_view", _never),
        )
    )


LOGP_ROUNDING = 1e-12  # behavior_logp may exceed 0 by this much (rounding of log 1)


def _read_parquet(path: Path) -> pa.Table:
    try:
        return pq.read_table(path)
    except Exception as e:  # pyarrow raises several types for corrupt files
        raise StoreError(f"{path}: unreadable Parquet file ({_first_line(e)})") from None


#: Steps per record batch when a large trial file is read by :meth:`Store.load`: the
#: memory of a read is one batch (about 24 bytes a step in Arrow) beside the compact trials.
READ_BATCH_STEPS = 1 << 21


def _trial_batches(path: Path, budget: int | None = None) -> Iterator[tuple[int, pa.Table]]:
    """``(first_row, table)`` for the record batches of a trial file, of about ``budget``
    steps each (default :data:`READ_BATCH_STEPS`; one batch for a smaller file). The
    step count comes from the file's metadata (the ``actions`` values); a file it
    cannot be read from is read whole (:func:`_read_parquet`)."""
    budget = READ_BATCH_STEPS if budget is None else budget
    try:
        pf = pq.ParquetFile(path)
        meta = pf.metadata
        leaf = [i for i in range(meta.num_columns) if meta.schema.column(i).path.split(".")[0] == "actions"]
        steps = sum(meta.row_group(g).column(leaf[0]).num_values for g in range(meta.num_row_groups)) if len(leaf) == 1 else 0
        rows = meta.num_rows
    except Exception:  # pyarrow raises several types for corrupt files: the whole read says why
        steps, rows = 0, 0
    if steps <= budget or rows <= 1:
        yield 0, _read_parquet(path)
        return
    batch_rows = max(1, int(rows * budget // steps))
    metadata = pf.schema_arrow.metadata
    first = 0
    try:
        for b in pf.iter_batches(batch_size=batch_rows):
            table = pa.Table.from_batches([b]).replace_schema_metadata(metadata)
            yield first, table
            first += table.num_rows
    except IsReplayError:
        raise
    except Exception as e:
        raise StoreError(f"{path}: unreadable Parquet file ({_first_line(e)})") from None


def _light_columns(table: pa.Table) -> pa.Table:
    """``trial_id``, ``policy_id`` and whether ``behavior_logp`` is logged, of a checked
    table: what :meth:`Store._reference_problems` and the duplicate check read, without
    the steps (``behavior_logp`` becomes an empty list where logged, null where not)."""
    lp = table.column("behavior_logp")
    n = table.num_rows
    mask = lp.is_null().combine_chunks() if n else pa.array([], pa.bool_())
    light_lp = pa.ListArray.from_arrays(pa.array(np.zeros(n + 1, np.int32)), pa.array([], pa.float64()), mask=mask)
    return pa.table({"trial_id": table.column("trial_id"), "policy_id": table.column("policy_id"),
                     "behavior_logp": light_lp})


@dataclass
class _TrialPart:
    """Checked trials of one record batch as compact arrays (internal to :meth:`Store.load`)."""

    n_steps: np.ndarray
    observations: np.ndarray
    actions: np.ndarray
    rewards: np.ndarray
    returns: np.ndarray
    policy_index: np.ndarray
    logged: np.ndarray | None
    trial_ids: pa.Array

    @classmethod
    def from_table(cls, table: pa.Table, info: StoreInfo, ids: Sequence[str]) -> "_TrialPart":
        """A checked table (cast to :func:`trial_schema`) as compact arrays; ``ids`` are the
        sorted policy ids that ``policy_index`` indexes (-1 for an id not among them)."""
        k = len(info.sources)
        n_steps = table.column("n_steps").to_numpy(zero_copy_only=False).astype(np.int64)
        obs_flat = pc.list_flatten(table.column("observations"))
        if info.observation_space.discrete:
            obs = obs_flat.to_numpy(zero_copy_only=False).astype(smallest_int_dtype(info.observation_space.n))
        else:
            obs = pc.list_flatten(obs_flat).to_numpy(zero_copy_only=False).astype(float).reshape(-1, info.observation_space.dim)
        acts = pc.list_flatten(table.column("actions")).to_numpy(zero_copy_only=False).astype(smallest_int_dtype(info.action_space.n))
        if len(acts):
            rewards = np.empty((len(acts), k))
            for j, src in enumerate(info.sources):
                rewards[:, j] = pc.list_flatten(table.column(f"rewards_{src}")).to_numpy(zero_copy_only=False)
            rewards = compact_rewards(rewards)
        else:
            rewards = np.zeros((0, k), dtype=np.float32)
        returns = np.stack([table.column(f"return_{s}").to_numpy(zero_copy_only=False).astype(float) for s in info.sources], axis=1)
        index = pc.index_in(table.column("policy_id"), value_set=pa.array(list(ids), pa.string()))
        policy_index = index.fill_null(-1).to_numpy(zero_copy_only=False).astype(np.int64)
        lp = table.column("behavior_logp")
        logged = None
        if lp.null_count < table.num_rows:
            logged = np.full(table.num_rows, np.nan)
            present = ~lp.is_null().to_numpy(zero_copy_only=False)
            vals = pc.list_flatten(lp).to_numpy(zero_copy_only=False).astype(float)
            lp_offsets = np.concatenate([[0], np.cumsum(np.where(present, n_steps, 0))])
            logged[present] = segment_sum(vals, lp_offsets)[present]
        tids = table.column("trial_id")
        tids = tids.combine_chunks() if isinstance(tids, pa.ChunkedArray) else tids
        return cls(n_steps, obs, acts, rewards, returns, policy_index, logged, tids)

    @staticmethod
    def concatenate(parts: Sequence["_TrialPart"], info: StoreInfo):
        """``(batch, policy_index, logged, trial_ids)`` of the parts in order, each array
        joined and its pieces dropped one kind at a time (the peak is one extra array)."""
        parts = list(parts)
        k = len(info.sources)
        discrete = info.observation_space.discrete

        def join(name: str, empty: np.ndarray) -> np.ndarray:
            pieces = [getattr(p, name) for p in parts]
            for p in parts:
                setattr(p, name, None)
            return np.concatenate(pieces) if pieces else empty

        n_steps = join("n_steps", np.zeros(0, np.int64))
        offsets = np.concatenate([[0], np.cumsum(n_steps)]).astype(np.int64)
        obs_empty = (np.zeros(0, smallest_int_dtype(info.observation_space.n)) if discrete
                     else np.zeros((0, info.observation_space.dim)))
        obs = join("observations", obs_empty)
        acts = join("actions", np.zeros(0, smallest_int_dtype(info.action_space.n)))
        rewards = join("rewards", np.zeros((0, k), np.float32)).reshape(-1, k)
        returns = join("returns", np.zeros((0, k))).reshape(-1, k)
        policy_index = join("policy_index", np.zeros(0, np.int64))
        logged = None
        if any(p.logged is not None for p in parts):
            logged = np.concatenate([p.logged if p.logged is not None else np.full(len(p.trial_ids), np.nan) for p in parts])
        trial_ids = TrialIds(pa.chunked_array([p.trial_ids for p in parts], pa.string()))
        batch = TrialBatch(
            obs, acts, rewards, offsets, info.action_space.n,
            info.observation_space.n if discrete else None, info.sources, returns,
        )
        return batch, policy_index, logged, trial_ids


def _check_file_version(path: Path, schema: pa.Schema) -> None:
    """A Parquet file's ``isreplay_schema_version`` key-value metadata: the string "1".

    Absent counts as version 1 (polars and DuckDB drop the metadata when they rewrite
    a file); a newer version is refused, as is any other value.
    """
    raw = (schema.metadata or {}).get(FILE_VERSION_KEY)
    if raw is None or raw == str(SCHEMA_VERSION).encode():
        return
    text = raw.decode("utf-8", "replace")
    if re.fullmatch(r"[0-9]{1,9}", text) and int(text) > SCHEMA_VERSION:
        raise StoreError(
            f"{path}: isreplay_schema_version {text} is newer than this isreplay supports ({SCHEMA_VERSION}); upgrade isreplay"
        )
    raise StoreError(f"{path}: isreplay_schema_version {_short(text)} is not one this isreplay reads ('{SCHEMA_VERSION}')")


def _conform(path: Path, table: pa.Table, expected: pa.Schema, optional: Sequence[str]) -> pa.Table:
    """``table``'s columns of ``expected``, cast losslessly to its types (other columns dropped).

    Other writers store the same values under other Arrow types (polars: large_list
    and large_string; DuckDB: other nullability flags; narrower or unsigned integers,
    integer rewards); the cast is pyarrow's safe cast, which fails rather than change
    a value (an unsigned value above 2⁶³ − 1, an integer beyond 2⁵³ into a double).
    """
    names = table.column_names
    arrays = []
    for f in expected:
        count = names.count(f.name)
        if count == 0:
            if f.name in optional:
                arrays.append(pa.nulls(table.num_rows, f.type))
                continue
            raise StoreError(f"{path}: column '{f.name}' is missing")
        if count > 1:
            raise StoreError(f"{path}: column '{f.name}' appears {count} times")
        col = table.column(f.name)
        if not col.type.equals(f.type):
            if not _cast_is_lossless(col.type, f.type):
                raise StoreError(f"{path}: column '{f.name}' has type {col.type}, expected {f.type}")
            try:
                col = col.cast(f.type)
            except pa.ArrowException as e:
                raise StoreError(
                    f"{path}: column '{f.name}' has type {col.type}, expected {f.type}, "
                    f"and a value does not convert exactly ({_first_line(e)})"
                ) from None
        elif pa.types.is_string(f.type):
            try:
                col.validate(full=True)  # Parquet readers do not check UTF-8
            except pa.ArrowException:
                raise StoreError(f"{path}: column '{f.name}' holds a string that is not UTF-8") from None
        arrays.append(col)
    return pa.Table.from_arrays(arrays, schema=expected)


def _strings(path: Path, table: pa.Table, name: str) -> list[str | None]:
    try:
        return table.column(name).to_pylist()
    except UnicodeDecodeError:
        raise StoreError(f"{path}: column '{name}' holds a string that is not UTF-8") from None


def _first_true(mask: pa.ChunkedArray | pa.Array) -> int:
    return int(np.flatnonzero(mask.to_numpy(zero_copy_only=False))[0])


def _element_rows(lengths: np.ndarray):
    """A function from the index of a flattened list element to the row holding it."""
    return lambda k: int(np.searchsorted(np.cumsum(lengths), k, side="right"))


def _trial_at(path: Path, table: pa.Table, row: int, first_row: int = 0) -> str:
    """``"<file>: trial <trial_id>"`` of a row (``table`` holding the file's rows from
    ``first_row`` on), for messages."""
    tid = table.column("trial_id")[int(row)].as_py()
    if tid is None:
        return f"{path}: row {int(row) + first_row}"
    return f"{path}: trial {tid if len(tid) <= 64 else tid[:61] + '...'}"


def _random_trial_ids(n: int) -> list[str]:
    """n fresh trial ids in the form of ``uuid.uuid4().hex`` (random, version 4), made in bulk."""
    b = np.frombuffer(os.urandom(16 * n), dtype=np.uint8).reshape(n, 16).copy()
    b[:, 6] = (b[:, 6] & 0x0F) | 0x40  # version 4
    b[:, 8] = (b[:, 8] & 0x3F) | 0x80  # RFC 4122 variant
    text = b.tobytes().hex()
    return [text[i : i + 32] for i in range(0, 32 * n, 32)]


def _safe_name(pid: str) -> str:
    if not re.match(r"^[A-Za-z0-9_.-]+$", pid) or pid.startswith("."):
        raise StoreError(f"policy id {pid!r} must use only letters, digits, '_', '-' and '.'")
    return pid


def _first_line(e: BaseException) -> str:
    return (str(e).strip().splitlines() or [type(e).__name__])[0]


# --------------------------------------------------------------------------- part files
# Reading a store one file, row group or batch of trials at a time (isreplay.engine:
# streaming and the Dask engine). Each read checks what Store.load checks of its
# trials; the whole store's mixture denominators are the engine's business.
@dataclass(frozen=True)
class TrialFileScan:
    """One light read of a trial file: its trial count, steps, trials per row group, trials
    per policy id and (with ``ids``) a 64-bit hash of every trial id, for the duplicate
    check of :func:`duplicate_trial_id`."""

    path: Path
    n_trials: int
    n_steps: int
    row_groups: tuple[int, ...]
    policy_counts: dict[str, int] = field(default_factory=dict)
    id_hashes: np.ndarray | None = None


class _PartReader(Store):
    """A :class:`Store` whose reads skip the denominators cache: the cache holds the
    whole store's denominators, and its key hashes every file, so a part must not look."""

    def _cached_log_density(self, data: ReplayData) -> np.ndarray | None:
        return None


def scan_trial_file(store: Store, path: Path, ids: bool = False, counts: bool = True) -> TrialFileScan:
    """Read ``n_steps``, with ``counts`` ``policy_id`` and with ``ids`` ``trial_id`` of one
    trial file (Parquet reads only those columns).

    A file whose light columns cannot be read as the schema says is read in full
    (:meth:`Store._read_trial_file`), so its one-line :class:`StoreError` is the one
    :meth:`Store.load` gives.
    """
    columns = ["n_steps"] + (["policy_id"] if counts else []) + (["trial_id"] if ids else [])
    try:
        with pq.ParquetFile(path) as pf:
            _check_file_version(path, pf.schema_arrow)
            groups = tuple(pf.metadata.row_group(i).num_rows for i in range(pf.metadata.num_row_groups))
            table = pf.read(columns=columns)
        n_steps = table.column("n_steps").cast(pa.int64())
        pids = table.column("policy_id").cast(pa.string()) if counts else None
        tids = table.column("trial_id").cast(pa.string()) if ids else None
        if any(c is not None and c.null_count for c in (n_steps, pids, tids)):
            raise ValueError("null")
    except StoreError:
        raise
    except Exception:  # the schema's checks say what is wrong; a file they pass is read in full
        table = store._read_trial_file(path)
        groups = (table.num_rows,)
        n_steps = table.column("n_steps")
        pids = table.column("policy_id") if counts else None
        tids = table.column("trial_id") if ids else None
    policy_counts = {}
    if pids is not None and len(pids):
        policy_counts = {str(v["values"]): int(v["counts"]) for v in pc.value_counts(pids.combine_chunks()).to_pylist()}
    hashes = None
    if tids is not None:
        import polars as pl

        hashes = pl.Series(tids.combine_chunks()).hash(seed=0).to_numpy().astype(np.uint64)
    return TrialFileScan(path, len(n_steps), int(pc.sum(n_steps).as_py() or 0), groups, policy_counts, hashes)


def scan_trial_files(store: Store, ids: bool = False, counts: bool = True) -> list[TrialFileScan]:
    """:func:`scan_trial_file` of every trial file, in the order :meth:`Store.load` reads them."""
    return [scan_trial_file(store, p, ids, counts) for p in store.trial_files()]


def duplicate_trial_id(store: Store, scans: Sequence[TrialFileScan]) -> str | None:
    """The message :meth:`Store.load` gives for the first trial id that repeats (in file
    and row order), or None. Hash matches are confirmed on the ids themselves."""
    if not scans:
        return None
    hashes = np.concatenate([s.id_hashes for s in scans])
    file_of = np.repeat(np.arange(len(scans)), [s.n_trials for s in scans])
    order = np.argsort(hashes, kind="stable")
    same = hashes[order][1:] == hashes[order][:-1]
    if not same.any():
        return None
    suspects = np.unique(np.concatenate([order[1:][same], order[:-1][same]]))
    ids: dict[int, list[str]] = {}
    starts = np.concatenate([[0], np.cumsum([s.n_trials for s in scans])])
    seen: dict[str, int] = {}
    for k in suspects:  # in global row order: the first repeat found is the one load reports
        f = int(file_of[k])
        if f not in ids:
            ids[f] = _strings(scans[f].path, _read_parquet(scans[f].path).select(["trial_id"]), "trial_id")
        tid = ids[f][int(k - starts[f])]
        if tid in seen:
            return f"{scans[f].path}: trial_id {tid} also appears in {scans[seen[tid]].path.name}"
        seen[tid] = f
    return None


def _checked_part(store: Store, path: Path, table: pa.Table, policies: dict[str, Policy | None], validate: bool) -> ReplayData:
    if validate:
        table = store._check_trial_table(path, table)
        problems = store._reference_problems(path, table, policies)
        if problems:
            raise StoreError(problems[0])
    else:  # read and checked before: only the lossless cast to the schema's types
        table = _conform(path, table, trial_schema(store.info), optional=("seed", "behavior_logp"))
    return _PartReader(store.path, store.info)._replay_data(table, policies)


def read_trial_part(
    store: Store, path: Path, policies: dict[str, Policy | None], row_groups: Sequence[int] | None = None,
    validate: bool = True,
) -> ReplayData:
    """The trials of one file (or of its ``row_groups``) as :class:`ReplayData`, checked as
    :meth:`Store.load` checks them; ``policy_index`` indexes ``sorted(policies)``, as in
    the loaded store, and no denominators are set."""
    try:
        with pq.ParquetFile(path) as pf:
            _check_file_version(path, pf.schema_arrow)
            table = pf.read() if row_groups is None else pf.read_row_groups(list(row_groups))
    except StoreError:
        raise
    except Exception as e:
        raise StoreError(f"{path}: unreadable Parquet file ({_first_line(e)})") from None
    return _checked_part(store, path, table, policies, validate)


def iter_trial_chunks(
    store: Store, path: Path, policies: dict[str, Policy | None], chunk_trials: int, validate: bool = True,
) -> Iterator[ReplayData]:
    """The trials of one file in consecutive batches of at most ``chunk_trials`` (Parquet
    record batches: memory bounded by a batch, not by the file), each as
    :func:`read_trial_part` gives them. The batches are the same on every pass."""
    try:
        pf = pq.ParquetFile(path)
    except Exception as e:
        raise StoreError(f"{path}: unreadable Parquet file ({_first_line(e)})") from None
    with pf:
        _check_file_version(path, pf.schema_arrow)
        batches = pf.iter_batches(batch_size=max(1, int(chunk_trials)))
        while True:
            try:
                batch = next(batches)
            except StopIteration:
                return
            except Exception as e:
                raise StoreError(f"{path}: unreadable Parquet file ({_first_line(e)})") from None
            table = pa.Table.from_batches([batch])
            yield _checked_part(store, path, table, policies, validate)
