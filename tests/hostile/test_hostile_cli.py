"""Hostile use of the command line (issue 12, items 6, 11, 12, 13 and 14).

Each test builds the bad input from scratch and asserts the exact failure mode: one
line on stderr (never a traceback), the exit code, and a store left as it was (or
never made). Signals and concurrent runs use real processes.
"""

from __future__ import annotations

import errno
import json
import os
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import pyarrow.parquet as pq
import pytest

from isreplay.cli import _print_json, main

from helpers import tree_digest

LR = "isreplay/LeftRight-v0"
HALF = {"class": "tabular", "probs": [[0.5, 0.5], [0.5, 0.5]]}
#: behaviour that always takes action 0 at observation 0
LEFT_AT_0 = {"class": "tabular", "probs": [[1.0, 0.0], [0.5, 0.5]]}
#: a target that never takes action 0 at observation 0: every stored trial has weight 0
RIGHT_AT_0 = {"class": "tabular", "probs": [[0.0, 1.0], [0.5, 0.5]]}


def run(capsys, *args):
    """Run the CLI in-process; returns (exit code, stdout, stderr)."""
    with pytest.raises(SystemExit) as exc:
        main([str(a) for a in args])
    out = capsys.readouterr()
    return exc.value.code, out.out, out.err


def write_spec(path: Path, spec) -> Path:
    path.write_text(spec if isinstance(spec, str) else json.dumps(spec))
    return path


def strict_json(text: str):
    """Parse --json output, failing on NaN / Infinity (not JSON)."""
    def bad(c):
        raise AssertionError(f"{c} in --json output")
    return json.loads(text, parse_constant=bad)


def one_error_line(err: str, *fragments: str) -> str:
    """The single stderr line: 'isreplay: error: ...' containing every fragment."""
    assert "Traceback" not in err, err
    lines = err.strip().splitlines()
    assert len(lines) == 1, err
    line = lines[0]
    assert line.startswith("isreplay: error: "), line
    for f in fragments:
        assert f in line, (f, line)
    return line


def cli_process(*args, cwd: Path, **kw) -> subprocess.Popen:
    return subprocess.Popen([sys.executable, "-m", "isreplay.cli", *map(str, args)], cwd=cwd,
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, **kw)


def n_stored(store: Path) -> int:
    return sum(pq.read_metadata(p).num_rows for p in (store / "trials").glob("*.parquet") if not p.name.startswith("."))


@pytest.fixture(scope="module")
def base_store(tmp_path_factory):
    root = tmp_path_factory.mktemp("hostile_cli")
    b = write_spec(root / "b.json", LEFT_AT_0)
    with pytest.raises(SystemExit) as exc:
        main(["simulate", LR, "--policy", str(b), "--trials", "20", "--store", str(root / "store"), "--seed", "0"])
    assert exc.value.code == 0
    return root / "store"


@pytest.fixture
def store(base_store, tmp_path):
    dst = tmp_path / "store"
    shutil.copytree(base_store, dst)
    return dst


# --------------------------------------------------------------------------- item 6
def test_item6_undefined_estimate_is_null_and_exits_1(capsys, store, tmp_path):
    """Every weight is zero: the estimate does not exist. Before: value NaN printed
    as `NaN` (not JSON) and exit 0; text showed 'nan'."""
    target = write_spec(tmp_path / "t.json", RIGHT_AT_0)
    code, out, err = run(capsys, "estimate", store, "--target", target, "--json")
    d = strict_json(out)
    assert code == 1
    assert d["sources"]["reward"]["value"] is None and d["sources"]["reward"]["stderr"] is None
    assert any("every importance weight is zero" in n for n in d["notes"])
    one_error_line(err, "the estimate is undefined", "every importance weight is zero")

    code, out, err = run(capsys, "estimate", store, "--target", target)
    assert code == 1
    assert "undefined" in out and "nan" not in out.lower()
    assert err.strip().splitlines()[-1].startswith("isreplay: error: the estimate is undefined")
    assert "Traceback" not in err


