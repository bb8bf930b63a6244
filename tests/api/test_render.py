"""POST /v1/render with the real renderer: the EXR, its headers, JSON and multipart bodies."""

from __future__ import annotations

import hashlib
import io
import json

import numpy as np
import pytest
from fastapi.testclient import TestClient
from isomarch.server.render.exr import decode_exr

from .helpers import DELETE, SCENE, obj_bytes, ply_bytes, scene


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


def _auto_docs() -> dict[str, dict]:
    """A scene auto sends to segment tracing (a cheap field, few rays) and one it sends to the
    grid (inverse_square: every vertex in every evaluation), within TEST_LIMITS."""
    return {
        "segment": scene(**{"render.method": "auto", "field.noise": DELETE}),
        "grid": scene(**{"render.method": "auto", "camera.width": 64, "camera.height": 48,
                         "mesh.vertices": [[x * 0.1, 0.0, 0.0] for x in range(-8, 9)],
                         "field.falloff": "inverse_square", "mesh.radius": 0.1}),
    }


def test_auto_says_what_it_ran_and_why(client: TestClient) -> None:
    for method, doc in _auto_docs().items():
        check = client.post("/v1/render/check", json=doc)
        assert check.status_code == 200, check.text
        assert check.json()["method"] == method
        r = client.post("/v1/render", json=doc)
        assert r.status_code == 200, r.text
        stats = json.loads(r.headers["x-isomarch-stats"])
        assert r.headers["x-isomarch-method"] == stats["method"] == method
        assert stats["method_reason"] == check.json()["method_reason"]
        assert stats["method_reason"].startswith(method + ": ")


def test_a_method_set_has_no_reason(client: TestClient) -> None:
    r = client.post("/v1/render/check", json=SCENE)
    assert r.json()["method"] == "grid" and r.json()["method_reason"] is None
    r = client.post("/v1/render", json=SCENE)
    assert "method_reason" not in json.loads(r.headers["x-isomarch-stats"])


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


# -- per-point attributes in an uploaded file
RADII = np.array([0.7, 0.5, 0.35])
STRENGTHS = np.array([1.0, 0.6, 1.4])


def _ply_with(props: dict[str, np.ndarray]) -> bytes:
    """A binary PLY of MESH with double x, y, z and ``props`` (a particle cache: no faces)."""
    cols = {"x": MESH[:, 0], "y": MESH[:, 1], "z": MESH[:, 2], **props}
    header = ["ply", "format binary_little_endian 1.0", f"element vertex {len(MESH)}"]
    header += [f"property double {n}" for n in cols] + ["end_header"]
    rec = np.zeros(len(MESH), dtype=[(n, "<f8") for n in cols])
    for n, c in cols.items():
        rec[n] = c
    return ("\n".join(header) + "\n").encode() + rec.tobytes()


def _npy(arr: np.ndarray) -> bytes:
    buf = io.BytesIO()
    np.save(buf, arr)
    return buf.getvalue()


@pytest.mark.parametrize(
    "mesh_file",
    [
        pytest.param(_ply_with({"pscale": RADII, "strength": STRENGTHS}), id="ply-pscale"),
        pytest.param(_ply_with({"radius": RADII, "density": STRENGTHS}), id="ply-radius"),
        pytest.param(_npy(np.column_stack([MESH, RADII, STRENGTHS])), id="npy-5"),
    ],
)
def test_per_point_attributes_of_a_file_replace_the_single_numbers(
    client: TestClient, mesh_file: bytes
) -> None:
    twin = scene(**{"mesh.vertices": MESH.tolist(), "mesh.radius": RADII.tolist(),
                    "mesh.strength": STRENGTHS.tolist()})
    as_json = client.post("/v1/render", json=twin)
    doc = scene(**{"mesh.vertices": [[9.0, 9.0, 9.0]], "mesh.radius": 0.05,
                   "mesh.strength": 3.0})  # the file's values win over these single numbers
    as_file = client.post("/v1/render", files=_multipart(doc, mesh_file, "cache.1001.bin"))
    assert as_json.status_code == 200, as_json.text
    assert as_file.status_code == 200, as_file.text
    _, a = decode_exr(as_json.content)
    _, b = decode_exr(as_file.content)
    np.testing.assert_array_equal(a["A"], b["A"])
    np.testing.assert_array_equal(a["Z"], b["Z"])
    # and they matter: the document's own numbers give another image
    _, c = decode_exr(client.post("/v1/render", json=scene(**{
        "mesh.vertices": MESH.tolist(), "mesh.radius": 0.5})).content)
    assert not np.array_equal(a["A"], c["A"])


def test_a_file_radius_needs_no_radius_in_the_document(client: TestClient) -> None:
    doc = scene()
    del doc["mesh"]["radius"], doc["mesh"]["vertices"]
    r = client.post("/v1/render", files=_multipart(doc, _npy(np.column_stack([MESH, RADII]))))
    assert r.status_code == 200, r.text
    # with neither, the scene model names the missing field
    r = client.post("/v1/render", files=_multipart(doc, _npy(MESH)))
    assert r.status_code == 422 and r.json()["field"] == "mesh.radius", r.text


@pytest.mark.parametrize("what", ["radius", "strength"])
def test_a_file_attribute_and_a_document_list_is_a_422_naming_both(
    client: TestClient, what: str
) -> None:
    doc = scene(**{"mesh.vertices": MESH.tolist(), f"mesh.{what}": [0.5, 0.5, 0.5]})
    name = "pscale" if what == "radius" else "strength"
    r = client.post("/v1/render", files=_multipart(doc, _ply_with({name: RADII})))
    assert r.status_code == 422, r.text
    body = r.json()
    assert body["field"] == f"mesh.{what}"
    assert f"mesh.{what}" in body["message"] and f"'{name}'" in body["message"]


@pytest.mark.parametrize(
    ("mesh_file", "words"),
    [
        pytest.param(_ply_with({"pscale": -RADII}), "negative radius", id="ply-negative"),
        pytest.param(_ply_with({"radius": np.array([0.5, np.nan, 0.5])}), "non-finite",
                     id="ply-nan-radius"),
        pytest.param(_npy(np.array([[0.0, np.nan, 0.0]])), "non-finite", id="npy-nan"),
        pytest.param(_npy(np.zeros((3, 2))), "shape (3, 2)", id="npy-shape"),
        pytest.param(_npy(np.column_stack([MESH, -RADII])), "negative radius",
                     id="npy-negative"),
        pytest.param(_npy(np.zeros((3, 3), complex)), "real numbers", id="npy-complex"),
        pytest.param(_npy(np.zeros((4, 3)))[:-10], "truncated", id="npy-truncated"),
        pytest.param(b"PK\x03\x04 broken", "zip", id="npz-broken"),
    ],
)
def test_a_bad_point_file_is_a_422_naming_the_part(
    client: TestClient, mesh_file: bytes, words: str
) -> None:
    r = client.post("/v1/render", files=_multipart(scene(), mesh_file))
    assert r.status_code == 422, r.text
    body = r.json()
    assert body["field"] == "mesh" and body["code"] == "validation_error"
    assert words in body["message"]


def test_the_vertex_limit_holds_for_array_files(client: TestClient) -> None:
    r = client.post("/v1/render", files=_multipart(scene(), _npy(np.zeros((65, 3)))))
    assert r.status_code == 422, r.text
    assert r.json()["field"] == "mesh.vertices" and r.json()["setting"] == "max_vertices"
