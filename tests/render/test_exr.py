"""EXR encoding in memory (server/render/exr.py): layout, types, header, camera matrices."""

from __future__ import annotations

import numpy as np
import OpenEXR
import pytest
from isomarch.server.render.exr import (
    COMPRESSIONS,
    REC709_CHROMATICITIES,
    camera_matrices,
    decode_exr,
    encode_exr,
)
from isomarch.server.render.scene import Camera

CAM = Camera(position=(1.0, 2.0, 5.0), look_at=(0.0, 0.5, 0.0), fov_y_deg=40, width=7, height=5)
NAMES = ["R", "G", "B", "A", "Z", "N.X", "N.Y", "N.Z", "P.X", "P.Y", "P.Z", "T", "cost"]


def frame(seed: int = 0) -> dict[str, np.ndarray]:
    rng = np.random.default_rng(seed)
    out = {name: rng.uniform(-3, 3, (CAM.height, CAM.width)) for name in NAMES}
    out["cost"] = rng.integers(0, 500, (CAM.height, CAM.width))
    return out


def raw_header(data: bytes) -> dict[str, tuple[str, bytes]]:
    """Attribute name -> (type name, value bytes), read straight from the file's header."""
    assert data[:4] == b"\x76\x2f\x31\x01"  # OpenEXR magic
    pos, out = 8, {}
    while data[pos] != 0:
        end = data.index(b"\0", pos)
        name = data[pos:end].decode()
        tend = data.index(b"\0", end + 1)
        size = int.from_bytes(data[tend + 1 : tend + 5], "little")
        out[name] = (data[end + 1 : tend].decode(), data[tend + 5 : tend + 5 + size])
        pos = tend + 5 + size
    return out


def attribute_types(data: bytes) -> dict[str, str]:
    return {name: typ for name, (typ, _) in raw_header(data).items()}


def pixel_types(data: bytes) -> dict[str, str]:
    """Channel name -> UINT / HALF / FLOAT from the file's chlist."""
    typ, raw = raw_header(data)["channels"]
    assert typ == "chlist"
    pos, out = 0, {}
    while raw[pos] != 0:
        end = raw.index(b"\0", pos)
        code = int.from_bytes(raw[end + 1 : end + 5], "little")
        out[raw[pos:end].decode()] = ("UINT", "HALF", "FLOAT")[code]
        pos = end + 1 + 16
    return out


def test_round_trip_channels_and_types():
    src = frame()
    data = encode_exr(src, CAM)
    header, channels = decode_exr(data)
    assert sorted(channels) == sorted(NAMES)
    for name, arr in channels.items():
        assert arr.shape == (CAM.height, CAM.width)
        want = np.float16 if name in "RGBA" else np.float32
        assert arr.dtype == want, name
        np.testing.assert_array_equal(arr, src[name].astype(want))
    types = pixel_types(data)
    assert {types[n] for n in "RGBA"} == {"HALF"}
    assert {types[n] for n in NAMES if n not in "RGBA"} == {"FLOAT"}


def test_rows_top_to_bottom_and_windows():
    rows = np.repeat(np.arange(CAM.height, dtype=np.float32)[:, None], CAM.width, axis=1)
    data = encode_exr({"A": rows, "Z": rows}, CAM)
    header, channels = decode_exr(data)
    np.testing.assert_array_equal(channels["Z"], rows)  # first array row = EXR y 0 = top
    for key in ("dataWindow", "displayWindow"):
        lo, hi = header[key]
        assert tuple(lo) == (0, 0) and tuple(hi) == (CAM.width - 1, CAM.height - 1)
    assert str(header["lineOrder"]) == "LineOrder.INCREASING_Y"
    assert str(header["type"]) == "Storage.scanlineimage"
    types = attribute_types(data)
    assert types["dataWindow"] == types["displayWindow"] == "box2i"
    assert "tiles" not in types


def test_camera_matrices_in_header():
    data = encode_exr(frame(), CAM)
    header, _ = decode_exr(data)
    types = attribute_types(data)
    assert types["worldToCamera"] == types["worldToNDC"] == "m44f"
    w2c, w2ndc = camera_matrices(CAM)
    np.testing.assert_allclose(header["worldToCamera"], w2c, rtol=1e-6, atol=1e-6)
    np.testing.assert_allclose(header["worldToNDC"], w2ndc, rtol=1e-6, atol=1e-6)


def test_camera_matrix_conventions():
    w2c, w2ndc = camera_matrices(CAM)
    d = CAM.ray_directions()
    t = 3.7
    p = np.asarray(CAM.position) + t * d
    ph = np.concatenate([p, np.ones(p.shape[:-1] + (1,))], axis=-1)
    cam = ph @ w2c  # row vectors
    f = CAM.basis()[0]
    np.testing.assert_allclose(cam[..., 2], t * (d @ f), rtol=1e-12)  # +z forward = Z depth
    assert np.all(cam[0, :, 1] > 0) and np.all(cam[:, 0, 0] < 0)  # top row up, left column left
    ndc = ph @ w2ndc
    ndc = ndc[..., :3] / ndc[..., 3:]
    i, j = np.meshgrid(np.arange(CAM.width), np.arange(CAM.height))
    np.testing.assert_allclose(ndc[..., 0], (i + 0.5) / CAM.width, atol=1e-12)
    np.testing.assert_allclose(ndc[..., 1], (j + 0.5) / CAM.height, atol=1e-12)
    assert np.linalg.det(w2c[:3, :3]) == pytest.approx(-1.0)  # left-handed camera space
    assert abs(np.linalg.det(w2ndc)) > 0


