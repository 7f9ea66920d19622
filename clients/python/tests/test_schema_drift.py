"""Drift check: the client's routes and dataclasses against the ``/openapi.json`` a real
coordinator serves. Fails when a field is added, removed, renamed, retyped, made optional or
required, when an enum gains or loses a value, or when a route or its body type changes.
(The traffic of every other test is validated against the same document as it happens.)
"""

from __future__ import annotations

import dataclasses
import typing
from typing import Any, Dict, List, Union, get_args, get_origin

import pytest

import opesel
from opesel import _wire
from opesel.client import ROUTES
from opesel.models import WIRE_CLASSES

from schema_check import REF

PRIMITIVES = {int: "integer", float: "number", bool: "boolean", str: "string"}


def deref(doc, node):
    while isinstance(node, dict) and "$ref" in node:
        node = doc["components"]["schemas"][node["$ref"][len(REF):]]
    return node


def ref_name(node):
    if isinstance(node, dict) and "$ref" in node:
        return node["$ref"][len(REF):]
    return None


def variant_schema(doc, cls) -> Dict[str, Any]:
    """The object schema of one tagged variant: its properties (``allOf`` merged)."""
    union = doc["components"]["schemas"][cls.SCHEMA]
    for member in union["oneOf"]:
        parts = member.get("allOf", [member])
        props, required = {}, []
        for p in parts:
            p = deref(doc, p)
            props.update(p.get("properties", {}))
            required += p.get("required", [])
        if props.get("type", {}).get("enum") == [cls.TYPE]:
            return {"properties": props, "required": required}
    raise AssertionError(f"{cls.SCHEMA} has no variant {cls.TYPE!r}")


def class_schema(doc, cls) -> Dict[str, Any]:
    if hasattr(cls, "TYPE"):
        return variant_schema(doc, cls)
    schemas = doc["components"]["schemas"]
    assert cls.SCHEMA in schemas, f"{cls.__name__}: no schema {cls.SCHEMA} in /openapi.json"
    return schemas[cls.SCHEMA]


def nullable(doc, node) -> bool:
    t = node.get("type")
    if isinstance(t, list) and "null" in t:
        return True
    return any(m.get("type") == "null" for m in node.get("oneOf", []))


def non_null(doc, node):
    """The schema without its null alternative."""
    if isinstance(node.get("type"), list):
        rest = [t for t in node["type"] if t != "null"]
        out = dict(node)
        out["type"] = rest[0] if len(rest) == 1 else rest
        return out
    if "oneOf" in node:
        rest = [m for m in node["oneOf"] if m.get("type") != "null"]
        if len(rest) == 1:
            return rest[0]
    return node


def check_type(doc, hint, node, where: str) -> None:
    """Asserts that the type hint and the property schema describe the same values."""
    if _wire.is_optional(hint):
        assert nullable(doc, node), f"{where}: Optional in the client, not nullable in the schema"
        return check_type(doc, _wire.strip_optional(hint), non_null(doc, node), where)
    assert not nullable(doc, node), f"{where}: nullable in the schema, not Optional in the client"
    variants = _wire.tagged_variants(hint)
    if variants is not None:
        name = ref_name(node)
        assert name and all(v.SCHEMA == name for v in variants), f"{where}: {name} vs {hint}"
        tags = set()
        for m in doc["components"]["schemas"][name]["oneOf"]:
            for p in m.get("allOf", [m]):
                tag = deref(doc, p).get("properties", {}).get("type", {}).get("enum")
                if tag:
                    tags.update(tag)
        assert tags == {v.TYPE for v in variants}, f"{where}: variants {sorted(tags)} vs {[v.TYPE for v in variants]}"
        return
    origin = get_origin(hint)
    target = deref(doc, node)
    if origin is typing.Literal:
        assert set(target.get("enum", [])) == set(get_args(hint)), (
            f"{where}: enum {target.get('enum')} vs {list(get_args(hint))}"
        )
        return
    if origin in (list, List):
        assert target.get("type") == "array", f"{where}: list vs {target.get('type')}"
        return check_type(doc, get_args(hint)[0], target["items"], f"{where}[]")
    if origin in (dict, Dict):
        assert target.get("type") == "object" and "additionalProperties" in target, f"{where}: dict vs {target}"
        key, val = get_args(hint)
        if get_origin(key) is typing.Literal:
            names = deref(doc, target.get("propertyNames", {}))
            assert set(names.get("enum", [])) == set(get_args(key)), f"{where}: keys {names.get('enum')} vs {get_args(key)}"
        else:
            assert "propertyNames" not in target or "enum" not in target["propertyNames"], f"{where}: keys are an enum"
        return check_type(doc, val, target["additionalProperties"], f"{where}{{}}")
    if dataclasses.is_dataclass(hint):
        assert ref_name(node) == hint.SCHEMA, f"{where}: {ref_name(node)} vs {hint.SCHEMA}"
        return
    expected = PRIMITIVES[hint]
    got = target.get("type")
    assert got == expected, f"{where}: {expected} in the client, {got} in the schema"


