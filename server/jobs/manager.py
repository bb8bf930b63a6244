"""The job manager: the only writer of job and frame state, in both modes.

It holds the job store (:mod:`.store`: SQLite, WAL, under the data directory), applies every
frame event through :mod:`.states`, dispatches queued frames to its :class:`~.backend.Backend`
in priority order (higher ``priority`` first, then submission order, then frame order), keeping
only a small look-ahead in the backend so priority holds for jobs submitted later, and appends
an event to the job's event log in the same transaction as each change (the SSE stream replays
that log). On start it requeues frames that were running when the service stopped.

Each task handed to the backend has an attempt number, greater than any the frame had before
(kept in the store, so it never repeats, across restarts too; a retry skips one, so tasks of
before the retry are all stale); a report is applied only if it is about the frame's current
attempt, so a worker presumed dead that comes back, or a task revoked too late, changes nothing.

Frames are named by their number, ``first_frame + k`` for the document's k-th frame (the
store's key, the events', the output file's and the EXR header's). A job records the stored
mesh files its frames name (:mod:`.meshstore`); :meth:`JobManager.delete_mesh` refuses one
that an unfinished job names, under the lock a submission checks its files under.

Events (``Event.type``, ``Event.data``; ``frame`` is always the frame's number):

- ``job``: ``{"state"}``, whenever the job's derived state changes (first: queued, at
  submission); a finished job's last event is its terminal ``job`` event.
- ``frame.started``: ``{"frame", "attempt", "worker"}``.
- ``frame.done``: ``{"frame", "attempt", "worker", "render_s", "total_s", "bytes", "sha256"}``.
- ``frame.failed``: ``{"frame", "attempt", "error", "retry", "failures", "lost", "worker"}``;
  ``retry`` says whether it went back to the queue (False: the retry limit is spent).
- ``frame.canceled``: ``{"frame"}`` (queued frames at cancel), plus ``"attempt"`` for a running
  one that stopped.
- ``frame.queued``: ``{"frame", "reason"}``: ``retry`` (POST retry), ``restart`` (it was running
  when the service stopped), ``backend`` (the backend lost track of the running frame for
  reasons no render caused, such as a farm's Redis that was unreachable or lost its data; with
  ``"attempt"`` and ``"error"`` saying what happened): a new attempt, no failure counted.
"""

from __future__ import annotations

import builtins
import functools
import hashlib
import json
import logging
import shutil
import threading
import time
import uuid
from collections import OrderedDict
from collections.abc import Callable, Iterator, Sequence
from contextlib import contextmanager, suppress
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from ..render.mesh import Points
from ..render.scene import Scene
from ..render.spec import KernelSpec
from .backend import Backend, FrameReport, FrameTask, frame_output
from .meshstore import MESHES_DIR, MeshInfo, MeshInUse, MeshMissing, MeshStore
from .model import JobDocument, MethodPin, check_frames, merge_patch
from .states import (
    JOB_TERMINAL,
    TERMINAL,
    FrameState,
    FrameStatus,
    IllegalTransition,
    JobState,
    apply,
    job_state,
)
from .storage import FULL_ERRNOS, StorageFull, StorageHealth, is_disk_full
from .store import FrameRow, JobRow, JobStore

log = logging.getLogger("isomarch.jobs")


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


class MeshesGone(JobConflict):
    """A retry of a job whose stored mesh files (``missing``: their ids) were deleted since
    it finished: its frames could not render."""

    def __init__(self, job_id: str, missing: list[str]) -> None:
        super().__init__(
            f"job {job_id} names stored mesh file(s) that were deleted since it finished: "
            f"{', '.join(missing[:3])}{' ...' if len(missing) > 3 else ''}; upload them again "
            "(POST /v1/meshes) and retry"
        )
        self.missing = missing


