"""Base meshes and point sets from files: OBJ and PLY (read with trimesh), NPY and NPZ arrays.

Only the points are used (FIELD.md section 2: faces, if any, are ignored), with a per-point
radius and strength where the file carries them. Parsing happens in memory from bytes, so an
uploaded file never touches the file system.

Per-point attributes
--------------------
PLY vertex properties (ascii or binary), matched case-insensitively, first name present wins:

- radius: ``radius``, ``pscale`` (Houdini's point scale), ``scale``
- strength: ``strength``, ``density``

OBJ has no named vertex attributes (a fourth ``v`` number is a rational weight, three more are a
colour), so an OBJ gives positions only.

NPY: one (N, 3) array of positions, (N, 4) positions and radius, or (N, 5) positions, radius and
strength (any real float or integer dtype). NPZ: named arrays ``P`` or ``positions`` (N, 3),
optionally ``radius`` or ``pscale`` (and the other radius names above) (N,), and ``strength`` or
``density`` (N,); other arrays (velocities, ids, ...) are ignored. An NPZ with no position array
but exactly one array (``np.savez(f, a)``) is read as that array under the NPY rule. Arrays are
read with ``allow_pickle=False``; an NPY/NPZ header is checked (shape, dtype, point limit)
before its data is read.

The rule for a document that gives values too (:func:`apply_points`): a per-point attribute of
the file replaces the document's single number (which stays the value for files without the
attribute); a per-point attribute in the file and a per-vertex list in the document is a
conflict (:class:`AttributeConflict`, naming both); without the attribute in the file, the
document's value (one number, or a list with one value per point of the file) applies.
"""

from __future__ import annotations

import io
import zipfile
from collections.abc import Iterable
from dataclasses import dataclass
from typing import Any

import numpy as np

from .scene import MAX_COORD, MAX_RADIUS, MAX_STRENGTH, MIN_RADIUS

#: file types accepted, by extension
MESH_TYPES = ("obj", "ply", "npy", "npz")

#: per-point attribute names, in order of precedence (matched case-insensitively)
RADIUS_NAMES = ("radius", "pscale", "scale")
STRENGTH_NAMES = ("strength", "density")
#: NPZ array names of the positions, in order of precedence (exact)
POSITION_NAMES = ("P", "positions")

_NPY_MAGIC = b"\x93NUMPY"
_ZIP_MAGICS = (b"PK\x03\x04", b"PK\x05\x06")
_NPY_COLUMNS = {3: "positions", 4: "positions and radius", 5: "positions, radius and strength"}


class MeshError(ValueError):
    """A mesh or point file that cannot be used; the message says why."""


class TooManyPoints(MeshError):
    def __init__(self, what: str, count: int, limit: int) -> None:
        super().__init__(f"the {what} file has {count} vertices; the limit is {limit}")
        self.count = count
        self.limit = limit


class AttributeConflict(MeshError):
    """The file and the document both give per-point values of one attribute."""

    def __init__(self, message: str, field: str) -> None:
        super().__init__(message)
        self.field = field


@dataclass(frozen=True)
class Points:
    """Points of a file: positions (N, 3) float64, and radius / strength (N,) float64 when the
    file has them (None otherwise). ``radius_from`` / ``strength_from`` say where in the file
    they came from (an attribute name, an array name or a column), for messages."""

    positions: np.ndarray
    radius: np.ndarray | None = None
    strength: np.ndarray | None = None
    radius_from: str | None = None
    strength_from: str | None = None

    @property
    def count(self) -> int:
        return int(self.positions.shape[0])

    def describe(self) -> str:
        """'1000 vertices, radius from 'pscale', strength from the document'."""
        r = f"radius from {self.radius_from}" if self.radius is not None else (
            "radius from the document")
        s = f"strength from {self.strength_from}" if self.strength is not None else (
            "strength from the document")
        return f"{self.count} vertices, {r}, {s}"


# -- checks shared by every format
def _check_positions(pos: np.ndarray, kind: str, max_vertices: int | None) -> np.ndarray:
    pos = np.asarray(pos, dtype=np.float64).reshape(-1, 3)
    if pos.shape[0] == 0:
        raise MeshError(f"the {kind} file has no vertices")
    if max_vertices is not None and pos.shape[0] > max_vertices:
        raise TooManyPoints(kind, pos.shape[0], max_vertices)
    bad = ~np.isfinite(pos).all(axis=1)
    if bad.any():
        raise MeshError(
            f"the {kind} file has non-finite vertex coordinates (NaN or Inf) at index "
            f"{int(np.argmax(bad))}"
        )
    far = (np.abs(pos) > MAX_COORD).any(axis=1)
    if far.any():
        raise MeshError(
            f"the {kind} file has a vertex coordinate beyond |x| <= {MAX_COORD:g} at index "
            f"{int(np.argmax(far))}"
        )
    return pos


