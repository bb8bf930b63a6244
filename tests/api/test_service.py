"""GET /v1/health, GET /v1/devices and GET /metrics."""

from __future__ import annotations

import time

from fastapi.testclient import TestClient

from .helpers import SCENE, TEST_LIMITS, api_settings, scene


def test_health(client: TestClient) -> None:
    r = client.get("/v1/health")
    assert r.status_code == 200
    body = r.json()
    assert body["status"] == "ok"
    assert body["queue"] == {"devices": 1, "running": 0, "waiting": 0, "capacity": 9}
    assert body["limits"] == TEST_LIMITS
    assert body["jobs"]["mode"] == "embedded" and body["jobs"]["workers"] == 1
    assert set(body["jobs"]["frames"]) == {"queued", "running", "done", "failed", "canceled"}


def test_devices_lists_pocl_as_selected(client: TestClient) -> None:
    r = client.get("/v1/devices")
    assert r.status_code == 200
    devices = r.json()["devices"]
    pocl = [d for d in devices if d["platform"] == "Portable Computing Language"]
    assert pocl and pocl[0]["selected"] is True
    assert "CPU" in pocl[0]["type"]


def test_metrics_count_requests_renders_and_errors(make_app) -> None:
    with TestClient(make_app()) as c:
        assert c.post("/v1/render", json=SCENE).status_code == 200
        assert c.post("/v1/render", json=scene(**{"camera.width": 999})).status_code == 422
        text = c.get("/metrics").text
        assert c.get("/metrics").headers["content-type"].startswith("text/plain")
    assert 'isomarch_renders_total{outcome="ok"} 1.0' in text
    assert ('isomarch_http_requests_total{method="POST",route="/v1/render",status="200"} 1.0'
            in text)
    assert 'isomarch_errors_total{code="limit_exceeded"} 1.0' in text
    assert 'isomarch_render_seconds_count{stage="render"} 1.0' in text
    assert 'isomarch_render_seconds_count{stage="queue"} 1.0' in text
    assert "isomarch_render_queue_depth 0.0" in text
    assert "isomarch_render_capacity 9.0" in text
    assert "isomarch_corners_evaluated_total" in text


def test_metrics_show_job_frames_from_the_store(make_app) -> None:
    job = {"scene": SCENE, "frames": [{}, {"camera": {"position": [1, 0, 4]}}]}
    with TestClient(make_app()) as c:
        before = c.get("/metrics").text
        r = c.post("/v1/jobs", json=job)
        assert r.status_code == 201, r.text
        url = r.headers["location"]
        deadline = time.monotonic() + 60
        while c.get(url).json()["state"] != "done":
            assert time.monotonic() < deadline
            time.sleep(0.05)
        text = c.get("/metrics").text
        health = c.get("/v1/health").json()
    assert 'isomarch_job_frames{state="done"} 0.0' in before
    assert 'isomarch_job_frames{state="done"} 2.0' in text
    assert 'isomarch_job_frames{state="queued"} 0.0' in text
    assert "isomarch_job_workers 1.0" in text
    assert health["jobs"]["frames"]["done"] == 2 and health["jobs"]["frames"]["queued"] == 0


def test_unmatched_paths_share_one_label(make_app) -> None:
    with TestClient(make_app()) as c:
        for i in range(3):
            c.get(f"/random/{i}")
        text = c.get("/metrics").text
    assert 'route="unmatched",status="404"} 3.0' in text
    assert "/random/" not in text


def test_contexts_and_programs_are_made_once(monkeypatch) -> None:
    """create_app makes one Renderer (one OpenCL context) per device; requests reuse it and its
    built programs."""
    from isomarch.server.app import create_app
    from isomarch.server.render import engine

    made: list[engine.Renderer] = []

    class Counting(engine.Renderer):
        def __init__(self, *args, **kwargs) -> None:
            super().__init__(*args, **kwargs)
            made.append(self)

    monkeypatch.setattr(engine, "Renderer", Counting)
    with TestClient(create_app(api_settings(devices=["pocl"]))) as c:
        for _ in range(3):
            assert c.post("/v1/render", json=SCENE).status_code == 200
        assert c.post("/v1/render", json=scene(**{"render.channels": ["N"]})).status_code == 200
    assert len(made) == 1
    assert len(made[0].programs) == 2, "one program per kernel variant, not per request"
