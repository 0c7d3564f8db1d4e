"""Running a policy in a Gymnasium environment to produce trial histories."""

from __future__ import annotations

from pathlib import Path
from typing import Callable, Iterator

import numpy as np

from isreplay.data import Trial
from isreplay.errors import WorldError
from isreplay.policies import Policy


def run_trial(env, policy: Policy, rng: np.random.Generator, seed: int | None = None, max_steps: int = 1_000_000) -> Trial:
    """One trial: reset ``env`` (with ``seed``), act with ``policy`` until the episode ends.

    Vector rewards (MO-Gymnasium convention) are kept per source; a scalar reward
    becomes a one-source vector.
    """
    obs, _ = env.reset(seed=seed)
    state = policy.initial_state(rng)
    observations, actions, rewards = [], [], []
    for _ in range(max_steps):
        action, state = policy.act(state, obs, rng)
        observations.append(obs)
        actions.append(action)
        obs, reward, terminated, truncated, _ = env.step(action)
        rewards.append(np.atleast_1d(np.asarray(reward, dtype=float)))
        if terminated or truncated:
            break
    else:
        raise WorldError(f"episode did not end within {max_steps} steps")
    obs_arr = np.asarray(observations)
    if obs_arr.dtype.kind in "iub":
        obs_arr = obs_arr.astype(np.int64)
    else:
        obs_arr = obs_arr.astype(np.float64)
    return Trial(obs_arr, np.asarray(actions, dtype=np.int64), np.stack(rewards), seed=seed)


def iter_trials(
    env,
    policy: Policy,
    n_trials: int,
    seed: int | None = None,
    progress: Callable[[int], None] | None = None,
) -> Iterator[Trial]:
    """The trials of :func:`run_trials`, one at a time (a caller interrupted part way
    keeps the finished ones)."""
    rng = np.random.default_rng(seed)
    for i in range(n_trials):
        yield run_trial(env, policy, rng, None if seed is None else seed + i)
        if progress is not None:
            progress(i + 1)


def run_trials(
    env,
    policy: Policy,
    n_trials: int,
    seed: int | None = None,
    progress: Callable[[int], None] | None = None,
) -> list[Trial]:
    """``n_trials`` trials; trial ``i`` resets the env with seed ``seed + i`` (if seeded).

    The policy's own randomness comes from a generator seeded with ``seed``, so a
    seeded run is reproducible.
    """
    return list(iter_trials(env, policy, n_trials, seed, progress))


class Interrupted(KeyboardInterrupt):
    """Ctrl-C during a run that appends trials to a store, with what was kept.

    ``kept``: trials this run appended; ``total``: trials the store holds now (``None``
    if it could not be counted). A ``KeyboardInterrupt``, so code that does not know
    it still stops.
    """

    def __init__(self, store: str | Path, kept: int, total: int | None):
        super().__init__(store, kept, total)
        self.store, self.kept, self.total = str(store), int(kept), total

    def kept_message(self) -> str:
        """E.g. ``12 trials from this run are in my-store (40 in all)``."""
        n = f"{self.kept} trial{'' if self.kept == 1 else 's'} from this run {'is' if self.kept == 1 else 'are'}"
        return f"{n} in {self.store}" + ("" if self.total is None else f" ({self.total} in all)")

    def __str__(self) -> str:
        return "interrupted: " + self.kept_message()
