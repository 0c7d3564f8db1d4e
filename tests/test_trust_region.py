"""The trust-region search of ``learn --trust-radius`` (issue 16, fig 5.5): natural
coordinates, the bounded ascent, the loop's batches and centres, the CLI, and the market
table it learns, judged exactly."""

from __future__ import annotations

import json

import numpy as np
import pyarrow.parquet as pq
import pytest

from isreplay.api import store_info_for_env
from isreplay.errors import PolicyError
from isreplay.learn import TRUST_DECAY, learn
from isreplay.policies import BoltzmannPolicy, TabularPolicy
from isreplay.policies.base import Constraints
from isreplay.search import TRUST_GEOMETRIES, EstimateObjective, NaturalCoordinates, optimize_policy, trust_region_ascent
from isreplay.store import Store
from isreplay.worlds import make_env
from tests.test_learn_options import _cli
from tests.test_per_decision_search import _fsc, _ragged_data, _tab

LR = "isreplay/LeftRight-v0"


def _dist(nat: NaturalCoordinates, a: np.ndarray, b: np.ndarray) -> float:
    """‖z(a) − z(b)‖ with each distribution's logits centred (they are defined up to a shift;
    the ascent's steps keep every block's sum)."""
    d = nat.to_z(np.asarray(a, dtype=float)) - nat.to_z(np.asarray(b, dtype=float))
    for lo, hi in nat.blocks:
        d[lo:hi] -= d[lo:hi].mean()
    return float(np.linalg.norm(d))


@pytest.mark.parametrize("make", [_tab, _fsc])
def test_natural_coordinates_round_trip_and_chain_rule(make):
    """to_theta(to_z(θ)) = θ for a floored policy; grad is the gradient in z of the
    estimate (eq. 2.2) by central differences."""
    data, rng = _ragged_data(make)
    pol = make(rng)
    c = pol.constraints(1e-3)
    nat = NaturalCoordinates(c)
    theta = c.project(pol.params)
    np.testing.assert_allclose(nat.to_theta(nat.to_z(theta)), theta, atol=1e-12)
    obj = EstimateObjective(data, pol, 0, True)
    z = nat.to_z(theta) + 0.3 * rng.normal(size=theta.size)
    f, g = obj(nat.to_theta(z), True)
    gz = nat.grad(z, g)
    h = 1e-6
    num = np.array([(obj(nat.to_theta(z + h * e), False)[0] - obj(nat.to_theta(z - h * e), False)[0]) / (2 * h)
                    for e in np.eye(len(z))])
    np.testing.assert_allclose(gz, num, rtol=1e-5, atol=1e-6 * max(1.0, np.abs(num).max()))
    # every z maps into the feasible set
    t = nat.to_theta(rng.normal(scale=20.0, size=theta.size))
    np.testing.assert_allclose(c.project(t), t, atol=1e-12)


def test_boltzmann_weights_are_their_own_natural_coordinates():
    pol = BoltzmannPolicy.zeros("robot", 20)
    c = pol.constraints()
    nat = NaturalCoordinates(c)
    w = np.linspace(-3, 3, pol.n_params)
    np.testing.assert_array_equal(nat.to_z(w), w)
    np.testing.assert_array_equal(nat.grad(w, np.arange(pol.n_params, dtype=float)), np.arange(pol.n_params))
    np.testing.assert_array_equal(nat.to_theta(np.full(pol.n_params, 99.0)), np.full(pol.n_params, 20.0))


