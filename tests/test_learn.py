"""The learning loop: incremental caches, resuming, and the left-right result of thesis §2.7."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time

import numpy as np
import pytest

from isreplay.api import store_info_for_env
from isreplay.estimators import ReplayData
from isreplay.exact import exact_returns
from isreplay.data import TrialBatch
from isreplay.learn import IncrementalReplay, is_stable, learn, reinforce
from isreplay.policies import TabularPolicy
from isreplay.simulate import run_trial
from isreplay.store import Store, policy_id_for
from isreplay.worlds import finite_model, make_env

LR = "isreplay/LeftRight-v0"


def _store(tmp_path, env, env_id=LR):
    return Store.create(tmp_path / "s", store_info_for_env(env, env_id, {}, None))


def _three_trial_store(tmp_path, seed: int):
    """A left-right store of one trial from each of three random tables: (env, store, rng, tables)."""
    env = make_env(LR)
    store = _store(tmp_path, env)
    rng = np.random.default_rng(seed)
    pols = [TabularPolicy(rng.dirichlet([1, 1], size=2)) for _ in range(3)]
    for p in pols:
        store.append([run_trial(env, p, rng, seed=int(rng.integers(1e6)))], p)
    return env, store, rng, pols


@pytest.mark.parametrize("reuse", [False, True])
def test_incremental_cache_equals_a_full_recompute(tmp_path, reuse):
    env, store, rng, pols = _three_trial_store(tmp_path, 0)
    inc = IncrementalReplay(store.load(), reuse_columns=reuse)
    new = TabularPolicy(rng.dirichlet([1, 1], size=2))
    # repeats, a run of one policy (its kept column), and new ones
    for k, p in enumerate([pols[0], pols[1], pols[0], new, new, new, TabularPolicy(rng.dirichlet([1, 1], size=2)),
                           pols[2]]):
        t = run_trial(env, p, rng, seed=k)
        store.append([t], p)
        data = inc.add(t, p, policy_id_for(p.to_spec()))
        fresh = store.load()
        fresh._log_density = None
        order = np.argsort(np.array(fresh.trial_ids))
        # same trials (store order may differ from append order only by file name ties)
        np.testing.assert_allclose(np.sort(data.log_density), np.sort(fresh.log_density), rtol=1e-12)
        assert data.n_trials == fresh.n_trials == 4 + k
        del order
    if reuse:  # learn --batch: the last policy's column is kept for its next trial
        assert inc._column[0] == policy_id_for(pols[2].to_spec())
    else:  # batch 1: every column fresh, so learning is bit-for-bit what it was
        assert inc._column is None


def test_the_grown_batch_is_the_concatenation_and_keeps_earlier_views(tmp_path):
    """IncrementalReplay grows its trials in buffers of doubling capacity: after every add
    the batch equals all the trials concatenated (values and dtypes: a loaded store's
    small ints and float32 rewards widen as a concatenation would), and a batch handed
    out earlier still holds exactly its own trials."""
    env, store, rng, pols = _three_trial_store(tmp_path, 2)
    loaded = store.load()
    trials = [loaded.batch.trial(i) for i in range(loaded.n_trials)]
    inc = IncrementalReplay(loaded)
    kept = []
    for k in range(40):
        p = pols[k % 3]
        t = run_trial(env, p, rng, seed=100 + k)
        batch = inc.add(t, p, policy_id_for(p.to_spec())).batch
        trials.append(t)
        want = TrialBatch.from_trials(trials, batch.n_actions, batch.n_observations, batch.sources)
        for f in ("observations", "actions", "rewards", "offsets", "returns"):
            got, exp = getattr(batch, f), getattr(want, f)
            np.testing.assert_array_equal(got, exp)
            assert got.dtype == np.result_type(getattr(loaded.batch, f).dtype, exp.dtype), f
        kept.append((batch, want))
    for batch, want in kept:  # earlier batches are unchanged by the later appends
        np.testing.assert_array_equal(batch.actions, want.actions)
        np.testing.assert_array_equal(batch.offsets, want.offsets)


def test_incremental_prefix_denominators_equal_a_full_recompute(tmp_path, monkeypatch):
    """Above :data:`INCREMENTAL_PREFIX_ELEMENTS` the per-decision denominators log p̄_t(hⁱ)
    grow a trial at a time; they equal :func:`compute_prefix_log_density` (up to rounding),
    repeated and new behaviour policies alike."""
    import isreplay.learn as L
    from isreplay.per_decision import _PREFIX_DENSITY, compute_prefix_log_density, prefix_log_density

    monkeypatch.setattr(L, "INCREMENTAL_PREFIX_ELEMENTS", 0)
    env, store, rng, pols = _three_trial_store(tmp_path, 1)
    data = store.load()
    prefix_log_density(data)
    inc = IncrementalReplay(data)
    for k in range(6):
        p = pols[k % 2] if k < 3 else TabularPolicy(rng.dirichlet([1, 1], size=2))
        t = run_trial(env, p, rng, seed=k)
        data = inc.add(t, p, policy_id_for(p.to_spec()))
        grown = _PREFIX_DENSITY.get(data)
        assert grown is not None  # grown, not left to a recompute
        np.testing.assert_allclose(grown, compute_prefix_log_density(data), rtol=1e-12, atol=1e-12)


@pytest.mark.parametrize("normalized", [True, False])
def test_stored_policy_weights_kept_by_the_loop_equal_a_fresh_scoring(tmp_path, monkeypatch, normalized):
    """Above STORED_WEIGHTS_MIN (trial, policy) pairs the loop keeps every stored trial's
    likelihood under every stored policy (StoredWeights) and the bounded search scores its
    starts from it: the same estimates and Σw̃² as scoring each stored policy afresh, for
    repeated policies, new ones, a policy that cannot produce the earlier trials (zero
    probabilities: its column starts at −inf) and trials that rescale a column. Where the
    log-densities spread too widely it scores afresh; past STORED_WEIGHTS_MAX it is dropped."""
    import isreplay.estimators as E
    import isreplay.learn as L
    from isreplay.multi import start_values

    monkeypatch.setattr(L, "STORED_WEIGHTS_MIN", 0)
    env, store, rng, pols = _three_trial_store(tmp_path, 2)
    inc = IncrementalReplay(store.load())
    blind = TabularPolicy(np.array([[0.0, 1.0], [0.0, 1.0]]))  # always right: most earlier trials impossible
    seq = [pols[0], pols[1], blind, blind, pols[0]] + [TabularPolicy(rng.dirichlet([1, 1], size=2)) for _ in range(4)]
    template = TabularPolicy.uniform(2, 2)
    for k, p in enumerate(seq):
        t = run_trial(env, p, rng, seed=100 + k)
        data = inc.add(t, p, policy_id_for(p.to_spec()))
        assert data._stored_weights is inc._stored and (inc._stored.n, inc._stored.p) == (data.n_trials, len(data.policies))
        fresh = ReplayData(data.batch, data.policies, data.policy_index, policy_ids=data.policy_ids)
        _, keys, values, ssq = start_values(data, template, normalized)
        _, keys0, values0, ssq0 = start_values(fresh, template, normalized)
        np.testing.assert_array_equal(keys, keys0)
        np.testing.assert_allclose(values, values0, rtol=1e-10, atol=1e-12)
        np.testing.assert_allclose(ssq, ssq0, rtol=1e-10)
    sw = data._stored_weights
    assert sw.sums(data.log_density, data.batch.returns) is not None
    assert sw.sums(data.log_density + np.linspace(0, E.STORED_WEIGHTS_SPREAD + 1, data.n_trials),
                   data.batch.returns) is None  # too wide a spread: scored afresh
    assert sw.sums(data.log_density[:-1], data.batch.returns) is None  # not these trials
    monkeypatch.setattr(E, "STORED_WEIGHTS_MAX", sw.allocated)  # no room to grow
    for k in range(40):
        p = TabularPolicy(rng.dirichlet([1, 1], size=2))
        data = inc.add(run_trial(env, p, rng, seed=200 + k), p, policy_id_for(p.to_spec()))
    assert inc._stored is False and data._stored_weights is None  # dropped, and never rebuilt
    _, _, values, _ = start_values(data, template, normalized)
    _, _, values0, _ = start_values(ReplayData(data.batch, data.policies, data.policy_index), template, normalized)
    np.testing.assert_allclose(values, values0, rtol=1e-12)  # the loop's denominators, grown: rounding apart


def test_stored_policy_weights_are_not_built_past_their_memory_cap(tmp_path, monkeypatch):
    """A store already past STORED_WEIGHTS_MAX when the loop would keep its weights (a
    resumed run on a large store) is scored afresh: nothing of that size is allocated."""
    import isreplay.estimators as E
    import isreplay.learn as L

    monkeypatch.setattr(L, "STORED_WEIGHTS_MIN", 0)
    monkeypatch.setattr(E, "STORED_WEIGHTS_MAX", 100)  # 4 trials x 3 policies need 16 x 16 with room
    env, store, rng, pols = _three_trial_store(tmp_path, 3)
    inc = IncrementalReplay(store.load())
    data = inc.add(run_trial(env, pols[0], rng, seed=1), pols[0], policy_id_for(pols[0].to_spec()))
    assert inc._stored is False and data._stored_weights is None
    with pytest.raises(ValueError, match="more than StoredWeights keeps"):
        E.StoredWeights(np.zeros((4, 3)))


def test_greedy_normalized_reaches_95_percent_of_the_optimum_within_10_trials():
    """Thesis §2.7/fig 2.4: the greedy normalised estimator maximises the return quickly.
    Measured as the best exact return among the policies tried in the first 10 trials."""
    env = make_env(LR)
    model = finite_model(env)
    hits = 0
    import tempfile

    for seed in range(10):
        with tempfile.TemporaryDirectory() as d:
            store = Store.create(os.path.join(d, "s"), store_info_for_env(env, LR, {}, None))
            r = learn(env, store, TabularPolicy.uniform(2, 2), 10, seed=seed,
                      random_policy=lambda g: TabularPolicy.random(2, 2, g))  # as `isreplay learn` does
            best = max(exact_returns(model, it.policy)[0] for it in r.iterations)
            hits += best >= 0.95 * 70.09
    assert hits >= 8


def test_a_flat_estimate_makes_the_loop_explore(tmp_path):
    """With one stored trial (or all returns equal) eq. 2.2 is constant: no direction to
    climb, so the loop draws a random policy rather than repeating the first one."""
    env = make_env(LR)
    store = _store(tmp_path, env)
    r = learn(env, store, TabularPolicy.uniform(2, 2), 2, seed=0, random_policy=lambda g: TabularPolicy.random(2, 2, g))
    assert not np.allclose(r.iterations[1].policy.params, r.iterations[0].policy.params)
    assert r.iterations[1].estimate is None  # explored, not optimised


def test_search_tol_is_the_loops_search_tolerance(tmp_path):
    """``learn(search_tol=…)`` is the tolerance of each iteration's search: the third
    policy is the direct ``optimize_policy(ftol=…)`` optimum of the first two trials,
    and a loose and a tight tolerance choose different policies."""
    from isreplay.search import optimize_policy

    env = make_env(LR)
    chosen = {}
    for tol in (0.5, 1e-9):
        store = Store.create(tmp_path / f"s{tol:g}", store_info_for_env(env, LR, {}, None))
        sampler = lambda g: TabularPolicy.random(2, 2, g)  # noqa: E731
        learn(env, store, TabularPolicy.uniform(2, 2), 2, seed=4, random_policy=sampler)
        data = store.load()
        r = learn(env, store, TabularPolicy.uniform(2, 2), 3, seed=4, search_tol=tol, random_policy=sampler)
        assert r.iterations[0].estimate is not None  # optimised, not explored
        # the loop's single-source search is on the per-decision estimate (learn.PER_DECISION)
        want = optimize_policy(data, TabularPolicy.uniform(2, 2), ftol=tol, per_decision=True).policy
        np.testing.assert_allclose(r.iterations[0].policy.params, want.params, atol=1e-12)
        chosen[tol] = r.iterations[0].policy.params
    assert not np.allclose(chosen[0.5], chosen[1e-9], atol=1e-3)


def test_learn_continues_where_it_stopped(tmp_path):
    env = make_env(LR)
    store = _store(tmp_path, env)
    learn(env, store, TabularPolicy.uniform(2, 2), 4, seed=3)
    r = learn(env, store, TabularPolicy.uniform(2, 2), 7, seed=3)
    assert [it.trial_number for it in r.iterations] == [5, 6, 7]
    assert store.load().n_trials == 7
    assert learn(env, store, TabularPolicy.uniform(2, 2), 7, seed=3).iterations == []


def test_interrupted_learn_loses_no_trial_and_continues(tmp_path):
    """Kill `isreplay learn` mid-run: every stored trial is whole; rerunning reaches N."""
    store = tmp_path / "s"
    cmd = [sys.executable, "-m", "isreplay.cli", "learn", LR, "--store", str(store), "--policy-class", "tabular",
           "--trials", "400", "--seed", "1"]
    proc = subprocess.Popen(cmd, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
    deadline = time.time() + 60
    while time.time() < deadline:
        files = list((store / "trials").glob("*.parquet")) if (store / "trials").exists() else []
        if len(files) >= 5:
            break
        time.sleep(0.05)
    proc.send_signal(signal.SIGINT)
    proc.wait(30)
    s = Store.open(store)
    assert s.validate() == []
    n_before = s.load().n_trials
    assert 5 <= n_before < 400
    subprocess.run(cmd[:-4] + ["--trials", str(n_before + 3), "--seed", "1", "--json"], check=True, capture_output=True)
    data = s.load()
    assert data.n_trials == n_before + 3 and len(set(data.trial_ids)) == n_before + 3
    # a SIGKILL as well
    proc = subprocess.Popen(cmd, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    time.sleep(2.0)
    proc.kill()
    proc.wait(30)
    assert s.validate() == []


def test_reinforce_runs_and_resumes(tmp_path):
    env = make_env(LR)
    store = _store(tmp_path, env)
    init = TabularPolicy.uniform(2, 2)
    a = reinforce(env, store, init, 6, seed=2, step_size=0.001)
    b = reinforce(env, store, init, 9, seed=2, step_size=0.001)
    assert [it.trial_number for it in b.iterations] == [7, 8, 9]
    # the resumed run rebuilt θ from the stored trials: its first policy is the one
    # the uninterrupted run would have used next
    assert not np.allclose(a.best.params, init.params)
    assert np.allclose(b.iterations[0].policy.params, a.best.params)


def test_stopping_rule_of_section_5_2_3():
    p = [np.array([0.5, 0.5])] * 21
    assert is_stable(p, [1.0] * 21, window=20)
    assert not is_stable(p, [1.0] * 20 + [1.2], window=20)
    assert not is_stable(p[:-1] + [np.array([0.52, 0.48])], [1.0] * 21, window=20)
    assert not is_stable(p[:10], [1.0] * 10, window=20)


# An 11-delivery 2-state controller for load-unload (a local optimum greedy runs settle
# on: it bumps the right wall once per 9-step cycle; the optimum, 13, needs 8-step cycles).
TRAP_11 = {
    "class": "fsc",
    "action_probs": [[[1, 0], [0, 1]], [[1, 0], [0, 1]], [[0, 1], [1, 0]], [[1, 0], [0, 1]], [[1, 0], [0, 1]]],
    "memory_probs": [[[0, 1], [0, 1]], [[0, 1], [1, 0]], [[0, 1], [1, 0]], [[0, 1], [0, 1]], [[1, 0], [1, 0]]],
    "initial_memory": [1, 0],
}


def test_neighbours_move_one_decision_to_another_vertex():
    from isreplay.learn import neighbours
    from isreplay.policies import BoltzmannPolicy, FactoredPolicy, FSCPolicy

    rng = np.random.default_rng(0)
    p = FSCPolicy.random(5, 2, 2, rng)  # a controller: every distribution is a decision of its own
    blocks = p.constraints(1e-3).blocks
    nbs = neighbours(p, 1e-3)
    assert len(nbs) == len(blocks)  # two entries each: one other vertex per distribution
    moved = set()
    for q in nbs:
        changed = [(s, e) for s, e in blocks if not np.allclose(q.params[s:e], p.params[s:e])]
        assert len(changed) == 1
        s, e = changed[0]
        block = q.params[s:e]
        assert np.isclose(block.sum(), 1.0) and np.isclose(block.min(), 1e-3)
        assert int(np.argmax(block)) != int(np.argmax(p.params[s:e]))
        moved.add((s, e))
    assert moved == set(blocks)

    # a factored table: one decision is an observation's joint action (move, memory write)
    f = FactoredPolicy.random(10, [2, 2], rng)
    fb = f.constraints(1e-3).blocks
    nbs = neighbours(f, 1e-3)
    assert len(nbs) == 10 * 3
    for q in nbs:
        changed = {i for i, (s, e) in enumerate(fb) if int(np.argmax(q.params[s:e])) != int(np.argmax(f.params[s:e]))}
        assert changed and len({i % 10 for i in changed}) == 1  # one observation, one or both factors
    assert len({tuple(np.round(q.params, 9)) for q in nbs}) == 30
    moves = [sum(int(np.argmax(q.params[s:e]) != np.argmax(f.params[s:e])) for s, e in fb) for q in nbs]
    assert moves == [1] * 20 + [2] * 10  # single moves first, then a move and a write together

    b = BoltzmannPolicy.from_spec({"class": "boltzmann", "features": "leftright_full", "weights": [0.5, -1.0]})
    assert neighbours(b) == []  # no simplex to move on
    one_state = FSCPolicy.random(3, 2, 1, rng)  # memory blocks of size 1 cannot move
    for q in neighbours(one_state, 1e-3):
        np.testing.assert_allclose(q.params[6:], one_state.params[6:])


def test_untried_neighbours_leave_out_the_stored_ones(tmp_path):
    from isreplay.learn import neighbours, untried_neighbours
    from isreplay.policies import FSCPolicy

    env_id = "isreplay/LoadUnload-v0"
    env = make_env(env_id)
    store = _store(tmp_path, env, env_id)
    rng = np.random.default_rng(3)
    p = FSCPolicy.random(5, 2, 2, rng)
    nbs = neighbours(p, 1e-3)
    near = nbs[4].with_params(nbs[4].params + np.r_[0.01, -0.01, np.zeros(len(p.params) - 2)])  # within tolerance
    for q in (nbs[1], near):
        store.append([run_trial(env, q, rng, seed=0)], q)
    left = untried_neighbours(store.load(), p, 1e-3)
    assert len(left) == len(nbs) - 2
    assert not any(np.allclose(q.params, nbs[k].params) for q in left for k in (1, 4))


def _trap_store(tmp_path):
    """A load-unload store: one near-uniform controller's trial, then two trials of the
    11-delivery trap controller. Returns (env, store, trap, rng, the trap's returns)."""
    from isreplay.policies import FSCPolicy, policy_from_spec

    env_id = "isreplay/LoadUnload-v0"
    env = make_env(env_id)
    store = _store(tmp_path, env, env_id)
    trap = policy_from_spec(TRAP_11)
    trap = trap.with_params(trap.constraints(1e-3).project(trap.params))
    rng = np.random.default_rng(1)
    uniform = FSCPolicy.random(5, 2, 2, rng, concentration=100.0)
    store.append([run_trial(env, uniform, rng, seed=1)], uniform)
    returns = []
    for s in (2, 3):
        t = run_trial(env, trap, rng, seed=s)
        store.append([t], trap)
        returns.append(float(t.returns[0]))
    return env, store, trap, rng, returns


@pytest.mark.parametrize("window, explored", [(2, True), (0, False)])
def test_a_stalled_estimate_makes_the_loop_try_a_neighbour(tmp_path, window, explored):
    """Load-unload is deterministic: once greedy search sits on a near-deterministic
    controller, its trials repeat the same return, which is also the estimate's maximum
    (eq. 2.2 cannot exceed the best observed return), so greedy search alone never
    leaves it. After ``stall_window`` such trials the loop runs a neighbour instead."""
    from isreplay.policies import FSCPolicy

    env, store, trap, rng, returns = _trap_store(tmp_path)
    assert returns == [11.0, 11.0]  # precondition: the trap's trials repeat themselves
    assert exact_returns(finite_model(env), trap)[0] < 11.0
    r = learn(env, store, FSCPolicy.random(5, 2, 2, rng), 4, seed=0, stall_window=window)
    (it,) = r.iterations
    assert it.estimate == pytest.approx(11.0, rel=1e-9)
    assert it.explored is explored
    assert (r.to_dict(("deliveries",))["neighbour_trials"] == [4]) is explored
    greedy = it.greedy if explored else it.policy
    differs = int(np.sum([not np.allclose(it.policy.params[s:e], greedy.params[s:e])
                          for s, e in greedy.constraints().blocks]))
    assert differs == (1 if explored else 0)


def test_a_stalled_loop_tries_each_neighbour_once(tmp_path):
    """While the greedy choice is stalled (the 11-delivery controller, then a
    12-delivery one), its neighbours are run one at a time, none twice."""
    from isreplay.learn import NEIGHBOUR_TOL
    from isreplay.policies import FSCPolicy

    env, store, _, rng, _ = _trap_store(tmp_path)
    # on the whole-history estimate, which stalls on these controllers (the per-decision
    # default leaves the trap with fewer neighbour trials)
    r = learn(env, store, FSCPolicy.random(5, 2, 2, rng), 40, seed=0, stall_window=2, per_decision=False)
    tried = [it.policy.params for it in r.iterations if it.explored]
    assert len(tried) >= 8  # drawn with replacement from ~21, eight or more would repeat in most runs
    for i in range(len(tried)):
        for j in range(i):
            assert np.abs(tried[i] - tried[j]).max() > NEIGHBOUR_TOL


def test_final_choice_prefers_the_supported_policy_to_the_lucky_one(tmp_path):
    """What `learn --out` writes (one source): the largest R̂ − c·σ̂·√Σw̃² among the greedy
    optimum and the stored policies. A greedy optimum whose estimate one lucky trial
    carries (Σw̃² = 1) loses to a stored policy that eight trials support."""
    from isreplay.estimators import MixtureEstimator
    from isreplay.learn import FINAL_PESSIMISM, final_choice, pessimistic_score

    env = make_env(LR)
    store = _store(tmp_path, env)
    rng = np.random.default_rng(0)
    steady = TabularPolicy([[0.4, 0.6], [0.99, 0.01]])
    for s in range(8):
        store.append([run_trial(env, steady, rng, seed=s)], steady)
    data = store.load()
    r = data.batch.returns[:, 0]
    sigma = float(r.std())
    assert sigma > 0
    est = MixtureEstimator().estimate(steady, data).sources["reward"]
    v, ssq = est.value, est.sum_sq_weights
    assert ssq == pytest.approx(1 / 8)
    # an estimate 0.2 σ̂ higher, that one trial carries: worse at c = 1 (1 − 1/√8 > 0.2)
    lucky, lucky_value, lucky_ssq = TabularPolicy([[0.9, 0.1], [0.9, 0.1]]), v + 0.2 * sigma, 1.0
    assert pessimistic_score(v, ssq, sigma) == pytest.approx(v - FINAL_PESSIMISM * sigma * np.sqrt(1 / 8))
    best, value = final_choice(data, steady, lucky, lucky_value, lucky_ssq, {0: (v, ssq)}, 0)
    assert np.allclose(best.params, steady.params) and value == pytest.approx(v)
    best0, value0 = final_choice(data, steady, lucky, lucky_value, lucky_ssq, {0: (v, ssq)}, 0, c=0.0)
    assert best0 is lucky and value0 == lucky_value  # c = 0: the plain estimate decides
