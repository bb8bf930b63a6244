"""A client that goes away mid-render frees its device: the route cancels the render.

The renderer here is a stand-in that renders in many short steps and polls its cancel hook
between them, the way the engine polls between launches (tests/render/test_engine.py checks
that the engine itself stops within a launch of a cancel).
"""

from __future__ import annotations

import threading
import time
from collections.abc import Iterator
from typing import Any

import httpx
import pytest
from isomarch.server.app import create_app

from .helpers import SCENE, api_settings, served_in_thread


class SlowRenderer:
    """Takes ``seconds`` to render unless cancelled; delegates the rest to a real renderer."""

    def __init__(self, real: Any, seconds: float) -> None:
        self.real = real
        self.seconds = seconds
        self.slow = False
        self.cancelled = threading.Event()

    def estimate(self, scene: Any) -> dict[str, Any]:
        return self.real.estimate(scene)

    def render(self, scene: Any, cancel: Any = None) -> Any:
        if self.slow:
            end = time.monotonic() + self.seconds
            while time.monotonic() < end:
                if cancel is not None and cancel():
                    self.cancelled.set()
                    raise self.real_cancelled("cancelled")
                time.sleep(0.02)
        return self.real.render(scene, cancel)

    @property
    def real_cancelled(self) -> type[Exception]:
        from isomarch.server.render.engine import RenderCancelled

        return RenderCancelled


@pytest.fixture(scope="module")
def served(pocl) -> Iterator[tuple[str, SlowRenderer]]:
    slow = SlowRenderer(pocl, seconds=30.0)
    with served_in_thread(create_app(api_settings(render_timeout_s=120), renderers=[slow])) as b:
        yield b, slow


def test_a_client_that_leaves_stops_its_render(served: tuple[str, SlowRenderer]) -> None:
    base, slow = served
    slow.slow = True
    try:
        with pytest.raises(httpx.ReadTimeout):
            httpx.post(f"{base}/v1/render", json=SCENE, timeout=1.0)
        # a render that ran on would hold the device for 29 s more
        assert slow.cancelled.wait(3.0), "the render went on after its client left"
        deadline = time.monotonic() + 3.0
        while httpx.get(f"{base}/v1/health").json()["queue"]["running"]:
            assert time.monotonic() < deadline, "the device is still busy"
            time.sleep(0.02)
    finally:
        slow.slow = False
    metrics = httpx.get(f"{base}/metrics").text
    assert 'isomarch_renders_total{outcome="abandoned"} 1.0' in metrics
    r = httpx.post(f"{base}/v1/render", json=SCENE, timeout=60)
    assert r.status_code == 200 and r.headers["content-type"] == "image/x-exr"
