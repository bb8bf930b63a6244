"""A job survives the service being killed: `isomarch-server serve` killed with SIGKILL mid-job,
started again on the same data directory, finishes the job with every frame exactly once.

The frames are 320x240 with noise (a few tenths of a second each on PoCL), so that the kill
lands while frames are done, one is running and others wait.
"""

from __future__ import annotations

import copy
import email
import email.policy
import json
import os
import signal
import subprocess
import sys
import time
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import Any

import httpx
from isomarch.server.render.exr import decode_exr

from ..render.helpers import MINIMAL
from .helpers import free_port, wait_until_serving

SERVER = Path(sys.executable).with_name("isomarch-server")

FRAMES = 12
SCENE = {**copy.deepcopy(MINIMAL), "camera": {**MINIMAL["camera"], "width": 320, "height": 240}}


@contextmanager
def serving(data_dir: Path) -> Iterator[tuple[str, subprocess.Popen[bytes]]]:
    """The server on a free port with ``data_dir``; killed (if still alive) on the way out."""
    port = free_port()
    env = {k: v for k, v in os.environ.items() if not k.startswith("ISOMARCH_")}
    env.update(ISOMARCH_DATA_DIR=str(data_dir), ISOMARCH_LOG_LEVEL="warning")
    log = open(data_dir / f"server-{port}.log", "wb")  # noqa: SIM115 - closed below
    proc = subprocess.Popen(
        [str(SERVER), "serve", "--host", "127.0.0.1", "--port", str(port)],
        env=env, stdout=log, stderr=subprocess.STDOUT,
    )
    base = f"http://127.0.0.1:{port}"
    try:
        wait_until_serving(proc, base, lambda: _log(data_dir, port))
        yield base, proc
    finally:
        if proc.poll() is None:
            proc.kill()
        proc.wait()
        log.close()


def _log(data_dir: Path, port: int) -> str:
    return (data_dir / f"server-{port}.log").read_text(errors="replace")


def poll(c: httpx.Client, job_id: str, cond: Callable[[dict[str, Any]], bool],
         timeout: float) -> dict[str, Any]:
    t0 = time.monotonic()
    while True:
        job = c.get(f"/v1/jobs/{job_id}").json()
        if cond(job):
            return job
        assert time.monotonic() - t0 < timeout, f"not reached: {job['counts']}"
        time.sleep(0.02)


def test_a_job_killed_mid_way_completes_after_a_restart(tmp_path: Path) -> None:
    doc = {
        "name": "restart",
        "scene": SCENE,
        "frames": [{"camera": {"position": [0.05 * k, 0, 4]}} for k in range(FRAMES)],
    }
    with serving(tmp_path) as (base, proc), httpx.Client(base_url=base, timeout=30) as c:
        r = c.post("/v1/jobs", json=doc, headers={"Idempotency-Key": "restart-1"})
        assert r.status_code == 201, r.text
        job_id = r.json()["id"]
        # mid-job: some frames done, one running, some still waiting
        before = poll(
            c, job_id,
            lambda j: j["counts"]["done"] >= 2 and j["counts"]["running"] == 1
            and j["counts"]["queued"] >= 1,
            timeout=30,
        )
        proc.send_signal(signal.SIGKILL)
        proc.wait()
    done_before = {f["frame"] for f in before["frames"] if f["state"] == "done"}
    # the look above and the kill are not one instant: the frame seen running may have
    # finished, and the next one started, in between; what the store holds decides
    assert 2 <= len(done_before) < FRAMES

    with serving(tmp_path) as (base, proc), httpx.Client(base_url=base, timeout=30) as c:
        # the same key after the restart: the same job, not a second one
        again = c.post("/v1/jobs", json=doc, headers={"Idempotency-Key": "restart-1"})
        assert again.status_code == 200 and again.json()["id"] == job_id
        job = poll(c, job_id, lambda j: j["state"] in ("done", "failed", "canceled"), 60)
        assert job["state"] == "done", job
        assert len(c.get("/v1/jobs").json()["jobs"]) == 1

        frames = job["frames"]
        assert [f["frame"] for f in frames] == list(range(FRAMES))
        assert all(f["state"] == "done" and f["failures"] == 0 for f in frames)
        # frames done before the kill were not rendered again; at least the one the kill
        # caught running was started a second time
        for f in frames:
            if f["frame"] in done_before:
                assert f["attempts"] == 1, f
        rerun = [f["frame"] for f in frames if f["attempts"] == 2]
        assert rerun and set(rerun).isdisjoint(done_before), frames
        assert all(f["attempts"] <= 2 for f in frames)
        events = c.get(f"/v1/jobs/{job_id}/events").text
        assert '"reason": "restart"' in events or '"reason":"restart"' in events

        # every frame once, each a valid 320x240 EXR, the same through the multipart stream
        exrs = {}
        for f in frames:
            r = c.get(f["href"])
            assert r.status_code == 200, r.text
            _, ch = decode_exr(r.content)
            assert ch["Z"].shape == (240, 320) and ch["A"].max() == 1.0
            exrs[f["frame"]] = r.content
        r = c.get(f"/v1/jobs/{job_id}/frames", headers={"Accept": "multipart/mixed"})
        head = f"Content-Type: {r.headers['content-type']}\r\n\r\n".encode()
        parts = list(email.message_from_bytes(head + r.content, policy=email.policy.HTTP)
                     .iter_parts())
        sent = [int(p["X-Isomarch-Frame"]) for p in parts[:-1]]
        assert sorted(sent) == list(range(FRAMES))
        assert all(p.get_payload(decode=True) == exrs[int(p["X-Isomarch-Frame"])]
                   for p in parts[:-1])
        assert json.loads(parts[-1].get_payload(decode=True))["state"] == "done"

    on_disk = sorted(p.name for p in (tmp_path / "frames").rglob("*") if p.is_file())
    assert on_disk == [f"frame_{k:06d}.exr" for k in range(FRAMES)], on_disk
