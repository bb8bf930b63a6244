"""Farm mode: frames run on RQ, rendered by ``isomarch-server worker`` processes anywhere.

The service side is :class:`RQBackend`; the worker side is :func:`render_frame`, which RQ calls
inside a worker (``server/worker_command.py``) that holds one Renderer for its whole life.
They share one Redis and one storage root (the EXRs); nothing else passes between them.

Redis keys, all under ``isomarch:<queue>:`` (one farm per queue name):

``reports``
    a list of :class:`~.backend.FrameReport` JSON: workers append, the backend's one thread
    pops them in order and hands them to the manager.
``lease:<task key>``
    set by the worker when it starts a frame, with a TTL of the lease time, renewed every
    third of it while the frame renders, deleted with the final report. A started frame whose
    lease is gone without a final report was lost (the worker died, or lost its network):
    the backend reports ``lost`` and the manager queues a new attempt.
``cancel:<task key>``
    set by :meth:`RQBackend.revoke` for a frame that already left the queue; the worker's
    cancel hook (polled between kernel launches) sees it and the frame ends ``canceled``.

The ``started`` report and the lease are written in one transaction, and so are the final
report and the deletion of the lease: a lease that is gone without its final report in the
list therefore means a lost worker, never a report still on its way.

Priority: the manager hands over tasks in priority order a few at a time; here each task goes
to one of three RQ queues (``<queue>-high`` for priority > 0, ``<queue>``, ``<queue>-low`` for
priority < 0) that workers take from in that order, so a frame of a more urgent job that
arrives later still runs before the less urgent frames already waiting, and frames of one job
keep their order.
"""

from __future__ import annotations

import hashlib
import json
import logging
import os
import re
import socket
import threading
import time
from collections.abc import Callable
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

from .backend import FrameReport, FrameTask, RendererLike, Report, run_task

log = logging.getLogger(__name__)

DEFAULT_QUEUE = "isomarch"
#: how long a cancel key lives: longer than any frame takes
CANCEL_TTL_S = 24 * 3600
#: RQ keeps a finished job's record this long (seconds; the report carries what matters)
RESULT_TTL_S = 600
FAILURE_TTL_S = 24 * 3600

_SAFE_JOB_ID = re.compile(r"[A-Za-z0-9-]+")


def rq_job_id(task_key: str) -> str:
    """The RQ job id of a task key ('job/frame/attempt' -> 'im_job_frame_attempt').

    RQ ids may only hold letters, digits, '_' and '-'; a job id with anything else (or a '_',
    which would make the id ambiguous) is hashed instead."""
    parts = task_key.split("/")
    if len(parts) == 3 and all(_SAFE_JOB_ID.fullmatch(p) for p in parts):
        return "im_" + "_".join(parts)
    return "im_" + hashlib.sha256(task_key.encode()).hexdigest()[:32]


@dataclass(frozen=True)
class FarmKeys:
    """The Redis names one farm (one queue name) uses."""

    queue: str = DEFAULT_QUEUE

    @property
    def prefix(self) -> str:
        return f"isomarch:{self.queue}:"

    @property
    def reports(self) -> str:
        return self.prefix + "reports"

    def lease(self, task_key: str) -> str:
        return f"{self.prefix}lease:{task_key}"

    def cancel(self, task_key: str) -> str:
        return f"{self.prefix}cancel:{task_key}"

    def queue_for(self, priority: int) -> str:
        if priority > 0:
            return f"{self.queue}-high"
        if priority < 0:
            return f"{self.queue}-low"
        return self.queue

    @property
    def queues(self) -> list[str]:
        """Every queue of the farm, most urgent first (the order workers take from)."""
        return [f"{self.queue}-high", self.queue, f"{self.queue}-low"]


class FarmUnavailable(RuntimeError):
    """The farm's Redis cannot be reached (or its URL is not a Redis URL)."""


def redacted(url: str) -> str:
    """``url`` without its password, for messages."""
    from urllib.parse import urlsplit

    parts = urlsplit(url)
    if parts.password is None:
        return url
    netloc = parts.netloc.replace(f":{parts.password}@", ":***@", 1)
    return parts._replace(netloc=netloc).geturl()


def connect(url: str, socket_timeout: float | None = None) -> Any:
    """A Redis client for ``url`` that has answered a PING; :class:`FarmUnavailable` if not.

    ``socket_timeout`` bounds each command (None: no bound; a worker's RQ loop blocks on the
    queues for minutes)."""
    import redis

    try:
        conn = redis.Redis.from_url(
            url, socket_connect_timeout=5, socket_timeout=socket_timeout, health_check_interval=30
        )
        conn.ping()
    except ValueError as exc:  # not a redis:// URL
        raise FarmUnavailable(f"bad Redis URL {redacted(url)!r}: {exc}") from None
    except redis.RedisError as exc:
        raise FarmUnavailable(f"cannot reach Redis at {redacted(url)}: {exc}") from None
    return conn


