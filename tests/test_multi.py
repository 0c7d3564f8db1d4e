"""Multiple objectives (thesis ch. 4): bounded, joint and weighted-sum maximisation; fronts."""

from __future__ import annotations

import json

import numpy as np
import pytest

from isreplay.cli import main
from isreplay.data import TrialBatch
from isreplay.estimators import MixtureEstimator, ReplayData
from isreplay.multi import (
    Bound,
    VectorObjective,
    _meets,
    _meets_many,
    bounded_maximize,
    constrained_unit_direction,
    hypervolume,
    joint_maximize,
    min_norm_direction,
    mixture_of_optima,
    pareto_mask,
    weighted_sum_maximize,
)
from isreplay.errors import PolicyError
from isreplay.policies import TabularPolicy
from isreplay.simulate import run_trials
from isreplay.worlds import make_env

SOURCES = ("source1", "source2")


def _near(arm: int, eps: float) -> TabularPolicy:
    p = np.full((7, 3), eps / 2)
    p[0, arm] = 1 - eps
    p[1:4, 2] = 1 - eps
    return TabularPolicy(p / p.sum(axis=1, keepdims=True))


@pytest.fixture(scope="module")
def coop_data():
    """Cooperate-world trials from noisy versions of each arm's policy and random ones."""
    env = make_env("isreplay/Cooperate-v0")
    rng = np.random.default_rng(0)
    pols = [_near(a, e) for a in range(3) for e in (0.1, 0.3)] + [TabularPolicy(rng.dirichlet([1, 1, 1], size=7)) for _ in range(6)]
    trials, idx = [], []
    for j, p in enumerate(pols):
        ts = run_trials(env, p, 8, seed=10 * j)
        trials += ts
        idx += [j] * len(ts)
    return ReplayData(TrialBatch.from_trials(trials, 3, 7, SOURCES), pols, np.array(idx))


def _rescaled(data: ReplayData, factor: float) -> ReplayData:
    b = data.batch
    scale = np.array([1.0, factor])
    batch = TrialBatch(b.observations, b.actions, b.rewards * scale, b.offsets, b.n_actions, b.n_observations, b.sources)
    return ReplayData(batch, data.policies, data.policy_index)


def test_constrained_unit_direction_is_the_best_feasible_direction():
    rng = np.random.default_rng(1)
    for _ in range(50):
        g = rng.normal(size=(3, 4))
        for i in range(3):
            v = constrained_unit_direction(i, g)
            # brute force over many unit vectors
            cand = rng.normal(size=(20000, 4))
            cand /= np.linalg.norm(cand, axis=1, keepdims=True)
            ok = np.all(cand @ g.T >= 0, axis=1)
            if v is None:
                assert not np.any(ok & (cand @ g[i] > 1e-3))
                continue
            assert np.all(g @ v >= -1e-9) and np.linalg.norm(v) == pytest.approx(1)
            if ok.any():
                assert v @ g[i] >= (cand[ok] @ g[i]).max() - 1e-9


def test_min_norm_direction_has_non_negative_gain_on_every_gradient():
    rng = np.random.default_rng(2)
    for _ in range(30):
        g = rng.normal(size=(3, 5))
        d = min_norm_direction(g)
        assert np.all(g @ d >= -1e-9)


def test_reward_restructuring_leaves_joint_unchanged_and_changes_sum(coop_data):
    """§4.2: multiplying one source's rewards by 3 changes no source's preferences."""
    template = TabularPolicy.uniform(7, 3)
    scaled = _rescaled(coop_data, 3.0)
    a = joint_maximize(coop_data, template, [0.5, 0.5])
    b = joint_maximize(scaled, template, [0.5, 0.5])
    # identical up to the line search's tolerance (rounding decides ties in flat regions)
    np.testing.assert_allclose(a.policy.params, b.policy.params, atol=1e-3)
    sa = weighted_sum_maximize(coop_data, template, [0.5, 0.5])
    sb = weighted_sum_maximize(scaled, template, [0.5, 0.5])
    assert np.abs(sa.policy.params - sb.policy.params).max() > 0.1


