"""The meshes resource: mesh and point files (particle caches) stored once, named by job frames.

``POST /v1/meshes`` takes the file itself as the body (OBJ, PLY, NPY or NPZ, read with the same
readers as the render route's multipart ``mesh`` part: the format is told from the file's
magic, and a ``format`` query or a Content-Type that names one is checked against it), at most
``max_mesh_upload_bytes``. The file is read whole once, to refuse a bad one (422 naming the
problem) and to keep its points as read; it is stored under the SHA-256 of its bytes, so a
client knows a file's id before it uploads, asks ``HEAD /v1/meshes/{id}`` whether the service
has it, and never sends one twice (a second upload of the same bytes answers 200 with the
record, 201 the first time). A job frame names it as ``"mesh": {"file": "<id>"}``
(server/jobs/model.py). ``DELETE`` is refused (409) while a job that is not finished names the
file. The files live under the storage root (server/jobs/meshstore.py), where farm workers
read them; they survive restarts.
"""

from __future__ import annotations

import hashlib
from typing import Annotated, Any, Literal

from fastapi import APIRouter, Path, Query, Request, Response
from pydantic import BaseModel, ConfigDict, Field
from python_multipart.multipart import parse_options_header

from ..jobs.meshstore import MESH_ID, MeshInfo, MeshInUse, MeshMissing
from ..render.mesh import sniff_type
from .deps import ServiceDep, in_thread
from .errors import ApiError
from .meshfile import MeshFileError, TooManyVertices, read_points
from .schemas import INTERNAL_ERROR_DOC, UNAUTHORIZED_DOC, error_doc, header_doc
from .security import Authorized
from .uploads import declared_length, read_limited_body, too_large

router = APIRouter(prefix="/v1", tags=["meshes"], dependencies=[Authorized])

MeshFormat = Literal["obj", "ply", "npy", "npz"]

#: Content-Types that name a format; a generic one (or none) leaves it to the file's magic
MEDIA_TYPES: dict[str, str] = {
    "model/obj": "obj",
    "application/x-ply": "ply",
    "model/x-ply": "ply",
    "application/x-npy": "npy",
    "application/x-npz": "npz",
}
GENERIC_MEDIA_TYPES = frozenset({"", "application/octet-stream", "text/plain"})
#: named so that the refusal can say what to do instead
STL_MEDIA_TYPES = frozenset({"model/stl", "model/x.stl-binary", "model/x.stl-ascii",
                             "application/sla", "application/vnd.ms-pki.stl"})


class StoredMesh(BaseModel):
    """A stored mesh or point file."""

    model_config = ConfigDict(extra="forbid")

    id: str = Field(description="the SHA-256 of the file's bytes (64 lower-case hex digits): "
                    "what a job frame's mesh.file names")
    format: MeshFormat = Field(description="the file's format, from its contents")
    vertices: int = Field(description="points the file holds")
    bytes: int = Field(description="size of the file")
    created: float = Field(description="when it was first stored (Unix seconds)")
    attributes: list[Literal["radius", "strength"]] = Field(
        description="per-point attributes the file carries; they replace the single numbers "
        "of a frame's mesh section (a per-vertex list there as well is refused)"
    )
    href: str = Field(description="its URL, /v1/meshes/{id}")


class MeshList(BaseModel):
    """Stored files, oldest first."""

    model_config = ConfigDict(extra="forbid")

    meshes: list[StoredMesh]
    limit: int
    offset: int


def mesh_resource(info: MeshInfo) -> StoredMesh:
    return StoredMesh(
        id=info.id,
        format=info.format,  # type: ignore[arg-type]
        vertices=info.vertices,
        bytes=info.bytes,
        created=info.created,
        attributes=info.attributes,  # type: ignore[arg-type]
        href=_location(info.id),
    )


def _location(mesh_id: str) -> str:
    return f"/v1/meshes/{mesh_id}"


# -- documentation of the responses
_404 = error_doc("No stored file with that id (never uploaded, or deleted).")
_422_ID = error_doc("mesh_id is not a mesh id (the SHA-256 of the file: 64 lower-case hex digits).")
_507 = error_doc(
    "Insufficient Storage: the storage root's disk is full; nothing was stored or removed. "
    "Try again after Retry-After seconds.",
    {"Retry-After": header_doc("seconds to wait before trying again", "integer")},
)
_LOCATION = {"Location": header_doc("the file's URL, /v1/meshes/{id}")}

