"""isreplay.frontier: weight lattices, convex-hull hypervolume, recovery of known points,
the mean importance weight of each point, and the estimate a joint point is chosen by."""

from __future__ import annotations

import numpy as np
import pyarrow.parquet as pq
import pytest

from isreplay import api
from isreplay.estimators import MixtureEstimator
from isreplay.frontier import (
    convex_hull_hypervolume,
    epsilon_shortfall,
    mean_weight,
    recovered,
    simplex_weights,
)
from isreplay.multi import hypervolume
from isreplay.policies import TabularPolicy, policy_from_spec
from isreplay.store import Store

#: MO-Gymnasium's deep-sea-treasure front (treasure, time), as its CONVEX_FRONT lists it.
DST_FRONT = np.array([[0.7, -1], [8.2, -3], [11.5, -5], [14.0, -7], [15.1, -8], [16.1, -9],
                      [19.6, -13], [20.3, -14], [22.4, -17], [23.7, -19]])


def test_simplex_weights():
    two = simplex_weights(2, 11)
    expected = [(float(w), float(1 - w)) for w in np.linspace(0, 1, 11)]  # what `frontier --sweep-weights 11` sweeps
    assert [tuple(r) for r in two] == expected
    three = simplex_weights(3, 3)
    assert three.tolist() == [[0, 0, 1], [0, 0.5, 0.5], [0, 1, 0], [0.5, 0, 0.5], [0.5, 0.5, 0], [1, 0, 0]]
    assert len(simplex_weights(3, 5)) == 15 and len(simplex_weights(4, 4)) == 20  # C(n+k-2, k-1)
    np.testing.assert_allclose(simplex_weights(4, 6).sum(axis=1), 1.0)


def test_convex_hull_hypervolume_two_sources():
    # two points: the staircase covers 3 above (-1, -1), the hull adds the triangle 0.5
    pts = np.array([[1.0, 0.0], [0.0, 1.0]])
    assert hypervolume(pts, np.array([-1.0, -1.0])) == pytest.approx(3.0)
    assert convex_hull_hypervolume(pts, [-1, -1]) == pytest.approx(3.5)
    # a point on the segment, a dominated one and one inside the hull change nothing
    more = np.vstack([pts, [[0.5, 0.5], [0.2, 0.1], [0.4, 0.4]]])
    assert convex_hull_hypervolume(more, [-1, -1]) == pytest.approx(3.5)
    # deep-sea-treasure at (0, -25): 401.8 for the known points, + the 9 triangles between them
    triangles = 0.5 * np.sum(np.diff(DST_FRONT[:, 0]) * -np.diff(DST_FRONT[:, 1]))
    assert hypervolume(DST_FRONT, np.array([0.0, -25.0])) == pytest.approx(401.8)
    assert convex_hull_hypervolume(DST_FRONT, [0, -25]) == pytest.approx(401.8 + triangles) == pytest.approx(427.95)
    # a reference inside the front clips the hull: above (10, -10) the hull region is
    # the part of its boundary's area right of 10 and above -10
    x = np.linspace(10, 23.7, 200_001)
    f = np.interp(x, DST_FRONT[:, 0], DST_FRONT[:, 1])
    riemann = np.trapezoid(np.maximum(f + 10, 0), x)
    assert convex_hull_hypervolume(DST_FRONT, [10, -10]) == pytest.approx(riemann, rel=1e-6)


def test_convex_hull_hypervolume_three_sources_is_a_lattice_bound():
    """Three sources: the mixtures on a lattice of ``resolution`` steps, a lower bound
    that grows to the hull's volume: for the segment (1,0,0)-(0,1,0) above (-1,-1,-1)
    the 21 lattice points cover 3.5 - 20 · 0.05² / 2 = 3.475 (exact: 3.5)."""
    pts = np.array([[1.0, 0.0, 0.0], [0.0, 1.0, 0.0]])
    ref = [-1, -1, -1]
    assert convex_hull_hypervolume(pts, ref, resolution=20) == pytest.approx(3.475)
    assert hypervolume(pts, np.array(ref, float)) == pytest.approx(3.0)
    assert convex_hull_hypervolume(pts, ref, 20) < convex_hull_hypervolume(pts, ref, 40) < 3.5