def test_joint_is_no_worse_than_its_starting_mixture(coop_data):
    template = TabularPolicy.uniform(7, 3)
    j = joint_maximize(coop_data, template, [0.5, 0.5])
    start, end = j.details["start_values"], j.details["values"]
    for s in SOURCES:
        assert end[s] >= start[s] - 1e-9
    # the climb starts at the mixture of optima, estimated component by component
    m = mixture_of_optima(coop_data, template, [0.5, 0.5])
    est = MixtureEstimator()
    comp = [est.estimate(c, coop_data) for c in m.policy.components]
    for s in SOURCES:
        assert 0.5 * comp[0].sources[s].value + 0.5 * comp[1].sources[s].value == pytest.approx(start[s], rel=1e-9)
    direct = joint_maximize(coop_data, template, [0.5, 0.5], componentwise=False)
    for s in SOURCES:
        assert direct.details["values"][s] >= direct.details["start_values"][s] - 1e-9


def test_componentwise_mixture_gradient_matches_finite_differences(coop_data):
    from isreplay.multi import VectorObjective
    from isreplay.policies import MixturePolicy

    rng = np.random.default_rng(3)
    mix = MixturePolicy([TabularPolicy(rng.dirichlet([2, 2, 2], size=7)) for _ in range(2)], [0.3, 0.7])
    obj = VectorObjective(coop_data, mix, componentwise=True)
    theta = mix.params
    vg = obj.values(theta)
    assert np.allclose(obj.values(theta, need_grad=False).values, vg.values)
    c = mix.constraints(0.0)
    member = np.zeros((c.dim, len(c.blocks)))
    for k, (lo, hi) in enumerate(c.blocks):
        member[lo:hi, k] = 1.0
    for _ in range(5):
        d = rng.normal(size=theta.shape)
        d -= member @ ((d @ member) / member.sum(axis=0))  # stay on every simplex
        h = 1e-6
        fd = (obj.values(theta + h * d, need_grad=False).values - obj.values(theta - h * d, need_grad=False).values) / (2 * h)
        np.testing.assert_allclose(vg.grads @ d, fd, rtol=1e-4, atol=1e-6)


@pytest.fixture(scope="module")
def covered_coop_data():
    """A well-covered cooperate store: 60 trials from each of noisy arm policies, the
    uniform table and 30 random tables (2220 trials)."""
    env = make_env("isreplay/Cooperate-v0")
    rng = np.random.default_rng(2)
    pols = [_near(a, e) for a in range(3) for e in (0.1, 0.3)] + [TabularPolicy.uniform(7, 3)]
    pols += [TabularPolicy(rng.dirichlet([1, 1, 1], size=7)) for _ in range(30)]
    trials, idx = [], []
    for j, p in enumerate(pols):
        ts = run_trials(env, p, 60, seed=2000 + 10 * j)
        trials += ts
        idx += [j] * len(ts)
    return ReplayData(TrialBatch.from_trials(trials, 3, 7, SOURCES), pols, np.array(idx))


def test_joint_half_half_reaches_the_cooperative_arm_on_a_covered_store(covered_coop_data):
    """Thesis §4.2.3, fig 4.3: with α = β = 0.5 both sources gain by trading a trip down
    their own arm for two down the lower arm; joint maximisation finds it (≥ 18 on both,
    exact), the 0.5/0.5 mixture of the individual optima does not."""
    from isreplay.exact import exact_returns
    from isreplay.worlds import finite_model

    model = finite_model(make_env("isreplay/Cooperate-v0"))
    template = TabularPolicy.uniform(7, 3)
    j = joint_maximize(covered_coop_data, template, [0.5, 0.5], floor=0.02)
    m = mixture_of_optima(covered_coop_data, template, [0.5, 0.5], floor=0.02)
    jx, mx = exact_returns(model, j.policy), exact_returns(model, m.policy)
    assert np.all(jx >= 18), jx
    assert np.all(jx > mx), (jx, mx)


