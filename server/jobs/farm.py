"""Farm mode: frames run on RQ, rendered by ``isomarch-server worker`` processes anywhere.

The service side is :class:`RQBackend`; the worker side is :func:`render_frame`, which RQ calls
inside a worker (``server/worker_command.py``, supervised by :func:`run_worker`) that holds one
Renderer for its whole life. They share one Redis and one storage root (the EXRs); nothing else
passes between them.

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
    set by :meth:`RQBackend.revoke` for a frame that already left the queue (and by the
    backend for a frame past its time limit, value ``time-limit``); the worker's cancel hook
    (polled between kernel launches) sees it and the frame ends ``canceled``.
``workers``, ``worker:<name>``
    each worker's heartbeat: a key with a TTL of one lease, set every third of it by a thread
    of the worker, and the set of the names. The backend counts the live ones every tick, so
    a killed worker stops counting (look-ahead, estimates, health) within one lease.
``farm``
    a hash the backend writes at start: ``epoch`` (a random marker: a Redis that no longer has
    it lost its data) and ``lease_s`` (the lease the workers' heartbeats use).

The ``started`` report and the lease are written in one transaction, and so are the final
report and the deletion of the lease: a lease that is gone without its final report in the
list therefore means a lost worker, never a report still on its way.

Redis trouble is not a render failure. A backend that cannot reach Redis, or finds that Redis
lost its data (no ``epoch``), gives every frame in flight one lease of grace once Redis answers
again (workers retry their reports and re-set their leases meanwhile); a frame whose lease or
RQ job is still gone after it goes back to the queue as a ``requeued`` report: a new attempt,
no failure counted. A frame running longer than ``time_limit_s`` is failed (counted) and its
worker told to stop.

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
import signal
import socket
import threading
import time
import uuid
from collections import OrderedDict
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any, TypeVar

from .backend import FrameReport, FrameTask, RendererLike, Report, run_task
from .meshstore import with_mesh_file

log = logging.getLogger(__name__)

DEFAULT_QUEUE = "isomarch"
#: how long a cancel key lives: longer than any frame takes
CANCEL_TTL_S = 24 * 3600
#: RQ keeps a finished job's record this long (seconds; the report carries what matters)
RESULT_TTL_S = 600
FAILURE_TTL_S = 24 * 3600
#: the default of frame_time_limit_s: a farm frame's attempt running longer is failed
DEFAULT_TIME_LIMIT_S = 3600.0
#: a worker's waits between tries to reach Redis: the first, doubled up to the last
BACKOFF_FIRST_S = 0.5
BACKOFF_MAX_S = 2.0
#: while Redis stays away, a worker says so again this often (the first failure is said at once)
DOWN_LOG_EVERY_S = 30.0
#: how long a worker keeps trying to deliver one report to an unreachable Redis
REPORT_PATIENCE_S = 15 * 60
#: the value of a cancel key the backend sets for a frame past its time limit
TIME_LIMIT_CANCEL = "time-limit"
#: attempts the backend closed itself (lost, requeued, past the limit), kept to drop late news
CLOSED_KEPT = 4096

_SAFE_JOB_ID = re.compile(r"[A-Za-z0-9-]+")
_T = TypeVar("_T")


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

    @property
    def farm(self) -> str:
        """The hash of the farm's epoch marker and lease."""
        return self.prefix + "farm"

    @property
    def workers(self) -> str:
        """The set of the names of the workers that sent a heartbeat."""
        return self.prefix + "workers"

    def worker(self, name: str) -> str:
        """One worker's heartbeat key (gone one lease after its last beat)."""
        return f"{self.prefix}worker:{name}"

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


def _unreachable() -> tuple[type[BaseException], ...]:
    """The errors of a Redis that is not there (down, restarting, cut off)."""
    import redis

    return (redis.ConnectionError, redis.TimeoutError)


# ============================================================================ service side
@dataclass
class _Watch:
    task: FrameTask
    worker: str = ""
    #: monotonic time since which the RQ job looked taken or gone with no report (0: it did not)
    suspect_since: float = 0.0
    #: monotonic time of its 'started' report: the time limit counts from it
    started: float = 0.0
    #: why its Redis state may be gone without any worker's doing ('': nothing happened);
    #: a disturbed frame found lost goes back to the queue uncharged
    disturbed: str = ""
    #: nothing is judged about it before this monotonic time (one lease after a disturbance)
    grace_until: float = 0.0
    #: submitted while Redis was away: not enqueued yet (the report thread does it)
    unsent: bool = False


