"""Request bodies of the render endpoints, read with every size limit enforced while streaming.

Two shapes are accepted:

- ``application/json``: the scene document (at most ``max_scene_bytes``).
- ``multipart/form-data``: a ``scene`` part (the scene document, JSON) and an optional ``mesh``
  part (an OBJ or PLY file whose vertices replace ``mesh.vertices``); the body at most
  ``max_body_bytes``, the scene part ``max_scene_bytes``, the mesh part ``max_mesh_file_bytes``.

Multipart bodies are parsed in memory with python-multipart's streaming parser: no part is
spooled to disk and a client's file name is never used for anything.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any, cast

from fastapi import Request
from python_multipart.exceptions import MultipartParseError
from python_multipart.multipart import MultipartParser, parse_options_header

from .errors import ApiError

_PARTS = ("scene", "mesh")


@dataclass(frozen=True)
class BodyLimits:
    max_body_bytes: int
    max_scene_bytes: int
    max_mesh_file_bytes: int


@dataclass
class SceneUpload:
    """The scene JSON and, when one was uploaded, the mesh file's bytes."""

    scene_json: bytes
    mesh_file: bytes | None = None


def too_large(what: str, field: str | None, limit: int, setting: str) -> ApiError:
    return ApiError(
        413,
        "payload_too_large",
        f"{what} is larger than the limit of {limit} bytes",
        field=field,
        limit=limit,
        setting=setting,
    )


def declared_length(request: Request) -> int | None:
    raw = request.headers.get("content-length")
    if raw is None:
        return None
    try:
        n = int(raw)
    except ValueError:
        raise ApiError(400, "bad_request", "Content-Length is not a number") from None
    if n < 0:
        raise ApiError(400, "bad_request", "Content-Length is negative")
    return n


async def read_scene_upload(request: Request, limits: BodyLimits) -> SceneUpload:
    """The scene (and mesh file) of a render request; 413/415/422 as :class:`ApiError`."""
    media_type, params = parse_options_header(request.headers.get("content-type"))
    declared = declared_length(request)
    if declared is not None and declared > limits.max_body_bytes:
        raise too_large("the request body", "body", limits.max_body_bytes, "max_body_bytes")
    if media_type == b"application/json" or media_type.endswith(b"+json"):
        # a JSON body is the scene document alone: the scene limit is the binding one
        if declared is not None and declared > limits.max_scene_bytes:
            raise too_large("the scene document", "body", limits.max_scene_bytes,
                             "max_scene_bytes")
        return SceneUpload(scene_json=await read_limited_body(request, limits.max_scene_bytes))
    if media_type == b"multipart/form-data":
        boundary = params.get(b"boundary")
        if not boundary:
            raise ApiError(400, "bad_request", "multipart/form-data without a boundary")
        return await _read_multipart(request, boundary, limits)
    shown = media_type.decode("latin-1")[:60] or "none"
    raise ApiError(
        415,
        "unsupported_media_type",
        f"Content-Type {shown!r} is not accepted: send application/json (the scene) or "
        "multipart/form-data (parts 'scene' and 'mesh')",
        field="Content-Type",
    )


async def read_limited_body(
    request: Request,
    limit: int,
    what: str = "the scene document",
    setting: str = "max_scene_bytes",
) -> bytes:
    """The body, read while it streams in; 413 naming ``what`` and ``setting`` as soon as it
    passes ``limit`` bytes (never buffered whole first)."""
    buf = bytearray()
    async for chunk in request.stream():
        buf += chunk
        if len(buf) > limit:
            raise too_large(what, "body", limit, setting)
    return bytes(buf)


class _PartCollector:
    """Callbacks for MultipartParser that keep the two known parts, each under its limit."""

    def __init__(self, limits: BodyLimits) -> None:
        self.limits = limits
        self.parts: dict[str, bytearray] = {}
        self._name: str | None = None
        self._header_field = bytearray()
        self._header_value = bytearray()
        self._disposition: bytes | None = None
        self.error: ApiError | None = None
        self.ended = False

    def callbacks(self) -> dict:
        return {
            "on_part_begin": self._part_begin,
            "on_header_field": lambda d, s, e: self._header_field.extend(d[s:e]),
            "on_header_value": lambda d, s, e: self._header_value.extend(d[s:e]),
            "on_header_end": self._header_end,
            "on_headers_finished": self._headers_finished,
            "on_part_data": self._part_data,
            "on_end": self._end,
        }

    def _end(self) -> None:
        self.ended = True

    def _fail(self, err: ApiError) -> None:
        if self.error is None:
            self.error = err
        raise MultipartParseError(err.body.message)

    def _part_begin(self) -> None:
        self._name = None
        self._disposition = None

    def _header_end(self) -> None:
        if self._header_field.strip().lower() == b"content-disposition":
            self._disposition = bytes(self._header_value)
        self._header_field.clear()
        self._header_value.clear()

    def _headers_finished(self) -> None:
        _, params = parse_options_header(self._disposition)
        name = params.get(b"name", b"").decode("latin-1")
        if name not in _PARTS:
            self._fail(
                ApiError(
                    422,
                    "validation_error",
                    f"unknown multipart part {name[:40]!r}: expected 'scene' and optionally "
                    "'mesh'",
                    field=name[:40] or None,
                )
            )
        if name in self.parts:
            self._fail(ApiError(422, "validation_error", f"part {name!r} given twice", field=name))
        self._name = name
        self.parts[name] = bytearray()

    def _part_data(self, data: bytes, start: int, end: int) -> None:
        assert self._name is not None
        buf = self.parts[self._name]
        buf += data[start:end]
        if self._name == "scene" and len(buf) > self.limits.max_scene_bytes:
            self._fail(
                too_large("the scene part", "scene", self.limits.max_scene_bytes,
                           "max_scene_bytes")
            )
        if self._name == "mesh" and len(buf) > self.limits.max_mesh_file_bytes:
            self._fail(
                too_large("the mesh file", "mesh", self.limits.max_mesh_file_bytes,
                           "max_mesh_file_bytes")
            )


async def _read_multipart(request: Request, boundary: bytes, limits: BodyLimits) -> SceneUpload:
    collector = _PartCollector(limits)
    try:
        parser = MultipartParser(boundary, cast(Any, collector.callbacks()))
    except Exception:
        raise ApiError(400, "bad_request", "the multipart boundary is not acceptable") from None
    total = 0
    try:
        async for chunk in request.stream():
            total += len(chunk)
            if total > limits.max_body_bytes:
                raise too_large("the request body", "body", limits.max_body_bytes,
                                 "max_body_bytes")
            parser.write(chunk)
        parser.finalize()
    except MultipartParseError:
        if collector.error is not None:
            raise collector.error from None
        raise ApiError(400, "bad_request", "the multipart body does not parse") from None
    if not collector.ended:
        raise ApiError(400, "bad_request", "the multipart body ends before its closing boundary")
    if "scene" not in collector.parts:
        raise ApiError(
            422, "validation_error", "the multipart body has no 'scene' part", field="scene"
        )
    mesh = collector.parts.get("mesh")
    return SceneUpload(
        scene_json=bytes(collector.parts["scene"]),
        mesh_file=None if mesh is None else bytes(mesh),
    )
