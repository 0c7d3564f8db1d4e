"""The vectorised ``simulate`` (issue 15): the same trials as the one-by-one path for a
seed, the world's exact value within 3 standard errors, stores that validate, large
files, and the one-by-one path kept for worlds it cannot simulate."""

from __future__ import annotations

import json

import numpy as np
import pyarrow.parquet as pq
import pytest

from isreplay import api, simulate
from isreplay.cli import main
from isreplay.data import TrialBatch
from isreplay.errors import PolicyError, StoreError
from isreplay.exact import exact_returns
from isreplay.policies import BoltzmannPolicy, FactoredPolicy, FSCPolicy, MixturePolicy, TabularPolicy
from isreplay.simulate import iter_trial_batches, iter_trials, vector_rollout
from isreplay.store import Store
from isreplay.worlds import finite_model, make_env

from helpers import random_model, tree_digest

LR = "isreplay/LeftRight-v0"

def run(capsys, *args):
    with pytest.raises(SystemExit) as exc:
        main([str(a) for a in args])
    out = capsys.readouterr()
    return exc.value.code, out.out, out.err


def one_by_one(env, policy, n, seed):
    """The trials simulate_to_store ran one by one before issue 15 (groups of 1,000)."""
    out = []
    for start in range(0, n, api.TRIALS_PER_FILE):
        out += list(iter_trials(env, policy, min(api.TRIALS_PER_FILE, n - start), seed=seed + start))
    return out


def assert_same_trials(batches, trials):
    k = 0
    for batch, seeds in batches:
        for i in range(batch.n_trials):
            got, want = batch.trial(i), trials[k]
            assert seeds[i] == want.seed
            np.testing.assert_array_equal(got.observations, want.observations)
            np.testing.assert_array_equal(got.actions, want.actions)
            np.testing.assert_array_equal(got.rewards, want.rewards)
            k += 1
    assert k == len(trials)


def _mixture(rng):
    return MixturePolicy([TabularPolicy.random(7, 3, rng), TabularPolicy.random(7, 3, rng)], [0.3, 0.7])


CASES = {
    "leftright-tabular": (LR, {"horizon": 20}, lambda rng: TabularPolicy(np.array([[0.4, 0.6], [0.9, 0.1]]))),
    "loadunload-fsc": ("isreplay/LoadUnload-v0", {"horizon": 20}, lambda rng: FSCPolicy.random(5, 2, 2, rng)),
    "tiger-fsc": ("isreplay/Tiger-v0", None, lambda rng: FSCPolicy.random(3, 3, 2, rng)),
    "tiger-factored": ("isreplay/Tiger-v0", None, lambda rng: FactoredPolicy([rng.dirichlet(np.ones(3), size=3)])),
    "cooperate-mixture": ("isreplay/Cooperate-v0", None, _mixture),
    "leftrightfull-boltzmann": ("isreplay/LeftRightFull-v0", {"horizon": 20}, lambda rng: BoltzmannPolicy.random("leftright_full", rng)),
    "robot-boltzmann": ("isreplay/RobotCollision-v0", {"horizon": 10}, lambda rng: BoltzmannPolicy.random("robot", rng)),
    "leftright-time-limit": (LR, {"max_episode_steps": 7}, lambda rng: TabularPolicy.uniform(2, 2)),
    "market-tabular": ("isreplay/Market-v0", {"noise": 0.7, "horizon": 12}, lambda rng: TabularPolicy.random(7, 3, rng)),
    "market-orders-fsc": ("isreplay/Market-v0", {"observation": "orders", "horizon": 12},
                          lambda rng: FSCPolicy.random(3, 3, 2, rng)),
    "marketspread-tabular": ("isreplay/MarketSpread-v0", {"horizon": 12}, lambda rng: TabularPolicy.random(5, 3, rng)),
}


@pytest.mark.parametrize("case", sorted(CASES))
def test_vectorised_trials_are_the_one_by_one_trials(case):
    """Trial for trial (observations, actions, rewards, seed) across a group of 1,000:
    the rollout reproduces the world's and the policy's draws exactly."""
    env_id, kwargs, make_policy = CASES[case]
    env = make_env(env_id, kwargs)
    policy = make_policy(np.random.default_rng(1))
    rollout = vector_rollout(env, policy)
    assert rollout is not None
    n = 1_100
    assert_same_trials(iter_trial_batches(rollout, n, seed=11), one_by_one(env, policy, n, 11))


def test_a_market_day_cut_short_by_a_time_limit_runs_one_by_one():
    """A time limit shorter than the day ends each trial before its profit is paid; the
    vectorised market pays it at the day's end, so it declines such a world."""
    policy = TabularPolicy.uniform(7, 3)
    assert vector_rollout(make_env("isreplay/Market-v0", {"horizon": 12, "max_episode_steps": 11}), policy) is None
    assert vector_rollout(make_env("isreplay/Market-v0", {"horizon": 12, "max_episode_steps": 12}), policy) is not None


