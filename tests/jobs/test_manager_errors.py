"""The job manager's error paths: a backend whose submit raises, reports for a deleted job, an
exception inside the dispatch loop, and the per-job scene cache.

A hand-driven backend (conftest's ManualBackend) decides which report arrives when; faults are
injected by wrapping one call of the manager's store or backend, never by changing the manager.
Waits are on events (a task reaching the backend, a log record, a completed dispatch pass),
bounded by ``until``'s generous limit, never timed.
"""

from __future__ import annotations

import copy
import logging
import sqlite3
import threading
from collections import OrderedDict
from collections.abc import Callable, Iterable
from pathlib import Path
from typing import Any

import pytest
from isomarch.server.jobs.backend import FrameTask, frame_output
from isomarch.server.jobs.manager import JobManager, JobNotFound
from isomarch.server.jobs.model import JobDocument
from isomarch.server.jobs.states import FrameState, JobState
from isomarch.server.render.scene import Scene

from .conftest import FrozenClock, ManualBackend, positions_job, run_to_end, scene, until

DISPATCHER = "isomarch-jobs-dispatch"  # the name of the manager's dispatch thread
LOGGER = "isomarch.jobs"


def _records(caplog: pytest.LogCaptureFixture, text: str) -> list[logging.LogRecord]:
    return [r for r in list(caplog.records) if r.name == LOGGER and text in r.getMessage()]


def _sent(backend: ManualBackend) -> list[tuple[str, int, int]]:
    """(job, frame, attempt) of every task the backend accepted, in order."""
    return [(t.job_id, t.frame, t.attempt) for t in backend.tasks]


def _finish_all(backend: ManualBackend, tasks: Iterable[FrameTask]) -> None:
    for t in list(tasks):
        backend.send(t, "started")
        backend.send(t, "done", stats={"bytes": 1})


class SubmitFails(ManualBackend):
    """A ManualBackend whose submit raises (a queue that is down) for the tasks ``fail`` picks;
    it records each refused task and the thread that submitted it."""

    def __init__(self, fail: Callable[[FrameTask], bool], **kw: Any) -> None:
        super().__init__(**kw)
        self.fail = fail
        self.refused: list[tuple[FrameTask, str]] = []

    def submit(self, task: FrameTask) -> None:
        if self.fail(task):
            self.refused.append((task, threading.current_thread().name))
            raise ConnectionError(f"the queue is down: {task.key} not queued")
        super().submit(task)


class Passes:
    """Wraps the manager's ``_fill`` (the body of one dispatch pass) to count the passes the
    dispatch thread made, whether they ended in an exception or not. Holding ``hold`` keeps
    the dispatch thread out of its next pass (the manager's lock is not held meanwhile), so a
    test can tell which thread did what."""

    def __init__(self, m: JobManager) -> None:
        self.real = m._fill
        self.count = 0
        self.cond = threading.Condition()
        self.hold = threading.Lock()
        m._fill = self  # type: ignore[method-assign]

    def __call__(self) -> None:
        if threading.current_thread().name != DISPATCHER:
            return self.real()
        try:
            with self.hold:
                self.real()
        finally:
            with self.cond:
                self.count += 1
                self.cond.notify_all()

    def wait_for(self, n: int) -> None:
        with self.cond:
            assert self.cond.wait_for(lambda: self.count >= n, timeout=20), "no dispatch pass"


