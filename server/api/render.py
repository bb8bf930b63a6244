"""The render resource: ``POST /v1/render`` (a frame) and ``POST /v1/render/check`` (its cost).

Both take the same body and refuse the same scenes (the gates of api/admission.py), so a client
can ask check first and know that the render will be accepted. A render then waits in the
scheduler's interactive lane (render/scheduler.py), ahead of any job frame. The
render route answers an OpenEXR file or, when Accept ranks image/png higher, a PNG preview of
the beauty (render.preview); its Accept (406) and ``size`` (422) are checked once the body is
read, before the queue. :func:`negotiate_image`, :func:`preview_size` and
:func:`not_acceptable` are for any route that serves frames.
"""

from __future__ import annotations

import asyncio
import contextlib
import hashlib
import json
import logging
import time
from collections.abc import Awaitable
from typing import Any, TypeVar

from fastapi import APIRouter, Request, Response

from ..render.preview import MAX_SIZE, MIN_SIZE, PNG_MEDIA_TYPE, png_preview
from ..render.scene import Channel, Scene
from ..render.scheduler import Deadline, QueueFull, RendererLike, RenderTimedOut
from .admission import admit, body_limits, queue_full_error
from .deps import ServiceDep
from .errors import ApiError
from .schemas import (
    INTERNAL_ERROR_DOC,
    UNAUTHORIZED_DOC,
    Limits,
    RenderCheck,
    error_doc,
    header_doc,
)
from .security import Authorized
from .uploads import read_scene_upload

log = logging.getLogger("isomarch.server.api")
T = TypeVar("T")

router = APIRouter(prefix="/v1", tags=["render"], dependencies=[Authorized])

EXR_MEDIA_TYPE = "image/x-exr"

#: frame.stats keys written as their own response headers (all of them are also in
#: X-Isomarch-Stats, as one JSON object).
STAT_HEADERS = {
    "device": "X-Isomarch-Device",
    "method": "X-Isomarch-Method",
    "prep_s": "X-Isomarch-Prep-Seconds",
    "render_s": "X-Isomarch-Render-Seconds",
    "total_s": "X-Isomarch-Total-Seconds",
    "corners_evaluated": "X-Isomarch-Corners-Evaluated",
    "corners_dense": "X-Isomarch-Corners-Dense",
    "bricks_kept": "X-Isomarch-Bricks-Kept",
    "kernel_spec": "X-Isomarch-Kernel-Spec",
}

#: FIELD.md's minimal document, at a size that renders in milliseconds.
EXAMPLE_SCENE: dict[str, Any] = {
    "mesh": {"vertices": [[-0.4, 0, 0], [0.4, 0, 0]], "radius": 0.7, "strength": 1.0},
    "field": {
        "falloff": "soft",
        "threshold": 0.3,
        "noise": {"amplitude": 0.2, "frequency": 3.0, "octaves": 2},
    },
    "camera": {
        "position": [0, 0, 4], "look_at": [0, 0, 0], "fov_y_deg": 40, "width": 32, "height": 24,
    },
    "render": {"grid": {"resolution": 24}, "channels": ["N"]},
}

SCENE_REQUEST_BODY: dict[str, Any] = {
    "required": True,
    "description": "The scene document (application/json), or a multipart body with the scene "
    "document in part 'scene' and an OBJ, PLY, NPY or NPZ file in part 'mesh' whose points "
    "replace mesh.vertices (faces are ignored). Per-point radius and strength are read from "
    "PLY vertex properties (radius: 'radius', 'pscale' or 'scale'; strength: 'strength' or "
    "'density'; first present wins, case-insensitive), from NPY columns ((N, 3) positions, "
    "(N, 4) + radius, (N, 5) + radius and strength) and from NPZ arrays ('P' or 'positions' "
    "(N, 3), 'radius' or 'pscale' (N,), 'strength' (N,)); OBJ gives positions only. A file's "
    "per-point values replace the document's single number for that attribute; a file "
    "attribute and a per-vertex list in the document for the same attribute is a 422 naming "
    "both; without the attribute in the file the document's value applies.",
    "content": {
        "application/json": {
            "schema": {"$ref": "#/components/schemas/Scene"},
            "examples": {"minimal": {"summary": "FIELD.md's minimal document, small",
                                     "value": EXAMPLE_SCENE}},
        },
        "multipart/form-data": {
            "schema": {
                "type": "object",
                "required": ["scene"],
                "properties": {
                    "scene": {"$ref": "#/components/schemas/Scene"},
                    "mesh": {
                        "type": "string",
                        "format": "binary",
                        "description": "OBJ ('v x y z' lines), PLY (ascii or binary), NPY "
                        "or NPZ file (told apart by content, never by file name)",
                    },
                },
            },
            "encoding": {
                "scene": {"contentType": "application/json"},
                "mesh": {"contentType": "application/octet-stream"},
            },
        },
    },
}


