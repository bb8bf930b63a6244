"""The bounded queue (503 with Retry-After) and the time budget (504), on the real renderer.

The renderer is wrapped only to hold it still (a gate) or to make its cancel polls slow; the
render itself, and its cancellation between kernel launches, are the engine's own.
"""

from __future__ import annotations

import asyncio
import threading
import time
from typing import Any

import pytest
from isomarch.server.render.engine import Renderer
from isomarch.server.render.exr import decode_exr

from .helpers import SCENE, scene, serving, until

pytestmark = pytest.mark.anyio


@pytest.fixture
def anyio_backend() -> str:
    return "asyncio"


class Gated:
    """Holds every render at a gate until released, then renders for real."""

    def __init__(self, real: Renderer) -> None:
        self.real = real
        self.gate = threading.Event()
        self.entered = 0

    def render(self, scene: Any, cancel: Any = None, field: Any = None) -> Any:
        self.entered += 1
        self.gate.wait(20)
        return self.real.render(scene, cancel=cancel, field=field)


class SlowPolls:
    """Scenes 31 pixels wide get a cancel hook that takes `delay` per poll: a slow render."""

    def __init__(self, real: Renderer, delay: float) -> None:
        self.real = real
        self.delay = delay

    def render(self, scene: Any, cancel: Any = None, field: Any = None) -> Any:
        if scene.camera.width == 31 and cancel is not None:
            inner = cancel

            def cancel() -> bool:
                time.sleep(self.delay)
                return inner()

        return self.real.render(scene, cancel=cancel, field=field)


class Stubborn:
    """Scenes 31 pixels wide ignore cancellation and are held at a gate until ``release`` is
    set (a kernel that overruns), then rendered; other scenes render normally."""

    def __init__(self, real: Renderer) -> None:
        self.real = real
        self.entered = threading.Event()
        self.release = threading.Event()

    def render(self, scene: Any, cancel: Any = None, field: Any = None) -> Any:
        if scene.camera.width == 31:
            self.entered.set()
            self.release.wait(30)  # bounded only so a broken test cannot hang forever
            return self.real.render(scene)
        return self.real.render(scene, cancel=cancel, field=field)


async def test_a_full_queue_answers_503_with_retry_after(make_app, pocl: Renderer) -> None:
    gated = Gated(pocl)
    app = make_app(renderers=[gated], queue_size=1)
    pool = app.state.service.scheduler
    async with serving(app) as c:
        first = asyncio.create_task(c.post("/v1/render", json=SCENE))
        await until(lambda: gated.entered == 1)
        second = asyncio.create_task(c.post("/v1/render", json=SCENE))
        await until(lambda: pool.waiting == 1)
        health = (await c.get("/v1/health")).json()["queue"]
        assert health == {"devices": 1, "running": 1, "waiting": 1, "capacity": 2}

        third = await c.post("/v1/render", json=SCENE)
        assert third.status_code == 503
        assert int(third.headers["retry-after"]) >= 1
        body = third.json()
        assert body["code"] == "queue_full" and body["setting"] == "queue_size"
        assert body["limit"] == 2
        # load is shed once the body is read, before it is validated
        broken = await c.post("/v1/render", content=b"{", headers={"content-type": "x/y"})
        assert broken.status_code == 415
        broken = await c.post("/v1/render", json={"not": "a scene"})
        assert broken.status_code == 503
        # a check is never queued
        assert (await c.post("/v1/render/check", json=SCENE)).status_code == 200

        gated.gate.set()
        assert (await first).status_code == 200
        assert (await second).status_code == 200
        assert pool.running == 0 and pool.waiting == 0
        metrics = (await c.get("/metrics")).text
        assert 'isomarch_errors_total{code="queue_full"} 2.0' in metrics


async def test_a_long_wait_for_a_device_answers_503(make_app, pocl: Renderer) -> None:
    gated = Gated(pocl)
    app = make_app(renderers=[gated], queue_size=4, queue_timeout_s=0.2)
    async with serving(app) as c:
        first = asyncio.create_task(c.post("/v1/render", json=SCENE))
        await until(lambda: gated.entered == 1)
        r = await c.post("/v1/render", json=SCENE)
        assert r.status_code == 503 and "queue_timeout_s" in r.json()["message"]
        assert "retry-after" in r.headers
        gated.gate.set()
        assert (await first).status_code == 200


async def test_a_render_over_budget_is_stopped_by_the_engine(make_app) -> None:
    """A budget no render can meet: the engine's first cancel poll stops it."""
    app = make_app(render_timeout_s=1e-6)
    async with serving(app) as c:
        for method in ("grid", "march"):
            r = await c.post("/v1/render", json=scene(**{"render.method": method}))
            assert r.status_code == 504, r.text
            body = r.json()
            assert body["code"] == "render_timeout"
            assert body["setting"] == "render_timeout_s" and body["limit"] == 1e-6
            assert "stopped" in body["message"]
        assert app.state.service.scheduler.running == 0
        assert 'isomarch_renders_total{outcome="timeout"} 2.0' in (await c.get("/metrics")).text


async def test_after_a_timeout_the_service_goes_on(make_app, pocl: Renderer) -> None:
    # one poll's delay is over the budget: the render is stopped at its first poll, however
    # few it makes (a grid the renderer has prepared before is polled once, per band)
    app = make_app(renderers=[SlowPolls(pocl, delay=0.3)], render_timeout_s=0.25)
    async with serving(app) as c:
        slow = await c.post("/v1/render", json=scene(**{"camera.width": 31}))
        assert slow.status_code == 504, slow.text
        assert "stopped" in slow.json()["message"]
        for _ in range(2):
            r = await c.post("/v1/render", json=SCENE)
            assert r.status_code == 200, r.text
        assert (await c.get("/v1/health")).status_code == 200


async def test_a_kernel_that_overruns_the_grace_is_abandoned(make_app, pocl: Renderer) -> None:
    """The response does not wait for a render that overruns budget + grace: it is answered
    while that render is still held; the device comes back only when the render returns."""
    stubborn = Stubborn(pocl)
    app = make_app(renderers=[stubborn], render_timeout_s=0.1, render_grace_s=0.1)
    pool = app.state.service.scheduler
    async with serving(app) as c:
        try:
            r = await c.post("/v1/render", json=scene(**{"camera.width": 31}))
            assert stubborn.entered.is_set(), "the render never started"
            assert not stubborn.release.is_set()
            assert r.status_code == 504, r.text
            assert "abandoned" in r.json()["message"], "the response waited for the render"
            assert pool.running == 1, "the device is still busy with the abandoned render"
        finally:
            stubborn.release.set()
        await until(lambda: pool.running == 0)
        assert (await c.post("/v1/render", json=SCENE)).status_code == 200


async def test_concurrent_renders_all_succeed(make_app) -> None:
    app = make_app(queue_size=8)
    async with serving(app) as c:
        rs = await asyncio.gather(*(c.post("/v1/render", json=SCENE) for _ in range(6)))
    assert [r.status_code for r in rs] == [200] * 6
    alphas = [decode_exr(r.content)[1]["A"] for r in rs]
    assert all((a == alphas[0]).all() for a in alphas)