def test_extra_header_round_trip():
    extra = {
        "isomarch/method": "grid",
        "isomarch/bricks": 1234,
        "isomarch/render_s": 0.125,
        "isomarch/huge": 2**40,
        "isomarch/flag": True,
        "isomarch/np": np.float64(2.5),
    }
    header, _ = decode_exr(encode_exr(frame(), CAM, extra_header=extra))
    assert header["isomarch/method"] == "grid"
    assert header["isomarch/bricks"] == 1234
    assert header["isomarch/render_s"] == 0.125
    assert header["isomarch/huge"] == float(2**40)  # not wrapped to int32
    assert header["isomarch/flag"] == 1
    assert header["isomarch/np"] == 2.5


def test_software_and_colour_space_in_every_header():
    data = encode_exr(frame(), CAM)
    header, _ = decode_exr(data)
    from importlib.metadata import version

    assert header["software"] == f"isomarch {version('isomarch')}"
    np.testing.assert_allclose(
        header["chromaticities"],
        (0.64, 0.33, 0.30, 0.60, 0.15, 0.06, 0.3127, 0.3290),  # Rec.709 primaries, D65 white
        atol=1e-7,
    )
    assert header["colorInteropID"] == "lin_rec709_scene"
    # the library's own reading of the primaries agrees: linear, scene-referred Rec.709
    assert OpenEXR.chromaticitiesToColorInteropID(header["chromaticities"]) == "lin_rec709_scene"
    types = attribute_types(data)
    assert types["software"] == types["colorInteropID"] == "string"
    assert types["chromaticities"] == "chromaticities"
    assert "isomarch/job" not in header and "isomarch/frame" not in header
    assert REC709_CHROMATICITIES[6:] == (0.3127, 0.3290)


def test_job_and_frame_in_the_header():
    data = encode_exr(frame(), CAM, job="j-7f3a", frame=1001,
                      extra_header={"isomarch/method": "grid"})
    header, _ = decode_exr(data)
    assert header["isomarch/job"] == "j-7f3a"
    assert header["isomarch/frame"] == 1001
    assert header["isomarch/method"] == "grid"
    types = attribute_types(data)
    assert types["isomarch/job"] == "string" and types["isomarch/frame"] == "int"
    header, _ = decode_exr(encode_exr(frame(), CAM, frame=np.int64(-3)))
    assert header["isomarch/frame"] == -3 and "isomarch/job" not in header


@pytest.mark.parametrize(
    ("kwargs", "error"),
    [
        ({"job": ""}, ValueError),
        ({"job": "a\nb"}, ValueError),
        ({"job": 12}, TypeError),
        ({"frame": 1.5}, TypeError),
        ({"frame": True}, TypeError),
        ({"frame": 2**31}, ValueError),
        ({"extra_header": {"software": "other"}}, ValueError),
        ({"extra_header": {"chromaticities": "x"}}, ValueError),
        ({"extra_header": {"isomarch/frame": 3}}, ValueError),
    ],
)
def test_job_frame_and_reserved_attributes_are_checked(kwargs, error):
    with pytest.raises(error):
        encode_exr(frame(), CAM, **kwargs)


@pytest.mark.parametrize("name", sorted(COMPRESSIONS))
def test_compressions(name):
    src = frame(1)
    data = encode_exr(src, CAM, compression=name)
    header, channels = decode_exr(data)
    assert (
        str(header["compression"]).lower().startswith(f"compression.{name}_".replace("none", "no"))
    )
    lossy = {"R", "G", "B", "N.Y", "P.Y"} if name.startswith("dwa") else set()
    for n in NAMES:
        want = src[n].astype(np.float16 if n in "RGBA" else np.float32)
        if n in lossy:
            np.testing.assert_allclose(channels[n], want, atol=0.1)
        else:
            np.testing.assert_array_equal(channels[n], want)


def test_input_is_checked():
    good = frame()
    with pytest.raises(ValueError, match="shape"):
        encode_exr({**good, "Z": np.zeros((CAM.width, CAM.height))}, CAM)
    with pytest.raises(ValueError, match="shape"):
        encode_exr({"A": np.zeros((CAM.height, CAM.width, 3))}, CAM)
    with pytest.raises(ValueError):
        encode_exr({}, CAM)
    with pytest.raises(ValueError, match="dtype"):
        encode_exr({"A": np.full((CAM.height, CAM.width), "x")}, CAM)
    with pytest.raises(ValueError, match="compression"):
        encode_exr(good, CAM, compression="jpeg")
    with pytest.raises(ValueError, match="written by encode_exr"):
        encode_exr(good, CAM, extra_header={"worldToCamera": "x"})
    with pytest.raises(TypeError):
        encode_exr(good, CAM, extra_header={"stats": [1, 2]})
    with pytest.raises(ValueError, match="OpenEXR"):
        decode_exr(b"not an exr file" * 10)
    with pytest.raises(ValueError):
        decode_exr(encode_exr(good, CAM)[:200])


def test_caller_arrays_are_left_alone():
    src = frame()
    before = {k: v.copy() for k, v in src.items()}
    encode_exr(src, CAM)
    assert all(isinstance(v, np.ndarray) for v in src.values())
    for k in src:
        np.testing.assert_array_equal(src[k], before[k])
