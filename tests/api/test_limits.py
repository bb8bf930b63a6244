"""Every limit answers 413 or 422 with an Error body that names the field and the limit."""

from __future__ import annotations

import json
from collections.abc import Iterator

import numpy as np
import pytest
from fastapi.testclient import TestClient

from .helpers import SCENE, TEST_LIMITS, obj_bytes, ply_bytes, scene


def _error(r, status: int, code: str, field: str | None) -> dict:
    assert r.status_code == status, r.text
    assert r.headers["content-type"] == "application/json"
    body = r.json()
    assert body["code"] == code, body
    assert body["field"] == field, body
    assert body["request_id"] == r.headers["x-request-id"]
    return body


def _parts(doc: dict | str, mesh: bytes | None = None) -> dict:
    text = doc if isinstance(doc, str) else json.dumps(doc)
    files = {"scene": (None, text, "application/json")}
    if mesh is not None:
        files["mesh"] = ("m.ply", mesh, "application/octet-stream")
    return files


# -- validation: pydantic's loc, joined with '.'
@pytest.mark.parametrize(
    ("change", "field", "limit"),
    [
        ({"camera.width": 70000}, "camera.width", 65536),
        ({"camera.height": 0}, "camera.height", 1),
        ({"camera.fov_y_deg": 180}, "camera.fov_y_deg", 180),
        ({"field.threshold": -1}, "field.threshold", 1e-30),
        ({"field.noise.octaves": 13}, "field.noise.octaves", 12),
        ({"render.grid.resolution": 2}, "render.grid.resolution", 4),
        ({"mesh.radius": [0.7, -1.0]}, "mesh.radius.1", 1e-15),
    ],
)
def test_a_field_out_of_range_is_named_with_its_bound(
    client: TestClient, change: dict, field: str, limit: float
) -> None:
    body = _error(client.post("/v1/render", json=scene(**change)), 422, "validation_error", field)
    assert body["limit"] == limit
    assert any(e["field"] == field and e["limit"] == limit for e in body["errors"])


def test_every_problem_is_listed(client: TestClient) -> None:
    doc = scene(**{"camera.width": "wide", "field.falloff": "cubic", "surprise": 1})
    body = client.post("/v1/render", json=doc).json()
    fields = {e["field"] for e in body["errors"]}
    assert {"camera.width", "field.falloff", "surprise"} <= fields


def test_strings_are_not_numbers(client: TestClient) -> None:
    """Validation is strict: the JSON types of the contract, no coercion of "32" to 32."""
    _error(client.post("/v1/render", json=scene(**{"camera.width": "32"})), 422,
           "validation_error", "camera.width")


def test_a_model_rule_names_its_model(client: TestClient) -> None:
    body = _error(
        client.post("/v1/render", json=scene(**{"camera.look_at": [0, 0, 4]})),
        422, "validation_error", "camera",
    )
    assert "look_at" in body["message"]


def test_broken_json_is_a_422(client: TestClient) -> None:
    r = client.post(
        "/v1/render", content=b'{"mesh": ', headers={"content-type": "application/json"}
    )
    body = _error(r, 422, "validation_error", None)
    assert body["errors"][0]["type"] == "json_invalid"


# -- the service's limits
def test_pixels_over_the_limit(client: TestClient) -> None:
    body = _error(client.post("/v1/render", json=scene(**{"camera.width": 200})), 422,
                  "limit_exceeded", "camera")
    assert body["limit"] == TEST_LIMITS["max_pixels"] and body["setting"] == "max_pixels"
    assert "4800 pixels" in body["message"]


def test_sample_rays_over_the_limit(client: TestClient) -> None:
    """An antialiased frame is bounded by its worst case, every pixel refined: 32 x 24 pixels
    at 4 x 4 fit the 32 x 24 x 16 rays of the test limit, at 5 x 5 they do not."""
    assert client.post("/v1/render/check", json=scene(**{"render.samples": 4})).status_code == 200
    body = _error(client.post("/v1/render", json=scene(**{"render.samples": 5})), 422,
                  "limit_exceeded", "render.samples")
    assert body["limit"] == TEST_LIMITS["max_sample_rays"]
    assert body["setting"] == "max_sample_rays" and "19200 rays" in body["message"]


