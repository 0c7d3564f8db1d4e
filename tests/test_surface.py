"""Return surfaces (isreplay.surface) and their figures (isreplay.plots)."""

from __future__ import annotations

import json
import time
from pathlib import Path

import numpy as np
import pytest
from matplotlib.image import imread

from isreplay.data import TrialBatch
from isreplay.errors import IsReplayError, PolicyError
from isreplay.estimators import MixtureEstimator, ReplayData
from isreplay.exact import exact_returns
from isreplay.plots import plot_learning_curves, plot_surface
from isreplay.policies import BoltzmannPolicy, FSCPolicy, TabularPolicy
from isreplay.simulate import run_trials
from isreplay.store import Store
from isreplay.surface import (
    Axis,
    behaviour_points,
    estimate_surface,
    grid_policies,
    parse_vary,
    set_coordinates,
)
from isreplay.worlds import finite_model, make_env, reward_sources

ROOT = Path(__file__).resolve().parents[1]


def gather(env, behaviours, n_each, seed=0) -> ReplayData:
    trials, index = [], []
    for j, b in enumerate(behaviours):
        ts = run_trials(env, b, n_each, seed=seed + 1000 * j)
        trials += ts
        index += [j] * len(ts)
    n_obs = getattr(env.observation_space, "n", None)
    batch = TrialBatch.from_trials(trials, env.action_space.n, None if n_obs is None else int(n_obs), reward_sources(env))
    return ReplayData(batch, list(behaviours), np.array(index))


@pytest.fixture(scope="module")
def leftright_data():
    env = make_env("isreplay/LeftRight-v0", {"horizon": 30})
    behaviours = [TabularPolicy([[p, 1 - p], [q, 1 - q]]) for p, q in [(0.3, 0.8), (0.5, 0.5), (0.6, 0.9)]]
    return env, gather(env, behaviours, 20, seed=3)


# ---------------------------------------------------------------- parsing
def test_parse_vary_tabular():
    t = TabularPolicy.uniform(2, 2)
    ax = parse_vary("probs[1][0]=0:1:51", t)
    assert ax.index == 2 and len(ax.values) == 51 and ax.values[0] == 0 and ax.values[-1] == 1
    assert ax.label == "P(a=0 | x=1)"
    assert parse_vary(" probs[0] [1] = 0.25:0.75:3 ", t).values.tolist() == [0.25, 0.5, 0.75]


def test_parse_vary_boltzmann_fsc_and_theta():
    b = BoltzmannPolicy.zeros("leftright_full")
    ax = parse_vary("weights[1]=-2:2:41", b)
    assert ax.index == 1 and ax.values[0] == -2 and len(ax.values) == 41 and ax.label == "w[1]"
    f = FSCPolicy.uniform(5, 2, 2)  # action_probs 5x2x2 = 20, memory_probs 20, initial 2
    assert parse_vary("action_probs[3][1][0]=0:1:5", f).index == 3 * 4 + 1 * 2 + 0
    assert parse_vary("memory_probs[0][1][1]=0:1:5", f).index == 20 + 3
    assert parse_vary("initial_memory[1]=0:1:5", f).index == 41
    assert parse_vary("theta[7]=0:1:3", f).index == 7 and parse_vary("theta[0]=-5:5:3", b).index == 0
    for ax in (parse_vary("memory_probs[4][1][1]=0:1:3", f), parse_vary("initial_memory[0]=0:1:3", f)):
        for p in grid_policies(f, [ax]):
            assert p is not None


@pytest.mark.parametrize(
    "spec,message",
    [
        ("probs[0][0]", "cannot parse"),
        ("probs[0][0]=0:1", "cannot parse"),
        ("probs[0]=0:1:5", "has 2 indices"),
        ("probs[2][0]=0:1:5", "outside 0..1"),
        ("prob[0][0]=0:1:5", "no parameter 'prob'"),
        ("probs[0][0]=-0.5:1:5", "must lie in [0, 1]"),
        ("probs[0][0]=0:1:0", "at least 1"),
        ("probs[0][0]=a:1:5", "must be numbers"),
        ("probs[0][0]=0:1:2.5", "must be an integer"),
        ("theta[4]=0:1:3", "outside 0..3"),
        ("probs[0][0]=0:inf:3", "finite"),
    ],
)
def test_parse_vary_errors(spec, message):
    with pytest.raises(PolicyError) as err:
        parse_vary(spec, TabularPolicy.uniform(2, 2))
    assert message in str(err.value) and "\n" not in str(err.value)


