"""Finite-state controllers (thesis §3.1): the IOHMM likelihood and its forward–backward gradient."""

from __future__ import annotations

import numpy as np
import pytest
from scipy import stats

from isreplay.errors import PolicyError
from isreplay.policies import FSCPolicy, TabularPolicy
from isreplay.policies.fsc import fsc_log_likelihood_grad

from ._helpers import (
    brute_force_fsc_likelihood,
    fixed_batch,
    log_space_fsc_forward,
    random_batch,
    soften,
)


def _policy(seed=0, x=3, a=2, m=3):
    return soften(FSCPolicy.random(x, a, m, np.random.default_rng(seed)))


def _unpack(policy, theta):
    ap, pm = policy.action_probs, policy.memory_probs
    return (
        theta[: ap.size].reshape(ap.shape),
        theta[ap.size : ap.size + pm.size].reshape(pm.shape),
        theta[ap.size + pm.size :],
    )


def _trial(batch, i):
    s, e = batch.offsets[i], batch.offsets[i + 1]
    return batch.observations[s:e], batch.actions[s:e]


def test_likelihood_equals_brute_force_sum():
    """A(h, π) = Σ_M p(m_0) Π π_a π_m (thesis §3.1.2) equals the forward recursion (§3.1.3)
    to 1e-12, on ragged histories of up to 6 steps with 3 memory states."""
    policy = _policy()
    batch = random_batch(np.random.default_rng(4), 3, 2, n_trials=10, min_len=0, max_len=6)
    loglik = policy.log_likelihood(batch)
    for i in range(batch.n_trials):
        obs, act = _trial(batch, i)
        brute = brute_force_fsc_likelihood(policy.action_probs, policy.memory_probs, policy.initial_memory, obs, act)
        assert np.exp(loglik[i]) == pytest.approx(brute, rel=1e-12, abs=1e-300)


def test_raw_partials_equal_finite_differences_of_brute_force():
    """Every partial ∂ log A / ∂θ_j of the unnormalised multilinear A (thesis §3.1.3),
    one coordinate at a time, against central differences of the brute-force sum."""
    policy = _policy(1)
    batch = random_batch(np.random.default_rng(5), 3, 2, n_trials=4, min_len=1, max_len=5)
    _, grad = policy.log_likelihood_grad(batch)
    theta, eps = policy.params, 1e-6
    for i in range(batch.n_trials):
        obs, act = _trial(batch, i)

        def f(th):
            return np.log(brute_force_fsc_likelihood(*_unpack(policy, th), obs, act))

        fd = np.array([(f(theta + eps * e) - f(theta - eps * e)) / (2 * eps) for e in np.eye(len(theta))])
        np.testing.assert_allclose(grad[i], fd, rtol=1e-6, atol=1e-7)


def test_thesis_typeset_derivatives():
    """The derivative formulas typeset in thesis §3.1.3, implemented literally (unscaled,
    1-indexed α and β), against finite differences of the brute-force A:

    * ∂A/∂π_a(x,m,a) = Σ_{i: a_i=a, x_i=x} α_i(m) β_i(m) / π_a(x,m,a): right.
    * ∂A/∂π_m(x,m,m') = Σ_{i: x_i=x} α_i(m) β_{i+1}(m') π_a(x_{i+1},m',a_{i+1}): right only
      with i < T (β_{T+1} does not exist; the last memory transition has no effect).
    * ∂A/∂p(m), not typeset, is π_a(x_1,m,a_1) β_1(m).
    """
    policy = _policy(2)
    ap, pm, p0 = policy.action_probs, policy.memory_probs, policy.initial_memory
    obs = np.array([0, 2, 1, 1, 0])
    act = np.array([1, 0, 0, 1, 1])
    t_n, m_n = len(act), len(p0)
    # thesis indices 1..T stored at 0..T-1
    alpha = np.zeros((t_n, m_n))
    alpha[0] = p0 * ap[obs[0], :, act[0]]
    for i in range(t_n - 1):
        alpha[i + 1] = ap[obs[i + 1], :, act[i + 1]] * (alpha[i] @ pm[obs[i]])
    beta = np.ones((t_n, m_n))
    for i in range(t_n - 2, -1, -1):
        beta[i] = pm[obs[i]] @ (ap[obs[i + 1], :, act[i + 1]] * beta[i + 1])
    big_a = alpha[-1].sum()
    np.testing.assert_allclose((alpha * beta).sum(axis=1), big_a, rtol=1e-13)
    d_ap = np.zeros_like(ap)
    for i in range(t_n):
        d_ap[obs[i], :, act[i]] += alpha[i] * beta[i] / ap[obs[i], :, act[i]]
    d_pm = np.zeros_like(pm)
    for i in range(t_n - 1):  # i < T
        d_pm[obs[i]] += np.outer(alpha[i], beta[i + 1] * ap[obs[i + 1], :, act[i + 1]])
    d_p0 = ap[obs[0], :, act[0]] * beta[0]
    typeset = np.concatenate([d_ap.ravel(), d_pm.ravel(), d_p0])

    theta, eps = policy.params, 1e-6

    def f(th):
        return brute_force_fsc_likelihood(*_unpack(policy, th), obs, act)

    fd = np.array([(f(theta + eps * e) - f(theta - eps * e)) / (2 * eps) for e in np.eye(len(theta))])
    np.testing.assert_allclose(typeset, fd, rtol=1e-6, atol=1e-12)
    # and the library's ∂ log A equals the typeset ∂A / A
    _, grad = policy.log_likelihood_grad(fixed_batch([obs], [act], 3, 2))
    np.testing.assert_allclose(grad[0], typeset / big_a, rtol=1e-10)
    # the i = T term of the typeset π_m sum (read with β_{T+1} = 1) would be α_T(m) ≠ 0,
    # but observation 0 at the last step only: its memory row has zero derivative there
    last_only = fixed_batch([[1, 1, 0]], [[0, 1, 1]], 3, 2)
    _, g = policy.log_likelihood_grad(last_only)
    d_mem = g[0, ap.size : ap.size + pm.size].reshape(pm.shape)
    np.testing.assert_array_equal(d_mem[0], 0.0)


