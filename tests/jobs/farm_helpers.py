"""What the farm tests share: a real redis-server, worker processes, and a small stand-in for
the job manager that applies reports through the real state machine."""

from __future__ import annotations

import copy
import os
import shutil
import signal
import subprocess
import sys
import threading
import time
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any

import pytest
import redis
from isomarch.server.jobs import states
from isomarch.server.jobs.backend import FrameReport, FrameTask, frame_output
from isomarch.server.jobs.model import JobDocument
from isomarch.server.jobs.states import FrameState, FrameStatus

from tests.api.helpers import free_port
from tests.render.helpers import MINIMAL

REDIS_MISSING = "redis-server not installed (Debian package redis-server); farm tests skipped"
REDIS_MISSING_IN_CI = (
    "redis-server not installed (Debian package redis-server), and CI is set: a green CI run "
    "must include the farm tests, so they fail here instead of being skipped"
)


def in_ci() -> bool:
    """True where the environment variable CI is set (CI=true, as CI services and .ci/run
    set it); CI=0 / CI=false count as unset."""
    return os.environ.get("CI", "").strip().lower() not in ("", "0", "false", "no")


def require_redis_server() -> str:
    """The redis-server binary's path. Without one the calling test module is skipped, saying
    why, except under CI, where that is a failure: CI must not pass with no farm test run."""
    binary = shutil.which("redis-server")
    if binary is None:
        if in_ci():
            pytest.fail(REDIS_MISSING_IN_CI, pytrace=False)
        # one line in the summary of `make test` (-ra), rather than one per test
        pytest.skip(REDIS_MISSING, allow_module_level=True)
    return binary


def animation(n: int, base: dict[str, Any]) -> JobDocument:
    """A job of n frames of ``base`` whose camera moves along a short line."""
    return JobDocument.model_validate(
        {
            "scene": base,
            "animate": {
                "count": n,
                "tracks": [
                    {"path": "/camera/position", "from": [-1.0, 0.0, 4.0], "to": [1.0, 0.5, 4.0]}
                ],
            },
        }
    )


def tiny_scene(width: int = 32, height: int = 24, resolution: int = 16) -> dict[str, Any]:
    """The minimal 2-vertex document, small enough to render in milliseconds."""
    doc = copy.deepcopy(MINIMAL)
    doc["camera"].update(width=width, height=height)
    doc["render"] = {"grid": {"resolution": resolution}}
    return doc


def slow_scene() -> dict[str, Any]:
    """A frame that takes a second or two on PoCL (640x480, ray-marched: no grid for a cache to
    keep, so every try costs the same), in five bands, so a cancel is seen between them: long
    enough to catch it running."""
    return march_scene(640, 480, steps=512, octaves=4)


def march_scene(
    width: int = 320, height: int = 240, steps: int = 512, octaves: int = 4
) -> dict[str, Any]:
    """A frame of the plain ray-marching method: no grid to cache, so every frame (and every
    try of one) costs the same. The default takes about half a second on PoCL on 2 busy cores;
    1024x768 with 512 steps and 6 octaves about 7 s, in 12 bands (a cancel poll each)."""
    doc = tiny_scene(width, height)
    doc["field"]["noise"]["octaves"] = octaves
    doc["render"] = {"method": "march", "march": {"steps": steps}}
    return doc


def wait_for(pred: Callable[[], Any], timeout: float, what: str, every: float = 0.05) -> Any:
    end = time.monotonic() + timeout
    while time.monotonic() < end:
        value = pred()
        if value:
            return value
        time.sleep(every)
    raise AssertionError(f"timed out after {timeout} s waiting for {what}")


class RedisServer:
    """A redis-server on a loopback port of its own that a test may kill and start again on
    the same port and data directory. ``persist``: an append-only file (fsync every second,
    Redis's default), so the queues survive a restart; without it a restart loses everything."""

    def __init__(self, workdir: Path, *, persist: bool = False) -> None:
        self.binary = require_redis_server()
        self.workdir, self.persist = workdir, persist
        self.port = free_port()
        self.url = f"redis://127.0.0.1:{self.port}/0"
        self.proc: subprocess.Popen | None = None
        self.starts = 0

    def start(self) -> None:
        self.starts += 1
        log = open(self.workdir / f"redis{self.starts}.log", "wb")
        args = [
            self.binary,
            "--port",
            str(self.port),
            "--bind",
            "127.0.0.1",
            "--save",
            "",
            "--appendonly",
            "yes" if self.persist else "no",
            "--dir",
            str(self.workdir),
        ]
        self.proc = subprocess.Popen(args, stdout=log, stderr=subprocess.STDOUT)
        log.close()
        conn = redis.Redis.from_url(self.url)
        proc = self.proc

        def up() -> bool:
            if proc.poll() is not None:
                text = (self.workdir / f"redis{self.starts}.log").read_text()
                raise AssertionError(f"redis-server exited: {text}")
            try:
                return bool(conn.ping())
            except redis.ConnectionError:
                return False
            except redis.BusyLoadingError:
                return False

        try:
            wait_for(up, 10, "redis-server to answer")
        finally:
            conn.close()

    def kill(self) -> None:
        """SIGKILL: no shutdown save, connections cut at once."""
        if self.proc is not None and self.proc.poll() is None:
            self.proc.kill()
            self.proc.wait(5)

    def stop(self) -> None:
        if self.proc is not None:
            stop_process(self.proc)


@contextmanager
def redis_server(workdir: Path, *, persist: bool = False) -> Iterator[str]:
    """A throw-away redis-server on loopback (no persistence by default); its URL. Always
    stopped."""
    server = RedisServer(workdir, persist=persist)
    try:
        server.start()
        yield server.url
    finally:
        server.stop()


