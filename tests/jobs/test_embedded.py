"""The embedded backend on the real renderer, and a service process killed mid-job."""

from __future__ import annotations

import hashlib
import json
import os
import signal
import socket
import sqlite3
import subprocess
import sys
import threading
import time
from pathlib import Path

import pytest
from isomarch.server.jobs.backend import FrameReport, FrameTask, frame_output
from isomarch.server.jobs.embedded import LocalBackend
from isomarch.server.render.engine import RenderCancelled, Renderer
from isomarch.server.render.exr import decode_exr

from .conftest import SCENE, Flaky, Gated, frame_of, positions_job, scene, until


class Reports:
    """Collects a backend's reports (from its worker threads)."""

    def __init__(self) -> None:
        self.got: list[FrameReport] = []
        self._lock = threading.Lock()

    def __call__(self, r: FrameReport) -> None:
        with self._lock:
            self.got.append(r)

    def kinds(self, frame: int) -> list[str]:
        with self._lock:
            return [r.kind for r in self.got if r.frame == frame]

    def final(self, frame: int) -> FrameReport | None:
        with self._lock:
            ends = [r for r in self.got if r.frame == frame and r.kind != "started"]
        return ends[-1] if ends else None


def _task(frame: int, priority: int = 0, x: float = 0.0, attempt: int = 1) -> FrameTask:
    doc = scene()
    doc["camera"]["position"] = [x, 0.0, 4.0]
    return FrameTask("j", frame, attempt, priority, doc, frame_output("j", frame))


@pytest.fixture
def backends(tmp_path: Path):
    made: list[LocalBackend] = []

    def make(renderers) -> tuple[LocalBackend, Reports]:
        b = LocalBackend(renderers, tmp_path, cancelled=RenderCancelled)
        reports = Reports()
        b.start(reports)
        made.append(b)
        return b, reports

    yield make
    for b in made:
        b.stop()


def test_tasks_run_by_priority_then_submission_and_write_their_file(
    backends, pocl: Renderer, tmp_path: Path
) -> None:
    gated = Gated(pocl)
    b, reports = backends([gated])
    b.submit(_task(0, x=0.0))
    until(lambda: gated.entered == 1)
    for frame, priority in ((1, 0), (2, 5), (3, 0), (4, 5)):
        b.submit(_task(frame, priority, x=float(frame)))
    assert b.pending == 4
    gated.gate.set()
    until(lambda: all(reports.final(k) for k in range(5)))
    assert [frame_of(s)[0] for s in gated.scenes] == [0.0, 2.0, 4.0, 1.0, 3.0]
    for k in range(5):
        assert reports.kinds(k) == ["started", "done"]
        stats = reports.final(k).stats
        data = (tmp_path / frame_output("j", k)).read_bytes()
        assert stats["bytes"] == len(data)
        assert stats["sha256"] == hashlib.sha256(data).hexdigest()
        assert stats["wall_s"] >= stats["total_s"] > 0
        assert isinstance(stats["program_cached"], bool)
    # named after this host and process: two servers' workers never share a name
    assert {r.worker for r in reports.got} == {f"{socket.gethostname()}-{os.getpid()}-0"}


def test_a_task_revoked_before_it_starts_never_runs(backends, pocl, tmp_path: Path) -> None:
    gated = Gated(pocl)
    b, reports = backends([gated])
    b.submit(_task(0))
    until(lambda: gated.entered == 1)
    b.submit(_task(1))
    assert b.revoke(_task(1).key) is True
    assert b.revoke(_task(1).key) is False  # gone already
    gated.gate.set()
    until(lambda: reports.final(0) is not None)
    b.submit(_task(2))  # the worker moves on to the next task, past the revoked one
    until(lambda: reports.final(2) is not None)
    assert reports.kinds(1) == [] and gated.entered == 2
    assert not (tmp_path / frame_output("j", 1)).exists()


def test_a_running_task_revoked_stops_at_the_engines_cancel_poll(
    backends, pocl, tmp_path: Path
) -> None:
    gated = Gated(pocl)
    b, reports = backends([gated])
    b.submit(_task(0))
    until(lambda: gated.entered == 1)
    assert b.revoke(_task(0).key) is False  # running: it is asked to stop
    gated.gate.set()  # the real render starts with its cancel hook already true
    until(lambda: reports.final(0) is not None)
    assert reports.kinds(0) == ["started", "canceled"]
    assert not (tmp_path / frame_output("j", 0)).exists()


def test_a_render_error_is_a_failed_report_with_its_text(backends, pocl) -> None:
    b, reports = backends([Flaky(pocl, bad=lambda s: True)])
    b.submit(_task(0))
    b.submit(_task(1))  # the worker survives the error
    until(lambda: reports.final(1) is not None)
    assert reports.final(0).kind == "failed"
    assert reports.final(0).error == "RuntimeError: boom: the device fell over"
    assert reports.final(1).kind == "done"


def test_the_same_attempt_submitted_twice_runs_once(backends, pocl) -> None:
    gated = Gated(pocl)
    b, reports = backends([gated])
    b.submit(_task(0))
    until(lambda: gated.entered == 1)
    b.submit(_task(0))  # while it runs
    b.submit(_task(1))
    b.submit(_task(1))  # while it waits
    gated.gate.set()
    until(lambda: reports.final(1) is not None)
    time.sleep(0.05)
    assert reports.kinds(0) == ["started", "done"] and reports.kinds(1) == ["started", "done"]