# ---------------------------------------------------------------- coordinates
def test_set_coordinates_keeps_rows_distributions():
    t = TabularPolicy([[0.5, 0.5], [0.4, 0.6]])
    blocks = {i: (2 * (i // 2), 2 * (i // 2) + 2) for i in range(4)}
    np.testing.assert_allclose(set_coordinates(t.params, blocks, [0], [0.9]), [0.9, 0.1, 0.4, 0.6])
    np.testing.assert_allclose(set_coordinates(t.params, blocks, [3, 0], [0.25, 0.0]), [0.0, 1.0, 0.75, 0.25])
    three = TabularPolicy([[0.2, 0.3, 0.5]])
    b3 = {0: (0, 3), 1: (0, 3), 2: (0, 3)}
    np.testing.assert_allclose(set_coordinates(three.params, b3, [0], [0.6]), [0.6, 0.15, 0.25])
    np.testing.assert_allclose(set_coordinates(three.params, b3, [0, 1], [0.5, 0.4]), [0.5, 0.4, 0.1])
    assert set_coordinates(three.params, b3, [0, 1], [0.7, 0.4]) is None  # no such policy
    np.testing.assert_allclose(set_coordinates([0.0, 0.0, 1.0], b3, [2], [0.4]), [0.3, 0.3, 0.4])
    np.testing.assert_allclose(set_coordinates([1.0, -2.0], {}, [1], [5.0]), [1.0, 5.0])  # a box


def test_grid_of_a_three_action_table_marks_infeasible_points():
    t = TabularPolicy([[0.2, 0.3, 0.5]])
    axes = [parse_vary("probs[0][0]=0:1:3", t), parse_vary("probs[0][1]=0:1:3", t)]
    grid = grid_policies(t, axes)
    feasible = np.array([p is not None for p in grid]).reshape(3, 3)
    np.testing.assert_array_equal(feasible, [[1, 1, 1], [1, 1, 0], [1, 0, 0]])
    np.testing.assert_allclose(grid[1].probs, [[0.0, 0.5, 0.5]])


def test_axes_are_checked():
    t = TabularPolicy.uniform(2, 2)
    with pytest.raises(PolicyError, match="1 or 2"):
        estimate_surface(None, t, [])
    with pytest.raises(PolicyError, match="both axes"):
        grid_policies(t, [Axis(0, [0.1]), Axis(0, [0.2])])
    with pytest.raises(PolicyError, match="4 parameters"):
        grid_policies(t, [Axis(9, [0.1])])
    with pytest.raises(PolicyError, match="finite"):
        Axis(0, [np.nan])


# ---------------------------------------------------------------- the surface equals the estimator
@pytest.mark.parametrize("normalized", [True, False])
def test_surface_equals_estimator_and_exact_at_every_point(leftright_data, normalized):
    env, data = leftright_data
    t = TabularPolicy([[0.5, 0.5], [0.5, 0.5]])
    axes = [parse_vary("probs[0][0]=0.05:0.95:7", t), parse_vary("probs[1][0]=0:1:5", t)]
    model = finite_model(env)
    res = estimate_surface(data, t, axes, normalized=normalized, exact_model=model)
    assert res.shape == (7, 5) and res.sources == ("reward",) and res.n_trials == 60
    est = MixtureEstimator(normalized=normalized)
    for i, p0 in enumerate(axes[0].values):
        for j, p1 in enumerate(axes[1].values):
            pol = TabularPolicy([[p0, 1 - p0], [p1, 1 - p1]])
            e = est.estimate(pol, data).sources["reward"]
            for got, want in [
                (res.values["reward"][i, j], e.value),
                (res.stderr["reward"][i, j], e.stderr),
                (res.sum_sq_weights[i, j], e.sum_sq_weights),
                (res.ess[i, j], e.ess),
            ]:
                assert got == pytest.approx(want, rel=1e-9, abs=1e-12, nan_ok=True)
            assert res.exact["reward"][i, j] == pytest.approx(exact_returns(model, pol)[0], rel=1e-12)


def test_boltzmann_surfaces_discrete_and_continuous_equal_estimator():
    env = make_env("isreplay/LeftRightFull-v0", {"horizon": 20})
    behaviours = [BoltzmannPolicy(w, "leftright_full") for w in ([0, 0], [-1, 1], [0.5, -1])]
    data = gather(env, behaviours, 15, seed=5)
    t = behaviours[0]
    axes = [parse_vary("weights[0]=-2:2:5", t), parse_vary("weights[1]=-2:2:4", t)]
    res = estimate_surface(data, t, axes)
    for i, j in [(0, 0), (2, 3), (4, 1)]:
        pol = t.with_params([axes[0].values[i], axes[1].values[j]])
        assert res.values["reward"][i, j] == pytest.approx(MixtureEstimator().estimate(pol, data).value(), rel=1e-9)
    np.testing.assert_allclose(behaviour_points(data, t, axes), [[0, 0], [-1, 1], [0.5, -1]])

    robot = make_env("isreplay/RobotCollision-v0")
    rb = [BoltzmannPolicy(w, "robot") for w in ([0] * 6, [-1, 0, 0, 1, 0, 0])]
    rdata = gather(robot, rb, 20, seed=6)
    axes = [parse_vary("weights[0]=-2:2:3", rb[0]), parse_vary("weights[3]=-2:2:3", rb[0])]
    res = estimate_surface(rdata, rb[0], axes)
    assert res.sources == ("goal", "collisions") and res.exact is None
    pol = rb[0].with_params([2.0, 0, 0, -2.0, 0, 0])
    e = MixtureEstimator().estimate(pol, rdata)
    for s in res.sources:
        assert res.values[s][2, 0] == pytest.approx(e.sources[s].value, rel=1e-9)


def test_surface_to_dict_is_json(leftright_data):
    env, data = leftright_data
    t = TabularPolicy.uniform(2, 2)
    res = estimate_surface(data, t, [parse_vary("probs[0][0]=0:1:4", t)], exact_model=finite_model(env))
    d = json.loads(json.dumps(res.to_dict(), allow_nan=False))
    assert d["axes"][0]["label"] == "P(a=0 | x=0)" and len(d["sources"]["reward"]["value"]) == 4
    assert d["estimator"] == "normalized" and len(d["exact"]["reward"]) == 4 and d["template"]["class"] == "tabular"


def test_bundled_store_51_by_51_is_fast():
    data = Store.open(ROOT / "data" / "leftright-store").load()
    t = TabularPolicy.uniform(2, 2)
    axes = [parse_vary("probs[0][0]=0:1:51", t), parse_vary("probs[1][0]=0:1:51", t)]
    model = finite_model(make_env("isreplay/LeftRight-v0"))
    start = time.perf_counter()
    res = estimate_surface(data, t, axes, exact_model=model)
    elapsed = time.perf_counter() - start
    assert elapsed < 10.0, elapsed
    assert res.argmax(exact=True) == (0.4, 1.0)  # the thesis's optimum (0.4, 1) on this grid
    assert np.isfinite(res.values["reward"]).sum() > 2400


# ---------------------------------------------------------------- figures
def _not_blank(path):
    img = imread(path)
    assert img.ndim == 3 and img.shape[0] > 200 and img.shape[1] > 400
    assert img[..., :3].std() > 0.05  # something was drawn


def test_plot_surface_2d_1d_and_learning_curves(leftright_data, tmp_path):
    env, data = leftright_data
    t = TabularPolicy.uniform(2, 2)
    axes = [parse_vary("probs[0][0]=0:1:21", t), parse_vary("probs[1][0]=0:1:21", t)]
    model = finite_model(env)
    res2 = estimate_surface(data, t, axes, exact_model=model)
    p = plot_surface(res2, tmp_path / "s2.png", points=behaviour_points(data, t, axes))
    _not_blank(p)
    _not_blank(plot_surface(estimate_surface(data, t, axes), tmp_path / "s2_noexact.png"))
    res1 = estimate_surface(data, t, axes[:1], exact_model=model)
    _not_blank(plot_surface(res1, tmp_path / "s1.png", points=behaviour_points(data, t, axes[:1])))
    with pytest.raises(IsReplayError, match="source 'nope'"):
        plot_surface(res1, tmp_path / "x.png", source="nope")
    with pytest.raises(IsReplayError, match="coordinate"):
        plot_surface(res2, tmp_path / "x.png", points=np.zeros((2, 3)))
    rng = np.random.default_rng(0)
    curves = {"normalized": rng.normal(size=(10, 30)).cumsum(axis=1), "unnormalized": rng.normal(size=(10, 30))}
    _not_blank(plot_learning_curves(curves, tmp_path / "lc.png", "learning", "true return"))
    with pytest.raises(IsReplayError, match="runs, points"):
        plot_learning_curves({"bad": np.zeros((2, 3, 4))}, tmp_path / "x.png", "t", "y")
