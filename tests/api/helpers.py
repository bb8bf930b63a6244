"""Scenes and settings shared by the API and contract tests."""

from __future__ import annotations

import asyncio
import atexit
import contextlib
import copy
import shutil
import socket
import subprocess
import tempfile
import threading
import time
from collections.abc import AsyncIterator, Callable, Iterator
from pathlib import Path
from typing import Any

import httpx
import numpy as np
import pytest
from isomarch.server.settings import Settings

from ..render.helpers import MINIMAL

#: Limits small enough that any accepted scene renders in milliseconds on PoCL.
TEST_LIMITS: dict[str, Any] = {
    "max_pixels": 64 * 48,
    "max_vertices": 64,
    "max_grid_cells": 40**3,
    "max_march_steps": 1024,
    "max_sample_rays": 32 * 24 * 16,
    "max_mesh_file_bytes": 8192,
    "max_body_bytes": 32768,
    "max_scene_bytes": 16384,
    "max_mesh_upload_bytes": 256 << 20,
}

#: FIELD.md's minimal document at 32x24 and a coarse grid.
SCENE: dict[str, Any] = {
    **MINIMAL,
    "camera": {**MINIMAL["camera"], "width": 32, "height": 24},
    "render": {"grid": {"resolution": 24}},
}

def scene(**changes: Any) -> dict[str, Any]:
    """A copy of SCENE with dotted-path changes: scene(**{"camera.width": 16})."""
    doc = copy.deepcopy(SCENE)
    for path, value in changes.items():
        *head, last = path.split(".")
        node = doc
        for key in head:
            node = node.setdefault(key, {})
        if value is _DELETE:
            node.pop(last, None)
        else:
            node[last] = value
    return doc


_DELETE = object()
DELETE = _DELETE


_scratch: list[Path] = []


def scratch_data_dir() -> Path:
    """A new empty data directory (job store, frames) under one temporary directory per test
    process, removed at exit: an app built for a test never writes under the user's home, and
    never sees another app's jobs."""
    if not _scratch:
        _scratch.append(Path(tempfile.mkdtemp(prefix="isomarch-test-data-")))
        atexit.register(shutil.rmtree, _scratch[0], True)
    return Path(tempfile.mkdtemp(dir=_scratch[0]))


def api_settings(**overrides: Any) -> Settings:
    """Settings with TEST_LIMITS, no warm-up render, a scratch data_dir, and ``overrides``."""
    values: dict[str, Any] = {
        "warmup": False, "render_timeout_s": 30.0, "data_dir": scratch_data_dir(), **TEST_LIMITS,
    }
    values.update(overrides)
    return Settings(**values)


# -- mesh files
def obj_bytes(vertices: np.ndarray, faces: bool = True) -> bytes:
    """An OBJ file with 'v' lines (and, when asked, normals, uvs and faces to be ignored)."""
    lines = ["# isomarch test mesh", "mtllib /etc/passwd", "o blob"]
    lines += [f"v {x!r} {y!r} {z!r}" for x, y, z in np.asarray(vertices, dtype=np.float64).tolist()]
    if faces:
        lines += ["vn 0 0 1", "vt 0.5 0.5", "f 1 2 1", "f 1//1 2//1 1//1"]
    return ("\n".join(lines) + "\n").encode()


def ply_bytes(vertices: np.ndarray, fmt: str = "ascii", faces_first: bool = False) -> bytes:
    """A PLY file: vertices with x, y, z (float) and an extra property; optional face element."""
    v = np.asarray(vertices, dtype=np.float64)
    n = v.shape[0]
    face_el = ["element face 2", "property list uchar int vertex_indices"]
    vert_el = [f"element vertex {n}", "property float x", "property float y",
               "property double z", "property uchar red"]
    els = face_el + vert_el if faces_first else vert_el + face_el
    header = "\n".join(["ply", f"format {fmt} 1.0", "comment test", *els, "end_header"]) + "\n"
    faces = [[0, 0, 0], [0, 0, 0]]
    if fmt == "ascii":
        vtx = "".join(f"{x!r} {y!r} {z!r} 7\n" for x, y, z in v.tolist())
        fc = "".join("3 " + " ".join(map(str, f)) + "\n" for f in faces)
        body = (fc + vtx) if faces_first else (vtx + fc)
        return header.encode() + body.encode()
    order = "<" if fmt == "binary_little_endian" else ">"
    rec = np.zeros(n, dtype=[("x", order + "f4"), ("y", order + "f4"), ("z", order + "f8"),
                             ("red", "u1")])
    rec["x"], rec["y"], rec["z"], rec["red"] = v[:, 0], v[:, 1], v[:, 2], 7
    fc = b"".join(
        np.uint8(3).tobytes() + np.asarray(f, dtype=order + "i4").tobytes() for f in faces
    )
    body = (fc + rec.tobytes()) if faces_first else (rec.tobytes() + fc)
    return header.encode() + body


def free_port() -> int:
    """A loopback port nobody listens on now."""
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def wait_until_serving(
    proc: subprocess.Popen, base: str, output: Callable[[], str], timeout: float = 60.0
) -> None:
    """Returns once the server process ``proc`` answers GET {base}/v1/health with 200; fails
    the test, with ``output()`` (what the server printed), if it exits first, and after
    ``timeout`` s."""
    deadline = time.monotonic() + timeout
    while True:
        if proc.poll() is not None:
            pytest.fail(f"the server exited {proc.returncode} at start-up:\n{output()}")
        try:
            if httpx.get(f"{base}/v1/health", timeout=1).status_code == 200:
                return
        except httpx.TransportError:
            pass
        if time.monotonic() > deadline:
            pytest.fail(f"the server did not come up within {timeout:g} s")
        time.sleep(0.1)


@contextlib.asynccontextmanager
async def serving(app: Any) -> AsyncIterator[httpx.AsyncClient]:
    """An async client of ``app`` in process, inside its lifespan."""
    async with app.router.lifespan_context(app):
        transport = httpx.ASGITransport(app=app)
        async with httpx.AsyncClient(transport=transport, base_url="http://test") as c:
            yield c


async def until(cond: Callable[[], bool], timeout: float = 10.0) -> None:
    """Waits (on the event loop) until ``cond()``; fails the test after ``timeout`` s."""
    t0 = time.monotonic()
    while not cond():
        assert time.monotonic() - t0 < timeout, "condition not reached"
        await asyncio.sleep(0.005)


@contextlib.contextmanager
def served_in_thread(app: Any) -> Iterator[str]:
    """``app`` served by uvicorn on a free loopback port in a thread; its base URL."""
    import uvicorn

    port = free_port()
    srv = uvicorn.Server(uvicorn.Config(app, host="127.0.0.1", port=port, log_level="warning"))
    t = threading.Thread(target=srv.run, daemon=True)
    t.start()
    deadline = time.monotonic() + 60
    while not srv.started:
        assert t.is_alive() and time.monotonic() < deadline, "server did not start"
        time.sleep(0.05)
    try:
        yield f"http://127.0.0.1:{port}"
    finally:
        srv.should_exit = True
        t.join(10)
