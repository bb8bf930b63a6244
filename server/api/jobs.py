"""The jobs resource: animations submitted as jobs of frames, rendered in the background.

``POST /v1/jobs`` takes a job document (server/jobs/model.py), checks every frame's scene with
the same gates as ``POST /v1/render`` (the scene model, the cheap limits, the grid-cell limit)
before anything is queued, and answers 201 with the job. The job manager owns every state
change; these routes only read it and ask it for things, always from a worker thread (the store
is SQLite), so the event loop never blocks.

Frames are named by their number, ``first_frame + k`` for the patch at index ``k`` of the
document (``first_frame`` 0 by default; studios use 1001): ``/v1/jobs/{id}/frames/1001`` is the
first frame of such a job, and the job resource, the events and the EXR header say 1001 too.
Only an error about the document names the index, as its path (``frames.0.camera.width``;
the message says ``frame 1001: ``). A frame may name a stored mesh file (``"mesh": {"file":
"<id>"}``, POST /v1/meshes): submission checks that it is stored and records it with the job,
and the worker reads its points when it renders the frame.

Two streams follow a job until it is terminal: ``GET /v1/jobs/{id}/frames`` (multipart/mixed,
one EXR per part, then a JSON part that says how the job ended) and ``GET /v1/jobs/{id}/events``
(Server-Sent Events of the job's event log, resumable with Last-Event-ID). Both wait for news
with ``JobManager.wait`` on a thread of their own limiter, so open streams never starve the
threads the other routes use.
"""

from __future__ import annotations

import builtins
import hashlib
import json
import math
import re
import secrets
import time
from collections.abc import AsyncIterator, Callable
from typing import Annotated, Any

import anyio
from fastapi import APIRouter, Header, Path, Query, Request, Response
from fastapi.responses import StreamingResponse
from pydantic import ValidationError
from python_multipart.multipart import parse_options_header
from sse_starlette.sse import AppStatus, EventSourceResponse

from ..jobs.manager import (
    Event,
    FrameNotFound,
    FrameNotReady,
    FrameView,
    JobConflict,
    JobNotFound,
    JobView,
    MeshesGone,
    frame_spec,
)
from ..jobs.meshstore import MeshMissing
from ..jobs.model import (
    CheckedFrame,
    FrameChecker,
    FrameFileInvalid,
    FrameInvalid,
    JobDocument,
    MethodPin,
    WorkLimit,
)
from ..jobs.states import JOB_TERMINAL, FrameState, JobState
from ..render.estimate import Estimate, estimate
from ..render.exr import decode_exr
from ..render.lattice import LADDER_STEPS
from ..render.prep import UnrenderableScene
from ..render.preview import PNG_MEDIA_TYPE, png_preview
from ..render.spec import BRICK
from .admission import check_cheap_limits, check_cost_limits
from .deps import Service, ServiceDep, in_thread
from .errors import ApiError, unrenderable_error, validation_api_error
from .render import (
    EXR_MEDIA_TYPE,
    SIZE_PARAMETER,
    negotiate_image,
    not_acceptable,
    preview_size,
)
from .schemas import (
    INTERNAL_ERROR_DOC,
    UNAUTHORIZED_DOC,
    FrameCounts,
    Job,
    JobFrame,
    JobLinks,
    JobList,
    JobSummary,
    JobTimings,
    error_doc,
    header_doc,
)
from .security import Authorized
from .uploads import declared_length, read_limited_body, too_large

router = APIRouter(prefix="/v1", tags=["jobs"], dependencies=[Authorized])


#: what a job id looks like; anything else is answered 404 without asking the store
_JOB_ID = re.compile(r"^[A-Za-z0-9_-]{1,64}$")

#: longest blocking wait of a stream's thread for news (it loops; shorter means a closed
#: connection, or the server shutting down, is noticed sooner)
WAIT_S = 1.0

#: keep-alive comment interval of the event stream
PING_S = 15.0

MULTIPART_MIXED = "multipart/mixed"


# -- documentation of the responses
_404_JOB = error_doc("No job with that id (or it was deleted).")
_507 = error_doc(
    "Insufficient Storage: the server's disk (its job store or its frames) is full, so the "
    "change could not be written and nothing was changed (code insufficient_storage). Try "
    "again after Retry-After seconds; GET /v1/health says 'degraded' meanwhile.",
    {"Retry-After": header_doc("seconds to wait before trying again", "integer")},
)
_LOCATION = {"Location": header_doc("the job's URL, /v1/jobs/{job_id}")}

