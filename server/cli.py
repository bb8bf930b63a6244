"""``isomarch-server``: the service's command line (a typer app; one subcommand per verb).

``isomarch-server serve`` validates the settings and builds the renderers before it listens, so
a bad setting or a missing device ends it at once with a message that names the culprit.
"""

from __future__ import annotations

import logging
import logging.config
import sys
from pathlib import Path
from typing import Annotated, Any

import typer
from pydantic import ValidationError

from .command_line import fail, logging_config, settings_error

app = typer.Typer(
    help="isomarch render service: ray-traces implicit surfaces with OpenCL.",
    no_args_is_help=True,
    add_completion=False,
)


@app.callback()
def _root() -> None:
    """isomarch render service."""  # a callback keeps subcommands named even while only one


@app.command()
def serve(
    host: Annotated[str | None, typer.Option(help="address to listen on [settings: host]")] = None,
    port: Annotated[int | None, typer.Option(help="port to listen on [settings: port]")] = None,
    settings_file: Annotated[
        Path | None,
        typer.Option(
            "--settings",
            help="TOML, JSON or YAML settings file (ISOMARCH_* variables override it)",
        ),
    ] = None,
    log_level: Annotated[str | None, typer.Option(help="uvicorn log level")] = None,
) -> None:
    """Serve the HTTP API (uvicorn) with settings from ISOMARCH_* variables and a file."""
    import uvicorn

    from .app import create_app
    from .settings import Settings, SettingsFileError

    overrides: dict[str, Any] = {
        k: v
        for k, v in {
            "host": host, "port": port, "settings_file": settings_file, "log_level": log_level,
        }.items()
        if v is not None
    }
    try:
        settings = Settings(**overrides)
    except ValidationError as exc:
        raise fail(settings_error(exc)) from None
    except SettingsFileError as exc:
        raise fail(str(exc)) from None

    # One server per data directory, decided before any start-up work: a second server must
    # not open the job store, let alone requeue the frames the first one is rendering.
    from .jobs.lock import DataDirLock, DataDirLocked

    lock = DataDirLock(settings.data_dir, port=settings.port)
    try:
        lock.acquire()
    except DataDirLocked as exc:
        raise fail(str(exc), code=1) from None
    except OSError as exc:
        raise fail(
            f"cannot lock the data directory {settings.data_dir}: {exc.strerror or exc}", code=1
        ) from None

    if settings.jobs_mode == "farm":
        # the job manager's start needs the farm's Redis: without it, one line, not uvicorn's
        # traceback of a failed lifespan
        from .jobs.farm import FarmUnavailable, connect

        try:
            connect(str(settings.redis_url)).close()
        except FarmUnavailable as exc:
            lock.release()
            raise fail(f"farm mode: {exc}", code=1) from None

    log_config = logging_config(settings.log_level)
    logging.config.dictConfig(log_config)
    try:
        api = create_app(settings)
    except Exception as exc:  # no device, no platform, a kernel that does not build
        raise fail(f"cannot start the renderers ({settings.devices}): {exc}", code=1) from None

    uvicorn.run(
        api,
        host=settings.host,
        port=settings.port,
        log_level=settings.log_level,
        log_config=log_config,
        timeout_graceful_shutdown=5,
    )
    lock.release()
    sys.exit(0)


#: the first lines of openapi.yaml, before the exported document
OPENAPI_HEADER = """\
# The HTTP contract of the isomarch render service, exported from the app's own models and routes
# by `make openapi` (isomarch-server openapi): do not edit by hand. tests/contract diffs it against
# what the app serves, so a change to the API that was not exported fails there.
"""


def openapi_text() -> str:
    """openapi.yaml as `make openapi` writes it: the app's OpenAPI document in block YAML."""
    import json
    import tempfile

    import yaml

    from .app import create_app
    from .settings import Settings

    with tempfile.TemporaryDirectory() as data:
        # building the schema touches no device and opens no job store
        api = create_app(Settings(warmup=False, data_dir=Path(data)), renderers=[object()])  # type: ignore[list-item]
        doc = json.loads(json.dumps(api.openapi()))
    return OPENAPI_HEADER + yaml.safe_dump(doc, sort_keys=False, width=100, allow_unicode=True)


@app.command("openapi")
def openapi_command(
    output: Annotated[Path | None, typer.Option("-o", "--output", help="file to write")] = None,
) -> None:
    """Print (or write) the service's OpenAPI document: the source of openapi.yaml."""
    text = openapi_text()
    if output is None:
        typer.echo(text, nl=False)
    else:
        output.write_text(text)


@app.command("devices")
def devices_command(
    device: Annotated[
        str | None,
        typer.Option(help="the selector to try, as serve's devices setting takes it (e.g. gpu)"),
    ] = None,
) -> None:
    """List the OpenCL devices, whether each compiles a kernel, and the one the renderer takes;
    exit 1, saying why and what to install, when none does (make venv runs this)."""
    import pyopencl as cl

    from .render.device import NoUsableDevice, choose_device, describe, probe

    try:
        plats = cl.get_platforms()
    except cl.Error as exc:
        raise fail(f"no OpenCL platform: {exc}", 1, "devices") from None
    try:
        chosen: cl.Device | None = choose_device(device)
        problem = ""
    except (NoUsableDevice, ValueError) as exc:
        chosen, problem = None, str(exc)
    for plat in plats:
        for dev in plat.get_devices():
            why = probe(dev)
            mark = "*" if chosen is not None and dev.int_ptr == chosen.int_ptr else " "
            state = "compiles" if why is None else f"does not compile: {why}"
            typer.echo(f"{mark} {describe(dev)}: {state}")
    if chosen is None:
        raise fail(problem, 1, "devices")


# `isomarch-server render SCENE.json -o OUT.exr`: one frame locally, no server
from .render_command import render_command  # noqa: E402

app.command("render")(render_command)

# `isomarch-server worker --redis URL`: render farm frames taken from RQ (docs/farm.md)
from .worker_command import worker_command  # noqa: E402

app.command("worker")(worker_command)


def main() -> None:
    app()
