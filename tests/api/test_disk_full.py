"""Issue 13 point 5: a full disk answers 507 with the Error body and makes health 'degraded'.

Submit, retry, cancel and DELETE answered 500 when the disk was full (SQLite's "database or disk
is full", or ENOSPC from a file write) while health said ok. The faults are injected: the real
SQLite limit (PRAGMA max_page_count, so SQLite itself reports SQLITE_FULL), and the store's
methods raising the errors a full disk raises.
"""

from __future__ import annotations

import errno
import sqlite3
import time
from collections.abc import Callable, Iterator
from typing import Any

import pytest
from fastapi.testclient import TestClient
from isomarch.server.app import create_app
from isomarch.server.jobs.store import JobStore
from isomarch.server.render.engine import RenderCancelled, Renderer

from .helpers import api_settings, scene

DOC = {
    "name": "disk",
    "scene": scene(**{"render.grid.resolution": 16}),
    "frames": [{}, {"camera": {"position": [0.5, 0, 4]}}],
}


class Held:
    """Renders wait for their cancel, or raise what ``fail`` holds."""

    def __init__(self, real: Renderer) -> None:
        self.real = real
        self.device = real.device
        self.fail: BaseException | None = None

    def render(
        self, scene: Any, cancel: Callable[[], bool] | None = None, field: Any = None
    ) -> Any:
        if self.fail is not None:
            raise self.fail
        while cancel is None or not cancel():
            time.sleep(0.01)
        raise RenderCancelled("held")


@pytest.fixture
def held(pocl: Renderer) -> Held:
    return Held(pocl)


@pytest.fixture
def client(held: Held) -> Iterator[TestClient]:
    with TestClient(create_app(api_settings(frame_max_failures=1), renderers=[held])) as c:
        yield c


def _store(c: TestClient) -> JobStore:
    return c.app.state.service.jobs._store  # type: ignore[attr-defined]


def _assert_507(r: Any) -> None:
    assert r.status_code == 507, r.text[:300]
    body = r.json()
    assert body["code"] == "insufficient_storage" and "disk is full" in body["message"]
    assert body["request_id"] == r.headers["x-request-id"]
    assert int(r.headers["retry-after"]) > 0
    assert "Errno" not in r.text and "/" not in body["message"]


def _health(c: TestClient) -> dict[str, Any]:
    r = c.get("/v1/health")
    assert r.status_code == 200, r.text
    return r.json()


def _canceled_job(c: TestClient) -> str:
    r = c.post("/v1/jobs", json=DOC)
    assert r.status_code == 201, r.text
    job_id = r.json()["id"]
    assert c.post(f"/v1/jobs/{job_id}/cancel").status_code in (200, 202)
    deadline = time.monotonic() + 30
    while c.get(f"/v1/jobs/{job_id}").json()["state"] != "canceled":
        assert time.monotonic() < deadline
        time.sleep(0.02)
    return job_id


def test_a_full_job_store_answers_507_then_recovers(client: TestClient) -> None:
    assert _health(client)["status"] == "ok" and _health(client)["problems"] == []
    conn = _store(client)._conn
    pages = conn.execute("PRAGMA page_count").fetchone()[0]
    conn.execute(f"PRAGMA max_page_count = {pages}")  # SQLite: no page more (SQLITE_FULL)
    # 600 frames: more rows than the pages the store has room for
    big = {**DOC, "frames": [{"camera": {"position": [k / 1000, 0, 4]}} for k in range(600)]}
    _assert_507(client.post("/v1/jobs", json=big))
    health = _health(client)
    assert health["status"] == "degraded"
    assert any("disk full" in p for p in health["problems"]), health
    assert client.get("/v1/jobs").json()["jobs"] == []  # nothing half-written

    conn.execute("PRAGMA max_page_count = 1073741823")  # room again
    r = client.post("/v1/jobs", json=big)
    assert r.status_code == 201, r.text[:300]  # the failed transaction did not wedge the store
    # one snapshot: the job just queued is being worked, so two would differ in its counts
    health = _health(client)
    assert health["status"] == "ok" and health["problems"] == [], health
    assert client.delete(f"/v1/jobs/{r.json()['id']}").status_code == 204


