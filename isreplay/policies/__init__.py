"""Policy classes and the spec registry.

Every class implements the contract of :mod:`isreplay.policies.base`. Specs are JSON
objects with a ``"class"`` key naming one of :data:`POLICY_CLASSES`.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

from isreplay.errors import PolicyError
from isreplay.policies.base import DEFAULT_FLOOR, Constraints, Controller, Policy
from isreplay.policies.boltzmann import BoltzmannPolicy
from isreplay.policies.factored import FactoredPolicy
from isreplay.policies.features import FEATURE_MAPS, FeatureMap, get_feature_map
from isreplay.policies.fsc import FSCPolicy
from isreplay.policies.mixture import MixturePolicy
from isreplay.policies.tabular import TabularPolicy

POLICY_CLASSES: dict[str, type[Policy]] = {
    TabularPolicy.kind: TabularPolicy,
    FactoredPolicy.kind: FactoredPolicy,
    FSCPolicy.kind: FSCPolicy,
    BoltzmannPolicy.kind: BoltzmannPolicy,
    MixturePolicy.kind: MixturePolicy,
}


def register_policy_class(cls: type[Policy]) -> type[Policy]:
    """Add a policy class to the spec registry (usable as a decorator)."""
    POLICY_CLASSES[cls.kind] = cls
    return cls


def policy_from_spec(spec: Any, **context: Any) -> Policy:
    """Build a policy from its JSON spec; :class:`PolicyError` names any problem."""
    if not isinstance(spec, dict):
        raise PolicyError(f"a policy spec must be a JSON object, got {type(spec).__name__}")
    kind = spec.get("class")
    known = ", ".join(sorted(POLICY_CLASSES))
    if kind is not None and not isinstance(kind, str):
        raise PolicyError(f"a policy spec's 'class' must be a string (one of {known}), got {type(kind).__name__}")
    if kind not in POLICY_CLASSES:
        raise PolicyError(f"unknown policy class {kind!r} (known: {known})")
    try:
        return POLICY_CLASSES[kind].from_spec(spec, **context)
    except RecursionError:  # a guard: nesting is bounded (spec.MAX_NESTING) before this
        raise PolicyError("the spec is nested too deeply to read") from None


def _no_duplicate_keys(pairs: list[tuple[str, Any]]) -> dict:
    out: dict = {}
    for k, v in pairs:
        if k in out:
            raise PolicyError(f"key {k!r} appears twice in one object")
        out[k] = v
    return out


def load_policy(path: str | Path, **context: Any) -> Policy:
    """Read a policy spec from a JSON file (UTF-8; strict JSON, no repeated keys)."""
    path = Path(path)
    try:
        raw = path.read_bytes()
    except OSError as e:
        raise PolicyError(f"{path}: cannot read policy file ({e.strerror})") from None
    try:
        text = raw.decode("utf-8")
    except UnicodeDecodeError as e:
        raise PolicyError(f"{path}: not UTF-8 text (byte 0x{raw[e.start]:02x} at offset {e.start})") from None
    try:
        spec = json.loads(text, object_pairs_hook=_no_duplicate_keys)
    except json.JSONDecodeError as e:
        raise PolicyError(f"{path}: not valid JSON ({e.msg} at line {e.lineno})") from None
    except RecursionError:
        raise PolicyError(f"{path}: JSON nested too deeply to read") from None
    except PolicyError as e:
        raise PolicyError(f"{path}: not valid JSON ({e})") from None
    try:
        return policy_from_spec(spec, **context)
    except PolicyError as e:
        raise PolicyError(f"{path}: {e}") from None


def save_policy(policy: Policy, path: str | Path) -> None:
    Path(path).write_text(json.dumps(policy.to_spec(), indent=2) + "\n")


__all__ = [
    "DEFAULT_FLOOR",
    "BoltzmannPolicy",
    "Constraints",
    "Controller",
    "FEATURE_MAPS",
    "FSCPolicy",
    "FactoredPolicy",
    "FeatureMap",
    "MixturePolicy",
    "Policy",
    "POLICY_CLASSES",
    "TabularPolicy",
    "get_feature_map",
    "load_policy",
    "policy_from_spec",
    "register_policy_class",
    "save_policy",
]
