"""Response bodies of the HTTP API (the request body is the scene model of render/scene.py).

Every error of every endpoint has the one :class:`Error` body; openapi.yaml carries these models
as components and tests/contract/ keeps the two in agreement.
"""

from __future__ import annotations

from typing import Any, Literal

from pydantic import BaseModel, ConfigDict, Field

from ..jobs.states import FrameState, JobState

ErrorCode = Literal[
    "bad_request",
    "validation_error",
    "limit_exceeded",
    "payload_too_large",
    "unsupported_media_type",
    "unauthorized",
    "not_found",
    "method_not_allowed",
    "queue_full",
    "render_timeout",
    "render_failed",
    "conflict",
    "not_ready",
    "not_acceptable",
    "insufficient_storage",
    "degraded",
    "internal_error",
]


class _Body(BaseModel):
    model_config = ConfigDict(extra="forbid")


class FieldError(_Body):
    """One problem with one field of the request."""

    field: str | None = Field(
        description="dotted path of the field in the scene document (pydantic's loc joined "
        "with '.', e.g. 'camera.width'); null for the document as a whole"
    )
    message: str
    type: str = Field(description="machine-readable kind, e.g. 'less_than_equal'")
    limit: int | float | str | None = Field(
        default=None, description="the bound that was violated, where there is one"
    )


class Error(_Body):
    """The body of every 4xx and 5xx response."""

    code: ErrorCode = Field(description="machine-readable error kind")
    message: str = Field(description="what went wrong and, where possible, how to fix it")
    field: str | None = Field(
        default=None, description="the offending field (the first one, when there are several)"
    )
    limit: int | float | str | None = Field(default=None, description="the limit exceeded")
    setting: str | None = Field(
        default=None, description="the service setting that sets that limit, e.g. 'max_pixels'"
    )
    errors: list[FieldError] = Field(
        default_factory=list, description="every field error found (validation errors)"
    )
    request_id: str | None = Field(default=None, description="the X-Request-Id of the request")


class Limits(_Body):
    """The limits this service enforces before a render is queued."""

    max_pixels: int
    max_vertices: int
    max_grid_cells: int
    max_march_steps: int
    max_sample_rays: int = Field(
        description="pixels x render.samples^2: an antialiased frame's rays at the most"
    )
    max_mesh_file_bytes: int
    max_body_bytes: int
    max_scene_bytes: int
    max_mesh_upload_bytes: int = Field(description="size of one file for POST /v1/meshes")


class QueueState(_Body):
    """Renders on the devices and waiting for one."""

    devices: int = Field(description="renderers, one render at a time each")
    running: int
    waiting: int
    capacity: int = Field(description="running plus waiting renders accepted; beyond it: 503")


class FrameCounts(_Body):
    """How many of a job's frames are in each state."""

    queued: int = 0
    running: int = 0
    done: int = 0
    failed: int = 0
    canceled: int = 0


class JobsHealth(_Body):
    """The job queue: its mode, how many frames it renders at once, its frames by state."""

    mode: Literal["embedded", "farm"]
    workers: int = Field(
        description="frames rendered at once: one per device (embedded), the RQ workers "
        "registered on the farm's queue, counted every few seconds (farm; at least 1)"
    )
    frames: FrameCounts = Field(description="frames of every stored job, by state")


class HealthReason(_Body):
    """One reason the service is degraded: the part concerned, and what is wrong, in words
    (never a server path or a Redis URL)."""

    component: Literal["storage", "redis", "workers"] = Field(
        description="storage: the job store's or the frames' disk (full, under "
        "min_free_disk_bytes, or not writable); redis: the farm's Redis does not answer; "
        "workers: no farm worker has a live heartbeat"
    )
    reason: str = Field(description="what is wrong, and what it stops")


class Health(_Body):
    """Liveness and readiness of the service."""

    status: Literal["ok", "degraded"] = Field(
        description="'ok', or 'degraded' while something needs an operator (reasons says "
        "what): a disk of the job store or of the frames full (a write failed with no success "
        "since), under min_free_disk_bytes or not writable; in farm mode Redis unreachable or "
        "no live worker. The service still answers reads, and renders."
    )
    reasons: list[HealthReason] = Field(
        default_factory=list,
        description="what makes the status 'degraded', by component (empty when ok)",
    )
    problems: list[str] = Field(
        default_factory=list,
        description="the reasons' words alone (empty when ok)",
    )
    version: str
    queue: QueueState
    jobs: JobsHealth
    limits: Limits
    render_timeout_s: float


class Device(_Body):
    """One OpenCL device visible to the service."""

    platform: str
    device: str
    type: str = Field(description="OpenCL device type, e.g. 'CPU' or 'GPU'")
    selected: bool = Field(description="whether a renderer of this service runs on it")


class DeviceList(_Body):
    """The OpenCL devices visible to the service."""

    devices: list[Device]


