"""Issue 12: job frames that name stored point caches, frames numbered from first_frame, and
issue 13's track-path typo reported at the track.

Everything renders on the real PoCL renderer; a frame that names a stored file is compared
with the same frame given its points inline.
"""

from __future__ import annotations

import hashlib
import json
import sqlite3
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from isomarch.server.jobs import farm
from isomarch.server.jobs.backend import FrameTask, frame_output
from isomarch.server.jobs.manager import JobManager, MeshesGone
from isomarch.server.jobs.meshstore import (
    MESHES_DIR,
    MeshInfo,
    MeshInUse,
    MeshMissing,
    MeshStore,
    resolve_mesh_file,
)
from isomarch.server.jobs.model import (
    FrameChecker,
    FrameFileInvalid,
    FrameInvalid,
    JobDocument,
    check_frames,
)
from isomarch.server.jobs.states import FrameState, JobState
from isomarch.server.jobs.store import JobStore
from isomarch.server.render.engine import Renderer
from isomarch.server.render.exr import decode_exr
from isomarch.server.render.mesh import load_points
from isomarch.server.render.scene import Scene
from pydantic import ValidationError

from .conftest import ManualBackend, run_to_end, scene, until

N_POINTS = 2000


def cloud(seed: int, n: int = N_POINTS) -> np.ndarray:
    """(n, 4): positions in a small box and a pscale column, one cloud per frame."""
    rng = np.random.default_rng(seed)
    return np.c_[rng.uniform(-0.6, 0.6, (n, 3)), rng.uniform(0.06, 0.12, n)]


def ply(points: np.ndarray) -> bytes:
    """A binary PLY of x, y, z, pscale (float32, as Houdini writes a point cache)."""
    rec = np.zeros(len(points), dtype=[("x", "<f4"), ("y", "<f4"), ("z", "<f4"),
                                       ("pscale", "<f4")])
    rec["x"], rec["y"], rec["z"], rec["pscale"] = points.T
    head = (f"ply\nformat binary_little_endian 1.0\nelement vertex {len(points)}\n"
            "property float x\nproperty float y\nproperty float z\nproperty float pscale\n"
            "end_header\n")
    return head.encode() + rec.tobytes()


def store_ply(manager: JobManager, points: np.ndarray) -> str:
    data = ply(points)
    mesh_id = hashlib.sha256(data).hexdigest()
    manager.put_mesh(mesh_id, data, "ply", load_points(data, "ply"))
    return mesh_id


def cache_scene() -> dict[str, Any]:
    doc = scene()
    doc["mesh"] = {"radius": 0.5}  # the file's pscale replaces it
    doc["render"] = {"grid": {"resolution": 24}}
    return doc


def info(mesh_id: str, n: int = 10, radius: bool = False, strength: bool = False) -> MeshInfo:
    return MeshInfo(mesh_id, "ply", n, 100, 0.0, radius, strength)


A, B = "a" * 64, "b" * 64
FILES = {A: info(A, 10), B: info(B, 3, radius=True)}


# ------------------------------------------------------------------- the model's checks
def _checked(doc: dict[str, Any]) -> list[Any]:
    return list(check_frames(JobDocument.model_validate(doc), files=FILES.get))


def test_a_frame_naming_a_stored_file_is_checked_against_its_record_only() -> None:
    base = cache_scene()
    frames = _checked({"scene": base, "frames": [
        {"mesh": {"file": A}}, {"mesh": {"file": B}},
        {"mesh": {"vertices": [[0, 0, 0]]}}]})
    assert [f.file.id if f.file else None for f in frames] == [A, B, None]
    # the stand-in has one vertex; the document's radius is kept where the file has none
    assert len(frames[0].scene.mesh.vertices) == 1 and frames[0].scene.mesh.radius == 0.5
    assert frames[2].scene.mesh.vertices == [(0.0, 0.0, 0.0)]
    # a frame with neither a file nor vertices (the scene has none) is refused
    with pytest.raises(FrameInvalid) as bad:
        _checked({"scene": base, "frames": [{}]})
    assert bad.value.error.errors()[0]["loc"] == ("mesh", "vertices")


