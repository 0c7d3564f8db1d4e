"""``learn --explore-floor`` and ``--pessimism`` (issue 13, item 3's options): the
pessimistic objective's value and gradient, the softened policies that are run, and the
CLI's refusals where they do not apply."""

from __future__ import annotations

import json

import numpy as np
import pytest

from isreplay.api import store_info_for_env
from isreplay.cli import main
from isreplay.estimators import MixtureEstimator
from isreplay.learn import learn, soften
from isreplay.per_decision import PerDecisionEstimator, final_log_weights, prefix_log_density
from isreplay.policies import BoltzmannPolicy, FSCPolicy, TabularPolicy, get_feature_map
from isreplay.search import EstimateObjective, optimize_policy, pessimistic_penalty, project_directions
from isreplay.store import Store
from isreplay.worlds import make_env
from tests.test_per_decision_search import _fsc, _ragged_data, _tab


def _sigma(data) -> float:
    return float(data.batch.returns[:, 0].std())


def _sum_sq(log_w: np.ndarray) -> float:
    """Σ w̃² of the normalised weights exp(log_w) / Σ exp(log_w)."""
    w = np.exp(log_w - log_w.max())
    w /= w.sum()
    return float(w @ w)


def test_penalty_is_scale_over_root_ess_of_the_whole_history_weights():
    data, rng = _ragged_data(_tab)
    target = _tab(rng)
    lw = target.log_likelihood(data.batch) - data.log_density
    pen, coef = pessimistic_penalty(lw, data.batch.offsets, 3.0)
    sums = MixtureEstimator(True).weight_sums(target, data)
    assert pen == pytest.approx(3.0 * np.sqrt(sums.sum_sq_normalized()), rel=1e-12)
    # the partials sit at each trial's last step only
    last = data.batch.offsets[1:] - 1
    assert np.count_nonzero(coef) <= data.n_trials and np.all(coef[np.setdiff1d(np.arange(len(coef)), last)] == 0)
    assert pessimistic_penalty(lw, data.batch.offsets, 0.0)[0] == 0.0


@pytest.mark.parametrize("per_decision", [True, False], ids=["per-decision", "eq2.2"])
@pytest.mark.parametrize("make", [_fsc, _tab], ids=["fsc", "tabular"])
def test_pessimistic_objective_value_and_gradient(make, per_decision):
    """R̂ − c·σ̂·√Σw̃²: the value from the estimators, the gradient against central
    differences along a feasible direction (ended trials included)."""
    data, rng = _ragged_data(make)
    target = make(rng)
    c = 0.7
    obj = EstimateObjective(data, target, 0, True, None, per_decision=per_decision, pessimism=c)
    f, g = obj(target.params, True)
    if per_decision:
        value = PerDecisionEstimator(True).estimate(target, data).sources["reward"].value
        lw = final_log_weights(target.prefix_log_likelihood(data.batch) - prefix_log_density(data), data.batch.offsets)
    else:
        value = MixtureEstimator(True).estimate(target, data).sources["reward"].value
        lw = target.log_likelihood(data.batch) - data.log_density
    assert f == pytest.approx(value - c * _sigma(data) * np.sqrt(_sum_sq(lw)), rel=1e-10)
    assert obj(target.params, False)[0] == pytest.approx(f, rel=1e-12)
    d = project_directions(rng.normal(size=target.n_params), np.zeros(target.n_params, bool), target.constraints(1e-3))
    eps = 1e-6
    fd = (obj(target.params + eps * d, False)[0] - obj(target.params - eps * d, False)[0]) / (2 * eps)
    assert g @ d == pytest.approx(fd, rel=1e-5)


@pytest.mark.filterwarnings("ignore::isreplay.search.ConvergenceWarning")
def test_pessimistic_search_trades_estimate_for_support():
    """The pessimistic optimum has a smaller Σw̃² than the plain one, and its objective is
    its estimate less the penalty."""
    data, rng = _ragged_data(_fsc, n_trials=12)
    start = _fsc(rng)
    plain = optimize_policy(data, start, start=start, per_decision=True)
    pess = optimize_policy(data, start, start=start, per_decision=True, pessimism=2.0)
    s_plain = plain.estimate.sources["reward"]
    s_pess = pess.estimate.sources["reward"]
    assert s_pess.value <= s_plain.value + 1e-9
    lw = final_log_weights(pess.policy.prefix_log_likelihood(data.batch) - prefix_log_density(data), data.batch.offsets)
    assert pess.objective == pytest.approx(s_pess.value - 2.0 * _sigma(data) * np.sqrt(_sum_sq(lw)), rel=1e-9)
    lw0 = final_log_weights(plain.policy.prefix_log_likelihood(data.batch) - prefix_log_density(data),
                            data.batch.offsets)
    assert _sum_sq(lw) < _sum_sq(lw0)