class RenderCheck(_Body):
    """What a render of the scene would cost, without rendering it."""

    ok: Literal[True] = Field(
        description="always true: a scene that a render would refuse gets that render's error"
    )
    method: str = Field(
        description="'grid', 'march' or 'segment': the method the render would run "
        "(render.method 'auto' resolved)"
    )
    method_reason: str | None = Field(
        default=None,
        description="render.method 'auto': what it chose and why (the cost model's "
        "prediction); null for a method set in the scene",
    )
    width: int
    height: int
    pixels: int
    vertices: int
    cells: int | None = Field(
        description="dense grid cells (grid method; with grid.resolution 'auto', of the "
        "finest grid it can choose, 160 cells along the box: the render may take fewer); "
        "null for march and segment"
    )
    grid_shape: list[int] | None = Field(
        description="cells along x, y, z, as for cells; null for march and segment"
    )
    memory_bytes_estimate: int | None = Field(description="device memory the render needs")
    kernel_spec: dict[str, Any] = Field(
        description="the compile-time facts that select the kernel variant for this scene"
    )
    channels: list[str] = Field(description="EXR channels the frame would have")
    limits: Limits


# -- jobs (animations): the job resource and its frames
class JobTimings(_Body):
    """When the job was submitted, started and finished (Unix seconds)."""

    created_at: float
    started_at: float | None = Field(description="the first frame's start; null before it")
    finished_at: float | None = Field(
        description="when the job reached its terminal state; null before"
    )
    elapsed_s: float | None = Field(
        description="finished_at (or now, while it runs) minus started_at; null before a start"
    )


class JobLinks(_Body):
    """Where the job's parts are."""

    self: str
    frames: str = Field(description="every frame, streamed (Accept: multipart/mixed)")
    events: str = Field(description="the event log (text/event-stream)")
    cancel: str
    retry: str


class JobFrame(_Body):
    """One frame of a job."""

    frame: int = Field(
        description="the frame number: the job's first_frame plus the frame's index in the job "
        "document (0, 1, ... by default; 1001, 1002, ... with first_frame 1001); its URL is "
        "/v1/jobs/{job_id}/frames/{frame}"
    )
    state: FrameState
    attempts: int = Field(description="times the frame was started (a restart counts)")
    failures: int = Field(description="failed tries since the last retry")
    error: str | None = Field(
        description="why the last try failed, in words (never an exception's type, message or "
        "a server path: the server log has those, under the task it names)"
    )
    started_at: float | None = Field(description="start of the last attempt (Unix seconds)")
    finished_at: float | None = Field(description="end of the last attempt (Unix seconds)")
    render_s: float | None = Field(description="the renderer's time for the frame")
    total_s: float | None = Field(
        description="task start to file written (render, EXR encoding, write)"
    )
    worker: str | None = Field(description="the worker that rendered it")
    bytes: int | None = Field(description="size of the EXR file, once done")
    sha256: str | None = Field(description="SHA-256 of the EXR file (its ETag), once done")
    href: str = Field(description="GET it for the EXR (409 until it is done)")


class JobSummary(_Body):
    """A job without its frame list (GET /v1/jobs)."""

    id: str
    name: str
    priority: int
    state: JobState
    cancel_requested: bool
    frame_count: int
    first_frame: int = Field(
        description="the number of the first frame (the document's first_frame): the frames "
        "are first_frame ... first_frame + frame_count - 1"
    )
    method_reason: str | None = Field(
        default=None,
        description="render.method 'auto': the method every frame that says 'auto' runs, "
        "chosen once for the whole job on the first such frame (so an animation never "
        "switches methods between frames), and why (the cost model's prediction, as "
        "POST /v1/render/check's method_reason); null when no frame says 'auto'",
    )
    counts: FrameCounts
    progress: float = Field(description="done frames / frame_count, from 0 to 1")
    eta_s: float | None = Field(
        description="estimated seconds until the last frame is done; null until a frame is"
    )
    timings: JobTimings
    links: JobLinks


class Job(JobSummary):
    """The job resource (GET /v1/jobs/{job_id})."""

    attempts: int = Field(description="frame starts over all frames (restarts and retries count)")
    frames: list[JobFrame]


class JobList(_Body):
    """Jobs, newest first."""

    jobs: list[JobSummary]
    limit: int
    offset: int


def error_doc(description: str, headers: dict[str, Any] | None = None) -> dict[str, Any]:
    """An OpenAPI response entry with the Error body (and optional documented headers)."""
    out: dict[str, Any] = {"model": Error, "description": description}
    if headers:
        out["headers"] = headers
    return out


def header_doc(description: str, type_: str = "string") -> dict[str, Any]:
    """An OpenAPI response header entry."""
    return {"description": description, "schema": {"type": type_}}


#: the 401 and 500 of every route behind the token
UNAUTHORIZED_DOC = error_doc(
    "The service has a token and the request does not carry it.",
    {"WWW-Authenticate": header_doc("Bearer")},
)
INTERNAL_ERROR_DOC = error_doc("An unexpected error; the body carries only the request id.")
