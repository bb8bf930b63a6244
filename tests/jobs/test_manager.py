"""The job manager: with the real renderer behind the embedded backend, and with a hand-driven
backend where a test must choose exactly which report arrives when."""

from __future__ import annotations

import logging
import sqlite3
import sys
import threading
import time
import types
from pathlib import Path

import numpy as np
import pytest
from isomarch.server.jobs.backend import frame_output
from isomarch.server.jobs.embedded import LocalBackend
from isomarch.server.jobs.manager import (
    FrameNotFound,
    FrameNotReady,
    JobConflict,
    JobManager,
    JobNotFound,
)
from isomarch.server.jobs.model import FrameInvalid, JobDocument
from isomarch.server.jobs.states import FrameState, JobState
from isomarch.server.jobs.wiring import make_manager
from isomarch.server.render import auto
from isomarch.server.render.engine import RenderCancelled, Renderer
from isomarch.server.render.exr import decode_exr
from isomarch.server.render.prep import prepare_field
from isomarch.server.render.scene import Scene
from isomarch.server.settings import Settings

from .conftest import (
    Flaky,
    FrozenClock,
    Gated,
    ManualBackend,
    frame_of,
    positions_job,
    run_to_end,
    scene,
    until,
)


def _types(events) -> list[str]:
    return [e.type for e in events]


def _job_states(events) -> list[str]:
    return [e.data["state"] for e in events if e.type == "job"]


# ---------------------------------------------------------------------------- real renders
def test_each_frame_is_the_single_render_of_its_patched_scene(
    managers, renderer: Renderer, tmp_path: Path
) -> None:
    doc = JobDocument.model_validate(
        {
            "scene": scene(),
            "animate": {
                "count": 4,
                "tracks": [{"path": "/camera/position", "from": [-1, 0, 4], "to": [1, 0.5, 4]}],
            },
            "frames": [{}, {}, {"field": {"threshold": 0.45}}, {}],
        }
    )
    m = managers(renderers=[renderer])
    view, created = m.submit(doc)
    assert created and view.state is JobState.queued and view.frame_count == 4
    events = run_to_end(m, view.id)
    job = m.get(view.id)
    assert job.state is JobState.done and job.progress == 1.0 and job.eta_s == 0.0
    assert job.counts == {"queued": 0, "running": 0, "done": 4, "failed": 0, "canceled": 0}

    shas = set()
    for k in range(4):
        # the scene written out by hand, not through the job model
        want = scene()
        want["camera"]["position"] = [-1 + 2 * k / 3, 0.5 * k / 3, 4]
        if k == 2:
            want["field"]["threshold"] = 0.45
        alone = renderer.render(Scene.model_validate(want))
        data = m.frame_path(view.id, k).read_bytes()
        assert data == alone.to_exr(job=view.id, frame=k)  # the header names job and frame
        _, channels = decode_exr(data)
        for name, arr in alone.channels.items():  # RGB are half floats in the file
            np.testing.assert_array_equal(channels[name], arr.astype(channels[name].dtype))
        assert job.frames[k].sha256 and job.frames[k].bytes == len(data)
        shas.add(job.frames[k].sha256)
    assert len(shas) == 4  # the patches made four different images

    # the log: ids 1..n; queued first, done last; each frame started and done once
    assert [e.id for e in events] == list(range(1, len(events) + 1))
    assert _job_states(events) == ["queued", "running", "done"]
    assert events[0].type == "job" and events[-1].type == "job"
    assert sorted(e.data["frame"] for e in events if e.type == "frame.done") == [0, 1, 2, 3]
    assert sorted(e.data["frame"] for e in events if e.type == "frame.started") == [0, 1, 2, 3]


def test_auto_is_pinned_to_the_first_frames_choice(managers, renderer: Renderer) -> None:
    """Submitted without the HTTP layer's checks, a job's 'auto' is resolved on its first
    frame all the same (model.MethodPin) and every frame that says 'auto' runs it; a frame
    that sets its own method keeps it."""
    doc = scene()
    doc["render"] = {"method": "auto"}
    doc["camera"].update(width=16, height=12)
    frames = [{}, {"camera": {"width": 32, "height": 24}}, {"render": {"method": "march"}}]
    m = managers(renderers=[renderer])
    view, _ = m.submit(JobDocument.model_validate({"scene": doc, "frames": frames}))
    first = Scene.model_validate(doc)
    want = auto.choose(first, prepare_field(first))
    assert view.method_reason == want.reason
    run_to_end(m, view.id)
    ran = [m.get(view.id).frames[k].stats["method"] for k in range(3)]
    assert ran == [want.method, want.method, "march"]


