"""Issue 12 from the client: ``submit --points 'cache.####.ply' --frames 1001-1100`` uploads a
particle cache once, ``fetch -o 'shot/beauty.####.exr'`` writes the frames by number; and issue
13's 422 that hid the real typo behind "(and 1 more)".

A real service on a loopback port (uvicorn in a thread) with the real PoCL renderer; the uploads
are counted where the service receives them.
"""

from __future__ import annotations

import hashlib
import json
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import httpx
import numpy as np
import pytest
from isomarch.client.cli import app, frame_pattern
from isomarch.server.app import create_app
from isomarch.server.render.exr import decode_exr
from typer.testing import CliRunner

from ..api.helpers import SCENE, api_settings, scratch_data_dir, served_in_thread

LIMITS: dict[str, Any] = {"max_vertices": 200_000}


class CountingUploads:
    """The app, counting the POST /v1/meshes it receives (the files actually sent)."""

    def __init__(self, asgi: Any) -> None:
        self.app = asgi
        self.uploads = 0

    async def __call__(self, scope: Any, receive: Any, send: Any) -> None:
        if scope["type"] == "http" and scope["method"] == "POST" and scope["path"] == "/v1/meshes":
            self.uploads += 1
        await self.app(scope, receive, send)


@pytest.fixture(scope="module")
def service(pocl) -> Iterator[tuple[str, CountingUploads]]:
    counting = CountingUploads(
        create_app(api_settings(data_dir=scratch_data_dir(), **LIMITS), renderers=[pocl]))
    with served_in_thread(counting) as base:
        yield base, counting


@pytest.fixture
def server(service: tuple[str, CountingUploads]) -> str:
    return service[0]


def run(server: str, *args: str):
    return CliRunner().invoke(app, ["--server", server, *args])


def write_cache(folder: Path, numbers: range, n: int, seed: int = 0, name: str = "cache.{:04d}"
                ) -> list[Path]:
    """One binary PLY point cache (x, y, z, pscale) per frame number: a cloud that drifts."""
    folder.mkdir(parents=True, exist_ok=True)
    rng = np.random.default_rng(seed)
    base = rng.uniform(-0.6, 0.6, (n, 3))
    radius = rng.uniform(0.03, 0.06, n) * (2000 / n) ** (1 / 3)
    paths = []
    for k, number in enumerate(numbers):
        rec = np.zeros(n, dtype=[("x", "<f4"), ("y", "<f4"), ("z", "<f4"), ("pscale", "<f4")])
        pos = base + np.array([0.01 * k, 0.0, 0.0])
        rec["x"], rec["y"], rec["z"], rec["pscale"] = pos[:, 0], pos[:, 1], pos[:, 2], radius
        head = (f"ply\nformat binary_little_endian 1.0\nelement vertex {n}\nproperty float x\n"
                "property float y\nproperty float z\nproperty float pscale\nend_header\n")
        path = folder / (name.format(number) + ".ply")
        path.write_bytes(head.encode() + rec.tobytes())
        paths.append(path)
    return paths


def job_file(tmp_path: Path, **extra: Any) -> Path:
    doc = {"name": "caches", "scene": {**SCENE, "mesh": {"radius": 0.05}}, **extra}
    path = tmp_path / "job.json"
    path.write_text(json.dumps(doc))
    return path


def wait_done(server: str, job_id: str, timeout: float = 120.0) -> dict[str, Any]:
    deadline = time.monotonic() + timeout
    while True:
        job = httpx.get(f"{server}/v1/jobs/{job_id}", timeout=30).json()
        if job["state"] in ("done", "failed", "canceled"):
            return job
        assert time.monotonic() < deadline, job
        time.sleep(0.1)


