"""What every ``isomarch-server`` command shares: its error line and exit, the message of
invalid settings, and the log format (a timestamp on every line).

A leaf module: cli.py, worker_command.py and render_command.py import it, and it imports none
of them (an import-linter contract in pyproject.toml).
"""

from __future__ import annotations

import typer
from pydantic import ValidationError


def fail(message: str, code: int = 2, command: str = "") -> typer.Exit:
    """Prints ``isomarch-server[ command]: message`` on stderr; the Exit to raise with
    ``code`` (2: bad usage or settings, 1: the environment failed)."""
    name = f"isomarch-server {command}" if command else "isomarch-server"
    typer.echo(f"{name}: {message}", err=True)
    return typer.Exit(code)


def settings_error(exc: ValidationError) -> str:
    """One line per invalid setting, with its ISOMARCH_* variable."""
    lines = ["invalid settings:"]
    for e in exc.errors(include_url=False, include_input=False):
        name = ".".join(str(p) for p in e["loc"]) or "(settings)"
        env = f" (ISOMARCH_{name.upper()})" if e["loc"] else ""
        lines.append(f"  {name}{env}: {e['msg']}")
    return "\n".join(lines)


#: every line the server logs: when (local time, milliseconds), how bad, which logger, what
LOG_FORMAT = "%(asctime)s.%(msecs)03d %(levelname)s %(name)s: %(message)s"
LOG_DATEFMT = "%Y-%m-%d %H:%M:%S"


def logging_config(level: str) -> dict[str, object]:
    """The logging of `serve`: the service's loggers and uvicorn's (its access log too), each
    line with a timestamp, on stderr."""
    level = level.upper()
    return {
        "version": 1,
        "disable_existing_loggers": False,
        "formatters": {
            "default": {"format": LOG_FORMAT, "datefmt": LOG_DATEFMT},
            "access": {
                "()": "uvicorn.logging.AccessFormatter",
                "fmt": LOG_FORMAT.replace(
                    "%(message)s",
                    '%(client_addr)s - "%(request_line)s" %(status_code)s',
                ),
                "datefmt": LOG_DATEFMT,
                "use_colors": False,
            },
        },
        "handlers": {
            "default": {
                "class": "logging.StreamHandler",
                "formatter": "default",
                "stream": "ext://sys.stderr",
            },
            "access": {
                "class": "logging.StreamHandler",
                "formatter": "access",
                "stream": "ext://sys.stderr",
            },
        },
        "loggers": {
            "uvicorn": {"handlers": ["default"], "level": level, "propagate": False},
            "uvicorn.error": {"level": level},
            "uvicorn.access": {"handlers": ["access"], "level": level, "propagate": False},
        },
        "root": {"handlers": ["default"], "level": level},
    }
