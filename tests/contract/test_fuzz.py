"""Schemathesis against openapi.yaml and the real app (real renderer on PoCL).

Two runs, both with the API tests' small limits, so that every scene the fuzzer gets accepted
renders in milliseconds:

- ``test_api_matches_its_contract`` (``make test``): few examples per operation and the checks
  of the responses themselves. It must find no 5xx (a 504 for a render over its budget is
  documented, so it is allowed) and no response that the spec does not describe.
- ``test_api_under_every_check`` (``make test-slow``, issue 13): at least 100 examples per
  operation and every check schemathesis has (its default set: also valid data accepted,
  invalid data refused, a wrong method, a missing header, auth that is not ignored). No 5xx at
  all, and no violation: valid data may be refused only for a rule no schema can state
  (BEYOND_THE_SCHEMA, the service's limits) or a violation known and not fixed yet
  (KNOWN_VIOLATIONS), each counted and printed (``-s``): 4,623 cases over 19 operations in
  50 s here.
"""

from __future__ import annotations

import json
from collections import Counter
from collections.abc import Callable, Iterator
from dataclasses import dataclass
from typing import Any

import numpy as np
import pytest
import schemathesis
from hypothesis import HealthCheck, settings
from isomarch.server.app import create_app
from isomarch.server.render.engine import Renderer
from schemathesis.checks import not_a_server_error
from schemathesis.openapi.checks import RejectedPositiveData
from schemathesis.python import asgi
from schemathesis.specs.openapi.checks import (
    content_type_conformance,
    negative_data_rejection,
    positive_data_acceptance,
    response_headers_conformance,
    response_schema_conformance,
    status_code_conformance,
)

from tests.api.helpers import SCENE, api_settings, obj_bytes, served_in_thread

from .conftest import SPEC_PATH

schema = schemathesis.openapi.from_path(SPEC_PATH)

#: The app under test has a token, so that the spec's security requirement is exercised too.
TOKEN = "fuzz-token-0123456789"


@schema.auth()
class BearerToken:
    def get(self, case: schemathesis.Case, ctx: Any) -> str:
        return TOKEN

    def set(self, case: schemathesis.Case, data: str, ctx: Any) -> None:
        case.headers = {**(case.headers or {}), "Authorization": f"Bearer {data}"}

CHECKS = [
    not_a_server_error,
    status_code_conformance,
    content_type_conformance,
    response_headers_conformance,
    response_schema_conformance,
    negative_data_rejection,
]


@pytest.fixture(scope="module")
def session(pocl: Renderer) -> Iterator[Any]:
    app = create_app(api_settings(render_timeout_s=20.0, token=TOKEN), renderers=[pocl])
    with asgi.get_client(app) as client:
        yield client


@schema.parametrize()
@settings(
    max_examples=12,
    deadline=None,
    derandomize=True,
    suppress_health_check=list(HealthCheck),
    database=None,
)
def test_api_matches_its_contract(case: schemathesis.Case, session: Any) -> None:
    response = case.call(base_url="http://localhost", session=session)
    # 504 (render over its budget) is a documented answer, not a crash
    if response.status_code == 504:
        return
    case.validate_response(response, checks=CHECKS)


#: examples per operation of the slow run (issue 13: at least 100)
SLOW_EXAMPLES = 100

_RENDER_OPS = ("POST /v1/render", "POST /v1/render/check")
#: where a mesh file's bytes are read, and the fields their errors name
_MESH_FILE_FIELDS = {
    "POST /v1/render": {"mesh"},
    "POST /v1/render/check": {"mesh"},
    "POST /v1/meshes": {"body", "format"},
}
#: phrases of the validators' rules across fields, each in openapi.yaml's descriptions
#: (test_openapi.py checks that the spec says them)
_ACROSS_FIELDS = (
    "look_at must differ from camera.position",
    "up must be a non-zero vector",
    "up must not be parallel to the view direction",
    "far must be greater than camera.near",
    "values but the mesh has",
    "must have the same shape",
    "patches but animate.count is",
)

#: one field error of a 422: ``{field, message, type}`` (the body's own, for a body without
#: a list of errors)
FieldErr = dict[str, Any]


