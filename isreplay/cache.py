"""The derived-data cache of a store: ``STORE/.cache/log_density.npz``.

It holds the mixture denominators log p̄(hⁱ) of every trial (thesis eq. 2.1's
denominator, :attr:`isreplay.estimators.ReplayData.log_density`), which depend on the
trials and the behaviour policies only, so that estimating a second target reads them
instead of recomputing them; and, for a discrete store once a reactive tabular
likelihood has needed them, the per-trial observation-action counts N_h(x, a)
(:attr:`isreplay.data.TrialBatch.counts`) in the smallest unsigned type that holds
them, so that a cold estimate on a cached store reads its sufficient statistics in
the same single read instead of counting every step again (issue 15).

The cache is provably the store's: its key is a SHA-256 over the cache format version,
the bytes of ``store.json`` and the name and the bytes of every policy and trial file
(:func:`content_key`). Any edit of any file, whatever its size or modification time,
changes the key. Computing it took 12 ms on the 14 MB of a 200,000-trial left-right
store, 0.6 % of a warm estimate there (``benchmarks/reliability_overhead.py``).

A cache whose key differs is stale and silently ignored. A cache that cannot be read,
or whose arrays have another shape or dtype, or whose denominators are not all finite,
or whose counts do not fit the trials (shape, type, or a row that does not sum to its
trial's length), is corrupt: it is never used, the denominators are recomputed (and the
next save replaces the file), and a one-line note saying so is kept in :attr:`DensityCache.notes`
for the caller to show. A ``.cache`` that is a symbolic link is neither read nor
written. Writing is best effort: a read-only store simply goes without a cache.
"""

from __future__ import annotations

import hashlib
import os
import zipfile
from pathlib import Path
from typing import Callable, Sequence

import numpy as np

from isreplay.errors import IsReplayError

#: Bumped whenever what the cache holds, or how its denominators are defined, changes
#: (3: the count statistics).
CACHE_VERSION = 3
CACHE_FILE = "log_density.npz"
_MEMBERS = {"fingerprint.npy", "log_density.npy"}
#: the count statistics, when saved: dense, or CSR for many columns (isreplay.data.DENSE_MAX_COLUMNS)
_DENSE_COUNTS = {"counts.npy"}
_SPARSE_COUNTS = {"counts_indptr.npy", "counts_indices.npy", "counts_data.npy"}
_HASH_CHUNK = 1 << 20


def file_digest(path: Path) -> str:
    """SHA-256 of a file's bytes (hex)."""
    h = hashlib.sha256()
    with open(path, "rb") as f:
        while chunk := f.read(_HASH_CHUNK):
            h.update(chunk)
    return h.hexdigest()


def content_key(meta: Path, files: Sequence[Path]) -> str:
    """The cache key: SHA-256 over the format version, ``meta``'s bytes, and each file's
    ``parent/name`` and the digest of its bytes, in the given order."""
    h = hashlib.sha256(f"isreplay-cache v{CACHE_VERSION}\n".encode())
    h.update(f"store.json {file_digest(meta)}\n".encode())
    for p in files:
        h.update(f"{p.parent.name}/{p.name} {file_digest(p)}\n".encode())
    return h.hexdigest()


