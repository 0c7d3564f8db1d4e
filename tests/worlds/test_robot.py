"""The robot collision world (thesis §4.3.2, fig 4.4; shared/worlds.md, revised 2026-12-16).

Gymnasium's checker and seeding, the dynamics step by step (S = (0.5, 0),
E = (-0.5, -8), the wall test ``x' < -1e-9``), the exact lattice evaluator
(``isreplay.worlds.robot_exact``) against a plain loop written here from the text of
shared/worlds.md, and every check figure of shared/worlds.md: exact to 1e-3, and
100,000-trial Monte Carlo means within 3 standard errors of the exact values.
"""

from __future__ import annotations

import math
import warnings
from collections import defaultdict

import gymnasium
import numpy as np
import pytest
from gymnasium.utils.env_checker import check_env

from isreplay.errors import PolicyError, WorldError
from isreplay.evaluate import draw_rows, policy_returns
from isreplay.policies import BoltzmannPolicy, FSCPolicy, MixturePolicy
from isreplay.simulate import run_trials
from isreplay.worlds import WORLDS, default_features, make_env, reward_sources
from isreplay.worlds.robot import (
    DOWN,
    END,
    LEFT,
    MOVES,
    RIGHT,
    START,
    RobotCollisionEnv,
    robot_rollout,
    robot_step,
)
from isreplay.worlds.robot_exact import (
    MOVE_KEYS,
    key_positions,
    robot_exact,
    robot_exact_chain,
    robot_exact_returns,
    surd_sign,
    wall_hit,
    within,
)

ENV_ID = "isreplay/RobotCollision-v0"
H = math.sqrt(0.5)
T = 20
BOLTZMANN_CHECK = (-4.0, 1.0, -0.5, 1.0, -2.0, 0.1)


# ---------------------------------------------------------------- test policies
def plan(k_right: int, horizon: int = T) -> list[int]:
    """The open-loop check policies: right on the first ``k_right`` steps, then down."""
    return [RIGHT] * k_right + [DOWN] * (horizon - k_right)


class RightIfXBelow:
    """The reactive check policy "right if x < 0.75, else down" (deterministic)."""

    reactive = True

    def __init__(self, threshold: float = 0.75):
        self.threshold = threshold

    def actions(self, obs: np.ndarray) -> np.ndarray:
        return np.where(obs[:, 0] < self.threshold, RIGHT, DOWN)

    def probabilities(self, obs: np.ndarray) -> np.ndarray:
        return np.eye(3)[self.actions(obs)]


class KRightThenDown:
    """A step-counting policy for the Gymnasium env: k steps right, then down."""

    reactive = False

    def __init__(self, k):
        self.k = k

    def initial_state(self, rng):
        return 0

    def act(self, state, observation, rng):
        return (RIGHT if state < self.k else DOWN), state + 1


#: shared/worlds.md's check figures: (exact goal, exact collisions) as counts.
CHECKS = {
    "always down": ({"actions_by_step": plan(0)}, 3.871, 1.564),
    "right on the first step, then down": ({"actions_by_step": plan(1)}, 2.336, 0.680),
    "right on the first two steps, then down": ({"actions_by_step": plan(2)}, 1.111, 0.288),
    "right if x < 0.75, else down": ({"policy": RightIfXBelow()}, 0.596, 0.0),
    "Boltzmann w = (-4, 1, -0.5, 1, -2, 0.1)": ({"policy": BoltzmannPolicy(BOLTZMANN_CHECK, "robot")}, 2.724, 1.622),
}


def chooser(how: dict):
    """``choose(t, obs, rng)`` for :func:`robot_rollout` of a check policy."""
    if "actions_by_step" in how:
        acts = how["actions_by_step"]
        return lambda t, obs, g: np.full(len(obs), acts[t])
    pol = how["policy"]
    if isinstance(pol, RightIfXBelow):
        return lambda t, obs, g: pol.actions(obs)
    return lambda t, obs, g: draw_rows(np.cumsum(pol.probabilities(obs), axis=1), g.random(len(obs)))


