"""Monte Carlo evaluation (isreplay.evaluate): agrees with exact returns, and the
vectorised simulators sample the same process as the environments' ``step``."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.stats import chi2_contingency

from isreplay.errors import PolicyError
from isreplay.evaluate import draw_rows, evaluate_policy, policy_returns, simulate_controller
from isreplay.exact import exact_returns
from isreplay.policies import BoltzmannPolicy, FSCPolicy, MixturePolicy, TabularPolicy
from isreplay.worlds import FiniteModel, FiniteWorldEnv, finite_model, make_env

N = 20_000


def _within(result, truth, sources, n_se=4.0):
    for name, value in zip(sources, truth):
        s = result["sources"][name]
        assert abs(s["value"] - value) < n_se * s["stderr"] + 1e-9, (name, s, value)


def _stochastic_model(seed=0, S=4, A=3, X=3, T=8):
    rng = np.random.default_rng(seed)
    return FiniteModel(
        initial=rng.dirichlet(np.ones(S)),
        transitions=rng.dirichlet(np.ones(S), size=(S, A)),
        observations=rng.dirichlet(np.ones(X), size=S),
        rewards=rng.integers(-2, 3, size=(S, A, S, 2)).astype(float),
        horizon=T,
        sources=("a", "b"),
    )


# ---------------------------------------------------------------- agreement with exact returns
def test_leftright_tabular_matches_exact():
    env = make_env("isreplay/LeftRight-v0")
    pol = TabularPolicy([[0.41, 0.59], [0.97, 0.03]])
    res = evaluate_policy(env, pol, N, seed=1)
    assert res["n_trials"] == N and res["method"] == "vectorized-finite"
    s = res["sources"]["reward"]
    assert s["stderr"] == pytest.approx(s["std"] / np.sqrt(N)) and s["min"] <= s["value"] <= s["max"]
    _within(res, exact_returns(finite_model(env), pol), ("reward",))


def test_loadunload_random_two_state_controller_matches_exact():
    env = make_env("isreplay/LoadUnload-v0")
    pol = FSCPolicy.random(5, 2, 2, np.random.default_rng(4))
    res = evaluate_policy(env, pol, N, seed=2)
    _within(res, exact_returns(finite_model(env), pol), ("deliveries",))


def test_stochastic_world_observations_and_memory_match_exact():
    """Random starts, moves and observations, a 3-state controller, two sources."""
    model = _stochastic_model()
    env = FiniteWorldEnv(model)
    pol = FSCPolicy.random(3, 3, 3, np.random.default_rng(5))
    res = evaluate_policy(env, pol, N, seed=3)
    _within(res, exact_returns(model, pol), ("a", "b"))


def test_mixture_and_external_memory_match_exact():
    env = make_env("isreplay/LeftRight-v0")
    mix = MixturePolicy([TabularPolicy([[0.9, 0.1], [0.5, 0.5]]), TabularPolicy([[0.2, 0.8], [0.7, 0.3]])], [0.3, 0.7])
    _within(evaluate_policy(env, mix, N, seed=4), exact_returns(finite_model(env), mix), ("reward",))
    env = make_env("isreplay/LoadUnload-v0", external_memory=2)
    pol = TabularPolicy.random(env.observation_space.n, env.action_space.n, np.random.default_rng(6))
    _within(evaluate_policy(env, pol, N, seed=5), exact_returns(finite_model(env), pol), ("deliveries",))


# ---------------------------------------------------------------- vectorised = environment
def _same_distribution(a, b, alpha=1e-3):
    """Two-sample chi-square test on the joint distribution of the (discrete) returns."""
    keys = sorted(set(map(tuple, a)) | set(map(tuple, b)))
    index = {k: i for i, k in enumerate(keys)}
    table = np.zeros((2, len(keys)))
    for row, sample in enumerate((a, b)):
        for r in map(tuple, sample):
            table[row, index[r]] += 1
    keep = table.sum(axis=0) >= 10  # pool sparse cells
    pooled = np.column_stack([table[:, keep], table[:, ~keep].sum(axis=1, keepdims=True)]) if (~keep).any() else table
    pooled = pooled[:, pooled.sum(axis=0) > 0]
    if pooled.shape[1] < 2:
        return True
    return chi2_contingency(pooled)[1] > alpha


@pytest.mark.parametrize(
    "env_id,kwargs,make_policy",
    [
        ("isreplay/LoadUnload-v0", {"horizon": 25}, lambda: FSCPolicy.random(5, 2, 2, np.random.default_rng(7))),
        ("isreplay/Cooperate-v0", {}, lambda: TabularPolicy.random(7, 3, np.random.default_rng(8))),
    ],
)
def test_vectorised_finite_path_samples_the_env_process(env_id, kwargs, make_policy):
    env, pol = make_env(env_id, kwargs), make_policy()
    fast, how = policy_returns(env, pol, 10_000, seed=11)
    slow, how_env = policy_returns(env, pol, 1_500, seed=12, method="env")
    assert (how, how_env) == ("vectorized-finite", "env")
    assert _same_distribution(fast, slow)


def test_vectorised_stochastic_world_samples_the_env_process():
    env = FiniteWorldEnv(_stochastic_model(seed=1, T=5))
    pol = FSCPolicy.random(3, 3, 2, np.random.default_rng(9))
    fast, _ = policy_returns(env, pol, 10_000, seed=13)
    slow, _ = policy_returns(env, pol, 2_000, seed=14, method="env")
    assert _same_distribution(fast, slow)


def test_robot_batch_path_samples_the_env_process():
    env = make_env("isreplay/RobotCollision-v0")
    pol = BoltzmannPolicy([0.5, -0.3, 0.1, 1.0, -0.4, 0.2], "robot")
    fast, how = policy_returns(env, pol, 10_000, seed=15)
    slow, how_env = policy_returns(env, pol, 1_000, seed=16, method="env")
    assert (how, how_env) == ("vectorized-batch", "env")
    for k in range(2):  # means agree within 4 standard errors of their difference
        se = np.hypot(fast[:, k].std() / np.sqrt(len(fast)), slow[:, k].std() / np.sqrt(len(slow)))
        assert abs(fast[:, k].mean() - slow[:, k].mean()) < 4 * se
    assert _same_distribution(fast, slow)


def test_robot_mixture_uses_the_batch_path():
    env = make_env("isreplay/RobotCollision-v0")
    a, b = BoltzmannPolicy.zeros("robot"), BoltzmannPolicy([-2, 0, 0, 2, 0, 0], "robot")
    mix = MixturePolicy([a, b], [0.5, 0.5])
    ra = evaluate_policy(env, a, 10_000, seed=1)["sources"]
    rb = evaluate_policy(env, b, 10_000, seed=2)["sources"]
    rm = evaluate_policy(env, mix, 20_000, seed=3)
    assert rm["method"] == "vectorized-batch"
    for s in ("goal", "collisions"):
        want = 0.5 * (ra[s]["value"] + rb[s]["value"])
        se = np.sqrt(rm["sources"][s]["stderr"] ** 2 + 0.25 * (ra[s]["stderr"] ** 2 + rb[s]["stderr"] ** 2))
        assert abs(rm["sources"][s]["value"] - want) < 4 * se


# ---------------------------------------------------------------- details
def test_draw_rows_is_searchsorted_right():
    rng = np.random.default_rng(0)
    p = rng.dirichlet(np.ones(5), size=200)
    p[:20] = np.eye(5)[rng.integers(0, 5, 20)]  # certain rows and zero-probability entries
    cum = np.cumsum(p, axis=1)
    u = rng.random(200)
    u[:5] = 0.0
    want = np.minimum([np.searchsorted(c, x, side="right") for c, x in zip(cum, u)], 4)
    np.testing.assert_array_equal(draw_rows(cum, u), want)


def test_seeded_runs_repeat_and_progress_is_reported():
    env = make_env("isreplay/LeftRight-v0")
    pol = TabularPolicy([[0.5, 0.5], [0.5, 0.5]])
    seen = []
    a = evaluate_policy(env, pol, 500, seed=9, progress=seen.append)
    assert a == evaluate_policy(env, pol, 500, seed=9) and seen[-1] == 500
    assert a != evaluate_policy(env, pol, 500, seed=10)
    seen.clear()
    evaluate_policy(env, pol, 3, seed=9, method="env", progress=seen.append)
    assert seen == [1, 2, 3]


def test_policies_without_a_vectorised_form_fall_back_to_the_env():
    class AlwaysRight:
        reactive = True

        def initial_state(self, rng):
            return None

        def act(self, state, obs, rng):
            return 1, None

    env = make_env("isreplay/LeftRight-v0", {"horizon": 10})
    res = evaluate_policy(env, AlwaysRight(), 3)
    assert res["method"] == "env" and res["sources"]["reward"]["value"] == 0.0
    with pytest.raises(PolicyError, match="no vectorised simulator"):
        evaluate_policy(env, AlwaysRight(), 3, method="vectorized")


@pytest.mark.parametrize("bad", [0, -3, 2.5, True])
def test_bad_arguments(bad):
    env = make_env("isreplay/LeftRight-v0")
    with pytest.raises(ValueError, match="n_trials"):
        evaluate_policy(env, TabularPolicy.uniform(2, 2), bad)
    with pytest.raises(ValueError, match="method"):
        evaluate_policy(env, TabularPolicy.uniform(2, 2), 5, method="fast")


def test_shape_mismatch_is_a_policy_error():
    env = make_env("isreplay/LeftRight-v0")
    with pytest.raises(PolicyError, match="observations"):
        simulate_controller(finite_model(env), TabularPolicy.uniform(3, 2).controller(), 5, np.random.default_rng(0))