class DensityCache:
    """Read and write the denominators cache of one store directory.

    ``key`` is a zero-argument function returning the store's :func:`content_key`;
    :meth:`read` (called once the trials are read) remembers the key it computed, and
    :meth:`write` saves only if the key is unchanged since: the store did not change
    between reading and saving.
    """

    def __init__(self, directory: Path, key: Callable[[], str]):
        self.directory = Path(directory)
        self._key = key
        self._read_key: tuple[str, int] | None = None
        self._saved_counts = False
        #: One-line notes about caches found corrupt and discarded (for the caller to show).
        self.notes: list[str] = []

    @property
    def path(self) -> Path:
        return self.directory / CACHE_FILE

    def _linked(self) -> bool:
        return self.directory.is_symlink() or self.path.is_symlink()

    def read(self, n_trials: int, batch=None) -> np.ndarray | None:
        """The cached ``[n_trials]`` denominators, or None (missing, stale or corrupt).

        With ``batch`` (the :class:`~isreplay.data.TrialBatch` just read), cached count
        statistics are checked against it and adopted by it
        (:meth:`~isreplay.data.TrialBatch.adopt_counts`)."""
        self._read_key, self.notes, self._saved_counts = None, [], False
        try:
            key = self._key()
        except (OSError, IsReplayError):  # a file vanished or became unreadable since it was read
            return None
        self._read_key = (key, n_trials)
        if self._linked():
            self.notes.append(f"{self.path}: ignored the cache (a symbolic link; a store holds none)")
            return None
        if not os.path.lexists(self.path):
            return None
        try:
            loaded = self._load(key, n_trials, batch)
        except _Corrupt as e:
            self.notes.append(f"{self.path}: discarded a corrupt cache ({e}); the denominators are recomputed")
            return None
        if loaded is None:
            return None
        ld, counts = loaded
        if counts is not None:
            try:
                batch.adopt_counts(counts)
            except ValueError as e:
                self.notes.append(f"{self.path}: discarded a corrupt cache ({e}); the denominators are recomputed")
                return None
            self._saved_counts = True
        return ld

    def _load(self, key: str, n_trials: int, batch=None):
        try:
            with zipfile.ZipFile(self.path) as zf:
                names = set(zf.namelist())
                counts_kind = names - _MEMBERS
                if not _MEMBERS <= names or counts_kind not in (set(), _DENSE_COUNTS, _SPARSE_COUNTS):
                    raise _Corrupt(f"holds {sorted(names)}, expected {sorted(_MEMBERS)} and optional counts")
                # bound what is decompressed: a fingerprint is 64 characters, the denominators n doubles
                if zf.getinfo("fingerprint.npy").file_size > 4096:
                    raise _Corrupt("its fingerprint is too large")
                too_large = zf.getinfo("log_density.npy").file_size > 8 * n_trials + 4096
                if counts_kind and batch is not None and batch.is_discrete:
                    limit = _counts_limit(batch)
                    too_large = too_large or any(zf.getinfo(m).file_size > limit for m in counts_kind)
            with np.load(self.path, allow_pickle=False) as z:
                fp = z["fingerprint"]
                if fp.dtype.kind != "U" or fp.shape != () or len(str(fp)) != 64:
                    raise _Corrupt(f"its fingerprint is {fp.dtype} {list(fp.shape)}, expected one 64-character string")
                if str(fp) != key:
                    return None  # stale: the store changed since it was written
                if too_large:
                    raise _Corrupt(f"it holds more than {n_trials} denominators for {n_trials} trials")
                ld = z["log_density"]
                raw = {m[:-4]: z[m[:-4]] for m in counts_kind} if batch is not None else {}
        except _Corrupt:
            raise
        except Exception as e:  # zipfile, numpy and OS errors of every kind: unreadable
            raise _Corrupt(f"unreadable: {_first_line(e)}") from None
        if ld.dtype != np.float64 or ld.shape != (n_trials,):
            raise _Corrupt(f"its denominators are {ld.dtype} {list(ld.shape)}, expected float64 [{n_trials}]")
        if not np.all(np.isfinite(ld)):
            raise _Corrupt(f"{int(np.sum(~np.isfinite(ld)))} denominator(s) are NaN or infinite")
        counts = _counts_from_members(raw, batch) if raw else None
        return np.array(ld), counts

    def write(self, log_density: np.ndarray, atomic_write: Callable, counts=None) -> None:
        """Save ``log_density`` (and the batch's ``counts``, a dense array or a CSR matrix,
        when given) under the key :meth:`read` computed, if the store is unchanged.

        ``atomic_write(final, write)`` is the store's temporary-file-and-rename writer.
        Best effort: an unwritable store, or one that changed since it was read, is left
        without a cache.
        """
        ld = np.asarray(log_density)
        if ld.dtype != np.float64 or ld.ndim != 1 or not np.all(np.isfinite(ld)):
            return
        try:
            key = self._key()
        except (OSError, IsReplayError):
            return
        try:
            if self._read_key != (key, len(ld)):
                return  # not read through this cache, or the store changed since it was read
            if self._linked() or (self.directory.exists() and not self.directory.is_dir()):
                return
            self.directory.mkdir(exist_ok=True)
            members = _counts_members(counts) if counts is not None else {}
            atomic_write(self.path, lambda tmp: _save_npz(tmp, fingerprint=np.array(key), log_density=ld, **members))
            self._saved_counts = bool(members)
        except OSError:
            pass

    @property
    def holds_counts(self) -> bool:
        """Whether the cache read (or last written) holds the count statistics."""
        return self._saved_counts