# ---------------------------------------------------------------- a plain-loop reference
def exact_plain(action_probs, horizon=T, count_arrival=False):
    """Expected (goal, collisions) by a plain loop over a dict of float positions.

    Written from the text of shared/worlds.md, independently of ``robot_exact``:
    ``action_probs(t, x, y)`` gives the 3 action probabilities; positions are merged
    on keys rounded to 1e-9; wall test x' < -1e-9, stop test |p - E| ≤ 1 + 1e-9.
    """
    heading = {LEFT: 180.0, RIGHT: 0.0, DOWN: 270.0}
    dist = {(0.5, 0.0, False): 1.0}
    goal = collisions = 0.0
    for t in range(horizon):
        nxt = defaultdict(float)
        for (x, y, stopped), p in dist.items():
            if stopped:  # the robot stays; the step starts within 1 of E
                goal += p
                nxt[(x, y, True)] += p
                continue
            for a, pa in enumerate(action_probs(t, x, y)):
                if pa == 0:
                    continue
                for turn, q in ((0.0, 0.5), (45.0, 0.25), (-45.0, 0.25)):
                    th = math.radians(heading[a] + turn)
                    nx, ny = x + math.cos(th), y + math.sin(th)
                    if nx < -1e-9:
                        collisions -= p * pa * q
                    nx = max(nx, 0.0)
                    inside = math.hypot(nx + 0.5, ny + 8.0) <= 1.0 + 1e-9
                    if inside and count_arrival:
                        goal += p * pa * q
                    nxt[(round(nx, 9) + 0.0, round(ny, 9) + 0.0, inside)] += p * pa * q
        dist = nxt
    return goal, collisions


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
    assert START == (0.5, 0.0) and END == (-0.5, -8.0)
    obs, info = env.reset(seed=0)
    np.testing.assert_array_equal(obs, [0.5, 0.0])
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
    assert env.render().startswith("t=0/20 x=0.500 y=0.000")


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
    np.testing.assert_allclose(_one((3, 0), LEFT, 0.6)[0], (3 - H, -H))
    np.testing.assert_allclose(_one((3, 0), LEFT, 0.8)[0], (3 - H, H))


def test_wall_clips_and_counts_a_collision():
    pos, _, r = _one((1, 0), LEFT, 0.2)  # lands exactly on the wall: no crossing
    np.testing.assert_allclose(pos, (0, 0))
    np.testing.assert_array_equal(r, [0, 0])
    pos, _, r = _one((0.5, 0), LEFT, 0.2)  # from the start, left would cross: ends at x = 0
    np.testing.assert_array_equal(pos, (0, 0))
    np.testing.assert_array_equal(r, [0, -1])
    pos, _, r = _one((0.5, -2), DOWN, 0.9)  # down rotated towards the wall: keeps its y move
    np.testing.assert_allclose(pos, (0, -2 - H))
    np.testing.assert_array_equal(r, [0, -1])


def test_wall_tolerance_absorbs_round_off():
    """0 + 1 + h - 1 - h is -1.1e-16 in floats: no collision at 1e-9, a spurious one at 0."""
    x = ((0.0 + 1.0) + H) - 1.0
    assert x - H < 0  # the round-off the tolerance is for
    pos, _, r = _one((x, -3.0), LEFT, 0.6)  # left rotated counter-clockwise: (-h, -h)
    assert pos[0] == 0.0 and r[1] == 0.0
    pos, _, r = _one((x, -3.0), LEFT, 0.6, wall_tolerance=0.0)
    assert pos[0] == 0.0 and r[1] == -1.0
    np.testing.assert_allclose(pos[1], -3.0 - H)


def test_stops_within_one_unit_and_goal_timing():
    pos, stopped, r = _one((0.0, -7.0), DOWN, 0.1)  # arrives at (0, -8), distance 0.5
    np.testing.assert_allclose(pos, (0, -8))
    assert stopped and r[0] == 0  # the arriving step does not count ...
    assert _one((0.0, -7.0), DOWN, 0.1, count_arrival=True)[2][0] == 1  # ... unless asked
    pos2, stopped2, r2 = _one(pos, LEFT, 0.9, stopped=True)  # a stopped robot stays and scores
    np.testing.assert_array_equal(pos2, pos)
    assert stopped2 and r2[0] == 1 and r2[1] == 0
    assert _one((0.5, -7.0), DOWN, 0.1)[1]  # (0.5, -8): distance exactly 1 stops
    assert not _one((1.0, -7.0), DOWN, 0.1)[1]  # (1, -8): distance 1.5
    assert not _one((0.0, -6.0), DOWN, 0.1)[1]  # (0, -7): distance √1.25


class _FixedU:
    """A stand-in generator whose uniforms are all ``u`` (every move as intended for u < 0.5)."""

    def __init__(self, u):
        self.u = u

    def random(self, n=None):
        return self.u if n is None else np.full(n, self.u)


