"""POST /v1/render with the real renderer: the EXR, its headers, JSON and multipart bodies."""

from __future__ import annotations

import hashlib
import json

import numpy as np
import pytest
from fastapi.testclient import TestClient
from isomarch.server.render.exr import decode_exr

from .helpers import SCENE, obj_bytes, ply_bytes, scene


def _multipart(doc: dict, mesh: bytes, filename: str = "blob.obj") -> dict:
    return {
        "scene": (None, json.dumps(doc), "application/json"),
        "mesh": (filename, mesh, "application/octet-stream"),
    }


def test_render_answers_an_exr_with_its_statistics(client: TestClient) -> None:
    r = client.post("/v1/render", json=SCENE)
    assert r.status_code == 200, r.text
    assert r.headers["content-type"] == "image/x-exr"
    assert int(r.headers["content-length"]) == len(r.content)
    assert r.headers["etag"] == '"' + hashlib.sha256(r.content).hexdigest()[:32] + '"'
    assert "Portable Computing Language" in r.headers["x-isomarch-device"]
    assert r.headers["x-isomarch-method"] == "grid"
    for name in ("prep", "render", "total", "queue", "encode"):
        assert float(r.headers[f"x-isomarch-{name}-seconds"]) >= 0.0, name
    assert int(r.headers["x-isomarch-corners-evaluated"]) > 0
    stats = json.loads(r.headers["x-isomarch-stats"])
    assert stats["corners_evaluated"] == int(r.headers["x-isomarch-corners-evaluated"])
    assert r.headers["x-request-id"]

    _, channels = decode_exr(r.content)
    assert {"R", "G", "B", "A", "Z"} <= set(channels)
    for arr in channels.values():
        assert arr.shape == (24, 32)
    alpha = channels["A"]
    assert alpha[12, 16] == 1.0, "the blob covers the centre"
    assert alpha[0, 0] == 0.0, "and not the corner"


def test_the_same_scene_gives_the_same_pixels(client: TestClient) -> None:
    """The ETag hashes the file, whose header carries this render's timings; the pixels of two
    renders of one scene are identical."""
    a = client.post("/v1/render", json=SCENE)
    b = client.post("/v1/render", json=SCENE)
    assert a.status_code == b.status_code == 200
    for r in (a, b):
        assert r.headers["etag"] == '"' + hashlib.sha256(r.content).hexdigest()[:32] + '"'
    _, ca = decode_exr(a.content)
    _, cb = decode_exr(b.content)
    for name in ca:
        np.testing.assert_array_equal(ca[name], cb[name], err_msg=name)
    c = client.post("/v1/render", json=scene(**{"camera.position": [0, 0.5, 4]}))
    _, cc = decode_exr(c.content)
    assert not np.array_equal(cc["Z"], ca["Z"])


def test_requested_channels_are_in_the_file(client: TestClient) -> None:
    r = client.post("/v1/render", json=scene(**{"render.channels": ["N", "T"]}))
    assert r.status_code == 200, r.text
    _, channels = decode_exr(r.content)
    assert {"N.X", "N.Y", "N.Z", "T"} <= set(channels)


def test_march_method_renders(client: TestClient) -> None:
    r = client.post("/v1/render", json=scene(**{"render.method": "march",
                                                "render.march.steps": 128}))
    assert r.status_code == 200, r.text
    assert r.headers["x-isomarch-method"] == "march"


MESH = np.array([[-0.4, 0.0, 0.0], [0.4, 0.0, 0.0], [0.0, 0.3, 0.1]])


@pytest.mark.parametrize(
    "mesh_file",
    [
        pytest.param(obj_bytes(MESH), id="obj"),
        pytest.param(ply_bytes(MESH, "ascii"), id="ply-ascii"),
        pytest.param(ply_bytes(MESH, "binary_little_endian", faces_first=True), id="ply-le"),
        pytest.param(ply_bytes(MESH, "binary_big_endian"), id="ply-be"),
    ],
)
def test_an_uploaded_mesh_replaces_the_vertices(client: TestClient, mesh_file: bytes) -> None:
    # PLY x, y are float32 here: the JSON twin uses the same rounded values
    twin = MESH.astype(np.float32).astype(np.float64)
    as_json = client.post("/v1/render", json=scene(**{"mesh.vertices": twin.tolist()}))
    doc = scene(**{"mesh.vertices": [[9.0, 9.0, 9.0]]})  # replaced by the file's vertices
    as_file = client.post("/v1/render", files=_multipart(doc, mesh_file))
    assert as_json.status_code == 200, as_json.text
    assert as_file.status_code == 200, as_file.text
    _, a = decode_exr(as_json.content)
    _, b = decode_exr(as_file.content)
    np.testing.assert_allclose(a["A"], b["A"])
    np.testing.assert_allclose(a["Z"], b["Z"], rtol=1e-5)


def test_a_multipart_scene_needs_no_vertices_of_its_own(client: TestClient) -> None:
    doc = scene()
    del doc["mesh"]["vertices"]
    r = client.post("/v1/render", files=_multipart(doc, obj_bytes(MESH)))
    assert r.status_code == 200, r.text


def test_a_multipart_scene_alone_renders(client: TestClient) -> None:
    r = client.post("/v1/render", files={"scene": (None, json.dumps(SCENE), "application/json")})
    assert r.status_code == 200, r.text


def test_the_client_file_name_is_never_used(client: TestClient) -> None:
    """A path-like file name is only a label: nothing is read from or written to it."""
    r = client.post(
        "/v1/render", files=_multipart(scene(), obj_bytes(MESH), filename="../../etc/passwd")
    )
    assert r.status_code == 200, r.text
