"""The job document: a scene, and one JSON merge patch (RFC 7396) per frame.

``{"name", "priority", "first_frame", "scene": SCENE, "frames": [PATCH, ...], "animate": {...}}``.
The patch at index ``k`` of the expanded list renders ``merge_patch(SCENE, patch_k)`` as frame
number ``first_frame + k``. ``animate`` is the generator pipeline tools asked for: ``count``
frames whose values move linearly along ``tracks`` (a JSON pointer to a member of the scene
model, a ``from`` and a ``to`` value of the same shape; a pointer to no such member is refused
at the track). With both, ``frames`` must have ``count`` entries and each is merged after its
track values, so a hand-written patch wins over the generator.

Frame numbers. ``first_frame`` (default 0) numbers the frames the way a studio does (1001,
1002, ...): the number is the frame's name everywhere the service shows one (the URL
``/v1/jobs/{id}/frames/{number}``, the job resource, the events, the EXR header's
``isomarch/frame``, the client's ``####``); the index ``k`` appears only where the document
itself is meant, as the dotted path of an error (``frames.<k>.camera.width``; its message says
``frame <number>: ``).

Stored files. A mesh section (the scene's, or a frame's patch of it) may name a file stored
with ``POST /v1/meshes`` instead of listing vertices: ``"mesh": {"file": "<id>", "radius":
0.05}``, ``<id>`` the SHA-256 the upload answered. The file's points replace ``mesh.vertices``
and its per-point radius and strength the section's single numbers (the render route's rule
for a multipart mesh, render.mesh.apply_points); a per-vertex list in the section is checked
against the file's point count. A submission reads only each file's record (:mod:`.meshstore`:
that it exists, its point count and attributes), never its points (but once for a job whose
method is 'auto', when its first such frame names a file: :class:`MethodPin`); the frame's
points are read when it renders, on the worker.

Every frame is validated at submission, one at a time (:class:`FrameChecker`): the scene's
sections (mesh, field, camera, render) are validated once, and a frame re-validates only the
sections its patch changes, so a frame costs the size of its patch, not of the scene (a
20,000-vertex mesh is not copied or re-read per frame when the frames move the camera). A bad
frame raises :class:`FrameInvalid` naming the frame before anything renders; the work of one
submission is bounded (:class:`WorkLimit`). Frames are stored as their patches; a frame's whole
scene is built only when it is dispatched. Nothing here knows HTTP or OpenCL.
"""

from __future__ import annotations

import copy
import hashlib
import json
import math
import typing
from collections import OrderedDict
from collections.abc import Callable, Iterator
from dataclasses import dataclass, replace
from typing import Any

from pydantic import BaseModel, ConfigDict, Field, ValidationError, field_validator, model_validator
from pydantic_core import PydanticCustomError

from ..render import auto
from ..render.mesh import Points
from ..render.prep import prepare_field
from ..render.scene import Integer, Scene
from .meshstore import FILE_KEY, MESH_ID, MeshInfo, with_points

#: frames one job may hold (also a service setting, which may only lower it)
MAX_FRAMES = 100_000

#: the range of first_frame: studio numbering (1001), negative pre-roll allowed
MIN_FIRST_FRAME = -1_000_000
MAX_FIRST_FRAME = 10_000_000

#: the work bound of one submission, in bytes of JSON (also a service setting,
#: max_job_expanded_bytes): every frame's patch once expanded, plus the scene sections that
#: patches change (each re-validated for its frame), plus 24 bytes per vertex for each distinct
#: mesh, field and render settings the grid-cell estimate runs on
MAX_EXPANDED_BYTES = 64 * 1024 * 1024

#: tokens a track's JSON pointer may have. The deepest scene member is 4 deep
#: (/field/noise/offset/0); each token nests the track's patch one level deeper, and the merge
#: and validation of a frame recurse once per level.
MAX_POINTER_DEPTH = 16

Json = Any


def merge_patch(target: Json, patch: Json) -> Json:
    """RFC 7396: ``patch`` applied to ``target`` (neither is modified).

    An object patch merges member by member, ``null`` deletes a member; any other patch
    (array, number, string) replaces the target whole."""
    if not isinstance(patch, dict):
        return copy.deepcopy(patch)
    out = copy.deepcopy(target) if isinstance(target, dict) else {}
    for key, value in patch.items():
        if value is None:
            out.pop(key, None)
        else:
            out[key] = merge_patch(out.get(key), value)
    return out


