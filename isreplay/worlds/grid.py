"""Integer grids as one discrete observation (row-major index ↔ coordinates).

Many worlds observe a position on a grid as a vector of integers:
MO-Gymnasium's deep-sea-treasure observes ``Box(0, 11, (2,), int32)``, a row and a
column, and resource-gathering ``Box(0, 5, (4,), int32)``. Such a space is finite, so
isreplay reads it as ``Discrete(N)`` and every policy class for discrete observations
(tabular, factored, controllers, one-hot Boltzmann) applies.

Which spaces are grids (:func:`grid_of`):

* a ``Box`` of an integer dtype with finite bounds, coordinate i ranging over
  ``low_i .. high_i``;
* ``MultiDiscrete(nvec, start)``, coordinate i over ``start_i .. start_i + nvec_i - 1``;
* ``MultiBinary(n)``, each coordinate 0 or 1;
* a ``Tuple`` of ``Discrete`` spaces (e.g. Blackjack's), one coordinate each.

A multi-dimensional box is flattened in C order first. With ``shape`` = (n_1, …, n_d),
n_i = high_i − low_i + 1, and ``low`` = (low_1, …, low_d), the index of coordinates
(c_1, …, c_d) is row-major (C order, the last coordinate fastest):

    index = Σ_i (c_i − low_i) Π_{j>i} n_j,        N = Π_i n_i,

so deep-sea-treasure's (row, column) = (2, 5) is index 2·12 + 5 = 29 of N = 144.
:func:`encode_grid` and :func:`decode_grid` convert; store.json records ``shape`` and
``low`` (:func:`grid_info`) so an analyst can recover the coordinates of a stored index.
Grids of more than :data:`MAX_GRID_CELLS` cells stay boxes.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import gymnasium
import numpy as np
from gymnasium import spaces

from isreplay.errors import WorldError

#: The largest grid read as one discrete observation (a table over it stays small).
MAX_GRID_CELLS = 1_000_000

#: The readings of an integer-grid observation that :func:`isreplay.worlds.make_env` offers.
GRID_MODES = ("discrete", "box")


@dataclass(frozen=True)
class Grid:
    """A grid of integer coordinates: ``shape`` (cells per coordinate), ``low`` (first value),
    and the observation's own shape and dtype (to decode back into the world's form)."""

    shape: tuple[int, ...]
    low: tuple[int, ...]
    obs_shape: tuple[int, ...]
    dtype: Any = np.int64
    as_tuple: bool = False

    @property
    def n(self) -> int:
        return int(np.prod(self.shape, dtype=object))


def grid_of(space: spaces.Space) -> Grid | None:
    """The :class:`Grid` of an integer-grid space, or None for any other space."""
    if isinstance(space, spaces.Box):
        if not np.issubdtype(space.dtype, np.integer) or space.shape == ():
            return None
        low, high = np.asarray(space.low).ravel(), np.asarray(space.high).ravel()
        if not (np.all(np.isfinite(low)) and np.all(np.isfinite(high))) or np.any(high < low):
            return None
        info = np.iinfo(space.dtype)
        if np.any(low <= info.min) or np.any(high >= info.max):  # unbounded in all but name
            return None
        shape = tuple(int(h - lo + 1) for lo, h in zip(low.tolist(), high.tolist()))
        return Grid(shape, tuple(int(v) for v in low.tolist()), tuple(space.shape), space.dtype)
    if isinstance(space, spaces.MultiDiscrete):
        nvec, start = np.asarray(space.nvec).ravel(), np.asarray(space.start).ravel()
        return Grid(tuple(int(v) for v in nvec), tuple(int(v) for v in start), tuple(space.shape), space.dtype)
    if isinstance(space, spaces.MultiBinary):
        shape = tuple(np.atleast_1d(space.n).tolist())
        d = int(np.prod(shape))
        return Grid((2,) * d, (0,) * d, shape, space.dtype)
    if isinstance(space, spaces.Tuple) and space.spaces and all(isinstance(s, spaces.Discrete) for s in space.spaces):
        return Grid(
            tuple(int(s.n) for s in space.spaces), tuple(int(s.start) for s in space.spaces),
            (len(space.spaces),), np.int64, as_tuple=True,
        )
    return None


def encode_grid(coordinates: Any, shape: Any, low: Any) -> np.ndarray:
    """Row-major indices of coordinates ``[..., d]``: Σ_i (c_i − low_i) Π_{j>i} n_j.

    Raises :class:`WorldError` for coordinates outside the grid.
    """
    c = np.asarray(coordinates, dtype=np.int64)
    shape = tuple(int(v) for v in shape)
    low_arr = np.asarray(low, dtype=np.int64)
    if c.shape[-1:] != (len(shape),):
        raise WorldError(f"grid coordinates must have {len(shape)} entries, got shape {list(c.shape)}")
    offset = c - low_arr
    if np.any(offset < 0) or np.any(offset >= np.asarray(shape)):
        bad = c.reshape(-1, len(shape))[np.any((offset < 0) | (offset >= np.asarray(shape)), axis=-1).ravel()][0]
        raise WorldError(f"grid coordinates {bad.tolist()} are outside low {low_arr.tolist()}, shape {list(shape)}")
    return np.ravel_multi_index(tuple(np.moveaxis(offset, -1, 0)), shape, order="C")


def decode_grid(index: Any, shape: Any, low: Any) -> np.ndarray:
    """Coordinates ``[..., d]`` of row-major indices (the inverse of :func:`encode_grid`)."""
    shape = tuple(int(v) for v in shape)
    idx = np.asarray(index, dtype=np.int64)
    n = int(np.prod(shape))
    if np.any(idx < 0) or np.any(idx >= n):
        raise WorldError(f"grid index outside 0..{n - 1}: {idx[(idx < 0) | (idx >= n)].ravel()[0]}")
    coords = np.stack(np.unravel_index(idx, shape, order="C"), axis=-1)
    return coords + np.asarray(low, dtype=np.int64)


class GridObservation(gymnasium.ObservationWrapper, gymnasium.utils.RecordConstructorArgs):
    """Observe an integer grid as ``Discrete(N)``, the row-major index of the coordinates.

    ## Observation Space
    ``Discrete(N)`` with N = Π ``grid_shape``; observation ``i`` is the cell whose
    coordinates are ``decode(i)`` (see the module docstring for the order).

    ## Attributes
    ``grid_shape`` (cells per coordinate), ``grid_low`` (the first value of each),
    :meth:`encode` and :meth:`decode` between the world's observation and the index.
    Actions, rewards, episode ends, :attr:`reward_space` and :attr:`reward_sources`
    are the world's.
    """

    def __init__(self, env: gymnasium.Env):
        grid = grid_of(env.observation_space)
        if grid is None:
            raise WorldError(f"the observation space {env.observation_space} is not an integer grid")
        if grid.n > MAX_GRID_CELLS:
            raise WorldError(
                f"the observation space {env.observation_space} has {grid.n} cells, more than the "
                f"{MAX_GRID_CELLS} that isreplay reads as one discrete observation"
            )
        gymnasium.utils.RecordConstructorArgs.__init__(self)
        gymnasium.ObservationWrapper.__init__(self, env)
        self._grid = grid
        self.grid_shape: tuple[int, ...] = grid.shape
        self.grid_low: tuple[int, ...] = grid.low
        self._strides = np.array(
            [int(np.prod(grid.shape[i + 1 :])) for i in range(len(grid.shape))], dtype=np.int64
        )
        self._low = np.array(grid.low, dtype=np.int64)
        self.observation_space = spaces.Discrete(grid.n)

    def encode(self, observation: Any) -> int:
        """The index of one observation of the world."""
        c = np.asarray(observation, dtype=np.int64).ravel()
        offset = c - self._low
        if offset.shape != self._low.shape or np.any(offset < 0) or np.any(offset >= np.asarray(self.grid_shape)):
            raise WorldError(f"observation {c.tolist()} is outside the grid (low {list(self.grid_low)}, shape {list(self.grid_shape)})")
        return int(offset @ self._strides)

    def decode(self, index: int) -> Any:
        """The world's observation of an index (its own shape and dtype; a tuple for Tuple spaces)."""
        c = decode_grid(index, self.grid_shape, self.grid_low)
        if self._grid.as_tuple:
            return tuple(int(v) for v in c)
        return c.reshape(self._grid.obs_shape).astype(self._grid.dtype)

    def observation(self, observation: Any) -> int:
        return self.encode(observation)


def grid_info(env: gymnasium.Env) -> dict | None:
    """``{"shape": [...], "low": [...]}`` of a :class:`GridObservation` in ``env``'s wrappers, or None.

    What store.json records beside ``{"type": "discrete", "n": N}`` so that a stored
    index can be decoded with :func:`decode_grid`.
    """
    e = env
    while isinstance(e, gymnasium.Wrapper):
        if isinstance(e, GridObservation):
            return {"shape": list(e.grid_shape), "low": list(e.grid_low)}
        e = e.env
    return None


def wants_grid(env: gymnasium.Env) -> bool:
    """Whether ``env``'s observation space is an integer grid small enough to read as discrete."""
    grid = grid_of(env.observation_space)
    return grid is not None and grid.n <= MAX_GRID_CELLS


__all__ = [
    "GRID_MODES",
    "Grid",
    "GridObservation",
    "MAX_GRID_CELLS",
    "decode_grid",
    "encode_grid",
    "grid_info",
    "grid_of",
    "wants_grid",
]