def test_epsilon_shortfall_and_recovered():
    known = np.array([[0.0, 1.0], [1.0, 0.0]])
    found = np.array([[0.0, 0.98], [0.5, 0.5]])
    gaps = epsilon_shortfall(found, known)  # ranges 1 and 1
    np.testing.assert_allclose(gaps, [0.02, 0.5])
    assert recovered(found, known).tolist() == [True, False]
    assert recovered(found, known, tol=0.01).tolist() == [False, False]
    np.testing.assert_allclose(epsilon_shortfall(found, known, scale=[2.0, 4.0]), [0.005, 0.25])
    assert epsilon_shortfall(np.array([[2.0, 2.0]]), known).tolist() == [-1.0, -1.0]  # dominated: negative


@pytest.fixture
def leftright_store(tmp_path):
    store = tmp_path / "s"
    api.simulate_to_store("isreplay/LeftRight-v0", TabularPolicy([[0.9, 0.1], [0.8, 0.2]]), 25, store, seed=0)
    return store


def test_mean_weight_is_eq_2_1_with_unit_returns(leftright_store):
    """w̄ = (1/n) Σ Πₜ π(aₜ|xₜ)/b(aₜ|xₜ) computed from the trial files; exactly 1 for the
    behaviour policy itself."""
    data = Store.open(leftright_store).load()
    behaviour = TabularPolicy([[0.9, 0.1], [0.8, 0.2]])
    assert mean_weight(behaviour, data) == pytest.approx(1.0, rel=1e-12)
    target = TabularPolicy([[0.2, 0.8], [0.3, 0.7]])
    rows = pq.read_table(leftright_store / "trials").to_pylist()
    w = [np.exp(sum(np.log(target.probs[x, a] / behaviour.probs[x, a]) for x, a in zip(r["observations"], r["actions"])))
         for r in rows]
    assert mean_weight(target, data) == pytest.approx(np.mean(w), rel=1e-9)
    assert mean_weight(target, data) < 0.01  # most of the target's probability lies where no trial went


@pytest.fixture
def cooperate_store(tmp_path):
    store = tmp_path / "c"
    api.simulate_to_store("isreplay/Cooperate-v0", TabularPolicy.uniform(7, 3), 30, store, seed=0)
    api.simulate_to_store("isreplay/Cooperate-v0", TabularPolicy.random(7, 3, np.random.default_rng(1)), 30, store,
                          seed=100)
    return store


def test_frontier_points_carry_their_mean_weight(cooperate_store):
    front = api.frontier_from_store(cooperate_store, "tabular", sweep_constraint="source2>=5:15:2",
                                    maximize="source1")
    data = Store.open(cooperate_store).load()
    for p, d in zip(front.points, front.to_dict()["points"]):
        assert p.mean_weight == pytest.approx(mean_weight(policy_from_spec(p.policy), data), rel=1e-12)
        assert d["mean_weight"] == p.mean_weight


def test_joint_frontier_estimate_is_the_componentwise_one(cooperate_store):
    """A joint point's estimate is Σₖ αₖ R̂(θₖ), the value the climb chose it by (thesis
    §4.2.1), not the normalised estimate of the mixture as one policy. Before the fix the
    frontier printed the latter (e.g. at weights (0, 1) on a deep-sea-treasure store from a
    uniform walk: treasure 20.3, time -95, for a policy whose components give 0.72, -1.10)."""
    store = cooperate_store
    front = api.frontier_from_store(store, "tabular", sweep_weights=3, method="joint")
    data = Store.open(store).load()
    gaps = []
    for p in front.points:
        mix = policy_from_spec(p.policy)
        parts = [MixtureEstimator(True).estimate(c, data).sources for c in mix.components]
        componentwise = {s: sum(a * e[s].value for a, e in zip(mix.weights, parts)) for s in front.sources}
        direct = MixtureEstimator(True).estimate(mix, data).sources
        for s in front.sources:
            assert p.estimate[s] == pytest.approx(componentwise[s], rel=1e-9, abs=1e-9)
            gaps.append(abs(direct[s].value - componentwise[s]))
    assert max(gaps) > 1e-3  # the two estimates differ here, so the test tells them apart