def test_ascent_stays_in_the_ball_and_climbs_to_the_maximum():
    """f(θ) = −‖θ − θ*‖² (one maximum, inside the floored simplex): each run ends no
    farther than the radius from the start, never lower than it, and with a radius that
    covers θ* and enough steps it ends at θ*."""
    pol = TabularPolicy.uniform(3, 3)
    c = pol.constraints(1e-3)
    nat = NaturalCoordinates(c)
    best = nat.to_theta(np.array([2.0, -1.0, 0.0, 0.0, 1.0, 0.0, -1.0, 0.0, 1.5]))

    def fun(theta, need_grad=True):
        return -float((theta - best) @ (theta - best)), -2 * (theta - best)

    x0 = c.project(pol.params)
    f0 = fun(x0)[0]
    for radius in (0.05, 0.3, 1.0):
        r = trust_region_ascent(fun, x0, c, radius)
        assert _dist(nat, r.theta, x0) <= radius + 1e-9 and r.value >= f0
    far = trust_region_ascent(fun, x0, c, 50.0, step=0.01, max_steps=2000)
    np.testing.assert_allclose(far.theta, best, atol=0.01)
    with pytest.raises(ValueError, match="positive"):
        trust_region_ascent(fun, x0, c, 0.0)


def _row_dists(nat: NaturalCoordinates, a: np.ndarray, b: np.ndarray) -> list[float]:
    """‖z(a) − z(b)‖ over each probability block on its own (centred as in :func:`_dist`)."""
    d = nat.to_z(np.asarray(a, dtype=float)) - nat.to_z(np.asarray(b, dtype=float))
    return [float(np.linalg.norm(d[lo:hi] - d[lo:hi].mean())) for lo, hi in nat.blocks]


def test_row_geometry_moves_every_row_by_one_step_where_the_whole_table_moves_one_row():
    """A linear f whose gradient is 1000 times larger on row 0 than on rows 1 and 2: one
    step of the ``whole`` geometry moves the table by ``step`` in all, almost all of it in
    row 0; one step of ``row`` moves each row by ``step`` (its own normalised gradient),
    uphill in each row; over many steps each row stays within the radius of its start."""
    pol = TabularPolicy.uniform(3, 3)
    c = pol.constraints(1e-3)
    nat = NaturalCoordinates(c)
    slope = np.array([1000.0, 0.0, -1000.0, 1.0, -1.0, 0.0, 0.0, 2.0, 1.0])

    def fun(theta, need_grad=True):
        return float(slope @ theta), slope.copy()

    x0 = c.project(pol.params)
    whole = trust_region_ascent(fun, x0, c, 5.0, step=0.1, max_steps=1)
    row = trust_region_ascent(fun, x0, c, 5.0, step=0.1, max_steps=1, geometry="row")
    assert _dist(nat, whole.theta, x0) == pytest.approx(0.1, rel=1e-9)
    dw = _row_dists(nat, whole.theta, x0)
    assert dw[0] == pytest.approx(0.1, rel=1e-5) and max(dw[1:]) < 1e-3 * 0.1
    np.testing.assert_allclose(_row_dists(nat, row.theta, x0), [0.1, 0.1, 0.1], rtol=1e-9)
    for lo, hi in nat.blocks:  # each row's step is uphill for that row
        assert slope[lo:hi] @ (row.theta[lo:hi] - x0[lo:hi]) > 0
    far = trust_region_ascent(fun, x0, c, 0.35, step=0.1, max_steps=50, geometry="row")
    dr = _row_dists(nat, far.theta, x0)
    assert max(dr) <= 0.35 + 1e-9 and min(dr) == pytest.approx(0.35, rel=1e-9)  # every row reached its surface
    assert far.value > row.value > fun(x0)[0]