def test_frames_after_the_first_reuse_the_built_program(managers) -> None:
    fresh = Renderer(device="pocl")  # its own program cache, empty
    m = managers(renderers=[fresh])
    view, _ = m.submit(positions_job([0.0, 0.1, 0.2, 0.3]))
    run_to_end(m, view.id)
    frames = m.get(view.id).frames
    assert [f.stats["program_cached"] for f in frames] == [False, True, True, True]


def test_a_later_job_of_higher_priority_overtakes_after_the_lookahead(managers, pocl) -> None:
    gated = Gated(pocl)
    m = managers(renderers=[gated])  # one worker: 2 tasks may wait in the backend
    low, _ = m.submit(positions_job([float(k) for k in range(6)], priority=0))
    until(lambda: gated.entered == 1)  # frame 0 renders; frames 1 and 2 wait in the backend
    high, _ = m.submit(positions_job([10.0, 11.0], y=1.0, priority=5))
    gated.gate.set()
    run_to_end(m, low.id)
    run_to_end(m, high.id)
    order = [frame_of(s) for s in gated.scenes]
    low_frames = [(float(k), 0.0) for k in range(6)]
    high_frames = [(10.0, 1.0), (11.0, 1.0)]
    # frame 0 was running and 1 already taken by the worker when the high job's first task went
    # in; from then on the high job goes first
    assert order == low_frames[:2] + high_frames + low_frames[2:]


def test_equal_priority_runs_in_submission_order(managers, pocl) -> None:
    gated = Gated(pocl)
    m = managers(renderers=[gated])
    first, _ = m.submit(positions_job([0.0, 1.0, 2.0]))
    second, _ = m.submit(positions_job([0.0, 1.0], y=1.0))
    gated.gate.set()
    run_to_end(m, second.id)
    run_to_end(m, first.id)
    assert [frame_of(s) for s in gated.scenes] == [
        (0.0, 0.0),
        (1.0, 0.0),
        (2.0, 0.0),
        (0.0, 1.0),
        (1.0, 1.0),
    ]


def test_cancel_cancels_queued_frames_at_once_and_stops_the_running_one(
    managers, pocl, tmp_path: Path
) -> None:
    gated = Gated(pocl)
    m = managers(renderers=[gated])
    view, _ = m.submit(positions_job([0.0, 0.1, 0.2, 0.3, 0.4]))
    until(lambda: gated.entered == 1)
    until(lambda: m.get(view.id).frames[0].state is FrameState.running)

    now = m.cancel(view.id)
    assert now.cancel_requested and now.state is JobState.running
    assert [f.state for f in now.frames] == [FrameState.running] + [FrameState.canceled] * 4

    gated.gate.set()  # the engine sees the cancel hook at its first poll and stops
    events = run_to_end(m, view.id)
    job = m.get(view.id)
    assert job.state is JobState.canceled
    assert [f.state for f in job.frames] == [FrameState.canceled] * 5
    assert gated.entered == 1  # the tasks waiting in the backend were revoked, never rendered
    assert events[-1].type == "job" and events[-1].data == {"state": "canceled"}
    assert sorted(e.data["frame"] for e in events if e.type == "frame.canceled") == [0, 1, 2, 3, 4]
    with pytest.raises(FrameNotReady) as info:
        m.frame_path(view.id, 0)
    assert info.value.state is FrameState.canceled
    assert not list((tmp_path / "frames").rglob("*.exr"))

    # canceled frames can be retried
    again = m.retry(view.id)
    assert not again.cancel_requested and again.state in (JobState.queued, JobState.running)
    run_to_end(m, view.id)
    assert m.get(view.id).state is JobState.done
    assert len(list((tmp_path / "frames").rglob("*.exr"))) == 5


def test_cancel_of_a_finished_job_changes_nothing(managers, pocl) -> None:
    m = managers(renderers=[pocl])
    view, _ = m.submit(positions_job([0.0]))
    events = run_to_end(m, view.id)
    after = m.cancel(view.id)
    assert after.state is JobState.done and not after.cancel_requested
    assert m.events(view.id) == events


