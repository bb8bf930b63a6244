"""Issue 13 point 7: the client's faults, each against a real service on a loopback port.

The renderer is the real one, with a hold: frames whose camera x is in ``Held.hold`` wait
(polling their cancel hook) until the test lets them go, so a job can be caught mid-way.
"""

from __future__ import annotations

import hashlib
import itertools
import json
import subprocess
import sys
import threading
import time
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

import httpx
import pytest
from isomarch.client.cli import app
from isomarch.server.app import create_app
from isomarch.server.render.engine import RenderCancelled, Renderer
from isomarch.server.render.exr import decode_exr
from typer.testing import CliRunner

from ..api.helpers import SCENE, api_settings, scratch_data_dir, served_in_thread

CLIENT = Path(sys.executable).with_name("isomarch")


class Held:
    def __init__(self, real: Renderer) -> None:
        self.real = real
        self.device = real.device
        self.hold: set[float] = set()

    def render(
        self, scene: Any, cancel: Callable[[], bool] | None = None, field: Any = None
    ) -> Any:
        while round(scene.camera.position[0], 6) in self.hold:
            if cancel is not None and cancel():
                raise RenderCancelled("canceled while held")
            time.sleep(0.01)
        return self.real.render(scene, cancel)


@pytest.fixture(scope="module")
def held(pocl: Renderer) -> Held:
    return Held(pocl)


@pytest.fixture(scope="module")
def server(held: Held) -> Iterator[str]:
    api = create_app(api_settings(data_dir=scratch_data_dir()), renderers=[held])
    # ids that share prefixes, so that prefix matching can be ambiguous: 00cafe..., 01cafe...
    counter = itertools.count()
    api.state.service.jobs._new_id = lambda: f"{next(counter):02d}cafe{time.time_ns():x}"
    with served_in_thread(api) as base:
        yield base


@pytest.fixture(autouse=True)
def _release(held: Held) -> Iterator[None]:
    yield
    held.hold.clear()


def run(server: str, *args: str):
    return CliRunner().invoke(app, ["--server", server, *args])


def job_doc(xs: list[float], name: str = "fix") -> dict[str, Any]:
    return {"name": name, "scene": SCENE,
            "frames": [{"camera": {"position": [x, 0, 4]}} for x in xs]}


def submit(server: str, doc: dict[str, Any]) -> str:
    r = httpx.post(f"{server}/v1/jobs", json=doc, timeout=30)
    assert r.status_code == 201, r.text[:300]
    return r.json()["id"]


def wait_job(server: str, job_id: str, cond: Callable[[dict[str, Any]], bool]) -> dict[str, Any]:
    deadline = time.monotonic() + 60
    while True:
        job = httpx.get(f"{server}/v1/jobs/{job_id}", timeout=30).json()
        if cond(job):
            return job
        assert time.monotonic() < deadline, job["counts"]
        time.sleep(0.02)


def finished(job: dict[str, Any]) -> bool:
    return job["state"] in ("done", "failed", "canceled")


def test_watch_counts_each_frame_once(server: str, held: Held) -> None:
    """Started mid-job, watch used to set the bar to the done count and then count every
    replayed frame.done again (7/4 here)."""
    held.hold = {0.3}
    job_id = submit(server, job_doc([0.0, 0.1, 0.2, 0.3]))
    wait_job(server, job_id, lambda j: j["counts"]["done"] == 3 and j["counts"]["running"] == 1)
    out: dict[str, Any] = {}
    t = threading.Thread(target=lambda: out.update(res=run(server, "watch", job_id)))
    t.start()
    time.sleep(1.0)  # watch has its look and the replayed log
    held.hold.clear()
    t.join(60)
    res = out["res"]
    assert res.exit_code == 0, res.output
    assert "4/4" in res.output and "7/4" not in res.output, res.output
    assert not any(f"{n}/4" in res.output for n in (5, 6, 7, 8)), res.output


def test_fetch_checks_sha256_and_never_mixes_two_jobs(server: str, tmp_path: Path) -> None:
    a = submit(server, job_doc([0.0, 0.1], "a"))
    b = submit(server, job_doc([0.5, 0.6], "b"))
    job_a = wait_job(server, a, finished)
    job_b = wait_job(server, b, finished)
    out = tmp_path / "frames"
    res = run(server, "fetch", a, "-o", str(out))
    assert res.exit_code == 0 and "2 frame(s) written" in res.output, res.output
    files = sorted(out.glob("frame_*.exr"))
    assert [hashlib.sha256(f.read_bytes()).hexdigest() for f in files] == [
        f["sha256"] for f in job_a["frames"]
    ]
    # the same job again: the files are its frames (same SHA-256), kept
    res = run(server, "fetch", a, "-o", str(out))
    assert res.exit_code == 0 and "0 frame(s) written" in res.output
    assert "2 already there" in res.output
    # another job into the same folder: refused, nothing written
    before = {f.name: f.read_bytes() for f in files}
    res = run(server, "fetch", b, "-o", str(out))
    assert res.exit_code == 2, res.output
    assert "not frames of job" in res.output and "--overwrite" in res.output
    assert {f.name: f.read_bytes() for f in sorted(out.glob("frame_*.exr"))} == before
    # asked for: replaced, and now b's frames
    res = run(server, "fetch", b, "-o", str(out), "--overwrite")
    assert res.exit_code == 0 and "2 replaced" in res.output, res.output
    assert [hashlib.sha256(f.read_bytes()).hexdigest() for f in sorted(out.glob("*.exr"))] == [
        f["sha256"] for f in job_b["frames"]
    ]


