"""Issue 12, items 4, 5, 6 (store part), 10, 13 (store.json) and 16: hostile store data.

Each test builds a good store, rewrites one file as a hostile (or merely foreign)
writer would, and asserts the exact outcome: ``validate`` exits 1 naming the file, the
trial and the column; ``estimate`` refuses with one line; or, for files other tools
wrote, the estimate equals the original to 1e-12.
"""

from __future__ import annotations

import hashlib
import json
import os
import re
import shutil
from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
import pytest

from isreplay.api import estimate_from_store
from isreplay.cli import main
from isreplay.data import Trial
from isreplay.errors import StoreError
from isreplay.policies import TabularPolicy
from isreplay.store import SCHEMA_VERSION, SpaceInfo, Store, StoreInfo, canonical_spec, policy_id_for

from helpers import discrete_info, tree_digest

ROOT = Path(__file__).resolve().parents[2]
BEHAVIOURS = ([[1.0, 0.0], [0.5, 0.5]], [[0.3, 0.7], [0.8, 0.2]])
TARGET = {"class": "tabular", "probs": [[0.4, 0.6], [0.7, 0.3]]}


def run(capsys, *args):
    with pytest.raises(SystemExit) as exc:
        main(list(args))
    out = capsys.readouterr()
    return exc.value.code, out.out, out.err


def _trials(rng, probs, n, logp=False, t_max=8):
    """Trials of a tabular policy in a 2-observation world (observations at random)."""
    probs = np.asarray(probs)
    out = []
    for _ in range(n):
        t = int(rng.integers(1, t_max + 1))
        obs = rng.integers(0, 2, t)
        acts = np.array([rng.choice(2, p=probs[x]) for x in obs])
        rewards = rng.integers(0, 3, (t, 1)).astype(float)
        lp = np.log(probs[obs, acts]) if logp else None
        out.append(Trial(obs, acts, rewards, seed=int(rng.integers(1000)), behavior_logp=lp))
    return out


@pytest.fixture(scope="module")
def base_store(tmp_path_factory):
    """Two spec'd behaviour policies (one with logged propensities) and one spec-less one."""
    path = tmp_path_factory.mktemp("hostile") / "s"
    store = Store.create(path, discrete_info())
    rng = np.random.default_rng(12)
    store.append(_trials(rng, BEHAVIOURS[0], 20), TabularPolicy(BEHAVIOURS[0]))
    store.append(_trials(rng, BEHAVIOURS[1], 20, logp=True), TabularPolicy(BEHAVIOURS[1]))
    store.append(_trials(rng, [[0.5, 0.5], [0.5, 0.5]], 10, logp=True), None, policy_id="logged")
    return path


@pytest.fixture
def store(base_store, tmp_path):
    dst = tmp_path / "s"
    shutil.copytree(base_store, dst)
    return dst


@pytest.fixture
def target(tmp_path):
    p = tmp_path / "target.json"
    p.write_text(json.dumps(TARGET))
    return str(p)


def _trial_file(store, policy_id):
    """The trial file of ``policy_id`` and its table."""
    for path in sorted((store / "trials").glob("*.parquet")):
        table = pq.read_table(path)
        if table.column("policy_id")[0].as_py() == policy_id:
            return path, table
    raise AssertionError(policy_id)


def _set_list_element(table, name, row, step, value):
    """``table`` with element ``step`` of row ``row`` of list column ``name`` set to ``value``."""
    field = table.schema.field(name)
    rows = table.column(name).to_pylist()
    rows[row][step] = value
    return table.set_column(table.column_names.index(name), field, pa.array(rows, field.type))


def _set_column(table, name, values, typ=None):
    field = table.schema.field(name)
    typ = typ or field.type
    return table.set_column(table.column_names.index(name), pa.field(name, typ, field.nullable), pa.array(values, typ))


def _estimate(store):
    return estimate_from_store(store, TabularPolicy(TARGET["probs"])).value()


