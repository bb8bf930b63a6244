"""An interactive render is not stuck behind a job: the scheduler's lanes through the real app.

While a 100-frame job keeps the only device busy, POST /v1/render waits for the frame in flight
and then goes first. The renderer is a turnstile around the real one: each render waits for a
token the test hands out, so "within one frame's time" is checked as an order of renders (the
interactive one is the next render after the frame in flight), not as a wall-clock figure;
bench/bench_interactive.py measures the same with the real renderer.
"""

from __future__ import annotations

import asyncio
import copy
import threading
from typing import Any

import pytest
from isomarch.server.app import create_app
from isomarch.server.render.engine import Renderer

from .helpers import api_settings, scene, serving, until

pytestmark = pytest.mark.anyio


@pytest.fixture
def anyio_backend() -> str:
    return "asyncio"


class Turnstile:
    """The real renderer, each call held until the test releases a token; logs the widths."""

    def __init__(self, real: Renderer) -> None:
        self.real = real
        self.device = real.device
        self.tokens = threading.Semaphore(0)
        self.log: list[int] = []
        self.held = 0

    def render(self, scene: Any, cancel: Any = None, field: Any = None) -> Any:
        self.held += 1
        try:
            while not self.tokens.acquire(timeout=0.01):
                if cancel is not None and cancel():
                    raise AssertionError("cancelled at the turnstile")
        finally:
            self.held -= 1
        self.log.append(scene.camera.width)
        return self.real.render(scene, cancel, field=field)


JOB_WIDTH, RENDER_WIDTH = 16, 20


async def test_an_interactive_render_waits_for_one_job_frame_then_goes_first(pocl: Renderer):
    gate = Turnstile(pocl)
    # the budget counts from the render's start: the wait behind the frame in flight is not in it
    settings = api_settings(max_job_frames=100, render_timeout_s=5.0, queue_timeout_s=60.0)
    app = create_app(settings, renderers=[gate])
    base = scene(**{"camera.width": JOB_WIDTH, "camera.height": 12,
                    "render.grid.resolution": 16})
    job = {"scene": base, "frames": [{"camera": {"position": [0.01 * k, 0, 4]}}
                                     for k in range(100)]}
    async with serving(app) as c:
        r = await c.post("/v1/jobs", json=job)
        assert r.status_code == 201, r.text
        job_id = r.json()["id"]
        await until(lambda: gate.held == 1, timeout=20)  # frame 0 on the device
        svc = app.state.service
        assert svc.scheduler.batch_waiting > 0  # and the job's next frames queued behind it

        doc = copy.deepcopy(base)
        doc["camera"]["width"] = RENDER_WIDTH
        render = asyncio.ensure_future(c.post("/v1/render", json=doc))
        await until(lambda: svc.scheduler.waiting == 1, timeout=20)
        gate.tokens.release()  # the frame in flight finishes ...
        await until(lambda: len(gate.log) == 1 and gate.held == 1, timeout=20)
        gate.tokens.release()  # ... and the next render on the device is the interactive one
        resp = await render
        assert resp.status_code == 200, resp.text
        assert gate.log[:2] == [JOB_WIDTH, RENDER_WIDTH]
        assert float(resp.headers["x-isomarch-queue-seconds"]) >= 0.0

        r = await c.post(f"/v1/jobs/{job_id}/cancel")
        assert r.status_code in (200, 202), r.text
        gate.tokens.release()
        await until(lambda: gate.held == 0, timeout=20)
