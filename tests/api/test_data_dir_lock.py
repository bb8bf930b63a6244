"""Issue 13 point 3: two servers on one data directory.

The second `isomarch-server serve` used to run its job manager's start-up (requeueing the live
server's running frame, which wedged that job) before it found its port taken. Now the data
directory is locked before any start-up work: the second server exits at once, non-zero, with
one line naming the holder, and the first one's job finishes with every frame rendered once.
"""

from __future__ import annotations

import os
import signal
import socket
import subprocess
import time
from pathlib import Path

import httpx
import pytest
from fastapi.testclient import TestClient
from isomarch.server.app import create_app
from isomarch.server.jobs.lock import DataDirLock, DataDirLocked
from isomarch.server.render.engine import Renderer

from .helpers import api_settings, free_port
from .test_jobs_restart import SCENE, SERVER, poll, serving

FRAMES = 6


def _second_server(data_dir: Path, port: int) -> subprocess.CompletedProcess[str]:
    env = {k: v for k, v in os.environ.items() if not k.startswith("ISOMARCH_")}
    env.update(ISOMARCH_DATA_DIR=str(data_dir))
    return subprocess.run(
        [str(SERVER), "serve", "--host", "127.0.0.1", "--port", str(port)],
        env=env, capture_output=True, text=True, timeout=60,
    )


def test_a_second_server_on_the_same_data_dir_refuses_and_leaves_the_first_alone(
    tmp_path: Path,
) -> None:
    doc = {
        "name": "two-servers",
        "scene": SCENE,
        "frames": [{"camera": {"position": [0.05 * k, 0, 4]}} for k in range(FRAMES)],
    }
    with serving(tmp_path) as (base, proc), httpx.Client(base_url=base, timeout=30) as c:
        r = c.post("/v1/jobs", json=doc)
        assert r.status_code == 201, r.text
        job_id = r.json()["id"]
        poll(c, job_id, lambda j: j["counts"]["running"] == 1, timeout=30)

        port = free_port()
        second = _second_server(tmp_path, port)
        assert second.returncode != 0, second.stdout + second.stderr
        lines = [ln for ln in second.stderr.splitlines() if ln.strip()]
        assert len(lines) == 1, second.stderr
        assert f"pid {proc.pid}" in lines[0] and socket.gethostname() in lines[0], lines[0]
        assert str(tmp_path) in lines[0] and "Traceback" not in second.stderr
        with pytest.raises(httpx.TransportError):  # it never listened
            httpx.get(f"http://127.0.0.1:{port}/v1/health", timeout=1)

        job = poll(c, job_id, lambda j: j["state"] in ("done", "failed", "canceled"), 120)
        assert job["state"] == "done", job
        # nothing was requeued under the first server: every frame started once, by its workers
        assert all(f["attempts"] == 1 and f["failures"] == 0 for f in job["frames"]), job
        events = c.get(f"/v1/jobs/{job_id}/events").text
        assert "restart" not in events
        workers = {f["worker"] for f in job["frames"]}
        assert workers == {f"{socket.gethostname()}-{proc.pid}-0"}, workers
        proc.send_signal(signal.SIGINT)
        assert proc.wait(timeout=20) == 0

    # the first one gone, the data directory is free again
    with serving(tmp_path) as (base, _), httpx.Client(base_url=base, timeout=30) as c:
        assert c.get(f"/v1/jobs/{job_id}").json()["state"] == "done"


def test_the_lock_names_its_holder_and_is_the_processs(tmp_path: Path, pocl: Renderer) -> None:
    """In-process: the same process may take the lock twice (serve, then its app's lifespan);
    another process may not, and is told the holder's pid and host (an app's lifespan refuses
    to start its job manager); the lock goes with the process however it ends."""
    script = (
        "import sys, time\n"
        "from isomarch.server.jobs.lock import DataDirLock\n"
        "DataDirLock(sys.argv[1], port=8123).acquire()\n"
        "print('held', flush=True)\n"
        "time.sleep(60)\n"
    )
    holder = subprocess.Popen([str(Path(SERVER).with_name("python")), "-c", script,
                               str(tmp_path)], stdout=subprocess.PIPE, text=True)
    try:
        assert holder.stdout is not None and holder.stdout.readline().strip() == "held"
        with pytest.raises(DataDirLocked) as info:
            DataDirLock(tmp_path).acquire()
        assert info.value.holder["pid"] == holder.pid
        assert f"pid {holder.pid} on host {socket.gethostname()}, port 8123" in str(info.value)
        app = create_app(api_settings(data_dir=tmp_path), renderers=[pocl])
        with pytest.raises(DataDirLocked), TestClient(app):
            pass
    finally:
        holder.kill()  # kill -9: the kernel drops its flock
        holder.wait()
    deadline = time.monotonic() + 10
    while True:
        try:
            a = DataDirLock(tmp_path).acquire()
            break
        except DataDirLocked:
            assert time.monotonic() < deadline
            time.sleep(0.05)
    b = DataDirLock(tmp_path).acquire()  # this process again: taken twice, released twice
    b.release()
    a.release()
