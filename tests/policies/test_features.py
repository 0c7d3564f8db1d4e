"""Feature maps: the `linear` family for box observations, size limits, and maps loaded
from user code (issue 13; issue 12 item 13)."""

from __future__ import annotations

import json
import sys
import textwrap
import time
import types
from pathlib import Path

import numpy as np
import pytest
from scipy import stats

from isreplay.data import Trial, TrialBatch
from isreplay.errors import PolicyError
from isreplay.policies import BoltzmannPolicy, policy_from_spec
from isreplay.policies.features import (
    MAX_FEATURE_ENTRIES,
    ROBOT,
    get_feature_map,
    linear_features,
    onehot_features,
    resolve_feature_name,
)

EXAMPLES = Path(__file__).resolve().parents[2] / "examples"


def _box_batch(rng, d, n_actions, n_trials=10, max_len=8):
    trials = []
    for _ in range(n_trials):
        t = int(rng.integers(0, max_len + 1))
        trials.append(Trial(rng.normal(size=(t, d)), rng.integers(0, n_actions, size=t), np.zeros((t, 1))))
    return TrialBatch.from_trials(trials, n_actions, None)


# ---------------------------------------------------------------- linear:D:A
def test_linear_is_the_robot_map_generalised():
    """linear:2:3 is exactly the robot's (1, x, y) × (is_left, is_right) map (§4.3.2)."""
    xy = np.random.default_rng(0).uniform(-3, 3, size=(7, 2))
    np.testing.assert_array_equal(get_feature_map("linear:2:3").features(xy), ROBOT.features(xy))


def test_linear_logits():
    """Logit of action a < A−1 is w_a · (1, x); the last action's features are 0."""
    d, a = 4, 3
    fmap = get_feature_map(f"linear:{d}:{a}")
    assert (fmap.n_features, fmap.n_actions, fmap.n_observations) == ((a - 1) * (d + 1), a, None)
    rng = np.random.default_rng(1)
    x, w = rng.normal(size=(5, d)), rng.normal(size=fmap.n_features)
    phi = fmap.features(x)
    assert np.all(phi[:, a - 1] == 0)
    blocks = w.reshape(a - 1, d + 1)
    psi = np.concatenate([np.ones((5, 1)), x], axis=1)
    np.testing.assert_allclose(phi @ w, np.concatenate([psi @ blocks.T, np.zeros((5, 1))], axis=1), atol=1e-12)


def test_linear_policy_normalised_and_gradient():
    """Σ_a π(a | x) = 1, and ∂ log A / ∂w (thesis §3.2.1) equals central differences."""
    policy = BoltzmannPolicy.random("linear:4:3", np.random.default_rng(2), bound=0.5)
    rng = np.random.default_rng(3)
    np.testing.assert_allclose(policy.probabilities(rng.normal(size=(9, 4))).sum(axis=1), 1.0, atol=1e-12)
    batch = _box_batch(rng, 4, 3)
    loglik, grad = policy.log_likelihood_grad(batch)
    np.testing.assert_allclose(loglik, policy.log_likelihood(batch), atol=1e-12)
    eps = 1e-6
    for _ in range(3):
        v = rng.normal(size=policy.n_params)
        fd = (policy.with_params(policy.params + eps * v).log_likelihood(batch)
              - policy.with_params(policy.params - eps * v).log_likelihood(batch)) / (2 * eps)
        np.testing.assert_allclose(grad @ v, fd, rtol=1e-6, atol=1e-6)


def test_linear_acting_frequencies():
    """act() samples π(· | x) (chi-square, fixed seed)."""
    policy = BoltzmannPolicy([0.3, -0.5, 0.2, 0.1, 0.4, -0.2, 0.6, 0.0, -0.3, 0.5], "linear:4:3")
    x = np.array([0.5, -1.0, 0.3, 2.0])
    expected = policy.probabilities(x[None])[0]
    rng = np.random.default_rng(4)
    n = 4000
    counts = np.bincount([policy.act(None, x, rng)[0] for _ in range(n)], minlength=3)
    assert stats.chisquare(counts, expected * n).pvalue > 1e-4


def test_linear_spec_round_trip():
    policy = BoltzmannPolicy.random("linear:3:2", np.random.default_rng(5))
    spec = json.loads(json.dumps(policy.to_spec()))
    assert spec["features"] == "linear:3:2"
    back = policy_from_spec(spec)
    np.testing.assert_array_equal(back.params, policy.params)
    assert back.feature_map is policy.feature_map  # one map per size (cached)


def test_resolve_bare_family_names():
    assert resolve_feature_name("linear", None, 4, 2) == "linear:4:2"
    assert resolve_feature_name("onehot", 16, None, 4) == "onehot:16:4"
    assert resolve_feature_name("robot", None, 2, 3) == "robot"
    with pytest.raises(PolicyError, match="need box observations"):
        resolve_feature_name("linear", 16, None, 4)
    with pytest.raises(PolicyError, match="need a discrete observation space"):
        resolve_feature_name("onehot", None, 4, 2)
    with pytest.raises(PolicyError, match="needs its sizes, as linear:D:A"):
        get_feature_map("linear")