# ---------------------------------------------------------------------------- (a) submit raises
def test_a_task_the_backend_refuses_goes_back_to_the_queue_and_is_dispatched_again(
    managers, caplog
) -> None:
    caplog.set_level(logging.INFO, logger=LOGGER)
    backend = SubmitFails(lambda t: (t.frame, t.attempt) in {(0, 1), (2, 1)}, workers=1)
    m = managers(backend=backend)  # one worker: two tasks may wait in the backend
    view, _ = m.submit(positions_job([0.0, 1.0, 2.0]))
    job = view.id

    # the dispatch loop's first pass: frame 0 refused, frame 1 (the same batch) still accepted;
    # frame 0 goes out again by itself, as a new attempt, with nobody waking the loop
    until(lambda: len(backend.tasks) == 2)
    assert _sent(backend) == [(job, 1, 1), (job, 0, 2)]
    refused, thread = backend.refused[0]
    assert (refused.frame, refused.attempt, thread) == (0, 1, DISPATCHER)
    [rec] = _records(caplog, f"submitting {job}/0/1 failed")
    assert rec.levelno == logging.ERROR and rec.exc_info[0] is ConnectionError
    # nothing counted against the frame: no start, no failure, no event but the job's queued
    f0 = m.get(job).frames[0]
    assert (f0.state, f0.attempts, f0.failures, f0.error) == (FrameState.queued, 0, 0, None)
    assert [e.type for e in m.events(job)] == ["job"]

    # a refusal in the report path (frame 1's start frees a place: frame 2 is submitted from
    # the reporting thread) does not propagate into the backend's report call
    passes = Passes(m)
    with passes.hold:  # the loop waits: only the report can submit frame 2
        backend.send(backend.task(1), "started")
    refused, thread = backend.refused[1]
    assert (refused.frame, refused.attempt) == (2, 1)
    assert thread == threading.current_thread().name  # the reporting thread: no exception
    until(lambda: any(t.frame == 2 for t in backend.tasks))
    assert backend.task(2).attempt == 2

    # the refused attempt is stale: if the queue had taken it after all, its worker is stopped
    # and its reports change nothing
    ghost = backend.refused[0][0]
    n = len(m.events(job))
    backend.send(ghost, "started")
    backend.send(ghost, "failed", error="late")
    assert ghost.key in backend.revoked
    assert len(m.events(job)) == n and m.get(job).frames[0].failures == 0

    _finish_all(backend, [backend.task(0), backend.task(2)])
    backend.send(backend.task(1), "done", stats={"bytes": 1})
    final = m.get(job)
    assert final.state is JobState.done
    assert [(f.attempts, f.failures) for f in final.frames] == [(1, 0)] * 3
    assert not [e for e in m.events(job) if e.type == "frame.failed"]
    done = {e.data["frame"]: e.data["attempt"] for e in m.events(job) if e.type == "frame.done"}
    assert done == {0: 2, 1: 1, 2: 2}
    assert m._dispatcher is not None and m._dispatcher.is_alive()


def test_while_the_backend_refuses_everything_no_frame_fails_and_all_run_once_it_is_back(
    managers,
) -> None:
    down = threading.Event()
    down.set()
    backend = SubmitFails(lambda t: down.is_set(), workers=1)
    m = managers(backend=backend, max_failures=1)  # one failure would fail a frame for good
    view, _ = m.submit(positions_job([0.0, 1.0]))
    # the loop keeps trying, each pass with new attempt numbers, and the manager keeps serving
    until(lambda: len(backend.refused) >= 4)
    tries = [t.attempt for t, _ in backend.refused if (t.job_id, t.frame) == (view.id, 0)]
    assert tries == sorted(set(tries)) and len(tries) >= 2
    assert {name for _, name in backend.refused} == {DISPATCHER}
    job = m.get(view.id)
    assert job.state is JobState.queued
    assert [(f.state, f.failures) for f in job.frames] == [(FrameState.queued, 0)] * 2
    assert [e.type for e in m.events(view.id)] == ["job"]
    other, _ = m.submit(positions_job([5.0]))  # still takes jobs
    assert m.get(other.id).state is JobState.queued

    down.clear()
    until(lambda: len(backend.tasks) == 2)
    last = max(t.attempt for t, _ in backend.refused if (t.job_id, t.frame) == (view.id, 0))
    assert {(t.job_id, t.frame) for t in backend.tasks} == {(view.id, 0), (view.id, 1)}
    assert backend.task(0).attempt > last
    _finish_all(backend, backend.tasks[:2])
    until(lambda: len(backend.tasks) == 3)
    _finish_all(backend, backend.tasks[2:])
    assert m.get(view.id).state is JobState.done and m.get(other.id).state is JobState.done
    assert m.get(view.id).frames[0].attempts == 1


