"""The learning experiments of thesis figs 2.4, 3.4, 3.5 and 3.7 (benchmarks/fig*.py).

Every learned policy is judged by its exact expected return on the world's finite
model (benchmarks/_harness.py). The fast tier checks the claims that hold at a small
cost (the left-right experiments, the harness itself, each script end to end on a
tiny budget); the ``slow`` tier runs the load-unload experiments at the issue's scale.
Claims the library does not meet yet are ``xfail`` with the measured figures and the
diagnosis in the reason.
"""

from __future__ import annotations

import json
import math
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

ROOT = Path(__file__).resolve().parents[1]
BENCH = ROOT / "benchmarks"
sys.path.insert(0, str(BENCH))

import _harness as H  # noqa: E402

LEFTRIGHT = "isreplay/LeftRight-v0"
LEFTRIGHT_OPT = 70.093
FULL = "isreplay/LeftRightFull-v0"
FULL_OPT = 85.688


# --------------------------------------------------------------------------- the harness
def test_quantile_curves_and_reaching():
    curve = np.array([[0.0, 1.0, 5.0, 2.0], [1.0, 3.0, 3.0, 4.0], [2.0, 2.0, 1.0, 6.0]])
    q = H.quantile_curves(curve)
    assert list(q) == ["max", "q3", "median", "q1", "min"]
    np.testing.assert_allclose(q["max"], [2, 3, 5, 6])
    np.testing.assert_allclose(q["median"], [1, 2, 3, 4])
    np.testing.assert_allclose(q["min"], [0, 1, 1, 2])
    assert H.first_reaching(curve[0], 5.0) == 3
    assert H.first_reaching(curve[0], 7.0) is None
    assert H.count_reaching(curve, 3.0, 3) == {"best": 2, "at": 2, "runs": 3}
    assert H.count_reaching(curve, 3.0, 2) == {"best": 1, "at": 1, "runs": 3}
    med, firsts = H.median_trials_to(curve, 4.0)
    assert firsts == [3, 4, 4] and med == 4.0
    med, firsts = H.median_trials_to(curve, 5.5)
    assert firsts == [None, None, 4] and math.isinf(med)


def test_run_one_judges_each_used_policy_exactly():
    from isreplay.exact import exact_returns
    from isreplay.policies import policy_from_spec
    from isreplay.worlds import finite_model, make_env

    r = H.run_one(H.RunSpec(LEFTRIGHT, "tabular", 4, seed=0, checkpoints=(2,)))
    assert r.exact.shape == (4,) and r.returns.shape == (4,)
    assert r.exact[0] == pytest.approx(39.0, abs=0.01)  # the uniform start (worlds.md: 39.0)
    model = finite_model(make_env(LEFTRIGHT))
    last = policy_from_spec(r.final_policy)
    assert r.exact[-1] == pytest.approx(exact_returns(model, last)[0])
    assert r.checkpoint_exact["normalized"][2] == pytest.approx(r.exact[2])  # chosen for trial 3


def test_run_one_external_memory_uses_the_wrapped_model():
    r = H.run_one(H.RunSpec("isreplay/LoadUnload-v0", "tabular", 2, seed=0, external_memory=2, init="uniform"))
    # uniform over (move, write) pairs on load-unload; the wrapped model's value
    from isreplay.exact import exact_returns
    from isreplay.policies import TabularPolicy
    from isreplay.worlds import finite_model, make_env

    model = finite_model(make_env("isreplay/LoadUnload-v0", external_memory=2))
    assert r.exact[0] == pytest.approx(exact_returns(model, TabularPolicy.uniform(10, 4))[0])


def test_run_many_two_processes_matches_one():
    specs = [H.RunSpec(LEFTRIGHT, "tabular", 4, seed=s) for s in (0, 1)]
    a = H.run_many(specs, workers=2)
    b = H.run_many(specs, workers=1)
    for x, y in zip(a, b):
        assert x.spec == y.spec
        np.testing.assert_allclose(x.exact, y.exact)


