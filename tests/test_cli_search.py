"""CLI: optimize, learn, evaluate and surface."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import pytest

from isreplay.cli import main
from isreplay.store import Store

DATA = Path(__file__).resolve().parents[1] / "data"


def run(capsys, *args):
    with pytest.raises(SystemExit) as exc:
        main([str(a) for a in args])
    out = capsys.readouterr()
    return exc.value.code, out.out, out.err


@pytest.fixture
def store(tmp_path):
    dst = tmp_path / "store"
    shutil.copytree(DATA / "leftright-store", dst)
    shutil.rmtree(dst / ".cache", ignore_errors=True)
    return dst


def test_optimize_writes_the_best_policy_and_reports_its_estimate(capsys, store, tmp_path):
    out = tmp_path / "best.json"
    code, stdout, err = run(capsys, "optimize", store, "--policy-class", "tabular", "--out", out, "--json")
    assert code == 0, err
    d = json.loads(stdout)
    assert {"value", "ess", "sum_sq_weights"} <= set(d["sources"]["reward"])
    spec = json.loads(out.read_text())
    assert spec["class"] == "tabular" and spec == d["policy"]
    # the written policy's estimate is what optimize reported
    code, stdout, _ = run(capsys, "estimate", store, "--target", out, "--json")
    assert json.loads(stdout)["sources"]["reward"]["value"] == pytest.approx(d["sources"]["reward"]["value"], rel=1e-9)
    # controlled search respects θ
    code, stdout, _ = run(capsys, "optimize", store, "--policy-class", "tabular", "--theta", "0.2", "--out", out, "--json")
    assert code == 0 and json.loads(stdout)["sources"]["reward"]["sum_sq_weights"] <= 0.2 + 1e-9


def test_optimize_bad_usage(capsys, store, tmp_path):
    code, _, err = run(capsys, "optimize", store, "--policy-class", "neural", "--out", tmp_path / "b.json")
    assert code == 2 and len(err.strip().splitlines()) == 1
    code, _, err = run(capsys, "optimize", store, "--policy-class", "tabular", "--maximize", "profit", "--out", tmp_path / "b.json")
    assert code == 1 and "unknown source" in err


def test_search_tol_reaches_the_search(capsys, store, tmp_path):
    """``--search-tol`` is the search's stopping tolerance (``optimize_policy(ftol=…)``):
    a loose one stops after the first step, below the default's optimum; a value outside
    (0, 1) is a one-line error, and ``learn`` rejects it before it makes a store."""
    out = tmp_path / "b.json"
    code, stdout, err = run(capsys, "optimize", store, "--policy-class", "tabular", "--out", out, "--json")
    assert code == 0, err
    default = json.loads(stdout)
    code, stdout, err = run(capsys, "optimize", store, "--policy-class", "tabular", "--search-tol", "0.5", "--out", out, "--json")
    assert code == 0, err
    loose = json.loads(stdout)
    assert loose["n_iterations"] < default["n_iterations"]
    assert loose["sources"]["reward"]["value"] < default["sources"]["reward"]["value"] - 1.0
    for bad in ("0", "1", "-1e-6"):
        code, _, err = run(capsys, "optimize", store, "--policy-class", "tabular", "--search-tol", bad, "--out", out)
        assert code == 1 and len(err.strip().splitlines()) == 1 and "--search-tol" in err
    s = tmp_path / "never"
    code, _, err = run(capsys, "learn", "isreplay/LeftRight-v0", "--store", s, "--policy-class", "tabular", "--trials", "2",
                       "--search-tol", "0")
    assert code == 1 and "--search-tol" in err and not s.exists()
    # the several-source and bounded searches have their own climbs: the option is refused there
    code, _, err = run(capsys, "learn", "isreplay/Cooperate-v0", "--store", s, "--policy-class", "tabular", "--trials", "2",
                       "--joint", "--weights", "0.5,0.5", "--search-tol", "1e-9")
    assert code == 1 and "one-source" in err and len(err.strip().splitlines()) == 1 and not s.exists()
    code, _, err = run(capsys, "learn", "isreplay/LeftRight-v0", "--store", s, "--policy-class", "tabular", "--trials", "2",
                       "--learner", "reinforce", "--search-tol", "1e-9")
    assert code == 1 and "reinforce" in err and len(err.strip().splitlines()) == 1 and not s.exists()


def test_learn_evaluate_and_exact_agree(capsys, tmp_path):
    s, best = tmp_path / "s", tmp_path / "best.json"
    code, stdout, err = run(capsys, "learn", "isreplay/LoadUnload-v0", "--store", s, "--policy-class", "fsc", "--memory-states", "2",
                            "--trials", "6", "--seed", "3", "--out", best, "--json")
    assert code == 0, err
    d = json.loads(stdout)
    assert d["n_trials"] == 6 and len(d["returns"]) == 6
    assert Store.open(s).load().n_trials == 6
    code, stdout, _ = run(capsys, "evaluate", "isreplay/LoadUnload-v0", "--policy", best, "--trials", "4000", "--seed", "1", "--json")
    ev = json.loads(stdout)["sources"]["deliveries"]
    code, stdout, _ = run(capsys, "exact", "isreplay/LoadUnload-v0", "--policy", best, "--json")
    ex = json.loads(stdout)["sources"]["deliveries"]["value"]
    assert abs(ev["value"] - ex) <= 4 * ev["stderr"] + 1e-9


def test_learn_reinforce_with_external_memory(capsys, tmp_path):
    code, stdout, err = run(capsys, "learn", "isreplay/LoadUnload-v0", "--store", tmp_path / "s", "--policy-class", "tabular",
                            "--learner", "reinforce", "--external-memory", "2", "--trials", "5", "--seed", "0", "--json")
    assert code == 0, err
    assert json.loads(stdout)["n_trials"] == 5
    assert Store.open(tmp_path / "s").info.external_memory == 2


def test_learn_factored_external_memory_then_optimize_and_exact(capsys, tmp_path):
    """--policy-class factored: one table for the move and one for the memory write; the
    stored policies are factored, optimize searches that class, exact judges it on the
    wrapped world (what the policy's joint table says)."""
    s, best = tmp_path / "s", tmp_path / "best.json"
    code, stdout, err = run(capsys, "learn", "isreplay/LoadUnload-v0", "--store", s, "--policy-class", "factored",
                            "--external-memory", "2", "--trials", "4", "--seed", "0", "--json")
    assert code == 0, err
    assert json.loads(stdout)["best_policy"]["class"] == "factored"
    code, stdout, err = run(capsys, "optimize", s, "--policy-class", "factored", "--out", best, "--json")
    assert code == 0, err
    spec = json.loads(best.read_text())
    assert spec["class"] == "factored" and [len(t[0]) for t in spec["factors"]] == [2, 2]
    code, stdout, err = run(capsys, "exact", "isreplay/LoadUnload-v0", "--external-memory", "2", "--policy", best, "--json")
    assert code == 0, err
    assert 0.0 <= json.loads(stdout)["sources"]["deliveries"]["value"] <= 13.0


def test_factored_needs_external_memory(capsys, tmp_path):
    code, _, err = run(capsys, "learn", "isreplay/LoadUnload-v0", "--store", tmp_path / "s", "--policy-class", "factored",
                       "--trials", "2")
    assert code != 0
    assert "factored policy needs a product action space" in err and len(err.strip().splitlines()) == 1
    assert not (tmp_path / "s").exists()  # options are checked before a store is made


def test_surface_plot_and_json(capsys, store, tmp_path):
    png = tmp_path / "surface.png"
    code, stdout, err = run(capsys, "surface", store, "--target", DATA / "target.json", "--vary", "probs[0][0]=0:1:11",
                            "--vary", "probs[1][0]=0:1:11", "--exact", "--out", png, "--json")
    assert code == 0, err
    d = json.loads(stdout)
    assert png.stat().st_size > 10_000 and png.read_bytes()[:4] == b"\x89PNG"
    grid = d["sources"]["reward"]["value"]
    assert len(grid) == 11 and len(grid[0]) == 11
    assert d["exact"] is not None
    code, _, err = run(capsys, "surface", store, "--target", DATA / "target.json", "--vary", "nonsense", "--out", png)
    assert code == 1 and len(err.strip().splitlines()) == 1
