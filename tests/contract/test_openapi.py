"""openapi.yaml is the contract: it validates as OpenAPI, and the app serves exactly it.

The diff runs operation by operation and schema by schema, so a failure names the one operation
or model that drifted; change openapi.yaml and the code together.
"""

from __future__ import annotations

import json
from typing import Any

import pytest
import yaml
from isomarch.server.app import create_app
from isomarch.server.settings import Settings
from openapi_spec_validator import validate

from .conftest import SPEC_PATH

METHODS = ("get", "put", "post", "delete", "patch", "head", "options", "trace")


def _plain(obj: Any) -> Any:
    """One representation for both sides (tuples, int/float keys, YAML scalars)."""
    return json.loads(json.dumps(obj, sort_keys=True))


@pytest.fixture(scope="module")
def generated(tmp_path_factory: pytest.TempPathFactory) -> dict[str, Any]:
    # A stand-in renderer: building the schema touches no device (and no job store is opened
    # before the lifespan; the data dir is a scratch one all the same).
    settings = Settings(warmup=False, data_dir=tmp_path_factory.mktemp("data"))
    app = create_app(settings, renderers=[object()])  # type: ignore[list-item]
    return _plain(app.openapi())


@pytest.fixture(scope="module")
def spec_plain() -> dict[str, Any]:
    return _plain(yaml.safe_load(SPEC_PATH.read_text()))


def _operations(doc: dict[str, Any]) -> dict[str, dict[str, Any]]:
    return {
        f"{method.upper()} {path}": op
        for path, item in doc.get("paths", {}).items()
        for method, op in item.items()
        if method in METHODS
    }


_SPEC = yaml.safe_load(SPEC_PATH.read_text())
SPEC_OPERATIONS = sorted(_operations(_SPEC))
SPEC_SCHEMAS = sorted(_SPEC.get("components", {}).get("schemas", {}))


def test_committed_file_is_the_export() -> None:
    """One source: openapi.yaml is exactly what `make openapi` writes from the app."""
    from isomarch.server.cli import openapi_text

    assert SPEC_PATH.read_text() == openapi_text(), "openapi.yaml is stale: run `make openapi`"


def test_spec_is_valid_openapi() -> None:
    validate(yaml.safe_load(SPEC_PATH.read_text()))


def test_header_matches(spec_plain: dict[str, Any], generated: dict[str, Any]) -> None:
    assert spec_plain["openapi"] == generated["openapi"]
    assert spec_plain["info"] == generated["info"]
    assert spec_plain["components"].get("securitySchemes") == generated["components"].get(
        "securitySchemes"
    )


def test_same_operations(spec_plain: dict[str, Any], generated: dict[str, Any]) -> None:
    assert sorted(_operations(spec_plain)) == sorted(_operations(generated))


@pytest.mark.parametrize("operation", SPEC_OPERATIONS)
def test_operation_matches(
    operation: str, spec_plain: dict[str, Any], generated: dict[str, Any]
) -> None:
    assert _operations(generated).get(operation) == _operations(spec_plain)[operation]


def test_same_schemas(spec_plain: dict[str, Any], generated: dict[str, Any]) -> None:
    assert sorted(spec_plain["components"]["schemas"]) == sorted(
        generated["components"]["schemas"]
    )


@pytest.mark.parametrize("name", SPEC_SCHEMAS)
def test_schema_matches(name: str, spec_plain: dict[str, Any], generated: dict[str, Any]) -> None:
    assert generated["components"]["schemas"].get(name) == spec_plain["components"]["schemas"][name]


def test_operation_ids_are_verb_first(spec_plain: dict[str, Any]) -> None:
    verbs = (
        "render", "check", "fetch", "list", "submit", "cancel", "retry", "delete", "update",
        "stream",
    )
    for name, op in _operations(spec_plain).items():
        assert op["operationId"].startswith(verbs), name


def test_every_error_response_uses_the_error_schema(spec_plain: dict[str, Any]) -> None:
    for name, op in _operations(spec_plain).items():
        assert "500" in op["responses"], name
        for code, resp in op["responses"].items():
            if code.startswith(("4", "5")):
                schema = resp["content"]["application/json"]["schema"]
                assert schema == {"$ref": "#/components/schemas/Error"}, (name, code)


# -- the rules of the models' validators, as openapi.py writes them into the spec
def _spec_accepts(spec: dict[str, Any], name: str, instance: Any) -> bool:
    from jsonschema import Draft202012Validator

    root = {"$ref": f"#/components/schemas/{name}", "components": spec["components"]}
    return Draft202012Validator(root).is_valid(instance)


def _model_accepts(model: Any, instance: Any) -> bool:
    from pydantic import ValidationError

    try:
        model.model_validate(instance)
    except ValidationError:
        return False
    return True


_SCENE = {
    "mesh": {"vertices": [[0, 0, 0]], "radius": 1},
    "field": {"falloff": "soft", "threshold": 0.3},
    "camera": {"position": [0, 0, 4], "look_at": [0, 0, 0], "fov_y_deg": 40, "width": 8,
               "height": 6},
}


