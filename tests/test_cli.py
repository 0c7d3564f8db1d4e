"""The command line: results, --json, and one-line errors that leave the store untouched."""

from __future__ import annotations

import json
import shutil
import subprocess
import sys

import numpy as np
import pyarrow as pa
import pyarrow.compute as pc
import pyarrow.parquet as pq
import pytest

from isreplay.cli import main

from helpers import tree_digest

LR = "isreplay/LeftRight-v0"


def run(capsys, *args):
    """Run the CLI in-process; returns (exit code, stdout, stderr)."""
    with pytest.raises(SystemExit) as exc:
        main(list(args))
    out = capsys.readouterr()
    return exc.value.code, out.out, out.err


def write_policy(path, spec):
    path.write_text(json.dumps(spec))
    return str(path)


@pytest.fixture(scope="module")
def base_store(tmp_path_factory):
    """A left-right store from two behaviour policies (built once, copied per test)."""
    root = tmp_path_factory.mktemp("base")
    store = root / "store"
    for i, spec in enumerate(([[0.5, 0.5], [0.5, 0.5]], [[0.3, 0.7], [0.8, 0.2]])):
        p = write_policy(root / f"b{i}.json", {"class": "tabular", "probs": spec})
        with pytest.raises(SystemExit) as exc:
            main(["simulate", LR, "--policy", p, "--trials", "30", "--store", str(store), "--seed", str(i)])
        assert exc.value.code == 0
    return store


@pytest.fixture
def store(base_store, tmp_path):
    dst = tmp_path / "store"
    shutil.copytree(base_store, dst)
    return dst


@pytest.fixture
def target(tmp_path):
    return write_policy(tmp_path / "target.json", {"class": "tabular", "probs": [[0.4, 0.6], [0.7, 0.3]]})


def test_exact_reference_values(capsys, tmp_path):
    opt = write_policy(tmp_path / "opt.json", {"class": "tabular", "probs": [[0.41, 0.59], [1.0, 0.0]]})
    half = write_policy(tmp_path / "half.json", {"class": "tabular", "probs": [[0.5, 0.5], [0.5, 0.5]]})
    code, out, _ = run(capsys, "exact", LR, "--policy", opt, "--json")
    assert code == 0 and json.loads(out)["sources"]["reward"]["value"] == pytest.approx(70.09, abs=0.01)
    code, out, _ = run(capsys, "exact", LR, "--policy", half, "--json")
    assert code == 0 and json.loads(out)["sources"]["reward"]["value"] == pytest.approx(39.00, abs=0.005)


def test_estimate_json_and_text(capsys, store, target):
    code, out, err = run(capsys, "estimate", str(store), "--target", target, "--json")
    assert code == 0, err
    d = json.loads(out)
    assert d["n_trials"] == 60 and d["estimator"] == "normalized"
    s = d["sources"]["reward"]
    assert set(s) >= {"value", "ess", "sum_sq_weights", "stderr"} and 1 <= s["ess"] <= 60
    code, out, _ = run(capsys, "estimate", str(store), "--target", target, "--estimator", "unnormalized")
    assert code == 0 and "unnormalized" in out and "reward:" in out
    assert (store / ".cache" / "log_density.npz").exists()  # denominators cached for the next target


def test_info_validate_envs(capsys, store):
    code, out, _ = run(capsys, "info", str(store), "--json")
    d = json.loads(out)
    assert code == 0 and d["n_trials"] == 60 and d["n_policies"] == 2 and d["sources"] == ["reward"]
    assert d["returns"]["reward"]["max"] <= 100
    code, out, _ = run(capsys, "validate", str(store))
    assert code == 0 and "valid" in out
    code, out, _ = run(capsys, "envs", "--json")
    assert LR in {w["id"] for w in json.loads(out)["worlds"]}


def _rewrite_first_trial_file(store, edit):
    path = sorted((store / "trials").glob("*.parquet"))[0]
    table = pq.read_table(path)
    pq.write_table(edit(table), path)


def _set(table, name, array):
    return table.set_column(table.column_names.index(name), name, array)


def _replace_list_values(table, name, fn, value_type):
    col = table.column(name).combine_chunks()
    values = fn(col.values.to_numpy(zero_copy_only=False).copy())
    return _set(table, name, pa.ListArray.from_arrays(col.offsets, pa.array(values, type=value_type)))


CORRUPTIONS = {
    "missing column": (lambda t: t.drop_columns(["actions"]), "column 'actions' is missing"),
    "wrong type": (lambda t: _set(t, "actions", pa.array([[str(a) for a in row] for row in t.column("actions").to_pylist()])), "column 'actions' has type"),
    "action out of range": (lambda t: _replace_list_values(t, "actions", lambda v: np.where(np.arange(len(v)) == 5, 7, v), pa.int64()), "action is out of range"),
    "observation out of range": (lambda t: _replace_list_values(t, "observations", lambda v: np.where(np.arange(len(v)) == 3, -1, v), pa.int64()), "observation is out of range"),
    "unknown policy": (lambda t: _set(t, "policy_id", pa.array(["p-nosuchpolicy"] * t.num_rows)), "is not in"),
    "NaN reward": (lambda t: _replace_list_values(t, "rewards_reward", lambda v: np.where(np.arange(len(v)) == 2, np.nan, v), pa.float64()), "NaN"),
    "length mismatch": (lambda t: _set(t, "n_steps", pc.add(t.column("n_steps"), pa.scalar(1, pa.int32()))), "n_steps"),
}


