"""Resolving ``"module:name"`` and ``"path/to/file.py:name"`` references.

World ids (:func:`isreplay.worlds.make_env`) and feature maps
(:func:`isreplay.policies.features.get_feature_map`) may name an object in user code:

* ``"package.module:name"``: ``name`` in an importable module;
* ``"path/to/file.py:name"``: ``name`` in a Python file, loaded as a module with
  :func:`importlib.util.spec_from_file_location`. A relative path is read from the
  current directory. The file is run once per process (again only when it changes).

Loading a reference runs the user's code, exactly as ``import`` does: a store whose
``store.json`` or policy specs name a file runs that file when it is read, so open
stores only from sources you trust, as you would a Python script.
"""

from __future__ import annotations

import hashlib
import importlib
import importlib.util
import os
import sys
from pathlib import Path
from types import ModuleType

from isreplay.errors import IsReplayError

#: Loaded files: (resolved path, mtime in ns) → module.
_FILE_MODULES: dict[tuple[str, int], ModuleType] = {}


def split_reference(ref: str) -> tuple[str, str, bool]:
    """``(module or path, attribute, is_file)`` of ``"left:right"`` (split at the last colon).

    The left part is a file when it ends in ``.py`` or contains a path separator.
    Returns ``("", "", False)`` when ``ref`` has no colon or either side is empty.
    """
    left, colon, right = ref.rpartition(":")
    if not colon or not left or not right:
        return "", "", False
    is_file = left.endswith(".py") or "/" in left or os.sep in left
    return left, right, is_file


def load_file_module(path: str, error: type[IsReplayError]) -> ModuleType:
    """The module made by running the Python file ``path`` (cached per path and mtime).

    Raises ``error`` (an :class:`IsReplayError` subclass) naming the file when it does
    not exist or running it raises.
    """
    p = Path(path).expanduser()
    try:
        resolved = p.resolve(strict=True)
        mtime = resolved.stat().st_mtime_ns
    except OSError as e:
        raise error(f"cannot read {path!r}: {e.strerror or e}") from None
    if not resolved.is_file():
        raise error(f"{path!r} is not a file")
    key = (str(resolved), mtime)
    if key in _FILE_MODULES:
        return _FILE_MODULES[key]
    digest = hashlib.sha1(str(resolved).encode()).hexdigest()[:12]
    name = f"isreplay_user_{resolved.stem.replace('-', '_')}_{digest}"
    spec = importlib.util.spec_from_file_location(name, resolved)
    if spec is None or spec.loader is None:
        raise error(f"cannot load {path!r} as a Python module")
    module = importlib.util.module_from_spec(spec)
    sys.modules[name] = module  # dataclasses and pickling look the module up by name
    try:
        spec.loader.exec_module(module)
    except Exception as e:  # the user's code: any failure becomes one line
        sys.modules.pop(name, None)
        raise error(f"running {path!r} failed: {type(e).__name__}: {e}") from None
    _FILE_MODULES[key] = module
    return module


def load_module(left: str, is_file: bool, error: type[IsReplayError]) -> ModuleType:
    """Import the module ``left`` (or run the file ``left``), raising ``error`` on failure."""
    if is_file:
        return load_file_module(left, error)
    try:
        return importlib.import_module(left)
    except ImportError as e:
        raise error(f"cannot import module {left!r} ({e})") from None
    except Exception as e:  # a module that fails while importing
        raise error(f"importing module {left!r} failed: {type(e).__name__}: {e}") from None


__all__ = ["load_file_module", "load_module", "split_reference"]