FULL_ERRORS = {
    "enospc": lambda: OSError(errno.ENOSPC, "No space left on device"),
    "edquot": lambda: OSError(errno.EDQUOT, "Disk quota exceeded"),
    "sqlite-full": lambda: sqlite3.OperationalError("database or disk is full"),
}


@pytest.mark.parametrize("make_error", FULL_ERRORS.values(), ids=FULL_ERRORS.keys())
def test_submit_retry_cancel_and_delete_answer_507_on_a_full_disk(
    client: TestClient, monkeypatch: pytest.MonkeyPatch, make_error: Callable[[], Exception]
) -> None:
    job_id = _canceled_job(client)
    running = client.post("/v1/jobs", json=DOC).json()["id"]

    def full(*args: Any, **kwargs: Any) -> None:
        raise make_error()

    with monkeypatch.context() as m:
        m.setattr(JobStore, "insert_job", full)
        _assert_507(client.post("/v1/jobs", json=DOC))
    with monkeypatch.context() as m:
        m.setattr(JobStore, "put_frame", full)
        _assert_507(client.post(f"/v1/jobs/{job_id}/retry"))
        _assert_507(client.post(f"/v1/jobs/{running}/cancel"))
    with monkeypatch.context() as m:
        m.setattr(JobStore, "delete_job", full)
        _assert_507(client.delete(f"/v1/jobs/{job_id}"))
    assert _health(client)["status"] == "degraded"
    # nothing changed by the failed writes, and everything works again once there is room
    assert client.get(f"/v1/jobs/{job_id}").json()["state"] == "canceled"
    assert client.post(f"/v1/jobs/{job_id}/retry").status_code == 202
    assert _health(client)["status"] == "ok"
    for j in (job_id, running):
        assert client.delete(f"/v1/jobs/{j}").status_code == 204


def test_an_unexpected_full_disk_is_a_507_not_a_500(
    client: TestClient, monkeypatch: pytest.MonkeyPatch
) -> None:
    def full(*args: Any, **kwargs: Any) -> None:
        raise OSError(errno.ENOSPC, "No space left on device")

    monkeypatch.setattr(client.app.state.service.jobs, "list", full)  # type: ignore[attr-defined]
    _assert_507(client.get("/v1/jobs"))


def test_a_worker_that_cannot_write_its_frame_makes_health_degraded(
    client: TestClient, held: Held
) -> None:
    held.fail = OSError(errno.ENOSPC, "No space left on device")
    r = client.post("/v1/jobs", json={**DOC, "frames": [{}]})
    job_id = r.json()["id"]
    deadline = time.monotonic() + 30
    while client.get(f"/v1/jobs/{job_id}").json()["state"] != "failed":
        assert time.monotonic() < deadline
        time.sleep(0.02)
    health = _health(client)
    assert health["status"] == "degraded", health
    assert any("a frame's file" in p for p in health["problems"])
    assert "/" not in " ".join(health["problems"])
    held.fail = None
    assert client.delete(f"/v1/jobs/{job_id}").status_code == 204
    assert _health(client)["status"] == "ok"


def test_a_disk_under_min_free_disk_bytes_makes_health_degraded(held: Held) -> None:
    settings = api_settings(min_free_disk_bytes=2**62)
    with TestClient(create_app(settings, renderers=[held])) as c:
        health = _health(c)
        assert health["status"] == "degraded"
        assert any("low disk: the job store's disk" in p for p in health["problems"]), health
        assert any("the frames' disk" in p for p in health["problems"]), health
        assert str(settings.data_dir) not in " ".join(health["problems"])