def _check_attribute(values: Any, n: int, what: str, where: str) -> np.ndarray:
    """(n,) float64 values of a radius or strength attribute; MeshError naming ``where``."""
    arr = np.asarray(values)
    if arr.dtype.kind not in "fiu" or arr.dtype.fields is not None:
        raise MeshError(f"{where} must hold real numbers, not {arr.dtype}")
    if arr.ndim == 2 and arr.shape[1] == 1:
        arr = arr[:, 0]
    if arr.shape != (n,):
        raise MeshError(
            f"{where} has shape {arr.shape}; one {what} per vertex, shape ({n},), is needed"
        )
    arr = arr.astype(np.float64)
    bad = ~np.isfinite(arr)
    if bad.any():
        i = int(np.argmax(bad))
        raise MeshError(f"{where} has a non-finite {what} ({arr[i]}) at index {i}")
    if what == "radius":
        for mask, problem in (
            (arr < 0, "a negative radius"),
            (arr == 0, "a radius of 0"),
            (arr < MIN_RADIUS, f"a radius below {MIN_RADIUS:g}"),
            (arr > MAX_RADIUS, f"a radius above {MAX_RADIUS:g}"),
        ):
            if mask.any():
                i = int(np.argmax(mask))
                raise MeshError(
                    f"{where} has {problem} ({arr[i]:g}) at index {i}; radii must satisfy "
                    f"{MIN_RADIUS:g} <= R <= {MAX_RADIUS:g}"
                )
    else:
        big = np.abs(arr) > MAX_STRENGTH
        if big.any():
            i = int(np.argmax(big))
            raise MeshError(
                f"{where} has a strength beyond |s| <= {MAX_STRENGTH:g} ({arr[i]:g}) at index {i}"
            )
    return arr


def _pick(names: dict[str, str], wanted: tuple[str, ...]) -> str | None:
    """The first of ``wanted`` among ``names`` (lower-cased name -> real name)."""
    for w in wanted:
        if w in names:
            return names[w]
    return None


def _by_lower(real: Iterable[Any]) -> dict[str, Any]:
    """Lower-cased name -> the first real name that lowers to it (for :func:`_pick`)."""
    names: dict[str, Any] = {}
    for name in real:
        names.setdefault(str(name).lower(), name)
    return names


# -- OBJ and PLY
def _load_mesh(data: bytes, ft: str, max_vertices: int | None) -> Points:
    import trimesh

    kind = ft.upper()
    try:
        # OBJ: maintain_order keeps vertices no face references (faces are ignored, FIELD.md),
        # skip_materials never follows an mtllib reference
        extra: dict[str, Any] = (
            {"maintain_order": True, "skip_materials": True} if ft == "obj" else {}
        )
        loaded = trimesh.load(io.BytesIO(data), file_type=ft, process=False, **extra)
    except Exception as exc:  # trimesh raises many types for malformed input
        raise MeshError(f"could not parse the {kind} file: {type(exc).__name__}") from None
    if isinstance(loaded, trimesh.Scene):
        parts = [np.asarray(g.vertices) for g in loaded.geometry.values() if hasattr(g, "vertices")]
        verts = np.concatenate(parts) if parts else np.zeros((0, 3))
    else:
        verts = np.asarray(getattr(loaded, "vertices", np.zeros((0, 3))))
    pos = _check_positions(verts, kind, max_vertices)
    if ft != "ply":
        return Points(pos)
    raw = getattr(loaded, "metadata", {}).get("_ply_raw") or {}
    element = raw.get("vertex") or {}
    props = element.get("properties") or {}
    table = element.get("data")
    if table is None or not props:
        return Points(pos)
    names = _by_lower(props)
    found: dict[str, tuple[np.ndarray, str]] = {}
    for what, wanted in (("radius", RADIUS_NAMES), ("strength", STRENGTH_NAMES)):
        name = _pick(names, wanted)
        if name is None:
            continue
        where = f"the PLY file's vertex property {name!r}"
        if isinstance(props[name], str) and props[name].startswith("list"):
            raise MeshError(f"{where} is a list property; one number per vertex is needed")
        try:
            column = table[name]
        except (KeyError, ValueError, IndexError):
            raise MeshError(f"{where} could not be read") from None
        found[what] = (_check_attribute(column, pos.shape[0], what, where), repr(name))
    return Points(
        pos,
        radius=found["radius"][0] if "radius" in found else None,
        strength=found["strength"][0] if "strength" in found else None,
        radius_from=found["radius"][1] if "radius" in found else None,
        strength_from=found["strength"][1] if "strength" in found else None,
    )


