"""Streaming and the Dask engine (issue 15): the parts of a store, each with the whole
store's mixture denominators, give partial sums that combine into exactly what the
loaded store gives (relative 1e-12 streamed, 1e-9 on Dask)."""

from __future__ import annotations

import json
import shutil
import sys

import numpy as np
import pyarrow.parquet as pq
import pytest

from isreplay.cli import main
from isreplay.engine import (LOADED_BYTES_PER_SOURCE_STEP, LOADED_BYTES_PER_STEP, StreamedEngine, as_part,
                             default_memory_limit, machine_memory, open_engine, optimize_on, parse_size,
                             plan_execution, store_counts, surface_on)
from isreplay.estimators import MixtureEstimator, estimate_value_and_grad
from isreplay.data import Trial
from isreplay.policies import TabularPolicy
from isreplay.search import ConvergenceWarning, optimize_policy
from isreplay.store import Store, policy_id_for, read_trial_part, scan_trial_files
from isreplay.surface import Axis, estimate_surface

from helpers import discrete_info, tree_digest

X, A = 3, 2
#: behaviour tables: none can take action 1 at observation 2, so a target that can is a violation
BEHAVIOURS = ([[0.5, 0.5], [0.2, 0.8], [1.0, 0.0]], [[0.7, 0.3], [0.6, 0.4], [1.0, 0.0]],
              [[0.1, 0.9], [0.5, 0.5], [1.0, 0.0]])
TARGET = [[0.4, 0.6], [0.3, 0.7], [1.0, 0.0]]
VIOLATING = [[0.4, 0.6], [0.3, 0.7], [0.9, 0.1]]


def sampled_trials(rng, probs, n, k=2, t_max=9, logged=False):
    """``n`` trials whose actions are drawn from the table ``probs`` at random observations."""
    probs = np.asarray(probs)
    out = []
    for _ in range(n):
        t = int(rng.integers(1, t_max + 1))
        obs = rng.integers(0, X, t)
        acts = (rng.random(t)[:, None] > np.cumsum(probs[obs], axis=1)[:, :-1]).sum(axis=1)
        lp = np.log(probs[obs, acts]) if logged else None
        out.append(Trial(obs, acts, rng.normal(size=(t, k)).round(3), behavior_logp=lp))
    return out


def build_store(path, rng):
    """Seven part files from three behaviour policies (two files each, of different
    sizes, interleaved), one file known only by logged propensities, and a policy
    without trials."""
    s = Store.create(path, discrete_info(X, A, ("a", "b")))
    for rep in range(2):
        for j, probs in enumerate(BEHAVIOURS):
            s.append(sampled_trials(rng, probs, 11 + 7 * j + 5 * rep), TabularPolicy(probs))
    s.append(sampled_trials(rng, BEHAVIOURS[0], 9, logged=True), None, policy_id="logged-elsewhere")
    s.add_policy(TabularPolicy([[0.9, 0.1], [0.9, 0.1], [1.0, 0.0]]))
    return s


@pytest.fixture(scope="module")
def store(tmp_path_factory):
    s = build_store(tmp_path_factory.mktemp("engine") / "store", np.random.default_rng(15))
    assert len(s.trial_files()) == 7
    return s


def streamed(store, chunk_trials=5):
    plan = plan_execution(store, memory_limit=1)
    assert plan.mode == "streamed"
    return StreamedEngine(store, plan, chunk_trials=chunk_trials)


def assert_close(a, b, rel):
    a, b = np.asarray(a, float), np.asarray(b, float)
    assert a.shape == b.shape
    assert np.all(np.isnan(a) == np.isnan(b)), (a, b)
    ok = ~np.isnan(a)
    np.testing.assert_allclose(a[ok], b[ok], rtol=rel, atol=0)


def assert_same_estimate(got: dict, ref: dict, rel: float):
    assert {k: v for k, v in got.items() if k != "sources"} == {k: v for k, v in ref.items() if k != "sources"}
    for name, s in ref["sources"].items():
        for field, v in s.items():
            if v is None:
                assert got["sources"][name][field] is None
            else:
                assert got["sources"][name][field] == pytest.approx(v, rel=rel, abs=0), (name, field)


