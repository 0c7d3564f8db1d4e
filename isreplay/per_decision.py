"""Per-decision importance sampling with mixture ("balance heuristic") denominators.

The reward of step t depends only on the history up to t, so it needs only the
importance ratio of that prefix (Precup, Sutton and Singh 2000, "per-decision"
importance sampling; here with the denominators of thesis §2.4). For trial i
(gathered under πⁱ, one behaviour policy per trial as in eqs. 2.1/2.2) and step t,
with A_t(h, π) the agent's factor of the first t + 1 steps (the prefix likelihood,
:meth:`Policy.prefix_log_likelihood`):

    w_{i,t} = A_t(hⁱ, π) / p̄_t(hⁱ),   p̄_t(h) = (1/n) Σ_j A_t(h, πʲ)

* unnormalised (eq. 2.1 per step):  R̂ = (1/n) Σ_i Σ_t w_{i,t} r_{i,t}
* normalised   (eq. 2.2 per step):  R̂ = Σ_t Σ_i w_{i,t} r_{i,t} / Σ_i w_{i,t}

The world's factor of the prefix cancels in each ratio as in §2.4.1. The unnormalised
form is unbiased: E[r_t | prefix] does not depend on the policy, and the prefix's
mixture density is p̄_t, so each step's term has expectation E[r_t | π]. A trial that
ended before step t takes no more decisions: it keeps its last prefix weight (and earns
nothing) in the normalised denominators, so trials of different lengths are weighted
as the histories they are. With trials of one step both forms are eqs. 2.1/2.2.

Everything is in log space (:mod:`isreplay.estimators`); the prefix mixture densities
do not depend on the target and are computed once per :class:`ReplayData`.
"""

from __future__ import annotations

import weakref
from dataclasses import dataclass
from typing import Sequence

import numpy as np

from isreplay.data import TrialBatch, segment_sum
from isreplay.errors import EstimationError
from isreplay.estimators import (
    DEFAULT_BLOCK_ELEMENTS,
    DEFAULT_CHUNK_TRIALS,
    Estimate,
    ReplayData,
    SourceEstimate,
    check_support,
    logsumexp_rows,
)
from isreplay.policies.base import Policy


# --------------------------------------------------------------------------- math
class _StepLayout:
    """The index arrays of one trial layout (``offsets``) that every per-decision
    evaluation on it uses and no target changes: each step's position, the trials'
    lengths and their order by length (read-only; :func:`_layout`)."""

    def __init__(self, offsets: np.ndarray):
        self.offsets = np.array(offsets, copy=True)
        lengths = np.diff(self.offsets)
        self.lengths = lengths
        self.t_max = int(lengths.max(initial=0))
        self.pos = np.arange(int(self.offsets[-1])) - np.repeat(self.offsets[:-1], lengths)
        self.equal = bool(self.t_max) and int(lengths.min()) == self.t_max
        self.order = np.argsort(lengths, kind="stable")
        self.ended = np.searchsorted(lengths[self.order], np.arange(self.t_max), side="right")  # trials with T_i ≤ t
        self.live = lengths > 0
        self.last = self.offsets[1:][self.live] - 1
        for a in (self.offsets, self.lengths, self.pos, self.order, self.ended, self.live, self.last):
            a.setflags(write=False)


_LAYOUTS: list[_StepLayout] = []
_LAYOUT_SLOTS = 4


def _layout(offsets: np.ndarray) -> _StepLayout:
    """The :class:`_StepLayout` of ``offsets``, kept for the last few layouts seen (found
    by content, O(n) in the trials, so a search's hundreds of evaluations on one store
    build it once)."""
    for lay in _LAYOUTS:
        if len(lay.offsets) == len(offsets) and np.array_equal(lay.offsets, offsets):
            return lay
    lay = _StepLayout(offsets)
    _LAYOUTS.insert(0, lay)
    del _LAYOUTS[_LAYOUT_SLOTS:]
    return lay


