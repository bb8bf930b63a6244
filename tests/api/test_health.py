"""GET /v1/health with real faults (issue 13 points 4 and 5): it said "ok" while the farm's
Redis was down and while the disk was full.

Now it says ``degraded`` with its ``reasons`` ({component, reason}); plain GET answers 200 (a
liveness probe), ``?strict=1`` answers 503 while degraded (a readiness probe), with the Error
body whose message lists the same reasons. The faults are
real: SQLite's own SQLITE_FULL (PRAGMA max_page_count, as in test_disk_full.py), a free-space
floor no disk meets, a frames directory that is a file, and, in farm mode, a real redis-server
killed and started again with a real ``isomarch-server worker``.
"""

from __future__ import annotations

import os
import signal
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import pytest
from fastapi.testclient import TestClient
from isomarch.server.api.health import REDIS_TIMEOUT_S
from isomarch.server.api.schemas import Error, Health
from isomarch.server.app import create_app
from isomarch.server.render.engine import Renderer

from tests.jobs.farm_helpers import RedisServer, Workers, wait_for

from .helpers import api_settings, scene

DOC = {"name": "health", "scene": scene(**{"render.grid.resolution": 16}), "frames": [{}]}


def _get(c: TestClient, strict: bool = False) -> tuple[int, dict[str, Any], float]:
    t0 = time.monotonic()
    r = c.get("/v1/health", params={"strict": "1"} if strict else None)
    took = time.monotonic() - t0
    body = r.json()
    if r.status_code == 200:
        Health.model_validate(body)
    else:
        Error.model_validate(body)
    return r.status_code, body, took


def _components(body: dict[str, Any]) -> list[str]:
    return [r["component"] for r in body["reasons"]]


def _assert_ok(c: TestClient) -> None:
    for strict in (False, True):
        code, body, _ = _get(c, strict)
        assert (code, body["status"], body["reasons"], body["problems"]) == (200, "ok", [], [])


def _assert_degraded(c: TestClient, *components: str) -> dict[str, Any]:
    """Degraded for ``components``: 200 plainly, each reason's words once in problems; 503
    with strict, every reason in the message."""
    code, body, _ = _get(c)
    assert code == 200 and body["status"] == "degraded", body
    assert sorted(set(_components(body))) == sorted(components), body
    assert sorted(body["problems"]) == sorted(r["reason"] for r in body["reasons"]), body
    code, err, _ = _get(c, strict=True)
    assert code == 503 and err["code"] == "degraded", err
    for component in components:
        assert f"{component}: " in err["message"], err
    return body


@pytest.fixture
def client(pocl: Renderer) -> Iterator[TestClient]:
    with TestClient(create_app(api_settings(), renderers=[pocl])) as c:
        yield c


def test_a_healthy_embedded_service_is_ok_and_ready(client: TestClient) -> None:
    _assert_ok(client)
    assert client.get("/v1/health", params={"strict": "maybe"}).status_code == 422


def test_a_full_job_store_is_degraded_then_ok_again(client: TestClient) -> None:
    conn = client.app.state.service.jobs._store._conn  # type: ignore[attr-defined]
    pages = conn.execute("PRAGMA page_count").fetchone()[0]
    conn.execute(f"PRAGMA max_page_count = {pages}")  # SQLite: no page more (SQLITE_FULL)
    big = {**DOC, "frames": [{"camera": {"position": [k / 1000, 0, 4]}} for k in range(600)]}
    assert client.post("/v1/jobs", json=big).status_code == 507
    body = _assert_degraded(client, "storage")
    assert any("disk full" in r["reason"] for r in body["reasons"]), body
    conn.execute("PRAGMA max_page_count = 1073741823")  # room again
    r = client.post("/v1/jobs", json=DOC)
    assert r.status_code == 201, r.text[:300]
    _assert_ok(client)
    assert client.delete(f"/v1/jobs/{r.json()['id']}").status_code == 204


