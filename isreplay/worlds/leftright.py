"""The left-right world (thesis §2.7, fig 2.3) and its fully observable variant (§3.2.2)."""

from __future__ import annotations

from typing import ClassVar

import numpy as np

from isreplay.errors import WorldError
from isreplay.worlds.model import FiniteModel, FiniteWorldEnv, check_horizon, deterministic_model

LEFT, RIGHT = 0, 1


def leftright_model(n_cells: int = 8, horizon: int = 100, *, fully_observable: bool = False) -> FiniteModel:
    """The left-right world as a :class:`FiniteModel` (``shared/worlds.md``).

    Cells ``0 .. n_cells-1``; the left half is ``0 .. n/2-1``. The agent starts in the
    rightmost cell of the left half (cell 3 of 8) and earns +1 on every move that
    *enters* one of the cells ``1 .. n/2-1`` (cells 1, 2, 3 of 8); bumping an end
    leaves it in place and is not an entry. It observes its half (0 = left, 1 = right)
    or, when ``fully_observable``, its cell.
    """
    if isinstance(n_cells, bool) or not isinstance(n_cells, (int, np.integer)) or n_cells < 4 or n_cells % 2:
        raise WorldError(f"Expect `n_cells` to be an even integer >= 4, actually: {n_cells!r}")
    horizon = check_horizon(horizon)
    n, half = int(n_cells), int(n_cells) // 2
    cells = np.arange(n)
    next_state = np.stack([np.maximum(cells - 1, 0), np.minimum(cells + 1, n - 1)], axis=1)
    rewarded = (next_state != cells[:, None]) & (next_state >= 1) & (next_state <= half - 1)
    observation = cells if fully_observable else (cells >= half).astype(np.int64)
    return deterministic_model(
        next_state,
        observation,
        rewarded[..., None].astype(np.float64),
        start=half - 1,
        horizon=horizon,
        n_observations=n if fully_observable else 2,
        sources=("reward",),
        state_names=tuple(f"cell{c}" for c in cells),
    )


class LeftRightEnv(FiniteWorldEnv):
    """The left-right world: a POMDP that sees only which half it is in.

    ## Description
    A line of 8 cells, numbered 0..7 from the left (thesis §2.7, fig 2.3). The agent
    starts in cell 3 (the fourth from the left) and earns a unit of reward each time it
    enters cell 1, 2 or 3 (reward placement reconstructed in ``shared/worlds.md``).
    The optimal reactive policy (P(left | obs 0), P(left | obs 1)) is (0.41, 1.00),
    with expected return 70.093; (0.5, 0.5) earns 39.0.

    ## Action Space
    ``Discrete(2)``: 0 = left, 1 = right. Moves are deterministic; moving off either
    end leaves the agent in place.

    ## Observation Space
    ``Discrete(2)``: 0 in cells 0-3 (left half), 1 in cells 4-7.

    ## Reward
    One source, ``reward``: +1 on each move into cell 1, 2 or 3 (staying put after
    bumping an end is not entering).

    ## Starting State
    Cell 3.

    ## Episode End
    Truncates after ``horizon`` (default 100) actions; never terminates.

    ## Arguments
    ``horizon`` (default 100); ``n_cells`` (default 8, even): the general world has
    reward cells 1..n/2-1 and starts in cell n/2-1.

    ## References
    Shelton (2001), §2.7 and fig 2.3.
    """

    def __init__(self, horizon: int = 100, n_cells: int = 8, render_mode: str | None = None):
        super().__init__(leftright_model(n_cells, horizon), render_mode=render_mode)


class LeftRightFullEnv(FiniteWorldEnv):
    """The fully observable left-right world: the agent sees its cell.

    ## Description
    The left-right world of :class:`LeftRightEnv` with the cell index as observation
    (thesis §3.2.2, fig 3.6). With the Boltzmann policy of product features
    φ(x, left) = (0, 0), φ(x, right) = (x, 1), i.e. P(right | x) = σ(w₁x + w₂) over the
    box [-2, 2]², the optimum is (w₁, w₂) = (-1.16, 2.00) with expected return 85.688.

    ## Action Space
    ``Discrete(2)``: 0 = left, 1 = right.

    ## Observation Space
    ``Discrete(8)``: the cell index 0..7.

    ## Reward
    One source, ``reward``: +1 on each move into cell 1, 2 or 3.

    ## Starting State
    Cell 3.

    ## Episode End
    Truncates after ``horizon`` (default 100) actions; never terminates.

    ## References
    Shelton (2001), §3.2.2 and fig 3.6.
    """

    default_features: ClassVar[str | None] = "leftright_full"

    def __init__(self, horizon: int = 100, n_cells: int = 8, render_mode: str | None = None):
        super().__init__(leftright_model(n_cells, horizon, fully_observable=True), render_mode=render_mode)