def step_positions(offsets: np.ndarray) -> np.ndarray:
    """``[N]`` the step index t of each flat step within its trial (read-only, cached)."""
    return _layout(offsets).pos


def final_log_weights(log_w: np.ndarray, offsets: np.ndarray) -> np.ndarray:
    """``[n]`` each trial's last prefix log-weight (0 for a trial of no steps: no decision,
    weight 1)."""
    lay = _layout(offsets)
    out = np.zeros(len(lay.lengths))
    out[lay.live] = log_w[lay.last]
    return out


def _grouped_max(values: np.ndarray, pos: np.ndarray, t_max: int) -> np.ndarray:
    out = np.full(t_max, -np.inf)
    np.maximum.at(out, pos, values)
    return out


def _grouped_logsumexp(values: np.ndarray, pos: np.ndarray, t_max: int, equal: bool) -> tuple[np.ndarray, np.ndarray]:
    """``(log Σ_{s: pos[s]=t} exp(values[s]), max_{s: pos[s]=t} values[s])`` for each t,
    stable (per-t maximum); ``equal``: every trial has t_max steps (a reshaped fast path)."""
    if equal:
        grid = values.reshape(-1, t_max)
        m = grid.max(axis=0)
        safe = np.where(np.isfinite(m), m, 0.0)
        with np.errstate(divide="ignore"):
            return np.log(np.exp(grid - safe).sum(axis=0)) + safe, m
    m = _grouped_max(values, pos, t_max)
    safe = np.where(np.isfinite(m), m, 0.0)
    s = np.bincount(pos, weights=np.exp(values - safe[pos]), minlength=t_max)
    with np.errstate(divide="ignore"):
        return np.log(s) + safe, m


def absorbed_log_totals(log_w: np.ndarray, offsets: np.ndarray, power: float = 1.0) -> tuple[np.ndarray, np.ndarray]:
    """``(log Σ_i w_{i,t}^power, log max_i w_{i,t})`` for t = 0 .. T_max − 1, where a trial
    that has ended (T_i ≤ t) counts with its last weight w_{i,T_i−1}.

    ``log_w`` ``[N]`` are flat per-step log-weights; ``offsets`` the trials' offsets.
    """
    lay = _layout(offsets)
    t_max, pos, order, ended = lay.t_max, lay.pos, lay.order, lay.ended  # ended: trials with T_i ≤ t
    lw = log_w if power == 1.0 else power * log_w
    live, live_max = _grouped_logsumexp(lw, pos, t_max, lay.equal)
    f = power * final_log_weights(log_w, offsets)[order]
    with np.errstate(invalid="ignore"):
        acc = np.logaddexp.accumulate(f) if len(f) else f
        accmax = np.maximum.accumulate(f) if len(f) else f
    tail = np.where(ended > 0, acc[np.maximum(ended - 1, 0)] if len(f) else -np.inf, -np.inf)
    tail_max = np.where(ended > 0, accmax[np.maximum(ended - 1, 0)] if len(f) else -np.inf, -np.inf)
    return np.logaddexp(live, tail), np.maximum(live_max, tail_max)


@dataclass(frozen=True)
class PerDecisionResult:
    """One per-decision estimate over K sources, with the diagnostics of
    :class:`~isreplay.estimators.SourceEstimate`.

    ``ess`` is the smallest over steps t of the effective sample size
    (Σ_i w_{i,t})² / Σ_i w_{i,t}² (ended trials keeping their last weight; usually the
    last step's, the whole-trial weights of eqs. 2.1/2.2); ``sum_sq_weights`` is taken at
    that step (Σ w̃² for the normalised form, Σ (w/n)² for the unnormalised);
    ``max_weight_share`` is the largest w_{i,t} / Σ_j w_{j,t} over all steps;
    ``return_ess`` is (Σ_i |Yᵢ|)² / Σ_i Yᵢ² of the trials' terms Yᵢ = Σ_t w_{i,t} r_{i,t}
    (normalised: w̃). ``degenerate``: every trial's whole-history weight is zero.
    """

    value: np.ndarray
    stderr: np.ndarray
    ess: float
    sum_sq_weights: float
    max_weight_share: float
    return_ess: np.ndarray
    degenerate: bool