# ============================================================================ service side
@dataclass
class _Watch:
    task: FrameTask
    worker: str = ""
    #: the RQ job looked started, with no lease and no report, at the last check
    suspect: bool = False


class RQBackend:
    """The farm :class:`~.backend.Backend`: tasks on RQ, reports and leases in Redis.

    One thread pops reports from the ``reports`` list and passes them to the manager; between
    pops it checks the leases of started frames and the RQ jobs of frames not started yet, and
    reports what it finds lost."""

    def __init__(
        self,
        redis_url: str,
        *,
        lease_s: float = 15.0,
        queue: str = DEFAULT_QUEUE,
        connection: Any = None,
    ) -> None:
        self.redis_url = redis_url
        self.lease_s = float(lease_s)
        self.keys = FarmKeys(queue)
        self._conn = connection
        self._own_conn = connection is None
        self._report: Report | None = None
        self._lock = threading.Lock()
        self._pending: dict[str, _Watch] = {}  # submitted, no report yet
        self._running: dict[str, _Watch] = {}  # 'started' seen, no final report yet
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self._workers_cache: tuple[float, int] = (0.0, 1)
        #: how often the thread wakes to check leases (seconds)
        self.tick_s = min(1.0, self.lease_s / 4)

    @classmethod
    def from_settings(cls, settings: Any) -> RQBackend:
        """The backend of ``settings`` (jobs_mode 'farm'): its redis_url, farm_queue and
        frame_lease_s."""
        if not settings.redis_url:
            raise ValueError("farm mode needs redis_url (ISOMARCH_REDIS_URL)")
        queue = settings.farm_queue or DEFAULT_QUEUE
        return cls(settings.redis_url, lease_s=settings.frame_lease_s, queue=queue)

    # ------------------------------------------------------------------ Backend protocol
    @property
    def connection(self) -> Any:
        if self._conn is None:
            # bounded, so a Redis that hangs cannot hold the manager (its blocking pops are short)
            self._conn = connect(self.redis_url, socket_timeout=max(30.0, 4 * self.tick_s))
        return self._conn

    def start(self, report: Report) -> None:
        _ = self.connection  # fails now, naming the URL, if Redis is not there
        self._report = report
        self._stop.clear()
        self._thread = threading.Thread(target=self._loop, name="rq-reports", daemon=True)
        self._thread.start()

    def submit(self, task: FrameTask) -> None:
        from rq import Queue

        job_id = rq_job_id(task.key)
        with self._lock:
            self._pending[task.key] = _Watch(task)
        conn = self.connection
        for name in self.keys.queues:
            Queue(name, connection=conn).remove(job_id)  # a copy left by an earlier run
        Queue(self.keys.queue_for(task.priority), connection=conn).enqueue(
            render_frame,
            task.to_json(),
            lease_s=self.lease_s,
            queue=self.keys.queue,
            job_id=job_id,
            job_timeout=-1,  # leases find dead workers; a long frame is not an error
            result_ttl=RESULT_TTL_S,
            failure_ttl=FAILURE_TTL_S,
            description=f"isomarch frame {task.key}",
        )

    def revoke(self, task_key: str) -> bool:
        from rq import Queue

        job_id = rq_job_id(task_key)
        conn = self.connection
        removed = sum(Queue(n, connection=conn).remove(job_id) for n in self.keys.queues)
        if removed:
            from rq.job import Job

            conn.delete(Job.key_for(job_id))
            with self._lock:
                self._pending.pop(task_key, None)
            return True
        # it left the queue: a worker has it (or is about to); ask it to stop
        conn.set(self.keys.cancel(task_key), "1", ex=CANCEL_TTL_S)
        return False

    @property
    def workers(self) -> int:
        """RQ workers registered on the farm's queue (at least 1), counted every few seconds."""
        at, n = self._workers_cache
        if time.monotonic() - at > 5.0:
            from rq import Queue, Worker

            try:
                n = max(1, Worker.count(queue=Queue(self.keys.queue, connection=self.connection)))
            except Exception:  # Redis away for a moment: keep the last count
                log.warning("cannot count the farm's workers", exc_info=True)
            self._workers_cache = (time.monotonic(), n)
        return n

    def stop(self) -> None:
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout=5 + self.tick_s)
            self._thread = None
        if self._own_conn and self._conn is not None:
            self._conn.close()
            self._conn = None

    # ------------------------------------------------------------------ the report thread
    def _loop(self) -> None:
        import redis

        next_check = time.monotonic() + self.tick_s
        while not self._stop.is_set():
            try:
                popped = self.connection.blpop([self.keys.reports], timeout=self.tick_s)
                if popped is not None:
                    self._deliver(popped[1])
                if time.monotonic() >= next_check:
                    self._check()
                    next_check = time.monotonic() + self.tick_s
            except redis.RedisError as exc:
                log.warning("farm Redis %s: %s; retrying in 1 s", redacted(self.redis_url), exc)
                self._stop.wait(1.0)
            except Exception:
                log.exception("farm report loop; going on in 1 s")
                self._stop.wait(1.0)

    def _drain(self) -> None:
        while (raw := self.connection.lpop(self.keys.reports)) is not None:
            self._deliver(raw)

    def _deliver(self, raw: bytes | str) -> None:
        try:
            r = report_from_json(raw)
        except (ValueError, TypeError):
            log.error("dropped a malformed farm report: %r", raw[:200])
            return
        key = f"{r.job_id}/{r.frame}/{r.attempt}"
        with self._lock:
            if r.kind == "started":
                w = self._pending.pop(key, None) or _Watch(_stub_task(r))
                w.worker = r.worker
                self._running[key] = w
            else:
                self._pending.pop(key, None)
                self._running.pop(key, None)
        self._emit(r)

    def _emit(self, r: FrameReport) -> None:
        assert self._report is not None
        try:
            self._report(r)
        except Exception:
            log.exception("the manager failed on report %s", r)

    def _check(self) -> None:
        """Reports ``lost`` for started frames whose lease is gone, and for frames whose RQ job
        ended, or was taken by a worker that vanished, before the worker reported anything."""
        from rq.job import Job, JobStatus

        conn = self.connection
        with self._lock:
            running = list(self._running.items())
            pending = list(self._pending.items())
        gone = [k for k, _ in running if not conn.exists(self.keys.lease(k))]
        jobs = Job.fetch_many([rq_job_id(k) for k, _ in pending], connection=conn)
        statuses = {
            k: None if job is None else job.get_status(refresh=False)
            for (k, _), job in zip(pending, jobs)
        }
        # a lease deleted with its final report: that report is in the list now
        self._drain()
        with self._lock:
            lost = [(k, self._running.pop(k)) for k in gone if k in self._running]
            vanished: list[tuple[str, _Watch, str]] = []
            for key, w in pending:
                if key not in self._pending:
                    continue
                st = statuses[key]
                if st in (JobStatus.QUEUED, JobStatus.DEFERRED, JobStatus.SCHEDULED):
                    w.suspect = False
                    continue
                if st in (JobStatus.STARTED, None) and not w.suspect:
                    # between dequeue and 'started', or between submit and enqueue: look again
                    w.suspect = True
                    continue
                del self._pending[key]
                vanished.append((key, w, "missing" if st is None else str(st.value)))
        for _key, w in lost:
            self._emit(_report(w.task, "lost", w.worker, f"lease of worker {w.worker!r} ran out"))
        for key, w, st in vanished:
            log.warning("frame %s: its RQ job is %s and no worker reported on it", key, st)
            self._emit(_report(w.task, "started", "", None))
            self._emit(_report(w.task, "lost", "", f"the RQ job is {st} with no report"))