def _pointer_parts(pointer: str) -> list[str]:
    """RFC 6901 tokens of ``pointer`` ('/camera/position' -> ['camera', 'position'])."""
    if not pointer.startswith("/") or pointer == "/":
        raise ValueError("must be a JSON pointer to a member, such as '/camera/position'")
    return [p.replace("~1", "/").replace("~0", "~") for p in pointer[1:].split("/")]


def _member_problem(parts: list[str]) -> str | None:
    """Why the pointer ``parts`` names no member of the scene model (None: it names one).

    A track's patch sets the member whole, so a pointer must end at a field of one of the
    scene's objects (``/camera/position``, ``/field/noise/offset``), not inside a value."""
    model: Any = Scene
    for i, part in enumerate(parts):
        fields = model.model_fields
        info = fields.get(part)
        if info is None:
            where = "/" + "/".join(parts[:i]) if i else "the scene"
            return f"{where} has no member {part!r} (its members: {', '.join(fields)})"
        if i == len(parts) - 1:
            return None
        options = typing.get_args(info.annotation) or (info.annotation,)
        nested = [t for t in options if isinstance(t, type) and issubclass(t, BaseModel)]
        if not nested:
            member = "/" + "/".join(parts[: i + 1])
            return (
                f"{member} is a value, not an object: a track sets a whole member, such as "
                f"{member} itself"
            )
        model = nested[0]
    return None


def _integer_field(parts: list[str]) -> bool:
    """Whether the scene member at ``parts`` is an integer (camera.width, noise.octaves...),
    from the scene model's field types; False for anything else, unknown members included."""
    model: Any = Scene
    for i, part in enumerate(parts):
        fields = getattr(model, "model_fields", None) if isinstance(model, type) else None
        info = fields.get(part) if isinstance(fields, dict) else None
        if info is None:
            return False
        options = typing.get_args(info.annotation) or (info.annotation,)
        if i == len(parts) - 1:
            return int in options and float not in options
        nested = [t for t in options if isinstance(t, type) and issubclass(t, BaseModel)]
        if not nested:
            return False  # inside a list or tuple: every such member of a scene is a float
        model = nested[0]
    return False


def _finite_numbers(value: Json) -> Json:
    """``value`` if every number in it is a finite float64 (JSON allows 1e400 and huge integers;
    the job document's parser reads NaN and Infinity too); a ``finite_number`` error if not."""
    if isinstance(value, list):
        for item in value:
            _finite_numbers(item)
    elif isinstance(value, float) and not math.isfinite(value):
        raise PydanticCustomError("finite_number", "Input should be a finite number")
    elif isinstance(value, int) and not isinstance(value, bool):
        try:
            float(value)
        except OverflowError:
            raise PydanticCustomError(
                "finite_number", "Input should be a finite number (this integer overflows a float)"
            ) from None
    return value


def _between(a: float, b: float, t: float) -> float:
    """a + (b - a) t for t in [0, 1], finite for any finite ends: b - a overflows for ends of
    opposite sign past half the float range, and rounding may step just outside [a, b]."""
    v = a + (b - a) * t
    if not math.isfinite(v):
        v = a * (1.0 - t) + b * t
    return min(max(v, min(a, b)), max(a, b))


def _lerp(a: Json, b: Json, t: float, where: str, integer: bool = False) -> Json:
    if isinstance(a, bool) or isinstance(b, bool):
        raise ValueError(f"{where}: 'from' and 'to' must be numbers or arrays of numbers")
    if isinstance(a, (int, float)) and isinstance(b, (int, float)):
        v = _between(float(a), float(b), t)
        # An integer member (camera.width, octaves) gets integers, rounded half up; any other
        # gets floats, whether its ends were written 1 or 1.0 (JSON does not tell them apart).
        return math.floor(v + 0.5) if integer else float(v)
    if isinstance(a, list) and isinstance(b, list) and len(a) == len(b):
        return [_lerp(x, y, t, where, integer) for x, y in zip(a, b)]
    raise ValueError(f"{where}: 'from' and 'to' must have the same shape")


class _Model(BaseModel):
    model_config = ConfigDict(extra="forbid")