# ---------------------------------------------------------------------------- (b) deleted job
def test_reports_for_a_deleted_job_are_dropped_and_do_not_bring_it_back(
    managers, caplog, tmp_path: Path
) -> None:
    caplog.set_level(logging.INFO, logger=LOGGER)
    backend = ManualBackend(workers=1)
    m = managers(backend=backend)
    view, _ = m.submit(positions_job([0.0, 1.0]))
    until(lambda: len(backend.tasks) == 2)
    t0, t1 = backend.task(0), backend.task(1)
    backend.send(t0, "started")
    m.delete(view.id)
    assert {t0.key, t1.key} <= set(backend.revoked)

    # frame 0's worker did not hear the revoke in time: it writes its file, then reports; the
    # others report whatever they report; none of it may raise into the backend
    out = m.storage_root / frame_output(view.id, 0)
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_bytes(b"an EXR written after the delete")
    backend.send(t0, "done", stats={"bytes": 31, "sha256": "ab"})
    backend.send(t0, "canceled")
    backend.send(t1, "started")
    backend.send(t1, "failed", error="late")
    backend.send(t1, "lost")
    assert len(_records(caplog, "for a deleted job dropped")) == 5
    assert not out.exists() and not out.parent.exists()  # the late file is removed

    # gone everywhere: the API, the totals, the store file itself
    for call in (m.get, m.events, m.cancel, m.retry, m.delete):
        with pytest.raises(JobNotFound):
            call(view.id)
    with pytest.raises(JobNotFound):
        m.wait(view.id, 0, 0.01)
    assert m.list() == []
    totals, _ = m.frame_totals()
    assert set(totals.values()) == {0}
    with sqlite3.connect(tmp_path / "jobs.sqlite3") as db:
        left = [
            db.execute(f"SELECT COUNT(*) FROM {table} WHERE {col} = ?", (view.id,)).fetchone()[0]
            for table, col in (("jobs", "id"), ("frames", "job_id"), ("events", "job_id"))
        ]
    assert left == [0, 0, 0]

    # and no ghost holds a dispatch place: a new job gets both of one worker's places at once
    new, _ = m.submit(positions_job([3.0, 4.0]))
    until(lambda: len(backend.tasks) == 4)
    assert {(t.job_id, t.frame) for t in backend.tasks[2:]} == {(new.id, 0), (new.id, 1)}
    _finish_all(backend, backend.tasks[2:])
    assert m.get(new.id).state is JobState.done
    assert [e.data.get("state") for e in m.events(new.id) if e.type == "job"] == [
        "queued",
        "running",
        "done",
    ]


class DeafAtGate:
    """Holds each render at a gate, then renders for real without its cancel hook (a worker
    that does not hear the revoke of its job's delete)."""

    def __init__(self, real: Any) -> None:
        self.real = real
        self.gate = threading.Event()
        self.entered = threading.Event()

    def render(self, scene: Any, cancel: Callable[[], bool] | None = None) -> Any:
        self.entered.set()
        assert self.gate.wait(20), "the gate was never opened"
        return self.real.render(scene, None)


def test_a_real_render_that_finishes_after_its_job_was_deleted_leaves_nothing(
    managers, pocl, caplog, tmp_path: Path
) -> None:
    caplog.set_level(logging.INFO, logger=LOGGER)
    deaf = DeafAtGate(pocl)
    m = managers(renderers=[deaf])
    view, _ = m.submit(positions_job([0.0, 1.0]))
    assert deaf.entered.wait(20)
    until(lambda: m.get(view.id).frames[0].state is FrameState.running)
    m.delete(view.id)
    deaf.gate.set()  # the worker finishes frame 0, writes its EXR and reports done
    until(lambda: _records(caplog, f"{view.id}/0/1 done for a deleted job dropped"))
    # the report was about a file written: it goes, and its folder (the log line comes first)
    until(lambda: not (tmp_path / "frames" / "jobs" / view.id).exists())
    assert m.list() == []
    # the worker goes on with the next job (so the callback of the late report has returned)
    again, _ = m.submit(positions_job([0.5]))
    run_to_end(m, again.id)
    assert m.get(again.id).state is JobState.done
    assert sorted(p.name for p in (tmp_path / "frames" / "jobs").iterdir()) == [again.id]
    assert not _records(caplog, "the report callback failed")  # LocalBackend's catch-all


# ---------------------------------------------------------------------------- (c) dispatch loop
def test_an_exception_in_one_dispatch_pass_is_logged_and_the_loop_goes_on(managers, caplog) -> None:
    caplog.set_level(logging.INFO, logger=LOGGER)
    backend = ManualBackend(workers=1)
    m = managers(backend=backend)
    real = m._store.queued_jobs
    fired: list[str] = []

    def locked_once() -> list[tuple[str, int]]:
        jobs = real()
        if jobs and not fired:  # the first pass that has work to do
            fired.append(threading.current_thread().name)
            raise sqlite3.OperationalError("database is locked")
        return jobs

    m._store.queued_jobs = locked_once  # type: ignore[method-assign]
    a, _ = m.submit(positions_job([0.0, 1.0]))
    until(lambda: fired)
    assert fired == [DISPATCHER]
    # nobody wakes the loop again: its next pass, by itself, dispatches the frames
    until(lambda: len(backend.tasks) == 2)
    assert _sent(backend) == [(a.id, 0, 1), (a.id, 1, 1)]
    [rec] = _records(caplog, "dispatching frames failed")
    assert rec.levelno == logging.ERROR and rec.exc_info[0] is sqlite3.OperationalError
    assert rec.threadName == DISPATCHER
    assert m._dispatcher is not None and m._dispatcher.is_alive()

    b, _ = m.submit(positions_job([5.0]))
    _finish_all(backend, backend.tasks[:2])
    until(lambda: len(backend.tasks) == 3)
    _finish_all(backend, backend.tasks[2:])
    assert m.get(a.id).state is JobState.done and m.get(b.id).state is JobState.done