def test_mixture_of_one_pair_of_optima_is_linear_in_the_weight(coop_data):
    """The mixture method: one pair of per-source optima, mixed for every w; its exact
    return is w R(π₁) + (1 − w) R(π₂), a straight line."""
    from isreplay.exact import exact_returns
    from isreplay.policies import MixturePolicy
    from isreplay.worlds import finite_model

    model = finite_model(make_env("isreplay/Cooperate-v0"))
    template = TabularPolicy.uniform(7, 3)
    optima = mixture_of_optima(coop_data, template, [0.5, 0.5]).policy.components
    ws = np.linspace(0, 1, 11)
    rows = np.array([exact_returns(model, MixturePolicy(optima, [w, 1 - w])) for w in ws])
    ends = np.array([exact_returns(model, o) for o in optima])
    np.testing.assert_allclose(rows, ws[:, None] * ends[0] + (1 - ws[:, None]) * ends[1], atol=1e-9)


def test_bounded_maximisation_meets_the_bound_and_beats_feasible_samples(coop_data):
    template = TabularPolicy.uniform(7, 3)
    bound = Bound.parse("source2>=12")
    r = bounded_maximize(coop_data, template, np.array([1.0, 0.0]), [bound])
    assert r.feasible and r.estimate.sources["source2"].value >= 12 - 1e-9
    est = MixtureEstimator()
    for p in coop_data.policies:
        e = est.estimate(p, coop_data)
        if e.sources["source2"].value >= 12:
            assert r.estimate.sources["source1"].value >= e.sources["source1"].value - 1e-6


def test_pessimistic_bound_is_met_by_the_estimate_less_its_standard_error():
    sources = ("a", "b")
    v, slack = np.array([5.0, 10.0]), np.array([0.0, 2.0])
    assert _meets(v, [Bound.parse("b>=9")], sources, 0.25, slack)  # 10 - 2·0.5 = 9
    assert not _meets(v, [Bound.parse("b>=9")], sources, 0.36, slack)  # 10 - 2·0.6 = 8.8
    assert not _meets(v, [Bound.parse("b<=11")], sources, 0.36, slack)  # 10 + 1.2 = 11.2
    assert _meets(v, [Bound.parse("b<=11")], sources, 0.36)  # no slack: the estimate alone
    assert not _meets(v, [Bound.parse("b>=0")], sources, float("nan"), slack)  # undefined Σw̃²: not met


def test_many_policies_at_once_match_one_at_a_time(coop_data):
    """The batched scoring behind the bounded search's starts and edge search
    (VectorObjective.values_many, _meets_many) equals the one-policy code: the same
    estimates and Σw̃², None for a parameter vector that is no policy, the same
    bounds met (with and without pessimism, NaN Σw̃² never meeting one)."""
    template = TabularPolicy.uniform(7, 3)
    bounds = [Bound.parse("source2>=12"), Bound.parse("source1<=20")]
    rng = np.random.default_rng(3)
    thetas = [TabularPolicy(rng.dirichlet([1, 1, 1], size=7)).params for _ in range(12)] + [np.ones(21)]
    obj = VectorObjective(coop_data, template, True, bounds)
    many = obj.values_many(thetas)
    assert many[-1] is None and obj.values(thetas[-1], need_grad=False) is None  # rows sum to 3
    for theta, vg in zip(thetas[:-1], many[:-1]):
        one = obj.values(theta, need_grad=False)
        np.testing.assert_allclose(vg.values, one.values, rtol=1e-12)
        assert vg.sum_sq == pytest.approx(one.sum_sq, rel=1e-12)
    values = np.array([vg.values for vg in many[:-1]] + [[5.0, 13.0]])
    sum_sqs = np.array([vg.sum_sq for vg in many[:-1]] + [np.nan])
    for slack in (None, np.array([1.0, 2.0])):
        got = _meets_many(values, sum_sqs, bounds, SOURCES, slack)
        want = [_meets(v, bounds, SOURCES, q, slack) for v, q in zip(values, sum_sqs)]
        assert got.tolist() == want
        assert 0 < sum(want) < len(want) or slack is not None  # the bounds split the policies
    assert _meets_many(values, sum_sqs, bounds, SOURCES)[-1] and not _meets_many(
        values, sum_sqs, bounds, SOURCES, np.array([1.0, 2.0]))[-1]  # NaN Σw̃²: met only without slack


