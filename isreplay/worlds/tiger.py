"""The tiger problem (Kaelbling, Littman & Cassandra 1998): a noisy POMDP with large penalties.

A tiger hides behind one of two doors. Listening costs a little and hears the tiger on
the correct side with probability 0.85; opening a door pays +10 if the tiger is not
behind it and −100 if it is, after which the tiger is hidden again at random. No
reactive (memoryless) policy does better than listening all the time, because one
growl is not evidence enough to open a door; a controller that remembers the last
growl can open after two that agree.
"""

from __future__ import annotations

import numpy as np

from isreplay.errors import WorldError
from isreplay.worlds.model import FiniteModel, FiniteWorldEnv, check_horizon

LISTEN, OPEN_LEFT, OPEN_RIGHT = 0, 1, 2
NONE, GROWL_LEFT, GROWL_RIGHT = 0, 1, 2
#: Hidden states: (tiger's side, whether the last action was a listen).
STATE_NAMES = ("left-start", "right-start", "left-heard", "right-heard")


def _probability(name: str, value: object) -> float:
    if isinstance(value, bool) or not isinstance(value, (int, float, np.integer, np.floating)) or not 0 <= value <= 1:
        raise WorldError(f"Expect `{name}` to be a probability in [0, 1], actually: {value!r}")
    return float(value)


def tiger_model(
    horizon: int = 10,
    *,
    accuracy: float = 0.85,
    listen_reward: float = -1.0,
    open_reward: float = 10.0,
    tiger_reward: float = -100.0,
) -> FiniteModel:
    """The tiger problem as a :class:`FiniteModel` (timing of ``shared/worlds.md``).

    The model's observation depends on the state alone, so the hidden state is the
    pair (tiger's side, heard): states ``left-start``, ``right-start`` (the tiger has
    just been placed; observed as ``none``) and ``left-heard``, ``right-heard`` (the
    last action was a listen; observed as the growl, drawn afresh at every step: the
    correct side with probability ``accuracy``). The start is ``left-start`` or
    ``right-start`` with probability ½ each.

        listen:     (side, ·) → (side, heard),                        reward −1
        open door:  (side, ·) → (left, start) or (right, start), ½ each,
                    reward +10 if the tiger is behind the other door, else −100
    """
    horizon = check_horizon(horizon)
    accuracy = _probability("accuracy", accuracy)
    for name, value in (("listen_reward", listen_reward), ("open_reward", open_reward),
                        ("tiger_reward", tiger_reward)):
        if isinstance(value, bool) or not isinstance(value, (int, float, np.integer, np.floating)) \
                or not np.isfinite(value):
            raise WorldError(f"Expect `{name}` to be a finite number, actually: {value!r}")
    n_states = len(STATE_NAMES)
    transitions = np.zeros((n_states, 3, n_states))
    rewards = np.zeros((n_states, 3, n_states, 1))
    for s in range(n_states):
        side = s % 2  # 0: tiger left, 1: tiger right
        transitions[s, LISTEN, 2 + side] = 1.0
        rewards[s, LISTEN, 2 + side, 0] = listen_reward
        for a, door in ((OPEN_LEFT, 0), (OPEN_RIGHT, 1)):
            transitions[s, a, 0:2] = 0.5
            rewards[s, a, 0:2, 0] = tiger_reward if door == side else open_reward
    observations = np.zeros((n_states, 3))
    observations[0:2, NONE] = 1.0
    observations[2, [GROWL_LEFT, GROWL_RIGHT]] = accuracy, 1.0 - accuracy
    observations[3, [GROWL_LEFT, GROWL_RIGHT]] = 1.0 - accuracy, accuracy
    initial = np.array([0.5, 0.5, 0.0, 0.0])
    return FiniteModel(initial, transitions, observations, rewards, horizon, ("reward",), STATE_NAMES)


class TigerEnv(FiniteWorldEnv):
    """The tiger problem: listen for the tiger, then open the other door.

    ## Description
    A tiger is behind the left or the right door, with probability ½ each (Kaelbling,
    Littman & Cassandra 1998). The agent may listen, which costs 1 and hears a growl
    from the tiger's side with probability 0.85 (from the other side otherwise), or
    open a door: +10 if the tiger is behind the other one, −100 if it is behind this
    one. Opening either door hides the tiger again at random. Over ``horizon`` = 10
    actions, always listening earns exactly −10; no reactive policy earns more,
    because opening on one growl loses 6.5 on average. The best controller with two
    memory states earns −1.757 (found by many restarts of an exact optimisation,
    ``benchmarks/gym_worlds.py``): it remembers whether the last growl came from the
    left and opens the other door, with some probability, after growls that agree.

    ## Action Space
    ``Discrete(3)``: 0 = listen, 1 = open the left door, 2 = open the right door.

    ## Observation Space
    ``Discrete(3)``: 0 = none (at the start and after opening a door), 1 = growl on
    the left, 2 = growl on the right (after listening).

    ## Reward
    One source, ``reward``: −1 for listening, +10 for opening the door without the
    tiger, −100 for opening the tiger's door.

    ## Starting State
    The tiger behind either door with probability ½; the first observation is none.

    ## Episode End
    Truncates after ``horizon`` (default 10) actions; never terminates (opening a
    door starts a new round).

    ## Information
    ``info["state"]`` indexes ``model().state_names``: ``left-start``,
    ``right-start``, ``left-heard``, ``right-heard`` (the tiger's side, and whether
    the last action was a listen).

    ## References
    L. P. Kaelbling, M. L. Littman and A. R. Cassandra (1998), "Planning and acting in
    partially observable stochastic domains", Artificial Intelligence 101(1-2),
    99-134 (the tiger problem).
    """

    def __init__(self, horizon: int = 10, accuracy: float = 0.85, render_mode: str | None = None):
        super().__init__(tiger_model(horizon, accuracy=accuracy), render_mode=render_mode)
