"""Factored tables over a product action space (thesis §3.1.2, §3.1.4).

An action that is a tuple of choices, ``a = (a_0, a_1, ...)``, taken independently
given the observation: π(x, a) = Π_f π_f(x, a_f). External memory is the case the
thesis compares with internal memory: the world's move and the memory write are
chosen from (observation, memory), π(x, m, a, m') = π_a(x, m, a) π_m(x, m, m'), the
same factoring as a finite-state controller's (§3.1.2), so the two classes have the
same parameters (20 for load-unload with one memory bit) and differ only in whether
the memory is logged (external) or marginalised (internal).
"""

from __future__ import annotations

from functools import cached_property
from typing import Any, Sequence

import numpy as np

from isreplay.data import TrialBatch
from isreplay.errors import PolicyError
from isreplay.policies.base import DEFAULT_FLOOR, Constraints, Controller, Policy, check_distribution_array
from isreplay.policies.tabular import _safe_log, counts_log_likelihood


class FactoredPolicy(Policy):
    """π(x, a) = Π_f π_f(x, a_f), one table per action factor.

    The joint action code is mixed radix with the first factor most significant:
    ``a = (a_0 · n_1 + a_1) · n_2 + a_2 ...``; with the factors (move, memory write) of
    ``--external-memory K`` that is the wrapper's ``a * K + w``.

    Spec: ``{"class": "factored", "factors": [table_0, table_1, ...]}``, each table
    ``[observation][value]`` (every row a distribution). θ is the tables' row-major
    flattenings, concatenated; search keeps every row a floored simplex.

    log A(h, π) = Σ_{x,a} N_h(x, a) Σ_f log π_f(x, a_f): the joint table's logarithm
    is a fixed 0/1 map of log θ, so, as for :class:`TabularPolicy`, scoring policies
    on many trials is one counts product.
    """

    kind = "factored"
    reactive = True

    def __init__(self, factors: Any):
        if not isinstance(factors, (list, tuple)) or len(factors) == 0:
            raise PolicyError("factored policy needs a non-empty list of factor tables")
        tables = [check_distribution_array(f"factors[{f}]", t, "[observation][value]", ndim=2)
                  for f, t in enumerate(factors)]
        n_obs = {t.shape[0] for t in tables}
        if len(n_obs) != 1:
            raise PolicyError(f"factored policy's tables have different numbers of observations: "
                              f"{[t.shape[0] for t in tables]}")
        for t in tables:
            t.setflags(write=False)
        self._tables = tuple(tables)
        self._theta = np.concatenate([t.ravel() for t in tables])
        self._theta.setflags(write=False)

    # ------------------------------------------------------------------ basics
    @property
    def tables(self) -> tuple[np.ndarray, ...]:
        return self._tables

    @property
    def sizes(self) -> tuple[int, ...]:
        return tuple(t.shape[1] for t in self._tables)

    @property
    def n_observations(self) -> int:
        return self._tables[0].shape[0]

    @property
    def n_actions(self) -> int:
        return int(np.prod(self.sizes))

    @classmethod
    def uniform(cls, n_observations: int, sizes: Sequence[int]) -> "FactoredPolicy":
        return cls([np.full((n_observations, k), 1.0 / k) for k in sizes])

    @classmethod
    def random(cls, n_observations: int, sizes: Sequence[int], rng: np.random.Generator,
               concentration: float = 1.0) -> "FactoredPolicy":
        """Every row drawn from a symmetric Dirichlet(``concentration``)."""
        return cls([rng.dirichlet(np.full(k, concentration), size=n_observations) for k in sizes])

    @property
    def params(self) -> np.ndarray:
        return self._theta.copy()

    def with_params(self, theta: np.ndarray) -> "FactoredPolicy":
        theta = np.asarray(theta, dtype=float)
        if theta.shape != self._theta.shape:
            raise PolicyError(f"factored policy needs {self._theta.size} parameters, got {theta.shape}")
        x, out, s = self.n_observations, [], 0
        for k in self.sizes:
            out.append(theta[s:s + x * k].reshape(x, k))
            s += x * k
        return FactoredPolicy(out)

    def constraints(self, floor: float = DEFAULT_FLOOR) -> Constraints:
        return Constraints.concat([Constraints.simplex(self.n_observations, k, floor) for k in self.sizes])

    def decisions(self) -> tuple[tuple[int, ...], ...]:
        """One decision per observation: the rows of every factor there, i.e. one
        distribution over the joint action (move and memory write for external memory)."""
        x_n, f_n = self.n_observations, len(self.sizes)
        return tuple(tuple(f * x_n + x for f in range(f_n)) for x in range(x_n))

    # ------------------------------------------------------------------ likelihood
    @cached_property
    def _joint_map(self) -> np.ndarray:
        """[X·A, d] 0/1: joint entry (x, a) uses parameter j when j is π_f(x, a_f) for some f."""
        x_n, sizes = self.n_observations, self.sizes
        codes = np.indices(sizes).reshape(len(sizes), -1)  # [factors, A], mixed radix order
        m = np.zeros((x_n * self.n_actions, len(self._theta)))
        rows = np.arange(x_n)[:, None] * self.n_actions + np.arange(self.n_actions)[None, :]
        offset = 0
        for f, k in enumerate(sizes):
            cols = offset + np.arange(x_n)[:, None] * k + codes[f][None, :]
            m[rows.ravel(), cols.ravel()] = 1.0
            offset += x_n * k
        return m

    @cached_property
    def joint(self) -> np.ndarray:
        """The joint table ``[X, A]`` = Π_f π_f(x, a_f)."""
        p = np.ones((self.n_observations, 1))
        for t in self._tables:
            p = (p[:, :, None] * t[:, None, :]).reshape(self.n_observations, -1)
        return p

    def _joint_log(self, theta_log: np.ndarray) -> np.ndarray:
        """Joint log table(s) from log θ (``[d]`` or ``[d, P]``); -inf where a factor is 0."""
        finite = np.where(np.isfinite(theta_log), theta_log, 0.0)
        out = self._joint_map @ finite
        bad = ~np.isfinite(theta_log)
        if bad.any():
            out = np.where((self._joint_map @ bad.astype(float)) > 0, -np.inf, out)
        return out

    def log_likelihood(self, batch: TrialBatch) -> np.ndarray:
        self._check_batch(batch)
        return counts_log_likelihood(batch, self._joint_log(_safe_log(self._theta)))

    def prefix_log_likelihood(self, batch: TrialBatch) -> np.ndarray:
        """log A_t(h, π) = Σ_{s≤t} Σ_f log π_f(x_s, a_{s,f}) for every step (flat, ``(N,)``)."""
        from isreplay.data import segment_cumsum

        self._check_batch(batch)
        joint = self._joint_log(_safe_log(self._theta)).reshape(self.n_observations, self.n_actions)
        return segment_cumsum(joint[batch.observations, batch.actions], batch.offsets)

    def log_likelihood_grad(self, batch: TrialBatch) -> tuple[np.ndarray, np.ndarray]:
        """∂ log A / ∂π_f(x, v) = N_h(x, a_f = v) / π_f(x, v)."""
        logp = self.log_likelihood(batch)
        counts = np.asarray(batch.counts_dense @ self._joint_map)
        with np.errstate(divide="ignore", invalid="ignore"):
            grad = np.where(counts > 0, counts / self._theta, 0.0)
        return logp, grad

    @classmethod
    def log_likelihood_many(cls, policies: Sequence["FactoredPolicy"], batch: TrialBatch) -> np.ndarray:
        first = policies[0]
        if any(p.sizes != first.sizes or p.n_observations != first.n_observations for p in policies):
            return super().log_likelihood_many(policies, batch)
        for p in policies:
            p._check_batch(batch)
        logs = np.stack([_safe_log(p._theta) for p in policies], axis=1)
        return counts_log_likelihood(batch, first._joint_log(logs))

    def _check_batch(self, batch: TrialBatch) -> None:
        if batch.n_observations != self.n_observations or batch.n_actions != self.n_actions:
            raise PolicyError(
                f"factored policy is {self.n_observations} observations x {self.n_actions} actions "
                f"({' x '.join(map(str, self.sizes))}), but the trials have {batch.n_observations} observations x "
                f"{batch.n_actions} actions"
            )

    # ------------------------------------------------------------------ acting
    def act(self, state: Any, observation: Any, rng: np.random.Generator) -> tuple[int, Any]:
        x, code = int(observation), 0
        for t in self._tables:
            code = code * t.shape[1] + int(rng.choice(t.shape[1], p=t[x]))
        return code, None

    def check_spaces(self, n_observations: int | None, n_actions: int) -> None:
        if n_observations is None:
            raise PolicyError("a factored policy needs a discrete observation space")
        if (n_observations, n_actions) != (self.n_observations, self.n_actions):
            raise PolicyError(
                f"factored policy is {self.n_observations} observations x {self.n_actions} actions "
                f"({' x '.join(map(str, self.sizes))}) but the world has {n_observations} observations x "
                f"{n_actions} actions"
            )

    def controller(self) -> Controller:
        return Controller(self.joint[:, None, :], np.ones((self.n_observations, 1, 1)), np.ones(1))

    def action_support(self) -> np.ndarray:
        return self.joint > 0

    # ------------------------------------------------------------------ specs
    def to_spec(self) -> dict:
        return {"class": self.kind, "factors": [t.tolist() for t in self._tables]}

    @classmethod
    def from_spec(cls, spec: dict, **context: Any) -> "FactoredPolicy":
        from isreplay.policies.spec import check_keys, numeric_array

        if "factors" not in spec:
            raise PolicyError("factored spec needs 'factors', a list of tables [observation][value]")
        check_keys(spec, cls.kind, ("factors",))
        factors = spec["factors"]
        if isinstance(factors, list):
            for f, t in enumerate(factors):
                numeric_array(f"factors[{f}]", t, 2, "a numeric array [observation][value]")
        return cls(factors)
