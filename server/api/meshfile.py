"""Vertex positions out of an uploaded OBJ or PLY file, read from memory.

Only vertices matter (FIELD.md section 2: faces are ignored). The readers are small on purpose:
they never open a file, follow a reference (``mtllib``) or allocate more than the vertex limit
allows, and every error is a :class:`MeshFileError` with a message fit for a client.

- OBJ: ``v x y z [w]`` lines; everything else is skipped.
- PLY: ascii, binary_little_endian and binary_big_endian; the ``vertex`` element's ``x``, ``y``,
  ``z`` properties of any scalar type; elements before ``vertex`` may have list properties.
"""

from __future__ import annotations

import numpy as np

#: PLY scalar types and their numpy codes.
_PLY_TYPES = {
    "char": "i1", "int8": "i1", "uchar": "u1", "uint8": "u1",
    "short": "i2", "int16": "i2", "ushort": "u2", "uint16": "u2",
    "int": "i4", "int32": "i4", "uint": "u4", "uint32": "u4",
    "float": "f4", "float32": "f4", "double": "f8", "float64": "f8",
}  # fmt: skip

_MAX_HEADER = 64 * 1024


class MeshFileError(ValueError):
    """The mesh file cannot be read; the message says why (no paths, no internals)."""


class TooManyVertices(MeshFileError):
    def __init__(self, count: int, limit: int) -> None:
        super().__init__(f"the mesh file has {count} vertices; the limit is {limit}")
        self.count = count
        self.limit = limit


def read_vertices(data: bytes, max_vertices: int) -> np.ndarray:
    """Vertex positions (N, 3) float64 of an OBJ or PLY file's bytes."""
    if data[:3] == b"ply":
        verts = _read_ply(data, max_vertices)
    else:
        verts = _read_obj(data, max_vertices)
    if verts.shape[0] == 0:
        raise MeshFileError("the mesh file has no vertices")
    if not np.isfinite(verts).all():
        raise MeshFileError("the mesh file has a vertex coordinate that is not finite")
    return verts


def _read_obj(data: bytes, max_vertices: int) -> np.ndarray:
    if b"\0" in data[:4096]:
        raise MeshFileError("unrecognised mesh file: expected OBJ text or PLY")
    rows: list[list[float]] = []
    for lineno, raw in enumerate(data.splitlines(), start=1):
        line = raw.strip()
        if not line.startswith(b"v") or line[1:2] not in (b" ", b"\t"):
            continue  # vn, vt, f, o, g, mtllib, comments ...: not vertices
        parts = line.split()
        if len(parts) not in (4, 5):
            raise MeshFileError(f"OBJ line {lineno}: a vertex needs 3 coordinates (and maybe w)")
        try:
            xyz = [float(p) for p in parts[1:4]]
        except ValueError:
            raise MeshFileError(f"OBJ line {lineno}: a coordinate is not a number") from None
        rows.append(xyz)
        if len(rows) > max_vertices:
            raise TooManyVertices(_count_obj_vertices(data), max_vertices)
    if not rows:
        raise MeshFileError("unrecognised mesh file: no OBJ 'v' lines and no PLY header")
    return np.asarray(rows, dtype=np.float64).reshape(-1, 3)


def _count_obj_vertices(data: bytes) -> int:
    return sum(
        1 for raw in data.splitlines() if raw.lstrip()[:2] in (b"v ", b"v\t")
    )


class _Element:
    def __init__(self, name: str, count: int) -> None:
        self.name = name
        self.count = count
        # (name, numpy code) for scalars; (name, (count code, item code)) for lists
        self.props: list[tuple[str, str | tuple[str, str]]] = []

    @property
    def has_lists(self) -> bool:
        return any(isinstance(t, tuple) for _, t in self.props)


