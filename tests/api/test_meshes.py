"""Issue 12: stored mesh and point files (particle caches): POST, HEAD, GET, list and DELETE
of /v1/meshes, their limits and errors, and the record surviving a restart."""

from __future__ import annotations

import hashlib
import io
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from fastapi.testclient import TestClient
from isomarch.server.app import create_app
from isomarch.server.render.engine import Renderer

from .helpers import api_settings, obj_bytes, ply_bytes, scratch_data_dir

MESH_LIMITS: dict[str, Any] = {"max_vertices": 5000, "max_mesh_upload_bytes": 200_000}


def points_ply(n: int, seed: int = 0, radius: bool = True) -> bytes:
    """A binary PLY point cache of ``n`` points in a small box, with Houdini's pscale."""
    rng = np.random.default_rng(seed)
    fields = [("x", "<f4"), ("y", "<f4"), ("z", "<f4")] + ([("pscale", "<f4")] if radius else [])
    rec = np.zeros(n, dtype=fields)
    for axis in "xyz":
        rec[axis] = rng.uniform(-0.5, 0.5, n)
    if radius:
        rec["pscale"] = rng.uniform(0.08, 0.15, n)
    props = "".join(f"property float {name}\n" for name, _ in fields)
    head = f"ply\nformat binary_little_endian 1.0\nelement vertex {n}\n{props}end_header\n"
    return head.encode() + rec.tobytes()


def npy_bytes(arr: np.ndarray) -> bytes:
    buf = io.BytesIO()
    np.save(buf, arr)
    return buf.getvalue()


def npz_bytes(**arrays: np.ndarray) -> bytes:
    buf = io.BytesIO()
    np.savez(buf, **arrays)  # type: ignore[arg-type]
    return buf.getvalue()


def sha(data: bytes) -> str:
    return hashlib.sha256(data).hexdigest()


@pytest.fixture(scope="module")
def data_dir() -> Path:
    return scratch_data_dir()


@pytest.fixture(scope="module")
def client(pocl: Renderer, data_dir: Path) -> Iterator[TestClient]:
    app = create_app(api_settings(data_dir=data_dir, **MESH_LIMITS), renderers=[pocl])
    with TestClient(app) as c:
        yield c


def upload(client: TestClient, data: bytes, **kw: Any):
    headers = kw.pop("headers", {"content-type": "application/octet-stream"})
    return client.post("/v1/meshes", content=data, headers=headers, **kw)


def test_a_point_cache_is_stored_under_its_sha256_once(client: TestClient, data_dir: Path):
    data = points_ply(2000, seed=1)
    r = upload(client, data)
    assert r.status_code == 201, r.text
    body = r.json()
    assert body["id"] == sha(data)
    assert (body["format"], body["vertices"], body["bytes"]) == ("ply", 2000, len(data))
    assert body["attributes"] == ["radius"]
    assert r.headers["location"] == f"/v1/meshes/{sha(data)}" == body["href"]
    # stored under the storage root (here the default, <data dir>/frames), content-addressed
    stored = data_dir / "frames" / "meshes" / body["id"][:2] / f"{body['id']}.ply"
    assert stored.read_bytes() == data
    # again: 200, the same record (not re-read, not re-dated)
    again = upload(client, data)
    assert again.status_code == 200 and again.json() == body
    assert again.headers["location"] == body["href"]
    # HEAD: cheap presence, no body; GET: the record; the list has it
    head = client.head(f"/v1/meshes/{body['id']}")
    assert head.status_code == 200 and head.content == b""
    assert head.headers["x-isomarch-vertices"] == "2000"
    assert client.get(body["href"]).json() == body
    listed = client.get("/v1/meshes").json()
    assert body in listed["meshes"]


@pytest.mark.parametrize(
    ("name", "data", "fmt", "vertices", "attributes"),
    [
        ("obj", obj_bytes(np.array([[0, 0, 0], [0.5, 0, 0], [0, 0.5, 0]])), "obj", 3, []),
        ("ply-ascii", ply_bytes(np.array([[0, 0, 0], [0.4, 0, 0]])), "ply", 2, []),
        ("npy-radius", npy_bytes(np.array([[0, 0, 0, 0.3], [0.4, 0, 0, 0.2]])), "npy", 2,
         ["radius"]),
        ("npz", npz_bytes(P=np.zeros((4, 3)) + np.arange(4)[:, None] * 0.1,
                          pscale=np.full(4, 0.2), density=np.ones(4)), "npz", 4,
         ["radius", "strength"]),
    ],
)
def test_every_format_of_the_render_route_is_stored(
    client: TestClient, name: str, data: bytes, fmt: str, vertices: int, attributes: list[str]
):
    r = upload(client, data)
    assert r.status_code in (200, 201), r.text
    body = r.json()
    assert (body["format"], body["vertices"], body["attributes"]) == (fmt, vertices, attributes)


