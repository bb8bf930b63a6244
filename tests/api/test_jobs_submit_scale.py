"""Issue 13 point 1: one small job document must not exhaust the service's memory or time.

A 20,000-vertex scene animated over 400 frames is a 0.5 MB body. Submission validated and
deep-copied the whole scene once per frame (43 s and 2.3 GB of peak RSS here); now the scene is
validated once and each frame's patch against it, only patches are stored, and the work of one
submission is bounded (max_job_expanded_bytes).

Acceptance (issue 13): under 100 MB above the idle server, and an answer within 2 s. Measured
here (2 cores shared with other test runs, load average 3.5 to 4, so not quiet; -s prints each
run): 0.18 to 0.35 s and +7 to +16 MB peak RSS over six runs of the two documents, so 2 s holds
with a margin of about 6x. The tests assert what makes it so, which a loaded CI cannot
perturb: the 20,000 vertices are validated once, no frame is expanded into a whole scene, and
the JSON validated in all is about the body's size (it was 400 scenes). The wall clock is only
a backstop (BACKSTOP_S) against a return to per-frame scenes, which took 31 to 43 s.

The renderer here is the real one's estimate and a render that holds until it is canceled, so
nothing renders during the measurement and the job is deleted after it.
"""

from __future__ import annotations

import copy
import gc
import json
import os
import sqlite3
import threading
import time
from collections.abc import Callable, Iterator
from typing import Any

import numpy as np
import pytest
from fastapi.testclient import TestClient
from isomarch.server.app import create_app
from isomarch.server.jobs import model
from isomarch.server.render import scene as scene_models
from isomarch.server.render.engine import RenderCancelled, Renderer

from .helpers import api_settings, scene

VERTICES = 20_000
FRAMES = 400
PAGE = os.sysconf("SC_PAGE_SIZE")
#: a wall-clock bound no loaded machine reaches while the work is bounded: 10x the slowest
#: submission measured (0.35 s), 2x the acceptance figure of 2 s; the per-frame scenes of old
#: took 31 to 43 s
BACKSTOP_S = 4.0


class Held:
    """The real renderer's estimate; a render that waits for its cancel."""

    def __init__(self, real: Renderer) -> None:
        self.real = real
        self.device = real.device

    def render(
        self, scene: Any, cancel: Callable[[], bool] | None = None, field: Any = None
    ) -> Any:
        while cancel is None or not cancel():
            time.sleep(0.01)
        raise RenderCancelled("held")


def _rss() -> int:
    with open("/proc/self/statm") as f:
        return int(f.read().split()[1]) * PAGE


class PeakRss:
    """The peak resident set size of this process while the block runs, sampled every ms."""

    def __enter__(self) -> PeakRss:
        gc.collect()
        self.base = self.peak = _rss()
        self._stop = threading.Event()
        self._t = threading.Thread(target=self._sample, daemon=True)
        self._t.start()
        return self

    def _sample(self) -> None:
        while not self._stop.wait(0.001):
            self.peak = max(self.peak, _rss())

    def __exit__(self, *exc: object) -> None:
        self._stop.set()
        self._t.join()
        self.peak = max(self.peak, _rss())

    @property
    def grew_mb(self) -> float:
        return (self.peak - self.base) / 1e6


#: the job manager's dispatch thread (server/jobs/manager.py)
DISPATCHER_THREAD = "isomarch-jobs-dispatch"


