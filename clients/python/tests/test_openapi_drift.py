"""The client's request fields are the OpenAPI document's: this fails when they drift apart.

It reads the committed ``openapi.json`` at the repository root (no daemon needed) and the
document the daemon under test serves; both must agree with ``r3dcgi._request``.
"""

from __future__ import annotations

import json
import types
import typing
from typing import Any, Literal, get_args, get_origin, get_type_hints

import pytest

import r3dcgi
from conftest import REPO_ROOT, Daemon
from r3dcgi import _request

COMMITTED = REPO_ROOT / "openapi.json"


@pytest.fixture(params=["committed", "served"])
def document(request: pytest.FixtureRequest) -> dict[str, Any]:
    if request.param == "committed":
        if not COMMITTED.is_file():
            pytest.skip(f"no {COMMITTED}")
        return json.loads(COMMITTED.read_text())
    daemon: Daemon = request.getfixturevalue("daemon")
    with daemon.client() as c:
        return c.openapi()


def schemas(doc: dict[str, Any]) -> dict[str, Any]:
    return doc["components"]["schemas"]


def resolve(doc: dict[str, Any], schema: dict[str, Any]) -> dict[str, Any]:
    ref = schema.get("$ref")
    if ref:
        return schemas(doc)[ref.rsplit("/", 1)[1]]
    return schema


def json_types(doc: dict[str, Any], schema: dict[str, Any]) -> set[str]:
    """The JSON types a property's schema admits (``number`` admits integers too)."""
    schema = resolve(doc, schema)
    if "enum" in schema and "type" not in schema:
        return {"string"}
    if "oneOf" in schema:
        return set().union(*(json_types(doc, s) for s in schema["oneOf"]))
    kinds = schema.get("type")
    return set(kinds) if isinstance(kinds, list) else {kinds}


def python_json_types(hint: Any) -> set[str]:
    """The JSON types a TypedDict field's annotation admits."""
    origin = get_origin(hint)
    if origin in (typing.Union, types.UnionType):
        return set().union(*(python_json_types(a) for a in get_args(hint)))
    if origin is Literal:
        return {"string"}
    if origin is list:
        return {"array"}
    if origin is dict or hint is dict:
        return {"object"}
    if typing.is_typeddict(hint):
        return {"object"}
    return {
        type(None): {"null"},
        bool: {"boolean"},
        int: {"integer"},
        float: {"number"},
        str: {"string"},
    }[hint]


def check_fields(doc: dict[str, Any], schema: dict[str, Any], typed: type, where: str) -> None:
    hints = get_type_hints(typed)
    served = schema["properties"]
    assert set(hints) == set(served), (
        f"{where}: the client lacks {sorted(set(served) - set(hints))}, "
        f"the document lacks {sorted(set(hints) - set(served))}"
    )
    for name, hint in hints.items():
        mine = python_json_types(hint)
        theirs = json_types(doc, served[name])
        if "number" in theirs:
            theirs = theirs | {"integer"}  # a Python int is a fine JSON number
            mine = mine | {"integer"}
        if mine == {"object"} | ({"null"} & mine) and "oneOf" in resolve(doc, served[name]):
            continue  # the layout: a oneOf of objects, checked kind by kind below
        assert mine == theirs, f"{where}.{name}: client {sorted(mine)}, document {sorted(theirs)}"


def test_run_request_fields(document: dict[str, Any]) -> None:
    schema = schemas(document)["RunRequest"]
    assert schema.get("additionalProperties") is False
    check_fields(document, schema, _request.RunRequest, "RunRequest")
    assert set(schema["required"]) == {"layout"}
    assert r3dcgi.RUN_REQUEST_FIELDS == set(schema["properties"])


def test_layout_kinds_and_fields(document: dict[str, Any]) -> None:
    variants = schemas(document)["LayoutSpec"]["oneOf"]
    by_kind = {v["properties"]["kind"]["enum"][0]: v for v in variants}
    assert set(by_kind) == set(_request.LAYOUT_FIELDS)
    typed = {"retina": _request.RetinaLayout, "cartesian": _request.CartesianLayout}
    for kind, variant in by_kind.items():
        check_fields(document, variant, typed[kind], f"LayoutSpec[{kind}]")


def test_enums(document: dict[str, Any]) -> None:
    s = schemas(document)
    assert tuple(s["Method"]["enum"]) == r3dcgi.METHODS
    assert tuple(s["PatternFamily"]["enum"]) == r3dcgi.PATTERN_FAMILIES
    assert tuple(s["RunState"]["enum"]) == r3dcgi.RUN_STATES
    assert set(s["ResultFile"]["enum"]) == set(r3dcgi.RESULT_FILES)


def test_start_run_keywords_are_request_fields() -> None:
    import inspect

    params = inspect.signature(r3dcgi.Client.start_run).parameters
    named = {n for n, p in params.items() if p.kind is p.KEYWORD_ONLY} - {"idempotency_key"}
    assert named <= r3dcgi.RUN_REQUEST_FIELDS
    assert "layout" in params


def test_the_check_sees_a_drift() -> None:
    # A document with a renamed field must fail the comparison, or the test above proves nothing.
    doc = json.loads(COMMITTED.read_text()) if COMMITTED.is_file() else pytest.skip("no document")
    props = schemas(doc)["RunRequest"]["properties"]
    props["sampling_ratio_x"] = props.pop("sampling_ratio")
    with pytest.raises(AssertionError, match="sampling_ratio"):
        check_fields(doc, schemas(doc)["RunRequest"], _request.RunRequest, "RunRequest")
    doc = json.loads(COMMITTED.read_text())
    schemas(doc)["RunRequest"]["properties"]["seed"]["type"] = "string"
    with pytest.raises(AssertionError, match="seed"):
        check_fields(doc, schemas(doc)["RunRequest"], _request.RunRequest, "RunRequest")