def test_soften_mixes_each_distribution_with_the_uniform_one():
    p = TabularPolicy(np.array([[1.0, 0.0, 0.0], [0.2, 0.3, 0.5]]))
    q = soften(p, 0.05)
    np.testing.assert_allclose(q.probs[0], [0.9, 0.05, 0.05])
    np.testing.assert_allclose(q.probs[1], [0.2, 0.3, 0.5])  # a row already at least ε stays
    assert soften(q, 0.05) is q  # already at least ε everywhere
    c = FSCPolicy.random(3, 3, 2, np.random.default_rng(0))
    s = soften(c, 0.1)
    for b0, b1 in s.constraints().blocks:
        assert s.params[b0:b1].min() >= 0.1 - 1e-12 and s.params[b0:b1].sum() == pytest.approx(1.0)
    env = make_env("isreplay/LeftRightFull-v0")
    b = BoltzmannPolicy.random(get_feature_map(env.unwrapped.default_features), np.random.default_rng(1))
    assert soften(b, 0.1) is b


def test_learn_runs_the_softened_greedy_policy(tmp_path, monkeypatch):
    import isreplay.learn as L

    offered = []
    real = L.final_choice

    def spy(data, template, greedy, v, ssq, sampled_values, source, c=L.FINAL_PESSIMISM):
        offered.extend(sampled_values.values())
        return real(data, template, greedy, v, ssq, sampled_values, source, c)

    monkeypatch.setattr(L, "final_choice", spy)
    env = make_env("isreplay/Tiger-v0")
    store = Store.create(tmp_path / "s", store_info_for_env(env, "isreplay/Tiger-v0", None, None))
    template = FSCPolicy.uniform(3, 3, 2)
    init = FSCPolicy.random(3, 3, 2, np.random.default_rng(0))
    res = learn(env, store, template, 8, seed=0, init=init, explore_floor=0.04)
    greedy = [it for it in res.iterations if it.greedy is not None]
    assert len(greedy) == 7  # every trial after the first ran a softened greedy choice
    for it in greedy:
        assert it.policy.params.min() >= 0.04 - 1e-12
        np.testing.assert_allclose(it.policy.params, soften(it.greedy, 0.04).params)
    data = store.load()
    assert all(data.policies[j].params.min() >= 0.04 - 1e-12 for j in data.policy_index[1:])
    # --out keeps the search's floor: it is a greedy choice, not one of the softened policies run
    assert res.best.params.min() == pytest.approx(1e-3)
    assert offered and all(len(e) == 3 and e[0].params.min() < 0.04 for e in offered)


def _cli(capsys, args):
    with pytest.raises(SystemExit) as exc:
        main([str(a) for a in args])
    out = capsys.readouterr()
    return exc.value.code, out.out, out.err


@pytest.mark.parametrize("extra, needle", [
    (["--explore-floor", "0.05", "--learner", "reinforce"], "--explore-floor applies to one-source greedy learning"),
    (["--pessimism", "1", "--explore", "random"], "--pessimism applies to one-source greedy learning"),
    (["--explore-floor", "0.5"], "--explore-floor must lie in (0, 0.5)"),
])
def test_cli_refuses_the_options_where_they_do_not_apply(capsys, tmp_path, extra, needle):
    code, _, err = _cli(capsys, ["learn", "isreplay/Tiger-v0", "--store", str(tmp_path / "s"), "--policy-class", "tabular",
              "--trials", "3", "--seed", "0", *extra])
    assert code == 1, err
    assert needle in err and "Traceback" not in err and len(err.strip().splitlines()) == 1
    assert not (tmp_path / "s").exists()


def test_cli_refuses_them_on_joint_learning(capsys, tmp_path):
    code, _, err = _cli(capsys, ["learn", "isreplay/Cooperate-v0", "--store", str(tmp_path / "s"), "--policy-class", "tabular",
              "--trials", "3", "--joint", "--weights", "0.5,0.5", "--pessimism", "1"])
    assert code == 1 and "--pessimism applies to one-source greedy learning" in err
    assert not (tmp_path / "s").exists()


def test_cli_learn_with_both_options_writes_a_floored_policy(capsys, tmp_path):
    out = tmp_path / "p.json"
    code, stdout, err = _cli(capsys, ["learn", "isreplay/LeftRight-v0", "--store", str(tmp_path / "s"), "--policy-class", "tabular",
              "--trials", "6", "--seed", "0", "--explore-floor", "0.05", "--pessimism", "0.5", "--out", str(out),
              "--json"])
    assert code == 0, err
    d = json.loads(stdout)
    assert d["n_trials"] == 6
    data = Store.open(tmp_path / "s").load()
    assert all(data.policies[j].params.min() >= 0.05 - 1e-12 for j in data.policy_index[1:])
    assert out.exists()