@dataclass(frozen=True)
class FrameView:
    frame: int
    state: FrameState
    attempts: int
    failures: int
    error: str | None
    started_at: float | None
    finished_at: float | None
    #: seconds the renderer took (program, grid, trace): the frame's stats['total_s']
    render_s: float | None
    worker: str | None
    bytes: int | None
    sha256: str | None
    #: seconds from task start to the file written (render, EXR encoding, write)
    total_s: float | None = None
    #: the renderer's statistics of the finished frame (``program_cached``: the kernel program
    #: was already built on that worker)
    stats: dict[str, Any] | None = None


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
    #: the number of the first frame: frames are first_frame ... first_frame + frame_count - 1
    first_frame: int = 0
    #: render.method 'auto': the method the job's frames run and why (model.MethodPin)
    method_reason: str | None = None


@dataclass(frozen=True)
class Event:
    """One entry of a job's event log: ``id`` increases by one per job from 1."""

    id: int
    job_id: str
    type: str  # 'job' (state change) | 'frame.started' | 'frame.done' | 'frame.failed' | ...
    #: see the module docstring for each type's data
    data: dict[str, Any]
    at: float


_F = Any


def _writes(what: str) -> Callable[[_F], _F]:
    """A manager method that writes ``what``: a full disk there is :class:`StorageFull` (the
    HTTP layer's 507), and the manager's :attr:`~JobManager.storage` hears of it; a success
    tells it the disk has room again."""

    def wrap(fn: _F) -> _F:
        @functools.wraps(fn)
        def method(self: JobManager, *args: Any, **kwargs: Any) -> Any:
            try:
                out = fn(self, *args, **kwargs)
            except Exception as exc:
                if is_disk_full(exc):
                    self.storage.failed(what)
                    log.error("%s: the disk is full (%s)", what, exc)
                    raise StorageFull(what) from exc
                raise
            self.storage.ok()
            return out

        return method

    return wrap


