"""Greedy search on the estimate (thesis §2.6) and controlled search (§3.3)."""

from __future__ import annotations

import numpy as np
import pytest

from isreplay.data import TrialBatch
from isreplay.estimators import MixtureEstimator, ReplayData
from isreplay.policies import TabularPolicy
from isreplay.policies.base import Constraints
from isreplay.search import conjugate_gradient_ascent, optimize_policy
from isreplay.simulate import run_trials
from isreplay.worlds import make_env


@pytest.fixture(scope="module")
def lr_data():
    env = make_env("isreplay/LeftRight-v0")
    rng = np.random.default_rng(0)
    pols = [TabularPolicy(rng.dirichlet([1, 1], size=2)) for _ in range(8)]
    trials, idx = [], []
    for j, p in enumerate(pols):
        ts = run_trials(env, p, 3, seed=10 * j)
        trials += ts
        idx += [j] * 3
    return ReplayData(TrialBatch.from_trials(trials, 2, 2), pols, np.array(idx))


def _grid_max(data, n=61):
    est = MixtureEstimator()
    best, arg = -np.inf, None
    for a in np.linspace(0.001, 0.999, n):
        for c in np.linspace(0.001, 0.999, n):
            v = est.estimate(TabularPolicy([[a, 1 - a], [c, 1 - c]]), data).value()
            if v > best:
                best, arg = v, (a, c)
    return best, arg


def test_search_finds_the_maximum_of_the_estimate(lr_data):
    res = optimize_policy(lr_data, TabularPolicy.uniform(2, 2))
    best, _ = _grid_max(lr_data)
    assert res.converged
    assert res.objective >= best - 1e-3  # at least as good as a fine grid
    assert res.policy.constraints().contains(res.policy.params)
    assert res.estimate.value() == pytest.approx(res.objective, rel=1e-9)
    assert res.start.startswith("sampled policy")


def test_a_tighter_search_tolerance_climbs_at_least_as_far(lr_data):
    """``ftol`` is where the climb stops: a loose one stops after the first step, well
    below the default's optimum (measured 69.57 against 70.92), a tight one goes on at
    least as far as the default."""
    default = optimize_policy(lr_data, TabularPolicy.uniform(2, 2))
    tight = optimize_policy(lr_data, TabularPolicy.uniform(2, 2), ftol=1e-12)
    loose = optimize_policy(lr_data, TabularPolicy.uniform(2, 2), ftol=0.5)
    assert tight.objective >= default.objective - 1e-12
    assert loose.objective < default.objective - 0.5
    assert loose.n_iterations <= default.n_iterations <= tight.n_iterations


def test_controlled_search_stays_inside_the_variance_bound(lr_data):
    free = optimize_policy(lr_data, TabularPolicy.uniform(2, 2))
    theta = 0.3
    res = optimize_policy(lr_data, TabularPolicy.uniform(2, 2), theta_max=theta)
    assert res.estimate.sources["reward"].sum_sq_weights <= theta + 1e-9
    assert res.objective <= free.objective + 1e-9
    # a bound nothing meets: the best sampled policy is reused
    res = optimize_policy(lr_data, TabularPolicy.uniform(2, 2), theta_max=1e-6)
    assert res.reused_sampled_policy and any(np.array_equal(res.policy.params, p.params) for p in lr_data.policies)


def test_active_set_ascent_on_a_concave_quadratic_with_a_floor():
    """max -|p - q|² over floored simplices, with q outside the feasible set: the answer
    is the Euclidean projection of q, reached along the boundary."""
    c = Constraints.simplex(2, 3, floor=0.05)
    q = np.array([0.9, 0.3, -0.2, 0.1, 0.1, 0.8])

    def fun(x, need_grad):
        return -float(np.sum((x - q) ** 2)), -2 * (x - q)

    res = conjugate_gradient_ascent(fun, np.full(6, 1 / 3), c)
    assert res.converged
    np.testing.assert_allclose(res.theta, c.project(q), atol=1e-4)


def test_box_constraints():
    c = Constraints.box(np.array([-2.0, -2.0]), np.array([2.0, 2.0]))

    def fun(x, need_grad):
        return -float((x[0] - 3) ** 2 + (x[1] + 0.5) ** 2), np.array([-2 * (x[0] - 3), -2 * (x[1] + 0.5)])

    res = conjugate_gradient_ascent(fun, np.zeros(2), c)
    np.testing.assert_allclose(res.theta, [2.0, -0.5], atol=1e-5)
