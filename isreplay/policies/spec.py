"""Strict reading of policy specs: JSON types, known keys, bounded nesting.

A spec is data from outside (a file, a store), so :meth:`Policy.from_spec` takes only
what JSON itself would give for a valid spec: numbers (never booleans, never strings
that look like numbers) in nested lists of the right depth, the keys its class
knows, and mixtures nested at most :data:`MAX_NESTING` deep. Each problem is a
one-line :class:`PolicyError` naming the key or the element.
"""

from __future__ import annotations

from typing import Any, Iterable

import numpy as np

from isreplay.errors import PolicyError

#: Mixtures may hold mixtures this many levels deep (a spec is data: a depth that
#: would exhaust Python's stack is refused, not followed).
MAX_NESTING = 32

_NUMBER_TYPES = (int, float, np.integer, np.floating)
_BOOL_TYPES = (bool, np.bool_)


def check_keys(spec: dict, kind: str, known: Iterable[str]) -> None:
    """Raise :class:`PolicyError` naming the first key of ``spec`` its class does not know."""
    allowed = {"class", *known}
    for key in spec:
        if key not in allowed:
            names = ", ".join(repr(k) for k in sorted(allowed))
            raise PolicyError(f"{kind} spec has an unknown key {key!r} (a {kind} spec has {names})")


def _describe(x: Any) -> str:
    if isinstance(x, _BOOL_TYPES):
        return f"the boolean {str(bool(x)).lower()}"
    if isinstance(x, str):
        shown = x if len(x) <= 20 else x[:17] + "..."
        return f"the string {shown!r}"
    if x is None:
        return "null"
    if isinstance(x, dict):
        return "an object"
    return f"a {type(x).__name__}"


def _is_number(x: Any) -> bool:
    return isinstance(x, _NUMBER_TYPES) and not isinstance(x, _BOOL_TYPES)


def numeric_array(name: str, value: Any, ndim: int, must: str) -> Any:
    """``value`` itself if every element of its nested lists, down to depth ``ndim``,
    is a number or a list (a NumPy array of numbers counts too); else
    :class:`PolicyError`: ``"{name} must be {must}: {name}[0][1] is the string '0.5',
    not a number"``. Shapes, sums and signs are left to the class's own checks (lists
    deeper than ``ndim`` are a shape error there)."""
    if isinstance(value, np.ndarray):
        if value.dtype.kind in "iuf":
            return value
        value = value.tolist() if value.dtype.kind == "O" else value
    if _plain_numbers(value, ndim):
        return value
    level: list[tuple[Any, tuple[int, ...]]] = [(value, ())]
    for depth in range(ndim + 1):
        nxt = []
        for x, path in level:
            if isinstance(x, (list, tuple)):
                if depth < ndim:
                    nxt.extend((v, path + (i,)) for i, v in enumerate(x))
                continue
            if isinstance(x, np.ndarray) and x.dtype.kind in "iuf":
                continue
            if not _is_number(x):
                where = name + "".join(f"[{i}]" for i in path)
                what = _describe(x)
                raise PolicyError(f"{name} must be {must}: {where} is {what}, not a number")
        level = nxt
    return value


def _plain_numbers(value: Any, ndim: int) -> bool:
    """Fast path of :func:`numeric_array`: only lists, ints and floats (what JSON gives
    for a valid spec), checked a level at a time by the set of types present."""
    level, containers, numbers = [value], {list, tuple}, {int, float}
    for depth in range(ndim + 1):
        types = set(map(type, level))
        if types <= numbers:
            return True
        if not types <= containers | numbers:
            return False
        if depth == ndim:  # lists deeper than ndim: a shape error for the class to name
            return True
        level = [v for x in level if type(x) in containers for v in x]
    return True


def number(name: str, value: Any, must: str = "a number") -> float:
    """``float(value)`` for a JSON number (not a boolean or a string), else :class:`PolicyError`."""
    if not _is_number(value):
        raise PolicyError(f"{name} must be {must}, got {_describe(value)}")
    return float(value)


def nesting_depth(context: dict) -> int:
    """The mixture depth a spec is read at (0 at the top), checked against :data:`MAX_NESTING`."""
    depth = context.get("_depth", 0)
    if depth > MAX_NESTING:
        raise PolicyError(f"mixtures are nested more than {MAX_NESTING} deep")
    return depth
