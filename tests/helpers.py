"""Shared helpers for the tests (not fixtures: plain functions)."""

from __future__ import annotations

import hashlib
import os
from pathlib import Path

import numpy as np

from isreplay.data import Trial
from isreplay.store import SpaceInfo, Store, StoreInfo
from isreplay.worlds import FiniteModel


def discrete_info(n_obs: int = 2, n_act: int = 2, sources=("reward",)) -> StoreInfo:
    return StoreInfo(tuple(sources), SpaceInfo("discrete", n=n_obs), SpaceInfo("discrete", n=n_act))


def random_trials(rng: np.random.Generator, n: int, n_obs: int = 2, n_act: int = 2, k: int = 1, t_max: int = 12) -> list[Trial]:
    out = []
    for _ in range(n):
        t = int(rng.integers(1, t_max + 1))
        out.append(Trial(rng.integers(0, n_obs, t), rng.integers(0, n_act, t), rng.integers(0, 3, (t, k)).astype(float)))
    return out


def tree_digest(path: Path) -> str:
    """A digest of every file name and content under ``path`` (to prove nothing changed)."""
    h = hashlib.sha256()
    for root, dirs, files in sorted(os.walk(path)):
        dirs.sort()
        for f in sorted(files):
            p = Path(root) / f
            h.update(str(p.relative_to(path)).encode())
            h.update(p.read_bytes())
    return h.hexdigest()


def make_store(path: Path, info: StoreInfo | None = None) -> Store:
    return Store.create(path, info or discrete_info())


def random_model(rng: np.random.Generator, S=4, A=3, X=3, K=2, T=6) -> FiniteModel:
    """A small world with stochastic starts, moves and observations, and K sources."""
    return FiniteModel(
        initial=rng.dirichlet(np.ones(S)),
        transitions=rng.dirichlet(np.ones(S), size=(S, A)),
        observations=rng.dirichlet(np.ones(X), size=S),
        rewards=rng.normal(size=(S, A, S, K)),
        horizon=T,
        sources=tuple(f"s{k}" for k in range(K)),
    )