class RQBackend:
    """The farm :class:`~.backend.Backend`: tasks on RQ, reports and leases in Redis.

    One thread pops reports from the ``reports`` list and passes them to the manager; between
    pops it checks the leases of started frames, the RQ jobs of frames not started yet, the
    time each running frame has taken, the farm's epoch marker and the workers' heartbeats,
    and reports what it finds lost, requeued or past its time limit."""

    def __init__(
        self,
        redis_url: str,
        *,
        lease_s: float = 15.0,
        queue: str = DEFAULT_QUEUE,
        connection: Any = None,
        time_limit_s: float = DEFAULT_TIME_LIMIT_S,
    ) -> None:
        if not time_limit_s > 0:
            raise ValueError("time_limit_s must be positive")
        self.redis_url = redis_url
        self.lease_s = float(lease_s)
        self.time_limit_s = float(time_limit_s)
        self.keys = FarmKeys(queue)
        self._conn = connection
        self._own_conn = connection is None
        self._report: Report | None = None
        self._lock = threading.Lock()
        self._pending: dict[str, _Watch] = {}  # submitted, no report yet
        self._running: dict[str, _Watch] = {}  # 'started' seen, no final report yet
        #: attempts with a final outcome: 'worker' (its worker said so), 'backend' (closed here)
        self._closed: OrderedDict[str, str] = OrderedDict()
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        #: live workers at the last check (None: not counted yet)
        self._live: int | None = None
        #: the epoch marker was written (a later check that misses it: Redis lost its data)
        self._marked = False
        self._down_since: float | None = None
        self._down_logged = 0.0
        #: how often the thread wakes to check leases (seconds)
        self.tick_s = min(1.0, self.lease_s / 4)

    @property
    def suspect_s(self) -> float:
        """How long an RQ job must look taken (or gone) with no report before it is judged."""
        return max(1.0, 2 * self.tick_s)

    @property
    def grace_s(self) -> float:
        """The grace a frame gets after Redis trouble: one lease, and at least the longest
        wait of a worker between its tries to reach Redis (and a check)."""
        return max(self.lease_s, BACKOFF_MAX_S) + 2 * self.tick_s

    @classmethod
    def from_settings(cls, settings: Any) -> RQBackend:
        """The backend of ``settings`` (jobs_mode 'farm'): its redis_url, farm_queue,
        frame_lease_s and frame_time_limit_s."""
        if not settings.redis_url:
            raise ValueError("farm mode needs redis_url (ISOMARCH_REDIS_URL)")
        queue = settings.farm_queue or DEFAULT_QUEUE
        return cls(
            settings.redis_url,
            lease_s=settings.frame_lease_s,
            queue=queue,
            time_limit_s=settings.frame_time_limit_s,
        )

    # ------------------------------------------------------------------ Backend protocol
    @property
    def connection(self) -> Any:
        if self._conn is None:
            # bounded, so a Redis that hangs cannot hold the manager (its blocking pops are short)
            self._conn = connect(self.redis_url, socket_timeout=max(30.0, 4 * self.tick_s))
        return self._conn

    def start(self, report: Report) -> None:
        conn = self.connection  # fails now, naming the URL, if Redis is not there
        self._mark(conn)
        self._live = self.count_workers(conn)
        self._report = report
        self._stop.clear()
        self._thread = threading.Thread(target=self._loop, name="rq-reports", daemon=True)
        self._thread.start()

    def submit(self, task: FrameTask) -> None:
        """Enqueues ``task`` on its RQ queue. A Redis that cannot be reached does not refuse
        it: the task waits here, and the report thread enqueues it once Redis answers."""
        w = _Watch(task)
        with self._lock:
            self._pending[task.key] = w
        try:
            self._enqueue(task)
        except _unreachable() as exc:
            with self._lock:
                w.unsent = True
            if self._down_since is None:
                log.warning(
                    "farm Redis %s unreachable (%s): frame %s waits to be enqueued",
                    redacted(self.redis_url),
                    exc,
                    task.key,
                )
        except BaseException:
            # not submitted: the manager dispatches the frame again later, as a new attempt;
            # this one must not be watched, or it would be found 'lost'
            with self._lock:
                self._pending.pop(task.key, None)
            raise

    def _enqueue(self, task: FrameTask) -> None:
        from rq import Queue

        job_id = rq_job_id(task.key)
        conn = self.connection
        for name in self.keys.queues:
            Queue(name, connection=conn).remove(job_id)  # a copy left by an earlier run (or try)
        Queue(self.keys.queue_for(task.priority), connection=conn).enqueue(
            render_frame,
            task.to_json(),
            lease_s=self.lease_s,
            queue=self.keys.queue,
            job_id=job_id,
            job_timeout=-1,  # this backend keeps the time limit (see _check)
            result_ttl=RESULT_TTL_S,
            failure_ttl=FAILURE_TTL_S,
            description=f"isomarch frame {task.key}",
        )

    def _send_unsent(self) -> None:
        """Enqueues the tasks submitted while Redis was away (in submission order)."""
        with self._lock:
            unsent = [w for w in self._pending.values() if w.unsent]
        for w in unsent:
            with self._lock:
                if self._pending.get(w.task.key) is not w:
                    continue  # revoked meanwhile
            self._enqueue(w.task)  # a Redis error: the loop tries again later
            with self._lock:
                w.unsent = False
                w.grace_until = time.monotonic() + self.grace_s
            log.info("frame %s enqueued, Redis being back", w.task.key)

    def revoke(self, task_key: str) -> bool:
        from rq import Queue

        with self._lock:
            w = self._pending.get(task_key)
            if w is not None and w.unsent:
                del self._pending[task_key]  # never enqueued: nothing to stop
                return True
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
        """Workers whose heartbeat is live (at least 1): counted by the report thread every
        tick once started (this never waits on Redis then), here and now before."""
        if self._thread is not None and self._live is not None:
            return max(1, self._live)
        try:
            self._live = self.count_workers(self.connection)
        except Exception:  # Redis away: keep the last count
            log.warning("cannot count the farm's workers", exc_info=True)
        return max(1, self._live or 0)

    def count_workers(self, conn: Any) -> int:
        """The workers whose heartbeat key lives; the names of the dead ones are dropped."""
        names = sorted(conn.smembers(self.keys.workers))
        if not names:
            return 0
        with conn.pipeline(transaction=False) as p:
            for name in names:
                p.exists(self.keys.worker(_text(name)))
            alive = p.execute()
        dead = [n for n, a in zip(names, alive) if not a]
        if dead:
            conn.srem(self.keys.workers, *dead)
        return sum(1 for a in alive if a)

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
                self._back()
                self._send_unsent()
                if popped is not None:
                    self._deliver(popped[1])
                if time.monotonic() >= next_check:
                    self._check()
                    next_check = time.monotonic() + self.tick_s
            except (redis.ConnectionError, redis.TimeoutError) as exc:
                self._down(exc)
                self._stop.wait(1.0)
            except Exception:
                log.exception("farm report loop; going on in 1 s")
                self._stop.wait(1.0)

    def _down(self, exc: BaseException) -> None:
        """Redis did not answer: every frame in flight is disturbed (no worker's fault)."""
        now = time.monotonic()
        if self._down_since is None:
            self._down_since = now
            self._down_logged = now
            log.warning(
                "farm Redis %s unreachable (%s): frames in flight wait for it, uncharged; "
                "retrying every 1 s",
                redacted(self.redis_url),
                exc,
            )
        elif now - self._down_logged >= 30:
            self._down_logged = now
            log.warning(
                "farm Redis %s still unreachable after %.0f s: %s",
                redacted(self.redis_url),
                now - self._down_since,
                exc,
            )
        self._disturb("the farm's Redis was unreachable", now)

    def _back(self) -> None:
        if self._down_since is not None:
            log.warning(
                "farm Redis %s is back after %.1f s",
                redacted(self.redis_url),
                time.monotonic() - self._down_since,
            )
            self._down_since = None

    def _disturb(self, reason: str, now: float) -> None:
        with self._lock:
            for w in (*self._pending.values(), *self._running.values()):
                w.disturbed = reason
                w.grace_until = now + self.grace_s
                w.suspect_since = 0.0

    def _mark(self, conn: Any) -> None:
        """Writes the farm hash: the epoch marker (kept if there) and the lease."""
        with conn.pipeline(transaction=True) as p:
            p.hsetnx(self.keys.farm, "epoch", uuid.uuid4().hex)
            p.hset(self.keys.farm, "lease_s", repr(self.lease_s))
            p.execute()
        self._marked = True

    def _check_epoch(self, conn: Any, now: float) -> None:
        if conn.hexists(self.keys.farm, "epoch"):
            return
        if self._marked:
            with self._lock:
                n = len(self._pending) + len(self._running)
            log.warning(
                "farm Redis %s lost its data (restarted without persistence, or flushed): "
                "the %d frames in flight go back to the queue unless their workers report "
                "within %.1f s; none is counted as a failure",
                redacted(self.redis_url),
                n,
                self.grace_s,
            )
            self._disturb("the farm's Redis lost its data", now)
        self._mark(conn)

    def _drain(self) -> None:
        while (raw := self.connection.lpop(self.keys.reports)) is not None:
            self._deliver(raw)

    def _close(self, key: str, by: str) -> None:
        self._closed[key] = by
        self._closed.move_to_end(key)
        while len(self._closed) > CLOSED_KEPT:
            self._closed.popitem(last=False)

    def _deliver(self, raw: bytes | str) -> None:
        try:
            r = report_from_json(raw)
        except (ValueError, TypeError):
            log.error("dropped a malformed farm report: %r", raw[:200])
            return
        key = f"{r.job_id}/{r.frame}/{r.attempt}"
        forward = True
        stop_it = False
        with self._lock:
            closed = self._closed.get(key)
            if r.kind == "started":
                if closed is not None or key in self._running:
                    # late (this attempt was closed here) or a duplicate of a retried write
                    forward = False
                    stop_it = closed == "backend"
                else:
                    w = self._pending.pop(key, None) or _Watch(_stub_task(r))
                    w.worker = r.worker
                    w.started = time.monotonic()
                    w.suspect_since = 0.0
                    self._running[key] = w
            elif closed == "worker":
                forward = False  # a duplicate of a retried write
            elif closed == "backend":
                # closed here (lost, requeued, past its limit): a frame done after all is still
                # worth keeping if the manager waits for it; anything else is old news
                forward = r.kind == "done"
                self._close(key, "worker")
            else:
                self._pending.pop(key, None)
                self._running.pop(key, None)
                self._close(key, "worker")
        if stop_it:
            log.info("frame %s started after it was closed here; its worker is told to stop", key)
            self._ask_stop(key, "1")
        elif not forward:
            log.info("farm report %s %s dropped: that attempt is closed", key, r.kind)
        if forward:
            self._emit(r)

    def _emit(self, r: FrameReport) -> None:
        assert self._report is not None
        try:
            self._report(r)
        except Exception:
            log.exception("the manager failed on report %s", r)

    def _ask_stop(self, key: str, why: str) -> None:
        """Best effort: the worker that has ``key`` (if any) stops at its next cancel poll."""
        try:
            self.connection.set(self.keys.cancel(key), why, ex=CANCEL_TTL_S)
        except Exception:
            log.warning("cannot ask the worker of %s to stop", key, exc_info=True)

    def _check(self) -> None:
        """Reports ``lost`` for started frames whose lease is gone, and for frames whose RQ job
        was taken by a worker that vanished before it reported anything; ``requeued`` for
        those whose loss Redis caused (unreachable, its data lost); ``failed`` for frames past
        the time limit. Counts the live workers."""
        from rq.job import Job, JobStatus
        from rq.queue import Queue

        conn = self.connection
        now = time.monotonic()
        self._check_epoch(conn, now)
        self._live = self.count_workers(conn)
        with self._lock:
            running = list(self._running.items())
            pending = list(self._pending.items())
        leases: list[Any] = []
        if running:
            with conn.pipeline(transaction=False) as p:
                for k, _ in running:
                    p.exists(self.keys.lease(k))
                leases = p.execute()
        jobs = Job.fetch_many([rq_job_id(k) for k, _ in pending], connection=conn)
        statuses = {
            k: None if job is None else job.get_status(refresh=False)
            for (k, _), job in zip(pending, jobs)
        }
        queued = [(k, w) for k, w in pending if statuses[k] is JobStatus.QUEUED]
        in_queue: dict[str, bool] = {}
        if queued:
            with conn.pipeline(transaction=False) as p:
                for k, w in queued:
                    name = Queue.redis_queue_namespace_prefix + self.keys.queue_for(w.task.priority)
                    p.lpos(name, rq_job_id(k))
                in_queue = {k: pos is not None for (k, _), pos in zip(queued, p.execute())}
        # a lease deleted with its final report: that report is in the list now
        self._drain()
        lost: list[_Watch] = []
        requeue: list[tuple[_Watch, str]] = []
        late: list[_Watch] = []
        vanished: list[tuple[_Watch, str]] = []
        with self._lock:
            for (key, w), has_lease in zip(running, leases):
                if self._running.get(key) is not w:
                    continue  # its final report came
                if now - w.started > self.time_limit_s:
                    del self._running[key]
                    self._close(key, "backend")
                    late.append(w)
                    continue
                if has_lease:
                    if w.disturbed and now >= w.grace_until:
                        w.disturbed = ""  # renewed after the trouble: its worker is there
                    continue
                if now < w.grace_until:
                    continue
                del self._running[key]
                self._close(key, "backend")
                if w.disturbed:
                    requeue.append((w, f"{w.disturbed}; its lease is gone"))
                else:
                    lost.append(w)
            for key, w in pending:
                if self._pending.get(key) is not w or w.unsent:
                    continue
                st = statuses[key]
                waiting = st in (JobStatus.DEFERRED, JobStatus.SCHEDULED) or (
                    st is JobStatus.QUEUED and in_queue.get(key, True)
                )
                if waiting:
                    w.suspect_since = 0.0
                    if w.disturbed and now >= w.grace_until:
                        w.disturbed = ""
                    continue
                if now < w.grace_until:
                    continue
                if not w.suspect_since:
                    # between dequeue and 'started', or between submit and enqueue: look again
                    w.suspect_since = now
                    continue
                if now - w.suspect_since < self.suspect_s:
                    continue
                del self._pending[key]
                self._close(key, "backend")
                if st in (JobStatus.STARTED, JobStatus.FAILED, JobStatus.STOPPED) and not (
                    w.disturbed
                ):
                    vanished.append((w, str(st.value)))  # a worker took it and vanished
                else:
                    what = "missing" if st is None else f"{st.value}"
                    if st is JobStatus.QUEUED:
                        what = "queued but gone from its queue"
                    reason = w.disturbed or "the farm's Redis lost it"
                    requeue.append((w, f"{reason}; its RQ job is {what}, with no report"))
        for w in late:
            log.warning(
                "frame %s ran past its time limit (%g s) on worker %r: failed, and its worker "
                "is told to stop",
                w.task.key,
                self.time_limit_s,
                w.worker,
            )
            self._ask_stop(w.task.key, TIME_LIMIT_CANCEL)
            error = (
                f"the frame ran past its time limit of {self.time_limit_s:g} s "
                f"(frame_time_limit_s) on worker {w.worker!r}, which was told to stop it"
            )
            self._emit(_report(w.task, "failed", w.worker, error))
        for w in lost:
            self._emit(_report(w.task, "lost", w.worker, f"lease of worker {w.worker!r} ran out"))
        for w, rq_state in vanished:
            log.warning(
                "frame %s: its RQ job is %s and no worker reported on it", w.task.key, rq_state
            )
            self._emit(_report(w.task, "started", "", None))
            self._emit(_report(w.task, "lost", "", f"the RQ job is {rq_state} with no report"))
        for w, why in requeue:
            log.warning("frame %s goes back to the queue, uncharged: %s", w.task.key, why)
            self._ask_stop(w.task.key, "1")  # a worker that still has it need not finish it
            self._emit(_report(w.task, "requeued", w.worker, why))


