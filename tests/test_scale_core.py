"""Issue 15, the in-memory core: no cliff above the chunk size, compact loaded trials,
O(K) mixture denominators, partial sums that combine across parts, count statistics
kept in the store's cache. Behaviour, not timing (benchmarks/estimate_core.py times it)."""

from __future__ import annotations

import shutil
from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
import pytest
import scipy.sparse as sp

import isreplay.data as data_mod
import isreplay.store as store_mod
from isreplay import api
from isreplay.data import Trial, TrialBatch, TrialIds, compact_rewards, segment_sum
from isreplay.errors import EstimationError
from isreplay.estimators import (GradSums, MixtureEstimator, ReplayData, WeightSums, estimate_value_and_grad,
                                 grad_sums)
from isreplay.policies import TabularPolicy
from isreplay.store import Store

from helpers import discrete_info

ROOT = Path(__file__).resolve().parents[1]
EXAMPLE = ROOT / "data" / "leftright-store"
TARGET = TabularPolicy([[0.41, 0.59], [0.9, 0.1]])


def ragged_batch(rng, n, n_obs=2, n_act=2, t_max=12, k=1) -> TrialBatch:
    lengths = rng.integers(0, t_max + 1, size=n)
    lengths[0] = max(lengths[0], 1)
    offsets = np.concatenate([[0], np.cumsum(lengths)]).astype(np.int64)
    steps = int(offsets[-1])
    return TrialBatch(rng.integers(0, n_obs, steps), rng.integers(0, n_act, steps),
                      rng.integers(0, 3, (steps, k)).astype(float), offsets, n_act, n_obs)


def replay(rng, n, k_policies=3, **kw) -> ReplayData:
    behaviours = [TabularPolicy(rng.dirichlet(np.ones(2) * 3, size=2)) for _ in range(k_policies)]
    return ReplayData(ragged_batch(rng, n, **kw), behaviours, np.arange(n) % k_policies)


def plain_counts(batch: TrialBatch) -> np.ndarray:
    out = np.zeros((batch.n_trials, batch.n_observations * batch.n_actions))
    for i in range(batch.n_trials):
        for s in range(batch.offsets[i], batch.offsets[i + 1]):
            out[i, int(batch.observations[s]) * batch.n_actions + int(batch.actions[s])] += 1
    return out


# --------------------------------------------------------------------------- item 1: no cliff
@pytest.mark.parametrize("n_obs, n_act", [(2, 2), (30, 5)])  # dense, and sparse (150 columns)
def test_counts_built_in_blocks_equal_a_plain_loop(monkeypatch, n_obs, n_act):
    """Blockwise counting (tiny blocks here, empty trials included) gives N_h(x, a) exactly."""
    monkeypatch.setattr(data_mod, "COUNT_BLOCK_STEPS", 7)
    batch = ragged_batch(np.random.default_rng(1), 200, n_obs, n_act)
    ref = plain_counts(batch)
    assert np.array_equal(batch.counts_dense, ref)
    csr = TrialBatch(batch.observations, batch.actions, batch.rewards, batch.offsets, n_act, n_obs).counts
    assert isinstance(csr, sp.csr_matrix) and csr.has_sorted_indices and np.array_equal(csr.toarray(), ref)


def test_chunks_are_built_once_and_hold_rows_of_the_batch_counts():
    """Issue 15 item 1: above the chunk size every call rebuilt each chunk and its count
    matrix (one more trial than 65,536 took a call from 0.6 ms to 218 ms). The chunks are
    now the same objects on every call, and their counts are views of the batch's."""
    batch = ragged_batch(np.random.default_rng(2), 1000)
    first = list(batch.chunks(300))
    second = list(batch.chunks(300))
    assert [s for s, _ in first] == [0, 300, 600, 900]
    assert all(a is b for (_, a), (_, b) in zip(first, second))
    for start, chunk in first:
        rows = chunk.counts_dense
        assert np.shares_memory(rows, batch.counts_dense)
        assert np.array_equal(rows, batch.counts_dense[start : start + chunk.n_trials])
        assert np.array_equal(chunk.counts.toarray(), rows)


