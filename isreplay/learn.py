"""The live learning loop (thesis §2.6, §3.3): optimise on the estimate, run, append, repeat.

Each iteration optimises the estimate over everything in the store, runs one trial
with the chosen policy, and appends trial and policy to the same store (atomically),
so an interrupted run loses nothing and a rerun continues where it stopped.

One learning run at a time per store: :func:`learn` and :func:`reinforce` hold an
advisory lock (``fcntl.flock`` on ``STORE/.lock``) from reading the store to the last
append, and a second run on the same store is refused at once (:func:`learner_lock`),
so two runs cannot both fill the store to ``n_trials`` and overshoot it together.
Ctrl-C raises :class:`isreplay.simulate.Interrupted`, which counts the trials kept.

Caches are updated incrementally: adding a trial to an n-trial store costs O(n)
likelihood evaluations, one new row (the new trial under every behaviour policy) and
one new column (every trial under the new policy) of the behaviour-likelihood
matrix (:class:`IncrementalReplay`). The estimates of previously sampled policies
(the search's starting points) are kept exactly for a bounded candidate set (the
best and the most recent) every iteration and recomputed for all sampled policies
whenever the store doubles, which keeps their cost O(n) per iteration amortised.
"""

from __future__ import annotations

import itertools
import math
import os
import warnings
from contextlib import contextmanager
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Callable, Iterator, Literal, Sequence

import numpy as np
import pyarrow.parquet as pq

from isreplay.data import Trial, TrialBatch
from isreplay.errors import IsReplayError, PolicyError, StoreError
from isreplay.estimators import (STORED_WEIGHTS_MIN, ReplayData, StoredWeights, behaviour_log_likelihoods,
                                 logsumexp_rows)
from isreplay.policies import DEFAULT_FLOOR, Policy
from isreplay.search import (SEARCH_FTOL, TRUST_GEOMETRIES, ConvergenceWarning, optimize_policy, per_decision_applies,
                             sampled_value)
from isreplay.simulate import Interrupted, run_trial, vector_rollout, world_seed
from isreplay.store import Store, policy_id_for

try:
    import fcntl
except ImportError:  # pragma: no cover - not POSIX: no advisory locks
    fcntl = None

CANDIDATES = 16
#: :class:`IncrementalReplay` grows the per-decision denominators a trial at a time once
#: the store holds more (step, behaviour policy) pairs than this (one block of
#: :func:`isreplay.per_decision.compute_prefix_log_density`); below, they are recomputed
#: from scratch each trial (O(N·P), bit for bit what they were). Taxi-v4 at 400 trials:
#: 76,000 steps x 400 policies, 0.65-1 s a trial recomputed.
INCREMENTAL_PREFIX_ELEMENTS = 2_000_000
#: Greedy trials in a row that returned exactly the estimate before a neighbour is tried.
STALL_WINDOW = 2

#: ``learn(trust_radius=r)``: the radius after k stored trials in batches of B is
#: r·√(D/(D + k/B)) with this D (``--trust-decay``), the shrink of
#: ``benchmarks/fig5_5_trust_region.py``'s measured runs.
TRUST_DECAY = 50.0


