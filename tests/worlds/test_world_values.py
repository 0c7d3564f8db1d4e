"""Every number ``shared/worlds.md`` states for a world, checked by exact evaluation."""

from __future__ import annotations

import itertools

import numpy as np
import pytest

from isreplay.exact import exact_returns
from isreplay.policies import Controller, TabularPolicy
from isreplay.worlds import cooperate_model, leftright_model, loadunload_model

LEFT, RIGHT = 0, 1


# ---------------------------------------------------------------- left-right (thesis §2.7, fig 2.3)
LEFTRIGHT = leftright_model()


def leftright_return(p_left_obs0: float, p_left_obs1: float) -> float:
    """The reactive policy (P(left | obs 0), P(left | obs 1)) as a one-state controller."""
    probs = np.array([[p_left_obs0, 1 - p_left_obs0], [p_left_obs1, 1 - p_left_obs1]])
    return float(exact_returns(LEFTRIGHT, Controller(probs[:, None, :], np.ones((2, 1, 1)), np.ones(1)))[0])


def test_tabular_policy_matches_controller():
    policy = TabularPolicy([[0.41, 0.59], [1.0, 0.0]])
    assert exact_returns(LEFTRIGHT, policy)[0] == pytest.approx(leftright_return(0.41, 1.0), abs=1e-12)


def test_leftright_reported_optimum():
    assert leftright_return(0.41, 1.0) == pytest.approx(70.093, abs=1e-3)


def test_leftright_uniform_policy():
    # worlds.md states 39.0; the exact value is 38.99968899649..., 39.0 to three figures.
    assert leftright_return(0.5, 0.5) == pytest.approx(38.999688996494, abs=1e-9)
    assert round(leftright_return(0.5, 0.5), 2) == 39.0


def test_leftright_deterministic_policies():
    # always left: enters 2, 1 then bumps: 2; always right: never enters 1-3.
    assert leftright_return(1.0, 1.0) == 2.0
    assert leftright_return(0.0, 0.0) == 0.0


def test_leftright_grid_search():
    """On the 0.01 grid of the 2-D reactive policy space the optimum is (0.41, 1.00), 70.093."""
    grid = np.round(np.linspace(0.0, 1.0, 101), 2)
    values = np.array([[leftright_return(p0, p1) for p1 in grid] for p0 in grid])
    i, j = np.unravel_index(values.argmax(), values.shape)
    assert (grid[i], grid[j]) == (0.41, 1.0)
    assert values[i, j] == pytest.approx(70.093, abs=1e-3)
    # Between grid points the optimum moves a little: P(left | obs 0) ≈ 0.4056, 70.0995.
    fine = np.linspace(0.40, 0.41, 101)
    best = max(fine, key=lambda p: leftright_return(p, 1.0))
    assert 0.405 < best < 0.4065
    assert leftright_return(best, 1.0) == pytest.approx(70.0995, abs=1e-4)


# ---------------------------------------------------------------- fully observable (thesis §3.2.2)
def test_leftright_full_boltzmann_optimum():
    x = np.arange(8)
    p_right = 1.0 / (1.0 + np.exp(-(-1.16 * x + 2.0)))
    policy = TabularPolicy(np.stack([1 - p_right, p_right], axis=1))
    value = exact_returns(leftright_model(fully_observable=True), policy)[0]
    assert value == pytest.approx(85.688, abs=1e-3)


# ---------------------------------------------------------------- load-unload (thesis §3.1.4, fig 3.2)
def loadunload_two_state_controller() -> Controller:
    """Memory 0 = heading right (loaded), 1 = heading left; turn at the ends."""
    pa = np.zeros((5, 2, 2))
    pm = np.zeros((5, 2, 2))
    for x in range(5):
        pa[x, 0, LEFT if x == 4 else RIGHT] = 1
        pa[x, 1, RIGHT if x == 0 else LEFT] = 1
        for m in range(2):
            pm[x, m, 1 if x == 4 else 0 if x == 0 else m] = 1
    return Controller(pa, pm, np.array([1.0, 0.0]))


def test_loadunload_optimum_two_state_controller():
    assert exact_returns(loadunload_model(), loadunload_two_state_controller())[0] == 13.0


def test_loadunload_best_memoryless_policy():
    model = loadunload_model()
    values = [
        exact_returns(model, TabularPolicy(np.eye(2)[list(actions)]))[0]
        for actions in itertools.product((LEFT, RIGHT), repeat=5)
    ]
    assert len(values) == 32
    assert max(values) == 1.0


# ---------------------------------------------------------------- blind load-unload (thesis fig 3.3)
def blind_controller(actions, next_memory) -> Controller:
    """A deterministic blind controller: memory m acts ``actions[m]``, moves to ``next_memory[m]``."""
    n = len(actions)
    return Controller(np.eye(2)[list(actions)][None], np.eye(n)[list(next_memory)][None], np.eye(n)[0])


def test_blind_loadunload_four_state_optimum():
    rrll = blind_controller([RIGHT, RIGHT, LEFT, LEFT], [1, 2, 3, 0])
    assert exact_returns(loadunload_model(3, blind=True), rrll)[0] == 25.0


@pytest.mark.parametrize("n_memory,best", [(1, 1.0), (2, 1.0), (3, 1.0), (4, 25.0)])
def test_blind_loadunload_needs_four_states(n_memory, best):
    """Every deterministic controller (start memory 0, w.l.o.g.) with fewer than 4 states delivers at most 1."""
    model = loadunload_model(3, blind=True)
    values = [
        exact_returns(model, blind_controller(actions, nxt))[0]
        for actions in itertools.product((LEFT, RIGHT), repeat=n_memory)
        for nxt in itertools.product(range(n_memory), repeat=n_memory)
    ]
    assert max(values) == best


# ---------------------------------------------------------------- cooperate (thesis §4.2.3, fig 4.2)
def cooperate_policy(centre: int, middles=(2, 2, 2)) -> TabularPolicy:
    probs = np.zeros((7, 3))
    probs[0, centre] = 1
    probs[1 + np.arange(3), list(middles)] = 1
    probs[4:, 0] = 1  # every action returns from an end
    return TabularPolicy(probs)


@pytest.mark.parametrize("arm,expected", [(0, (28, 0)), (1, (0, 28)), (2, (21, 21))])
def test_cooperate_always_one_arm(arm, expected):
    np.testing.assert_array_equal(exact_returns(cooperate_model(), cooperate_policy(arm)), expected)


def test_cooperate_weighted_sum_switches():
    """Over all deterministic stationary policies, argmax w·R1 + (1-w)·R2 switches at 0.25 and 0.75."""
    model = cooperate_model()
    returns = np.array([
        exact_returns(model, cooperate_policy(c, mids))
        for c in range(3)
        for mids in itertools.product(range(3), repeat=3)
    ])
    assert len(returns) == 81  # the actions in end states do not matter

    def best(w: float) -> tuple[float, float]:
        scores = returns @ np.array([w, 1 - w])
        return tuple(returns[np.argmax(scores)])

    for w in np.linspace(0, 1, 41):
        if w < 0.25:
            assert best(w) == (0, 28), w
        elif 0.25 < w < 0.75:
            assert best(w) == (21, 21), w
        elif w > 0.75:
            assert best(w) == (28, 0), w
    for w, tied in [(0.25, [(0, 28), (21, 21)]), (0.75, [(21, 21), (28, 0)])]:
        scores = returns @ np.array([w, 1 - w])
        top = {tuple(r) for r in returns[np.isclose(scores, scores.max())]}
        assert top == set(tied)
