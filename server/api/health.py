"""The health resource: ``GET /v1/health``, open without a token (for probes)."""

from __future__ import annotations

import anyio
from fastapi import APIRouter

from .deps import ServiceDep
from .schemas import Error, FrameCounts, Health, JobsHealth, Limits, QueueState

router = APIRouter(prefix="/v1", tags=["service"])


@router.get(
    "/health",
    operation_id="fetchHealth",
    summary="Liveness, render queue, job queue and limits",
    response_model=Health,
    responses={500: {"model": Error, "description": "An unexpected error."}},
)
async def fetch_health(svc: ServiceDep) -> Health:
    pool = svc.pool
    totals, workers = await anyio.to_thread.run_sync(svc.jobs.frame_totals)
    return Health(
        status="ok",
        version=svc.version,
        queue=QueueState(
            devices=len(pool.renderers),
            running=pool.running,
            waiting=pool.waiting,
            capacity=pool.capacity,
        ),
        jobs=JobsHealth(
            mode=svc.settings.jobs_mode, workers=workers, frames=FrameCounts(**totals)
        ),
        limits=Limits(**svc.settings.public_limits()),
        render_timeout_s=svc.settings.render_timeout_s,
    )