def test_a_declared_format_is_checked_against_the_contents(client: TestClient):
    data = points_ply(10, seed=2)
    r = upload(client, data, params={"format": "npy"})
    assert r.status_code == 422 and r.json()["field"] == "format", r.text
    assert "NPY" in r.json()["message"] and "PLY" in r.json()["message"]
    r = upload(client, data, headers={"content-type": "application/x-npz"})
    assert r.status_code == 422 and r.json()["field"] == "Content-Type"
    ok = upload(client, data, params={"format": "ply"})
    assert ok.status_code == 201 and ok.json()["format"] == "ply"
    ok = upload(client, points_ply(11, seed=2), headers={"content-type": "application/x-ply"})
    assert ok.status_code == 201


def test_stl_and_unknown_content_types_are_415_naming_what_to_do(client: TestClient):
    r = upload(client, b"solid x\nendsolid x\n", headers={"content-type": "model/stl"})
    assert r.status_code == 415 and r.json()["field"] == "Content-Type"
    assert "convert it to PLY or OBJ" in r.json()["message"]
    r = upload(client, b"v 0 0 0\n", headers={"content-type": "image/png"})
    assert r.status_code == 415 and "application/octet-stream" in r.json()["message"]
    r = upload(client, b"v 0 0 0\n", params={"format": "stl"})
    assert r.status_code == 422 and r.json()["field"] == "format"


def test_a_file_over_the_limit_is_413_naming_it(client: TestClient):
    big = points_ply(20_000, seed=3)  # 320 kB > 200 kB
    assert len(big) > MESH_LIMITS["max_mesh_upload_bytes"]
    r = upload(client, big)
    assert r.status_code == 413, r.text
    body = r.json()
    assert body["limit"] == MESH_LIMITS["max_mesh_upload_bytes"]
    assert body["setting"] == "max_mesh_upload_bytes"
    assert str(MESH_LIMITS["max_mesh_upload_bytes"]) in body["message"]
    # streamed without a Content-Length: refused while it streams, all the same
    chunks = (big[i : i + 65536] for i in range(0, len(big), 65536))
    r = client.post("/v1/meshes", content=chunks,
                    headers={"content-type": "application/octet-stream"})
    assert r.status_code == 413 and r.json()["setting"] == "max_mesh_upload_bytes"
    assert client.head(f"/v1/meshes/{sha(big)}").status_code == 404
    # the limit is one of the service's public limits
    assert client.get("/v1/health").json()["limits"]["max_mesh_upload_bytes"] == (
        MESH_LIMITS["max_mesh_upload_bytes"])


def test_more_points_than_max_vertices_is_a_limit_422(client: TestClient):
    r = upload(client, points_ply(MESH_LIMITS["max_vertices"] + 1, radius=False))
    assert r.status_code == 422, r.text
    body = r.json()
    assert (body["code"], body["setting"], body["limit"]) == (
        "limit_exceeded", "max_vertices", MESH_LIMITS["max_vertices"])


@pytest.mark.parametrize(
    ("data", "words"),
    [
        (b"ply\nformat ascii 1.0\nelement vertex 2\nproperty float x\n", "end_header"),
        (npy_bytes(np.array([[0, 0, 0, -0.5]])), "negative radius"),
        (b"v 0 0\n", "2 coordinates"),
        (npy_bytes(np.zeros((3, 7))), "shape"),
        (b"", "no vertices"),
        (b"PK\x03\x04 not really a zip", "zip"),
    ],
    ids=["ply-no-end-header", "negative-radius", "short-obj-vertex", "npy-7-columns", "empty",
         "bad-zip"],
)
def test_a_bad_file_is_a_422_naming_the_problem(client: TestClient, data: bytes, words: str):
    r = upload(client, data)
    assert r.status_code == 422, r.text
    body = r.json()
    assert body["field"] == "body" and words in body["message"], body
    assert client.head(f"/v1/meshes/{sha(data)}").status_code == 404


