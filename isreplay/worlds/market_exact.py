"""Exact expected profit (and its standard deviation) in the basic market-maker world.

The true price p* is a martingale, so the expected profit of a day is the expected sum
over its trades of what each trade earns measured at the true price of its moment
(``shared/worlds.md``): a trader's buy at the quote p earns p − p*, a sell earns
p* − p. Uninformed trades cancel in expectation; the informed trader trades only
against the market-maker, so

    E[profit] = Σ_t E[r_t],   E[r_t] = −λi E|d_t|,   d_t = p_t − p*_t           (1)

with d_t the difference at step t's event. The difference d and the imbalance are a
Markov chain under any policy with a finite-state-controller form on the world's
observation (a reactive table or Boltzmann policy on the clipped imbalance, a
controller on the raw orders): :func:`market_chain` pushes the distribution over
(memory, d, imbalance) forward T steps.

The day's profit is also the sum of the changes in the true net worth W = cash +
inventory · p*: a trade at difference d changes W by ±d (s d, s = +1 for a trader's buy,
−1 for a sell) and moves the inventory I by −s; a move δ = ±1 of p* changes W by I δ.
These increments are affine in (R, I), R the profit so far, so the chain carries, for
each state, the mass P and the unnormalised moments E[R], E[I], E[R²], E[R I], E[I²];
their final sums give E[profit] (equal to (1): a test checks it) and
Var[profit] = E[R²] − E[R]² (thesis fig 5.2's band).

Truncation: d is kept in [−D, D] and the imbalance in [−B, B]. Mass that would leave
is dropped and counted (``escaped``). Every step changes |d| by at most 2 and the
inventory by at most 1, so the profit of any day satisfies |R_T| ≤ Σ_{t<T} 2t = T(T − 1);
the dropped days change E[profit] by at most ``escaped`` · T(T − 1) and E[profit²] by at
most ``escaped`` · T²(T − 1)² (:attr:`MarketExact.error_bound`). :func:`market_exact`
doubles D and B until that bound is below ``tol`` (at D ≥ 2T, B ≥ T nothing can
escape and the chain is exact).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np

from isreplay.errors import PolicyError, WorldError
from isreplay.policies.base import Controller, check_distribution_array
from isreplay.worlds.market import CLIP, HORIZON, OBSERVATIONS, event_probabilities
from isreplay.worlds.model import check_horizon

#: Default tolerance on the truncation error bound of the expected profit.
TOLERANCE = 1e-6
#: First truncation of |d| and |imbalance| tried by :func:`market_exact`.
START_D, START_B = 32, 16

# the six moments carried per state
_P, _R, _I, _RR, _RI, _II = range(6)


@dataclass(frozen=True)
class MarketExact:
    """The exact evaluation of one policy in the basic market world.

    ``profit``: E[profit]; ``std``: the standard deviation of a day's profit (with
    ``std_bounds`` the interval the truncation leaves for it); ``per_step``: ``[T]`` the
    expected profit of each step's trade, −λi E|d_t| (eq. 1); ``escaped``: the
    probability mass dropped by truncating d to [−D, D] and the imbalance to [−B, B];
    ``error_bound``: a bound on |true E[profit] − ``profit``| (escaped · T(T − 1)).
    """

    profit: float
    std: float
    std_bounds: tuple[float, float]
    per_step: np.ndarray
    escaped: float
    error_bound: float
    d_bound: int
    imbalance_bound: int
    horizon: int
    escaped_d: float = 0.0  # the part of ``escaped`` that left through |d| > D

    @property
    def returns(self) -> np.ndarray:
        """``[1]``: the expected profit (the world's one source)."""
        return np.array([self.profit])

    def to_dict(self) -> dict:
        """JSON-able details (for ``isreplay exact --json``)."""
        return {"std": self.std, "std_bounds": list(self.std_bounds), "truncation_error_bound": self.error_bound,
                "escaped_mass": self.escaped, "d_bound": self.d_bound, "imbalance_bound": self.imbalance_bound}


def _controller(policy: Any, n_obs: int) -> Controller:
    make = getattr(policy, "controller", None)
    c = policy if isinstance(policy, Controller) else (make() if callable(make) else None)
    if not isinstance(c, Controller):
        raise PolicyError(
            f"exact market evaluation needs a policy with a controller form (tabular, boltzmann on the market "
            f"features, fsc), got {type(policy).__name__}")
    pa = check_distribution_array("action_probs", c.action_probs, "[observation][memory][action]", ndim=3)
    pm = check_distribution_array("memory_probs", c.memory_probs, "[observation][memory][next memory]", ndim=3)
    m0 = check_distribution_array("initial_memory", c.initial_memory, "[memory]", ndim=1)
    if pa.shape[0] != n_obs or pa.shape[2] != 3:
        raise PolicyError(f"policy is for {pa.shape[0]} observations x {pa.shape[2]} actions, but the market world "
                          f"has {n_obs} observations x 3 actions")
    if pa.shape[1] != len(m0) or pm.shape != (n_obs, len(m0), len(m0)):
        raise PolicyError(f"controller arrays disagree: action_probs {list(pa.shape)}, memory_probs "
                          f"{list(pm.shape)}, initial_memory {list(m0.shape)}")
    return Controller(pa, pm, m0)


def _shift(q: np.ndarray, k: int, axis: int) -> tuple[np.ndarray, float]:
    """``q`` moved by ``k`` cells along ``axis`` (zeros fill in), and the mass (moment 0) pushed out."""
    if k == 0:
        return q, 0.0
    out = np.zeros_like(q)
    n = q.shape[axis]
    src = [slice(None)] * q.ndim
    dst = [slice(None)] * q.ndim
    lost = [slice(None)] * q.ndim
    if k > 0:
        src[axis], dst[axis], lost[axis] = slice(0, n - k), slice(k, n), slice(n - k, n)
    else:
        src[axis], dst[axis], lost[axis] = slice(-k, n), slice(0, n + k), slice(0, -k)
    out[tuple(dst)] = q[tuple(src)]
    return out, float(q[tuple(lost)][_P].sum())


def _trade(q: np.ndarray, a: np.ndarray, b: float) -> np.ndarray:
    """The moments after R += a, I += b (``a`` broadcast over d): the affine update of each moment."""
    P, R, I, RR, RI, II = q
    return np.stack([P, R + a * P, I + b * P, RR + 2 * a * R + a * a * P, RI + b * R + a * I + a * b * P,
                     II + 2 * b * I + b * b * P])


def _price_move(q: np.ndarray, delta: int) -> np.ndarray:
    """The moments after p* moves by ``delta``: R += δ I (I unchanged)."""
    P, R, I, RR, RI, II = q
    return np.stack([P, R + delta * I, I, RR + 2 * delta * RI + II, RI + delta * II, II])


def _market_step(q: np.ndarray, d_values: np.ndarray, b: int, kernel: np.ndarray, lp: float, lu: float, li: float,
                 imbalance_mode: bool) -> tuple[np.ndarray, float, float]:
    """One step of :func:`market_chain` on a window ``q`` ``[6, M, d, imbalance]`` (d values
    ``d_values``, imbalance −b..b): the event, then the action and the memory move.
    Returns the new window and the mass pushed out of it through d and through the imbalance."""
    d = d_values[None, :, None]
    neg, pos, zero = (d < 0), (d > 0), (d == 0)
    lost = 0.0
    up, l1 = _shift(_price_move(q, +1), -1, 2)  # p* up: d - 1, R += I
    down, l2 = _shift(_price_move(q, -1), +1, 2)
    lost += lp * (l1 + l2)
    none = lp * (up + down) + li * q * zero
    buys = _trade(lu * q + li * q * neg, d, -1.0)  # a trader buys: R += d, I -= 1
    sells = _trade(lu * q + li * q * pos, -d, +1.0)
    out = np.zeros_like(q)
    if imbalance_mode:
        buys, l3 = _shift(buys, +1, 3)
        sells, l4 = _shift(sells, -1, 3)
        lost_i = l3 + l4
        post = buys + none + sells  # the observation depends on the imbalance alone
        obs = np.clip(np.arange(-b, b + 1), -CLIP, CLIP) + CLIP
        for a in range(3):
            w = kernel[obs, a]  # [imbalance, m, m']
            if w.shape[1] == 1:
                moved = post * w[None, None, None, :, 0, 0]
            else:
                moved = np.einsum("kmdi,imn->kndi", post, w)
            if a != 1:  # the quote changed: the imbalance resets to 0
                reset = np.zeros_like(moved)
                reset[..., b] = moved.sum(axis=3)
                moved = reset
            moved, l5 = _shift(moved, a - 1, 2)
            lost += l5
            out += moved
        return out, lost, lost_i
    for order, part in ((0, sells), (1, none), (2, buys)):
        for a in range(3):
            moved, l5 = _shift(np.einsum("kmdi,mn->kndi", part, kernel[order, a]), a - 1, 2)
            lost += l5
            out += moved
    return out, lost, 0.0


def market_chain(
    policy: Any,
    noise: float,
    horizon: int = HORIZON,
    *,
    observation: str = "imbalance",
    d_bound: int = START_D,
    imbalance_bound: int = START_B,
) -> MarketExact:
    """Push the distribution over (memory, d, imbalance) forward ``horizon`` steps.

    State before step t's event: d = p − p* ∈ [−D, D], the raw imbalance ∈ [−B, B]
    (tracked only for ``observation="imbalance"``), the controller's memory m. Step t:

    1. the event (:func:`~isreplay.worlds.market.event_probabilities`): p* ± 1 moves d
       by ∓1 and R by ±I; an uninformed buy (sell) moves the imbalance by +1 (−1), R by
       +d (−d), I by −1 (+1); the informed trader buys where d < 0, sells where d > 0;
       the expected trade profit of the step is −λi Σ P(d) |d| (eq. 1);
    2. the observation x (the clipped imbalance + 3, or the order), the action
       a ~ π_a(x, m) and memory m' ~ π_m(x, m); d moves by a − 1, and where a ≠ 1 the
       imbalance is reset to 0.
    """
    horizon = check_horizon(horizon)
    if observation not in OBSERVATIONS:
        raise WorldError(f"Expect `observation` to be one of {', '.join(OBSERVATIONS)}, actually: {observation!r}")
    imbalance_mode = observation == "imbalance"
    c = _controller(policy, 2 * CLIP + 1 if imbalance_mode else 3)
    pa, pm, m0 = c.action_probs, c.memory_probs, c.initial_memory
    lp, _, lu, _, li = event_probabilities(noise)
    D = int(d_bound)
    B = int(imbalance_bound) if imbalance_mode else 0
    if D < 1 or B < 0 or (imbalance_mode and B < 1):
        raise WorldError(f"truncation bounds must be at least 1, got d_bound={d_bound}, imbalance_bound={imbalance_bound}")
    n_mem = len(m0)
    q = np.zeros((6, n_mem, 2 * D + 1, 2 * B + 1))
    q[_P, :, D, B] = m0
    # per observation and action: the memory kernel W[x, a, m, m'] = π_a(x, m, a) π_m(x, m, m')
    kernel = np.einsum("xma,xmn->xamn", pa, pm)
    per_step = np.zeros(horizon)
    escaped_d = escaped_i = 0.0
    for t in range(horizon):
        # the window that holds every state reachable by the end of this step:
        # |d| <= 2t and |imbalance| <= t before it, each moved by at most 2 and 1
        wd, wi = min(D, 2 * t + 2), min(B, t + 1)
        win = (slice(None), slice(None), slice(D - wd, D + wd + 1), slice(B - wi, B + wi + 1))
        sub, lost_d, lost_i = _market_step(q[win], np.arange(-wd, wd + 1, dtype=float), wi, kernel, lp, lu, li, imbalance_mode)
        per_step[t] = -li * float((q[win][_P] * np.abs(np.arange(-wd, wd + 1))[None, :, None]).sum())
        q[win] = sub
        escaped_d += lost_d
        escaped_i += lost_i
    escaped = escaped_d + escaped_i
    mean = float(q[_R].sum())
    second = float(q[_RR].sum())
    span = float(horizon * (horizon - 1))
    e1, e2 = escaped * span, escaped * span * span
    var = max(second - mean * mean, 0.0)
    lo_mean_sq = 0.0 if abs(mean) <= e1 else (abs(mean) - e1) ** 2
    var_lo = max(second - (abs(mean) + e1) ** 2, 0.0)
    var_hi = max(second + e2 - lo_mean_sq, 0.0)
    return MarketExact(mean, float(np.sqrt(var)), (float(np.sqrt(var_lo)), float(np.sqrt(var_hi))), per_step,
                       escaped, e1, D, B, horizon, escaped_d)


def market_exact(
    policy: Any,
    noise: float,
    horizon: int = HORIZON,
    *,
    observation: str = "imbalance",
    tol: float = TOLERANCE,
) -> MarketExact:
    """Exact expected profit of ``policy`` (and its standard deviation), with the
    truncation of :func:`market_chain` widened until its error bound is below ``tol``.

    ``policy``: any policy with a controller form on the world's observation (a table or
    Boltzmann policy on the clipped imbalance, a controller on the raw orders), or a
    mixture of such policies (component k drawn once per day with probability α_k, so
    E = Σ α_k E_k and E[R²] = Σ α_k E_k[R²]).
    """
    if hasattr(policy, "components") and hasattr(policy, "weights"):
        alpha = np.asarray(policy.weights, dtype=float)
        parts = [market_exact(c, noise, horizon, observation=observation, tol=tol) for c in policy.components]
        mean = float(sum(a * p.profit for a, p in zip(alpha, parts)))
        second = float(sum(a * (p.std ** 2 + p.profit ** 2) for a, p in zip(alpha, parts)))
        lo = float(sum(a * (p.std_bounds[0] ** 2 + p.profit ** 2) for a, p in zip(alpha, parts)))
        hi = float(sum(a * (p.std_bounds[1] ** 2 + p.profit ** 2) for a, p in zip(alpha, parts)))
        return MarketExact(mean, float(np.sqrt(max(second - mean ** 2, 0.0))),
                           (float(np.sqrt(max(lo - mean ** 2, 0.0))), float(np.sqrt(max(hi - mean ** 2, 0.0)))),
                           sum(a * p.per_step for a, p in zip(alpha, parts)), float(sum(a * p.escaped for a, p in zip(alpha, parts))),
                           float(sum(a * p.error_bound for a, p in zip(alpha, parts))),
                           max(p.d_bound for p in parts), max(p.imbalance_bound for p in parts), check_horizon(horizon))
    horizon = check_horizon(horizon)
    D, B = START_D, START_B
    while True:
        D, B = min(D, 2 * horizon), min(B, horizon)
        result = market_chain(policy, noise, horizon, observation=observation, d_bound=D, imbalance_bound=B)
        if result.error_bound <= tol or (D >= 2 * horizon and B >= horizon):
            return result
        # widen the bound(s) through which too much escaped (each gets half the tolerance)
        span = float(horizon * (horizon - 1))
        wide_d = result.escaped_d * span > tol / 2 or B >= horizon
        wide_b = (result.escaped - result.escaped_d) * span > tol / 2 or D >= 2 * horizon
        D, B = (2 * D if wide_d else D), (2 * B if wide_b else B)


def stationary_profit_per_step(
    policy: Any, noise: float, *, steps: int = 1500, d_bound: int = 60, imbalance_bound: int = CLIP + 1,
) -> float:
    """The per-step expected profit −λi E|d| of the chain after ``steps`` steps (its
    stationary limit, for policies whose chain mixes, e.g. threshold policies; the
    imbalance of threshold k never leaves [−k, k], so the default bound loses nothing)."""
    return float(market_chain(policy, noise, steps, d_bound=d_bound, imbalance_bound=imbalance_bound).per_step[-1])


def threshold_one_closed_form(noise: float, a: float = 0.2) -> float:
    """``shared/worlds.md``: the stationary expected profit per step of threshold 1,
    −2(a + u)(a + u + 1) / (2a + 2u + 1)² with a = 0.2, u = noise (−0.245 at noise 0)."""
    u = float(noise)
    return -2.0 * (a + u) * (a + u + 1.0) / (2.0 * a + 2.0 * u + 1.0) ** 2


__all__ = [
    "MarketExact",
    "market_chain",
    "market_exact",
    "stationary_profit_per_step",
    "threshold_one_closed_form",
]
