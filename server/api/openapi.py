"""The app's OpenAPI document, generated from its routes and models.

openapi.yaml at the repository root is the contract; tests/contract/ compares it with what this
function builds, operation by operation and schema by schema. The render and job endpoints read
their body by hand (size limits while streaming), so the scene and job document models are added
to the components here.

Some rules live in the models' validators, which pydantic cannot export: :func:`_validator_rules`
writes each into the schema, as a JSON Schema construct where one can say it (a job needs
``frames`` or ``animate``: ``anyOf`` of ``required``; a track's path: an ``enum`` of the scene's
members) and in the
descriptions where none can (a camera's ``look_at`` differs from its ``position``).
tests/contract/test_openapi.py checks each construct against the models on examples, so that
the two cannot drift apart unseen.
"""

from __future__ import annotations

import typing
from typing import Any

from fastapi import FastAPI
from fastapi.openapi.utils import get_openapi
from pydantic import BaseModel
from pydantic.json_schema import models_json_schema

from ..jobs.model import JobDocument
from ..render.scene import MAX_COORD, Scene

TITLE = "isomarch"
DESCRIPTION = (
    "Ray-traces implicit surfaces (metaballs around the vertices of a base mesh) with OpenCL "
    "and answers with OpenEXR frames. The scene document and its conventions are fixed by "
    "FIELD.md; every error has the one Error body."
)


def scene_members(model: type[BaseModel] = Scene, prefix: str = "") -> list[str]:
    """Every JSON pointer to a member of the scene model ('/camera', '/camera/position', ...,
    '/field/noise/offset'): what model.Track's validator takes as a path, and nothing else."""
    out: list[str] = []
    for name, info in model.model_fields.items():
        pointer = f"{prefix}/{name}"
        out.append(pointer)
        options = typing.get_args(info.annotation) or (info.annotation,)
        nested = [t for t in options if isinstance(t, type) and issubclass(t, BaseModel)]
        if nested:
            out += scene_members(nested[0], pointer)
    return out


#: The largest float64: a track's integer ends beyond it overflow (model._finite_numbers)
FLOAT_MAX = 1.7976931348623157e308