@pytest.mark.parametrize("cls", WIRE_CLASSES, ids=lambda c: c.__name__)
def test_every_dataclass_matches_its_schema(schema, cls):
    doc = schema.doc
    s = class_schema(doc, cls)
    props = dict(s.get("properties", {}))
    required = set(s.get("required", []))
    if hasattr(cls, "TYPE"):
        props.pop("type")
        required.discard("type")
    fields = {f.name: f for f in dataclasses.fields(cls)}
    assert set(fields) == set(props), (
        f"{cls.__name__}: only in the client {sorted(set(fields) - set(props))}, "
        f"only in the schema {sorted(set(props) - set(fields))}"
    )
    hints = _wire.hints(cls)
    for name, f in fields.items():
        where = f"{cls.__name__}.{name}"
        has_default = f.default is not dataclasses.MISSING or f.default_factory is not dataclasses.MISSING
        if name in required:
            assert not has_default and not _wire.is_optional(hints[name]), f"{where}: required by the schema"
        else:
            assert has_default or _wire.is_optional(hints[name]), f"{where}: optional in the schema but required here"
        check_type(doc, hints[name], props[name], where)


def test_every_route_matches_the_document(schema):
    for method, route, request, response in ROUTES:
        op = schema.operation(method, route)
        where = f"{method.upper()} {route}"
        if request is None:
            assert "requestBody" not in op, f"{where}: the schema expects a body"
        else:
            content = op["requestBody"]["content"]
            if request == "bytes":
                assert "application/octet-stream" in content, where
            else:
                name = request if isinstance(request, str) else request.SCHEMA
                assert ref_name(content["application/json"]["schema"]) == name, where
        # The success body: the 200's, or the 201's where the operation only creates.
        success = op["responses"].get("200") or op["responses"]["201"]
        content = success["content"]
        if response == "bytes":
            assert "application/octet-stream" in content, where
        else:
            name = response if isinstance(response, str) else response.SCHEMA
            assert ref_name(content["application/json"]["schema"]) == name, where


def test_every_schema_a_response_reaches_has_a_class(schema):
    """Nothing in an answer the client parses is left without a dataclass."""
    doc = schema.doc
    # A tagged variant whose fields are their own component (FqiGrid) is named by its class.
    named = {c.SCHEMA for c in WIRE_CLASSES} | {c.__name__ for c in WIRE_CLASSES}
    plain = {"ArtifactHash", "StudyId", "Convention", "Approximator", "Estimator", "Stage1", "Stage2", "BehaviorSource",
             "GateRule", "SelectionRule", "UncertaintyMethod",
             "StudyState", "Stage", "JobState", "JobKind", "JobId", "SimulationId", "SimulationState"}
    seen, todo = set(), [r[3].SCHEMA for r in ROUTES if not isinstance(r[3], str)] + ["ErrorBody"]
    while todo:
        name = todo.pop()
        if name in seen:
            continue
        seen.add(name)

        def walk(node):
            if isinstance(node, dict):
                if ref_name(node):
                    todo.append(ref_name(node))
                for v in node.values():
                    walk(v)
            elif isinstance(node, list):
                for v in node:
                    walk(v)

        walk(doc["components"]["schemas"][name])
    missing = sorted(seen - named - plain)
    assert not missing, f"schemas reached by responses without a client class: {missing}"


def test_the_check_fails_on_drift(schema):
    """The traffic check is not vacuous: a renamed, an extra and a mistyped field all fail."""
    spec = {
        "training_dataset": "0" * 64,
        "validation_dataset": "0" * 64,
        "candidates": {"type": "fqi_grid", "iterations": 2, "snapshots": [0, 1]},
        "selection": {"stage1": "wis", "stage2": "fqe", "alpha": 1},
    }
    ok = opesel.Exchange("post", "/v1/studies", spec, 400, {"error": {"code": "invalid_input", "message": "m"}})
    schema.check_exchange(ok)
    bad_requests = [
        {**spec, "selection": {"stage_1": "wis", "stage2": "fqe", "alpha": 1}},
        {**spec, "behaviour": "logged"},
        {**spec, "candidates": {"type": "fqi_grid", "iterations": 2, "snapshots": [0, 1], "layer": [1]}},
        {**spec, "seed": -1},
        {**spec, "selection": {"stage1": "dr", "stage2": "fqe", "alpha": 1}},
    ]
    for body in bad_requests:
        with pytest.raises(AssertionError, match="drifted"):
            schema.check_exchange(opesel.Exchange("post", "/v1/studies", body, 400, ok.response_json))
    with pytest.raises(AssertionError, match="does not document"):
        schema.check_exchange(opesel.Exchange("get", "/v1/policies", None, 200, {}))


def test_union_hints_are_tagged_unions():
    """Every Union in the models is Optional or a tagged union the codec can dispatch."""
    for cls in WIRE_CLASSES:
        for name, hint in _wire.hints(cls).items():
            h = _wire.strip_optional(hint)
            if get_origin(h) is Union:
                assert _wire.tagged_variants(h) is not None, f"{cls.__name__}.{name}"
