"""The mixture importance-sampling estimators of thesis §2.4 (eqs. 2.1 and 2.2)."""

from __future__ import annotations

import itertools

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from scipy.special import logsumexp

from isreplay.data import Trial, TrialBatch
from isreplay.errors import EstimationError
from isreplay.estimators import MixtureEstimator, ReplayData, WeightSums, mixture_log_density
from isreplay.exact import exact_returns
from isreplay.policies import TabularPolicy
from isreplay.simulate import run_trials
from isreplay.worlds import finite_model, make_env

from helpers import random_trials

NORMALIZED, UNNORMALIZED = MixtureEstimator(normalized=True), MixtureEstimator(normalized=False)


def leftright(p_left_0: float, p_left_1: float) -> TabularPolicy:
    return TabularPolicy([[p_left_0, 1 - p_left_0], [p_left_1, 1 - p_left_1]])


def gather(env, behaviours, n_each, seed=0) -> ReplayData:
    trials, index = [], []
    for j, b in enumerate(behaviours):
        ts = run_trials(env, b, n_each, seed=seed + 1000 * j)
        trials += ts
        index += [j] * len(ts)
    batch = TrialBatch.from_trials(trials, env.action_space.n, env.observation_space.n, ("reward",))
    return ReplayData(batch, list(behaviours), np.array(index))


def test_on_policy_both_estimators_equal_mean_return_and_ess_is_n():
    """One behaviour policy equal to the target: every weight is 1 (eqs. 2.1, 2.2)."""
    env = make_env("isreplay/LeftRight-v0")
    pol = leftright(0.3, 0.7)
    data = gather(env, [pol], 50)
    mean = data.batch.returns[:, 0].mean()
    for est in (NORMALIZED, UNNORMALIZED):
        e = est.estimate(pol, data).sources["reward"]
        assert e.value == pytest.approx(mean, rel=1e-12)
        assert e.ess == pytest.approx(50, rel=1e-12)
        assert e.sum_sq_weights == pytest.approx(1 / 50, rel=1e-12)


def test_normalized_estimate_lies_within_its_error_of_the_exact_value():
    """Data from four behaviour policies; target elsewhere; eq. 2.2 vs the exact return."""
    env = make_env("isreplay/LeftRight-v0")
    behaviours = [leftright(*p) for p in [(0.2, 0.9), (0.5, 0.5), (0.6, 0.95), (0.35, 0.6)]]
    data = gather(env, behaviours, 150, seed=7)
    model = finite_model(env)
    for target in (leftright(0.41, 0.97), leftright(0.3, 0.8)):
        truth = exact_returns(model, target)[0]
        e = NORMALIZED.estimate(target, data).sources["reward"]
        assert e.stderr > 0
        assert abs(e.value - truth) <= 4 * e.stderr, (e.value, truth, e.stderr)
        u = UNNORMALIZED.estimate(target, data).sources["reward"]
        assert abs(u.value - truth) <= 4 * u.stderr, (u.value, truth, u.stderr)


def _histories(model, horizon):
    """Every action sequence of a deterministic world with its observations and rewards."""
    start = int(np.argmax(model.initial))
    for actions in itertools.product(range(model.transitions.shape[1]), repeat=horizon):
        s, obs, rew = start, [], []
        for a in actions:
            obs.append(int(np.argmax(model.observations[s])))
            s2 = int(np.argmax(model.transitions[s, a]))
            rew.append(model.rewards[s, a, s2])
            s = s2
        yield Trial(np.array(obs), np.array(actions), np.array(rew))


def test_unnormalized_estimator_is_exactly_unbiased_by_enumeration():
    """Thesis eq. 2.1 is unbiased: enumerate every pair of histories in a 4-step left-right
    world, one from each of two behaviour policies, run the estimator on each data set
    and weight it by its probability; the expectation equals the exact return."""
    env = make_env("isreplay/LeftRight-v0", {"horizon": 4})
    model = finite_model(env)
    assert np.all(model.transitions.max(axis=2) == 1)  # deterministic, so histories = action sequences
    hs = list(_histories(model, 4))
    behaviours = [leftright(0.3, 0.6), leftright(0.8, 0.25)]
    target = leftright(0.45, 0.9)
    single = TrialBatch.from_trials(hs, 2, 2, ("reward",))
    probs = np.exp(np.stack([b.log_likelihood(single) for b in behaviours]))  # [2, H]
    assert probs.sum(axis=1) == pytest.approx([1.0, 1.0])
    expectation = 0.0
    for i, j in itertools.product(range(len(hs)), repeat=2):
        batch = TrialBatch.from_trials([hs[i], hs[j]], 2, 2, ("reward",))
        data = ReplayData(batch, behaviours, np.array([0, 1]))
        expectation += probs[0, i] * probs[1, j] * UNNORMALIZED.estimate(target, data).value()
    assert expectation == pytest.approx(exact_returns(model, target)[0], abs=1e-12)


