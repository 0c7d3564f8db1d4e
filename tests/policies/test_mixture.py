"""Mixture policies (thesis §4.2.1): one component per trial, A(h, mix) = Σ_k α_k A(h, π_k)."""

from __future__ import annotations

import numpy as np
import pytest
from scipy import stats

from isreplay.errors import PolicyError
from isreplay.policies import BoltzmannPolicy, FSCPolicy, MixturePolicy, TabularPolicy

from ._helpers import fixed_batch, random_batch, soften


def _components(rng):
    return [
        soften(TabularPolicy.random(4, 3, rng)),
        soften(FSCPolicy.random(4, 3, 2, rng)),
        BoltzmannPolicy.random("onehot:4:3", rng),
    ]


def test_likelihood_equals_direct_sum():
    """A(h, mix) = Σ_k α_k A(h, π_k) (thesis §4.2.1), summed directly in probability space."""
    rng = np.random.default_rng(0)
    comps = _components(rng)
    alpha = np.array([0.2, 0.5, 0.3])
    mix = MixturePolicy(comps, alpha)
    batch = random_batch(rng, 4, 3, n_trials=15, max_len=6)
    direct = sum(a * np.exp(c.log_likelihood(batch)) for a, c in zip(alpha, comps))
    np.testing.assert_allclose(np.exp(mix.log_likelihood(batch)), direct, rtol=1e-12)


def test_gradient_is_responsibility_weighted():
    """Chain rule (thesis §4.2.1): ∂ log A / ∂θ_k = r_k ∂ log A_k / ∂θ_k with r_k = α_k A_k / A,
    and ∂ log A / ∂α_k = A_k / A."""
    rng = np.random.default_rng(1)
    comps = _components(rng)
    alpha = np.array([0.2, 0.5, 0.3])
    mix = MixturePolicy(comps, alpha)
    batch = random_batch(rng, 4, 3, n_trials=6)
    ll, grad = mix.log_likelihood_grad(batch)
    lik = np.stack([np.exp(c.log_likelihood(batch)) for c in comps], axis=1)
    total = lik @ alpha
    start = 0
    for k, c in enumerate(comps):
        _, g = c.log_likelihood_grad(batch)
        r = alpha[k] * lik[:, k] / total
        np.testing.assert_allclose(grad[:, start : start + c.n_params], r[:, None] * g, rtol=1e-10, atol=1e-14)
        start += c.n_params
    np.testing.assert_allclose(grad[:, start:], lik / total[:, None], rtol=1e-10)


def test_controller_is_block_diagonal_mixture():
    """The mixture as one controller (memory blocks side by side, p(m_0) = α_k p_k(m_0))
    has the mixture's likelihood on every history: the hidden component is memory that
    never changes (thesis §3.1.2 applied to §4.2.1)."""
    rng = np.random.default_rng(2)
    inner = MixturePolicy([soften(FSCPolicy.random(4, 3, 3, rng)), soften(TabularPolicy.random(4, 3, rng))], [0.4, 0.6])
    mix = MixturePolicy(_components(rng) + [inner], [0.1, 0.2, 0.3, 0.4])
    c = mix.controller()
    assert c.n_memory == 1 + 2 + 1 + (3 + 1)
    as_fsc = FSCPolicy(c.action_probs, c.memory_probs, c.initial_memory)
    batch = random_batch(rng, 4, 3, n_trials=20)
    np.testing.assert_allclose(as_fsc.log_likelihood(batch), mix.log_likelihood(batch), rtol=1e-12, atol=1e-12)


def test_nested_mixture_flattens():
    """mix(α, [mix(β, [p, q]), s]) is mix([α₀β₀, α₀β₁, α₁], [p, q, s])."""
    rng = np.random.default_rng(3)
    p, q, s = _components(rng)
    nested = MixturePolicy([MixturePolicy([p, q], [0.3, 0.7]), s], [0.6, 0.4])
    flat = MixturePolicy([p, q, s], [0.18, 0.42, 0.4])
    batch = random_batch(rng, 4, 3)
    np.testing.assert_allclose(nested.log_likelihood(batch), flat.log_likelihood(batch), rtol=1e-12)


