"""Issue 12, items 1, 2, 6 (estimator part) and 7: no silent wrong numbers from the estimator.

Each test builds its bad input from scratch and checks the exact failure mode: the
support violation named, against the exact value the biased estimate misses; null
(never NaN) for an undefined estimate; an error for a non-finite return; a note when
the estimate rests on a handful of trials.
"""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import numpy as np
import pytest

from isreplay import api
from isreplay.data import Trial, TrialBatch
from isreplay.errors import EstimationError
from isreplay.estimators import (
    Estimate,
    MixtureEstimator,
    ReplayData,
    SourceEstimate,
    check_support,
    estimate_value_and_grad,
)
from isreplay.policies import BoltzmannPolicy, FSCPolicy, MixturePolicy, TabularPolicy, policy_from_spec
from isreplay.policies.base import controller_union_support
from isreplay.store import Store

ROOT = Path(__file__).resolve().parents[2]
LEFTRIGHT = "isreplay/LeftRight-v0"
NORMALIZED = MixtureEstimator(normalized=True)
#: the behaviour of the issue's repros: always "left" after observation 0
BEHAVIOUR = TabularPolicy([[1.0, 0.0], [0.5, 0.5]])
BOLTZMANN_SPEC = {"class": "boltzmann", "weights": [0.1, 0.2, 0.3, 0.4], "features": "onehot:2:2"}


@pytest.fixture(scope="module")
def leftright_store(tmp_path_factory) -> Path:
    """200 LeftRight trials of the behaviour [[1, 0], [0.5, 0.5]] (seed 0), as in the issue."""
    path = tmp_path_factory.mktemp("h1") / "store"
    api.simulate_to_store(LEFTRIGHT, BEHAVIOUR, 200, path, seed=0)
    return path


def _copy(store: Path, tmp_path: Path) -> Path:
    dst = tmp_path / "store"
    shutil.copytree(store, dst)
    return dst


def _batch(trials: list[Trial], n_obs: int | None = 2, n_act: int = 2) -> TrialBatch:
    return TrialBatch.from_trials(trials, n_act, n_obs, ("reward",))


def _trial(obs, act, rewards=None) -> Trial:
    obs, act = np.asarray(obs), np.asarray(act)
    r = np.ones((len(act), 1)) if rewards is None else np.asarray(rewards, float).reshape(-1, 1)
    return Trial(obs, act, r)


# --------------------------------------------------------------------------- item 1
def test_boltzmann_target_is_checked_for_support(leftright_store):
    """Repro: the estimate 2.0 (ESS 200) misses the exact 28.10; the violation is named."""
    target = policy_from_spec(BOLTZMANN_SPEC)
    est = api.estimate_from_store(leftright_store, target)
    exact = api.exact_for_env(LEFTRIGHT, target)["sources"]["reward"]["value"]
    assert exact == pytest.approx(28.10, abs=0.01)
    assert est.value() == pytest.approx(2.0)  # biased: no trial ever goes right at observation 0
    assert est.support_violations == ("observation 0, action 1",)
    d = est.to_dict()
    assert d["support_violations"] == ["observation 0, action 1"]
    assert any("support violation at observation 0, action 1" in n and "biased" in n for n in d["notes"])


def test_mixture_with_a_boltzmann_component_is_checked(leftright_store):
    """A mixture's support is its components' of positive weight; a weight-0 one takes nothing."""
    data = Store.open(leftright_store).load()
    boltz = policy_from_spec(BOLTZMANN_SPEC)
    assert NORMALIZED.estimate(MixturePolicy([BEHAVIOUR, boltz], [0.9, 0.1]), data).support_violations == (
        "observation 0, action 1",
    )
    assert NORMALIZED.estimate(MixturePolicy([BEHAVIOUR, boltz], [1.0, 0.0]), data).support_violations == ()


def _fsc(reachable: bool, move_at: int | None = None) -> FSCPolicy:
    """Action 1 only in memory 1; memory 1 reachable (from memory 0) or not.

    ``move_at``: the only observation at which memory 0 can move to memory 1.
    """
    ap = np.zeros((2, 2, 2))
    ap[:, 0] = [1.0, 0.0]  # memory 0: always action 0
    ap[:, 1] = [0.0, 1.0]  # memory 1: always action 1
    pm = np.tile(np.eye(2), (2, 1, 1))  # memory never moves
    if reachable:
        for x in range(2) if move_at is None else [move_at]:
            pm[x, 0] = [0.5, 0.5]
    return FSCPolicy(ap, pm, [1.0, 0.0])