SUBMIT_REQUEST_BODY: dict[str, Any] = {
    "required": True,
    "description": "The job document: a scene (the Scene document of POST /v1/render), and "
    "'frames' (one JSON merge patch of the scene per frame, RFC 7396) and/or 'animate' (count "
    "frames whose values move linearly along tracks). Every frame's scene is validated, and "
    "checked against the render limits, before the job is accepted: the scene once, each "
    "frame's patch against it, within max_job_frames and max_job_expanded_bytes.",
    "content": {
        "application/json": {
            "schema": {"$ref": "#/components/schemas/JobDocument"},
            "examples": {
                "turntable": {
                    "summary": "three frames of the minimal document, the camera moving",
                    "value": {
                        "name": "turntable",
                        "scene": {
                            "mesh": {"vertices": [[-0.4, 0, 0], [0.4, 0, 0]], "radius": 0.7},
                            "field": {"falloff": "soft", "threshold": 0.3},
                            "camera": {
                                "position": [0, 0, 4],
                                "look_at": [0, 0, 0],
                                "fov_y_deg": 40,
                                "width": 32,
                                "height": 24,
                            },
                            "render": {"grid": {"resolution": 16}},
                        },
                        "frames": [
                            {},
                            {"camera": {"position": [1, 0, 4]}},
                            {"camera": {"position": [2, 0, 4]}},
                        ],
                    },
                }
            },
        }
    },
}

SUBMIT_RESPONSES: dict[int | str, dict[str, Any]] = {
    200: {
        "model": Job,
        "description": "The Idempotency-Key was seen before with the same document: the job "
        "it made, unchanged (nothing new is queued).",
        "headers": _LOCATION,
    },
    201: {"model": Job, "description": "The job, queued.", "headers": _LOCATION},
    400: error_doc("The body cannot be read (bad Content-Length)."),
    401: UNAUTHORIZED_DOC,
    409: error_doc(
        "The Idempotency-Key was used before with another document (field: Idempotency-Key). "
        "A key names one submission; use a new key for a new job."
    ),
    413: error_doc("The job document is larger than max_body_bytes (limit and setting say so)."),
    415: error_doc("The Content-Type is not application/json."),
    422: error_doc(
        "The document (or the Idempotency-Key) is invalid, or one frame's scene is invalid or "
        "over a render limit. For a "
        "frame, field is 'frames.<k>.<field of the scene>' (k its index in the document, e.g. "
        "frames.17.camera.width) and the message starts with 'frame <n>: ' (n its number, "
        "first_frame + k); a stored mesh file that is not stored (or was deleted meanwhile) "
        "is refused at frames.<k>.mesh.file (scene.mesh.file when the scene names it); more "
        "frames than max_job_frames, or frames whose check takes more than "
        "max_job_expanded_bytes of work (see JobDocument), are refused with code "
        "limit_exceeded, that limit and setting. A track whose path names no scene member is "
        "refused at animate.tracks.<i>.path."
    ),
    500: INTERNAL_ERROR_DOC,
    507: _507,
}

_422_ID = error_doc("job_id is not a job id (1 to 64 letters, digits, '_' or '-').")

JOB_RESPONSES: dict[int | str, dict[str, Any]] = {
    401: UNAUTHORIZED_DOC,
    404: _404_JOB,
    422: _422_ID,
    500: INTERNAL_ERROR_DOC,
}

FRAME_RESPONSES: dict[int | str, dict[str, Any]] = {
    200: {
        "description": "The frame's OpenEXR file, as the worker wrote it; or, when Accept "
        "ranks image/png higher, a tone-mapped sRGB PNG preview of its beauty (what POST "
        "/v1/render answers for image/png), shrunk to the query parameter size if given.",
        "content": {
            EXR_MEDIA_TYPE: {"schema": {"type": "string", "format": "binary"}},
            PNG_MEDIA_TYPE: {"schema": {"type": "string", "format": "binary"}},
        },
        "headers": {
            "ETag": header_doc(
                "the SHA-256 of the EXR file, quoted; for a PNG preview the same hash with "
                "'-png' and the size (or 'full') after it"
            ),
            "X-Isomarch-Frame": header_doc("the frame number", "integer"),
        },
    },
    304: {"description": "If-None-Match names the frame's ETag: the file has not changed."},
    401: UNAUTHORIZED_DOC,
    404: error_doc("No job with that id, or the job has no frame with that number."),
    406: error_doc("The Accept header allows neither image/x-exr nor image/png (field: Accept)."),
    409: error_doc(
        "The frame is not done: the message and X-Isomarch-Frame-State give its state "
        "(queued, running, failed or canceled). Retry-After is set while it is queued or "
        "running; a failed or canceled frame comes back with POST /v1/jobs/{job_id}/retry.",
        {
            "Retry-After": header_doc("seconds to wait before asking again", "integer"),
            "X-Isomarch-Frame-State": header_doc("the frame's state"),
        },
    ),
    422: error_doc("job_id is not a job id, frame is not an integer, or size is out of range."),
    500: INTERNAL_ERROR_DOC,
}

STREAM_FRAMES_RESPONSES: dict[int | str, dict[str, Any]] = {
    200: {
        "description": "A multipart/mixed stream (boundary in the Content-Type). Each part is "
        "one done frame: Content-Type image/x-exr, Content-ID <frame-N>, X-Isomarch-Frame N, "
        "ETag and Content-Length; the frames already done come first, in frame order, then the "
        "others as they finish. When the job is terminal (done, failed or canceled) a last "
        "part, Content-Type application/json and Content-ID <summary>, gives the job's id and "
        "state, the frames sent and every frame not sent with its state and error; then the "
        "closing boundary. A job deleted meanwhile ends the stream with state 'deleted'; a "
        "service shutting down ends it early with the job's state then (queued or running): "
        "ask again for the rest.",
        "content": {MULTIPART_MIXED: {"schema": {"type": "string", "format": "binary"}}},
    },
    401: UNAUTHORIZED_DOC,
    404: _404_JOB,
    406: error_doc(
        "The request does not accept multipart/mixed: send 'Accept: multipart/mixed' (each "
        "frame alone is at frames[].href of the job)."
    ),
    422: _422_ID,
    500: INTERNAL_ERROR_DOC,
}