# -- NPY and NPZ
def _npy_header(fp: Any, where: str) -> tuple[tuple[int, ...], np.dtype]:
    """Shape and dtype from an .npy stream's header, leaving fp after it."""
    try:
        major, _ = np.lib.format.read_magic(fp)
        reader = (
            np.lib.format.read_array_header_1_0 if major == 1
            else np.lib.format.read_array_header_2_0
        )
        shape, _, dtype = reader(fp)
    except Exception:  # ValueError, SyntaxError, EOFError ... from a malformed header
        raise MeshError(f"{where} is not a readable .npy array (bad header)") from None
    if dtype.hasobject or dtype.kind not in "fiu" or dtype.fields is not None or dtype.shape:
        raise MeshError(f"{where} must hold real numbers (float or integer), not {dtype}")
    return tuple(int(s) for s in shape), dtype


def _npy_data(open_fp: Any, where: str) -> np.ndarray:
    try:
        with open_fp() as fp:
            return np.lib.format.read_array(fp, allow_pickle=False)
    except Exception:  # truncated data, a bad zip member (CRC) ...
        raise MeshError(f"{where} could not be read (truncated or corrupt data)") from None


def _npy_table(shape: tuple[int, ...], where: str, kind: str, max_vertices: int | None) -> None:
    if len(shape) != 2 or shape[1] not in _NPY_COLUMNS:
        raise MeshError(
            f"{where} has shape {shape}; it must be (N, 3) positions, (N, 4) with a radius "
            "column or (N, 5) with radius and strength columns"
        )
    if shape[0] == 0:
        raise MeshError(f"{where} has no points")
    if max_vertices is not None and shape[0] > max_vertices:
        raise TooManyPoints(kind, shape[0], max_vertices)


def _table_points(arr: np.ndarray, kind: str, max_vertices: int | None) -> Points:
    pos = _check_positions(arr[:, :3], kind, max_vertices)
    n = pos.shape[0]
    radius = strength = None
    if arr.shape[1] >= 4:
        radius = _check_attribute(arr[:, 3], n, "radius", f"the {kind} file's radius column (4th)")
    if arr.shape[1] == 5:
        strength = _check_attribute(
            arr[:, 4], n, "strength", f"the {kind} file's strength column (5th)"
        )
    return Points(
        pos,
        radius=radius,
        strength=strength,
        radius_from="column 4" if radius is not None else None,
        strength_from="column 5" if strength is not None else None,
    )


def _load_npy(data: bytes, max_vertices: int | None) -> Points:
    where = "the NPY file"
    shape, _ = _npy_header(io.BytesIO(data), where)
    _npy_table(shape, where, "NPY", max_vertices)
    arr = _npy_data(lambda: io.BytesIO(data), where)
    return _table_points(arr, "NPY", max_vertices)


def _load_npz(data: bytes, max_vertices: int | None) -> Points:
    try:
        zf = zipfile.ZipFile(io.BytesIO(data))
        members = {i.filename[:-4]: i for i in zf.infolist() if i.filename.endswith(".npy")}
    except (zipfile.BadZipFile, ValueError, OSError, EOFError):
        raise MeshError("the NPZ file is not a readable zip archive") from None
    if not members:
        raise MeshError("the NPZ file holds no arrays")

    def header(key: str) -> tuple[tuple[int, ...], np.dtype]:
        try:
            with zf.open(members[key]) as fp:
                return _npy_header(fp, f"the NPZ array {key!r}")
        except MeshError:
            raise
        except Exception:
            raise MeshError(f"the NPZ array {key!r} could not be read") from None

    def read(key: str) -> np.ndarray:
        return _npy_data(lambda: zf.open(members[key]), f"the NPZ array {key!r}")

    pos_key = next((k for k in POSITION_NAMES if k in members), None)
    if pos_key is None:
        if len(members) != 1:
            raise MeshError(
                "the NPZ file has no position array: name it 'P' or 'positions' (N, 3), "
                f"or store a single (N, 3|4|5) array; it has {', '.join(sorted(members))[:200]}"
            )
        (key,) = members
        where = f"the NPZ array {key!r}"
        shape, _ = header(key)
        _npy_table(shape, where, "NPZ", max_vertices)
        return _table_points(read(key), "NPZ", max_vertices)

    shape, _ = header(pos_key)
    if len(shape) != 2 or shape[1] != 3 or shape[0] == 0:
        raise MeshError(f"the NPZ array {pos_key!r} has shape {shape}; positions must be (N, 3)")
    if max_vertices is not None and shape[0] > max_vertices:
        raise TooManyPoints("NPZ", shape[0], max_vertices)
    n = shape[0]
    names = _by_lower(members)
    found: dict[str, tuple[np.ndarray, str]] = {}
    for what, wanted in (("radius", RADIUS_NAMES), ("strength", STRENGTH_NAMES)):
        picked = _pick(names, wanted)
        if picked is None:
            continue
        key = picked
        where = f"the NPZ array {key!r}"
        ashape, _ = header(key)
        if ashape not in ((n,), (n, 1)):
            raise MeshError(
                f"{where} has shape {ashape}; one {what} per point, shape ({n},), is needed"
            )
        found[what] = (_check_attribute(read(key), n, what, where), repr(key))
    pos = _check_positions(read(pos_key), "NPZ", max_vertices)
    return Points(
        pos,
        radius=found["radius"][0] if "radius" in found else None,
        strength=found["strength"][0] if "strength" in found else None,
        radius_from=found["radius"][1] if "radius" in found else None,
        strength_from=found["strength"][1] if "strength" in found else None,
    )