def test_fsc_support_counts_only_reachable_memory_states(leftright_store):
    """Target: an action possible only in a memory state the controller can never reach is no
    violation; once that state is reachable, it is (and the estimate is then biased)."""
    data = Store.open(leftright_store).load()
    env_exact = api.exact_for_env
    unreachable, reachable = _fsc(False), _fsc(True)
    est = NORMALIZED.estimate(unreachable, data)
    assert est.support_violations == ()
    # the unreachable controller always goes left, as the behaviour does at observation 0
    assert env_exact(LEFTRIGHT, unreachable)["sources"]["reward"]["value"] == pytest.approx(
        env_exact(LEFTRIGHT, TabularPolicy([[1.0, 0.0], [1.0, 0.0]]))["sources"]["reward"]["value"]
    )
    assert NORMALIZED.estimate(reachable, data).support_violations == ("observation 0, action 1",)


def test_fsc_reachability_uses_only_the_observations_the_data_visits():
    """Memory 1 is reachable only through observation 1; data that never sees observation 1
    cannot put the controller there: as target and as behaviour."""
    only_obs0 = _batch([_trial([0, 0, 0], [0, 0, 0]), _trial([0, 0], [0, 0])])
    both = _batch([_trial([0, 1, 0], [0, 0, 0]), _trial([0, 0], [0, 0])])
    left = TabularPolicy([[1.0, 0.0], [1.0, 0.0]])
    via_obs1 = _fsc(True, move_at=1)
    assert check_support(via_obs1, ReplayData(only_obs0, [left], np.zeros(2, int)))[0] == ()
    assert check_support(via_obs1, ReplayData(both, [left], np.zeros(2, int)))[0] == (
        "observation 0, action 1",
        "observation 1, action 1",
    )
    # as behaviour: covers action 1 only where memory 1 is reachable
    uniform = TabularPolicy.uniform(2, 2)
    assert check_support(uniform, ReplayData(only_obs0, [via_obs1], np.zeros(2, int)))[0] == (
        "observation 0, action 1",
    )
    assert check_support(uniform, ReplayData(both, [via_obs1], np.zeros(2, int)))[0] == ()


def test_controller_union_support_equals_a_plain_loop():
    """The stacked, blocked computation equals per-policy reachability by graph search."""
    rng = np.random.default_rng(3)
    p_n, x_n, m_n, a_n = 40, 5, 3, 4

    def sparse(shape):
        v = rng.random(shape) * (rng.random(shape) < 0.35)
        v[..., 0] += (v.sum(axis=-1) == 0)  # keep every row a distribution
        return v / v.sum(axis=-1, keepdims=True)

    ap, pm, p0 = sparse((p_n, x_n, m_n, a_n)), sparse((p_n, x_n, m_n, m_n)), sparse((p_n, m_n))
    obs = np.array([0, 2, 3])
    want = np.zeros((len(obs), a_n), bool)
    for p in range(p_n):
        reach, frontier = set(np.flatnonzero(p0[p])), list(np.flatnonzero(p0[p]))
        while frontier:
            m = frontier.pop()
            for x in obs:
                for m2 in np.flatnonzero(pm[p, x, m]):
                    if m2 not in reach:
                        reach.add(m2)
                        frontier.append(m2)
        for i, x in enumerate(obs):
            for m in reach:
                want[i] |= ap[p, x, m] > 0
    np.testing.assert_array_equal(controller_union_support(ap, pm, p0, obs), want)
    import isreplay.policies.base as base

    small = base.SUPPORT_BLOCK_ELEMENTS
    try:
        base.SUPPORT_BLOCK_ELEMENTS = 50  # one policy per block
        np.testing.assert_array_equal(controller_union_support(ap, pm, p0, obs), want)
    finally:
        base.SUPPORT_BLOCK_ELEMENTS = small


def test_continuous_observations_boltzmann_behaviours_have_full_support():
    """Robot-style (x, y) observations: a Boltzmann behaviour covers every action, so no
    target violates support and no distinct observation rows are computed."""
    rng = np.random.default_rng(0)
    trials = [Trial(rng.random((5, 2)), rng.integers(0, 3, 5), np.ones((5, 1))) for _ in range(6)]
    batch = _batch(trials, n_obs=None, n_act=3)
    behaviour = BoltzmannPolicy.random("robot", rng)
    # trials known only by logged propensities cannot be checked: said in notes
    logged = ReplayData(batch, [None], np.zeros(6, int), np.full(6, -5.0))
    notes = NORMALIZED.estimate(behaviour, logged).to_dict()["notes"]
    assert any("support not checked for the 6 trial(s) known only by logged propensities" in n for n in notes)
    data = ReplayData(batch, [behaviour], np.zeros(6, int))
    est = NORMALIZED.estimate(BoltzmannPolicy.random("robot", rng), data)
    assert est.support_violations == () and not any("support" in n for n in est.to_dict()["notes"])
    assert data.coverage.covered is None