def _stub_task(r: FrameReport) -> FrameTask:
    """A task known only by a report (started before this backend, or after a restart)."""
    return FrameTask(r.job_id, r.frame, r.attempt, 0, {}, "")


def _report(task: FrameTask, kind: Any, worker: str, error: str | None, **kw: Any) -> FrameReport:
    return FrameReport(task.job_id, task.frame, task.attempt, kind, worker, error=error, **kw)


def report_from_json(raw: bytes | str) -> FrameReport:
    return FrameReport(**json.loads(raw))


def report_to_json(r: FrameReport) -> str:
    return json.dumps(asdict(r), separators=(",", ":"))


# ============================================================================= worker side
@dataclass
class WorkerContext:
    """What one worker process keeps for its whole life (set by ``isomarch-server worker``)."""

    renderer: RendererLike
    storage_root: Path
    connection: Any
    name: str = field(default_factory=lambda: f"{socket.gethostname()}-{os.getpid()}")
    #: the lease this worker sets; None: the one the service sends with each frame
    lease_s: float | None = None
    #: the cancel key is read at most this often (each read is a Redis round trip)
    cancel_poll_s: float = 0.1


#: the worker process's context; one Renderer, one OpenCL context, its programs kept
_worker: WorkerContext | None = None


def set_worker_context(ctx: WorkerContext | None) -> None:
    global _worker
    _worker = ctx