def test_unknown_and_malformed_ids(client: TestClient):
    unknown = "0" * 64
    assert client.get(f"/v1/meshes/{unknown}").status_code == 404
    assert client.head(f"/v1/meshes/{unknown}").status_code == 404
    r = client.delete(f"/v1/meshes/{unknown}")
    assert r.status_code == 404 and r.json()["field"] == "mesh_id"
    for bad in ("abc", "G" * 64, "A" * 64):
        assert client.get(f"/v1/meshes/{bad}").status_code == 422


def test_delete_removes_the_file_and_its_record(client: TestClient, data_dir: Path):
    data = points_ply(50, seed=4)
    mesh_id = upload(client, data).json()["id"]
    folder = data_dir / "frames" / "meshes" / mesh_id[:2]
    assert any(folder.glob(f"{mesh_id}.*"))
    r = client.delete(f"/v1/meshes/{mesh_id}")
    assert r.status_code == 204
    assert client.head(f"/v1/meshes/{mesh_id}").status_code == 404
    assert not list(folder.glob(f"{mesh_id}.*"))
    assert mesh_id not in {m["id"] for m in client.get("/v1/meshes").json()["meshes"]}
    # and it can be uploaded again
    assert upload(client, data).status_code == 201


def test_stored_files_survive_a_restart_and_live_under_the_storage_root(pocl: Renderer, tmp_path):
    settings = api_settings(data_dir=tmp_path / "data", storage_root=tmp_path / "shared",
                            **MESH_LIMITS)
    data = points_ply(30, seed=5)
    with TestClient(create_app(settings, renderers=[pocl])) as c:
        first = upload(c, data).json()
    # farm workers share only the storage root: the files are there, not in the data dir
    assert (tmp_path / "shared" / "meshes" / first["id"][:2] / f"{first['id']}.ply").exists()
    assert not (tmp_path / "data" / "meshes").exists()
    with TestClient(create_app(settings, renderers=[pocl])) as c:
        assert c.get(f"/v1/meshes/{first['id']}").json() == first
        assert upload(c, data).status_code == 200


def test_the_routes_need_the_token(pocl: Renderer):
    token = "mesh-token-0123456789"
    settings = api_settings(token=token, **MESH_LIMITS)
    data = points_ply(5, seed=6)
    with TestClient(create_app(settings, renderers=[pocl])) as c:
        mesh = f"/v1/meshes/{sha(data)}"
        for method, path in (("POST", "/v1/meshes"), ("GET", "/v1/meshes"), ("GET", mesh),
                             ("HEAD", mesh), ("DELETE", mesh)):
            r = c.request(method, path, content=data if method == "POST" else None)
            assert r.status_code == 401, (method, path)
        auth = {"Authorization": f"Bearer {token}"}
        r = c.post("/v1/meshes", content=data, headers=auth)
        assert r.status_code == 201
        assert c.head(mesh, headers=auth).status_code == 200


# -- jobs whose frames name stored files, numbered from first_frame
def _job_scene() -> dict[str, Any]:
    from .helpers import SCENE

    return {**SCENE, "mesh": {"radius": 0.3}}


def _wait_job(client: TestClient, job_id: str, timeout: float = 60.0) -> dict[str, Any]:
    import time

    deadline = time.monotonic() + timeout
    while True:
        job = client.get(f"/v1/jobs/{job_id}").json()
        if job["state"] in ("done", "failed", "canceled"):
            return job
        assert time.monotonic() < deadline, job
        time.sleep(0.05)


def test_a_job_of_stored_files_numbered_from_1001(client: TestClient) -> None:
    ids = [upload(client, points_ply(500, seed=100 + k)).json()["id"] for k in range(3)]
    doc = {"name": "caches", "first_frame": 1001, "scene": _job_scene(),
           "frames": [{"mesh": {"file": i}} for i in ids]}
    r = client.post("/v1/jobs", json=doc)
    assert r.status_code == 201, r.text
    job = r.json()
    assert job["first_frame"] == 1001
    assert [f["frame"] for f in job["frames"]] == [1001, 1002, 1003]
    assert [f["href"] for f in job["frames"]] == [
        f"/v1/jobs/{job['id']}/frames/{n}" for n in (1001, 1002, 1003)]
    job = _wait_job(client, job["id"])
    assert job["state"] == "done", job
    r = client.get(f"/v1/jobs/{job['id']}/frames/1001")
    assert r.status_code == 200 and r.headers["x-isomarch-frame"] == "1001"
    from isomarch.server.render.exr import decode_exr

    assert decode_exr(r.content)[0]["isomarch/frame"] == 1001
    r = client.get(f"/v1/jobs/{job['id']}/frames/0")
    assert r.status_code == 404 and "1001 to 1003" in r.json()["message"]
    events = client.get(f"/v1/jobs/{job['id']}/events").text
    assert '"frame": 1001' in events or '"frame":1001' in events


