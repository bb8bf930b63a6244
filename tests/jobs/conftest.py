"""Fixtures and helpers of the job tests: tiny scenes, a frozen clock, a hand-driven backend,
and wrappers that hold the real renderer still or make it fail.

The wrappers never fake an image: a render that goes through renders on the real PoCL
renderer, and a cancellation that reaches the engine is the engine's own RenderCancelled.
"""

from __future__ import annotations

import copy
import threading
import time
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

import pytest
from isomarch.server.jobs.backend import FrameReport, FrameTask, Report
from isomarch.server.jobs.embedded import LocalBackend
from isomarch.server.jobs.manager import Event, JobManager
from isomarch.server.jobs.model import JobDocument
from isomarch.server.render.engine import RenderCancelled, Renderer

from ..render.helpers import MINIMAL

#: FIELD.md's minimal document, shrunk to 32 x 24 pixels on a 16-cell grid (a few ms a frame)
SCENE: dict[str, Any] = {
    **MINIMAL,
    "camera": {**MINIMAL["camera"], "width": 32, "height": 24},
    "render": {"grid": {"resolution": 16}},
}

FINISHED = ("done", "failed", "canceled")


def scene() -> dict[str, Any]:
    return copy.deepcopy(SCENE)


def positions_job(xs: list[float], *, y: float = 0.0, **fields: Any) -> JobDocument:
    """A job whose frame k looks from (xs[k], y, 4): frames tell apart by camera position."""
    frames = [{"camera": {"position": [x, y, 4.0]}} for x in xs]
    return JobDocument.model_validate({"scene": scene(), "frames": frames, **fields})


def frame_of(scene_obj: Any) -> tuple[float, float]:
    """The (x, y) of a rendered scene's camera, as positions_job set it."""
    x, y, _ = scene_obj.camera.position
    return (x, y)


class FrozenClock:
    """Unix time that moves only when told."""

    def __init__(self, t: float = 1_700_000_000.0) -> None:
        self.t = t

    def __call__(self) -> float:
        return self.t

    def advance(self, dt: float) -> None:
        self.t += dt


class ManualBackend:
    """A backend that runs nothing: the test sees the tasks and sends the reports."""

    def __init__(self, workers: int = 1, revoke_result: bool = True) -> None:
        self._workers = workers
        self.revoke_result = revoke_result
        self.tasks: list[FrameTask] = []
        self.revoked: list[str] = []
        self.report: Report | None = None
        self.stopped = False

    @property
    def workers(self) -> int:
        return self._workers

    def start(self, report: Report) -> None:
        self.report = report

    def submit(self, task: FrameTask) -> None:
        self.tasks.append(task)

    def revoke(self, task_key: str) -> bool:
        self.revoked.append(task_key)
        return self.revoke_result

    def stop(self) -> None:
        self.stopped = True

    def send(self, task: FrameTask, kind: str, **kw: Any) -> None:
        assert self.report is not None
        self.report(FrameReport(task.job_id, task.frame, task.attempt, kind, "manual", **kw))

    def task(self, frame: int, attempt: int | None = None) -> FrameTask:
        """The last task submitted for ``frame`` (of that attempt, when given)."""
        found = [t for t in self.tasks if t.frame == frame and attempt in (None, t.attempt)]
        assert found, f"no task for frame {frame} (attempt {attempt}) in {self.tasks}"
        return found[-1]


class Gated:
    """Holds each render at a gate until released, then renders for real. With ``poll``, the
    wait polls the cancel hook like a long render would, and stops with RenderCancelled."""

    def __init__(self, real: Renderer, *, poll: bool = False) -> None:
        self.real = real
        self.poll = poll
        self.gate = threading.Event()
        self.entered = 0
        self.scenes: list[Any] = []

    def render(self, scene: Any, cancel: Callable[[], bool] | None = None) -> Any:
        self.entered += 1
        self.scenes.append(scene)
        deadline = time.monotonic() + 20
        while not self.gate.wait(0.005):
            if self.poll and cancel is not None and cancel():
                raise RenderCancelled("cancelled at the gate")
            assert time.monotonic() < deadline, "the gate was never opened"
        return self.real.render(scene, cancel)


class Flaky:
    """Raises on the first ``times`` renders of scenes ``bad`` picks; renders the rest."""

    def __init__(self, real: Renderer, bad: Callable[[Any], bool], times: int = 1) -> None:
        self.real = real
        self.bad = bad
        self.left = times

    def render(self, scene: Any, cancel: Callable[[], bool] | None = None) -> Any:
        if self.left > 0 and self.bad(scene):
            self.left -= 1
            raise RuntimeError("boom: the device fell over")
        return self.real.render(scene, cancel)


def run_to_end(manager: JobManager, job_id: str, timeout: float = 30.0) -> list[Event]:
    """Waits for the job to finish; all its events."""
    deadline = time.monotonic() + timeout
    after = 0
    while manager.get(job_id, frames=False).state.value not in FINISHED:
        left = deadline - time.monotonic()
        assert left > 0, f"job {job_id} did not finish: {manager.get(job_id, frames=False)}"
        got = manager.wait(job_id, after, min(left, 1.0))
        if got:
            after = got[-1].id
    return manager.events(job_id)


def until(cond: Callable[[], bool], timeout: float = 10.0) -> None:
    deadline = time.monotonic() + timeout
    while not cond():
        assert time.monotonic() < deadline, "condition not reached"
        time.sleep(0.005)


@pytest.fixture
def clock() -> FrozenClock:
    return FrozenClock()


@pytest.fixture
def managers(tmp_path: Path, clock: FrozenClock) -> Iterator[Callable[..., JobManager]]:
    """Builds started managers on ``tmp_path`` (a backend, or renderers for a LocalBackend);
    stops them all at the end."""
    made: list[JobManager] = []

    def make(backend: Any = None, renderers: list[Any] | None = None, **kw: Any) -> JobManager:
        if backend is None:
            backend = LocalBackend(renderers or [], tmp_path / "frames", cancelled=RenderCancelled)
        kw.setdefault("clock", clock)
        m = JobManager(tmp_path / "jobs.sqlite3", tmp_path / "frames", backend, **kw)
        m.start()
        made.append(m)
        return m

    yield make
    for m in made:
        if not m._closed:
            m.stop()