UPLOAD_REQUEST_BODY: dict[str, Any] = {
    "required": True,
    "description": "The file itself: OBJ (vertices; faces ignored), PLY (ascii or binary; "
    "vertex properties radius / pscale / scale and strength / density read as per-point "
    "attributes), NPY ((N, 3), (N, 4) with radius, (N, 5) with radius and strength) or NPZ "
    "(P or positions, radius / pscale, strength / density). The format is told from the "
    "contents; Content-Type may name it (model/obj, application/x-ply, application/x-npy, "
    "application/x-npz) or be application/octet-stream. STL is not read: convert it to PLY "
    "or OBJ. At most max_mesh_upload_bytes, and max_vertices points.",
    "content": {
        media: {"schema": {"type": "string", "format": "binary"}}
        for media in ("application/octet-stream", *MEDIA_TYPES)
    },
}

UPLOAD_RESPONSES: dict[int | str, dict[str, Any]] = {
    200: {
        "model": StoredMesh,
        "description": "The service has this file already (same SHA-256): its record, "
        "unchanged. Nothing was read or stored.",
        "headers": _LOCATION,
    },
    201: {"model": StoredMesh, "description": "The file, stored.", "headers": _LOCATION},
    400: error_doc("The body cannot be read (bad Content-Length)."),
    401: UNAUTHORIZED_DOC,
    413: error_doc(
        "The file is larger than max_mesh_upload_bytes (limit and setting say so); nothing "
        "was stored."
    ),
    415: error_doc(
        "The Content-Type names a format the service does not read (STL, or another type): "
        "send one of the documented types, or application/octet-stream."
    ),
    422: error_doc(
        "The file cannot be read (field body: the message says why, e.g. a PLY header without "
        "end_header, a vertex with 2 coordinates, a negative radius at index 17), has more "
        "points than max_vertices (code limit_exceeded), or its contents are not the format "
        "that format or Content-Type names (field format or Content-Type)."
    ),
    500: INTERNAL_ERROR_DOC,
    507: _507,
}

MeshId = Annotated[
    str,
    Path(
        pattern=MESH_ID.pattern,
        min_length=64,
        max_length=64,
        description="the file's id: the SHA-256 of its bytes, as POST /v1/meshes answered it",
    ),
]


def _declared_format(request: Request, query: str | None) -> tuple[str | None, str]:
    """The format the request names (query first, then Content-Type), and where it said so."""
    if query is not None:
        return query, "format"
    media, _ = parse_options_header(request.headers.get("content-type"))
    name = media.decode("latin-1").strip().lower()
    if name in GENERIC_MEDIA_TYPES:
        return None, "Content-Type"
    if name in MEDIA_TYPES:
        return MEDIA_TYPES[name], "Content-Type"
    shown = name[:60]
    hint = (
        "STL is not read: convert it to PLY or OBJ first"
        if name in STL_MEDIA_TYPES
        else "send application/octet-stream (the format is told from the file) or one of "
        + ", ".join(MEDIA_TYPES)
    )
    raise ApiError(
        415,
        "unsupported_media_type",
        f"Content-Type {shown!r} is not a mesh format the service reads: {hint}",
        field="Content-Type",
    )


def _check_format(declared: str | None, where: str, data: bytes) -> str:
    """The file's format: from its magic (NPY, NPZ, PLY; anything else is read as OBJ, the
    render route's rule), which must agree with a declared one."""
    found = sniff_type(data)
    if declared is not None and declared != found:
        said = "does not start with a recognised magic" if found == "obj" else (
            f"is a {found.upper()} file")
        raise ApiError(
            422,
            "validation_error",
            f"{where} says {declared.upper()} but the file {said}",
            field=where,
        )
    return found


def _read(data: bytes, max_vertices: int) -> Any:
    try:
        return read_points(data, max_vertices)
    except TooManyVertices as exc:
        raise ApiError(
            422,
            "limit_exceeded",
            f"the file has {exc.count} points, which is over the limit of {exc.limit} "
            "(setting max_vertices)",
            field="body",
            limit=exc.limit,
            setting="max_vertices",
        ) from None
    except MeshFileError as exc:
        raise ApiError(422, "validation_error", str(exc), field="body") from None


