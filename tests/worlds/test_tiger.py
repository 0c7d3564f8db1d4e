"""The tiger problem (Kaelbling, Littman & Cassandra 1998), ``isreplay/Tiger-v0``.

The model against simulation, and its reference values: always listening earns exactly
−10 in T = 10 steps, no reactive policy earns more, and the best 2-state controller
earns −1.7571 (found by 300 restarts of an exact optimisation in
``benchmarks/gym_worlds.py``; 16 of 300 reach it; here checked to be a local optimum).
"""

from __future__ import annotations

import itertools
import json

import numpy as np
import pytest
from scipy.optimize import minimize

from isreplay import api
from isreplay.cli import main
from isreplay.errors import WorldError
from isreplay.exact import exact_returns
from isreplay.policies import FSCPolicy, TabularPolicy
from isreplay.worlds import FINITE_WORLDS, WORLDS, finite_model, make_env
from isreplay.worlds.tiger import LISTEN, OPEN_LEFT, OPEN_RIGHT, TigerEnv, tiger_model

BEST_REACTIVE = -10.0
BEST_TWO_STATE = -1.757093


def best_two_state(open_after_two_lefts: float = 0.721021, open_after_one_right: float = 0.342672) -> FSCPolicy:
    """The best 2-state controller found. Memory 0: the last observation was a left
    growl; memory 1: it was none or a right growl. It listens except after a left growl
    in memory 0 (two lefts in a row: opens the right door w.p. 0.721) and after a right
    growl in memory 1 (the posterior is weaker since memory 1 also means "none":
    opens the left door w.p. 0.343)."""
    p, q = open_after_two_lefts, open_after_one_right
    action = np.zeros((3, 2, 3))
    action[:, :, LISTEN] = 1.0
    action[1, 0] = [1 - p, 0.0, p]
    action[2, 1] = [1 - q, q, 0.0]
    memory = np.zeros((3, 2, 2))
    memory[[0, 2], :, 1] = 1.0
    memory[1, :, 0] = 1.0
    return FSCPolicy(action, memory, [1.0, 0.0])


@pytest.fixture(scope="module")
def model():
    return finite_model(make_env("isreplay/Tiger-v0"))


def test_registered_with_a_finite_model(model):
    assert "isreplay/Tiger-v0" in WORLDS and "isreplay/Tiger-v0" in FINITE_WORLDS
    assert (model.n_states, model.n_observations, model.n_actions, model.horizon) == (4, 3, 3, 10)
    assert model.sources == ("reward",)
    r = model.expected_rewards()[..., 0]
    np.testing.assert_array_equal(r[:, LISTEN], [-1, -1, -1, -1])
    np.testing.assert_array_equal(r[:, OPEN_LEFT], [-100, 10, -100, 10])  # states: left-, right-, left-, right-
    np.testing.assert_array_equal(r[:, OPEN_RIGHT], [10, -100, 10, -100])
    np.testing.assert_allclose(model.observations[2:], [[0, 0.85, 0.15], [0, 0.15, 0.85]])


def test_always_listen_is_exactly_minus_10(model):
    listen = np.zeros((3, 3))
    listen[:, LISTEN] = 1.0
    assert exact_returns(model, TabularPolicy(listen))[0] == pytest.approx(-10.0, abs=1e-12)
    assert api.exact_for_env("isreplay/Tiger-v0", FSCPolicy.from_reactive(listen))["sources"]["reward"]["value"] \
        == pytest.approx(-10.0, abs=1e-12)


@pytest.mark.parametrize("which", ["uniform", "best-two-state"])
def test_exact_matches_10000_trials(model, which):
    """The model and the simulator agree: exact within 3 standard errors of 10,000 trials."""
    policy = FSCPolicy.from_reactive(np.full((3, 3), 1 / 3)) if which == "uniform" else best_two_state()
    exact = exact_returns(model, policy)[0]
    mc = api.evaluate_in_env("isreplay/Tiger-v0", policy, 10_000, seed=1)["sources"]["reward"]
    assert abs(mc["value"] - exact) <= 3 * mc["stderr"], (exact, mc)


def _softmax(z):
    e = np.exp(z - z.max(axis=-1, keepdims=True))
    return e / e.sum(axis=-1, keepdims=True)


def test_best_reactive_policy_is_always_listen(model):
    """Brute force over the 27 deterministic tables, then an exact optimisation over
    stochastic tables from 8 random starts: none beats always listening (one growl is
    too little evidence: opening on it loses 0.85·10 − 0.15·100 = −6.5 on average)."""
    values = {acts: exact_returns(model, TabularPolicy(np.eye(3)[list(acts)]))[0]
              for acts in itertools.product(range(3), repeat=3)}
    best = max(values, key=values.get)
    assert best == (LISTEN, LISTEN, LISTEN) and values[best] == pytest.approx(BEST_REACTIVE)
    # listen, then open the door away from the growl: 5 rounds of −1 − 6.5 in 10 steps
    assert values[(LISTEN, OPEN_RIGHT, OPEN_LEFT)] == pytest.approx(5 * (-1 - 6.5))
    rng = np.random.default_rng(0)
    for _ in range(8):
        res = minimize(lambda z: -exact_returns(model, TabularPolicy(_softmax(z.reshape(3, 3))))[0],
                       rng.normal(0, 2, 9), method="L-BFGS-B")
        assert -res.fun <= BEST_REACTIVE + 1e-6


def test_best_two_state_controller(model):
    """−1.7571, 8.24 above the best reactive policy; no nearby controller (each of its
    12 distributions mixed 1 % with another vertex, and its two open probabilities
    moved by ±0.01) does better."""
    best = best_two_state()
    value = exact_returns(model, best)[0]
    assert value == pytest.approx(BEST_TWO_STATE, abs=1e-5)
    assert value - BEST_REACTIVE > 8.2
    for dp, dq in itertools.product((-0.01, 0, 0.01), repeat=2):
        assert exact_returns(model, best_two_state(0.721021 + dp, 0.342672 + dq))[0] <= value + 1e-9
    theta = best.params
    for s, e in best.constraints().blocks:
        for k in range(e - s):
            t = theta.copy()
            t[s:e] *= 0.99
            t[s + k] += 0.01
            assert exact_returns(model, best.with_params(t))[0] <= value + 1e-9


def test_exact_cli(tmp_path, capsys):
    path = tmp_path / "p.json"
    path.write_text(json.dumps(best_two_state().to_spec()))
    with pytest.raises(SystemExit) as exc:
        main(["exact", "isreplay/Tiger-v0", "--policy", str(path), "--json"])
    assert exc.value.code == 0
    assert json.loads(capsys.readouterr().out)["sources"]["reward"]["value"] == pytest.approx(BEST_TWO_STATE, abs=1e-5)


def test_arguments():
    assert TigerEnv(horizon=3).model().horizon == 3
    m = tiger_model(accuracy=1.0)
    np.testing.assert_array_equal(m.observations[2], [0, 1, 0])
    with pytest.raises(WorldError, match="accuracy"):
        tiger_model(accuracy=1.5)
    with pytest.raises(WorldError, match="horizon"):
        tiger_model(horizon=0)
    with pytest.raises(WorldError, match="tiger_reward"):
        tiger_model(tiger_reward=float("nan"))
