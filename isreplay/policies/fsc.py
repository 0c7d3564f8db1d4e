"""Finite-state controllers: policies with internal memory (thesis §3.1).

The controller holds π_a(x, m, a), π_m(x, m, m') and p(m_0). Timing (shared/worlds.md):
at step t the agent sees x_t, picks a_t ~ π_a(x_t, m_t, ·) and m_{t+1} ~ π_m(x_t, m_t, ·).
The memory is never logged, so the agent's factor of a history (thesis §3.1.2)

    A(h, π) = Σ_{m_0..m_{T-1}} p(m_0) Π_{t=0}^{T-1} π_a(x_t, m_t, a_t) Π_{t=0}^{T-2} π_m(x_t, m_t, m_{t+1})

is the likelihood of the action sequence of an input-output HMM whose inputs are the
observations (§3.1.3), computed by the forward recursion and differentiated by the
forward–backward recursions below. The memory transition after the last action does
not appear: it cannot influence any logged action.

Notes on the typeset formulas of §3.1.3 (checked against finite differences and a
brute-force sum over memory sequences in ``tests/policies/test_fsc.py``):

* The α recursion, α_{i+1}(m) = π_a(x_{i+1}, m, a_{i+1}) Σ_{m'} π_m(x_i, m', m) α_i(m'),
  with α_1(m) = p(m) π_a(x_1, m, a_1), is right and matches the timing above.
* β_i(m) is defined in the text as the joint p(a_{i+1,T}, m_i = m | ·); the recursion
  and the identity p(a_{1,T}, m_i = m) = α_i(m) β_i(m) hold only for the *conditional*
  β_i(m) = p(a_{i+1,T} | m_i = m, x_{1,T}), which is what is implemented.
* ∂A/∂π_a(x, m, a) = Σ_{i: x_i=x, a_i=a} α_i(m) β_i(m) / π_a(x, m, a) is right, but it
  divides by π_a, undefined at π_a = 0 (deterministic controllers). Implemented in the
  equivalent division-free form Σ_i α⁻_i(m) β_i(m), with α⁻_i(m) = Σ_{m'} α_{i-1}(m')
  π_m(x_{i-1}, m', m) (α⁻_1 = p) the forward variable before the action at step i.
* ∂A/∂π_m(x, m, m') = Σ_{i: x_i=x} α_i(m) β_{i+1}(m') π_a(x_{i+1}, m', a_{i+1}) is right
  only with the sum restricted to i < T: at i = T the text's β_{T+1} and x_{T+1} do not
  exist, and the last step's memory transition has zero derivative.
* The derivative with respect to the initial memory distribution is not typeset:
  ∂A/∂p(m) = π_a(x_1, m, a_1) β_1(m).

Everything is scaled (Rabiner 1989): α̂_t = α_t / Π_{s≤t} c_t with c_t the per-step
normaliser, so log A = Σ_t log c_t and 10,000-step trials neither underflow nor lose
precision; the gradients are of log A, computed from the scaled variables.
"""

from __future__ import annotations

from typing import Any, Sequence

import numpy as np

from isreplay.data import TrialBatch
from isreplay.errors import PolicyError
from isreplay.policies.base import (
    DEFAULT_FLOOR,
    Constraints,
    Controller,
    Policy,
    check_distribution_array,
)
from isreplay.policies.boltzmann import sample_index


# ---------------------------------------------------------------------- recursions
#: Trials are scored in chunks of about this many (step x memory-entry) values: large
#: enough to amortise the per-step loop, small enough to stay in cache.
CHUNK_ENTRIES = 1 << 21

#: Transition tables with at most this many (matrix, row) pairs are applied to all rows
#: as one matrix product followed by a gather; larger ones gather each row's matrix.
_SMALL_TABLE = 96


def _safe(c: np.ndarray) -> np.ndarray:
    return np.where(c > 0, c, 1.0)