def _text(v: bytes | str) -> str:
    return v.decode() if isinstance(v, bytes) else v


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
    #: the heartbeat's lease until the service has published its own (settings frame_lease_s)
    default_lease_s: float = 15.0


#: the worker process's context; one Renderer, one OpenCL context, its programs kept
_worker: WorkerContext | None = None


def set_worker_context(ctx: WorkerContext | None) -> None:
    global _worker
    _worker = ctx


class Backoff:
    """Waits between tries to reach Redis: ``first``, doubled each time up to ``cap``."""

    def __init__(self, first: float = BACKOFF_FIRST_S, cap: float = BACKOFF_MAX_S) -> None:
        self.first, self.cap = first, cap
        self.next_s = first

    def step(self) -> float:
        wait, self.next_s = self.next_s, min(self.cap, self.next_s * 2)
        return wait

    def reset(self) -> None:
        self.next_s = self.first


def persist(what: str, fn: Callable[[], _T], patience_s: float = REPORT_PATIENCE_S) -> _T:
    """``fn()`` (a Redis write), tried again with :class:`Backoff` while Redis is unreachable,
    for up to ``patience_s``; then the error propagates."""
    backoff = Backoff()
    since = time.monotonic()
    said = _Said()
    while True:
        try:
            out = fn()
        except _unreachable() as exc:
            wait = backoff.step()
            if time.monotonic() + wait > since + patience_s:
                log.error("%s: Redis unreachable for %.0f s; given up", what, patience_s)
                raise
            said(f"{what}: Redis unreachable ({exc}); trying again every {backoff.cap:g} s at most")
            time.sleep(wait)
        else:
            if said.times:
                log.warning("%s: done, after %.1f s without Redis", what, time.monotonic() - since)
            return out