def _smallest_uint(values: np.ndarray) -> np.ndarray:
    top = int(values.max(initial=0))
    for dt in (np.uint8, np.uint16, np.uint32, np.uint64):
        if top <= np.iinfo(dt).max:
            return values.astype(dt)
    raise AssertionError("unreachable")


def _counts_members(counts) -> dict[str, np.ndarray]:
    """The arrays saving a count matrix: ``counts`` (dense, smallest unsigned type) or
    its CSR ``counts_indptr``/``counts_indices``/``counts_data``; empty if it is not a
    matrix of non-negative integers."""
    import scipy.sparse as sp

    if sp.issparse(counts):
        m = sp.csr_matrix(counts)
        data = np.asarray(m.data)
        if data.size and (not np.all(data == np.round(data)) or data.min() < 0):
            return {}
        return {"counts_indptr": _smallest_uint(m.indptr), "counts_indices": _smallest_uint(m.indices),
                "counts_data": _smallest_uint(data)}
    c = np.asarray(counts)
    if c.ndim != 2 or (c.size and (not np.all(c == np.round(c)) or c.min() < 0)):
        return {}
    return {"counts": _smallest_uint(c)}


def _counts_limit(batch) -> int:
    """The largest decompressed size a counts member of this batch's cache can have."""
    n, steps = batch.n_trials, batch.n_steps_total
    return 8 * max(n * batch.n_observations * batch.n_actions, n + 1, steps) + 4096


def _counts_from_members(raw: dict[str, np.ndarray], batch):
    """The saved count matrix (float64 dense, or CSR), checked for type and shape; a
    :class:`_Corrupt` says what does not fit. Row sums are checked on adoption."""
    import scipy.sparse as sp

    for name, a in raw.items():
        if a.dtype.kind != "u":
            raise _Corrupt(f"its {name} are {a.dtype}, expected unsigned integers")
    if not batch.is_discrete:
        raise _Corrupt("it holds counts for a store of continuous observations")
    shape = (batch.n_trials, batch.n_observations * batch.n_actions)
    if "counts" in raw:
        c = raw["counts"]
        if c.shape != shape:
            raise _Corrupt(f"its counts are {list(c.shape)}, expected {list(shape)}")
        return c.astype(np.float64)
    indptr, indices, data = raw["counts_indptr"], raw["counts_indices"], raw["counts_data"]
    if (indptr.ndim != 1 or indices.ndim != 1 or data.ndim != 1 or len(indptr) != shape[0] + 1
            or len(indices) != len(data) or indptr[0] != 0 or indptr[-1] != len(data) or np.any(np.diff(indptr.astype(np.int64)) < 0)
            or (len(indices) and int(indices.max()) >= shape[1])):
        raise _Corrupt(f"its sparse counts do not form a {shape[0]} x {shape[1]} matrix")
    return sp.csr_matrix((data.astype(np.float64), indices.astype(np.int64), indptr.astype(np.int64)), shape=shape)


class _Corrupt(Exception):
    """A cache file that is not a valid cache (internal)."""


def _save_npz(tmp: str | Path, **arrays: np.ndarray) -> None:
    with open(tmp, "wb") as f:
        np.savez(f, **arrays)


def _first_line(e: BaseException) -> str:
    return (str(e).strip().splitlines() or [type(e).__name__])[0]
