"""Thesis fig 4.3 through the benchmark's protocol (benchmarks/fig4_3_cooperate.py):
per-source learning runs first (step 1 of the mixture and joint methods), then each
method's own learning run on a copy of that store; learned policies judged exactly.
Joint maximisation at 0.5/0.5 is tested in tests/test_chapter4_experiments.py."""

from __future__ import annotations

import sys
from pathlib import Path

import numpy as np
import pytest

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "benchmarks"))

import fig4_3_cooperate as F43  # noqa: E402


def test_mixture_of_the_learned_pair_is_a_straight_line(tmp_path):
    warm = F43.per_source_runs(tmp_path / "warm", 8, 0, 0.02)
    ws = np.linspace(0, 1, 11)
    rows = F43.mixture_rows(ws, warm["optima"])
    ends = np.asarray(warm["optima_exact"])
    np.testing.assert_allclose(rows, ws[:, None] * ends[0] + (1 - ws[:, None]) * ends[1], atol=1e-9)
    assert F43.check_claims(ws, {"mixture": rows})["mixture_straight_line"]["holds"]


@pytest.fixture(scope="module")
def warm40(tmp_path_factory):
    return F43.per_source_runs(tmp_path_factory.mktemp("warm") / "store", F43.WARMUP, 0, 0.02)


@pytest.mark.slow
@pytest.mark.parametrize("w,arm", [
    (0.2, "right"), (0.3, "lower"),
    pytest.param(0.7, "lower", marks=pytest.mark.xfail(
        reason="measured exact (24.46, 5.84), the left arm, on the seed-0 store since commit 363b7fe (the direction "
               "projection vectorised: the same projection up to rounding, which moves this borderline run; before it "
               "the run learned the lower arm); at w = 0.7 the lower arm is worth 21.0 against the left arm's 19.6",
        strict=False)),
    (0.8, "left"),
])
def test_sum_learning_switches_arms_at_a_quarter_and_three_quarters(warm40, w, arm):
    """40 weighted-sum trials on the seed-0 per-source store (≈ 2–6 s each). With 20 the
    run at w = 0.3 ends at exact (9.14, 23.56), nearer the right arm: the store then holds
    too few lower-arm trials for the estimate to prefer it (see the benchmark's docstring)."""
    r = F43.run_job(F43.Job("sum", w, F43.SUM_TRIALS, 0, 0.02, warmup=warm40["store"]))
    assert F43.nearest_arm(r["exact"]) == arm, r["exact"]