def test_file_by_file_denominators_equal_the_loaded_ones(store):
    data = store.load()
    policies = store.load_policies()
    counts = store_counts(sorted(policies), scan_trial_files(store))
    start = 0
    for path in store.trial_files():
        part = as_part(read_trial_part(store, path, policies), counts, path)
        stop = start + part.n_trials
        np.testing.assert_allclose(part.log_density, data.log_density[start:stop], rtol=1e-12, atol=0)
        start = stop
    assert start == data.n_trials
    # a file alone, without the store's multiplicities, is another mixture: the counts matter
    alone = read_trial_part(store, store.trial_files()[0], policies).log_density
    assert np.max(np.abs(alone - data.log_density[: len(alone)])) > 1e-3


@pytest.mark.parametrize("normalized", [True, False])
def test_streamed_estimate_equals_loaded(store, normalized):
    data = store.load()
    engine = streamed(store)
    for probs in (TARGET, VIOLATING):
        ref = MixtureEstimator(normalized).estimate(TabularPolicy(probs), data).to_dict()
        got = engine.estimate(TabularPolicy(probs), normalized).to_dict()
        assert_same_estimate(got, ref, 1e-12)
    assert got["support_violations"] == ["observation 2, action 1"]
    assert any("per-trial weights" in n for n in got["notes"])  # the propensity-only file is counted
    sizes = [part.n_trials for part, _ in engine._parts()]
    assert max(sizes) <= 5 and sum(sizes) == data.n_trials  # never more than a batch in memory


def test_streamed_low_ess_note_equals_loaded(store):
    data = store.load()
    far = TabularPolicy([[0.999, 0.001], [0.999, 0.001], [1.0, 0.0]])
    ref = MixtureEstimator().estimate(far, data)
    assert ref.low_ess_rules()
    got = streamed(store, chunk_trials=3).estimate(far)
    assert got.notes() == ref.notes()


@pytest.mark.parametrize("normalized", [True, False])
def test_streamed_value_and_grad_equals_loaded(store, normalized):
    data = store.load()
    target = TabularPolicy(TARGET)
    ref = estimate_value_and_grad(target, data, normalized)
    got = streamed(store).value_and_grad(target, normalized)
    for field in ("values", "grads", "sum_sq", "sum_sq_grad", "ess"):
        assert_close(getattr(got, field), getattr(ref, field), 1e-12)


def test_streamed_optimize_and_surface_equal_loaded(store):
    data = store.load()
    template = TabularPolicy.uniform(X, A)
    engine = streamed(store, chunk_trials=17)
    with pytest.warns(ConvergenceWarning):  # a few iterations: the same path, step by step
        ref = optimize_policy(data, template, source="b", max_iter=4)
    with pytest.warns(ConvergenceWarning):
        got = optimize_on(engine, template, source=1, max_iter=4)
    assert got.start == ref.start and got.n_evaluations == ref.n_evaluations
    np.testing.assert_allclose(got.policy.params, ref.policy.params, rtol=0, atol=1e-9)
    assert got.objective == pytest.approx(ref.objective, rel=1e-9)
    axes = [Axis(0, np.linspace(0, 1, 6)), Axis(3, np.linspace(0, 1, 4))]
    s_ref = estimate_surface(data, TabularPolicy(TARGET), axes)
    s_got = surface_on(engine, TabularPolicy(TARGET), axes)
    for name in ("a", "b"):
        assert_close(s_got.values[name], s_ref.values[name], 1e-12)
        assert_close(s_got.stderr[name], s_ref.stderr[name], 1e-12)
    assert_close(s_got.sum_sq_weights, s_ref.sum_sq_weights, 1e-12)


def run(capsys, *args):
    with pytest.raises(SystemExit) as exc:
        main([str(a) for a in args])
    out = capsys.readouterr()
    return exc.value.code, out.out, out.err


@pytest.fixture
def target_file(tmp_path):
    p = tmp_path / "target.json"
    p.write_text(json.dumps({"class": "tabular", "probs": TARGET}))
    return p


