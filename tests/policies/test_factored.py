"""Factored tables (external memory, thesis §3.1.4): π(x, a) = Π_f π_f(x, a_f)."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from isreplay.exact import exact_returns
from isreplay.policies import FactoredPolicy, FSCPolicy, TabularPolicy, load_policy
from isreplay.worlds import finite_model, make_env

from ._helpers import random_batch, soften

DATA = Path(__file__).resolve().parents[2] / "data"


def test_joint_table_is_the_product_in_mixed_radix_order():
    """Joint action a = (a_0 · n_1 + a_1) · n_2 + a_2: the wrapper's ``a * K + w``."""
    rng = np.random.default_rng(0)
    p = FactoredPolicy.random(3, (2, 3, 2), rng)
    t0, t1, t2 = p.tables
    for x in range(3):
        for a0 in range(2):
            for a1 in range(3):
                for a2 in range(2):
                    code = (a0 * 3 + a1) * 2 + a2
                    assert p.joint[x, code] == pytest.approx(t0[x, a0] * t1[x, a1] * t2[x, a2], abs=1e-15)
    assert p.joint.sum(axis=1) == pytest.approx(np.ones(3), abs=1e-12)


def test_likelihood_equals_the_joint_table_policy():
    """log A(h, π) of the factored policy = that of the tabular policy of its joint table,
    including histories that a zero entry makes impossible (-inf)."""
    rng = np.random.default_rng(1)
    p = FactoredPolicy([[[1.0, 0.0], [0.3, 0.7]], [[0.5, 0.5], [0.9, 0.1]]])
    batch = random_batch(rng, 2, 4, n_trials=30, max_len=6)
    expected = TabularPolicy(p.joint).log_likelihood(batch)
    np.testing.assert_allclose(p.log_likelihood(batch), expected, atol=1e-12)
    assert np.isneginf(expected).any() and np.isfinite(expected).any()
    many = FactoredPolicy.log_likelihood_many([p, soften(p)], batch)
    np.testing.assert_allclose(many[:, 0], expected, atol=1e-12)
    np.testing.assert_allclose(many[:, 1], TabularPolicy(soften(p).joint).log_likelihood(batch), atol=1e-12)


def test_factored_has_the_parameters_of_a_controller_with_the_same_memory():
    """External memory with a factored table and internal memory (§3.1.2) share the
    factoring π_a(x, m, a) π_m(x, m, m'): 20 free parameters each for load-unload with
    one memory bit (the controller also learns its initial memory)."""
    fac = FactoredPolicy.uniform(5 * 2, (2, 2))
    fsc = FSCPolicy.uniform(5, 2, 2)
    free = lambda p: sum(e - s - 1 for s, e in p.constraints().blocks)  # noqa: E731
    assert free(fac) == 20
    assert free(fsc) == 20 + 1


def test_optimal_external_memory_policy_is_worth_13_deliveries():
    """The reference policy (memory = "loaded": set at the left end, cleared at the
    right end; move towards the other end) on the wrapped load-unload world."""
    env = make_env("isreplay/LoadUnload-v0", None, external_memory=2)
    policy = load_policy(DATA / "policies" / "loadunload-optimal-external2.json")
    assert isinstance(policy, FactoredPolicy) and policy.sizes == (2, 2)
    assert exact_returns(finite_model(env), policy)[0] == pytest.approx(13.0, abs=1e-9)