def test_the_scene_itself_may_name_the_file() -> None:
    base = {**cache_scene(), "mesh": {"file": A, "radius": 0.1}}
    frames = _checked({"scene": base, "frames": [{}, {"camera": {"position": [1, 0, 4]}}]})
    assert [f.file.id for f in frames] == [A, A]
    with pytest.raises(FrameFileInvalid) as bad:
        _checked({"scene": {**base, "mesh": {"file": "c" * 64, "radius": 0.1}},
                  "frames": [{}]})
    assert bad.value.field == "scene.mesh.file"


@pytest.mark.parametrize(
    ("mesh", "field", "words"),
    [
        ({"file": "c" * 64}, "frames.1.mesh.file", "no stored mesh file"),
        ({"file": "not-an-id"}, "frames.1.mesh.file", "SHA-256"),
        ({"file": A, "radius": [0.1, 0.2]}, "frames.1.mesh.radius", "10 points"),
        ({"file": B, "radius": [0.1, 0.2, 0.3]}, "frames.1.mesh.radius", "one place only"),
    ],
    ids=["unknown", "not-an-id", "list-length", "attribute-twice"],
)
def test_a_file_at_fault_is_refused_at_its_member(mesh: dict, field: str, words: str) -> None:
    doc = {"scene": cache_scene(), "first_frame": 1001,
           "frames": [{"mesh": {"file": A}}, {"mesh": mesh}]}
    with pytest.raises(FrameFileInvalid) as bad:
        _checked(doc)
    assert bad.value.field == field and words in bad.value.message
    assert (bad.value.frame, bad.value.number) == (1, 1002)
    assert str(bad.value).startswith("frame 1002: ")


def test_a_per_vertex_list_of_the_files_length_is_validated_too() -> None:
    doc = {"scene": cache_scene(), "frames": [{"mesh": {"file": A, "strength": [1.0] * 10}}]}
    assert _checked(doc)[0].file.id == A
    doc["frames"][0]["mesh"]["strength"] = [1.0] * 9 + [1e30]  # over MAX_STRENGTH
    with pytest.raises(FrameInvalid):
        _checked(doc)


def test_without_a_lookup_every_file_is_unknown() -> None:
    doc = JobDocument.model_validate({"scene": cache_scene(), "frames": [{"mesh": {"file": A}}]})
    with pytest.raises(FrameFileInvalid):
        list(check_frames(doc))


def test_another_sections_error_is_not_hidden_behind_the_file() -> None:
    # a bad camera sends the frame to the whole-scene check: its error is the camera's,
    # not "mesh.file: extra inputs"
    doc = {"scene": cache_scene(), "frames": [{"mesh": {"file": A}, "camera": {"width": 0}}]}
    with pytest.raises(FrameInvalid) as bad:
        _checked(doc)
    assert [e["loc"] for e in bad.value.error.errors()] == [("camera", "width")]


def test_checking_a_file_frame_costs_its_patch_not_its_points() -> None:
    files = {f"{k:064x}": info(f"{k:064x}", 100_000, radius=True) for k in range(100)}
    doc = JobDocument.model_validate(
        {"scene": cache_scene(), "frames": [{"mesh": {"file": i}} for i in files]})
    checker = FrameChecker(doc.scene, files=files.get)
    for k, patch in enumerate(doc.iter_patches()):
        checker.check(k, patch)
    assert checker.spent < 100 * 2000  # a few hundred bytes a frame, for 100k-point files


# --------------------------------------------------------------- issue 13: track typos
def test_a_typo_in_a_track_path_is_reported_at_the_track() -> None:
    with pytest.raises(ValidationError) as bad:
        JobDocument.model_validate({"scene": scene(), "animate": {"count": 2, "tracks": [
            {"path": "/camera/position", "from": [0, 0, 4], "to": [1, 0, 4]},
            {"path": "/camera/postion", "from": [0, 0, 4], "to": [1, 0, 4]}]}})
    (err,) = bad.value.errors()
    assert err["loc"] == ("animate", "tracks", 1, "path")
    assert err["type"] == "unknown_member"
    assert "'postion'" in err["msg"] and "position" in err["msg"]