class Track(_Model):
    """One animated value: ``path`` moves linearly from ``from`` (first frame) to ``to`` (last)."""

    path: str = Field(description="JSON pointer into the scene, e.g. /camera/position")
    from_: Json = Field(alias="from", description="value at the first frame")
    to: Json = Field(description="value at the last frame")

    model_config = ConfigDict(extra="forbid", populate_by_name=True)

    @field_validator("path")
    @classmethod
    def _pointer(cls, path: str) -> str:
        parts = _pointer_parts(path)
        depth = len(parts)
        if depth > MAX_POINTER_DEPTH:
            raise PydanticCustomError(
                "pointer_too_deep",
                "the pointer has {depth} tokens; no scene member is that deep (at most "
                "{max_length})",
                {"depth": depth, "max_length": MAX_POINTER_DEPTH},
            )
        problem = _member_problem(parts)
        if problem is not None:
            # said here, at the track, rather than at the first frame the patch breaks
            raise PydanticCustomError("unknown_member", "{problem}", {"problem": problem})
        return path

    @field_validator("from_", "to")
    @classmethod
    def _finite(cls, value: Json) -> Json:
        return _finite_numbers(value)

    @model_validator(mode="after")
    def _shapes(self) -> Track:
        _lerp(self.from_, self.to, 0.0, self.path)
        return self

    def patch(self, t: float) -> dict[str, Json]:
        """The merge patch that sets ``path`` to its value at ``t`` in [0, 1]."""
        parts = _pointer_parts(self.path)
        value: Json = _lerp(self.from_, self.to, t, self.path, _integer_field(parts))
        for key in reversed(parts):
            value = {key: value}
        return value


class Animate(_Model):
    """``count`` frames with values interpolated along ``tracks``."""

    count: Integer = Field(
        ge=1,
        le=MAX_FRAMES,
        description="number of frames (at most the service's max_job_frames); each frame's "
        "track values count against max_job_expanded_bytes",
    )
    tracks: list[Track] = Field(default_factory=list, description="the animated values")


class JobDocument(_Model):
    """What POST /v1/jobs takes: a scene and one merge patch of it per frame.

    Limits: the body is at most max_body_bytes; at most max_job_frames frames (a service
    setting, 10,000 by default, never more than 100,000); and the work of checking the frames
    is bounded. The scene is validated once and each frame's patch against it: every frame's
    patch (animate tracks expanded), each scene section (mesh, field, camera, render) a patch
    changes, validated again for its frame, and 24 bytes per mesh vertex for each distinct
    mesh, field and render settings of the frames (their grid-cell estimate) count, in bytes
    of JSON, against max_job_expanded_bytes (64 MiB by default); past it the job is refused
    with a 422 limit_exceeded naming that setting. Moving the camera costs a few hundred bytes
    a frame; a frame that replaces the vertices costs the mesh, a frame that names a stored
    file (``"mesh": {"file": "<id>"}``) a few hundred bytes whatever the file holds. Only the
    patches are stored, each frame's scene is built when it is rendered.

    ``first_frame`` numbers the frames: the patch at index k is frame number first_frame + k
    in every URL, resource, event and EXR header of the job (see the module docstring)."""

    name: str = Field(default="job", min_length=1, max_length=200)
    priority: Integer = Field(
        default=0, ge=-100, le=100, description="higher runs first; ties run in submission order"
    )
    first_frame: Integer = Field(
        default=0,
        ge=MIN_FIRST_FRAME,
        le=MAX_FIRST_FRAME,
        description="the number of the first frame (studios start at 1001): frame k of the "
        "document is number first_frame + k, in the frame URLs "
        "(/v1/jobs/{id}/frames/{number}), the job's frames, the events and the EXR header; "
        "errors still name the document's path (frames.<k>...)",
    )
    scene: dict[str, Json] = Field(description="the scene every frame starts from")
    frames: list[dict[str, Json]] | None = Field(
        default=None,
        max_length=MAX_FRAMES,
        description="one JSON merge patch (RFC 7396) of the scene per frame; {} renders it as "
        "is (at most max_job_frames of them; each counts against max_job_expanded_bytes). A "
        "mesh section (here or in the scene) may name a stored file instead of vertices, "
        '{"mesh": {"file": "<id>"}} with the id POST /v1/meshes gave: its points replace '
        "mesh.vertices, its per-point radius and strength the single numbers; an id that is "
        "not stored is a 422 at frames.<k>.mesh.file",
    )
    animate: Animate | None = None

    @model_validator(mode="after")
    def _some_frames(self) -> JobDocument:
        if self.frames is None and self.animate is None:
            raise ValueError("give 'frames' (a list of patches) or 'animate' (a frame generator)")
        if self.frames is not None and not self.frames:
            raise ValueError("frames: a job needs at least one frame")
        if (
            self.frames is not None
            and self.animate is not None
            and len(self.frames) != self.animate.count
        ):
            raise ValueError(
                f"frames has {len(self.frames)} patches but animate.count is {self.animate.count}"
            )
        return self

    @property
    def frame_count(self) -> int:
        return len(self.frames) if self.frames is not None else self.animate.count  # type: ignore[union-attr]

    def iter_patches(self) -> Iterator[dict[str, Json]]:
        """Each frame's whole patch, one at a time: its track values, then its hand-written
        patch."""
        n = self.frame_count
        for k in range(n):
            patch: dict[str, Json] = {}
            if self.animate is not None:
                t = k / (n - 1) if n > 1 else 0.0
                for track in self.animate.tracks:
                    patch = merge_patch(patch, track.patch(t))
            if self.frames is not None:
                patch = _merge_patches(patch, self.frames[k])
            yield patch

    def patches(self) -> list[dict[str, Json]]:
        """Every frame's whole patch (:meth:`iter_patches`, as a list)."""
        return list(self.iter_patches())

    def frame_documents(self) -> list[dict[str, Json]]:
        """Each frame's whole scene document (the merge of its patch onto ``scene``). This
        copies the scene once per frame: for tests and tools; the service never calls it."""
        return [merge_patch(self.scene, p) for p in self.iter_patches()]


