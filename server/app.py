"""The one place that wires the service: settings -> renderers -> scheduler, jobs -> routes.

``create_app(settings)`` builds the renderers (one OpenCL context each, made once here, never
per request), the scheduler that is the only path to them (render/scheduler.py: renders in its
interactive lane, embedded job frames in its batch lane), the job manager (its store under
``settings.data_dir``), the metrics registry and the routers. The lifespan starts the
scheduler, renders the warm-up frame on each device, then starts the jobs (frames left running
by a stopped service are queued again); on shutdown the jobs stop first, then the scheduler.
Tests may hand in renderers they already hold, so that one OpenCL context serves many apps.
"""

from __future__ import annotations

import functools
import logging
from collections.abc import AsyncIterator, Callable, Sequence
from contextlib import asynccontextmanager
from importlib.metadata import PackageNotFoundError, version
from typing import Any

import anyio
from fastapi import FastAPI

from .api import devices, health, jobs, meshes, metrics, render, ui
from .api.deps import Service
from .api.errors import CatchAllMiddleware, install_handlers
from .api.observe import HealthStatusMiddleware, Metrics, ObserveMiddleware
from .api.openapi import install_openapi
from .jobs.lock import DataDirLock
from .jobs.manager import JobManager
from .jobs.wiring import make_manager
from .render.scene import Scene
from .render.scheduler import RendererLike, Scheduler
from .settings import Settings

log = logging.getLogger("isomarch.server")

#: threads the job streams (multipart frames, SSE events) may block in at once, waiting for news
STREAM_WAITERS = 64

#: A frame small enough to render in milliseconds: compiles the default kernel at start-up.
WARMUP_SCENE: dict[str, Any] = {
    "mesh": {"vertices": [[-0.4, 0, 0], [0.4, 0, 0]], "radius": 0.7, "strength": 1.0},
    "field": {"falloff": "soft", "threshold": 0.3},
    "camera": {"position": [0, 0, 4], "look_at": [0, 0, 0], "fov_y_deg": 40,
               "width": 8, "height": 6},
    "render": {"grid": {"resolution": 16}},
}


def _version() -> str:
    try:
        return version("isomarch")
    except PackageNotFoundError:  # pragma: no cover - running from a bare source tree
        return "0.0.0"


def _device_name(renderer: Any) -> str | None:
    """'platform: device' of a renderer, the way GET /v1/devices matches them."""
    dev = getattr(renderer, "device", None)
    try:
        return f"{dev.platform.name}: {dev.name.strip()}"  # type: ignore[union-attr]
    except AttributeError:
        name = getattr(renderer, "device_name", None)
        return name if isinstance(name, str) else None


def create_app(
    settings: Settings | None = None,
    *,
    renderers: Sequence[RendererLike] | None = None,
    list_devices: Callable[[], list[dict[str, Any]]] | None = None,
) -> FastAPI:
    """The ASGI app for ``settings`` (built from the environment when not given)."""
    settings = settings if settings is not None else Settings()
    from .render import engine  # the OpenCL side, imported only by whoever serves

    if renderers is None:
        renderers = [engine.Renderer(device=selector) for selector in settings.devices]
    scheduler = Scheduler(
        renderers,
        queue_size=settings.queue_size,
        queue_timeout_s=settings.queue_timeout_s,
        cancelled=engine.RenderCancelled,
    )
    m = Metrics()
    m.capacity.set(scheduler.capacity)

    def _gauges(s: Scheduler) -> None:
        m.queue_depth.set(s.waiting)
        m.running.set(s.running)

    scheduler.on_change = _gauges

    def _manager() -> JobManager:
        # embedded mode: job frames run on the scheduler's batch lane, behind the renders
        return make_manager(settings, scheduler, engine.RenderCancelled)

    service = Service(
        settings=settings,
        scheduler=scheduler,
        metrics=m,
        list_devices=list_devices or engine.list_devices,
        selected_devices=[n for n in map(_device_name, renderers) if n],
        version=_version(),
        jobs=_manager(),
    )
    lives = 0

    @asynccontextmanager
    async def lifespan(app: FastAPI) -> AsyncIterator[None]:
        nonlocal lives
        # One server per data directory (serve took it already; the lock is the process's):
        # before the job manager starts, whose start requeues the frames left running.
        lock = DataDirLock(settings.data_dir, port=settings.port).acquire()
        try:
            # A stopped manager has closed its store and does not start again; a second life
            # of the app (test clients, ASGI fuzzers enter the lifespan more than once) gets a
            # new one on the same store, which requeues what the last one left running.
            if lives:
                service.jobs = _manager()
            lives += 1
            async with _running(service.jobs):
                yield
        finally:
            lock.release()

    @asynccontextmanager
    async def _running(manager: JobManager) -> AsyncIterator[None]:
        scheduler.start()
        if settings.warmup:
            scene = Scene.model_validate(WARMUP_SCENE)
            def warm(renderer: RendererLike) -> bytes:
                return renderer.render(scene).to_exr()

            for i in range(len(scheduler.renderers)):
                await anyio.to_thread.run_sync(functools.partial(scheduler.run, warm, device=i))
            log.info("warm-up render done on %d renderer(s)", len(scheduler.renderers))
        service.stream_limiter = anyio.CapacityLimiter(STREAM_WAITERS)
        await anyio.to_thread.run_sync(manager.start)
        try:
            yield
        finally:
            await anyio.to_thread.run_sync(manager.stop)
            scheduler.stop()

    app = FastAPI(
        title="isomarch",
        version=service.version,
        lifespan=lifespan,
        docs_url=None,  # ui.install serves /docs with local swagger-ui files (no CDN)
        redoc_url=None,
    )
    app.state.service = service
    app.state.metrics = m
    app.state.token = settings.token.get_secret_value() if settings.token else None
    install_handlers(app)
    for module in (render, jobs, meshes, health, devices, metrics):
        app.include_router(module.router)
    ui.install(app)  # the job page at /ui and the API docs at /docs, from package files
    install_openapi(app)
    # Last added is outermost: ids and counting see every response, the 500 catch-all included.
    app.add_middleware(HealthStatusMiddleware, problems=lambda: service.jobs.storage.problems())
    app.add_middleware(CatchAllMiddleware)
    app.add_middleware(ObserveMiddleware, metrics=m)
    return app
