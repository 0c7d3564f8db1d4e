"""One conformance suite over every policy class (the policy contract of isreplay.policies.base).

Each check holds for any policy: the agent factor A(h, π) of thesis §2.4.1 (§3.1.2 for
controllers, §3.2.1 for Boltzmann, §4.2.1 for mixtures) is a normalised distribution
over action sequences, its gradient matches finite differences, acting samples from it,
and specs and parameter vectors round-trip.
"""

from __future__ import annotations

import json

import numpy as np
import pytest
from scipy import stats

from isreplay.errors import PolicyError
from isreplay.policies import POLICY_CLASSES, policy_from_spec

from ._helpers import (
    CASES,
    all_action_sequences,
    fixed_batch,
    make_case,
    probe_observations,
    random_batch,
    spaces,
    tangent_direction,
)

per_case = pytest.mark.parametrize("case", sorted(CASES))


def _batch(policy, seed=1, **kw):
    x, a = spaces(policy)
    return random_batch(np.random.default_rng(seed), x, a, **kw)


def _two_step_batch(policy):
    """Every 2-step action sequence after the probe observations x_0, x_1."""
    x, a = spaces(policy)
    x0, x1 = probe_observations(x)
    seqs = all_action_sequences(a, 2)
    obs = [[x0, x1]] * len(seqs) if x is not None else [np.stack([x0, x1])] * len(seqs)
    return fixed_batch(obs, seqs, x, a), seqs, (x0, x1)


def test_all_classes_covered():
    """Every registered policy class has a case in this suite."""
    covered = {type(make_case(c)).kind for c in CASES}
    assert covered == set(POLICY_CLASSES)


@per_case
def test_probabilities_normalised(case):
    """Σ over action sequences of A(h, π) = 1 for fixed observations (thesis §2.4.1; memory
    and the mixture component are marginalised, §3.1.2, §4.2.1)."""
    policy = make_case(case)
    batch, _, _ = _two_step_batch(policy)
    assert np.exp(policy.log_likelihood(batch)).sum() == pytest.approx(1.0, abs=1e-12)
    if spaces(policy)[0] is not None:
        c = policy.controller()
        np.testing.assert_allclose(c.action_probs.sum(axis=-1), 1.0, atol=1e-12)
        np.testing.assert_allclose(c.memory_probs.sum(axis=-1), 1.0, atol=1e-12)
        assert c.initial_memory.sum() == pytest.approx(1.0, abs=1e-12)


@per_case
def test_gradient_matches_finite_differences(case):
    """∂ log A / ∂θ (thesis §3.1.3, §3.2.1, chain rule for §4.2.1) against central differences
    along random directions that keep every simplex block on its simplex."""
    policy = make_case(case)
    batch = _batch(policy)
    loglik, grad = policy.log_likelihood_grad(batch)
    assert grad.shape == (batch.n_trials, policy.n_params)
    np.testing.assert_allclose(loglik, policy.log_likelihood(batch), rtol=1e-12, atol=1e-12)
    rng = np.random.default_rng(2)
    eps = 1e-5
    for _ in range(3):
        v = tangent_direction(policy.constraints(), rng)
        up = policy.with_params(policy.params + eps * v).log_likelihood(batch)
        down = policy.with_params(policy.params - eps * v).log_likelihood(batch)
        fd = (up - down) / (2 * eps)
        an = grad @ v
        assert np.max(np.abs(fd - an)) <= 1e-6 * max(np.max(np.abs(an)), 1e-3)


@per_case
def test_acting_matches_probabilities(case):
    """initial_state + act sample two-step action sequences with probability A(h, π)
    (chi-square test, fixed seed): memory is carried, the mixture component kept."""
    policy = make_case(case)
    batch, seqs, (x0, x1) = _two_step_batch(policy)
    expected = np.exp(policy.log_likelihood(batch))
    rng = np.random.default_rng(3)
    n = 3000
    index = {s: i for i, s in enumerate(seqs)}
    counts = np.zeros(len(seqs))
    for _ in range(n):
        s = policy.initial_state(rng)
        a0, s = policy.act(s, x0, rng)
        a1, s = policy.act(s, x1, rng)
        counts[index[(a0, a1)]] += 1
    f_obs, f_exp = _pool(counts, expected * n)
    assert stats.chisquare(f_obs, f_exp).pvalue > 1e-4


