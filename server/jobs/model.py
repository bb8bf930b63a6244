"""The job document: a scene, and one JSON merge patch (RFC 7396) per frame.

``{"name", "priority", "scene": SCENE, "frames": [PATCH, ...], "animate": {...}}``. Frame ``k``
(0-based, its index in the expanded list) renders ``merge_patch(SCENE, patch_k)``. ``animate`` is
the generator pipeline tools asked for: ``count`` frames whose values move linearly along
``tracks`` (a JSON pointer into the scene, a ``from`` and a ``to`` value of the same shape).
With both, ``frames`` must have ``count`` entries and each is merged after its track values,
so a hand-written patch wins over the generator.

Every frame's scene is validated at submission (:func:`frame_scenes`): a bad frame raises
:class:`FrameInvalid` naming the frame before anything renders. Nothing here knows HTTP or
OpenCL.
"""

from __future__ import annotations

import copy
import json
import math
import typing
from typing import Any

from pydantic import BaseModel, ConfigDict, Field, ValidationError, field_validator, model_validator
from pydantic_core import PydanticCustomError

from ..render.scene import Scene

#: frames one job may hold (also a service setting, which may only lower it)
MAX_FRAMES = 100_000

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


def _integer_field(parts: list[str]) -> bool:
    """Whether the scene member at ``parts`` is an integer (camera.width, noise.octaves...),
    from the scene model's field types; False for anything else, unknown members included."""
    model: Any = Scene
    for i, part in enumerate(parts):
        info = model.model_fields.get(part) if isinstance(model, type) else None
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
        depth = len(_pointer_parts(path))
        if depth > MAX_POINTER_DEPTH:
            raise PydanticCustomError(
                "pointer_too_deep",
                "the pointer has {depth} tokens; no scene member is that deep (at most "
                "{max_length})",
                {"depth": depth, "max_length": MAX_POINTER_DEPTH},
            )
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

    count: int = Field(ge=1, le=MAX_FRAMES, description="number of frames")
    tracks: list[Track] = Field(default_factory=list, description="the animated values")


class JobDocument(_Model):
    """What POST /v1/jobs takes."""

    name: str = Field(default="job", min_length=1, max_length=200)
    priority: int = Field(
        default=0, ge=-100, le=100, description="higher runs first; ties run in submission order"
    )
    scene: dict[str, Json] = Field(description="the scene every frame starts from")
    frames: list[dict[str, Json]] | None = Field(
        default=None,
        max_length=MAX_FRAMES,
        description="one JSON merge patch (RFC 7396) of the scene per frame; {} renders it as is",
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

    def patches(self) -> list[dict[str, Json]]:
        """Each frame's whole patch: its track values, then its hand-written patch."""
        n = self.frame_count
        out: list[dict[str, Json]] = []
        for k in range(n):
            patch: dict[str, Json] = {}
            if self.animate is not None:
                t = k / (n - 1) if n > 1 else 0.0
                for track in self.animate.tracks:
                    patch = merge_patch(patch, track.patch(t))
            if self.frames is not None:
                patch = _merge_patches(patch, self.frames[k])
            out.append(patch)
        return out

    def frame_documents(self) -> list[dict[str, Json]]:
        """Each frame's scene document (the merge of its patch onto ``scene``)."""
        return [merge_patch(self.scene, p) for p in self.patches()]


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
    """Frame ``frame``'s scene does not validate; ``errors`` is pydantic's list."""

    def __init__(self, frame: int, error: ValidationError) -> None:
        self.frame = frame
        self.error = error
        first = error.errors(include_url=False, include_input=False)[0]
        where = ".".join(str(p) for p in first["loc"])
        super().__init__(f"frame {frame}: {where}: {first['msg']}")


def frame_scenes(doc: JobDocument) -> list[Scene]:
    """Every frame's validated scene, in order; :class:`FrameInvalid` at the first bad one.

    Validation is strict JSON validation, the same as POST /v1/render's, so a frame that
    renders alone renders in a job."""
    scenes = []
    for k, frame_doc in enumerate(doc.frame_documents()):
        try:
            scenes.append(Scene.model_validate_json(json.dumps(frame_doc), strict=True))
        except ValidationError as exc:
            raise FrameInvalid(k, exc) from None
    return scenes
