"""The robot collision world (thesis §4.3.2, fig 4.4): two sources that trade off.

The dynamics are one pure array function, :func:`robot_step`, shared by the
Gymnasium environment (one trial, ``n = 1``) and by :func:`robot_rollout` (all trials
of an evaluation at once), so the vectorised simulator samples exactly the process the
environment does.
"""

from __future__ import annotations

from typing import Any, Callable, ClassVar

import gymnasium
import numpy as np
from gymnasium import spaces

from isreplay.errors import WorldError
from isreplay.worlds.model import check_horizon, check_step

LEFT, RIGHT, DOWN = 0, 1, 2
ACTION_NAMES = ("left", "right", "down")
SOURCES = ("goal", "collisions")

#: Start S and end E (shared/worlds.md, revised 2026-12-16): E lies half a unit behind
#: the wall, so the goal region (the unit disc around E, x ≥ 0) is a sliver against it.
START = (0.5, 0.0)
END = (-0.5, -8.0)
RADIUS = 1.0
#: Slack on "within 1 unit": sums of ±√½ steps land on distance 1 up to rounding.
DISTANCE_TOLERANCE = 1e-9
#: Slack on the wall test ``x_new < -WALL_TOLERANCE``: round-off leaves a true x = 0 at
#: about -1e-16 (0 + 1 + h - 1 - h), which a bare ``x_new < 0`` counts as a collision.
WALL_TOLERANCE = 1e-9

#: Probabilities of the intended move, the move rotated 45° counter-clockwise and the
#: move rotated 45° clockwise (thesis fig 4.4: 50 %, 25 %, 25 %).
TURN_PROBS = (0.5, 0.25, 0.25)
_TURN_CUM = np.cumsum(TURN_PROBS)

_H = float(np.sqrt(0.5))
#: MOVES[a, turn] is the unit displacement of action a when the move is intended
#: (turn 0), rotated 45° counter-clockwise (turn 1) or 45° clockwise (turn 2).
MOVES = np.array(
    [
        [[-1.0, 0.0], [-_H, -_H], [-_H, _H]],  # left (-x)
        [[1.0, 0.0], [_H, _H], [_H, -_H]],  # right (+x)
        [[0.0, -1.0], [_H, -_H], [-_H, -_H]],  # down (-y)
    ]
)
MOVES.setflags(write=False)

#: Generous observation bounds: 20 unit steps from S = (0.5, 0) never leave them
#: (x stays in [0, 20.5], y in [-20, 20]).
OBSERVATION_LOW = np.array([0.0, -30.0])
OBSERVATION_HIGH = np.array([30.0, 30.0])


