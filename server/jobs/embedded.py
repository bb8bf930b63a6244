"""The embedded backend: frames rendered on the service's own devices, between its renders.

Frames go to the batch lane of render/scheduler.py's :class:`Scheduler`, the one path to the
devices, which the service's interactive renders share: a device takes an interactive render
first and a frame only when none waits. Among frames: highest ``priority`` first, then the
order they were submitted in (the manager submits in its dispatch order). A renderer keeps its
built programs across frames, so frames 2..n of a job reuse the program frame 1 built
(``program_cached`` in the frame's stats).

A task revoked before it starts is dropped; one revoked while it renders sees its cancel hook
turn true, and the renderer stops at its next poll with its cancellation error, which the
worker reports as ``canceled``. Nothing here imports OpenCL: that error's class is passed in
(``cancelled``), the way the scheduler takes it.
"""

from __future__ import annotations

import logging
import os
import socket
import threading
from collections.abc import Sequence
from pathlib import Path
from typing import Any

from ..render.scheduler import Scheduler
from .backend import (
    FrameReport,
    FrameTask,
    RendererLike,
    Report,
    ReportKind,
    TaskCancelled,
    run_task,
)
from .meshstore import with_mesh_file

log = logging.getLogger("isomarch.jobs")


def default_worker_prefix() -> str:
    """'<hostname>-<pid>': what this process's embedded workers are named after."""
    return f"{socket.gethostname() or 'localhost'}-{os.getpid()}"


class LocalBackend:
    """Runs frame tasks on a :class:`Scheduler`'s devices; see the module docstring."""

    def __init__(
        self,
        devices: Scheduler | Sequence[RendererLike],
        storage_root: Path,
        *,
        cancelled: type[BaseException] | tuple[type[BaseException], ...] = (),
        name: str | None = None,
    ) -> None:
        extra = cancelled if isinstance(cancelled, tuple) else (cancelled,)
        self.cancelled: tuple[type[BaseException], ...] = (TaskCancelled, *extra)
        if isinstance(devices, Scheduler):
            self.scheduler, self._own = devices, False
        else:
            if not devices:
                raise ValueError("the embedded backend needs at least one renderer")
            # a backend of its own (tests, benchmarks): it starts and stops its scheduler
            self.scheduler, self._own = Scheduler(devices, cancelled=self.cancelled), True
        self.storage_root = Path(storage_root)
        #: workers are '<name>-<device>': by default '<hostname>-<pid>', so the workers of two
        #: servers (on one host or two) never share a name in a frame's record
        self.name = name if name is not None else default_worker_prefix()
        #: this backend's keys carry its prefix, so stop() drops its frames and no one else's
        self._prefix = f"{id(self):x}:"
        self._lock = threading.Lock()
        self._running: dict[str, threading.Event] = {}  # task key -> its revoke flag
        self._revoked: set[str] = set()  # revoked between the device's take and _work
        self._shutdown = threading.Event()
        self._report: Report | None = None

    @property
    def workers(self) -> int:
        return len(self.scheduler.renderers)

    def start(self, report: Report) -> None:
        if self._report is not None:
            raise RuntimeError("the embedded backend is already started")
        self._report = report
        self._shutdown.clear()
        if self._own:
            self.scheduler.start()

    def submit(self, task: FrameTask) -> None:
        with self._lock:
            if task.key in self._running:
                return  # the same attempt twice: it runs once
        # a second submit of a queued key is refused by the scheduler: it runs once
        def work(renderer: RendererLike, device: int) -> None:
            self._work(renderer, device, task)

        self.scheduler.submit(self._prefix + task.key, work, task.priority)

    def revoke(self, task_key: str) -> bool:
        if self.scheduler.revoke(self._prefix + task_key):
            return True
        key = self._prefix + task_key
        with self._lock:
            flag = self._running.get(task_key)
            if flag is None and self.scheduler.batch_busy(lambda k: k == key):
                self._revoked.add(task_key)  # on a device, not yet in _work: seen there
        if flag is not None:
            flag.set()
        return False

    def stop(self) -> None:
        """Stops the workers: queued tasks are dropped, running ones stop at their next cancel
        poll without a report (the manager requeues them at its next start)."""
        self._shutdown.set()
        mine = self._prefix
        self.scheduler.drop(lambda key: key.startswith(mine))
        if not self.scheduler.wait_batch_done(lambda key: key.startswith(mine), 30):
            log.warning("a frame of the embedded backend did not stop within 30 s")
        if self._own:
            self.scheduler.stop()
        self._report = None

    @property
    def pending(self) -> int:
        """Tasks waiting for a device (every backend's, on a shared scheduler)."""
        return self.scheduler.batch_waiting

    def _send(self, report: FrameReport) -> None:
        assert self._report is not None
        try:
            self._report(report)
        except Exception:
            log.exception("the report callback failed on %s %s", report.kind, report.job_id)

    def _work(self, renderer: RendererLike, device: int, task: FrameTask) -> None:
        if self._shutdown.is_set():
            return
        worker = f"{self.name}-{device}"
        revoked = threading.Event()
        with self._lock:
            self._running[task.key] = revoked
            if task.key in self._revoked:
                self._revoked.discard(task.key)
                revoked.set()

        def cancel() -> bool:
            return revoked.is_set() or self._shutdown.is_set()

        def report(kind: ReportKind, **kw: Any) -> None:
            self._send(FrameReport(task.job_id, task.frame, task.attempt, kind, worker, **kw))

        try:
            report("started")
            try:
                # a frame that names a stored mesh file reads it now, on its worker
                ready = with_mesh_file(task, self.storage_root)
                stats = run_task(renderer, ready, self.storage_root, cancel)
            except self.cancelled:
                if revoked.is_set() or not self._shutdown.is_set():
                    report("canceled")
                # else: stopped by the shutdown; the frame stays running in the store
            except Exception as exc:
                # the whole story (type, message, traceback) stays here, in the server's
                # log under the task's key; clients see a reason (api/jobs.py)
                log.warning(
                    "frame %s failed: %s: %s", task.key, type(exc).__name__, exc, exc_info=True
                )
                report("failed", error=f"{type(exc).__name__}: {exc}")
            else:
                report("done", stats=stats)
        finally:
            with self._lock:
                self._running.pop(task.key, None)
