"""The multiple-objective experiments of thesis chapter 4 (benchmarks/fig4_3_cooperate.py,
benchmarks/fig4_5_robot.py).

Fast tier: the exact facts the figures rest on (the three arms of the cooperate world,
the weighted-sum switch points, the mixture line) and the weighted-sum learning runs,
which are cheap. Slow tier: joint maximisation at 0.5/0.5 and the robot constraint
sweep. Claims not met at the measured budgets are ``xfail`` with the figures in the reason.
"""

from __future__ import annotations

import sys
from pathlib import Path

import numpy as np
import pytest

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "benchmarks"))

import fig4_3_cooperate as F43  # noqa: E402
import fig4_5_robot as F45  # noqa: E402

from isreplay.exact import exact_returns  # noqa: E402
from isreplay.policies import MixturePolicy  # noqa: E402
from isreplay.policies.tabular import TabularPolicy  # noqa: E402
from isreplay.worlds import finite_model, make_env  # noqa: E402


@pytest.fixture(scope="module")
def coop_model():
    return finite_model(make_env(F43.ENV_ID, None))


def arm_policy(arm: int) -> TabularPolicy:
    """From C take arm ``arm`` (0 left, 1 right, 2 lower); in a middle state go to the end."""
    p = np.zeros((7, 3))
    p[0, arm] = 1.0
    p[1:4, 2] = 1.0
    p[4:7, 0] = 1.0
    return TabularPolicy(p)


def test_cooperate_arms_exact(coop_model):
    got = [exact_returns(coop_model, arm_policy(a)) for a in range(3)]
    np.testing.assert_allclose(got, [F43.ARMS["left"], F43.ARMS["right"], F43.ARMS["lower"]], atol=1e-9)


def test_weighted_sum_switches_at_quarter_and_three_quarters(coop_model):
    pts = np.array([exact_returns(coop_model, arm_policy(a)) for a in range(3)])
    names = ["left", "right", "lower"]
    for w, want in [(0.0, "right"), (0.2, "right"), (0.3, "lower"), (0.5, "lower"), (0.7, "lower"),
                    (0.8, "left"), (1.0, "left")]:
        assert names[int(np.argmax(pts @ [w, 1 - w]))] == want, w
    # exact ties at the switch points
    for w in (0.25, 0.75):
        s = pts @ [w, 1 - w]
        assert np.sum(np.isclose(s, s.max())) == 2


def test_mixture_of_fixed_policies_is_a_straight_line(coop_model):
    left, right = arm_policy(0), arm_policy(1)
    ws = np.linspace(0, 1, 11)
    vals = np.array([exact_returns(coop_model, MixturePolicy([left, right], [w, 1 - w])) for w in ws])
    lin = F43.linearity(ws, vals)
    assert all(v["max_abs_residual"] < 1e-9 for v in lin.values())
    np.testing.assert_allclose(vals[5], [14.0, 14.0], atol=1e-9)


def test_claim_helpers():
    ws = np.round(np.linspace(0, 1, 11), 1)
    ideal = np.array([F43.ARMS["right" if w < 0.25 else "left" if w > 0.75 else "lower"] for w in ws])
    j = F43.sum_jumps(ws, ideal)
    assert j["holds"] and [c[:2] for c in j["changes"]] == [(0.2, 0.3), (0.7, 0.8)]
    bad = ideal.copy()
    bad[5] = F43.ARMS["left"]
    assert not F43.sum_jumps(ws, bad)["holds"]
    c = F43.check_claims(ws, {"joint": ideal, "mixture": np.stack([28 * ws, 28 * (1 - ws)], 1), "sum": ideal})
    assert c["mixture_straight_line"]["holds"]
    assert c["joint_0.5_reaches_18_both_and_beats_mixture"]["holds"]


@pytest.mark.parametrize("w,arm", [(0.5, "lower"), pytest.param(0.1, "right", marks=pytest.mark.slow),
                                   pytest.param(0.9, "left", marks=pytest.mark.slow)])