def test_a_stopped_robot_collects_goal_to_the_end():
    """Left into the wall (one collision, x = 0), then eight moves down reach (0, -8) at
    step 9: steps 10..20 pay goal, 11 in all (12 with count_arrival)."""
    choose = lambda t, obs, g: np.full(len(obs), LEFT if t == 0 else DOWN)  # noqa: E731
    np.testing.assert_array_equal(robot_rollout(choose, 1, _FixedU(0.1)), [[11.0, -1.0]])
    np.testing.assert_array_equal(robot_rollout(choose, 1, _FixedU(0.1), count_arrival=True), [[12.0, -1.0]])
    assert robot_exact_returns(actions_by_step=[LEFT] + [DOWN] * 19)[0] > 0


# ---------------------------------------------------------------- the exact evaluator
def test_surd_sign_is_exact():
    p, q = np.meshgrid(np.arange(-60, 61), np.arange(-60, 61))
    want = np.sign(p + q * math.sqrt(2))
    np.testing.assert_array_equal(surd_sign(p.ravel(), q.ravel()), want.ravel())
    assert surd_sign(np.array([99]), np.array([-70]))[0] == 1 and surd_sign(np.array([-99]), np.array([70]))[0] == -1


@pytest.mark.parametrize("k", [0, 1, 3])
def test_lattice_equals_the_plain_loop_open_loop(k):
    want = exact_plain(lambda t, x, y: np.eye(3)[RIGHT if t < k else DOWN])
    np.testing.assert_allclose(robot_exact_returns(actions_by_step=plan(k)), want, atol=1e-12)
    want_a = exact_plain(lambda t, x, y: np.eye(3)[RIGHT if t < k else DOWN], count_arrival=True)
    np.testing.assert_allclose(robot_exact_returns(actions_by_step=plan(k), count_arrival=True), want_a, atol=1e-12)


def test_lattice_equals_the_plain_loop_reactive():
    pol = RightIfXBelow()
    want = exact_plain(lambda t, x, y: np.eye(3)[RIGHT if x < 0.75 else DOWN])
    np.testing.assert_allclose(robot_exact_returns(pol), want, atol=1e-12)
    bz = BoltzmannPolicy(BOLTZMANN_CHECK, "robot")  # 8 steps keep the plain loop short
    want = exact_plain(lambda t, x, y: bz.probabilities(np.array([[x, y]]))[0], horizon=8)
    np.testing.assert_allclose(robot_exact_returns(bz, 8), want, atol=1e-12)


def _reachable_keys():
    """Every lattice key reachable in 20 steps (the uniform policy tries every action)."""
    record: list = []
    robot_exact_chain(lambda t, pos: np.full((len(pos), 3), 1 / 3), T, record=record)
    return np.unique(np.concatenate(record), axis=0)


def test_float_tests_agree_with_the_exact_ones_everywhere():
    """On every position a move can reach, the simulator's float tests (x' < -1e-9,
    |p' - E| ≤ 1 + 1e-9) decide as the exact integer tests do, with room to spare: no
    point within 1e-6 of a threshold is off it. And every reachable position lies in
    the observation space."""
    keys = _reachable_keys()
    pos = key_positions(keys)
    space = RobotCollisionEnv().observation_space
    assert np.all(pos >= space.low) and np.all(pos <= space.high)
    assert pos[:, 0].max() <= 20.5 and pos[:, 1].min() >= -20
    new = (keys[:, None, :] + MOVE_KEYS.reshape(-1, 4)[None]).reshape(-1, 4)
    fnew = (pos[:, None, :] + MOVES.reshape(-1, 2)[None]).reshape(-1, 2)
    exact_hit = wall_hit(new)
    np.testing.assert_array_equal(fnew[:, 0] < -1e-9, exact_hit)
    on_wall = surd_sign(new[:, 0], new[:, 1]) == 0
    assert np.all(np.abs(fnew[~on_wall, 0]) > 1e-6)
    new[exact_hit, :2] = 0
    fnew[exact_hit, 0] = 0.0
    d = np.hypot(fnew[:, 0] - END[0], fnew[:, 1] - END[1])
    inside = within(new, (-1, -16), 4)
    np.testing.assert_array_equal(d <= 1 + 1e-9, inside)
    assert np.all(np.abs(d[np.abs(d - 1) > 1e-12] - 1) > 1e-6)
    assert inside.any() and exact_hit.any()


def test_check_figures_exact():
    """shared/worlds.md's check table, exact to 1e-3 (the table's digits)."""
    for name, (how, goal, coll) in CHECKS.items():
        got = robot_exact_returns(**how)
        assert got[0] == pytest.approx(goal, abs=1e-3), name
        assert -got[1] == pytest.approx(coll, abs=1e-3), name