STREAM_EVENTS_RESPONSES: dict[int | str, dict[str, Any]] = {
    200: {
        "description": "Server-Sent Events of the job's event log, oldest first: 'id:' is the "
        "event's number (1, 2, ... per job), 'event:' its type ('job' for a state change, "
        "'frame.started', 'frame.done', 'frame.failed', ...), 'data:' a JSON object: the "
        "event's own fields (state for 'job'; frame, attempt and more for a frame event) and "
        "job_id and at (Unix seconds). A reconnect with Last-Event-ID gets the events after "
        "that one. The stream ends after the job's terminal event (at once for a job that is "
        "already terminal and has nothing newer); a comment line keeps an idle connection "
        "alive.",
        "content": {"text/event-stream": {"schema": {"type": "string"}}},
    },
    401: UNAUTHORIZED_DOC,
    404: _404_JOB,
    422: error_doc("job_id is not a job id, or Last-Event-ID is not a non-negative integer."),
    500: INTERNAL_ERROR_DOC,
}

CANCEL_RESPONSES: dict[int | str, dict[str, Any]] = {
    200: {"model": Job, "description": "The job was already terminal: nothing to cancel."},
    202: {
        "model": Job,
        "description": "The cancel was taken: queued frames are canceled now, running ones at "
        "their next cancel poll (a frame that finishes first is kept). The job is canceled "
        "once nothing runs.",
    },
    **JOB_RESPONSES,
    507: _507,
}

RETRY_RESPONSES: dict[int | str, dict[str, Any]] = {
    202: {"model": Job, "description": "Every failed and canceled frame is queued again."},
    401: UNAUTHORIZED_DOC,
    404: _404_JOB,
    409: error_doc(
        "The job has no failed or canceled frame to retry, or a stored mesh file it names was "
        "deleted since it finished (field mesh.file; upload it again first)."
    ),
    422: _422_ID,
    500: INTERNAL_ERROR_DOC,
    507: _507,
}

DELETE_RESPONSES: dict[int | str, dict[str, Any]] = {
    204: {"description": "The job is canceled and removed, with its events and its files."},
    **JOB_RESPONSES,
    507: _507,
}


# -- helpers
def _not_found(job_id: str) -> ApiError:
    shown = job_id if _JOB_ID.match(job_id) else job_id[:64].encode("ascii", "replace").decode()
    return ApiError(404, "not_found", f"no job {shown!r}", field="job_id")


async def _get(svc: Service, job_id: str, *, frames: bool = True) -> JobView:
    try:
        return await in_thread(lambda: svc.jobs.get(job_id, frames=frames))
    except JobNotFound:
        raise _not_found(job_id) from None


def _links(job_id: str) -> JobLinks:
    base = f"/v1/jobs/{job_id}"
    return JobLinks(
        self=base,
        frames=f"{base}/frames",
        events=f"{base}/events",
        cancel=f"{base}/cancel",
        retry=f"{base}/retry",
    )


def _summary_fields(v: JobView, now: float) -> dict[str, Any]:
    end = v.finished_at if v.finished_at is not None else now
    return dict(
        id=v.id,
        name=v.name,
        priority=v.priority,
        state=v.state,
        cancel_requested=v.cancel_requested,
        frame_count=v.frame_count,
        counts=FrameCounts(**{s.value: int(v.counts.get(s.value, 0)) for s in FrameState}),
        progress=v.progress,
        eta_s=v.eta_s,
        first_frame=v.first_frame,
        method_reason=v.method_reason,
        timings=JobTimings(
            created_at=v.created_at,
            started_at=v.started_at,
            finished_at=v.finished_at,
            elapsed_s=max(0.0, end - v.started_at) if v.started_at is not None else None,
        ),
        links=_links(v.id),
    )


# -- what a failed frame says to the client
#: how a worker reports an exception: its class name, ': ', its message (embedded and farm)
_EXCEPTION_REPORT = re.compile(r"^([A-Z][A-Za-z0-9_]*): (.*)$", re.DOTALL)
#: a file system path inside a message (POSIX, home-relative or Windows)
_PATH = re.compile(r"""(?<![\w.])(?:~?/|[A-Za-z]:\\|\\\\)[^\s'"(),;]*""")


def _scrub_paths(text: str) -> str:
    return _PATH.sub("<path>", text)[:500]


