"""The job manager: the only writer of job and frame state, in both modes.

SKELETON: the signatures and the contract the HTTP layer (server/api/jobs.py) and the
backends are written against. The bodies are being written (helper A owns this file).

It holds the job store (SQLite, WAL, under the data directory), applies every frame event
through :mod:`.states`, dispatches queued frames to its :class:`~.backend.Backend` in priority
order (higher ``priority`` first, then submission order, then frame order), keeping only a
small look-ahead in the backend so priority holds for jobs submitted later, and appends an
event to the job's event log in the same transaction as each change (the SSE stream replays
that log). On start it requeues frames that were running when the service stopped.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from .backend import Backend
from .model import JobDocument
from .states import FrameState, JobState


class JobNotFound(LookupError):
    """No job with that id (or it was deleted)."""


class FrameNotFound(LookupError):
    """The job has no frame with that number."""


class FrameNotReady(Exception):
    """The frame exists but has no EXR yet; ``state`` says why (queued, running, failed...)."""

    def __init__(self, frame: int, state: FrameState) -> None:
        super().__init__(f"frame {frame} is {state.value}, not done")
        self.frame = frame
        self.state = state


class JobConflict(Exception):
    """The request does not apply to the job as it is (retry with nothing failed; an
    Idempotency-Key reused with another document)."""


@dataclass(frozen=True)
class FrameView:
    frame: int
    state: FrameState
    attempts: int
    failures: int
    error: str | None
    started_at: float | None
    finished_at: float | None
    render_s: float | None
    worker: str | None
    bytes: int | None
    sha256: str | None


@dataclass(frozen=True)
class JobView:
    """The job resource (GET /v1/jobs/{id}); times are Unix seconds."""

    id: str
    name: str
    priority: int
    state: JobState
    created_at: float
    started_at: float | None
    finished_at: float | None
    cancel_requested: bool
    frame_count: int
    counts: dict[str, int]  # frames per FrameState value
    progress: float  # done frames / frame_count
    eta_s: float | None  # estimated seconds left (None until a frame finished)
    frames: list[FrameView] = field(default_factory=list)


@dataclass(frozen=True)
class Event:
    """One entry of a job's event log: ``id`` increases by one per job from 1."""

    id: int
    job_id: str
    type: str  # 'job' (state change) | 'frame.started' | 'frame.done' | 'frame.failed' | ...
    data: dict[str, Any]
    at: float


class JobManager:
    """Jobs: submit, look at, cancel, retry, delete; frames and events."""

    def __init__(
        self,
        store_path: Path,
        storage_root: Path,
        backend: Backend,
        *,
        max_failures: int = 3,
        clock: Callable[[], float] | None = None,
    ) -> None:
        raise NotImplementedError

    def start(self) -> None:
        """Open the store, requeue frames left running, start the backend and dispatching."""
        raise NotImplementedError

    def stop(self) -> None:
        raise NotImplementedError

    def submit(
        self, doc: JobDocument, idempotency_key: str | None = None
    ) -> tuple[JobView, bool]:
        """The job, and whether it was created now (False: the key was seen with the same
        document). Validates every frame first (model.FrameInvalid); JobConflict when the key
        was used with another document."""
        raise NotImplementedError

    def get(self, job_id: str, *, frames: bool = True) -> JobView:
        raise NotImplementedError

    def list(
        self, state: JobState | None = None, limit: int = 100, offset: int = 0
    ) -> list[JobView]:
        """Jobs newest first (without their frame lists)."""
        raise NotImplementedError

    def cancel(self, job_id: str) -> JobView:
        """Queued frames are canceled now, running ones at their next cancel poll."""
        raise NotImplementedError

    def retry(self, job_id: str) -> JobView:
        """Failed (and canceled) frames go back to the queue; JobConflict if there are none."""
        raise NotImplementedError

    def delete(self, job_id: str) -> None:
        """Cancels, then removes the job, its events and its files."""
        raise NotImplementedError

    def frame_path(self, job_id: str, frame: int) -> Path:
        """The finished frame's EXR; FrameNotFound, or FrameNotReady with its state."""
        raise NotImplementedError

    def events(self, job_id: str, after: int = 0) -> list[Event]:
        """The job's events with id > after, oldest first."""
        raise NotImplementedError

    def wait(self, job_id: str, after: int, timeout: float) -> list[Event]:
        """Blocks (a thread, not the event loop) until the job has events after ``after`` or
        ``timeout`` passes; the events (maybe none)."""
        raise NotImplementedError