def test_a_failed_frame_fails_the_job_and_retry_renders_it(managers, pocl, caplog) -> None:
    flaky = Flaky(pocl, bad=lambda s: frame_of(s) == (2.0, 0.0))
    m = managers(renderers=[flaky], max_failures=1)
    view, _ = m.submit(positions_job([0.0, 1.0, 2.0, 3.0]))
    events = run_to_end(m, view.id)
    job = m.get(view.id)
    assert job.state is JobState.failed
    assert [f.state for f in job.frames] == [FrameState.done] * 2 + [FrameState.failed] + [
        FrameState.done
    ]
    failed = [e for e in events if e.type == "frame.failed"]
    assert len(failed) == 1
    assert failed[0].data["frame"] == 2 and failed[0].data["retry"] is False
    assert "boom" in failed[0].data["error"] and "boom" in job.frames[2].error
    assert events[-1].data == {"state": "failed"}
    with pytest.raises(FrameNotReady) as info:
        m.frame_path(view.id, 2)
    assert info.value.state is FrameState.failed

    m.retry(view.id)
    run_to_end(m, view.id)
    job = m.get(view.id)
    assert job.state is JobState.done
    f2 = job.frames[2]
    assert (f2.attempts, f2.failures, f2.error) == (2, 0, None)
    assert [f.attempts for f in job.frames] == [1, 1, 2, 1]  # the others did not render again
    assert decode_exr(m.frame_path(view.id, 2).read_bytes())[1]["A"].shape == (24, 32)
    with pytest.raises(JobConflict):
        m.retry(view.id)  # nothing failed any more


def test_a_failure_under_the_limit_is_retried_by_itself(managers, pocl) -> None:
    flaky = Flaky(pocl, bad=lambda s: frame_of(s) == (1.0, 0.0))
    m = managers(renderers=[flaky], max_failures=3)
    view, _ = m.submit(positions_job([0.0, 1.0]))
    events = run_to_end(m, view.id)
    job = m.get(view.id)
    assert job.state is JobState.done
    assert (job.frames[1].attempts, job.frames[1].failures) == (2, 1)
    failed = [e.data for e in events if e.type == "frame.failed"]
    assert len(failed) == 1 and failed[0]["retry"] is True and failed[0]["attempt"] == 1
    done = [e.data for e in events if e.type == "frame.done" and e.data["frame"] == 1]
    assert [d["attempt"] for d in done] == [2]


def test_idempotent_submission(managers) -> None:
    m = managers(backend=ManualBackend())
    doc = positions_job([0.0, 1.0])
    first, created = m.submit(doc, idempotency_key="key-1")
    assert created
    again, created = m.submit(positions_job([0.0, 1.0]), idempotency_key="key-1")
    assert not created and again.id == first.id
    # the same document spelled with its defaults is the same document
    spelled = JobDocument.model_validate({**doc.model_dump(by_alias=True), "name": "job"})
    assert m.submit(spelled, idempotency_key="key-1") == (m.get(first.id), False)
    with pytest.raises(JobConflict):
        m.submit(positions_job([0.0, 2.0]), idempotency_key="key-1")
    other, created = m.submit(doc)  # no key: a new job every time
    assert created and other.id != first.id
    assert len(m.list()) == 2


def test_an_invalid_frame_stores_nothing(managers) -> None:
    m = managers(backend=ManualBackend())
    doc = JobDocument.model_validate({"scene": scene(), "frames": [{}, {"camera": {"width": -3}}]})
    with pytest.raises(FrameInvalid) as info:
        m.submit(doc, idempotency_key="k")
    assert info.value.frame == 1
    assert m.list() == []
    assert m.submit(positions_job([0.0]), idempotency_key="k")[1]  # the key was not taken


def test_delete_removes_the_job_its_events_its_files_and_its_key(
    managers, pocl, tmp_path: Path
) -> None:
    m = managers(renderers=[pocl])
    view, _ = m.submit(positions_job([0.0, 1.0]), idempotency_key="del")
    run_to_end(m, view.id)
    path = m.frame_path(view.id, 0)
    assert path.is_file()
    m.delete(view.id)
    assert not path.parent.exists()
    for call in (m.get, m.events, m.cancel, m.retry, m.delete):
        with pytest.raises(JobNotFound):
            call(view.id)
    with pytest.raises(JobNotFound):
        m.frame_path(view.id, 0)
    assert m.submit(positions_job([0.0, 1.0]), idempotency_key="del")[1]


