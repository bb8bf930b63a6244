"""The health resource: ``GET /v1/health``, open without a token (for probes)."""

from __future__ import annotations

from fastapi import APIRouter

from .deps import ServiceDep
from .schemas import Error, Health, Limits, QueueState

router = APIRouter(prefix="/v1", tags=["service"])


@router.get(
    "/health",
    operation_id="fetchHealth",
    summary="Liveness, queue state and limits",
    response_model=Health,
    responses={500: {"model": Error, "description": "An unexpected error."}},
)
async def fetch_health(svc: ServiceDep) -> Health:
    pool = svc.pool
    return Health(
        status="ok",
        version=svc.version,
        queue=QueueState(
            devices=len(pool.renderers),
            running=pool.running,
            waiting=pool.waiting,
            capacity=pool.capacity,
        ),
        limits=Limits(**svc.settings.public_limits()),
        render_timeout_s=svc.settings.render_timeout_s,
    )