def test_estimates_above_the_chunk_size_count_the_steps_once(monkeypatch):
    """Several estimates and gradients on n > chunk_trials count the steps once, and equal
    the one-chunk numbers to 1e-12."""
    data = replay(np.random.default_rng(3), 2501)
    calls = []
    real = data_mod.counts_dense
    monkeypatch.setattr(data_mod, "counts_dense", lambda *a: calls.append(1) or real(*a))
    chunked = MixtureEstimator(chunk_trials=1000)
    values = [chunked.estimate(TARGET, data).value() for _ in range(3)]
    grads = [estimate_value_and_grad(TARGET, data, chunk_trials=1000) for _ in range(2)]
    assert len(calls) == 1
    one = MixtureEstimator(chunk_trials=10**9).estimate(TARGET, data).value()
    assert values == [values[0]] * 3 and values[0] == pytest.approx(one, rel=1e-12)
    whole = estimate_value_and_grad(TARGET, data, chunk_trials=10**9)
    for g in grads:
        assert g.values == pytest.approx(whole.values, rel=1e-12)
        assert g.grads == pytest.approx(whole.grads, rel=1e-12)
        assert g.sum_sq_grad == pytest.approx(whole.sum_sq_grad, rel=1e-12)


# --------------------------------------------------------------------------- partial sums
def _parts(data: ReplayData, cuts) -> list[ReplayData]:
    counts = np.bincount(data.policy_index, minlength=len(data.policies))
    bounds = [0, *cuts, data.n_trials]
    return [ReplayData(data.batch.subset(slice(a, b)), data.policies, data.policy_index[a:b], mixture_counts=counts)
            for a, b in zip(bounds[:-1], bounds[1:])]


@pytest.mark.parametrize("normalized", [True, False])
def test_partial_sums_of_parts_combine_into_the_whole(normalized):
    """The per-part API for streaming and Dask: a part with the whole mixture's counts has
    the whole's denominators, and its WeightSums / GradSums combine into the whole's."""
    data = replay(np.random.default_rng(4), 900)
    parts = _parts(data, [250, 251, 700])  # one part of a single trial
    ld = np.concatenate([p.log_density for p in parts])
    assert ld == pytest.approx(data.log_density, rel=1e-12, abs=1e-12)
    est = MixtureEstimator(normalized=normalized)
    ws = WeightSums.empty(1)
    gs = GradSums.empty(1, TARGET.n_params)
    for p in parts:
        ws = ws.combine(est.weight_sums(TARGET, p))
        gs = gs.combine(grad_sums(TARGET, p))
    whole = est.estimate(TARGET, data)
    combined = est.estimate_from_sums(ws, data.batch.sources)
    assert combined.n_trials == 900
    assert combined.value() == pytest.approx(whole.value(), rel=1e-12)
    assert combined.sources["reward"].stderr == pytest.approx(whole.sources["reward"].stderr, rel=1e-10)
    vg, ref = gs.value_and_grad(normalized), estimate_value_and_grad(TARGET, data, normalized)
    assert vg.values == pytest.approx(ref.values, rel=1e-12)
    assert vg.grads == pytest.approx(ref.grads, rel=1e-10)
    assert vg.sum_sq_grad == pytest.approx(ref.sum_sq_grad, rel=1e-10)


def test_mixture_counts_that_do_not_fit_are_refused():
    data = replay(np.random.default_rng(5), 30)
    with pytest.raises(EstimationError, match="mixture_counts must be 3 non-negative integers"):
        ReplayData(data.batch, data.policies, data.policy_index, mixture_counts=np.array([1.0, 2.0, 3.0]))
    with pytest.raises(EstimationError, match="policy 0 has 10 trial\\(s\\) here but mixture_counts gives it 4"):
        ReplayData(data.batch, data.policies, data.policy_index, mixture_counts=np.array([4, 10, 10]))


# --------------------------------------------------------------------------- item 3: O(K)
def test_few_loggers_many_trials_score_each_distinct_policy_once(monkeypatch):
    """Issue 15 item 3: with K distinct behaviour policies the denominators score K
    columns (log A of every trial under each), never one per trial, and equal the
    plain per-trial balance-heuristic sum with multiplicities c_j (thesis §2.5)."""
    rng = np.random.default_rng(6)
    n, k = 4000, 3
    data = ReplayData(ragged_batch(rng, n), [TabularPolicy(rng.dirichlet(np.ones(2), size=2)) for _ in range(k)],
                      rng.choice(k, size=n, p=[0.7, 0.2, 0.1]))
    columns = []
    real = TabularPolicy.log_likelihood_many.__func__
    monkeypatch.setattr(TabularPolicy, "log_likelihood_many",
                        classmethod(lambda cls, ps, b: columns.append(len(ps)) or real(cls, ps, b)))
    ld = data.log_density
    assert sum(columns) == k
    c = np.bincount(data.policy_index, minlength=k)
    batch = data.batch
    for i in rng.choice(n, 25, replace=False):
        s, e = batch.offsets[i], batch.offsets[i + 1]
        terms = [np.log(c[j]) + np.log(p.probs[batch.observations[s:e], batch.actions[s:e]]).sum()
                 for j, p in enumerate(data.policies)]
        assert ld[i] == pytest.approx(np.logaddexp.reduce(terms) - np.log(n), rel=1e-12)


