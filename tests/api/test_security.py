"""The bearer token, and error bodies that never show internals."""

from __future__ import annotations

import hmac
from typing import Any

import pytest
from fastapi.testclient import TestClient
from isomarch.server.api import admission
from isomarch.server.render.engine import Renderer

from .helpers import SCENE

TOKEN = "s3cret-token-for-tests"


@pytest.fixture(scope="module")
def guarded(pocl: Renderer) -> Any:
    from isomarch.server.app import create_app

    from .helpers import api_settings

    with TestClient(create_app(api_settings(token=TOKEN), renderers=[pocl])) as c:
        yield c


@pytest.mark.parametrize(
    ("method", "path"),
    [("post", "/v1/render"), ("post", "/v1/render/check"), ("get", "/v1/devices"),
     ("get", "/metrics")],
)
@pytest.mark.parametrize(
    "auth", [None, "Bearer wrong-token-000000", f"Basic {TOKEN}", f"Bearer {TOKEN}x", "Bearer"]
)
def test_without_the_token_it_is_a_401(guarded: TestClient, method: str, path: str,
                                       auth: str | None) -> None:
    headers = {"Authorization": auth} if auth else {}
    r = guarded.request(method, path, json=SCENE, headers=headers)
    assert r.status_code == 401, r.text
    assert r.json()["code"] == "unauthorized"
    assert r.headers["www-authenticate"].startswith("Bearer")
    assert TOKEN not in r.text


def test_with_the_token_it_works(guarded: TestClient) -> None:
    h = {"Authorization": f"Bearer {TOKEN}"}
    assert guarded.post("/v1/render/check", json=SCENE, headers=h).status_code == 200
    assert guarded.get("/v1/devices", headers=h).status_code == 200
    assert guarded.get("/metrics", headers=h).status_code == 200


def test_health_needs_no_token(guarded: TestClient) -> None:
    assert guarded.get("/v1/health").status_code == 200


def test_the_token_is_compared_in_constant_time(guarded: TestClient, monkeypatch) -> None:
    calls: list[tuple[bytes, bytes]] = []
    real = hmac.compare_digest

    def spy(a: bytes, b: bytes) -> bool:
        calls.append((a, b))
        return real(a, b)

    monkeypatch.setattr(hmac, "compare_digest", spy)
    guarded.get("/v1/devices", headers={"Authorization": "Bearer nope-nope-nope"})
    assert calls == [(b"nope-nope-nope", TOKEN.encode())]


class _Exploding:
    """The real renderer whose render fails with a message full of internals."""

    def __init__(self, real: Renderer) -> None:
        self.real = real

    def render(self, scene: Any, cancel: Any = None, field: Any = None) -> Any:
        raise RuntimeError("clBuildProgram failed in /opt/secret/kernels/im_entry.cl line 3")


def test_a_failed_render_is_a_500_without_internals(make_app, pocl: Renderer) -> None:
    with TestClient(make_app(renderers=[_Exploding(pocl)])) as c:
        r = c.post("/v1/render", json=SCENE)
        assert r.status_code == 500
        body = r.json()
        assert body["code"] == "render_failed"
        assert body["request_id"] == r.headers["x-request-id"]
        for leak in ("/opt/secret", "Traceback", "RuntimeError", "clBuildProgram"):
            assert leak not in r.text
        # and the service goes on
        assert c.get("/v1/health").status_code == 200


def test_any_unexpected_error_is_a_bare_500(make_app, pocl: Renderer, monkeypatch) -> None:
    def broken_estimate(scene: Any) -> Any:
        raise KeyError("/home/someone/.cache/pyopencl")

    monkeypatch.setattr(admission, "estimate", broken_estimate)
    with TestClient(make_app()) as c:
        r = c.post("/v1/render/check", json=SCENE)
        assert r.status_code == 500
        assert r.json() == {
            "code": "internal_error", "message": "internal error", "field": None,
            "limit": None, "setting": None, "errors": [],
            "request_id": r.headers["x-request-id"],
        }
        assert "/home/someone" not in r.text


def test_unknown_paths_and_methods_answer_the_error_body(client: TestClient) -> None:
    r = client.get("/../../etc/passwd")
    assert r.status_code == 404 and r.json()["code"] == "not_found"
    r = client.get("/v1/render")
    assert r.status_code == 405 and r.json()["code"] == "method_not_allowed"


def test_a_sane_request_id_is_kept_and_a_wild_one_replaced(client: TestClient) -> None:
    r = client.get("/v1/health", headers={"X-Request-Id": "abc-123"})
    assert r.headers["x-request-id"] == "abc-123"
    r = client.get("/v1/health", headers={"X-Request-Id": "no spaces\tor tabs"})
    assert r.headers["x-request-id"] != "no spaces\tor tabs"


# -- issue 13 point 8: no route discovery without the token; Allow lists every method
@pytest.mark.parametrize(
    ("method", "path"),
    [("get", "/v1/nothing-here"), ("get", "/admin"), ("put", "/v1/jobs"),
     ("patch", "/v1/jobs/abc"), ("get", "/v1/render"), ("delete", "/metrics")],
)
def test_unknown_paths_and_methods_are_401s_without_the_token(
    guarded: TestClient, method: str, path: str
) -> None:
    """A 404 or 405 told a client without the token which paths and methods exist."""
    r = guarded.request(method, path)
    assert r.status_code == 401, r.text
    assert r.json()["code"] == "unauthorized" and "allow" not in r.headers
    assert r.headers["www-authenticate"].startswith("Bearer")
    h = {"Authorization": f"Bearer {TOKEN}"}
    assert guarded.request(method, path, headers=h).status_code in (404, 405)


def test_the_open_paths_say_405_to_anyone(guarded: TestClient) -> None:
    r = guarded.post("/v1/health")
    assert r.status_code == 405 and r.headers["allow"] == "GET"
    assert guarded.get("/openapi.json").status_code == 200


def test_the_open_paths_are_the_operations_without_security(guarded: TestClient) -> None:
    from isomarch.server.api.errors import OPEN_PATHS

    doc = guarded.get("/openapi.json").json()
    open_ops = {path for path, ops in doc["paths"].items() for op in ops.values()
                if not op.get("security")}
    assert open_ops == {"/v1/health"}
    assert open_ops <= OPEN_PATHS
    assert OPEN_PATHS - open_ops == {"/docs", "/docs/oauth2-redirect", "/openapi.json"}


@pytest.mark.parametrize(
    ("method", "path", "allow"),
    [("put", "/v1/jobs", "GET, POST"), ("put", "/v1/jobs/abc", "GET, DELETE"),
     ("get", "/v1/render", "POST"), ("get", "/v1/jobs/abc/cancel", "POST"),
     ("post", "/v1/health", "GET")],
)
def test_a_405_lists_every_allowed_method(
    client: TestClient, method: str, path: str, allow: str
) -> None:
    r = client.request(method, path)
    assert r.status_code == 405, r.text
    assert r.headers["allow"] == allow
    body = r.json()
    assert body["code"] == "method_not_allowed" and allow in body["message"]