def test_no_underflow_for_10000_step_trials():
    """log A of a 10,000-step trial is about -6931: weights must come out in log space."""
    rng = np.random.default_rng(3)
    trials = [Trial(rng.integers(0, 2, 10_000), rng.integers(0, 2, 10_000), rng.integers(0, 2, (10_000, 1)).astype(float)) for _ in range(5)]
    batch = TrialBatch.from_trials(trials, 2, 2)
    b1, b2 = leftright(0.5, 0.5), leftright(0.45, 0.55)
    data = ReplayData(batch, [b1, b2], np.array([0, 0, 1, 1, 1]))
    assert np.all(np.isfinite(data.log_density)) and data.log_density.max() < -6000
    for target in (b1, leftright(0.4, 0.6)):
        for est in (NORMALIZED, UNNORMALIZED):
            e = est.estimate(target, data).sources["reward"]
            assert np.isfinite(e.value) and np.isfinite(e.ess) and e.ess >= 1 - 1e-9
    on = NORMALIZED.estimate(b1, ReplayData(batch, [b1], np.zeros(5, int))).value()
    assert on == pytest.approx(batch.returns.mean())


def _plain_log_density(batch, policies, index):
    """Reference: a loop over (trial, behaviour trial) pairs summing per-step log-probabilities."""
    n = batch.n_trials
    out = np.empty(n)
    for i in range(n):
        t = batch.trial(i)
        terms = [np.log(policies[index[j]].probs[t.observations, t.actions]).sum() for j in range(n)]
        out[i] = logsumexp(terms) - np.log(n)
    return out


def test_vectorised_denominators_equal_a_plain_loop():
    rng = np.random.default_rng(4)
    policies = [TabularPolicy(rng.dirichlet([1, 1, 1], size=4)) for _ in range(7)]
    trials = random_trials(rng, 30, n_obs=4, n_act=3, t_max=20)
    batch = TrialBatch.from_trials(trials, 3, 4)
    index = rng.integers(0, 7, 30)
    for chunk in (1, 3, 1024):
        data = ReplayData(batch, policies, index, chunk_policies=chunk)
        np.testing.assert_allclose(data.log_density, _plain_log_density(batch, policies, index), rtol=1e-12)


@settings(max_examples=60, deadline=None)
@given(
    st.lists(st.floats(-800, 50), min_size=1, max_size=40),
    st.integers(1, 39),
)
def test_weight_sums_combine_across_chunks_exactly(log_w, cut):
    """Per-chunk (max log-weight, scaled sums) combine to the one-pass result."""
    lw = np.array(log_w)
    rng = np.random.default_rng(len(log_w))
    returns = rng.normal(size=(len(lw), 2))
    whole = WeightSums.from_log_weights(lw, returns)
    cut = min(cut, len(lw))
    parts = WeightSums.from_log_weights(lw[:cut], returns[:cut]).combine(WeightSums.from_log_weights(lw[cut:], returns[cut:]))
    np.testing.assert_allclose(parts.normalized(), whole.normalized(), rtol=1e-10, atol=1e-12)
    np.testing.assert_allclose(parts.ess(), whole.ess(), rtol=1e-10)
    w = np.exp(lw - lw.max())
    np.testing.assert_allclose(whole.normalized(), w @ returns / w.sum(), rtol=1e-10, atol=1e-12)
    np.testing.assert_allclose(whole.sum_sq_normalized(), np.sum((w / w.sum()) ** 2), rtol=1e-10)