# --------------------------------------------------------------------------- incremental mixture
class IncrementalReplay:
    """:class:`ReplayData` that grows a trial at a time with O(n) work per trial.

    Keeps, for every trial i with a spec'd behaviour policy, the unnormalised mixture
    log-sum Lᵢ = logsumexp_j log A(hⁱ, πʲ) over the policies of all such trials (with
    multiplicity); log p̄(hⁱ) = Lᵢ − log n.
    """

    def __init__(self, data: ReplayData, reuse_columns: bool = False, keep_stored_weights: bool = True):
        self.data = data
        #: keep the last policy's column of log-likelihoods for its next trial (``learn
        #: --batch``). Off by default: the kept column differs from a fresh one in the last
        #: bit (trials padded to another length sum in another order), and greedy learning
        #: in worlds with tied returns turns on the last bit (Cooperate-v0's phases)
        self.reuse_columns = reuse_columns
        self.policies: list[Policy | None] = list(data.policies)
        self.policy_ids: list[str] = list(data.policy_ids or [str(j) for j in range(len(self.policies))])
        self.index = {pid: j for j, pid in enumerate(self.policy_ids)}
        self.counts = np.bincount(data.policy_index[~data.propensity_trials], minlength=len(self.policies)).astype(float)
        n_spec = int(self.counts.sum())
        ld = data.log_density
        self.log_sum = np.where(data.propensity_trials, ld, ld + (np.log(n_spec) if n_spec else 0.0))
        #: unnormalised per-step log-sums of the per-decision denominators, while they are
        #: grown a trial at a time (:meth:`_grow_prefix_density`); ``None`` otherwise
        self._prefix_sum: np.ndarray | None = None
        #: (policy id, log A(hⁱ, π) of every stored trial) for the last trial's policy
        self._column: tuple[str, np.ndarray] | None = None
        #: every stored trial under every stored policy (:class:`StoredWeights`), once the
        #: store holds STORED_WEIGHTS_MIN (trial, policy) pairs; ``False``: given up, or not
        #: wanted (``keep_stored_weights=False``: the loop's greedy one-source search scores
        #: its stored policies by :class:`SampledEstimates` instead)
        self._stored: StoredWeights | None | bool = None if keep_stored_weights else False
        #: the stored trials' arrays, grown in place as trials are added (built at the first add)
        self._growing: _GrowingBatch | None = None

    @property
    def n_spec(self) -> int:
        return int(self.counts.sum())

    def add(self, trial: Trial, policy: Policy, policy_id: str, trial_id: str | None = None) -> ReplayData:
        """Append one trial gathered under ``policy``; returns the updated data."""
        old = self.data
        new_batch = TrialBatch.from_trials([trial], old.batch.n_actions, old.batch.n_observations, old.batch.sources)
        j = self.index.get(policy_id)
        is_new = j is None
        if is_new:
            j = len(self.policies)
            self.policies.append(policy)
            self.policy_ids.append(policy_id)
            self.index[policy_id] = j
            self.counts = np.append(self.counts, 0.0)
        # new column: every old trial under the new trial's policy (kept from the last
        # add when that was the same policy, e.g. a batch of trials of one policy)
        if self._column is not None and self._column[0] == policy_id and len(self._column[1]) == old.n_trials:
            col = self._column[1]
        else:
            col = policy.log_likelihood(old.batch) if old.n_trials else np.zeros(0)
        spec_old = ~old.propensity_trials
        log_sum = self.log_sum.copy()
        log_sum[spec_old] = np.logaddexp(log_sum[spec_old], col[spec_old])
        # new row: the new trial under every spec'd behaviour policy (with multiplicity)
        self.counts[j] += 1
        used = np.flatnonzero(self.counts > 0)
        row = behaviour_log_likelihoods(new_batch, [self.policies[k] for k in used])
        if isinstance(self._stored, StoredWeights):
            full = row[0].copy() if len(used) == len(self.policies) else None
            if full is None and all(q is not None for q in self.policies):
                full = behaviour_log_likelihoods(new_batch, self.policies)[0]
            if full is None or not self._stored.add(col if is_new else None, full):
                self._stored = False
        if self.reuse_columns:
            self._column = (policy_id, np.append(col, row[0, int(np.flatnonzero(used == j)[0])]))
        row += np.log(self.counts[used])[None, :]
        log_sum = np.append(log_sum, logsumexp_rows(row))
        self.log_sum = log_sum
        if self._growing is None:
            self._growing = _GrowingBatch(old.batch)
        batch = self._growing.append(new_batch)
        prop = np.append(old.propensity_trials, False)
        logged = None if old.logged_logp is None else np.append(old.logged_logp, np.nan)
        data = ReplayData(
            batch, self.policies, np.append(old.policy_index, j), logged, list(self.policy_ids),
            None if old.trial_ids is None else list(old.trial_ids) + [trial_id or f"trial-{old.n_trials}"],
        )
        density = np.where(prop, log_sum, log_sum - np.log(self.n_spec))
        data._log_density = density
        self._attach_stored(data)
        self._grow_prefix_density(old, data, new_batch, policy, used)
        self.data = data
        return data

    def _attach_stored(self, data: ReplayData) -> None:
        """Give ``data`` the :class:`StoredWeights` of its trials and policies: built once
        the store is large enough (:data:`STORED_WEIGHTS_MIN` pairs, every policy spec'd,
        and not past :data:`~isreplay.estimators.STORED_WEIGHTS_MAX`), then grown by
        :meth:`add`; never again once given up."""
        if self._stored is None and data.n_trials * len(self.policies) >= STORED_WEIGHTS_MIN:
            if all(q is not None for q in self.policies) and StoredWeights.fits(data.n_trials, len(self.policies)):
                self._stored = StoredWeights(behaviour_log_likelihoods(data.batch, self.policies))
            else:
                self._stored = False
        if isinstance(self._stored, StoredWeights) and (self._stored.n, self._stored.p) == (data.n_trials,
                                                                                          len(data.policies)):
            data._stored_weights = self._stored

    def _grow_prefix_density(self, old: ReplayData, data: ReplayData, new_batch: TrialBatch, policy: Policy,
                             used: np.ndarray) -> None:
        """The per-decision denominators of ``data`` from those of ``old``, where ``old``
        has them (:func:`isreplay.per_decision.prefix_log_density`), the same way as the
        whole-history ones: the unnormalised prefix log-sums of the old steps take the new
        trial's policy once more (one new column, O(N)) and the new trial's steps are
        scored under every behaviour policy with its multiplicity (one new row), instead
        of the [N, P] recomputation (O(N·P) per trial). The same sums added in another
        order: equal to :func:`isreplay.per_decision.compute_prefix_log_density` up to
        rounding, so a search on them may take another path. Only for stores of more than
        :data:`INCREMENTAL_PREFIX_ELEMENTS` (step, behaviour policy) pairs: on smaller ones
        (every world the tests pin) that function recomputes them, as before. Left to it
        too (nothing kept) for anything unusual: a step with no finite density, a class
        without prefix likelihoods, a non-finite return."""
        from isreplay.per_decision import _PREFIX_DENSITY, behaviour_prefix_log_likelihoods

        have = _PREFIX_DENSITY.get(old)
        if (have is None or data.batch.n_steps_total * len(used) <= INCREMENTAL_PREFIX_ELEMENTS
                or np.any(data.propensity_trials) or not np.isfinite(new_batch.returns).all()):
            self._prefix_sum = None
            return
        acc = self._prefix_sum
        if acc is None or len(acc) != old.batch.n_steps_total:
            acc = have + np.log(old.n_trials)
        try:
            col = policy.prefix_log_likelihood(old.batch)
            row = behaviour_prefix_log_likelihoods(new_batch, [self.policies[k] for k in used])
        except (PolicyError, NotImplementedError):
            self._prefix_sum = None
            return
        row += np.log(self.counts[used])[None, :]
        acc = np.concatenate([np.logaddexp(acc, col), logsumexp_rows(row)])
        out = acc - np.log(data.n_trials)
        if not np.isfinite(out).all():
            self._prefix_sum = None
            return
        self._prefix_sum = acc
        _PREFIX_DENSITY[data] = out


def _flat(data: ReplayData, sources: list[int]) -> bool:
    r = data.batch.returns[:, sources]
    return bool(len(r) and np.all(r == r[0]))


#: A stored policy within this distance (in every parameter) of a neighbour of the greedy
#: choice counts as that neighbour already tried (the greedy choice itself moves by
#: small amounts between iterations).
NEIGHBOUR_TOL = 0.05


def _stalled(data: ReplayData, source: int, estimate: float | None, window: int) -> bool:
    """The last ``window`` trials all returned exactly the chosen policy's estimate, and
    that is the best stored return: the estimate is flat where the search ends and the
    next greedy trial would most likely repeat them.

    It also fires where a stochastic policy happened to repeat its return (left-right's
    (0.5, 0.999) scoring 71 twice). Restricting it to identical histories, or to a
    near-deterministic greedy policy, was measured (issue 13) and not adopted: fig 3.4's
    internal memory fell from 8/10 to 7/10 within 50 trials (seed 7 had escaped a
    3-delivery controller through such a trial) and external memory from 4/10 to 2-3/10,
    while left-right's `learn --out` reading did not change (8/10 at 10 trials, 25/40 held
    out, against 24/40)."""
    r = data.batch.returns[:, source]
    if estimate is None or window <= 0 or len(r) < window:
        return False
    last = r[-window:]
    return bool(np.all(last == last[0]) and abs(estimate - last[0]) <= 1e-6 * max(1.0, abs(estimate))
                and last[0] >= r.max())


