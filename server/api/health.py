"""The health resource: ``GET /v1/health``, open without a token (for probes).

The answer says ``ok``, or ``degraded`` with its ``reasons`` (component and words): a job store
or frames disk that is full, under ``min_free_disk_bytes`` or not writable; in farm mode a Redis
that does not answer a PING within :data:`REDIS_TIMEOUT_S`, or no worker with a live heartbeat.
Every check is cheap (a statvfs and an access(2) per disk, at most two short Redis round trips),
so a probe may ask every second.

The status code is a choice for probes. Plain ``GET /v1/health`` is a liveness probe: 200
whenever the process answers, degraded or not, because restarting the service mends neither a
full disk nor a Redis outage, and a liveness probe that fails on them only adds restarts.
``GET /v1/health?strict=1`` is the readiness probe (a load balancer's health check, k8s
``readinessProbe``): while degraded, 503 with the Error body of every error (code ``degraded``,
the reasons in its message), 200 with the Health body when ok.
"""

from __future__ import annotations

import os
from pathlib import Path
from typing import Annotated, Any

import anyio
from fastapi import APIRouter, Query, Request

from .deps import Service, ServiceDep
from .errors import ApiError
from .schemas import (
    Error,
    FrameCounts,
    Health,
    HealthReason,
    JobsHealth,
    Limits,
    QueueState,
)

router = APIRouter(prefix="/v1", tags=["service"])

#: the longest a health answer waits for the farm's Redis (connect, then each command); probes
#: commonly time out after 1 s, and this stays under it with both Redis round trips
REDIS_TIMEOUT_S = 0.4

HEALTH_DESCRIPTION = (
    "Always open (no token). 'status' is 'ok', or 'degraded' with 'reasons' (component and "
    "words: the job store's or the frames' disk full, under min_free_disk_bytes or not "
    "writable; in farm mode Redis not answering, or no worker with a live heartbeat). The "
    "checks are cheap: a probe may ask every second.\n\n"
    "Without 'strict' the answer is 200 even while degraded: a liveness probe (restarting the "
    "service mends neither a full disk nor a Redis outage). With strict=1 it is a readiness "
    "probe for load balancers and orchestrators: while degraded it answers 503, with the Error "
    "body (code 'degraded', every reason in its message)."
)


def _unwritable(path: Path) -> str | None:
    """Why the service could not write under ``path`` (None: it can). A directory not made
    yet (the frames' before the first frame) is judged by its nearest existing parent."""
    existing = path
    while not existing.exists():
        if existing.parent == existing:
            return None
        existing = existing.parent
    made = existing == path
    if not existing.is_dir():
        return "is not a directory" if made else "cannot be made: a file is in its way"
    if not os.access(existing, os.W_OK | os.X_OK):
        return "is not writable by the service" if made else "cannot be made: no write access"
    return None


def _storage_reasons(svc: Service, full: list[str]) -> list[HealthReason]:
    """The disks: ``full`` (what the job manager's StorageHealth says: full or low), and
    directories the service cannot write to."""
    out = [HealthReason(component="storage", reason=p) for p in full]
    dirs = {
        "the job store's directory": Path(svc.settings.data_dir),
        "the frames' directory": Path(svc.jobs.storage_root),
    }
    for name, path in dirs.items():
        why = _unwritable(path)
        if why is not None:
            out.append(HealthReason(component="storage", reason=f"{name} {why}"))
    return out


def _redis_client(request: Request, url: str) -> Any:
    """One client per app for the health checks (its pool reconnects after an outage), with
    timeouts that keep a probe's answer short whatever Redis does."""
    import redis
    from redis.backoff import NoBackoff
    from redis.retry import Retry

    client = getattr(request.app.state, "health_redis", None)
    if client is None:
        client = redis.Redis.from_url(
            url,
            socket_connect_timeout=REDIS_TIMEOUT_S,
            socket_timeout=REDIS_TIMEOUT_S,
            retry=Retry(NoBackoff(), 0),  # redis-py retries 3 times with backoff by default
        )
        request.app.state.health_redis = client
    return client


def _farm_reasons(request: Request, svc: Service) -> list[HealthReason]:
    """Farm mode: Redis answers a PING, and some worker's heartbeat key lives (read only: the
    job backend drops the dead workers' names)."""
    import redis

    from ..jobs.farm import FarmKeys

    settings = svc.settings
    keys = FarmKeys(settings.farm_queue)
    try:
        conn = _redis_client(request, settings.redis_url or "")
        conn.ping()
        names = sorted(conn.smembers(keys.workers))
        alive = 0
        if names:
            with conn.pipeline(transaction=False) as p:
                for name in names:
                    p.exists(keys.worker(name.decode() if isinstance(name, bytes) else name))
                alive = sum(1 for a in p.execute() if a)
    except (redis.RedisError, OSError, ValueError) as exc:
        # the URL is not named: it may carry a password (the job backend logs it, redacted)
        what = (
            f"did not answer within {REDIS_TIMEOUT_S} s"
            if isinstance(exc, redis.TimeoutError)
            else "cannot be reached"
        )
        return [
            HealthReason(
                component="redis",
                reason=f"the farm's Redis {what}: frames cannot be handed to workers, nor "
                "their reports heard",
            )
        ]
    if alive == 0:
        return [
            HealthReason(
                component="workers",
                reason=f"no farm worker has a live heartbeat on queue {settings.farm_queue!r}"
                " (start 'isomarch-server worker'): queued frames wait",
            )
        ]
    return []


def _reasons(request: Request, svc: Service) -> tuple[list[HealthReason], list[str]]:
    """Every reason to say degraded, and the words of those StorageHealth gave."""
    full = svc.jobs.storage.problems()
    out = _storage_reasons(svc, full)
    if svc.settings.jobs_mode == "farm":
        out += _farm_reasons(request, svc)
    return out, full


@router.get(
    "/health",
    operation_id="fetchHealth",
    summary="Liveness and readiness: status, reasons, render queue, job queue and limits",
    description=HEALTH_DESCRIPTION,
    response_model=Health,
    responses={
        200: {"description": "ok, or (without strict) degraded: the Health body says which"},
        422: {"model": Error, "description": "strict is not a boolean (1, 0, true, false...)."},
        500: {"model": Error, "description": "An unexpected error."},
        503: {
            "model": Error,
            "description": "strict=1 and the service is degraded: code 'degraded', the message "
            "gives every reason as 'component: reason' (without strict, the Health body has "
            "them by component)",
        },
    },
)
async def fetch_health(
    request: Request,
    svc: ServiceDep,
    strict: Annotated[
        bool,
        Query(
            description="readiness: answer 503 (the Error body, code 'degraded') while "
            "degraded; without it, 200 with the Health body whatever the status (liveness)"
        ),
    ] = False,
) -> Health:
    pool = svc.scheduler
    totals, workers = await anyio.to_thread.run_sync(svc.jobs.frame_totals)
    reasons, full = await anyio.to_thread.run_sync(_reasons, request, svc)
    if strict and reasons:
        raise ApiError(
            503,
            "degraded",
            "the service is degraded: " + "; ".join(f"{r.component}: {r.reason}" for r in reasons),
        )
    # HealthStatusMiddleware (app.py) adds StorageHealth's words to 'problems' itself (asking
    # it again): here only the others'
    return Health(
        status="degraded" if reasons else "ok",
        reasons=reasons,
        problems=[r.reason for r in reasons if r.reason not in full],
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