def _return_ess(terms: np.ndarray) -> np.ndarray:
    s1 = np.abs(terms).sum(axis=0)
    s2 = (terms**2).sum(axis=0)
    with np.errstate(divide="ignore", invalid="ignore"):
        return np.where(s2 > 0, s1**2 / np.where(s2 > 0, s2, 1.0), np.nan)


def _step_diagnostics(log_w: np.ndarray, offsets: np.ndarray):
    log_d1, log_max = absorbed_log_totals(log_w, offsets, 1.0)
    log_d2, _ = absorbed_log_totals(log_w, offsets, 2.0)
    with np.errstate(invalid="ignore"):
        log_ess = 2 * log_d1 - log_d2
        share = np.exp(log_max - log_d1)
    return log_d1, log_d2, log_ess, share


def per_decision_unnormalized(log_w: np.ndarray, rewards: np.ndarray, offsets: np.ndarray) -> PerDecisionResult:
    """R̂ = (1/n) Σ_i Σ_t w_{i,t} r_{i,t} (eq. 2.1 applied per decision), from flat per-step
    log-weights ``log_w`` ``[N]`` and rewards ``[N, K]``; stderr is the sample standard
    error of the mean of the trials' terms Yᵢ = Σ_t w_{i,t} r_{i,t}."""
    n = len(offsets) - 1
    k = rewards.shape[1]
    if int(offsets[-1]) == 0:
        z = np.zeros(k)
        return PerDecisionResult(z, z, float(n), 1.0 / n, 1.0 / n, np.full(k, np.nan), False)
    m = float(np.max(log_w))
    if m == -np.inf:
        z = np.zeros(k)
        nan = np.full(k, np.nan)
        return PerDecisionResult(z, nan, 0.0, np.nan, np.nan, nan, True)
    scaled = segment_sum(np.exp(log_w - m)[:, None] * rewards, offsets)  # Yᵢ e^{-m}
    value = np.exp(m) * scaled.mean(axis=0)
    if n > 1:
        stderr = np.exp(m) * scaled.std(axis=0, ddof=1) / np.sqrt(n)
    else:
        stderr = np.zeros(k)
    log_d1, log_d2, log_ess, share = _step_diagnostics(log_w, offsets)
    degenerate = bool(log_d1[-1] == -np.inf)
    if degenerate:
        return PerDecisionResult(value, np.full(k, np.nan), 0.0, np.nan, np.nan, np.full(k, np.nan), True)
    t = int(np.argmin(log_ess))
    return PerDecisionResult(value, stderr, float(np.exp(log_ess[t])), float(np.exp(log_d2[t]) / n**2),
                             float(np.max(share)), _return_ess(scaled), False)


