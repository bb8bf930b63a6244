"""PNG previews: server/render/preview.py, and Accept: image/png on POST /v1/render.

The PNGs are read back with a small reader written here from the PNG specification (chunks and
their CRCs, zlib, the five row filters), not with the code that wrote them."""

from __future__ import annotations

import io
import struct
import zlib

import numpy as np
import pytest
from fastapi.testclient import TestClient
from isomarch.server.render.exr import decode_exr
from isomarch.server.render.preview import (
    MAX_SIZE,
    png_preview,
    srgb_encode,
    thumbnail_shape,
)

from .helpers import SCENE, scene


def read_png(data: bytes) -> tuple[np.ndarray, dict[bytes, list[bytes]]]:
    """(H, W, C) uint8 pixels of an 8-bit grey/RGB/RGBA PNG, and its chunks by type."""
    assert data[:8] == b"\x89PNG\r\n\x1a\n", "PNG signature"
    pos, chunks = 8, {}
    while pos < len(data):
        (length,) = struct.unpack(">I", data[pos : pos + 4])
        kind, body = data[pos + 4 : pos + 8], data[pos + 8 : pos + 8 + length]
        (crc,) = struct.unpack(">I", data[pos + 8 + length : pos + 12 + length])
        assert crc == zlib.crc32(kind + body) & 0xFFFFFFFF, f"CRC of {kind!r}"
        chunks.setdefault(kind, []).append(body)
        pos += 12 + length
        if kind == b"IEND":
            break
    assert pos == len(data), "nothing after IEND"
    w, h, depth, ctype, comp, filt, interlace = struct.unpack(">IIBBBBB", chunks[b"IHDR"][0])
    assert (depth, comp, filt, interlace) == (8, 0, 0, 0)
    c = {0: 1, 2: 3, 6: 4}[ctype]
    raw = zlib.decompress(b"".join(chunks[b"IDAT"]))
    stride = w * c
    assert len(raw) == h * (stride + 1)
    out = np.zeros((h, stride), dtype=np.int64)
    prev = np.zeros(stride, dtype=np.int64)
    for y in range(h):
        ftype, line = raw[y * (stride + 1)], raw[y * (stride + 1) + 1 : (y + 1) * (stride + 1)]
        cur = np.frombuffer(line, dtype=np.uint8).astype(np.int64)
        rec = np.zeros(stride, dtype=np.int64)
        for x in range(stride):
            a = rec[x - c] if x >= c else 0
            b = prev[x]
            cc = prev[x - c] if x >= c else 0
            if ftype == 0:
                pred = 0
            elif ftype == 1:
                pred = a
            elif ftype == 2:
                pred = b
            elif ftype == 3:
                pred = (a + b) // 2
            else:
                p = a + b - cc
                pa, pb, pc = abs(p - a), abs(p - b), abs(p - cc)
                pred = a if pa <= pb and pa <= pc else (b if pb <= pc else cc)
            rec[x] = (cur[x] + pred) & 0xFF
        out[y], prev = rec, rec
    return out.reshape(h, w, c).astype(np.uint8), chunks


def srgb8(linear: np.ndarray) -> np.ndarray:
    """IEC 61966-2-1 on clamped linear values, written out again here."""
    x = np.clip(np.nan_to_num(np.asarray(linear, dtype=np.float64)), 0.0, 1.0)
    v = np.where(x <= 0.0031308, 12.92 * x, 1.055 * x ** (1 / 2.4) - 0.055)
    return np.floor(v * 255 + 0.5).astype(np.int64)


# -- preview.py
def test_transfer_function_values() -> None:
    lin = np.array([[0.0, 0.0031308, 0.18, 0.5, 1.0, 4.0, -1.0, np.nan]], dtype=np.float32)
    img, chunks = read_png(png_preview({"R": lin, "G": lin * 0, "B": lin, "A": lin}))
    assert img.shape == (1, 8, 3)
    assert img[0, :, 0].tolist() == [0, 10, 118, 188, 255, 255, 0, 0]
    assert img[0, :, 1].tolist() == [0] * 8
    np.testing.assert_array_equal(img[..., 0], srgb8(lin))
    np.testing.assert_array_equal(img[..., 2], img[..., 0])
    assert chunks[b"sRGB"] == [b"\x00"]
    assert chunks[b"tEXt"][0].startswith(b"Software\x00isomarch ")