def test_vertices_over_the_limit(client: TestClient) -> None:
    verts = [[0.01 * i, 0, 0] for i in range(TEST_LIMITS["max_vertices"] + 1)]
    body = _error(client.post("/v1/render", json=scene(**{"mesh.vertices": verts})), 422,
                  "limit_exceeded", "mesh.vertices")
    assert body["limit"] == TEST_LIMITS["max_vertices"] and body["setting"] == "max_vertices"


def test_grid_cells_over_the_limit(client: TestClient) -> None:
    body = _error(client.post("/v1/render", json=scene(**{"render.grid.resolution": 200})),
                  422, "limit_exceeded", "render.grid.resolution")
    assert body["limit"] == TEST_LIMITS["max_grid_cells"]
    assert body["setting"] == "max_grid_cells"


def test_march_steps_over_the_limit(client: TestClient) -> None:
    doc = scene(**{"render.method": "march", "render.march.steps": 5000})
    body = _error(client.post("/v1/render", json=doc), 422, "limit_exceeded",
                  "render.march.steps")
    assert body["limit"] == TEST_LIMITS["max_march_steps"]


@pytest.mark.parametrize("path", ["/v1/render", "/v1/render/check"])
def test_noise_finer_than_float32_resolves_is_refused(client: TestClient, path: str) -> None:
    """Noise cells smaller than a float32 step of the kernels' local frame cannot be drawn
    as FIELD.md defines them: a 422 naming the field, never a wrong image."""
    noise = {"amplitude": 0.2, "frequency": 1000.0, "octaves": 12, "lacunarity": 4.0}
    body = _error(client.post(path, json=scene(**{"field.noise": noise})), 422,
                  "limit_exceeded", "field.noise.frequency")
    assert body["limit"] == 4194304
    assert "noise cells" in body["message"]
    # the same noise at a frequency the kernels resolve renders
    noise["octaves"] = 3
    ok = client.post(path, json=scene(**{"field.noise": noise}))
    assert ok.status_code == 200, ok.text


def test_json_body_over_the_scene_limit(client: TestClient) -> None:
    big = json.dumps(scene()) + " " * TEST_LIMITS["max_scene_bytes"]
    body = _error(
        client.post("/v1/render", content=big, headers={"content-type": "application/json"}),
        413, "payload_too_large", "body",
    )
    assert body["limit"] == TEST_LIMITS["max_scene_bytes"]
    assert body["setting"] == "max_scene_bytes"


