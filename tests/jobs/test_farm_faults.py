"""Farm faults with the real processes (issue 13, point 4): a Redis killed mid-job and started
again, a Redis that lost its data, a worker killed outright, a frame that runs too long, and a
service started without its Redis.

Each test starts its own redis-server on a free loopback port (the fixture of test_farm.py is
shared by its module and never killed), real ``isomarch-server worker`` processes, and, where
health is looked at, a real ``isomarch-server serve``. Measured figures are printed (``-s``).
"""

from __future__ import annotations

import json
import os
import signal
import socket
import subprocess
import sys
import threading
import time
import urllib.request
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import pytest
import redis
from isomarch.server.jobs import farm
from isomarch.server.jobs.backend import FrameTask, frame_output
from isomarch.server.jobs.farm import FarmKeys, RQBackend, WorkerContext, rq_job_id
from isomarch.server.jobs.manager import Event, JobManager
from isomarch.server.jobs.states import FrameState, JobState
from isomarch.server.render.engine import Renderer

from tests.api.helpers import free_port
from tests.jobs.conftest import run_to_end
from tests.jobs.farm_helpers import (
    MiniManager,
    RedisServer,
    Workers,
    animation,
    march_scene,
    require_redis_server,
    stop_process,
    tiny_scene,
    wait_for,
)

#: short, so a dead worker and a lost frame are found within the test's patience
LEASE_S = 2.0
#: the audit's outage (issue 13: "Redis killed for 10 s mid-job")
OUTAGE_S = 10.0

require_redis_server()  # skips this module without the binary; fails it under CI
pytestmark = pytest.mark.farm


def _run_burst_worker(ctx: WorkerContext) -> None:
    """farm.run_worker in this process until the queue is empty; RQ installs its own SIGINT and
    SIGTERM handlers, which are put back as they were."""
    handlers = {s: signal.getsignal(s) for s in (signal.SIGINT, signal.SIGTERM)}
    try:
        farm.run_worker(ctx, FarmKeys(), burst=True, logging_level="WARNING")
    finally:
        for s, h in handlers.items():
            signal.signal(s, h)


@pytest.fixture
def root(tmp_path: Path) -> Path:
    (tmp_path / "frames").mkdir()
    return tmp_path / "frames"


@pytest.fixture
def servers(tmp_path: Path) -> Iterator[list[RedisServer]]:
    """The test's redis-servers (made by :func:`_redis`), stopped at the end."""
    made: list[RedisServer] = []
    yield made
    for s in made:
        s.stop()


def _redis(servers: list[RedisServer], tmp_path: Path, *, persist: bool) -> RedisServer:
    workdir = tmp_path / f"redis{len(servers)}"
    workdir.mkdir()
    server = RedisServer(workdir, persist=persist)
    servers.append(server)
    server.start()
    return server


def _names(procs: list[subprocess.Popen]) -> set[str]:
    return {f"{socket.gethostname()}-{p.pid}" for p in procs}


def _counts(m: JobManager, job_id: str) -> dict[str, int]:
    return m.get(job_id, frames=False).counts


def _assert_nothing_charged(m: JobManager, job_id: str) -> None:
    job = m.get(job_id)
    assert job.state is JobState.done, job
    assert [(f.frame, f.failures, f.error) for f in job.frames if f.failures] == []
    assert [e.data for e in m.events(job_id) if e.type == "frame.failed"] == []
    for f in job.frames:
        assert m.frame_path(job_id, f.frame).stat().st_size == f.bytes


def _first_after(events: list[Event], kind: str, at: float) -> dict[str, float]:
    """Per worker: seconds from ``at`` to its first ``kind`` event after it."""
    out: dict[str, float] = {}
    for e in events:
        if e.type == kind and e.at > at:
            out.setdefault(e.data.get("worker") or "?", e.at - at)
    return out


@pytest.fixture
def farm_run(tmp_path: Path, root: Path) -> Iterator[dict[str, Any]]:
    """Where a test puts its manager and workers, stopped (and the workers' logs printed) at
    the end."""
    run: dict[str, Any] = {}
    yield run
    if "workers" in run:
        run["workers"].stop_all()
        print(run["workers"].logs())
    if "manager" in run:
        run["manager"].stop()


def _farm(
    run: dict[str, Any], url: str, root: Path, tmp_path: Path, n: int = 2, **backend: Any
) -> tuple[JobManager, Workers, list[subprocess.Popen]]:
    max_failures = backend.pop("max_failures", 3)
    m = JobManager(
        tmp_path / "jobs.sqlite3",
        root,
        RQBackend(url, lease_s=LEASE_S, **backend),
        max_failures=max_failures,
    )
    m.start()
    run["manager"] = m
    workers = Workers(url, root, tmp_path)
    run["workers"] = workers
    procs = workers.start(n)
    wait_for(lambda: m.backend.workers == n, 60, f"{n} workers' heartbeats")
    return m, workers, procs