def test_item6_info_of_an_empty_store_has_no_nan(capsys, tmp_path):
    """Before: the mean, std, min and max of no returns were NaN in --json and 'nan' in text."""
    from isreplay.api import store_info_for_env
    from isreplay.store import Store
    from isreplay.worlds import make_env

    path = tmp_path / "empty"
    Store.create(path, store_info_for_env(make_env(LR, {}), LR, {}, None))
    code, out, err = run(capsys, "info", path, "--json")
    assert code == 0, err
    d = strict_json(out)
    assert d["n_trials"] == 0 and d["returns"]["reward"] == {"mean": None, "std": None, "min": None, "max": None}
    code, out, _ = run(capsys, "info", path)
    assert code == 0 and "mean undefined" in out and "nan" not in out.lower()


def test_item6_print_json_never_emits_nan_or_infinity(capsys):
    """The one serialiser of every --json: non-finite floats (NumPy ones too) are null."""
    import numpy as np

    _print_json({"a": float("nan"), "b": [float("inf"), -np.inf, np.float32("nan"), np.float64(1.5)],
                 "c": np.array([1.0, np.nan]), "d": (np.int64(3), None)})
    d = strict_json(capsys.readouterr().out)
    assert d == {"a": None, "b": [None, None, None, 1.5], "c": [1.0, None], "d": [3, None]}


# --------------------------------------------------------------------------- item 11
SEED_CASES = {
    # before: a traceback after the store was made (simulate, learn) or at once (evaluate)
    "simulate negative": (["simulate", LR, "--policy", "{b}", "--trials", "3", "--store", "{s}", "--seed", "-1"], "--seed"),
    "simulate 2^63": (["simulate", LR, "--policy", "{b}", "--trials", "3", "--store", "{s}", "--seed", str(2**63)], "--seed"),
    "simulate overflow": (["simulate", LR, "--policy", "{b}", "--trials", "3", "--store", "{s}", "--seed", str(2**63 - 2)],
                          "at most 9223372036854775805"),
    "learn negative": (["learn", LR, "--store", "{s}", "--policy-class", "tabular", "--trials", "3", "--seed", "-5"], "--seed"),
    # before: every trial ran, then an OverflowError traceback
    "learn overflow": (["learn", LR, "--store", "{s}", "--policy-class", "tabular", "--trials", "3", "--seed", str(2**62)],
                       "S·1000003 + k"),
    "evaluate negative": (["evaluate", LR, "--policy", "{b}", "--trials", "3", "--seed", "-1"], "--seed"),
}


@pytest.mark.parametrize("case", sorted(SEED_CASES))
def test_item11_seed_out_of_range_is_a_usage_error(capsys, tmp_path, case):
    args, fragment = SEED_CASES[case]
    b = write_spec(tmp_path / "b.json", HALF)
    s = tmp_path / "new-store"
    code, out, err = run(capsys, *[a.format(b=b, s=s) for a in args])
    assert code == 2
    one_error_line(err, fragment)
    assert not s.exists()


def test_item11_out_is_checked_before_the_work(capsys, store, tmp_path):
    """Before: optimize searched, then died with an IsADirectoryError traceback; learn
    ran every trial first."""
    outdir = tmp_path / "outdir"
    outdir.mkdir()
    before = tree_digest(store)
    code, _, err = run(capsys, "optimize", store, "--policy-class", "tabular", "--out", outdir)
    assert code == 1
    one_error_line(err, f"--out {outdir}: is a directory")
    assert tree_digest(store) == before  # not even the denominators cache: no search ran

    new = tmp_path / "learn-store"
    code, _, err = run(capsys, "learn", LR, "--store", new, "--policy-class", "tabular", "--trials", "3",
                       "--out", outdir, "--json")
    assert code == 1
    one_error_line(err, "is a directory")
    assert not new.exists()

    code, _, err = run(capsys, "learn", LR, "--store", new, "--policy-class", "tabular", "--trials", "3",
                       "--out", tmp_path / "missing" / "best.json", "--json")
    assert code == 1
    one_error_line(err, "does not exist")
    assert not new.exists()