def _merge_patches(first: dict[str, Json], second: dict[str, Json]) -> dict[str, Json]:
    """One patch with the effect of ``first`` then ``second`` (a null in ``second`` survives,
    so that it still deletes the member from the scene)."""
    out = copy.deepcopy(first)
    for key, value in second.items():
        if isinstance(value, dict) and isinstance(out.get(key), dict):
            out[key] = _merge_patches(out[key], value)
        else:
            out[key] = copy.deepcopy(value)
    return out


class FrameInvalid(ValueError):
    """The scene of the frame at index ``frame`` (number ``number``) does not validate;
    ``error`` is pydantic's."""

    def __init__(self, frame: int, error: ValidationError, number: int | None = None) -> None:
        self.frame = frame
        self.number = frame if number is None else number
        self.error = error
        first = error.errors(include_url=False, include_input=False)[0]
        where = ".".join(str(p) for p in first["loc"])
        super().__init__(f"frame {self.number}: {where}: {first['msg']}")


class FrameFileInvalid(ValueError):
    """The stored file the frame at index ``frame`` names cannot be used: not an id, not
    stored, or at odds with the section's per-vertex lists. ``field`` is the document path of
    the member at fault (``frames.<k>.mesh.file``, or ``scene.mesh.file`` when the scene names
    it); ``mesh_id`` the file's id where there is one."""

    def __init__(
        self, frame: int, number: int, field: str, message: str, mesh_id: str | None = None
    ) -> None:
        self.frame = frame
        self.number = number
        self.field = field
        self.message = message
        self.mesh_id = mesh_id
        super().__init__(f"frame {number}: {field}: {message}")


class WorkLimit(ValueError):
    """Checking the job's frames would take more than ``limit`` bytes of work (see
    :data:`MAX_EXPANDED_BYTES`); ``frame`` is the frame at which the budget ran out."""

    def __init__(self, frame: int, spent: int, limit: int) -> None:
        self.frame = frame
        self.spent = spent
        self.limit = limit
        super().__init__(
            f"checking the job's frames takes more than {limit} bytes of work (at frame "
            f"{frame}): the frames' patches, the scene sections they change and a grid "
            "estimate per distinct mesh count against it"
        )


@dataclass(frozen=True)
class CheckedFrame:
    """One validated frame of a job."""

    frame: int
    #: the frame's whole patch of the job's scene, as compact JSON (what the job store keeps)
    patch: str
    #: the frame's validated scene; the sections its patch leaves alone are the very objects of
    #: the job's scene (nothing is copied per frame), so keep it no longer than needed
    scene: Scene
    #: which mesh, field and render settings the frame has ('base' for the job scene's own):
    #: frames with the same key have the same grid-cell estimate
    cost_key: tuple[str, str, str]
    #: the stored file the frame's mesh names, if any: then ``scene.mesh`` is a one-vertex
    #: stand-in (the section's other members checked), and the file's record says how many
    #: points the frame has
    file: MeshInfo | None = None
    #: the frame's number (first_frame + its index)
    number: int = -1


