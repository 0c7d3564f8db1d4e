"""Mixture ("balance heuristic") importance-sampling estimators (thesis §2.4).

For a target π and trials hⁱ gathered under behaviour policies πⁱ (one per trial,
repeats allowed), with w(hⁱ) = A(hⁱ, π) / p̄(hⁱ) and
p̄(h) = (1/n) Σ_j A(h, πʲ) the mixture density of the agent's factor:

* unnormalised, thesis eq. 2.1:  Σᵢ Rⁱ p(hⁱ|π) / Σⱼ p(hⁱ|πʲ)  =  (1/n) Σᵢ wⁱ Rⁱ
* normalised,   thesis eq. 2.2:  Σᵢ wⁱ Rⁱ / Σᵢ wⁱ

The world's factor W(h) cancels in every ratio (§2.4.1), so only log A is needed.
All weight math is in log space. The mixture log-densities log p̄(hⁱ) do not depend
on the target: :func:`mixture_log_density` computes them once and
:class:`ReplayData` caches them for every target.

Sums over trials are kept as :class:`WeightSums`, a chunk's largest log-weight and
the sums scaled by it, which combine associatively across chunks (streaming, or a
cluster's partial results) without changing the math; :class:`GradSums` does the same
for the gradient of the estimate. A part of a store (one trial file) gives exact partial
sums when its :class:`ReplayData` carries the whole store's policy multiplicities
(``mixture_counts``): :meth:`MixtureEstimator.weight_sums` and :func:`grad_sums` of the
parts, combined, equal those of the whole.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from functools import cached_property
from typing import Sequence

import numpy as np

from isreplay.data import TrialBatch
from isreplay.errors import EstimationError, PolicyError
from isreplay.policies.base import Policy, support_of

#: trials per chunk when summing weights; bounds the memory of one pass.
DEFAULT_CHUNK_TRIALS = 65_536
#: largest block of (trial, behaviour policy) log-likelihoods held at once; blocks of a
#: few million doubles stay in cache-friendly sizes and bound memory.
DEFAULT_BLOCK_ELEMENTS = 2_000_000

#: An estimate "rests on a handful of trials" when its effective sample size is below
#: LOW_ESS, or below LOW_ESS_FRACTION of the trials, or when one trial carries more
#: than MAX_WEIGHT_SHARE of the normalised weight, or when a source's weighted returns
#: rest on an effective sample size below LOW_ESS (:meth:`WeightSums.return_ess`;
#: :meth:`Estimate.low_ess_rules`).
LOW_ESS = 10.0
LOW_ESS_FRACTION = 0.01
MAX_WEIGHT_SHARE = 0.5


# --------------------------------------------------------------------------- math
def mixture_log_density(
    log_lik: np.ndarray, multiplicity: np.ndarray | None = None, n: int | None = None
) -> np.ndarray:
    """log p̄(hⁱ) = logsumexp_j [log A(hⁱ, πʲ) + log c_j] − log n  (thesis §2.4.2, §2.5).

    Args:
      log_lik: ``[n_trials, P]`` log A of each trial under each distinct behaviour policy.
      multiplicity: ``[P]`` how many trials each distinct policy produced (default 1).
      n: total number of trials in the mixture (default Σ c_j).
    """
    c = np.ones(log_lik.shape[1]) if multiplicity is None else np.asarray(multiplicity, float)
    n = c.sum() if n is None else n
    with np.errstate(divide="ignore"):
        return logsumexp_rows(log_lik + np.log(c)[None, :]) - np.log(n)


def logsumexp_rows(a: np.ndarray) -> np.ndarray:
    """log Σ_j exp(a[i, j]) per row, overwriting ``a`` (a fast, stable logsumexp).

    Rows that are all ``-inf`` give ``-inf``.
    """
    if a.shape[1] == 0:
        return np.full(a.shape[0], -np.inf)
    m = a.max(axis=1)
    safe = np.where(np.isfinite(m), m, 0.0)
    a -= safe[:, None]
    np.exp(a, out=a)
    with np.errstate(divide="ignore"):
        return np.log(a.sum(axis=1)) + safe


def column_sums(log_w: np.ndarray, returns: np.ndarray, second_order: bool = True):
    """The sums of :class:`WeightSums` for every column of ``log_w`` ``[n, P]`` at once:
    ``m`` [P] (the column maxima), ``s0``, ``s2`` [P] and ``s1``, ``s2r``, ``s2rr``,
    ``s1abs`` [P, K] (``second_order=False``: only ``m, s0, s1, s2``, what the estimates
    and Σ w̃² need). A column of ``-inf`` gives m = −inf and zero sums (as
    :meth:`WeightSums.from_log_weights`); NaN log-weights give NaN sums.

    The columns are laid out as rows (``[P, n]``, contiguous) so that each sum over
    trials is numpy's pairwise sum of one row, as in the one-column code."""
    lw = np.ascontiguousarray(np.asarray(log_w, float).T)
    n_pol, n_sources = lw.shape[0], returns.shape[1]
    if lw.shape[1] == 0:
        z = np.zeros((n_pol, n_sources))
        out = (np.full(n_pol, -np.inf), np.zeros(n_pol), z, np.zeros(n_pol), z, z, z)
        return out if second_order else out[:4]
    m = lw.max(axis=1)
    dead = m == -np.inf
    e = np.exp(lw - np.where(dead, 0.0, m)[:, None])
    e2 = e * e
    r = np.asarray(returns, float)
    if not second_order:
        return m, e.sum(axis=1), e @ r, e2.sum(axis=1)
    return m, e.sum(axis=1), e @ r, e2.sum(axis=1), e2 @ r, e2 @ (r**2), e @ np.abs(r)


