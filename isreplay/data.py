"""Typed containers for trial histories.

A :class:`TrialBatch` holds ``n`` trials of possibly different lengths as flat
(ragged) arrays with offsets, so that per-step work is one vectorised operation over
all steps of all trials. Derived views (per-trial returns, per-trial
observation-action counts, padded ``[n, T]`` arrays for recursions over time) are
computed once and cached on the batch.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from functools import cached_property
from typing import Sequence

import numpy as np
import scipy.sparse as sp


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
        return self.rewards.sum(axis=0)


@dataclass(frozen=True, eq=False)
class TrialBatch:
    """A batch of trials stored as flat arrays.

    Attributes:
      observations: ``(N,)`` int64 for discrete observation spaces, or ``(N, d)``
        float64 for continuous ones, where ``N`` is the total number of steps.
      actions: ``(N,)`` int64.
      rewards: ``(N, K)`` float64, one column per reward source.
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
        """
        if not self.is_discrete:
            raise ValueError("observation-action counts need a discrete observation space")
        cols = self.observations * self.n_actions + self.actions
        data = np.ones(self.n_steps_total)
        shape = (self.n_trials, self.n_observations * self.n_actions)
        m = sp.csr_matrix((data, (self.trial_index, cols)), shape=shape)
        m.sum_duplicates()
        return m

    @cached_property
    def counts_dense(self) -> np.ndarray:
        """:attr:`counts` as a dense ``(n, X * A)`` array (cached)."""
        return self.counts.toarray()

    def counts_matrix(self, dense_max_columns: int = 64):
        """:attr:`counts`, as a dense array when it has few columns (faster products)."""
        if self.n_observations * self.n_actions <= dense_max_columns:
            return self.counts_dense
        return self.counts

    @cached_property
    def padded(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """``(obs [n, T, ...], actions [n, T], mask [n, T])`` padded to the longest trial.

        Padding steps have observation 0, action 0 and mask False.
        """
        n, t_max = self.n_trials, int(self.lengths.max(initial=0))
        pos = np.arange(self.n_steps_total) - np.repeat(self.offsets[:-1], self.lengths)
        mask = np.zeros((n, t_max), dtype=bool)
        mask[self.trial_index, pos] = True
        obs = np.zeros((n, t_max) + self.observations.shape[1:], dtype=self.observations.dtype)
        obs[self.trial_index, pos] = self.observations
        act = np.zeros((n, t_max), dtype=np.int64)
        act[self.trial_index, pos] = self.actions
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
        """Yield ``(start, sub_batch)`` for consecutive chunks of at most ``size`` trials."""
        if size >= self.n_trials:  # one chunk: the batch itself, with its cached views
            yield 0, self
            return
        for start in range(0, self.n_trials, size):
            yield start, self.subset(slice(start, min(start + size, self.n_trials)))


def segment_sum(values: np.ndarray, offsets: np.ndarray) -> np.ndarray:
    """Sum ``values`` (``(N, ...)``) over the segments given by ``offsets`` (empty ones give 0)."""
    n = len(offsets) - 1
    out = np.zeros((n,) + values.shape[1:], dtype=np.result_type(values.dtype, np.float64))
    lengths = np.diff(offsets)
    nonempty = lengths > 0
    if nonempty.any():
        out[nonempty] = np.add.reduceat(values, offsets[:-1][nonempty], axis=0)
    return out


def segment_cumsum(values: np.ndarray, offsets: np.ndarray) -> np.ndarray:
    """Running sums of ``values`` (``(N, ...)``) within each segment given by ``offsets``.

    Entry ``s`` of segment ``i`` is Σ of ``values[offsets[i] : s + 1]``. ``-inf`` entries
    (log-probabilities of impossible steps) make the rest of their segment ``-inf``,
    never ``nan``.
    """
    v = np.asarray(values, dtype=np.float64)
    lengths = np.diff(offsets)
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
