"""The exception hierarchy of isreplay.

The library raises these; the CLI turns each into a one-line message on stderr and
exit status 1 (bad data or specs). Usage errors are the CLI's own and exit with 2.
"""

from __future__ import annotations


class IsReplayError(Exception):
    """Base class of every error isreplay raises on purpose."""


class StoreError(IsReplayError):
    """A trial store is missing, malformed, or inconsistent."""


class PolicyError(IsReplayError):
    """A policy spec or parameter vector is invalid, or does not fit a world."""


class WorldError(IsReplayError):
    """An environment id, its keyword arguments, or its model is unusable."""


class EstimationError(IsReplayError):
    """An estimate cannot be computed from the data given."""