@pytest.mark.parametrize(
    ("path", "words"),
    [("/cmaera/position", "the scene has no member 'cmaera'"),
     ("/field/noise/ofset", "/field/noise has no member 'ofset'"),
     ("/camera/position/0", "/camera/position is a value")],
)
def test_pointers_that_name_no_member_are_refused(path: str, words: str) -> None:
    with pytest.raises(ValidationError) as bad:
        JobDocument.model_validate({"scene": scene(), "animate": {"count": 2, "tracks": [
            {"path": path, "from": 0, "to": 1}]}})
    assert words in bad.value.errors()[0]["msg"]


def test_every_animatable_member_is_still_accepted() -> None:
    tracks = [{"path": p, "from": a, "to": b} for p, a, b in [
        ("/camera/position", [0, 0, 4], [1, 0, 4]), ("/camera/width", 16, 32),
        ("/field/noise/offset", [0, 0, 0], [0, 0, 1]), ("/field/threshold", 0.3, 0.4),
        ("/mesh/radius", 0.6, 0.7), ("/render/grid/resolution", 16, 24)]]
    doc = JobDocument.model_validate({"scene": scene(), "animate": {"count": 3,
                                                                    "tracks": tracks}})
    assert len(list(check_frames(doc))) == 3


# ------------------------------------------------------ the manager: numbers and files
def test_frames_are_numbered_from_first_frame_everywhere(managers, pocl: Renderer) -> None:
    m = managers(renderers=[pocl])
    doc = JobDocument.model_validate({"scene": scene(), "first_frame": 1001, "frames": [
        {"camera": {"position": [x, 0, 4]}} for x in (0.0, 0.3, 0.6)]})
    view, _ = m.submit(doc)
    assert view.first_frame == 1001 and [f.frame for f in view.frames] == [1001, 1002, 1003]
    events = run_to_end(m, view.id)
    done = [e.data["frame"] for e in events if e.type == "frame.done"]
    assert sorted(done) == [1001, 1002, 1003]
    for k, number in enumerate((1001, 1002, 1003)):
        path = m.frame_path(view.id, number)
        assert path.name == f"frame_{number:06d}.exr"
        header, _ = decode_exr(path.read_bytes())
        assert header["isomarch/frame"] == number and header["isomarch/job"] == view.id
        # the frame at index k is the document's frame k
        assert m.get(view.id).frames[k].frame == number


def test_a_job_of_stored_point_caches_renders_what_inline_points_render(
    managers, pocl: Renderer, monkeypatch: pytest.MonkeyPatch
) -> None:
    m = managers(renderers=[pocl])
    clouds = [cloud(seed) for seed in range(10)]
    ids = [store_ply(m, c) for c in clouds]
    reads: list[str] = []
    real_points = MeshStore.points

    def counted(self: MeshStore, mesh_id: str) -> Any:
        reads.append(mesh_id)
        return real_points(self, mesh_id)

    monkeypatch.setattr(MeshStore, "points", counted)
    doc = JobDocument.model_validate({"scene": cache_scene(), "first_frame": 1001,
                                      "frames": [{"mesh": {"file": i}} for i in ids]})
    view, _ = m.submit(doc)
    assert reads == []  # the submission read no file's points
    events = run_to_end(m, view.id, timeout=120)
    job = m.get(view.id)
    assert job.state is JobState.done, [e.data for e in events if e.type == "frame.failed"]
    assert sorted(reads) == sorted(ids)  # each frame read its own file, once
    for k, pts in enumerate(clouds):
        # the PLY holds float32: the inline frame gets the same float32 values
        p32 = pts.astype(np.float32).astype(np.float64)
        inline = cache_scene()
        inline["mesh"] = {"vertices": p32[:, :3].tolist(), "radius": p32[:, 3].tolist()}
        want = decode_exr(pocl.render(Scene.model_validate(inline)).to_exr())[1]
        got = decode_exr(m.frame_path(view.id, 1001 + k).read_bytes())[1]
        assert got.keys() == want.keys()
        assert all(np.array_equal(got[c], want[c]) for c in got), k
        assert got["A"].max() == 1.0  # the cloud is in view