@settings(max_examples=40, deadline=None)
@given(st.integers(1, 30), st.integers(1, 6), st.integers(0, 2**31 - 1))
def test_column_sums_equal_the_one_column_sums(n, n_policies, seed):
    """WeightSums.from_log_weight_columns (all target policies at once, as the bounded
    search scores every stored policy) gives each column's from_log_weights: columns of
    -inf (a target that cannot produce any trial) stay degenerate, a NaN stays NaN."""
    rng = np.random.default_rng(seed)
    lw = rng.uniform(-800, 50, size=(n, n_policies))
    lw[rng.random(lw.shape) < 0.2] = -np.inf
    lw[:, 0] = -np.inf
    if n_policies > 2:
        lw[0, 2] = np.nan
    returns = rng.normal(size=(n, 2)) * 10
    for j, col in enumerate(WeightSums.from_log_weight_columns(lw, returns)):
        one = WeightSums.from_log_weights(lw[:, j], returns)
        assert col.degenerate == one.degenerate and col.n == one.n
        for f in ("m", "s0", "s1", "s2", "s2r", "s2rr", "s1abs"):
            np.testing.assert_allclose(getattr(col, f), getattr(one, f), rtol=1e-12, atol=0, equal_nan=True)


def test_estimate_in_small_trial_chunks_equals_one_pass():
    env = make_env("isreplay/LeftRight-v0")
    data = gather(env, [leftright(0.2, 0.9), leftright(0.6, 0.4)], 40, seed=11)
    target = leftright(0.35, 0.8)
    for normalized in (True, False):
        a = MixtureEstimator(normalized, chunk_trials=7).estimate(target, data).sources["reward"]
        b = MixtureEstimator(normalized).estimate(target, data).sources["reward"]
        assert a.value == pytest.approx(b.value, rel=1e-12)
        assert a.stderr == pytest.approx(b.stderr, rel=1e-9)
        assert a.ess == pytest.approx(b.ess, rel=1e-12)


def test_mixture_density_formula():
    ll = np.log(np.array([[0.1, 0.3], [0.2, 0.05]]))
    got = mixture_log_density(ll, np.array([2, 1]))
    np.testing.assert_allclose(np.exp(got), [(2 * 0.1 + 0.3) / 3, (2 * 0.2 + 0.05) / 3])


def test_trials_known_only_by_logged_propensities_get_per_trial_weights():
    rng = np.random.default_rng(5)
    trials = random_trials(rng, 6, t_max=8)
    batch = TrialBatch.from_trials(trials, 2, 2)
    spec = leftright(0.5, 0.5)
    logged_pol = leftright(0.7, 0.2)
    logged = np.full(6, np.nan)
    logged[3:] = logged_pol.log_likelihood(batch.subset(np.arange(3, 6)))
    data = ReplayData(batch, [spec, None], np.array([0, 0, 0, 1, 1, 1]), logged)
    target = leftright(0.6, 0.3)
    est = UNNORMALIZED.estimate(target, data)
    assert est.n_propensity_trials == 3
    assert "per-trial weights" in " ".join(est.to_dict()["notes"])
    lt = target.log_likelihood(batch)
    w = np.concatenate([np.exp(lt[:3] - spec.log_likelihood(batch.subset(np.arange(3)))), np.exp(lt[3:] - logged[3:])])
    assert est.value() == pytest.approx(np.mean(w * batch.returns[:, 0]), rel=1e-12)


def test_support_violation_is_reported():
    rng = np.random.default_rng(6)
    batch = TrialBatch.from_trials([Trial(np.array([0, 1]), np.array([0, 0]), np.zeros((2, 1)))], 2, 2)
    behaviour = TabularPolicy([[0.5, 0.5], [1.0, 0.0]])
    data = ReplayData(batch, [behaviour], np.array([0]))
    est = NORMALIZED.estimate(leftright(0.5, 0.5), data)
    assert est.support_violations == ("observation 1, action 1",)
    assert NORMALIZED.estimate(leftright(0.5, 1.0), data).support_violations == ()
    del rng


def test_trial_impossible_under_its_own_behaviour_policy_is_an_error():
    batch = TrialBatch.from_trials([Trial(np.array([1]), np.array([1]), np.zeros((1, 1)))], 2, 2)
    data = ReplayData(batch, [TabularPolicy([[0.5, 0.5], [1.0, 0.0]])], np.array([0]))
    with pytest.raises(EstimationError, match="probability zero"):
        NORMALIZED.estimate(leftright(0.5, 0.5), data)
