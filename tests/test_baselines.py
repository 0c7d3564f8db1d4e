"""Tabular Q-learning, the store-free baseline of benchmarks/gym_worlds.py."""

from __future__ import annotations

import numpy as np
import pytest

from isreplay.baselines import greedy_policy, q_learning, q_update
from isreplay.errors import WorldError
from isreplay.exact import exact_returns
from isreplay.worlds import finite_model, make_env

pytestmark = pytest.mark.filterwarnings("ignore::DeprecationWarning")


def test_q_update_bootstraps_unless_terminated():
    q = np.array([[1.0, 2.0], [3.0, 5.0]])
    q_update(q, 0, 1, r=1.0, x_next=1, terminated=False, alpha=0.5, gamma=0.9)
    assert q[0, 1] == pytest.approx(2.0 + 0.5 * (1.0 + 0.9 * 5.0 - 2.0))
    q_update(q, 1, 0, r=-1.0, x_next=0, terminated=True, alpha=0.5, gamma=0.9)
    assert q[1, 0] == pytest.approx(3.0 + 0.5 * (-1.0 - 3.0))


def test_learns_the_deterministic_frozen_lake():
    env = make_env("FrozenLake-v1", {"is_slippery": False})
    res = q_learning(env, 400, alpha=0.5, gamma=0.95, epsilon=0.3, seed=0, checkpoints=(10, 400))
    assert len(res.returns) == 400 and set(res.snapshots) == {10, 400}
    np.testing.assert_array_equal(res.snapshots[400], res.q)
    assert exact_returns(finite_model(env), greedy_policy(res.q))[0] == pytest.approx(1.0)


def test_seeded_runs_repeat_and_tiger_is_reactive():
    env = make_env("isreplay/Tiger-v0")
    a, b = (q_learning(env, 30, seed=3) for _ in range(2))
    assert a.returns == b.returns
    np.testing.assert_array_equal(a.q, b.q)
    assert exact_returns(finite_model(env), greedy_policy(a.q))[0] <= -10.0 + 1e-9  # no reactive policy beats -10


def test_refuses_box_observations():
    with pytest.raises(WorldError, match="Discrete observations"):
        q_learning(make_env("CartPole-v1"), 1)