def _assert_refused(capsys, store, target, *needles, commands=("validate", "estimate", "info")):
    """Every command exits 1 with one line naming each needle; the store is untouched."""
    before = tree_digest(store)
    for cmd in commands:
        args = [cmd, str(store)] + (["--target", target] if cmd == "estimate" else [])
        code, out, err = run(capsys, *args)
        assert code == 1, (cmd, out, err)
        lines = err.strip().splitlines()
        assert len(lines) == 1 and "Traceback" not in err, (cmd, err)
        for needle in needles:
            assert needle in lines[0], (cmd, needle, lines[0])
    assert tree_digest(store) == before


# ----------------------------------------------------------------------------- item 4
@pytest.mark.parametrize("column", ["observations", "actions", "rewards_reward", "behavior_logp"])
def test_null_list_elements_are_refused_naming_file_trial_and_column(capsys, store, target, column):
    pid = "logged" if column == "behavior_logp" else policy_id_for(TabularPolicy(BEHAVIOURS[1]).to_spec())
    path, table = _trial_file(store, pid)
    row = 3
    pq.write_table(_set_list_element(table, column, row, 0, None), path)
    tid = table.column("trial_id")[row].as_py()
    _assert_refused(capsys, store, target, path.name, f"trial {tid}", f"column '{column}' has a null element")


def test_null_observation_no_longer_gives_a_wrong_estimate(store):
    """Before: the null read as INT64_MIN and the estimate moved (exit 0)."""
    path, table = _trial_file(store, policy_id_for(TabularPolicy(BEHAVIOURS[1]).to_spec()))
    n = len(table.column("observations")[0].as_py())
    for step in range(n):
        table = _set_list_element(table, "observations", 0, step, None)
    pq.write_table(table, path)
    with pytest.raises(StoreError, match="'observations' has a null element"):
        _estimate(store)


def test_null_in_a_box_observation_vector_is_refused(tmp_path):
    info = StoreInfo(("reward",), SpaceInfo("box", shape=(2,), low=(0.0, 0.0), high=(1.0, 1.0)), SpaceInfo("discrete", n=2))
    store = Store.create(tmp_path / "s", info)
    rng = np.random.default_rng(0)
    trials = [Trial(rng.random((3, 2)), rng.integers(0, 2, 3), np.ones((3, 1)), behavior_logp=np.log(np.full(3, 0.5)))
              for _ in range(4)]
    store.append(trials, None, policy_id="logged")
    path = next((tmp_path / "s" / "trials").glob("*.parquet"))
    table = pq.read_table(path)
    rows = table.column("observations").to_pylist()
    rows[2][1][0] = None
    pq.write_table(_set_column(table, "observations", rows), path)
    problems = Store.open(tmp_path / "s").validate()
    tid = table.column("trial_id")[2].as_py()
    assert len(problems) == 1 and f"trial {tid}: column 'observations' has a null element" in problems[0]


# ----------------------------------------------------------------------------- item 5
def test_trial_impossible_under_its_own_policy_is_refused_by_validate(capsys, store):
    """Behaviour 0 never takes action 1 in observation 0; behaviour 1 does, so the
    mixture (all validate checked before) still gave the trial a positive density."""
    pid = policy_id_for(TabularPolicy(BEHAVIOURS[0]).to_spec())
    path, table = _trial_file(store, pid)
    obs = table.column("observations").to_pylist()
    row, step = next((i, k) for i, o in enumerate(obs) for k, x in enumerate(o) if x == 0)
    pq.write_table(_set_list_element(table, "actions", row, step, 1), path)
    tid = table.column("trial_id")[row].as_py()
    code, _, err = run(capsys, "validate", str(store))
    assert code == 1 and len(err.strip().splitlines()) == 1
    assert f"{path.name}: trial {tid}: impossible under its own behaviour policy {pid}" in err


def test_policy_id_must_be_the_hash_of_its_canonical_spec(capsys, store, target):
    spec = TabularPolicy(BEHAVIOURS[0]).to_spec()
    pid, fake = policy_id_for(spec), "p-0123456789abcdef"
    old = store / "policies" / f"{pid}.parquet"
    table = pq.read_table(old)
    pq.write_table(_set_column(table, "policy_id", [fake]), store / "policies" / f"{fake}.parquet")
    old.unlink()
    path, trials = _trial_file(store, pid)
    pq.write_table(_set_column(trials, "policy_id", [fake] * trials.num_rows), path)
    code, _, err = run(capsys, "validate", str(store))
    assert code == 1 and f"policy id '{fake}' is not the hash of its spec ({pid}" in err and f"{fake}.parquet" in err