def _parse_ply_header(data: bytes) -> tuple[str, list[_Element], int]:
    end = data.find(b"end_header", 0, _MAX_HEADER)
    if end < 0:
        raise MeshFileError("PLY: no end_header within the first 64 KiB")
    nl = data.find(b"\n", end)
    body_at = len(data) if nl < 0 else nl + 1
    try:
        header = data[:end].decode("ascii")
    except UnicodeDecodeError:
        raise MeshFileError("PLY: the header is not ASCII") from None
    fmt = ""
    elements: list[_Element] = []
    for line in header.splitlines()[1:]:
        words = line.split()
        if not words or words[0] in ("comment", "obj_info"):
            continue
        try:
            if words[0] == "format":
                fmt = words[1]
            elif words[0] == "element":
                count = int(words[2])
                if count < 0:
                    raise ValueError
                elements.append(_Element(words[1], count))
            elif words[0] == "property":
                if not elements:
                    raise MeshFileError("PLY: a property before any element")
                if words[1] == "list":
                    elements[-1].props.append(
                        (words[4], (_PLY_TYPES[words[2]], _PLY_TYPES[words[3]]))
                    )
                else:
                    elements[-1].props.append((words[2], _PLY_TYPES[words[1]]))
            else:
                raise MeshFileError(f"PLY: unknown header line {words[0][:20]!r}")
        except (IndexError, KeyError, ValueError):
            raise MeshFileError(f"PLY: malformed header line {line[:60]!r}") from None
    if fmt not in ("ascii", "binary_little_endian", "binary_big_endian"):
        raise MeshFileError(f"PLY: unknown format {fmt[:30]!r}")
    return fmt, elements, body_at


def _read_ply(data: bytes, max_vertices: int) -> np.ndarray:
    fmt, elements, at = _parse_ply_header(data)
    vertex = next((e for e in elements if e.name == "vertex"), None)
    if vertex is None:
        raise MeshFileError("PLY: no vertex element")
    if vertex.count > max_vertices:
        raise TooManyVertices(vertex.count, max_vertices)
    names = [n for n, _ in vertex.props]
    if not all(axis in names for axis in ("x", "y", "z")):
        raise MeshFileError("PLY: the vertex element needs x, y and z properties")
    if vertex.has_lists:
        raise MeshFileError("PLY: list properties on vertices are not supported")
    if fmt == "ascii":
        return _read_ply_ascii(data[at:], elements, vertex)
    order = "<" if fmt == "binary_little_endian" else ">"
    for el in elements:
        if el is vertex:
            dtype = np.dtype([(n, order + t) for n, t in el.props])  # type: ignore[operator]
            need = dtype.itemsize * el.count
            if at + need > len(data):
                raise MeshFileError("PLY: the file ends inside the vertex element")
            arr = np.frombuffer(data, dtype=dtype, count=el.count, offset=at)
            return np.stack([arr[a].astype(np.float64) for a in ("x", "y", "z")], axis=1)
        at = _skip_binary(data, at, el, order)
    raise AssertionError("unreachable")


def _skip_binary(data: bytes, at: int, el: _Element, order: str) -> int:
    """Offset past a binary element (one before the vertices)."""
    if not el.has_lists:
        size = sum(np.dtype(t).itemsize for _, t in el.props)  # type: ignore[arg-type]
        at += size * el.count
    else:
        for _ in range(el.count):
            for _, t in el.props:
                if isinstance(t, tuple):
                    ct = np.dtype(order + t[0])
                    if at + ct.itemsize > len(data):
                        raise MeshFileError("PLY: the file ends inside an element")
                    n = int(np.frombuffer(data, dtype=ct, count=1, offset=at)[0])
                    if n < 0:
                        raise MeshFileError("PLY: a negative list length")
                    at += ct.itemsize + n * np.dtype(t[1]).itemsize
                else:
                    at += np.dtype(t).itemsize
    if at > len(data):
        raise MeshFileError("PLY: the file ends inside an element")
    return at


def _read_ply_ascii(body: bytes, elements: list[_Element], vertex: _Element) -> np.ndarray:
    lines = iter(body.splitlines())
    for el in elements:
        if el is vertex:
            idx = [[n for n, _ in el.props].index(a) for a in ("x", "y", "z")]
            out = np.empty((el.count, 3), dtype=np.float64)
            for i in range(el.count):
                words = next(lines, b"").split()
                if len(words) < len(el.props):
                    raise MeshFileError(f"PLY: vertex {i} has too few values")
                try:
                    out[i] = [float(words[j]) for j in idx]
                except ValueError:
                    raise MeshFileError(f"PLY: vertex {i} has a value that is not a number") \
                        from None
            return out
        for _ in range(el.count):
            if next(lines, None) is None:
                raise MeshFileError("PLY: the file ends inside an element")
    raise AssertionError("unreachable")