# ------------------------------------------------------------------- 4.1: Redis restarts
def test_workers_survive_a_redis_restart_mid_job(
    servers: list[RedisServer], farm_run: dict[str, Any], root: Path, tmp_path: Path
) -> None:
    """redis-server killed (SIGKILL) for 10 s while frames render, then started again on the
    same port and append-only file: both workers go on taking frames (the same processes),
    the job finishes, and no failure is charged to any frame."""
    srv = _redis(servers, tmp_path, persist=True)
    m, workers, procs = _farm(farm_run, srv.url, root, tmp_path)
    pids = [p.pid for p in procs]
    view, _ = m.submit(animation(16, march_scene(steps=1024)))
    wait_for(
        lambda: _counts(m, view.id)["done"] >= 1 and _counts(m, view.id)["running"] >= 1,
        60,
        "a frame done and one rendering",
    )
    srv.kill()
    killed = time.time()
    time.sleep(OUTAGE_S)
    assert [p.poll() for p in procs] == [None, None], "a worker exited while Redis was away"
    srv.start()
    back = time.time()
    events = run_to_end(m, view.id, timeout=180)

    _assert_nothing_charged(m, view.id)
    assert [p.poll() for p in procs] == [None, None] and [p.pid for p in procs] == pids
    started = _first_after(events, "frame.started", back)
    # both workers, the same processes, took frames again after the restart
    assert set(started) == _names(procs), (started, _names(procs))
    wait_for(lambda: m.backend.workers == 2, 10, "both heartbeats back")
    attempts = sum(f.attempts for f in m.get(view.id).frames)
    print(
        f"\nRedis down {back - killed:.1f} s; after its restart each worker's first frame "
        f"started after {', '.join(f'{v:.2f} s' for v in sorted(started.values()))}; "
        f"job done {max(e.at for e in events) - back:.1f} s after the restart; "
        f"{attempts} attempts for 16 frames; 0 failures"
    )


# ------------------------------------------------------------- 4.3: Redis loses its data
@pytest.mark.parametrize("loss", ["restart-empty", "flushall"])
def test_a_redis_that_lost_its_data_charges_no_failure(
    loss: str, servers: list[RedisServer], farm_run: dict[str, Any], root: Path, tmp_path: Path
) -> None:
    """Redis without persistence restarted mid-job (or FLUSHALL): the queued tasks, the
    leases and the reports in flight are gone. The frames go back to the queue; none is
    charged a failure, and the job finishes on the same workers."""
    srv = _redis(servers, tmp_path, persist=False)
    m, workers, procs = _farm(farm_run, srv.url, root, tmp_path)
    view, _ = m.submit(animation(12, march_scene()))
    wait_for(
        lambda: _counts(m, view.id)["done"] >= 1 and _counts(m, view.id)["running"] >= 1,
        60,
        "a frame done and one rendering",
    )
    lost_at = time.time()
    if loss == "restart-empty":
        srv.kill()
        time.sleep(2.0)
        srv.start()
    else:
        c = redis.Redis.from_url(srv.url)
        c.flushall()
        c.close()
    events = run_to_end(m, view.id, timeout=120)

    _assert_nothing_charged(m, view.id)
    requeued = [e.data for e in events if e.type == "frame.queued" or (
        e.type == "frame.started" and e.at > lost_at and e.data["attempt"] > 1
    )]
    assert requeued, "no frame needed a new attempt: the loss was not exercised"
    for e in events:
        if e.type == "frame.queued":
            assert e.data["reason"] == "backend" and "Redis" in e.data["error"], e.data
    assert [p.poll() for p in procs] == [None, None]
    print(
        f"\n{loss}: {len(requeued)} frames sent again, "
        f"{sum(f.attempts for f in m.get(view.id).frames)} attempts for 12 frames, 0 failures"
    )


