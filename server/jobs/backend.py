"""What the job manager hands to workers and what it hears back, in both modes.

The manager (the only writer of job state) turns queued frames into :class:`FrameTask` s and
submits them to a :class:`Backend`: the embedded one runs them on in-process worker threads,
the farm one enqueues them on RQ for ``isomarch-server worker`` processes anywhere. Workers
never touch the job store; they render with :func:`run_task` and the backend passes their
:class:`FrameReport` s to the manager's callback, which applies them through the state machine.
A report for an attempt the manager no longer expects (a worker presumed dead that comes back)
is dropped there, so a frame is counted once whatever the workers do.

Nothing here knows OpenCL: a worker's renderer is anything with ``render(scene, cancel)``
(render/scheduler.py's :class:`RendererLike`).
"""

from __future__ import annotations

import hashlib
import json
import os
import tempfile
import time
from collections.abc import Callable
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any, Literal, Protocol

from ..render.scheduler import RendererLike


@dataclass(frozen=True)
class FrameTask:
    """One attempt at one frame: everything a worker on another machine needs."""

    job_id: str
    frame: int
    attempt: int
    priority: int
    #: the frame's whole scene document (JSON-able), already validated at submission
    scene: dict[str, Any]
    #: where the EXR goes, relative to the storage root
    output: str
    #: the kernel spec key of the job (one per job: workers keep that program built)
    spec: str = ""

    @property
    def key(self) -> str:
        """'job/frame/attempt': unique per attempt, the id of its RQ job in farm mode."""
        return f"{self.job_id}/{self.frame}/{self.attempt}"

    def to_json(self) -> str:
        return json.dumps(asdict(self), separators=(",", ":"))

    @classmethod
    def from_json(cls, text: str) -> FrameTask:
        return cls(**json.loads(text))


ReportKind = Literal["started", "done", "failed", "canceled", "lost", "requeued"]


@dataclass(frozen=True)
class FrameReport:
    """What became of a task: ``started``, then one of ``done``, ``failed``, ``canceled``
    (the worker saw the cancel and stopped), ``lost`` (the worker vanished: counted as a
    failure) or ``requeued`` (the backend lost track of it for reasons of its own, such as a
    farm's Redis that was unreachable or lost its data: a new attempt, no failure counted;
    it may come before any ``started``)."""

    job_id: str
    frame: int
    attempt: int
    kind: ReportKind
    worker: str = ""
    at: float = field(default_factory=time.time)
    error: str | None = None
    #: render statistics, plus 'bytes' and 'sha256' of the written file, on done
    stats: dict[str, Any] | None = None


Report = Callable[[FrameReport], None]


class Backend(Protocol):
    """Runs frame tasks somewhere and reports on them."""

    def start(self, report: Report) -> None:
        """Begin running tasks; every report goes to ``report`` (from any thread)."""

    def submit(self, task: FrameTask) -> None:
        """Queue ``task`` to run once (highest ``priority`` first where the backend can)."""

    def revoke(self, task_key: str) -> bool:
        """Drop a task that has not started (True if it was dropped); a running one is asked
        to stop at its next cancel poll."""

    @property
    def workers(self) -> int:
        """How many frames can run at once (for the manager's look-ahead and time estimates)."""

    def stop(self) -> None:
        """Stop the workers; tasks in flight are left for the manager to requeue on start."""


class TaskCancelled(Exception):
    """The task's cancel hook fired (the job was canceled)."""


def atomic_write(path: Path, data: bytes) -> None:
    """``data`` at ``path``, never half written: a temporary file in the same directory,
    flushed to disk, then renamed over ``path`` (atomic on POSIX, also on shared storage that
    honours rename)."""
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=".part")
    try:
        with os.fdopen(fd, "wb") as fh:
            fh.write(data)
            fh.flush()
            os.fsync(fh.fileno())
        os.replace(tmp, path)
    except BaseException:
        try:
            os.unlink(tmp)
        except FileNotFoundError:
            pass
        raise


def run_task(
    renderer: RendererLike,
    task: FrameTask,
    root: Path,
    cancel: Callable[[], bool] | None = None,
) -> dict[str, Any]:
    """Renders ``task`` and writes its EXR under ``root``; the stats of a done report.

    The renderer's cancellation error propagates; the caller maps it to a ``canceled``
    report."""
    from ..render.scene import Scene  # the scene model only: no OpenCL here

    t0 = time.perf_counter()
    scene = Scene.model_validate(task.scene)
    frame = renderer.render(scene, cancel)
    data = frame.to_exr(job=task.job_id, frame=task.frame)  # the EXR header names both
    atomic_write(root / task.output, data)
    stats = {k: v for k, v in frame.stats.items() if isinstance(v, (int, float, str, bool))}
    stats.update(
        bytes=len(data),
        sha256=hashlib.sha256(data).hexdigest(),
        wall_s=time.perf_counter() - t0,
    )
    return stats


def frame_output(job_id: str, frame: int) -> str:
    """Where frame ``frame`` of job ``job_id`` lives under the storage root."""
    return f"jobs/{job_id}/frame_{frame:06d}.exr"