def test_frame_path_errors(managers) -> None:
    m = managers(backend=ManualBackend())
    view, _ = m.submit(positions_job([0.0]))
    with pytest.raises(FrameNotFound):
        m.frame_path(view.id, 1)
    with pytest.raises(FrameNotReady) as info:
        m.frame_path(view.id, 0)
    assert info.value.state is FrameState.queued
    with pytest.raises(JobNotFound):
        m.frame_path("nope", 0)


# ---------------------------------------------------------------------------- hand-driven
def test_a_report_for_a_stale_attempt_is_dropped(managers, caplog) -> None:
    backend = ManualBackend()
    m = managers(backend=backend)
    view, _ = m.submit(positions_job([0.0, 1.0]))
    until(lambda: len(backend.tasks) == 2)
    t0 = backend.task(0)
    assert t0.attempt == 1
    backend.send(t0, "started")
    n = len(m.events(view.id))

    stale = type(t0)(**{**t0.__dict__, "attempt": 7})
    with caplog.at_level(logging.WARNING, logger="isomarch.jobs"):
        backend.send(stale, "done", stats={"bytes": 1})
        backend.send(stale, "failed", error="x")
    assert "stale report" in caplog.text
    assert len(m.events(view.id)) == n
    f0 = m.get(view.id).frames[0]
    assert f0.state is FrameState.running and f0.failures == 0

    backend.send(t0, "done", stats={"bytes": 10, "sha256": "ab", "wall_s": 1.0})
    backend.send(t0, "done", stats={"bytes": 99})  # a duplicate: already done
    frames = m.get(view.id).frames
    assert frames[0].state is FrameState.done and frames[0].bytes == 10
    assert [e.data["frame"] for e in m.events(view.id) if e.type == "frame.done"] == [0]

    # a stale 'started' is also told to stop
    backend.send(stale, "started")
    assert stale.key in backend.revoked


def test_dispatch_keeps_a_lookahead_of_two_tasks_per_worker(managers) -> None:
    backend = ManualBackend(workers=1)
    m = managers(backend=backend)
    m.submit(positions_job([float(k) for k in range(10)]))
    until(lambda: len(backend.tasks) == 2)
    time.sleep(0.05)
    assert [t.frame for t in backend.tasks] == [0, 1]
    backend.send(backend.task(0), "started")
    assert [t.frame for t in backend.tasks] == [0, 1, 2]
    backend.send(backend.task(0), "done", stats={})
    assert len(backend.tasks) == 3  # done frees no dispatch place: started did
    task = backend.tasks[1]
    assert task.scene["camera"]["position"] == [1.0, 0.0, 4.0]
    assert task.output == frame_output(task.job_id, 1) and task.priority == 0
    assert task.spec == backend.tasks[0].spec != ""


def test_a_lost_worker_counts_as_a_failure_and_the_frame_gets_a_new_attempt(managers) -> None:
    backend = ManualBackend()
    m = managers(backend=backend, max_failures=2)
    view, _ = m.submit(positions_job([0.0]))
    until(lambda: len(backend.tasks) == 1)
    backend.send(backend.task(0), "started")
    backend.send(backend.task(0), "lost")
    until(lambda: len(backend.tasks) == 2)
    assert backend.task(0).attempt == 2
    failed = [e.data for e in m.events(view.id) if e.type == "frame.failed"]
    assert failed[0]["lost"] is True and failed[0]["retry"] is True
    backend.send(backend.task(0), "started")
    backend.send(backend.task(0), "lost")
    job = m.get(view.id)
    assert job.state is JobState.failed and job.frames[0].failures == 2
    assert "lost" in job.frames[0].error


def test_a_final_report_without_its_start_still_counts(managers) -> None:
    backend = ManualBackend()
    m = managers(backend=backend)
    view, _ = m.submit(positions_job([0.0]))
    until(lambda: len(backend.tasks) == 1)
    backend.send(backend.task(0), "done", stats={"bytes": 5})
    job = m.get(view.id)
    assert job.state is JobState.done and job.frames[0].attempts == 1
    events = m.events(view.id)
    assert _types(events) == ["job", "frame.started", "frame.done", "job"]
    assert _job_states(events) == ["queued", "done"]


