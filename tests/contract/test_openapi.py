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
