"""The Parquet trial store: round trips, outside readers, atomic and concurrent appends."""

from __future__ import annotations

import json
import multiprocessing as mp
import os
import signal
import subprocess
import sys
import time

import numpy as np
import polars as pl
import pyarrow.parquet as pq
import pytest

from isreplay.data import Trial
from isreplay.errors import StoreError
from isreplay.policies import TabularPolicy
from isreplay.store import SCHEMA_VERSION, SpaceInfo, Store, StoreInfo

from helpers import discrete_info, make_store, random_trials


def test_round_trip_ragged_trials(tmp_path):
    rng = np.random.default_rng(0)
    store = make_store(tmp_path / "s", discrete_info(3, 2, ("a", "b")))
    pol = TabularPolicy([[0.5, 0.5], [0.2, 0.8], [1.0, 0.0]])
    trials = random_trials(rng, 7, n_obs=3, k=2)
    trials = [Trial(t.observations, np.where(t.observations == 2, 0, t.actions), t.rewards, seed=i) for i, t in enumerate(trials)]
    ids = store.append(trials, pol)
    data = Store.open(tmp_path / "s").load()
    assert data.n_trials == 7 and list(data.trial_ids) == ids
    for i, t in enumerate(trials):
        got = data.batch.trial(i)
        np.testing.assert_array_equal(got.observations, t.observations)
        np.testing.assert_array_equal(got.actions, t.actions)
        np.testing.assert_array_equal(got.rewards, t.rewards)
    np.testing.assert_allclose(data.batch.returns, np.stack([t.returns for t in trials]))
    assert data.policies[data.policy_index[0]].to_spec() == pol.to_spec()


def test_continuous_observations_round_trip(tmp_path):
    info = StoreInfo(("goal", "collisions"), SpaceInfo("box", shape=(2,), low=(0.0, -10.0), high=(10.0, 10.0)), SpaceInfo("discrete", n=3))
    store = Store.create(tmp_path / "s", info)
    obs = np.array([[1.0, 0.0], [1.5, -0.5], [2.0, -1.0]])
    t = Trial(obs, np.array([0, 2, 1]), np.array([[0, -1], [0, 0], [1, 0.0]]))
    with pytest.raises(StoreError, match="behavior_logp"):
        store.append([t], None, policy_id="logged-robot")
    t = Trial(obs, np.array([0, 2, 1]), np.array([[0, -1], [0, 0], [1, 0.0]]), behavior_logp=np.log([0.3, 0.3, 0.4]))
    store.append([t], None, policy_id="logged-robot")
    data = Store.open(tmp_path / "s").load()
    np.testing.assert_array_equal(data.batch.observations, obs)
    np.testing.assert_allclose(data.logged_logp, [np.log(0.3 * 0.3 * 0.4)])
    assert data.policies == [None]
    df = pl.read_parquet(tmp_path / "s" / "trials" / "*.parquet")
    assert df["observations"].to_list()[0][1] == [1.5, -0.5]


def test_outside_readers_polars_and_duckdb(tmp_path):
    rng = np.random.default_rng(1)
    store = make_store(tmp_path / "s")
    for p in ([[0.5, 0.5], [0.5, 0.5]], [[0.9, 0.1], [0.2, 0.8]]):
        store.append(random_trials(rng, 5), TabularPolicy(p))
    lazy = pl.scan_parquet(str(tmp_path / "s" / "trials" / "*.parquet"))
    per_policy = lazy.group_by("policy_id").agg(pl.len().alias("n"), pl.col("return_reward").mean()).collect()
    assert sorted(per_policy["n"].to_list()) == [5, 5]
    duckdb = pytest.importorskip("duckdb")
    n = duckdb.sql(f"select count(*) from read_parquet('{tmp_path}/s/trials/*.parquet')").fetchall()[0][0]
    assert n == 10
    joined = duckdb.sql(
        f"select p.spec, avg(t.return_reward) from read_parquet('{tmp_path}/s/trials/*.parquet') t "
        f"join read_parquet('{tmp_path}/s/policies/*.parquet') p using (policy_id) group by p.spec"
    ).fetchall()
    assert len(joined) == 2 and all(json.loads(spec)["class"] == "tabular" for spec, _ in joined)


