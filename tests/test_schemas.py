"""schemas/ documents exactly what the code writes."""

from __future__ import annotations

import json
from pathlib import Path

import pyarrow as pa

from isreplay.store import POLICY_SCHEMA, SCHEMA_VERSION, SpaceInfo, StoreInfo, trial_schema

SCHEMAS = Path(__file__).resolve().parents[1] / "schemas" / f"v{SCHEMA_VERSION}"


def _doc_columns(name: str, sources: list[str]) -> list[tuple[str, str, bool]]:
    doc = json.loads((SCHEMAS / name).read_text())
    assert doc["schema_version"] == SCHEMA_VERSION
    out = []
    for c in doc["columns"]:
        names = [c["name"].replace("<source>", s) for s in sources] if "<source>" in c["name"] else [c["name"]]
        out += [(n, c["type"], c["nullable"]) for n in names]
    return out


def _type_str(t: pa.DataType) -> str:
    """Arrow types written as the schema documents them: list<int64>, fixed_size_list<double>[2]."""
    if pa.types.is_fixed_size_list(t):
        return f"fixed_size_list<{_type_str(t.value_type)}>[{t.list_size}]"
    if pa.types.is_list(t):
        return f"list<{_type_str(t.value_type)}>"
    return str(t)


def test_trial_columns_match_the_documented_schema():
    for obs in (SpaceInfo("discrete", n=2), SpaceInfo("box", shape=(2,), low=(0, 0), high=(1, 1))):
        schema = trial_schema(StoreInfo(("goal", "collisions"), obs, SpaceInfo("discrete", n=3)))
        documented = _doc_columns("trials.columns.json", ["goal", "collisions"])
        assert [f.name for f in schema] == [n for n, _, _ in documented]
        for f, (name, typ, nullable) in zip(schema, documented):
            assert f.nullable == nullable, name
            allowed = [alt.split(" (")[0].replace("[d]", "[2]") for alt in typ.split(" | ")]
            assert _type_str(f.type) in allowed, (name, _type_str(f.type), allowed)


def test_policy_columns_match_the_documented_schema():
    documented = _doc_columns("policies.columns.json", [])
    assert [(f.name, f.nullable) for f in POLICY_SCHEMA] == [(n, nl) for n, _, nl in documented]
    for f, (_, typ, _) in zip(POLICY_SCHEMA, documented):
        assert _type_str(f.type) == typ


def test_store_json_has_the_documented_keys(tmp_path):
    schema = json.loads((SCHEMAS / "store.schema.json").read_text())
    info = StoreInfo(("reward",), SpaceInfo("discrete", n=2), SpaceInfo("discrete", n=2), world_id="isreplay/LeftRight-v0")
    d = info.to_json()
    assert set(schema["required"]) <= set(d) and set(d) <= set(schema["properties"])
    assert d["format"] == schema["properties"]["format"]["const"]