class _Lease:
    """Renews the lease key every third of its TTL, until stopped; never recreates a key that
    ran out (a frame declared lost stays lost)."""

    def __init__(self, conn: Any, key: str, value: str, ttl_s: float) -> None:
        self.conn, self.key, self.value, self.ttl_ms = conn, key, value, max(1, int(ttl_s * 1000))
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, name="lease", daemon=True)

    def start(self) -> None:
        self._thread.start()

    def _run(self) -> None:
        while not self._stop.wait(self.ttl_ms / 3000):
            try:
                if not self.conn.set(self.key, self.value, px=self.ttl_ms, xx=True):
                    return  # ran out: the service has given the frame to someone else
            except Exception:
                log.warning("cannot renew lease %s", self.key, exc_info=True)

    def stop(self) -> None:
        self._stop.set()
        self._thread.join()


def _cancel_hook(conn: Any, key: str, every_s: float) -> Callable[[], bool]:
    last = [0.0]
    seen = [False]

    def cancelled() -> bool:
        now = time.monotonic()
        if not seen[0] and now - last[0] >= every_s:
            last[0] = now
            seen[0] = bool(conn.exists(key))
        return seen[0]

    return cancelled


def render_frame(task_json: str, lease_s: float = 15.0, queue: str = DEFAULT_QUEUE) -> str:
    """Renders one frame task inside ``isomarch-server worker`` (RQ calls this).

    Holds a lease while it renders and reports ``started``, then ``done``, ``failed`` or
    ``canceled`` on the farm's report list. A render error is a ``failed`` report, not an RQ
    failure. Returns the final report's kind."""
    from ..render.engine import RenderCancelled

    ctx = _worker
    if ctx is None:
        raise RuntimeError(
            "render_frame runs inside 'isomarch-server worker' (it holds the renderer)"
        )
    task = FrameTask.from_json(task_json)
    keys = FarmKeys(queue)
    conn = ctx.connection
    lease_key = keys.lease(task.key)
    cancel_key = keys.cancel(task.key)
    ttl = ctx.lease_s or lease_s

    if conn.exists(cancel_key):  # revoked while it was being taken from the queue
        conn.rpush(keys.reports, report_to_json(_report(task, "canceled", ctx.name, None)))
        return "canceled"

    with conn.pipeline(transaction=True) as p:
        p.set(lease_key, ctx.name, px=max(1, int(ttl * 1000)))
        p.rpush(keys.reports, report_to_json(_report(task, "started", ctx.name, None)))
        p.execute()
    lease = _Lease(conn, lease_key, ctx.name, ttl)
    lease.start()
    stats: dict[str, Any] | None = None
    error: str | None = None
    try:
        stats = run_task(
            ctx.renderer,
            task,
            ctx.storage_root,
            _cancel_hook(conn, cancel_key, ctx.cancel_poll_s),
        )
        kind = "done"
    except RenderCancelled:
        kind = "canceled"
    except Exception as exc:
        log.exception("frame %s failed", task.key)
        kind, error = "failed", f"{type(exc).__name__}: {exc}"
    finally:
        lease.stop()
    final = _report(task, kind, ctx.name, error, stats=stats)
    with conn.pipeline(transaction=True) as p:
        p.rpush(keys.reports, report_to_json(final))
        p.delete(lease_key)
        p.execute()
    return kind


def worker_class() -> type:
    """RQ's SimpleWorker (every job in this process: the Renderer stays), with a prompt exit.

    RQ stops its pubsub thread after unsubscribing; with redis-py 8 that thread can then wait
    out its whole 60 s poll, and ``stop()`` joins it, so a worker took a minute to exit. Here
    the thread is told to stop first, and the unsubscribe reply wakes it."""
    from rq import SimpleWorker

    class FarmWorker(SimpleWorker):
        def unsubscribe(self) -> None:
            thread, pubsub = self.pubsub_thread, self.pubsub
            if thread is None or pubsub is None:
                return
            self.log.info("Worker %s: unsubscribing from %s", self.name, self.pubsub_channel_name)
            try:
                thread.stop(timeout=0)  # redis-py >= 8: clear the flag, do not wait
            except TypeError:
                thread.stop()  # older redis-py: stop() only clears the flag
            pubsub.unsubscribe()
            thread.join(timeout=2)
            pubsub.close()
            self.pubsub_thread = None

    return FarmWorker