class Work:
    """What a submission validates and builds, counted while the block runs: the JSON text
    each scene model validates (a section, or a whole scene), how often the big mesh's
    vertices are among it, and the frames the job model expands into whole scenes
    (``model.merge_patch`` of the job's scene: the old per-frame copy)."""

    MODELS = ("Scene", "Mesh", "FieldSpec", "Camera", "RenderSettings")

    def __init__(self, monkeypatch: pytest.MonkeyPatch) -> None:
        self.mp = monkeypatch
        self.validated_bytes = 0
        self.vertex_reads = 0
        self.expansions = 0

    def __enter__(self) -> Work:
        for name in self.MODELS:
            cls = getattr(scene_models, name)
            self.mp.setattr(cls, "model_validate_json", classmethod(self._spy(cls)))
        merge = model.merge_patch

        def counted_merge(target: Any, patch: Any) -> Any:
            # the job manager's dispatcher builds each frame's scene when it sends it to a
            # worker, which may start before the POST returns: that is the render's work, not
            # the submission's
            on_dispatcher = threading.current_thread().name == DISPATCHER_THREAD
            if _holds_the_mesh(target) and not on_dispatcher:
                self.expansions += 1
            return merge(target, patch)

        self.mp.setattr(model, "merge_patch", counted_merge)
        return self

    def _spy(self, cls: Any) -> Callable[..., Any]:
        original = cls.model_validate_json.__func__

        def spy(klass: Any, data: str | bytes, **kwargs: Any) -> Any:
            self.validated_bytes += len(data)
            if len(data) > 10 * VERTICES:  # the vertices' JSON is about 20 bytes each
                self.vertex_reads += 1
            return original(klass, data, **kwargs)

        return spy

    def __exit__(self, *exc: object) -> None:
        self.mp.undo()


def _holds_the_mesh(doc: Any) -> bool:
    if not isinstance(doc, dict):
        return False
    mesh = doc.get("mesh", doc)
    return isinstance(mesh, dict) and len(mesh.get("vertices") or ()) >= VERTICES


def big_scene() -> dict[str, Any]:
    rng = np.random.default_rng(13)
    doc = scene(**{"render.grid.resolution": 16})
    doc["mesh"] = {
        "vertices": np.round(rng.uniform(-1, 1, (VERTICES, 3)), 3).tolist(),
        "radius": 0.05,
    }
    return doc


@pytest.fixture(scope="module")
def client(pocl: Renderer) -> Iterator[TestClient]:
    settings = api_settings(
        max_vertices=200_000,
        max_body_bytes=16 * 2**20,
        max_scene_bytes=16 * 2**20,
        max_job_frames=10_000,
    )
    with TestClient(create_app(settings, renderers=[Held(pocl)])) as c:
        c.data_dir = settings.data_dir  # type: ignore[attr-defined]
        yield c


def _animate(base: dict[str, Any]) -> dict[str, Any]:
    track = {"path": "/camera/position", "from": [-1, 0, 4], "to": [1, 0.5, 4]}
    return {"name": "big", "scene": base, "animate": {"count": FRAMES, "tracks": [track]}}


def _frames(base: dict[str, Any]) -> dict[str, Any]:
    frames = [{"camera": {"position": [0.005 * k, 0, 4]}} for k in range(FRAMES)]
    return {"name": "big", "scene": base, "frames": frames}


