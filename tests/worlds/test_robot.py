"""The robot collision world (thesis §4.3.2, fig 4.4; shared/worlds.md).

Gymnasium's checker and seeding, the dynamics step by step, and the expected returns
of the open-loop policies "k steps right, then down" against an exact enumeration of
every reachable position (written here from the text of shared/worlds.md, independently
of ``isreplay.worlds.robot``).
"""

from __future__ import annotations

import math
import warnings
from collections import defaultdict

import gymnasium
import numpy as np
import pytest
from gymnasium.utils.env_checker import check_env

from isreplay.errors import WorldError
from isreplay.simulate import run_trials
from isreplay.worlds import WORLDS, default_features, make_env, reward_sources
from isreplay.worlds.robot import DOWN, LEFT, RIGHT, RobotCollisionEnv, robot_rollout, robot_step

ENV_ID = "isreplay/RobotCollision-v0"
H = math.sqrt(0.5)


# ---------------------------------------------------------------- the exact reference
def exact_open_loop(actions, count_arrival=False):
    """Expected (goal, collisions) of a fixed action sequence, summing over every outcome.

    Positions are a finite set (sums of the unit moves), so the distribution over
    (x, y, stopped) is carried exactly, step by step (keys rounded to 1e-12 to merge
    equal positions reached along different paths).
    """
    heading = {LEFT: 180.0, RIGHT: 0.0, DOWN: 270.0}
    dist = {(1.0, 0.0, False): 1.0}
    goal = collisions = 0.0
    for a in actions:
        nxt = defaultdict(float)
        for (x, y, stopped), p in dist.items():
            if stopped:  # the robot stays; the step starts (and ends) within 1 of E
                goal += p
                nxt[(x, y, True)] += p
                continue
            for turn, q in ((0.0, 0.5), (45.0, 0.25), (-45.0, 0.25)):
                th = math.radians(heading[a] + turn)
                nx, ny = x + math.cos(th), y + math.sin(th)
                if nx < -1e-12:
                    collisions -= p * q
                nx = max(nx, 0.0)
                inside = math.hypot(nx - 1.0, ny + 6.0) <= 1.0 + 1e-9
                if inside and count_arrival:
                    goal += p * q
                nxt[(round(nx, 12), round(ny, 12), inside)] += p * q
        dist = nxt
    return goal, collisions


def k_right_then_down(k, horizon=20):
    return [RIGHT] * k + [DOWN] * (horizon - k)


class KRightThenDown:
    """A test-local open-loop policy: k steps right, then down (counts its own steps)."""

    reactive = False

    def __init__(self, k):
        self.k = k

    def initial_state(self, rng):
        return 0

    def act(self, state, observation, rng):
        return (RIGHT if state < self.k else DOWN), state + 1


# ---------------------------------------------------------------- Gymnasium contract
def test_registered_and_checked():
    assert ENV_ID in WORLDS and ENV_ID in gymnasium.envs.registry
    env = gymnasium.make(ENV_ID).unwrapped
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        check_env(env)
    unexpected = [str(w.message) for w in caught if "must be a float" not in str(w.message)]
    assert not unexpected, unexpected


def test_spaces_sources_and_horizon():
    env = make_env(ENV_ID)
    base = env.unwrapped
    assert isinstance(base, RobotCollisionEnv)
    assert reward_sources(env) == ("goal", "collisions") == base.reward_sources
    assert default_features(env) == "robot"
    assert base.observation_space.shape == (2,) and base.observation_space.dtype == np.float64
    assert base.observation_space.low[0] == 0.0
    assert base.action_space == gymnasium.spaces.Discrete(3)
    assert base.reward_space.shape == (2,)
    obs, info = env.reset(seed=0)
    np.testing.assert_array_equal(obs, [1.0, 0.0])
    assert obs.dtype == np.float64 and obs in base.observation_space
    for t in range(20):
        obs, reward, terminated, truncated, info = env.step(env.action_space.sample())
        assert obs in base.observation_space
        assert isinstance(reward, np.ndarray) and reward.shape == (2,) and reward in base.reward_space
        assert terminated is False and truncated is (t == 19) and info["t"] == t + 1
    with pytest.raises(gymnasium.error.ResetNeeded):
        base.step(0)


def test_arguments_are_checked():
    with pytest.raises(WorldError, match="horizon"):
        make_env(ENV_ID, {"horizon": 0})
    assert make_env(ENV_ID, {"horizon": 5}).unwrapped.horizon == 5
    with pytest.raises(gymnasium.error.InvalidAction):
        env = RobotCollisionEnv()
        env.reset(seed=0)
        env.step(3)


def _trajectory(seed, n_steps=20):
    env = make_env(ENV_ID)
    env.action_space.seed(seed)
    obs, _ = env.reset(seed=seed)
    out = [tuple(obs)]
    for _ in range(n_steps):
        a = int(env.action_space.sample())
        obs, r, _, _, info = env.step(a)
        out.append((a, tuple(obs), tuple(r), info["stopped"]))
    return out


def test_seeded_determinism():
    assert _trajectory(7) == _trajectory(7)
    assert _trajectory(7) != _trajectory(8)


def test_render_ansi():
    env = make_env(ENV_ID, {"render_mode": "ansi"})
    env.reset(seed=0)
    assert env.render().startswith("t=0/20 x=1.000 y=0.000")


# ---------------------------------------------------------------- the dynamics
def _one(position, action, u, stopped=False, **kw):
    p, s, r = robot_step(np.array([position], float), np.array([stopped]), np.array([action]), np.array([u]), **kw)
    return p[0], bool(s[0]), r[0]