def test_item11_full_disk_is_one_line_and_the_store_is_unchanged(capsys, store, tmp_path, monkeypatch):
    """A full disk (ENOSPC from the Parquet writer). Before: an OSError traceback."""
    b = write_spec(tmp_path / "b.json", LEFT_AT_0)
    # a learn run first, so that the store's lock file exists before the digest
    code, _, err = run(capsys, "learn", LR, "--store", store, "--policy-class", "tabular", "--trials", "21", "--json")
    assert code == 0, err
    before = tree_digest(store)

    def full(*a, **k):
        raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC))

    monkeypatch.setattr(pq, "write_table", full)
    code, _, err = run(capsys, "simulate", LR, "--policy", b, "--trials", "5", "--store", store)
    assert code == 1
    one_error_line(err, "No space left on device", "0 trial(s) from this run are in the store")
    assert tree_digest(store) == before
    code, _, err = run(capsys, "learn", LR, "--store", store, "--policy-class", "tabular", "--trials", "25", "--json")
    assert code == 1
    one_error_line(err, "No space left on device", "0 trial(s) from this run are in the store (21 in all)")
    assert tree_digest(store) == before
    monkeypatch.undo()

    # a full disk when the chosen policy is written at the end
    import isreplay.policies

    monkeypatch.setattr(isreplay.policies, "save_policy", full)
    code, _, err = run(capsys, "optimize", store, "--policy-class", "tabular", "--out", tmp_path / "best.json")
    assert code == 1
    one_error_line(err, f"--out {tmp_path / 'best.json'}: cannot write (No space left on device)")


def test_item11_read_only_store_is_refused_before_any_trial(capsys, store, tmp_path, monkeypatch):
    """Files cannot be created in the store (EACCES, as on a read-only store; root
    ignores chmod, so the refusal is simulated at the file-creation call). Before: a
    PermissionError traceback, after simulate had run every trial."""
    import tempfile

    b = write_spec(tmp_path / "b.json", LEFT_AT_0)
    before = tree_digest(store)
    real = tempfile.mkstemp

    def refuse(*a, dir=None, **k):
        if dir is not None and Path(dir).resolve().is_relative_to(store.resolve()):
            raise PermissionError(errno.EACCES, os.strerror(errno.EACCES), str(dir))
        return real(*a, dir=dir, **k)

    monkeypatch.setattr(tempfile, "mkstemp", refuse)
    for args in (["simulate", LR, "--policy", b, "--trials", "5", "--store", store],
                 ["learn", LR, "--store", store, "--policy-class", "tabular", "--trials", "25", "--json"]):
        code, _, err = run(capsys, *args)
        assert code == 1
        one_error_line(err, "cannot write to the store (Permission denied)")
        assert tree_digest(store) == before


@pytest.mark.skipif(os.geteuid() == 0, reason="root ignores file modes, so chmod cannot make a store read-only")
def test_item11_chmod_read_only_store(capsys, store, tmp_path):
    b = write_spec(tmp_path / "b.json", LEFT_AT_0)
    paths = [store, *store.rglob("*")]
    for p in paths:
        p.chmod(p.stat().st_mode & ~0o222)
    try:
        before = tree_digest(store)
        code, _, err = run(capsys, "simulate", LR, "--policy", b, "--trials", "5", "--store", store)
        assert code == 1
        one_error_line(err, "Permission denied")
        assert tree_digest(store) == before
    finally:
        for p in paths:
            p.chmod(p.stat().st_mode | 0o200)
    ro = write_spec(tmp_path / "ro.json", HALF)
    ro.chmod(0o444)
    before = tree_digest(store)
    code, _, err = run(capsys, "optimize", store, "--policy-class", "tabular", "--out", ro)
    assert code == 1
    one_error_line(err, f"--out {ro}: cannot write (Permission denied)")
    assert tree_digest(store) == before and ro.read_text() == json.dumps(HALF)