def test_memory_limit_chooses_loaded_or_streamed(store, target_file, capsys):
    code, out, _ = run(capsys, "estimate", store.path, "--target", target_file, "--json", "--memory-limit", "1GiB")
    loaded = json.loads(out)
    assert code == 0 and (loaded["engine"], loaded["mode"]) == ("local", "loaded")
    steps = loaded["execution"]["n_steps"]
    assert steps == int(store.load().batch.lengths.sum())
    assert loaded["execution"]["estimated_bytes"] == steps * (LOADED_BYTES_PER_STEP + 2 * LOADED_BYTES_PER_SOURCE_STEP)
    assert loaded["execution"]["memory_limit_bytes"] == 2**30
    code, out, _ = run(capsys, "estimate", store.path, "--target", target_file, "--json", "--memory-limit", "2KB")
    streamed_ = json.loads(out)
    assert code == 0 and streamed_["mode"] == "streamed" and streamed_["execution"]["memory_limit_bytes"] == 2000
    assert_same_estimate({k: v for k, v in streamed_.items() if k not in ("mode", "execution")},
                         {k: v for k, v in loaded.items() if k not in ("mode", "execution")}, 1e-12)
    code, out, _ = run(capsys, "estimate", store.path, "--target", target_file, "--memory-limit", "2KB")
    assert code == 0 and "engine local, streamed" in out and "over the memory limit of 1.95 KiB" in out
    code, out, _ = run(capsys, "estimate", store.path, "--target", target_file)  # default: half the memory
    assert code == 0 and "engine local, loaded" in out
    code, _, err = run(capsys, "estimate", store.path, "--target", target_file, "--memory-limit", "lots")
    assert code == 2 and "Expect a size such as 2GiB" in err
    # what only the loaded store does is refused, in one line, when the store must be streamed
    code, _, err = run(capsys, "estimate", store.path, "--target", target_file, "--memory-limit", "2KB", "--ci", "0.9")
    assert code == 1 and "--ci needs the store loaded" in err and "raise --memory-limit" in err


def test_sizes_and_the_default_limit():
    assert parse_size("2GiB") == 2 * 2**30 and parse_size("500MB") == 500 * 10**6
    assert parse_size("1.5G") == int(1.5 * 2**30) and parse_size("4096") == 4096 and parse_size(" 3 kib ") == 3072
    for bad in ("", "2 parsecs", "-1GB", "0", "nanGB"):
        with pytest.raises(ValueError):
            parse_size(bad)
    assert default_memory_limit() == int(0.5 * machine_memory()) > 0


def test_optimize_and_surface_say_how_they_ran(store, tmp_path, capsys):
    out = tmp_path / "best.json"
    code, text, _ = run(capsys, "optimize", store.path, "--policy-class", "tabular", "--maximize", "b", "--out", out,
                        "--json", "--memory-limit", "1B")
    d = json.loads(text)
    assert code == 0 and d["mode"] == "streamed" and out.exists()
    ref = optimize_policy(store.load(), TabularPolicy.uniform(X, A), source="b")
    np.testing.assert_allclose(d["policy"]["probs"], ref.policy.to_spec()["probs"], atol=1e-9)
    code, _, err = run(capsys, "optimize", store.path, "--policy-class", "tabular", "--maximize", "b", "--out", out,
                       "--constraint", "a>=0", "--memory-limit", "1B")
    assert code == 1 and "bounded or several-source search" in err and "raise --memory-limit" in err
    tgt = tmp_path / "t.json"
    tgt.write_text(json.dumps({"class": "tabular", "probs": TARGET}))
    code, text, _ = run(capsys, "surface", store.path, "--target", tgt, "--vary", "probs[0][0]=0:1:5",
                        "--out", tmp_path / "s.png", "--memory-limit", "1B")
    assert code == 0 and "engine local, streamed" in text and (tmp_path / "s.png").exists()


def test_streamed_errors_are_those_of_load(store, tmp_path, target_file, capsys):
    bad = tmp_path / "dup"
    shutil.copytree(store.path, bad)
    files = sorted((bad / "trials").glob("*.parquet"))
    shutil.copy(files[1], bad / "trials" / (files[-1].stem + "-copy.parquet"))  # every id of a file again
    with pytest.raises(Exception) as loaded:
        Store.open(bad).load()
    before = tree_digest(bad)
    code, _, err = run(capsys, "estimate", bad, "--target", target_file, "--memory-limit", "1B")
    assert code == 1 and err.strip() == f"isreplay: error: {loaded.value}"
    assert "also appears in" in err and tree_digest(bad) == before
    (bad / "trials" / (files[-1].stem + "-copy.parquet")).write_bytes(b"not parquet")
    with pytest.raises(Exception) as loaded:
        Store.open(bad).load()
    code, _, err = run(capsys, "estimate", bad, "--target", target_file, "--memory-limit", "1B")
    assert code == 1 and err.strip() == f"isreplay: error: {loaded.value}" and "unreadable Parquet" in err


