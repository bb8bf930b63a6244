"""A client that goes away mid-render frees its device: the route cancels the render.

The renderer here is a stand-in that holds the render, polling its cancel hook the way the
engine polls between launches, until it is cancelled; the client is a socket closed once the
render has started (tests/render/test_engine.py checks that the engine itself stops within a
launch of a cancel).
"""

from __future__ import annotations

import json
import socket
import threading
import time
from collections.abc import Iterator
from typing import Any
from urllib.parse import urlsplit

import httpx
import pytest
from isomarch.server.app import create_app
from isomarch.server.render.engine import RenderCancelled

from .helpers import SCENE, api_settings, served_in_thread


class HeldRenderer:
    """While ``hold`` is set, holds each render until its cancel hook fires, polling it like the
    engine polls between launches: such a render never ends on its own, so only a cancel ends
    it before the test sets ``release``. Delegates the rest to a real renderer."""

    def __init__(self, real: Any) -> None:
        self.real = real
        self.hold = False
        self.entered = threading.Event()
        self.cancelled = threading.Event()
        self.release = threading.Event()

    def render(self, scene: Any, cancel: Any = None, field: Any = None) -> Any:
        if self.hold:
            self.entered.set()
            while not self.release.wait(0.02):
                if cancel is not None and cancel():
                    self.cancelled.set()
                    raise RenderCancelled("cancelled")
        return self.real.render(scene, cancel)


@pytest.fixture(scope="module")
def served(pocl) -> Iterator[tuple[str, HeldRenderer]]:
    held = HeldRenderer(pocl)
    try:
        with served_in_thread(
            create_app(api_settings(render_timeout_s=120), renderers=[held])
        ) as base:
            yield base, held
    finally:
        held.release.set()


def _running(base: str) -> int:
    return httpx.get(f"{base}/v1/health").json()["queue"]["running"]


def until(cond: Any, what: str, timeout: float = 30.0) -> None:
    """Polls ``cond``; the bound only keeps a broken service from hanging the test run."""
    deadline = time.monotonic() + timeout
    while not cond():
        assert time.monotonic() < deadline, what
        time.sleep(0.02)


def test_a_client_that_leaves_stops_its_render(served: tuple[str, HeldRenderer]) -> None:
    base, held = served
    url = urlsplit(base)
    body = json.dumps(SCENE).encode()
    request = (
        f"POST /v1/render HTTP/1.1\r\nHost: {url.netloc}\r\n"
        f"Content-Type: application/json\r\nContent-Length: {len(body)}\r\n\r\n"
    ).encode() + body
    held.hold = True
    try:
        with socket.create_connection((url.hostname, url.port)) as client:
            client.sendall(request)
            assert held.entered.wait(30), "the render never started"
        # the client has gone while its render runs; the render ends only if it is cancelled
        assert held.cancelled.wait(30), "the render went on after its client left"
        until(lambda: _running(base) == 0, "the device is still busy after the cancel")
    finally:
        held.hold = False
    metrics = httpx.get(f"{base}/metrics").text
    assert 'isomarch_renders_total{outcome="abandoned"} 1.0' in metrics
    r = httpx.post(f"{base}/v1/render", json=SCENE, timeout=60)
    assert r.status_code == 200 and r.headers["content-type"] == "image/x-exr"