def test_rows_from_the_top_and_alpha_not_used() -> None:
    h, w = 5, 3
    ramp = np.repeat(np.linspace(0, 1, h, dtype=np.float32)[:, None], w, axis=1)
    zero = np.zeros_like(ramp)
    img, _ = read_png(png_preview({"R": ramp, "G": zero, "B": zero, "A": np.ones_like(ramp)}))
    img2, _ = read_png(png_preview({"R": ramp, "G": zero, "B": zero, "A": zero}))
    np.testing.assert_array_equal(img, img2)  # premultiplied RGB over black: A is not needed
    np.testing.assert_array_equal(img[:, 0, 0], srgb8(ramp[:, 0]))  # first row = top


@pytest.mark.parametrize(
    ("hw", "size", "want"),
    [
        ((24, 32), None, (24, 32)),
        ((24, 32), 16, (12, 16)),
        ((24, 32), 10, (8, 10)),
        ((24, 32), 32, (24, 32)),
        ((24, 32), 4096, (24, 32)),  # never enlarged
        ((480, 640), 1, (1, 1)),
        ((1000, 10), 100, (100, 1)),
        ((7, 10), 5, (4, 5)),  # 3.5 rounds half up
    ],
)
def test_thumbnail_shape(hw, size, want) -> None:
    assert thumbnail_shape(*hw, size) == want


def _box_reference(img: np.ndarray, h: int, w: int) -> np.ndarray:
    """Area average by explicit overlap weights, one output pixel at a time."""
    H, W = img.shape

    def weights(n_in: int, n_out: int) -> np.ndarray:
        m = np.zeros((n_out, n_in))
        for o in range(n_out):
            lo, hi = o * n_in / n_out, (o + 1) * n_in / n_out
            for i in range(n_in):
                m[o, i] = max(0.0, min(hi, i + 1) - max(lo, i))
        return m / m.sum(axis=1, keepdims=True)

    return weights(H, h) @ img @ weights(W, w).T


@pytest.mark.parametrize(("hw", "size"), [((24, 32), 10), ((17, 9), 7), ((6, 6), 4), ((5, 40), 13)])
def test_thumbnails_are_area_averages_in_linear_light(hw, size) -> None:
    rng = np.random.default_rng(sum(hw) + size)
    planes = {c: rng.uniform(0, 1.3, hw).astype(np.float32) for c in "RGB"}
    img, _ = read_png(png_preview(planes, size))
    h, w = thumbnail_shape(*hw, size)
    assert img.shape == (h, w, 3)
    for k, c in enumerate("RGB"):
        want = srgb8(_box_reference(planes[c].astype(np.float64), h, w))
        assert np.abs(img[..., k].astype(np.int64) - want).max() <= 1, c


def test_bad_input_is_refused() -> None:
    good = {c: np.zeros((4, 4), np.float32) for c in "RGBA"}
    for size in (0, -1, MAX_SIZE + 1):
        with pytest.raises(ValueError, match="size"):
            png_preview(good, size)
    with pytest.raises(TypeError):
        png_preview(good, 2.0)  # type: ignore[arg-type]
    with pytest.raises(ValueError, match="no B"):
        png_preview({"R": good["R"], "G": good["G"]})
    with pytest.raises(ValueError, match="one shape"):
        png_preview({**good, "B": np.zeros((4, 5))})
    assert srgb_encode(np.array([2.0]))[0] == pytest.approx(1.0)


# -- POST /v1/render
def _beauty_srgb(client: TestClient, doc: dict) -> tuple[np.ndarray, dict[str, np.ndarray]]:
    r = client.post("/v1/render", json=doc)
    assert r.status_code == 200 and r.headers["content-type"] == "image/x-exr", r.text
    _, ch = decode_exr(r.content)
    return np.stack([srgb8(ch[c].astype(np.float64)) for c in "RGB"], axis=-1), ch


