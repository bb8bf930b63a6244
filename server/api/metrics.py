"""The metrics resource: ``GET /metrics``, the Prometheus text exposition of the app's registry."""

from __future__ import annotations

import anyio
from fastapi import APIRouter, Response

from .deps import ServiceDep
from .schemas import Error
from .security import Authorized

router = APIRouter(tags=["service"], dependencies=[Authorized])


@router.get(
    "/metrics",
    operation_id="fetchMetrics",
    summary="Prometheus metrics: requests, render times, queue depth, errors, job frames",
    response_class=Response,
    responses={
        200: {
            "description": "Prometheus text exposition format",
            "content": {"text/plain": {"schema": {"type": "string"}}},
        },
        401: {"model": Error, "description": "The service has a token and the request lacks it."},
        500: {"model": Error, "description": "An unexpected error."},
    },
)
async def fetch_metrics(svc: ServiceDep) -> Response:
    m = svc.metrics
    # job gauges are read from the job store when scraped, so they cannot drift from it
    totals, workers = await anyio.to_thread.run_sync(svc.jobs.frame_totals)
    for state, n in totals.items():
        m.job_frames.labels(state).set(n)
    m.job_workers.set(workers)
    return Response(m.exposition(), media_type=m.content_type)