# -- the routes
@router.post(
    "/meshes",
    operation_id="submitMesh",
    summary="Store a mesh or point file (a particle cache) under its SHA-256",
    status_code=201,
    response_model=StoredMesh,
    responses=UPLOAD_RESPONSES,
    openapi_extra={"requestBody": UPLOAD_REQUEST_BODY},
)
async def submit_mesh(
    request: Request,
    response: Response,
    svc: ServiceDep,
    format: Annotated[
        MeshFormat | None,
        Query(description="the file's format, checked against its contents (default: told "
              "from them)"),
    ] = None,
) -> StoredMesh:
    limit = svc.settings.max_mesh_upload_bytes
    declared = declared_length(request)
    if declared is not None and declared > limit:
        raise too_large("the mesh file", "body", limit, "max_mesh_upload_bytes")
    named, where = _declared_format(request, format)
    data = await read_limited_body(request, limit, "the mesh file", "max_mesh_upload_bytes")
    file_format = _check_format(named, where, data)
    mesh_id = hashlib.sha256(data).hexdigest()
    info = await in_thread(svc.jobs.meshes.info, mesh_id)
    created = False
    if info is None:
        points = await in_thread(_read, data, svc.settings.max_vertices)
        info, created = await in_thread(svc.jobs.put_mesh, mesh_id, data, file_format, points)
    response.status_code = 201 if created else 200
    response.headers["Location"] = _location(mesh_id)
    return mesh_resource(info)


@router.get(
    "/meshes",
    operation_id="listMeshes",
    summary="Stored mesh and point files, oldest first",
    response_model=MeshList,
    responses={
        401: UNAUTHORIZED_DOC,
        422: error_doc("limit or offset is out of range."),
        500: INTERNAL_ERROR_DOC,
    },
)
async def list_meshes(
    svc: ServiceDep,
    limit: Annotated[int, Query(ge=1, le=10000, description="files per page")] = 1000,
    offset: Annotated[int, Query(ge=0, le=2**31 - 1, description="files to skip")] = 0,
) -> MeshList:
    found = await in_thread(svc.jobs.meshes.list)
    return MeshList(
        meshes=[mesh_resource(m) for m in found[offset : offset + limit]],
        limit=limit,
        offset=offset,
    )


def _not_found(mesh_id: str) -> ApiError:
    return ApiError(
        404,
        "not_found",
        f"no stored mesh file {mesh_id}: upload it with POST /v1/meshes",
        field="mesh_id",
    )


@router.get(
    "/meshes/{mesh_id}",
    operation_id="fetchMesh",
    summary="A stored file's record: format, points, size",
    response_model=StoredMesh,
    responses={401: UNAUTHORIZED_DOC, 404: _404, 422: _422_ID, 500: INTERNAL_ERROR_DOC},
)
async def fetch_mesh(mesh_id: MeshId, svc: ServiceDep) -> StoredMesh:
    info = await in_thread(svc.jobs.meshes.info, mesh_id)
    if info is None:
        raise _not_found(mesh_id)
    return mesh_resource(info)


@router.head(
    "/meshes/{mesh_id}",
    operation_id="checkMesh",
    summary="Whether the service has a file (200) or not (404), without a body",
    response_class=Response,
    responses={
        200: {
            "description": "The file is stored (a client need not upload it).",
            "headers": {"X-Isomarch-Vertices": header_doc("points the file holds", "integer")},
        },
        401: UNAUTHORIZED_DOC,
        404: _404,
        422: _422_ID,
        500: INTERNAL_ERROR_DOC,
    },
)
async def check_mesh(mesh_id: MeshId, svc: ServiceDep) -> Response:
    info = await in_thread(svc.jobs.meshes.info, mesh_id)
    if info is None:
        raise _not_found(mesh_id)
    return Response(status_code=200, headers={"X-Isomarch-Vertices": str(info.vertices)})


@router.delete(
    "/meshes/{mesh_id}",
    operation_id="deleteMesh",
    summary="Remove a stored file no unfinished job names",
    status_code=204,
    response_class=Response,
    responses={
        204: {"description": "The file is removed."},
        401: UNAUTHORIZED_DOC,
        404: _404,
        409: error_doc(
            "A job that is not finished (queued or running) names the file; the message lists "
            "them. Cancel or delete them, or wait for them to finish. A finished job that "
            "named it keeps its frames, but its retry is refused until the file is uploaded "
            "again."
        ),
        422: _422_ID,
        500: INTERNAL_ERROR_DOC,
        507: _507,
    },
)
async def delete_mesh(mesh_id: MeshId, svc: ServiceDep) -> Response:
    try:
        await in_thread(svc.jobs.delete_mesh, mesh_id)
    except MeshMissing:
        raise _not_found(mesh_id) from None
    except MeshInUse as exc:
        shown = ", ".join(exc.jobs[:5]) + (f" and {len(exc.jobs) - 5} more" if len(exc.jobs) > 5
                                           else "")
        raise ApiError(
            409,
            "conflict",
            f"mesh file {mesh_id} is named by {len(exc.jobs)} job(s) that are not finished: "
            f"{shown}; cancel or delete them first, or wait for them to finish",
            field="mesh_id",
        ) from None
    return Response(status_code=204)
