"""Points out of an uploaded OBJ, PLY, NPY or NPZ file, read from memory.

Parsing is ``render.mesh.load_points`` (the same reader as the command line, trimesh for OBJ and
PLY, with the per-point radius and strength attributes documented there); this module only adds
what an upload needs first: the type from the file's magic (NPY starts with ``\x93NUMPY``, NPZ
is a zip, PLY starts with ``ply``, anything else is read as OBJ), the vertex limit checked from
a cheap count before anything is parsed (NPY/NPZ: from the array headers), and one
:class:`MeshFileError` with a message fit for a client (no paths, no internals). Only points
matter (FIELD.md section 2: faces are ignored); an OBJ ``mtllib`` is never followed.
"""

from __future__ import annotations

import re

import numpy as np

from ..render.mesh import MeshError, Points, TooManyPoints, load_points, sniff_type

_PLY_VERTEX_COUNT = re.compile(rb"^element[ \t]+vertex[ \t]+(\S+)[ \t]*$", re.MULTILINE)
_MAX_HEADER = 64 * 1024


class MeshFileError(ValueError):
    """The mesh file cannot be read; the message says why (no paths, no internals)."""


class TooManyVertices(MeshFileError):
    def __init__(self, count: int, limit: int) -> None:
        super().__init__(f"the mesh file has {count} vertices; the limit is {limit}")
        self.count = count
        self.limit = limit


def _declared_vertices(data: bytes) -> tuple[str, int]:
    """The file type and the vertex count it declares (PLY header) or holds ('v' lines)."""
    if data[:3] == b"ply":
        end = data.find(b"end_header", 0, _MAX_HEADER)
        if end < 0:
            raise MeshFileError(f"PLY header has no end_header in its first {_MAX_HEADER} bytes")
        header = data[:end].replace(b"\r\n", b"\n")
        m = _PLY_VERTEX_COUNT.search(header)
        if m is None:
            raise MeshFileError("PLY header declares no vertex element")
        try:
            count = int(m.group(1))
        except ValueError:
            count = -1
        if count < 0:
            raise MeshFileError("PLY header: the vertex count is not a non-negative integer")
        return "ply", count
    # 'v' followed by a space or tab starts a vertex line (vn, vt and vp do not count)
    lines = data.replace(b"\r", b"\n").split(b"\n")
    return "obj", sum(1 for ln in lines if ln[:2] in (b"v ", b"v\t"))


def _obj_vertex_lines(data: bytes) -> bytes:
    """The OBJ's 'v' lines only, each checked to have x, y and z.

    Faces are ignored (FIELD.md), so they are not handed to trimesh either: a face naming a
    vertex the file lacks must not fail an upload whose vertices are fine. trimesh reads short
    'v' lines leniently and skips 'v<TAB>' ones; both are settled here."""
    out = []
    for n, line in enumerate(data.replace(b"\r", b"\n").split(b"\n"), 1):
        if line[:2] in (b"v ", b"v\t"):
            k = len(line.split()) - 1
            if k not in (3, 4, 6, 7):  # x y z [w], or x y z r g b [a]: the common colour form
                raise MeshFileError(f"OBJ line {n}: a vertex has {k} coordinates, not 3")
            out.append(b"v " + line[2:])
    return b"\n".join(out) + b"\n"


def read_points(data: bytes, max_vertices: int) -> Points:
    """The points (positions, and per-point radius / strength where present) of an uploaded
    OBJ, PLY, NPY or NPZ file's bytes."""
    if sniff_type(data) in ("npy", "npz"):
        try:
            return load_points(data, sniff_type(data), max_vertices=max_vertices)
        except TooManyPoints as exc:
            raise TooManyVertices(exc.count, exc.limit) from None
        except MeshError as exc:
            raise MeshFileError(str(exc)) from None
    file_type, count = _declared_vertices(data)
    if count > max_vertices:
        raise TooManyVertices(count, max_vertices)
    if count == 0:
        raise MeshFileError(f"the {file_type.upper()} file has no vertices")
    if file_type == "obj":
        data = _obj_vertex_lines(data)
    try:
        points = load_points(data, file_type, max_vertices=max_vertices)
    except MeshError as exc:
        raise MeshFileError(str(exc)) from None
    if points.count != count:
        raise MeshFileError(
            f"the {file_type.upper()} file declares {count} vertices but holds {points.count}"
        )
    return points


def read_vertices(data: bytes, max_vertices: int) -> np.ndarray:
    """Vertex positions (N, 3) float64 of an uploaded file's bytes (:func:`read_points`)."""
    return read_points(data, max_vertices).positions
