"""Monte Carlo evaluation of a policy by fresh trials (thesis §4.3.2: "10000 separate trials").

:func:`evaluate_policy` runs N trials and reports each source's mean return with its
standard error. Two vectorised simulators run all N trials at once, looping over time
steps only, and sample exactly the process the environment's ``step`` samples:

* finite worlds (a ``model()``, :class:`~isreplay.worlds.FiniteWorldEnv`) with a
  policy that has a finite-state-controller form (``controller()``): the joint chain
  of world state and memory, by inverse-CDF draws from the model's arrays
  (:func:`simulate_controller`);
* worlds with a ``batch_returns(choose, n, rng)`` method (the robot collision world)
  with a reactive policy that scores observations in bulk (``probabilities``), or a
  mixture of such policies.

Anything else is run trial by trial through :func:`isreplay.simulate.run_trials`.
"""

from __future__ import annotations

from typing import Any, Callable

import numpy as np

from isreplay.errors import PolicyError, WorldError
from isreplay.policies.base import Controller, check_distribution_array
from isreplay.worlds import finite_model, reward_sources
from isreplay.worlds.model import FiniteModel

#: Evaluation methods: pick automatically, force a vectorised simulator, or force env.step.
METHODS = ("auto", "vectorized", "env")
#: Upper bound on the entries of one [trials, states] block of cumulative probabilities.
_BLOCK_ENTRIES = 1 << 22


# --------------------------------------------------------------------------- sampling
def draw_rows(cum: np.ndarray, u: np.ndarray) -> np.ndarray:
    """Inverse-CDF draws: for each row r, the first i with ``cum[r, i] > u[r]``.

    ``cum`` ``[n, K]`` holds cumulative distributions (last entry ≈ 1), ``u`` ``[n]``
    uniforms in [0, 1). Same rule as ``np.searchsorted(cum_row, u, side="right")``
    (what :class:`~isreplay.worlds.FiniteWorldEnv` uses), clipped to K - 1 against
    rounding in the last entry.
    """
    idx = (cum <= u[:, None]).sum(axis=1)
    return np.minimum(idx, cum.shape[1] - 1)