def test_any_body_over_the_body_limit_by_content_length(client: TestClient) -> None:
    files = _parts(SCENE, b"# x\n" * (TEST_LIMITS["max_body_bytes"] // 4))
    body = _error(client.post("/v1/render", files=files), 413, "payload_too_large", "body")
    assert body["limit"] == TEST_LIMITS["max_body_bytes"]
    assert body["setting"] == "max_body_bytes"


def test_body_over_the_limit_while_streaming(client: TestClient) -> None:
    """No Content-Length (chunked): the limit holds while the body is read."""

    def chunks() -> Iterator[bytes]:
        yield json.dumps(scene()).encode()
        for _ in range(64):
            yield b" " * 1024

    r = client.post("/v1/render", content=chunks(), headers={"content-type": "application/json"})
    _error(r, 413, "payload_too_large", "body")


def test_mesh_file_over_the_limit(client: TestClient) -> None:
    mesh = b"# padding\n" * (TEST_LIMITS["max_mesh_file_bytes"] // 10 + 1) + b"v 0 0 0\n"
    body = _error(client.post("/v1/render", files=_parts(SCENE, mesh)), 413,
                  "payload_too_large", "mesh")
    assert body["limit"] == TEST_LIMITS["max_mesh_file_bytes"]
    assert body["setting"] == "max_mesh_file_bytes"


def test_scene_part_over_the_limit(client: TestClient) -> None:
    text = json.dumps(SCENE) + " " * TEST_LIMITS["max_scene_bytes"]
    body = _error(client.post("/v1/render", files=_parts(text)), 413, "payload_too_large",
                  "scene")
    assert body["setting"] == "max_scene_bytes"


@pytest.mark.parametrize("fmt", ["obj", "ply"])
def test_mesh_file_with_too_many_vertices(client: TestClient, fmt: str) -> None:
    verts = np.zeros((TEST_LIMITS["max_vertices"] + 1, 3))
    mesh = obj_bytes(verts, faces=False) if fmt == "obj" else ply_bytes(verts, "binary_big_endian")
    body = _error(client.post("/v1/render", files=_parts(SCENE, mesh)), 422, "limit_exceeded",
                  "mesh.vertices")
    assert body["limit"] == TEST_LIMITS["max_vertices"]
    assert str(TEST_LIMITS["max_vertices"] + 1) in body["message"]


# -- bodies that cannot be read
@pytest.mark.parametrize(
    "mesh",
    [
        b"\x00\x01binary garbage",
        b"v 1 2\n",
        b"v 1 two 3\n",
        b"f 1 2 3\n",
        b"ply\nformat ascii 1.0\nelement vertex 2\nproperty float x\nend_header\n0\n1\n",
        b"ply\nformat binary_little_endian 1.0\nelement vertex 9\nproperty float x\n"
        b"property float y\nproperty float z\nend_header\n\x00\x00",
        b"ply\nformat ascii 1.0\nelement vertex 1\nproperty float x\nproperty float y\n"
        b"property float z\nend_header\nnan 0 0\n",
        b"ply\nno end",
    ],
)
def test_a_bad_mesh_file_is_a_422_on_mesh(client: TestClient, mesh: bytes) -> None:
    body = _error(client.post("/v1/render", files=_parts(SCENE, mesh)), 422,
                  "validation_error", "mesh")
    assert "Traceback" not in body["message"]


def test_unsupported_media_type(client: TestClient) -> None:
    r = client.post("/v1/render", content=b"hello", headers={"content-type": "text/plain"})
    _error(r, 415, "unsupported_media_type", "Content-Type")
    r = client.post("/v1/render", content=b"hello")
    _error(r, 415, "unsupported_media_type", "Content-Type")


def test_multipart_without_scene_part(client: TestClient) -> None:
    r = client.post("/v1/render", files={"mesh": ("m.obj", b"v 0 0 0\n", "model/obj")})
    _error(r, 422, "validation_error", "scene")


def test_multipart_with_an_unknown_part(client: TestClient) -> None:
    files = {**_parts(SCENE), "extra": ("x.bin", b"1", "application/octet-stream")}
    _error(client.post("/v1/render", files=files), 422, "validation_error", "extra")


def test_truncated_multipart_is_a_400(client: TestClient) -> None:
    body = (b"--XyZ\r\nContent-Disposition: form-data; name=\"scene\"\r\n\r\n"
            + json.dumps(SCENE).encode())
    r = client.post("/v1/render", content=body,
                    headers={"content-type": "multipart/form-data; boundary=XyZ"})
    _error(r, 400, "bad_request", None)


def test_multipart_without_boundary_is_a_400(client: TestClient) -> None:
    r = client.post("/v1/render", content=b"x", headers={"content-type": "multipart/form-data"})
    _error(r, 400, "bad_request", None)


def test_scene_part_that_is_not_json(client: TestClient) -> None:
    _error(client.post("/v1/render", files=_parts("{nope", obj_bytes([[0, 0, 0]]))), 422,
           "validation_error", "scene")