#: What ``learn --out`` writes (one source, greedy): among the re-optimised policy on the
#: final store and the best-estimated stored policies, the one with the largest
#: R̂ − c·σ̂·√Σw̃², with σ̂ the standard deviation of the stored returns of the source and
#: c = FINAL_PESSIMISM: the estimate less c times its standard error were the returns'
#: spread the same everywhere (σ̂√Σw̃² = σ̂/√ESS). It prefers a policy the data supports
#: to one that a few lucky trials carry. Measured with the per-decision search (learn
#: --trials n --out, judged exactly): left-right, ≥ 95 % of the optimum on seeds 0-9 /
#: 100-139, c = 1 and c = 0.5 alike: 10/10, 38/40 at n = 10; 10/10, 39/40 at 20; 10/10,
#: 39/40 at 30; 10/10, 40/40 at 50. The tiger (2-state controllers, 100 trials, seeds
#: 0-9, benchmarks/tiger_options.py): c = 1 gives -11.90, -11.66, -11.77, -11.76, -18.39,
#: -9.75, -10.88, -13.70, -3.66, -14.30 (mean -11.78); c = 0.5 the same but -219.59 on
#: seed 2 (a controller estimated at +39 on ESS 2.5) and -3.36 on 8 (mean -32.53);
#: c = 1.5 and 2, re-choosing on the stores of seeds 0-4, lose up to 2.6 elsewhere.
#: (With the whole-history search, c = 0.5 was chosen: c = 1 and 2 gave 7/10 at n = 10.)
FINAL_PESSIMISM = 1.0
#: Single-source greedy learning (``learn`` without a chooser, normalised) searches, and
#: chooses what ``--out`` writes, on the per-decision normalised estimate
#: (:mod:`isreplay.per_decision`; each step's reward weighted by the importance ratio of
#: its own prefix) instead of the whole-history one (eq. 2.2), where every trial's
#: behaviour policy is known and the class has prefix likelihoods
#: (:func:`isreplay.search.per_decision_applies`; decided on each store: while every trial
#: earns only at its last step eq. 2.2 serves, :func:`isreplay.search.terminal_rewards_only`).
#: The whole-history estimate credits an
#: action with the return of every later step of the trials that match the whole history,
#: so the greedy choice chases a few lucky trials (issue 13). Measured (issue 13, seeds
#: exact): left-right ``learn --policy-class tabular --trials n --out`` ≥ 95 % of the
#: optimum on 10/10 seeds 0-9 at n = 10, 20, 30, 50 (whole-history: 8, 10, 10, 10) and on
#: 38/40 held-out seeds 100-139 at n = 10 (24/40), 39/40 at n = 20 and 30 (38/40, 39/40),
#: 40/40 at n = 50; the tiger
#: (``fsc``, 2 memory states, 100 trials, seeds 0-4): −15.2, −15.0, −13.5, −13.2, −33.5
#: (−24.2, −46.6, −14.8, −31.5, −64.8), still not all above always-listen's −10;
#: load-unload's 2-state controller (fig 3.4) ≥ 12 deliveries within 50 trials on 9/10
#: seeds, median first trial 29 (whole-history: 8/10, 34). Phased learning
#: (:func:`learn_phased`: joint, mixture, bounded) stays on the whole-history estimate.
PER_DECISION = True


def pessimistic_score(value: float, sum_sq: float, sigma: float, c: float = FINAL_PESSIMISM) -> float:
    """R̂ − c·σ̂·√Σw̃² (see :data:`FINAL_PESSIMISM`); −inf for an undefined estimate."""
    if not (np.isfinite(value) and np.isfinite(sum_sq)):
        return -np.inf
    return float(value - c * sigma * np.sqrt(max(sum_sq, 0.0)))


def final_choice(
    data: ReplayData, template: Policy, greedy: Policy, greedy_value: float, greedy_sum_sq: float,
    sampled_values: dict[int, tuple[float, float]], source: int, c: float = FINAL_PESSIMISM,
) -> tuple[Policy, float]:
    """The policy ``learn`` reports (``--out``): the greedy optimum of the final store or
    a stored policy of ``template``'s class among ``sampled_values`` (index → (R̂, Σw̃²),
    or key → (policy, R̂, Σw̃²) for policies that are not stored),
    whichever scores the largest :func:`pessimistic_score`; returns it and its estimate R̂."""
    r = data.batch.returns[:, source]
    sigma = float(r.std()) if len(r) > 1 else 0.0
    best, best_value = greedy, greedy_value
    best_score = pessimistic_score(greedy_value, greedy_sum_sq, sigma, c)
    for j, entry in sorted(sampled_values.items(), key=lambda kv: kv[0]):
        # (R̂, Σw̃²) of stored policy j, or (policy, R̂, Σw̃²) of a policy not stored
        p, (v, ssq) = (data.policies[j], entry) if len(entry) == 2 else (entry[0], entry[1:])
        if p is None or type(p) is not type(template) or p.n_params != template.n_params:
            continue
        score = pessimistic_score(v, ssq, sigma, c)
        if score > best_score:
            best, best_value, best_score = p, float(v), score
    return best, best_value


def soften(policy: Policy, eps: float) -> Policy:
    """``policy`` with each of its distributions mixed with the uniform one so that every
    entry is at least ``eps``: p' = (1 − kε)·p + ε for a distribution of k entries (no
    change to one that already has every entry ≥ ε, nor to a class without
    distributions, e.g. Boltzmann weights)."""
    theta = np.array(policy.params, dtype=float)
    changed = False
    for a, b in policy.constraints().blocks:
        k = b - a
        if k > 1 and theta[a:b].min() < eps and k * eps < 1:
            theta[a:b] = (1 - k * eps) * theta[a:b] + eps
            changed = True
    return policy.with_params(theta) if changed else policy


def _neighbours(policy: Policy, floor: float) -> list[tuple[int, Policy]]:
    """(distributions moved, neighbour) for every neighbour, fewest moved first."""
    c = policy.constraints(floor)
    theta = np.array(policy.params, dtype=float)
    out = []
    for decision in policy.decisions():
        blocks = [c.blocks[b] for b in decision if c.blocks[b][1] - c.blocks[b][0] >= 2]
        if not blocks:
            continue
        tops = tuple(int(np.argmax(theta[s:e])) for s, e in blocks)
        for choice in itertools.product(*[range(e - s) for s, e in blocks]):
            moved = sum(k != top for k, top in zip(choice, tops))
            if moved == 0:
                continue
            t = theta.copy()
            for (s, e), k in zip(blocks, choice):
                t[s:e] = floor
                t[s + k] = 1.0 - floor * (e - s - 1)
            out.append((moved, policy.with_params(t)))
    out.sort(key=lambda m: m[0])  # stable: decisions keep their order within a count
    return out


def neighbours(policy: Policy, floor: float = DEFAULT_FLOOR) -> list[Policy]:
    """Every policy that differs from ``policy`` in one decision
    (:meth:`~isreplay.policies.Policy.decisions`: a table's row; for a factored table,
    one observation's joint action), moved to another vertex: each distribution of the
    decision puts 1 − floor·(k − 1) on one entry, and the entries chosen are not all
    ``policy``'s most likely ones. Ordered by how many distributions change their most
    likely entry (one first). Distributions of fewer than two entries cannot move;
    Boltzmann weights (no simplex) have no neighbours."""
    return [p for _, p in _neighbours(policy, floor)]


