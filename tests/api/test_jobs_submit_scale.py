"""Issue 13 point 1: one small job document must not exhaust the service's memory or time.

A 20,000-vertex scene animated over 400 frames is a 0.5 MB body. Submission validated and
deep-copied the whole scene once per frame (43 s and 2.3 GB of peak RSS here); now the scene is
validated once and each frame's patch against it, only patches are stored, and the work of one
submission is bounded (max_job_expanded_bytes).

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
from isomarch.server.render.engine import RenderCancelled, Renderer

from .helpers import api_settings, scene

VERTICES = 20_000
FRAMES = 400
PAGE = os.sysconf("SC_PAGE_SIZE")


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
    client: TestClient, make: Callable[[dict[str, Any]], dict[str, Any]]
) -> None:
    body = json.dumps(make(big_scene())).encode()
    assert len(body) < 1_000_000
    client.get("/v1/health")
    with PeakRss() as mem:
        t0 = time.monotonic()
        r = client.post("/v1/jobs", content=body, headers={"Content-Type": "application/json"})
        took = time.monotonic() - t0
    assert r.status_code == 201, r.text
    job = r.json()
    try:
        assert job["frame_count"] == FRAMES
        print(f"\n{make.__name__}: {took:.2f} s, peak RSS +{mem.grew_mb:.1f} MB")
        assert mem.grew_mb < 100, f"the submission grew RSS by {mem.grew_mb:.0f} MB"
        # 43 s before (2 cores); a bound far above the 0.3 s it takes, for a loaded machine
        assert took < 5.0, f"the submission took {took:.1f} s"
        # the store keeps each frame's patch, not its scene
        with sqlite3.connect(client.data_dir / "jobs.sqlite3") as db:  # type: ignore[attr-defined]
            n, longest = db.execute(
                "SELECT COUNT(*), MAX(LENGTH(patch)) FROM frames WHERE job_id = ?", (job["id"],)
            ).fetchone()
        assert n == FRAMES and longest < 200
    finally:
        assert client.delete(f"/v1/jobs/{job['id']}").status_code == 204


def test_a_mesh_animation_does_not_reread_the_vertices_per_frame(client: TestClient) -> None:
    """A radius track changes the mesh section of every frame, but not its vertices: each
    frame checks the radius, not the 20,000 vertices (the grid estimate still runs per
    distinct radius: 40 frames of it)."""
    doc = {
        "scene": big_scene(),
        "animate": {"count": 40, "tracks": [{"path": "/mesh/radius", "from": 0.05, "to": 0.06}]},
    }
    t0 = time.monotonic()
    r = client.post("/v1/jobs", json=doc)
    took = time.monotonic() - t0
    assert r.status_code == 201, r.text
    assert took < 5.0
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