class JobManager:
    """Jobs: submit, look at, cancel, retry, delete; frames and events.

    ``store_path`` is the SQLite job store (opened, and created if need be, here, so jobs can
    be submitted and read before :meth:`start`); frames are written under ``storage_root`` at
    :func:`~.backend.frame_output`, and stored mesh files kept under ``storage_root/meshes``
    (:attr:`meshes`: the workers read them there). ``clock`` gives the Unix times stored and
    shown (frozen in tests); waits use the monotonic clock. ``lookahead`` is how many tasks per
    backend worker may sit dispatched but not started: small, so a job of higher priority
    submitted later overtakes the queue after at most that many frames.
    """

    def __init__(
        self,
        store_path: Path,
        storage_root: Path,
        backend: Backend,
        *,
        max_failures: int = 3,
        clock: Callable[[], float] | None = None,
        lookahead: int = 2,
        new_id: Callable[[], str] | None = None,
        min_free_bytes: int = 0,
    ) -> None:
        if max_failures < 1:
            raise ValueError("max_failures must be at least 1")
        if lookahead < 1:
            raise ValueError("lookahead must be at least 1")
        self.storage_root = Path(storage_root)
        self.backend = backend
        self.max_failures = max_failures
        self.clock = clock or time.time
        self.lookahead = lookahead
        self._new_id = new_id or (lambda: uuid.uuid4().hex)
        self._store = JobStore(Path(store_path))
        #: stored mesh and point files, under the storage root that every worker shares
        self.meshes = MeshStore(self.storage_root / MESHES_DIR)
        #: the disks' state for GET /v1/health (a full disk, or one under min_free_bytes)
        self.storage = StorageHealth(
            {
                "the job store's disk": Path(store_path).parent,
                "the frames' disk": self.storage_root,
            },
            min_free_bytes=min_free_bytes,
        )
        # Every write to the store happens under this lock (so reads under it are a
        # consistent snapshot); the condition is notified after each committed change.
        self._lock = threading.RLock()
        self._changed = threading.Condition(self._lock)
        self._wake = threading.Event()
        self._active = False
        self._closed = False
        self._dispatcher: threading.Thread | None = None
        #: tasks handed to the backend whose 'started' has not come back, by (job, frame)
        self._dispatched: dict[tuple[str, int], FrameTask] = {}
        #: task keys of the frames running, by (job, frame)
        self._running: dict[tuple[str, int], str] = {}
        self._scenes: OrderedDict[str, dict[str, Any]] = OrderedDict()

    # ------------------------------------------------------------------ life cycle
    def start(self) -> None:
        """Requeue frames left running (the service stopped or was killed mid-frame: their
        workers are gone), then start the backend and dispatching."""
        with self._lock:
            if self._closed:
                raise RuntimeError("a stopped job manager cannot be started again")
            if self._active:
                return
            self._requeue_running()
            self._active = True
        self.backend.start(self._on_report)
        self._dispatcher = threading.Thread(
            target=self._dispatch_loop, name="isomarch-jobs-dispatch", daemon=True
        )
        self._dispatcher.start()
        self._wake.set()

    def stop(self) -> None:
        """Stops dispatching and the backend, and closes the store. Frames still running stay
        'running' in the store, for the next :meth:`start` to requeue; reports that arrive
        after this are dropped."""
        with self._lock:
            was_active, self._active = self._active, False
            self._closed = True
            self._changed.notify_all()
        self._wake.set()
        if self._dispatcher is not None:
            self._dispatcher.join(timeout=10)
        if was_active:
            self.backend.stop()
        with self._lock:
            self._dispatched.clear()
            self._running.clear()
            self._store.close()

    # ------------------------------------------------------------------ jobs
    @_writes("the job")
    def submit(
        self,
        doc: JobDocument,
        idempotency_key: str | None = None,
        *,
        frames: Sequence[tuple[str, str]] | None = None,
        meshes: Sequence[str] = (),
        method_reason: str | None = None,
    ) -> tuple[JobView, bool]:
        """The job, and whether it was created now (False: the key was seen with the same
        document). Validates every frame first (model.FrameInvalid, model.FrameFileInvalid),
        render.method 'auto' resolved once for all frames (model.MethodPin), unless ``frames``
        gives the caller's own check of them: ``(patch JSON, spec)`` per frame, from
        :func:`model.check_frames`, a MethodPin (its reason: ``method_reason``) and
        :func:`frame_spec` (the HTTP layer has them from its gates), with ``meshes`` the
        stored files they name; JobConflict when the key
        was used with another document. The stored files are looked at again, under the lock
        that a deletion of one takes, and recorded with the job (:class:`MeshMissing` if one
        is gone). Only each frame's patch is stored: its scene is built when it is
        dispatched."""
        document = doc.model_dump(mode="json", by_alias=True)
        digest = document_hash(document)
        if idempotency_key is not None:
            seen = self._seen(idempotency_key, digest)
            if seen is not None:
                return seen, False
        if frames is None:
            pin = MethodPin(doc.scene, self.meshes.points)
            checked = [pin.apply(f) for f in check_frames(doc, files=self.meshes.info)]
            frames = [(f.patch, frame_spec(f.scene)) for f in checked]
            meshes = sorted({f.file.id for f in checked if f.file is not None})
            method_reason = pin.reason
        if len(frames) != doc.frame_count:
            raise ValueError(f"{len(frames)} checked frames for a job of {doc.frame_count}")
        with self._lock:
            if idempotency_key is not None:
                seen = self._seen(idempotency_key, digest)  # a submission that raced this one
                if seen is not None:
                    return seen, False
            for mesh_id in meshes:
                if not self.meshes.exists(mesh_id):  # deleted since the frames were checked
                    raise MeshMissing(mesh_id)
            job_id = self._new_id()
            now = self.clock()
            with self._store.tx():
                self._store.insert_job(
                    job_id=job_id,
                    name=doc.name,
                    priority=doc.priority,
                    created_at=now,
                    idempotency_key=idempotency_key,
                    doc_hash=digest,
                    document=json.dumps(document, separators=(",", ":")),
                    frames=list(frames),
                    first_frame=doc.first_frame,
                    meshes=meshes,
                    method_reason=method_reason,
                )
                self._store.add_event(job_id, "job", {"state": JobState.queued.value}, now)
            self._changed.notify_all()
            view = self._view(job_id, frames=True)
        log.info("job %s submitted: %d frames, priority %d", job_id, len(frames), doc.priority)
        self._wake.set()
        return view, True

    def _seen(self, key: str, digest: str) -> JobView | None:
        with self._lock:
            job = self._store.job_by_key(key)
            if job is None:
                return None
            if job.doc_hash != digest:
                raise JobConflict(
                    f"Idempotency-Key {key!r} was used for job {job.id} with another document"
                )
            return self._view(job.id, frames=True)

    def get(self, job_id: str, *, frames: bool = True) -> JobView:
        with self._lock:
            return self._view(job_id, frames=frames)

    def list(
        self, state: JobState | None = None, limit: int = 100, offset: int = 0
    ) -> list[JobView]:
        """Jobs newest first (without their frame lists)."""
        with self._lock:
            counts = self._store.all_counts()
            views = [self._view_of(job, counts.get(job.id, {}), []) for job in self._store.jobs()]
        if state is not None:
            views = [v for v in views if v.state is state]
        return views[offset : offset + limit]

    @_writes("the cancel")
    def cancel(self, job_id: str) -> JobView:
        """Queued frames are canceled now, running ones at their next cancel poll. A job that
        is already finished (done, failed, canceled) is left as it is."""
        revoke: list[str] = []
        with self._lock:
            job = self._job(job_id)
            if self._state_of(job) in JOB_TERMINAL:
                return self._view(job_id, frames=True)
            now = self.clock()
            with self._changing(job):
                self._store.update_job(job_id, cancel_requested=1)
                for row in self._store.frames(job_id, (FrameState.queued, FrameState.running)):
                    new = apply(row.status, "cancel", max_failures=self.max_failures)
                    if new.state is FrameState.canceled:
                        self._store.put_frame(job_id, row.frame, new, finished_at=now)
                        self._event(job_id, "frame.canceled", {"frame": row.frame}, now)
                    else:
                        self._store.put_frame(job_id, row.frame, new)
            for key in [k for k in self._dispatched if k[0] == job_id]:
                revoke.append(self._dispatched.pop(key).key)
            revoke += [v for k, v in self._running.items() if k[0] == job_id]
        for task_key in revoke:
            self._revoke(task_key)
        log.info("job %s: cancel asked (%d tasks revoked)", job_id, len(revoke))
        return self.get(job_id)

    @_writes("the retry")
    def retry(self, job_id: str) -> JobView:
        """Failed (and canceled) frames go back to the queue; JobConflict if there are none."""
        with self._lock:
            job = self._job(job_id)
            rows = self._store.frames(job_id, (FrameState.failed, FrameState.canceled))
            if not rows:
                raise JobConflict(f"job {job_id} has no failed or canceled frames to retry")
            gone = [m for m in self._store.job_meshes(job_id) if not self.meshes.exists(m)]
            if gone:
                raise MeshesGone(job_id, gone)
            now = self.clock()
            with self._changing(job):
                self._store.update_job(job_id, cancel_requested=0)
                for row in rows:
                    new = apply(row.status, "retry", max_failures=self.max_failures)
                    # skipping an attempt number makes any report of a task of before stale
                    self._store.put_frame(
                        job_id, row.frame, new, finished_at=None, dispatches=row.dispatches + 1
                    )
                    self._event(
                        job_id, "frame.queued", {"frame": row.frame, "reason": "retry"}, now
                    )
            view = self._view(job_id, frames=True)
        log.info("job %s: %d frames retried", job_id, len(rows))
        self._wake.set()
        return view

    @_writes("the deletion")
    def delete(self, job_id: str) -> None:
        """Cancels, then removes the job, its events and its files."""
        self.cancel(job_id)
        with self._lock:
            self._job(job_id)
            self._store.delete_job(job_id)
            for key in [k for k in self._running if k[0] == job_id]:
                del self._running[key]
            self._scenes.pop(job_id, None)
            self._changed.notify_all()
        shutil.rmtree(self._job_dir(job_id), ignore_errors=True)
        log.info("job %s deleted", job_id)

    # ------------------------------------------------------------------ stored mesh files
    @_writes("the mesh file")
    def put_mesh(
        self, mesh_id: str, data: bytes, file_format: str, points: Points
    ) -> tuple[MeshInfo, bool]:
        """Stores an uploaded file (already read whole: ``points``) under its SHA-256
        ``mesh_id``; its record, and whether it is new (:meth:`MeshStore.put`)."""
        return self.meshes.put(mesh_id, data, file_format, points, now=self.clock())

    def mesh_users(self, mesh_id: str) -> Sequence[str]:
        """Ids of the jobs that name the stored file and are not finished (queued or
        running): while there is one, the file may not be deleted."""
        with self._lock:
            out = []
            for job_id in self._store.mesh_jobs(mesh_id):
                job = self._store.job(job_id)
                if job is not None and self._state_of(job) not in JOB_TERMINAL:
                    out.append(job_id)
            return out

    @_writes("the mesh file's deletion")
    def delete_mesh(self, mesh_id: str) -> None:
        """Removes a stored file: :class:`MeshMissing` if it is not stored, :class:`MeshInUse`
        while a job that is not finished names it (a submission naming it checks it under the
        same lock, so none slips in between). A finished job that named it keeps its frames;
        its retry is refused until the file is uploaded again."""
        with self._lock:
            if not self.meshes.exists(mesh_id):
                raise MeshMissing(mesh_id)
            users = self.mesh_users(mesh_id)
            if users:
                raise MeshInUse(mesh_id, users)
            self.meshes.remove(mesh_id)
        log.info("mesh file %s deleted", mesh_id)

    # ------------------------------------------------------------------ frames and events
    def frame_totals(self) -> tuple[dict[str, int], int]:
        """Frames of every stored job per state (zeros included), and the backend's workers
        (what the service's metrics show)."""
        totals = dict.fromkeys((s.value for s in FrameState), 0)
        for counts in self._store.all_counts().values():
            for state, n in counts.items():
                totals[state.value] += n
        return totals, self.backend.workers

    def frame_path(self, job_id: str, frame: int) -> Path:
        """The finished frame's EXR; FrameNotFound, or FrameNotReady with its state."""
        with self._lock:
            self._job(job_id)
            row = self._store.frame(job_id, frame)
        if row is None:
            raise FrameNotFound(f"job {job_id} has no frame {frame}")
        if row.status.state is not FrameState.done:
            raise FrameNotReady(frame, row.status.state)
        return self.storage_root / frame_output(job_id, frame)

    def events(self, job_id: str, after: int = 0) -> builtins.list[Event]:
        """The job's events with id > after, oldest first."""
        with self._lock:
            self._job(job_id)
            rows = self._store.events(job_id, after)
        return [Event(r.id, r.job_id, r.type, r.data, r.at) for r in rows]

    def wait(self, job_id: str, after: int, timeout: float) -> builtins.list[Event]:
        """Blocks (a thread, not the event loop) until the job has events after ``after`` or
        ``timeout`` passes; the events (maybe none). JobNotFound if the job does not exist
        when called; an empty list if it is deleted (or the manager stops) while waiting."""
        deadline = time.monotonic() + timeout
        with self._changed:
            if self._closed:
                return []
            first = True
            while True:
                if not first and (self._closed or self._store.job(job_id) is None):
                    return []
                found = self.events(job_id, after)
                if found:
                    return found
                first = False
                left = deadline - time.monotonic()
                if left <= 0:
                    return []
                self._changed.wait(left)

    # ------------------------------------------------------------------ views
    def _job(self, job_id: str) -> JobRow:
        job = self._store.job(job_id)
        if job is None:
            raise JobNotFound(f"no job {job_id}")
        return job

    def _state_of(self, job: JobRow, counts: dict[FrameState, int] | None = None) -> JobState:
        counts = self._store.counts(job.id) if counts is None else counts
        return job_state([s for s, n in counts.items() if n], job.cancel_requested)

    def _view(self, job_id: str, *, frames: bool) -> JobView:
        job = self._job(job_id)
        rows = self._store.frames(job_id) if frames else []
        return self._view_of(job, self._store.counts(job_id), rows)

    def _view_of(
        self, job: JobRow, counts: dict[FrameState, int], rows: builtins.list[FrameRow]
    ) -> JobView:
        counts = {s: counts.get(s, 0) for s in FrameState}
        done = counts[FrameState.done]
        left = counts[FrameState.queued] + counts[FrameState.running]
        mean = self._store.mean_total_s(job.id) if done else None
        if left == 0:
            eta: float | None = 0.0
        elif mean is None:
            eta = None
        else:
            eta = mean * left / max(1, self.backend.workers)
        return JobView(
            id=job.id,
            name=job.name,
            priority=job.priority,
            state=self._state_of(job, counts),
            created_at=job.created_at,
            started_at=job.started_at,
            finished_at=job.finished_at,
            cancel_requested=job.cancel_requested,
            frame_count=job.frame_count,
            counts={s.value: n for s, n in counts.items()},
            progress=done / job.frame_count if job.frame_count else 0.0,
            eta_s=eta,
            frames=[_frame_view(r) for r in rows],
            first_frame=job.first_frame,
            method_reason=job.method_reason,
        )

    # ------------------------------------------------------------------ changes
    @contextmanager
    def _changing(self, job: JobRow) -> Iterator[None]:
        """A transaction of frame changes of ``job``; at its end a 'job' event if the job's
        state changed (always the last event of the transaction), and the waiters woken."""
        before = self._state_of(job)
        with self._store.tx():
            yield
            now_job = self._job(job.id)
            after = self._state_of(now_job)
            if after is not before:
                now = self.clock()
                self._event(job.id, "job", {"state": after.value}, now)
                if after in JOB_TERMINAL:
                    self._store.update_job(job.id, finished_at=now)
                elif now_job.finished_at is not None:
                    self._store.update_job(job.id, finished_at=None)
                log.info("job %s: %s -> %s", job.id, before.value, after.value)
        self._changed.notify_all()

    def _event(self, job_id: str, type: str, data: dict[str, Any], at: float) -> int:
        return self._store.add_event(job_id, type, data, at)

    def _requeue_running(self) -> None:
        rows = self._store.running_frames()
        by_job: dict[str, list[FrameRow]] = {}
        for row in rows:
            by_job.setdefault(row.job_id, []).append(row)
        for job_id, frames in by_job.items():
            now = self.clock()
            with self._changing(self._job(job_id)):
                for row in frames:
                    new = apply(row.status, "requeue", max_failures=self.max_failures)
                    data = {"frame": row.frame, "attempt": row.dispatches, "reason": "restart"}
                    if new.state is FrameState.canceled:
                        self._store.put_frame(job_id, row.frame, new, finished_at=now)
                        self._event(job_id, "frame.canceled", data, now)
                    else:
                        self._store.put_frame(job_id, row.frame, new)
                        self._event(job_id, "frame.queued", data, now)
                    self._remove_partial(job_id, row.frame)
            log.warning(
                "job %s: %d frames left running at the last stop requeued", job_id, len(frames)
            )

    # ------------------------------------------------------------------ dispatch
    def _dispatch_loop(self) -> None:
        while True:
            self._wake.wait(timeout=1.0)
            self._wake.clear()
            if not self._active:
                return
            try:
                self._fill()
            except Exception:
                log.exception("dispatching frames failed; trying again")

    def _fill(self) -> None:
        """Tops the backend up to ``lookahead x workers`` tasks not yet started, taking queued
        frames in priority, submission and frame order."""
        # Tasks join _dispatched only once the transaction that counted their dispatch has
        # committed: a store error midway through a pass rolls the counts back, and a task
        # registered before it would be skipped by every later pass, never submitted.
        pending: dict[tuple[str, int], FrameTask] = {}
        with self._lock:
            if not self._active:
                return
            room = self.lookahead * max(1, self.backend.workers) - len(self._dispatched)
            if room <= 0:
                return
            with self._store.tx():
                for job_id, priority in self._store.queued_jobs():
                    taken = (*self._dispatched, *pending)
                    busy = sum(1 for k in taken if k[0] == job_id)
                    for row in self._store.queued_frames(job_id, room + busy):
                        key = (job_id, row.frame)
                        if key in self._dispatched or key in pending:
                            continue
                        try:
                            scene = merge_patch(self._base_scene(job_id), json.loads(row.patch))
                        except Exception:
                            # one job's unreadable frame must not stop the jobs behind it
                            log.exception("frame %s/%d cannot be built; skipped", *key)
                            break
                        attempt = row.dispatches + 1
                        self._store.set_dispatches(job_id, row.frame, attempt)
                        pending[key] = FrameTask(
                            job_id=job_id,
                            frame=row.frame,
                            attempt=attempt,
                            priority=priority,
                            scene=scene,
                            output=frame_output(job_id, row.frame),
                            spec=row.spec,
                        )
                        room -= 1
                        if room == 0:
                            break
                    if room == 0:
                        break
            self._dispatched.update(pending)
        tasks = list(pending.values())
        for task in tasks:
            try:
                self.backend.submit(task)
            except Exception:
                log.exception("submitting %s failed; it is dispatched again later", task.key)
                with self._lock:
                    if self._dispatched.get((task.job_id, task.frame)) is task:
                        del self._dispatched[(task.job_id, task.frame)]

    def _base_scene(self, job_id: str) -> dict[str, Any]:
        scene = self._scenes.get(job_id)
        if scene is None:
            scene = json.loads(self._job(job_id).document)["scene"]
            self._scenes[job_id] = scene
            while len(self._scenes) > 16:
                self._scenes.popitem(last=False)
        else:
            self._scenes.move_to_end(job_id)
        return scene

    def _revoke(self, key: str) -> None:
        try:
            self.backend.revoke(key)
        except Exception:
            log.exception("revoking %s failed", key)

    # ------------------------------------------------------------------ reports
    def _on_report(self, report: FrameReport) -> None:
        """The backend's callback (any thread): the report applied through the state machine,
        or dropped when it is not about the frame's current attempt."""
        key = (report.job_id, report.frame)
        task_key = f"{report.job_id}/{report.frame}/{report.attempt}"
        stray = False
        if report.kind == "failed" and _disk_full_report(report.error):
            self.storage.failed("a frame's file")
        with self._lock:
            if not self._active:
                log.info("report %s %s after stop dropped", task_key, report.kind)
                return
            row = self._store.frame(*key)
            if row is None:
                log.info("report %s %s for a deleted job dropped", task_key, report.kind)
                if report.kind == "done":
                    out = self.storage_root / frame_output(*key)
                    out.unlink(missing_ok=True)
                    with suppress(OSError):
                        out.parent.rmdir()
                return
            if report.attempt != row.dispatches:
                log.warning(
                    "stale report %s %s dropped: frame %d is at attempt %d",
                    task_key,
                    report.kind,
                    report.frame,
                    row.dispatches,
                )
                stray = report.kind == "started"
            else:
                try:
                    self._apply_report(row, report)
                except IllegalTransition as exc:
                    log.warning("report %s %s dropped: %s", task_key, report.kind, exc)
                    stray = report.kind == "started"
        if stray:
            self._revoke(task_key)  # a task nobody waits for: stop it at its next poll
        self._fill()

    def _apply_report(self, row: FrameRow, r: FrameReport) -> None:
        job = self._job(row.job_id)
        now = self.clock()
        key = (r.job_id, r.frame)
        status = row.status
        if r.kind in ("canceled", "requeued") and status.state is FrameState.queued:
            # the task stopped (or was lost by the backend) before it started: the frame goes
            # out again as a new attempt
            log.info("task %s/%d/%d %s before it started", *key, r.attempt, r.kind)
            self._dispatched.pop(key, None)
            return
        started: FrameStatus | None = None
        if r.kind == "started" or status.state is FrameState.queued:
            # a result without its 'started' (a backend that lost it) implies the start
            started = status = apply(status, "start", max_failures=self.max_failures)
        final: FrameStatus | None = None
        if r.kind != "started":
            event = _REPORT_EVENTS.get(r.kind)
            if event is None:
                raise IllegalTransition(status.state, f"report kind {r.kind!r}")
            final = apply(status, event, error=r.error, max_failures=self.max_failures)
        data: dict[str, Any] = {"frame": r.frame, "attempt": r.attempt}
        with self._changing(job):
            if started is not None:
                self._store.put_frame(
                    job.id, r.frame, started, started_at=now, finished_at=None, worker=r.worker
                )
                self._event(job.id, "frame.started", {**data, "worker": r.worker}, now)
                if job.started_at is None:
                    self._store.update_job(job.id, started_at=now)
            if final is not None:
                self._finish(job.id, final, r, data, now)
        if started is not None:
            task = self._dispatched.pop(key, None)
            self._running[key] = task.key if task else f"{r.job_id}/{r.frame}/{r.attempt}"
        if final is not None and final.state is not FrameState.running:
            self._running.pop(key, None)
            self._dispatched.pop(key, None)

    def _finish(
        self, job_id: str, new: FrameStatus, r: FrameReport, data: dict[str, Any], now: float
    ) -> None:
        """Writes the outcome of a final report and its event."""
        terminal = new.state in TERMINAL
        if r.kind == "done":
            stats = dict(r.stats or {})
            self._store.put_frame(
                job_id,
                r.frame,
                new,
                finished_at=now,
                worker=r.worker,
                render_s=_num(stats.get("total_s")),
                total_s=_num(stats.get("wall_s")),
                bytes=stats.get("bytes"),
                sha256=stats.get("sha256"),
                stats=stats,
            )
            self._event(
                job_id,
                "frame.done",
                {
                    **data,
                    "worker": r.worker,
                    "render_s": _num(stats.get("total_s")),
                    "total_s": _num(stats.get("wall_s")),
                    "bytes": stats.get("bytes"),
                    "sha256": stats.get("sha256"),
                },
                now,
            )
            return
        self._store.put_frame(job_id, r.frame, new, finished_at=now if terminal else None)
        if r.kind == "requeued" and new.state is FrameState.queued:
            self._event(
                job_id, "frame.queued", {**data, "reason": "backend", "error": r.error}, now
            )
            return
        if new.state is FrameState.canceled:
            extra = {"error": new.error} if r.kind in ("failed", "lost") else {}
            self._event(job_id, "frame.canceled", {**data, **extra}, now)
        else:
            self._event(
                job_id,
                "frame.failed",
                {
                    **data,
                    "error": new.error,
                    "retry": new.state is FrameState.queued,
                    "failures": new.failures,
                    "lost": r.kind == "lost",
                    "worker": r.worker,
                },
                now,
            )

    # ------------------------------------------------------------------ files
    def _job_dir(self, job_id: str) -> Path:
        return (self.storage_root / frame_output(job_id, 0)).parent

    def _remove_partial(self, job_id: str, frame: int) -> None:
        """Removes the temporary files a killed write of the frame left (atomic_write's)."""
        out = self.storage_root / frame_output(job_id, frame)
        for part in out.parent.glob(f".{out.name}.*.part"):
            part.unlink(missing_ok=True)


