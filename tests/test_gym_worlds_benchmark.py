"""The helpers of benchmarks/gym_worlds.py: its vectorised CartPole, its tiger reference
values, and one run of each learner through the CLI's path (issue 13)."""

from __future__ import annotations

import json
import sys
from pathlib import Path

import numpy as np
import pytest

from isreplay import api
from isreplay.cli import main
from isreplay.policies import BoltzmannPolicy
from isreplay.worlds import finite_model, make_env

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "benchmarks"))
import gym_worlds as G  # noqa: E402

pytestmark = pytest.mark.filterwarnings("ignore::UserWarning", "ignore::DeprecationWarning")


def test_vectorised_cartpole_reproduces_env_step():
    G.check_cartpole_simulator(n=5, seed=3)


def test_vectorised_cartpole_agrees_with_evaluate():
    """The judge of the CartPole rows: its mean return agrees with `evaluate` (env.step)."""
    policy = BoltzmannPolicy([0.0, 0.0, 0.0, -0.5, 0.0], "linear:4:2")
    ret, _ = G.cartpole_returns(policy, 4000, seed=0)
    mc = api.evaluate_in_env("CartPole-v1", policy, 1000, seed=1)["sources"]["reward"]
    se = np.hypot(ret.std() / np.sqrt(len(ret)), mc["stderr"])
    assert abs(ret.mean() - mc["value"]) <= 3 * se, (ret.mean(), mc)


def test_cartpole_learn_with_linear_features(tmp_path, capsys):
    """`learn CartPole-v1 --policy-class boltzmann --features linear` runs and writes its policy."""
    out = tmp_path / "p.json"
    with pytest.raises(SystemExit) as exc:
        main(["learn", "CartPole-v1", "--store", str(tmp_path / "s"), "--policy-class", "boltzmann",
              "--features", "linear", "--trials", "4", "--seed", "0", "--out", str(out)])
    assert exc.value.code == 0, capsys.readouterr()
    spec = json.loads(out.read_text())
    assert spec["features"] == "linear:4:2"


def test_tiger_references():
    model = finite_model(make_env("isreplay/Tiger-v0"))
    assert G.best_controller(model, 1, 3)["value"] == pytest.approx(-10.0, abs=1e-3)  # softmax: a limit
    a = np.zeros((3, 1, 3))
    a[:, :, 0] = 1.0
    assert G.controller_value(model, a, np.ones((3, 1, 1)), np.ones(1)) == pytest.approx(-10.0)
    # FrozenLake's fully observed optimum over its 100 steps bounds the best table (0.74)
    fl = finite_model(make_env("FrozenLake-v1"))
    assert 0.74 <= G.finite_horizon_optimum(fl) <= 0.83


def test_tiger_diagnosis_helpers():
    """`tiger_options.py --diagnose`: every restart's value is kept (the best among them is
    the reported one), and zeroing the floored entries turns the floored always-listen
    controller into always listening, exactly −10 (the floor alone costs 0.88)."""
    import tiger_options as T

    from isreplay.exact import exact_returns
    from isreplay.policies import DEFAULT_FLOOR, FSCPolicy

    model = finite_model(make_env("isreplay/Tiger-v0"))
    ref = G.best_controller(model, 1, 4, scale=1.0)
    assert len(ref["values"]) == 4 and max(ref["values"]) == pytest.approx(ref["value"], abs=1e-9)
    listen = np.full((3, 2, 3), DEFAULT_FLOOR)
    listen[:, :, 0] = 1 - 2 * DEFAULT_FLOOR
    floored = FSCPolicy(listen, np.full((3, 2, 2), 0.5), [0.5, 0.5])
    assert exact_returns(model, floored)[0] == pytest.approx(-10.88, abs=0.01)
    zeroed = T.zero_floored(floored, DEFAULT_FLOOR)
    assert exact_returns(model, zeroed)[0] == pytest.approx(-10.0, abs=1e-12)
    np.testing.assert_array_equal(zeroed.action_probs[..., 1:], 0.0)
    np.testing.assert_array_equal(zeroed.memory_probs, floored.memory_probs)  # above the floor: unchanged


@pytest.mark.parametrize("method", ["isreplay", "reinforce", "q-learning"])
def test_run_job_judges_each_budget(method):
    r = G.run_job(G.Job("tiger", method, 0, (3, 6)))
    assert set(r["judged"]) == {3, 6} and len(r["returns"]) == 6
    assert all(np.isfinite(v) for v in r["judged"].values())


def test_merge_runs_replaces_and_joins(tmp_path):
    def run(world, method, seed, judged):
        return {"world": world, "method": method, "seed": seed, "judged": judged, "seconds": judged, "returns": [0.0]}

    a, b = tmp_path / "a.json", tmp_path / "b.json"
    a.write_text(json.dumps({"results": [run("tiger", "isreplay", 0, {"100": 1.0}), run("tiger", "isreplay", 1, {"100": 2.0})],
                             "skipped": [["tiger", "isreplay", 1000, "capped"]]}))
    b.write_text(json.dumps({"results": [run("tiger", "isreplay", 0, {"100": 3.0, "1000": 4.0})], "skipped": []}))
    results, skipped, budgets, seeds, shown = G.merge_runs([run("taxi", "q-learning", 0, {300: 5.0})], [], (300,), [0],
                                                          ["taxi"], [a, b])
    by = {(r["world"], r["seed"]): r["judged"] for r in results}
    assert by == {("tiger", 0): {100: 3.0, 1000: 4.0}, ("tiger", 1): {100: 2.0}, ("taxi", 0): {300: 5.0}}
    assert skipped == [] and budgets == (100, 300, 1000) and seeds == [0, 1] and shown == ["taxi", "tiger"]