def test_frame_patterns() -> None:
    assert frame_pattern("cache.####.ply")(1001) == "cache.1001.ply"  # type: ignore[misc]
    assert frame_pattern("c.##.ply")(7) == "c.07.ply"  # type: ignore[misc]
    assert frame_pattern("c.######.ply")(1001) == "c.001001.ply"  # type: ignore[misc]
    assert frame_pattern("shot/beauty.%04d.exr")(42) == "shot/beauty.0042.exr"  # type: ignore[misc]
    assert frame_pattern("b.%d.exr")(42) == "b.42.exr"  # type: ignore[misc]
    assert frame_pattern("plain.ply") is None
    with pytest.raises(ValueError):
        frame_pattern("a.####.%04d.ply")


def _run_sequence(server: str, service: tuple[str, CountingUploads], tmp_path: Path,
                  frames: int, points: int, timeout: float) -> None:
    """The issue's acceptance case, at ``frames`` frames of ``points`` points each."""
    numbers = range(1001, 1001 + frames)
    write_cache(tmp_path / "cache", numbers, points)
    pattern = str(tmp_path / "cache" / "cache.####.ply")
    spec = f"{numbers[0]}-{numbers[-1]}"
    counting = service[1]
    before = counting.uploads
    t0 = time.perf_counter()
    res = run(server, "submit", str(job_file(tmp_path)), "--points", pattern, "--frames", spec)
    upload_s = time.perf_counter() - t0
    assert res.exit_code == 0, res.output
    assert counting.uploads - before == frames
    assert f"{frames} uploaded" in res.output and "0 already on the service" in res.output
    job_id = res.stdout.strip().splitlines()[-1]
    job = wait_done(server, job_id, timeout)
    render_s = time.perf_counter() - t0 - upload_s
    assert job["state"] == "done", job
    assert job["first_frame"] == 1001 and [f["frame"] for f in job["frames"]] == list(numbers)
    # the same sequence again: nothing is sent twice
    res = run(server, "submit", str(job_file(tmp_path)), "--points", pattern, "--frames", spec)
    assert res.exit_code == 0, res.output
    assert counting.uploads - before == frames
    assert "0 uploaded" in res.output and f"{frames} already on the service" in res.output
    # fetched by frame number
    out = tmp_path / "shot" / "beauty.####.exr"
    t1 = time.perf_counter()
    res = run(server, "fetch", job_id, "-o", str(out))
    fetch_s = time.perf_counter() - t1
    assert res.exit_code == 0 and f"{frames} frame(s) written" in res.output, res.output
    files = sorted((tmp_path / "shot").glob("beauty.*.exr"))
    assert [f.name for f in files] == [f"beauty.{n}.exr" for n in numbers]
    by_number = {f["frame"]: f["sha256"] for f in job["frames"]}
    for n, f in zip(numbers, files):
        data = f.read_bytes()
        assert hashlib.sha256(data).hexdigest() == by_number[n]
        header, channels = decode_exr(data)
        assert header["isomarch/frame"] == n and header["isomarch/job"] == job_id
        assert channels["A"].max() == 1.0  # the cloud is in view
    print(f"\n{frames} frames x {points} points: submit+upload {upload_s:.2f} s, render "
          f"{render_s:.2f} s, fetch {fetch_s:.2f} s")


def test_a_point_cache_sequence_is_uploaded_once_rendered_and_fetched_by_number(
    server: str, service: tuple[str, CountingUploads], tmp_path: Path
) -> None:
    _run_sequence(server, service, tmp_path, frames=10, points=2000, timeout=120)


@pytest.mark.slow
def test_the_acceptance_case_100_frames_of_100k_points(
    server: str, service: tuple[str, CountingUploads], tmp_path: Path
) -> None:
    _run_sequence(server, service, tmp_path, frames=100, points=100_000, timeout=1800)