# --------------------------------------------------------------------------- item 2
def test_policy_rows_without_trials_are_not_behaviour_policies(leftright_store, tmp_path):
    """Repro: an orphan uniform policy row hid the violation (estimate 2.0, exact 39.0)."""
    store = _copy(leftright_store, tmp_path)
    before = api.estimate_from_store(store, TabularPolicy.uniform(2, 2))
    Store.open(store).add_policy(TabularPolicy.uniform(2, 2))
    est = api.estimate_from_store(store, TabularPolicy.uniform(2, 2))
    assert api.exact_for_env(LEFTRIGHT, TabularPolicy.uniform(2, 2))["sources"]["reward"]["value"] == pytest.approx(
        39.0, abs=0.01
    )
    assert est.value() == pytest.approx(2.0)
    assert est.support_violations == ("observation 0, action 1",)
    # the mixture denominators ignore the orphan row too: the same weights as without it
    assert est.sources == before.sources
    data = Store.open(store).load()
    assert len(data.policies) == 2 and list(data.behaviour_indices) == [int(np.unique(data.policy_index)[0])]


# --------------------------------------------------------------------------- item 6
def test_every_weight_zero_gives_null_values_a_reason_and_strict_json():
    """A target that cannot produce any logged trial: the estimate is undefined (0/0)."""
    batch = _batch([_trial([0, 1], [0, 1]), _trial([0], [0])])
    data = ReplayData(batch, [BEHAVIOUR], np.zeros(2, int))
    est = NORMALIZED.estimate(TabularPolicy([[0.0, 1.0], [0.5, 0.5]]), data)
    assert est.degenerate
    d = est.to_dict()
    src = d["sources"]["reward"]
    assert src["value"] is None and src["stderr"] is None and src["sum_sq_weights"] is None
    assert src["max_weight_share"] is None and src["ess"] == 0.0
    assert any("every importance weight is zero" in n and "null" in n for n in d["notes"])
    text = json.dumps(d, allow_nan=False)  # no NaN, no Infinity
    assert "NaN" not in text and "Infinity" not in text
    # the unnormalised estimator is flagged the same way
    un = MixtureEstimator(normalized=False).estimate(TabularPolicy([[0.0, 1.0], [0.5, 0.5]]), data)
    assert un.degenerate and json.dumps(un.to_dict(), allow_nan=False)


def test_a_non_finite_return_is_an_error_not_a_nan_estimate():
    batch = _batch([_trial([0, 1], [0, 1], [1.0, np.inf]), _trial([0], [0])])
    data = ReplayData(batch, [BEHAVIOUR], np.zeros(2, int), trial_ids=["t-inf", "t-good"])
    with pytest.raises(EstimationError, match=r"trial t-inf has a non-finite return \(inf\) for source 'reward'"):
        NORMALIZED.estimate(TabularPolicy.uniform(2, 2), data)
    with pytest.raises(EstimationError, match="non-finite return"):
        MixtureEstimator(normalized=False).weight_sums(BEHAVIOUR, data)
    with pytest.raises(EstimationError, match="non-finite return"):  # the gradient path of search
        estimate_value_and_grad(BEHAVIOUR, data)
    nan = _batch([_trial([0], [0], [np.nan])])
    with pytest.raises(EstimationError, match=r"trial 0 has a non-finite return \(nan\)"):
        NORMALIZED.estimate(BEHAVIOUR, ReplayData(nan, [BEHAVIOUR], np.zeros(1, int)))


# --------------------------------------------------------------------------- item 7
def test_low_ess_is_said_out_loud_on_the_bundled_store(tmp_path):
    """data/leftright-store with data/target.json: ESS 8.07 < 10 gives the note."""
    store = _copy(ROOT / "data" / "leftright-store", tmp_path)
    est = api.estimate_from_store(store, ROOT / "data" / "target.json")
    s = est.sources["reward"]
    assert s.ess == pytest.approx(8.07, abs=0.01)
    assert s.max_weight_share == pytest.approx(0.217, abs=1e-3)
    notes = est.to_dict()["notes"]
    assert notes == [
        "low effective sample size: the estimate rests on a handful of trials (ESS 8.07 of 120 trials; "
        "the largest weight carries 21.7% of the total; rule: ESS < 10; "
        f"the weighted returns of reward rest on ESS {s.return_ess:.3g} < 10)"
    ]
    assert s.return_ess == pytest.approx(7.55, abs=0.01)


