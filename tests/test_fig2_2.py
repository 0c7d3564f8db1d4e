"""The exact side of benchmarks/fig2_2.py (thesis §2.5, fig 2.2), by enumeration.

In the left-right world cut to a few steps every action sequence can be listed (moves
are deterministic), so the moments E_b[W Rᵏ] of :func:`exact_moments`, the
second-order coefficients of :func:`second_order` and the expectation of the thesis's
statistic D (:func:`thesis_difference`, E[D] = (n − 1)/n · Δ with one behaviour policy)
are checked against plain sums over histories, with no Monte Carlo.
"""

from __future__ import annotations

import importlib
import itertools
import sys
from pathlib import Path

import numpy as np
import pytest

from isreplay.worlds import finite_model, make_env


def _bench(name):
    bench = str(Path(__file__).resolve().parents[1] / "benchmarks")
    if bench not in sys.path:
        sys.path.insert(0, bench)
    return importlib.import_module(name)


fig = _bench("fig2_2")


def histories(model):
    """Every history of a reactive table in a deterministic world: ``(counts [H, X·A],
    returns [H], actions [H, T], observations [H, T])``."""
    nxt = model.transitions.argmax(axis=2)
    obs_of = model.observations.argmax(axis=1)
    rew = np.take_along_axis(model.rewards[..., 0], nxt[:, :, None], axis=2)[..., 0]
    rows = []
    for acts in itertools.product(range(2), repeat=model.horizon):
        s, c, r, xs = int(model.initial.argmax()), np.zeros(4), 0.0, []
        for a in acts:
            x = obs_of[s]
            xs.append(x)
            c[2 * x + a] += 1
            r += rew[s, a]
            s = nxt[s, a]
        rows.append((c, r, acts, xs))
    return (np.array([r[0] for r in rows]), np.array([r[1] for r in rows]), np.array([r[2] for r in rows]),
            np.array([r[3] for r in rows]))


def prob(policy, counts):
    return np.exp(counts @ np.log(policy.probs.ravel()))


@pytest.fixture(scope="module")
def short_world():
    model = finite_model(make_env(fig.ENV, {"horizon": 7}))
    return model, histories(model)


def test_exact_moments_equal_sums_over_every_history(short_world):
    model, (counts, ret, _, _) = short_world
    b, ta, tb = (fig.table(*p) for p in (fig.BEHAVIOUR, fig.TARGET_A, fig.TARGET_B))
    pb = prob(b, counts)
    assert pb.sum() == pytest.approx(1.0, rel=1e-12)
    for g in (np.ones((2, 2)), (ta.probs / b.probs) ** 2, ta.probs * tb.probs / b.probs**2):
        w = np.exp(counts @ np.log(g.ravel()))
        want = [np.sum(pb * w * ret**k) for k in range(3)]
        np.testing.assert_allclose(fig.exact_moments(model, b, g), want, rtol=1e-12)


def test_second_order_coefficients_equal_their_definitions(short_world):
    """n·bias(D_N) → −(E_b[w_A²(R − R_A)] − E_b[w_B²(R − R_B)]) and n·var(D_N) →
    E_b[(w_A(R − R_A) − w_B(R − R_B))²], the delta method's terms, summed over histories."""
    model, (counts, ret, _, _) = short_world
    b, ta, tb = (fig.table(*p) for p in (fig.BEHAVIOUR, fig.TARGET_A, fig.TARGET_B))
    pb = prob(b, counts)
    wa, wb = prob(ta, counts) / pb, prob(tb, counts) / pb
    ra, rb = np.sum(pb * wa * ret), np.sum(pb * wb * ret)
    so = fig.second_order(model)
    assert so["R_A"] == pytest.approx(ra, rel=1e-12) and so["E_wA"] == pytest.approx(1.0, rel=1e-12)
    assert so["bias_coef"] == pytest.approx(-np.sum(pb * (wa**2 * (ret - ra) - wb**2 * (ret - rb))), rel=1e-10)
    assert so["var_coef"] == pytest.approx(np.sum(pb * (wa * (ret - ra) - wb * (ret - rb)) ** 2), rel=1e-10)
    assert so["E_wA2"] == pytest.approx(np.sum(pb * wa**2), rel=1e-12)


@pytest.mark.parametrize("n", [2, 3])
def test_thesis_statistic_has_bias_minus_delta_over_n_exactly_and_d_n_does_not(n):
    """E[D] over every n-tuple of histories is (n − 1)/n · (R_A − R_B) (thesis §2.5 with one
    behaviour policy); the difference of normalised estimates D_N, which has D's sign,
    has another expectation (its bias is not −Δ/n)."""
    model = finite_model(make_env(fig.ENV, {"horizon": 5}))
    counts, ret, _, _ = histories(model)
    b, ta, tb = (fig.table(*p) for p in (fig.BEHAVIOUR, fig.TARGET_A, fig.TARGET_B))
    pb = prob(b, counts)
    delta = np.sum(prob(ta, counts) * ret) - np.sum(prob(tb, counts) * ret)
    tuples = np.array(list(itertools.product(range(len(ret)), repeat=n)))  # [H^n, n]
    p_tuple = pb[tuples].prod(axis=1)
    flat = tuples.ravel()
    d = fig.thesis_difference(counts[flat], ret[flat], len(tuples), n)
    dn, _, _ = fig.difference_estimates(counts[flat], ret[flat], len(tuples), n)
    assert p_tuple.sum() == pytest.approx(1.0, rel=1e-12)
    assert np.sum(p_tuple * d) == pytest.approx((n - 1) / n * delta, rel=1e-10)
    wbar = {k: (prob(t, counts) / pb)[tuples].mean(axis=1) for k, t in (("A", ta), ("B", tb))}
    np.testing.assert_allclose(d, wbar["A"] * wbar["B"] * dn, rtol=1e-9, atol=1e-12)  # D = w̄_A w̄_B D_N: same sign
    assert abs(np.sum(p_tuple * dn) - (n - 1) / n * delta) > 1e-3 * abs(delta)


def test_power_fit_and_constancy_test_recover_an_exact_one_over_n_law():
    n = np.array([5.0, 10, 20, 50, 100])
    se = 0.01 * np.ones(5)
    fit = fig.fit_power(n, -30.0 / n, se)
    assert fit["p"] == pytest.approx(-1.0, abs=1e-6) and fit["c"] == pytest.approx(-30.0, rel=1e-6)
    assert fit["p_ci95"][0] < -1.0 < fit["p_ci95"][1]
    assert fig.constancy(n, -30.0 / n, se)["chi2"] == pytest.approx(0.0, abs=1e-9)
    bent = fig.constancy(n, -30.0 / n**0.6, se)
    assert bent["p_value"] < 1e-10 and fig.fit_power(n, -30.0 / n**0.6, se)["p"] == pytest.approx(-0.6, abs=1e-6)