def test_long_trial_does_not_underflow():
    """A 10,000-step trial: A ≈ e^{-7000} underflows any unscaled recursion, but the scaled
    forward–backward (thesis §3.1.3, Rabiner's scaling) gives a finite log A equal to a
    log-space forward pass, and a finite gradient."""
    rng = np.random.default_rng(6)
    policy = soften(FSCPolicy.random(5, 2, 3, rng))
    obs, act = rng.integers(0, 5, 10_000), rng.integers(0, 2, 10_000)
    batch = fixed_batch([obs, obs[:7]], [act, act[:7]], 5, 2)
    loglik, grad = policy.log_likelihood_grad(batch)
    assert np.all(np.isfinite(loglik)) and np.all(np.isfinite(grad))
    assert loglik[0] < -1000
    ref = log_space_fsc_forward(policy.action_probs, policy.memory_probs, policy.initial_memory, obs, act)
    assert loglik[0] == pytest.approx(ref, rel=1e-10)


def test_one_memory_state_equals_tabular():
    """With |M| = 1 the controller is the reactive policy of chapter 2 (thesis §3.1.1):
    same log-likelihood, and ∂/∂π_a equals the tabular N_h(x, a) / π(x, a)."""
    rng = np.random.default_rng(7)
    table = TabularPolicy.random(4, 3, rng)
    fsc = FSCPolicy.from_reactive(table.probs)
    batch = random_batch(rng, 4, 3, n_trials=20)
    np.testing.assert_allclose(fsc.log_likelihood(batch), table.log_likelihood(batch), rtol=1e-12)
    _, g_fsc = fsc.log_likelihood_grad(batch)
    _, g_tab = table.log_likelihood_grad(batch)
    np.testing.assert_allclose(g_fsc[:, : table.n_params], g_tab, rtol=1e-12)
    c = fsc.controller()
    np.testing.assert_allclose(c.action_probs, table.controller().action_probs, rtol=1e-15)


def test_memory_and_action_sampling_frequencies():
    """Acting draws m_0 ~ p(m_0) and (a_t, m_{t+1}) ~ π_a(x_t, m_t, ·) π_m(x_t, m_t, ·)
    (thesis §3.1.2's factored policy), by chi-square tests with a fixed seed."""
    policy = _policy(3, x=3, a=2, m=3)
    rng = np.random.default_rng(8)
    n = 4000
    m0 = np.bincount([policy.initial_state(rng) for _ in range(n)], minlength=3)
    assert stats.chisquare(m0, policy.initial_memory * n).pvalue > 1e-4
    x, m = 2, 1
    joint = np.zeros((2, 3))
    for _ in range(n):
        a, m_next = policy.act(m, x, rng)
        joint[a, m_next] += 1
    expected = np.outer(policy.action_probs[x, m], policy.memory_probs[x, m]) * n
    assert stats.chisquare(joint.ravel(), expected.ravel()).pvalue > 1e-4