COMMON_ERRORS: dict[int | str, dict[str, Any]] = {
    400: error_doc("The body cannot be read (bad Content-Length, broken multipart)."),
    401: UNAUTHORIZED_DOC,
    413: error_doc(
        "The body, the scene part or the mesh file is over its size limit "
        "(field and limit name which)."
    ),
    415: error_doc("The Content-Type is neither application/json nor multipart/form-data."),
    422: error_doc(
        "The scene is invalid or over a limit: field names the offending field "
        "(e.g. camera.width), limit and setting the bound."
    ),
    500: INTERNAL_ERROR_DOC,
}

RENDER_RESPONSES: dict[int | str, dict[str, Any]] = {
    200: {
        "description": "The frame, as the Accept header asks. image/x-exr (the default, also "
        "for no Accept or */*): an OpenEXR file (scanline; R, G, B, A as half, Z and the "
        "channels asked for in render.channels as float32; header attributes software, "
        "chromaticities (Rec.709, D65) and colorInteropID lin_rec709_scene). image/png: a "
        "preview of the beauty, 8-bit sRGB RGB without alpha: the premultiplied R, G, B "
        "composited over black, each value clamped to [0, 1] and put through the sRGB "
        "transfer function; query parameter size makes it a thumbnail. Render statistics are "
        "in the headers.",
        "content": {
            EXR_MEDIA_TYPE: {"schema": {"type": "string", "format": "binary"}},
            PNG_MEDIA_TYPE: {"schema": {"type": "string", "format": "binary"}},
        },
        "headers": {
            "ETag": header_doc("content hash of the file (EXR or PNG)"),
            "X-Isomarch-Stats": header_doc("every render statistic, as one JSON object"),
            "X-Isomarch-Queue-Seconds": header_doc("time spent waiting for a device", "number"),
            "X-Isomarch-Encode-Seconds": header_doc(
                "time spent writing the file (EXR or PNG)", "number"
            ),
            "X-Isomarch-Device": header_doc("the OpenCL device that rendered the frame"),
            "X-Isomarch-Method": header_doc(
                "'grid', 'march' or 'segment': the method that ran (render.method 'auto' "
                "resolved; X-Isomarch-Stats' method_reason says why)"
            ),
            "X-Isomarch-Prep-Seconds": header_doc("host and device preparation time", "number"),
            "X-Isomarch-Render-Seconds": header_doc("time in the render kernels", "number"),
            "X-Isomarch-Total-Seconds": header_doc("the renderer's whole time", "number"),
            "X-Isomarch-Corners-Evaluated": header_doc(
                "field evaluations at grid corners (0 for march)", "integer"
            ),
            "X-Isomarch-Corners-Dense": header_doc(
                "corners a dense grid would have evaluated", "integer"
            ),
            "X-Isomarch-Bricks-Kept": header_doc("grid bricks the surface may cross", "integer"),
            "X-Isomarch-Kernel-Spec": header_doc("the -D defines of the kernel variant used"),
        },
    },
    **COMMON_ERRORS,
    406: error_doc(
        "The Accept header allows neither image/x-exr nor image/png (field: Accept)."
    ),
    503: error_doc(
        "Every device is busy and the queue is full (or the wait passed queue_timeout_s). "
        "Retry after the number of seconds in Retry-After. A full queue is answered as soon "
        "as the body is read, so this may come before a 422 for the same body.",
        {"Retry-After": header_doc("seconds to wait before retrying", "integer")},
    ),
    504: error_doc(
        "The render ran past its time budget (setting render_timeout_s; limit gives it) and was "
        "stopped between kernel launches. The service goes on serving; lower the image size or "
        "the quality, or use /v1/render/check to see the cost."
    ),
}

CHECK_RESPONSES: dict[int | str, dict[str, Any]] = {
    200: {"description": "The scene would be accepted; this is what rendering it costs."},
    **COMMON_ERRORS,
}


def output_channels(scene: Scene) -> list[str]:
    out = ["R", "G", "B", "A", "Z"]
    for ch in scene.render.channels:
        if ch in (Channel.N, Channel.P):
            out += [f"{ch.value}.X", f"{ch.value}.Y", f"{ch.value}.Z"]
        else:
            out.append(ch.value)
    return out


def _header_value(v: Any) -> str:
    if isinstance(v, float):
        return f"{v:.6g}"
    return "".join(c if 32 <= ord(c) < 127 else "?" for c in str(v))[:200]