def test_engine_dask_without_dask_says_how_to_install(store, target_file, capsys, monkeypatch):
    monkeypatch.setitem(sys.modules, "distributed", None)  # import distributed raises ImportError
    code, out, err = run(capsys, "estimate", store.path, "--target", target_file, "--engine", "dask")
    assert code == 1 and out == ""
    assert err == "isreplay: error: --engine dask needs Dask, an optional extra: pip install 'isreplay[dask]'\n"
    code, _, err = run(capsys, "estimate", store.path, "--target", target_file, "--scheduler", "tcp://x:8786")
    assert code == 1 and "--scheduler applies to --engine dask" in err


# --------------------------------------------------------------------------- Dask
@pytest.fixture(scope="module")
def cluster():
    distributed = pytest.importorskip("distributed")
    import logging

    with distributed.LocalCluster(n_workers=2, threads_per_worker=1, processes=False, dashboard_address=":0",
                                  silence_logs=logging.ERROR) as c:
        yield c


def test_dask_equals_local(store, cluster, target_file, tmp_path, capsys):
    data = store.load()
    code, out, _ = run(capsys, "estimate", store.path, "--target", target_file, "--json", "--engine", "dask",
                       "--scheduler", cluster.scheduler_address)
    d = json.loads(out)
    assert code == 0 and (d["engine"], d["mode"]) == ("dask", "distributed")
    assert d["execution"]["scheduler"] == cluster.scheduler_address
    ref = MixtureEstimator().estimate(TabularPolicy(TARGET), data).to_dict()
    assert_same_estimate({k: v for k, v in d.items() if k not in ("engine", "mode", "execution")}, ref, 1e-9)
    from distributed import Client

    with Client(cluster) as client:
        plan = plan_execution(store, engine="dask", scheduler=cluster.scheduler_address)
        with open_engine(store, plan, client=client) as engine:
            assert len(client.who_has()) >= 7  # the parts stay on the workers between evaluations
            for normalized in (True, False):
                vg, ref_vg = engine.value_and_grad(TabularPolicy(TARGET), normalized), estimate_value_and_grad(
                    TabularPolicy(TARGET), data, normalized)
                for field in ("values", "grads", "sum_sq", "sum_sq_grad"):
                    assert_close(getattr(vg, field), getattr(ref_vg, field), 1e-9)
            got = engine.estimate(TabularPolicy(VIOLATING)).to_dict()
            assert_same_estimate(got, MixtureEstimator().estimate(TabularPolicy(VIOLATING), data).to_dict(), 1e-9)
            with pytest.warns(ConvergenceWarning):
                opt = optimize_on(engine, TabularPolicy.uniform(X, A), source=0, max_iter=3)
    with pytest.warns(ConvergenceWarning):
        ref_opt = optimize_policy(data, TabularPolicy.uniform(X, A), source=0, max_iter=3)
    np.testing.assert_allclose(opt.policy.params, ref_opt.policy.params, atol=1e-9)
    assert opt.n_evaluations == ref_opt.n_evaluations


def test_dask_on_a_local_cluster_by_default(store, target_file, tmp_path, capsys, monkeypatch):
    pytest.importorskip("distributed")
    import isreplay.engine as engine

    monkeypatch.setattr(engine, "LOCAL_CLUSTER", dict(engine.LOCAL_CLUSTER, processes=False))
    code, text, _ = run(capsys, "estimate", store.path, "--target", target_file, "--engine", "dask")
    assert code == 0 and "engine dask (a LocalCluster): 7 files as parts on the workers" in text
    ref = MixtureEstimator().estimate(TabularPolicy(TARGET), store.load()).sources["a"]
    assert f"a: {ref.value:.6g} ± {ref.stderr:.6g}" in text


def test_row_groups_are_parts(tmp_path, target_file, capsys):
    """A file of several row groups is read by row group (as the Dask engine's parts)."""
    s = build_store(tmp_path / "s", np.random.default_rng(3))
    path = s.trial_files()[0]
    table = pq.read_table(path)
    pq.write_table(table, path, row_group_size=4)
    policies = s.load_policies()
    groups = pq.ParquetFile(path).metadata.num_row_groups
    assert groups > 2
    parts = [read_trial_part(s, path, policies, (g,)) for g in range(groups)]
    assert sum(p.n_trials for p in parts) == table.num_rows
    whole = read_trial_part(s, path, policies)
    np.testing.assert_array_equal(np.concatenate([p.batch.returns for p in parts]), whole.batch.returns)