def test_a_store_error_midway_through_a_dispatch_pass_strands_no_frame(managers, caplog) -> None:
    caplog.set_level(logging.INFO, logger=LOGGER)
    backend = ManualBackend(workers=2)  # room for four tasks: all three frames in one pass
    m = managers(backend=backend)
    real = m._store.set_dispatches
    calls: list[str] = []

    def full_on_the_second(job_id: str, frame: int, dispatches: int) -> None:
        calls.append(threading.current_thread().name)
        if len(calls) == 2:
            raise sqlite3.OperationalError("database or disk is full")
        real(job_id, frame, dispatches)

    m._store.set_dispatches = full_on_the_second  # type: ignore[method-assign]
    passes = Passes(m)
    a, _ = m.submit(positions_job([0.0, 1.0]))
    until(lambda: _records(caplog, "dispatching frames failed"))
    assert calls[:2] == [DISPATCHER, DISPATCHER]
    b, _ = m.submit(positions_job([5.0]))
    seen = passes.count
    passes.wait_for(seen + 2)  # two more passes after the error (the loop's own ticks)
    missing = {(a.id, 0), (a.id, 1), (b.id, 0)} - {(t.job_id, t.frame) for t in backend.tasks}
    assert not missing, f"frames never submitted: {missing}"
    _finish_all(backend, backend.tasks)
    assert m.get(a.id).state is JobState.done and m.get(b.id).state is JobState.done


def test_a_job_whose_frame_cannot_be_built_does_not_stop_the_other_jobs(
    tmp_path: Path, caplog
) -> None:
    caplog.set_level(logging.INFO, logger=LOGGER)
    backend = ManualBackend(workers=1)
    store = tmp_path / "jobs.sqlite3"
    m = JobManager(store, tmp_path / "frames", backend, clock=FrozenClock())
    try:
        bad, _ = m.submit(positions_job([0.0, 1.0]))
        good, _ = m.submit(positions_job([5.0]))
        with sqlite3.connect(store) as db:  # the bad job's frame 1 cannot be read back
            db.execute(
                "UPDATE frames SET patch = 'not JSON' WHERE job_id = ? AND frame = 1", (bad.id,)
            )
        passes = Passes(m)
        m.start()
        passes.wait_for(2)  # the pass that start() wakes, and the loop's next one
        assert (good.id, 0) in {(t.job_id, t.frame) for t in backend.tasks}, (
            f"the other job got no task: {_sent(backend)}"
        )
        _finish_all(backend, [t for t in backend.tasks if t.job_id == good.id])
        assert m.get(good.id).state is JobState.done
    finally:
        m.stop()


# ---------------------------------------------------------------------------- (d) scene cache
SCENE_CACHE = 16  # JobManager._base_scene's bound: the base scenes of the last 16 jobs used


def _threshold_job(threshold: float, xs: list[float]) -> JobDocument:
    """A job whose base scene has ``threshold`` and whose frame k looks from (xs[k], 0, 4)."""
    base = scene()
    base["field"]["threshold"] = threshold
    frames = [{"camera": {"position": [x, 0.0, 4.0]}} for x in xs]
    return JobDocument.model_validate({"scene": base, "frames": frames})


def _want(threshold: float, x: float) -> Scene:
    """The frame's scene written out by hand, not through the job model or the cache."""
    s = scene()
    s["field"]["threshold"] = threshold
    s["camera"]["position"] = [x, 0.0, 4.0]
    return Scene.model_validate(s)


def _lru(uses: Iterable[str], bound: int) -> list[str]:
    """A reference LRU cache of ``bound`` entries fed ``uses``: its keys, oldest use first."""
    cache: OrderedDict[str, None] = OrderedDict()
    for key in uses:
        cache[key] = None
        cache.move_to_end(key)
        while len(cache) > bound:
            cache.popitem(last=False)
    return list(cache)


