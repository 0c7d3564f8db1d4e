"""Gradients of the estimators with respect to the target's parameters (thesis §2.6)."""

from __future__ import annotations

import numpy as np
import pytest

from isreplay.data import TrialBatch
from isreplay.estimators import MixtureEstimator, ReplayData, estimate_value_and_grad
from isreplay.policies import TabularPolicy

from helpers import random_trials


def _data(seed=0):
    rng = np.random.default_rng(seed)
    trials = random_trials(rng, 40, n_obs=3, n_act=2, k=2, t_max=15)
    batch = TrialBatch.from_trials(trials, 2, 3, ("a", "b"))
    pols = [TabularPolicy(rng.dirichlet([2, 2], size=3)) for _ in range(4)]
    return ReplayData(batch, pols, rng.integers(0, 4, 40)), rng


@pytest.mark.parametrize("normalized", [True, False])
def test_estimate_gradient_equals_finite_differences(normalized):
    data, rng = _data()
    target = TabularPolicy(rng.dirichlet([2, 2], size=3))
    theta = target.params
    vg = estimate_value_and_grad(target, data, normalized, chunk_trials=7)
    est = MixtureEstimator(normalized)
    e = est.estimate(target, data)
    np.testing.assert_allclose(vg.values, [e.sources["a"].value, e.sources["b"].value], rtol=1e-12)
    assert vg.sum_sq == pytest.approx(e.sources["a"].sum_sq_weights if normalized else vg.sum_sq, rel=1e-12)
    h = 1e-6
    for i in range(len(theta)):
        # the table parameters are free coordinates here (gradient w.r.t. each entry)
        up, dn = theta.copy(), theta.copy()
        up[i] += h
        dn[i] -= h
        fu = estimate_value_and_grad(_free(target, up), data, normalized)
        fd = estimate_value_and_grad(_free(target, dn), data, normalized)
        np.testing.assert_allclose(vg.grads[:, i], (fu.values - fd.values) / (2 * h), rtol=1e-5, atol=1e-7)
        assert vg.sum_sq_grad[i] == pytest.approx((fu.sum_sq - fd.sum_sq) / (2 * h), rel=1e-5, abs=1e-8)


class _Unnormalised(TabularPolicy):
    """A table whose rows need not sum to one (to differentiate entry by entry)."""

    def __init__(self, probs):
        self._probs = np.asarray(probs, dtype=float)
        with np.errstate(divide="ignore"):
            self._log_probs = np.log(self._probs)


def _free(template, theta):
    return _Unnormalised(theta.reshape(template.probs.shape))