def test_a_printf_pattern_the_documents_frames_and_a_plain_out_dir(
    server: str, service: tuple[str, CountingUploads], tmp_path: Path
) -> None:
    numbers = range(7, 10)
    write_cache(tmp_path, numbers, 300, seed=3, name="p_{:03d}")
    frames = [{"camera": {"position": [x, 0, 4]}} for x in (0.0, 0.2, 0.4)]
    res = run(server, "submit", str(job_file(tmp_path, frames=frames)),
              "--points", str(tmp_path / "p_%03d.ply"), "--frames", "7-9", "--wait")
    assert res.exit_code == 0, res.output
    job_id = res.stdout.strip().splitlines()[0]
    job = httpx.get(f"{server}/v1/jobs/{job_id}").json()
    assert [f["frame"] for f in job["frames"]] == [7, 8, 9]
    res = run(server, "fetch", job_id, "-o", str(tmp_path / "out"))
    assert res.exit_code == 0, res.output
    assert sorted(p.name for p in (tmp_path / "out").iterdir()) == [
        "frame_000007.exr", "frame_000008.exr", "frame_000009.exr"]


def test_a_missing_file_or_a_count_mismatch_stops_before_any_upload(
    server: str, service: tuple[str, CountingUploads], tmp_path: Path
) -> None:
    write_cache(tmp_path, range(1, 4), 50, seed=4)
    (tmp_path / "cache.0002.ply").unlink()
    before = service[1].uploads
    res = run(server, "submit", str(job_file(tmp_path)), "--points",
              str(tmp_path / "cache.####.ply"), "--frames", "1-3")
    assert res.exit_code == 2
    assert "1 of 3 files are missing" in res.output and "cache.0002.ply (frame 2)" in res.output
    res = run(server, "submit", str(job_file(tmp_path, animate={"count": 5})), "--points",
              str(tmp_path / "cache.####.ply"), "--frames", "1-3")
    assert res.exit_code == 2 and "5 frames but --frames gives 3" in res.output
    res = run(server, "submit", str(job_file(tmp_path, first_frame=5)), "--points",
              str(tmp_path / "cache.####.ply"), "--frames", "1-3")
    assert res.exit_code == 2 and "first_frame is 5" in res.output
    res = run(server, "submit", str(job_file(tmp_path)), "--points", str(tmp_path / "c.ply"),
              "--frames", "1-3")
    assert res.exit_code == 2 and "no frame number" in res.output
    res = run(server, "submit", str(job_file(tmp_path)), "--frames", "9-3")
    assert res.exit_code == 2 and "before the first" in res.output
    assert service[1].uploads == before


# ------------------------------------------------ issue 13: every error of a 422 shown
def test_a_422_shows_every_field_error_not_only_the_first(server: str, tmp_path: Path) -> None:
    # the typo 'postion' leaves position missing: the headline names the missing member and
    # "(and 1 more)"; the typo itself must be on screen too
    camera = {k: v for k, v in SCENE["camera"].items() if k != "position"}
    camera["postion"] = [0, 0, 4]
    path = tmp_path / "scene.json"
    path.write_text(json.dumps({**SCENE, "camera": camera}))
    res = run(server, "render", str(path), "-o", str(tmp_path / "x.exr"))
    assert res.exit_code == 2
    assert "(and 1 more: camera.postion)" in res.output
    assert "2 errors:" in res.output
    assert "camera.position: Field required" in res.output
    assert "camera.postion: Extra inputs are not permitted" in res.output
    # the same in a job's frame
    doc = {"scene": SCENE, "frames": [{"camera": {"width": 0, "height": 0}}]}
    (tmp_path / "job.json").write_text(json.dumps(doc))
    res = run(server, "submit", str(tmp_path / "job.json"))
    assert res.exit_code == 2
    assert "frames.0.camera.width:" in res.output and "frames.0.camera.height:" in res.output
    assert "(limit 1)" in res.output


def test_long_error_lists_are_capped(monkeypatch: pytest.MonkeyPatch) -> None:
    from isomarch.client import cli

    body = {"code": "validation_error", "message": "m (and 29 more)",
            "errors": [{"field": f"f{i}", "message": "bad", "type": "x"} for i in range(30)]}
    text = cli._error_text(httpx.Response(422, json=body))
    lines = text.splitlines()
    assert lines[1] == "30 errors:" and lines[2] == "  f0: bad"
    assert len(lines) == 2 + cli.SHOWN_ERRORS + 1 and lines[-1] == "  ... and 10 more"
