#!/usr/bin/env python3
"""Health probes of the isomarch image; the Dockerfile's HEALTHCHECK and the compose files run
this as ``isomarch-healthcheck``.

    isomarch-healthcheck            the probe of whatever this container runs (serve or worker)
    isomarch-healthcheck service    GET /v1/health of the service in this container
    isomarch-healthcheck worker     the worker process lives and its heartbeat is live in Redis
    ... worker --pid PID            that worker process only (several in one PID namespace)

Exit status 0 when healthy, 1 when not (Docker's contract); one line on stdout says why, and
``docker inspect`` shows it under State.Health.

**service**: ``GET http://127.0.0.1:<port>/v1/health`` (the route needs no token) must answer
200 with a JSON ``status``. The port is the serve process's ``--port``, else its
ISOMARCH_PORT, else 8000. The plain route is the liveness answer: 200 even while ``degraded``
(a full disk, Redis away), since restarting the container mends neither; the line printed
says ``degraded`` and why.

**worker**: ``isomarch-server worker`` has no probe of its own, so this reads what it already
writes: its heartbeat, the Redis key ``isomarch:<queue>:worker:<host>-<pid>`` that lives one
lease and that a thread renews every third of it (docs/farm.md, "What is in Redis"). Pid,
Redis URL and queue come from the worker process itself: its flags, else its ISOMARCH_*
environment, else its settings file, the way the worker reads them. A frozen worker (SIGSTOP,
a machine swapping itself to death) turns unhealthy within one lease, and so does every worker
while Redis is away (they keep running and take frames again when it is back).

Only the standard library is used for the service probe; the worker probe imports the
installed isomarch package (its Settings and its Redis key names), so the two cannot drift.
"""

from __future__ import annotations

import argparse
import importlib
import json
import os
import socket
import sys
import urllib.error
import urllib.request
from collections.abc import Iterator, Mapping, Sequence
from contextlib import contextmanager
from dataclasses import dataclass
from pathlib import Path
from types import ModuleType

PROC = Path("/proc")
#: each network step of a probe (connect, request); Docker's own timeout is the compose file's
TIMEOUT_S = 5.0
SCRIPT = "isomarch-server"


class Unhealthy(Exception):
    """The probe failed; the message is the line Docker shows."""


@dataclass(frozen=True)
class ServerProcess:
    """One ``isomarch-server`` process: its pid and the arguments after the script's name."""

    pid: int
    args: list[str]

    @property
    def command(self) -> str | None:
        """The subcommand (serve, worker, ...): the first argument that is not an option."""
        return next((a for a in self.args if not a.startswith("-")), None)

    def option(self, name: str) -> str | None:
        """The value of ``--name VALUE`` or ``--name=VALUE`` (the last one given wins)."""
        value = None
        for i, arg in enumerate(self.args):
            if arg == name and i + 1 < len(self.args):
                value = self.args[i + 1]
            elif arg.startswith(name + "="):
                value = arg[len(name) + 1 :]
        return value


def _argv(raw: bytes) -> list[str]:
    # /proc/<pid>/cmdline: arguments each ended by a NUL (an empty argument stays in place)
    return [a.decode("utf-8", "replace") for a in raw.split(b"\0")[:-1]]


def server_from_argv(pid: int, argv: Sequence[str]) -> ServerProcess | None:
    """The process if ``argv`` runs isomarch-server: as the script itself (argv[0]) or through
    its interpreter (``python .../isomarch-server ...``, the way a shebang line starts it)."""
    for i in (0, 1):
        if i < len(argv) and os.path.basename(argv[i]) == SCRIPT:
            return ServerProcess(pid, list(argv[i + 1 :]))
    return None


def server_processes(proc: Path = PROC) -> list[ServerProcess]:
    """Every isomarch-server process this PID namespace shows, by pid."""
    found = []
    for entry in proc.iterdir():
        if not entry.name.isdigit():
            continue
        try:
            raw = (entry / "cmdline").read_bytes()
        except OSError:  # gone meanwhile, or not ours to read
            continue
        server = server_from_argv(int(entry.name), _argv(raw))
        if server is not None:
            found.append(server)
    return sorted(found, key=lambda s: s.pid)


def process(pid: int, proc: Path = PROC) -> ServerProcess:
    try:
        raw = (proc / str(pid) / "cmdline").read_bytes()
    except OSError:
        raise Unhealthy(f"no process {pid}") from None
    server = server_from_argv(pid, _argv(raw))
    if server is None:
        raise Unhealthy(f"process {pid} is not isomarch-server: {' '.join(_argv(raw))!r}")
    return server


def environment(pid: int, proc: Path = PROC) -> dict[str, str]:
    """The environment process ``pid`` started with; this probe's own where it cannot be read
    (another user's process: in the image both run as the same uid)."""
    try:
        raw = (proc / str(pid) / "environ").read_bytes()
    except OSError:
        return dict(os.environ)
    env = {}
    for item in _argv(raw):
        key, sep, value = item.partition("=")
        if sep:
            env[key] = value
    return env