@dataclass(frozen=True)
class BeyondTheSchema:
    """A field error of schema-valid data that is no violation: a rule no JSON Schema can
    state, which openapi.yaml says in words. ``matches(operation, error)``."""

    name: str
    why: str
    matches: Callable[[str, FieldErr], bool]


def _body(response: Any) -> dict[str, Any]:
    try:
        body = response.json()
    except ValueError:
        return {}
    return body if isinstance(body, dict) else {}


BEYOND_THE_SCHEMA = (
    BeyondTheSchema(
        "mesh file content",
        "a mesh file is bytes (format: binary): whether they are a mesh of their format (and "
        "of the format a request declares) is not a schema's to say",
        lambda op, e: e.get("type") is None and e.get("field") in _MESH_FILE_FIELDS.get(op, ()),
    ),
    BeyondTheSchema(
        "rules across fields",
        "a camera's look_at != position, up not parallel to the view, far > near; per-vertex "
        "lists as long as the vertices; a track's ends of one shape; frames as many as "
        "animate.count (each said in its schema's description)",
        lambda op, e: any(p in str(e.get("message")) for p in _ACROSS_FIELDS),
    ),
    BeyondTheSchema(
        "a job frame's merged scene",
        "a job's scene may be partial and each frame is a JSON merge patch of it (RFC 7396): "
        "the frame's scene is known only once merged, and is validated then (its error names "
        "the frame, frames.N)",
        lambda op, e: op == "POST /v1/jobs" and str(e.get("field") or "").startswith("frames."),
    ),
)

#: the limits: settings of the running service (GET /v1/health lists them; this app has small
#: ones) and cost limits (grid cells, device memory) of the whole scene, so no schema states
#: them; a 413 payload_too_large or 422 limit_exceeded names the limit
LIMITS = "service limits"

#: Violations found and not fixed yet, each counted (it had a failing test of its own): none.
#: (32.0 for an integer was one: render/scene.py's Integer takes it now)
KNOWN_VIOLATIONS: tuple[BeyondTheSchema, ...] = ()

#: requests the HTTP server refused before the app (not the app's answers)
MALFORMED_HTTP = "malformed HTTP, refused by uvicorn"

#: what the slow run saw: examples per operation, and the excused rejections per rule
SEEN: Counter[str] = Counter()
EXCUSED: Counter[str] = Counter()


def _excuses(op: str, status: int, body: dict[str, Any]) -> list[str] | None:
    """The rules that excuse refusing this schema-valid request, one per field error; None
    when some error has none (a violation)."""
    if (status, body.get("code")) in ((413, "payload_too_large"), (422, "limit_exceeded")):
        return [LIMITS]
    if status != 422 or body.get("code") != "validation_error":
        return None
    errors: list[FieldErr] = body.get("errors") or [
        {"field": body.get("field"), "message": body.get("message"), "type": None}
    ]
    names = []
    for e in errors:
        rule = next((r for r in (*BEYOND_THE_SCHEMA, *KNOWN_VIOLATIONS) if r.matches(op, e)), None)
        if rule is None:
            return None
        names.append(rule.name)
    return names


def valid_data_is_accepted(ctx: Any, response: Any, case: schemathesis.Case) -> bool | None:
    """schemathesis's positive_data_acceptance, but for the rules of BEYOND_THE_SCHEMA, the
    service's limits and the KNOWN_VIOLATIONS, each counted."""
    try:
        return positive_data_acceptance(ctx, response, case)
    except RejectedPositiveData:
        names = _excuses(case.operation.label, response.status_code, _body(response))
        if names is None:
            raise
        EXCUSED.update(set(names))
        return None


@pytest.fixture(scope="module")
def served(pocl: Renderer) -> Iterator[str]:
    """The app on a real port (uvicorn in a thread): the checks that send requests of their
    own (without the token, with another method) reach it over HTTP like the cases do."""
    app = create_app(api_settings(render_timeout_s=20.0, token=TOKEN), renderers=[pocl])
    with served_in_thread(app) as base_url:
        yield base_url
    print(f"\nschemathesis: {sum(SEEN.values())} cases over {len(SEEN)} operations")
    for label, n in sorted(SEEN.items()):
        print(f"  {n:6d}  {label}")
    for name in (LIMITS, *(rule.name for rule in BEYOND_THE_SCHEMA), MALFORMED_HTTP):
        print(f"  excused, {name}: {EXCUSED[name]}")
    for rule in KNOWN_VIOLATIONS:
        print(f"  KNOWN VIOLATION, {rule.name}: {EXCUSED[rule.name]}")