def test_vectorised_trials_of_a_random_world_with_every_kind_of_draw():
    from isreplay.worlds import FiniteWorldEnv

    model = random_model(np.random.default_rng(3), S=4, A=3, X=3, K=2, T=6)
    env = FiniteWorldEnv(model)
    policy = FSCPolicy.random(3, 3, 2, np.random.default_rng(4))
    rollout = vector_rollout(env, policy)
    assert rollout.env_draws == 1 + 7 + 6  # start, 7 observations, 6 moves
    assert_same_trials(iter_trial_batches(rollout, 1_500, seed=5), one_by_one(env, policy, 1_500, 5))


def test_simulate_to_store_writes_the_same_trials_as_the_env_path(tmp_path):
    behaviour = TabularPolicy(np.array([[0.3, 0.7], [0.6, 0.4]]))
    kw = {"horizon": 30}
    fast = api.simulate_to_store(LR, behaviour, 1_200, tmp_path / "fast", seed=9, env_kwargs=kw)
    slow = api.simulate_to_store(LR, behaviour, 1_200, tmp_path / "slow", seed=9, env_kwargs=kw, method="env")
    assert (fast["method"], slow["method"]) == ("vectorized-finite", "env")
    assert fast["mean_return"] == slow["mean_return"]
    a, b = Store.open(tmp_path / "fast").load(), Store.open(tmp_path / "slow").load()
    order_a = np.argsort([int(s) for s in _seeds(tmp_path / "fast")])
    order_b = np.argsort([int(s) for s in _seeds(tmp_path / "slow")])
    for i, j in zip(order_a, order_b):
        ta, tb = a.batch.trial(int(i)), b.batch.trial(int(j))
        np.testing.assert_array_equal(ta.observations, tb.observations)
        np.testing.assert_array_equal(ta.actions, tb.actions)
        np.testing.assert_array_equal(ta.rewards, tb.rewards)
    assert len(list((tmp_path / "fast" / "trials").glob("*.parquet"))) == 1  # one file, not two
    assert len(list((tmp_path / "slow" / "trials").glob("*.parquet"))) == 2


def _seeds(store):
    seeds = []
    for p in sorted((store / "trials").glob("*.parquet")):
        seeds += pq.read_table(p, columns=["seed"]).column("seed").to_pylist()
    return seeds


@pytest.mark.parametrize("env_id, make_policy", [
    (LR, lambda: TabularPolicy(np.array([[0.41, 0.59], [1.0, 0.0]]))),
    ("isreplay/Tiger-v0", lambda: FSCPolicy.random(3, 3, 2, np.random.default_rng(2))),
    ("isreplay/Cooperate-v0", lambda: _mixture(np.random.default_rng(3))),
])
def test_vectorised_simulate_reproduces_the_exact_value(tmp_path, env_id, make_policy):
    """The mean return of 20,000 vectorised trials is within 3 standard errors of the
    world's exact value (isreplay.exact), on every source."""
    policy = make_policy()
    out = api.simulate_to_store(env_id, policy, 20_000, tmp_path / "s", seed=0)
    assert out["method"] == "vectorized-finite"
    returns = Store.open(tmp_path / "s").load().batch.returns
    exact = exact_returns(finite_model(make_env(env_id)), policy)
    stderr = returns.std(axis=0, ddof=1) / np.sqrt(len(returns))
    assert np.all(np.abs(returns.mean(axis=0) - exact) <= 3 * stderr + 1e-12), (returns.mean(axis=0), exact, stderr)


def test_vectorised_robot_reproduces_the_exact_value(tmp_path):
    env = make_env("isreplay/RobotCollision-v0")
    policy = BoltzmannPolicy.random("robot", np.random.default_rng(5))
    out = api.simulate_to_store("isreplay/RobotCollision-v0", policy, 20_000, tmp_path / "s", seed=1)
    assert out["method"] == "vectorized-robot"
    returns = Store.open(tmp_path / "s").load().batch.returns
    exact = env.unwrapped.exact_returns(policy)
    stderr = returns.std(axis=0, ddof=1) / np.sqrt(len(returns))
    assert np.all(np.abs(returns.mean(axis=0) - exact) <= 3 * stderr), (returns.mean(axis=0), exact, stderr)