#: the state machine event of each final report
_REPORT_EVENTS = {
    "done": "finish",
    "failed": "fail",
    "canceled": "stop",
    "lost": "lose",
    "requeued": "requeue",  # the backend's loss, not the render's: no failure counted
}


def document_hash(document: dict[str, Any]) -> str:
    """sha256 of the canonical JSON of a job document (keys sorted, no spaces): what an
    Idempotency-Key is bound to."""
    text = json.dumps(document, sort_keys=True, separators=(",", ":"), ensure_ascii=False)
    return hashlib.sha256(text.encode("utf-8")).hexdigest()


def frame_spec(scene: Scene) -> str:
    """The facts of a scene that select kernel code (render/spec.py, which imports no OpenCL),
    as text: the job's frames share it unless they animate one of them."""
    return KernelSpec.for_scene(scene).key()


def _disk_full_report(error: Any) -> bool:
    """Whether a worker's failure report is a full disk ('OSError: [Errno 28] ...')."""
    return isinstance(error, str) and any(f"[Errno {n}]" in error for n in FULL_ERRNOS)


def _num(v: Any) -> float | None:
    return float(v) if isinstance(v, (int, float)) and not isinstance(v, bool) else None


def _frame_view(r: FrameRow) -> FrameView:
    return FrameView(
        frame=r.frame,
        state=r.status.state,
        attempts=r.status.attempts,
        failures=r.status.failures,
        error=r.status.error,
        started_at=r.started_at,
        finished_at=r.finished_at,
        render_s=r.render_s,
        worker=r.worker,
        bytes=r.bytes,
        sha256=r.sha256,
        total_s=r.total_s,
        stats=r.stats,
    )
