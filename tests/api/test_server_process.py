"""The real thing: `isomarch-server serve` on a free loopback port, spoken to over a socket."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
from collections.abc import Iterator
from pathlib import Path

import httpx
import pytest
from isomarch.server.render.exr import decode_exr

from .helpers import SCENE, free_port, scene, wait_until_serving

SERVER = Path(sys.executable).with_name("isomarch-server")


def _env(**extra: str) -> dict[str, str]:
    env = {k: v for k, v in os.environ.items() if not k.startswith("ISOMARCH_")}
    env.update(extra)
    return env


@pytest.fixture(scope="module")
def server(tmp_path_factory: pytest.TempPathFactory) -> Iterator[str]:
    port = free_port()
    settings = tmp_path_factory.mktemp("settings") / "isomarch.toml"
    settings.write_text("max_pixels = 4096\nqueue_size = 2\n")
    proc = subprocess.Popen(
        [str(SERVER), "serve", "--host", "127.0.0.1", "--port", str(port),
         "--settings", str(settings), "--log-level", "warning"],
        env=_env(
            ISOMARCH_MAX_VERTICES="100",
            ISOMARCH_DATA_DIR=str(tmp_path_factory.mktemp("data")),
        ),
        stdout=subprocess.PIPE, stderr=subprocess.STDOUT,
    )
    base = f"http://127.0.0.1:{port}"
    try:
        wait_until_serving(
            proc, base, lambda: proc.stdout.read().decode() if proc.stdout else ""
        )
    except BaseException:
        proc.kill()
        proc.wait()
        raise
    yield base
    proc.send_signal(signal.SIGINT)  # what Ctrl-C after `make run` sends
    try:
        code = proc.wait(timeout=20)
    except subprocess.TimeoutExpired:
        proc.kill()
        proc.wait()
        pytest.fail("the server did not stop on SIGINT")
    assert code == 0, f"the server exited {code} on SIGINT"


def test_served_over_a_socket(server: str) -> None:
    with httpx.Client(base_url=server, timeout=60) as c:
        health = c.get("/v1/health").json()
        # the settings file and the environment both reached the process
        assert health["limits"]["max_pixels"] == 4096
        assert health["limits"]["max_vertices"] == 100
        assert health["queue"]["capacity"] == 3

        r = c.post("/v1/render", json=SCENE)
        assert r.status_code == 200, r.text
        assert r.headers["content-type"] == "image/x-exr"
        assert int(r.headers["content-length"]) == len(r.content)
        _, channels = decode_exr(r.content)
        assert channels["A"].shape == (24, 32) and channels["A"].max() == 1.0

        files = {"scene": (None, json.dumps(SCENE), "application/json"),
                 "mesh": ("m.obj", b"v -0.4 0 0\nv 0.4 0 0\n", "model/obj")}
        r2 = c.post("/v1/render", files=files)
        assert r2.status_code == 200, r2.text
        assert (decode_exr(r2.content)[1]["Z"] == channels["Z"]).all()

        bad = c.post("/v1/render", json=scene(**{"camera.width": 200}))
        assert bad.status_code == 422 and bad.json()["setting"] == "max_pixels"

        assert "isomarch_renders_total" in c.get("/metrics").text
        assert c.get("/openapi.json").json()["paths"]["/v1/render"]["post"]["operationId"] == (
            "renderFrame"
        )


def test_bad_settings_stop_the_start_with_a_message() -> None:
    proc = subprocess.run(
        [str(SERVER), "serve", "--port", str(free_port())],
        env=_env(ISOMARCH_MAX_PIXELS="-5"), capture_output=True, text=True, timeout=60,
    )
    assert proc.returncode == 2
    assert "ISOMARCH_MAX_PIXELS" in proc.stderr and "Traceback" not in proc.stderr


def test_a_missing_device_stops_the_start() -> None:
    proc = subprocess.run(
        [str(SERVER), "serve", "--port", str(free_port())],
        env=_env(ISOMARCH_DEVICES="no-such-device-anywhere"), capture_output=True, text=True,
        timeout=60,
    )
    assert proc.returncode == 1
    assert "no-such-device-anywhere" in proc.stderr and "Traceback" not in proc.stderr


def test_serve_is_a_named_subcommand() -> None:
    proc = subprocess.run([str(SERVER), "--help"], capture_output=True, text=True, timeout=60)
    assert proc.returncode == 0 and "serve" in proc.stdout


def test_every_log_line_has_a_timestamp(tmp_path: Path) -> None:
    """Issue 13 point 8: the server's log lines (its own, uvicorn's, the access log) start with
    the time, so that an operator can line them up with a client's."""
    import re

    port = free_port()
    proc = subprocess.Popen(
        [str(SERVER), "serve", "--host", "127.0.0.1", "--port", str(port), "--log-level", "info"],
        env=_env(ISOMARCH_DATA_DIR=str(tmp_path), ISOMARCH_WARMUP="false"),
        stdout=subprocess.PIPE, stderr=subprocess.STDOUT,
    )
    try:
        wait_until_serving(
            proc,
            f"http://127.0.0.1:{port}",
            lambda: proc.stdout.read().decode() if proc.stdout else "",
        )
        httpx.get(f"http://127.0.0.1:{port}/v1/nothing", timeout=5)
    finally:
        proc.send_signal(signal.SIGINT)
        out, _ = proc.communicate(timeout=20)
    lines = [ln for ln in out.decode().splitlines() if ln.strip()]
    stamp = re.compile(r"^\d{4}-\d\d-\d\d \d\d:\d\d:\d\d\.\d{3} (DEBUG|INFO|WARNING|ERROR) ")
    assert lines and all(stamp.match(ln) for ln in lines), "\n".join(lines)
    assert any("GET /v1/health" in ln for ln in lines)  # the access log, stamped too
    assert any("Application startup complete" in ln for ln in lines)
