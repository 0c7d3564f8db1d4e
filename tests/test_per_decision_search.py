"""The greedy search on the per-decision normalised estimate (issue 13): its gradient,
the one-pass controller gradient, and what ``learn`` does with it by default."""

from __future__ import annotations

import numpy as np
import pytest

from isreplay.data import TrialBatch
from isreplay.estimators import ReplayData
from isreplay.learn import PER_DECISION, learn
from isreplay.per_decision import PerDecisionEstimator
from isreplay.policies import BoltzmannPolicy, FSCPolicy, TabularPolicy, get_feature_map
from isreplay.search import (EstimateObjective, optimize_policy, per_decision_applies, prefix_batch,
                             prefix_weighted_grad, project_directions)
from isreplay.simulate import run_trial
from isreplay.worlds import make_env

TIGER = "isreplay/Tiger-v0"


def _ragged_data(make, n_policies=3, n_trials=9, seed=1):
    """Tiger trials under random policies, cut to lengths 10, 7, 4, ... (ended trials)."""
    rng = np.random.default_rng(seed)
    env = make_env(TIGER)
    pols = [make(rng) for _ in range(n_policies)]
    trials = [run_trial(env, pols[k % n_policies], rng, seed=k) for k in range(n_trials)]
    b = TrialBatch.from_trials(trials, 3, 3)
    keep, off = [], [0]
    for i in range(b.n_trials):
        n = int(b.lengths[i]) - (i % 3) * 3
        keep += list(range(b.offsets[i], b.offsets[i] + n))
        off.append(off[-1] + n)
    keep = np.array(keep)
    cut = TrialBatch(b.observations[keep], b.actions[keep], b.rewards[keep], np.array(off), 3, 3, b.sources)
    return ReplayData(cut, pols, np.arange(n_trials) % n_policies), rng


def _fsc(rng):
    return FSCPolicy.random(3, 3, 2, rng)


def _tab(rng):
    return TabularPolicy.random(3, 3, rng)


def test_prefix_batch_holds_every_prefix_in_step_order():
    b = TrialBatch(np.array([0, 1, 2, 0, 1]), np.array([0, 1, 0, 1, 1]), np.arange(5.0)[:, None],
                   np.array([0, 3, 5]), 2, 3)
    pb = prefix_batch(b)
    assert pb.lengths.tolist() == [1, 2, 3, 1, 2]
    assert pb.actions.tolist() == [0, 0, 1, 0, 1, 0, 1, 1, 1]


@pytest.mark.parametrize("make", [_fsc, _tab], ids=["fsc", "tabular"])
def test_one_pass_prefix_gradient_equals_every_prefix_as_a_trial(make):
    """Σ_i Σ_t c_{i,t} ∂ log A_t/∂θ: the controller's single backward pass (and the
    reactive per-step sums) equal the gradients of every prefix taken as a trial."""
    data, rng = _ragged_data(make)
    target = make(rng)
    coef = rng.normal(size=data.batch.n_steps_total)
    _, g = target.log_likelihood_grad(prefix_batch(data.batch))
    np.testing.assert_allclose(prefix_weighted_grad(target, data, coef), coef @ g, rtol=1e-10, atol=1e-10)


@pytest.mark.parametrize("make", [_fsc, _tab], ids=["fsc", "tabular"])
def test_per_decision_objective_value_and_gradient(make):
    """The objective is the per-decision normalised estimate; its gradient matches central
    differences along a feasible direction (ended trials included)."""
    data, rng = _ragged_data(make)
    target = make(rng)
    obj = EstimateObjective(data, target, 0, True, None, per_decision=True)
    f, g = obj(target.params, True)
    assert f == pytest.approx(PerDecisionEstimator(True).estimate(target, data).sources["reward"].value, rel=1e-12)
    assert obj(target.params, False)[0] == pytest.approx(f, rel=1e-12)
    d = project_directions(rng.normal(size=target.n_params), np.zeros(target.n_params, bool),
                           target.constraints(1e-3))
    eps = 1e-6
    fd = (obj(target.params + eps * d, False)[0] - obj(target.params - eps * d, False)[0]) / (2 * eps)
    assert g @ d == pytest.approx(fd, rel=1e-5)


def test_boltzmann_prefix_gradient_per_step_path():
    env = make_env("isreplay/LeftRightFull-v0")
    fmap = get_feature_map(env.unwrapped.default_features)
    rng = np.random.default_rng(3)
    pols = [BoltzmannPolicy.random(fmap, rng) for _ in range(2)]
    trials = [run_trial(env, pols[k % 2], rng, seed=k) for k in range(4)]
    data = ReplayData(TrialBatch.from_trials(trials, 2, 8), pols, np.arange(4) % 2)
    target = BoltzmannPolicy.random(fmap, rng)
    coef = rng.normal(size=data.batch.n_steps_total)
    _, g = target.log_likelihood_grad(prefix_batch(data.batch))
    np.testing.assert_allclose(prefix_weighted_grad(target, data, coef), coef @ g, rtol=1e-9, atol=1e-9)


def test_search_on_the_per_decision_estimate_climbs_it():
    data, rng = _ragged_data(_fsc, n_trials=12)
    start = _fsc(rng)
    res = optimize_policy(data, start, start=start, per_decision=True)
    pde = PerDecisionEstimator(True)
    assert res.estimate.estimator == pde.name
    v0 = pde.estimate(start, data).sources["reward"].value
    assert res.estimate.sources["reward"].value == pytest.approx(res.objective)
    assert res.objective > v0 + 1.0


