"""The multiple-objective experiments of thesis chapter 4 (benchmarks/fig4_3_cooperate.py,
benchmarks/fig4_5_robot.py).

Fig 4.3 follows the benchmark's protocol: per seed, per-source learning runs
(``F43.per_source_runs``: 40 trials of source 1, then 40 of source 2, on one store);
the mixture mixes that learned pair; joint and weighted-sum runs each learn on a copy
of that store (``F43.Job(..., warmup=store)``), 20 and 40 trials of their own.

Fast tier: the exact facts the figures rest on (the three arms of the cooperate world,
the weighted-sum switch points, the mixture line), the mixture of the learned pair and
one weighted-sum learning run; the robot sweep end to end and its claims. Slow tier:
joint maximisation at 0.5/0.5, the other weighted-sum runs and the robot's bounded
learning at c = 0.5. Claims not met at the measured
budgets are ``xfail`` with the figures in the reason.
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


@pytest.fixture(scope="module")
def warm40(tmp_path_factory):
    """The per-source runs of seed 0 (40 + 40 trials, ≈ 5 s): the common start of every method."""
    return F43.per_source_runs(tmp_path_factory.mktemp("warm") / "store", F43.WARMUP, 0, 0.02)


def test_mixture_of_the_per_source_optima_traces_a_line(warm40):
    """The mixture method on the learned pair: exactly linear in w, and each end is the
    per-source optimum (seed 0: (26.15, 0.91) and (0.15, 23.73) exact)."""
    ws = np.linspace(0, 1, 11)
    rows = F43.mixture_rows(ws, warm40["optima"])
    assert F43.check_claims(ws, {"mixture": rows})["mixture_straight_line"]["holds"]
    ends = np.asarray(warm40["optima_exact"])
    np.testing.assert_allclose(rows[[-1, 0]], ends, atol=1e-9)
    assert ends[0, 0] > 24 and ends[1, 1] > 22, ends  # each optimum is near its own arm (28)


@pytest.mark.parametrize("w,arm", [(0.5, "lower"), pytest.param(0.1, "right", marks=pytest.mark.slow),
                                   pytest.param(0.9, "left", marks=pytest.mark.slow)])
def test_sum_learning_finds_the_right_arm(warm40, w, arm):
    """Weighted-sum maximisation through the learning loop, 40 trials on the per-source
    store (≈ 2–6 s each)."""
    r = F43.run_job(F43.Job("sum", w, F43.SUM_TRIALS, 0, 0.02, warmup=warm40["store"]))
    assert F43.nearest_arm(r["exact"]) == arm, r["exact"]
    assert np.linalg.norm(np.asarray(r["exact"]) - F43.ARMS[arm]) < 10, r["exact"]


def test_fig4_3_script_end_to_end(tmp_path):
    s = F43.main(["--warmup", "4", "--trials", "3", "--sum-trials", "3", "--weights", "0", "1",
                  "--methods", "sum", "mixture", "--seeds", "0", "1", "--workers", "1",
                  "--out", str(tmp_path), "--json"])
    assert (tmp_path / "fig4_3_cooperate.png").stat().st_size > 0
    assert set(s["table"]) == {"sum", "mixture"}
    assert set(s["claims_per_seed"]) == {"0", "1"}
    assert {r["job"]["trials"] for r in s["runs"]} == {3} and all(r["job"]["warmup"] for r in s["runs"])


def test_fig4_5_script_end_to_end(tmp_path):
    """The robot sweep through the CLI's own learning (``api.learn_in_env``), each policy
    judged by Monte Carlo and exactly (≈ 3 s)."""
    s = F45.main(["--trials", "5", "--bounds", "0.5", "1.0", "--seeds", "0", "--eval-trials", "500",
                  "--workers", "1", "--out", str(tmp_path), "--json"])
    assert (tmp_path / "fig4_5_robot.png").stat().st_size > 0
    assert s["checks"]["n_runs"] == s["checks"]["n_claimed"] == 2
    for r in s["runs"]:
        assert len(r["weights"]) == 6 and r["exact"]["max_states"] > 0
        for k in ("goal", "collisions"):  # the exact value and 500 trials agree within 4 se (+0.02 for rare events)
            mc = r["mc"][k]
            assert abs(mc["value"] - r["exact"][k]) <= 4 * mc["stderr"] + 0.02, (k, r)
    assert [row["goal_vs_reference"] is not None for row in s["checks"]["runs"]] == [True, True]


def test_fig4_5_claims_are_decided_as_stated():
    def run(c, seed, goal, coll):
        return {"job": {"c": c, "seed": seed}, "mc": {"goal": {"value": goal, "stderr": 0.01},
                                                      "collisions": {"value": -coll, "stderr": 0.005}}}

    good = [run(c, 0, 0.8 * F45.REFERENCE[20][c], c - 0.05) for c in F45.CLAIM_BOUNDS]
    assert F45.check(good)["holds"]
    assert F45.check(good + [run(0.25, 0, 0.0, 0.9)])["holds"]  # 0.25 is reported, not claimed
    off = [dict(r) for r in good]
    off[1] = run(0.75, 0, 0.8 * F45.REFERENCE[20][0.75], 0.55)  # 0.2 inside its bound
    assert F45.check(off)["n_within_tol"] == 4 and not F45.check(off)["holds"]
    low = good[:2] + [run(1.0, 0, 0.7 * F45.REFERENCE[20][1.0], 0.95)] + good[3:]
    c = F45.check(low)
    assert c["n_goal_ok"] == 4 and c["monotone_goal_by_seed"][0] and not c["holds"]
    dip = good[:2] + [run(1.0, 0, 6.9, 0.95), run(1.25, 0, 6.0, 1.2)] + good[4:]  # 6.0 >= 0.75 x 7.66
    c = F45.check(dip)
    assert c["n_goal_ok"] == 5 and not c["monotone_goal_by_seed"][0] and not c["holds"]


# --------------------------------------------------------------------------- slow tier
@pytest.mark.slow
def test_joint_half_half_reaches_18_on_both_sources(warm40):
    """Joint maximisation, 20 trials on the per-source store (≈ 30–60 s); seed 0 measured
    (19.76, 19.30) exact against the mixture's (13.15, 12.32)."""
    r = F43.run_job(F43.Job("joint", 0.5, F43.TRIALS, 0, 0.02, warmup=warm40["store"]))
    m = F43.mixture_rows(np.array([0.5]), warm40["optima"])[0]
    assert min(r["exact"]) >= 18, r["exact"]
    assert all(a > b for a, b in zip(r["exact"], m)), (r["exact"], m)


@pytest.mark.slow
@pytest.mark.xfail(strict=True, reason=(
    "issue 13's must-show, not met by learn as of commit 4e697d3 (measured, seed 0, 300 trials from an empty store, "
    "10,000 MC trials): the policy learned under collisions>=-0.5 has 0.120 collisions and goal 0.077 "
    "(target: collisions <= 0.65 and goal >= 3.0)"))
def test_robot_learn_meets_the_bound_with_goal():
    """``learn --maximize goal --constraint 'collisions>=-0.5' --trials 300`` on seed 0
    (≈ 40 s): at most 0.65 expected collisions, goal at least 3.0."""
    r = F45.run_job(F45.Job(0.5, 300, 0, eval_trials=10_000))
    assert F45.collisions_of(r) <= 0.65 and r["mc"]["goal"]["value"] >= 3.0, r