def test_times_come_from_the_injected_clock_and_eta_from_done_frames(
    managers, clock: FrozenClock
) -> None:
    backend = ManualBackend(workers=2)
    m = managers(backend=backend)
    created_at = clock.t
    view, _ = m.submit(positions_job([0.0, 1.0, 2.0, 3.0, 4.0]))
    assert view.created_at == created_at and view.eta_s is None
    until(lambda: len(backend.tasks) == 4)
    clock.advance(10)
    for k in (0, 1):
        backend.send(backend.task(k), "started")
    clock.advance(5)
    backend.send(backend.task(0), "done", stats={"wall_s": 2.0, "total_s": 1.5})
    backend.send(backend.task(1), "done", stats={"wall_s": 4.0, "total_s": 3.5})
    job = m.get(view.id)
    assert job.started_at == created_at + 10
    assert job.frames[0].finished_at == created_at + 15
    assert job.frames[0].render_s == 1.5 and job.frames[0].total_s == 2.0
    assert job.progress == pytest.approx(0.4)
    assert job.eta_s == pytest.approx(3.0 * 3 / 2)  # mean 3 s x 3 frames left / 2 workers
    assert job.finished_at is None
    for k in (2, 3, 4):
        until(lambda k=k: any(t.frame == k for t in backend.tasks))
        backend.send(backend.task(k), "done", stats={"wall_s": 1.0})
    clock.advance(1)
    job = m.get(view.id)
    assert job.state is JobState.done and job.finished_at == created_at + 15
    assert job.eta_s == 0.0


def test_list_is_newest_first_with_a_state_filter(managers) -> None:
    backend = ManualBackend()
    m = managers(backend=backend)
    a, _ = m.submit(positions_job([0.0]))
    b, _ = m.submit(positions_job([1.0]))
    c, _ = m.submit(positions_job([2.0]))
    m.cancel(b.id)
    assert [v.id for v in m.list()] == [c.id, b.id, a.id]
    assert all(v.frames == [] for v in m.list())
    assert [v.id for v in m.list(state=JobState.canceled)] == [b.id]
    assert [v.id for v in m.list(state=JobState.queued)] == [c.id, a.id]
    assert [v.id for v in m.list(limit=1, offset=1)] == [b.id]


def test_wait_returns_as_soon_as_an_event_is_logged(managers) -> None:
    backend = ManualBackend()
    m = managers(backend=backend)
    view, _ = m.submit(positions_job([0.0]))
    until(lambda: len(backend.tasks) == 1)
    last = m.events(view.id)[-1].id
    t0 = time.monotonic()
    assert m.wait(view.id, last, timeout=0.1) == []
    assert time.monotonic() - t0 >= 0.09

    threading.Timer(0.2, lambda: backend.send(backend.task(0), "started")).start()
    t0 = time.monotonic()
    got = m.wait(view.id, last, timeout=10)
    assert time.monotonic() - t0 < 5
    assert got and got[0].id == last + 1 and got[0].type == "frame.started"
    with pytest.raises(JobNotFound):
        m.wait("nope", 0, 0.01)


def test_restart_requeues_the_frame_left_running_and_keeps_the_done_ones(
    pocl, tmp_path: Path, clock: FrozenClock
) -> None:
    store, root = tmp_path / "jobs.sqlite3", tmp_path / "frames"
    gated = Gated(pocl, poll=True)
    first_pass = {"n": 0}

    class OnceThenGate:
        """Frame 0 renders; frame 1 is held at the gate while the service dies."""

        def render(self, scene, cancel=None):
            first_pass["n"] += 1
            if first_pass["n"] == 1:
                return pocl.render(scene, cancel)
            return gated.render(scene, cancel)

    a = JobManager(
        store, root, LocalBackend([OnceThenGate()], root, cancelled=RenderCancelled), clock=clock
    )
    a.start()
    view, _ = a.submit(positions_job([0.0, 1.0, 2.0, 3.0]))
    until(lambda: gated.entered == 1)
    until(lambda: a.get(view.id).frames[1].state is FrameState.running)
    done_0 = a.frame_path(view.id, 0).read_bytes()
    a.stop()  # the worker stops at the gate's cancel poll, without a report: as if killed

    with sqlite3.connect(store) as db:
        states = [
            r[0]
            for r in db.execute(
                "SELECT state FROM frames WHERE job_id = ? ORDER BY frame", (view.id,)
            )
        ]
    assert states == ["done", "running", "queued", "queued"]
    part = root / f"jobs/{view.id}/.frame_000001.exr.abc.part"
    part.write_bytes(b"half a file")  # what a kill during the write leaves

    b = JobManager(store, root, LocalBackend([pocl], root, cancelled=RenderCancelled), clock=clock)
    b.start()
    try:
        events = run_to_end(b, view.id)
        job = b.get(view.id)
    finally:
        b.stop()
    assert job.state is JobState.done
    assert [f.attempts for f in job.frames] == [1, 2, 1, 1]
    requeued = [e.data for e in events if e.type == "frame.queued"]
    assert requeued == [{"frame": 1, "attempt": 1, "reason": "restart"}]
    assert sorted(e.data["frame"] for e in events if e.type == "frame.done") == [0, 1, 2, 3]
    files = sorted(p.name for p in (root / "jobs" / view.id).iterdir())
    assert files == [f"frame_{k:06d}.exr" for k in range(4)]  # once each, no leftovers
    assert (root / frame_output(view.id, 0)).read_bytes() == done_0  # kept, not re-rendered
    assert _job_states(events)[-1] == "done" and events[-1].type == "job"