# ================================================================================== service
def check_service(port: int | str, host: str = "127.0.0.1") -> str:
    url = f"http://{host}:{port}/v1/health"
    try:
        with urllib.request.urlopen(url, timeout=TIMEOUT_S) as resp:
            body = resp.read()
    except urllib.error.HTTPError as exc:
        raise Unhealthy(f"GET {url}: HTTP {exc.code}") from None
    except (urllib.error.URLError, OSError) as exc:
        reason = getattr(exc, "reason", exc)
        raise Unhealthy(f"GET {url}: {reason}") from None
    try:
        doc = json.loads(body)
        status = doc["status"]
    except (ValueError, KeyError, TypeError):
        raise Unhealthy(f"GET {url}: 200 without a JSON status: {body[:200]!r}") from None
    if status == "ok":
        return f"service ok ({url})"
    if status == "degraded":
        why = doc.get("reasons") or doc.get("problems") or []
        return f"service degraded ({url}): {json.dumps(why)[:300]}"
    raise Unhealthy(f"GET {url}: status {status!r}")


def service_port(server: ServerProcess | None, env: Mapping[str, str]) -> str:
    if server is not None and server.option("--port"):
        return str(server.option("--port"))
    return env.get("ISOMARCH_PORT") or "8000"


# =================================================================================== worker
def _package(name: str) -> ModuleType:
    """A module of the installed service: isomarch.server.<name>, the project's namespace, or
    server.<name> where the package is installed under its folder's name."""
    try:
        return importlib.import_module(f"isomarch.server.{name}")
    except ModuleNotFoundError:
        return importlib.import_module(f"server.{name}")


@contextmanager
def _environ(env: Mapping[str, str]) -> Iterator[None]:
    """os.environ set to ``env`` for a while: Settings reads the environment it finds."""
    saved = dict(os.environ)
    os.environ.clear()
    os.environ.update(env)
    try:
        yield
    finally:
        os.environ.clear()
        os.environ.update(saved)


def worker_target(server: ServerProcess, env: Mapping[str, str]) -> tuple[str, str]:
    """(Redis URL, queue name) of a worker process, read the way ``isomarch-server worker``
    reads them: its flags over its ISOMARCH_* environment over its settings file."""
    settings_cls = _package("settings").Settings

    overrides = {
        key: value
        for key, value in {
            "redis_url": server.option("--redis"),
            "settings_file": server.option("--settings"),
        }.items()
        if value
    }
    with _environ({k: v for k, v in env.items() if k.startswith("ISOMARCH_")}):
        try:
            settings = settings_cls(**overrides)
        except Exception as exc:  # the worker itself would have refused to start
            raise Unhealthy(f"worker {server.pid}: its settings do not load: {exc}") from None
    if not settings.redis_url:
        raise Unhealthy(f"worker {server.pid}: no Redis URL (--redis or ISOMARCH_REDIS_URL)")
    return settings.redis_url, server.option("--queue") or settings.farm_queue


def check_worker(server: ServerProcess, env: Mapping[str, str], hostname: str) -> str:
    farm = _package("jobs.farm")
    url, queue = worker_target(server, env)
    name = f"{hostname}-{server.pid}"  # farm.WorkerContext's name of that process
    key = farm.FarmKeys(queue).worker(name)
    try:
        conn = farm.connect(url, socket_timeout=TIMEOUT_S)
    except farm.FarmUnavailable as exc:
        raise Unhealthy(f"worker {name}: {exc}") from None
    try:
        raw = conn.get(key)
    except Exception as exc:
        raise Unhealthy(f"worker {name}: reading {key}: {exc}") from None
    finally:
        conn.close()
    if raw is None:
        raise Unhealthy(f"worker {name}: no live heartbeat ({key} is absent or expired)")
    try:
        pid = json.loads(raw).get("pid")
    except (ValueError, AttributeError):
        pid = None
    if pid is not None and pid != server.pid:
        raise Unhealthy(f"worker {name}: {key} belongs to pid {pid}, another process")
    return f"worker {name} ok: heartbeat live on {farm.redacted(url)} (queue {queue})"


# ===================================================================================== main
def probe(mode: str, pid: int | None = None, proc: Path = PROC) -> str:
    """The healthy line, or :class:`Unhealthy`. ``auto`` looks at the processes of this PID
    namespace (a container's own) for a worker, else a serve."""
    if pid is not None:
        servers = [process(pid, proc)]
    elif mode == "service":
        # the container's environment is the service's: no need to look for the process
        return check_service(service_port(None, os.environ))
    else:
        servers = server_processes(proc)
    workers = [s for s in servers if s.command == "worker"]
    serves = [s for s in servers if s.command == "serve"]
    if mode == "auto":
        mode = "worker" if workers else "service" if serves else ""
        if not mode:
            raise Unhealthy("no isomarch-server serve or worker process in this container")
    if mode == "service":
        if not serves:
            raise Unhealthy(f"process {pid} is not isomarch-server serve")
        return check_service(service_port(serves[0], environment(serves[0].pid, proc)))
    if not workers:
        raise Unhealthy("no isomarch-server worker process" + (f" {pid}" if pid else ""))
    hostname = socket.gethostname()
    return "; ".join(check_worker(w, environment(w.pid, proc), hostname) for w in workers)


def main(argv: Sequence[str] | None = None) -> int:
    summary = (__doc__ or "").split("\n\n")[0]
    parser = argparse.ArgumentParser(prog="isomarch-healthcheck", description=summary)
    parser.add_argument("mode", nargs="?", default="auto", choices=["auto", "service", "worker"])
    parser.add_argument("--pid", type=int, help="probe this isomarch-server process only")
    parser.add_argument("--proc", type=Path, default=PROC, help=argparse.SUPPRESS)
    args = parser.parse_args(argv)
    try:
        print(probe(args.mode, args.pid, args.proc))
    except Unhealthy as exc:
        print(f"unhealthy: {exc}")
        return 1
    return 0


if __name__ == "__main__":
    sys.exit(main())