def test_dask_errors_are_one_line(store, cluster, tmp_path, target_file, capsys):
    bad = tmp_path / "orphans"
    shutil.copytree(store.path, bad)
    pid = policy_id_for(TabularPolicy(BEHAVIOURS[1]).to_spec())
    (bad / "policies" / f"{pid}.parquet").unlink()  # its trials now name a missing policy
    with pytest.raises(Exception) as loaded:
        Store.open(bad).load()
    code, out, err = run(capsys, "estimate", bad, "--target", target_file, "--engine", "dask",
                         "--scheduler", cluster.scheduler_address)  # raised on a worker, said by the client
    assert code == 1 and out == "" and err == f"isreplay: error: {loaded.value}\n"
    code, _, err = run(capsys, "estimate", store.path, "--target", target_file, "--engine", "dask", "--scheduler", "foo")
    assert code == 1 and err.startswith("isreplay: error: --scheduler foo: cannot connect (")


def test_streamed_continuous_observations_equal_loaded(tmp_path):
    """Box observations under Boltzmann behaviours (full support: no observation vectors
    are kept for the support check); estimate and gradient as loaded."""
    from isreplay.engine import needs_visits
    from isreplay.policies import BoltzmannPolicy
    from isreplay.store import SpaceInfo, StoreInfo

    rng = np.random.default_rng(7)
    info = StoreInfo(("r",), SpaceInfo("box", shape=(2,), low=(-1.0, -1.0), high=(1.0, 1.0)), SpaceInfo("discrete", n=2))
    s = Store.create(tmp_path / "box", info)
    behaviours = [BoltzmannPolicy.random("linear:2:2", rng) for _ in range(3)]
    for b in behaviours + behaviours[:1]:
        trials = []
        for _ in range(int(rng.integers(5, 15))):
            t = int(rng.integers(1, 8))
            trials.append(Trial(rng.uniform(-1, 1, (t, 2)), rng.integers(0, 2, t), rng.normal(size=(t, 1))))
        s.append(trials, b)
    data = s.load()
    engine = streamed(s, chunk_trials=4)
    assert not needs_visits(info, engine._ordered, engine._counts)
    target = BoltzmannPolicy.random("linear:2:2", rng)
    ref = MixtureEstimator().estimate(target, data).to_dict()
    assert_same_estimate(engine.estimate(target).to_dict(), ref, 1e-12)
    assert engine.summary.batch.observations.shape == (0, 2)
    ref_vg, vg = estimate_value_and_grad(target, data), engine.value_and_grad(target)
    assert_close(vg.grads, ref_vg.grads, 1e-12)


def test_plan_leaves_broken_files_to_the_command(store, tmp_path, capsys):
    """The plan's scan does not change which error comes first: a bad target is said
    before a broken trial file, as without the plan."""
    bad = tmp_path / "broken"
    shutil.copytree(store.path, bad)
    next((bad / "trials").glob("*.parquet")).write_bytes(b"not parquet")
    wrong = tmp_path / "wrong.json"
    wrong.write_text(json.dumps({"class": "tabular", "probs": [[0.5, 0.5]]}))  # 1 observation, the store has 3
    code, _, err = run(capsys, "estimate", bad, "--target", wrong)
    assert code == 1 and "target does not fit the store" in err
    code, _, err = run(capsys, "estimate", bad, "--target", tmp_path / "missing.json")
    assert code == 1 and "missing.json" in err and "Parquet" not in err


def test_parts_never_hash_the_whole_store(store, monkeypatch):
    """Reading a part must not touch the whole store's cache: its key hashes every file,
    which per part would make a pass cost files x store bytes."""
    def whole_store_key(self):
        raise AssertionError("a part computed the whole store's cache key")

    monkeypatch.setattr(Store, "_fingerprint", whole_store_key)
    policies = store.load_policies()
    for path in store.trial_files():
        read_trial_part(store, path, policies)
    assert streamed(store).weight_sums(TabularPolicy(TARGET)).n == 132