def test_cancel_prints_the_state_after_the_cancel(server: str, held: Held) -> None:
    held.hold = {0.0}
    job_id = submit(server, job_doc([0.0, 0.1, 0.2]))
    wait_job(server, job_id, lambda j: j["counts"]["running"] == 1)
    res = run(server, "cancel", job_id)
    assert res.exit_code == 0, res.output
    assert "canceled" in res.output and "running" not in res.output, res.output

    held.hold = {0.0}
    other = submit(server, job_doc([0.0, 0.1]))
    wait_job(server, other, lambda j: j["counts"]["running"] == 1)
    res = run(server, "cancel", other, "--wait", "0")  # at once: the cancel is taken
    assert res.exit_code == 0 and "canceling" in res.output, res.output
    wait_job(server, other, finished)


def test_an_invalid_scene_exits_2_like_the_local_command(server: str, tmp_path: Path) -> None:
    bad = {**SCENE, "camera": {**SCENE["camera"], "width": 0}}
    path = tmp_path / "bad.json"
    path.write_text(json.dumps(bad))
    res = run(server, "render", str(path), "-o", str(tmp_path / "x.exr"))
    local = subprocess.run(
        [str(CLIENT.with_name("isomarch-server")), "render", str(path), "-o",
         str(tmp_path / "y.exr")],
        capture_output=True, text=True, timeout=120,
    )
    assert res.exit_code == local.returncode == 2, (res.output, local.stderr)


def test_help_version_and_readable_status(server: str) -> None:
    res = run(server, "retry", "--help")
    assert res.exit_code == 0 and "failed and canceled" in " ".join(res.output.split())
    res = CliRunner().invoke(app, ["--version"])
    assert res.exit_code == 0 and res.output.startswith("isomarch "), res.output
    from importlib.metadata import version

    assert version("isomarch") in res.output

    job_id = submit(server, job_doc([0.0]))
    job = wait_job(server, job_id, finished)
    res = run(server, "status", job_id)
    assert res.exit_code == 0, res.output
    created = time.strftime("%Y-%m-%d %H:%M:%S", time.localtime(job["timings"]["created_at"]))
    assert f"created   {created}" in res.output
    assert "created_at" not in res.output and "{" not in res.output
    assert str(job["timings"]["created_at"]) not in res.output
    raw = run(server, "status", job_id, "--json")
    assert json.loads(raw.output)["timings"]["created_at"] == job["timings"]["created_at"]


def test_a_unique_id_prefix_names_its_job_and_an_ambiguous_one_is_refused(server: str) -> None:
    ids = [submit(server, job_doc([0.0], f"p{k}")) for k in range(2)]
    for job_id in ids:
        wait_job(server, job_id, finished)
    unique = ids[1][:2]  # '01', or whichever number this job got: no other id starts so
    assert sum(i.startswith(unique) for i in ids) == 1
    res = run(server, "status", unique, "--json")
    assert res.exit_code == 0, res.output
    assert json.loads(res.output)["id"] == ids[1]
    res = run(server, "status", "0")
    assert res.exit_code == 2 and "ambiguous" in res.output, res.output
    assert ids[0] in res.output and ids[1] in res.output
    res = run(server, "status", "zz")
    assert res.exit_code == 1 and "no job" in res.output


def test_an_unknown_mesh_extension_is_refused_before_upload(server: str, tmp_path: Path) -> None:
    scene_path = tmp_path / "s.json"
    scene_path.write_text(json.dumps(SCENE))
    stl = tmp_path / "part.stl"
    stl.write_bytes(b"solid part\nfacet normal 0 0 1\nendsolid part\n")
    res = run(server, "render", str(scene_path), "-o", str(tmp_path / "x.exr"), "--mesh",
              str(stl))
    assert res.exit_code == 2, res.output
    assert "'.stl'" in res.output and ".ply" in res.output
    assert not (tmp_path / "x.exr").exists()


def test_render_takes_size_method_and_channels(server: str, tmp_path: Path) -> None:
    scene_path = tmp_path / "s.json"
    scene_path.write_text(json.dumps(SCENE))
    out = tmp_path / "f.exr"
    res = run(server, "render", str(scene_path), "-o", str(out), "--width", "16", "--height",
              "12", "--method", "march", "--channels", "N,T", "--channels", "cost")
    assert res.exit_code == 0, res.output
    assert "march" in res.output
    channels = decode_exr(out.read_bytes())[1]
    assert channels["A"].shape == (12, 16)
    assert {"N.X", "N.Y", "N.Z", "T", "cost"} <= set(channels), sorted(channels)