def stats_headers(stats: dict[str, Any]) -> dict[str, str]:
    """The documented X-Isomarch-* headers, and X-Isomarch-Stats with every statistic."""
    headers = {
        name: _header_value(stats[key]) for key, name in STAT_HEADERS.items() if key in stats
    }
    try:
        everything = json.dumps(stats, separators=(",", ":"), default=str, allow_nan=False)
    except ValueError:  # a NaN or Inf statistic: as strings, so the header stays valid JSON
        everything = json.dumps({k: str(v) for k, v in stats.items()}, separators=(",", ":"))
    headers["X-Isomarch-Stats"] = everything  # ensure_ascii (the default) keeps it latin-1 safe
    return headers


# -- content negotiation (EXR or a PNG preview)
#: what the render route can answer, in order of preference when Accept ranks them equally
IMAGE_MEDIA_TYPES = (EXR_MEDIA_TYPE, PNG_MEDIA_TYPE)


def _accept_ranges(accept: str) -> list[tuple[str, float]]:
    """(media range, q) of each item of an Accept header; an unreadable q counts as 0."""
    out = []
    for item in accept.split(","):
        media, *params = (p.strip() for p in item.split(";"))
        if not media:
            continue
        q = 1.0
        for param in params:
            key, _, value = param.partition("=")
            if key.strip().lower() == "q":
                try:
                    q = float(value.strip())
                except ValueError:
                    q = 0.0
                if not 0.0 <= q <= 1.0:
                    q = 0.0
        out.append((media.lower(), q))
    return out


def negotiate_image(accept: str | None, offers: tuple[str, ...] = IMAGE_MEDIA_TYPES) -> str | None:
    """The media type of ``offers`` that ``accept`` ranks highest (RFC 9110 section 12.5.1: the
    most specific matching range gives each offer its q; q = 0 refuses it); ties go to the
    earlier offer. No Accept header (or an empty one) takes the first offer; None when the
    header allows none of them."""
    if accept is None or not accept.strip():
        return offers[0]
    ranges = _accept_ranges(accept)
    best, best_q = None, 0.0
    for offer in offers:
        kind = offer.split("/")[0] + "/*"
        q = None
        for pattern in (offer, kind, "*/*"):  # most specific first
            qs = [rq for media, rq in ranges if media == pattern]
            if qs:
                q = max(qs)
                break
        if q is not None and q > best_q:
            best, best_q = offer, q
    return best


def preview_size(request: Request) -> int | None:
    """The ``size`` query parameter: None, or an int in [MIN_SIZE, MAX_SIZE]; else a 422."""
    raw = request.query_params.getlist("size")
    if not raw:
        return None
    bad = ApiError(
        422,
        "validation_error",
        f"size must be one integer, {MIN_SIZE} <= size <= {MAX_SIZE} (the preview's longest "
        "side in pixels)",
        field="size",
        limit=MAX_SIZE,
    )
    if len(raw) != 1:
        raise bad
    try:
        size = int(raw[0].strip(), 10)
    except ValueError:
        raise bad from None
    if not MIN_SIZE <= size <= MAX_SIZE:
        raise bad
    return size


def not_acceptable(accept: str | None) -> ApiError:
    shown = (accept or "")[:80]
    return ApiError(
        406,
        "not_acceptable",
        f"Accept {shown!r} allows neither {EXR_MEDIA_TYPE} (the frame) nor {PNG_MEDIA_TYPE} "
        "(a preview of its beauty)",
        field="Accept",
    )


SIZE_PARAMETER: dict[str, Any] = {
    "name": "size",
    "in": "query",
    "required": False,
    "description": "With Accept: image/png, the preview's longest side in pixels: the frame is "
    "shrunk to it (aspect ratio kept, the other side rounded, each preview pixel the area "
    "average of the frame's linear pixels), never enlarged. Ignored for EXR.",
    "schema": {"type": "integer", "minimum": MIN_SIZE, "maximum": MAX_SIZE},
}


