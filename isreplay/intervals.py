"""Confidence intervals and high-confidence bounds for the mixture estimators (thesis §2.4–2.5).

The thesis leaves error estimates as future work (§6.1.1). This module gives the
estimates of eqs. 2.1/2.2 intervals, as small pure functions over arrays:

* the trial bootstrap (Efron & Tibshirani 1993): percentile (ch. 13), studentized
  ("bootstrap-t", ch. 12) and BCa (ch. 14.3) intervals, and the studentized
  m-out-of-n bootstrap (Bickel, Götze & van Zwet, Statistica Sinica 1997), the
  default: resamples of m = ⌈n^0.8⌉ < n trials miss the rare large weights as often
  as a data set of n misses the larger ones it never drew, so the t* distribution
  keeps the skew that heavy-tailed weights give the estimator, which the full-size
  bootstrap-t understates (benchmarks/ci_coverage.py). A resample changes which
  behaviour policies produced the trials, so the balance-heuristic denominators
  p̄(h) = (1/n) Σ_j c_j A(h, πʲ) (thesis §2.4.2, §2.5) are recomputed for every
  resample from its multiplicities c*_j of the K distinct behaviour policies:
  O(K) per trial and resample, vectorised over resamples (:func:`resampled_log_density`);
* HCOPE, the high-confidence lower bound of Thomas, Theocharous & Ghavamzadeh
  (AAAI 2015, Theorem 1) on truncated importance-weighted returns, with the
  truncation level chosen on a small split of the trials (:func:`hcope_lower_bound`);
* ``bernstein``: a two-sided interval of the same empirical-Bernstein form
  (Maurer & Pontil 2009, Theorem 4) on truncated weights, one HCOPE bound on each
  side, which accounts for the weights' tail by construction;
* the Pareto k̂ diagnostic of the weights' tail (Zhang & Stephens 2009; Vehtari et
  al., "Pareto smoothed importance sampling", JMLR 2024), which with the estimator's
  low-ESS rules says when an interval cannot be trusted.

:func:`confidence_intervals` applies them to a :class:`~isreplay.estimators.ReplayData`
and a target; :class:`IntervalEstimate` is an :class:`~isreplay.estimators.Estimate`
that carries them into ``to_dict`` (``ci_low``, ``ci_high``, ``ci_method`` per source).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Sequence

import numpy as np
import scipy.sparse as sp
from scipy.special import ndtr, ndtri

from isreplay.errors import EstimationError
from isreplay.estimators import Estimate, ReplayData, behaviour_log_likelihoods

#: interval methods; ``normal`` is the estimate ± z·stderr of the delta method.
CI_METHODS = ("bootstrap", "m-out-of-n", "percentile", "studentized", "bca", "bernstein", "hcope", "normal")
#: what ``bootstrap`` means (the method the coverage study found best: benchmarks/ci_coverage.py)
DEFAULT_BOOTSTRAP = "m-out-of-n"
#: the m-out-of-n bootstrap resamples m = ⌈n^M_EXPONENT⌉ trials (m → ∞, m/n → 0)
M_EXPONENT = 0.8
DEFAULT_RESAMPLES = 2000
#: the share of trials on which HCOPE chooses its truncation level (Thomas et al. 2015 use 1/20)
HCOPE_PRE_FRACTION = 0.05
HCOPE_MIN_PRE = 5
#: Pareto k̂ above this (or above 1 − 1/log10 n for small n) marks a tail too heavy for
#: variance-based intervals (Vehtari et al. 2024, §3.2.4)
KHAT_LIMIT = 0.7
#: the largest [trials, distinct behaviour policies] likelihood matrix an interval may hold
MAX_LIKELIHOOD_ELEMENTS = 50_000_000
#: elements of one block of [resamples, trials] arrays
BOOTSTRAP_BLOCK_ELEMENTS = 4_000_000


# --------------------------------------------------------------------------- resampling
def resample_counts(n: int, n_resamples: int, rng: np.random.Generator, m: int | None = None) -> np.ndarray:
    """``[B, n]`` multiplicities of each of n trials in B bootstrap resamples of m
    trials (default n) drawn with replacement (each row sums to m)."""
    idx = rng.integers(0, n, size=(n_resamples, n if m is None else m))
    flat = idx + n * np.arange(n_resamples)[:, None]
    return np.bincount(flat.ravel(), minlength=n_resamples * n).reshape(n_resamples, n).astype(float)


def resampled_log_density(
    log_lik: np.ndarray, policy_of: np.ndarray, counts: np.ndarray, fixed: np.ndarray | None = None
) -> np.ndarray:
    """``[B, n]`` log p̄*(hⁱ) of every trial under each resample's own mixture.

    log p̄*_b(hⁱ) = log Σ_j c*_bj A(hⁱ, πʲ) − log n*_b   (thesis §2.4.2, §2.5),
    c*_bj = Σ_{i: πⁱ = πʲ} counts[b, i],  n*_b = Σ_j c*_bj,

    for the trials with a behaviour spec (``policy_of >= 0``, an index into the K
    columns of ``log_lik`` = log A(hⁱ, πʲ)); trials known only by logged
    propensities (``policy_of == -1``) keep their own ``fixed`` log-probability. The
    sum over j is one ``[B, K] @ [K, n]`` product of likelihoods scaled by each
    trial's largest, O(K) per trial and resample; a trial whose own policy's
    likelihood would underflow that scaling is summed in log space instead. With
    ``counts`` a 0/1 row this is the denominator of a subset of the trials (a split).
    """
    counts = np.atleast_2d(np.asarray(counts, float))
    policy_of = np.asarray(policy_of, np.int64)
    n, k = log_lik.shape
    out = np.empty(counts.shape)
    spec = policy_of >= 0
    if fixed is not None and (~spec).any():
        out[:, ~spec] = np.asarray(fixed)[~spec][None, :]
    if not spec.any():
        return out
    si = np.flatnonzero(spec)
    ll = log_lik[si]
    onehot = sp.csr_matrix((np.ones(len(si)), (np.arange(len(si)), policy_of[si])), shape=(len(si), k))
    c = np.asarray(onehot.T @ counts[:, si].T).T  # [B, K] resampled multiplicities
    n_star = c.sum(axis=1)
    m = ll.max(axis=1)
    m = np.where(np.isfinite(m), m, 0.0)
    with np.errstate(under="ignore"):
        scaled = np.exp(ll - m[:, None])  # [n_spec, K], largest entry 1
    with np.errstate(divide="ignore"):
        dens = np.log(c @ scaled.T) + m[None, :] - np.log(n_star)[:, None]
    own = ll[np.arange(len(si)), policy_of[si]] - m
    fragile = own < -700.0  # its own policy's term underflows the scaling
    if fragile.any():
        with np.errstate(divide="ignore"):
            lc = np.log(c)
        for t in np.flatnonzero(fragile):
            a = ll[t][None, :] + lc
            top = a.max(axis=1, keepdims=True)
            top = np.where(np.isfinite(top), top, 0.0)
            dens[:, t] = np.log(np.exp(a - top).sum(axis=1)) + top[:, 0] - np.log(n_star)
    out[:, si] = dens
    return out


@dataclass(frozen=True)
class WeightedStats:
    """Per resample b: the estimates ``values`` [B, S], their delta-method standard
    errors ``stderr`` [B, S] and the effective sample size ``ess`` [B]."""

    values: np.ndarray
    stderr: np.ndarray
    ess: np.ndarray


def weighted_estimates(
    log_target: np.ndarray, log_density: np.ndarray, counts: np.ndarray, returns: np.ndarray, normalized: bool
) -> WeightedStats:
    """Eq. 2.2 (or eq. 2.1) and its standard error on each resample.

    With wⁱ_b = A(hⁱ, π) / p̄*_b(hⁱ) and multiplicities c_bi:
      normalised   R̂_b = Σ c w R / Σ c w,  se² = Σ c w² (R − R̂_b)² / (Σ c w)²
      unnormalised R̂_b = (1/n) Σ c w R,    se² = (Σ c (wR)² / n − R̂_b²) / (n − 1)
    (the formulas of :class:`~isreplay.estimators.WeightSums`), all in log space:
    each resample's weights are scaled by its largest. A resample with no positive
    weight has ``nan`` values under eq. 2.2.
    """
    counts = np.atleast_2d(counts)
    with np.errstate(invalid="ignore"):
        lw = log_target[None, :] - log_density
    lw = np.where(counts > 0, lw, -np.inf)
    m = lw.max(axis=1)
    safe = np.where(np.isfinite(m), m, 0.0)
    e = np.exp(lw - safe[:, None])
    ce = counts * e
    s0 = ce.sum(axis=1)
    s2 = (ce * e).sum(axis=1)
    with np.errstate(invalid="ignore", divide="ignore"):
        ess = np.where(s2 > 0, s0**2 / np.where(s2 > 0, s2, 1.0), 0.0)
        if normalized:
            s1 = ce @ returns
            vals = s1 / s0[:, None]
            s2r, s2rr = (ce * e) @ returns, (ce * e) @ returns**2
            var = (s2rr - 2 * vals * s2r + vals**2 * s2[:, None]) / s0[:, None] ** 2
            se = np.sqrt(np.maximum(var, 0.0))
        else:
            n = counts.sum(axis=1)[:, None]
            scale = np.exp(safe)[:, None]
            vals = scale * (ce @ returns) / n
            sq = scale**2 * ((ce * e) @ returns**2) / n
            se = np.sqrt(np.maximum(sq - vals**2, 0.0) / np.maximum(n - 1, 1))
            vals = np.where(np.isfinite(m)[:, None], vals, 0.0)
            se = np.where(np.isfinite(m)[:, None], se, 0.0)
    return WeightedStats(vals, se, ess)


def jackknife_estimates(
    log_lik: np.ndarray, policy_of: np.ndarray, log_target: np.ndarray, returns: np.ndarray, normalized: bool,
    fixed: np.ndarray | None = None,
) -> np.ndarray:
    """``[n, S]`` leave-one-out estimates R̂₍ᵢ₎, with each one's mixture recomputed.

    Leaving out trial i of policy j lowers c_j by one, so every trial k's denominator
    becomes (Σ_l c_l A(hᵏ, πˡ) − A(hᵏ, πʲ)) / (n_spec − 1): there are only K distinct
    denominator vectors, one per policy, O(nK) in all. Then
    R̂₍ᵢ₎ = (S₁⁽ʲ⁾ − wᵢ⁽ʲ⁾Rᵢ) / (S₀⁽ʲ⁾ − wᵢ⁽ʲ⁾) (eq. 2.2) or (S₁⁽ʲ⁾ − wᵢ⁽ʲ⁾Rᵢ) / (n − 1) (eq. 2.1).
    A propensity-only trial's removal leaves the denominators as they are.
    """
    n, k = log_lik.shape
    policy_of = np.asarray(policy_of, np.int64)
    spec = policy_of >= 0
    c = np.bincount(policy_of[spec], minlength=k).astype(float)
    n_spec = int(spec.sum())
    base = resampled_log_density(log_lik, policy_of, np.ones((1, n)), fixed)[0]
    out = np.empty((n, returns.shape[1]))

    def loo(lq: np.ndarray, rows: np.ndarray) -> np.ndarray:
        lw = log_target - lq
        top = np.max(lw)
        if not np.isfinite(top):
            return np.full((len(rows), returns.shape[1]), np.nan if normalized else 0.0)
        w = np.exp(lw - top)
        s0, s1 = w.sum(), w @ returns
        wi = w[rows, None]
        if normalized:
            with np.errstate(invalid="ignore", divide="ignore"):
                return (s1[None, :] - wi * returns[rows]) / (s0 - wi)
        return np.exp(top) * (s1[None, :] - wi * returns[rows]) / (n - 1)

    if (~spec).any():
        rows = np.flatnonzero(~spec)
        out[rows] = loo(base, rows)
    if n_spec:
        si = np.flatnonzero(spec)
        ll = log_lik[si]
        m = ll.max(axis=1)
        m = np.where(np.isfinite(m), m, 0.0)
        scaled = np.exp(ll - m[:, None])
        total = scaled @ c
        for j in np.flatnonzero(c):
            lq = base.copy()
            if n_spec > 1:
                rest = np.maximum(total - scaled[:, j], 1e-300 * total)
                lq[si] = np.log(rest) + m - np.log(n_spec - 1)
            rows = si[policy_of[si] == j]
            out[rows] = loo(lq, rows)
    return out


# --------------------------------------------------------------------------- intervals
def percentile_interval(boot: np.ndarray, alpha: float) -> tuple[np.ndarray, np.ndarray]:
    """The α/2 and 1 − α/2 quantiles of the bootstrap estimates ``boot`` [B, S]
    (Efron & Tibshirani 1993, §13.3); ``nan`` resamples are left out."""
    return (np.nanquantile(boot, alpha / 2, axis=0, method="inverted_cdf"),
            np.nanquantile(boot, 1 - alpha / 2, axis=0, method="inverted_cdf"))


def studentized_interval(
    theta: np.ndarray, se: np.ndarray, boot: np.ndarray, boot_se: np.ndarray, alpha: float
) -> tuple[np.ndarray, np.ndarray]:
    """The bootstrap-t interval [θ̂ − t*₁₋α/₂ ŝe, θ̂ − t*α/₂ ŝe], t*_b = (θ*_b − θ̂) / ŝe*_b
    (Efron & Tibshirani 1993, §12.5). The t* distribution carries the skew and the
    heavy tail that the weights give the estimator: resamples that miss the few large
    weights have small ŝe* and large |t*|, widening the side the normal interval
    misses. A resample with ŝe* = 0 has t* = ±inf (or 0 when θ* = θ̂)."""
    with np.errstate(divide="ignore", invalid="ignore"):
        t = (boot - theta[None, :]) / boot_se
    t = np.where((boot_se == 0) & (boot == theta[None, :]), 0.0, t)
    t = np.where(np.isnan(boot), np.nan, t)
    lo_q = np.nanquantile(t, 1 - alpha / 2, axis=0, method="inverted_cdf")
    hi_q = np.nanquantile(t, alpha / 2, axis=0, method="inverted_cdf")
    with np.errstate(invalid="ignore"):  # ŝe = 0 with infinite t*: no interval (nan)
        return theta - lo_q * se, theta - hi_q * se


def bca_interval(theta: np.ndarray, boot: np.ndarray, jack: np.ndarray, alpha: float) -> tuple[np.ndarray, np.ndarray]:
    """The bias-corrected and accelerated interval (Efron & Tibshirani 1993, §14.3):
    z₀ = Φ⁻¹(#{θ* < θ̂}/B), â = Σ U³ / (6 (Σ U²)^{3/2}) with U = θ̄₍.₎ − θ₍ᵢ₎ from the
    jackknife ``jack`` [n, S]; the interval is the bootstrap quantiles at
    Φ(z₀ + (z₀ + z)/(1 − â(z₀ + z))) for z = z_{α/2}, z_{1−α/2}."""
    lo, hi = np.empty(len(theta)), np.empty(len(theta))
    for s in range(len(theta)):
        b = boot[:, s][~np.isnan(boot[:, s])]
        if len(b) == 0:
            lo[s] = hi[s] = np.nan
            continue
        prop = (np.sum(b < theta[s]) + 0.5 * np.sum(b == theta[s])) / len(b)
        z0 = ndtri(np.clip(prop, 1.0 / (len(b) + 1), len(b) / (len(b) + 1)))
        j = jack[:, s][np.isfinite(jack[:, s])]
        u = j.mean() - j if len(j) else np.zeros(1)
        den = 6.0 * np.sum(u**2) ** 1.5
        a = float(np.sum(u**3) / den) if den > 0 else 0.0
        qs = []
        for z in (ndtri(alpha / 2), ndtri(1 - alpha / 2)):
            qs.append(float(ndtr(z0 + (z0 + z) / (1 - a * (z0 + z)))))
        lo[s] = np.quantile(b, qs[0], method="inverted_cdf")
        hi[s] = np.quantile(b, qs[1], method="inverted_cdf")
    return lo, hi


def empirical_bernstein_lower(y: np.ndarray, b: float, delta: float) -> float:
    """A lower bound, holding with probability ≥ 1 − δ, on the mean of independent
    variables in [0, b] from their sample ``y`` (Maurer & Pontil 2009, Theorem 4;
    HCOPE's Theorem 1 with one threshold c = b):

        Ȳ − 7 b ln(2/δ) / (3(n − 1)) − √(2 ln(2/δ) s² / n),   s² the sample variance.
    """
    n = len(y)
    if n < 2:
        return -np.inf
    log_term = math.log(2.0 / delta)
    return float(np.mean(y) - 7.0 * b * log_term / (3.0 * (n - 1)) - math.sqrt(2.0 * log_term * np.var(y, ddof=1) / n))


def choose_truncation(x_pre: np.ndarray, n_post: int, delta: float) -> float:
    """HCOPE's truncation level c (Thomas et al. 2015, §4.2): the c that maximises the
    bound of :func:`empirical_bernstein_lower` on min(X, c), evaluated with the small
    split's sample ``x_pre`` but the held-out split's size ``n_post``. Candidates: the
    split's own values and a geometric grid from 10⁻³ to 10 × its largest."""
    x_pre = np.asarray(x_pre, float)
    top = float(x_pre.max()) if len(x_pre) else 1.0
    cands = np.unique(np.concatenate([x_pre[x_pre > 0], np.geomspace(1e-3, 10.0 * max(top, 1.0), 60)]))
    if len(x_pre) < 2 or n_post < 2:
        return float(max(top, 1.0))
    log_term = math.log(2.0 / delta)
    y = np.minimum(x_pre[None, :], cands[:, None])
    score = (y.mean(axis=1) - 7.0 * cands * log_term / (3.0 * (n_post - 1))
             - np.sqrt(2.0 * log_term * y.var(axis=1, ddof=1) / n_post))
    return float(cands[int(np.argmax(score))])


def hcope_lower_bound(x_pre: np.ndarray, x_post: np.ndarray, delta: float) -> tuple[float, float]:
    """``(bound, c)``: HCOPE's lower bound (Thomas, Theocharous & Ghavamzadeh, AAAI
    2015, Theorem 1), with probability ≥ 1 − δ, on the mean of the non-negative
    importance-weighted returns X (normalised to a [0, 1] return range): c chosen on
    ``x_pre`` (:func:`choose_truncation`), then the empirical-Bernstein bound on
    Y = min(X, c) over ``x_post``. Truncation only lowers X, so the bound on E[Y]
    bounds E[X]; c trades that bias against the bound's range term 7c ln(2/δ)/3(n−1)."""
    c = choose_truncation(x_pre, len(x_post), delta)
    return empirical_bernstein_lower(np.minimum(np.asarray(x_post, float), c), c, delta), c


def truncated_weight_interval(
    w: np.ndarray, returns: np.ndarray, return_range, alpha: float, n_grid: int = 40
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """``(low, high, c)`` per source: an interval for V from weights truncated at c, the
    truncated-away tail bounded through E[w] = 1.

    With unnormalised mixture weights w (eq. 2.1: E[(1/n) Σ wⁱ] = 1 when the behaviour
    policies cover the target) and returns in [a, b], R' = R − a ≥ 0:

        V − a = E[min(w, c) R'] + E[(w − c)⁺ R'],   0 ≤ E[(w − c)⁺ R'] ≤ (b − a)(1 − E[min(w, c)]).

    So V − a lies between the means of Lⁱ = min(wⁱ, c) R'ⁱ and
    Uⁱ = min(wⁱ, c) R'ⁱ + (b − a)(1 − min(wⁱ, c)). Both are bounded by c (b − a), so their
    means are close to normal even where w is heavy-tailed: the interval is
    [a + L̄ − z ŝe_L, a + Ū + z ŝe_U], z = Φ⁻¹(1 − α/2), which the tail widens only
    through the mass 1 − mean min(w, c) it cannot see. c is the one of ``n_grid``
    quantiles of w (and max w, no truncation) that gives the narrowest interval.
    """
    w = np.asarray(w, float)
    n = len(w)
    r = np.asarray(returns, float).reshape(n, -1)
    ranges = np.broadcast_to(np.asarray(return_range, float).reshape(-1, 2), (r.shape[1], 2))
    z = float(ndtri(1 - alpha / 2))
    pos = w[w > 0]
    if len(pos) == 0 or n < 2:
        return ranges[:, 0].copy(), ranges[:, 1].copy(), np.full(r.shape[1], np.nan)
    cands = np.unique(np.concatenate([np.quantile(pos, np.linspace(0.5, 1.0, n_grid)), [1.0]]))
    tw = np.minimum(w[None, :], cands[:, None])  # [C, n]
    lo, hi, cs = np.empty(r.shape[1]), np.empty(r.shape[1]), np.empty(r.shape[1])
    for s in range(r.shape[1]):
        a, b = ranges[s]
        rp = r[:, s] - a
        low_terms = tw * rp[None, :]
        up_terms = low_terms + (b - a) * (1.0 - tw)
        l = low_terms.mean(axis=1) - z * low_terms.std(axis=1, ddof=1) / math.sqrt(n)
        u = up_terms.mean(axis=1) + z * up_terms.std(axis=1, ddof=1) / math.sqrt(n)
        k = int(np.argmin(u - l))
        lo[s], hi[s], cs[s] = a + max(l[k], 0.0), a + min(u[k], b - a), cands[k]
    return lo, hi, cs


def pareto_khat(log_weights: np.ndarray) -> float:
    """The Pareto shape k̂ of the importance weights' upper tail (PSIS; Vehtari, Simpson,
    Gelman, Yao & Gabry, JMLR 2024, with the generalised Pareto fit of Zhang &
    Stephens 2009 and its weak prior). The tail is the largest M = min(n/5, 3√n)
    positive weights; k̂ > 0.7 says the weights' variance is too poorly estimated for
    a variance-based interval, or a bootstrap of them, to be trusted. ``nan`` with
    fewer than 5 tail points."""
    lw = np.asarray(log_weights, float)
    lw = lw[np.isfinite(lw)]
    n = len(lw)
    m_tail = int(math.ceil(min(0.2 * n, 3.0 * math.sqrt(n))))
    if m_tail < 5 or n <= m_tail:
        return float("nan")
    lw = np.sort(lw - lw.max())
    cutoff = lw[-m_tail - 1]
    x = np.exp(lw[-m_tail:]) - np.exp(cutoff)
    if x[-1] <= 0:
        return 0.0
    x = np.sort(x)
    n_t = len(x)
    m_est = 30 + int(math.sqrt(n_t))
    b = 1.0 - np.sqrt(m_est / (np.arange(1, m_est + 1) - 0.5))
    q = x[max(int(n_t / 4 + 0.5) - 1, 0)]
    b = b / (3.0 * q if q > 0 else 3.0 * x[-1]) + 1.0 / x[-1]
    with np.errstate(invalid="ignore", divide="ignore"):
        k = np.log1p(-b[:, None] * x[None, :]).mean(axis=1)
        ll = n_t * (np.log(-b / k) - k - 1.0)
    ok = np.isfinite(ll)
    if not ok.any():
        return float("nan")
    b, ll = b[ok], ll[ok]
    w = 1.0 / np.exp(ll[None, :] - ll[:, None]).sum(axis=1)
    w /= w.sum()
    k_post = float(np.log1p(-np.sum(b * w) * x).mean())
    return (n_t * k_post + 10 * 0.5) / (n_t + 10)


def khat_limit(n: int) -> float:
    """The k̂ above which the weights' tail is too heavy for n draws: min(1 − 1/log₁₀ n, 0.7)."""
    return min(1.0 - 1.0 / math.log10(n), KHAT_LIMIT) if n > 10 else 0.0


# --------------------------------------------------------------------------- on replay data
@dataclass(frozen=True)
class IntervalInputs:
    """What every interval needs, target by target, as arrays: ``log_lik`` [n, K] log A
    of each trial under the K distinct spec'd behaviour policies with trials,
    ``policy_of`` [n] (−1 for propensity-only trials), ``fixed`` [n] those trials'
    logged log-probabilities, ``returns`` [n, S]."""

    log_lik: np.ndarray
    policy_of: np.ndarray
    fixed: np.ndarray | None
    returns: np.ndarray

    @classmethod
    def from_data(cls, data: ReplayData) -> "IntervalInputs":
        data.check_returns()
        used = data.behaviour_indices
        prop = data.propensity_trials
        policy_of = np.full(data.n_trials, -1, np.int64)
        lookup = {int(j): t for t, j in enumerate(used)}
        spec = np.flatnonzero(~prop)
        policy_of[spec] = [lookup[int(j)] for j in data.policy_index[spec]]
        log_lik = np.full((data.n_trials, len(used)), -np.inf)
        if len(spec):
            sub = data.batch if len(spec) == data.n_trials else data.batch.subset(spec)
            log_lik[spec] = behaviour_log_likelihoods(sub, [data.policies[j] for j in used])
        if data.n_trials * len(used) > MAX_LIKELIHOOD_ELEMENTS:
            raise EstimationError(
                f"an interval recomputes the mixture over the {len(used)} distinct behaviour policies for each "
                f"resample and split: the {data.n_trials} x {len(used)} likelihood matrix is larger than the "
                f"{MAX_LIKELIHOOD_ELEMENTS:,} entries allowed; estimate without --ci")
        fixed = None if data.logged_logp is None else np.asarray(data.logged_logp, float)
        return cls(log_lik, policy_of, fixed, np.asarray(data.batch.returns, float))

    @property
    def n(self) -> int:
        return len(self.policy_of)

    def log_density(self, counts: np.ndarray) -> np.ndarray:
        return resampled_log_density(self.log_lik, self.policy_of, counts, self.fixed)


@dataclass(frozen=True)
class Interval:
    """Per source, ``low`` and ``high`` at ``level`` by ``method`` (``nan`` where the
    method gives no such side: HCOPE's upper end), and what a reader must know."""

    method: str
    level: float
    low: np.ndarray
    high: np.ndarray
    reliable: bool = True
    notes: tuple[str, ...] = ()
    return_range: np.ndarray | None = None
    truncation: np.ndarray | None = None


def reliability_notes(estimate: Estimate | None, khat: float, n: int) -> tuple[str, ...]:
    """Why an interval cannot be trusted (empty if it can): the estimate's low-ESS rules
    (weight concentration) or a Pareto k̂ above :func:`khat_limit`."""
    why = list(estimate.low_ess_rules()) if estimate is not None else []
    if np.isfinite(khat) and khat > khat_limit(n):
        why.append(f"the weights' tail is heavy (Pareto k̂ {khat:.2f} > {khat_limit(n):.2f})")
    if not why:
        return ()
    return ("the interval is unreliable: the importance weights concentrate on a few trials ("
            + "; ".join(why) + "), so the data cannot say how far the estimate may be off; "
            "gather trials nearer the target",)


def m_out_of_n(n: int) -> int:
    """The resample size of the m-out-of-n bootstrap: ⌈n^0.8⌉ (at least 2, at most n)."""
    return int(min(n, max(2, math.ceil(n**M_EXPONENT))))


def bootstrap_stats(
    inputs: IntervalInputs, log_target: np.ndarray, normalized: bool, n_resamples: int, rng: np.random.Generator,
    m: int | None = None,
) -> WeightedStats:
    """:func:`weighted_estimates` on ``n_resamples`` resamples of ``m`` trials (default:
    all n), in blocks of resamples."""
    n = inputs.n
    block = max(1, BOOTSTRAP_BLOCK_ELEMENTS // max(n * max(inputs.log_lik.shape[1], 1), 1))
    parts = []
    for start in range(0, n_resamples, block):
        counts = resample_counts(n, min(block, n_resamples - start), rng, m)
        parts.append(weighted_estimates(log_target, inputs.log_density(counts), counts, inputs.returns, normalized))
    return WeightedStats(*(np.concatenate([getattr(p, f) for p in parts]) for f in ("values", "stderr", "ess")))


def split_trials(n: int, pre_fraction: float, rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
    """A random split of n trials into a small ``pre`` part (at least
    :data:`HCOPE_MIN_PRE` trials, at most half) and the held-out rest."""
    n_pre = min(max(int(math.ceil(pre_fraction * n)), HCOPE_MIN_PRE), n // 2)
    perm = rng.permutation(n)
    return np.sort(perm[:n_pre]), np.sort(perm[n_pre:])


def weighted_returns(inputs: IntervalInputs, log_target: np.ndarray, part: np.ndarray) -> np.ndarray:
    """``[|part|]`` the unnormalised weights wⁱ = A(hⁱ, π)/p̄_part(hⁱ) of a subset of
    the trials, its mixture taken over the subset's own multiplicities (eq. 2.1 on
    that subset is (1/|part|) Σ wⁱ Rⁱ, unbiased)."""
    mask = np.zeros((1, inputs.n))
    mask[0, part] = 1.0
    lq = inputs.log_density(mask)[0, part]
    with np.errstate(invalid="ignore"):
        return np.exp(log_target[part] - lq)


def hcope_bounds(
    inputs: IntervalInputs, log_target: np.ndarray, return_range, delta: float,
    rng: np.random.Generator, upper: bool = False, pre_fraction: float = HCOPE_PRE_FRACTION,
) -> tuple[np.ndarray, np.ndarray]:
    """``(bounds, c)`` per source: HCOPE's lower bound on V with probability ≥ 1 − δ, on
    X = w (R − a)/(b − a) ≥ 0 (mean (V − a)/(b − a)); with ``upper``, the upper bound
    V ≤ b − (b − a)·LB[w (b − R)/(b − a)], since the mean weight is 1. Assumes every
    return is in [a, b] = ``return_range`` (one pair, or one per source) and that the
    target's support is covered."""
    ranges = np.broadcast_to(np.asarray(return_range, float).reshape(-1, 2), (inputs.returns.shape[1], 2))
    pre, post = split_trials(inputs.n, pre_fraction, rng)
    w_pre, w_post = weighted_returns(inputs, log_target, pre), weighted_returns(inputs, log_target, post)
    r = inputs.returns
    out, cs = np.empty(r.shape[1]), np.empty(r.shape[1])
    for s in range(r.shape[1]):
        a, b = ranges[s]
        z = (b - r[:, s]) / (b - a) if upper else (r[:, s] - a) / (b - a)
        lb, cs[s] = hcope_lower_bound(w_pre * z[pre], w_post * z[post], delta)
        lb = max(lb, 0.0)
        out[s] = b - (b - a) * lb if upper else a + (b - a) * lb
    return out, cs


def check_level(level: float) -> float:
    if not (isinstance(level, (int, float)) and not isinstance(level, bool) and 0.0 < float(level) < 1.0):
        raise EstimationError(f"Expect the confidence level to be in (0, 1), e.g. 0.95, actually: {level!r}")
    return float(level)


def check_return_range(return_range, n_sources: int) -> np.ndarray | None:
    """``[S, 2]`` the return range of every source, from one (LOW, HIGH) pair or one per
    source; :class:`EstimationError` unless each is finite with LOW < HIGH."""
    if return_range is None:
        return None
    try:
        r = np.broadcast_to(np.asarray(return_range, float).reshape(-1, 2), (n_sources, 2)).copy()
    except ValueError:
        raise EstimationError(f"Expect a return range LOW:HIGH (or one per source), actually: {return_range!r}") from None
    for a, b in r:
        if not (np.isfinite(a) and np.isfinite(b) and a < b):
            raise EstimationError(f"Expect a return range LOW:HIGH with finite LOW < HIGH, actually: {a:g}:{b:g}")
    return r


def confidence_intervals(
    target, data: ReplayData, *, level: float = 0.95, method: str = "bootstrap", normalized: bool = True,
    return_range: Sequence[float] | None = None, estimate: Estimate | None = None,
    n_resamples: int = DEFAULT_RESAMPLES, seed: int | None = 0, inputs: IntervalInputs | None = None,
) -> Interval:
    """The ``level`` interval of every source's return under ``target`` from ``data``.

    ``method``: ``bootstrap`` (= :data:`DEFAULT_BOOTSTRAP`), ``m-out-of-n`` (studentized,
    resamples of :func:`m_out_of_n` trials), ``percentile``, ``studentized``, ``bca``
    (trial bootstraps with recomputed mixture denominators),
    ``bernstein`` (two-sided, truncated weights, needs ``return_range``), ``hcope``
    (lower bound only, needs ``return_range``), ``normal`` (estimate ± z·stderr).
    ``estimate`` (the point estimate) supplies the centre and the low-ESS rules.
    """
    level = check_level(level)
    if method not in CI_METHODS:
        raise EstimationError(f"unknown interval method {method!r} (choose from {', '.join(CI_METHODS)})")
    if method == "bootstrap":
        method = DEFAULT_BOOTSTRAP
    return_range = check_return_range(return_range, len(data.batch.sources))
    if method in ("hcope", "bernstein") and return_range is None:
        raise EstimationError(f"--ci-method {method} needs a return range (--return-range LOW:HIGH)")
    inputs = IntervalInputs.from_data(data) if inputs is None else inputs
    lt = np.asarray(target.log_likelihood(data.batch), float)
    return interval_from_arrays(inputs, lt, level=level, method=method, normalized=normalized,
                                return_range=return_range, estimate=estimate, n_resamples=n_resamples,
                                rng=np.random.default_rng(seed))


def interval_from_arrays(
    inputs: IntervalInputs, log_target: np.ndarray, *, level: float, method: str, normalized: bool,
    return_range: np.ndarray | None, estimate: Estimate | None, n_resamples: int, rng: np.random.Generator,
) -> Interval:
    """:func:`confidence_intervals` on precomputed arrays (the coverage study calls it directly)."""
    alpha = 1.0 - level
    full = weighted_estimates(log_target, inputs.log_density(np.ones((1, inputs.n))), np.ones((1, inputs.n)),
                              inputs.returns, normalized)
    theta, se = full.values[0], full.stderr[0]
    lw = log_target - inputs.log_density(np.ones((1, inputs.n)))[0]
    # the bounds hold whatever the weights' tail (they are only wider); the others may not
    notes = [] if method in ("hcope", "bernstein") else list(reliability_notes(estimate, pareto_khat(lw), inputs.n))
    if not np.isfinite(theta).all() and method not in ("hcope", "bernstein"):
        nan = np.full(len(theta), np.nan)
        return Interval(method, level, nan, nan.copy(), False, tuple(notes) + (
            "no interval: every importance weight is zero",), return_range)
    trunc = None
    if method == "normal":
        z = ndtri(1 - alpha / 2)
        lo, hi = theta - z * se, theta + z * se
    elif method in ("percentile", "studentized", "bca", "m-out-of-n"):
        m = m_out_of_n(inputs.n) if method == "m-out-of-n" else None
        boot = bootstrap_stats(inputs, log_target, normalized, n_resamples, rng, m)
        dropped = int(np.isnan(boot.values[:, 0]).sum())
        if dropped:
            notes.append(f"{dropped} of {n_resamples} resamples held no trial the target could produce and were left out")
        if method == "percentile":
            lo, hi = percentile_interval(boot.values, alpha)
        elif method in ("studentized", "m-out-of-n"):
            lo, hi = studentized_interval(theta, se, boot.values, boot.stderr, alpha)
        else:
            jack = jackknife_estimates(inputs.log_lik, inputs.policy_of, log_target, inputs.returns, normalized,
                                       inputs.fixed)
            lo, hi = bca_interval(theta, boot.values, jack, alpha)
    elif method == "hcope":
        lo, trunc = hcope_bounds(inputs, log_target, return_range, alpha, rng)
        hi = np.full(len(theta), np.nan)
        notes.append(f"HCOPE lower bound at confidence {level:g}: truncation level chosen on a {HCOPE_PRE_FRACTION:.0%} "
                     f"split, bound from the rest; assumes every return lies in {_ranges_text(return_range)}")
    else:  # bernstein: one HCOPE bound per side at δ/2
        lo, c_lo = hcope_bounds(inputs, log_target, return_range, alpha / 2, rng)
        hi, _ = hcope_bounds(inputs, log_target, return_range, alpha / 2, rng, upper=True)
        trunc = c_lo
        notes.append(f"empirical-Bernstein interval on truncated weights; assumes every return lies in "
                     f"{_ranges_text(return_range)}")
    if return_range is not None:
        lo = np.maximum(lo, return_range[:, 0])
        hi = np.where(np.isnan(hi), hi, np.minimum(hi, return_range[:, 1]))
    return Interval(method, level, np.asarray(lo, float), np.asarray(hi, float),
                    reliable=not any(n.startswith("the interval is unreliable") for n in notes),
                    notes=tuple(notes), return_range=return_range, truncation=trunc)


# --------------------------------------------------------------------------- results
@dataclass(frozen=True)
class IntervalEstimate(Estimate):
    """An :class:`Estimate` with an :class:`Interval` per source: ``to_dict`` adds
    ``ci_low``, ``ci_high`` and ``ci_method`` to each source (``null`` where undefined),
    a ``ci`` summary (level, method, return range, reliable) and the interval's notes."""

    interval: Interval | None = None
    range_note: str | None = None

    def notes(self) -> list[str]:
        out = super().notes()
        if self.interval is not None:
            out.extend(self.interval.notes)
        if self.range_note:
            out.append(self.range_note)
        return out

    def to_dict(self) -> dict:
        d = super().to_dict()
        iv = self.interval
        if iv is None:
            return d
        for k, name in enumerate(d["sources"]):
            src = d["sources"][name]
            src["ci_low"] = _finite_or_none(iv.low[k])
            src["ci_high"] = _finite_or_none(iv.high[k])
            src["ci_method"] = iv.method
        d["ci"] = {
            "level": iv.level,
            "method": iv.method,
            "reliable": iv.reliable,
            "return_range": None if iv.return_range is None else (
                [float(v) for v in iv.return_range[0]] if (iv.return_range == iv.return_range[0]).all()
                else {name: [float(v) for v in iv.return_range[k]] for k, name in enumerate(d["sources"])}),
        }
        return d


def _ranges_text(r: np.ndarray) -> str:
    if (r == r[0]).all():
        return f"[{r[0, 0]:g}, {r[0, 1]:g}]"
    return ", ".join(f"[{a:g}, {b:g}]" for a, b in r) + " (one per source)"


def _finite_or_none(v: float) -> float | None:
    v = float(v)
    return v if np.isfinite(v) else None



# --------------------------------------------------------------------------- the safety test
#: the share of trials held out for the safety test (the rest choose the candidate)
SAFETY_FRACTION = 0.6


def subset_data(data: ReplayData, index: np.ndarray) -> ReplayData:
    """The trials ``index`` of ``data`` as their own :class:`ReplayData`: their mixture
    denominators come from their own behaviour policies' multiplicities."""
    index = np.asarray(index, np.int64)
    return ReplayData(
        data.batch.subset(index), data.policies, data.policy_index[index],
        None if data.logged_logp is None else np.asarray(data.logged_logp)[index],
        data.policy_ids, None if data.trial_ids is None else [data.trial_ids[i] for i in index],
    )


def split_for_safety(n: int, rng: np.random.Generator, held_out: float = SAFETY_FRACTION) -> tuple[np.ndarray, np.ndarray]:
    """``(candidate, safety)``: a random split of n trials, ``held_out`` of them for the
    safety test (Thomas et al., Science 2019: candidate selection on one part, the
    high-confidence test on the other, which the choice never saw)."""
    if n < 4:
        raise EstimationError(f"the safety test needs at least 4 trials to split, the store holds {n}")
    perm = rng.permutation(n)
    n_safe = min(max(int(round(held_out * n)), 2), n - 2)
    return np.sort(perm[n_safe:]), np.sort(perm[:n_safe])


def one_sided_bound(
    target, data: ReplayData, source: int, side: str, level: float, *, method: str = "hcope",
    return_range=None, normalized: bool = True, estimate: Estimate | None = None, seed: int | None = 0,
) -> tuple[float, Interval]:
    """A bound on one source's return holding with probability ≥ ``level``: the lower
    bound (``side='lower'``) or the upper bound (``'upper'``). HCOPE gives each side
    directly (:func:`hcope_bounds`); a two-sided method gives the matching end of its
    interval at level 2·level − 1."""
    if side not in ("lower", "upper"):
        raise EstimationError(f"side must be 'lower' or 'upper', got {side!r}")
    level = check_level(level)
    if method == "hcope":
        rr = check_return_range(return_range, len(data.batch.sources))
        if rr is None:
            raise EstimationError("the HCOPE bound needs a return range (--return-range LOW:HIGH)")
        inputs = IntervalInputs.from_data(data)
        lt = np.asarray(target.log_likelihood(data.batch), float)
        b, c = hcope_bounds(inputs, lt, rr, 1.0 - level, np.random.default_rng(seed), upper=side == "upper")
        b = np.maximum(b, rr[:, 0]) if side == "lower" else np.minimum(b, rr[:, 1])
        iv = Interval("hcope", level, b if side == "lower" else np.full(len(b), np.nan),
                      b if side == "upper" else np.full(len(b), np.nan), True, (), rr, c)
        return float(b[source]), iv
    iv = confidence_intervals(target, data, level=2 * level - 1, method=method, normalized=normalized,
                              return_range=return_range, estimate=estimate, seed=seed)
    return float((iv.low if side == "lower" else iv.high)[source]), iv


@dataclass(frozen=True)
class SafetyResult:
    """A constrained optimum put to the safety test: the ``candidate`` (a search result,
    chosen on ``n_candidate`` trials) and, per constraint, its bound on the
    ``n_safety`` held-out trials. ``passed`` when every bound meets its constraint;
    only then is there a ``solution`` (the candidate's policy)."""

    candidate: object
    tests: tuple[dict, ...]
    confidence: float
    method: str
    n_candidate: int
    n_safety: int
    notes: tuple[str, ...] = ()

    @property
    def passed(self) -> bool:
        return bool(self.tests) and all(t["met"] for t in self.tests)

    @property
    def policy(self):
        return self.candidate.policy if self.passed else None

    def to_dict(self) -> dict:
        d = self.candidate.to_dict()
        d["solution"] = self.candidate.policy.to_spec() if self.passed else None
        d["safety_test"] = {
            "passed": self.passed,
            "confidence": self.confidence,
            "method": self.method,
            "n_candidate_trials": self.n_candidate,
            "n_safety_trials": self.n_safety,
            "bounds": list(self.tests),
        }
        if not self.passed:
            d.pop("policy", None)
        d["notes"] = list(d.get("notes", [])) + list(self.notes)
        return d


def safety_test(
    policy, data: ReplayData, bounds, sources: Sequence[str], confidence: float, *, method: str = "hcope",
    return_range=None, normalized: bool = True, seed: int | None = 0,
) -> tuple[tuple[dict, ...], tuple[str, ...]]:
    """``(tests, notes)``: for each constraint (:class:`~isreplay.multi.Bound`), the
    bound on the held-out ``data`` that must meet it: the lower bound of a ``>=``
    constraint, the upper bound of a ``<=`` one, each at ``confidence`` (Thomas et al.,
    Science 2019, the Seldonian safety test, here on mixture importance sampling). A
    bound from an approximate method (not HCOPE) that is flagged unreliable
    (:func:`reliability_notes`) never meets its constraint."""
    from isreplay.estimators import MixtureEstimator

    est = MixtureEstimator(normalized=normalized).estimate(policy, data)
    tests, notes = [], []
    for b in bounds:
        k = list(sources).index(b.source)
        side = "lower" if b.op == ">=" else "upper"
        value, iv = one_sided_bound(policy, data, k, side, confidence, method=method, return_range=return_range,
                                    normalized=normalized, estimate=est, seed=seed)
        # HCOPE holds whatever the weights' tail; an approximate interval flagged unreliable proves nothing
        trusted = method == "hcope" or iv.reliable
        met = bool(np.isfinite(value) and b.margin(value) >= 0 and trusted)
        tests.append({"constraint": str(b), "side": side, "bound": value, "estimate": est.sources[b.source].value,
                      "met": met, "reliable": bool(iv.reliable)})
        notes.extend(n for n in iv.notes if n not in notes)
    return tuple(tests), tuple(notes)
