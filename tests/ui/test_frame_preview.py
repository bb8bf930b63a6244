"""PNG previews of job frames: ``GET /v1/jobs/{id}/frames/{n}`` with ``Accept: image/png``.

What the job page's thumbnails load. The preview is render.preview's of the frame's own EXR
(the bytes the EXR answer carries), so it is compared with that byte for byte; the EXR answer
is what it was before. (These tests use no browser: they run wherever the API tests do.)
"""

from __future__ import annotations

import struct
import time
from collections.abc import Iterator
from typing import Any

import pytest
from fastapi.testclient import TestClient
from isomarch.server.app import create_app
from isomarch.server.render.engine import Renderer
from isomarch.server.render.exr import decode_exr
from isomarch.server.render.preview import png_preview

from tests.api.helpers import api_settings, scene


@pytest.fixture(scope="module")
def client(pocl: Renderer) -> Iterator[TestClient]:
    with TestClient(create_app(api_settings(), renderers=[pocl])) as c:
        yield c


@pytest.fixture(scope="module")
def job(client: TestClient) -> dict[str, Any]:
    """A finished job of two 32x24 frames."""
    doc = {
        "scene": scene(**{"render.grid.resolution": 16}),
        "frames": [{}, {"camera": {"position": [0.5, 0, 4]}}],
    }
    r = client.post("/v1/jobs", json=doc)
    assert r.status_code == 201, r.text
    deadline = time.monotonic() + 60
    while (j := client.get(f"/v1/jobs/{r.json()['id']}").json())["state"] != "done":
        assert j["state"] in ("queued", "running") and time.monotonic() < deadline, j
        time.sleep(0.02)
    return j


def png_size(data: bytes) -> tuple[int, int]:
    """(width, height) from a PNG's IHDR."""
    assert data[:8] == b"\x89PNG\r\n\x1a\n" and data[12:16] == b"IHDR"
    return struct.unpack(">II", data[16:24])


def test_accept_png_with_a_size_is_the_preview_of_the_frames_exr(
    client: TestClient, job: dict[str, Any]
) -> None:
    url = f"/v1/jobs/{job['id']}/frames/1"
    exr = client.get(url).content
    r = client.get(url, params={"size": 16}, headers={"Accept": "image/png"})
    assert r.status_code == 200, r.text
    assert r.headers["content-type"] == "image/png"
    assert r.headers["x-isomarch-frame"] == "1" and r.headers["vary"] == "Accept"
    assert png_size(r.content) == (16, 12)
    assert r.content == png_preview(decode_exr(exr)[1], 16)
    full = client.get(url, headers={"Accept": "image/png"})
    assert png_size(full.content) == (32, 24)
    assert full.content == png_preview(decode_exr(exr)[1])


def test_the_exr_answer_is_unchanged_and_is_the_default(
    client: TestClient, job: dict[str, Any]
) -> None:
    url = f"/v1/jobs/{job['id']}/frames/0"
    for accept in (None, "*/*", "image/*", "image/x-exr, image/png;q=0.5"):
        r = client.get(url, headers={"Accept": accept} if accept else {})
        assert r.status_code == 200 and r.headers["content-type"] == "image/x-exr", accept
        assert r.content[:4] == b"\x76\x2f\x31\x01"  # the OpenEXR magic number
        assert r.headers["etag"].strip('"') == job["frames"][0]["sha256"]


def test_each_preview_size_has_its_own_etag_and_304(
    client: TestClient, job: dict[str, Any]
) -> None:
    url = f"/v1/jobs/{job['id']}/frames/0"
    png = {"Accept": "image/png"}
    tags = {
        client.get(url, params=p, headers=png).headers["etag"]
        for p in ({"size": 8}, {"size": 16}, {})
    }
    tags.add(client.get(url).headers["etag"])
    assert len(tags) == 4
    tag = client.get(url, params={"size": 8}, headers=png).headers["etag"]
    again = client.get(url, params={"size": 8}, headers={**png, "If-None-Match": tag})
    assert again.status_code == 304 and not again.content
    other = client.get(url, params={"size": 16}, headers={**png, "If-None-Match": tag})
    assert other.status_code == 200


def test_a_bad_accept_or_size_is_refused_after_the_frame_is_found(
    client: TestClient, job: dict[str, Any]
) -> None:
    url = f"/v1/jobs/{job['id']}/frames/0"
    r = client.get(url, headers={"Accept": "text/html"})
    assert r.status_code == 406 and r.json()["field"] == "Accept"
    for size in ("0", "4097", "big"):
        r = client.get(url, params={"size": size}, headers={"Accept": "image/png"})
        assert r.status_code == 422 and r.json()["field"] == "size", size
    # an unknown frame is a 404 whatever the Accept (the job tests ask with multipart/mixed)
    r = client.get(f"/v1/jobs/{job['id']}/frames/9", headers={"Accept": "text/html"})
    assert r.status_code == 404