def _exception_reason(kind: str, message: str) -> str:
    """A reason for a frame's failure, in words, from the reported exception's class name;
    the message itself is shown only for the renderer's own refusal (it names a field)."""
    cls = getattr(builtins, kind, None)
    if isinstance(cls, type) and issubclass(cls, OSError):
        return "the frame's file could not be written (or read) on the server"
    if kind == "MemoryError":  # the host's, or pyopencl's for the device
        return "the renderer ran out of memory"
    if kind == "UnrenderableScene":
        return f"the renderer refused the frame's scene: {_scrub_paths(message)}"
    if kind == "ValidationError":
        return "the worker could not read the frame's scene"
    return "the render failed"


def public_frame_error(detail: Any, task: str) -> str | None:
    """What a frame's error says to the client: a reason, never the exception's class name,
    message or a server path. ``detail`` is what the worker reported (the job store keeps it,
    the server log has it with the traceback, under ``task``: 'job/frame/attempt')."""
    if not isinstance(detail, str):
        return None
    m = _EXCEPTION_REPORT.match(detail)
    if m is None:  # the service's own words (a lost worker, a lease that ran out)
        return _scrub_paths(detail)
    return f"{_exception_reason(m.group(1), m.group(2))} (server log: task {task})"


def _frame(job_id: str, f: FrameView) -> JobFrame:
    return JobFrame(
        frame=f.frame,
        state=f.state,
        attempts=f.attempts,
        failures=f.failures,
        error=public_frame_error(f.error, f"{job_id}/{f.frame}/{f.attempts}"),
        started_at=f.started_at,
        finished_at=f.finished_at,
        render_s=f.render_s,
        total_s=f.total_s,
        worker=f.worker,
        bytes=f.bytes,
        sha256=f.sha256,
        href=f"/v1/jobs/{job_id}/frames/{f.frame}",
    )


def job_resource(v: JobView) -> Job:
    return Job(
        **_summary_fields(v, time.time()),
        attempts=sum(f.attempts for f in v.frames),
        frames=[_frame(v.id, f) for f in v.frames],
    )


def _location(job_id: str) -> str:
    return f"/v1/jobs/{job_id}"


# -- submission: every frame checked before anything is queued
async def _read_document(request: Request, svc: Service) -> bytes:
    limit = svc.settings.max_body_bytes
    declared = declared_length(request)
    if declared is not None and declared > limit:
        raise too_large("the job document", "body", limit, "max_body_bytes")
    media_type, _ = parse_options_header(request.headers.get("content-type"))
    if not (media_type == b"application/json" or media_type.endswith(b"+json")):
        shown = media_type.decode("latin-1")[:60] or "none"
        raise ApiError(
            415,
            "unsupported_media_type",
            f"Content-Type {shown!r} is not accepted: send the job document as application/json",
            field="Content-Type",
        )
    return await read_limited_body(request, limit, "the job document", "max_body_bytes")


def _in_frame(k: int, err: ApiError, number: int | None = None) -> ApiError:
    """``err`` of the scene of the frame at index ``k`` (number ``number``), said so in its
    field (the document's path) and message (the frame's number)."""
    body = err.body
    body.field = f"frames.{k}.{body.field}" if body.field else f"frames.{k}"
    body.message = f"frame {k if number is None else number}: {body.message}"
    return err


def _frame_invalid(exc: FrameInvalid) -> ApiError:
    err = validation_api_error(exc.error, prefix=f"frames.{exc.frame}")
    err.body.message = f"frame {exc.number}: {err.body.message}"
    return err


def _file_invalid(exc: FrameFileInvalid) -> ApiError:
    return ApiError(
        422, "validation_error", f"frame {exc.number}: {exc.message}", field=exc.field
    )


def file_grid_cells_bound(resolution: int) -> int:
    """The most dense grid cells any points give at ``resolution``: what the grid-cell limit
    of a frame whose mesh is a stored file is checked against, since its points are not read
    at submission. The cell edge is a rung of the lattice's ladder no more than 2^(1/4) below
    longest / resolution, the origin is snapped down by less than a brick, and the cells are
    whole bricks (render/lattice.py), so no axis has more than this many cells."""
    per_axis = math.ceil(resolution * 2 ** (1 / LADDER_STEPS) * (1 + 1e-6)) + BRICK + 1
    per_axis = math.ceil(per_axis / BRICK) * BRICK
    return per_axis**3


def _check_file_frame(checked: CheckedFrame, svc: Service, pin: MethodPin) -> CheckedFrame:
    """The limits a frame that names a stored file is held to at submission: the file's
    point count (from its record) and, for the grid method, the grid-cell bound that holds for
    any points (:func:`file_grid_cells_bound`). What depends on where the points are (the
    noise's finest octave across the surface's box) is checked when the frame renders. The
    frame with the job's method (``pin``, applied between the two: the first frame of a job's
    'auto' reads its file's points to choose)."""
    info = checked.file
    assert info is not None
    s = svc.settings
    if info.vertices > s.max_vertices:
        raise ApiError(
            422,
            "limit_exceeded",
            f"the stored file {info.id} has {info.vertices} points, which is over the limit "
            f"of {s.max_vertices} (setting max_vertices)",
            field="mesh.file",
            limit=s.max_vertices,
            setting="max_vertices",
        )
    checked = pin.apply(checked)
    scene = checked.scene
    if scene.render.method == "grid":
        res = scene.render.grid.resolution_bound
        cells = file_grid_cells_bound(res)
        if cells > s.max_grid_cells:
            raise ApiError(
                422,
                "limit_exceeded",
                f"render.grid.resolution = {scene.render.grid.resolution!r} (at most {res} "
                f"cells along the box) may give a grid of up to {cells} cells for "
                "the points of a stored file (they are read only when the frame renders, so "
                "the bound that holds for any points is checked), which is over the limit of "
                f"{s.max_grid_cells} (setting max_grid_cells): lower the resolution",
                field="render.grid.resolution",
                limit=s.max_grid_cells,
                setting="max_grid_cells",
            )
    return checked


