"""A policy's random draws must not be its world's (a silently wrong number found in issue 16).

Gymnasium seeds ``env.np_random`` with ``SeedSequence(seed)``, which is
``numpy.random.default_rng(seed)``'s stream. The learning loop's policy draws from
``default_rng(s)`` for the trial seeded ``s``; when the world was reset with ``s`` too,
each action reused the uniform behind the world's last hidden draw. On the tiger a
uniform policy then "earned" −432 a trial against its exact −303, and every estimate
and search on such trials was wrong. These tests run the paths a user runs (``learn``,
``simulate``, REINFORCE, Q-learning) and compare their trials with exact values; Q-learning's first episode takes
``world_seed`` the same way (``isreplay.baselines.q_learning``).
"""

from __future__ import annotations

import numpy as np
import pyarrow.parquet as pq
import pytest

from isreplay import api
from isreplay.api import store_info_for_env
from isreplay.exact import exact_returns
from isreplay.learn import SEED_STRIDE, learn, reinforce
from isreplay.policies import TabularPolicy
from isreplay.simulate import world_seed
from isreplay.store import Store
from isreplay.worlds import finite_model, make_env

TIGER = "isreplay/Tiger-v0"


def _uniform(env) -> TabularPolicy:
    return TabularPolicy.uniform(env.observation_space.n, env.action_space.n)


def _within(returns: np.ndarray, exact: float, k: float = 4.0) -> bool:
    return abs(returns.mean() - exact) <= k * returns.std(ddof=1) / np.sqrt(len(returns))


def test_world_seed_is_not_the_policys_stream():
    for s in (0, 1, 7, SEED_STRIDE * 3 + 5, 2**63 - 1):
        w = world_seed(s)
        assert 0 <= w < 2**63 and w != s and world_seed(s) == w  # an int64, reproducible
        assert np.random.default_rng(w).random() != np.random.default_rng(s).random()
    assert len({world_seed(s) for s in range(10_000)}) == 10_000


def test_learn_gathers_trials_from_the_policy_it_records(tmp_path):
    """300 trials of the uniform tiger policy through ``learn`` (random exploration that
    always draws it): their mean is the exact value within 4 standard errors (the
    coupled streams gave −432 against −303, about 14 standard errors off)."""
    env = make_env(TIGER)
    uniform = _uniform(env)
    exact = float(exact_returns(finite_model(env), uniform)[0])
    store = Store.create(tmp_path / "s", store_info_for_env(env, TIGER, {}, None))
    learn(env, store, uniform, 300, seed=0, explore="random", random_policy=lambda rng: uniform)
    returns = store.load().batch.returns[:, 0]
    assert len(returns) == 300 and _within(returns, exact), (returns.mean(), exact)


def test_reinforce_with_a_zero_step_runs_the_policy_it_records(tmp_path):
    env = make_env(TIGER)
    uniform = _uniform(env)
    exact = float(exact_returns(finite_model(env), uniform)[0])
    store = Store.create(tmp_path / "s", store_info_for_env(env, TIGER, {}, None))
    reinforce(env, store, uniform, 300, seed=3, step_size=0.0)
    returns = store.load().batch.returns[:, 0]
    assert _within(returns, exact), (returns.mean(), exact)


@pytest.mark.parametrize("method", ["env", "auto"])
def test_simulate_trials_one_by_one_and_vectorised_match_the_exact_value(tmp_path, method):
    """Every trial a policy-stream seed could couple: the first of each run (trial 0 of
    ``simulate --seed S`` reset the world with S while the policy drew from
    ``default_rng(S)``), here made every trial by simulating one trial per seed."""
    env = make_env(TIGER)
    uniform = _uniform(env)
    exact = float(exact_returns(finite_model(env), uniform)[0])
    returns = []
    for s in range(300):
        api.simulate_to_store(TIGER, uniform, 1, tmp_path / f"s{s}", seed=s, method=method)
        returns.append(Store.open(tmp_path / f"s{s}").load().batch.returns[0, 0])
    assert _within(np.array(returns), exact), (np.mean(returns), exact)


def test_the_stored_seed_replays_the_world(tmp_path):
    """``env.reset(seed=trial.seed)`` with the stored actions gives back the stored
    observations and rewards (the tiger's listening is noisy, its doors random)."""
    env = make_env(TIGER)
    uniform = _uniform(env)
    store = Store.create(tmp_path / "s", store_info_for_env(env, TIGER, {}, None))
    learn(env, store, uniform, 20, seed=1, explore="random", random_policy=lambda rng: uniform)
    rows = pq.read_table(tmp_path / "s" / "trials", columns=["seed", "observations", "actions", "rewards_reward"])
    assert rows.num_rows == 20
    for seed, observations, actions, stored in zip(*(rows[c].to_pylist() for c in rows.column_names)):
        obs, _ = env.reset(seed=int(seed))
        seen, rewards = [obs], []
        for a in actions:
            obs, r, term, trunc, _ = env.step(int(a))
            seen.append(obs)
            rewards.append(float(np.atleast_1d(r)[0]))
        np.testing.assert_array_equal(seen[:-1], observations)
        np.testing.assert_allclose(rewards, stored)