def test_policy_spec_text_must_be_canonical(capsys, store):
    spec = TabularPolicy(BEHAVIOURS[0]).to_spec()
    path = store / "policies" / f"{policy_id_for(spec)}.parquet"
    table = pq.read_table(path)
    pq.write_table(_set_column(table, "spec", [json.dumps(spec, indent=1)]), path)
    code, _, err = run(capsys, "validate", str(store))
    assert code == 1 and "is not in canonical form" in err and path.name in err


def test_policy_file_holds_one_row_and_one_id_has_one_spec(capsys, store, target):
    spec = TabularPolicy(BEHAVIOURS[0]).to_spec()
    pid = policy_id_for(spec)
    path = store / "policies" / f"{pid}.parquet"
    table = pq.read_table(path)
    other = canonical_spec({"class": "tabular", "probs": [[0.5, 0.5], [0.5, 0.5]]})
    two = pa.concat_tables([table, _set_column(table, "spec", [other])])
    pq.write_table(two, path)
    _assert_refused(capsys, store, target, path.name, "holds 2 rows; a policy file holds exactly one policy")


def test_policy_file_is_named_after_its_id(capsys, store, target):
    pid = policy_id_for(TabularPolicy(BEHAVIOURS[0]).to_spec())
    os.replace(store / "policies" / f"{pid}.parquet", store / "policies" / "renamed.parquet")
    _assert_refused(capsys, store, target, "renamed.parquet", "named <policy_id>.parquet", commands=("estimate", "info"))
    code, _, err = run(capsys, "validate", str(store))  # and its trials' policy is missing
    assert code == 1 and "renamed.parquet: holds policy" in err.splitlines()[0]


def test_logged_propensities_must_agree_with_the_spec(capsys, store, target):
    pid = policy_id_for(TabularPolicy(BEHAVIOURS[1]).to_spec())
    path, table = _trial_file(store, pid)
    assert Store.open(store).validate() == []  # the logged values agree (to rounding)
    lp = table.column("behavior_logp").to_pylist()
    lp[4][0] += 1e-6
    pq.write_table(_set_column(table, "behavior_logp", lp), path)
    tid = table.column("trial_id")[4].as_py()
    code, _, err = run(capsys, "validate", str(store))
    assert code == 1 and f"{path.name}: trial {tid}: behavior_logp sums to" in err and f"its policy {pid} gives" in err


def _edit_store_json(store, edit):
    meta = store / "store.json"
    d = json.loads(meta.read_text())
    edit(d)
    meta.write_text(json.dumps(d))


@pytest.mark.parametrize(
    "edit, needle",
    [
        (lambda d: d.__setitem__("sources", "x"), "'sources': 'x' is not of type 'array'"),
        (lambda d: d.__setitem__("observation_space", {"type": "box", "shape": [1], "low": ["abc"], "high": [1]}),
         "'observation_space/low/0'"),
        (lambda d: d.__setitem__("action_space", {"type": "discrete", "n": "2"}), "'action_space/n'"),
        (lambda d: d.__setitem__("action_space", {"type": "discrete", "n": 2.0}), "positive integer 'n'"),
        (lambda d: d.__setitem__("world", {"id": ["x"]}), "'world/id'"),
        (lambda d: d.__setitem__("colour", "blue"), "'colour' was unexpected"),
        (lambda d: d.__setitem__("observation_space", {"type": "box", "shape": [1], "low": [2], "high": [1]}),
         "'low' exceeds 'high'"),
    ],
    ids=["sources-string", "low-abc", "n-string", "n-float", "world-id-list", "unknown-key", "low-above-high"],
)
def test_store_json_is_checked_against_its_json_schema(capsys, store, target, edit, needle):
    _edit_store_json(store, edit)
    _assert_refused(capsys, store, target, "store.json", needle)