# -- entry points
def sniff_type(data: bytes) -> str:
    """'npy', 'npz' or 'ply' from the file's magic; anything else is read as 'obj'."""
    if data[:6] == _NPY_MAGIC:
        return "npy"
    if data[:4] in _ZIP_MAGICS:
        return "npz"
    if data[:3] == b"ply":
        return "ply"
    return "obj"


def load_points(data: bytes, file_type: str, *, max_vertices: int | None = None) -> Points:
    """The points of an OBJ, PLY, NPY or NPZ file given as bytes (see the module docstring).

    Raises MeshError for an unknown type, an unparsable file, no points, non-finite or
    out-of-range coordinates or attributes (with the index of the first bad point), or more
    than ``max_vertices`` points (:class:`TooManyPoints`; NPY and NPZ are checked from their
    headers, before their data is read)."""
    ft = file_type.lower().lstrip(".")
    if ft not in MESH_TYPES:
        raise MeshError(f"mesh file type must be one of {', '.join(MESH_TYPES)}, not {ft!r}")
    if ft == "npy":
        return _load_npy(data, max_vertices)
    if ft == "npz":
        return _load_npz(data, max_vertices)
    return _load_mesh(data, ft, max_vertices)


def load_vertices(data: bytes, file_type: str, *, max_vertices: int | None = None) -> np.ndarray:
    """The (N, 3) float64 positions of a file given as bytes (:func:`load_points`)."""
    return load_points(data, file_type, max_vertices=max_vertices).positions


def apply_points(doc: dict[str, Any], points: Points) -> None:
    """Put a file's points into a scene document (a dict, before validation), in place.

    ``mesh.vertices`` becomes the file's positions. For radius and strength each: the file's
    per-point attribute replaces the document's single number (or fills in a missing one); a
    per-point attribute with a per-vertex list in the document raises
    :class:`AttributeConflict` naming both; without the attribute, the document's value stays
    (the scene model then checks a list's length against the file's points)."""
    mesh = doc.setdefault("mesh", {})
    if not isinstance(mesh, dict):
        raise AttributeConflict("mesh must be an object when a mesh file is given", "mesh")
    for what, values, src in (
        ("radius", points.radius, points.radius_from),
        ("strength", points.strength, points.strength_from),
    ):
        if values is not None and isinstance(mesh.get(what), list):
            raise AttributeConflict(
                f"mesh.{what} is a per-vertex list in the document and the mesh file has a "
                f"per-point {what} ({src}); give per-point values in one place only (a single "
                f"number in the document is replaced by the file's values)",
                f"mesh.{what}",
            )
    mesh["vertices"] = points.positions.tolist()
    if points.radius is not None:
        mesh["radius"] = points.radius.tolist()
    if points.strength is not None:
        mesh["strength"] = points.strength.tolist()


def file_type_of(filename: str) -> str:
    """'obj', 'ply', 'npy' or 'npz' from a file name's extension (only the name is used)."""
    ext = filename.rsplit(".", 1)[-1].lower() if "." in filename else ""
    if ext not in MESH_TYPES:
        raise MeshError(f"mesh file name must end in .obj, .ply, .npy or .npz, not {filename!r}")
    return ext