def untried_neighbours(data: ReplayData, policy: Policy, floor: float = DEFAULT_FLOOR) -> list[Policy]:
    """The :func:`neighbours` of ``policy`` that no stored behaviour policy matches
    (within :data:`NEIGHBOUR_TOL` in every parameter), of those the ones that move the
    fewest distributions: all single moves are tried before any double one."""
    nbs = _neighbours(policy, floor)
    if not nbs:
        return []
    stored = [p.params for p in data.policies
              if p is not None and type(p) is type(policy) and p.n_params == policy.n_params]
    tried = np.zeros(len(nbs), dtype=bool)
    if stored:
        targets, seen = np.array([q.params for _, q in nbs]), np.array(stored)
        for start in range(0, len(seen), 1024):  # [neighbours, chunk, d] at a time
            chunk = seen[start:start + 1024]
            tried |= (np.abs(targets[:, None, :] - chunk[None, :, :]).max(axis=2) <= NEIGHBOUR_TOL).any(axis=1)
    left = [(m, q) for (m, q), t in zip(nbs, tried) if not t]
    return [q for m, q in left if m == left[0][0]] if left else []


class _Growing:
    """An array grown along its first axis in a buffer of doubling capacity: each
    :meth:`append` copies only what it adds (amortised), and returns a view of the first
    rows. Views handed out earlier stay valid: rows are only ever written past them, and
    a larger buffer (or a wider dtype, ``numpy.result_type``, as a concatenation would
    give) is a new array."""

    def __init__(self, a: np.ndarray):
        self.buf, self.n = np.asarray(a), len(a)

    def append(self, b: np.ndarray) -> np.ndarray:
        need = self.n + len(b)
        dtype = np.result_type(self.buf.dtype, b.dtype)
        if need > len(self.buf) or dtype != self.buf.dtype:
            grown = np.empty((max(need, 2 * len(self.buf), 16),) + self.buf.shape[1:], dtype=dtype)
            grown[: self.n] = self.buf[: self.n]
            self.buf = grown
        self.buf[self.n : need] = b
        self.n = need
        return self.buf[:need]


class _GrowingBatch:
    """A :class:`TrialBatch` grown a trial at a time by :class:`_Growing` arrays: appending
    a trial costs its own steps, not a copy of every stored step (the learning loop's
    store after k trials, O(k) steps, was copied at every trial)."""

    def __init__(self, batch: TrialBatch):
        self.meta = (batch.n_actions, batch.n_observations, batch.sources)
        self.parts = [_Growing(a) for a in (batch.observations, batch.actions, batch.rewards, batch.offsets,
                                            batch.returns)]

    def append(self, b: TrialBatch) -> TrialBatch:
        obs, act, rew, off, ret = self.parts
        offsets = off.append(b.offsets[1:] + off.buf[off.n - 1])
        return TrialBatch(obs.append(b.observations), act.append(b.actions), rew.append(b.rewards), offsets,
                          *self.meta, ret.append(b.returns))


# --------------------------------------------------------------------------- sampled estimates
class SampledEstimates:
    """Estimates (value, Σ w̃²) of previously sampled policies, the search's starting points.

    Exact for a bounded candidate set each iteration (the best ``k`` known and the ``k``
    most recent policies), and for every sampled policy whenever the store has doubled
    since the last full pass (O(n) amortised per trial).
    """

    def __init__(self, source: int, normalized: bool, k: int = CANDIDATES, per_decision: bool = False):
        self.source, self.normalized, self.k, self.per_decision = source, normalized, k, per_decision
        self.values: dict[int, tuple[float, float]] = {}
        self.last_full = 0

    def _estimate(self, data: ReplayData, j: int) -> tuple[float, float]:
        return sampled_value(data.policies[j], data, self.source, self.normalized, self.per_decision)

    def refresh(self, data: ReplayData, candidates: list[int]) -> dict[int, tuple[float, float]]:
        n = data.n_trials
        if n >= 2 * self.last_full or self.last_full == 0:
            self.values = {j: self._estimate(data, j) for j in candidates}
            self.last_full = max(n, 1)
            return self.values
        allowed = set(candidates)
        known = sorted((j for j in self.values if j in allowed), key=lambda j: -self.values[j][0])
        recent = candidates[-self.k:]
        for j in set(known[: self.k]) | set(recent):
            self.values[j] = self._estimate(data, j)
        return self.values


# --------------------------------------------------------------------------- the loop
@dataclass(frozen=True)
class Iteration:
    trial_number: int
    policy: Policy
    policy_id: str
    returns: np.ndarray
    estimate: float | None
    sum_sq_weights: float | None
    converged: bool | None
    explored: bool = False  # the policy run was a neighbour of the greedy choice (stalled estimate)
    greedy: Policy | None = None  # the greedy choice, where a neighbour ran instead
    phase: str | None = None  # the phase of a phased run (:func:`learn_phased`), e.g. "source1", "joint"
    random: bool = False  # the policy run was drawn at random (--explore random, or a flat estimate)


@dataclass
class LearnResult:
    iterations: list[Iteration] = field(default_factory=list)
    best: Policy | None = None
    best_estimate: float | None = None
    n_trials: int = 0
    stopped_stable: bool = False
    #: what the final store says of ``best``'s estimate: the effective sample size of its
    #: whole-history weights (``ess``, 1/Σw̃²), the largest weight's share and the
    #: estimator's notes (low ESS, support violations); set by ``api.learn_in_env``
    best_support: dict | None = None
    #: the final store's trials as the loop holds them (its incremental mixture included),
    #: so what reports on ``best`` need not read the store again
    data: ReplayData | None = field(default=None, repr=False)

    def to_dict(self, sources: tuple[str, ...]) -> dict:
        support = self.best_support or {}
        return {
            "n_trials": self.n_trials,
            "n_new_trials": len(self.iterations),
            "best_estimate": self.best_estimate,
            "best_ess": support.get("ess"),
            "best_max_weight_share": support.get("max_weight_share"),
            "best_notes": list(support.get("notes", [])),
            "best_policy": None if self.best is None else self.best.to_spec(),
            "stopped_stable": self.stopped_stable,
            "returns": [{s: float(it.returns[k]) for k, s in enumerate(sources)} for it in self.iterations],
            "neighbour_trials": [it.trial_number for it in self.iterations if it.explored],
            "random_trials": [it.trial_number for it in self.iterations if it.random],
            "best_constraints": list(support.get("constraints", [])),
            "phases": [it.phase for it in self.iterations],
            "phase_spans": phase_spans(self.iterations),
        }


#: Trial k of a seeded learning run uses the seed S · SEED_STRIDE + k.
SEED_STRIDE = 1_000_003
#: The advisory lock file of a learning run, in the store directory.
LOCK_NAME = ".lock"


def _trial_seed(seed: int | None, k: int) -> int | None:
    return None if seed is None else seed * SEED_STRIDE + k