class _Said:
    """Logs a warning at once, then at most every DOWN_LOG_EVERY_S (with the time so far)."""

    def __init__(self) -> None:
        self.since = time.monotonic()
        self.last = 0.0
        self.times = 0

    def __call__(self, message: str) -> None:
        now = time.monotonic()
        if not self.times or now - self.last >= DOWN_LOG_EVERY_S:
            extra = f" ({now - self.since:.0f} s so far)" if self.times else ""
            log.warning("%s%s", message, extra)
            self.last = now
        self.times += 1


class _Lease:
    """Renews the lease key every third of its TTL, until stopped.

    A key that ran out is not recreated (the service may have given the frame to another
    worker), unless Redis was away meanwhile, or lost its data (the farm's epoch changed):
    then the worker is still rendering and says so; the service waited one lease for that."""

    def __init__(
        self, conn: Any, key: str, value: str, ttl_s: float, farm_key: str = "", epoch: Any = None
    ) -> None:
        self.conn, self.key, self.value, self.ttl_ms = conn, key, value, max(1, int(ttl_s * 1000))
        self.farm_key, self.epoch = farm_key, epoch
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, name="lease", daemon=True)

    def start(self) -> None:
        self._thread.start()

    def _run(self) -> None:
        broken = False  # the last renewal could not reach Redis
        while not self._stop.wait(self.ttl_ms / 3000):
            try:
                if self.conn.set(self.key, self.value, px=self.ttl_ms, xx=not broken):
                    broken = False
                    continue
                if self.farm_key and self.conn.hget(self.farm_key, "epoch") != self.epoch:
                    # Redis lost its data (flushed, or restarted empty): the lease with it
                    log.warning("lease %s: Redis lost its data; the lease is set again", self.key)
                    self.conn.set(self.key, self.value, px=self.ttl_ms)
                    continue
                return  # ran out: the service has given the frame to someone else
            except Exception as exc:
                broken = True
                log.warning("cannot renew lease %s: %s", self.key, exc)

    def stop(self) -> None:
        self._stop.set()
        self._thread.join()


