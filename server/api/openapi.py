"""The app's OpenAPI document, generated from its routes and models.

openapi.yaml at the repository root is the contract; tests/contract/ compares it with what this
function builds, operation by operation and schema by schema. The render and job endpoints read
their body by hand (size limits while streaming), so the scene and job document models are added
to the components here.
"""

from __future__ import annotations

from typing import Any

from fastapi import FastAPI
from fastapi.openapi.utils import get_openapi
from pydantic.json_schema import models_json_schema

from ..jobs.model import JobDocument
from ..render.scene import Scene

TITLE = "isomarch"
DESCRIPTION = (
    "Ray-traces implicit surfaces (metaballs around the vertices of a base mesh) with OpenCL "
    "and answers with OpenEXR frames. The scene document and its conventions are fixed by "
    "FIELD.md; every error has the one Error body."
)


def build_openapi(app: FastAPI) -> dict[str, Any]:
    schema = get_openapi(
        title=TITLE,
        version=app.version,
        description=DESCRIPTION,
        routes=app.routes,
    )
    _, defs = models_json_schema(
        [(Scene, "validation"), (JobDocument, "validation")],
        ref_template="#/components/schemas/{model}",
    )
    components = schema.setdefault("components", {}).setdefault("schemas", {})
    for name, model_schema in defs.get("$defs", {}).items():
        components.setdefault(name, model_schema)
    schema["components"]["schemas"] = dict(sorted(components.items()))
    return schema


def install_openapi(app: FastAPI) -> None:
    def openapi() -> dict[str, Any]:
        if app.openapi_schema is None:
            app.openapi_schema = build_openapi(app)
        return app.openapi_schema

    app.openapi = openapi  # type: ignore[method-assign]