def test_moves_intended_and_rotated():
    np.testing.assert_allclose(_one((1, 0), RIGHT, 0.1)[0], (2, 0))
    np.testing.assert_allclose(_one((1, 0), RIGHT, 0.6)[0], (1 + H, H))  # 45° counter-clockwise
    np.testing.assert_allclose(_one((1, 0), RIGHT, 0.9)[0], (1 + H, -H))  # 45° clockwise
    np.testing.assert_allclose(_one((1, 0), DOWN, 0.4)[0], (1, -1))
    np.testing.assert_allclose(_one((1, 0), DOWN, 0.6)[0], (1 + H, -H))
    np.testing.assert_allclose(_one((1, 0), DOWN, 0.8)[0], (1 - H, -H))
    np.testing.assert_allclose(_one((3, 0), LEFT, 0.0)[0], (2, 0))


def test_wall_clips_and_counts_a_collision():
    pos, _, r = _one((1, 0), LEFT, 0.2)  # lands exactly on the wall: no crossing
    np.testing.assert_allclose(pos, (0, 0))
    np.testing.assert_array_equal(r, [0, 0])
    pos, _, r = _one((0, 0), LEFT, 0.2)  # would cross: ends at x = 0
    np.testing.assert_allclose(pos, (0, 0))
    np.testing.assert_array_equal(r, [0, -1])
    pos, _, r = _one((0.5, -2), DOWN, 0.9)  # down rotated towards the wall: keeps its y move
    np.testing.assert_allclose(pos, (0, -2 - H))
    np.testing.assert_array_equal(r, [0, -1])


def test_stops_within_one_unit_and_goal_timing():
    pos, stopped, r = _one((1, -4), DOWN, 0.1)  # arrives at distance exactly 1
    np.testing.assert_allclose(pos, (1, -5))
    assert stopped and r[0] == 0  # the arriving step does not count ...
    assert _one((1, -4), DOWN, 0.1, count_arrival=True)[2][0] == 1  # ... unless asked
    pos2, stopped2, r2 = _one(pos, LEFT, 0.9, stopped=True)  # a stopped robot stays and scores
    np.testing.assert_array_equal(pos2, pos)
    assert stopped2 and r2[0] == 1 and r2[1] == 0
    assert not _one((1, -3), DOWN, 0.1)[1]


class _FixedU:
    """A stand-in generator whose uniforms are all ``u`` (every move as intended for u < 0.5)."""

    def __init__(self, u):
        self.u = u

    def random(self, n=None):
        return self.u if n is None else np.full(n, self.u)


def test_a_stopped_robot_collects_goal_to_the_end():
    """Five straight moves down reach (1, -5): the remaining 15 steps each pay goal."""
    ret = robot_rollout(lambda t, obs, g: np.full(len(obs), DOWN), 1, _FixedU(0.1), horizon=20)
    np.testing.assert_array_equal(ret, [[15.0, 0.0]])
    ret = robot_rollout(lambda t, obs, g: np.full(len(obs), DOWN), 1, _FixedU(0.1), count_arrival=True)
    np.testing.assert_array_equal(ret, [[16.0, 0.0]])


# ---------------------------------------------------------------- expected returns
EXACT = {0: exact_open_loop(k_right_then_down(0)), 3: exact_open_loop(k_right_then_down(3))}


def test_exact_reference_values():
    """The exact figures of this reading (printed for the record; see worlds.md check below)."""
    g0, c0 = EXACT[0]
    g3, c3 = EXACT[3]
    assert g0 == pytest.approx(9.1983, abs=1e-4) and c0 == pytest.approx(-0.7003, abs=1e-4)
    assert g3 == pytest.approx(1.2501, abs=1e-4) and c3 == pytest.approx(-0.0422, abs=1e-4)
    ga0, _ = exact_open_loop(k_right_then_down(0), count_arrival=True)
    assert ga0 == pytest.approx(9.8882, abs=1e-4)


@pytest.mark.parametrize("k", [0, 3])
def test_vectorised_rollout_matches_exact(k):
    """20k trials of "k right, then down" (the worlds.md check) within 4 standard errors of exact."""
    ret = robot_rollout(lambda t, obs, g: np.full(len(obs), RIGHT if t < k else DOWN), 20_000, np.random.default_rng(k))
    mean, se = ret.mean(axis=0), ret.std(axis=0, ddof=1) / np.sqrt(len(ret))
    assert np.all(np.abs(mean - np.array(EXACT[k])) < 4 * se + 1e-12), (mean, se, EXACT[k])


@pytest.mark.parametrize("k", [0, 3])
def test_env_matches_exact(k):
    """The Gymnasium env itself, driven by a step-counting policy (2,000 trials)."""
    trials = run_trials(make_env(ENV_ID), KRightThenDown(k), 2_000, seed=10 + k)
    ret = np.stack([t.returns for t in trials])
    mean, se = ret.mean(axis=0), ret.std(axis=0, ddof=1) / np.sqrt(len(ret))
    assert np.all(np.abs(mean - np.array(EXACT[k])) < 4 * se + 1e-12), (mean, se, EXACT[k])


@pytest.mark.xfail(strict=True, reason=(
    "shared/worlds.md's check (k=0: goal 8.6, collisions -0.50; k=3: goal 5.2, collisions -0.04) is not "
    "reproduced: exactly, k=0 gives 9.198 / -0.700 and k=3 gives 1.250 / -0.042 (9.888 and 1.376 if the "
    "arriving step counts); only k=3's collisions agree"
))
def test_worlds_md_figures():
    for k, (goal, collisions) in {0: (8.6, -0.50), 3: (5.2, -0.04)}.items():
        g, c = EXACT[k]
        assert abs(g - goal) <= 0.05 and abs(c - collisions) <= 0.005