def test_same_policy_twice_is_one_row(tmp_path):
    store = make_store(tmp_path / "s")
    pol = TabularPolicy([[0.5, 0.5], [0.5, 0.5]])
    rng = np.random.default_rng(2)
    store.append(random_trials(rng, 2), pol)
    store.append(random_trials(rng, 2), pol)
    assert len(store.policy_files()) == 1
    assert len(store.load_policies()) == 1


def test_invalid_append_writes_nothing(tmp_path):
    store = make_store(tmp_path / "s")
    pol = TabularPolicy([[0.5, 0.5], [0.5, 0.5]])
    bad = Trial(np.array([0, 5]), np.array([0, 1]), np.zeros((2, 1)))
    with pytest.raises(StoreError, match="observation out of range"):
        store.append([bad], pol)
    nan = Trial(np.array([0, 1]), np.array([0, 1]), np.array([[0.0], [np.nan]]))
    with pytest.raises(StoreError, match="NaN"):
        store.append([nan], pol)
    assert store.trial_files() == [] and store.policy_files() == []


def test_newer_schema_version_is_refused(tmp_path):
    make_store(tmp_path / "s")
    meta = tmp_path / "s" / "store.json"
    d = json.loads(meta.read_text())
    d["schema_version"] = SCHEMA_VERSION + 1
    meta.write_text(json.dumps(d))
    with pytest.raises(StoreError, match="newer than this isreplay supports"):
        Store.open(tmp_path / "s")


def test_incompatible_store_is_refused(tmp_path):
    make_store(tmp_path / "s")
    with pytest.raises(StoreError, match="action space"):
        Store.create(tmp_path / "s", discrete_info(2, 3))


# ----------------------------------------------------------------------------- concurrency
def _append_many(path: str, seed: int, n: int) -> None:
    store = Store.open(path)
    rng = np.random.default_rng(seed)
    pol = TabularPolicy(rng.dirichlet([1, 1], size=2))
    for _ in range(n):
        store.append(random_trials(rng, 1), pol)


def test_two_processes_appending_at_once_lose_nothing(tmp_path):
    """Two writers, each appending 40 single-trial files at the same time: all 80 survive."""
    make_store(tmp_path / "s")
    ctx = mp.get_context("spawn")
    procs = [ctx.Process(target=_append_many, args=(str(tmp_path / "s"), seed, 40)) for seed in (1, 2)]
    for p in procs:
        p.start()
    for p in procs:
        p.join(60)
        assert p.exitcode == 0
    store = Store.open(tmp_path / "s")
    assert store.validate() == []
    data = store.load()
    assert data.n_trials == 80 and len(set(data.trial_ids)) == 80
    assert len(data.policies) == 2


WRITER = """
import sys, numpy as np
sys.path.insert(0, sys.argv[2])
from helpers import random_trials
from isreplay.store import Store
from isreplay.policies import TabularPolicy
store = Store.open(sys.argv[1])
rng = np.random.default_rng(0)
print("ready", flush=True)
while True:
    store.append(random_trials(rng, 2000, t_max=100), TabularPolicy([[0.5, 0.5], [0.5, 0.5]]))
"""


def test_writer_killed_mid_append_leaves_a_valid_store(tmp_path):
    """SIGKILL a writer at several moments: the store always validates, no partial trial shows."""
    store = make_store(tmp_path / "s")
    tests_dir = os.path.dirname(__file__)
    for delay in (0.3, 0.9, 1.7):
        proc = subprocess.Popen([sys.executable, "-c", WRITER, str(tmp_path / "s"), tests_dir], stdout=subprocess.PIPE)
        assert proc.stdout.readline().strip() == b"ready"
        time.sleep(delay)
        proc.send_signal(signal.SIGKILL)
        proc.wait()
        assert store.validate() == []
        data = store.load()
        assert data.n_trials % 2000 == 0  # whole files only
    leftovers = [p for p in (tmp_path / "s" / "trials").iterdir() if p.name.startswith(".")]
    # temporary files may remain after a SIGKILL; readers ignore them
    assert all(p.suffix == ".tmp" for p in leftovers)