@dataclass(frozen=True)
class WeightSums:
    """Sufficient sums of importance weights over a set of trials, scaled by exp(−m).

    With lw the log-weights, m = max lw, e = exp(lw − m), R the ``[n, K]`` returns:
    s0 = Σ e, s1 = Σ e R, s2 = Σ e², s2r = Σ e² R, s2rr = Σ e² R², n = trial count,
    s1abs = Σ e |R| (for the return-weighted effective sample size).
    :meth:`combine` merges two chunks exactly (rescaling to the larger m).
    """

    m: float
    s0: float
    s1: np.ndarray
    s2: float
    s2r: np.ndarray
    s2rr: np.ndarray
    n: int
    s1abs: np.ndarray | None = None

    @classmethod
    def empty(cls, n_sources: int) -> "WeightSums":
        z = np.zeros(n_sources)
        return cls(-np.inf, 0.0, z, 0.0, z, z, 0, z)

    @classmethod
    def from_log_weights(cls, log_w: np.ndarray, returns: np.ndarray) -> "WeightSums":
        n_sources = returns.shape[1]
        if len(log_w) == 0:
            return cls.empty(n_sources)
        m = float(np.max(log_w))
        if m == -np.inf:
            z = np.zeros(n_sources)
            return cls(-np.inf, 0.0, z, 0.0, z, z, len(log_w), z)
        e = np.exp(log_w - m)
        e2 = e * e
        return cls(m, float(e.sum()), e @ returns, float(e2.sum()), e2 @ returns, e2 @ (returns**2), len(log_w),
                   e @ np.abs(returns))

    @classmethod
    def from_log_weight_columns(cls, log_w: np.ndarray, returns: np.ndarray) -> list["WeightSums"]:
        """:meth:`from_log_weights` of every column of ``log_w`` ``[n, P]`` (one target
        policy per column), computed for all columns at once (:func:`column_sums`)."""
        m, s0, s1, s2, s2r, s2rr, s1abs = column_sums(log_w, returns)
        n = log_w.shape[0]
        return [cls(float(m[j]), float(s0[j]), s1[j], float(s2[j]), s2r[j], s2rr[j], n, s1abs[j])
                for j in range(log_w.shape[1])]

    def combine(self, other: "WeightSums") -> "WeightSums":
        if other.m == -np.inf:
            return WeightSums(self.m, self.s0, self.s1, self.s2, self.s2r, self.s2rr, self.n + other.n, self.s1abs)
        if self.m == -np.inf:
            return WeightSums(other.m, other.s0, other.s1, other.s2, other.s2r, other.s2rr, self.n + other.n,
                              other.s1abs)
        m = max(self.m, other.m)
        a, b = np.exp(self.m - m), np.exp(other.m - m)
        a2, b2 = a * a, b * b
        return WeightSums(
            m,
            a * self.s0 + b * other.s0,
            a * self.s1 + b * other.s1,
            a2 * self.s2 + b2 * other.s2,
            a2 * self.s2r + b2 * other.s2r,
            a2 * self.s2rr + b2 * other.s2rr,
            self.n + other.n,
            None if self.s1abs is None or other.s1abs is None else a * self.s1abs + b * other.s1abs,
        )

    # ----------------------------------------------------------------- results
    @property
    def degenerate(self) -> bool:
        """True when every weight is zero (the target cannot produce any trial)."""
        return self.m == -np.inf or self.s0 == 0.0

    def normalized(self) -> np.ndarray:
        """Thesis eq. 2.2: Σ w R / Σ w."""
        return self.s1 / self.s0

    def unnormalized(self) -> np.ndarray:
        """Thesis eq. 2.1: (1/n) Σ w R, with w = A(h, π)/p̄(h)."""
        if self.m == -np.inf:
            return np.zeros_like(self.s1)
        return np.exp(self.m) * self.s1 / self.n

    def sum_sq_normalized(self) -> float:
        """Σ (w̃ⁱ)² of the normalised weights w̃ = w / Σ w (thesis §3.3 variance proxy)."""
        return self.s2 / self.s0**2

    def ess(self) -> float:
        """Effective sample size (Σ w)² / Σ w² (the same for both estimators)."""
        return self.s0**2 / self.s2

    def return_ess(self) -> np.ndarray:
        """Per source, the effective sample size of eq. 2.2's numerator Σ w R:
        (Σ w |R|)² / Σ w² R² (``nan`` where every weighted return is zero). It is small
        when a few trials carry the weighted returns even if the weights themselves are
        spread, e.g. a rare success that the target reaches by other paths."""
        if self.s1abs is None:
            return np.full_like(self.s1, np.nan)
        with np.errstate(divide="ignore", invalid="ignore"):
            return np.where(self.s2rr > 0, self.s1abs**2 / np.where(self.s2rr > 0, self.s2rr, 1.0), np.nan)

    def max_weight_share(self) -> float:
        """max w̃ = max w / Σ w, the largest normalised weight: the scaled weights are
        e = exp(lw − m) with m the largest log-weight, so the largest e is 1 and its
        share is 1 / s0 (:meth:`combine` rescales to the larger m and keeps this)."""
        return 1.0 / self.s0

    def sum_sq_unnormalized(self) -> float:
        """Σ (wⁱ / n)²: the squared weights eq. 2.1 applies to the returns."""
        return float(np.exp(2 * self.m) * self.s2 / self.n**2) if self.m > -np.inf else 0.0

    def stderr_normalized(self) -> np.ndarray:
        """Delta-method standard error √(Σ w̃² (R − R̂)²) of eq. 2.2."""
        mu = self.normalized()
        var = (self.s2rr - 2 * mu * self.s2r + mu**2 * self.s2) / self.s0**2
        return np.sqrt(np.maximum(var, 0.0))

    def stderr_unnormalized(self) -> np.ndarray:
        """Sample standard error of the mean of the terms wⁱ Rⁱ (eq. 2.1)."""
        if self.n < 2 or self.m == -np.inf:
            return np.zeros_like(self.s1)
        mean = self.unnormalized()
        sq = np.exp(2 * self.m) * self.s2rr / self.n
        var = (sq - mean**2) * self.n / (self.n - 1)
        return np.sqrt(np.maximum(var, 0.0) / self.n)