def simulate_controller(
    model: FiniteModel, controller: Controller, n_trials: int, rng: np.random.Generator,
    progress: Callable[[int], None] | None = None,
) -> np.ndarray:
    """``[n_trials, K]`` returns of a finite-state controller in a finite world.

    Per step, for all trials at once (the timing of ``shared/worlds.md``):
    x_t ~ O[s_t], a_t ~ π_a(x_t, m_t, ·), m_{t+1} ~ π_m(x_t, m_t, ·),
    s_{t+1} ~ P[s_t, a_t, ·], r_t = R[s_t, a_t, s_{t+1}]; s_0 ~ p₀, m_0 ~ μ₀.
    A reactive policy is the controller with one memory state (its draws are skipped).
    Trials run in blocks; ``progress`` is called with the number done after each.
    """
    pa = check_distribution_array("action_probs", controller.action_probs, "[observation][memory][action]", ndim=3)
    pm = check_distribution_array("memory_probs", controller.memory_probs, "[observation][memory][next memory]", ndim=3)
    m0 = check_distribution_array("initial_memory", controller.initial_memory, "[memory]", ndim=1)
    if pa.shape[0] != model.n_observations or pa.shape[2] != model.n_actions:
        raise PolicyError(
            f"policy is for {pa.shape[0]} observations x {pa.shape[2]} actions, but the world has "
            f"{model.n_observations} observations x {model.n_actions} actions"
        )
    n_mem = m0.shape[0]
    if pa.shape[1] != n_mem or pm.shape != (pa.shape[0], n_mem, n_mem):
        raise PolicyError(
            f"controller arrays disagree: action_probs {list(pa.shape)}, memory_probs {list(pm.shape)}, "
            f"initial_memory {list(m0.shape)}"
        )
    cum_pa, cum_pm, cum_m0 = np.cumsum(pa, axis=-1), np.cumsum(pm, axis=-1), np.cumsum(m0)
    cum_init = np.cumsum(model.initial)
    cum_obs = np.cumsum(model.observations, axis=-1)
    cum_next = np.cumsum(model.transitions, axis=-1)
    obs_fixed = _certain(model.observations)
    out = np.empty((n_trials, model.n_sources))
    block = max(1, _BLOCK_ENTRIES // max(model.n_states, model.n_observations, 1))
    for start in range(0, n_trials, block):
        n = min(block, n_trials - start)
        s = draw_rows(np.broadcast_to(cum_init, (n, len(cum_init))), rng.random(n))
        m = np.zeros(n, dtype=np.int64) if n_mem == 1 else draw_rows(np.broadcast_to(cum_m0, (n, n_mem)), rng.random(n))
        ret = np.zeros((n, model.n_sources))
        for _ in range(model.horizon):
            x = obs_fixed[s] if obs_fixed is not None else draw_rows(cum_obs[s], rng.random(n))
            a = draw_rows(cum_pa[x, m], rng.random(n))
            if n_mem > 1:
                m_next = draw_rows(cum_pm[x, m], rng.random(n))
            else:
                m_next = m
            s_next = draw_rows(cum_next[s, a], rng.random(n))
            ret += model.rewards[s, a, s_next]
            s, m = s_next, m_next
        out[start : start + n] = ret
        if progress is not None:
            progress(start + n)
    return out


def _certain(probs: np.ndarray) -> np.ndarray | None:
    """The certain outcome of every row, or None unless every row is certain."""
    if np.all(probs.max(axis=-1) == 1.0):
        return probs.argmax(axis=-1)
    return None


def _bulk_chooser(policy: Any, n_trials: int, rng: np.random.Generator) -> Callable | None:
    """A ``choose(t, observations, rng)`` for all trials at once, or None if the policy has none.

    Reactive policies with ``probabilities(observations) -> [n, A]`` qualify; so does a
    mixture of them (the component of each trial is drawn once, thesis §4.2.1).
    """
    components = getattr(policy, "components", None)
    if components is not None and hasattr(policy, "weights"):
        if not all(getattr(c, "reactive", False) and hasattr(c, "probabilities") for c in components):
            return None
        weights = np.asarray(policy.weights, dtype=float)
        which = draw_rows(np.broadcast_to(np.cumsum(weights), (n_trials, len(weights))), rng.random(n_trials))
        groups = [(k, np.flatnonzero(which == k)) for k in range(len(components))]

        def choose_mixture(t: int, obs: np.ndarray, g: np.random.Generator) -> np.ndarray:
            actions = np.empty(len(obs), dtype=np.int64)
            for k, idx in groups:
                if len(idx):
                    p = components[k].probabilities(obs[idx])
                    actions[idx] = draw_rows(np.cumsum(p, axis=1), g.random(len(idx)))
            return actions

        return choose_mixture
    if getattr(policy, "reactive", False) and hasattr(policy, "probabilities"):

        def choose(t: int, obs: np.ndarray, g: np.random.Generator) -> np.ndarray:
            p = policy.probabilities(obs)
            return draw_rows(np.cumsum(p, axis=1), g.random(len(obs)))

        return choose
    return None


def _controller_or_none(policy: Any) -> Controller | None:
    make = getattr(policy, "controller", None)
    if not callable(make):
        return None
    try:
        c = make()
    except PolicyError:
        return None
    return c if isinstance(c, Controller) else None


def _model_or_none(env: Any) -> FiniteModel | None:
    try:
        return finite_model(env)
    except WorldError:
        return None


# --------------------------------------------------------------------------- summary
def summarize_returns(returns: np.ndarray, sources: tuple[str, ...]) -> dict[str, dict[str, float]]:
    """Per source: mean (``value``), ``stderr`` = std/√N (sample std, ddof 1), ``std``, ``min``, ``max``."""
    n = returns.shape[0]
    out = {}
    for k, name in enumerate(sources):
        r = returns[:, k]
        std = float(r.std(ddof=1)) if n > 1 else 0.0
        out[name] = {
            "value": float(r.mean()),
            "stderr": float(std / np.sqrt(n)) if n > 0 else float("nan"),
            "std": std,
            "min": float(r.min()),
            "max": float(r.max()),
        }
    return out


def policy_returns(
    env: Any, policy: Any, n_trials: int, seed: int | None = None, method: str = "auto",
    progress: Callable[[int], None] | None = None,
) -> tuple[np.ndarray, str]:
    """``([n_trials, K] returns, method used)``: the raw per-trial returns of :func:`evaluate_policy`."""
    if method not in METHODS:
        raise ValueError(f"Expect `method` to be one of {METHODS}, actually: {method!r}")
    if isinstance(n_trials, bool) or not isinstance(n_trials, (int, np.integer)) or n_trials < 1:
        raise ValueError(f"Expect `n_trials` to be a positive integer, actually: {n_trials!r}")
    n_trials = int(n_trials)
    rng = np.random.default_rng(seed)
    if method != "env":
        model = _model_or_none(env)
        controller = _controller_or_none(policy) if model is not None else None
        if controller is not None and not _shortened(env, model.horizon):
            returns = simulate_controller(model, controller, n_trials, rng, progress)
            return returns, "vectorized-finite"
        batch = getattr(env.unwrapped, "batch_returns", None)
        choose = _bulk_chooser(policy, n_trials, rng) if callable(batch) else None
        if choose is not None and not _shortened(env, getattr(env.unwrapped, "horizon", None)):
            returns = np.asarray(batch(choose, n_trials, rng), dtype=float)
            if progress is not None:
                progress(n_trials)
            return returns, "vectorized-batch"
        if method == "vectorized":
            raise PolicyError(
                f"no vectorised simulator for a {type(policy).__name__} in {env}: it needs a finite world and a "
                "policy with controller(), or a world with batch_returns() and a reactive policy with probabilities()"
            )
    from isreplay.simulate import run_trials

    trials = run_trials(env, policy, n_trials, seed=seed, progress=progress)
    return np.stack([t.returns for t in trials]), "env"


def _shortened(env: Any, horizon: int | None) -> bool:
    """True when a TimeLimit wrapper ends trials before the world's own horizon."""
    limit = getattr(getattr(env, "spec", None), "max_episode_steps", None)
    return limit is not None and horizon is not None and limit < horizon


def evaluate_policy(
    env: Any,
    policy: Any,
    n_trials: int,
    seed: int | None = None,
    progress: Callable[[int], None] | None = None,
    method: str = "auto",
) -> dict:
    """The Monte Carlo estimate of a policy's expected return on every source.

    Args:
      env: a Gymnasium world (wrappers allowed), e.g. ``make_env("isreplay/LoadUnload-v0")``.
      policy: any policy of :mod:`isreplay.policies` (or an object with
        ``initial_state``/``act``; those run through the environment).
      n_trials: N, the number of independent trials.
      seed: seeds the simulation (reproducible when given).
      progress: called with the number of trials done.
      method: ``"auto"`` (vectorised where possible, else the environment),
        ``"vectorized"`` (raise :class:`PolicyError` if impossible) or ``"env"``.

    Returns ``{"n_trials": N, "method": ..., "seed": seed, "sources": {name: {"value",
    "stderr", "std", "min", "max"}}}`` with value the mean return and stderr = std/√N.
    """
    returns, used = policy_returns(env, policy, n_trials, seed, method, progress)
    sources = reward_sources(env)
    if returns.shape[1] != len(sources):
        raise WorldError(f"world {env} returns {returns.shape[1]} reward sources but declares {list(sources)}")
    return {"n_trials": int(n_trials), "method": used, "seed": seed, "sources": summarize_returns(returns, sources)}


__all__ = ["METHODS", "draw_rows", "evaluate_policy", "policy_returns", "simulate_controller", "summarize_returns"]