def per_decision_normalized(log_w: np.ndarray, rewards: np.ndarray, offsets: np.ndarray) -> PerDecisionResult:
    """R̂ = Σ_t Σ_i w_{i,t} r_{i,t} / Σ_i w_{i,t} (eq. 2.2 applied per decision), ended trials
    keeping their last weight in the denominators.

    stderr is the delta method's √(Σ_i ψᵢ²) with the influence of trial i
    ψᵢ = Σ_t (a_{i,t} − μ_t b_{i,t}) / D_t, a = w r, b = w, D_t = Σ_i b_{i,t} and μ_t the
    step's normalised mean reward: for one step, eq. 2.2's √(Σ w̃² (R − R̂)²).
    """
    n = len(offsets) - 1
    k = rewards.shape[1]
    if int(offsets[-1]) == 0:
        z = np.zeros(k)
        return PerDecisionResult(z, z, float(n), 1.0 / n, 1.0 / n, np.full(k, np.nan), False)
    log_d1, log_d2, log_ess, share = _step_diagnostics(log_w, offsets)
    if log_d1[-1] == -np.inf:  # every whole-history weight is zero: some step is 0/0
        nan = np.full(k, np.nan)
        return PerDecisionResult(nan, nan, 0.0, np.nan, np.nan, nan, True)
    pos = step_positions(offsets)
    t_max = len(log_d1)
    wt = np.exp(log_w - log_d1[pos])  # w̃_{i,t}
    a = wt[:, None] * rewards
    value = a.sum(axis=0)
    mu = np.stack([np.bincount(pos, weights=a[:, j], minlength=t_max) for j in range(k)], axis=1)  # [T, K]
    psi = segment_sum(a - wt[:, None] * mu[pos], offsets)  # live steps
    # ended steps t ≥ T_i: −f_i Σ_{t ≥ T_i} μ_t / D_t, summed in log space by sign
    lengths = np.diff(offsets)
    ended = lengths < t_max
    if ended.any():
        f = final_log_weights(log_w, offsets)[ended]
        start = lengths[ended]
        for sign in (1.0, -1.0):
            part = np.maximum(sign * mu, 0.0)
            with np.errstate(divide="ignore"):
                q = np.log(part) - log_d1[:, None]  # [T, K]
            rev = np.logaddexp.accumulate(q[::-1], axis=0)[::-1]  # log Σ_{t' ≥ t}
            psi[ended] -= sign * np.exp(f[:, None] + rev[start])
    stderr = np.sqrt((psi**2).sum(axis=0))
    terms = segment_sum(a, offsets)
    t = int(np.argmin(log_ess))
    return PerDecisionResult(value, stderr, float(np.exp(log_ess[t])), float(np.exp(-log_ess[t])),
                             float(np.max(share)), _return_ess(terms), False)


def per_decision_normalized_point(log_w: np.ndarray, rewards: np.ndarray, offsets: np.ndarray
                                  ) -> tuple[np.ndarray, float, bool]:
    """``(value, sum_sq_weights, degenerate)`` of :func:`per_decision_normalized`, the same
    numbers computed the same way, without the standard error and the other diagnostics
    (a search's starting points need only these)."""
    n = len(offsets) - 1
    k = rewards.shape[1]
    if int(offsets[-1]) == 0:
        return np.zeros(k), 1.0 / n, False
    log_d1, _, log_ess, _ = _step_diagnostics(log_w, offsets)
    if log_d1[-1] == -np.inf:
        return np.full(k, np.nan), np.nan, True
    wt = np.exp(log_w - log_d1[step_positions(offsets)])
    value = (wt[:, None] * rewards).sum(axis=0)
    t = int(np.argmin(log_ess))
    return value, float(np.exp(-log_ess[t])), False


# --------------------------------------------------------------------------- denominators
def behaviour_prefix_log_likelihoods(batch: TrialBatch, policies: Sequence[Policy]) -> np.ndarray:
    """``[N, P]`` log A_t(hⁱ, πʲ) for every step and every policy."""
    out = np.empty((batch.n_steps_total, len(policies)))
    for j, p in enumerate(policies):
        out[:, j] = p.prefix_log_likelihood(batch)
    return out