def test_plot_curves_writes_png(tmp_path):
    curves = {"a": np.random.default_rng(0).random((3, 5)), "b": np.ones((2, 5))}
    path = H.plot_curves(curves, tmp_path / "x.png", "title", "return")
    assert path.exists() and path.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


# --------------------------------------------------------------------------- fig 2.4
@pytest.fixture(scope="module")
def leftright_greedy():
    """10 seeds x 12 trials, greedy, normalised and unnormalised (about 10 s on one core)."""
    specs = [H.RunSpec(LEFTRIGHT, "tabular", 12, seed=s, normalized=norm, label=str(norm))
             for norm in (True, False) for s in range(10)]
    res = H.run_many(specs, workers=2)
    return {norm: H.curves_of([r for r in res if r.spec.normalized is norm]) for norm in (True, False)}


def test_fig2_4_greedy_normalized_reaches_95pct_within_10_trials(leftright_greedy):
    """Issue claim: ≥ 95% of 70.093 within 10 trials in ≥ 8 of 10 seeds (best policy tried
    in trials 1..10). Measured at commit ae4c5bb: 10/10 (8/10 before 6cdf612, when the
    second trial repeated the uniform policy); the policy chosen *at* trial 10 reaches
    it in 6/10 only (overshoots of the greedy search into unvisited corners)."""
    reach = H.count_reaching(leftright_greedy[True], 0.95 * LEFTRIGHT_OPT, 10)
    assert reach["best"] >= 8, reach


def test_fig2_4_cli_reading_at_10_trials():
    """Issue 13: `isreplay learn isreplay/LeftRight-v0 --policy-class tabular --trials 10
    --out p.json` from an empty store writes a policy worth ≥ 95 % of 70.093 (exactly) on
    at least 8 of seeds 0-9. Measured: 8/10 (64.36, 66.98, 69.81, 67.89, 69.84, 67.72,
    70.06, 68.69, 66.68, 58.64); the policy of the last trial, written before: 6/10."""
    cli = H.cli_readings(LEFTRIGHT, "tabular", range(10), [10])
    got = [cli[s][10] for s in range(10)]
    assert sum(v >= 0.95 * LEFTRIGHT_OPT for v in got) >= 8, got


@pytest.mark.slow
def test_fig2_4_cli_reading_at_20_30_50_trials():
    """Issue 13: the same at --trials 20, 30 and 50 on at least 9 of seeds 0-9 (measured
    10/10 at each), and it stays good: no seed falls below 95 % after reaching it."""
    cli = H.cli_readings(LEFTRIGHT, "tabular", range(10), [20, 30, 50])
    for n in (20, 30, 50):
        got = [cli[s][n] for s in range(10)]
        assert sum(v >= 0.95 * LEFTRIGHT_OPT for v in got) >= 9, (n, got)


def test_fig2_4_normalized_beats_unnormalized_greedy(leftright_greedy):
    """Thesis §2.7: the unnormalised estimator gets trapped under greedy exploration."""
    norm, unnorm = leftright_greedy[True], leftright_greedy[False]
    assert np.median(norm[:, 9]) > np.median(unnorm[:, 9]) + 15
    assert np.median(norm[:, :10].max(axis=1)) > np.median(unnorm[:, :10].max(axis=1)) + 10


# --------------------------------------------------------------------------- fig 3.7
def test_fig3_7_greedy_boltzmann_near_optimum():
    """Greedy Boltzmann search on the fully observable left-right world: after 20 trials
    the estimate's optimum is within 5% of 85.688 in most of 4 seeds."""
    specs = [H.RunSpec(FULL, "boltzmann", 20, seed=s, checkpoints=(20,)) for s in range(4)]
    res = H.run_many(specs, workers=2)
    final = [r.checkpoint_exact["normalized"][20] for r in res]
    assert sum(v >= 0.95 * FULL_OPT for v in final) >= 3, final
    assert all(v <= FULL_OPT + 0.01 for v in final)  # 85.688 is rounded