def test_a_stored_file_cannot_be_deleted_while_an_unfinished_job_names_it(managers) -> None:
    backend = ManualBackend()
    m = managers(backend)
    mesh_id = store_ply(m, cloud(1, 50))
    other = store_ply(m, cloud(2, 50))
    doc = JobDocument.model_validate({"scene": cache_scene(),
                                      "frames": [{"mesh": {"file": mesh_id}}]})
    view, _ = m.submit(doc)
    assert m.mesh_users(mesh_id) == [view.id] and m.mesh_users(other) == []
    with pytest.raises(MeshInUse) as busy:
        m.delete_mesh(mesh_id)
    assert busy.value.jobs == [view.id]
    assert m.meshes.exists(mesh_id)
    m.delete_mesh(other)  # named by no job
    assert not m.meshes.exists(other)
    with pytest.raises(MeshMissing):
        m.delete_mesh(other)
    # the frame fails for good (max_failures 1 would do it at once; here: 3 tries)
    frame = view.frames[0].frame
    for attempt in range(1, 4):
        # the manager's dispatch thread submits the task: wait for it, as test_manager does
        until(lambda a=attempt: any(t.frame == frame and t.attempt == a for t in backend.tasks))
        until_task = backend.task(frame, attempt)
        backend.send(until_task, "started")
        backend.send(until_task, "failed", error="RuntimeError: boom")
        m._fill()
    assert m.get(view.id).state is JobState.failed
    m.delete_mesh(mesh_id)  # a finished job no longer holds it
    with pytest.raises(MeshesGone) as gone:
        m.retry(view.id)  # ... but its frames could not render again without it
    assert gone.value.missing == [mesh_id]
    # uploaded again: the retry goes through
    again = store_ply(m, cloud(1, 50))
    assert again == mesh_id
    assert m.retry(view.id).frames[0].state is FrameState.queued


def test_a_submission_naming_a_file_deleted_meanwhile_is_refused(managers) -> None:
    m = managers(ManualBackend())
    doc = JobDocument.model_validate({"scene": cache_scene(),
                                      "frames": [{"mesh": {"file": "d" * 64}}]})
    with pytest.raises(FrameFileInvalid):
        m.submit(doc)
    frames = [("{}", "spec")]
    with pytest.raises(MeshMissing):  # the HTTP layer's own check passed, then it went
        m.submit(doc, frames=frames, meshes=["d" * 64])
    assert m.list() == []


def test_a_frame_whose_file_vanished_fails_as_an_unreadable_file(
    managers, pocl: Renderer, tmp_path: Path
) -> None:
    m = managers(renderers=[pocl])
    mesh_id = store_ply(m, cloud(3, 100))
    doc = JobDocument.model_validate({"scene": cache_scene(),
                                      "frames": [{"mesh": {"file": mesh_id}}]})
    m.meshes.remove(mesh_id)  # behind the manager's back, after the check
    view, _ = m.submit(doc, frames=[(json.dumps({"mesh": {"file": mesh_id}}), "s")])
    run_to_end(m, view.id, timeout=60)
    frame = m.get(view.id).frames[0]
    assert frame.state is FrameState.failed
    assert frame.error.startswith("MeshMissing: no stored mesh file")