#: the scene's sections, each validated on its own (Scene has no validator across them)
_SECTIONS: dict[str, type[BaseModel]] = {
    name: typing.cast(type[BaseModel], info.annotation) for name, info in Scene.model_fields.items()
}
_DEFAULTS: dict[str, Any] = {
    name: info.default for name, info in Scene.model_fields.items() if not info.is_required()
}
_BAD: Any = object()  # a section that does not validate: the frame's error comes from a full check
_FILE: Any = object()  # the scene's mesh names a stored file: each frame checks it (cheaply)
#: validated sections kept for frames that repeat one (texts longer than this are not kept)
_CACHE_ENTRIES = 64
_CACHE_TEXT = 64 * 1024


def _overlay(target: Json, patch: Json) -> Json:
    """:func:`merge_patch`, sharing every member the patch leaves alone with ``target`` (the
    result is only read, never changed: nothing is copied but the path the patch takes)."""
    if not isinstance(patch, dict):
        return patch
    out = dict(target) if isinstance(target, dict) else {}
    for key, value in patch.items():
        if value is None:
            out.pop(key, None)
        else:
            out[key] = _overlay(out.get(key), value)
    return out


def _digest(text: str) -> str:
    return hashlib.blake2b(text.encode("utf-8", "surrogatepass"), digest_size=16).hexdigest()