def test_per_decision_applies_only_with_every_behaviour_spec():
    data, _ = _ragged_data(_tab)
    assert PER_DECISION is True
    assert per_decision_applies(data, TabularPolicy.uniform(3, 3))
    # a store of logged propensities only: the whole-history estimate stays
    logged = ReplayData(data.batch, [None], np.zeros(data.n_trials, dtype=int), np.full(data.n_trials, -3.0))
    assert logged.propensity_trials.all()
    assert not per_decision_applies(logged, TabularPolicy.uniform(3, 3))


def test_learn_on_left_right_seed_9_reaches_the_optimum_by_default(tmp_path):
    """Issue 13 item 3: ``learn isreplay/LeftRight-v0 --policy-class tabular --trials 10
    --seed 9 --out`` wrote a policy worth 58.64 exactly on the whole-history estimate
    (below 95 % of 70.093; seed 0: 64.36); the per-decision default writes one worth 70.02."""
    from isreplay.api import learn_in_env
    from isreplay.exact import exact_returns
    from isreplay.worlds import finite_model

    model = finite_model(make_env("isreplay/LeftRight-v0"))
    res, _ = learn_in_env("isreplay/LeftRight-v0", tmp_path / "a", "tabular", 10, seed=SEED_LR)
    assert float(exact_returns(model, res.best)[0]) >= 0.95 * 70.093
    old = _whole_history(tmp_path / "b", SEED_LR)
    assert float(exact_returns(model, old.best)[0]) < 0.95 * 70.093


SEED_LR = 9


def _whole_history(path, seed, final_pessimism: float = 0.5):
    """``learn`` as it was before the per-decision default: the whole-history search, and
    the final choice at c = 0.5 (at today's c = 1 the whole-history run of seed 9 also
    ends at the optimum)."""
    import isreplay.learn as L
    from isreplay.api import learn_in_env

    kd = L.learn.__kwdefaults__
    saved = kd["per_decision"], kd["final_pessimism"]
    kd["per_decision"], kd["final_pessimism"] = False, final_pessimism
    try:
        res, _ = learn_in_env("isreplay/LeftRight-v0", path, "tabular", 10, seed=seed)
    finally:
        kd["per_decision"], kd["final_pessimism"] = saved
    return res


def test_value_only_path_equals_the_estimator():
    """The line search's value-only path gives the estimator's value and worst-step Σ w̃²."""
    from isreplay.per_decision import per_decision_normalized, prefix_log_density
    from isreplay.search import per_decision_normalized_value

    data, rng = _ragged_data(_fsc)
    target = _fsc(rng)
    lw = target.prefix_log_likelihood(data.batch) - prefix_log_density(data)
    full = per_decision_normalized(lw, data.batch.rewards, data.batch.offsets)
    v, ssq = per_decision_normalized_value(lw, data.batch.rewards[:, 0], data.batch.offsets, True)
    assert v == pytest.approx(float(full.value[0]), rel=1e-12)
    assert ssq == pytest.approx(full.sum_sq_weights, rel=1e-12)


def test_terminal_rewards_need_no_per_decision_search():
    """Every trial earning only at its last step: with one length per-decision normalised
    = eq. 2.2 exactly; with several (episodes ending at a goal) the numerators agree and
    eq. 2.2 learned better (FrozenLake, issue 13). The search uses eq. 2.2 there, and the
    per-decision estimate once any trial earns before its end."""
    import numpy as np
    from isreplay.data import TrialBatch
    from isreplay.search import terminal_rewards_only

    def batch(rewards, lengths):
        n = int(sum(lengths))
        offsets = np.concatenate([[0], np.cumsum(lengths)]).astype(np.int64)
        return TrialBatch(np.zeros(n, dtype=np.int64), np.zeros(n, dtype=np.int64),
                          np.asarray(rewards, float).reshape(n, 1), offsets, 2, 1, ("r",))

    assert terminal_rewards_only(batch([0, 0, 5, 0, 0, -1], [3, 3]))
    assert not terminal_rewards_only(batch([0, 1, 5, 0, 0, -1], [3, 3]))  # a reward before the end
    assert terminal_rewards_only(batch([0, 5, 0, 0, 0, -1], [2, 4]))  # lengths differ, rewards at the ends
    assert not terminal_rewards_only(batch([5, 0, 0, 0, 0, -1], [2, 4]))
    assert terminal_rewards_only(batch([0, 0, 0, 1], [0, 2, 2]))  # a trial of no steps
    assert not terminal_rewards_only(batch([], []))


def test_learn_switches_to_the_per_decision_search_once_a_trial_earns_mid_way(tmp_path, monkeypatch):
    """The estimate is chosen on each store: eq. 2.2 while every trial earns only at its
    end, per-decision from the first store with a reward before a trial's end on."""
    import isreplay.learn as L
    from isreplay.api import store_info_for_env
    from isreplay.store import Store

    seen = []
    real = L.optimize_policy

    def spy(d, template, **kw):
        seen.append((d.n_trials, kw["per_decision"]))
        return real(d, template, **kw)

    monkeypatch.setattr(L, "optimize_policy", spy)
    env = make_env("FrozenLake-v1")
    store = Store.create(tmp_path / "s", store_info_for_env(env, "FrozenLake-v1", None, None))
    learn(env, store, TabularPolicy.uniform(16, 4), 6, seed=0)
    assert seen and not any(pd for _, pd in seen)  # FrozenLake pays only on arrival
    env = make_env(TIGER)
    store = Store.create(tmp_path / "t", store_info_for_env(env, TIGER, None, None))
    seen.clear()
    learn(env, store, TabularPolicy.uniform(3, 3), 4, seed=0)
    assert seen and all(pd for _, pd in seen)  # listening costs 1 at every step