#: what the grid-cell estimate is charged per mesh vertex against max_job_expanded_bytes
ESTIMATE_BYTES_PER_VERTEX = 24


def _work_limit(doc: JobDocument, exc: WorkLimit) -> ApiError:
    field = "animate" if doc.animate is not None and doc.frames is None else "frames"
    return ApiError(
        422,
        "limit_exceeded",
        f"{exc}; the limit is {exc.limit} bytes (setting max_job_expanded_bytes): split the "
        "job, or change fewer or smaller sections of the scene per frame",
        field=field,
        limit=exc.limit,
        setting="max_job_expanded_bytes",
    )


def _check_frames(
    doc: JobDocument, svc: Service
) -> tuple[list[tuple[str, str]], dict[str, str], str | None]:
    """Every frame through the gates of POST /v1/render (runs on a worker thread), one frame
    at a time; each frame's ``(patch JSON, spec)``, what the job store keeps, the stored
    mesh files the frames name (id -> the document path of its first use), and what the
    job's render.method 'auto' runs and why (model.MethodPin: resolved once, on the first
    frame that says 'auto', after its cheap limits; None without 'auto'). The scene is
    validated once and each patch against it (model.FrameChecker), so the work and memory of
    a submission grow with its patches, not with frames x scene, and are bounded by
    max_job_expanded_bytes. A frame that names a stored file costs its record, never its
    points (_check_file_frame)."""
    checker = FrameChecker(
        doc.scene,
        budget=svc.settings.max_job_expanded_bytes,
        files=svc.jobs.meshes.info,
        first_frame=doc.first_frame,
    )
    pin = MethodPin(doc.scene, svc.jobs.meshes.points)
    meshes: dict[str, str] = {}
    # The grid-cell count depends on the mesh, the field and the render settings, never on
    # the camera: frames that differ only in their camera (most animations) share one estimate
    # (and one method: 'auto' is pinned for the whole job).
    estimates: dict[tuple[str, str, str], Estimate] = {}
    out: list[tuple[str, str]] = []
    try:
        for k, patch in enumerate(doc.iter_patches()):
            checked = checker.check(k, patch)
            try:
                check_cheap_limits(checked.scene, svc)
                if checked.file is not None:
                    where = f"frames.{k}.mesh.file" if _names_file(patch) else "scene.mesh.file"
                    meshes.setdefault(checked.file.id, where)
                    checked = _check_file_frame(checked, svc, pin)
                    out.append((checked.patch, frame_spec(checked.scene)))
                    continue
                checked = pin.apply(checked)
                scene = checked.scene
                est = estimates.get(checked.cost_key)
                if est is None:
                    checker.charge(ESTIMATE_BYTES_PER_VERTEX * len(scene.mesh.vertices), k)
                    est = estimates[checked.cost_key] = estimate(scene)
                    if len(estimates) > 256:  # only the cell counts matter, a few at a time
                        estimates.pop(next(iter(estimates)))
                check_cost_limits(scene, est, svc)
            except ApiError as err:
                raise _in_frame(k, err, checked.number) from None
            except UnrenderableScene as exc:  # what the render route's handler answers
                raise _in_frame(k, unrenderable_error(exc), checked.number) from None
            except MeshMissing as exc:  # MethodPin read the file: deleted since its record
                raise _mesh_gone(exc, meshes) from None
            out.append((checked.patch, frame_spec(scene)))
    except FrameInvalid as exc:
        raise _frame_invalid(exc) from None
    except FrameFileInvalid as exc:
        raise _file_invalid(exc) from None
    except WorkLimit as exc:
        raise _work_limit(doc, exc) from None
    return out, meshes, pin.reason


def _mesh_gone(exc: MeshMissing, meshes: dict[str, str]) -> ApiError:
    """A stored file deleted while the job was checked, at the first path naming it."""
    return ApiError(
        422,
        "validation_error",
        f"no stored mesh file {exc.mesh_id} (it was deleted while the job was checked): "
        "upload it again with POST /v1/meshes",
        field=meshes.get(exc.mesh_id, "mesh.file"),
    )


def _names_file(patch: dict[str, Any]) -> bool:
    mesh = patch.get("mesh")
    return isinstance(mesh, dict) and "file" in mesh


def _frame_limit(doc: JobDocument, svc: Service) -> None:
    limit = svc.settings.max_job_frames
    n = doc.frame_count
    if n > limit:
        field = "frames" if doc.frames is not None else "animate.count"
        raise ApiError(
            422,
            "limit_exceeded",
            f"the job has {n} frames, which is over the limit of {limit} (setting max_job_frames)",
            field=field,
            limit=limit,
            setting="max_job_frames",
        )


