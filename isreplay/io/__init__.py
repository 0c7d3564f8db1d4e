"""Logs from other systems into a store, and stores out again.

* :func:`import_steps`: a long-format step log (CSV or Parquet, one row per step;
  RLlib's column names by default, :class:`StepColumns` maps others).
* :func:`import_minari`: a Minari dataset (``pip install 'isreplay[minari]'``).
* :func:`export_steps`, :func:`export_minari`: a store written back in those forms,
  with its description and behaviour specs, so that a store round-trips.

Every import checks everything before writing anything (the store is not created
from a log that fails); ``skip_bad=True`` leaves the bad episodes out and lists them.
"""

from __future__ import annotations

from pathlib import Path
from typing import Sequence

from isreplay.io.log import Behaviour, StepLog, choose_info, parse_behaviour, write_log
from isreplay.io.steps import StepColumns, export_steps, read_steps


def import_steps(
    log: str | Path,
    store: str | Path,
    columns: StepColumns = StepColumns(),
    behaviour: Sequence[str] = (),
    world: str | None = None,
    env_kwargs: dict | None = None,
    skip_bad: bool = False,
) -> dict:
    """Import a long-format step log into ``store``; returns counts (see :func:`write_log`).

    ``behaviour``: ``--behaviour-policy`` values, ``SPEC`` (a JSON file, every episode)
    or ``ID=SPEC`` (the episodes of one behaviour id). The store's world and spaces come
    from the log (an isreplay export), else ``world``, else an existing store, else the
    observed ranges.
    """
    steps = read_steps(log, columns)
    info = choose_info(steps, Path(store), world, env_kwargs)
    return write_log(steps, store, parse_behaviour(behaviour, info.default_features), info, skip_bad)


def import_minari(
    dataset: str,
    store: str | Path,
    behaviour: Sequence[str] = (),
    propensity_info: str | None = None,
    world: str | None = None,
    env_kwargs: dict | None = None,
    skip_bad: bool = False,
) -> dict:
    """Import a Minari dataset (an id or a local path) into ``store``."""
    from isreplay.io.minari import read_minari

    steps = read_minari(dataset, propensity_info)
    info = choose_info(steps, Path(store), world, env_kwargs)
    return write_log(steps, store, parse_behaviour(behaviour, info.default_features), info, skip_bad)


def export_minari(store: str | Path, out: str) -> dict:
    """Write a store as a Minari dataset (an id, or a local path)."""
    from isreplay.io.minari import export_minari as _export

    return _export(store, out)


__all__ = [
    "Behaviour", "StepColumns", "StepLog", "export_minari", "export_steps", "import_minari", "import_steps",
    "parse_behaviour", "read_steps",
]