class FrameChecker:
    """Validates a job's frames against its scene, one frame at a time.

    The scene's sections (mesh, field, camera, render) are validated once; a frame validates
    only the sections its patch changes, merged onto the scene's (strict JSON validation, the
    same as POST /v1/render's, so a frame that renders alone renders in a job, and the same
    verdict as validating the frame's whole scene: a frame that fails is validated whole, for
    the error of the whole scene). A patch that changes the mesh's radius or strength but not
    its vertices does not re-read the vertices. :meth:`charge` counts the work against
    ``budget`` (:class:`WorkLimit` past it).

    A mesh section that names a stored file (``mesh.file``) is checked against the file's
    record from ``files`` (an id -> :class:`~.meshstore.MeshInfo` or None lookup; without it
    every such frame is refused): the file must be stored, a per-vertex list must have one
    value per point of the file, and the section's other members are validated with a
    one-vertex stand-in for the points (:class:`FrameFileInvalid` for a file at fault). No
    file's points are read. ``first_frame`` numbers the frames in the errors' messages."""

    def __init__(
        self,
        scene: dict[str, Json],
        *,
        budget: int = MAX_EXPANDED_BYTES,
        files: Callable[[str], MeshInfo | None] | None = None,
        first_frame: int = 0,
    ) -> None:
        self.scene = scene
        self.budget = budget
        self.spent = 0
        self.files = files
        self.first_frame = first_frame
        self._extra = set(scene) - set(_SECTIONS)
        self._base: dict[str, Any] = {}
        for name, model in _SECTIONS.items():
            if name == "mesh" and isinstance(scene.get("mesh"), dict) and FILE_KEY in scene["mesh"]:
                self._base[name] = _FILE
            elif name in scene:
                try:
                    self._base[name] = model.model_validate_json(
                        json.dumps(scene[name]), strict=True
                    )
                except ValidationError:
                    self._base[name] = _BAD
            else:
                self._base[name] = _DEFAULTS.get(name, _BAD)
        self._cache: OrderedDict[tuple[str, str], Any] = OrderedDict()

    def charge(self, nbytes: int, frame: int) -> None:
        """Counts ``nbytes`` of work for ``frame``; :class:`WorkLimit` once over the budget."""
        self.spent += nbytes
        if self.spent > self.budget:
            raise WorkLimit(frame, self.spent, self.budget)

    def check(self, k: int, patch: dict[str, Json]) -> CheckedFrame:
        """Frame ``k`` of patch ``patch``: :class:`FrameInvalid` if its scene does not
        validate, :class:`FrameFileInvalid` if the stored file it names cannot be used."""
        text = json.dumps(patch, separators=(",", ":"))
        self.charge(len(text), k)
        deleted = {key for key, value in patch.items() if value is None}
        unknown = {key for key in patch if key not in _SECTIONS and key not in deleted}
        if unknown or self._extra - deleted:
            return self._whole(k, patch, text)
        sections: dict[str, Any] = {}
        keys: dict[str, str] = {}
        file: MeshInfo | None = None
        for name in _SECTIONS:
            if name in patch or self._base[name] is _FILE:
                value, key, info = self._section(k, name, patch.get(name, {}))
                file = file or info
            else:
                value, key = self._base[name], "base"
            if value is _BAD:
                return self._whole(k, patch, text)
            sections[name] = value
            keys[name] = key
        scene = Scene.model_construct(**sections)
        return CheckedFrame(
            k,
            text,
            scene,
            (keys["mesh"], keys["field"], keys["render"]),
            file,
            self.first_frame + k,
        )

    def _file_stub(
        self, k: int, merged: dict[str, Json], change: Json
    ) -> tuple[dict[str, Json], MeshInfo]:
        """The stand-in of a mesh section that names a stored file: the section without the
        file and its vertices, one vertex (or one per point, where a per-vertex list must be
        checked), and a valid number for each attribute the file carries (the file's values,
        checked at upload, replace it when the frame renders)."""
        number = self.first_frame + k
        given = change if isinstance(change, dict) else {}

        def where(member: str) -> str:
            return f"frames.{k}.mesh.{member}" if member in given else f"scene.mesh.{member}"

        ref = merged.get(FILE_KEY)
        if not isinstance(ref, str) or not MESH_ID.match(ref):
            raise FrameFileInvalid(
                k,
                number,
                where(FILE_KEY),
                "mesh.file must name a stored file by its id: the SHA-256 (64 lower-case hex "
                "digits) that POST /v1/meshes answered",
            )
        info = self.files(ref) if self.files is not None else None
        if info is None:
            raise FrameFileInvalid(
                k,
                number,
                where(FILE_KEY),
                f"no stored mesh file {ref}: upload it first with POST /v1/meshes (HEAD "
                "/v1/meshes/{id} says whether the service has it)",
                ref,
            )
        stub = {key: v for key, v in merged.items() if key not in (FILE_KEY, "vertices")}
        n = 1
        for attr in ("radius", "strength"):
            value = stub.get(attr)
            if isinstance(value, list):
                if getattr(info, attr):
                    raise FrameFileInvalid(
                        k,
                        number,
                        where(attr),
                        f"mesh.{attr} is a per-vertex list and the stored file {ref} has a "
                        f"per-point {attr}; give per-point values in one place only (a single "
                        "number is replaced by the file's values)",
                        ref,
                    )
                if len(value) != info.vertices:
                    raise FrameFileInvalid(
                        k,
                        number,
                        where(attr),
                        f"mesh.{attr} has {len(value)} values but the stored file {ref} has "
                        f"{info.vertices} points; give one number or one per point",
                        ref,
                    )
                n = info.vertices
            elif getattr(info, attr):
                stub[attr] = 1.0
        stub["vertices"] = [[0.0, 0.0, 0.0]] * n
        return stub, info

    def _section(self, k: int, name: str, change: Json) -> tuple[Any, str, MeshInfo | None]:
        if change is None:  # the patch deletes the section
            return _DEFAULTS.get(name, _BAD), "default", None
        base = self._base[name]
        merged = _overlay(self.scene.get(name), change)
        info: MeshInfo | None = None
        prefix = ""
        if name == "mesh" and isinstance(merged, dict) and FILE_KEY in merged:
            merged, info = self._file_stub(k, merged, change)
            prefix = f"file:{info.id}:"
        stub = (
            info is None
            and name == "mesh"
            and base is not _BAD
            and base is not _FILE
            and isinstance(change, dict)
            and "vertices" not in change
            and isinstance(merged, dict)
            and not isinstance(merged.get("radius"), list)
            and not isinstance(merged.get("strength"), list)
        )
        if stub:
            # the vertices are the scene's, already valid: check the rest with one of them
            merged = {**merged, "vertices": [list(base.vertices[0])]}
        text = json.dumps(merged)
        self.charge(len(text), k)
        digest = ("stub:" if stub else "") + _digest(text)
        key = prefix + digest
        cached = self._cache.get((name, digest))
        if cached is not None:
            self._cache.move_to_end((name, digest))
            return cached, key, info
        try:
            value = _SECTIONS[name].model_validate_json(text, strict=True)
        except ValidationError:
            return _BAD, key, info
        if stub:
            pts: Any = value
            value = base.model_copy(update={"radius": pts.radius, "strength": pts.strength})
        if len(text) <= _CACHE_TEXT:
            self._cache[(name, digest)] = value
            while len(self._cache) > _CACHE_ENTRIES:
                self._cache.popitem(last=False)
        return value, key, info

    def _whole(self, k: int, patch: dict[str, Json], text: str) -> CheckedFrame:
        """The frame's whole scene, validated whole (a frame found bad: its error)."""
        merged = merge_patch(self.scene, patch)
        info: MeshInfo | None = None
        mesh = merged.get("mesh")
        if isinstance(mesh, dict) and FILE_KEY in mesh:
            merged["mesh"], info = self._file_stub(k, mesh, patch.get("mesh"))
        doc = json.dumps(merged)
        self.charge(len(doc), k)
        try:
            scene = Scene.model_validate_json(doc, strict=True)
        except ValidationError as exc:
            raise FrameInvalid(k, exc, self.first_frame + k) from None
        key = "whole:" + _digest(doc)
        return CheckedFrame(k, text, scene, (key, key, key), info, self.first_frame + k)


