"""Mixture policies (thesis §4.2.1): pick a component at t = 0, follow it all trial."""

from __future__ import annotations

from typing import Any, Sequence

import numpy as np
from scipy.linalg import block_diag
from scipy.special import logsumexp

from isreplay.data import TrialBatch
from isreplay.errors import PolicyError
from isreplay.policies.base import (
    DEFAULT_FLOOR,
    Constraints,
    Controller,
    Policy,
    check_distribution_array,
    support_of,
)
from isreplay.policies.boltzmann import sample_index


def mixture_log_likelihood(log_weights: np.ndarray, component_logliks: np.ndarray) -> np.ndarray:
    """log A(h, mix) = log Σ_k α_k A(h, π_k) (thesis §4.2.1), by logsumexp.

    ``log_weights`` ``[K]``, ``component_logliks`` ``[n, K]``; returns ``[n]``.
    """
    with np.errstate(divide="ignore"):
        return logsumexp(log_weights + component_logliks, axis=1)


def component_likelihood_ratios(log_weights: np.ndarray, component_logliks: np.ndarray, loglik: np.ndarray) -> np.ndarray:
    """A(h, π_k) / A(h, mix), ``[n, K]`` (0 for trials of probability 0).

    The posterior responsibility of component k is α_k times this; it is also
    ∂ log A(h, mix) / ∂α_k.
    """
    finite = np.isfinite(loglik)
    diff = np.where(finite[:, None], component_logliks - np.where(finite, loglik, 0.0)[:, None], -np.inf)
    return np.exp(diff)