# --------------------------------------------------------------------------- scripts end to end
@pytest.mark.parametrize("script,args", [
    ("fig2_4_leftright.py", ["--runs", "2", "--trials", "4"]),
    ("fig3_7_leftright_full.py", ["--runs", "2", "--trials", "4"]),
    ("fig3_4_loadunload.py", ["--runs", "1", "--trials", "3"]),
    ("fig3_5_blind.py", ["--runs", "1", "--trials", "3"]),
])
def test_script_runs_and_writes_png_and_json(tmp_path, script, args):
    out = subprocess.run([sys.executable, str(BENCH / script), *args, "--out", str(tmp_path), "--json"],
                         capture_output=True, text=True, timeout=120, cwd=ROOT)
    assert out.returncode == 0, out.stderr
    report = json.loads(out.stdout)
    png = Path(report["png"])
    assert png.exists() and png.parent == tmp_path
    assert (tmp_path / (png.stem + ".json")).exists()


# --------------------------------------------------------------------------- slow tier
@pytest.fixture(scope="module")
def loadunload_runs():
    """Fig 3.4 at the issue's scale (10 seeds each; about 5 minutes on two cores)."""
    import fig3_4_loadunload as F

    trials = {"reinforce": 500, "external": 100, "internal": 50}
    specs = [F.spec(part, s, trials[part]) for part in trials for s in range(10)]
    res = H.run_many(specs)
    return {part: H.curves_of([r for r in res if r.spec.label == F.spec(part, 0, 1).label]) for part in trials}


@pytest.mark.slow
def test_fig3_4_internal_memory_12_deliveries_within_50_trials(loadunload_runs):
    """Issue claim: IS with a 2-state controller reaches ≥ 12 expected deliveries within
    50 trials in ≥ 8 of 10 seeds (best policy used in trials 1..50). Measured 8/10 with
    the stall-window neighbours of ``learn`` (7/10 without them)."""
    reach = H.count_reaching(loadunload_runs["internal"], 12.0, 50)
    assert reach["best"] >= 8, reach


@pytest.mark.slow
@pytest.mark.xfail(reason="issue claim not met: measured 4/10 seeds within 100 trials (factored external-memory table, "
                          "random start; 12/40 on seeds 100-139; 0/10 with the joint 10 x 4 table); within 200 trials "
                          "8/10, median first trial 134: the normalised estimate sits on the luckiest trial "
                          "(sum w~^2 = 1) for tens of trials; --search-tol 1e-12: 3/10 (17/40 on seeds 100-139), "
                          "none still there at trial 100",
                   strict=False)
def test_fig3_4_external_memory_12_deliveries_within_100_trials(loadunload_runs):
    reach = H.count_reaching(loadunload_runs["external"], 12.0, 100)
    assert reach["best"] >= 6, reach


@pytest.mark.slow
def test_fig3_4_internal_beats_external_beats_reinforce(loadunload_runs):
    """Fig 3.4's ordering, on the median over seeds of the best exact return reached:
    within the same 50 trials internal memory is ahead of external memory (measured 12.8
    against 6.0), and external memory in 100 trials (11.9) is ahead of REINFORCE in 500 (4.0)."""
    best = lambda part, n: float(np.median(loadunload_runs[part][:, :n].max(axis=1)))  # noqa: E731
    assert best("internal", 50) >= 11.0
    assert best("internal", 50) > best("external", 50) + 2
    assert best("external", 100) >= best("reinforce", 500)
    assert loadunload_runs["reinforce"].shape == (10, 500)


@pytest.mark.slow
def test_fig3_5_internal_memory_much_faster_than_external():
    """Blind load-unload: a 4-state controller reaches ≥ 20 expected deliveries with a
    median of ≤ 25 trials; external memory (k = 4) needs more than 4x as many (measured:
    median 15.5 against none of 10 within 100). About 2 minutes on two cores."""
    import fig3_5_blind as F

    res = H.run_many([F.spec("internal", s, 30) for s in range(4)] + [F.spec("external", s, 100) for s in range(4)])
    med_int, f_int = H.median_trials_to(H.curves_of(res[:4]), 20.0)
    med_ext, f_ext = H.median_trials_to(H.curves_of(res[4:]), 20.0)
    assert med_int <= 25, f_int
    assert med_ext > 4 * med_int, (f_int, f_ext)