#: GET /v1/jobs/{job_id}/frames: the Accept rule, which no parameter can state (OpenAPI ignores
#: an Accept header parameter)
STREAM_ACCEPT = (
    "Served only to a request whose Accept header allows multipart/mixed (with q > 0, e.g. "
    "'Accept: multipart/mixed'); any other Accept, or none, is answered 406 not_acceptable, "
    "field 'Accept'. Each frame alone is at the job's frames[].href (image/x-exr)."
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
    _validator_rules(components)
    _parameters_without_null(schema)
    _multipart_parts(schema)
    _stream_accept(schema)
    schema["components"]["schemas"] = dict(sorted(components.items()))
    return schema


def _describe(node: dict[str, Any], text: str) -> None:
    """Appends ``text`` to ``node``'s description."""
    old = node.get("description")
    node["description"] = f"{old.rstrip()}\n\n{text}" if old else text


def _bounded_vec3(node: dict[str, Any]) -> None:
    """A Vec3's items within +-MAX_COORD (render.scene._check_vec, Mesh._vertices_in_range)."""
    for item in node.get("prefixItems", []):
        item.update(minimum=-MAX_COORD, maximum=MAX_COORD)


def _validator_rules(components: dict[str, Any]) -> None:
    """The rules of the models' validators, written into their schemas (see the module)."""
    # JobDocument._some_frames
    job = components["JobDocument"]
    job["anyOf"] = [
        {"required": ["frames"], "properties": {"frames": {"type": "array"}}},
        {"required": ["animate"], "properties": {"animate": {"type": "object"}}},
    ]
    frames = job["properties"]["frames"]
    for option in frames["anyOf"]:
        if option.get("type") == "array":
            option["minItems"] = 1
    _describe(
        job,
        "A job has 'frames' (at least one patch), 'animate', or both; with both, 'frames' has "
        "animate.count patches (422 validation_error otherwise).",
    )

    # Track: Track._pointer, Track._finite, Track._shapes
    components["TrackValue"] = {
        "title": "TrackValue",
        "description": "A track's end: a finite number, or an array of track ends (a vector, "
        "a list of vectors).",
        "anyOf": [
            {"type": "number", "minimum": -FLOAT_MAX, "maximum": FLOAT_MAX},
            {"type": "array", "items": {"$ref": "#/components/schemas/TrackValue"}},
        ],
    }
    track = components["Track"]
    path = track["properties"]["path"]
    path["enum"] = scene_members()
    _describe(path, "A JSON pointer (RFC 6901) to a member of the scene, never into a value "
              "(the track's patch sets the member whole).")
    for end in ("from", "to"):
        track["properties"][end] = {
            "$ref": "#/components/schemas/TrackValue",
            "description": track["properties"][end].get("description", ""),
        }
    _describe(
        track,
        "'from' and 'to' have the same shape (two numbers, or arrays of the same lengths), "
        "and the scene member at 'path' takes that shape (422 validation_error otherwise, "
        "naming the frame).",
    )

    # Camera._geometry
    camera = components["Camera"]
    props = camera["properties"]
    _bounded_vec3(props["position"])
    _bounded_vec3(props["look_at"])
    _describe(props["position"], f"The eye, world units; each |coordinate| <= {MAX_COORD:g}.")
    _describe(
        props["look_at"],
        f"The point looked at; must differ from position. Each |coordinate| <= {MAX_COORD:g}.",
    )
    _describe(props["up"], "Not zero, and not parallel to look_at - position.")
    _describe(props["far"], "Greater than near, when given.")
    _describe(
        camera,
        "Rules across fields (422 validation_error, field 'camera'): look_at != position; up "
        "is not zero and not parallel to the view direction look_at - position; far > near.",
    )

    # Mesh._vertices_in_range, Mesh._per_vertex_lengths
    mesh = components["Mesh"]
    _bounded_vec3(mesh["properties"]["vertices"]["items"])
    _describe(
        mesh,
        f"Each vertex coordinate |x| <= {MAX_COORD:g}; a radius or strength list has one value "
        "per vertex (422 validation_error, field 'mesh', otherwise).",
    )


def _parameters_without_null(schema: dict[str, Any]) -> None:
    """A header or query parameter is absent or a string on the wire, never JSON null:
    ``int | None`` parameters are written as their non-null type (FastAPI writes
    ``anyOf: [T, null]``, which would promise that the text 'null' is accepted)."""
    for item in schema.get("paths", {}).values():
        for op in item.values():
            for param in op.get("parameters", []) if isinstance(op, dict) else []:
                s = param.get("schema", {})
                options = s.get("anyOf")
                if param.get("in") not in ("header", "query") or not options:
                    continue
                rest = [o for o in options if o.get("type") != "null"]
                if len(rest) == 1 and len(rest) < len(options):
                    del s["anyOf"]
                    s.update(rest[0])


def _multipart_parts(schema: dict[str, Any]) -> None:
    """A multipart body has the parts its schema names and no other (uploads.py refuses an
    unknown part with a 422)."""
    for item in schema.get("paths", {}).values():
        for op in item.values():
            content = op.get("requestBody", {}).get("content", {}) if isinstance(op, dict) else {}
            form = content.get("multipart/form-data", {}).get("schema")
            if isinstance(form, dict) and "properties" in form:
                form["additionalProperties"] = False


def _stream_accept(schema: dict[str, Any]) -> None:
    op = schema["paths"]["/v1/jobs/{job_id}/frames"]["get"]
    _describe(op, STREAM_ACCEPT)


def install_openapi(app: FastAPI) -> None:
    def openapi() -> dict[str, Any]:
        if app.openapi_schema is None:
            app.openapi_schema = build_openapi(app)
        return app.openapi_schema

    app.openapi = openapi  # type: ignore[method-assign]