def stop_process(proc: subprocess.Popen, grace: float = 5.0) -> None:
    if proc.poll() is None:
        proc.terminate()
        try:
            proc.wait(grace)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait()


class Workers:
    """``isomarch-server worker`` processes started by a test; all stopped at teardown."""

    def __init__(self, url: str, root: Path, logdir: Path, queue: str = "isomarch") -> None:
        self.url, self.root, self.logdir, self.queue = url, root, logdir, queue
        self.procs: list[subprocess.Popen] = []

    def start(self, n: int = 1, *extra: str) -> list[subprocess.Popen]:
        env = {k: v for k, v in os.environ.items() if not k.startswith("ISOMARCH_")}
        env["ISOMARCH_DATA_DIR"] = str(self.logdir / "data")
        exe = Path(sys.executable).with_name("isomarch-server")
        started = []
        for _ in range(n):
            i = len(self.procs)
            log = open(self.logdir / f"worker{i}.log", "wb")
            proc = subprocess.Popen(
                [
                    str(exe),
                    "worker",
                    "--redis",
                    self.url,
                    "--storage-root",
                    str(self.root),
                    "--device",
                    "pocl",
                    "--queue",
                    self.queue,
                    *extra,
                ],
                stdout=log,
                stderr=subprocess.STDOUT,
                env=env,
            )
            log.close()
            self.procs.append(proc)
            started.append(proc)
        return started

    def logs(self) -> str:
        return "\n".join(
            f"--- worker{i}.log\n" + (self.logdir / f"worker{i}.log").read_text(errors="replace")
            for i in range(len(self.procs))
        )

    def kill(self, pid: int) -> None:
        os.kill(pid, signal.SIGKILL)
        for p in self.procs:
            if p.pid == pid:
                p.wait(5)

    def stop_all(self) -> None:
        for p in self.procs:
            stop_process(p)


EVENT_OF = {
    "started": "start",
    "done": "finish",
    "failed": "fail",
    "canceled": "stop",
    "lost": "lose",
    "requeued": "requeue",
}


@dataclass
class MiniManager:
    """The job manager's part that the farm needs, in a few lines: it submits one task per
    frame, applies each report through :func:`states.apply`, drops stale and illegal ones
    (as the real manager does), and submits a new attempt of a frame the state machine put
    back in the queue. It stands in for JobManager to test the backend on its own."""

    backend: Any
    max_failures: int = 3
    frames: dict[int, FrameStatus] = field(default_factory=dict)
    tasks: dict[int, FrameTask] = field(default_factory=dict)
    reports: list[FrameReport] = field(default_factory=list)
    dropped: list[FrameReport] = field(default_factory=list)
    #: frames whose unstarted task was requeued by the backend (sent again as a new attempt)
    dispatched_again: list[int] = field(default_factory=list)
    cond: threading.Condition = field(default_factory=threading.Condition)

    def run(self, job_id: str, scenes: list[dict[str, Any]], priority: int = 0) -> None:
        self.job_id, self.scenes, self.priority = job_id, scenes, priority
        with self.cond:
            for k in range(len(scenes)):
                self.frames[k] = FrameStatus()
                self._dispatch(k)

    def _dispatch(self, k: int) -> None:
        task = FrameTask(
            self.job_id,
            k,
            self.frames[k].attempts + 1,
            self.priority,
            self.scenes[k],
            frame_output(self.job_id, k),
        )
        self.tasks[k] = task
        self.backend.submit(task)

    def report(self, r: FrameReport) -> None:
        with self.cond:
            self.reports.append(r)
            if r.job_id != self.job_id or r.attempt != self.tasks[r.frame].attempt:
                self.dropped.append(r)
                return
            if r.kind == "requeued" and self.frames[r.frame].state is FrameState.queued:
                self.dispatched_again.append(r.frame)  # lost before it started: a new attempt
                self.tasks[r.frame] = replace(self.tasks[r.frame], attempt=r.attempt + 1)
                self.backend.submit(self.tasks[r.frame])
                self.cond.notify_all()
                return
            try:
                st = states.apply(
                    self.frames[r.frame],
                    EVENT_OF[r.kind],
                    error=r.error,
                    max_failures=self.max_failures,
                )
            except states.IllegalTransition:
                self.dropped.append(r)
                return
            self.frames[r.frame] = st
            if st.state is FrameState.queued and r.kind in ("failed", "lost", "requeued"):
                self._dispatch(r.frame)
            self.cond.notify_all()

    def cancel(self) -> dict[int, bool]:
        """Cancels every frame: the queued ones are revoked, the running ones asked to stop."""
        revoked = {}
        with self.cond:
            for k, st in self.frames.items():
                if st.state in states.TERMINAL:
                    continue
                self.frames[k] = states.apply(st, "cancel")
                revoked[k] = self.backend.revoke(self.tasks[k].key)
        return revoked

    def finished(self) -> bool:
        return bool(self.frames) and all(s.state in states.TERMINAL for s in self.frames.values())

    def wait(self, pred: Callable[[], bool], timeout: float, what: str) -> None:
        with self.cond:
            if not self.cond.wait_for(pred, timeout):
                raise AssertionError(
                    f"timed out after {timeout} s waiting for {what}; frames {self.frames}, "
                    f"reports {[(r.frame, r.attempt, r.kind, r.worker) for r in self.reports]}"
                )

    def kinds(self, frame: int) -> list[tuple[int, str]]:
        return [(r.attempt, r.kind) for r in self.reports if r.frame == frame]