def test_two_renderers_render_two_frames_at_once(backends, pocl) -> None:
    a, b_ = Gated(pocl), Gated(pocl)
    b, reports = backends([a, b_])
    assert b.workers == 2
    b.submit(_task(0))
    b.submit(_task(1))
    until(lambda: a.entered == 1 and b_.entered == 1)  # both held at once
    a.gate.set()
    b_.gate.set()
    until(lambda: reports.final(0) is not None and reports.final(1) is not None)
    prefix = f"{socket.gethostname()}-{os.getpid()}"
    assert {r.worker for r in reports.got} == {f"{prefix}-0", f"{prefix}-1"}


def test_stop_leaves_the_running_task_unreported(tmp_path: Path, pocl) -> None:
    gated = Gated(pocl, poll=True)
    b = LocalBackend([gated], tmp_path, cancelled=RenderCancelled)
    reports = Reports()
    b.start(reports)
    b.submit(_task(0))
    b.submit(_task(1))
    until(lambda: gated.entered == 1)
    b.stop()
    assert reports.kinds(0) == ["started"]  # stopped by the shutdown: the manager requeues it
    assert reports.kinds(1) == []


# ---------------------------------------------------------------------- a killed process
SERVICE = r"""
import json, sys, time
from isomarch.server.jobs.model import JobDocument
from isomarch.server.jobs.wiring import make_manager
from isomarch.server.render.engine import Renderer, RenderCancelled
from isomarch.server.settings import Settings

data_dir, doc, delay = sys.argv[1], sys.argv[2], float(sys.argv[3])
real = Renderer(device="pocl")

class Slow:
    # each frame takes `delay` first, polling its cancel hook as a long render does
    def render(self, scene, cancel=None):
        end = time.monotonic() + delay
        while time.monotonic() < end:
            if cancel is not None and cancel():
                raise RenderCancelled("cancelled")
            time.sleep(0.01)
        return real.render(scene, cancel)

manager = make_manager(Settings(data_dir=data_dir, warmup=False), [Slow()], RenderCancelled)
manager.start()
view, created = manager.submit(JobDocument.model_validate_json(doc), idempotency_key="film")
print(json.dumps({"job": view.id, "created": created}), flush=True)
while manager.get(view.id, frames=False).state.value not in ("done", "failed", "canceled"):
    time.sleep(0.02)
manager.stop()
print("finished", flush=True)
"""


def _states(store: Path, job_id: str) -> list[str]:
    with sqlite3.connect(f"file:{store}?mode=ro", uri=True) as db:
        return [
            r[0]
            for r in db.execute(
                "SELECT state FROM frames WHERE job_id = ? ORDER BY frame", (job_id,)
            )
        ]


def test_a_service_killed_mid_job_resumes_and_every_frame_is_there_once(tmp_path: Path) -> None:
    n = 8
    doc = positions_job([0.1 * k for k in range(n)], name="film").model_dump_json(by_alias=True)
    script = tmp_path / "service.py"
    script.write_text(SERVICE)
    data = tmp_path / "data"
    env = {k: v for k, v in os.environ.items() if not k.startswith("ISOMARCH_")}

    def service(delay: float) -> subprocess.Popen[str]:
        return subprocess.Popen(
            [sys.executable, str(script), str(data), doc, str(delay)],
            stdout=subprocess.PIPE,
            stderr=subprocess.PIPE,
            text=True,
            env=env,
        )

    first = service(0.25)
    try:
        hello = json.loads(first.stdout.readline() or "{}")
        assert hello.get("created") is True, first.stderr.read()
        job_id = hello["job"]
        store = data / "jobs.sqlite3"
        until(
            lambda: (
                _states(store, job_id).count("done") >= 2 and "running" in _states(store, job_id)
            ),
            timeout=30,
        )
        first.send_signal(signal.SIGKILL)
        first.wait(10)
    finally:
        if first.poll() is None:
            first.kill()
    before = _states(store, job_id)
    assert "running" in before and "queued" in before, before

    second = service(0.0)
    out, err = second.communicate(timeout=60)
    assert second.returncode == 0, err
    hello = json.loads(out.splitlines()[0])
    assert hello == {"job": job_id, "created": False}  # the same job, resumed
    assert _states(store, job_id) == ["done"] * n

    frames_dir = data / "frames" / "jobs" / job_id
    assert sorted(p.name for p in frames_dir.iterdir()) == [f"frame_{k:06d}.exr" for k in range(n)]
    with sqlite3.connect(store) as db:
        rows = db.execute(
            "SELECT frame, sha256, attempts FROM frames WHERE job_id = ? ORDER BY frame",
            (job_id,),
        ).fetchall()
        done_events = db.execute(
            "SELECT data FROM events WHERE job_id = ? AND type = 'frame.done'", (job_id,)
        ).fetchall()
    assert sorted(json.loads(d)["frame"] for (d,) in done_events) == list(range(n))
    for frame, sha, attempts in rows:
        blob = (frames_dir / f"frame_{frame:06d}.exr").read_bytes()
        assert hashlib.sha256(blob).hexdigest() == sha
        header, channels = decode_exr(blob)
        assert set("RGBAZ") <= set(channels)
        assert channels["A"].shape == (SCENE["camera"]["height"], SCENE["camera"]["width"])
        assert channels["A"].max() == 1.0  # the surface is in view
        if before[frame] == "running":
            assert attempts == 2  # started by the killed process, then again
        if before[frame] == "done":
            assert attempts == 1  # kept, not rendered again