@pytest.mark.parametrize(
    "info",
    [
        StoreInfo(("a", "b"), SpaceInfo("box", shape=(2,), low=(-np.inf, 0.0), high=(np.inf, 1.5)), SpaceInfo("discrete", n=3),
                  world_id="isreplay/Robot-v0", world_kwargs={"size": 4}, external_memory=2, default_features="onehot:2:3"),
        StoreInfo(("reward",), SpaceInfo("discrete", n=2), SpaceInfo("discrete", n=2)),
    ],
    ids=["box-world", "bare"],
)
def test_what_isreplay_writes_matches_store_schema_json(info):
    import jsonschema

    schema = json.loads((ROOT / "schemas" / "v1" / "store.schema.json").read_text())
    d = json.loads(json.dumps(info.to_json()))
    jsonschema.validate(d, schema)
    assert StoreInfo.from_json(d, "store.json") == info


@pytest.mark.parametrize(
    "content, needle",
    [
        (b'{"format": "isreplay-store", "schema_version": 1, "sources": ["r\xff"]}', "not UTF-8 (byte 0xff"),
        (b"[" * 100_000 + b"]" * 100_000, "nested too deeply"),
        (b'{"format": "isreplay-store", "schema_version": 1, "world": {"id": "x", "kwargs": {"a": NaN}}}', "NaN is not JSON"),
    ],
    ids=["non-utf8", "deep", "nan-literal"],
)
def test_store_json_parser_hardening(capsys, store, target, content, needle):
    (store / "store.json").write_bytes(content)
    _assert_refused(capsys, store, target, "store.json", needle)


@pytest.mark.parametrize("kind", ["trials", "policies"])
@pytest.mark.parametrize("version, needle", [(b"2", "isreplay_schema_version 2 is newer"), (b"one", "is not one this isreplay reads")])
def test_parquet_schema_version_must_be_known(capsys, store, target, kind, version, needle):
    path = sorted((store / kind).glob("*.parquet"))[0]
    table = pq.read_table(path)
    pq.write_table(table.replace_schema_metadata({b"isreplay_schema_version": version}), path)
    _assert_refused(capsys, store, target, path.name, needle)


def test_non_utf8_and_deep_policy_specs_are_one_line(capsys, store, target):
    pid = policy_id_for(TabularPolicy(BEHAVIOURS[0]).to_spec())
    path = store / "policies" / f"{pid}.parquet"
    table = pq.read_table(path)
    bad = pa.array([b'{"class": "tabular\xff"}'], pa.binary()).view(pa.string())
    pq.write_table(table.set_column(1, table.schema.field("spec"), bad), path)
    _assert_refused(capsys, store, target, path.name, "column 'spec' holds a string that is not UTF-8")
    pq.write_table(_set_column(table, "spec", ["[" * 100_000 + "]" * 100_000]), path)
    _assert_refused(capsys, store, target, path.name, "nested too deeply")
    pq.write_table(_set_column(table, "spec", ['{"class":["tabular"],"probs":[[0.5,0.5],[0.5,0.5]]}']), path)
    _assert_refused(capsys, store, target, path.name, f"policy {pid!r}")


# ----------------------------------------------------------------------------- item 6
@pytest.mark.parametrize("value", [np.inf, -np.inf, np.nan])
def test_infinite_rewards_and_returns_are_refused(capsys, store, target, value):
    """Before: an inf reward with an inf return passed (inf - inf > tol * inf is False)."""
    pid = policy_id_for(TabularPolicy(BEHAVIOURS[1]).to_spec())
    path, table = _trial_file(store, pid)
    table = _set_list_element(table, "rewards_reward", 2, 0, float(value))
    ret = table.column("return_reward").to_pylist()
    ret[2] = float(value)
    pq.write_table(_set_column(table, "return_reward", ret), path)
    tid = table.column("trial_id")[2].as_py()
    _assert_refused(capsys, store, target, path.name, f"trial {tid}", "rewards_reward holds", "must be finite")


def test_infinite_return_with_finite_rewards_is_refused(capsys, store, target):
    pid = policy_id_for(TabularPolicy(BEHAVIOURS[1]).to_spec())
    path, table = _trial_file(store, pid)
    ret = table.column("return_reward").to_pylist()
    ret[5] = float("inf")
    pq.write_table(_set_column(table, "return_reward", ret), path)
    tid = table.column("trial_id")[5].as_py()
    _assert_refused(capsys, store, target, path.name, f"trial {tid}", "return_reward is inf")