def test_component_sampling_frequency():
    """initial_state draws component k with probability α_k, once per trial (§4.2.1)."""
    rng = np.random.default_rng(4)
    mix = MixturePolicy(_components(rng), [0.2, 0.5, 0.3])
    n = 4000
    ks = np.bincount([mix.initial_state(rng)[0] for _ in range(n)], minlength=3)
    assert stats.chisquare(ks, mix.weights * n).pvalue > 1e-4
    # the component persists through the trial
    state = (1, mix.components[1].initial_state(rng))
    for x in (0, 1, 2, 3):
        _, state = mix.act(state, x, rng)
        assert state[0] == 1


def test_impossible_component():
    """A component that cannot produce a history drops out (responsibility 0, no nan); a
    history no component can produce has log A = -inf."""
    never0 = TabularPolicy([[0.0, 1.0]])
    never1 = TabularPolicy([[1.0, 0.0]])
    mix = MixturePolicy([never0, never1], [0.25, 0.75])
    batch = fixed_batch([[0, 0], [0, 0], [0, 0]], [[1, 1], [0, 0], [0, 1]], 1, 2)
    ll, grad = mix.log_likelihood_grad(batch)
    np.testing.assert_allclose(ll, [np.log(0.25), np.log(0.75), -np.inf])
    assert not np.isnan(grad).any()
    np.testing.assert_array_equal(grad[2], 0.0)


def test_accessors_and_support():
    """``components`` and ``weights`` (what exact evaluation of §4.2.1 mixtures reads), and
    the support of a mixture: an action is possible if some component can take it."""
    rng = np.random.default_rng(5)
    comps = _components(rng)
    mix = MixturePolicy(comps, [0.2, 0.5, 0.3])
    assert mix.components == tuple(comps)
    np.testing.assert_array_equal(mix.weights, [0.2, 0.5, 0.3])
    assert not mix.reactive
    assert mix.action_support() is None  # the Boltzmann component has full support
    det = MixturePolicy([TabularPolicy([[1.0, 0.0], [0.0, 1.0]]), TabularPolicy([[1.0, 0.0], [1.0, 0.0]])], [0.5, 0.5])
    np.testing.assert_array_equal(det.action_support(), [[True, False], [True, True]])


def test_mismatched_components():
    """Components over different spaces cannot form one controller or fit one world
    (§4.2.1 mixes policies of one agent in one world)."""
    mix = MixturePolicy([TabularPolicy.uniform(2, 2), TabularPolicy.uniform(3, 2)], [0.5, 0.5])
    with pytest.raises(PolicyError, match="different observation x action spaces"):
        mix.controller()
    with pytest.raises(PolicyError, match="mixture component 1"):
        mix.check_spaces(2, 2)


def test_exact_return_through_controller():
    """R(mix) = Σ_k α_k R(π_k) (thesis §4.2.1) equals the exact return of the block-diagonal
    controller, on the load-unload world (§3.1.4) with the project's exact evaluator."""
    exact = pytest.importorskip("isreplay.exact")
    worlds = pytest.importorskip("isreplay.worlds")
    model = worlds.finite_model(worlds.make_env("isreplay/LoadUnload-v0"))
    rng = np.random.default_rng(6)
    mix = MixturePolicy(
        [soften(FSCPolicy.random(5, 2, 2, rng)), soften(TabularPolicy.random(5, 2, rng)), BoltzmannPolicy.random("onehot:5:2", rng)],
        [0.5, 0.3, 0.2],
    )
    by_components = exact.exact_returns(model, mix)
    by_controller = exact.exact_returns(model, mix.controller())
    np.testing.assert_allclose(by_controller, by_components, rtol=1e-10)