# --------------------------------------------------------------------------- data
@dataclass(eq=False)
class ReplayData:
    """Logged trials with what is known of their behaviour policies.

    Attributes:
      batch: the trials.
      policies: the distinct behaviour policies; ``None`` where a policy is known only
        through logged per-step log-probabilities.
      policy_index: ``[n]`` index into ``policies`` of each trial's behaviour policy.
      logged_logp: ``[n]`` Σ_t of the logged behaviour log-probabilities of each trial
        (``nan`` where not logged), or ``None``.
      policy_ids: optional names of the policies (e.g. the store's ``policy_id``).
      trial_ids: optional names of the trials (a sequence of ``str``; a store's load
        gives a :class:`~isreplay.data.TrialIds`, one Arrow array).
      mixture_counts: optional ``[P]`` number of trials each policy produced in the
        whole mixture, when these trials are a part of it (one file of a store): the
        denominators p̄(hⁱ) are then the whole mixture's, so the partial sums of the
        parts combine into the whole's. Default: counted from ``policy_index``.
    """

    batch: TrialBatch
    policies: Sequence[Policy | None]
    policy_index: np.ndarray
    logged_logp: np.ndarray | None = None
    policy_ids: Sequence[str] | None = None
    trial_ids: Sequence[str] | None = None
    chunk_policies: int | None = None
    mixture_counts: np.ndarray | None = None
    _log_density: np.ndarray | None = field(default=None, repr=False)
    _returns_ok: bool = field(default=False, repr=False)
    #: the learning loop's :class:`StoredWeights` of these very trials and policies, if any
    _stored_weights: "StoredWeights | None" = field(default=None, repr=False)

    def __post_init__(self) -> None:
        self.policy_index = np.asarray(self.policy_index, dtype=np.int64)
        if self.policy_index.shape != (self.batch.n_trials,):
            raise EstimationError(
                f"policy_index has shape {self.policy_index.shape}, expected ({self.batch.n_trials},)"
            )
        if len(self.policy_index) and (self.policy_index.min() < 0 or self.policy_index.max() >= len(self.policies)):
            raise EstimationError("policy_index refers to a policy that is not given")
        for j in self.propensity_policy_indices:
            bad = (self.policy_index == j) & ~self._has_logged
            if bad.any():
                i = int(np.argmax(bad))
                raise EstimationError(
                    f"trial {i} has a behaviour policy with no spec and no logged log-probabilities"
                )
        if self.mixture_counts is not None:
            c = np.asarray(self.mixture_counts)
            if c.shape != (len(self.policies),) or c.dtype.kind not in "iu" or (c < 0).any():
                raise EstimationError(
                    f"mixture_counts must be {len(self.policies)} non-negative integers (one per policy), "
                    f"got {c.dtype} {list(c.shape)}"
                )
            self.mixture_counts = c.astype(np.int64)
            own = np.bincount(self.policy_index, minlength=len(self.policies))
            if (own > self.mixture_counts).any():
                j = int(np.argmax(own > self.mixture_counts))
                raise EstimationError(
                    f"policy {j} has {int(own[j])} trial(s) here but mixture_counts gives it {int(self.mixture_counts[j])}"
                )

    @property
    def n_trials(self) -> int:
        return self.batch.n_trials

    @property
    def _has_logged(self) -> np.ndarray:
        if self.logged_logp is None:
            return np.zeros(self.n_trials, dtype=bool)
        return ~np.isnan(self.logged_logp)

    @property
    def propensity_policy_indices(self) -> list[int]:
        return [j for j, p in enumerate(self.policies) if p is None]

    @cached_property
    def propensity_trials(self) -> np.ndarray:
        """Boolean ``[n]``: trials weighted by their own logged propensities only."""
        spec_known = np.array([p is not None for p in self.policies], dtype=bool)
        return ~spec_known[self.policy_index] if len(self.policies) else np.zeros(0, bool)

    @property
    def log_density(self) -> np.ndarray:
        """``[n]`` log of each trial's importance-sampling denominator (cached).

        For trials whose behaviour policy has a spec: the balance-heuristic mixture
        log p̄(hⁱ) over all such trials' policies (eq. 2.1's denominator / n). For
        trials known only through logged propensities: their own logged
        log-probability (a per-trial weight). The combination stays unbiased: each
        group's terms have expectation R(π) per trial.
        """
        self.check_returns()
        if self._log_density is None:
            self._log_density = compute_log_density(self)
        return self._log_density

    def check_returns(self) -> None:
        """Raise :class:`EstimationError` unless every trial's return is finite.

        A weight of 0 times an infinite return is NaN, and an infinite return makes
        every estimate infinite: neither is a number to report. Checked once.
        """
        if self._returns_ok:
            return
        finite = np.isfinite(self.batch.returns)
        if not finite.all():
            i, k = (int(v) for v in np.argwhere(~finite)[0])
            name = f"trial {self.trial_ids[i]}" if self.trial_ids is not None else f"trial {i}"
            raise EstimationError(
                f"{name} has a non-finite return ({self.batch.returns[i, k]}) for source "
                f"{self.batch.sources[k]!r}: no estimate can use it"
            )
        self._returns_ok = True

    @cached_property
    def behaviour_indices(self) -> np.ndarray:
        """The distinct spec'd behaviour policies that have trials (indices into ``policies``).

        A policy row without trials (left by a writer that died between the policy file
        and its first trial file) is not a behaviour policy: it enters neither the
        mixture denominators nor the support check.
        """
        if self.mixture_counts is not None:
            spec_known = np.array([p is not None for p in self.policies], dtype=bool)
            return np.flatnonzero((self.mixture_counts > 0) & spec_known)
        return np.unique(self.policy_index[~self.propensity_trials])

    @cached_property
    def coverage(self) -> "Coverage":
        """What the behaviour policies with trials can do where the data goes (cached;
        it does not depend on the target). See :func:`behaviour_coverage`."""
        return behaviour_coverage(self)