@pytest.mark.parametrize("env, extra, needle", [
    ("isreplay/Tiger-v0", ["--constraint-pessimism", "1"], "--constraint-pessimism applies to bounded search: give a --constraint"),
    ("isreplay/Cooperate-v0", ["--joint", "--weights", "0.5,0.5", "--constraint", "source2>=5", "--constraint-pessimism", "1"],
     "--constraint-pessimism applies to bounded single-source or weighted-sum search (not --method joint)"),
])
def test_cli_refuses_constraint_pessimism_without_a_bounded_search(capsys, tmp_path, env, extra, needle):
    code, _, err = _cli(capsys, ["learn", env, "--store", str(tmp_path / "s"), "--policy-class", "tabular",
                                 "--trials", "3", "--seed", "0", *extra])
    assert code == 1, err
    assert needle in err and "Traceback" not in err and len(err.strip().splitlines()) == 1
    assert not (tmp_path / "s").exists()


def test_cli_optimize_with_constraint_pessimism_meets_the_bound_by_its_lower_value(capsys, tmp_path):
    store, out = tmp_path / "s", tmp_path / "p.json"
    code, _, err = _cli(capsys, ["learn", "isreplay/Cooperate-v0", "--store", str(store), "--policy-class", "tabular",
                                 "--trials", "40", "--seed", "0", "--explore", "random", "--maximize", "source1"])
    assert code == 0, err
    code, stdout, err = _cli(capsys, ["optimize", str(store), "--policy-class", "tabular", "--maximize", "source1",
                                      "--constraint", "source2>=8", "--constraint-pessimism", "1", "--out", str(out),
                                      "--json"])
    assert code == 0, err
    d = json.loads(stdout)
    sigma = float(Store.open(store).load().batch.returns[:, 1].std())
    s2 = d["sources"]["source2"]
    assert d["constraint_pessimism"] == 1.0 and d["feasible"] is True
    assert s2["value"] - sigma * np.sqrt(s2["sum_sq_weights"]) >= 8 - 1e-9
    code, stdout, _ = _cli(capsys, ["optimize", str(store), "--policy-class", "tabular", "--maximize", "source1",
                                    "--constraint", "source2>=8", "--out", str(out), "--json"])
    p2 = json.loads(stdout)["sources"]["source2"]  # without it the search sits on the bound by the estimate alone
    assert code == 0 and p2["value"] - sigma * np.sqrt(p2["sum_sq_weights"]) < 8


def test_learn_reports_the_support_of_the_policy_it_writes(capsys, tmp_path):
    """A greedy choice can rest on one lucky trial (the tiger, seed 2, 100 trials: estimate
    +39 at ESS 2.5 for a controller exactly worth −220). ``learn`` reports the written
    policy's effective sample size (1/Σw̃², eq. 2.2's weights on the final store) and the
    estimator's low-ESS note, in the text and in --json; REINFORCE, which chooses by no
    estimate, reports null."""
    store = tmp_path / "s"
    code, out, err = _cli(capsys, ["learn", "isreplay/LeftRight-v0", "--store", store, "--policy-class", "tabular",
                                   "--trials", "6", "--seed", "3", "--out", tmp_path / "p.json", "--json"])
    assert code == 0, err
    d = json.loads(out)
    from isreplay.policies import load_policy

    est = MixtureEstimator(True).estimate(load_policy(tmp_path / "p.json"), Store.open(store).load())
    s = next(iter(est.sources.values()))
    assert d["best_ess"] == pytest.approx(s.ess, rel=1e-12) and 0 < d["best_ess"] <= 6
    assert d["best_max_weight_share"] == pytest.approx(s.max_weight_share, rel=1e-12)
    assert any(n.startswith("low effective sample size") for n in d["best_notes"])  # ESS ≤ 6 < 10
    code, out, err = _cli(capsys, ["learn", "isreplay/LeftRight-v0", "--store", store, "--policy-class", "tabular",
                                   "--trials", "6", "--seed", "3"])
    assert code == 0 and f"(ESS {d['best_ess']:.3g} of 6 trials)" in out and "note: low effective sample size" in err
    code, out, err = _cli(capsys, ["learn", "isreplay/LeftRight-v0", "--store", tmp_path / "r", "--policy-class",
                                   "tabular", "--trials", "3", "--seed", "0", "--learner", "reinforce", "--json"])
    d = json.loads(out)
    assert code == 0 and d["best_estimate"] is None and d["best_ess"] is None and d["best_notes"] == []