def test_behaviour_support_is_computed_once_for_many_policies(monkeypatch):
    """Issue 15 item 4 (already so since issue 12, guarded here): the behaviour policies'
    union support is computed once per data set, not on every estimate."""
    import isreplay.estimators as est_mod

    rng = np.random.default_rng(7)
    n = 500
    probs = rng.uniform(0.05, 0.95, size=(n, 2))
    probs[:, 1] = 1.0  # nobody turns right at observation 1: the target violates support
    behaviours = [TabularPolicy(np.stack([p, 1 - p], axis=1)) for p in probs]
    data = ReplayData(ragged_batch(rng, n), behaviours, np.arange(n))
    sizes = []
    real = est_mod.support_of
    monkeypatch.setattr(est_mod, "support_of", lambda ps, *a: sizes.append(len(ps)) or real(ps, *a))
    data.batch.actions[data.batch.observations == 1] = 0  # the logged trials agree with that
    for _ in range(3):
        e = MixtureEstimator().estimate(TARGET, data)
        assert e.support_violations == ("observation 1, action 1",)
    assert sizes == [n, 1, 1, 1]


# --------------------------------------------------------------------------- item 2: compact trials
def _store(tmp_path: Path, rewards, n_obs=2, n_trials=40, seed=0) -> Store:
    rng = np.random.default_rng(seed)
    s = Store.create(tmp_path / "s", discrete_info(n_obs=n_obs))
    trials = []
    for _ in range(n_trials):
        t = int(rng.integers(1, 9))
        trials.append(Trial(rng.integers(0, n_obs, t), rng.integers(0, 2, t), rng.choice(rewards, size=(t, 1))))
    s.append(trials[: n_trials // 2], TabularPolicy.uniform(n_obs, 2))
    s.append(trials[n_trials // 2 :], TabularPolicy(rng.dirichlet(np.ones(2), size=n_obs)))
    return s


def _wide(batch: TrialBatch) -> TrialBatch:
    return TrialBatch(batch.observations.astype(np.int64), batch.actions.astype(np.int64),
                      batch.rewards.astype(np.float64), batch.offsets, batch.n_actions, batch.n_observations,
                      batch.sources, batch.returns)


@pytest.mark.parametrize("rewards, n_obs, obs_type, reward_type", [
    ([0.0, 1.0], 2, np.int8, np.float32),
    ([0.0, 0.1, 2.5], 2, np.int8, np.float64),  # 0.1 is not a float32: kept float64
    ([0.0, 1.0], 300, np.int16, np.float32),
])
def test_a_loaded_store_is_compact_and_gives_the_same_numbers(tmp_path, rewards, n_obs, obs_type, reward_type):
    """Issue 15 item 2: Store.load held int64 observations and actions, float64 rewards and
    a Python str per trial (90-110 bytes a step resident). Now: the smallest integer
    types, float32 rewards where exact, the ids in one Arrow array, the same estimate."""
    s = _store(tmp_path, rewards, n_obs=n_obs)
    data = s.load()
    b = data.batch
    assert b.observations.dtype == obs_type and b.actions.dtype == np.int8 and b.rewards.dtype == reward_type
    assert isinstance(data.trial_ids, TrialIds) and len(set(data.trial_ids)) == data.n_trials
    per_step = sum(a.nbytes for a in (b.observations, b.actions, b.rewards)) / b.n_steps_total
    assert per_step <= 10  # int64, int64, float64: 24
    wide = ReplayData(_wide(b), data.policies, data.policy_index, data.logged_logp)
    target = TabularPolicy(np.random.default_rng(1).dirichlet(np.ones(2), size=n_obs))
    assert MixtureEstimator().estimate(target, data).value() == pytest.approx(
        MixtureEstimator().estimate(target, wide).value(), rel=1e-12)
    assert np.array_equal(segment_sum(b.rewards, b.offsets), segment_sum(wide.batch.rewards, b.offsets))


def test_float32_rewards_are_summed_in_float64():
    """2^24 + 1 is not a float32, though each reward is: sums stay exact."""
    r = compact_rewards(np.array([[2.0**24], [1.0]]))
    assert r.dtype == np.float32
    assert segment_sum(r, np.array([0, 2]))[0, 0] == 2.0**24 + 1
    assert Trial(np.zeros(2, int), np.zeros(2, int), r).returns[0] == 2.0**24 + 1


def test_a_large_file_is_read_in_batches_with_the_same_trials_and_messages(tmp_path, monkeypatch):
    """A trial file above READ_BATCH_STEPS is read and checked batch by batch (bounded
    memory): the same trials, and a bad trial in a later batch is named as before."""
    s = _store(tmp_path, [0.0, 1.0], n_trials=120)
    whole = s.load()
    monkeypatch.setattr(store_mod, "READ_BATCH_STEPS", 30)
    batches = [len(list(store_mod._trial_batches(p))) for p in s.trial_files()]
    assert min(batches) > 3
    parts = Store.open(s.path).load()
    for name in ("observations", "actions", "rewards", "offsets", "returns"):
        assert np.array_equal(getattr(parts.batch, name), getattr(whole.batch, name)), name
    assert list(parts.trial_ids) == list(whole.trial_ids) and np.array_equal(parts.policy_index, whole.policy_index)
    assert parts.log_density == pytest.approx(whole.log_density, rel=1e-12)

    path = s.trial_files()[0]
    table = pq.read_table(path)
    acts = table.column("actions").to_pylist()
    acts[-3][0] = 7  # out of range, in the last batch
    field = table.schema.field("actions")
    pq.write_table(table.set_column(table.column_names.index("actions"), field, pa.array(acts, field.type)), path)
    tid = table.column("trial_id")[table.num_rows - 3].as_py()
    with pytest.raises(store_mod.StoreError) as batched:
        Store.open(s.path).load()
    monkeypatch.setattr(store_mod, "READ_BATCH_STEPS", 10**9)
    with pytest.raises(store_mod.StoreError) as at_once:
        Store.open(s.path).load()
    assert str(batched.value) == str(at_once.value) == f"{path}: trial {tid}: an action is out of range [0, 2): 7"


# --------------------------------------------------------------------------- the cache holds the counts
def _copy_example(tmp_path: Path) -> Path:
    store = tmp_path / "store"
    shutil.copytree(EXAMPLE, store, ignore=shutil.ignore_patterns(".cache"))
    return store


def test_a_cached_store_gives_its_counts_in_the_same_read(tmp_path, monkeypatch):
    """Issue 15 item 1: the store's content-keyed cache holds the count statistics, so a
    cold estimate on a cached store counts no step (counting is made to fail here) and
    gives the same number."""
    store = _copy_example(tmp_path)
    first = api.estimate_from_store(store, TARGET).value()
    with np.load(store / ".cache" / "log_density.npz") as z:
        assert z["counts"].dtype == np.uint8
    data = Store.open(store).load()
    assert data._log_density is not None
    cached = data.batch.known_counts()
    assert cached is not None and np.array_equal(cached, plain_counts(data.batch))

    def no_counting(*a):
        raise AssertionError("counted the steps again")

    monkeypatch.setattr(data_mod, "counts_dense", no_counting)
    monkeypatch.setattr(data_mod, "counts_csr", no_counting)
    assert api.estimate_from_store(store, TARGET).value() == first


@pytest.mark.parametrize("kind", ["row sums", "signed", "shape", "sparse and dense"])
def test_cached_counts_that_do_not_fit_are_discarded_with_a_note(tmp_path, kind):
    store = _copy_example(tmp_path)
    value = api.estimate_from_store(store, TARGET).value()
    path = store / ".cache" / "log_density.npz"
    with np.load(path) as z:
        good = {k: z[k] for k in z.files}
    c = good["counts"]
    if kind == "row sums":
        c = c.copy()
        c[5, 0] += 1
        good["counts"] = c
    elif kind == "signed":
        good["counts"] = c.astype(np.int64)
    elif kind == "shape":
        good["counts"] = c[:, :3]
    else:
        good["counts_data"] = c.ravel()
    with open(path, "wb") as f:
        np.savez(f, **good)
    s = Store.open(store)
    data = s.load()
    assert data._log_density is None and data.batch.known_counts() is None
    assert len(s.cache_notes) == 1 and "corrupt" in s.cache_notes[0]
    assert MixtureEstimator().estimate(TARGET, data).value() == pytest.approx(value, rel=1e-12)
