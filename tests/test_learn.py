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
from isreplay.learn import IncrementalReplay, is_stable, learn, reinforce
from isreplay.policies import TabularPolicy
from isreplay.simulate import run_trial
from isreplay.store import Store, policy_id_for
from isreplay.worlds import finite_model, make_env

LR = "isreplay/LeftRight-v0"


def _store(tmp_path, env, env_id=LR):
    return Store.create(tmp_path / "s", store_info_for_env(env, env_id, {}, None))


def test_incremental_cache_equals_a_full_recompute(tmp_path):
    env = make_env(LR)
    store = _store(tmp_path, env)
    rng = np.random.default_rng(0)
    pols = [TabularPolicy(rng.dirichlet([1, 1], size=2)) for _ in range(3)]
    for p in pols:
        store.append([run_trial(env, p, rng, seed=int(rng.integers(1e6)))], p)
    inc = IncrementalReplay(store.load())
    for k in range(6):
        p = pols[k % 2] if k < 3 else TabularPolicy(rng.dirichlet([1, 1], size=2))  # repeats and new ones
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
