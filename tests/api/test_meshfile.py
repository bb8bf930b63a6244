"""The upload readers (OBJ, PLY, NPY, NPZ), against files written independently
(tests/api/helpers.py)."""

from __future__ import annotations

import io

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from hypothesis.extra.numpy import arrays
from isomarch.server.api.meshfile import (
    MeshFileError,
    TooManyVertices,
    read_points,
    read_vertices,
)

from .helpers import obj_bytes, ply_bytes

coords = arrays(
    np.float64,
    st.tuples(st.integers(1, 40), st.just(3)),
    elements=st.floats(-1e7, 1e7, allow_nan=False, width=32),
)
PLY_FORMATS = ["ascii", "binary_little_endian", "binary_big_endian"]


@settings(max_examples=40, deadline=None)
@given(v=coords, faces=st.booleans())
def test_obj_round_trip(v: np.ndarray, faces: bool) -> None:
    np.testing.assert_array_equal(read_vertices(obj_bytes(v, faces), 100), v)


@settings(max_examples=40, deadline=None)
@given(v=coords, fmt=st.sampled_from(PLY_FORMATS), faces_first=st.booleans())
def test_ply_round_trip(v: np.ndarray, fmt: str, faces_first: bool) -> None:
    got = read_vertices(ply_bytes(v, fmt, faces_first), 100)
    want = v.copy()
    want[:, :2] = want[:, :2].astype(np.float32)  # x and y are float properties
    np.testing.assert_array_equal(got, want)


def test_obj_w_coordinate_and_crlf() -> None:
    got = read_vertices(b"v 1 2 3 1\r\nv\t4 5 6\r\nvn 0 0 1\r\n", 10)
    np.testing.assert_array_equal(got, [[1, 2, 3], [4, 5, 6]])


@pytest.mark.parametrize("fmt", ["obj", *PLY_FORMATS])
def test_the_vertex_limit_is_checked_before_reading(fmt: str) -> None:
    v = np.zeros((11, 3))
    data = obj_bytes(v) if fmt == "obj" else ply_bytes(v, fmt)
    with pytest.raises(TooManyVertices) as exc:
        read_vertices(data, 10)
    assert (exc.value.count, exc.value.limit) == (11, 10)


@pytest.mark.parametrize(
    "data",
    [
        b"",
        b"o nothing here\n",
        b"ply\nformat ascii 1.0\nelement face 1\nproperty list uchar int i\nend_header\n3 0 0 0\n",
        b"ply\nformat weird 1.0\nelement vertex 1\nproperty float x\nend_header\n",
        b"ply\nformat ascii 1.0\nelement vertex 1\nproperty float16 x\nend_header\n",
        b"ply\nformat ascii 1.0\nelement vertex -1\nproperty float x\nend_header\n",
        b"ply\nformat ascii 1.0\nproperty float x\nend_header\n",
        b"ply\nformat ascii 1.0\nelement vertex 2\nproperty float x\nproperty float y\n"
        b"property float z\nend_header\n0 0 0\n",
        b"v 1 2\nv 1 2 3\n",
        b"ply\nformat binary_little_endian 1.0\nelement face 1\nproperty list uchar int i\n"
        b"element vertex 1\nproperty float x\nproperty float y\nproperty float z\nend_header\n"
        b"\xff",
        "ply\nformat ascii 1.0\ncomment \u00e9\nend_header\n".encode(),
    ],
)
def test_bad_files_raise_mesh_file_error(data: bytes) -> None:
    with pytest.raises(MeshFileError):
        read_vertices(data, 100)


# -- per-point attributes and array files, as an upload reads them (told apart by content)
def _npy(arr: np.ndarray) -> bytes:
    buf = io.BytesIO()
    np.save(buf, arr)
    return buf.getvalue()


def _npz(**arrays: np.ndarray) -> bytes:
    buf = io.BytesIO()
    np.savez(buf, **arrays)
    return buf.getvalue()


PTS = np.array([[0.0, 0.0, 0.0], [1.0, 0.0, 0.0], [0.0, 1.0, 0.5]])


def test_ply_pscale_and_strength_are_read() -> None:
    header = (
        "ply\nformat ascii 1.0\nelement vertex 3\nproperty float x\nproperty float y\n"
        "property float z\nproperty float pscale\nproperty float strength\nend_header\n"
    )
    body = "".join(f"{x} {y} {z} {0.1 * (i + 1)} {i - 1}\n" for i, (x, y, z) in enumerate(PTS))
    p = read_points((header + body).encode(), 10)
    np.testing.assert_array_equal(p.positions, PTS)
    np.testing.assert_allclose(p.radius, [0.1, 0.2, 0.3], rtol=1e-6)
    np.testing.assert_array_equal(p.strength, [-1, 0, 1])


@pytest.mark.parametrize(
    "data",
    [
        pytest.param(_npy(PTS), id="npy"),
        pytest.param(_npz(P=PTS), id="npz-P"),
        pytest.param(_npz(positions=PTS, radius=np.ones(3)), id="npz-positions"),
    ],
)
def test_array_files_are_told_apart_by_content(data: bytes) -> None:
    np.testing.assert_array_equal(read_points(data, 10).positions, PTS)
    np.testing.assert_array_equal(read_vertices(data, 10), PTS)


@pytest.mark.parametrize("kind", ["npy", "npz"])
def test_the_array_point_limit_is_checked(kind: str) -> None:
    arr = np.zeros((11, 4))
    arr[:, 3] = 1.0
    data = _npy(arr) if kind == "npy" else _npz(P=arr[:, :3])
    with pytest.raises(TooManyVertices) as exc:
        read_points(data, 10)
    assert (exc.value.count, exc.value.limit) == (11, 10)


@pytest.mark.parametrize(
    ("data", "match"),
    [
        (_npy(np.zeros((3, 7))), r"shape \(3, 7\)"),
        (_npy(np.array([[0, 0, 0, -1.0]])), "negative radius"),
        (_npy(np.array([[np.nan, 0, 0]])), "non-finite"),
        (_npz(P=PTS, pscale=np.array([1.0, 0.0, 1.0])), "'pscale' has a radius of 0"),
        (_npz(P=PTS[:, :2]), r"'P' has shape \(3, 2\)"),
    ],
)
def test_bad_array_files_raise_mesh_file_error(data: bytes, match: str) -> None:
    with pytest.raises(MeshFileError, match=match):
        read_points(data, 100)