def check_frames(
    doc: JobDocument,
    *,
    budget: int = MAX_EXPANDED_BYTES,
    files: Callable[[str], MeshInfo | None] | None = None,
) -> Iterator[CheckedFrame]:
    """Every frame of ``doc``, validated, in order (:class:`FrameChecker`, stored files looked
    up in ``files``); raises :class:`FrameInvalid` or :class:`FrameFileInvalid` at the first
    bad one, :class:`WorkLimit` when the work runs over ``budget``. A generator: one frame's
    patch and scene at a time."""
    checker = FrameChecker(doc.scene, budget=budget, files=files, first_frame=doc.first_frame)
    for k, patch in enumerate(doc.iter_patches()):
        yield checker.check(k, patch)


class MethodPin:
    """A job's ``render.method: "auto"``, resolved once and run by every frame that says it.

    The first frame whose scene says 'auto' is resolved as a single render would resolve it
    (render/auto.py ``choose`` on the frame's whole scene: for a stored file, its points are
    read in, the one read of a file's points a submission makes). Every frame that says
    'auto' then runs that method, written into its stored patch (:meth:`apply`), so an
    animation never switches methods between frames (the grid and segment tracing agree to
    their tolerances, not bit for bit), each frame's limits are checked against what it runs,
    and the job says what it runs and why (:attr:`reason`). ``points`` reads a stored file's
    points (MeshStore.points)."""

    def __init__(
        self, scene: dict[str, Json], points: Callable[[str], Points] | None = None
    ) -> None:
        self.scene = scene
        self.points = points
        self.choice: auto.Choice | None = None

    @property
    def reason(self) -> str | None:
        """What the job's 'auto' runs and why (None when no frame says 'auto')."""
        return None if self.choice is None else self.choice.reason

    def apply(self, checked: CheckedFrame) -> CheckedFrame:
        """``checked``, its scene and patch running the job's method where it says 'auto'.
        :class:`~..render.prep.UnrenderableScene` from the first such frame's field,
        :class:`~.meshstore.MeshMissing` if its stored file is gone."""
        scene = checked.scene
        if scene.render.method != "auto":
            return checked
        if self.choice is None:
            self.choice = self._choose(checked)
        method = self.choice.method
        patch = merge_patch(json.loads(checked.patch), {"render": {"method": method}})
        return replace(
            checked, patch=json.dumps(patch, separators=(",", ":")), scene=scene.with_method(method)
        )

    def _choose(self, checked: CheckedFrame) -> auto.Choice:
        scene = checked.scene
        if checked.file is not None:
            if self.points is None:
                raise ValueError("a frame names a stored file and no store was given")
            doc = merge_patch(self.scene, json.loads(checked.patch))
            assert isinstance(doc, dict)
            scene = Scene.model_validate(with_points(doc, self.points(checked.file.id)))
        return auto.choose(scene, prepare_field(scene))


def frame_scenes(doc: JobDocument) -> list[Scene]:
    """Every frame's validated scene, in order; :class:`FrameInvalid` at the first bad one."""
    return [f.scene for f in check_frames(doc)]