def test_a_running_frame_whose_lease_redis_lost_goes_back_uncharged(
    servers: list[RedisServer], tmp_path: Path, root: Path
) -> None:
    """A frame a worker ('ghost-1', which then says nothing more) is rendering when Redis is
    flushed: the service waits one lease for the worker to set its lease again, then sends
    the frame again: a frame.queued event naming Redis, and no failure."""
    from rq import Queue

    srv = _redis(servers, tmp_path, persist=False)
    m = JobManager(tmp_path / "jobs.sqlite3", root, RQBackend(srv.url, lease_s=LEASE_S))
    m.start()
    c = redis.Redis.from_url(srv.url)
    try:
        view, _ = m.submit(animation(1, tiny_scene()))
        key = f"{view.id}/0/1"
        queue = Queue(farm.DEFAULT_QUEUE, connection=c)
        wait_for(lambda: queue.job_ids == [rq_job_id(key)], 10, "the task on RQ")
        queue.remove(rq_job_id(key))  # what a worker does as it takes it
        c.hset(f"rq:job:{rq_job_id(key)}", "status", "started")
        started = farm._report(FrameTask(view.id, 0, 1, 0, {}, ""), "started", "ghost-1", None)
        keys = FarmKeys()
        with c.pipeline() as p:
            p.set(keys.lease(key), "ghost-1", px=60_000)
            p.rpush(keys.reports, farm.report_to_json(started))
            p.execute()
        wait_for(lambda: _counts(m, view.id)["running"] == 1, 10, "the frame running")
        c.flushall()
        flushed = time.monotonic()
        wait_for(
            lambda: [e for e in m.events(view.id) if e.type == "frame.queued"], 20, "a requeue"
        )
        took = time.monotonic() - flushed
        (queued,) = [e.data for e in m.events(view.id) if e.type == "frame.queued"]
        assert queued["reason"] == "backend" and queued["attempt"] == 1
        assert "Redis lost its data" in queued["error"], queued
        f = m.get(view.id).frames[0]
        assert (f.attempts, f.failures, f.error) == (1, 0, None)
        assert not [e for e in m.events(view.id) if e.type == "frame.failed"]
        assert took >= LEASE_S  # it gave the worker one lease to come back
        # and the frame is out again, as attempt 2
        wait_for(lambda: queue.job_ids == [rq_job_id(f"{view.id}/0/2")], 10, "attempt 2 on RQ")
        print(f"\nflushed Redis: the running frame was sent again after {took:.2f} s, uncharged")
    finally:
        c.close()
        m.stop()


# ------------------------------------------------------------------ 4.2: dead workers
def _serve(tmp_path: Path, url: str) -> tuple[subprocess.Popen, str]:
    port = free_port()
    env = {k: v for k, v in os.environ.items() if not k.startswith("ISOMARCH_")}
    env.update(
        ISOMARCH_JOBS_MODE="farm",
        ISOMARCH_REDIS_URL=url,
        ISOMARCH_DATA_DIR=str(tmp_path / "service"),
        ISOMARCH_STORAGE_ROOT=str(tmp_path / "frames"),
        ISOMARCH_PORT=str(port),
        ISOMARCH_WARMUP="false",
        ISOMARCH_FRAME_LEASE_S=str(LEASE_S),
        ISOMARCH_LOG_LEVEL="warning",
    )
    exe = Path(sys.executable).with_name("isomarch-server")
    log = open(tmp_path / "serve.log", "wb")
    proc = subprocess.Popen([str(exe), "serve"], env=env, stdout=log, stderr=subprocess.STDOUT)
    log.close()
    return proc, f"http://127.0.0.1:{port}"


def _health(base: str) -> dict[str, Any] | None:
    try:
        with urllib.request.urlopen(base + "/v1/health", timeout=2) as r:
            return json.loads(r.read())
    except OSError:
        return None


def test_a_killed_worker_stops_counting_within_a_lease(
    servers: list[RedisServer], root: Path, tmp_path: Path
) -> None:
    """Two workers, one SIGKILLed: within one lease (and a check) GET /v1/health's
    jobs.workers counts only the live one, while RQ's own registry still lists both."""
    from rq import Queue, Worker

    srv = _redis(servers, tmp_path, persist=False)
    proc, base = _serve(tmp_path, srv.url)
    workers = Workers(srv.url, root, tmp_path)
    try:
        wait_for(lambda: proc.poll() is None and _health(base), 60, "the service", every=0.2)
        victim, survivor = workers.start(2)
        wait_for(lambda: _health(base)["jobs"]["workers"] == 2, 60, "2 workers in health")
        workers.kill(victim.pid)
        killed = time.monotonic()
        seen: list[int] = []

        def one() -> bool:
            seen.append(_health(base)["jobs"]["workers"])
            return seen[-1] == 1

        wait_for(one, LEASE_S + 10, "health to count 1 worker", every=0.05)
        delay = time.monotonic() - killed
        c = redis.Redis.from_url(srv.url)
        rq_count = Worker.count(queue=Queue("isomarch", connection=c))
        c.close()
        print(
            f"\nworker SIGKILLed: health counted 1 worker after {delay:.2f} s "
            f"(lease {LEASE_S} s); RQ's registry still lists {rq_count}"
        )
        assert delay <= LEASE_S + 1.0, delay
        assert rq_count == 2  # RQ's registration lingers (minutes): the service does not use it
        assert survivor.poll() is None
        time.sleep(LEASE_S)  # and it stays counted: its heartbeat goes on
        assert _health(base)["jobs"]["workers"] == 1
    finally:
        workers.stop_all()
        print(workers.logs())
        stop_process(proc)
        print((tmp_path / "serve.log").read_text(errors="replace"))