@pytest.mark.parametrize("kind", sorted(CORRUPTIONS))
def test_bad_store_gives_one_line_exit_1_and_is_untouched(capsys, store, target, kind):
    edit, message = CORRUPTIONS[kind]
    _rewrite_first_trial_file(store, edit)
    before = tree_digest(store)
    for args in (["validate", str(store)], ["estimate", str(store), "--target", target], ["info", str(store)]):
        code, out, err = run(capsys, *args)
        assert code == 1, (args, out, err)
        lines = err.strip().splitlines()
        assert len(lines) == 1 and message in lines[0] and "Traceback" not in err, err
        assert ".parquet" in lines[0]  # names the file
    assert tree_digest(store) == before


def test_newer_schema_version(capsys, store, target):
    meta = store / "store.json"
    d = json.loads(meta.read_text())
    d["schema_version"] = 99
    meta.write_text(json.dumps(d))
    before = tree_digest(store)
    code, _, err = run(capsys, "estimate", str(store), "--target", target)
    assert code == 1 and len(err.strip().splitlines()) == 1 and "schema version 99 is newer" in err
    assert tree_digest(store) == before


BAD_POLICIES = {
    "rows not summing to 1": ({"class": "tabular", "probs": [[0.5, 0.6], [0.5, 0.5]]}, "sums to"),
    "wrong shape": ({"class": "tabular", "probs": [[0.2, 0.3, 0.5], [0.5, 0.25, 0.25]]}, "shape"),
    "negative entry": ({"class": "tabular", "probs": [[1.5, -0.5], [0.5, 0.5]]}, "negative"),
    "unknown class": ({"class": "neural", "probs": [[0.5, 0.5], [0.5, 0.5]]}, "unknown policy class"),
    "not an object": ([1, 2, 3], "JSON object"),
}


@pytest.mark.parametrize("kind", sorted(BAD_POLICIES))
def test_malformed_policy_gives_one_line_exit_1_and_writes_nothing(capsys, store, tmp_path, kind):
    spec, message = BAD_POLICIES[kind]
    bad = write_policy(tmp_path / "bad.json", spec)
    before = tree_digest(store)
    for args in (
        ["estimate", str(store), "--target", bad],
        ["simulate", LR, "--policy", bad, "--trials", "3", "--store", str(store)],
        ["exact", LR, "--policy", bad],
    ):
        code, out, err = run(capsys, *args)
        assert code == 1, (args, out, err)
        lines = err.strip().splitlines()
        assert len(lines) == 1 and message in lines[0] and "Traceback" not in err, err
    assert tree_digest(store) == before


def test_invalid_json_policy_file(capsys, tmp_path):
    p = tmp_path / "p.json"
    p.write_text("{not json")
    code, _, err = run(capsys, "exact", LR, "--policy", str(p))
    assert code == 1 and "not valid JSON" in err and len(err.strip().splitlines()) == 1


@pytest.mark.parametrize(
    "args",
    [
        ["estimate", "STORE", "--target", "T", "--estimator", "median"],
        ["simulate", LR, "--policy", "T", "--trials", "0", "--store", "X"],
        ["exact", LR, "--policy", "T", "--env-kwargs", "[1]"],
        ["estimate"],
        ["no-such-command"],
    ],
)
def test_bad_usage_exits_2_with_one_line(capsys, args):
    code, _, err = run(capsys, *args)
    assert code == 2 and len(err.strip().splitlines()) == 1 and "Traceback" not in err, err


def test_unknown_env_is_one_line(capsys, tmp_path):
    p = write_policy(tmp_path / "p.json", {"class": "tabular", "probs": [[0.5, 0.5]]})
    code, _, err = run(capsys, "exact", "isreplay/NoSuchWorld-v0", "--policy", p)
    assert code == 1 and len(err.strip().splitlines()) == 1


def test_console_script_and_shim_run(tmp_path):
    p = write_policy(tmp_path / "p.json", {"class": "tabular", "probs": [[0.5, 0.5], [0.5, 0.5]]})
    r = subprocess.run([sys.executable, "cli.py", "exact", LR, "--policy", p, "--json"], capture_output=True, text=True,
                       cwd=__import__("pathlib").Path(__file__).resolve().parents[1])
    assert r.returncode == 0, r.stderr
    assert json.loads(r.stdout)["sources"]["reward"]["value"] == pytest.approx(39.0, abs=0.005)
