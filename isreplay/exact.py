"""Exact expected returns of finite-state controllers on finite worlds.

The reference values that tests and benchmarks compare estimators against: no Monte
Carlo noise, just the Markov chain over (world state, memory state) pushed forward T
steps (thesis §1.2.1 for the world, §3.1.1 for the controller).
"""

from __future__ import annotations

from typing import Any

import numpy as np

from isreplay.errors import PolicyError
from isreplay.policies.base import Controller, check_distribution_array
from isreplay.worlds import finite_model
from isreplay.worlds.model import FiniteModel


def _as_controller(policy: Any) -> Controller:
    if isinstance(policy, Controller):
        return policy
    make = getattr(policy, "controller", None)
    if not callable(make):
        raise PolicyError(
            f"exact evaluation needs a Controller or a policy with .controller(), got {type(policy).__name__}"
        )
    controller = make()
    if not isinstance(controller, Controller):
        raise PolicyError(
            f"{type(policy).__name__}.controller() returned {type(controller).__name__}, not a Controller"
        )
    return controller


def _check_controller(c: Controller, model: FiniteModel) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    pa = check_distribution_array("action_probs", c.action_probs, "[observation][memory][action]", ndim=3)
    pm = check_distribution_array("memory_probs", c.memory_probs, "[observation][memory][next memory]", ndim=3)
    m0 = check_distribution_array("initial_memory", c.initial_memory, "[memory]", ndim=1)
    n_mem = m0.shape[0]
    if pa.shape[1] != n_mem or pm.shape != (pa.shape[0], n_mem, n_mem):
        raise PolicyError(
            f"controller arrays disagree: action_probs {list(pa.shape)}, memory_probs {list(pm.shape)}, "
            f"initial_memory {list(m0.shape)} (expected [X, M, A], [X, M, M], [M])"
        )
    if pa.shape[0] != model.n_observations or pa.shape[2] != model.n_actions:
        raise PolicyError(
            f"policy is for {pa.shape[0]} observations x {pa.shape[2]} actions, but the world has "
            f"{model.n_observations} observations x {model.n_actions} actions"
        )
    return pa, pm, m0


def _mixture_returns(model: FiniteModel, policy: Any) -> np.ndarray:
    components = list(policy.components)
    weights = np.asarray(policy.weights, dtype=float)
    if weights.shape != (len(components),) or not components:
        raise PolicyError(f"mixture has {len(components)} components but weights of shape {list(weights.shape)}")
    if np.any(weights < 0) or not np.all(np.isfinite(weights)) or abs(weights.sum() - 1.0) > 1e-6:
        raise PolicyError(f"mixture weights must be a probability vector, got {weights.tolist()}")
    return sum(w * exact_returns(model, c) for w, c in zip(weights, components))


def exact_returns(model: FiniteModel, policy: Any) -> np.ndarray:
    """The exact expected return of each source, shape ``(K,)``.

    ``policy`` is a :class:`Controller` or any object with ``.controller()``. An object
    with ``components`` and ``weights`` is a mixture that draws one component per trial
    (thesis §4.2.1), so its return is Σ_k α_k R(π_k).

    With d_t(s, m) the joint distribution of world and memory state at step t,
    d_0(s, m) = p₀(s) μ₀(m), and the timing of ``shared/worlds.md`` (x_t ~ O[s_t],
    a_t ~ π_a(x_t, m_t), m_{t+1} ~ π_m(x_t, m_t), s_{t+1} ~ P[s_t, a_t]):

        κ(s, m, a, m') = Σ_x O(s, x) π_a(x, m, a) π_m(x, m, m')
        d_{t+1}(s', m') = Σ_{s, m, a} d_t(s, m) κ(s, m, a, m') P(s' | s, a)
        R = Σ_{t<T} Σ_{s, m, a} d_t(s, m) κ(s, m, a, ·) Σ_s' P(s' | s, a) R(s, a, s').

    Raises:
        PolicyError: the controller's observation or action count does not match the
            model, or its arrays are not distributions.
    """
    if hasattr(policy, "components") and hasattr(policy, "weights"):
        return _mixture_returns(model, policy)
    pa, pm, m0 = _check_controller(_as_controller(policy), model)
    kernel = np.einsum("sx,xma,xmn->sman", model.observations, pa, pm)  # κ [S, M, A, M']
    step_reward = np.einsum("sman,sak->smk", kernel, model.expected_rewards())  # [S, M, K]
    occupancy = _occupancy(model.initial, m0, kernel, model.transitions, model.horizon)
    return np.einsum("sm,smk->k", occupancy, step_reward)


#: Above this many (state, memory) pairs the chain is stepped without forming its matrix.
_JOINT_MATRIX_LIMIT = 2048


def _occupancy(
    initial: np.ndarray,
    initial_memory: np.ndarray,
    kernel: np.ndarray,
    transitions: np.ndarray,
    horizon: int,
    joint_limit: int | None = None,
) -> np.ndarray:
    """Σ_{t<T} d_t(s, m), shape ``[S, M]``, for the chain of :func:`exact_returns`.

    Small chains form the ``[SM, SM]`` matrix once and take one vector-matrix product
    per step; large ones apply κ and P in turn (memory ``O(S·A·M)`` per step).
    """
    n_states, n_memory = kernel.shape[0], kernel.shape[1]
    d = np.outer(initial, initial_memory)
    occupancy = np.zeros_like(d)
    if n_states * n_memory <= (_JOINT_MATRIX_LIMIT if joint_limit is None else joint_limit):
        q = np.einsum("sman,sat->smtn", kernel, transitions).reshape(n_states * n_memory, -1)
        d, occupancy = d.ravel(), occupancy.ravel()
        for _ in range(horizon):
            occupancy += d
            d = d @ q
        return occupancy.reshape(n_states, n_memory)
    for _ in range(horizon):
        occupancy += d
        flow = np.einsum("sm,sman->san", d, kernel)  # P(s_t, a_t, m_{t+1})
        d = np.tensordot(transitions, flow, axes=([0, 1], [0, 1]))  # d_{t+1} [S', M']
    return occupancy


def exact_returns_env(env: Any, policy: Any) -> np.ndarray:
    """:func:`exact_returns` on the :class:`FiniteModel` of a Gymnasium world (through wrappers)."""
    return exact_returns(finite_model(env), policy)