def compute_prefix_log_density(data: ReplayData) -> np.ndarray:
    """``[N]`` log p̄_t(hⁱ) = logsumexp_j [log A_t(hⁱ, πʲ) + log c_j] − log n for every step
    (thesis §2.4.2's mixture density of each prefix), blocks of behaviour policies at a time.

    Raises :class:`EstimationError` for trials known only by logged propensities (the
    store keeps only their whole-trial sums, not per-step ones) and for a prefix that no
    behaviour policy could have produced.
    """
    n_prop = int(data.propensity_trials.sum())
    if n_prop:
        raise EstimationError(
            f"per-decision estimators need every trial's behaviour policy spec; {n_prop} trial(s) have only "
            "logged propensities (use --estimator normalized or unnormalized)"
        )
    batch = data.batch
    used, counts = np.unique(data.policy_index, return_counts=True)
    log_c = np.log(counts.astype(float))
    acc = np.full(batch.n_steps_total, -np.inf)
    # an [N_chunk, block] matrix of prefix log-likelihoods at a time, folded into a running logsumexp
    for first, chunk in batch.chunks(DEFAULT_CHUNK_TRIALS):
        s0, s1 = int(batch.offsets[first]), int(batch.offsets[first + chunk.n_trials])
        step = data.chunk_policies or max(1, DEFAULT_BLOCK_ELEMENTS // max(1, s1 - s0))
        part = acc[s0:s1]
        for start in range(0, len(used), step):
            js = used[start : start + step]
            ll = behaviour_prefix_log_likelihoods(chunk, [data.policies[j] for j in js])
            ll += log_c[start : start + step][None, :]
            part = np.logaddexp(part, logsumexp_rows(ll))
        acc[s0:s1] = part
    acc -= np.log(data.n_trials)
    bad = ~np.isfinite(acc)
    if bad.any():
        s = int(np.argmax(bad))
        i = int(np.searchsorted(batch.offsets, s, side="right") - 1)
        raise EstimationError(
            f"trial {i} has probability zero under every behaviour policy at step {s - int(batch.offsets[i])} "
            "(its logged actions contradict its behaviour policy)"
        )
    return acc


_PREFIX_DENSITY: "weakref.WeakKeyDictionary[ReplayData, np.ndarray]" = weakref.WeakKeyDictionary()


def prefix_log_density(data: ReplayData) -> np.ndarray:
    """:func:`compute_prefix_log_density`, computed once per :class:`ReplayData` (they do
    not depend on the target)."""
    out = _PREFIX_DENSITY.get(data)
    if out is None:
        data.check_returns()
        out = _PREFIX_DENSITY[data] = compute_prefix_log_density(data)
    return out


# --------------------------------------------------------------------------- estimator
@dataclass(frozen=True)
class PerDecisionEstimator:
    """Per-decision importance sampling with balance-heuristic prefix denominators,
    normalised or not (see the module docstring). Holds only its setting; data is passed
    to :meth:`estimate`, which returns the same :class:`Estimate` as
    :class:`~isreplay.estimators.MixtureEstimator`."""

    normalized: bool = True

    @property
    def name(self) -> str:
        return "per-decision-normalized" if self.normalized else "per-decision-unnormalized"

    def log_weights(self, target: Policy, data: ReplayData) -> np.ndarray:
        """``[N]`` log w_{i,t} = log A_t(hⁱ, π) − log p̄_t(hⁱ) for every step."""
        return target.prefix_log_likelihood(data.batch) - prefix_log_density(data)

    def result(self, target: Policy, data: ReplayData) -> PerDecisionResult:
        lw = self.log_weights(target, data)
        if np.isnan(lw).any():
            raise EstimationError("the target's importance weights are not numbers (NaN log-likelihood)")
        fn = per_decision_normalized if self.normalized else per_decision_unnormalized
        return fn(lw, data.batch.rewards, data.batch.offsets)

    def estimate(self, target: Policy, data: ReplayData) -> Estimate:
        if data.n_trials == 0:
            raise EstimationError("no trials to estimate from")
        r = self.result(target, data)
        violations, unchecked = check_support(target, data)
        sources = {
            name: SourceEstimate(float(r.value[k]), float(r.stderr[k]), float(r.ess), float(r.sum_sq_weights),
                                 float(r.max_weight_share), float(r.return_ess[k]))
            for k, name in enumerate(data.batch.sources)
        }
        if not r.degenerate and not (np.all(np.isfinite(r.value)) and np.isfinite(r.ess)):
            raise EstimationError("the per-decision estimate is not a finite number (weights overflow)")
        return Estimate(
            self.name,
            data.n_trials,
            sources,
            n_propensity_trials=0,
            support_violations=violations,
            degenerate=r.degenerate,
            unchecked=unchecked,
        )
