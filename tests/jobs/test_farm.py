"""Farm mode on a real redis-server: RQBackend, render_frame and ``isomarch-server worker``.

The fixture starts its own redis-server on a free loopback port (no persistence) and stops it
at the end; without the binary these tests are skipped, and ``make test`` says why, except
where the environment variable CI is set: there a missing binary fails them. Frames are tiny
(32x24 px, a 2-vertex scene) except where a test must catch one while it renders.
"""

from __future__ import annotations

import hashlib
import os
import shutil
import signal
import socket
import subprocess
import sys
import threading
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import numpy as np
import pytest
import redis
from isomarch.server.jobs import farm
from isomarch.server.jobs.backend import FrameTask, frame_output
from isomarch.server.jobs.farm import FarmKeys, RQBackend, WorkerContext, rq_job_id
from isomarch.server.jobs.manager import JobManager
from isomarch.server.jobs.states import FrameState, JobState
from isomarch.server.render.engine import Renderer
from isomarch.server.render.exr import decode_exr
from isomarch.server.render.scene import Scene

from tests.api.helpers import free_port
from tests.jobs.conftest import run_to_end
from tests.jobs.farm_helpers import (
    MiniManager,
    Workers,
    animation,
    redis_server,
    require_redis_server,
    slow_scene,
    tiny_scene,
    wait_for,
)

#: short enough that a killed worker's frame comes back within the test's patience
LEASE_S = 2.0

require_redis_server()  # skips this module without the binary; fails it under CI
pytestmark = pytest.mark.farm


# ------------------------------------------------------------------------------ fixtures
@pytest.fixture(scope="module")
def redis_url(tmp_path_factory: pytest.TempPathFactory) -> Iterator[str]:
    with redis_server(tmp_path_factory.mktemp("redis")) as url:
        yield url


@pytest.fixture
def conn(redis_url: str) -> Iterator[Any]:
    c = redis.Redis.from_url(redis_url)
    c.flushall()  # each test starts on an empty farm
    yield c
    c.close()


@pytest.fixture
def root(tmp_path: Path) -> Path:
    (tmp_path / "frames").mkdir()
    return tmp_path / "frames"


@pytest.fixture
def mm(redis_url: str, conn: Any) -> Iterator[MiniManager]:
    """A started RQBackend with the stand-in manager taking its reports."""
    backend = RQBackend(redis_url, lease_s=LEASE_S)
    manager = MiniManager(backend)
    backend.start(manager.report)
    yield manager
    backend.stop()


@pytest.fixture
def workers(redis_url: str, conn: Any, root: Path, tmp_path: Path) -> Iterator[Workers]:
    w = Workers(redis_url, root, tmp_path)
    yield w
    w.stop_all()
    print(w.logs())  # shown when the test failed


@pytest.fixture
def in_process(pocl: Renderer, conn: Any, root: Path) -> Iterator[WorkerContext]:
    """This process as a worker: render_frame runs here, with the session's PoCL renderer."""
    ctx = WorkerContext(renderer=pocl, storage_root=root, connection=conn, name="here-1")
    farm.set_worker_context(ctx)
    yield ctx
    farm.set_worker_context(None)


def _task(
    frame: int = 0, scene: dict | None = None, job: str = "j1", priority: int = 0, attempt: int = 1
) -> FrameTask:
    return FrameTask(job, frame, attempt, priority, scene or tiny_scene(), frame_output(job, frame))


def _reports(conn: Any, queue: str = farm.DEFAULT_QUEUE) -> list[farm.FrameReport]:
    return [farm.report_from_json(r) for r in conn.lrange(FarmKeys(queue).reports, 0, -1)]


class _Spy:
    """A renderer that runs ``before`` (with the cancel hook) and then the real one."""

    def __init__(self, real: Renderer, before: Any) -> None:
        self.real, self.before, self.calls = real, before, 0

    def render(self, scene: Any, cancel: Any = None) -> Any:
        self.calls += 1
        self.before(cancel)
        return self.real.render(scene, cancel)


def _exr_channels(data: bytes) -> dict[str, np.ndarray]:
    return decode_exr(data)[1]


def _same_image(a: bytes, b: bytes) -> bool:
    ca, cb = _exr_channels(a), _exr_channels(b)
    return ca.keys() == cb.keys() and all(np.array_equal(ca[k], cb[k]) for k in ca)


