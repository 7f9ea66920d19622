"""Checks the client's traffic against the coordinator's ``/openapi.json`` (JSON Schema 2020-12
via the ``jsonschema`` package).

The check is strict: every object schema also gets ``unevaluatedProperties: false``, so a
request carrying a field the coordinator does not know (serde would silently ignore it) or an
answer carrying one the schema does not document fails, not only a missing or mistyped field.
"""

from __future__ import annotations

import copy
from typing import Any, Dict

import jsonschema

import opesel

REF = "#/components/schemas/"


def _strict(doc: Dict[str, Any]) -> Dict[str, Any]:
    """A copy of the document whose object schemas refuse undeclared properties.

    A schema used as a member of an ``allOf`` only sees its own properties, so it is left
    open and the ``allOf`` that combines it is closed instead.
    """
    doc = copy.deepcopy(doc)
    schemas = doc["components"]["schemas"]
    in_all_of = set()

    def scan(node):
        if isinstance(node, dict):
            for member in node.get("allOf", []):
                if isinstance(member, dict) and member.get("$ref", "").startswith(REF):
                    in_all_of.add(member["$ref"][len(REF):])
            for v in node.values():
                scan(v)
        elif isinstance(node, list):
            for v in node:
                scan(v)

    scan(schemas)

    def close(node, open_here=False):
        if isinstance(node, dict):
            if "allOf" in node:
                node["unevaluatedProperties"] = False
                for m in node["allOf"]:
                    close(m, open_here=True)
                for k, v in node.items():
                    if k != "allOf":
                        close(v)
                return
            if "properties" in node and not open_here and "additionalProperties" not in node:
                node["unevaluatedProperties"] = False
            for v in node.values():
                close(v)
        elif isinstance(node, list):
            for v in node:
                close(v)

    for name, s in schemas.items():
        close(s, open_here=name in in_all_of)
    return doc


class SchemaCheck:
    """Validates ``opesel.Exchange`` records against one OpenAPI document."""

    def __init__(self, doc: Dict[str, Any]):
        self.doc = doc
        self.strict = _strict(doc)
        self.checked = 0

    def validator(self, schema: Dict[str, Any]):
        root = dict(schema)
        root["components"] = self.strict["components"]
        return jsonschema.Draft202012Validator(root)

    def operation(self, method: str, route: str) -> Dict[str, Any]:
        op = self.doc["paths"].get(route, {}).get(method)
        assert op is not None, f"the client calls {method.upper()} {route}, which /openapi.json does not document"
        return op

    def validate(self, schema: Dict[str, Any], value: Any, what: str) -> None:
        errors = sorted(self.validator(schema).iter_errors(value), key=lambda e: list(e.path))
        if errors:
            e = errors[0]
            where = "/".join(str(p) for p in e.path) or "(top)"
            raise AssertionError(f"{what} drifted from /openapi.json at {where}: {e.message}")

    def check_exchange(self, ex: "opesel.Exchange") -> None:
        op = self.operation(ex.method, ex.route)
        name = f"{ex.method.upper()} {ex.route}"
        if ex.request_json is not None:
            content = op["requestBody"]["content"]
            assert "application/json" in content, f"{name} sends JSON where the schema wants {list(content)}"
            self.validate(content["application/json"]["schema"], ex.request_json, f"the request of {name}")
        if ex.status < 300:
            # A 202 (a simulation run as a job) has a body of its own; a 201 is documented with
            # the 200's body, or alone where the operation never answers 200 (study creation).
            responses = op["responses"]
            content = (responses.get(str(ex.status)) or responses["200"])["content"]
            if "application/json" in content:
                self.validate(content["application/json"]["schema"], ex.response_json, f"the answer to {name}")
        else:
            self.validate({"$ref": REF + "ErrorBody"}, ex.response_json, f"the error answer ({ex.status}) to {name}")
        self.checked += 1