@pytest.mark.parametrize("make", [_animate, _frames], ids=["animate", "frames"])
def test_a_20000_vertex_400_frame_job_is_checked_in_bounded_time_and_memory(
    client: TestClient,
    make: Callable[[dict[str, Any]], dict[str, Any]],
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    body = json.dumps(make(big_scene())).encode()
    assert len(body) < 1_000_000
    client.get("/v1/health")
    with Work(monkeypatch) as work, PeakRss() as mem:
        t0 = time.monotonic()
        r = client.post("/v1/jobs", content=body, headers={"Content-Type": "application/json"})
        took = time.monotonic() - t0
    assert r.status_code == 201, r.text
    job = r.json()
    try:
        assert job["frame_count"] == FRAMES
        print(
            f"\n{make.__name__}: {took:.2f} s, peak RSS +{mem.grew_mb:.1f} MB, "
            f"{work.validated_bytes / 1e6:.2f} MB of JSON validated for a "
            f"{len(body) / 1e6:.2f} MB body"
        )
        assert mem.grew_mb < 100, f"the submission grew RSS by {mem.grew_mb:.0f} MB"
        # the work: the vertices read once, no frame made a whole scene, the body's size in all
        assert work.vertex_reads == 1, work.vertex_reads
        assert work.expansions == 0, work.expansions
        assert work.validated_bytes < 1.5 * len(body), (work.validated_bytes, len(body))
        assert took < BACKSTOP_S, f"the submission took {took:.1f} s"
        # the store keeps each frame's patch, not its scene
        with sqlite3.connect(client.data_dir / "jobs.sqlite3") as db:  # type: ignore[attr-defined]
            n, longest = db.execute(
                "SELECT COUNT(*), MAX(LENGTH(patch)) FROM frames WHERE job_id = ?", (job["id"],)
            ).fetchone()
        assert n == FRAMES and longest < 200
    finally:
        assert client.delete(f"/v1/jobs/{job['id']}").status_code == 204


def test_a_mesh_animation_does_not_reread_the_vertices_per_frame(
    client: TestClient, monkeypatch: pytest.MonkeyPatch
) -> None:
    """A radius track changes the mesh section of every frame, but not its vertices: each
    frame checks the radius, not the 20,000 vertices (the grid estimate still runs per
    distinct radius: 40 frames of it)."""
    doc = {
        "scene": big_scene(),
        "animate": {"count": 40, "tracks": [{"path": "/mesh/radius", "from": 0.05, "to": 0.06}]},
    }
    with Work(monkeypatch) as work:
        t0 = time.monotonic()
        r = client.post("/v1/jobs", json=doc)
        took = time.monotonic() - t0
    assert r.status_code == 201, r.text
    assert (work.vertex_reads, work.expansions) == (1, 0), vars(work)
    assert took < BACKSTOP_S
    assert client.delete(f"/v1/jobs/{r.json()['id']}").status_code == 204


def test_the_work_of_one_submission_is_bounded(pocl: Renderer) -> None:
    """Frames that each replace the mesh re-validate it: past max_job_expanded_bytes the job
    is a 422 naming the limit and the setting, before anything is stored."""
    base = scene(**{"render.grid.resolution": 16})
    verts = [[-0.4, 0, 0], [0.4, 0, 0]] * 16  # 32 vertices, ~600 bytes of mesh JSON
    frames = [{"mesh": {"vertices": verts, "radius": 0.7 + 0.001 * k}} for k in range(30)]
    settings = api_settings(max_job_frames=1000, max_job_expanded_bytes=20_000)
    with TestClient(create_app(settings, renderers=[Held(pocl)])) as c:
        r = c.post("/v1/jobs", json={"scene": base, "frames": frames})
        assert r.status_code == 422, r.text
        body = r.json()
        assert body["code"] == "limit_exceeded" and body["field"] == "frames"
        assert body["setting"] == "max_job_expanded_bytes" and body["limit"] == 20_000
        assert c.get("/v1/jobs").json()["jobs"] == []
        # the same frames, fewer of them: accepted
        r = c.post("/v1/jobs", json={"scene": base, "frames": frames[:5]})
        assert r.status_code == 201, r.text
        assert c.delete(f"/v1/jobs/{r.json()['id']}").status_code == 204
        # an animate track that only moves the camera costs its patches and cameras only:
        # 100 frames pass, 1000 run over the budget, said at animate
        track = {"path": "/camera/position", "from": [0, 0, 4], "to": [1, 0, 4]}
        doc = {"scene": copy.deepcopy(base), "animate": {"count": 100, "tracks": [track]}}
        r = c.post("/v1/jobs", json=doc)
        assert r.status_code == 201, r.text[:300]
        assert c.delete(f"/v1/jobs/{r.json()['id']}").status_code == 204
        doc["animate"]["count"] = 1000
        r = c.post("/v1/jobs", json=doc)
        assert r.status_code == 422 and r.json()["field"] == "animate", r.text[:300]
        assert r.json()["setting"] == "max_job_expanded_bytes"