def _track(**changes: Any) -> dict[str, Any]:
    return {"path": "/camera/position", "from": [0, 0, 4], "to": [1, 0, 4], **changes}


def _job(**fields: Any) -> dict[str, Any]:
    return {"scene": _SCENE, **fields}


def _camera(**changes: Any) -> dict[str, Any]:
    return {**_SCENE["camera"], **changes}


#: (schema, instance): the spec and the model agree on each (accepted or refused)
AGREEING: list[tuple[str, Any]] = [
    ("JobDocument", _job()),
    ("JobDocument", _job(frames=None)),
    ("JobDocument", _job(frames=None, animate=None)),
    ("JobDocument", _job(frames=[])),
    ("JobDocument", _job(frames=[{}])),
    ("JobDocument", _job(animate={"count": 2})),
    ("JobDocument", _job(frames=None, animate={"count": 2})),
    ("JobDocument", _job(frames=[{}], animate=None)),
    ("Track", _track()),
    ("Track", _track(path="")),
    ("Track", _track(path="/")),
    ("Track", _track(path="camera/position")),
    ("Track", _track(path="//")),
    ("Track", _track(path="/camera/postion")),
    ("Track", _track(path="/camera/position/0")),
    ("Track", _track(path="/camera/position/")),
    ("Track", _track(path="/camera" * 17)),
    ("Track", _track(path="/field/noise/offset")),
    ("Track", _track(path="/render/grid/resolution", **{"from": 16, "to": 32})),
    ("Track", _track(path="/mesh/radius", **{"from": 0.5, "to": 1})),
    ("Track", _track(**{"from": 1, "to": 2.5})),
    ("Track", _track(**{"from": [[0, 1], [2, 3]], "to": [[1, 1], [2, 2]]})),
    ("Track", _track(**{"from": None, "to": None})),
    ("Track", _track(**{"from": {}, "to": {}})),
    ("Track", _track(**{"from": "a", "to": "b"})),
    ("Track", _track(**{"from": True, "to": False})),
    ("Track", _track(**{"from": [1, "a"], "to": [1, "b"]})),
    ("Track", _track(**{"from": 10**400, "to": 1})),
    ("Track", _track(**{"from": -(10**309), "to": 1})),
    ("Camera", _camera()),
    ("Camera", _camera(position=[0, 0, 1e8])),
    ("Camera", _camera(position=[0, 0, 1.5e8])),
    ("Camera", _camera(look_at=[-2e8, 0, 0])),
    ("Mesh", {"vertices": [[1e8, 0, 0]], "radius": 1}),
    ("Mesh", {"vertices": [[0, -1.1e8, 0]], "radius": 1}),
]

#: (schema, instance, words): rules JSON Schema cannot state (across fields): the spec accepts
#: the instance, the model refuses it, and the schema's description says the rule
DESCRIBED: list[tuple[str, Any, str]] = [
    ("Camera", _camera(look_at=[0, 0, 4]), "look_at != position"),
    ("Camera", _camera(up=[0, 0, 1]), "not parallel to the view direction"),
    ("Camera", _camera(up=[0, 0, 0]), "up is not zero"),
    ("Camera", _camera(near=2, far=1), "far > near"),
    ("Track", _track(to=[1, 0]), "the same shape"),
    ("JobDocument", _job(frames=[{}], animate={"count": 2}), "animate.count patches"),
    ("Mesh", {"vertices": [[0, 0, 0]], "radius": [1, 2]}, "one value per vertex"),
]


def _model(name: str) -> Any:
    from isomarch.server.jobs import model
    from isomarch.server.render import scene

    return getattr(model, name, None) or getattr(scene, name)


@pytest.mark.parametrize(("name", "instance"), AGREEING)
def test_the_spec_states_the_model_validators(name: str, instance: Any) -> None:
    """openapi.py writes the validators' rules into the spec (anyOf required, a pattern,
    bounds): on each example the spec accepts what the model accepts, and only that."""
    assert _spec_accepts(_SPEC, name, instance) == _model_accepts(_model(name), instance)


@pytest.mark.parametrize(("name", "instance", "words"), DESCRIBED)
def test_the_spec_describes_the_rules_it_cannot_state(
    name: str, instance: Any, words: str
) -> None:
    assert _spec_accepts(_SPEC, name, instance) and not _model_accepts(_model(name), instance)
    assert words in _SPEC["components"]["schemas"][name]["description"]


def test_the_frames_stream_says_it_needs_its_accept() -> None:
    op = _SPEC["paths"]["/v1/jobs/{job_id}/frames"]["get"]
    assert "Accept" in op["description"] and "406" in op["description"]
    assert list(op["responses"]["200"]["content"]) == ["multipart/mixed"]
    assert "multipart/mixed" in op["responses"]["406"]["description"]


def test_no_header_or_query_parameter_promises_null() -> None:
    """On the wire a parameter is absent or text: 'null' is no value the server takes."""
    for name, op in _operations(_SPEC).items():
        for p in op.get("parameters", []):
            options = p["schema"].get("anyOf", [])
            assert {"type": "null"} not in options, (name, p["name"])
