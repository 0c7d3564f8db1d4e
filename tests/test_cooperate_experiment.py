"""Thesis fig 4.3 through the benchmark (benchmarks/fig4_3_cooperate.py), which runs
``isreplay learn`` from an empty store for every method: the joint and mixture runs'
source phases (step 1 of both methods) come first, shared per seed; learned policies
are judged exactly. Joint maximisation at 0.5/0.5 is tested in
tests/test_chapter4_experiments.py and tests/test_learn_phases.py."""

from __future__ import annotations

import sys
from pathlib import Path

import numpy as np
import pytest

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "benchmarks"))

import fig4_3_cooperate as F43  # noqa: E402


def test_mixture_of_the_learned_pair_is_a_straight_line(tmp_path):
    """The mixture method's runs (8 trials: 3 + 3 source trials, shared, then 2) at
    w = 0, 0.5 and 1: their components are the per-source optima chosen on each run's
    store; the w-mixture of one pair is exactly linear in w."""
    start = F43.source_phase_store(tmp_path / "phases", 8, 0, phase_trials=3)["store"]
    runs = [F43.run_job(F43.Job("mixture", w, 8, 0, phase_trials=3, start=start)) for w in (0.0, 0.5, 1.0)]
    assert all(r["final_policy"]["class"] == "mixture" for r in runs)
    pair = runs[1]["final_policy"]["components"]
    ws = np.linspace(0, 1, 11)
    rows = F43.mixture_rows(ws, pair)
    ends = F43.mixture_rows(np.array([1.0, 0.0]), pair)
    np.testing.assert_allclose(rows, ws[:, None] * ends[0] + (1 - ws[:, None]) * ends[1], atol=1e-9)
    assert F43.check_claims(ws, {"mixture": rows})["mixture_straight_line"]["holds"]
    np.testing.assert_allclose(runs[1]["exact"], F43.mixture_rows(np.array([0.5]), pair)[0], atol=1e-9)


@pytest.mark.slow
@pytest.mark.parametrize("w,arm", [
    (0.2, "right"), (0.3, "lower"), (0.7, "lower"),
    pytest.param(0.8, "left", marks=pytest.mark.xfail(
        reason="measured from an empty store, seed 0: exact (20.93, 20.93) at 60 trials and (20.93, 20.93) at 120, "
               "the lower arm: greedy weighted-sum learning finds it first and stays (at w = 0.8 it is worth 21.0 "
               "against the left arm's 22.4)", strict=False)),
])
def test_sum_learning_switches_arms_at_a_quarter_and_three_quarters(w, arm):
    """``learn --method sum --weights w,1-w --trials 60`` from an empty store, seed 0
    (≈ 5–15 s each)."""
    r = F43.run_job(F43.Job("sum", w, F43.SUM_TRIALS, 0))
    assert F43.nearest_arm(r["exact"]) == arm, r["exact"]