def test_state_count_stays_small():
    """The Boltzmann check: at most 63,453 distinct moving positions at a step (T = 20)."""
    r = robot_exact(BoltzmannPolicy(BOLTZMANN_CHECK, "robot"))
    assert len(r.states) == T and r.states[0] == 1
    assert 10_000 < r.max_states < 100_000, r.max_states


@pytest.mark.parametrize("name", list(CHECKS))
def test_check_figures_monte_carlo(name):
    """100,000 trials of the vectorised simulator within 3 standard errors of exact."""
    how, _, _ = CHECKS[name]
    exact = robot_exact_returns(**how)
    ret = robot_rollout(chooser(how), 100_000, np.random.default_rng(1000 + list(CHECKS).index(name)))
    mean, se = ret.mean(axis=0), ret.std(axis=0, ddof=1) / np.sqrt(len(ret))
    assert np.all(np.abs(mean - exact) <= 3 * se + 1e-12), (name, mean, se, exact)


def test_boltzmann_through_evaluate_and_the_bare_wall_test():
    """The batch path of isreplay.evaluate agrees with exact; a bare ``x' < 0`` wall test
    would add about 0.10 spurious collisions (shared/worlds.md)."""
    pol = BoltzmannPolicy(BOLTZMANN_CHECK, "robot")
    exact = robot_exact_returns(pol)
    ret, how = policy_returns(make_env(ENV_ID), pol, 100_000, seed=5)
    assert how == "vectorized-batch"
    mean, se = ret.mean(axis=0), ret.std(axis=0, ddof=1) / np.sqrt(len(ret))
    assert np.all(np.abs(mean - exact) <= 3 * se), (mean, se, exact)
    bare = robot_rollout(chooser({"policy": pol}), 100_000, np.random.default_rng(5), wall_tolerance=0.0)
    extra = exact[1] - bare[:, 1].mean()  # collisions are negative: extra > 0 is spurious ones
    assert 0.07 < extra < 0.13, extra


@pytest.mark.parametrize("k", [1, 2])
def test_env_matches_exact(k):
    """The Gymnasium env itself, driven by a step-counting policy (2,000 trials)."""
    trials = run_trials(make_env(ENV_ID), KRightThenDown(k), 2_000, seed=10 + k)
    ret = np.stack([t.returns for t in trials])
    mean, se = ret.mean(axis=0), ret.std(axis=0, ddof=1) / np.sqrt(len(ret))
    exact = robot_exact_returns(actions_by_step=plan(k))
    assert np.all(np.abs(mean - exact) < 4 * se + 1e-12), (mean, se, exact)


def test_mixture_is_the_weighted_average():
    a, b = BoltzmannPolicy.zeros("robot"), BoltzmannPolicy([-2, 0, 0, 2, 0, 0], "robot")
    mix = MixturePolicy([a, b], [0.3, 0.7])
    want = 0.3 * robot_exact_returns(a, 12) + 0.7 * robot_exact_returns(b, 12)
    np.testing.assert_allclose(robot_exact_returns(mix, 12), want, atol=1e-12)
    assert robot_exact(mix, 12).states[0] == 2


def test_env_exact_returns_and_horizon():
    pol = BoltzmannPolicy([0.5, -0.3, 0.1, 1.0, -0.4, 0.2], "robot")
    env = make_env(ENV_ID, {"horizon": 12, "count_arrival": True}).unwrapped
    np.testing.assert_allclose(env.exact_returns(pol), robot_exact_returns(pol, 12, count_arrival=True))
    short = robot_exact_returns(pol, 12)
    assert short[0] < robot_exact_returns(pol, 12, count_arrival=True)[0]


def test_exact_refuses_what_it_cannot_evaluate():
    with pytest.raises(PolicyError, match="reactive policy with probabilities"):
        robot_exact_returns(FSCPolicy.uniform(2, 3, 2))
    with pytest.raises(PolicyError, match="actions_by_step must be 20 actions"):
        robot_exact_returns(actions_by_step=[DOWN] * 19)
    with pytest.raises(PolicyError, match="exactly one"):
        robot_exact_returns()
    with pytest.raises(PolicyError):  # features of another world
        robot_exact_returns(BoltzmannPolicy.zeros("leftright_full"))
    with pytest.raises(WorldError, match="half-integer grid"):
        robot_exact_returns(actions_by_step=plan(0), start=(0.3, 0.0))