def test_impossible_histories():
    """A deterministic controller gives log A = -inf (never nan) for histories it cannot
    produce, with a zero gradient, and finite values for the ones it can."""
    ap = np.array([[[1.0, 0.0], [0.0, 1.0]]])  # memory 0 acts 0, memory 1 acts 1
    pm = np.array([[[0.0, 1.0], [1.0, 0.0]]])  # memory flips every step
    policy = FSCPolicy(ap, pm, [1.0, 0.0])
    batch = fixed_batch([[0, 0, 0], [0, 0, 0]], [[0, 1, 0], [0, 0, 0]], 1, 2)
    loglik, grad = policy.log_likelihood_grad(batch)
    np.testing.assert_array_equal(loglik, [0.0, -np.inf])
    assert np.all(np.isfinite(grad))
    np.testing.assert_array_equal(grad[1], 0.0)


def test_shapes_and_accessors():
    """θ layout: action_probs, memory_probs, initial_memory flattened, in that order."""
    policy = FSCPolicy.uniform(5, 2, 3)
    assert (policy.n_observations, policy.n_actions, policy.n_memory) == (5, 2, 3)
    assert policy.n_params == 5 * 3 * 2 + 5 * 3 * 3 + 3
    assert not policy.reactive
    con = policy.constraints()
    assert len(con.blocks) == 15 + 15 + 1
    assert con.contains(policy.params)
    np.testing.assert_array_equal(policy.params[-3:], np.full(3, 1 / 3))


def test_function_level_api_matches_policy():
    """fsc_log_likelihood_grad on padded arrays is what the policy computes."""
    policy = _policy(4)
    batch = random_batch(np.random.default_rng(9), 3, 2)
    obs, act, mask = batch.padded
    ll, da, dm, d0 = fsc_log_likelihood_grad(policy.action_probs, policy.memory_probs, policy.initial_memory, obs, act, mask)
    ll2, g = policy.log_likelihood_grad(batch)
    np.testing.assert_array_equal(ll, ll2)
    np.testing.assert_array_equal(np.concatenate([da.reshape(len(ll), -1), dm.reshape(len(ll), -1), d0], axis=1), g)


@pytest.mark.parametrize(
    "kwargs, message",
    [
        (dict(action_probs=[[[0.5, 0.5]]], memory_probs=[[[1.0], [1.0]]], initial_memory=[1.0]), "memory_probs must have shape"),
        (dict(action_probs=[[[0.5, 0.5]]], memory_probs=[[[1.0]]], initial_memory=[0.5, 0.5]), "initial_memory must have 1"),
        (dict(action_probs=[[[0.5, 0.6]]], memory_probs=[[[1.0]]], initial_memory=[1.0]), "action_probs[0, 0] sums to"),
        (dict(action_probs=[[[1.5, -0.5]]], memory_probs=[[[1.0]]], initial_memory=[1.0]), "action_probs[0, 0, 1] is negative"),
        (dict(action_probs=[[0.5, 0.5]], memory_probs=[[[1.0]]], initial_memory=[1.0]), "action_probs must be a non-empty array"),
    ],
)
def test_validation_messages(kwargs, message):
    """Invalid arrays raise a one-line PolicyError naming the array and the problem."""
    with pytest.raises(PolicyError) as e:
        FSCPolicy(**kwargs)
    assert message in str(e.value) and "\n" not in str(e.value)


def test_wrong_batch_spaces():
    """A controller over X observations x A actions (thesis §3.1.2) refuses other trials."""
    policy = FSCPolicy.uniform(3, 2, 2)
    with pytest.raises(PolicyError, match="3 observations x 2 actions"):
        policy.log_likelihood(random_batch(np.random.default_rng(0), 4, 2))
    with pytest.raises(PolicyError, match="discrete observation space"):
        policy.check_spaces(None, 2)


def test_chunking_and_large_tables_give_the_same_numbers(monkeypatch):
    """Internal strategies are invisible: trials scored in many length-sorted chunks, and
    transition tables applied by per-row gathers instead of one matrix product, give the
    same log A and gradient (thesis §3.1.3 recursions, any evaluation order)."""
    import isreplay.policies.fsc as fsc_module

    policies = [_policy(seed, x=4, a=3, m=3) for seed in (10, 11)]
    batch = random_batch(np.random.default_rng(12), 4, 3, n_trials=30, max_len=12)
    ref = [p.log_likelihood_grad(batch) for p in policies]
    ref_many = FSCPolicy.log_likelihood_many(policies, batch)
    for entries, table in ((40, 96), (1 << 21, 0), (7, 0)):
        monkeypatch.setattr(fsc_module, "CHUNK_ENTRIES", entries)
        monkeypatch.setattr(fsc_module, "_SMALL_TABLE", table)
        for p, (ll, g) in zip(policies, ref):
            ll2, g2 = p.log_likelihood_grad(batch)
            np.testing.assert_allclose(ll2, ll, rtol=1e-12)
            np.testing.assert_allclose(g2, g, rtol=1e-11, atol=1e-13)
        np.testing.assert_allclose(FSCPolicy.log_likelihood_many(policies, batch), ref_many, rtol=1e-12)