def _cancel_hook(conn: Any, key: str, every_s: float) -> Callable[[], bool]:
    """True once the cancel key is seen (read at most every ``every_s``). A Redis that cannot
    be reached is no cancel: the frame goes on."""
    last = [0.0]
    seen = [False]
    unreachable = _unreachable()

    def cancelled() -> bool:
        now = time.monotonic()
        if not seen[0] and now - last[0] >= every_s:
            last[0] = now
            try:
                seen[0] = bool(conn.exists(key))
            except unreachable as exc:
                log.debug("cancel poll of %s: Redis unreachable (%s)", key, exc)
        return seen[0]

    return cancelled


def render_frame(task_json: str, lease_s: float = 15.0, queue: str = DEFAULT_QUEUE) -> str:
    """Renders one frame task inside ``isomarch-server worker`` (RQ calls this).

    Holds a lease while it renders and reports ``started``, then ``done``, ``failed`` or
    ``canceled`` on the farm's report list. A render error is a ``failed`` report, not an RQ
    failure. A Redis that goes away meanwhile is no error: the frame renders on, and each
    report is tried again (:func:`persist`) until Redis is back. Returns the final report's
    kind."""
    from ..render.scheduler import RenderCancelled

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

    if persist(f"frame {task.key}", lambda: conn.exists(cancel_key)):
        # revoked while it was being taken from the queue
        report = report_to_json(_report(task, "canceled", ctx.name, None))
        persist(f"frame {task.key}", lambda: conn.rpush(keys.reports, report))
        return "canceled"

    def begin() -> Any:
        with conn.pipeline(transaction=True) as p:
            p.set(lease_key, ctx.name, px=max(1, int(ttl * 1000)))
            p.rpush(keys.reports, report_to_json(_report(task, "started", ctx.name, None)))
            p.hget(keys.farm, "epoch")
            return p.execute()[-1]

    epoch = persist(f"frame {task.key}: the started report", begin)
    lease = _Lease(conn, lease_key, ctx.name, ttl, keys.farm, epoch)
    lease.start()
    stats: dict[str, Any] | None = None
    error: str | None = None
    try:
        stats = run_task(
            ctx.renderer,
            # a stored mesh file is read here, from the storage root every worker shares
            with_mesh_file(task, ctx.storage_root),
            ctx.storage_root,
            _cancel_hook(conn, cancel_key, ctx.cancel_poll_s),
        )
        kind = "done"
    except RenderCancelled:
        kind = "canceled"
        try:
            why = conn.get(cancel_key)
        except Exception:
            why = None
        if why is not None and _text(why) == TIME_LIMIT_CANCEL:
            log.warning("frame %s stopped: it ran past the farm's time limit", task.key)
            error = "stopped: past the farm's time limit"
    except Exception as exc:
        log.exception("frame %s failed", task.key)
        kind, error = "failed", f"{type(exc).__name__}: {exc}"
    finally:
        lease.stop()
    final = report_to_json(_report(task, kind, ctx.name, error, stats=stats))

    def end() -> None:
        with conn.pipeline(transaction=True) as p:
            p.rpush(keys.reports, final)
            p.delete(lease_key)
            p.execute()

    persist(f"frame {task.key}: the {kind} report", end)
    return kind


