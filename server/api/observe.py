"""Prometheus metrics of one app (its own registry, so that several apps can live in one test
process) and the middleware that counts requests, assigns request ids and times them."""

from __future__ import annotations

import json
import re
import time
import uuid
from collections.abc import Callable

from prometheus_client import (
    CONTENT_TYPE_LATEST,
    CollectorRegistry,
    Counter,
    Gauge,
    Histogram,
    generate_latest,
)
from starlette.datastructures import MutableHeaders
from starlette.types import ASGIApp, Message, Receive, Scope, Send

_SECONDS = (0.005, 0.01, 0.025, 0.05, 0.1, 0.25, 0.5, 1, 2.5, 5, 10, 30, 60, 120, 300)
_REQUEST_ID = re.compile(r"^[A-Za-z0-9._-]{1,64}$")


class Metrics:
    """The service's metrics; names are prefixed ``isomarch_``."""

    content_type = CONTENT_TYPE_LATEST

    def __init__(self) -> None:
        self.registry = CollectorRegistry(auto_describe=True)
        r = self.registry
        self.requests = Counter(
            "isomarch_http_requests", "HTTP requests answered", ["method", "route", "status"],
            registry=r,
        )
        self.request_seconds = Histogram(
            "isomarch_http_request_seconds", "HTTP request wall time", ["method", "route"],
            buckets=_SECONDS, registry=r,
        )
        self.errors = Counter(
            "isomarch_errors", "Error responses by error code", ["code"], registry=r
        )
        self.renders = Counter(
            "isomarch_renders",
            "Renders by outcome (ok, timeout, failed, abandoned: the client left)",
            ["outcome"],
            registry=r,
        )
        self.render_seconds = Histogram(
            "isomarch_render_seconds",
            "Render stage times: queue (waiting for a device), prep, render, encode, total",
            ["stage"], buckets=_SECONDS, registry=r,
        )
        self.corners = Counter(
            "isomarch_corners_evaluated", "Grid corners evaluated by the field kernel",
            registry=r,
        )
        self.queue_depth = Gauge(
            "isomarch_render_queue_depth", "Renders waiting for a device", registry=r
        )
        self.running = Gauge(
            "isomarch_renders_running", "Renders on a device now", registry=r
        )
        self.capacity = Gauge(
            "isomarch_render_capacity", "Renders accepted at once (devices + queue places)",
            registry=r,
        )

        self.job_frames = Gauge(
            "isomarch_job_frames", "Frames of the stored jobs by state", ["state"], registry=r
        )
        self.job_workers = Gauge(
            "isomarch_job_workers", "Frames the job backend runs at once (embedded: devices; "
            "farm: live workers)", registry=r,
        )

    def exposition(self) -> bytes:
        return generate_latest(self.registry)


class ObserveMiddleware:
    """Gives each request an id (X-Request-Id, kept from the client when sane) and counts it.

    The route label is the matched route's template ("/v1/render"), or "unmatched", so that the
    label set stays bounded whatever paths clients send.
    """

    def __init__(self, app: ASGIApp, metrics: Metrics) -> None:
        self.app = app
        self.metrics = metrics

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        if scope["type"] != "http":
            await self.app(scope, receive, send)
            return
        given = next((v for k, v in scope["headers"] if k == b"x-request-id"), b"")
        given_s = given.decode("latin-1")
        rid = given_s if _REQUEST_ID.match(given_s) else uuid.uuid4().hex
        scope.setdefault("state", {})["request_id"] = rid
        t0 = time.perf_counter()
        status = 500

        async def send_wrapper(message: Message) -> None:
            nonlocal status
            if message["type"] == "http.response.start":
                status = message["status"]
                headers = MutableHeaders(scope=message)
                headers["X-Request-Id"] = rid
            await send(message)

        try:
            await self.app(scope, receive, send_wrapper)
        finally:
            route = scope.get("route")
            label = getattr(route, "path", None) or "unmatched"
            method = scope.get("method", "")
            self.metrics.requests.labels(method, label, str(status)).inc()
            self.metrics.request_seconds.labels(method, label).observe(time.perf_counter() - t0)



class HealthStatusMiddleware:
    """Puts what ``problems()`` says into GET /v1/health's 200 body: ``status: degraded`` and
    the ``problems`` list (a full or nearly full disk), so that a probe or an operator sees it
    while the routes that write answer 507. A healthy service's body passes through as is."""

    PATH = "/v1/health"

    def __init__(self, app: ASGIApp, problems: Callable[[], list[str]]) -> None:
        self.app = app
        self.problems = problems

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        if scope["type"] != "http" or scope.get("path") != self.PATH or scope.get("method") not in (
            "GET",
            "HEAD",
        ):
            await self.app(scope, receive, send)
            return
        start: Message | None = None
        chunks: list[bytes] = []

        async def buffer(message: Message) -> None:
            nonlocal start
            if message["type"] == "http.response.start":
                start = message
                return
            if message["type"] != "http.response.body" or start is None:
                await send(message)
                return
            chunks.append(message.get("body", b""))
            if message.get("more_body", False):
                return
            body = self._rewrite(start, b"".join(chunks))
            await send(start)
            await send({"type": "http.response.body", "body": body})

        await self.app(scope, receive, buffer)

    def _rewrite(self, start: Message, body: bytes) -> bytes:
        """The body to send (``start``'s Content-Length set to match)."""
        if start["status"] != 200:
            return body
        try:
            problems = self.problems()
        except Exception:  # the health answer never fails for want of its problems
            problems = ["the service could not look at its disks"]
        if not problems:
            return body
        try:
            doc = json.loads(body)
        except ValueError:
            return body
        doc["status"] = "degraded"
        doc["problems"] = [*doc.get("problems", []), *problems]
        out = json.dumps(doc, separators=(",", ":")).encode()
        MutableHeaders(scope=start)["Content-Length"] = str(len(out))
        return out