def batch_trials(env, policy: Policy, seed: int | None, first: int, count: int) -> list[Trial] | None:
    """Trials ``first`` … ``first + count − 1`` of a learning run (seed ``seed``), all run
    by ``policy``, simulated at once where :func:`~isreplay.simulate.vector_rollout` can
    (isreplay's finite worlds, the robot, the market worlds; not the toy-text worlds,
    whose vectorised trials end early with other draws), else ``None``. Each is the
    trial :func:`~isreplay.simulate.run_trial` gives it: its policy draws the
    uniforms of ``default_rng(s)`` and its world is reset with ``world_seed(s)``, s =
    :func:`_trial_seed` of its number. ``learn --batch B`` runs each chosen policy for B
    trials in a row; one step loop over all of them replaces B loops through
    ``env.step``."""
    rollout = vector_rollout(env, policy) if count > 1 else None
    if rollout is None or not rollout.same_as_env:
        return None
    d, rng = rollout.uniforms_per_trial, np.random.default_rng()  # rng draws only when unseeded
    if seed is None:
        u_policy, seeds = rng.random((count, d)), None
    else:
        trial_seeds = [_trial_seed(seed, k) for k in range(first, first + count)]
        u_policy = np.stack([np.random.default_rng(s).random(d) for s in trial_seeds])
        seeds = [world_seed(s) for s in trial_seeds]
    batch = rollout.trials(count, u_policy, seeds, rng)
    return [replace(batch.trial(i), seed=None if seeds is None else seeds[i]) for i in range(count)]


def _reason(e: OSError) -> str:
    if e.strerror:
        return e.strerror
    text = str(e).strip()
    return text.splitlines()[0] if text else type(e).__name__


@contextmanager
def learner_lock(store: Store) -> Iterator[None]:
    """Hold the store's learning lock: an exclusive ``fcntl.flock`` on ``STORE/.lock``
    (created if missing), released when the run ends or its process dies.

    Raises :class:`StoreError` at once, before anything is written, when another run
    holds it, or when the store cannot be written (read-only).
    """
    if fcntl is None:  # pragma: no cover
        yield
        return
    path = store.path / LOCK_NAME
    try:
        fd = os.open(path, os.O_RDWR | os.O_CREAT, 0o666)
    except OSError as e:
        raise StoreError(f"{store.path}: cannot write to the store ({_reason(e)}), so cannot learn in it") from None
    try:
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            raise StoreError(
                f"{store.path}: another learn run is using this store (it holds {path}); "
                "wait for it to end, then run this command again to continue"
            ) from None
        except OSError as e:
            raise StoreError(f"{path}: cannot lock the store ({_reason(e)})") from None
        yield
    finally:
        os.close(fd)


def stored_trial_count(store: Store | str | os.PathLike) -> int | None:
    """The trials in ``store`` (a :class:`Store` or a path; 0 where no store is yet) now,
    from the Parquet footers of its trial files (no data read); ``None`` when a file
    cannot be read."""
    try:
        if isinstance(store, Store):
            files = store.trial_files()
        else:
            d = Path(store) / "trials"
            files = [p for p in d.glob("*.parquet") if not p.name.startswith(".")] if d.is_dir() else []
        return sum(pq.read_metadata(p).num_rows for p in files)
    except Exception:
        return None


def _append(store: Store, trial: Trial, policy: Policy, first: int, run: int) -> str:
    """Append one trial; an OSError (a full disk) becomes a one-line StoreError that
    says what this run kept (``run`` trials appended, the store had ``first``)."""
    try:
        (tid,) = store.append([trial], policy)
    except OSError as e:
        raise StoreError(
            f"{store.path}: cannot append a trial ({_reason(e)}); {run} trial(s) from this run are in the "
            f"store ({first + run} in all)"
        ) from None
    return tid


@contextmanager
def _counting_interrupts(store: Store, first: int, kept: Callable[[], int]) -> Iterator[None]:
    """Turn Ctrl-C into :class:`Interrupted` with the trials kept (counted on disk)."""
    try:
        yield
    except Interrupted:
        raise
    except KeyboardInterrupt:
        total = stored_trial_count(store)
        raise Interrupted(store.path, kept() if total is None else total - first, total) from None