def test_bounded_maximisation_with_constraint_pessimism_keeps_a_standard_error_of_margin(coop_data):
    """The chosen policy meets source2 >= 14 by R̂₂ − C·σ̂₂·√Σw̃², and beats every stored
    policy that meets it so (C = 1, σ̂₂ the stored source2 returns' sd)."""
    template = TabularPolicy.uniform(7, 3)
    sigma = float(coop_data.batch.returns[:, 1].std())
    r = bounded_maximize(coop_data, template, np.array([1.0, 0.0]), [Bound.parse("source2>=14")],
                         constraint_pessimism=1.0)
    s2 = r.estimate.sources["source2"]
    assert r.details["constraint_pessimism"] == 1.0 and r.details["pushing"] is None
    assert s2.value - sigma * np.sqrt(s2.sum_sq_weights) >= 14 - 1e-9
    plain = bounded_maximize(coop_data, template, np.array([1.0, 0.0]), [Bound.parse("source2>=14")])
    assert plain.estimate.sources["source2"].value - sigma * np.sqrt(
        plain.estimate.sources["source2"].sum_sq_weights) < 14  # the plain choice leans on its estimate
    est = MixtureEstimator()
    for p in coop_data.policies:
        e = est.estimate(p, coop_data).sources
        if e["source2"].value - sigma * np.sqrt(e["source2"].sum_sq_weights) >= 14:
            assert r.estimate.sources["source1"].value >= e["source1"].value - 1e-6


def test_unmeetable_constraint_is_reported_infeasible_with_its_margin(coop_data, capsys, tmp_path):
    template = TabularPolicy.uniform(7, 3)
    r = bounded_maximize(coop_data, template, np.array([1.0, 0.0]), [Bound.parse("source2>=100")])
    assert not r.feasible and "infeasible" in r.message
    margin = r.margins["source2>=100"]
    assert margin < 0 and margin == pytest.approx(r.estimate.sources["source2"].value - 100)
    assert r.phase.startswith("seek feasibility")  # it pushed source2 as far as it could
    assert r.estimate.sources["source2"].value >= max(
        MixtureEstimator().estimate(p, coop_data).sources["source2"].value for p in coop_data.policies) - 1e-6