class _Transitions:
    """Row-wise products of R vectors with one of K memory-transition matrices ``[K, M, M]``."""

    def __init__(self, table: np.ndarray, n_rows: int):
        k, m, _ = table.shape
        self.table = table
        self.m = m
        self.small = k * m <= _SMALL_TABLE
        if self.small:
            self.fwd = np.ascontiguousarray(table.transpose(1, 0, 2).reshape(m, k * m))  # [m, (k, m')]
            self.bwd = np.ascontiguousarray(table.transpose(2, 0, 1).reshape(m, k * m))  # [m', (k, m)]
            self.base = (np.arange(n_rows) * (k * m))[:, None] + np.arange(m)

    def forward(self, v: np.ndarray, index: np.ndarray) -> np.ndarray:
        """``out[r, m'] = Σ_m v[r, m] table[index[r], m, m']``."""
        if self.small:
            return (v @ self.fwd).take(self.base + (index * self.m)[:, None])
        p = self.table[index]
        return sum(v[:, i, None] * p[:, i] for i in range(self.m))

    def backward(self, v: np.ndarray, index: np.ndarray) -> np.ndarray:
        """``out[r, m] = Σ_m' table[index[r], m, m'] v[r, m']``."""
        if self.small:
            return (v @ self.bwd).take(self.base + (index * self.m)[:, None])
        p = self.table[index]
        return sum(p[:, :, i] * v[:, i, None] for i in range(self.m))


def fsc_forward(
    initial: np.ndarray,
    emissions: np.ndarray,
    memory_table: np.ndarray,
    transition_index: np.ndarray,
    mask: np.ndarray,
    keep: bool = True,
) -> tuple[np.ndarray | None, np.ndarray | None, np.ndarray]:
    """The scaled forward recursion of thesis §3.1.3 over R rows (trials), time-major.

        α_0(m) = p(m_0 = m) π_a(x_0, m, a_0)
        α_{t+1}(m) = π_a(x_{t+1}, m, a_{t+1}) Σ_{m'} α_t(m') π_m(x_t, m', m)

    Args:
      initial: ``[R, M]``, p(m_0) of each row.
      emissions: ``[T, R, M]``, π_a(x_t, m, a_t) of each step and row.
      memory_table: ``[K, M, M]`` memory-transition matrices; the step from t to t+1
        of row r uses ``memory_table[transition_index[t, r]]`` (π_m(x_t, ·, ·)).
      transition_index: ``[T, R]`` integers (the last step's is unused).
      mask: ``[T, R]``, True on real (unpadded) steps.
      keep: store the per-step variables (needed by the backward pass).

    Returns ``(pred, alpha, c)``: with keep, ``pred [T, R, M]`` the scaled forward
    variable before the action of each step (α̂⁻_t, α̂⁻_0 = p) and ``alpha [T, R, M]``
    the scaled α̂_t (summing to 1 over m); ``c [T, R]`` the normalisers, 1 on padding
    steps, so that log A = Σ_t log c_t (−inf where some c_t = 0).
    """
    t_max, r, m = emissions.shape
    trans = _Transitions(memory_table, r)
    pred_all = np.empty((t_max, r, m)) if keep else None
    alpha_all = np.empty((t_max, r, m)) if keep else None
    c = np.ones((t_max, r))
    full = mask.all(axis=1)
    prev = initial
    for t in range(t_max):
        pred = initial if t == 0 else trans.forward(prev, transition_index[t - 1])
        a = pred * emissions[t]
        ct = a.sum(axis=1)
        if full[t] and ct.min() > 0:  # no padding, no impossible trial at this step
            a /= ct[:, None]
        else:
            live = mask[t]
            ct = np.where(live, ct, 1.0)
            a = np.where(live[:, None], a / _safe(ct)[:, None], prev)
        c[t] = ct
        if keep:
            pred_all[t] = pred
            alpha_all[t] = a
        prev = a
    return pred_all, alpha_all, c


def _log_c(c: np.ndarray) -> np.ndarray:
    with np.errstate(divide="ignore"):
        return np.log(c).sum(axis=0)