def learn(
    env,
    store: Store,
    template: Policy,
    n_trials: int,
    *,
    source: int = 0,
    normalized: bool = True,
    theta_max: float | None = None,
    seed: int | None = None,
    explore: Literal["greedy", "random"] = "greedy",
    init: Policy | None = None,
    random_policy: Callable[[np.random.Generator], Policy] | None = None,
    until_stable: int | None = None,
    progress: Callable[[Iteration], None] | None = None,
    choose: Callable[[ReplayData], tuple[Policy, float | None, float | None, bool]] | None = None,
    floor: float = DEFAULT_FLOOR,
    flat_sources: list[int] | None = None,
    stall_window: int | None = STALL_WINDOW,
    search_tol: float = SEARCH_FTOL,
    final_pessimism: float | None = FINAL_PESSIMISM,
    per_decision: bool = PER_DECISION,
    search_pessimism: float = 0.0,
    explore_floor: float | None = None,
    batch: int = 1,
    trust_radius: float | None = None,
    trust_decay: float | None = TRUST_DECAY,
    trust_geometry: str = "whole",
) -> LearnResult:
    """Run the importance-sampling learning loop until ``store`` holds ``n_trials`` trials.

    Args:
      template: a policy of the class to search (its shape; its values are the default
        first policy when ``init`` is not given).
      explore: ``greedy`` optimises the estimate (§2.6); ``random`` samples policies
        with ``random_policy`` (the right-hand columns of thesis fig 2.4).
      theta_max: controlled search (§3.3): only policies with Σ w̃² ≤ θ.
      until_stable: stop early by the rule of §5.2.3 over a window of this many trials
        (the thesis used 20; see :func:`is_stable`).
      choose: replaces the single-source search: ``choose(data)`` returns
        ``(policy, estimate, Σ w̃², converged)`` (multiple objectives, thesis ch. 4).
      flat_sources: the sources whose estimates drive the choice (default ``[source]``);
        while every stored return of all of them is equal, the estimate is flat and
        carries no direction, so a policy is drawn with ``random_policy`` instead.
      stall_window: greedy single-source search only. When the last ``stall_window``
        trials all returned exactly the chosen policy's estimate and that is the best
        stored return, the normalised estimate (which cannot exceed the best observed
        return) is flat around the choice and the greedy policy would repeat those
        trials; in deterministic worlds the loop then sits on a local optimum (e.g.
        an 11-delivery controller in load-unload). The next trial then runs one of the
        greedy choice's :func:`neighbours` (one decision moved to another vertex) that
        no stored policy matches yet, drawn at random among those that change the
        fewest distributions (a move or a memory write before both), recorded as
        ``Iteration.explored``; once every neighbour has been run the greedy choice
        runs again. ``None`` or 0 disables it.
      search_tol: the single-source search's relative stopping tolerance
        (:data:`isreplay.search.SEARCH_FTOL`; ``ftol`` of :func:`optimize_policy`).
      per_decision: single-source greedy search with the normalised estimator: search and
        choose on the per-decision normalised estimate (:data:`PER_DECISION`, the default)
        where :func:`isreplay.search.per_decision_applies`, else on eq. 2.2's; the
        estimates in :class:`Iteration` are then per-decision ones.
      explore_floor: greedy single-source search only: the policy run is the greedy
        choice :func:`soften`-ed so every probability of its distributions is at least
        this (ε-exploration; Boltzmann weights are run as they are); the search and the
        reported ``best`` keep ``floor``. The greedy choice is ``Iteration.greedy``.
        The reported ``best`` is chosen among the greedy choices behind the policies
        run (not the softened policies themselves) and the final greedy optimum. Off by
        default: measured on the tiger (issue 13, ``benchmarks/tiger_options.py``) it did
        not make 2-state controllers learned in 100 trials reliably better than always
        listening (ε = 0.02, seeds 0-4: exact −11.7, −11.7, −10.3, −3.6, −7.6; ε = 0.01
        and 0.05: means −21.9 and −17.5, against −18.1 without it); on the market table
        (issue 16, seed 0, before ``best`` left out the softened policies) ε = 0.02 and
        0.05 lost 35-65 a day against the default's −54.5 (0.2) and −51.7 (1.0).
      search_pessimism: greedy single-source search only: maximise
        R̂ − c·σ̂·√Σw̃² (:func:`isreplay.search.pessimistic_penalty`, the score
        :func:`final_choice` uses) instead of R̂, so the policy run is one the data
        supports. Off (0) by default: on the tiger, c = 0.5, 1, 2 gave seeds 0-4
        means −20.5, −14.5, −17.8 against −18.1 without it; on the market table (issue
        16, seed 0) it moved the gap to the best threshold from 20.6 to 9.3-26.4 at
        noise 0.2 and from 22.8 to 2.9-131 at 1.0 (θ 0.03, 0.1 or none), with no setting good at both.
      final_pessimism: what the result reports as ``best`` (``learn --out``), chosen on
        the final store with its last trial: with one source, :func:`final_choice` with
        this c (:data:`FINAL_PESSIMISM`; ``None``: the greedy optimum of the final store);
        with ``choose``, ``choose`` on the final store.
      trust_radius, trust_decay, trust_geometry: greedy single-source search only: each
        search is :func:`isreplay.search.trust_region_ascent` from the last policy run,
        within ``trust_radius``·√(D/(D + k/B)) of it after k stored trials (D
        ``trust_decay``, B ``batch``; 0: a constant radius), its steps and radius taken
        over the whole table or row by row (``trust_geometry``,
        :data:`isreplay.search.TRUST_GEOMETRIES`); ``best`` is that search on the final
        store. Off (``None``) by default.
    """
    if trust_geometry not in TRUST_GEOMETRIES:
        raise PolicyError(f"unknown trust geometry {trust_geometry!r} ({' or '.join(TRUST_GEOMETRIES)})")
    with learner_lock(store):
        data = store.load()
        inc = IncrementalReplay(data, reuse_columns=batch > 1, keep_stored_weights=choose is not None)
        want_per_decision = bool(per_decision and normalized)
        sampled = SampledEstimates(source, normalized, per_decision=False)

        def greedy_search(d: ReplayData):
            """The greedy search on ``d`` from the best sampled start, and the sampled estimates.
            Per-decision where it applies to ``d`` (:func:`per_decision_applies`: once some
            trial earns before its last step it applies to every later store, so the
            estimate switches at most once, and the sampled estimates are rebuilt then).
            With ``trust_radius``: the search within the trust region of the last policy
            run (no sampled estimates)."""
            nonlocal sampled
            per_decision = want_per_decision and per_decision_applies(d, template)
            if per_decision != sampled.per_decision:
                sampled = SampledEstimates(source, normalized, per_decision=per_decision)
            start = radius = None
            if trust_radius:
                start, radius, values = trust_center(d), trust_radius_at(d.n_trials), {}
            else:
                cands = [j for j, p in enumerate(d.policies) if p is not None and type(p) is type(template)
                         and p.n_params == template.n_params]
                values = sampled.refresh(d, cands)
            with warnings.catch_warnings():
                warnings.simplefilter("ignore", ConvergenceWarning)
                res = optimize_policy(d, template, source=source, normalized=normalized, theta_max=theta_max,
                                      sampled_values=values, floor=floor, ftol=search_tol,
                                      per_decision=per_decision, pessimism=search_pessimism,
                                      start=start, radius=radius, trust_geometry=trust_geometry)
            return res, values

        def trust_radius_at(n: int) -> float:
            return trust_radius * (math.sqrt(trust_decay / (trust_decay + n / batch)) if trust_decay else 1.0)

        def trust_center(d: ReplayData) -> Policy:
            """The last policy run (the greedy choice behind it where it was softened or a
            neighbour), else the last stored trial's policy if of the searched class, else
            the first policy."""
            if result.iterations:
                it = result.iterations[-1]
                return it.greedy if it.greedy is not None else it.policy
            last = d.policies[int(d.policy_index[-1])] if d.n_trials else None
            if last is not None and type(last) is type(template) and last.n_params == template.n_params:
                return last
            return init or template

        result = LearnResult(n_trials=data.n_trials)
        first = data.n_trials
        history: list[float] = []
        chosen: list[np.ndarray] = []
        pending: list[Trial] = []  # the rest of a batch, simulated at once (batch_trials)
        with _counting_interrupts(store, first, lambda: len(result.iterations)):
            for k in range(data.n_trials, n_trials):
                rng = np.random.default_rng(_trial_seed(seed, k) if seed is not None else None)
                est = ssq = conv = None
                greedy, explored, drawn = None, False, False
                reused = bool(batch > 1 and k % batch and result.iterations)
                if reused:  # the rest of a batch: the same policy
                    prev = result.iterations[-1]
                    policy, greedy, explored, drawn = prev.policy, prev.greedy, prev.explored, prev.random
                    est, ssq, conv = prev.estimate, prev.sum_sq_weights, prev.converged
                elif inc.data.n_trials == 0:
                    policy = init or template
                elif explore == "random":
                    if random_policy is None:
                        raise IsReplayError("random exploration needs a random_policy sampler")
                    policy, drawn = random_policy(rng), True
                elif random_policy is not None and _flat(inc.data, flat_sources if flat_sources is not None else [source]):
                    # every stored return of the maximised source(s) is the same: the estimate is
                    # flat and gives no direction, so greedy search would repeat itself; explore
                    policy, drawn = random_policy(rng), True
                elif choose is not None:
                    policy, est, ssq, conv = choose(inc.data)
                    drawn = bool(getattr(choose, "last_random", False))
                    result.best, result.best_estimate = policy, est
                else:
                    d = inc.data
                    res, _ = greedy_search(d)
                    policy, conv = res.policy, res.converged
                    s = res.estimate.sources[d.batch.sources[source]]
                    est, ssq = s.value, s.sum_sq_weights
                    result.best, result.best_estimate = policy, est
                    if stall_window and _stalled(inc.data, source, est, stall_window):
                        options = untried_neighbours(inc.data, policy, floor)
                        if options:
                            greedy, policy, explored = policy, options[int(rng.integers(len(options)))], True
                    if explore_floor and not explored:
                        softened = soften(policy, explore_floor)
                        if softened is not policy:
                            greedy, policy = policy, softened
                if batch > 1 and not reused:  # this policy runs until the next multiple of the batch
                    pending = batch_trials(env, policy, seed, k, min(n_trials, (k // batch + 1) * batch) - k) or []
                trial = pending.pop(0) if pending else run_trial(env, policy, rng, seed=_trial_seed(seed, k))
                tid = _append(store, trial, policy, first, len(result.iterations))
                pid = policy_id_for(policy.to_spec())
                inc.add(trial, policy, pid, tid)
                it = Iteration(k + 1, policy, pid, trial.returns, est, ssq, conv, explored, greedy=greedy, random=drawn)
                result.iterations.append(it)
                result.n_trials = k + 1
                if progress is not None:
                    progress(it)
                if est is not None and not reused:  # the stopping rule counts searches, not a batch's repeats
                    history.append(est)
                    chosen.append((policy if greedy is None else greedy).params)
                    if until_stable and is_stable(chosen, history, until_stable):
                        result.stopped_stable = True
                        break
        result.data = inc.data
        if inc.data.n_trials:
            # the policy to report (--out), chosen on the final store, last trial included:
            # one source, the pessimistic choice among the greedy optimum and the stored
            # policies (:func:`final_choice`); otherwise the chooser's choice on the data
            d = inc.data
            if choose is not None:
                result.best, result.best_estimate, _, _ = choose(d)
                return result
            res, values = greedy_search(d)
            s = res.estimate.sources[d.batch.sources[source]]
            if trust_radius:  # the step the next trial would run
                result.best, result.best_estimate = res.policy, s.value
                return result
            if explore_floor:
                # the stored policies were run softened: the candidates are instead the
                # greedy choices behind the most recent of them, so --out keeps ``floor``
                values, seen = {}, set()
                for it in reversed(result.iterations):
                    if it.greedy is not None and it.policy_id not in seen and len(values) < CANDIDATES:
                        seen.add(it.policy_id)
                        values[len(values)] = it.greedy
                values = {j: (p, *sampled_value(p, d, source, normalized, sampled.per_decision))
                          for j, p in values.items()}
            if final_pessimism is None:
                result.best, result.best_estimate = res.policy, s.value
            else:
                result.best, result.best_estimate = final_choice(
                    d, template, res.policy, s.value, s.sum_sq_weights, values, source, final_pessimism)
        return result


def is_stable(
    params: list[np.ndarray], estimates: list[float], window: int = 20, param_tol: float = 0.01, value_tol: float = 0.1
) -> bool:
    """The stopping rule of thesis §5.2.3: on ``window`` consecutive trials no policy
    parameter changed by more than ``param_tol`` and the estimated return of the chosen
    policy changed by no more than ``value_tol``."""
    if len(params) <= window or len(estimates) <= window:
        return False
    p = np.stack(params[-(window + 1):])
    e = np.asarray(estimates[-(window + 1):])
    return bool(np.all(np.abs(np.diff(p, axis=0)) <= param_tol) and np.all(np.abs(np.diff(e)) <= value_tol))


# --------------------------------------------------------------------------- phases
#: Joint learning (thesis §4.2, fig 4.1 step 1): the share of the run's trials that the
#: source phases take together, split evenly among the sources (30 % each of two); the
#: joint climb from their α-mixture runs the rest (:func:`source_phase_trials`).
SOURCE_PHASES_SHARE = 0.6
#: A source phase has at least this many trials, where the run has room for them.
MIN_PHASE_TRIALS = 10
#: The default probability floor of joint and mixture learning (``learn --joint``): the
#: joint climb from the mixture of near-deterministic per-source optima sees a
#: compromise only in trials that stray from them. Measured (cooperate world, 150
#: trials, seeds 0-4, exact): floor 0.02 reaches >= 18 on both sources on 4 of 5 seeds,
#: floor 1e-3 on none (it stays on the mixture's (14, 14) or its source-2 phase ends on
#: the lower arm).
JOINT_FLOOR = 0.02


@dataclass(frozen=True)
class Phase:
    """One stretch of a phased learning run (:func:`learn_phased`).

    ``name`` labels its trials (:attr:`Iteration.phase`). ``end``: the number of trials
    the store holds when the phase is over (``None``: the run's ``n_trials``); phase
    boundaries are trial counts of the store, so a rerun continues in the right phase.
    The phase either maximises ``source`` alone, by the single-source greedy loop of
    :func:`learn` (its stall escape and flat-estimate exploration included), or chooses
    each policy with ``choose`` (as :func:`learn` takes it). A chooser with a method
    ``phase_label(n)`` names each trial it chose on a store of ``n`` trials itself
    (bounded maximisation: ``push collisions`` until a stored policy meets the
    constraints, then ``bounded``). ``flat_sources``: see :func:`learn`.
    """

    name: str
    end: int | None = None
    source: int | None = None
    choose: Callable[[ReplayData], tuple[Policy, float | None, float | None, bool]] | None = None
    flat_sources: tuple[int, ...] | None = None


def source_phase_trials(n_trials: int, n_sources: int, share: float = SOURCE_PHASES_SHARE,
                        minimum: int = MIN_PHASE_TRIALS) -> int:
    """Trials of each source's own phase in joint learning of ``n_trials`` trials:
    ``share · n_trials / n_sources`` rounded, at least ``minimum``, at most
    ``n_trials // n_sources`` (so 150 trials of two sources: 45, 45, then 60 joint)."""
    if n_sources < 1:
        raise ValueError(f"Expect at least one source, actually: {n_sources}")
    per = max(int(minimum), int(round(share * n_trials / n_sources)))
    return max(1, min(per, n_trials // n_sources))


def source_phases(sources: Sequence[str], per_source: int, flat: bool = True) -> list[Phase]:
    """Fig 4.1 step 1 as phases of the loop: source i alone, single-source greedy
    learning, until the store holds (i + 1) · ``per_source`` trials."""
    if per_source < 1:
        raise ValueError(f"Expect `per_source` of at least 1 trial, actually: {per_source}")
    return [Phase(name, (i + 1) * per_source, source=i, flat_sources=(i,) if flat else None)
            for i, name in enumerate(sources)]


def phase_spans(iterations: Sequence[Iteration]) -> list[dict]:
    """Consecutive trials of one phase: ``[{"phase", "first_trial", "last_trial"}, ...]``."""
    spans: list[dict] = []
    for it in iterations:
        if spans and spans[-1]["phase"] == it.phase and spans[-1]["last_trial"] == it.trial_number - 1:
            spans[-1]["last_trial"] = it.trial_number
        else:
            spans.append({"phase": it.phase, "first_trial": it.trial_number, "last_trial": it.trial_number})
    return spans


def learn_phased(
    env,
    store: Store,
    template: Policy,
    n_trials: int,
    phases: Sequence[Phase],
    *,
    progress: Callable[[Iteration], None] | None = None,
    until_stable: int | None = None,
    **options,
) -> LearnResult:
    """:func:`learn` in phases: each phase in turn until the store holds its ``end``
    trials, the last one until it holds ``n_trials`` (thesis §4.2: each source's
    optimum first, then the joint climb from their α-mixture; §4.3.1: the first unmet
    constraint pushed before the bounded maximisation).

    A phase whose end the store has already reached is skipped, so a rerun (or a run
    after Ctrl-C) continues in the phase it stopped in. Every trial is marked with its
    phase (:attr:`Iteration.phase`). The result's ``best`` is the last phase's final
    choice, made on the final store (:func:`learn`); ``until_stable`` applies to the
    last phase only. ``options`` go to :func:`learn` (``source``, ``choose`` and
    ``flat_sources`` come from each phase; ``per_decision`` defaults to False: the
    source phases search the whole-history estimate the joint climb uses). A chooser with an ``explore_below``
    attribute (:class:`isreplay.api.PolicyChooser`, which draws random policies while
    the source it drives is flat) is told the phase's end, so it explores in the loop
    only and never for the final choice.

    Each phase is one :func:`learn` call, holding the store's lock for that phase; a
    second run that takes the lock between two phases stops this one with
    :class:`StoreError` (nothing is lost: run it again to continue).
    """
    if not phases:
        raise ValueError("Expect at least one phase")
    counted = stored_trial_count(store)
    first = store.load().n_trials if counted is None else counted
    total = LearnResult(n_trials=first)
    have = first
    for index, phase in enumerate(phases):
        last = index == len(phases) - 1
        end = n_trials if last or phase.end is None else min(phase.end, n_trials)
        if not last and have >= end:
            continue
        label = getattr(phase.choose, "phase_label", None)

        def tagged(it: Iteration, phase: Phase = phase, label=label) -> None:
            it = replace(it, phase=(label(it.trial_number - 1) if label is not None else None) or phase.name)
            total.iterations.append(it)
            if progress is not None:
                progress(it)

        kw = dict(options)
        # the joint climb (and bounded search) is on the whole-history estimate: so are the
        # source phases that feed it (per-decision source phases left cooperate's joint run
        # on the 50/50 mixture, issue 13)
        kw.setdefault("per_decision", False)
        if phase.choose is None:
            kw["source"] = phase.source if phase.source is not None else kw.get("source", 0)
        if phase.flat_sources == ():  # the chooser explores flat estimates itself
            kw["random_policy"] = kw.get("random_policy") if kw.get("explore") == "random" else None
            kw["flat_sources"] = None
        elif phase.flat_sources is not None:
            kw["flat_sources"] = list(phase.flat_sources)
        if hasattr(phase.choose, "explore_below"):
            phase.choose.explore_below = end  # in the loop only: the final choice is never a random draw
        try:
            res = learn(env, store, template, end, choose=phase.choose, progress=tagged,
                        until_stable=until_stable if last else None, **kw)
        except Interrupted as e:
            kept = len(total.iterations) if e.total is None else e.total - first
            raise Interrupted(store.path, kept, e.total) from None
        have = total.n_trials = res.n_trials
        total.data = res.data
        if last:
            total.best, total.best_estimate, total.stopped_stable = res.best, res.best_estimate, res.stopped_stable
            if res.stopped_stable and hasattr(phase.choose, "explore_below"):
                phase.choose.explore_below = 0
                total.best, total.best_estimate, _, _ = phase.choose(store.load())
    return total


# --------------------------------------------------------------------------- REINFORCE baseline
def reinforce(
    env,
    store: Store,
    init: Policy,
    n_trials: int,
    *,
    source: int = 0,
    seed: int | None = None,
    step_size: float = 0.01,
    step_decay: float = 0.0,
    baseline: float | None = 0.9,
    floor: float = 1e-3,
    progress: Callable[[Iteration], None] | None = None,
) -> LearnResult:
    """REINFORCE (Williams 1992) through the same store and loop, as the thesis's baseline.

    After each trial h: θ ← project(θ + α_t (R(h) − b) ∂ log A(h, π_θ)/∂θ), with step
    size α_t = ``step_size`` / (1 + ``step_decay`` · t) and, when ``baseline`` is set,
    b an exponential moving average of past returns with that decay (else b = 0).
    Parameters are projected into the policy's constraint set (floored simplices or a
    box). Rerunning on the same store replays the stored returns to rebuild θ and b,
    so it continues where it stopped.
    """
    with learner_lock(store):
        data = store.load()
        policy = init
        b = 0.0
        constraints = init.constraints(floor)
        theta = constraints.project(init.params)
        policy = init.with_params(theta)
        result = LearnResult(n_trials=data.n_trials)
        first = data.n_trials

        def update(t: int, trial_batch: TrialBatch, ret: float) -> None:
            nonlocal theta, policy, b
            _, grad = policy.log_likelihood_grad(trial_batch)
            alpha = step_size / (1.0 + step_decay * t)
            adv = ret - (b if baseline is not None else 0.0)
            theta = constraints.project(theta + alpha * adv * grad[0])
            policy = policy.with_params(theta)
            if baseline is not None:
                b = ret if t == 0 else baseline * b + (1 - baseline) * ret

        # replay what is stored (trials of this learner, in order) to rebuild θ and b
        for t in range(data.n_trials):
            if data.policies[data.policy_index[t]] is None:
                continue
            policy = data.policies[data.policy_index[t]]
            theta = constraints.project(policy.params)
            update(t, data.batch.subset(slice(t, t + 1)), float(data.batch.returns[t, source]))
        with _counting_interrupts(store, first, lambda: len(result.iterations)):
            for k in range(data.n_trials, n_trials):
                rng = np.random.default_rng(_trial_seed(seed, k) if seed is not None else None)
                trial = run_trial(env, policy, rng, seed=_trial_seed(seed, k))
                _append(store, trial, policy, first, len(result.iterations))
                pid = policy_id_for(policy.to_spec())
                it = Iteration(k + 1, policy, pid, trial.returns, None, None, None)
                batch = TrialBatch.from_trials([trial], data.batch.n_actions, data.batch.n_observations, data.batch.sources)
                update(k, batch, float(trial.returns[source]))
                result.iterations.append(it)
                result.n_trials = k + 1
                if progress is not None:
                    progress(it)
        result.best = policy
        return result
