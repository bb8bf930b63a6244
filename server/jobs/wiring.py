"""The job manager the service runs, from its settings: the store under ``data_dir``, frames
under ``frames_root``, and the backend ``jobs_mode`` names."""

from __future__ import annotations

from collections.abc import Callable, Sequence
from typing import TYPE_CHECKING

from ..render.scheduler import Scheduler
from .backend import Backend, RendererLike
from .embedded import LocalBackend
from .manager import JobManager

if TYPE_CHECKING:
    from ..settings import Settings

#: the job store's file name under the data directory
STORE_NAME = "jobs.sqlite3"


def make_backend(
    settings: Settings,
    devices: Scheduler | Sequence[RendererLike],
    cancelled: type[BaseException] | tuple[type[BaseException], ...],
) -> Backend:
    """The embedded backend on ``devices`` (the service's scheduler, or renderers of its own),
    or the farm's RQ backend (the farm is imported only then: it needs rq and redis)."""
    if settings.jobs_mode == "farm":
        from .farm import RQBackend

        return RQBackend.from_settings(settings)
    return LocalBackend(devices, settings.frames_root, cancelled=cancelled)


def make_manager(
    settings: Settings,
    devices: Scheduler | Sequence[RendererLike],
    cancelled: type[BaseException] | tuple[type[BaseException], ...],
    *,
    clock: Callable[[], float] | None = None,
) -> JobManager:
    """The job manager of ``settings`` (not started: call ``start()``)."""
    return JobManager(
        settings.data_dir / STORE_NAME,
        settings.frames_root,
        make_backend(settings, devices, cancelled),
        max_failures=settings.frame_max_failures,
        clock=clock,
        min_free_bytes=settings.min_free_disk_bytes,
    )