# ------------------------------------------------------------------------- no redis needed
def test_rq_job_ids_are_what_rq_accepts() -> None:
    from rq.job import validate_job_id

    assert rq_job_id("0f3a-77/12/2") == "im_0f3a-77_12_2"
    odd = rq_job_id("a_b/1/1")  # '_' would be ambiguous: hashed
    assert odd != rq_job_id("a/b_1/1")
    for key in ("0f3a-77/12/2", "a_b/1/1", "x y:z/0/1"):
        validate_job_id(rq_job_id(key))


def test_worker_without_redis_names_the_url(tmp_path: Path) -> None:
    url = f"redis://127.0.0.1:{free_port()}/0"
    env = {k: v for k, v in os.environ.items() if not k.startswith("ISOMARCH_")}
    exe = Path(sys.executable).with_name("isomarch-server")
    proc = subprocess.run(
        [str(exe), "worker", "--redis", url, "--storage-root", str(tmp_path)],
        env=env,
        capture_output=True,
        text=True,
        timeout=60,
    )
    assert proc.returncode == 1
    assert f"cannot reach Redis at {url}" in proc.stderr
    assert "Traceback" not in proc.stderr


def test_a_missing_redis_server_fails_under_ci_and_skips_elsewhere(
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    monkeypatch.setattr(shutil, "which", lambda name, *a, **kw: None)
    for ci in ("true", "1", "yes"):
        monkeypatch.setenv("CI", ci)
        with pytest.raises(pytest.fail.Exception, match="CI is set"):
            require_redis_server()
    for ci in ("", "false", "0", None):
        if ci is None:
            monkeypatch.delenv("CI", raising=False)
        else:
            monkeypatch.setenv("CI", ci)
        with pytest.raises(pytest.skip.Exception, match="farm tests skipped"):
            require_redis_server()


def test_render_frame_outside_a_worker_says_so() -> None:
    with pytest.raises(RuntimeError, match="isomarch-server worker"):
        farm.render_frame(_task().to_json())


# ------------------------------------------------------------- worker side, in this process
def test_render_frame_holds_a_lease_and_reports(
    in_process: WorkerContext, conn: Any, root: Path, pocl: Renderer
) -> None:
    task = _task()
    lease = FarmKeys().lease(task.key)
    seen: dict[str, Any] = {}
    in_process.renderer = _Spy(
        pocl, lambda cancel: seen.update(ttl=conn.pttl(lease), owner=conn.get(lease))
    )
    assert farm.render_frame(task.to_json(), lease_s=LEASE_S) == "done"

    assert 0 < seen["ttl"] <= LEASE_S * 1000 and seen["owner"] == b"here-1"
    assert not conn.exists(lease)  # deleted with the final report
    started, done = _reports(conn)
    assert (started.kind, done.kind) == ("started", "done")
    assert (done.job_id, done.frame, done.attempt, done.worker) == ("j1", 0, 1, "here-1")
    data = (root / task.output).read_bytes()
    assert done.stats["sha256"] == hashlib.sha256(data).hexdigest()
    single = pocl.render(Scene.model_validate(task.scene)).to_exr()
    assert _same_image(data, single)


def test_the_lease_is_renewed_while_a_frame_renders(
    in_process: WorkerContext, conn: Any, pocl: Renderer
) -> None:
    task = _task()
    lease = FarmKeys().lease(task.key)
    in_process.lease_s = 0.3  # the worker's --lease-s wins over the service's
    alive = []

    def slow(cancel: Any) -> None:
        for _ in range(5):  # 1.5 s: five times the lease
            time.sleep(0.3)
            alive.append(bool(conn.exists(lease)))

    in_process.renderer = _Spy(pocl, slow)
    assert farm.render_frame(task.to_json(), lease_s=60) == "done"
    assert alive == [True] * 5


def test_a_cancel_key_stops_the_running_frame(
    in_process: WorkerContext, conn: Any, root: Path, pocl: Renderer
) -> None:
    task = _task()
    # set while the frame runs (as revoke does once a worker has it); the real renderer's
    # cancel poll sees it and stops
    in_process.renderer = _Spy(pocl, lambda cancel: conn.set(FarmKeys().cancel(task.key), "1"))
    assert farm.render_frame(task.to_json(), lease_s=LEASE_S) == "canceled"
    assert [r.kind for r in _reports(conn)] == ["started", "canceled"]
    assert not (root / task.output).exists()
    assert not conn.exists(FarmKeys().lease(task.key))


def test_a_frame_revoked_on_its_way_to_the_worker_never_renders(
    in_process: WorkerContext, conn: Any, pocl: Renderer
) -> None:
    task = _task()
    conn.set(FarmKeys().cancel(task.key), "1")
    spy = _Spy(pocl, lambda cancel: None)
    in_process.renderer = spy
    assert farm.render_frame(task.to_json(), lease_s=LEASE_S) == "canceled"
    assert spy.calls == 0
    assert [r.kind for r in _reports(conn)] == ["canceled"]


def test_a_render_error_is_a_failed_report(in_process: WorkerContext, conn: Any) -> None:
    task = _task(scene={"mesh": {"vertices": "not a list"}})
    assert farm.render_frame(task.to_json(), lease_s=LEASE_S) == "failed"
    started, failed = _reports(conn)
    assert failed.kind == "failed" and "ValidationError" in failed.error
    assert not conn.exists(FarmKeys().lease(task.key))


class _PubSubWatch:
    """Counts the pubsub polls begun after one returned since the worker unsubscribed.

    RQ's own exit sends the unsubscribe and only then stops its pubsub thread: the reply wakes
    the thread, which begins another poll, and the exit waits that poll out (60 s). The farm's
    worker stops the thread first, so the reply ends it and no poll begins after it. A late
    poll is counted and made to return at once, so the test fails instead of waiting."""

    def __init__(self, monkeypatch: pytest.MonkeyPatch) -> None:
        self.sent = threading.Event()
        self.replied = threading.Event()
        self.late_polls = 0
        poll, unsub = redis.client.PubSub.get_message, redis.client.PubSub.unsubscribe

        def unsubscribe(ps: Any, *args: Any, **kw: Any) -> Any:
            self.sent.set()
            return unsub(ps, *args, **kw)

        def get_message(ps: Any, *args: Any, **kw: Any) -> Any:
            if self.replied.is_set():
                self.late_polls += 1
                kw["timeout"] = 0.0
            out = poll(ps, *args, **kw)
            if self.sent.is_set():
                self.replied.set()
            return out

        monkeypatch.setattr(redis.client.PubSub, "unsubscribe", unsubscribe)
        monkeypatch.setattr(redis.client.PubSub, "get_message", get_message)


def test_workers_take_more_urgent_frames_first(
    in_process: WorkerContext, redis_url: str, conn: Any, monkeypatch: pytest.MonkeyPatch
) -> None:
    backend = RQBackend(redis_url, lease_s=LEASE_S)  # not started: reports stay in the list
    for job, priority in (("low", -5), ("mid", 0), ("high", 5), ("mid2", 0), ("high2", 1)):
        backend.submit(_task(job=job, priority=priority))
    handlers = {s: signal.getsignal(s) for s in (signal.SIGINT, signal.SIGTERM)}
    watch = _PubSubWatch(monkeypatch)
    try:  # the worker's RQ worker, in this process, until the queues are empty
        worker = farm.worker_class()(FarmKeys().queues, connection=conn)
        worker.work(burst=True, logging_level="WARNING")
    finally:
        for s, h in handlers.items():
            signal.signal(s, h)
    # and it exits promptly: its pubsub thread began no poll after the unsubscribe reply
    assert watch.sent.is_set(), "the worker never unsubscribed"
    assert watch.late_polls == 0, "the exit waited on a pubsub poll begun after unsubscribing"
    order = [r.job_id for r in _reports(conn) if r.kind == "started"]
    assert order == ["high", "high2", "mid", "mid2", "low"]
    assert all(r.stats["program_cached"] for r in _reports(conn)[3::2])  # one program


# -------------------------------------------------------------- service side, no workers
def test_the_wiring_builds_the_backend_from_the_settings(redis_url: str, tmp_path: Path) -> None:
    from isomarch.server.jobs.wiring import make_backend
    from isomarch.server.settings import Settings

    settings = Settings(jobs_mode="farm", redis_url=redis_url, frame_lease_s=3.0, data_dir=tmp_path)
    backend = make_backend(settings, [], RuntimeError)
    assert isinstance(backend, RQBackend)
    assert (backend.redis_url, backend.lease_s, backend.keys.queue) == (redis_url, 3.0, "isomarch")
    backend.start(lambda r: None)
    backend.stop()
    other = make_backend(settings.model_copy(update={"farm_queue": "shot-042"}), [], RuntimeError)
    assert other.keys.queue == "shot-042"


def test_revoke_drops_a_queued_frame_and_flags_a_taken_one(redis_url: str, conn: Any) -> None:
    from rq import Queue

    backend = RQBackend(redis_url, lease_s=LEASE_S)
    task = _task()
    backend.submit(task)
    assert Queue(farm.DEFAULT_QUEUE, connection=conn).job_ids == [rq_job_id(task.key)]
    assert backend.revoke(task.key) is True
    assert Queue(farm.DEFAULT_QUEUE, connection=conn).job_ids == []
    assert not conn.exists(f"rq:job:{rq_job_id(task.key)}")
    # not in any queue (a worker has it): the worker is asked to stop instead
    assert backend.revoke("j1/1/1") is False
    assert 0 < conn.ttl(FarmKeys().cancel("j1/1/1")) <= farm.CANCEL_TTL_S
    assert backend.workers == 1  # none registered: still a look-ahead of one


def test_a_lease_that_runs_out_is_a_lost_frame(mm: MiniManager, conn: Any) -> None:
    mm.run("j1", [tiny_scene()])
    keys, task = FarmKeys(), mm.tasks[0]
    # what a worker does when it starts the frame, before it dies without a word
    with conn.pipeline() as p:
        p.set(keys.lease(task.key), "ghost-1", px=300)
        p.rpush(keys.reports, farm.report_to_json(farm._report(task, "started", "ghost-1", None)))
        p.execute()
    mm.wait(lambda: mm.tasks[0].attempt == 2, 10, "a second attempt")
    assert mm.kinds(0) == [(1, "started"), (1, "lost")]
    assert mm.frames[0].state is FrameState.queued and mm.frames[0].failures == 1
    lost = mm.reports[-1]
    assert lost.worker == "ghost-1" and "ghost-1" in lost.error


def test_a_finished_frame_is_never_taken_for_lost(mm: MiniManager, conn: Any) -> None:
    """The final report and the lease's deletion are one transaction, so a check that finds
    the lease gone finds the report too; checked here at a frantic rate."""
    mm.backend.tick_s = 0.005
    mm.run("j1", [tiny_scene()] * 40)
    keys = FarmKeys()
    for task in list(mm.tasks.values()):
        with conn.pipeline() as p:
            p.set(keys.lease(task.key), "w-1", px=60_000)
            p.rpush(keys.reports, farm.report_to_json(farm._report(task, "started", "w-1", None)))
            p.execute()
        time.sleep(0.01)
        with conn.pipeline() as p:
            p.rpush(keys.reports, farm.report_to_json(farm._report(task, "done", "w-1", None)))
            p.delete(keys.lease(task.key))
            p.execute()
    mm.wait(mm.finished, 10, "every frame done")
    assert all(s.state is FrameState.done for s in mm.frames.values())
    assert not [r for r in mm.reports if r.kind == "lost"]


def test_a_frame_taken_by_a_worker_that_vanished_unstarted_is_lost(
    mm: MiniManager, conn: Any
) -> None:
    from rq import Queue

    mm.run("j1", [tiny_scene()])
    job_id = rq_job_id(mm.tasks[0].key)
    # a worker took it off the queue (RQ marks it started) and died before it said anything
    Queue(farm.DEFAULT_QUEUE, connection=conn).remove(job_id)
    conn.hset(f"rq:job:{job_id}", "status", "started")
    mm.wait(lambda: mm.tasks[0].attempt == 2, 10, "a second attempt")
    assert mm.kinds(0) == [(1, "started"), (1, "lost")]
    assert mm.frames[0].failures == 1  # a worker's death counts
    assert Queue(farm.DEFAULT_QUEUE, connection=conn).job_ids == [rq_job_id(mm.tasks[0].key)]


def test_a_frame_whose_rq_job_redis_lost_goes_back_uncharged(mm: MiniManager, conn: Any) -> None:
    """An RQ job record that is gone (no worker marks a job it takes that way: Redis lost it)
    is no failure of the frame: a new attempt, nothing counted (issue 13, point 4.3)."""
    from rq import Queue

    mm.run("j1", [tiny_scene(), tiny_scene()])
    gone, emptied = rq_job_id(mm.tasks[0].key), rq_job_id(mm.tasks[1].key)
    conn.delete(f"rq:job:{gone}")  # its record lost (the queue entry stays: a worker skips it)
    Queue(farm.DEFAULT_QUEUE, connection=conn).remove(gone)
    conn.lrem(f"rq:queue:{farm.DEFAULT_QUEUE}", 0, emptied)  # only its queue entry lost
    mm.wait(lambda: all(t.attempt == 2 for t in mm.tasks.values()), 10, "second attempts")
    assert mm.kinds(0) == mm.kinds(1) == [(1, "requeued")]
    assert mm.dispatched_again == [0, 1] or mm.dispatched_again == [1, 0]
    assert all(st.failures == 0 and st.state is FrameState.queued for st in mm.frames.values())
    assert sorted(Queue(farm.DEFAULT_QUEUE, connection=conn).job_ids) == sorted(
        rq_job_id(t.key) for t in mm.tasks.values()
    )


# ------------------------------------------- real worker processes, behind the JobManager
@pytest.fixture
def farm_manager(redis_url: str, conn: Any, root: Path, tmp_path: Path) -> Iterator[JobManager]:
    """The service side of a farm: A's JobManager on an RQBackend (the wiring's pair)."""
    m = JobManager(tmp_path / "jobs.sqlite3", root, RQBackend(redis_url, lease_s=LEASE_S))
    m.start()
    yield m
    m.stop()


def _worker_names(workers: Workers) -> set[str]:
    return {f"{socket.gethostname()}-{p.pid}" for p in workers.procs}


def test_two_workers_render_a_job(
    farm_manager: JobManager, workers: Workers, pocl: Renderer, redis_url: str
) -> None:
    workers.start(2)
    doc = animation(8, tiny_scene())
    view, _ = farm_manager.submit(doc)
    events = run_to_end(farm_manager, view.id, timeout=45)

    job = farm_manager.get(view.id)
    assert job.state is JobState.done, job
    assert all(f.attempts == 1 and f.failures == 0 for f in job.frames)
    assert not [e for e in events if e.type == "frame.failed"]
    for k, scene_doc in enumerate(doc.frame_documents()):
        data = farm_manager.frame_path(view.id, k).read_bytes()
        assert _same_image(data, pocl.render(Scene.model_validate(scene_doc)).to_exr()), k
        assert job.frames[k].sha256 == hashlib.sha256(data).hexdigest()
    # one Renderer per worker for its life: only a worker's first frame builds the program
    by_worker: dict[str, list[bool]] = {}
    for f in sorted(job.frames, key=lambda f: f.started_at or 0):
        by_worker.setdefault(f.worker or "", []).append(f.stats["program_cached"])
    assert set(by_worker) <= _worker_names(workers)
    assert all(cached[1:] == [True] * (len(cached) - 1) for cached in by_worker.values())
    # both counted (their heartbeats), the one that started too late for a frame too
    wait_for(lambda: RQBackend(redis_url).workers == 2, 30, "both workers counted")


def test_cancel_drops_queued_frames_and_stops_the_running_one(
    farm_manager: JobManager, workers: Workers, root: Path, conn: Any
) -> None:
    (proc,) = workers.start(1)
    keys = FarmKeys()
    view, _ = farm_manager.submit(animation(4, slow_scene()))
    wait_for(lambda: list(conn.scan_iter(keys.lease("*"))), 30, "a frame to start")
    assert [f.frame for f in farm_manager.get(view.id).frames if f.state == "running"] == [0]
    farm_manager.cancel(view.id)
    events = run_to_end(farm_manager, view.id, timeout=30)
    # the one worker takes frames in order: once a job submitted after the cancel is done,
    # any frame wrongly left in the queue ahead of it has been taken (and seen below)
    after, _ = farm_manager.submit(animation(1, tiny_scene()))
    run_to_end(farm_manager, after.id, timeout=30)
    assert farm_manager.get(after.id, frames=False).state is JobState.done

    job = farm_manager.get(view.id)
    assert job.state is JobState.canceled
    assert all(f.state is FrameState.canceled for f in job.frames)
    assert [e.data["frame"] for e in farm_manager.events(view.id) if e.type == "frame.started"] == [
        0
    ]
    stopped = [e for e in events if e.type == "frame.canceled" and "attempt" in e.data]
    # the running one, stopped by its worker mid-frame: a frame run to its end would have
    # reported done and written its file
    assert [e.data["frame"] for e in stopped] == [0]
    assert not [e for e in farm_manager.events(view.id) if e.type == "frame.done"]
    assert not any((root / frame_output(view.id, k)).exists() for k in range(4))
    assert not any(conn.llen(f"rq:queue:{q}") for q in keys.queues)
    assert not list(conn.scan_iter(keys.lease("*")))
    assert proc.poll() is None  # the worker goes on


def test_a_killed_worker_s_frame_is_rendered_by_the_other(
    farm_manager: JobManager, workers: Workers, conn: Any, redis_url: str
) -> None:
    procs = workers.start(2)
    wait_for(lambda: RQBackend(redis_url).workers == 2, 30, "both workers to register")
    keys = FarmKeys()
    view, _ = farm_manager.submit(animation(3, slow_scene()))
    lease = wait_for(lambda: next(conn.scan_iter(keys.lease("*")), None), 30, "a frame to start")
    victim = conn.get(lease).decode()
    pid = int(victim.rsplit("-", 1)[1])
    assert pid in {p.pid for p in procs}
    workers.kill(pid)
    frame = int(lease.decode().rsplit("/", 2)[1])

    events = run_to_end(farm_manager, view.id, timeout=60)
    job = farm_manager.get(view.id)
    assert job.state is JobState.done, job
    for f in job.frames:
        _, channels = decode_exr(farm_manager.frame_path(view.id, f.frame).read_bytes())
        assert channels["A"].shape == (480, 640) and channels["A"].max() == 1.0
    again = job.frames[frame]
    assert (again.attempts, again.failures) == (2, 1)
    assert again.worker in _worker_names(workers) - {victim}
    (failed,) = [e for e in events if e.type == "frame.failed"]
    assert failed.data["frame"] == frame and failed.data["lost"] and failed.data["retry"]
    # found by its lease running out (RQBackend's check), not by RQ's own timeouts
    assert failed.data["error"] == f"lease of worker {victim!r} ran out", failed.data


def test_retry_and_idempotent_resubmission_on_the_farm(
    redis_url: str, conn: Any, workers: Workers, root: Path, tmp_path: Path, pocl: Renderer
) -> None:
    """A frame that fails for real on a worker (its file name is taken by a directory) is
    failed once its tries are spent; a resubmission with the same key is the same job; after
    the cause is gone, a retry renders the frame on the farm."""
    blocker = root / frame_output("farmretry", 1)
    blocker.mkdir(parents=True)
    m = JobManager(
        tmp_path / "jobs.sqlite3", root, RQBackend(redis_url, lease_s=LEASE_S),
        max_failures=2, new_id=lambda: "farmretry",
    )
    m.start()
    try:
        workers.start(1)
        doc = animation(3, tiny_scene())
        view, created = m.submit(doc, "shot-7-v1")
        again, created_again = m.submit(doc, "shot-7-v1")
        assert created and not created_again and again.id == view.id
        events = run_to_end(m, view.id, timeout=45)
        job = m.get(view.id)
        assert job.state is JobState.failed, job
        f1 = job.frames[1]
        assert (f1.state, f1.attempts, f1.failures) == (FrameState.failed, 2, 2)
        assert f1.error and "IsADirectoryError" in f1.error
        assert [f.state for f in (job.frames[0], job.frames[2])] == [FrameState.done] * 2
        assert [e.data["retry"] for e in events if e.type == "frame.failed"] == [True, False]

        blocker.rmdir()
        m.retry(view.id)
        run_to_end(m, view.id, timeout=45)
        job = m.get(view.id)
        assert job.state is JobState.done, job
        assert (job.frames[1].attempts, job.frames[1].failures) == (3, 0)
        want = pocl.render(Scene.model_validate(doc.frame_documents()[1])).to_exr()
        assert _same_image(m.frame_path(view.id, 1).read_bytes(), want)
    finally:
        m.stop()
