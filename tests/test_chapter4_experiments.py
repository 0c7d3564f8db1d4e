"""The multiple-objective experiments of thesis chapter 4 (benchmarks/fig4_3_cooperate.py,
benchmarks/fig4_5_robot.py).

Fig 4.3 follows the benchmark, which runs ``isreplay learn`` (``api.learn_in_env``)
from an empty store for every method: joint and mixture runs learn in phases (source 1
alone, source 2 alone, 45 + 45 of 150 trials, then their own method), the weighted sum
has no phases (60 trials). The source phases depend on the seed and the trial count
only, so the benchmark makes them once per seed (``F43.source_phase_store``) and
continues a copy for each weight (``F43.Job(..., start=store)``).

Fast tier: the exact facts the figures rest on (the three arms of the cooperate world,
the weighted-sum switch points, the mixture line), the mixture of the optima learned in
the source phases and one weighted-sum learning run; the robot sweep end to end and its
claims. Slow tier: joint maximisation at 0.5/0.5, the other weighted-sum runs and the
robot's bounded learning at c = 0.5. Claims not met at the measured budgets are
``xfail`` with the figures in the reason.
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
def phases150(tmp_path_factory):
    """The source phases of a 150-trial run of seed 0 (45 + 45 trials): the common start
    of every joint and mixture run of that seed."""
    return F43.source_phase_store(tmp_path_factory.mktemp("phases") / "store", F43.TRIALS, 0)


def test_mixture_of_the_per_source_optima_traces_a_line(phases150):
    """The optima the source phases learned, each chosen on their store (the mixture
    method's components): their w-mixture is exactly linear in w, each end near its own
    arm (28)."""
    from isreplay.api import PolicyChooser, policy_template
    from isreplay.learn import JOINT_FLOOR
    from isreplay.store import Store

    store = Store.open(phases150["store"])
    assert phases150["phases"] == ["source1"] * 45 + ["source2"] * 45
    template, _ = policy_template("tabular", store.info)
    data = store.load()
    optima = [PolicyChooser(store.info, template, maximize=n, floor=JOINT_FLOOR)(data)[0].to_spec()
              for n in store.info.sources]
    ws = np.linspace(0, 1, 11)
    rows = F43.mixture_rows(ws, optima)
    assert F43.check_claims(ws, {"mixture": rows})["mixture_straight_line"]["holds"]
    ends = rows[[-1, 0]]
    assert ends[0, 0] > 24 and ends[1, 1] > 24, ends


@pytest.mark.parametrize("w,arm", [(0.5, "lower"), pytest.param(0.1, "right", marks=pytest.mark.slow),
                                   pytest.param(0.9, "left", marks=[pytest.mark.slow, pytest.mark.xfail(
                                       reason="measured from an empty store, seed 0: exact (20.92, 20.92) at 60 "
                                              "trials and (20.93, 20.91) at 120, the lower arm: greedy weighted-sum "
                                              "learning finds the lower arm first and stays (0.9·21 + 0.1·21 = 21 "
                                              "against the left arm's 25.2)", strict=False)])])
def test_sum_learning_finds_the_right_arm(w, arm):
    """``learn --method sum --weights w,1-w --trials 60`` from an empty store (≈ 5–15 s each)."""
    r = F43.run_job(F43.Job("sum", w, F43.SUM_TRIALS, 0))
    assert F43.nearest_arm(r["exact"]) == arm, r["exact"]
    assert np.linalg.norm(np.asarray(r["exact"]) - F43.ARMS[arm]) < 10, r["exact"]


def test_fig4_3_script_end_to_end(tmp_path):
    s = F43.main(["--trials", "8", "--phase-trials", "3", "--sum-trials", "3", "--weights", "0", "1",
                  "--methods", "sum", "mixture", "--seeds", "0", "1", "--workers", "1",
                  "--out", str(tmp_path), "--json"])
    assert (tmp_path / "fig4_3_cooperate.png").stat().st_size > 0
    assert set(s["table"]) == {"sum", "mixture"}
    assert set(s["claims_per_seed"]) == {"0", "1"}
    runs = {r["job"]["method"]: r for r in s["runs"]}
    assert {r["job"]["trials"] for r in s["runs"] if r["job"]["method"] == "sum"} == {3}
    assert all(r["job"]["start"] for r in s["runs"] if r["job"]["method"] == "mixture")
    assert runs["mixture"]["new_trials_by_phase"] == {"mixture": 2}  # 3 + 3 source trials shared, then its own
    assert runs["sum"]["new_trials_by_phase"] == {"sum": 3}
    assert s["source_phases"]["0"]["phases"] == ["source1"] * 3 + ["source2"] * 3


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
@pytest.mark.parametrize("seed", [1, 2])
def test_joint_half_half_reaches_18_on_both_sources(tmp_path, seed):
    """``learn --joint --weights 0.5,0.5 --trials 150`` (the source phases, then 60 joint
    trials; ≈ 1–3 min): ≥ 18 exactly on both sources and better than the mixture method's
    run on both. Seeds 1 and 2 measured (20.16, 18.98) and (19.57, 19.57); issue 13's
    must-show over seeds 0–4 is tests/test_learn_phases.py's slow test."""
    start = F43.source_phase_store(tmp_path / "phases", F43.TRIALS, seed)["store"]
    r = F43.run_job(F43.Job("joint", 0.5, F43.TRIALS, seed, start=start))
    m = F43.run_job(F43.Job("mixture", 0.5, F43.TRIALS, seed, start=start))["exact"]
    assert min(r["exact"]) >= 18, r["exact"]
    assert all(a > b for a, b in zip(r["exact"], m)), (r["exact"], m)


@pytest.mark.slow
@pytest.mark.xfail(strict=True, reason=(
    "issue 13's must-show, not met by learn as of commit 4e697d3 (measured, seed 0, 300 trials from an empty store, "
    "10,000 MC trials): the policy learned under collisions>=-0.5 has 0.120 collisions and goal 0.077; with the "
    "phased loop (push collisions, then bounded; |w| <= 20) 0.362 collisions and goal 0.000: every stored policy that "
    "meets the bound sits on a goal plateau (estimate ~1e-100) "
    "(target: collisions <= 0.65 and goal >= 3.0)"))
def test_robot_learn_meets_the_bound_with_goal():
    """``learn --maximize goal --constraint 'collisions>=-0.5' --trials 300`` on seed 0
    (≈ 40 s): at most 0.65 expected collisions, goal at least 3.0."""
    r = F45.run_job(F45.Job(0.5, 300, 0, eval_trials=10_000))
    assert F45.collisions_of(r) <= 0.65 and r["mc"]["goal"]["value"] >= 3.0, r
