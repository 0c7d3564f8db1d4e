"""Typed containers for trial histories.

A :class:`TrialBatch` holds ``n`` trials of possibly different lengths as flat
(ragged) arrays with offsets, so that per-step work is one vectorised operation over
all steps of all trials. Derived views (per-trial returns, per-trial
observation-action counts, padded ``[n, T]`` arrays for recursions over time) are
computed once and cached on the batch.

Memory (issue 15): a batch read from a store is compact (``Store.load``):
observations and actions in the smallest signed integer type that holds them, rewards
in float32 where every reward is exactly a float32 (float64 where needed), and every
sum over them is taken in float64. Consecutive chunks of a batch (:meth:`TrialBatch.chunks`)
are built once and kept, so their cached views (the count statistics above all) serve
every later call; a chunk's counts are rows of its batch's counts, never a copy.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from functools import cached_property
from typing import Sequence

import numpy as np
import scipy.sparse as sp

#: Count matrices with at most this many columns are held dense (faster products).
DENSE_MAX_COLUMNS = 64
#: Steps per block when counting N_h(x, a): bounds the scratch memory of a count
#: (three int64 arrays of this length).
COUNT_BLOCK_STEPS = 1 << 20


@dataclass(frozen=True)
class Trial:
    """One trial history: T observations, T actions and a ``[T, K]`` reward array."""

    observations: np.ndarray
    actions: np.ndarray
    rewards: np.ndarray
    seed: int | None = None
    behavior_logp: np.ndarray | None = None

    @property
    def n_steps(self) -> int:
        return int(len(self.actions))

    @property
    def returns(self) -> np.ndarray:
        return np.asarray(self.rewards).sum(axis=0, dtype=np.float64)


@dataclass(frozen=True, eq=False)
class TrialBatch:
    """A batch of trials stored as flat arrays.

    Attributes:
      observations: ``(N,)`` integers for discrete observation spaces (int64, or the
        smallest signed type that holds them, :func:`smallest_int_dtype`, as a loaded
        store has them), or ``(N, d)`` float64 for continuous ones, where ``N`` is the
        total number of steps.
      actions: ``(N,)`` integers (int64, or the smallest signed type).
      rewards: ``(N, K)`` float64, or float32 when every reward is exactly a float32
        (:func:`compact_rewards`); sums over them are taken in float64.
      offsets: ``(n + 1,)`` int64; trial ``i`` covers steps ``offsets[i]:offsets[i+1]``.
      n_observations: size of a discrete observation space (``None`` if continuous).
      n_actions: size of the action space.
      sources: reward-source names, one per column of ``rewards``.
    """

    observations: np.ndarray
    actions: np.ndarray
    rewards: np.ndarray
    offsets: np.ndarray
    n_actions: int
    n_observations: int | None = None
    sources: tuple[str, ...] = ("reward",)
    _returns: np.ndarray | None = field(default=None, repr=False)
    #: ``(batch, start, stop)`` when this batch is trials ``start:stop`` of ``batch``, made
    #: by :meth:`chunks`: its count statistics are then rows of that batch's.
    _origin: "tuple[TrialBatch, int, int] | None" = field(default=None, repr=False)

    # ------------------------------------------------------------------ building
    @classmethod
    def from_trials(
        cls,
        trials: Sequence[Trial],
        n_actions: int,
        n_observations: int | None = None,
        sources: Sequence[str] = ("reward",),
    ) -> "TrialBatch":
        lengths = np.array([t.n_steps for t in trials], dtype=np.int64)
        offsets = np.concatenate([[0], np.cumsum(lengths)]).astype(np.int64)
        k = len(sources)
        if trials:
            obs = np.concatenate([np.asarray(t.observations) for t in trials])
            act = np.concatenate([np.asarray(t.actions, dtype=np.int64) for t in trials])
            rew = np.concatenate([np.asarray(t.rewards, dtype=np.float64).reshape(-1, k) for t in trials])
        else:
            obs = np.zeros(0, dtype=np.int64)
            act = np.zeros(0, dtype=np.int64)
            rew = np.zeros((0, k))
        if n_observations is not None:
            obs = obs.astype(np.int64)
        else:
            obs = obs.astype(np.float64)
        return cls(obs, act, rew, offsets, n_actions, n_observations, tuple(sources))

    # ------------------------------------------------------------------ shape
    @property
    def n_trials(self) -> int:
        return len(self.offsets) - 1

    @property
    def n_steps_total(self) -> int:
        return int(self.offsets[-1])

    @cached_property
    def lengths(self) -> np.ndarray:
        return np.diff(self.offsets)

    @cached_property
    def trial_index(self) -> np.ndarray:
        """``(N,)`` index of the trial each step belongs to."""
        return np.repeat(np.arange(self.n_trials), self.lengths)

    @property
    def is_discrete(self) -> bool:
        return self.n_observations is not None

    # ------------------------------------------------------------------ views
    @cached_property
    def returns(self) -> np.ndarray:
        """``(n, K)`` per-trial returns (sum of each source's rewards)."""
        if self._returns is not None:
            return self._returns
        return segment_sum(self.rewards, self.offsets)

    @cached_property
    def counts(self) -> sp.csr_matrix:
        """Sparse ``(n, X * A)`` matrix of N_h(x, a), the visits of each pair per trial.

        Column ``x * A + a``. These are the sufficient statistics of a reactive
        tabular policy's likelihood: log A(h, π) = Σ_{x,a} N_h(x, a) log π(x, a).
        Built in blocks of at most :data:`COUNT_BLOCK_STEPS` steps (bounded scratch
        memory); a chunk from :meth:`chunks` takes its rows of its batch's matrix.
        """
        self._need_discrete()
        if self._origin is not None:
            parent, start, stop = self._origin
            return parent.counts[start:stop]
        return counts_csr(self.observations, self.actions, self.offsets, self.n_observations, self.n_actions)

    @cached_property
    def counts_dense(self) -> np.ndarray:
        """:attr:`counts` as a dense ``(n, X * A)`` float64 array (cached).

        Built directly (blockwise ``bincount``), or from :attr:`counts` when that is
        already known; a chunk from :meth:`chunks` holds a view of its batch's rows.
        """
        self._need_discrete()
        if self._origin is not None:
            parent, start, stop = self._origin
            return parent.counts_dense[start:stop]
        if "counts" in self.__dict__:
            return self.__dict__["counts"].toarray()
        return counts_dense(self.observations, self.actions, self.offsets, self.n_observations, self.n_actions)

    @cached_property
    def cells(self) -> np.ndarray | None:
        """``(N,)`` int64 ``x * A + a`` of each step (the flat index of its (observation,
        action) pair in a row-major ``[X, A]`` table), or ``None`` unless every
        observation and action is in range (cached; :meth:`TabularPolicy.prefix_log_likelihood`)."""
        self._need_discrete()
        obs, act = self.observations, self.actions
        if len(obs) and (obs.min() < 0 or obs.max() >= self.n_observations or act.min() < 0
                         or act.max() >= self.n_actions):
            return None
        cells = obs.astype(np.int64) * self.n_actions + act
        cells.setflags(write=False)
        return cells

    def counts_matrix(self, dense_max_columns: int = DENSE_MAX_COLUMNS):
        """:attr:`counts`, as a dense array when it has few columns (faster products)."""
        if self.n_observations * self.n_actions <= dense_max_columns:
            return self.counts_dense
        return self.counts

    def known_counts(self) -> "np.ndarray | sp.csr_matrix | None":
        """The count statistics this batch has computed or adopted (the dense array when
        it has few columns, else the sparse matrix), or None: what a cache can save."""
        if not self.is_discrete:
            return None
        name = "counts_dense" if self.n_observations * self.n_actions <= DENSE_MAX_COLUMNS else "counts"
        return self.__dict__.get(name)

    def adopt_counts(self, counts: "np.ndarray | sp.csr_matrix") -> None:
        """Take ``counts`` (read from a cache keyed on these very trials) as this batch's
        :attr:`counts_dense` or :attr:`counts`, after checking its shape and that each
        row sums to its trial's length; a :class:`ValueError` says what does not fit."""
        self._need_discrete()
        shape = (self.n_trials, self.n_observations * self.n_actions)
        if counts.shape != shape:
            raise ValueError(f"counts have shape {list(counts.shape)}, expected {list(shape)}")
        rows = np.asarray(counts.sum(axis=1)).ravel()
        if not np.array_equal(rows, self.lengths):
            raise ValueError("the counts do not sum to the trials' lengths")
        if sp.issparse(counts):
            self.__dict__["counts"] = sp.csr_matrix(counts, dtype=np.float64)
        else:
            self.__dict__["counts_dense"] = np.asarray(counts, dtype=np.float64)

    def _need_discrete(self) -> None:
        if not self.is_discrete:
            raise ValueError("observation-action counts need a discrete observation space")

    @cached_property
    def padded(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """``(obs [n, T, ...], actions [n, T], mask [n, T])`` padded to the longest trial.

        Padding steps have observation 0, action 0 and mask False; discrete
        observations and actions are int64.
        """
        n, t_max = self.n_trials, int(self.lengths.max(initial=0))
        pos = np.arange(self.n_steps_total) - np.repeat(self.offsets[:-1], self.lengths)
        rows = np.repeat(np.arange(n), self.lengths)  # not self.trial_index: no [N] array kept
        mask = np.zeros((n, t_max), dtype=bool)
        mask[rows, pos] = True
        # int64 whatever the stored type (compact batches): consumers do index arithmetic
        obs_dtype = np.int64 if self.is_discrete else self.observations.dtype
        obs = np.zeros((n, t_max) + self.observations.shape[1:], dtype=obs_dtype)
        obs[rows, pos] = self.observations
        act = np.zeros((n, t_max), dtype=np.int64)
        act[rows, pos] = self.actions
        return obs, act, mask

    def trial(self, i: int) -> Trial:
        s, e = self.offsets[i], self.offsets[i + 1]
        return Trial(self.observations[s:e], self.actions[s:e], self.rewards[s:e])

    def subset(self, index: np.ndarray | slice) -> "TrialBatch":
        """The trials selected by ``index`` (a slice, integer or boolean array)."""
        idx = np.arange(self.n_trials)[index]
        if isinstance(index, slice) and (index.step in (None, 1)) and len(idx):
            s, e = self.offsets[idx[0]], self.offsets[idx[-1] + 1]
            offsets = self.offsets[idx[0] : idx[-1] + 2] - s
            steps = slice(s, e)
            return TrialBatch(
                self.observations[steps], self.actions[steps], self.rewards[steps], offsets,
                self.n_actions, self.n_observations, self.sources,
                None if self._returns is None else self._returns[idx],
            )
        steps, offsets = gather_steps(self.offsets, idx)
        return TrialBatch(
            self.observations[steps], self.actions[steps], self.rewards[steps], offsets,
            self.n_actions, self.n_observations, self.sources,
            None if self._returns is None else self._returns[idx],
        )

    def chunks(self, size: int):
        """Yield ``(start, sub_batch)`` for consecutive chunks of at most ``size`` trials.

        The sub-batches are built once per ``size`` and kept: their cached views (count
        statistics, padded arrays) serve every later call, so a pass over the chunks
        costs the same on the second call as on one batch of that size. Their counts
        are rows of this batch's counts (no copy).
        """
        if size >= self.n_trials:  # one chunk: the batch itself, with its cached views
            yield 0, self
            return
        cache = self.__dict__.setdefault("_chunk_cache", {})
        if size not in cache:
            cache[size] = tuple(
                (start, self._chunk(start, min(start + size, self.n_trials))) for start in range(0, self.n_trials, size)
            )
        yield from cache[size]

    def _chunk(self, start: int, stop: int) -> "TrialBatch":
        s, e = int(self.offsets[start]), int(self.offsets[stop])
        return TrialBatch(
            self.observations[s:e], self.actions[s:e], self.rewards[s:e], self.offsets[start : stop + 1] - s,
            self.n_actions, self.n_observations, self.sources,
            None if self._returns is None else self._returns[start:stop], (self, start, stop),
        )


def smallest_int_dtype(n_values: int) -> np.dtype:
    """The smallest signed integer type holding 0 .. ``n_values`` − 1."""
    for dt in (np.int8, np.int16, np.int32):
        if n_values - 1 <= np.iinfo(dt).max:
            return np.dtype(dt)
    return np.dtype(np.int64)


def compact_rewards(rewards: np.ndarray) -> np.ndarray:
    """``rewards`` as float32 when each is exactly a float32 (0/1 rewards, small
    integers, halves), else as float64: exact either way."""
    r = np.asarray(rewards)
    if r.dtype == np.float32:
        return r
    r = r.astype(np.float64, copy=False)
    low = r.astype(np.float32)
    if np.array_equal(low, r):
        return low
    return r


def _count_blocks(offsets: np.ndarray, budget: int | None = None):
    """``(first, last)`` trial ranges of consecutive blocks of at most ``budget`` steps
    (default :data:`COUNT_BLOCK_STEPS`; a trial longer than that is a block of its own)."""
    budget = COUNT_BLOCK_STEPS if budget is None else budget
    n = len(offsets) - 1
    first = 0
    while first < n:
        last = int(np.searchsorted(offsets, offsets[first] + budget, side="right")) - 1
        last = min(n, max(last, first + 1))
        yield first, last
        first = last


def _block_keys(observations, actions, offsets, first, last, n_actions, n_cols) -> np.ndarray:
    """``row * n_cols + x * A + a`` for every step of trials ``first:last`` (int64)."""
    s, e = int(offsets[first]), int(offsets[last])
    rows = np.repeat(np.arange(last - first, dtype=np.int64), np.diff(offsets[first : last + 1]))
    cols = observations[s:e].astype(np.int64) * n_actions + actions[s:e]
    return rows * n_cols + cols


def counts_dense(observations, actions, offsets, n_observations: int, n_actions: int) -> np.ndarray:
    """``(n, X * A)`` float64 N_h(x, a), column ``x * A + a``, by blockwise ``bincount``."""
    n, n_cols = len(offsets) - 1, n_observations * n_actions
    out = np.empty((n, n_cols))
    for first, last in _count_blocks(offsets):
        keys = _block_keys(observations, actions, offsets, first, last, n_actions, n_cols)
        out[first:last] = np.bincount(keys, minlength=(last - first) * n_cols).reshape(last - first, n_cols)
    return out


def counts_csr(observations, actions, offsets, n_observations: int, n_actions: int) -> sp.csr_matrix:
    """N_h(x, a) as a sparse ``(n, X * A)`` CSR matrix (sorted indices, float64 data),
    built block by block."""
    n, n_cols = len(offsets) - 1, n_observations * n_actions
    indptr = [np.zeros(1, dtype=np.int64)]
    indices, data = [], []
    nnz = 0
    for first, last in _count_blocks(offsets):
        keys = _block_keys(observations, actions, offsets, first, last, n_actions, n_cols)
        rows = last - first
        if rows * n_cols <= 8 * max(1, len(keys)):
            full = np.bincount(keys, minlength=rows * n_cols)
            present = np.flatnonzero(full)
            values = full[present]
        else:
            present, values = np.unique(keys, return_counts=True)
        r = present // n_cols
        indices.append(present - r * n_cols)
        data.append(values.astype(np.float64))
        indptr.append(nnz + np.cumsum(np.bincount(r, minlength=rows)))
        nnz += len(present)
    idx_dtype = np.int32 if max(nnz, n_cols) < np.iinfo(np.int32).max else np.int64
    return sp.csr_matrix(
        (np.concatenate(data) if data else np.zeros(0), np.concatenate(indices).astype(idx_dtype) if indices
         else np.zeros(0, idx_dtype), np.concatenate(indptr).astype(idx_dtype)),
        shape=(n, n_cols),
    )


def segment_sum(values: np.ndarray, offsets: np.ndarray) -> np.ndarray:
    """Sum ``values`` (``(N, ...)``) over the segments given by ``offsets`` (empty ones give 0)."""
    n = len(offsets) - 1
    out = np.zeros((n,) + values.shape[1:], dtype=np.result_type(values.dtype, np.float64))
    lengths = np.diff(offsets)
    nonempty = lengths > 0
    if nonempty.any():  # summed in float64 whatever the values' type (compact rewards)
        out[nonempty] = np.add.reduceat(values, offsets[:-1][nonempty], axis=0, dtype=out.dtype)
    return out


def segment_cumsum(values: np.ndarray, offsets: np.ndarray) -> np.ndarray:
    """Running sums of ``values`` (``(N, ...)``) within each segment given by ``offsets``.

    Entry ``s`` of segment ``i`` is Σ of ``values[offsets[i] : s + 1]``. ``-inf`` entries
    (log-probabilities of impossible steps) make the rest of their segment ``-inf``,
    never ``nan``.
    """
    v = np.asarray(values, dtype=np.float64)
    lengths = np.diff(offsets)
    if len(v):
        cs = np.cumsum(v, axis=0)
        if np.isfinite(cs[-1]).all():  # no -inf entry (nor +inf, nan): the same numbers, two passes fewer
            first = offsets[:-1] - 1  # the last step before each trial (-1: none)
            before = cs[np.maximum(first, 0)]
            before[first < 0] = 0.0
            return cs - np.repeat(before, lengths, axis=0)
    start = np.repeat(offsets[:-1], lengths)
    neg = np.isneginf(v)
    cs = np.cumsum(np.where(neg, 0.0, v), axis=0)
    before = np.concatenate([np.zeros((1,) + v.shape[1:]), cs])[start]
    out = cs - before
    if neg.any():
        hits = np.cumsum(neg, axis=0)
        hits_before = np.concatenate([np.zeros((1,) + v.shape[1:], dtype=hits.dtype), hits])[start]
        out[hits - hits_before > 0] = -np.inf
    return out


def gather_steps(offsets: np.ndarray, index: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Step indices of the trials ``index`` and the new offsets of those trials, vectorised."""
    lengths = np.diff(offsets)[index]
    new_offsets = np.concatenate([[0], np.cumsum(lengths)]).astype(np.int64)
    steps = np.repeat(offsets[:-1][index] - new_offsets[:-1], lengths) + np.arange(new_offsets[-1])
    return steps, new_offsets


class TrialIds(Sequence):
    """Trial names held as one Arrow string array: no Python object per trial.

    A read-only sequence of ``str`` (indexing, iteration, ``len``, ``list``, ``set``,
    ``numpy.asarray`` as an object array), as :attr:`ReplayData.trial_ids` is read.
    """

    def __init__(self, values) -> None:
        import pyarrow as pa

        if isinstance(values, pa.ChunkedArray):
            values = values.combine_chunks() if values.num_chunks != 1 else values.chunk(0)
        if not isinstance(values, pa.Array):
            values = pa.array(list(values), pa.string())
        self._values = values

    @property
    def arrow(self):
        """The ids as a ``pyarrow`` string array."""
        return self._values

    def __len__(self) -> int:
        return len(self._values)

    def __getitem__(self, index):
        if isinstance(index, slice):
            return TrialIds(self._values[index])
        i = int(index)
        if i < 0:
            i += len(self._values)
        if not 0 <= i < len(self._values):
            raise IndexError(f"trial index {index} out of range for {len(self._values)} trials")
        return self._values[i].as_py()

    def __iter__(self):
        return iter(self._values.to_pylist())

    def __array__(self, dtype=None, copy=None):
        out = np.array(self._values.to_pylist(), dtype=object)
        return out if dtype is None else out.astype(dtype)

    def __eq__(self, other) -> bool:
        try:
            return len(self) == len(other) and list(self) == list(other)
        except TypeError:
            return NotImplemented

    __hash__ = None

    def __repr__(self) -> str:
        return f"TrialIds({len(self)} trials)"