# -- the routes
@router.post(
    "/jobs",
    operation_id="submitJob",
    summary="Submit an animation: a scene and one patch of it per frame",
    status_code=201,
    response_model=Job,
    responses=SUBMIT_RESPONSES,
    openapi_extra={"requestBody": SUBMIT_REQUEST_BODY},
)
async def submit_job(
    request: Request,
    response: Response,
    svc: ServiceDep,
    idempotency_key: Annotated[
        str | None,
        Header(
            alias="Idempotency-Key",
            min_length=1,
            max_length=200,
            pattern=r"^[\x21-\x7e]+$",
            description="a client-chosen key (printable ASCII, at most 200 characters): a "
            "resubmission with the same key and document gets the same job (200), never a "
            "second one",
        ),
    ] = None,
) -> Job:
    raw = await _read_document(request, svc)
    try:
        doc = JobDocument.model_validate_json(raw, strict=True)
    except ValidationError as exc:
        raise validation_api_error(exc) from None
    _frame_limit(doc, svc)
    frames, meshes, method_reason = await anyio.to_thread.run_sync(_check_frames, doc, svc)
    try:
        view, created = await anyio.to_thread.run_sync(
            lambda: svc.jobs.submit(
                doc,
                idempotency_key,
                frames=frames,
                meshes=list(meshes),
                method_reason=method_reason,
            )
        )
    except MeshMissing as exc:  # deleted between the check and the submission
        raise _mesh_gone(exc, meshes) from None
    except JobConflict as exc:
        raise ApiError(
            409,
            "conflict",
            f"{exc} (Idempotency-Key {idempotency_key!r}): use a new key for a new job"
            if str(exc)
            else f"Idempotency-Key {idempotency_key!r} was used with another document: use a "
            "new key for a new job",
            field="Idempotency-Key",
        ) from None
    response.status_code = 201 if created else 200
    response.headers["Location"] = _location(view.id)
    return job_resource(view)


@router.get(
    "/jobs",
    operation_id="listJobs",
    summary="Jobs, newest first, optionally of one state",
    response_model=JobList,
    responses={
        401: UNAUTHORIZED_DOC,
        422: error_doc("state is not a job state, or limit or offset is out of range."),
        500: INTERNAL_ERROR_DOC,
    },
)
async def list_jobs(
    svc: ServiceDep,
    state: Annotated[JobState | None, Query(description="only jobs in this state")] = None,
    limit: Annotated[int, Query(ge=1, le=1000, description="jobs per page")] = 100,
    offset: Annotated[int, Query(ge=0, le=2**31 - 1, description="jobs to skip")] = 0,
) -> JobList:
    views = await in_thread(lambda: svc.jobs.list(state=state, limit=limit, offset=offset))
    now = time.time()
    return JobList(
        jobs=[JobSummary(**_summary_fields(v, now)) for v in views], limit=limit, offset=offset
    )


JobId = Annotated[
    str,
    Path(
        pattern=_JOB_ID.pattern,
        max_length=64,
        description="the job's id, as POST /v1/jobs gave it",
    ),
]


@router.get(
    "/jobs/{job_id}",
    operation_id="fetchJob",
    summary="A job: its state, progress and every frame",
    response_model=Job,
    responses=JOB_RESPONSES,
)
async def fetch_job(job_id: JobId, svc: ServiceDep) -> Job:
    return job_resource(await _get(svc, job_id))


def _etag(data: bytes) -> str:
    return '"' + hashlib.sha256(data).hexdigest() + '"'


def _retry_after(view: JobView) -> int:
    eta = view.eta_s
    if eta is None or not math.isfinite(eta):
        return 2
    return max(1, min(60, math.ceil(eta)))


def _not_ready(job_id: str, exc: FrameNotReady, view: JobView) -> ApiError:
    state = exc.state
    headers = {"X-Isomarch-Frame-State": state.value}
    if state in (FrameState.queued, FrameState.running):
        after = _retry_after(view)
        headers["Retry-After"] = str(after)
        how = f"retry after {after} s"
    else:
        how = f"POST /v1/jobs/{job_id}/retry renders it again"
    return ApiError(
        409,
        "not_ready",
        f"frame {exc.frame} is {state.value}, not done: {how}",
        field="frame",
        headers=headers,
    )


