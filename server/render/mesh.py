"""Base meshes from OBJ and PLY files, read with trimesh (faces, if any, are ignored).

Only the vertex positions are used (FIELD.md section 2). Parsing happens in memory from bytes,
so an uploaded file never touches the file system.
"""

from __future__ import annotations

import io

import numpy as np

#: file types accepted, by the name trimesh knows them under
MESH_TYPES = ("obj", "ply")


class MeshError(ValueError):
    """A mesh file that cannot be used; the message says why."""


def load_vertices(data: bytes, file_type: str, *, max_vertices: int | None = None) -> np.ndarray:
    """The (N, 3) float64 vertex positions of an OBJ or PLY file given as bytes.

    Raises MeshError for an unknown type, an unparsable file, no vertices, non-finite
    coordinates, or more than ``max_vertices`` vertices.
    """
    import trimesh

    ft = file_type.lower().lstrip(".")
    if ft not in MESH_TYPES:
        raise MeshError(f"mesh file type must be one of {', '.join(MESH_TYPES)}, not {ft!r}")
    try:
        # OBJ: maintain_order keeps vertices no face references (faces are ignored, FIELD.md),
        # skip_materials never follows an mtllib reference
        extra = {"maintain_order": True, "skip_materials": True} if ft == "obj" else {}
        loaded = trimesh.load(io.BytesIO(data), file_type=ft, process=False, **extra)
    except Exception as exc:  # trimesh raises many types for malformed input
        raise MeshError(f"could not parse the {ft.upper()} file: {type(exc).__name__}") from None
    if isinstance(loaded, trimesh.Scene):
        parts = [np.asarray(g.vertices) for g in loaded.geometry.values() if hasattr(g, "vertices")]
        verts = np.concatenate(parts) if parts else np.zeros((0, 3))
    else:
        verts = np.asarray(getattr(loaded, "vertices", np.zeros((0, 3))))
    verts = np.asarray(verts, dtype=np.float64).reshape(-1, 3)
    if verts.shape[0] == 0:
        raise MeshError(f"the {ft.upper()} file has no vertices")
    if max_vertices is not None and verts.shape[0] > max_vertices:
        raise MeshError(
            f"the {ft.upper()} file has {verts.shape[0]} vertices; the limit is {max_vertices}"
        )
    if not np.all(np.isfinite(verts)):
        raise MeshError(f"the {ft.upper()} file has non-finite vertex coordinates")
    return verts


def file_type_of(filename: str) -> str:
    """'obj' or 'ply' from a file name's extension (only the name is used, never opened)."""
    ext = filename.rsplit(".", 1)[-1].lower() if "." in filename else ""
    if ext not in MESH_TYPES:
        raise MeshError(f"mesh file name must end in .obj or .ply, not {filename!r}")
    return ext