def test_accept_png_gives_the_beauty_in_srgb(client: TestClient) -> None:
    want, ch = _beauty_srgb(client, SCENE)
    r = client.post("/v1/render", json=SCENE, headers={"Accept": "image/png"})
    assert r.status_code == 200, r.text
    assert r.headers["content-type"] == "image/png"
    assert r.headers["vary"] == "Accept"
    assert r.headers["x-isomarch-method"] == "grid"
    img, _ = read_png(r.content)
    assert img.shape == (24, 32, 3)
    # the EXR stores R, G, B as half, the PNG is made from the float32 frame: 1 code at most
    diff = np.abs(img.astype(np.int64) - want)
    assert diff.max() <= 1 and (diff == 0).mean() > 0.95
    assert img[12, 16].max() > 0 and img[0, 0].tolist() == [0, 0, 0]  # the blob, black around
    assert ch["A"][0, 0] == 0


def test_size_gives_a_thumbnail(client: TestClient) -> None:
    _, ch = _beauty_srgb(client, SCENE)
    r = client.post("/v1/render?size=16", json=SCENE, headers={"Accept": "image/png"})
    assert r.status_code == 200, r.text
    img, _ = read_png(r.content)
    assert img.shape == (12, 16, 3)
    for k, c in enumerate("RGB"):
        mean = ch[c].astype(np.float64).reshape(12, 2, 16, 2).mean(axis=(1, 3))
        assert np.abs(img[..., k].astype(np.int64) - srgb8(mean)).max() <= 1
    r = client.post("/v1/render?size=4000", json=SCENE, headers={"Accept": "image/png"})
    assert read_png(r.content)[0].shape == (24, 32, 3)  # never enlarged
    tall = scene(**{"camera.width": 24, "camera.height": 32})
    r = client.post("/v1/render?size=8", json=tall, headers={"Accept": "image/png"})
    assert read_png(r.content)[0].shape == (8, 6, 3)


@pytest.mark.parametrize("query", ["size=0", "size=4097", "size=abc", "size=", "size=8&size=9",
                                   "size=1.5"])
def test_a_size_out_of_range_is_a_422(client: TestClient, query: str) -> None:
    r = client.post(f"/v1/render?{query}", json=SCENE, headers={"Accept": "image/png"})
    assert r.status_code == 422, r.text
    body = r.json()
    assert body["field"] == "size" and body["code"] == "validation_error"
    assert body["limit"] == MAX_SIZE


@pytest.mark.parametrize(
    ("accept", "media_type"),
    [
        (None, "image/x-exr"),
        ("*/*", "image/x-exr"),
        ("image/x-exr", "image/x-exr"),
        ("image/*", "image/x-exr"),
        ("image/png, image/x-exr", "image/x-exr"),  # a tie goes to the EXR
        ("image/png;q=0.9, image/x-exr;q=0.8", "image/png"),
        ("image/x-exr;q=0, */*", "image/png"),
        ("text/html, image/png;q=0.2", "image/png"),
        ("IMAGE/PNG", "image/png"),
    ],
)
def test_accept_picks_the_format(client: TestClient, accept: str | None, media_type: str) -> None:
    headers = {} if accept is None else {"Accept": accept}
    req = client.build_request("POST", "/v1/render", json=SCENE, headers=headers)
    if accept is None:
        del req.headers["accept"]
    r = client.send(req)
    assert r.status_code == 200, r.text
    assert r.headers["content-type"] == media_type
    if media_type == "image/png":
        read_png(r.content)
    else:
        decode_exr(r.content)


@pytest.mark.parametrize("accept", ["text/html", "application/json", "image/png;q=0",
                                    "image/webp, image/avif"])
def test_an_accept_that_allows_neither_is_a_406(client: TestClient, accept: str) -> None:
    r = client.post("/v1/render", json=SCENE, headers={"Accept": accept})
    assert r.status_code == 406, r.text
    body = r.json()
    assert body["code"] == "not_acceptable" and body["field"] == "Accept"
    assert "image/png" in body["message"] and "image/x-exr" in body["message"]


def test_an_imaging_library_reads_the_same_pixels() -> None:
    image = pytest.importorskip("PIL.Image")

    rng = np.random.default_rng(5)
    planes = {c: rng.uniform(0, 1, (9, 13)).astype(np.float32) for c in "RGB"}
    data = png_preview(planes, 7)
    with image.open(io.BytesIO(data)) as im:
        assert im.mode == "RGB" and im.size == (7, 5)
        np.testing.assert_array_equal(np.asarray(im), read_png(data)[0])
