"""The ``isomarch`` client against a real service on a loopback port (uvicorn in a thread)."""

from __future__ import annotations

import json
import subprocess
import sys
from collections.abc import Iterator
from pathlib import Path

import httpx
import pytest
from isomarch.client.cli import app
from isomarch.server.app import create_app
from isomarch.server.render.exr import decode_exr
from typer.testing import CliRunner

from ..api.helpers import SCENE, api_settings, free_port, scene, scratch_data_dir, served_in_thread

CLIENT = Path(sys.executable).with_name("isomarch")


@pytest.fixture(scope="module")
def server(pocl) -> Iterator[str]:
    api = create_app(api_settings(data_dir=scratch_data_dir()), renderers=[pocl])
    with served_in_thread(api) as base:
        yield base


def run(server: str, *args: str):
    return CliRunner().invoke(app, ["--server", server, *args])


def write(tmp_path: Path, doc: dict, name: str = "scene.json") -> Path:
    p = tmp_path / name
    p.write_text(json.dumps(doc))
    return p


def test_render_writes_the_services_exr(server, tmp_path):
    out = tmp_path / "f.exr"
    res = run(server, "render", str(write(tmp_path, SCENE)), "-o", str(out))
    assert res.exit_code == 0, res.output
    direct = httpx.post(f"{server}/v1/render", json=SCENE, timeout=60).content
    assert out.read_bytes() == direct
    ch = decode_exr(out.read_bytes())[1]
    assert ch["A"].shape == (24, 32) and ch["A"].max() == 1.0
    assert "bytes" in res.output and "grid" in res.output
    assert "auto:" not in res.output
    res = run(server, "render", str(write(tmp_path, SCENE)), "-o", str(out), "--method", "auto")
    assert res.exit_code == 0, res.output
    assert "auto: grid: segment tracing predicted at" in res.output, res.output


def test_check_prints_the_cost(server, tmp_path):
    res = run(server, "check", str(write(tmp_path, SCENE)))
    assert res.exit_code == 0, res.output
    assert "cells_dense" in res.output or "grid" in res.output


def test_a_refused_scene_prints_field_and_limit_and_exits_2(server, tmp_path):
    # 2, as `isomarch-server render` exits for the same invalid scene (issue 13 point 7)
    res = run(server, "render", str(write(tmp_path, scene(**{"camera.width": 0}))),
              "-o", str(tmp_path / "x.exr"))
    assert res.exit_code == 2
    assert "HTTP 422" in res.output and "camera.width" in res.output
    assert not (tmp_path / "x.exr").exists()
    assert "Traceback" not in res.output


def test_local_problems_exit_2_and_unreachable_exits_3(server, tmp_path):
    res = run(server, "render", str(tmp_path / "missing.json"), "-o", str(tmp_path / "x.exr"))
    assert res.exit_code == 2 and "cannot read scene" in res.output
    res = run(f"http://127.0.0.1:{free_port()}", "render", str(write(tmp_path, SCENE)),
              "-o", str(tmp_path / "x.exr"))
    assert res.exit_code == 3 and "cannot reach the service" in res.output


def test_the_client_imports_nothing_of_the_server():
    code = (
        "import sys, isomarch.client.cli\n"
        "bad = [m for m in sys.modules if m.startswith(('isomarch.server', 'pyopencl'))]\n"
        "assert not bad, bad\n"
    )
    subprocess.run([sys.executable, "-c", code], check=True)
    assert CLIENT.exists()


def _job(frames: int = 3) -> dict:
    return {
        "name": "client-test",
        "scene": SCENE,
        "animate": {
            "count": frames,
            "tracks": [{"path": "/camera/position", "from": [0, 0, 4], "to": [1.5, 0, 3.5]}],
        },
    }


def test_submit_wait_fetch_a_job(server, tmp_path):
    res = run(server, "submit", str(write(tmp_path, _job(), "job.json")), "--wait",
              "--idempotency-key", "client-test-1")
    assert res.exit_code == 0, res.output
    job_id = res.output.splitlines()[0].strip()
    assert "done" in res.output and "3/3 frames" in res.output
    assert "left" not in res.output.splitlines()[-1]  # no time left on a finished job
    # the same key gives the same job
    again = run(server, "submit", str(write(tmp_path, _job(), "job.json")),
                "--idempotency-key", "client-test-1")
    assert again.exit_code == 0 and again.output.strip() == job_id
    out = tmp_path / "frames"
    res = run(server, "fetch", job_id, "-o", str(out))
    assert res.exit_code == 0 and "3 frame(s)" in res.output, res.output
    files = sorted(out.glob("frame_*.exr"))
    assert [f.name for f in files] == [f"frame_{k:06d}.exr" for k in range(3)]
    # the last frame is the scene with the camera at the track's end, rendered alone
    last = scene(**{"camera.position": [1.5, 0, 3.5]})
    direct = httpx.post(f"{server}/v1/render", json=last, timeout=60)
    assert decode_exr(files[2].read_bytes())[1]["Z"].tobytes() == \
        decode_exr(direct.content)[1]["Z"].tobytes()
    listed = run(server, "jobs", "--state", "done")
    assert job_id in listed.output
    shown = run(server, "status", job_id, "--json")
    assert json.loads(shown.output)["state"] == "done"
    assert run(server, "delete", job_id).exit_code == 0
    gone = run(server, "status", job_id)
    assert gone.exit_code == 1 and "HTTP 404" in gone.output


def test_status_says_what_a_jobs_auto_runs(server, tmp_path):
    doc = _job(1)
    doc["scene"] = {**SCENE, "render": {**SCENE.get("render", {}), "method": "auto"}}
    res = run(server, "submit", str(write(tmp_path, doc, "job.json")))
    assert res.exit_code == 0, res.output
    shown = run(server, "status", res.output.strip())
    line = next(ln for ln in shown.output.splitlines() if ln.startswith("method "))
    assert "segment tracing predicted at" in line, shown.output


def test_a_bad_frame_is_named_before_anything_renders(server, tmp_path):
    doc = {"scene": SCENE, "frames": [{}, {}, {"camera": {"width": -4}}]}
    res = run(server, "submit", str(write(tmp_path, doc, "job.json")))
    assert res.exit_code == 2
    assert "HTTP 422" in res.output and "frame 2" in res.output, res.output


def test_retry_with_nothing_failed_is_refused(server, tmp_path):
    res = run(server, "submit", str(write(tmp_path, _job(1), "job.json")), "--wait")
    job_id = res.output.splitlines()[0].strip()
    res = run(server, "retry", job_id)
    assert res.exit_code == 1 and "HTTP 409" in res.output, res.output
