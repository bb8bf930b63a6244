"""The metrics resource: ``GET /metrics``, the Prometheus text exposition of the app's registry."""

from __future__ import annotations

from fastapi import APIRouter, Response

from .deps import ServiceDep
from .schemas import Error
from .security import Authorized

router = APIRouter(tags=["service"], dependencies=[Authorized])


@router.get(
    "/metrics",
    operation_id="fetchMetrics",
    summary="Prometheus metrics: requests, render times, queue depth, errors",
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
    return Response(svc.metrics.exposition(), media_type=svc.metrics.content_type)