class WorkerHeartbeat:
    """A thread that says the worker is alive: ``worker:<name>`` with a TTL of one lease, set
    every third of it, and the name in ``workers``. The lease is the one the service wrote in
    the farm hash (read at each beat), or the worker's own ``--lease-s``, or its default.

    Redis away: the beats go on trying every second (logged once); a Redis back without its
    data gets the key again at the next beat. :meth:`stop` removes the key and the name."""

    def __init__(self, ctx: WorkerContext, keys: FarmKeys, info: dict[str, Any]) -> None:
        self.conn, self.keys, self.name = ctx.connection, keys, ctx.name
        self.own_lease_s, self.default_lease_s = ctx.lease_s, ctx.default_lease_s
        self.info = json.dumps(info, separators=(",", ":"))
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, name="heartbeat", daemon=True)
        self._down_since: float | None = None

    def lease_s(self) -> float:
        if self.own_lease_s:
            return float(self.own_lease_s)
        raw = self.conn.hget(self.keys.farm, "lease_s")
        try:
            value = float(_text(raw)) if raw is not None else 0.0
        except ValueError:
            value = 0.0
        return value if value > 0 else self.default_lease_s

    def beat(self) -> float:
        """One beat; the lease it used."""
        ttl = self.lease_s()
        with self.conn.pipeline(transaction=True) as p:
            p.set(self.keys.worker(self.name), self.info, px=max(1, int(ttl * 1000)))
            p.sadd(self.keys.workers, self.name)
            p.execute()
        return ttl

    def start(self) -> None:
        try:
            self.beat()
        except Exception as exc:
            log.warning("heartbeat of %s: %s", self.name, exc)
        self._thread.start()

    def _run(self) -> None:
        wait = 1.0
        while not self._stop.wait(wait):
            try:
                wait = self.beat() / 3
                if self._down_since is not None:
                    log.info(
                        "heartbeat of %s: Redis is back after %.1f s",
                        self.name,
                        time.monotonic() - self._down_since,
                    )
                    self._down_since = None
            except Exception as exc:
                wait = 1.0
                if self._down_since is None:
                    self._down_since = time.monotonic()
                    log.warning("heartbeat of %s: %s; trying every 1 s", self.name, exc)

    def stop(self) -> None:
        self._stop.set()
        if self._thread.is_alive():
            self._thread.join(timeout=5)
        try:
            with self.conn.pipeline(transaction=True) as p:
                p.delete(self.keys.worker(self.name))
                p.srem(self.keys.workers, self.name)
                p.execute()
        except Exception:
            pass  # it runs out by itself