def test_resolve_reads_the_points_the_upload_read(tmp_path: Path) -> None:
    store = MeshStore(tmp_path / MESHES_DIR)
    pts = cloud(4, 20)
    data = ply(pts)
    mesh_id = hashlib.sha256(data).hexdigest()
    record, new = store.put(mesh_id, data, "ply", load_points(data, "ply"), now=5.0)
    assert new and record == MeshInfo(mesh_id, "ply", 20, len(data), 5.0, True, False)
    assert store.put(mesh_id, data, "ply", load_points(data, "ply"))[1] is False
    doc = {"mesh": {"file": mesh_id, "radius": 0.3, "strength": 2.0}, "camera": {}}
    out = resolve_mesh_file(doc, tmp_path)
    assert "file" not in out["mesh"] and out["mesh"]["strength"] == 2.0
    assert np.allclose(out["mesh"]["vertices"], pts[:, :3].astype(np.float32), atol=0)
    assert np.allclose(out["mesh"]["radius"], pts[:, 3].astype(np.float32), atol=0)
    assert doc["mesh"]["file"] == mesh_id  # the task's own scene is left alone
    assert resolve_mesh_file({"mesh": {"vertices": [[0, 0, 0]]}}, tmp_path)["mesh"] == {
        "vertices": [[0, 0, 0]]}


def test_a_store_made_before_first_frame_opens_and_numbers_from_0(tmp_path: Path) -> None:
    path = tmp_path / "old.sqlite3"
    with sqlite3.connect(path) as conn:  # the jobs table as it was
        conn.execute(
            "CREATE TABLE jobs (seq INTEGER PRIMARY KEY AUTOINCREMENT, id TEXT NOT NULL UNIQUE, "
            "name TEXT NOT NULL, priority INTEGER NOT NULL, created_at REAL NOT NULL, "
            "started_at REAL, finished_at REAL, cancel_requested INTEGER NOT NULL DEFAULT 0, "
            "idempotency_key TEXT UNIQUE, doc_hash TEXT NOT NULL, document TEXT NOT NULL, "
            "frame_count INTEGER NOT NULL, last_event INTEGER NOT NULL DEFAULT 0)"
        )
        conn.execute("INSERT INTO jobs (id, name, priority, created_at, doc_hash, document, "
                     "frame_count) VALUES ('old', 'job', 0, 1.0, 'h', '{}', 1)")
    store = JobStore(path)
    assert store.job("old").first_frame == 0
    store.close()


# -------------------------------------------------------------- the farm's workers
@pytest.mark.farm
def test_a_farm_worker_reads_the_file_from_the_shared_storage_root(
    pocl: Renderer, tmp_path: Path
) -> None:
    """render_frame, as ``isomarch-server worker`` runs it, with the storage root it was
    given: the file the service stored there is what the frame renders."""
    import redis

    from .farm_helpers import redis_server, require_redis_server

    require_redis_server()
    root = tmp_path / "shared"
    store = MeshStore(root / MESHES_DIR)
    pts = cloud(5, 300)
    data = ply(pts)
    mesh_id = hashlib.sha256(data).hexdigest()
    store.put(mesh_id, data, "ply", load_points(data, "ply"))
    doc = {**cache_scene(), "mesh": {"file": mesh_id, "radius": 0.5}}
    task = FrameTask("jf", 1001, 1, 0, doc, frame_output("jf", 1001))
    (tmp_path / "redis").mkdir()
    with redis_server(tmp_path / "redis") as url:
        conn = redis.Redis.from_url(url)
        farm.set_worker_context(
            farm.WorkerContext(renderer=pocl, storage_root=root, connection=conn, name="w-1"))
        try:
            assert farm.render_frame(task.to_json(), lease_s=5.0) == "done"
        finally:
            farm.set_worker_context(None)
            conn.close()
    got = (root / task.output).read_bytes()
    inline = resolve_mesh_file(doc, root)
    want = pocl.render(Scene.model_validate(inline)).to_exr(job="jf", frame=1001)
    assert decode_exr(got)[1]["Z"].tobytes() == decode_exr(want)[1]["Z"].tobytes()
    assert decode_exr(got)[0]["isomarch/frame"] == 1001
