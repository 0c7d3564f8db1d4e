"""Reactive tabular policies (thesis §2.1, §2.6): a table π(x, a) = P(a | x)."""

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


def _safe_log(p: np.ndarray) -> np.ndarray:
    with np.errstate(divide="ignore"):
        return np.log(p)


def counts_log_likelihood(batch: TrialBatch, log_probs: np.ndarray) -> np.ndarray:
    """Σ_{x,a} N_h(x, a) log π(x, a) for each trial and each policy column.

    Uses the batch's ``(n, X*A)`` counts (:meth:`TrialBatch.counts_matrix`);
    ``log_probs`` is ``(X*A,)`` or ``(X*A, P)``. Entries with π = 0 give ``-inf``
    for the trials that visit them (never ``0 · -inf = nan``).
    """
    counts = batch.counts_matrix()
    finite = np.where(np.isfinite(log_probs), log_probs, 0.0)
    out = np.asarray(counts @ finite)
    impossible = ~np.isfinite(log_probs)
    if impossible.any():
        hits = np.asarray(counts @ impossible.astype(np.float64))
        out = np.where(hits > 0, -np.inf, out)
    return out


class TabularPolicy(Policy):
    """π(x, a) as a table with one row per observation.

    Spec: ``{"class": "tabular", "probs": [[P(a=0|x=0), P(a=1|x=0), ...], ...]}``.
    θ is the row-major flattening of the table; search keeps every row a simplex with
    entries ≥ a floor ε (default 1e-3), but any valid distribution (zeros included)
    can be evaluated.

    log A(h, π) = Σ_{x,a} N_h(x, a) log π(x, a), computed from per-trial counts, so
    scoring P policies on n trials is one sparse ``(n, XA) @ (XA, P)`` product.
    """

    kind = "tabular"
    reactive = True

    def __init__(self, probs: Any):
        self._probs = check_distribution_array("probs", probs, "[observation][action]", ndim=2)
        self._probs.setflags(write=False)
        self._log_probs = _safe_log(self._probs)
        self._log_probs.setflags(write=False)

    # ------------------------------------------------------------------ basics
    @property
    def probs(self) -> np.ndarray:
        return self._probs

    @property
    def n_observations(self) -> int:
        return self._probs.shape[0]

    @property
    def n_actions(self) -> int:
        return self._probs.shape[1]

    @classmethod
    def uniform(cls, n_observations: int, n_actions: int) -> "TabularPolicy":
        return cls(np.full((n_observations, n_actions), 1.0 / n_actions))

    @classmethod
    def random(cls, n_observations: int, n_actions: int, rng: np.random.Generator) -> "TabularPolicy":
        return cls(rng.dirichlet(np.ones(n_actions), size=n_observations))

    @property
    def params(self) -> np.ndarray:
        return self._probs.ravel().copy()

    def with_params(self, theta: np.ndarray) -> "TabularPolicy":
        theta = np.asarray(theta, dtype=float)
        if theta.shape != (self._probs.size,):
            raise PolicyError(f"tabular policy needs {self._probs.size} parameters, got {theta.shape}")
        return TabularPolicy(theta.reshape(self._probs.shape))

    def with_params_many(self, thetas) -> list["TabularPolicy | None"]:
        """:meth:`with_params` of many θ (``None`` for an invalid one), checked together:
        each table as :func:`check_distribution_array` gives it (its rows divided by
        their sums)."""
        t = np.asarray(thetas, dtype=float)
        if t.ndim != 2 or t.shape[1] != self._probs.size or len(t) == 0:
            return super().with_params_many(thetas)
        probs = t.reshape(len(t), *self._probs.shape)
        sums = probs.sum(axis=-1)
        with np.errstate(invalid="ignore", divide="ignore"):
            ok = (np.isfinite(probs).all(axis=(1, 2)) & (probs >= 0).all(axis=(1, 2))
                  & (np.abs(sums - 1) <= 1e-6).all(axis=1))
            probs = probs / sums[..., None]
        logs = _safe_log(np.where(ok[:, None, None], probs, 1.0))
        out: list[TabularPolicy | None] = []
        for k in range(len(t)):
            if not ok[k]:
                out.append(None)
                continue
            pol = TabularPolicy.__new__(TabularPolicy)
            pol._probs, pol._log_probs = probs[k], logs[k]
            pol._probs.setflags(write=False)
            pol._log_probs.setflags(write=False)
            out.append(pol)
        return out

    def constraints(self, floor: float = DEFAULT_FLOOR) -> Constraints:
        return Constraints.simplex(self.n_observations, self.n_actions, floor)

    # ------------------------------------------------------------------ likelihood
    @property
    def log_probs(self) -> np.ndarray:
        return self._log_probs

    def log_likelihood(self, batch: TrialBatch) -> np.ndarray:
        self._check_batch(batch)
        return counts_log_likelihood(batch, self.log_probs.ravel())

    def prefix_log_likelihood(self, batch: TrialBatch) -> np.ndarray:
        """log A_t(h, π) = Σ_{s≤t} log π(x_s, a_s) for every step (flat, ``(N,)``)."""
        from isreplay.data import segment_cumsum

        self._check_batch(batch)
        cells = batch.cells
        steps = self.log_probs[batch.observations, batch.actions] if cells is None else self.log_probs.ravel().take(cells)
        return segment_cumsum(steps, batch.offsets)

    def log_likelihood_grad(self, batch: TrialBatch) -> tuple[np.ndarray, np.ndarray]:
        """∂ log A / ∂π(x, a) = N_h(x, a) / π(x, a)."""
        logp = self.log_likelihood(batch)
        counts = batch.counts_dense
        with np.errstate(divide="ignore", invalid="ignore"):
            grad = np.where(counts > 0, counts / self._probs.ravel(), 0.0)
        return logp, grad

    @classmethod
    def log_likelihood_many(cls, policies: Sequence["TabularPolicy"], batch: TrialBatch) -> np.ndarray:
        for p in policies:
            p._check_batch(batch)
        table = np.stack([p.log_probs.ravel() for p in policies], axis=1)
        return counts_log_likelihood(batch, table)

    def _check_batch(self, batch: TrialBatch) -> None:
        if batch.n_observations != self.n_observations or batch.n_actions != self.n_actions:
            raise PolicyError(
                f"tabular policy is {self.n_observations} observations x {self.n_actions} actions, "
                f"but the trials have {batch.n_observations} observations x {batch.n_actions} actions"
            )

    # ------------------------------------------------------------------ acting
    def act(self, state: Any, observation: Any, rng: np.random.Generator) -> tuple[int, Any]:
        p = self._probs[int(observation)]
        return int(rng.choice(self.n_actions, p=p)), None

    def check_spaces(self, n_observations: int | None, n_actions: int) -> None:
        if n_observations is None:
            raise PolicyError("a tabular policy needs a discrete observation space")
        if (n_observations, n_actions) != self._probs.shape:
            raise PolicyError(
                f"tabular policy has shape {list(self._probs.shape)} but the world has "
                f"{n_observations} observations x {n_actions} actions"
            )

    def controller(self) -> Controller:
        x, a = self._probs.shape
        return Controller(self._probs[:, None, :], np.ones((x, 1, 1)), np.ones(1))

    def action_support(self) -> np.ndarray:
        return self._probs > 0

    def has_full_support(self) -> bool:
        return bool((self._probs > 0).all())

    @classmethod
    def union_support(cls, policies: Sequence["TabularPolicy"], observations: np.ndarray) -> np.ndarray:
        """π(x, a) > 0 for some table, at each observation given (one stacked comparison)."""
        obs = np.asarray(observations, dtype=np.int64)
        shapes = {p._probs.shape for p in policies}
        if len(shapes) > 1:
            return super().union_support(policies, observations)
        return (np.stack([p._probs[obs] for p in policies]) > 0).any(axis=0)

    # ------------------------------------------------------------------ specs
    def to_spec(self) -> dict:
        return {"class": self.kind, "probs": self._probs.tolist()}

    @classmethod
    def from_spec(cls, spec: dict, **context: Any) -> "TabularPolicy":
        from isreplay.policies.spec import check_keys, numeric_array

        if "probs" not in spec:
            raise PolicyError("tabular spec needs a 'probs' table")
        check_keys(spec, cls.kind, ("probs",))
        return cls(numeric_array("probs", spec["probs"], 2, "a numeric array [observation][action]"))
