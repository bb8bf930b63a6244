"""What the routes share: the service object and its ``Annotated`` dependency."""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from typing import Annotated, Any, TypeVar

import anyio
from fastapi import Depends, Request

from ..jobs.manager import JobManager
from ..render.scheduler import Scheduler
from ..settings import Settings
from .observe import Metrics

T = TypeVar("T")


@dataclass
class Service:
    """Everything create_app() wires together, built once per app."""

    settings: Settings
    #: the only path to the devices, for renders and (embedded) job frames alike
    scheduler: Scheduler
    metrics: Metrics
    list_devices: Callable[[], list[dict[str, Any]]]
    #: names of the devices the renderers run on, to mark them in GET /v1/devices
    selected_devices: list[str]
    version: str
    #: the jobs: the only writer of job and frame state
    jobs: JobManager
    #: threads the job streams block in while they wait for news (their own, so that open
    #: streams never take the threads the other routes run on); made by the app's lifespan
    stream_limiter: anyio.CapacityLimiter | None = None


async def in_thread(fn: Callable[..., T], *args: Any) -> T:
    """``fn(*args)`` on a worker thread (the job store is SQLite, files are files), so the
    event loop never blocks on it."""
    return await anyio.to_thread.run_sync(lambda: fn(*args))


def get_service(request: Request) -> Service:
    return request.app.state.service


ServiceDep = Annotated[Service, Depends(get_service)]
