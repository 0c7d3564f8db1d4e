"""Linear Boltzmann policies and their product-space feature maps (thesis §3.2)."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.special import expit, softmax

from isreplay.errors import PolicyError
from isreplay.policies import BoltzmannPolicy, TabularPolicy, policy_from_spec
from isreplay.policies.features import (
    FEATURE_MAPS,
    FeatureMap,
    get_feature_map,
    onehot_features,
    product_features,
)

from ._helpers import fixed_batch, random_batch

OPTIMUM = {"class": "boltzmann", "weights": [-1.16, 2.0]}


def test_product_features_thesis_example():
    """Thesis §3.2.1: observation features (1, 3, 0) and action features (2, 5) give
    φ = (2, 6, 0, 5, 15, 0)."""
    phi = product_features(np.array([[1.0, 3.0, 0.0]]), np.array([[2.0, 5.0]]))
    np.testing.assert_array_equal(phi, [[[2, 6, 0, 5, 15, 0]]])


def test_leftright_full_features():
    """Thesis §3.2.2 (reconstructed, shared/worlds.md): φ(x, left) = (0, 0), φ(x, right) = (x, 1),
    so P(right | x) = σ(w₁ x + w₂)."""
    fmap = get_feature_map("leftright_full")
    assert isinstance(fmap, FeatureMap)
    assert (fmap.n_observations, fmap.n_actions, fmap.n_features) == (8, 2, 2)
    x = np.arange(8)
    phi = fmap.features(x)
    np.testing.assert_array_equal(phi[:, 0], 0.0)
    np.testing.assert_array_equal(phi[:, 1], np.stack([x, np.ones(8)], axis=1))
    w = np.array([-1.16, 2.0])
    policy = BoltzmannPolicy(w, "leftright_full")
    np.testing.assert_allclose(policy.probabilities(x)[:, 1], expit(w[0] * x + w[1]), rtol=1e-14)


def test_robot_features():
    """Thesis §4.3.2: state features (1, x, y) × action features (is_left, is_right) over
    left/right/down, 6 features, continuous observations."""
    fmap = get_feature_map("robot")
    assert (fmap.n_observations, fmap.n_actions, fmap.n_features) == (None, 3, 6)
    phi = fmap.features(np.array([[2.0, -3.0]]))
    np.testing.assert_array_equal(phi[0], [[1, 2, -3, 0, 0, 0], [0, 0, 0, 1, 2, -3], [0, 0, 0, 0, 0, 0]])


def test_onehot_equals_table():
    """One-hot observation × one-hot action features make a Boltzmann policy a softmax table
    (as expressive as a tabular policy, thesis §3.2.1): same likelihoods and controller."""
    rng = np.random.default_rng(0)
    policy = BoltzmannPolicy.random("onehot:4:3", rng)
    logits = policy.weights.reshape(3, 4).T  # weight a * X + x
    table = TabularPolicy(softmax(logits, axis=1))
    batch = random_batch(rng, 4, 3, n_trials=15)
    np.testing.assert_allclose(policy.log_likelihood(batch), table.log_likelihood(batch), rtol=1e-12)
    np.testing.assert_allclose(policy.controller().action_probs, table.controller().action_probs, rtol=1e-14)
    assert policy.action_support() is None
    assert get_feature_map("onehot:4:3") is onehot_features(4, 3)


def test_gradient_closed_form():
    """∂ log A / ∂w = Σ_t [φ_{x_t,a_t} − Σ_a' π(x_t, a') φ_{x_t,a'}] (thesis §3.2.1), written
    out one step at a time."""
    rng = np.random.default_rng(1)
    policy = BoltzmannPolicy.random("robot", rng, bound=0.5)
    batch = random_batch(rng, None, 3, n_trials=5)
    _, grad = policy.log_likelihood_grad(batch)
    fmap = policy.feature_map
    for i in range(batch.n_trials):
        g = np.zeros(6)
        for t in range(batch.offsets[i], batch.offsets[i + 1]):
            phi = fmap.features(batch.observations[t : t + 1])[0]
            p = softmax(phi @ policy.weights)
            g += phi[batch.actions[t]] - p @ phi
        np.testing.assert_allclose(grad[i], g, rtol=1e-12, atol=1e-14)


def _leftright_full_return(policy: BoltzmannPolicy, horizon: int = 100) -> float:
    """Exact expected return of the fully observable left-right world (shared/worlds.md):
    8 cells, start at cell 3, +1 for entering cells 1-3, 100 steps."""
    p_right = policy.probabilities(np.arange(8))[:, 1]
    d = np.zeros(8)
    d[3] = 1.0
    total = 0.0
    for _ in range(horizon):
        nxt = np.zeros(8)
        for x in range(8):
            for target, p in ((max(x - 1, 0), 1 - p_right[x]), (min(x + 1, 7), p_right[x])):
                nxt[target] += d[x] * p
                if target in (1, 2, 3) and target != x:
                    total += d[x] * p
        d = nxt
    return total


def test_leftright_full_optimum_own_chain():
    """Thesis §3.2.2 / fig 3.6: w = (-1.16, 2.0) is the optimum with return 85.688
    (shared/worlds.md), by an exact Markov-chain evaluation written here."""
    policy = policy_from_spec(OPTIMUM, default_features="leftright_full")
    assert _leftright_full_return(policy) == pytest.approx(85.688, abs=0.01)
    for w in ([-1.0, 2.0], [-1.3, 2.0], [-1.16, 1.8]):
        assert _leftright_full_return(BoltzmannPolicy(w, "leftright_full")) < _leftright_full_return(policy)


def test_leftright_full_optimum_exact_evaluator():
    """The same value through the world registry, the world's default feature map and the
    project's exact evaluator, which calls policy.controller() (thesis §3.2.2)."""
    exact = pytest.importorskip("isreplay.exact")
    worlds = pytest.importorskip("isreplay.worlds")
    env = worlds.make_env("isreplay/LeftRightFull-v0")
    policy = policy_from_spec(OPTIMUM, default_features=worlds.default_features(env))
    assert exact.exact_returns(worlds.finite_model(env), policy)[0] == pytest.approx(85.69, abs=0.01)


def test_default_features():
    """from_spec takes the spec's feature map, else the world's default; neither is an error.
    to_spec always names the map."""
    p = BoltzmannPolicy.from_spec(OPTIMUM, default_features="leftright_full")
    assert p.to_spec() == {**OPTIMUM, "features": "leftright_full"}
    q = BoltzmannPolicy.from_spec({**OPTIMUM, "features": "onehot:1:2"}, default_features="leftright_full")
    assert q.feature_map.name == "onehot:1:2"
    with pytest.raises(PolicyError, match="names no 'features'"):
        BoltzmannPolicy.from_spec(OPTIMUM)
    with pytest.raises(PolicyError, match="names no 'features'"):
        policy_from_spec(OPTIMUM, default_features=None)


def test_box_constraints():
    """The weights live in the box [-2, 2]^F of thesis §3.2.2 (or [-bound, bound])."""
    p = BoltzmannPolicy.zeros("robot")
    con = p.constraints()
    assert con.blocks == ()
    np.testing.assert_array_equal(con.low, -2.0)
    np.testing.assert_array_equal(con.high, 2.0)
    assert not con.contains(np.full(6, 2.5))
    assert BoltzmannPolicy.zeros("robot", bound=3.0).constraints().contains(np.full(6, 2.5))


def test_feature_map_errors():
    """Unknown names, malformed families and out-of-range observations are PolicyErrors."""
    with pytest.raises(PolicyError, match="unknown feature map 'nope'"):
        get_feature_map("nope")
    with pytest.raises(PolicyError, match="does not take 1"):
        get_feature_map("onehot:3")
    with pytest.raises(PolicyError, match="positive sizes"):
        get_feature_map("onehot:0:2")
    with pytest.raises(PolicyError, match="outside 0..7"):
        FEATURE_MAPS["leftright_full"].features(np.array([8]))
    with pytest.raises(PolicyError, match=r"shape \[N, 2\]"):
        FEATURE_MAPS["robot"].features(np.zeros((3, 3)))
    with pytest.raises(PolicyError, match="integer observations"):
        FEATURE_MAPS["leftright_full"].features(np.zeros((3, 2)))


def test_batch_space_mismatch():
    """A discrete feature map refuses continuous trials and vice versa."""
    rng = np.random.default_rng(2)
    with pytest.raises(PolicyError, match="continuous observations"):
        BoltzmannPolicy.zeros("robot").log_likelihood(random_batch(rng, 4, 3))
    with pytest.raises(PolicyError, match="8 observations"):
        BoltzmannPolicy.zeros("leftright_full").log_likelihood(random_batch(rng, None, 2))
    with pytest.raises(PolicyError, match="no controller form"):
        BoltzmannPolicy.zeros("robot").controller()


def test_extreme_weights_stay_finite():
    """Large logits are normalised by logsumexp (no overflow)."""
    policy = BoltzmannPolicy([500.0, -500.0], "leftright_full", bound=1000)
    batch = fixed_batch([[7, 7]], [[0, 1]], 8, 2)
    loglik, grad = policy.log_likelihood_grad(batch)
    assert np.isfinite(loglik).all() and np.isfinite(grad).all()