def worker_class(stopping: threading.Event | None = None) -> type:
    """RQ's SimpleWorker (every job in this process: the Renderer stays), with a prompt exit,
    a capped reconnect backoff, and a stop request that ``stopping`` records.

    RQ stops its pubsub thread after unsubscribing; with redis-py 8 that thread can then wait
    out its whole 60 s poll, and ``stop()`` joins it, so a worker took a minute to exit. Here
    the thread is told to stop first, and the unsubscribe reply wakes it."""
    import redis
    from rq import SimpleWorker

    class FarmWorker(SimpleWorker):
        # RQ's own retry of an unreachable Redis while it waits on the queues: capped as ours
        max_connection_wait_time = BACKOFF_MAX_S

        def request_stop(self, signum: Any, frame: Any) -> None:
            if stopping is not None:
                stopping.set()
            try:
                super().request_stop(signum, frame)
            except redis.RedisError:
                # it could not note the request in Redis: finish the frame, then stop
                self._stop_requested = True

        def unsubscribe(self) -> None:
            thread, pubsub = self.pubsub_thread, self.pubsub
            if thread is None or pubsub is None:
                return
            self.log.info("Worker %s: unsubscribing from %s", self.name, self.pubsub_channel_name)
            try:
                thread.stop(timeout=0)  # redis-py >= 8: clear the flag, do not wait
            except TypeError:
                thread.stop()  # older redis-py: stop() only clears the flag
            try:
                pubsub.unsubscribe()
            except redis.RedisError:
                pass  # Redis away: the thread ends at its next poll anyway
            thread.join(timeout=2)
            try:
                pubsub.close()
            except redis.RedisError:
                pass
            self.pubsub_thread = None

    return FarmWorker