@router.get(
    "/jobs/{job_id}/frames/{frame}",
    operation_id="fetchJobFrame",
    summary="One frame of a job, as an OpenEXR file (or a PNG preview of it), once it is done",
    response_class=Response,
    responses=FRAME_RESPONSES,
    openapi_extra={"parameters": [SIZE_PARAMETER]},
)
async def fetch_job_frame(
    job_id: JobId,
    frame: Annotated[
        int,
        Path(
            description="the frame number: the job's first_frame plus the frame's index in "
            "the document (from 0 by default; /frames/1001 is the first frame of a job with "
            "first_frame 1001)"
        ),
    ],
    request: Request,
    svc: ServiceDep,
    if_none_match: Annotated[str | None, Header(alias="If-None-Match")] = None,
) -> Response:
    view = await _get(svc, job_id, frames=False)
    first, last = view.first_frame, view.first_frame + view.frame_count - 1
    missing = ApiError(
        404,
        "not_found",
        f"job {job_id!r} has no frame {frame} (it has {view.frame_count}: {first} to {last})",
        field="frame",
    )
    if not first <= frame <= last:
        raise missing
    accept = request.headers.get("accept")
    media_type = negotiate_image(accept)  # the EXR, or a PNG preview (as POST /v1/render)
    if media_type is None:
        raise not_acceptable(accept)
    size = preview_size(request)
    try:
        path = await in_thread(svc.jobs.frame_path, job_id, frame)
        data = await in_thread(path.read_bytes)
    except FrameNotReady as exc:
        raise _not_ready(job_id, exc, view) from None
    except (FrameNotFound, FileNotFoundError):
        raise missing from None
    except JobNotFound:
        raise _not_found(job_id) from None
    etag = _etag(data)
    if media_type == PNG_MEDIA_TYPE:  # one ETag per (file, size): a preview is made from it
        etag = f'{etag[:-1]}-png-{size if size is not None else "full"}"'
    headers = {"ETag": etag, "X-Isomarch-Frame": str(frame), "Vary": "Accept"}
    if if_none_match is not None and etag in {t.strip() for t in if_none_match.split(",")}:
        return Response(status_code=304, headers=headers)
    if media_type == PNG_MEDIA_TYPE:
        data = await in_thread(lambda: png_preview(decode_exr(data)[1], size))
    return Response(content=data, media_type=media_type, headers=headers)


# -- the streams
def _wait(svc: Service, job_id: str, after: int) -> Callable[[], list[Event]]:
    return lambda: svc.jobs.wait(job_id, after, WAIT_S)


async def _wait_for_news(svc: Service, job_id: str, after: int) -> list[Event]:
    """Events after ``after``, waited for on the streams' own threads (maybe none)."""
    return await anyio.to_thread.run_sync(
        _wait(svc, job_id, after), abandon_on_cancel=True, limiter=svc.stream_limiter
    )


def _accepts_multipart(accept: str | None) -> bool:
    for item in (accept or "").split(","):
        media, _, params = item.strip().partition(";")
        if media.strip().lower() != MULTIPART_MIXED:
            continue
        q = re.search(r"(?:^|;)\s*q\s*=\s*([0-9.]+)", params)
        try:
            if q is None or float(q.group(1)) > 0:
                return True
        except ValueError:
            return True
    return False


def _part(headers: dict[str, str], body: bytes, boundary: str) -> bytes:
    head = "".join(f"{k}: {v}\r\n" for k, v in headers.items())
    return f"--{boundary}\r\n{head}\r\n".encode("ascii") + body + b"\r\n"


async def _frame_parts(
    request: Request, svc: Service, job_id: str, boundary: str
) -> AsyncIterator[bytes]:
    sent: set[int] = set()
    cursor = 0
    state: str = "deleted"
    view: JobView | None = None
    while True:
        # the event cursor first, then the job: a change after the look is an event after it
        try:
            done = await in_thread(svc.jobs.events, job_id, cursor)
            if done:
                cursor = done[-1].id
            view = await in_thread(svc.jobs.get, job_id)
        except JobNotFound:
            break
        for f in view.frames:
            if f.state is not FrameState.done or f.frame in sent:
                continue
            try:
                path = await in_thread(svc.jobs.frame_path, job_id, f.frame)
                data = await in_thread(path.read_bytes)
            except (FrameNotReady, FrameNotFound, FileNotFoundError):
                continue  # changed under us: the next look says how
            except JobNotFound:
                break
            sent.add(f.frame)
            yield _part(
                {
                    "Content-Type": EXR_MEDIA_TYPE,
                    "Content-ID": f"<frame-{f.frame}>",
                    "X-Isomarch-Frame": str(f.frame),
                    "ETag": _etag(data),
                    "Content-Length": str(len(data)),
                    "Content-Transfer-Encoding": "binary",
                },
                data,
                boundary,
            )
        if view.state in JOB_TERMINAL and all(
            f.frame in sent for f in view.frames if f.state is FrameState.done
        ):
            state = view.state.value
            break
        if await request.is_disconnected():
            return
        if AppStatus.should_exit:
            # the server is shutting down (sse-starlette hooks uvicorn's exit): end the
            # stream now, cleanly, rather than be cut off after the graceful-shutdown timeout
            state = view.state.value
            break
        try:
            news = await _wait_for_news(svc, job_id, cursor)
        except JobNotFound:
            break
        if news:
            cursor = news[-1].id
    summary = {
        "job_id": job_id,
        "state": state,
        "frames_sent": sorted(sent),
        "not_sent": [
            {
                "frame": f.frame,
                "state": f.state.value,
                "error": public_frame_error(f.error, f"{job_id}/{f.frame}/{f.attempts}"),
            }
            for f in (view.frames if view is not None else [])
            if f.frame not in sent
        ],
    }
    body = json.dumps(summary, separators=(",", ":")).encode()
    yield _part(
        {
            "Content-Type": "application/json",
            "Content-ID": "<summary>",
            "Content-Length": str(len(body)),
        },
        body,
        boundary,
    )
    yield f"--{boundary}--\r\n".encode("ascii")


