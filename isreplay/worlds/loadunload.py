"""The load-unload world (thesis §3.1.4, fig 3.2) and its blind variant (fig 3.3)."""

from __future__ import annotations

import numpy as np

from isreplay.errors import WorldError
from isreplay.worlds.model import FiniteModel, FiniteWorldEnv, check_horizon, deterministic_model

LEFT, RIGHT = 0, 1


def loadunload_model(n_cells: int = 5, horizon: int = 100, *, blind: bool = False) -> FiniteModel:
    """The load-unload world as a :class:`FiniteModel` (``shared/worlds.md``).

    The hidden state is (cell, loaded). Only the reachable pairs are states: cell 0 is
    always loaded (being there loads the cart), the last cell always empty (arriving
    there loaded unloads the cart), the cells between come in both kinds, so there are
    ``2 * n_cells - 2`` states, named ``"<cell>L"`` / ``"<cell>E"``. The cart starts in
    ``"0L"``. The observation is the cell, or a single observation when ``blind``.
    """
    if isinstance(n_cells, bool) or not isinstance(n_cells, (int, np.integer)) or n_cells < 2:
        raise WorldError(f"Expect `n_cells` to be an integer >= 2, actually: {n_cells!r}")
    horizon = check_horizon(horizon)
    n = int(n_cells)
    states = [(0, True)] + [(c, loaded) for c in range(1, n - 1) for loaded in (True, False)] + [(n - 1, False)]
    index = {s: i for i, s in enumerate(states)}
    next_state = np.zeros((len(states), 2), dtype=np.int64)
    rewards = np.zeros((len(states), 2, 1))
    for i, (cell, loaded) in enumerate(states):
        for a, step in ((LEFT, -1), (RIGHT, +1)):
            c2 = min(max(cell + step, 0), n - 1)
            l2 = loaded or c2 == 0
            if c2 == n - 1 and l2:
                rewards[i, a, 0] = 1.0
                l2 = False
            next_state[i, a] = index[(c2, l2)]
    observation = [0 if blind else cell for cell, _ in states]
    return deterministic_model(
        next_state,
        observation,
        rewards,
        start=index[(0, True)],
        horizon=horizon,
        n_observations=1 if blind else n,
        sources=("deliveries",),
        state_names=tuple(f"{c}{'L' if l else 'E'}" for c, l in states),
    )


class LoadUnloadEnv(FiniteWorldEnv):
    """The load-unload world: a cart that cannot see its own load.

    ## Description
    A road of 5 cells, 0..4 (thesis §3.1.4, fig 3.2). The cart starts in cell 0,
    loaded. Being in (or arriving at) cell 0 loads it; arriving at cell 4 while loaded
    unloads it and pays one delivery. The load is hidden, so a reactive policy cannot
    tell the way out from the way back: the best deterministic memoryless policy
    delivers 1, a 2-state controller delivers the optimum of 13.

    ## Action Space
    ``Discrete(2)``: 0 = left, 1 = right; moving off an end leaves the cart in place.

    ## Observation Space
    ``Discrete(5)``: the cell index.

    ## Reward
    One source, ``deliveries``: +1 on arriving loaded at the last cell.

    ## Starting State
    Cell 0, loaded.

    ## Episode End
    Truncates after ``horizon`` (default 100) actions; never terminates.

    ## Information
    ``info["state"]`` indexes the (cell, load) pairs named in ``model().state_names``.

    ## References
    Shelton (2001), §3.1.4 and fig 3.2.
    """

    def __init__(self, horizon: int = 100, n_cells: int = 5, render_mode: str | None = None):
        super().__init__(loadunload_model(n_cells, horizon), render_mode=render_mode)


class BlindLoadUnloadEnv(FiniteWorldEnv):
    """The blind load-unload world: a 3-cell road and a single observation.

    ## Description
    As :class:`LoadUnloadEnv`, but the road has 3 cells and the agent sees nothing
    (thesis fig 3.3). The optimum, 25 deliveries, repeats right, right, left, left and
    needs a controller with 4 memory states.

    ## Action Space
    ``Discrete(2)``: 0 = left, 1 = right.

    ## Observation Space
    ``Discrete(1)``.

    ## Reward
    One source, ``deliveries``: +1 on arriving loaded at the last cell.

    ## Starting State
    Cell 0, loaded.

    ## Episode End
    Truncates after ``horizon`` (default 100) actions; never terminates.

    ## References
    Shelton (2001), §3.1.4 and fig 3.3.
    """

    def __init__(self, horizon: int = 100, n_cells: int = 3, render_mode: str | None = None):
        super().__init__(loadunload_model(n_cells, horizon, blind=True), render_mode=render_mode)