def test_sum_learning_finds_the_right_arm(w, arm):
    """Weighted-sum maximisation through the learning loop (40 trials, ≈ 3 s each)."""
    r = F43.run_job(F43.Job("sum", w, 40, 0, 0.05))
    assert F43.nearest_arm(r["exact"]) == arm, r["exact"]
    assert np.linalg.norm(np.asarray(r["exact"]) - F43.ARMS[arm]) < 10, r["exact"]


def test_fig4_3_script_end_to_end(tmp_path):
    s = F43.main(["--trials", "6", "--weights", "0", "1", "--methods", "sum", "mixture",
                  "--workers", "1", "--out", str(tmp_path), "--json"])
    assert (tmp_path / "fig4_3_cooperate.png").stat().st_size > 0
    assert set(s["table"]) == {"sum", "mixture"}


def test_fig4_5_script_end_to_end(tmp_path):
    s = F45.main(["--trials", "5", "--constraints", "0.5", "1.0", "--seeds", "0", "--eval-trials", "500",
                  "--workers", "1", "--out", str(tmp_path), "--json"])
    assert (tmp_path / "fig4_5_robot.png").stat().st_size > 0
    assert s["checks"]["n_runs"] == 2


# --------------------------------------------------------------------------- slow tier
@pytest.mark.slow
@pytest.mark.xfail(strict=False, reason=(
    "measured (exact, 40 trials, uniform init): floor 0.02 -> (21.9, 9.6) seed 0, (21.5, 9.8) seed 1; "
    "floor 0.05 -> (13.1, 12.0), (6.2, 20.8); random init floor 0.02 -> (14.7, 12.2), (13.4, 12.5); "
    "floor 0.05 random seed 0 -> (11.2, 12.7). The climb from the α-mixture of the two single-source "
    "optima stops at a local joint optimum short of the lower arm (21, 21)."))
def test_joint_half_half_reaches_18_on_both_sources():
    r = F43.run_job(F43.Job("joint", 0.5, 40, 0, 0.05))
    m = F43.run_job(F43.Job("mixture", 0.5, 40, 0, 0.05))
    assert min(r["exact"]) >= 18, r["exact"]
    assert all(a > b for a, b in zip(r["exact"], m["exact"])), (r["exact"], m["exact"])


@pytest.mark.slow
@pytest.mark.xfail(strict=False, reason=(
    "measured (40 trials, floor 0.05, seed 0): mixture w=0 (2.2, 24.1), 0.5 (19.0, 9.3), 1 (24.0, 2.2); "
    "each run learns its own single-source optima from its own 40 trials, so the points scatter "
    "(R^2 0.81/0.76 over 11 weights); the mixture of fixed optima is exactly linear (fast test)."))
def test_mixture_learning_traces_a_line():
    ws = np.array([0.0, 0.5, 1.0])
    vals = np.array([F43.run_job(F43.Job("mixture", float(w), 40, 0, 0.05))["exact"] for w in ws])
    lin = F43.linearity(ws, vals)
    assert all(v["max_abs_residual"] <= 3.0 for v in lin.values()), lin


@pytest.mark.slow
@pytest.mark.xfail(strict=False, reason=(
    "measured (100 trials, 10k MC): seed 1, uniform init: c=0.5 -> 0.055 collisions (goal 1.97), c=1.0 -> "
    "0.398 (goal 0, stuck); with 10 random trials first: c=0.5 -> 0.715, c=1.0 -> 0.715. 1-2 of 12 runs "
    "within 0.15 of the constraint."))
def test_robot_constraint_is_met_within_tolerance():
    rs = [F45.run_job(F45.Job(c, 100, 1)) for c in (0.5, 1.0)]
    chk = F45.check(rs, [0.5, 1.0])
    assert chk["all_within_tol"], chk
