"""``isomarch-server worker``: render frames of farm jobs taken from RQ on a Redis.

One process holds one Renderer (one OpenCL context, its built programs) for its whole life and
renders every frame it takes with it, so the frames of a job after the first reuse the job's
compiled program. RQ's SimpleWorker (:func:`.jobs.farm.worker_class`) runs each job in this
process (no fork per job, which would throw the context away). Settings come from the same
``ISOMARCH_*`` variables and settings file as the service; the flags override them. A Redis
that cannot be reached, a bad setting or a missing device ends the command with a message and
a non-zero status; once it runs, a Redis that goes away is not the end: the command supervises
RQ's worker loop (:func:`.jobs.farm.run_worker`), waits for Redis with a capped backoff (0.5 s
doubled up to 2 s, said at once and then every 30 s), and takes frames again in the same
process; a frame that renders meanwhile finishes, and its report waits for Redis.

SIGTERM or Ctrl-C: the frame in progress is finished, then the worker exits. A worker killed
outright (SIGKILL, a crash, a lost machine) stops renewing its frame's lease and its
heartbeat; the service then renders that frame again elsewhere and stops counting the worker,
both within one lease.
"""

from __future__ import annotations

import logging
import os
import socket
from pathlib import Path
from typing import Annotated, Any

import typer
from pydantic import ValidationError

from .command_line import LOG_DATEFMT, LOG_FORMAT, fail, settings_error


def _fail(message: str, code: int = 2) -> typer.Exit:
    return fail(message, code, command="worker")


def worker_command(
    redis_url: Annotated[
        str | None,
        typer.Option(
            "--redis",
            help="Redis of the farm, e.g. redis://host:6379/0 (default: settings redis_url)",
        ),
    ] = None,
    device: Annotated[
        str | None,
        typer.Option(
            help="OpenCL device (substring of platform or device name) "
            "(default: the first of settings devices)"
        ),
    ] = None,
    storage_root: Annotated[
        Path | None,
        typer.Option(
            help="where frames are written: the service's storage root, as this machine "
            "mounts it (default: settings storage_root)"
        ),
    ] = None,
    queue: Annotated[
        str | None,
        typer.Option(
            help="farm queue name, the service's farm_queue (default: settings farm_queue, "
            "ISOMARCH_FARM_QUEUE, itself 'isomarch')"
        ),
    ] = None,
    lease_s: Annotated[
        float | None,
        typer.Option(
            min=0.5,
            help="lease this worker holds on a frame, and the life of its heartbeat, renewed "
            "every third of it (default: the service's frame_lease_s, sent with each frame and "
            "kept in Redis)",
        ),
    ] = None,
    burst: Annotated[
        bool, typer.Option(help="exit when the queues are empty instead of waiting")
    ] = False,
    settings_file: Annotated[
        Path | None,
        typer.Option("--settings", help="TOML, JSON or YAML settings file, as for serve"),
    ] = None,
    log_level: Annotated[
        str | None, typer.Option(help="log level (default: settings log_level)")
    ] = None,
) -> None:
    """Render frames of farm jobs (RQ) until stopped."""
    from .jobs import farm
    from .settings import Settings, SettingsFileError

    overrides: dict[str, Any] = {
        k: v
        for k, v in {
            "redis_url": redis_url,
            "storage_root": storage_root,
            "settings_file": settings_file,
            "log_level": log_level,
        }.items()
        if v is not None
    }
    try:
        settings = Settings(**overrides)
    except ValidationError as exc:
        raise _fail(settings_error(exc)) from None
    except SettingsFileError as exc:
        raise _fail(str(exc)) from None
    if not settings.redis_url:
        raise _fail("give the farm's Redis: --redis URL (or ISOMARCH_REDIS_URL)")
    root = settings.frames_root

    logging.basicConfig(
        level=settings.log_level.upper(), format=LOG_FORMAT, datefmt=LOG_DATEFMT
    )

    try:
        conn = farm.connect(settings.redis_url)
    except farm.FarmUnavailable as exc:
        raise _fail(str(exc), code=1) from None
    try:
        root.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise _fail(f"cannot use storage root {root}: {exc.strerror}", code=1) from None

    from .render.engine import Renderer

    selector = device or settings.devices[0]
    try:
        renderer = Renderer(device=selector)
    except (ValueError, RuntimeError) as exc:
        raise _fail(f"cannot open device {selector!r}: {exc}", code=1) from None

    ctx = farm.WorkerContext(
        renderer=renderer,
        storage_root=root,
        connection=conn,
        lease_s=lease_s,
        default_lease_s=settings.frame_lease_s,
    )
    keys = farm.FarmKeys(queue or settings.farm_queue)
    typer.echo(
        f"worker {ctx.name}: {renderer.device_name}; queues {', '.join(keys.queues)} on "
        f"{farm.redacted(settings.redis_url)}; frames under {root}",
        err=True,
    )
    import redis

    try:
        # supervised: a Redis that goes away is waited for (backoff), and frames go on after
        farm.run_worker(
            ctx,
            keys,
            burst=burst,
            logging_level=settings.log_level.upper(),
            url=settings.redis_url,
            info={"pid": os.getpid(), "host": socket.gethostname(), "device": renderer.device_name},
        )
    except redis.RedisError as exc:  # only where the supervisor itself could not go on
        url = farm.redacted(settings.redis_url)
        raise _fail(f"lost Redis at {url}: {exc}", code=1) from None