def robot_step(
    position: np.ndarray,
    stopped: np.ndarray,
    actions: np.ndarray,
    u: np.ndarray,
    end: np.ndarray = np.asarray(END),
    radius: float = RADIUS,
    count_arrival: bool = False,
    wall_tolerance: float = WALL_TOLERANCE,
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """One step of n robots at once (shared/worlds.md, robot collision world).

    Args:
      position: ``[n, 2]`` positions (x, y) before the step.
      stopped: ``[n]`` True where the robot is already within ``radius`` of ``end``.
      actions: ``[n]`` integers, 0 = left, 1 = right, 2 = down.
      u: ``[n]`` uniforms in [0, 1) choosing the move: intended if u < 0.5, rotated 45°
        counter-clockwise if u < 0.75, else rotated 45° clockwise.
      wall_tolerance: a move collides where it would end at ``x < -wall_tolerance``
        (default 1e-9; 0 is the bare ``x < 0`` test, which round-off fools).

    Returns ``(position', stopped', reward [n, 2])``. A stopped robot does not move and
    pays nothing on ``collisions``. A move that would end at x < 0 ends at x = 0 (its
    y component is kept: the robot slides along the wall) and pays -1 on
    ``collisions`` (tested as ``x < -wall_tolerance``; a round-off negative x is set to
    0 without a collision). The robot stops where it is once its distance to ``end``
    is at most ``radius`` (+1e-9). ``goal`` pays +1 for a step that *starts* within
    ``radius`` of ``end`` (the step that arrives does not count), or, with
    ``count_arrival``, for a step that *ends* there.
    """
    turn = np.searchsorted(_TURN_CUM, u, side="right").clip(max=2)
    new = position + MOVES[actions, turn]
    hit = (new[:, 0] < -wall_tolerance) & ~stopped
    new[:, 0] = np.maximum(new[:, 0], 0.0)
    new = np.where(stopped[:, None], position, new)
    near = np.hypot(new[:, 0] - end[0], new[:, 1] - end[1]) <= radius + DISTANCE_TOLERANCE
    now_stopped = stopped | near
    reward = np.empty((len(position), 2))
    reward[:, 0] = now_stopped if count_arrival else stopped
    reward[:, 1] = -hit.astype(float)
    return new, now_stopped, reward


def robot_rollout(
    choose: Callable[[int, np.ndarray, np.random.Generator], np.ndarray],
    n_trials: int,
    rng: np.random.Generator,
    horizon: int = 20,
    start: tuple[float, float] = START,
    end: tuple[float, float] = END,
    radius: float = RADIUS,
    count_arrival: bool = False,
    wall_tolerance: float = WALL_TOLERANCE,
) -> np.ndarray:
    """The ``[n_trials, 2]`` returns (goal, collisions) of n trials simulated together.

    ``choose(t, observations [n, 2], rng)`` returns the ``[n]`` actions of step t for
    every trial (stopped ones included; their actions have no effect). The loop is
    over time steps only; each step is :func:`robot_step`.
    """
    end_arr = np.asarray(end, dtype=float)
    position = np.tile(np.asarray(start, dtype=float), (n_trials, 1))
    stopped = np.hypot(*(position - end_arr).T) <= radius + DISTANCE_TOLERANCE
    returns = np.zeros((n_trials, 2))
    for t in range(horizon):
        actions = np.asarray(choose(t, position.copy(), rng), dtype=np.int64)
        if actions.shape != (n_trials,) or (n_trials and (actions.min() < 0 or actions.max() > 2)):
            raise WorldError(f"choose() must return {n_trials} actions in 0..2, got shape {list(actions.shape)}")
        position, stopped, reward = robot_step(
            position, stopped, actions, rng.random(n_trials), end_arr, radius, count_arrival, wall_tolerance
        )
        returns += reward
    return returns


class RobotCollisionEnv(gymnasium.Env):
    """The robot collision world: reach the goal fast without hitting the wall.

    ## Description
    The plane with a wall along x = 0 (thesis §4.3.2, fig 4.4; geometry reconstructed
    in ``shared/worlds.md``). The robot starts at S = (0.5, 0) and should reach the
    disc of radius 1 around E = (-0.5, -8), which lies half a unit behind the wall: the
    goal region is the sliver of that disc with x ≥ 0, against the wall. Each step it
    moves 1 unit: in the intended direction with probability 0.5, rotated 45° to
    either side with probability 0.25 each. Once within 1 unit of E it stops there for
    the rest of the trial. Reaching the goal means going to the wall, with some risk
    of hitting it; being careful (keeping away from the wall) costs time at the goal.

    ## Action Space
    ``Discrete(3)``: 0 = left (-x), 1 = right (+x), 2 = down (-y).

    ## Observation Space
    ``Box([0, -30], [30, 30], (2,), float64)``: the position (x, y). The bounds are
    generous: the robot never leaves them in 20 steps.

    ## Reward
    A float64 array of shape ``(2,)``, sources (``goal``, ``collisions``):

    * ``goal``: +1 for every step the robot spends within 1 unit of E, i.e. for every
      step t that *starts* there (distance ≤ 1, up to 1e-9 of rounding). The step on
      which it arrives does not count (``count_arrival=True`` counts it too).
    * ``collisions``: -1 for every step whose move would cross the wall (end at
      x < -1e-9, a tolerance for round-off); the robot ends that step at x = 0, keeping
      the move's y component.

    So goal = T - min(arrival step, T), and the expected time to the goal is
    T - E[goal]. :meth:`exact_returns` gives the expected returns of a reactive policy
    exactly (:mod:`isreplay.worlds.robot_exact`).

    ## Starting State
    (0.5, 0).

    ## Episode End
    Truncates after ``horizon`` (default 20) actions; never terminates (a stopped
    robot keeps collecting ``goal``).

    ## Information
    ``info["t"]`` the number of actions taken, ``info["stopped"]`` whether the robot
    has reached the goal disc.

    ## Arguments
    ``horizon`` (default 20); ``count_arrival`` (default False): whether the arriving
    step pays ``goal``.

    ## References
    Shelton (2001), §4.3.2 and figs 4.4, 4.5.
    """

    metadata: ClassVar[dict[str, Any]] = {"render_modes": ["ansi"], "render_fps": 4}
    default_features: ClassVar[str | None] = "robot"

    def __init__(self, horizon: int = 20, count_arrival: bool = False, render_mode: str | None = None):
        if render_mode is not None and render_mode not in self.metadata["render_modes"]:
            raise WorldError(f"render_mode must be one of {self.metadata['render_modes']} or None, got {render_mode!r}")
        self._horizon = check_horizon(horizon)
        self.count_arrival = bool(count_arrival)
        self.render_mode = render_mode
        self.observation_space = spaces.Box(OBSERVATION_LOW, OBSERVATION_HIGH, shape=(2,), dtype=np.float64)
        self.action_space = spaces.Discrete(3)
        self.reward_space = spaces.Box(np.array([0.0, -1.0]), np.array([1.0, 0.0]), shape=(2,), dtype=np.float64)
        self.reward_sources: tuple[str, ...] = SOURCES
        self._end = np.asarray(END, dtype=float)
        self._position: np.ndarray | None = None
        self._stopped = np.zeros(1, dtype=bool)
        self._t = 0

    @property
    def horizon(self) -> int:
        return self._horizon

    def _info(self) -> dict[str, Any]:
        return {"t": self._t, "stopped": bool(self._stopped[0])}

    def reset(self, *, seed: int | None = None, options: dict[str, Any] | None = None):
        super().reset(seed=seed)
        self._position = np.array([START], dtype=float)
        self._stopped = np.hypot(*(self._position - self._end).T) <= RADIUS + DISTANCE_TOLERANCE
        self._t = 0
        return self._position[0].copy(), self._info()

    def step(self, action):
        check_step(self, self._position is not None, self._t, self._horizon, 3, action)
        u = np.array([self.np_random.random()])
        self._position, self._stopped, reward = robot_step(
            self._position, self._stopped, np.array([int(action)]), u, self._end, RADIUS, self.count_arrival
        )
        self._t += 1
        return self._position[0].copy(), reward[0], False, self._t >= self._horizon, self._info()

    def batch_returns(
        self,
        choose: Callable[[int, np.ndarray, np.random.Generator], np.ndarray],
        n_trials: int,
        rng: np.random.Generator,
    ) -> np.ndarray:
        """``[n_trials, 2]`` returns of this world simulated for all trials at once (:func:`robot_rollout`)."""
        return robot_rollout(choose, n_trials, rng, self._horizon, count_arrival=self.count_arrival)

    def exact_returns(self, policy: Any) -> np.ndarray:
        """Exact expected returns (goal, collisions) of ``policy`` in this world, by
        enumerating the lattice of reachable positions (:func:`~isreplay.worlds.robot_exact.robot_exact_returns`)."""
        from isreplay.worlds.robot_exact import robot_exact_returns

        return robot_exact_returns(policy, self._horizon, count_arrival=self.count_arrival)

    def render(self) -> str | None:
        if self.render_mode != "ansi":
            return None
        if self._position is None:
            return "t=0 (not reset)\n"
        x, y = self._position[0]
        flag = " stopped" if self._stopped[0] else ""
        return f"t={self._t}/{self._horizon} x={x:.3f} y={y:.3f}{flag}\n"


__all__ = ["RobotCollisionEnv", "robot_rollout", "robot_step", "MOVES", "SOURCES", "START", "END", "WALL_TOLERANCE"]
