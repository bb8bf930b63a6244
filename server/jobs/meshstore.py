"""Stored mesh and point files (particle caches), content-addressed by their SHA-256.

``POST /v1/meshes`` keeps a file here once it has been read whole (the same readers as the
render route's multipart mesh); a job frame then names it, ``"mesh": {"file": "<id>"}``
(:mod:`.model`), and the worker that renders the frame reads it back (:func:`resolve_mesh_file`).

The files live under the storage root, not the data directory, because farm workers on other
machines share only the storage root (they render the frames there too)::

    <storage root>/meshes/<id[:2]>/<id>.<format>     the file as it was uploaded
    <storage root>/meshes/<id[:2]>/<id>.points.npz   its points as the upload read them
    <storage root>/meshes/<id[:2]>/<id>.json         what a submission checks: MeshInfo

``<id>`` is the hex SHA-256 of the uploaded bytes, so a client knows it before uploading and
the same file is stored once. Each part is written atomically (a temporary file renamed), the
``.json`` last: a file counts as stored once its ``.json`` is there, and a deletion removes the
``.json`` first. A submission reads only the ``.json`` of each file it names (existence and the
vertex count): a 100-frame job of 100k-point caches loads no points before it renders. The
points are kept as read (positions, and the radius and strength attributes where the file had
them) so that a frame reads them in milliseconds with the NPZ reader, and reads exactly what the
upload validated whatever the format (an OBJ's faces, a PLY's other properties are gone).
"""

from __future__ import annotations

import io
import json
import re
import time
from collections.abc import Sequence
from contextlib import suppress
from dataclasses import asdict, dataclass, replace
from pathlib import Path
from typing import Any

import numpy as np

from ..render.mesh import Points, apply_points, load_points
from .backend import FrameTask, atomic_write

#: the folder under the storage root
MESHES_DIR = "meshes"

#: what a stored file's id looks like: the SHA-256 of its bytes, lower-case hex
MESH_ID = re.compile(r"^[0-9a-f]{64}$")

#: the member of a mesh section that names a stored file
FILE_KEY = "file"


class MeshMissing(FileNotFoundError):
    """No stored file with that id (never uploaded, or deleted). A frame whose file is gone
    fails as a file the server could not read."""

    def __init__(self, mesh_id: str) -> None:
        super().__init__(f"no stored mesh file {mesh_id}")
        self.mesh_id = mesh_id


class MeshInUse(Exception):
    """The file is named by jobs that are not finished (``jobs``: their ids)."""

    def __init__(self, mesh_id: str, jobs: Sequence[str]) -> None:
        super().__init__(f"mesh file {mesh_id} is used by {len(jobs)} unfinished job(s)")
        self.mesh_id = mesh_id
        self.jobs = list(jobs)


@dataclass(frozen=True)
class MeshInfo:
    """What is known of a stored file without reading its points."""

    id: str
    #: 'obj', 'ply', 'npy' or 'npz'
    format: str
    vertices: int
    #: size of the uploaded file
    bytes: int
    #: when it was stored (Unix seconds)
    created: float
    #: whether the file carries a per-point radius / strength (they replace a single number
    #: of the frame's document; a per-vertex list there as well is a conflict)
    radius: bool = False
    strength: bool = False

    @property
    def attributes(self) -> list[str]:
        return [a for a in ("radius", "strength") if getattr(self, a)]