def _pool(f_obs, f_exp, minimum=5.0):
    """Merge the cells of smallest expectation until every cell expects ≥ ``minimum``."""
    order = np.argsort(f_exp)
    f_obs, f_exp = f_obs[order], f_exp[order]
    k = 0
    while k < len(f_exp) - 1 and f_exp[: k + 1].sum() < minimum:
        k += 1
    if k:
        f_obs = np.concatenate([[f_obs[: k + 1].sum()], f_obs[k + 1 :]])
        f_exp = np.concatenate([[f_exp[: k + 1].sum()], f_exp[k + 1 :]])
    return f_obs, f_exp


@per_case
def test_spec_round_trip(case):
    """to_spec → JSON → policy_from_spec gives the same policy (same likelihoods)."""
    policy = make_case(case)
    spec = json.loads(json.dumps(policy.to_spec()))
    again = policy_from_spec(spec)
    assert type(again) is type(policy)
    batch = _batch(policy)
    np.testing.assert_allclose(again.log_likelihood(batch), policy.log_likelihood(batch), rtol=1e-12)
    np.testing.assert_allclose(again.params, policy.params, rtol=1e-12, atol=1e-15)
    assert json.loads(json.dumps(again.to_spec())).keys() == spec.keys()


@per_case
def test_batch_equals_per_trial(case):
    """The vectorised log A and gradient of a ragged batch equal those of each trial alone."""
    policy = make_case(case)
    batch = _batch(policy)
    loglik, grad = policy.log_likelihood_grad(batch)
    for i in range(batch.n_trials):
        one = batch.subset(np.array([i]))
        li, gi = policy.log_likelihood_grad(one)
        np.testing.assert_allclose(li, loglik[[i]], rtol=1e-12, atol=1e-12)
        np.testing.assert_allclose(gi, grad[[i]], rtol=1e-10, atol=1e-12)


@per_case
def test_log_likelihood_many(case):
    """log_likelihood_many scores several policies of one class like one at a time."""
    policies = [make_case(case, seed) for seed in (0, 5, 6)]
    batch = _batch(policies[0])
    many = type(policies[0]).log_likelihood_many(policies, batch)
    single = np.stack([p.log_likelihood(batch) for p in policies], axis=1)
    np.testing.assert_allclose(many, single, rtol=1e-12, atol=1e-12)


@per_case
def test_with_params_round_trip(case):
    """with_params(params) gives the same policy; a wrong-length θ is a PolicyError."""
    policy = make_case(case)
    again = policy.with_params(policy.params)
    np.testing.assert_allclose(again.params, policy.params, rtol=1e-12, atol=1e-15)
    assert again.n_params == policy.n_params == len(policy.params)
    batch = _batch(policy)
    np.testing.assert_allclose(again.log_likelihood(batch), policy.log_likelihood(batch), rtol=1e-12)
    with pytest.raises(PolicyError):
        policy.with_params(np.zeros(policy.n_params + 1))


@per_case
def test_constraints_contain_params(case):
    """A floored policy lies in its own constraint set; projection leaves it in place."""
    policy = make_case(case)
    con = policy.constraints()
    assert con.dim == policy.n_params
    assert con.contains(policy.params)
    np.testing.assert_allclose(con.project(policy.params), policy.params, atol=1e-12)


@per_case
def test_check_spaces(case):
    """check_spaces accepts the policy's own spaces and rejects others with PolicyError."""
    policy = make_case(case)
    x, a = spaces(policy)
    policy.check_spaces(x, a)
    with pytest.raises(PolicyError):
        policy.check_spaces(x, a + 1)


@per_case
def test_empty_trials(case):
    """A trial with no steps has A = 1 and zero gradient along every feasible direction
    (raw partials need not vanish: for a mixture ∂A/∂α_k = A_k = 1)."""
    policy = make_case(case)
    x, a = spaces(policy)
    batch = fixed_batch([np.zeros((0, 2)) if x is None else []], [[]], x, a)
    loglik, grad = policy.log_likelihood_grad(batch)
    np.testing.assert_allclose(loglik, [0.0], atol=1e-12)
    for s, e in policy.constraints().blocks:
        grad[:, s:e] -= grad[:, s:e].mean(axis=1, keepdims=True)
    np.testing.assert_allclose(grad, 0.0, atol=1e-15)