def test_item11_other_os_errors_are_one_line(capsys, store, tmp_path, monkeypatch):
    """An OSError the library does not name (here: reading a trial file) is still one line, exit 1."""
    import isreplay.store

    def broken(*a, **k):
        raise OSError(errno.EIO, os.strerror(errno.EIO), "trials/x.parquet")

    monkeypatch.setattr(isreplay.store.Store, "load", broken)
    code, _, err = run(capsys, "optimize", store, "--policy-class", "tabular", "--out", tmp_path / "best.json")
    assert code == 1
    one_error_line(err, "trials/x.parquet: Input/output error")


# --------------------------------------------------------------------------- item 12
def test_item12_two_learn_runs_do_not_overshoot(tmp_path):
    """Two `learn --trials 30` on one store at once. Before: both filled the store to
    30 from what they saw at the start, ending with about 60 trials. Now a run holds
    STORE/.lock; the other is refused at once with one line (exit 1), or, if it starts
    after the first has finished, finds the store full."""
    store = tmp_path / "store"
    procs = [cli_process("learn", LR, "--store", store, "--policy-class", "tabular", "--trials", "30",
                         "--seed", str(i), "--json", cwd=tmp_path) for i in range(2)]
    results = [p.communicate(timeout=300) + (p.returncode,) for p in procs]
    for out, err, code in results:
        assert "Traceback" not in err, err
        if code == 1:
            one_error_line(err, "another learn run is using this store", ".lock")
        else:
            assert code == 0, err
            assert strict_json(out)["n_trials"] == 30
    assert n_stored(store) == 30
    check = subprocess.run([sys.executable, "-m", "isreplay.cli", "validate", str(store)], capture_output=True, text=True)
    assert check.returncode == 0, check.stderr


# --------------------------------------------------------------------------- item 13
TAB = {"class": "tabular", "probs": [[0.5, 0.5], [0.5, 0.5]]}
FSC = {"class": "fsc", "action_probs": [[[0.5, 0.5]], [[0.5, 0.5]]], "memory_probs": [[[1.0]], [[1.0]]],
       "initial_memory": [1.0]}
FAC = {"class": "factored", "factors": [[[0.5, 0.5], [0.5, 0.5]]]}
BZ = {"class": "boltzmann", "weights": [0.0, 0.0, 0.0, 0.0], "features": "onehot:2:2"}


def _mix(*components, weights=None):
    return {"class": "mixture", "weights": weights or [1.0 / len(components)] * len(components),
            "components": list(components)}


def _nested(depth):
    spec = TAB
    for _ in range(depth):
        spec = _mix(spec)
    return spec


