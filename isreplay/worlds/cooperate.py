"""The cooperate world (thesis §4.2.3, fig 4.2): two reward sources that can cooperate."""

from __future__ import annotations

from typing import Sequence

import numpy as np

from isreplay.errors import WorldError
from isreplay.worlds.model import FiniteModel, FiniteWorldEnv, check_horizon, deterministic_model

CENTRE = 0
ARMS = ("left", "right", "lower")
DEFAULT_END_REWARDS = ((4.0, 0.0), (0.0, 4.0), (3.0, 3.0))


def cooperate_model(horizon: int = 20, end_rewards: Sequence[Sequence[float]] = DEFAULT_END_REWARDS) -> FiniteModel:
    """The cooperate world as a :class:`FiniteModel` (``shared/worlds.md``).

    States (= observations): 0 = centre C, 1/2/3 = the middle of the left/right/lower
    arm, 4/5/6 = their ends. From C, action i goes to the middle of arm i; from a
    middle, 0 = back to C, 1 = stay, 2 = on to the end; from an end every action
    returns to C. Entering the end of arm i pays ``end_rewards[i]`` = (source1, source2).
    """
    horizon = check_horizon(horizon)
    try:
        ends = np.array(end_rewards, dtype=np.float64)
    except (TypeError, ValueError):
        raise WorldError("Expect `end_rewards` to be 3 pairs of numbers (left, right, lower arm)") from None
    if ends.shape != (3, 2) or not np.all(np.isfinite(ends)):
        raise WorldError(f"Expect `end_rewards` to be 3 finite (source1, source2) pairs, actually: {end_rewards!r}")
    next_state = np.zeros((7, 3), dtype=np.int64)
    rewards = np.zeros((7, 3, 2))
    next_state[CENTRE] = [1, 2, 3]
    for arm in range(3):
        middle, end = 1 + arm, 4 + arm
        next_state[middle] = [CENTRE, middle, end]
        rewards[middle, 2] = ends[arm]
        next_state[end] = CENTRE
    names = ("C",) + tuple(f"M_{a}" for a in ARMS) + tuple(f"E_{a}" for a in ARMS)
    return deterministic_model(
        next_state,
        np.arange(7),
        rewards,
        start=CENTRE,
        horizon=horizon,
        n_observations=7,
        sources=("source1", "source2"),
        state_names=names,
    )


class CooperateEnv(FiniteWorldEnv):
    """The cooperate world: three arms, two reward sources.

    ## Description
    A centre C and three arms (left, right, lower), each a middle and an end state
    (thesis §4.2.3, fig 4.2). Entering the left end pays (4, 0), the right end (0, 4),
    the lower end (3, 3) on sources (``source1``, ``source2``) (reconstructed in
    ``shared/worlds.md``). Always-left earns (28, 0), always-right (0, 28),
    always-lower (21, 21): both sources prefer two lower trips to one down their own
    arm, and maximising w·R₁ + (1-w)·R₂ switches right → lower at w = 0.25 and lower →
    left at w = 0.75.

    ## Action Space
    ``Discrete(3)``. In C: go to the middle of arm 0/1/2 (left/right/lower). In a
    middle: 0 = back to C, 1 = stay, 2 = on to the end. In an end: any action returns
    to C.

    ## Observation Space
    ``Discrete(7)``, fully observable: 0 = C, 1/2/3 = middle of left/right/lower,
    4/5/6 = their ends.

    ## Reward
    Two sources, ``source1`` and ``source2``, paid on entering an end state.

    ## Starting State
    C.

    ## Episode End
    Truncates after ``horizon`` (default 20) actions; never terminates.

    ## Arguments
    ``horizon`` (default 20); ``end_rewards`` (default ((4, 0), (0, 4), (3, 3))).

    ## References
    Shelton (2001), §4.2.3 and fig 4.2.
    """

    def __init__(
        self,
        horizon: int = 20,
        end_rewards: Sequence[Sequence[float]] = DEFAULT_END_REWARDS,
        render_mode: str | None = None,
    ):
        super().__init__(cooperate_model(horizon, end_rewards), render_mode=render_mode)