# --------------------------------------------------------------- 4.4: frame time limit
def test_a_frame_past_its_time_limit_is_failed_and_its_worker_stops_it(
    servers: list[RedisServer], farm_run: dict[str, Any], root: Path, tmp_path: Path
) -> None:
    """frame_time_limit_s 1 s on a frame that takes about 7 s: each try is failed (counted,
    with the reason), its worker stops rendering it at its next cancel poll (no file, RQ's
    result 'canceled'), and takes the next job's frame."""
    srv = _redis(servers, tmp_path, persist=False)
    m, workers, (proc,) = _farm(
        farm_run, srv.url, root, tmp_path, n=1, time_limit_s=1.0, max_failures=2
    )
    view, _ = m.submit(animation(1, march_scene(1024, 768, steps=512, octaves=6)))
    events = run_to_end(m, view.id, timeout=120)

    job = m.get(view.id)
    f = job.frames[0]
    assert job.state is JobState.failed
    assert (f.state, f.attempts, f.failures) == (FrameState.failed, 2, 2)
    assert "time limit of 1 s" in f.error and "told to stop" in f.error, f.error
    failed = [e.data for e in events if e.type == "frame.failed"]
    assert [d["retry"] for d in failed] == [True, False]
    assert all("time limit of 1 s" in d["error"] and not d["lost"] for d in failed)
    assert not (root / frame_output(view.id, 0)).exists()
    # the worker stopped each try (a try run to its end would have said 'done')
    c = redis.Redis.from_url(srv.url)
    stopped = {}
    for attempt in (1, 2):
        rq_job = wait_for(
            lambda a=attempt: _finished(c, rq_job_id(f"{view.id}/0/{a}")), 30, "the worker"
        )
        stopped[attempt] = (rq_job.ended_at - rq_job.started_at).total_seconds()
        assert rq_job.return_value() == "canceled"
    c.close()
    # and it is free for the next frame
    after, _ = m.submit(animation(1, tiny_scene()))
    run_to_end(m, after.id, timeout=60)
    assert m.get(after.id, frames=False).state is JobState.done
    assert proc.poll() is None
    print(
        "\ntime limit 1 s: each try ran "
        + ", ".join(f"{s:.2f} s" for s in stopped.values())
        + " on its worker before it stopped (the frame alone takes about 7 s)"
    )


def _finished(conn: Any, job_id: str) -> Any:
    from rq.job import Job, JobStatus

    try:
        job = Job.fetch(job_id, connection=conn)
    except Exception:
        return None
    return job if job.get_status() is JobStatus.FINISHED else None


def test_the_time_limit_setting_is_validated(tmp_path: Path) -> None:
    from isomarch.server.jobs.wiring import make_backend
    from isomarch.server.settings import Settings
    from pydantic import ValidationError

    assert Settings(data_dir=tmp_path).frame_time_limit_s == 3600.0
    for bad in (0, -5, float("nan"), float("inf"), 8 * 24 * 3600, "soon"):
        with pytest.raises(ValidationError, match="frame_time_limit_s"):
            Settings(data_dir=tmp_path, frame_time_limit_s=bad)
    settings = Settings(
        data_dir=tmp_path, jobs_mode="farm", redis_url="redis://127.0.0.1:1/0",
        frame_time_limit_s=90,
    )
    assert make_backend(settings, [], RuntimeError).time_limit_s == 90.0