def test_low_ess_note_absent_on_a_healthy_estimate(leftright_store):
    est = api.estimate_from_store(leftright_store, BEHAVIOUR)  # on-policy: every weight 1
    assert est.sources["reward"].ess == pytest.approx(200)
    assert est.sources["reward"].max_weight_share == pytest.approx(1 / 200)
    assert est.low_ess_rules() == () and est.to_dict()["notes"] == []


def test_one_trial_carrying_the_weight_is_flagged():
    """A crafted store: 30 trials that go left, one that goes right; a target that goes right."""
    trials = [_trial([0, 1], [0, 0], [0.0, 1.0]) for _ in range(30)] + [_trial([0, 1], [1, 1], [0.0, 9.0])]
    data = ReplayData(_batch(trials), [TabularPolicy([[0.97, 0.03], [0.97, 0.03]])], np.zeros(31, int))
    est = NORMALIZED.estimate(TabularPolicy([[0.05, 0.95], [0.05, 0.95]]), data)
    s = est.sources["reward"]
    assert s.max_weight_share > 0.5 and s.ess < 10
    assert est.low_ess_rules() == ("ESS < 10", "one trial carries more than 50% of the weight",
                                   f"the weighted returns of reward rest on ESS {s.return_ess:.3g} < 10")
    (note,) = est.to_dict()["notes"]
    assert note.startswith("low effective sample size: the estimate rests on a handful of trials (ESS ")
    assert f"the largest weight carries {s.max_weight_share:.1%} of the total" in note


def test_low_ess_rules_each_fire_alone():
    def est(n, ess, share):
        return Estimate("normalized", n, {"reward": SourceEstimate(1.0, 0.1, ess, 1 / ess, share)})

    assert est(100, 50.0, 0.05).low_ess_rules() == ()
    assert est(100, 9.5, 0.2).low_ess_rules() == ("ESS < 10",)
    assert est(5000, 40.0, 0.05).low_ess_rules() == ("ESS < 1% of the 5000 trials",)
    assert est(100, 12.0, 0.6).low_ess_rules() == ("one trial carries more than 50% of the weight",)


def test_return_weighted_ess_flags_returns_carried_by_a_few_trials():
    """Weights spread over 100 trials (ESS 100), but only 3 returns are non-zero: the
    estimate's numerator Σ w R rests on those 3, and the note says so (FrozenLake-like)."""
    trials = [_trial([0, 1], [0, 0], [0.0, 1.0 if i < 3 else 0.0]) for i in range(100)]
    data = ReplayData(_batch(trials), [TabularPolicy.uniform(2, 2)], np.zeros(100, int))
    est = NORMALIZED.estimate(TabularPolicy.uniform(2, 2), data)  # on-policy: every weight 1
    s = est.sources["reward"]
    assert s.ess == pytest.approx(100) and s.return_ess == pytest.approx(3.0)
    assert est.low_ess_rules() == ("the weighted returns of reward rest on ESS 3 < 10",)
    w = np.ones(100)
    r = data.batch.returns[:, 0]
    assert s.return_ess == pytest.approx((w @ np.abs(r)) ** 2 / ((w * r) ** 2).sum())
    chunked = MixtureEstimator(chunk_trials=7).weight_sums(TabularPolicy.uniform(2, 2), data).return_ess()
    assert chunked[0] == pytest.approx(3.0, rel=1e-12)


def test_max_weight_share_survives_chunking():
    """max w̃ = 1/s0 from the scaled sums, equal whole or in chunks (and to the direct value)."""
    rng = np.random.default_rng(1)
    trials = [_trial(rng.integers(0, 2, 4), rng.integers(0, 2, 4)) for _ in range(50)]
    data = ReplayData(_batch(trials), [TabularPolicy.uniform(2, 2)], np.zeros(50, int))
    target = TabularPolicy([[0.9, 0.1], [0.2, 0.8]])
    w = np.exp(NORMALIZED.log_weights(target, data))
    whole = NORMALIZED.weight_sums(target, data).max_weight_share()
    chunked = MixtureEstimator(chunk_trials=7).weight_sums(target, data).max_weight_share()
    assert whole == pytest.approx(w.max() / w.sum(), rel=1e-12)
    assert chunked == pytest.approx(whole, rel=1e-12)