class MeshStore:
    """The stored files under ``root`` (``<storage root>/meshes``); safe from any thread and
    any process sharing the folder (every write is a rename)."""

    def __init__(self, root: Path) -> None:
        self.root = Path(root)

    def _base(self, mesh_id: str) -> Path:
        if not MESH_ID.match(mesh_id):
            raise ValueError(f"not a mesh id: {mesh_id[:80]!r}")
        return self.root / mesh_id[:2] / mesh_id

    def _info_path(self, mesh_id: str) -> Path:
        return self._base(mesh_id).with_suffix(".json")

    def _points_path(self, mesh_id: str) -> Path:
        return self._base(mesh_id).with_suffix(".points.npz")

    def info(self, mesh_id: str) -> MeshInfo | None:
        """The file's record, or None if it is not stored (or ``mesh_id`` is no id)."""
        if not isinstance(mesh_id, str) or not MESH_ID.match(mesh_id):
            return None
        try:
            raw = json.loads(self._info_path(mesh_id).read_text())
            return MeshInfo(**raw)
        except (OSError, ValueError, TypeError):
            return None

    def exists(self, mesh_id: str) -> bool:
        return self.info(mesh_id) is not None

    def list(self) -> list[MeshInfo]:
        """Every stored file, oldest first."""
        out = []
        if self.root.is_dir():
            for path in self.root.glob("??/*.json"):
                found = self.info(path.stem)
                if found is not None:
                    out.append(found)
        return sorted(out, key=lambda m: (m.created, m.id))

    def put(
        self, mesh_id: str, data: bytes, file_format: str, points: Points, now: float | None = None
    ) -> tuple[MeshInfo, bool]:
        """Stores ``data`` (whose SHA-256 is ``mesh_id``) and the ``points`` read from it; the
        record, and whether it is new (False: it was stored already, and is left as it was)."""
        seen = self.info(mesh_id)
        if seen is not None:
            return seen, False
        base = self._base(mesh_id)
        atomic_write(base.with_suffix(f".{file_format}"), data)
        arrays: dict[str, np.ndarray] = {"P": points.positions}
        if points.radius is not None:
            arrays["radius"] = points.radius
        if points.strength is not None:
            arrays["strength"] = points.strength
        buf = io.BytesIO()
        np.savez(buf, **arrays)  # type: ignore[arg-type]
        atomic_write(self._points_path(mesh_id), buf.getvalue())
        info = MeshInfo(
            id=mesh_id,
            format=file_format,
            vertices=points.count,
            bytes=len(data),
            created=time.time() if now is None else now,
            radius=points.radius is not None,
            strength=points.strength is not None,
        )
        atomic_write(self._info_path(mesh_id), json.dumps(asdict(info)).encode())
        return info, True

    def points(self, mesh_id: str) -> Points:
        """The stored file's points, as the upload read them; :class:`MeshMissing` if it is
        not stored."""
        info = self.info(mesh_id)
        if info is None:
            raise MeshMissing(mesh_id)
        try:
            data = self._points_path(mesh_id).read_bytes()
        except FileNotFoundError:
            raise MeshMissing(mesh_id) from None
        return load_points(data, "npz")

    def remove(self, mesh_id: str) -> bool:
        """Removes the file (its record first); False if it was not stored."""
        info = self.info(mesh_id)
        if info is None:
            return False
        base = self._base(mesh_id)
        self._info_path(mesh_id).unlink(missing_ok=True)
        for path in (self._points_path(mesh_id), base.with_suffix(f".{info.format}")):
            path.unlink(missing_ok=True)
        with suppress(OSError):
            base.parent.rmdir()  # only when empty
        return True


def mesh_file_of(scene: Any) -> str | None:
    """The stored file a scene document's mesh names (``mesh.file``), or None."""
    mesh = scene.get("mesh") if isinstance(scene, dict) else None
    ref = mesh.get(FILE_KEY) if isinstance(mesh, dict) else None
    return ref


def resolve_mesh_file(scene: dict[str, Any], storage_root: Path) -> dict[str, Any]:
    """``scene`` with the stored file its mesh names read in: the file's points replace
    ``mesh.vertices`` and its per-point attributes the document's single numbers
    (:func:`~..render.mesh.apply_points`, the render route's rule), and ``file`` is dropped. A
    scene that names no file is returned as it is. :class:`MeshMissing` if the file is gone."""
    ref = mesh_file_of(scene)
    if ref is None:
        return scene
    if not isinstance(ref, str) or not MESH_ID.match(ref):
        raise MeshMissing(str(ref)[:80])
    return with_points(scene, MeshStore(Path(storage_root) / MESHES_DIR).points(ref))


def with_points(scene: dict[str, Any], points: Points) -> dict[str, Any]:
    """``scene``, whose mesh names a stored file, with that file's ``points`` read in (see
    :func:`resolve_mesh_file`)."""
    out = dict(scene)
    out["mesh"] = {k: v for k, v in scene["mesh"].items() if k != FILE_KEY}
    apply_points(out, points)
    return out



def with_mesh_file(task: FrameTask, storage_root: Path) -> FrameTask:
    """``task`` with the stored file its scene names read in (:func:`resolve_mesh_file`): what
    a worker renders, in either mode (farm workers share the storage root)."""
    scene = resolve_mesh_file(task.scene, storage_root)
    return task if scene is task.scene else replace(task, scene=scene)
