"""Linear Boltzmann (softmax) policies over product-space features (thesis §3.2)."""

from __future__ import annotations

from functools import cached_property
from typing import Any, Sequence

import numpy as np
from scipy.special import logsumexp

from isreplay.data import TrialBatch, segment_sum
from isreplay.errors import PolicyError
from isreplay.policies.base import DEFAULT_FLOOR, Constraints, Controller, Policy
from isreplay.policies.features import FeatureMap, get_feature_map

#: The thesis confines the weights to the box [-2, 2]^F (§3.2.2).
DEFAULT_BOUND = 2.0
#: Discrete feature maps with at most this many numbers X·A·F are scored from a batch's
#: (x, a) counts (:meth:`BoltzmannPolicy.log_likelihood`) rather than step by step.
_COUNTS_PATH_ENTRIES = 1 << 20


def boltzmann_log_probs(phi: np.ndarray, weights: np.ndarray) -> np.ndarray:
    """log π(x, a) = wᵀφ_{x,a} − log Σ_{a'} exp(wᵀφ_{x,a'}) (thesis §3.2.1).

    ``phi`` is ``[N, A, F]``; ``weights`` is ``[F]`` (gives ``[N, A]``) or ``[F, P]``
    for P policies at once (gives ``[N, A, P]``).
    """
    logits = phi @ weights
    return logits - logsumexp(logits, axis=1, keepdims=True)


def boltzmann_score(phi: np.ndarray, actions: np.ndarray, probs: np.ndarray) -> np.ndarray:
    """∂ log π(x_t, a_t) / ∂w = φ_{x_t,a_t} − Σ_{a'} π(x_t, a') φ_{x_t,a'} (thesis §3.2.1).

    ``phi`` ``[N, A, F]``, ``actions`` ``[N]``, ``probs`` ``[N, A]``; returns ``[N, F]``.
    Summed over a trial's steps this is ∂ log A(h, w) / ∂w, the thesis's
    ∂A/∂w = A Σ_t [φ_{x_t,a_t} − Σ_{a'} φ_{x_t,a'} π(x_t, a')] divided by A.
    """
    taken = phi[np.arange(len(actions)), actions]
    return taken - np.einsum("na,naf->nf", probs, phi)