def test_make_manager_wires_the_embedded_backend(tmp_path: Path, pocl) -> None:
    settings = Settings(data_dir=tmp_path / "data", frame_max_failures=5)
    m = make_manager(settings, [pocl], RenderCancelled)
    try:
        assert isinstance(m.backend, LocalBackend) and m.backend.workers == 1
        assert m.max_failures == 5
        assert m.storage_root == settings.frames_root == tmp_path / "data" / "frames"
        assert (tmp_path / "data" / "jobs.sqlite3").is_file()
    finally:
        m.stop()


def test_make_manager_takes_the_farm_backend_from_its_module(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    made = []

    class RQBackend(ManualBackend):
        @classmethod
        def from_settings(cls, settings):
            made.append(settings)
            return cls(workers=4)

    fake = types.ModuleType("isomarch.server.jobs.farm")
    fake.RQBackend = RQBackend  # type: ignore[attr-defined]
    monkeypatch.setitem(sys.modules, "isomarch.server.jobs.farm", fake)
    settings = Settings(data_dir=tmp_path, jobs_mode="farm", redis_url="redis://localhost:1/0")
    m = make_manager(settings, [], RenderCancelled)
    try:
        assert isinstance(m.backend, RQBackend) and made == [settings]
    finally:
        m.stop()


def test_a_task_of_before_a_retry_cannot_touch_the_retried_frame(managers) -> None:
    backend = ManualBackend(revoke_result=False)  # the worker had already taken the task
    m = managers(backend=backend, max_failures=1)
    view, _ = m.submit(positions_job([0.0]))
    until(lambda: len(backend.tasks) == 1)
    old = backend.task(0)
    m.cancel(view.id)
    assert old.key in backend.revoked
    m.retry(view.id)
    until(lambda: len(backend.tasks) == 2)
    new = backend.task(0)
    assert new.attempt > old.attempt + 1  # the retry skipped a number
    backend.send(old, "started")  # the old worker, late
    backend.send(old, "canceled")
    assert m.get(view.id).frames[0].state is FrameState.queued
    backend.send(new, "started")
    backend.send(new, "done", stats={"bytes": 3})
    assert m.get(view.id).state is JobState.done


def test_a_task_canceled_before_it_started_is_dispatched_again(managers) -> None:
    backend = ManualBackend()
    m = managers(backend=backend)
    view, _ = m.submit(positions_job([0.0]))
    until(lambda: len(backend.tasks) == 1)
    backend.send(backend.task(0), "canceled")
    until(lambda: len(backend.tasks) == 2)
    assert backend.task(0).attempt == 2
    frame = m.get(view.id).frames[0]
    assert frame.state is FrameState.queued and frame.attempts == 0


def test_a_failure_reported_without_its_start_counts(managers) -> None:
    backend = ManualBackend()
    m = managers(backend=backend, max_failures=1)
    view, _ = m.submit(positions_job([0.0]))
    until(lambda: len(backend.tasks) == 1)
    backend.send(backend.task(0), "failed", error="bad task")
    job = m.get(view.id)
    assert job.state is JobState.failed
    assert (job.frames[0].attempts, job.frames[0].error) == (1, "bad task")