# ----------------------------------------------------- 4.1: the supervisor, in process
def test_the_worker_s_supervisor_starts_rq_s_loop_again(
    servers: list[RedisServer],
    tmp_path: Path,
    root: Path,
    pocl: Renderer,
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    """RQ's loop ends when Redis fails it between frames (here: a connection error right after
    a frame, and a teardown that cannot reach Redis either, as when it is gone): run_worker
    waits for Redis, marks the old RQ worker dead, and goes on in the same process."""

    srv = _redis(servers, tmp_path, persist=False)
    conn = redis.Redis.from_url(srv.url)
    backend = RQBackend(srv.url, lease_s=LEASE_S)  # not started: reports stay in the list
    for k in range(3):
        backend.submit(FrameTask("sup", k, 1, 0, tiny_scene(), frame_output("sup", k)))
    real = farm.worker_class
    broke: list[str] = []

    def flaky(stopping: threading.Event | None = None) -> type:
        class Flaky(real(stopping)):  # type: ignore[misc]
            def execute_job(self, job: Any, queue: Any) -> None:
                super().execute_job(job, queue)
                if not broke:
                    broke.append("execute")
                    raise redis.ConnectionError("Redis went away after a frame (injected)")

            def register_death(self) -> None:
                if broke == ["execute"]:
                    broke.append("teardown")
                    raise redis.ConnectionError("Redis still away at teardown (injected)")
                super().register_death()

        return Flaky

    monkeypatch.setattr(farm, "worker_class", flaky)
    _run_burst_worker(WorkerContext(renderer=pocl, storage_root=root, connection=conn,
                                    name="sup-1"))
    assert broke == ["execute", "teardown"]
    reports = [farm.report_from_json(r) for r in conn.lrange(FarmKeys().reports, 0, -1)]
    assert sorted(r.frame for r in reports if r.kind == "done") == [0, 1, 2]
    assert all(r.worker == "sup-1" for r in reports)
    # its heartbeat is gone with it
    assert not conn.exists(FarmKeys().worker("sup-1"))
    assert not conn.sismember(FarmKeys().workers, "sup-1")
    conn.close()


def test_frames_submitted_while_redis_is_away_are_enqueued_when_it_is_back(
    servers: list[RedisServer], tmp_path: Path, root: Path, pocl: Renderer
) -> None:
    """The manager's dispatch during an outage is not refused (which would cost an attempt
    and log a traceback per frame and pass): the backend keeps the tasks and enqueues them
    once Redis answers; they render, and nothing is counted against them."""

    from rq import Queue

    srv = _redis(servers, tmp_path, persist=False)
    backend = RQBackend(srv.url, lease_s=LEASE_S)
    mm = MiniManager(backend)
    backend.start(mm.report)
    try:
        srv.kill()
        mm.run("away", [tiny_scene(), tiny_scene()])  # does not raise
        time.sleep(1.0)
        srv.start()
        conn = redis.Redis.from_url(srv.url)
        queue = Queue(farm.DEFAULT_QUEUE, connection=conn)
        want = sorted(rq_job_id(t.key) for t in mm.tasks.values())
        wait_for(lambda: sorted(queue.job_ids) == want, 10, "the tasks enqueued")
        assert mm.reports == []
        _run_burst_worker(WorkerContext(renderer=pocl, storage_root=root, connection=conn,
                                        name="late-1"))
        mm.wait(mm.finished, 20, "both frames done")
        assert [(k, st.state, st.attempts, st.failures) for k, st in mm.frames.items()] == [
            (0, FrameState.done, 1, 0),
            (1, FrameState.done, 1, 0),
        ]
        conn.close()
    finally:
        backend.stop()


# ------------------------------------------------------- 4.5: serve without its Redis
def test_serve_in_farm_mode_without_redis_says_so_in_one_line(tmp_path: Path) -> None:
    url = f"redis://127.0.0.1:{free_port()}/0"
    env = {k: v for k, v in os.environ.items() if not k.startswith("ISOMARCH_")}
    env.update(
        ISOMARCH_JOBS_MODE="farm",
        ISOMARCH_REDIS_URL=url,
        ISOMARCH_DATA_DIR=str(tmp_path),
        ISOMARCH_PORT=str(free_port()),
        ISOMARCH_WARMUP="false",
    )
    exe = Path(sys.executable).with_name("isomarch-server")
    t0 = time.monotonic()
    proc = subprocess.run(
        [str(exe), "serve"], env=env, capture_output=True, text=True, timeout=60
    )
    took = time.monotonic() - t0
    assert proc.returncode == 1, proc
    lines = proc.stderr.strip().splitlines()
    assert len(lines) == 1, proc.stderr
    assert f"cannot reach Redis at {url}" in lines[0] and "Connection refused" in lines[0]
    assert "Traceback" not in proc.stderr and proc.stdout == ""
    # and it stopped before any start-up work: the data dir has no job store
    assert not (tmp_path / "jobs.sqlite3").exists()
    print(f"\nserve without Redis: exit 1 after {took:.2f} s: {lines[0]}")
