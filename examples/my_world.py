"""A world of your own, loaded from its file (``isreplay simulate examples/my_world.py:make ...``).

isreplay calls ``make(**env_kwargs)`` (``--env-kwargs '{"n_cells": 7}'``) and expects a
``gymnasium.Env``. A :class:`~isreplay.worlds.FiniteWorldEnv` over a
:class:`~isreplay.worlds.FiniteModel` gives exact evaluation for free; any other
Gymnasium environment works for simulation, estimation and learning.

This one is a corridor of ``n_cells`` cells: the agent starts in the middle, moves left
or right, and is paid 1 for each step it ends in the rightmost cell; it observes its cell.

    isreplay exact examples/my_world.py:make --policy p.json
    isreplay simulate examples/my_world.py:make --policy p.json --trials 100 --store s
"""

import numpy as np

from isreplay.worlds import FiniteWorldEnv, deterministic_model


def make(n_cells: int = 5, horizon: int = 20) -> FiniteWorldEnv:
    if n_cells < 2:
        raise ValueError(f"Expect `n_cells` to be at least 2, actually: {n_cells}")
    cells = np.arange(n_cells)
    next_state = np.stack([np.maximum(cells - 1, 0), np.minimum(cells + 1, n_cells - 1)], axis=1)
    rewards = (next_state == n_cells - 1).astype(float)[..., None]  # [S, A, 1]
    model = deterministic_model(
        next_state, cells, rewards, start=n_cells // 2, horizon=horizon,
        n_observations=n_cells, sources=("reward",),
    )
    return FiniteWorldEnv(model)