def test_row_geometry_keeps_the_coordinates_outside_blocks_as_one_group():
    """A box coordinate beside a probability block: ``row`` normalises the block's step
    and the box coordinates' step each on its own."""
    c = Constraints(blocks=((0, 2),), floor=1e-3, low=np.array([1e-3, 1e-3, -5.0, -5.0]),
                    high=np.array([1.0, 1.0, 5.0, 5.0]))
    nat = NaturalCoordinates(c)
    slope = np.array([3.0, -3.0, 0.001, 0.002])
    x0 = np.array([0.5, 0.5, 0.0, 0.0])
    r = trust_region_ascent(lambda t, g=True: (float(slope @ t), slope.copy()), x0, c, 5.0, step=0.1, max_steps=1,
                            geometry="row")
    assert _row_dists(nat, r.theta, x0)[0] == pytest.approx(0.1, rel=1e-9)
    assert np.linalg.norm(r.theta[2:] - x0[2:]) == pytest.approx(0.1, rel=1e-9)
    with pytest.raises(ValueError, match="unknown trust geometry 'diag'"):
        trust_region_ascent(lambda t, g=True: (0.0, slope), x0, c, 1.0, geometry="diag")
    assert TRUST_GEOMETRIES == ("whole", "row")


def test_learn_by_rows_keeps_each_row_within_the_radius_of_the_last_table(tmp_path):
    env = make_env(LR)
    store = Store.create(tmp_path / "s", store_info_for_env(env, LR, {}, None))
    template = TabularPolicy.uniform(2, 2)
    r, B = 0.4, 4
    res = learn(env, store, template, 24, seed=0, batch=B, trust_radius=r, trust_geometry="row")
    its = res.iterations
    nat = NaturalCoordinates(template.constraints())
    moved = 0.0
    for b in range(1, 24 // B):
        dr = _row_dists(nat, its[b * B].policy.params, its[(b - 1) * B].policy.params)
        assert max(dr) <= r * np.sqrt(TRUST_DECAY / (TRUST_DECAY + b)) + 1e-9, (b, dr)
        moved += sum(dr)
    assert moved > 0
    with pytest.raises(PolicyError, match="unknown trust geometry 'diag' \\(whole or row\\)"):
        learn(env, store, template, 30, seed=0, trust_radius=r, trust_geometry="diag")
    assert store.load().n_trials == 24  # refused before any trial ran


def test_optimize_policy_with_a_radius_needs_a_start_and_keeps_to_it():
    data, rng = _ragged_data(_tab)
    start = _tab(rng)
    with pytest.raises(Exception, match="needs the policy it starts from"):
        optimize_policy(data, start, radius=0.2)
    res = optimize_policy(data, start, start=start, radius=0.2)
    nat = NaturalCoordinates(start.constraints())
    assert _dist(nat, res.policy.params, start.constraints().project(start.params)) <= 0.2 + 1e-9
    full = optimize_policy(data, start, start=start)
    assert res.objective <= full.objective + 1e-9  # the ball can only cost estimate
    assert res.objective >= EstimateObjective(data, start)(start.constraints().project(start.params), False)[0]


def test_learn_runs_batches_of_one_policy_each_a_shrinking_step_from_the_last(tmp_path):
    env = make_env(LR)
    store = Store.create(tmp_path / "s", store_info_for_env(env, LR, {}, None))
    template = TabularPolicy.uniform(2, 2)
    r, B = 0.4, 4
    res = learn(env, store, template, 24, seed=0, batch=B, trust_radius=r)
    its = res.iterations
    assert len(its) == 24
    for k, it in enumerate(its):  # one policy per batch of B trials
        assert it.policy_id == its[k - k % B].policy_id
    nat = NaturalCoordinates(template.constraints())
    for b in range(1, 24 // B):
        prev, cur = its[(b - 1) * B].policy, its[b * B].policy
        dz = _dist(nat, cur.params, prev.params)
        assert dz <= r * np.sqrt(TRUST_DECAY / (TRUST_DECAY + b)) + 1e-9, (b, dz)
    # --out: the step from the last policy run on the final store
    dz = _dist(nat, res.best.params, its[-1].policy.params)
    assert dz <= r * np.sqrt(TRUST_DECAY / (TRUST_DECAY + 24 / B)) + 1e-9


@pytest.mark.parametrize("env_id, kwargs, template, n, batch", [
    ("isreplay/Market-v0", {"noise": 1.0, "horizon": 20}, TabularPolicy.uniform(7, 3), 37, 10),  # a partial last batch
    ("isreplay/MarketSpread-v0", {"horizon": 20}, TabularPolicy.uniform(5, 3), 18, 6),
    ("isreplay/Tiger-v0", {}, None, 20, 4),
    ("isreplay/RobotCollision-v0", {"horizon": 10}, BoltzmannPolicy.zeros("robot", 20.0), 12, 4),
])
def test_batches_simulated_at_once_are_the_trials_run_one_by_one(tmp_path, monkeypatch, env_id, kwargs, template,
                                                                  n, batch):
    """``learn --batch B`` simulates each chosen policy's B trials at once where the world
    allows (:func:`isreplay.learn.batch_trials`); the store, every policy and the result
    are those of the trials run one by one through ``env.step``, and so is a rerun that
    continues part way through a batch."""
    import isreplay.learn as L
    from isreplay.policies import FSCPolicy

    template = template if template is not None else FSCPolicy.uniform(3, 3, 2)
    source = 0 if env_id != "isreplay/MarketSpread-v0" else 1

    def run(folder, vectorised: bool):
        if not vectorised:
            monkeypatch.setattr(L, "vector_rollout", lambda env, policy: None)
        env = make_env(env_id, kwargs)
        store = Store.create(tmp_path / folder, store_info_for_env(env, env_id, kwargs, None))
        first = learn(env, store, template, n // 2 + 1, source=source, seed=3, batch=batch, trust_radius=0.5)
        more = learn(env, store, template, n, source=source, seed=3, batch=batch, trust_radius=0.5)
        monkeypatch.undo()
        return first.iterations + more.iterations, more.best, store.load().batch

    fast, slow = run("fast", True), run("slow", False)
    assert L.batch_trials(make_env(env_id, kwargs), template, 3, 0, batch) is not None
    assert [it.policy_id for it in fast[0]] == [it.policy_id for it in slow[0]]
    np.testing.assert_array_equal(fast[1].params, slow[1].params)
    for f in ("observations", "actions", "rewards", "offsets"):
        np.testing.assert_array_equal(getattr(fast[2], f), getattr(slow[2], f))
    def seeds(folder):
        return sorted(s for p in (tmp_path / folder / "trials").glob("*.parquet")
                      for s in pq.read_table(p, columns=["seed"]).column(0).to_pylist())

    assert seeds("fast") == seeds("slow") and len(set(seeds("fast"))) == n  # each trial its own world seed


def test_toy_text_batches_run_one_by_one():
    """Gymnasium's toy-text worlds have a vectorised simulator whose trials differ from
    env.step's, so learn's batches there run through env.step (the same trials as batch 1)."""
    import isreplay.learn as L
    from isreplay.simulate import vector_rollout

    env, policy = make_env("FrozenLake-v1"), TabularPolicy.uniform(16, 4)
    assert vector_rollout(env, policy) is not None and not vector_rollout(env, policy).same_as_env
    assert L.batch_trials(env, policy, 3, 0, 4) is None


def test_learn_continues_from_the_stored_last_policy(tmp_path):
    """A rerun on the same store starts its first step from the last stored trial's policy."""
    env = make_env(LR)
    store = Store.create(tmp_path / "s", store_info_for_env(env, LR, {}, None))
    template = TabularPolicy.uniform(2, 2)
    first = learn(env, store, template, 6, seed=1, trust_radius=0.3)
    more = learn(env, store, template, 7, seed=1, trust_radius=0.3)
    nat = NaturalCoordinates(template.constraints())
    dz = _dist(nat, more.iterations[0].policy.params, first.iterations[-1].policy.params)
    assert 0 < dz <= 0.3 * np.sqrt(TRUST_DECAY / (TRUST_DECAY + 6)) + 1e-9


@pytest.mark.parametrize("extra, needle", [
    (["--trust-decay", "10"], "--trust-decay shapes --trust-radius's shrink; give --trust-radius too"),
    (["--trust-radius", "0"], "--trust-radius must be a positive number"),
    (["--trust-radius", "0.2", "--explore", "random"], "--trust-radius applies to one-source greedy learning"),
    (["--batch", "5", "--learner", "reinforce"], "--batch applies to one-source greedy learning"),
    (["--trust-geometry", "row"], "--trust-geometry shapes --trust-radius's steps; give --trust-radius too"),
    (["--trust-radius", "0.2", "--trust-geometry", "row", "--learner", "reinforce"],
     "--trust-radius and --trust-geometry apply to one-source greedy learning"),
])
def test_cli_refuses_trust_options_where_they_do_not_apply(capsys, tmp_path, extra, needle):
    code, _, err = _cli(capsys, ["learn", LR, "--store", tmp_path / "s", "--policy-class", "tabular", "--trials", "3",
                                 *extra])
    assert code == 1, err
    assert needle in err and "Traceback" not in err and len(err.strip().splitlines()) == 1
    assert not (tmp_path / "s").exists()


def test_cli_learn_with_a_trust_region_writes_its_step(capsys, tmp_path):
    out = tmp_path / "p.json"
    code, stdout, err = _cli(capsys, ["learn", LR, "--store", tmp_path / "s", "--policy-class", "tabular",
                                      "--trials", "12", "--seed", "0", "--trust-radius", "0.5", "--batch", "3",
                                      "--out", out, "--json"])
    assert code in (0, None), err
    d = json.loads(stdout)
    assert d["n_trials"] == 12 and len(d["returns"]) == 12
    ids = pq.read_table(tmp_path / "s" / "trials", columns=["policy_id"])["policy_id"].to_pylist()
    assert len(ids) == 12 and all(ids[k] == ids[k - k % 3] for k in range(12))  # one policy per batch of 3
    assert json.loads(out.read_text())["class"] == "tabular"


def test_cli_names_the_trust_geometries_it_takes(capsys, tmp_path):
    code, _, err = _cli(capsys, ["learn", LR, "--store", tmp_path / "s", "--policy-class", "tabular", "--trials", "3",
                                 "--trust-radius", "0.2", "--trust-geometry", "diag"])
    assert code == 2 and "'diag' is not one of 'whole', 'row'" in " ".join(err.split()), err
    assert not (tmp_path / "s").exists()


@pytest.mark.slow
def test_market_table_by_trust_region_ends_near_the_best_threshold(tmp_path):
    """Issue 16, fig 5.5 at noise 0.2: ``learn --trust-radius 0.3 --batch 20 --trials
    4000`` from the uniform table writes a table within 2 a day of the best threshold
    (k = 1, exact −33.84), judged by the exact market chain."""
    from isreplay.api import learn_in_env
    from isreplay.worlds.market import threshold_policy
    from isreplay.worlds.market_exact import market_exact

    res, _ = learn_in_env("isreplay/Market-v0", tmp_path / "s", "tabular", 4000, env_kwargs={"noise": 0.2}, seed=0,
                          trust_radius=0.3, batch=20)
    best = max(market_exact(threshold_policy(k), 0.2).profit for k in (1, 2, 3))
    assert best - market_exact(res.best, 0.2).profit <= 2.0


def test_the_stopping_rule_counts_searches_not_a_batchs_repeats(tmp_path):
    """§5.2.3's rule over 5 trials: with batches of 5 a batch's repeats (same policy, same
    estimate) would look stable at once; it needs 5 searches, so 3 batches do not stop."""
    env = make_env(LR)
    store = Store.create(tmp_path / "s", store_info_for_env(env, LR, {}, None))
    res = learn(env, store, TabularPolicy.uniform(2, 2), 15, seed=0, batch=5, trust_radius=0.01, until_stable=5)
    assert not res.stopped_stable and res.n_trials == 15