def test_cli_constraints_and_joint(capsys, tmp_path):
    store = tmp_path / "s"
    pol = tmp_path / "u.json"
    pol.write_text(json.dumps(TabularPolicy.uniform(7, 3).to_spec()))
    with pytest.raises(SystemExit):
        main(["simulate", "isreplay/Cooperate-v0", "--policy", str(pol), "--trials", "60", "--store", str(store), "--seed", "0"])
    capsys.readouterr()
    out = tmp_path / "o.json"
    with pytest.raises(SystemExit) as exc:
        main(["optimize", str(store), "--policy-class", "tabular", "--maximize", "source1", "--constraint", "source2>=1000",
              "--out", str(out), "--json"])
    cap = capsys.readouterr()
    d = json.loads(cap.out)
    assert exc.value.code == 0 and d["feasible"] is False and d["constraints"][0]["met"] is False
    assert d["constraints"][0]["margin"] < 0 and "infeasible" in cap.err
    c, src = d["constraints"][0], d["sources"]["source2"]
    assert c["stderr"] == src["stderr"] and c["estimate"] == src["value"] and c["margin"] == src["value"] - 1000
    assert c["margin_stderrs"] == pytest.approx(c["margin"] / c["stderr"])
    with pytest.raises(SystemExit) as exc:
        main(["optimize", str(store), "--policy-class", "tabular", "--joint", "--weights", "0.5,0.5", "--out", str(out), "--json"])
    d = json.loads(capsys.readouterr().out)
    assert exc.value.code == 0 and d["method"] == "joint" and json.loads(out.read_text())["class"] == "mixture"
    for bad, code in ((["--constraint", "source2=>3"], 1), (["--weights", "a,b", "--joint"], 2), (["--method", "sum"], 1)):
        with pytest.raises(SystemExit) as exc:
            main(["optimize", str(store), "--policy-class", "tabular", "--out", str(out), *bad])
        err = capsys.readouterr().err
        assert exc.value.code == code and len(err.strip().splitlines()) == 1, err


def test_pareto_mask_and_hypervolume():
    pts = np.array([[1.0, 3.0], [2.0, 2.0], [1.0, 1.0], [3.0, 1.0]])
    assert pareto_mask(pts).tolist() == [True, True, False, True]
    assert hypervolume(pts, np.zeros(2)) == pytest.approx(6.0)
    assert hypervolume(np.array([[2.0, 1.0, 1.0], [1.0, 2.0, 1.0]]), np.zeros(3)) == pytest.approx(3.0)
    assert hypervolume(pts, np.array([5.0, 5.0])) == 0.0


def test_bound_parsing():
    assert Bound.parse("collisions>=-0.5") == Bound("collisions", ">=", -0.5)
    assert Bound.parse(" goal <= 3e1 ").margin(20) == 10
    with pytest.raises(PolicyError):
        Bound.parse("goal > 3")


def test_frontier_command_sweeps_judges_and_marks_dominated_points(capsys, tmp_path):
    store = tmp_path / "s"
    pol = tmp_path / "u.json"
    pol.write_text(json.dumps(TabularPolicy.uniform(7, 3).to_spec()))
    with pytest.raises(SystemExit):
        main(["simulate", "isreplay/Cooperate-v0", "--policy", str(pol), "--trials", "80", "--store", str(store), "--seed", "1"])
    capsys.readouterr()
    png = tmp_path / "f.png"
    with pytest.raises(SystemExit) as exc:
        main(["frontier", str(store), "--policy-class", "tabular", "--sweep-weights", "3", "--method", "sum",
              "--out", str(png), "--reference", "0,0", "--json"])
    d = json.loads(capsys.readouterr().out)
    assert exc.value.code == 0 and png.read_bytes()[:4] == b"\x89PNG"
    assert len(d["points"]) == 3 and d["reference_point"] == [0.0, 0.0]
    judged = np.array([[p["judged"][s] for s in SOURCES] for p in d["points"]])
    # judged by exact evaluation of the written policies
    from isreplay.exact import exact_returns
    from isreplay.policies import policy_from_spec
    from isreplay.worlds import finite_model

    model = finite_model(make_env("isreplay/Cooperate-v0"))
    for p, row in zip(d["points"], judged):
        np.testing.assert_allclose(exact_returns(model, policy_from_spec(p["policy"])), row, rtol=1e-12)
    assert [p["dominated"] for p in d["points"]] == (~pareto_mask(judged)).tolist()
    assert d["hypervolume"] == pytest.approx(hypervolume(judged, np.zeros(2)))
    with pytest.raises(SystemExit) as exc:
        main(["frontier", str(store), "--policy-class", "tabular", "--sweep-constraint", "source2>=1", "--out", str(png)])
    assert exc.value.code == 1 and "lo:hi:n" in capsys.readouterr().err