@pytest.mark.parametrize("name", ["linear:0:2", "linear:3:1", "onehot:0:2"])
def test_family_sizes_must_be_positive(name):
    with pytest.raises(PolicyError):
        get_feature_map(name)


# ---------------------------------------------------------------- size limits
@pytest.mark.parametrize(
    "name",
    ["onehot:1000000000:1000000", "onehot:2520:63", "linear:1000000000:2", "linear:10:1001"],
)
def test_sizes_are_bounded_before_allocating(name):
    """Oversized families fail in one line, at once, instead of allocating (it was a
    MemoryError for onehot:1000000000:1000000)."""
    start = time.perf_counter()
    with pytest.raises(PolicyError) as err:
        get_feature_map(name)
    assert time.perf_counter() - start < 0.5
    assert f"limit of {MAX_FEATURE_ENTRIES}" in str(err.value) and "\n" not in str(err.value)


def test_onehot_builds_rows_lazily():
    """onehot:X:A allocates no X×X identity (it did: 320 GB for X = 200,000)."""
    fmap = onehot_features(200_000, 2)
    phi = fmap.features(np.array([3, 199_999]))
    assert phi.shape == (2, 2, 400_000) and phi.sum() == 4
    assert phi[0, 1, 200_000 + 3] == 1 and phi[1, 0, 199_999] == 1


def test_onehot_matches_identity_rows():
    fmap = get_feature_map("onehot:5:3")
    x = np.array([0, 4, 2, 2])
    expected = np.einsum("aj,ni->naji", np.eye(3), np.eye(5)[x]).reshape(4, 3, 15)
    np.testing.assert_array_equal(fmap.features(x), expected)


# ---------------------------------------------------------------- maps from user code
FEATURE_FILE = """
import numpy as np
from isreplay.policies.features import ProductFeatureMap

def make():
    return ProductFeatureMap(
        name="mine", observation_features=lambda x: np.stack([np.ones(len(x)), x[:, 0] ** 2], axis=1),
        n_observation_features=2, action_features=np.array([[1.0], [0.0]]), observation_dim=3)

def not_a_map():
    return 42

def broken():
    raise RuntimeError("boom")

VALUE = 1
"""


def test_feature_map_from_a_file(tmp_path):
    path = tmp_path / "feats.py"
    path.write_text(textwrap.dedent(FEATURE_FILE))
    ref = f"{path}:make"
    fmap = get_feature_map(ref)
    assert fmap.name == ref and fmap.n_features == 2 and fmap.n_actions == 2 and fmap.n_observations is None
    assert get_feature_map(ref) is fmap  # loaded once
    x = np.array([[2.0, 0.0, 1.0]])
    np.testing.assert_array_equal(fmap.features(x), [[[1.0, 4.0], [0.0, 0.0]]])
    policy = BoltzmannPolicy([0.1, -0.2], ref)
    spec = json.loads(json.dumps(policy.to_spec()))
    assert spec["features"] == ref
    np.testing.assert_allclose(policy_from_spec(spec).probabilities(x), policy.probabilities(x))


def test_feature_map_from_a_module(monkeypatch):
    """``module:callable``: an importable module's callable (a family bound to its sizes)."""
    module = types.ModuleType("my_feature_maps")
    module.make = lambda: linear_features(2, 2)
    monkeypatch.setitem(sys.modules, "my_feature_maps", module)
    fmap = get_feature_map("my_feature_maps:make")
    assert fmap.name == "my_feature_maps:make" and fmap.n_features == 3
    np.testing.assert_array_equal(fmap.features(np.ones((1, 2))), linear_features(2, 2).features(np.ones((1, 2))))


@pytest.mark.parametrize(
    "attr,message",
    [
        ("nothing", "has no attribute 'nothing'"),
        ("VALUE", "is not callable"),
        ("not_a_map", "returned int, not a feature map"),
        ("broken", "broken() failed: RuntimeError: boom"),
    ],
)
def test_feature_map_reference_errors(tmp_path, attr, message):
    path = tmp_path / "feats.py"
    path.write_text(textwrap.dedent(FEATURE_FILE))
    with pytest.raises(PolicyError) as err:
        get_feature_map(f"{path}:{attr}")
    assert message in str(err.value) and "\n" not in str(err.value)


def test_feature_map_reference_import_errors(tmp_path):
    with pytest.raises(PolicyError, match="cannot import module 'no_such_module_xyz'"):
        get_feature_map("no_such_module_xyz:make")
    with pytest.raises(PolicyError, match="cannot read"):
        get_feature_map(f"{tmp_path}/missing.py:make")


def test_example_feature_file():
    """examples/my_features.py works as documented, for CartPole's 4 numbers and 2 actions."""
    ref = f"{EXAMPLES / 'my_features.py'}:make"
    fmap = get_feature_map(ref)
    assert (fmap.n_actions, fmap.n_features, fmap.n_observations) == (2, 9, None)
    policy = BoltzmannPolicy.zeros(ref)
    policy.check_spaces(None, 2)
    probs = policy.probabilities(np.array([[0.1, -0.2, 0.03, 0.4]]))
    np.testing.assert_allclose(probs, [[0.5, 0.5]])