def test_vectorised_frozen_lake_reproduces_the_exact_value_and_ends_trials(tmp_path):
    """Toy-text trials end at a hole or the goal, as the environment's do (the one
    documented difference: their policy draws are laid out per full time limit)."""
    policy = TabularPolicy.random(16, 4, np.random.default_rng(6))
    out = api.simulate_to_store("FrozenLake-v1", policy, 20_000, tmp_path / "s", seed=2)
    assert out["method"] == "vectorized-toytext"
    batch = Store.open(tmp_path / "s").load().batch
    assert batch.lengths.min() < batch.lengths.max() <= 100
    exact = exact_returns(finite_model(make_env("FrozenLake-v1")), policy)
    r = batch.returns[:, 0]
    assert abs(r.mean() - exact[0]) <= 3 * r.std(ddof=1) / np.sqrt(len(r))
    # a trial is exactly a one-by-one trial where no trial of its group ended early before it
    env = make_env("FrozenLake-v1")
    first = next(iter_trials(env, policy, 1, seed=2))
    (fast, seeds), = list(iter_trial_batches(vector_rollout(env, policy), 1, seed=2))
    np.testing.assert_array_equal(fast.trial(0).actions, first.actions)
    np.testing.assert_array_equal(fast.trial(0).observations, first.observations)


def test_vectorised_store_validates_and_its_files_are_large(tmp_path, capsys, monkeypatch):
    monkeypatch.setattr(simulate, "STEPS_PER_FILE", 4_000 * 100)  # files of 4,000 trials of T = 100
    spec = tmp_path / "b.json"
    spec.write_text(json.dumps({"class": "tabular", "probs": [[0.5, 0.5], [0.5, 0.5]]}))
    code, out, err = run(capsys, "simulate", LR, "--policy", spec, "--trials", 9_000, "--store", tmp_path / "s",
                         "--seed", 4)
    assert code in (0, None), err
    assert out.splitlines()[0].endswith("(vectorized-finite)")
    sizes = sorted(pq.read_metadata(p).num_rows for p in (tmp_path / "s" / "trials").glob("*.parquet"))
    assert sizes == [1_000, 4_000, 4_000]
    # each trial keeps the seed its world was reset with (simulate.world_seed of 4 + k)
    assert sorted(_seeds(tmp_path / "s")) == sorted(simulate.world_seed(k) for k in range(4, 9_004))
    code, out, err = run(capsys, "validate", tmp_path / "s")
    assert code in (0, None) and "valid" in out, err


def test_generic_gym_worlds_still_run_one_by_one(tmp_path, capsys):
    """CartPole (no finite model) and external memory (a wrapper the rollout does not
    read) go through env.step; --method vectorized refuses them in one line."""
    cart = BoltzmannPolicy.zeros("linear:4:2")
    assert vector_rollout(make_env("CartPole-v1"), cart) is None
    out = api.simulate_to_store("CartPole-v1", cart, 3, tmp_path / "c", seed=0)
    assert out["method"] == "env"
    lu = make_env("isreplay/LoadUnload-v0", external_memory=2)
    assert vector_rollout(lu, TabularPolicy.uniform(10, 4)) is None
    spec = tmp_path / "u.json"
    spec.write_text(json.dumps(TabularPolicy.uniform(10, 4).to_spec()))
    code, out, err = run(capsys, "simulate", "isreplay/LoadUnload-v0", "--external-memory", 2, "--policy", spec,
                         "--trials", 3, "--store", tmp_path / "m", "--method", "vectorized")
    assert code == 1 and len(err.strip().splitlines()) == 1
    assert "isreplay: error: no vectorised simulator" in err
    assert not (tmp_path / "m").exists()
    code, out, err = run(capsys, "simulate", "isreplay/LoadUnload-v0", "--external-memory", 2, "--policy", spec,
                         "--trials", 3, "--store", tmp_path / "m")
    assert code in (0, None) and out.splitlines()[0].endswith("(env)"), err


def test_a_mixture_of_components_that_draw_differently_runs_one_by_one():
    mixed = MixturePolicy([TabularPolicy.uniform(2, 2), FSCPolicy.uniform(2, 2, 2)], [0.5, 0.5])
    assert vector_rollout(make_env(LR), mixed) is None
    with pytest.raises(PolicyError, match="no vectorised simulator"):
        api.simulate_to_store(LR, mixed, 2, "/nonexistent/never-created", seed=0, method="vectorized")


def test_append_batch_checks_before_writing(tmp_path):
    """A bad batch is refused with a one-line StoreError and the store is unchanged."""
    api.simulate_to_store(LR, TabularPolicy.uniform(2, 2), 5, tmp_path / "s", seed=0)
    store = Store.open(tmp_path / "s")
    before = tree_digest(tmp_path / "s")
    bad = TrialBatch(np.array([0, 1, 2]), np.array([0, 1, 0]), np.zeros((3, 1)), np.array([0, 3]), 2, 2)
    with pytest.raises(StoreError, match=r"observation out of range \[0, 2\)"):
        store.append_batch(bad, TabularPolicy.uniform(2, 2))
    nan = TrialBatch(np.array([0, 1]), np.array([0, 1]), np.array([[0.0], [np.nan]]), np.array([0, 2]), 2, 2)
    with pytest.raises(StoreError, match="NaN or infinite"):
        store.append_batch(nan, TabularPolicy.uniform(2, 2))
    assert tree_digest(tmp_path / "s") == before