def test_minus_inf_logged_propensity_is_refused(capsys, store, target):
    path, table = _trial_file(store, "logged")
    pq.write_table(_set_list_element(table, "behavior_logp", 1, 0, float("-inf")), path)
    tid = table.column("trial_id")[1].as_py()
    _assert_refused(capsys, store, target, path.name, f"trial {tid}", "behavior_logp holds -inf")


# ----------------------------------------------------------------------------- item 10
def _rewrite_polars(path):
    import polars as pl

    pl.read_parquet(path).write_parquet(path)


def _rewrite_duckdb(path):
    import duckdb

    tmp = path.with_name("." + path.name + ".tmp")
    duckdb.sql(f"COPY (SELECT * FROM read_parquet('{path}')) TO '{tmp}' (FORMAT parquet)")
    os.replace(tmp, path)


def _rewrite_narrow(path):
    """pyarrow defaults (nullable fields, no metadata) and narrower or other types."""
    table = pq.read_table(path)
    if "trial_id" not in table.column_names:
        pq.write_table(pa.table({c: table.column(c).to_pylist() for c in table.column_names}), path)
        return
    cols = {c: table.column(c).to_pylist() for c in table.column_names}
    types = {
        "trial_id": pa.large_string(), "policy_id": pa.string(), "seed": pa.uint64(), "n_steps": pa.uint16(),
        "created_at": pa.timestamp("ns", tz="UTC"), "observations": pa.list_(pa.int32()),
        "actions": pa.large_list(pa.uint8()), "rewards_reward": pa.list_(pa.int64()), "return_reward": pa.int32(),
        "behavior_logp": pa.large_list(pa.float64()),
    }
    cols["rewards_reward"] = [[int(r) for r in row] for row in cols["rewards_reward"]]
    cols["return_reward"] = [int(r) for r in cols["return_reward"]]
    pq.write_table(pa.table({c: pa.array(v, types[c]) for c, v in cols.items()}), path)


@pytest.mark.parametrize("rewrite", [_rewrite_polars, _rewrite_duckdb, _rewrite_narrow], ids=["polars", "duckdb", "narrow"])
def test_files_other_tools_wrote_give_the_same_estimate(capsys, store, rewrite):
    """One trial file and one policy file rewritten, beside files isreplay wrote. Before:
    pa.concat_tables raised ArrowInvalid (schemas differ) in validate, estimate, info."""
    before = _estimate(store)
    spec_pid = policy_id_for(TabularPolicy(BEHAVIOURS[1]).to_spec())
    for path in (_trial_file(store, spec_pid)[0], store / "policies" / f"{spec_pid}.parquet"):
        rewrite(path)
    shutil.rmtree(store / ".cache", ignore_errors=True)
    assert Store.open(store).validate() == []
    assert _estimate(store) == pytest.approx(before, abs=1e-12, rel=0)
    for cmd in ("validate", "info"):
        code, _, err = run(capsys, cmd, str(store))
        assert code == 0, err


def test_box_observations_rewritten_by_duckdb_read_back(tmp_path):
    """DuckDB writes fixed-size lists as plain lists; they are cast back when every vector has d entries."""
    info = StoreInfo(("reward",), SpaceInfo("box", shape=(2,), low=(0.0, 0.0), high=(1.0, 1.0)), SpaceInfo("discrete", n=2))
    Store.create(tmp_path / "s", info).append(
        [Trial(np.array([[0.1, 0.2], [0.3, 0.4]]), np.array([0, 1]), np.ones((2, 1)), behavior_logp=np.log([0.5, 0.5]))],
        None, policy_id="logged",
    )
    path = next((tmp_path / "s" / "trials").glob("*.parquet"))
    _rewrite_duckdb(path)
    assert pa.types.is_list(pq.read_table(path).schema.field("observations").type.value_type)
    store = Store.open(tmp_path / "s")
    assert store.validate() == []
    assert store.load().batch.observations.tolist() == [[0.1, 0.2], [0.3, 0.4]]