def _group_by_class(policies: Sequence[Policy], index: np.ndarray):
    groups: dict[type, list[int]] = {}
    for j in index:
        groups.setdefault(type(policies[j]), []).append(int(j))
    return groups


#: :class:`StoredWeights` is kept for stores of at least this many (trial, stored policy)
#: pairs: below it (every world the tests pin) the stored policies are scored afresh.
STORED_WEIGHTS_MIN = 1 << 20
#: ... and dropped beyond this many (memory: two float64 matrices of its allocated size).
STORED_WEIGHTS_MAX = 1 << 24
#: The weights are products of two scaled factors, each at most 1; the spread of the
#: log-densities log p̄(hⁱ) must stay under this for the largest weight of every policy
#: to stay a normal number (e⁻³⁰⁰; its square e⁻⁶⁰⁰). Wider spreads are scored afresh.
STORED_WEIGHTS_SPREAD = 300.0


class StoredWeights:
    """The likelihood of every stored trial under every stored policy, as the learning
    loop grows a store a trial at a time, so that the estimates of all the stored
    policies (the starts of a bounded search, thesis §4.3.1) cost two matrix-vector
    products per trial instead of an ``[n, P]`` pass of exponentials.

    Keeps Ã[i, j] = exp(log A(hⁱ, πʲ) − c_j), with c_j = maxᵢ log A(hⁱ, πʲ), and Ã².
    For any mixture density p̄, with b = minᵢ log p̄(hⁱ) and uᵢ = exp(b − log p̄(hⁱ)) ≤ 1,
    the importance weight is wⁱʲ = Ã[i, j]·uᵢ·e^{c_j − b}: the sums of
    :class:`WeightSums` of policy j are Ãᵀu, Ãᵀ(u∘R) and (Ã²)ᵀu², times powers of
    e^{c_j − b} that cancel in eq. 2.2 and in Σ w̃². Where the log-densities spread more
    than :data:`STORED_WEIGHTS_SPREAD`, :meth:`sums` returns ``None`` (score afresh).

    Rows (trials) and columns (policies) are appended; a new trial that is more likely
    under πʲ than every earlier one rescales column j (O(n)). Arrays grow by half again
    when full; past :data:`STORED_WEIGHTS_MAX` allocated entries :meth:`add` returns
    ``False`` and the owner drops this object.
    """

    def __init__(self, log_lik: np.ndarray):
        log_lik = np.asarray(log_lik, float)
        self.n, self.p = log_lik.shape
        if not self.fits(self.n, self.p):
            raise ValueError(f"{self.n} trials x {self.p} policies is more than StoredWeights keeps")
        self._a = np.zeros(self._room(self.n, self.p))
        self._a2 = np.zeros_like(self._a)
        self._c = np.full(self._a.shape[1], -np.inf)
        self._set_columns(0, log_lik)

    @staticmethod
    def _room(n: int, p: int) -> tuple[int, int]:
        return max(16, n + n // 2), max(16, p + p // 2)

    @classmethod
    def fits(cls, n: int, p: int) -> bool:
        """Whether ``n`` trials and ``p`` policies, with room to grow, stay within
        :data:`STORED_WEIGHTS_MAX` entries."""
        r, c = cls._room(n, p)
        return r * c <= STORED_WEIGHTS_MAX

    @property
    def allocated(self) -> int:
        return self._a.size

    def _set_columns(self, start: int, log_lik: np.ndarray) -> None:
        """Columns ``start:start + k`` from ``log_lik`` ``[n, k]`` (all rows)."""
        k = log_lik.shape[1]
        c = log_lik.max(axis=0) if len(log_lik) else np.full(k, -np.inf)
        live = np.isfinite(c)
        a = np.zeros_like(log_lik)
        a[:, live] = np.exp(log_lik[:, live] - c[live])
        self._a[:self.n, start:start + k] = a
        self._a2[:self.n, start:start + k] = a * a
        self._c[start:start + k] = c

    def _grow(self, rows: int, cols: int) -> bool:
        r, c = self._a.shape
        if rows <= r and cols <= c:
            return True
        r2, c2 = max(r, rows + rows // 2), max(c, cols + cols // 2)
        if r2 * c2 > STORED_WEIGHTS_MAX:
            return False
        for name in ("_a", "_a2"):
            old = getattr(self, name)
            new = np.zeros((r2, c2))
            new[:self.n, :self.p] = old[:self.n, :self.p]
            setattr(self, name, new)
        self._c = np.concatenate([self._c, np.full(c2 - c, -np.inf)])
        return True

    def add(self, new_column: np.ndarray | None, row: np.ndarray) -> bool:
        """One trial more: ``new_column`` ``[n]``, the old trials under a new policy (``None``
        when the trial's policy is stored already), then ``row`` ``[P]``, the new trial
        under every stored policy (the new one last). ``False``: too large to keep."""
        p = self.p + (new_column is not None)
        if len(row) != p or (new_column is not None and len(new_column) != self.n):
            raise ValueError("StoredWeights.add: a row or column of the wrong length")
        if not self._grow(self.n + 1, p):
            return False
        if new_column is not None:
            self._set_columns(self.p, np.asarray(new_column, float)[:, None])
            self.p = p
        row = np.asarray(row, float)
        c = self._c[:p]
        up = row > c
        if up.any():
            js = np.flatnonzero(up)
            f = np.where(np.isfinite(c[js]), np.exp(c[js] - row[js]), 0.0)
            self._a[:self.n, js] *= f
            self._a2[:self.n, js] *= f * f
            c[js] = row[js]
        with np.errstate(invalid="ignore"):
            a = np.where(np.isfinite(c), np.exp(row - c), 0.0)
        self._a[self.n, :p] = a
        self._a2[self.n, :p] = a * a
        self.n += 1
        return True

    def sums(self, log_density: np.ndarray, returns: np.ndarray):
        """``(s0 [P], s1 [P, K], s2 [P], log_scale [P])`` for every stored policy, the sums of
        :class:`WeightSums` up to a factor: the weights are e^{log_scale}·(those of s0, s1),
        so eq. 2.2 is s1/s0, Σw̃² is s2/s0² and eq. 2.1 is e^{log_scale}·s1/n. ``None``
        where the log-densities spread too widely or are not all finite."""
        lq = np.asarray(log_density, float)
        if len(lq) != self.n or not np.all(np.isfinite(lq)):
            return None
        b = float(lq.min())
        if float(lq.max()) - b > STORED_WEIGHTS_SPREAD:
            return None
        u = np.exp(b - lq)
        a = self._a[:self.n, :self.p]
        first = a.T @ np.column_stack([u, u[:, None] * returns])
        s2 = self._a2[:self.n, :self.p].T @ (u * u)
        return first[:, 0], first[:, 1:], s2, self._c[:self.p] - b


def behaviour_log_likelihoods(batch: TrialBatch, policies: Sequence[Policy]) -> np.ndarray:
    """``[n, P]`` log A(hⁱ, πʲ) for every trial and every policy (no chunking)."""
    groups = _group_by_class(policies, np.arange(len(policies)))
    if len(groups) == 1:
        (cls,) = groups
        return np.asarray(cls.log_likelihood_many(list(policies), batch), dtype=float)
    out = np.empty((batch.n_trials, len(policies)))
    for cls, js in groups.items():
        out[:, js] = cls.log_likelihood_many([policies[j] for j in js], batch)
    return out


def mixture_multiplicities(data: ReplayData) -> tuple[np.ndarray, np.ndarray]:
    """``(used, counts)``: the distinct spec'd behaviour policies of the mixture and how
    many trials each produced (thesis §2.5: p̄ weighs πʲ by its share c_j / n), from
    ``data.mixture_counts`` when given (a part of a larger mixture), else from the trials.
    K distinct policies make every trial's denominator a sum of K terms, whatever n."""
    if data.mixture_counts is not None:
        used = data.behaviour_indices
        return used, data.mixture_counts[used]
    return np.unique(data.policy_index[~data.propensity_trials], return_counts=True)


def compute_log_density(data: ReplayData) -> np.ndarray:
    """The target-independent denominators of :attr:`ReplayData.log_density`:
    log p̄(hⁱ) = logsumexp_j [log A(hⁱ, πʲ) + log c_j] − log n over the K distinct
    behaviour policies with their multiplicities c_j (O(K) per trial, never O(n))."""
    n = data.n_trials
    out = np.full(n, -np.inf)
    prop = data.propensity_trials
    spec_trials = np.flatnonzero(~prop)
    if len(spec_trials):
        used, counts = mixture_multiplicities(data)
        n_mixture = len(spec_trials) if data.mixture_counts is None else int(counts.sum())
        sub = data.batch if len(spec_trials) == n else data.batch.subset(spec_trials)
        acc = np.full(len(spec_trials), -np.inf)
        log_c = np.log(counts.astype(float))
        step = data.chunk_policies or max(16, DEFAULT_BLOCK_ELEMENTS // max(1, len(spec_trials)))
        # blocks of behaviour policies: an [n, block] matrix of log A at a time, folded
        # into a running logsumexp
        for start in range(0, len(used), step):
            js = used[start : start + step]
            ll = behaviour_log_likelihoods(sub, [data.policies[j] for j in js])
            ll += log_c[start : start + step][None, :]
            acc = np.logaddexp(acc, logsumexp_rows(ll))
        out[spec_trials] = acc - np.log(n_mixture)
    if prop.any():
        out[prop] = data.logged_logp[prop]
    bad = ~np.isfinite(out)
    if bad.any():
        i = int(np.argmax(bad))
        raise EstimationError(
            f"trial {i} has probability zero under every behaviour policy "
            "(its logged actions contradict its behaviour policy)"
        )
    return out


# --------------------------------------------------------------------------- support
@dataclass(frozen=True)
class Coverage:
    """The actions the behaviour policies with trials can take where the data goes.

    ``observations``: the distinct observations the stored trials visit (``[N]`` int,
    or ``[N, d]`` for a continuous space), ``None`` when ``covered`` is ``None``;
    ``covered``: ``[N, A]`` bool, some behaviour policy can take a at that observation
    (in a reachable memory state), or ``None`` when every action is covered at every
    observation (then no target can violate support); ``notes``: what could not be
    checked.
    """

    observations: np.ndarray | None
    covered: np.ndarray | None
    notes: tuple[str, ...] = ()


def visited_observations(batch: TrialBatch) -> np.ndarray:
    """The distinct observations of a batch: ``[N]`` ints, or ``[N, d]`` unique rows."""
    if batch.is_discrete:
        return np.flatnonzero(np.bincount(batch.observations, minlength=batch.n_observations))
    return np.unique(batch.observations, axis=0)


def behaviour_coverage(data: ReplayData) -> Coverage:
    """The union of the supports of the spec'd behaviour policies with trials, at the
    observations the stored trials visit (thesis §2.4: the mixture denominator p̄(h)
    is positive wherever some behaviour policy gives h positive probability).

    Support is a property of (observation, action) pairs: a finite-state controller
    covers (x, a) when π_a(x, m, a) > 0 in some memory state m reachable from p(m_0)
    through moves at the visited observations; a mixture, when one of its components
    of positive weight does; a Boltzmann policy covers every action everywhere.

    Trials known only by their logged propensities are weighted by their own
    behaviour policy (:attr:`ReplayData.log_density`), so that policy alone would have
    to cover the target, and its support is unknown: a logged action shows that it
    could take that action, never that it could not take another. Those trials are
    not checked (a note says so), and their logged actions do not cover anything for
    the spec'd trials, whose mixture denominators do not include them.
    """
    notes = []
    n_prop = int(data.propensity_trials.sum())
    if n_prop:
        notes.append(
            f"support not checked for the {n_prop} trial(s) known only by logged propensities: their "
            "behaviour policies are unknown, and each must give positive probability to every action "
            "the target can take for the estimate to be unbiased"
        )
    behaviours = [data.policies[j] for j in data.behaviour_indices]
    if not behaviours:
        return Coverage(None, None, tuple(notes))
    batch = data.batch
    try:
        if not batch.is_discrete and any(b.has_full_support() for b in behaviours):
            return Coverage(None, None, tuple(notes))
        obs = visited_observations(batch)
        covered = support_of(behaviours, obs, batch.n_actions)
    except PolicyError as e:
        notes.append(f"support not checked: the behaviour policies' supports are unknown ({e})")
        return Coverage(None, None, tuple(notes))
    if covered.all():
        return Coverage(None, None, tuple(notes))
    return Coverage(obs, covered, tuple(notes))


def check_support(target: Policy, data: ReplayData) -> tuple[tuple[str, ...], tuple[str, ...]]:
    """``(violations, notes)``: observation-action pairs the target can take but no
    behaviour policy with trials can, at the observations the stored trials visit.

    Where the behaviour mixture gives a history probability zero and the target does
    not, no logged trial can represent it and both estimators are biased. The target's
    support comes from its action probabilities at those observations, in the memory
    states it can reach there (:meth:`Policy.support_at`), whatever its class.
    """
    cov = data.coverage
    if cov.covered is None:
        return (), cov.notes
    try:
        tgt = support_of([target], cov.observations, data.batch.n_actions)
    except PolicyError as e:
        return (), cov.notes + (f"support not checked: the target's support is unknown ({e})",)
    bad = np.argwhere(tgt & ~cov.covered)
    return tuple(f"observation {_observation_name(cov.observations[i])}, action {a}" for i, a in bad), cov.notes


def support_violations(target: Policy, data: ReplayData) -> tuple[str, ...]:
    """The violations of :func:`check_support`."""
    return check_support(target, data)[0]


def _observation_name(x: np.ndarray) -> str:
    if np.ndim(x) == 0:
        return str(int(x))
    return "[" + ", ".join(f"{v:g}" for v in np.asarray(x).ravel()) + "]"


# --------------------------------------------------------------------------- results
@dataclass(frozen=True)
class SourceEstimate:
    """One source's estimate; ``nan`` marks an undefined number (0/0 when every weight
    is zero), written as ``null`` by :meth:`Estimate.to_dict`."""

    value: float
    stderr: float
    ess: float
    sum_sq_weights: float
    max_weight_share: float = float("nan")
    return_ess: float = float("nan")


@dataclass(frozen=True)
class Estimate:
    """The estimate of a target's return for every reward source from one set of weights."""

    estimator: str
    n_trials: int
    sources: dict[str, SourceEstimate]
    n_propensity_trials: int = 0
    support_violations: tuple[str, ...] = ()
    degenerate: bool = False
    #: what could not be checked (support of propensity-only trials, classes without
    #: a support), said in :meth:`to_dict`'s ``notes``
    unchecked: tuple[str, ...] = ()
    #: other things the reader must know (e.g. a discarded cache), said first in ``notes``
    remarks: tuple[str, ...] = ()

    def value(self, source: str | None = None) -> float:
        if source is None:
            if len(self.sources) != 1:
                raise EstimationError("name a source: this store has several")
            source = next(iter(self.sources))
        return self.sources[source].value

    def low_ess_rules(self) -> tuple[str, ...]:
        """The rules by which the estimate rests on a handful of trials (empty if none):
        ESS < :data:`LOW_ESS`, ESS < :data:`LOW_ESS_FRACTION` · n,
        max w̃ > :data:`MAX_WEIGHT_SHARE` (ESS and max w̃ are the same for every source),
        or a source's return-weighted ESS (Σ w|R|)²/Σ w²R² < :data:`LOW_ESS`."""
        if self.degenerate or not self.sources:
            return ()
        s = next(iter(self.sources.values()))
        rules = []
        if s.ess < LOW_ESS:
            rules.append(f"ESS < {LOW_ESS:g}")
        if s.ess < LOW_ESS_FRACTION * self.n_trials:
            rules.append(f"ESS < {LOW_ESS_FRACTION:.0%} of the {self.n_trials} trials")
        if s.max_weight_share > MAX_WEIGHT_SHARE:
            rules.append(f"one trial carries more than {MAX_WEIGHT_SHARE:.0%} of the weight")
        low_r = [k for k, e in self.sources.items() if np.isfinite(e.return_ess) and e.return_ess < LOW_ESS]
        if low_r:
            rules.append("the weighted returns of " + ", ".join(
                f"{k} rest on ESS {self.sources[k].return_ess:.3g}" for k in low_r) + f" < {LOW_ESS:g}")
        return tuple(rules)

    def notes(self) -> list[str]:
        """Everything a reader of the number must know, one sentence each."""
        notes = list(self.remarks)
        if self.n_propensity_trials:
            notes.append(
                f"{self.n_propensity_trials} trial(s) have no behaviour spec and use per-trial "
                "weights from their logged log-probabilities"
            )
        if self.support_violations:
            shown = "; ".join(self.support_violations[:5])
            more = len(self.support_violations) - 5
            if more > 0:
                shown += f"; and {more} more (all in support_violations)"
            notes.append(
                f"support violation at {shown}: the target can take these actions where no behaviour policy "
                "with trials could; the estimate is biased"
            )
        notes.extend(self.unchecked)
        if self.degenerate:
            notes.append(
                "every importance weight is zero: the target cannot have produced any logged trial, so the "
                "estimate is undefined (0/0) and its numbers are null"
            )
        rules = self.low_ess_rules()
        if rules:
            s = next(iter(self.sources.values()))
            notes.append(
                f"low effective sample size: the estimate rests on a handful of trials (ESS {s.ess:.3g} of "
                f"{self.n_trials} trials; the largest weight carries {s.max_weight_share:.1%} of the total; "
                f"rule: {'; '.join(rules)})"
            )
        return notes

    def to_dict(self) -> dict:
        """A JSON-able summary; undefined numbers (``nan``, ±inf) are ``None`` (null),
        with the reason in ``notes``."""
        return {
            "n_trials": self.n_trials,
            "estimator": self.estimator,
            "sources": {k: {f: _finite_or_none(v) for f, v in vars(e).items()} for k, e in self.sources.items()},
            "weights": {
                "mixture_trials": self.n_trials - self.n_propensity_trials,
                "per_trial_propensity_trials": self.n_propensity_trials,
            },
            "support_violations": list(self.support_violations),
            "notes": self.notes(),
        }


def _finite_or_none(v: float) -> float | None:
    v = float(v)
    return v if np.isfinite(v) else None


@dataclass(frozen=True)
class MixtureEstimator:
    """The balance-heuristic importance-sampling estimator, eq. 2.2 or eq. 2.1.

    Holds only its settings; data is passed to :meth:`estimate` (zr-obp style).
    """

    normalized: bool = True
    chunk_trials: int = DEFAULT_CHUNK_TRIALS

    @property
    def name(self) -> str:
        return "normalized" if self.normalized else "unnormalized"

    def log_weights(self, target: Policy, data: ReplayData) -> np.ndarray:
        """log wⁱ = log A(hⁱ, π) − log p̄(hⁱ) for every trial."""
        return target.log_likelihood(data.batch) - data.log_density

    def weight_sums(self, target: Policy, data: ReplayData) -> WeightSums:
        """Weight sums over all trials, computed chunk by chunk and combined."""
        total = WeightSums.empty(len(data.batch.sources))
        log_q = data.log_density
        returns = data.batch.returns
        for start, chunk in data.batch.chunks(self.chunk_trials):
            stop = start + chunk.n_trials
            lw = target.log_likelihood(chunk) - log_q[start:stop]
            total = total.combine(WeightSums.from_log_weights(lw, returns[start:stop]))
        return total

    def estimate(self, target: Policy, data: ReplayData) -> Estimate:
        if data.n_trials == 0:
            raise EstimationError("no trials to estimate from")
        sums = self.weight_sums(target, data)
        violations, unchecked = check_support(target, data)
        return self.estimate_from_sums(
            sums, data.batch.sources, n_propensity_trials=int(data.propensity_trials.sum()),
            support_violations=violations, unchecked=unchecked,
        )

    def estimate_from_sums(
        self, sums: WeightSums, sources: Sequence[str], n_propensity_trials: int = 0,
        support_violations: tuple[str, ...] = (), unchecked: tuple[str, ...] = (),
    ) -> Estimate:
        """The :class:`Estimate` (eq. 2.2 or 2.1) from weight sums over every trial, e.g.
        the :meth:`WeightSums.combine` of the parts of a store (``sums.n`` trials)."""
        out = {}
        if sums.degenerate:
            # eq. 2.2 is 0/0; eq. 2.1 is exactly 0 but says nothing: both flagged degenerate
            nan = float("nan")
            for k in sources:
                out[k] = SourceEstimate(0.0 if not self.normalized else nan, nan, 0.0, nan, nan)
        else:
            if self.normalized:
                vals, errs, ssq = sums.normalized(), sums.stderr_normalized(), sums.sum_sq_normalized()
            else:
                vals, errs, ssq = sums.unnormalized(), sums.stderr_unnormalized(), sums.sum_sq_unnormalized()
            ess, share, ress = sums.ess(), sums.max_weight_share(), sums.return_ess()
            if not (np.all(np.isfinite(vals)) and np.isfinite(ess)):
                # returns are finite (ReplayData.check_returns), so a NaN log-likelihood
                raise EstimationError("the target's importance weights are not numbers (NaN log-likelihood)")
            for k, name in enumerate(sources):
                out[name] = SourceEstimate(float(vals[k]), float(errs[k]), float(ess), float(ssq), float(share),
                                           float(ress[k]))
        return Estimate(
            self.name,
            sums.n,
            out,
            n_propensity_trials=n_propensity_trials,
            support_violations=support_violations,
            degenerate=sums.degenerate,
            unchecked=unchecked,
        )


# --------------------------------------------------------------------------- gradients
@dataclass(frozen=True)
class ValueAndGrad:
    """An estimate and its gradient with respect to the target's parameters θ.

    ``values`` [K] and ``grads`` [K, d] per source; ``sum_sq`` is Σ w̃² (the §3.3
    variance proxy) with gradient ``sum_sq_grad`` [d]; ``ess`` = 1 / Σ w̃².
    """

    values: np.ndarray
    grads: np.ndarray
    sum_sq: float
    sum_sq_grad: np.ndarray
    ess: float


@dataclass(frozen=True)
class GradSums:
    """Sufficient sums for an estimate and its gradient over a set of trials, scaled by
    exp(−m) like :class:`WeightSums` (m the largest log-weight, e = exp(lw − m)):

    s0 = Σ e, s1 = Σ e R ``[K]``, s2 = Σ e², g0 = Σ e g ``[d]``, g1 = Σ e R gᵀ ``[K, d]``,
    g2 = Σ e² g ``[d]``, with g = ∂ log A(h, π)/∂θ, and n the trial count.
    :meth:`combine` merges two sets of trials exactly (rescaling to the larger m), so
    chunks, files or a cluster's partial results sum to the whole's
    (:meth:`value_and_grad`).
    """

    m: float
    s0: float
    s1: np.ndarray
    s2: float
    g0: np.ndarray
    g1: np.ndarray
    g2: np.ndarray
    n: int

    @classmethod
    def empty(cls, n_sources: int, n_params: int, n: int = 0) -> "GradSums":
        z = np.zeros(n_params)
        return cls(-np.inf, 0.0, np.zeros(n_sources), 0.0, z, np.zeros((n_sources, n_params)), z, n)

    @classmethod
    def from_log_weights(cls, log_w: np.ndarray, returns: np.ndarray, grad: np.ndarray) -> "GradSums":
        """The sums of trials with log-weights ``log_w`` ``[n]``, returns ``[n, K]`` and
        log-likelihood gradients ``grad`` ``[n, d]``."""
        k, d = returns.shape[1], grad.shape[1]
        m = float(np.max(log_w)) if len(log_w) else -np.inf
        if m == -np.inf:
            return cls.empty(k, d, len(log_w))
        e = np.exp(log_w - m)
        live = e > 0
        e, r, g = e[live], returns[live], grad[live]
        return cls(m, e.sum(), e @ r, (e * e).sum(), e @ g, (e[:, None] * r).T @ g, (e * e) @ g, len(log_w))

    def combine(self, other: "GradSums") -> "GradSums":
        if other.m == -np.inf:
            return GradSums(self.m, self.s0, self.s1, self.s2, self.g0, self.g1, self.g2, self.n + other.n)
        if self.m == -np.inf:
            return GradSums(other.m, other.s0, other.s1, other.s2, other.g0, other.g1, other.g2, self.n + other.n)
        m = max(self.m, other.m)
        a, b = np.exp(self.m - m), np.exp(other.m - m)
        a2, b2 = a * a, b * b
        return GradSums(
            m, a * self.s0 + b * other.s0, a * self.s1 + b * other.s1, a2 * self.s2 + b2 * other.s2,
            a * self.g0 + b * other.g0, a * self.g1 + b * other.g1, a2 * self.g2 + b2 * other.g2, self.n + other.n,
        )

    def value_and_grad(self, normalized: bool = True) -> "ValueAndGrad":
        """Eq. 2.2 (or 2.1) and its gradient from the sums (see :func:`estimate_value_and_grad`)."""
        k, d = self.g1.shape
        if self.m == -np.inf or self.s0 == 0.0:
            nan = np.full(k, np.nan)
            return ValueAndGrad(nan, np.zeros((k, d)), np.nan, np.zeros(d), 0.0)
        s0 = self.s0
        sum_sq = self.s2 / s0**2
        sum_sq_grad = 2 * self.g2 / s0**2 - 2 * sum_sq * self.g0 / s0
        if normalized:
            values = self.s1 / s0
            grads = self.g1 / s0 - values[:, None] * self.g0[None, :] / s0
        else:
            scale = np.exp(self.m) / self.n
            values, grads = scale * self.s1, scale * self.g1
        return ValueAndGrad(values, grads, float(sum_sq), sum_sq_grad, float(1.0 / sum_sq))


def grad_sums(target: Policy, data: ReplayData, chunk_trials: int = DEFAULT_CHUNK_TRIALS) -> GradSums:
    """:class:`GradSums` over every trial of ``data``, chunk by chunk, combined.

    ``data`` may be a part of a store (its :attr:`ReplayData.mixture_counts` set to the
    whole store's): the parts' sums then combine into the whole's."""
    log_q = data.log_density
    returns = data.batch.returns
    total = GradSums.empty(returns.shape[1], target.n_params)
    for start, chunk in data.batch.chunks(chunk_trials):
        stop = start + chunk.n_trials
        ll, grad = target.log_likelihood_grad(chunk)
        total = total.combine(GradSums.from_log_weights(ll - log_q[start:stop], returns[start:stop], grad))
    return total


def estimate_value_and_grad(
    target: Policy, data: ReplayData, normalized: bool = True, chunk_trials: int = DEFAULT_CHUNK_TRIALS
) -> ValueAndGrad:
    """Eq. 2.2 (or 2.1) and its gradient, accumulated over chunks of trials in log space.

    With lᵢ = log A(hⁱ, π), gᵢ = ∂lᵢ/∂θ, w̃ᵢ = wᵢ / Σw:
      normalised   ∂R̂/∂θ = Σᵢ w̃ᵢ (Rᵢ − R̂) gᵢ
      unnormalised ∂R̂/∂θ = (1/n) Σᵢ wᵢ Rᵢ gᵢ
      ∂(Σ w̃²)/∂θ = 2 Σᵢ w̃ᵢ² gᵢ − 2 (Σ w̃²) Σᵢ w̃ᵢ gᵢ
    Each chunk's sums are scaled by its largest log-weight and rescaled when combined
    (:class:`GradSums`).
    """
    return grad_sums(target, data, chunk_trials).value_and_grad(normalized)