@pytest.mark.slow
@schema.parametrize()
@settings(
    max_examples=SLOW_EXAMPLES,
    deadline=None,
    derandomize=True,
    suppress_health_check=list(HealthCheck),
    database=None,
)
def test_api_under_every_check(case: schemathesis.Case, served: str) -> None:
    """Every check schemathesis runs by default (validate_response with no list of checks:
    no 5xx, status codes, content types, headers and bodies as the spec says, invalid data
    refused, valid data accepted, a missing header or a wrong method refused, auth not
    ignored), on SLOW_EXAMPLES examples per operation plus its coverage phase. Valid data
    refused is no violation only for the service's limits and the rules of
    BEYOND_THE_SCHEMA, each counted."""
    SEEN[case.operation.label] += 1
    response = case.call(base_url=served, timeout=60)
    if response.status_code == 400 and "x-request-id" not in response.headers:
        # uvicorn refused a message it could not parse (a header name schemathesis made up
        # with a ';' in it): the app, which gives every answer an X-Request-Id, never saw it
        EXCUSED[MALFORMED_HTTP] += 1
        return
    case.validate_response(
        response,
        excluded_checks=[positive_data_acceptance],
        additional_checks=[valid_data_is_accepted],
        transport_kwargs={"base_url": served, "timeout": 60},
    )


_AUTH = {"Authorization": f"Bearer {TOKEN}"}


@pytest.mark.parametrize(
    ("path", "doc"),
    [
        ("/v1/render/check", {**SCENE, "camera": {**SCENE["camera"], "width": 32.0}}),
        ("/v1/render/check", {**SCENE, "render": {"grid": {"resolution": 2.4e1}}}),
        ("/v1/jobs", {"scene": SCENE, "frames": [{}], "priority": 1.0}),
        ("/v1/jobs", {"scene": SCENE, "frames": [{"camera": {"height": 24.0}}]}),
        ("/v1/jobs", {"scene": SCENE, "animate": {"count": 2.0}}),
    ],
    ids=["render-width", "render-resolution-1e", "job-priority", "job-frame-height", "count"],
)
def test_an_integral_number_is_an_integer(session: Any, path: str, doc: dict[str, Any]) -> None:
    """openapi.yaml says integer, and JSON Schema's integer takes 32.0 (schemathesis sent
    such numbers as valid data, and strict validation refused them); the service does too."""
    r = session.post(f"http://localhost{path}", json=doc, headers=_AUTH)
    assert r.status_code in (200, 201), r.text
    if path == "/v1/jobs":
        assert session.delete(r.headers["location"], headers=_AUTH).status_code == 204


def test_an_integral_number_is_an_integer_beside_a_mesh_file(session: Any) -> None:
    doc = {**SCENE, "camera": {**SCENE["camera"], "width": 32.0}}
    files = {
        "scene": ("scene.json", json.dumps(doc), "application/json"),
        "mesh": ("m.obj", obj_bytes(np.array([[-0.4, 0, 0], [0.4, 0, 0]])), "text/plain"),
    }
    r = session.post("http://localhost/v1/render/check", files=files, headers=_AUTH)
    assert r.status_code == 200 and r.json()["width"] == 32, r.text


@pytest.mark.parametrize(
    "change",
    [{"width": 32.5}, {"width": "32"}, {"width": True}, {"width": 1e300}],
    ids=["fraction", "string", "bool", "huge"],
)
def test_an_integer_is_still_a_number_with_no_fraction(
    session: Any, change: dict[str, Any]
) -> None:
    doc = {**SCENE, "camera": {**SCENE["camera"], **change}}
    r = session.post("http://localhost/v1/render/check", json=doc, headers=_AUTH)
    assert r.status_code == 422 and r.json()["field"] == "camera.width", r.text