@pytest.mark.parametrize(
    "column, values, typ, needle",
    [
        ("seed", [2**63 + 1], pa.uint64(), "column 'seed' has type uint64, expected int64, and a value does not convert exactly"),
        ("actions", [[2**64 - 1]], pa.list_(pa.uint64()), "column 'actions' has type"),
        ("n_steps", [2**40], pa.int64(), "column 'n_steps' has type int64, expected int32, and a value"),
        ("actions", [[0.0]], pa.list_(pa.float64()), "expected list<item: int64>"),
        ("rewards_reward", [[2**53 + 1]], pa.list_(pa.int64()), "column 'rewards_reward' has type"),
    ],
    ids=["uint64-seed", "uint64-action", "n_steps-overflow", "float-actions", "int-beyond-2^53"],
)
def test_casts_that_would_change_a_value_are_refused(capsys, store, target, column, values, typ, needle):
    path, table = _trial_file(store, "logged")
    values = values + [table.column(column)[i].as_py() for i in range(1, table.num_rows)]
    pq.write_table(_set_column(table, column, values, typ), path)
    _assert_refused(capsys, store, target, path.name, needle)


# ----------------------------------------------------------------------------- item 16
README = (ROOT / "schemas" / "README.md").read_text()


def test_schema_readme_worked_example_gives_the_codes_id():
    m = re.search(r"```json\n\s*(\{.*?\})\n\s*```.*?`(p-[0-9a-f]{16})`", README, re.S)
    assert m, "schemas/README.md must give a worked example of a policy id"
    text, pid = m.group(1), m.group(2)
    spec = json.loads(text)
    assert canonical_spec(spec) == text and policy_id_for(spec) == pid
    assert "p-" + hashlib.sha256(text.encode("ascii")).hexdigest()[:16] == pid


def test_schema_readme_states_what_a_writer_must_know():
    for needle in ('"1"', "first 16", "lowercase", "sort_keys=True", "ensure_ascii", "1e-05",
                   "may hold several", "null", "finite", '"inf"', "how they combine"):
        assert needle in README, needle


def test_independent_writer_following_schemas_readme(tmp_path):
    """A store written with pyarrow and hashlib alone, as schemas/README.md says, validates;
    one file holds several trials, under a name of the writer's choosing."""
    root = tmp_path / "s"
    (root / "policies").mkdir(parents=True)
    (root / "trials").mkdir()
    (root / "store.json").write_text(json.dumps({
        "format": "isreplay-store", "schema_version": 1, "world": None, "sources": ["reward"],
        "observation_space": {"type": "discrete", "n": 2}, "action_space": {"type": "discrete", "n": 2},
        "default_features": None,
    }))
    spec_text = json.dumps({"class": "tabular", "probs": [[0.5, 0.5], [0.25, 0.75]]}, sort_keys=True, separators=(",", ":"))
    pid = "p-" + hashlib.sha256(spec_text.encode()).hexdigest()[:16]
    meta = {b"isreplay_schema_version": b"1"}
    now = pa.array([0, 0], pa.timestamp("us", tz="UTC"))
    policies = pa.table({"policy_id": [pid], "spec": [spec_text], "created_at": now[:1]})
    pq.write_table(policies.replace_schema_metadata(meta), root / "policies" / f"{pid}.parquet")
    logged = pa.table({"policy_id": ["mylog"], "spec": pa.array([None], pa.string()), "created_at": now[:1]})
    pq.write_table(logged, root / "policies" / "mylog.parquet")  # no metadata: version 1
    trials = pa.table({
        "trial_id": ["a", "b", "c"], "policy_id": [pid, pid, "mylog"], "seed": pa.array([None, None, None], pa.int64()),
        "n_steps": pa.array([2, 1, 1], pa.int32()), "created_at": pa.array([0, 0, 0], pa.timestamp("us", tz="UTC")),
        "observations": [[0, 1], [1], [0]], "actions": [[1, 1], [0], [1]],
        "rewards_reward": [[1.0, 2.0], [0.0], [5.0]], "return_reward": [3.0, 0.0, 5.0],
        "behavior_logp": pa.array([None, [float(np.log(0.25))], [float(np.log(0.9))]], pa.list_(pa.float64())),
    })
    pq.write_table(trials.replace_schema_metadata(meta), root / "trials" / "batch-one.parquet")
    store = Store.open(root)
    assert store.validate() == []
    data = store.load()
    assert data.n_trials == 3 and data.propensity_trials.tolist() == [False, False, True]
    assert SCHEMA_VERSION == 1
