"""The embedded backend: frames rendered on worker threads inside the service process.

One worker thread per renderer (one per OpenCL device), all taking tasks from one priority
queue: highest ``priority`` first, then the order they were submitted in (the manager submits
in its dispatch order). A renderer keeps its built programs across frames, so frames 2..n of
a job reuse the program frame 1 built (``program_cached`` in the frame's stats).

A task revoked before it starts is dropped; one revoked while it renders sees its cancel hook
turn true, and the renderer stops at its next poll with its cancellation error, which the
worker reports as ``canceled``. Nothing here imports OpenCL: that error's class is passed in
(``cancelled``), the way the render pool takes it.
"""

from __future__ import annotations

import heapq
import itertools
import logging
import os
import socket
import threading
from collections.abc import Sequence
from pathlib import Path
from typing import Any

from .backend import FrameReport, FrameTask, RendererLike, Report, TaskCancelled, run_task

log = logging.getLogger("isomarch.jobs")


def default_worker_prefix() -> str:
    """'<hostname>-<pid>': what this process's embedded workers are named after."""
    return f"{socket.gethostname() or 'localhost'}-{os.getpid()}"


class LocalBackend:
    """Runs frame tasks on one thread per renderer; see the module docstring."""

    def __init__(
        self,
        renderers: Sequence[RendererLike],
        storage_root: Path,
        *,
        cancelled: type[BaseException] | tuple[type[BaseException], ...] = (),
        name: str | None = None,
    ) -> None:
        if not renderers:
            raise ValueError("the embedded backend needs at least one renderer")
        self.renderers = list(renderers)
        self.storage_root = Path(storage_root)
        extra = cancelled if isinstance(cancelled, tuple) else (cancelled,)
        self.cancelled: tuple[type[BaseException], ...] = (TaskCancelled, *extra)
        #: workers are '<name>-<n>': by default '<hostname>-<pid>', so the workers of two
        #: servers (on one host or two) never share a name in a frame's record
        self.name = name if name is not None else default_worker_prefix()
        self._cond = threading.Condition()
        self._heap: list[tuple[int, int, FrameTask]] = []
        self._order = itertools.count()
        self._queued: set[str] = set()  # keys in the heap, not revoked
        self._running: dict[str, threading.Event] = {}  # key -> its revoke flag
        self._shutdown = threading.Event()
        self._threads: list[threading.Thread] = []
        self._report: Report | None = None

    @property
    def workers(self) -> int:
        return len(self.renderers)

    def start(self, report: Report) -> None:
        if self._threads:
            raise RuntimeError("the embedded backend is already started")
        self._report = report
        self._shutdown.clear()
        for i, renderer in enumerate(self.renderers):
            t = threading.Thread(
                target=self._work,
                args=(renderer, f"{self.name}-{i}"),
                name=f"isomarch-jobs-{self.name}-{i}",
                daemon=True,
            )
            t.start()
            self._threads.append(t)

    def submit(self, task: FrameTask) -> None:
        with self._cond:
            if task.key in self._queued or task.key in self._running:
                return  # the same attempt twice: it runs once
            heapq.heappush(self._heap, (-task.priority, next(self._order), task))
            self._queued.add(task.key)
            self._cond.notify()

    def revoke(self, task_key: str) -> bool:
        with self._cond:
            if task_key in self._queued:
                self._queued.discard(task_key)  # the heap entry is skipped when popped
                return True
            flag = self._running.get(task_key)
            if flag is not None:
                flag.set()
            return False

    def stop(self) -> None:
        """Stops the workers: queued tasks are dropped, running ones stop at their next cancel
        poll without a report (the manager requeues them at its next start)."""
        self._shutdown.set()
        with self._cond:
            self._heap.clear()
            self._queued.clear()
            self._cond.notify_all()
        for t in self._threads:
            t.join(timeout=30)
            if t.is_alive():
                log.warning("worker %s did not stop within 30 s", t.name)
        self._threads = []

    @property
    def pending(self) -> int:
        """Tasks waiting for a worker."""
        with self._cond:
            return len(self._queued)

    def _next(self) -> tuple[FrameTask, threading.Event] | None:
        with self._cond:
            while True:
                if self._shutdown.is_set():
                    return None
                while self._heap:
                    _, _, task = heapq.heappop(self._heap)
                    if task.key in self._queued:
                        self._queued.discard(task.key)
                        flag = threading.Event()
                        self._running[task.key] = flag
                        return task, flag
                self._cond.wait()

    def _send(self, report: FrameReport) -> None:
        assert self._report is not None
        try:
            self._report(report)
        except Exception:
            log.exception("the report callback failed on %s %s", report.kind, report.job_id)

    def _work(self, renderer: RendererLike, worker: str) -> None:
        while True:
            got = self._next()
            if got is None:
                return
            task, revoked = got

            def cancel(revoked: threading.Event = revoked) -> bool:
                return revoked.is_set() or self._shutdown.is_set()

            def report(kind: str, task: FrameTask = task, **kw: Any) -> None:
                self._send(FrameReport(task.job_id, task.frame, task.attempt, kind, worker, **kw))

            try:
                report("started")
                try:
                    stats = run_task(renderer, task, self.storage_root, cancel)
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
                with self._cond:
                    self._running.pop(task.key, None)