def fsc_log_likelihood_grad(
    action_probs: np.ndarray,
    memory_probs: np.ndarray,
    initial_memory: np.ndarray,
    obs: np.ndarray,
    act: np.ndarray,
    mask: np.ndarray,
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """log A(h, π) and its partial derivatives for n padded trials (thesis §3.1.3).

    ``obs``, ``act``, ``mask`` are ``[n, T]`` as :attr:`TrialBatch.padded` gives them.
    With the scaled forward variables α̂ and α̂⁻ of :func:`fsc_forward`, normalisers c,
    and the scaled backward variables

        β̂_{T-1} = 1,  β̂_t(m) = Σ_{m'} π_m(x_t, m, m') π_a(x_{t+1}, m', a_{t+1}) β̂_{t+1}(m') / c_{t+1},

    (so that α̂_t β̂_t is the posterior of m_t), the partial derivatives of log A are

        ∂/∂π_a(x, m, a)  = Σ_{t: x_t=x, a_t=a} α̂⁻_t(m) β̂_t(m) / c_t
        ∂/∂π_m(x, m, m') = Σ_{t<T-1: x_t=x} α̂_t(m) π_a(x_{t+1}, m', a_{t+1}) β̂_{t+1}(m') / c_{t+1}
        ∂/∂p(m)          = π_a(x_0, m, a_0) β̂_0(m) / c_0

    These are partials of the multilinear A (not projected onto the simplices).
    Trials of probability 0 get log A = −inf and a zero gradient.

    Returns ``(log A [n], d_action [n, X, M, A], d_memory [n, X, M, M], d_initial [n, M])``.
    """
    n, t_max = act.shape
    x_n, m_n, a_n = action_probs.shape
    mm = m_n * m_n
    obs_t, act_t, mask_t = obs.T, act.T, mask.T
    emis = action_probs[obs_t, :, act_t]  # [T, n, M]
    pred, alpha, c = fsc_forward(np.broadcast_to(initial_memory, (n, m_n)), emis, memory_probs, obs_t, mask_t)
    loglik = _log_c(c)
    possible = np.isfinite(loglik)
    trans = _Transitions(memory_probs, n)
    full = mask_t.all(axis=1) & possible.all()

    # gradients accumulate in flat [n, X, A, M] and [n, X, M, M] arrays, indexed by
    # precomputed per-trial offsets plus a per-step key (each trial once per step)
    rows = np.arange(n)
    d_action = np.zeros(n * x_n * a_n * m_n)
    d_memory = np.zeros(n * x_n * mm)
    base_a = (rows * (x_n * a_n * m_n))[:, None] + np.arange(m_n)
    key_a = (obs_t * a_n + act_t) * m_n
    base_m = (rows * (x_n * mm))[:, None] + np.arange(mm)
    key_m = obs_t * mm
    beta = np.ones((n, m_n))  # β̂_t, from t = T-1 down
    bc = beta
    for t in range(t_max - 1, -1, -1):
        if full[t]:
            bc = beta / c[t][:, None]
        else:
            live = mask_t[t] & possible
            bc = np.where(live[:, None], beta / _safe(c[t])[:, None], 0.0)
        d_action[base_a + key_a[t][:, None]] += pred[t] * bc
        if t > 0:
            eb = emis[t] * bc
            xi = alpha[t - 1][:, :, None] * eb[:, None, :]  # ξ_{t-1}(m, m') / π_m
            d_memory[base_m + key_m[t - 1][:, None]] += xi.reshape(n, mm)
            beta = trans.backward(eb, obs_t[t - 1])
            if not full[t]:
                beta = np.where(live[:, None], beta, 1.0)
    d_initial = emis[0] * bc if t_max else np.zeros((n, m_n))
    return (
        loglik,
        d_action.reshape(n, x_n, a_n, m_n).transpose(0, 1, 3, 2),
        d_memory.reshape(n, x_n, m_n, m_n),
        d_initial,
    )


def _chunks(lengths: np.ndarray, entries_per_step: int) -> list[np.ndarray]:
    """Trial indices in groups of similar length, each padded group within CHUNK_ENTRIES."""
    order = np.argsort(lengths, kind="stable")
    srt = lengths[order]
    budget = max(CHUNK_ENTRIES // max(entries_per_step, 1), 1)
    out, start, n = [], 0, len(order)
    while start < n:
        # the largest end with (end - start) * (longest length) ≤ budget; lengths ascend
        window = srt[start : start + budget]
        cost = np.arange(1, len(window) + 1) * np.maximum(window, 1)
        end = start + max(int(np.searchsorted(cost, budget, side="right")), 1)
        out.append(order[start:end])
        start = end
    return out


# ---------------------------------------------------------------------- the policy
class FSCPolicy(Policy):
    """A finite-state controller with a fixed number of memory states (thesis §3.1.2).

    Spec: ``{"class": "fsc", "action_probs": [x][m][a], "memory_probs": [x][m][m'],
    "initial_memory": [m]}``. θ is the concatenation of the three arrays flattened
    (row-major); search keeps every distribution (each π_a(x, m, ·), each
    π_m(x, m, ·), and p(m_0)) a simplex with entries ≥ a floor.

    Acting carries the memory: :meth:`initial_state` samples m_0 and
    ``act(m_t, x_t, rng)`` returns ``(a_t, m_{t+1})``.
    """

    kind = "fsc"
    reactive = False

    def __init__(self, action_probs: Any, memory_probs: Any, initial_memory: Any):
        ap = check_distribution_array("action_probs", action_probs, "[observation][memory][action]", ndim=3)
        pm = check_distribution_array("memory_probs", memory_probs, "[observation][memory][next memory]", ndim=3)
        p0 = check_distribution_array("initial_memory", initial_memory, "[memory]", ndim=1)
        x_n, m_n, _ = ap.shape
        if pm.shape != (x_n, m_n, m_n):
            raise PolicyError(
                f"memory_probs must have shape [{x_n}, {m_n}, {m_n}] to match action_probs "
                f"({x_n} observations, {m_n} memory states), got {list(pm.shape)}"
            )
        if p0.shape != (m_n,):
            raise PolicyError(f"initial_memory must have {m_n} entries to match action_probs, got {p0.shape[0]}")
        for a in (ap, pm, p0):
            a.setflags(write=False)
        self._ap, self._pm, self._p0 = ap, pm, p0

    # ------------------------------------------------------------------ basics
    @property
    def action_probs(self) -> np.ndarray:
        return self._ap

    @property
    def memory_probs(self) -> np.ndarray:
        return self._pm

    @property
    def initial_memory(self) -> np.ndarray:
        return self._p0

    @property
    def n_observations(self) -> int:
        return self._ap.shape[0]

    @property
    def n_memory(self) -> int:
        return self._ap.shape[1]

    @property
    def n_actions(self) -> int:
        return self._ap.shape[2]

    @classmethod
    def uniform(cls, n_observations: int, n_actions: int, n_memory: int) -> "FSCPolicy":
        """Every action and every next memory equally likely, m_0 uniform."""
        return cls(
            np.full((n_observations, n_memory, n_actions), 1.0 / n_actions),
            np.full((n_observations, n_memory, n_memory), 1.0 / n_memory),
            np.full(n_memory, 1.0 / n_memory),
        )

    @classmethod
    def random(
        cls, n_observations: int, n_actions: int, n_memory: int, rng: np.random.Generator, concentration: float = 1.0
    ) -> "FSCPolicy":
        """Every distribution drawn from a symmetric Dirichlet(concentration)."""
        return cls(
            rng.dirichlet(np.full(n_actions, concentration), size=(n_observations, n_memory)),
            rng.dirichlet(np.full(n_memory, concentration), size=(n_observations, n_memory)),
            rng.dirichlet(np.full(n_memory, concentration)),
        )

    @classmethod
    def from_reactive(cls, probs: Any) -> "FSCPolicy":
        """The one-memory-state controller of a reactive table π(x, a)."""
        p = np.asarray(probs, dtype=float)
        return cls(p[:, None, :], np.ones((p.shape[0], 1, 1)), np.ones(1))

    @property
    def params(self) -> np.ndarray:
        return np.concatenate([self._ap.ravel(), self._pm.ravel(), self._p0])

    def _split(self, theta: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        na, nm = self._ap.size, self._pm.size
        return (
            theta[:na].reshape(self._ap.shape),
            theta[na : na + nm].reshape(self._pm.shape),
            theta[na + nm :],
        )

    def with_params(self, theta: np.ndarray) -> "FSCPolicy":
        theta = np.asarray(theta, dtype=float)
        if theta.shape != (self.n_params,):
            raise PolicyError(f"fsc policy needs {self.n_params} parameters, got shape {list(theta.shape)}")
        return FSCPolicy(*self._split(theta))

    @property
    def n_params(self) -> int:
        return self._ap.size + self._pm.size + self._p0.size

    def constraints(self, floor: float = DEFAULT_FLOOR) -> Constraints:
        x_n, m_n, a_n = self._ap.shape
        return Constraints.concat([
            Constraints.simplex(x_n * m_n, a_n, floor),
            Constraints.simplex(x_n * m_n, m_n, floor),
            Constraints.simplex(1, m_n, floor),
        ])

    # ------------------------------------------------------------------ likelihood
    def log_likelihood(self, batch: TrialBatch) -> np.ndarray:
        return self.log_likelihood_many([self], batch)[:, 0]

    def log_likelihood_grad(self, batch: TrialBatch) -> tuple[np.ndarray, np.ndarray]:
        """log A and ∂ log A / ∂θ by forward–backward (thesis §3.1.3, see module notes).

        Trials are processed in chunks of similar length (slices of ``batch.padded``),
        each one vectorised over its trials with a loop over time steps.
        """
        self._check_batch(batch)
        obs, act, mask = batch.padded
        n = batch.n_trials
        loglik, grad = np.zeros(n), np.zeros((n, self.n_params))
        m = self.n_memory
        for idx in _chunks(batch.lengths, m * m + m):
            t_c = int(batch.lengths[idx].max(initial=0))
            ll, da, dm, d0 = fsc_log_likelihood_grad(
                self._ap, self._pm, self._p0, obs[idx, :t_c], act[idx, :t_c], mask[idx, :t_c]
            )
            loglik[idx] = ll
            grad[idx] = np.concatenate([da.reshape(len(idx), -1), dm.reshape(len(idx), -1), d0], axis=1)
        return loglik, grad

    def prefix_log_likelihood(self, batch: TrialBatch) -> np.ndarray:
        """log A_t(h, π) = Σ_{s≤t} log c_s for every step (flat, ``(N,)``): the scaled forward
        recursion's normalisers c_s (:func:`fsc_forward`) multiply to the likelihood of the
        first t + 1 actions, p(a_0..a_t | x_0..x_t) = Σ_m α_t(m) (thesis §3.1.3)."""
        self._check_batch(batch)
        obs, act, mask = batch.padded
        out = np.empty(batch.n_steps_total)
        m_n = self.n_memory
        for idx in _chunks(batch.lengths, m_n):
            t_c = int(batch.lengths[idx].max(initial=0))
            if t_c == 0:
                continue
            o, a, k = (v[idx, :t_c].T for v in (obs, act, mask))  # [T, n_c]
            emis = self._ap[o, :, a]  # [T, n_c, M]
            _, _, c = fsc_forward(np.broadcast_to(self._p0, (len(idx), m_n)), emis, self._pm, o, k, keep=False)
            with np.errstate(divide="ignore"):
                cum = np.cumsum(np.log(c), axis=0)
            tt, jj = np.nonzero(k)
            out[batch.offsets[idx][jj] + tt] = cum[tt, jj]
        return out

    @classmethod
    def log_likelihood_many(cls, policies: Sequence["FSCPolicy"], batch: TrialBatch) -> np.ndarray:
        """One forward pass over all (policy, trial) rows; policies of equal shape are stacked."""
        n = batch.n_trials
        out = np.empty((n, len(policies)))
        by_shape: dict[tuple[int, ...], list[int]] = {}
        for j, p in enumerate(policies):
            p._check_batch(batch)
            by_shape.setdefault(p._ap.shape, []).append(j)
        obs, act, mask = batch.padded
        for (x_n, m_n, _), cols in by_shape.items():
            g = len(cols)
            ap = np.stack([policies[j]._ap for j in cols])  # [G, X, M, A]
            table = np.concatenate([policies[j]._pm for j in cols])  # [G X, M, M]
            p0 = np.stack([policies[j]._p0 for j in cols])  # [G, M]
            for idx in _chunks(batch.lengths, g * m_n):
                t_c = int(batch.lengths[idx].max(initial=0))
                o, a, k = (v[idx, :t_c].T for v in (obs, act, mask))  # [T, n_c]
                rows = g * len(idx)  # ordered (policy, trial)
                group = np.arange(g)[None, :, None]
                emis = ap[group, o[:, None, :], :, a[:, None, :]].reshape(t_c, rows, m_n)
                index = (group * x_n + o[:, None, :]).reshape(t_c, rows)
                init = np.repeat(p0, len(idx), axis=0)
                mask_r = np.broadcast_to(k[:, None, :], (t_c, g, len(idx))).reshape(t_c, rows)
                _, _, c = fsc_forward(init, emis, table, index, mask_r, keep=False)
                out[np.ix_(idx, cols)] = _log_c(c).reshape(g, len(idx)).T
        return out

    def _check_batch(self, batch: TrialBatch) -> None:
        if batch.n_observations != self.n_observations or batch.n_actions != self.n_actions:
            got = "continuous observations" if batch.n_observations is None else f"{batch.n_observations} observations"
            raise PolicyError(
                f"fsc policy is {self.n_observations} observations x {self.n_actions} actions, "
                f"but the trials have {got} x {batch.n_actions} actions"
            )

    # ------------------------------------------------------------------ acting
    def initial_state(self, rng: np.random.Generator) -> int:
        """m_0 ~ p(m_0)."""
        return sample_index(self._p0, rng)

    def act(self, state: Any, observation: Any, rng: np.random.Generator) -> tuple[int, int]:
        """``(a_t, m_{t+1})`` with a_t ~ π_a(x_t, m_t, ·), m_{t+1} ~ π_m(x_t, m_t, ·)."""
        x, m = int(observation), int(state)
        a = sample_index(self._ap[x, m], rng)
        return a, sample_index(self._pm[x, m], rng)

    def check_spaces(self, n_observations: int | None, n_actions: int) -> None:
        if n_observations is None:
            raise PolicyError("a finite-state controller needs a discrete observation space")
        if (n_observations, n_actions) != (self.n_observations, self.n_actions):
            raise PolicyError(
                f"fsc policy is {self.n_observations} observations x {self.n_actions} actions but the world has "
                f"{n_observations} observations x {n_actions} actions"
            )

    def controller(self) -> Controller:
        return Controller(self._ap, self._pm, self._p0)

    # ------------------------------------------------------------------ specs
    def to_spec(self) -> dict:
        return {
            "class": self.kind,
            "action_probs": self._ap.tolist(),
            "memory_probs": self._pm.tolist(),
            "initial_memory": self._p0.tolist(),
        }

    @classmethod
    def from_spec(cls, spec: dict, **context: Any) -> "FSCPolicy":
        from isreplay.policies.spec import check_keys, numeric_array

        missing = [k for k in ("action_probs", "memory_probs", "initial_memory") if k not in spec]
        if missing:
            raise PolicyError(f"fsc spec is missing {', '.join(repr(k) for k in missing)}")
        check_keys(spec, cls.kind, ("action_probs", "memory_probs", "initial_memory"))
        return cls(
            numeric_array("action_probs", spec["action_probs"], 3, "a numeric array [observation][memory][action]"),
            numeric_array("memory_probs", spec["memory_probs"], 3, "a numeric array [observation][memory][next memory]"),
            numeric_array("initial_memory", spec["initial_memory"], 1, "a numeric array [memory]"),
        )