# -- the routes
@router.post(
    "/render",
    operation_id="renderFrame",
    summary="Render one frame of a scene to an OpenEXR file (or a PNG preview of it)",
    response_class=Response,
    responses=RENDER_RESPONSES,
    openapi_extra={"requestBody": SCENE_REQUEST_BODY, "parameters": [SIZE_PARAMETER]},
)
async def render_frame(request: Request, svc: ServiceDep) -> Response:
    settings = svc.settings
    m = svc.metrics
    accept = request.headers.get("accept")
    media_type = negotiate_image(accept)
    # Accept and size are refused only once the body is read (a response to a body still
    # being sent gets the connection reset under the client); size is checked for EXR too
    upload = await read_scene_upload(request, body_limits(svc))
    if media_type is None:
        raise not_acceptable(accept)
    size = preview_size(request)
    scene, est = await admit(request, svc, shed=True, upload=upload)

    def work(renderer: RendererLike, cancel: Deadline) -> tuple[dict[str, Any], bytes, float]:
        frame = renderer.render(scene, cancel=cancel, field=est.field)
        t = time.perf_counter()
        if media_type == PNG_MEDIA_TYPE:
            data = png_preview(frame.channels, size)
        else:
            data = frame.to_exr()
        return dict(frame.stats), data, time.perf_counter() - t

    try:
        (stats, body, encode_s), job = await _unless_disconnected(
            request,
            svc.scheduler.render(
                work, budget_s=settings.render_timeout_s, grace_s=settings.render_grace_s
            ),
        )
    except ClientGone:
        m.renders.labels("abandoned").inc()
        log.info("client of request %s went away: render stopped",
                 getattr(request.state, "request_id", "?"))
        return Response(status_code=499)  # nobody reads it; for the access log
    except QueueFull as exc:
        raise queue_full_error(svc, exc) from None
    except RenderTimedOut as exc:
        m.renders.labels("timeout").inc()
        how = "stopped" if exc.stopped else "abandoned (its last kernel is still running)"
        raise ApiError(
            504,
            "render_timeout",
            f"the render was {how} after {exc.elapsed_s:.3f} s: over its time budget of "
            f"{exc.budget_s:g} s. Lower camera size or quality; POST /v1/render/check "
            "reports the cost",
            limit=exc.budget_s,
            setting="render_timeout_s",
        ) from None
    except Exception:
        m.renders.labels("failed").inc()
        log.exception("render failed (request %s)", getattr(request.state, "request_id", "?"))
        raise ApiError(500, "render_failed", "the render failed on the device") from None

    m.renders.labels("ok").inc()
    m.render_seconds.labels("queue").observe(job.queue_s)
    m.render_seconds.labels("encode").observe(encode_s)
    for stage in ("prep", "render", "total"):
        v = stats.get(f"{stage}_s")
        if isinstance(v, int | float):
            m.render_seconds.labels(stage).observe(float(v))
    corners = stats.get("corners_evaluated")
    if isinstance(corners, int) and corners >= 0:
        m.corners.inc(corners)

    headers = stats_headers(stats)
    headers["X-Isomarch-Queue-Seconds"] = f"{job.queue_s:.6g}"
    headers["X-Isomarch-Encode-Seconds"] = f"{encode_s:.6g}"
    headers["ETag"] = '"' + hashlib.sha256(body).hexdigest()[:32] + '"'
    headers["Vary"] = "Accept"
    return Response(content=body, media_type=media_type, headers=headers)


class ClientGone(Exception):
    """The client closed the connection before its frame was ready."""


#: how often a render in flight checks that its client is still there
DISCONNECT_POLL_S = 0.25


async def _unless_disconnected(request: Request, work: Awaitable[T]) -> T:
    """``work``'s result; if the client disconnects first, ``work`` is cancelled (the render
    pool then stops the render at its next kernel launch, freeing the device) and
    :class:`ClientGone` is raised."""
    task = asyncio.ensure_future(work)
    try:
        while True:
            done, _ = await asyncio.wait({task}, timeout=DISCONNECT_POLL_S)
            if done:
                return task.result()
            if await request.is_disconnected():
                task.cancel()
                with contextlib.suppress(asyncio.CancelledError, Exception):
                    await task
                raise ClientGone
    finally:
        if not task.done():
            task.cancel()


@router.post(
    "/render/check",
    operation_id="checkRender",
    summary="Validate a scene and report what rendering it would cost, without rendering",
    response_model=RenderCheck,
    responses=CHECK_RESPONSES,
    openapi_extra={"requestBody": SCENE_REQUEST_BODY},
)
async def check_render(request: Request, svc: ServiceDep) -> RenderCheck:
    scene, est = await admit(request, svc)
    grid = est.method == "grid"
    return RenderCheck(
        ok=True,
        method=est.method,
        method_reason=est.method_reason,
        width=scene.camera.width,
        height=scene.camera.height,
        pixels=scene.camera.width * scene.camera.height,
        vertices=len(scene.mesh.vertices),
        cells=est.cells_dense if grid else None,
        grid_shape=list(est.grid_shape) if grid else None,
        memory_bytes_estimate=est.memory_bytes,
        kernel_spec=_jsonable(est.kernel_spec.as_dict()),
        channels=output_channels(scene),
        limits=Limits(**svc.settings.public_limits()),
    )


def _jsonable(v: Any) -> Any:
    """A JSON-safe copy (enums, tuples, numpy scalars, dataclass-ish objects to plain values)."""
    return json.loads(json.dumps(v, default=lambda o: getattr(o, "value", str(o))))