def test_auto_in_a_job_of_stored_files_is_chosen_on_the_first_file(client: TestClient) -> None:
    """A job's 'auto' is resolved on its first frame's whole scene: the stored file's points
    read in (not the one-vertex stand-in its check uses), and every frame runs that method."""
    ids = [upload(client, points_ply(n, seed=200 + n)).json()["id"] for n in (400, 30)]
    scene = _job_scene()
    scene["render"] = {**scene.get("render", {}), "method": "auto"}
    doc = {"scene": scene, "frames": [{"mesh": {"file": i}} for i in ids]}
    r = client.post("/v1/jobs", json=doc)
    assert r.status_code == 201, r.text
    reason = r.json()["method_reason"]
    assert ", 400 vertices," in reason, reason
    job = _wait_job(client, r.json()["id"])
    assert job["state"] == "done", job
    from isomarch.server.render.exr import decode_exr

    method = reason.split(":")[0]
    for f in job["frames"]:
        assert decode_exr(client.get(f["href"]).content)[0]["isomarch/method"] == method


def test_an_unknown_file_is_a_422_at_its_frame(client: TestClient) -> None:
    known = upload(client, points_ply(20, seed=7)).json()["id"]
    doc = {"first_frame": 1001, "scene": _job_scene(),
           "frames": [{"mesh": {"file": known}}, {"mesh": {"file": "e" * 64}}]}
    r = client.post("/v1/jobs", json=doc)
    assert r.status_code == 422, r.text
    body = r.json()
    assert body["field"] == "frames.1.mesh.file"
    assert body["message"].startswith("frame 1002: no stored mesh file eeee")
    doc["frames"][1] = {"mesh": {"file": 42}}
    r = client.post("/v1/jobs", json=doc)
    assert r.status_code == 422 and r.json()["field"] == "frames.1.mesh.file"


def test_delete_is_refused_while_a_queued_job_names_the_file(pocl: Renderer) -> None:
    from ..jobs.conftest import ManualBackend

    app = create_app(api_settings(**MESH_LIMITS), renderers=[pocl])
    manual = ManualBackend()
    app.state.service.jobs.backend = manual  # nothing renders: the job stays queued
    with TestClient(app) as c:
        mesh_id = upload(c, points_ply(40, seed=8)).json()["id"]
        job = c.post("/v1/jobs", json={"scene": _job_scene(), "frames": [
            {"mesh": {"file": mesh_id}}]}).json()
        r = c.delete(f"/v1/meshes/{mesh_id}")
        assert r.status_code == 409, r.text
        assert job["id"] in r.json()["message"] and r.json()["code"] == "conflict"
        assert c.head(f"/v1/meshes/{mesh_id}").status_code == 200
        # canceled (finished): the file may go; the job's retry then says why it cannot run
        assert c.post(f"/v1/jobs/{job['id']}/cancel").status_code in (200, 202)
        assert c.delete(f"/v1/meshes/{mesh_id}").status_code == 204
        r = c.post(f"/v1/jobs/{job['id']}/retry")
        assert r.status_code == 409 and r.json()["field"] == "mesh.file", r.text
        assert "upload them again" in r.json()["message"]


def test_a_track_typo_is_a_422_at_the_track(client: TestClient) -> None:
    from .helpers import SCENE

    doc = {"scene": SCENE, "animate": {"count": 2, "tracks": [
        {"path": "/camera/postion", "from": [0, 0, 4], "to": [1, 0, 4]}]}}
    r = client.post("/v1/jobs", json=doc)
    assert r.status_code == 422, r.text
    body = r.json()
    assert body["field"] == "animate.tracks.0.path"
    assert "'postion'" in body["message"] and "position" in body["message"]
