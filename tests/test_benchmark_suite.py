"""The benchmark suite (issue 15): every benchmark has a quick tier and is listed in
benchmarks/README.md; peers.py's contenders compute the library's estimate."""

from __future__ import annotations

import sys
from pathlib import Path

import numpy as np
import pytest

BENCH = Path(__file__).resolve().parents[1] / "benchmarks"
sys.path.insert(0, str(BENCH))

import peers  # noqa: E402
import run_all  # noqa: E402


def test_every_benchmark_has_a_quick_tier_and_a_readme_entry():
    readme = (BENCH / "README.md").read_text(encoding="utf-8")
    names = [p.name for p in run_all.scripts()]
    assert {"peers.py", "scale.py", "estimate_core.py"} <= set(names)
    assert "run_all.py" not in names and "_harness.py" not in names
    for p in run_all.scripts():
        text = p.read_text(encoding="utf-8")
        assert '"--quick"' in text, f"{p.name} has no --quick flag"
        assert f"{p.name}" in readme, f"{p.name} is not in benchmarks/README.md"


def test_peers_contenders_equal_the_library_estimate(tmp_path):
    """On a small single-logger store: isreplay, the count limit and numpy log-space give
    the 40-digit reference to 1e-12, and a SCOPE-RL interpreter that is missing is said so."""
    from isreplay.store import Store

    peers.build_store(tmp_path / "s", 300, 30, seed=3)
    data = Store.open(tmp_path / "s").load()
    a = peers.Arrays(data)
    for target in peers.targets(3):
        ref = peers.reference(a, target)
        got = [peers.isreplay_estimate(data, peers.TabularPolicy(target)), peers.count_limit(a, target),
               peers.numpy_log_space(a, target)]
        assert got == pytest.approx([ref] * 3, rel=1e-12)
    assert a.counts.sum() == 300 * 30 and np.all(a.counts.sum(axis=1) == 30)
    exe, note = peers.scope_available(str(tmp_path / "no-python"))
    assert exe is None and "no interpreter" in note


def test_basins_geometry_steps_row_by_row_or_for_the_whole_table():
    """fig5_5_basins.py --geometry: one exact step from the uniform table moves each
    row's logits 0.1 (``row``), or the whole table's 0.1 (``whole``), uphill."""
    import fig5_5_basins as B

    start = B._start_logits("0.333")
    for mode in ("row", "whole"):
        r = B.geometry_ascent(0.2, mode, steps=1)
        d = np.asarray(r["logits"]) - start
        norms = np.linalg.norm(d, axis=1)
        if mode == "row":
            np.testing.assert_allclose(norms, 0.1, rtol=1e-9)
        else:
            assert np.linalg.norm(d) == pytest.approx(0.1, rel=1e-9) and norms.max() < 0.1
        assert r["end_profit"] > r["start_profit"]


@pytest.mark.parametrize("argv, message", [(["--trials", "0"], "--trials: must be at least 1, got 0"),
                                           (["--runs", "-2"], "--runs: must be at least 1, got -2"),
                                           (["--workers", "two"], "--workers: expected a whole number, got 'two'")])
def test_harness_counts_must_be_positive_whole_numbers(argv, message, capsys):
    """A benchmark built on the harness's parser refuses a count below 1 as a usage error
    (exit 2, one line naming it), not a traceback from the first run."""
    import _harness as H

    with pytest.raises(SystemExit) as exc:
        H.base_parser("test", runs=5, trials=100).parse_args(argv)
    assert exc.value.code == 2
    assert message in capsys.readouterr().err
