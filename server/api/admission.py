"""The admission gates of a scene, shared by the render routes and the jobs route.

The order of the gates is the order of their cost: auth (a dependency), body size and media
type while reading (uploads.py), the scene model, the cheap limits (pixels, vertices, march
steps), then the grid-cell limit from the scene's estimate (render/estimate.py), and only then
the queue. A job's frames pass the same gates one by one (api/jobs.py), so a frame that would
be refused by POST /v1/render is refused at submission.
"""

from __future__ import annotations

import json

import anyio
from fastapi import Request
from pydantic import ValidationError

from ..render.estimate import Estimate, estimate
from ..render.mesh import AttributeConflict, apply_points
from ..render.scene import Scene
from ..render.scheduler import QueueFull
from .deps import Service
from .errors import ApiError, validation_api_error
from .meshfile import MeshFileError, TooManyVertices, read_points
from .uploads import BodyLimits, SceneUpload, read_scene_upload


def body_limits(svc: Service) -> BodyLimits:
    s = svc.settings
    return BodyLimits(s.max_body_bytes, s.max_scene_bytes, s.max_mesh_file_bytes)


def limit_error(field: str, message: str, limit: int, setting: str) -> ApiError:
    return ApiError(
        422,
        "limit_exceeded",
        f"{message} is over the limit of {limit} (setting {setting})",
        field=field,
        limit=limit,
        setting=setting,
    )


def build_scene(upload: SceneUpload, max_vertices: int) -> Scene:
    """The validated scene; an uploaded mesh file's points replace mesh.vertices, and its
    per-point radius and strength the document's single numbers (render.mesh.apply_points:
    a per-vertex list in the document with the same attribute in the file is a 422)."""
    try:
        if upload.mesh_file is None:
            return Scene.model_validate_json(upload.scene_json, strict=True)
        try:
            doc = json.loads(upload.scene_json)
        except (ValueError, UnicodeDecodeError):
            raise ApiError(
                422, "validation_error", "the scene part is not valid JSON", field="scene"
            ) from None
        if not isinstance(doc, dict) or not isinstance(doc.get("mesh", {}), dict):
            raise ApiError(
                422,
                "validation_error",
                "the scene part must be a JSON object whose mesh (if given) is an object",
                field="scene",
            )
        try:
            points = read_points(upload.mesh_file, max_vertices)
        except TooManyVertices as exc:
            raise limit_error(
                "mesh.vertices", f"{exc.count} vertices", max_vertices, "max_vertices"
            ) from None
        except MeshFileError as exc:
            raise ApiError(422, "validation_error", str(exc), field="mesh") from None
        try:
            apply_points(doc, points)
        except AttributeConflict as exc:
            raise ApiError(422, "validation_error", str(exc), field=exc.field) from None
        return Scene.model_validate_json(json.dumps(doc), strict=True)
    except ValidationError as exc:
        raise validation_api_error(exc) from None


def check_cheap_limits(scene: Scene, svc: Service) -> None:
    """The limits a scene's numbers show at once: pixels, vertices, march steps."""
    s = svc.settings
    cam = scene.camera
    pixels = cam.width * cam.height
    if pixels > s.max_pixels:
        raise limit_error(
            "camera",
            f"camera.width * camera.height = {cam.width} * {cam.height} = {pixels} pixels",
            s.max_pixels,
            "max_pixels",
        )
    n = len(scene.mesh.vertices)
    if n > s.max_vertices:
        raise limit_error("mesh.vertices", f"{n} vertices", s.max_vertices, "max_vertices")
    n = scene.render.samples
    if n > 1 and pixels * n * n > s.max_sample_rays:
        raise limit_error(
            "render.samples",
            f"camera.width * camera.height * render.samples^2 = {pixels} * {n}^2 = "
            f"{pixels * n * n} rays (every pixel refined, the frame's worst case)",
            s.max_sample_rays,
            "max_sample_rays",
        )
    if scene.render.method == "march" and scene.render.march.steps > s.max_march_steps:
        raise limit_error(
            "render.march.steps",
            f"render.march.steps = {scene.render.march.steps}",
            s.max_march_steps,
            "max_march_steps",
        )


def check_cost_limits(scene: Scene, est: Estimate, svc: Service) -> None:
    """The grid-cell limit (max_grid_cells), from the estimate's dense grid."""
    cells = est.cells_dense
    limit = svc.settings.max_grid_cells
    if est.method == "grid" and cells > limit:
        shape = "x".join(str(c) for c in est.grid_shape)
        raise limit_error(
            "render.grid.resolution",
            f"render.grid.resolution = {scene.render.grid.resolution} gives a grid of up to "
            f"{shape or cells} = {cells} cells, which",
            limit,
            "max_grid_cells",
        )


async def admit(
    request: Request, svc: Service, shed: bool = False, upload: SceneUpload | None = None
) -> tuple[Scene, Estimate]:
    """Every gate up to the queue; the scene and its cost estimate.

    With ``shed``, a full queue is answered right after the body is read (never before: a
    response to a body still being sent gets the connection reset under the client), so a
    refused request costs no validation and no estimate. ``upload``: the body, when the
    caller has read it already. Validation and the estimate run on a worker thread: a scene of
    200,000 vertices takes a while to validate, and the event loop serves everyone else."""
    if upload is None:
        upload = await read_scene_upload(request, body_limits(svc))
    if shed:
        try:
            svc.scheduler.admit_or_raise()
        except QueueFull as exc:
            raise queue_full_error(svc, exc) from None
    scene = await anyio.to_thread.run_sync(build_scene, upload, svc.settings.max_vertices)
    check_cheap_limits(scene, svc)
    est = await anyio.to_thread.run_sync(estimate, scene)
    check_cost_limits(scene, est, svc)
    return scene, est


def queue_full_error(svc: Service, exc: QueueFull) -> ApiError:
    return ApiError(
        503,
        "queue_full",
        f"{exc.reason}; retry after {exc.retry_after_s} s",
        limit=svc.scheduler.capacity,
        setting="queue_size",
        headers={"Retry-After": str(exc.retry_after_s)},
    )