@router.get(
    "/jobs/{job_id}/frames",
    operation_id="streamJobFrames",
    summary="Every frame of a job as a multipart/mixed stream, as they finish",
    response_class=StreamingResponse,
    responses=STREAM_FRAMES_RESPONSES,
)
async def stream_job_frames(
    job_id: JobId,
    request: Request,
    svc: ServiceDep,
) -> StreamingResponse:
    await _get(svc, job_id, frames=False)
    if not _accepts_multipart(request.headers.get("accept")):
        raise ApiError(
            406,
            "not_acceptable",
            "this resource is a multipart/mixed stream of EXR parts: send "
            "'Accept: multipart/mixed' (each frame alone is at /v1/jobs/{job_id}/frames/{n})",
            field="Accept",
        )
    boundary = "isomarch-" + secrets.token_hex(16)
    return StreamingResponse(
        _frame_parts(request, svc, job_id, boundary),
        media_type=f'{MULTIPART_MIXED}; boundary="{boundary}"',
        headers={"Cache-Control": "no-store", "X-Accel-Buffering": "no"},
    )


def _sse(ev: Event) -> dict[str, str]:
    data = {**ev.data, "job_id": ev.job_id, "at": ev.at}
    if "error" in data:
        task = f"{ev.job_id}/{data.get('frame')}/{data.get('attempt')}"
        data["error"] = public_frame_error(data["error"], task)
    return {"id": str(ev.id), "event": ev.type, "data": json.dumps(data, default=str)}


async def _event_stream(svc: Service, job_id: str, after: int) -> AsyncIterator[dict[str, str]]:
    try:
        news = await in_thread(svc.jobs.events, job_id, after)
        while True:
            for ev in news:
                yield _sse(ev)
                after = ev.id
            # Every state change appends an event in the same transaction: a terminal job
            # with nothing after the cursor has had its terminal event sent.
            view = await in_thread(lambda: svc.jobs.get(job_id, frames=False))
            if view.state in JOB_TERMINAL:
                news = await in_thread(svc.jobs.events, job_id, after)
                if not news:
                    return
                continue
            news = await _wait_for_news(svc, job_id, after)
    except JobNotFound:
        return  # deleted meanwhile: its log is gone


@router.get(
    "/jobs/{job_id}/events",
    operation_id="streamJobEvents",
    summary="The job's event log as Server-Sent Events, until the job is terminal",
    response_class=EventSourceResponse,
    responses=STREAM_EVENTS_RESPONSES,
)
async def stream_job_events(
    job_id: JobId,
    svc: ServiceDep,
    last_event_id: Annotated[
        int | None,
        Header(
            alias="Last-Event-ID",
            ge=0,
            le=2**62,
            description="resume after this event (what an EventSource sends on reconnect)",
        ),
    ] = None,
) -> EventSourceResponse:
    await _get(svc, job_id, frames=False)
    return EventSourceResponse(
        _event_stream(svc, job_id, last_event_id or 0),
        ping=PING_S,
        headers={"Cache-Control": "no-store", "X-Accel-Buffering": "no"},
    )


@router.post(
    "/jobs/{job_id}/cancel",
    operation_id="cancelJob",
    summary="Cancel a job: queued frames now, running ones at their next cancel poll",
    response_model=Job,
    status_code=202,
    responses=CANCEL_RESPONSES,
)
async def cancel_job(job_id: JobId, response: Response, svc: ServiceDep) -> Job:
    view = await _get(svc, job_id, frames=False)
    if view.state in JOB_TERMINAL:
        response.status_code = 200
        return job_resource(await _get(svc, job_id))
    try:
        return job_resource(await in_thread(svc.jobs.cancel, job_id))
    except JobNotFound:
        raise _not_found(job_id) from None


@router.post(
    "/jobs/{job_id}/retry",
    operation_id="retryJob",
    summary="Queue a job's failed and canceled frames again",
    response_model=Job,
    status_code=202,
    responses=RETRY_RESPONSES,
)
async def retry_job(job_id: JobId, svc: ServiceDep) -> Job:
    try:
        return job_resource(await in_thread(svc.jobs.retry, job_id))
    except JobNotFound:
        raise _not_found(job_id) from None
    except MeshesGone as exc:
        raise ApiError(409, "conflict", str(exc), field="mesh.file") from None
    except JobConflict:
        raise ApiError(
            409, "conflict", f"job {job_id!r} has no failed or canceled frame to retry"
        ) from None


@router.delete(
    "/jobs/{job_id}",
    operation_id="deleteJob",
    summary="Cancel a job and remove it, its events and its frames",
    status_code=204,
    response_class=Response,
    responses=DELETE_RESPONSES,
)
async def delete_job(job_id: JobId, svc: ServiceDep) -> Response:
    try:
        await in_thread(svc.jobs.delete, job_id)
    except JobNotFound:
        raise _not_found(job_id) from None
    return Response(status_code=204)