class BoltzmannPolicy(Policy):
    """π(x, a) ∝ exp(wᵀφ(x, a)) with a named feature map (thesis §3.2.1).

    Spec: ``{"class": "boltzmann", "weights": [w...], "features": "<feature map>"}``
    (optionally ``"bound"``, the half-width of the weight box, default 2 as in §3.2.2).
    θ = w; search keeps w in the box [-bound, bound]^F. Every action always has
    positive probability, so :meth:`action_support` is ``None``.

    log A(h, w) = Σ_t log π(x_t, a_t), computed for all steps of all trials at once
    (features of every step, a logsumexp over actions, a segment sum per trial).
    """

    kind = "boltzmann"
    reactive = True

    def __init__(self, weights: Any, features: str | FeatureMap, bound: float = DEFAULT_BOUND):
        fmap = get_feature_map(features)
        try:
            w = np.array(weights, dtype=float)
        except (TypeError, ValueError):
            raise PolicyError("weights must be a numeric vector") from None
        if w.ndim != 1 or len(w) != fmap.n_features:
            raise PolicyError(
                f"feature map {fmap.name!r} has {fmap.n_features} features, so weights must be a vector "
                f"of {fmap.n_features}, got shape {list(w.shape)}"
            )
        if not np.all(np.isfinite(w)):
            raise PolicyError("weights contain a non-finite value")
        try:
            bound = float(bound)
        except (TypeError, ValueError):
            raise PolicyError(f"the weight bound must be a number, got {bound!r}") from None
        if not bound > 0:
            raise PolicyError(f"the weight bound must be positive, got {bound:g}")
        w.setflags(write=False)
        self._weights = w
        self._features = fmap
        self._bound = bound

    # ------------------------------------------------------------------ basics
    @cached_property
    def _table(self) -> np.ndarray | None:
        """π(x, ·) for every x of a discrete feature map (for acting and controller())."""
        x = self._features.n_observations
        return None if x is None else self.probabilities(np.arange(x))

    @property
    def weights(self) -> np.ndarray:
        return self._weights

    @property
    def feature_map(self) -> FeatureMap:
        return self._features

    @property
    def bound(self) -> float:
        return self._bound

    @property
    def n_actions(self) -> int:
        return self._features.n_actions

    @property
    def n_observations(self) -> int | None:
        return self._features.n_observations

    @classmethod
    def zeros(cls, features: str | FeatureMap, bound: float = DEFAULT_BOUND) -> "BoltzmannPolicy":
        """The uniform policy (w = 0)."""
        return cls(np.zeros(get_feature_map(features).n_features), features, bound)

    @classmethod
    def random(cls, features: str | FeatureMap, rng: np.random.Generator, bound: float = DEFAULT_BOUND) -> "BoltzmannPolicy":
        """Weights uniform in the box [-bound, bound]^F."""
        f = get_feature_map(features).n_features
        return cls(rng.uniform(-bound, bound, size=f), features, bound)

    @property
    def params(self) -> np.ndarray:
        return self._weights.copy()

    def with_params(self, theta: np.ndarray) -> "BoltzmannPolicy":
        theta = np.asarray(theta, dtype=float)
        if theta.shape != self._weights.shape:
            raise PolicyError(f"boltzmann policy needs {len(self._weights)} parameters, got shape {list(theta.shape)}")
        return BoltzmannPolicy(theta, self._features, self._bound)

    def constraints(self, floor: float = DEFAULT_FLOOR) -> Constraints:
        f = len(self._weights)
        return Constraints.box(np.full(f, -self._bound), np.full(f, self._bound))

    # ------------------------------------------------------------------ probabilities
    def log_probabilities(self, observations: np.ndarray) -> np.ndarray:
        """log π(x, ·) for each of N observations, ``[N, A]``."""
        return boltzmann_log_probs(self._features.features(observations), self._weights)

    def probabilities(self, observations: np.ndarray) -> np.ndarray:
        """π(x, ·) for each of N observations, ``[N, A]``."""
        return np.exp(self.log_probabilities(observations))

    # ------------------------------------------------------------------ likelihood
    @cached_property
    def _log_table(self) -> np.ndarray | None:
        """log π(x, a) ``[X, A]`` for a small discrete feature map (``None`` otherwise): the
        likelihood of a batch is then Σ_{x,a} N_h(x, a) log π(x, a) from its counts, one
        product instead of the features of every step (what a table does)."""
        fm = self._features
        x = fm.n_observations
        if x is None or x * fm.n_actions * max(fm.n_features, 1) > _COUNTS_PATH_ENTRIES:
            return None
        return self.log_probabilities(np.arange(x))

    def log_likelihood(self, batch: TrialBatch) -> np.ndarray:
        self._check_batch(batch)
        if self._log_table is not None:
            from isreplay.policies.tabular import counts_log_likelihood

            return counts_log_likelihood(batch, self._log_table.ravel())
        logp = self.log_probabilities(batch.observations)
        steps = logp[np.arange(batch.n_steps_total), batch.actions]
        return segment_sum(steps, batch.offsets)

    def prefix_log_likelihood(self, batch: TrialBatch) -> np.ndarray:
        """log A_t(h, w) = Σ_{s≤t} log π(x_s, a_s) for every step (flat, ``(N,)``)."""
        from isreplay.data import segment_cumsum

        self._check_batch(batch)
        logp = self.log_probabilities(batch.observations)
        return segment_cumsum(logp[np.arange(batch.n_steps_total), batch.actions], batch.offsets)

    def log_likelihood_grad(self, batch: TrialBatch) -> tuple[np.ndarray, np.ndarray]:
        """(log A, Σ_t [φ_{x_t,a_t} − Σ_{a'} π(x_t, a') φ_{x_t,a'}]) per trial (thesis §3.2.1)."""
        self._check_batch(batch)
        if self._log_table is not None:  # per (x, a): the score φ(x, a) − Σ π(x, a') φ(x, a'), weighted by counts
            phi = self._features.features(np.arange(self._features.n_observations))
            score = phi - np.einsum("xa,xaf->xf", np.exp(self._log_table), phi)[:, None, :]
            counts = batch.counts_matrix()
            loglik = np.asarray(counts @ self._log_table.ravel()).ravel()
            return loglik, np.asarray(counts @ score.reshape(-1, score.shape[-1]))
        phi = self._features.features(batch.observations)
        logp = boltzmann_log_probs(phi, self._weights)
        rows = np.arange(batch.n_steps_total)
        loglik = segment_sum(logp[rows, batch.actions], batch.offsets)
        grad = segment_sum(boltzmann_score(phi, batch.actions, np.exp(logp)), batch.offsets)
        return loglik, grad

    @classmethod
    def log_likelihood_many(cls, policies: Sequence["BoltzmannPolicy"], batch: TrialBatch) -> np.ndarray:
        """All policies sharing one feature map are scored from one feature array."""
        out = np.empty((batch.n_trials, len(policies)))
        groups: dict[int, list[int]] = {}
        for j, p in enumerate(policies):
            p._check_batch(batch)
            groups.setdefault(id(p._features), []).append(j)
        rows = np.arange(batch.n_steps_total)
        for idx in groups.values():
            if policies[idx[0]]._log_table is not None:  # counts x the stacked log tables
                from isreplay.policies.tabular import counts_log_likelihood

                table = np.stack([policies[j]._log_table.ravel() for j in idx], axis=1)
                out[:, idx] = counts_log_likelihood(batch, table)
                continue
            phi = policies[idx[0]]._features.features(batch.observations)
            w = np.stack([policies[j]._weights for j in idx], axis=1)
            logp = boltzmann_log_probs(phi, w)[rows, batch.actions]
            out[:, idx] = segment_sum(logp, batch.offsets)
        return out

    def _check_batch(self, batch: TrialBatch) -> None:
        fm = self._features
        if batch.n_actions != fm.n_actions or batch.n_observations != fm.n_observations:
            obs = "continuous observations" if fm.n_observations is None else f"{fm.n_observations} observations"
            got = "continuous observations" if batch.n_observations is None else f"{batch.n_observations} observations"
            raise PolicyError(
                f"feature map {fm.name!r} is for {obs} x {fm.n_actions} actions, "
                f"but the trials have {got} x {batch.n_actions} actions"
            )

    # ------------------------------------------------------------------ acting
    def act(self, state: Any, observation: Any, rng: np.random.Generator) -> tuple[int, Any]:
        if self._table is not None:
            return sample_index(self._table[int(observation)], rng), None
        z = self._features.features(np.asarray(observation)[None, ...])[0] @ self._weights
        return sample_index(np.exp(z - z.max()), rng), None

    def check_spaces(self, n_observations: int | None, n_actions: int) -> None:
        fm = self._features
        if n_actions != fm.n_actions:
            raise PolicyError(f"feature map {fm.name!r} has {fm.n_actions} actions but the world has {n_actions}")
        if n_observations != fm.n_observations:
            want = "continuous observations" if fm.n_observations is None else f"{fm.n_observations} observations"
            got = "continuous observations" if n_observations is None else f"{n_observations} observations"
            raise PolicyError(f"feature map {fm.name!r} is for {want} but the world has {got}")

    def controller(self) -> Controller:
        """The table π(x, a) for every x, as a one-memory-state controller (discrete maps only)."""
        x = self._features.n_observations
        if x is None:
            raise PolicyError(f"feature map {self._features.name!r} has continuous observations: no controller form")
        return Controller(self._table[:, None, :].copy(), np.ones((x, 1, 1)), np.ones(1))

    def action_support(self) -> None:
        return None

    def has_full_support(self) -> bool:
        """Always: π(x, a) = exp(wᵀφ − log Σ exp(wᵀφ)) with finite w and φ is positive
        (and its logarithm finite) for every action at every observation (§3.2.1)."""
        return True

    @classmethod
    def union_support(cls, policies: Sequence["BoltzmannPolicy"], observations: np.ndarray) -> np.ndarray:
        """Every action at every observation (see :meth:`has_full_support`), discrete or continuous."""
        return np.ones((len(observations), policies[0].n_actions), dtype=bool)

    # ------------------------------------------------------------------ specs
    def to_spec(self) -> dict:
        spec = {"class": self.kind, "weights": self._weights.tolist(), "features": self._features.name}
        if self._bound != DEFAULT_BOUND:
            spec["bound"] = self._bound
        return spec

    @classmethod
    def from_spec(cls, spec: dict, default_features: str | FeatureMap | None = None, **context: Any) -> "BoltzmannPolicy":
        """Build from a spec; the feature map is the spec's, else ``default_features`` (the world's)."""
        from isreplay.policies.spec import check_keys, number, numeric_array

        if "weights" not in spec:
            raise PolicyError("boltzmann spec needs a 'weights' vector")
        check_keys(spec, cls.kind, ("weights", "features", "bound"))
        features = spec.get("features", default_features)
        if features is None:
            raise PolicyError("boltzmann spec names no 'features' and the world has no default feature map")
        if "features" in spec and not isinstance(spec["features"], str):
            raise PolicyError(f"boltzmann 'features' must be a feature map name (a string), got {type(spec['features']).__name__}")
        bound = number("the weight bound", spec["bound"]) if "bound" in spec else DEFAULT_BOUND
        return cls(numeric_array("weights", spec["weights"], 1, "a numeric vector"), features, bound)


def sample_index(p: np.ndarray, rng: np.random.Generator) -> int:
    """Draw i with probability p[i] (one uniform and a cumulative sum; faster than rng.choice)."""
    c = np.cumsum(p)
    i = int(np.searchsorted(c, rng.random() * c[-1], side="right"))
    return min(i, len(p) - 1)