BAD_SPECS = {
    # before: UnicodeDecodeError traceback
    "non-utf8": (b'{"class": "tabular", "probs": [[0.5, 0.5], [0.5, 0.5]], "x": "\xff"}', "not UTF-8 text (byte 0xff"),
    # before: RecursionError traceback (in the JSON parser, and in from_spec)
    "deep json": ("[" * 100_000 + "]" * 100_000, "nested too deeply"),
    "deep mixture": (_nested(300), "mixtures are nested more than 32 deep"),
    # before: TypeError traceback (unhashable list)
    "class list": ({**TAB, "class": ["tabular"]}, "'class' must be a string"),
    # before: accepted as 0.5 and 1.0
    "tabular strings": ({**TAB, "probs": [["0.5", "0.5"], [0.5, 0.5]]}, "probs[0][0] is the string '0.5', not a number"),
    "tabular booleans": ({**TAB, "probs": [[True, False], [0.5, 0.5]]}, "probs[0][0] is the boolean true, not a number"),
    "fsc booleans": ({**FSC, "initial_memory": [True]}, "initial_memory[0] is the boolean true"),
    "fsc strings": ({**FSC, "memory_probs": [[["1"]], [[1.0]]]}, "memory_probs[0][0][0] is the string '1'"),
    "factored booleans": ({**FAC, "factors": [[[True, False], [0.5, 0.5]]]}, "factors[0][0][0] is the boolean true"),
    "boltzmann booleans": ({**BZ, "weights": [True, 0, 0, 0]}, "weights[0] is the boolean true"),
    "boltzmann strings": ({**BZ, "weights": ["1", 0, 0, 0]}, "weights[0] is the string '1'"),
    "boltzmann bound string": ({**BZ, "bound": "3"}, "the weight bound must be a number, got the string '3'"),
    "boltzmann bound boolean": ({**BZ, "bound": True}, "the weight bound must be a number, got the boolean true"),
    "mixture weight boolean": (_mix(TAB, weights=[True]), "weights[0] is the boolean true"),
    "nested component strings": (_mix(_mix({**TAB, "probs": [["1", 0], [0.5, 0.5]]})),
                                 "mixture component 0: mixture component 0: probs must be a numeric array [observation][action]: "
                                 "probs[0][0] is the string '1'"),
    # before: silently ignored
    "tabular unknown key": ({**TAB, "prob": [[1.0, 0.0]]}, "tabular spec has an unknown key 'prob'"),
    "fsc unknown key": ({**FSC, "initial": [1.0]}, "fsc spec has an unknown key 'initial'"),
    "factored unknown key": ({**FAC, "sizes": [2]}, "factored spec has an unknown key 'sizes'"),
    "boltzmann unknown key": ({**BZ, "temperature": 2}, "boltzmann spec has an unknown key 'temperature'"),
    "mixture unknown key": ({**_mix(TAB), "weight": [1.0]}, "mixture spec has an unknown key 'weight'"),
    "nested unknown key": (_mix(TAB, _mix({**TAB, "comment": "x"})),
                           "mixture component 1: mixture component 0: tabular spec has an unknown key 'comment'"),
    "duplicate key": ('{"class": "tabular", "probs": [[1, 0], [1, 0]], "probs": [[0.5, 0.5], [0.5, 0.5]]}',
                      "key 'probs' appears twice"),
}


@pytest.mark.parametrize("case", sorted(BAD_SPECS))
def test_item13_bad_spec_files_are_one_line_errors(capsys, store, tmp_path, case):
    text, fragment = BAD_SPECS[case]
    path = tmp_path / "spec.json"
    if isinstance(text, bytes):
        path.write_bytes(text)
    else:
        write_spec(path, text)
    before = tree_digest(store)
    code, out, err = run(capsys, "estimate", store, "--target", path, "--json")
    assert code == 1 and out == ""
    one_error_line(err, f"{path}: ", fragment)
    assert tree_digest(store) == before


def test_item13_absurd_memory_states_is_refused_before_allocating(capsys, store, tmp_path):
    """Before: `--memory-states 100000` tried to allocate 373 GiB (numpy MemoryError traceback)."""
    new = tmp_path / "lu"
    code, _, err = run(capsys, "learn", "isreplay/LoadUnload-v0", "--store", new, "--policy-class", "fsc",
                       "--memory-states", "100000", "--trials", "2")
    assert code == 2
    one_error_line(err, "--memory-states", "256")
    assert not new.exists()
    before = tree_digest(store)
    code, _, err = run(capsys, "optimize", store, "--policy-class", "fsc", "--memory-states", "100000",
                       "--out", tmp_path / "o.json")
    assert code == 2
    one_error_line(err, "--memory-states", "256")
    assert tree_digest(store) == before