def run_worker(
    ctx: WorkerContext,
    keys: FarmKeys,
    *,
    burst: bool = False,
    logging_level: str = "INFO",
    url: str = "",
    info: dict[str, Any] | None = None,
) -> None:
    """The worker's supervisor: RQ's worker loop, run again whenever it ends for want of
    Redis, until the process is asked to stop (SIGTERM, Ctrl-C), or the queues are empty in
    ``burst`` mode. In between it waits for Redis with :class:`Backoff` (0.5 s doubled up to
    2 s; said at once, then every 30 s), then takes frames again in the same process, with the same
    renderer and name. Its heartbeat (:class:`WorkerHeartbeat`) runs throughout."""
    import redis
    from rq.exceptions import StopRequested

    where = redacted(url) if url else "Redis"
    stopping = threading.Event()
    cls = worker_class(stopping)
    heartbeat = WorkerHeartbeat(ctx, keys, info or {"pid": os.getpid()})
    heartbeat.start()
    set_worker_context(ctx)
    backoff = Backoff()
    try:
        while not stopping.is_set():
            worker = cls(keys.queues, connection=ctx.connection, name=ctx.name)
            began = time.monotonic()
            error: BaseException | None = None
            try:
                worker.work(burst=burst, logging_level=logging_level)
            except StopRequested:
                stopping.set()  # a signal before RQ's loop began
            except (redis.RedisError, ValueError) as exc:
                # Redis went away (RQ's teardown could not reach it), or it still holds this
                # name as alive (a teardown that did not happen): wait, tidy up, go on
                error = exc
            finally:
                _release(worker)
            if stopping.is_set():
                break
            if error is None and burst and _queues_empty(ctx.connection, keys):
                break  # done: the queues are empty
            log.warning(
                "worker %s: RQ's loop ended (%s); it starts again once %s answers",
                ctx.name,
                error or "see above",
                where,
            )
            if time.monotonic() - began > 60:
                backoff.reset()
            with _signals_stop(stopping):  # RQ's handlers want its loop running
                if not isinstance(error, redis.RedisError):
                    stopping.wait(backoff.step())  # not Redis: no faster than the backoff
                if not _wait_for_redis(ctx.connection, worker, stopping, where):
                    break
    finally:
        heartbeat.stop()
        set_worker_context(None)


@contextmanager
def _signals_stop(stopping: threading.Event) -> Iterator[None]:
    """SIGINT and SIGTERM just set ``stopping`` meanwhile (where signals can be handled)."""
    if threading.current_thread() is not threading.main_thread():
        yield
        return
    previous = {s: signal.getsignal(s) for s in (signal.SIGINT, signal.SIGTERM)}
    for s in previous:
        signal.signal(s, lambda *_: stopping.set())
    try:
        yield
    finally:
        for s, h in previous.items():
            signal.signal(s, h)


def _queues_empty(conn: Any, keys: FarmKeys) -> bool:
    """Whether every queue of the farm is empty (False if Redis cannot say)."""
    from rq.queue import Queue

    try:
        with conn.pipeline(transaction=False) as p:
            for name in keys.queues:
                p.llen(Queue.redis_queue_namespace_prefix + name)
            return not any(p.execute())
    except Exception:
        return False


def _release(worker: Any) -> None:
    """What RQ's teardown may have left: the pubsub thread (it retries forever otherwise)."""
    try:
        worker.unsubscribe()
    except Exception:
        pass


def _wait_for_redis(conn: Any, old: Any, stopping: threading.Event, where: str) -> bool:
    """Waits (:class:`Backoff`) until Redis answers and the last RQ worker is marked dead
    there (so the same name may register again); False if asked to stop meanwhile."""
    backoff = Backoff()
    since = time.monotonic()
    said = _Said()
    while not stopping.is_set():
        try:
            conn.ping()
            old.register_death()
            log.warning(
                "%s answers again after %.1f s: taking frames", where, time.monotonic() - since
            )
            return True
        except Exception as exc:
            wait = backoff.step()
            said(f"{where} unreachable ({exc}); trying again every {backoff.cap:g} s at most")
            stopping.wait(wait)
    return False