class MixturePolicy(Policy):
    """A(h, mix) = Σ_k α_k A(h, π_k): component k drawn once per trial (thesis §4.2.1).

    Spec: ``{"class": "mixture", "weights": [α...], "components": [spec, ...]}``;
    components may be of any class, mixtures included. θ is the components'
    parameters concatenated, then α; search keeps each component in its own
    constraint set and α a simplex with a floor. The gradient is the chain rule:

        ∂ log A / ∂θ_k = r_k ∂ log A_k / ∂θ_k,  ∂ log A / ∂α_k = A_k / A,

    with r_k = α_k A_k / A the responsibility of component k. The chosen component is
    hidden state, so a mixture is not reactive even when every component is.
    """

    kind = "mixture"
    reactive = False

    def __init__(self, components: Sequence[Policy], weights: Any):
        components = tuple(components)
        if not components:
            raise PolicyError("a mixture needs at least one component")
        for i, c in enumerate(components):
            if not isinstance(c, Policy):
                raise PolicyError(f"mixture component {i} is not a policy ({type(c).__name__})")
        w = check_distribution_array("weights", weights, "[component]", ndim=1)
        if len(w) != len(components):
            raise PolicyError(f"mixture has {len(components)} components but {len(w)} weights")
        w.setflags(write=False)
        self._components = components
        self._weights = w
        self._sizes = [c.n_params for c in components]

    # ------------------------------------------------------------------ basics
    @property
    def components(self) -> tuple[Policy, ...]:
        return self._components

    @property
    def weights(self) -> np.ndarray:
        return self._weights

    @property
    def log_weights(self) -> np.ndarray:
        with np.errstate(divide="ignore"):
            return np.log(self._weights)

    @property
    def params(self) -> np.ndarray:
        return np.concatenate([c.params for c in self._components] + [self._weights])

    @property
    def n_params(self) -> int:
        return sum(self._sizes) + len(self._weights)

    def with_params(self, theta: np.ndarray) -> "MixturePolicy":
        theta = np.asarray(theta, dtype=float)
        if theta.shape != (self.n_params,):
            raise PolicyError(f"mixture policy needs {self.n_params} parameters, got shape {list(theta.shape)}")
        parts = np.split(theta, np.cumsum(self._sizes))
        comps = [c.with_params(p) for c, p in zip(self._components, parts[:-1])]
        return MixturePolicy(comps, parts[-1])

    def constraints(self, floor: float = DEFAULT_FLOOR) -> Constraints:
        return Constraints.concat(
            [c.constraints(floor) for c in self._components] + [Constraints.simplex(1, len(self._weights), floor)]
        )

    # ------------------------------------------------------------------ likelihood
    def component_log_likelihoods(self, batch: TrialBatch) -> np.ndarray:
        """``[n, K]`` log A(h, π_k) of each component."""
        return np.stack([c.log_likelihood(batch) for c in self._components], axis=1)

    def log_likelihood(self, batch: TrialBatch) -> np.ndarray:
        return mixture_log_likelihood(self.log_weights, self.component_log_likelihoods(batch))

    def prefix_log_likelihood(self, batch: TrialBatch) -> np.ndarray:
        """log A_t(h, mix) = log Σ_k α_k A_t(h, π_k) for every step (flat, ``(N,)``): the
        component is drawn once per trial, so each prefix's likelihood is the mixture of
        the components' prefix likelihoods (thesis §4.2.1)."""
        comps = np.stack([c.prefix_log_likelihood(batch) for c in self._components], axis=1)
        return mixture_log_likelihood(self.log_weights, comps)

    def log_likelihood_grad(self, batch: TrialBatch) -> tuple[np.ndarray, np.ndarray]:
        lls, grads = zip(*(c.log_likelihood_grad(batch) for c in self._components))
        comp_ll = np.stack(lls, axis=1)
        loglik = mixture_log_likelihood(self.log_weights, comp_ll)
        ratio = component_likelihood_ratios(self.log_weights, comp_ll, loglik)  # A_k / A
        resp = ratio * self._weights
        with np.errstate(invalid="ignore"):  # 0 · inf where a component cannot produce h
            parts = [np.where(resp[:, [k]] > 0, resp[:, [k]] * g, 0.0) for k, g in enumerate(grads)]
        return loglik, np.concatenate(parts + [ratio], axis=1)

    # ------------------------------------------------------------------ acting
    def initial_state(self, rng: np.random.Generator) -> tuple[int, Any]:
        """``(k, component state)`` with k ~ α."""
        k = sample_index(self._weights, rng)
        return k, self._components[k].initial_state(rng)

    def act(self, state: Any, observation: Any, rng: np.random.Generator) -> tuple[int, Any]:
        k, inner = state
        a, inner = self._components[k].act(inner, observation, rng)
        return a, (k, inner)

    def check_spaces(self, n_observations: int | None, n_actions: int) -> None:
        for i, c in enumerate(self._components):
            try:
                c.check_spaces(n_observations, n_actions)
            except PolicyError as e:
                raise PolicyError(f"mixture component {i}: {e}") from None

    def controller(self) -> Controller:
        """The components' controllers side by side (thesis §4.2.1 as a single controller).

        Memory spaces are stacked block-diagonally (memory never moves between
        components) and p(m_0) is α_k p_k(m_0) on component k's block.
        """
        ctrls = [c.controller() for c in self._components]
        shapes = {(c.action_probs.shape[0], c.action_probs.shape[2]) for c in ctrls}
        if len(shapes) > 1:
            raise PolicyError(f"mixture components have different observation x action spaces: {sorted(shapes)}")
        (x_n, _), = shapes
        ap = np.concatenate([c.action_probs for c in ctrls], axis=1)
        pm = np.stack([block_diag(*(c.memory_probs[x] for c in ctrls)) for x in range(x_n)])
        p0 = np.concatenate([w * c.initial_memory for w, c in zip(self._weights, ctrls)])
        return Controller(ap, pm, p0)

    def action_support(self) -> np.ndarray | None:
        supports = [c.action_support() for c in self._components]
        if any(s is None for s in supports):
            return None
        return np.logical_or.reduce(supports)

    def support_components(self) -> tuple[Policy, ...]:
        """The components of positive weight, flattened: a component of weight 0 is never
        chosen, so it cannot take any action."""
        return tuple(a for c, w in zip(self._components, self._weights) if w > 0 for a in c.support_components())

    def has_full_support(self) -> bool:
        return any(c.has_full_support() for c in self.support_components())

    @classmethod
    def union_support(cls, policies: Sequence["MixturePolicy"], observations: np.ndarray) -> np.ndarray:
        """The union over every component of positive weight (each through its own class)."""
        return support_of(policies, observations)

    # ------------------------------------------------------------------ specs
    def to_spec(self) -> dict:
        return {
            "class": self.kind,
            "weights": self._weights.tolist(),
            "components": [c.to_spec() for c in self._components],
        }

    @classmethod
    def from_spec(cls, spec: dict, **context: Any) -> "MixturePolicy":
        from isreplay.policies import policy_from_spec
        from isreplay.policies.spec import check_keys, nesting_depth, numeric_array

        missing = [k for k in ("weights", "components") if k not in spec]
        if missing:
            raise PolicyError(f"mixture spec is missing {', '.join(repr(k) for k in missing)}")
        check_keys(spec, cls.kind, ("weights", "components"))
        depth = nesting_depth(context)
        weights = numeric_array("weights", spec["weights"], 1, "a numeric array [component]")
        comps = spec["components"]
        if not isinstance(comps, list) or not comps:
            raise PolicyError("mixture 'components' must be a non-empty list of policy specs")
        built = []
        for i, c in enumerate(comps):
            try:
                built.append(policy_from_spec(c, **{**context, "_depth": depth + 1}))
            except PolicyError as e:
                if str(e).startswith("mixtures are nested"):
                    raise
                raise PolicyError(f"mixture component {i}: {e}") from None
        return cls(built, weights)