def test_a_disk_under_the_free_space_floor_is_degraded(pocl: Renderer) -> None:
    settings = api_settings(min_free_disk_bytes=2**62)
    with TestClient(create_app(settings, renderers=[pocl])) as c:
        body = _assert_degraded(c, "storage")
        words = " ".join(body["problems"])
        assert "the job store's disk" in words and "the frames' disk" in words
        assert str(settings.data_dir) not in words


def test_a_frames_directory_that_is_a_file_is_degraded(pocl: Renderer, tmp_path: Path) -> None:
    """Not a write that failed yet: the directory the frames go to cannot be written."""
    blocker = tmp_path / "frames"
    blocker.write_text("not a directory")
    with TestClient(create_app(api_settings(storage_root=blocker), renderers=[pocl])) as c:
        body = _assert_degraded(c, "storage")
        assert body["problems"] == ["the frames' directory is not a directory"]
        blocker.unlink()  # the frames' directory is made with the first frame
        _assert_ok(c)


@pytest.mark.skipif(os.geteuid() == 0, reason="root writes through any directory mode")
def test_a_frames_directory_without_write_access_is_degraded(
    pocl: Renderer, tmp_path: Path
) -> None:
    frames = tmp_path / "frames"
    frames.mkdir(mode=0o500)
    try:
        with TestClient(create_app(api_settings(storage_root=frames), renderers=[pocl])) as c:
            body = _assert_degraded(c, "storage")
            assert body["problems"] == ["the frames' directory is not writable by the service"]
    finally:
        frames.chmod(0o700)


@pytest.mark.farm
def test_farm_health_follows_its_redis_and_its_workers(pocl: Renderer, tmp_path: Path) -> None:
    """No worker yet: degraded (workers). A live worker: ok. Redis frozen (SIGSTOP: it takes
    connections and answers nothing) or SIGKILLed: degraded (redis), answered within the
    Redis timeout. Redis back: ok once the worker's heartbeat is."""
    (tmp_path / "redis").mkdir()
    srv = RedisServer(tmp_path / "redis")  # skips without redis-server (fails under CI)
    srv.start()
    settings = api_settings(jobs_mode="farm", redis_url=srv.url, frame_lease_s=2.0)
    workers = Workers(srv.url, settings.frames_root, tmp_path)
    try:
        with TestClient(create_app(settings, renderers=[pocl])) as c:
            body = _assert_degraded(c, "workers")
            assert "no farm worker" in body["reasons"][0]["reason"]

            workers.start(1)
            wait_for(lambda: _get(c)[1]["status"] == "ok", 90, "the worker's heartbeat", 0.2)
            _assert_ok(c)

            assert srv.proc is not None
            os.kill(srv.proc.pid, signal.SIGSTOP)
            try:
                t0 = time.monotonic()
                body = _assert_degraded(c, "redis")
                took = time.monotonic() - t0
            finally:
                os.kill(srv.proc.pid, signal.SIGCONT)
            assert "did not answer within" in body["reasons"][0]["reason"], body
            print(f"\nhealth with Redis frozen: two answers in {took * 1000:.0f} ms")
            assert took < 2 * (2 * REDIS_TIMEOUT_S + 0.5), took
            wait_for(lambda: _get(c)[1]["status"] == "ok", 60, "Redis to answer again", 0.2)

            srv.kill()
            body = _assert_degraded(c, "redis")
            assert "cannot be reached" in body["reasons"][0]["reason"], body
            assert srv.url not in " ".join(body["problems"])
            took = max(_get(c)[2] for _ in range(3))
            print(f"health with Redis killed: answered in {took * 1000:.0f} ms")
            assert took < 2 * REDIS_TIMEOUT_S + 0.5, took
            assert workers.procs[0].poll() is None  # the worker waits for Redis

            srv.start()
            wait_for(lambda: _get(c)[1]["status"] == "ok", 60, "Redis and the worker", 0.2)
            _assert_ok(c)
    finally:
        workers.stop_all()
        srv.stop()