# --------------------------------------------------------------------------- item 14
def _wait_for(cond, timeout=120.0):
    t0 = time.monotonic()
    while not cond():
        if time.monotonic() - t0 > timeout:
            raise AssertionError("timed out waiting for the command to start")
        time.sleep(0.05)


def _trial_files(store: Path) -> list[Path]:
    d = store / "trials"
    return [p for p in d.glob("*.parquet") if not p.name.startswith(".")] if d.is_dir() else []


def _interrupt(proc: subprocess.Popen) -> tuple[str, str]:
    proc.send_signal(signal.SIGINT)
    out, err = proc.communicate(timeout=120)
    return out, err


def _validate(store: Path) -> None:
    check = subprocess.run([sys.executable, "-m", "isreplay.cli", "validate", str(store)], capture_output=True, text=True)
    assert check.returncode == 0, check.stderr


def test_item14_ctrl_c_on_simulate_keeps_and_counts_the_finished_trials(tmp_path):
    """Before: 'isreplay: interrupted' with no count, and the trials of the current
    file (up to 999) were lost."""
    b = write_spec(tmp_path / "b.json", HALF)
    store = tmp_path / "store"
    proc = cli_process("simulate", LR, "--policy", b, "--trials", "1000000", "--store", store, "--seed", "0", cwd=tmp_path)
    _wait_for(lambda: _trial_files(store) or proc.poll() is not None)
    time.sleep(0.3)
    _, err = _interrupt(proc)
    assert proc.returncode == 130, err
    lines = err.strip().splitlines()
    assert len(lines) == 1 and "Traceback" not in err, err
    n = n_stored(store)
    assert lines[0] == f"isreplay: interrupted: {n} trials from this run are in {store} ({n} in all)"
    assert n >= 1000
    _validate(store)


def test_item14_ctrl_c_on_learn_counts_the_trials_kept(tmp_path):
    store = tmp_path / "store"
    proc = cli_process("learn", LR, "--store", store, "--policy-class", "tabular", "--trials", "100000",
                       "--seed", "0", "--json", cwd=tmp_path)
    _wait_for(lambda: len(_trial_files(store)) >= 3 or proc.poll() is not None)
    _, err = _interrupt(proc)
    assert proc.returncode == 130, err
    lines = err.strip().splitlines()
    assert len(lines) == 1 and "Traceback" not in err, err
    n = n_stored(store)
    assert n >= 3
    assert lines[0] == (f"isreplay: interrupted: {n} trials from this run are in {store} ({n} in all); "
                        "run the same command to continue")
    _validate(store)


def test_item14_ctrl_c_on_evaluate_says_nothing_was_written(tmp_path):
    b = write_spec(tmp_path / "b.json", HALF)
    # import everything first, so that the signal lands in the evaluation itself
    code = ("import sys, isreplay.cli, isreplay.api, isreplay.evaluate, isreplay.worlds; "
            "sys.stderr.write('ready\\n'); sys.stderr.flush(); isreplay.cli.main(sys.argv[1:])")
    proc = subprocess.Popen([sys.executable, "-c", code, "evaluate", LR, "--policy", str(b), "--trials", "20000000",
                             "--seed", "0"], cwd=tmp_path, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    assert proc.stderr.readline() == "ready\n"
    time.sleep(1.0)
    out, err = _interrupt(proc)
    assert proc.returncode == 130, err
    lines = err.strip().splitlines()
    assert len(lines) == 1 and "Traceback" not in err, err
    prefix = "isreplay: interrupted: nothing was written (evaluate keeps no trials); "
    assert lines[0].startswith(prefix) and lines[0].endswith(" of 20000000 trials had run"), lines[0]
    assert int(lines[0][len(prefix):].split()[0]) < 20_000_000
    assert out == "" and sorted(p.name for p in tmp_path.iterdir()) == ["b.json"]