def test_the_scene_cache_evicts_the_least_recently_used_job_and_a_reused_one_is_right(
    managers,
) -> None:
    n = SCENE_CACHE + 2
    backend = ManualBackend(workers=4 * n)  # room for every frame at once
    m = managers(backend=backend, max_failures=5)
    thresholds = [0.2 + 0.01 * k for k in range(n)]
    ids = [m.submit(_threshold_job(th, [float(k)]))[0].id for k, th in enumerate(thresholds)]
    until(lambda: len(backend.tasks) == n)
    uses = [t.job_id for t in backend.tasks]
    assert uses == ids  # dispatched, and so first cached, in submission order
    assert list(m._scenes) == _lru(uses, SCENE_CACHE) == ids[-SCENE_CACHE:]
    for k, t in enumerate(backend.tasks):
        assert Scene.model_validate(t.scene) == _want(thresholds[k], float(k))

    def last_task(job: str) -> FrameTask:
        return [t for t in backend.tasks if t.job_id == job][-1]

    def redispatch(k: int) -> FrameTask:
        """Frame 0 of job k fails once; the retry is dispatched from the report at once."""
        before = last_task(ids[k])
        backend.send(before, "failed", error="again")
        until(lambda: last_task(ids[k]).attempt == before.attempt + 1)
        after = last_task(ids[k])
        uses.append(ids[k])
        return after

    # a hit on the oldest entry (job 2) makes it the newest; an evicted job (0) comes back
    # from the store, and the entry evicted for it is job 3, the least recently used, not 2
    for k in (2, 0, 1, 2):
        t = redispatch(k)
        assert Scene.model_validate(t.scene) == _want(thresholds[k], float(k)), k
        assert list(m._scenes) == _lru(uses, SCENE_CACHE), k
    assert ids[2] in m._scenes and ids[3] not in m._scenes and ids[4] not in m._scenes
    assert len(m._scenes) == SCENE_CACHE


def test_a_job_id_used_again_after_a_delete_gets_the_new_jobs_scene(managers) -> None:
    backend = ManualBackend(workers=1)
    m = managers(backend=backend, new_id=lambda: "job-a")  # every job is 'job-a'
    first, _ = m.submit(_threshold_job(0.3, [0.0]))
    until(lambda: len(backend.tasks) == 1)
    assert first.id in m._scenes
    m.delete(first.id)
    assert first.id not in m._scenes
    second, _ = m.submit(_threshold_job(0.5, [1.0]))
    assert second.id == first.id
    until(lambda: len(backend.tasks) == 2)
    assert Scene.model_validate(backend.tasks[1].scene) == _want(0.5, 1.0)


class Scribbles(ManualBackend):
    """A backend that keeps a copy of each task's scene as it came, then alters the task's
    scene in place (as a worker filling in defaults might)."""

    def __init__(self, **kw: Any) -> None:
        super().__init__(**kw)
        self.received: dict[int, dict[str, Any]] = {}

    def submit(self, task: FrameTask) -> None:
        self.received[task.frame] = copy.deepcopy(task.scene)
        task.scene["field"]["threshold"] = 0.9
        task.scene["camera"]["position"][0] = 99.0
        task.scene["mesh"]["vertices"].append([0.0, 0.0, 0.0])
        super().submit(task)


def test_the_cached_scene_is_not_shared_with_tasks_nor_changed_by_frame_patches(
    managers,
) -> None:
    backend = Scribbles(workers=1)  # two tasks at a time: frames 2 and 3 come from the cache
    m = managers(backend=backend)  # after the backend scribbled on the tasks of 0 and 1
    doc = JobDocument.model_validate(
        {
            "scene": scene(),
            "frames": [
                {"field": {"threshold": 0.45}},
                {"camera": {"position": [1.0, 0.0, 4.0]}},
                {},
                {"field": {"noise": None}},  # a member deleted
            ],
        }
    )
    view, _ = m.submit(doc)
    until(lambda: len(backend.tasks) == 2)
    for k in (0, 1):
        backend.send(backend.task(k), "started")
    until(lambda: len(backend.tasks) == 4)
    want = [scene() for _ in range(4)]
    want[0]["field"]["threshold"] = 0.45
    want[1]["camera"]["position"] = [1.0, 0.0, 4.0]
    del want[3]["field"]["noise"]
    for k in range(4):
        assert Scene.model_validate(backend.received[k]) == Scene.model_validate(want[k]), k
    assert Scene.model_validate(m._scenes[view.id]) == Scene.model_validate(scene())
