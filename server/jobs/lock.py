"""One server per data directory: an exclusive ``flock`` on ``<data_dir>/server.lock``.

``isomarch-server serve`` takes it before any start-up work (before the renderers, before the
job store is opened), and the app's lifespan takes it again before the job manager starts (its
start requeues the frames left running: a second server must never do that to a live one's
frames). The lock belongs to the process: the same process may take it more than once (serve,
then its app's lifespan, then a second life of that app) and it is released when the last
holder lets go, or when the process dies, however it dies (the kernel drops a dead process's
flocks: no stale lock to clean up after a kill -9). On NFS, flock is only as good as the
server's lock manager: give each server a data directory of its own there.

The file says who holds it (pid, host, since, and the port when serve knows it), for the
message of the server that is refused. The file is never removed (removing a lock file races
with the next taker); only its contents change.
"""

from __future__ import annotations

import errno
import fcntl
import json
import os
import socket
import threading
import time
from pathlib import Path
from typing import Any

LOCK_NAME = "server.lock"


class DataDirLocked(RuntimeError):
    """Another process holds the data directory; ``holder`` is what its lock file says."""

    def __init__(self, data_dir: Path, holder: dict[str, Any]) -> None:
        self.data_dir = data_dir
        self.holder = holder
        super().__init__(
            f"the data directory {data_dir} is in use by another server ({describe(holder)}): "
            "stop that one, or give this one another data_dir (ISOMARCH_DATA_DIR)"
        )


def describe(holder: dict[str, Any]) -> str:
    """'pid 123 on host h, port 8000, since 2025-01-01 12:00:00' (what is known of it)."""
    if not holder:
        return "its lock file does not say which"
    parts = [f"pid {holder.get('pid', '?')} on host {holder.get('host', '?')}"]
    if holder.get("port") is not None:
        parts.append(f"port {holder['port']}")
    since = holder.get("since")
    if isinstance(since, (int, float)):
        parts.append("since " + time.strftime("%Y-%m-%d %H:%M:%S", time.localtime(since)))
    return ", ".join(parts)


class _Held:
    def __init__(self, fd: int) -> None:
        self.fd = fd
        self.count = 0


_lock = threading.Lock()
_held: dict[str, _Held] = {}


class DataDirLock:
    """A hold on ``data_dir``'s lock; :meth:`acquire` raises :class:`DataDirLocked` when
    another process has it, and ``OSError`` when the file cannot be made (read-only, no
    space). A context manager."""

    def __init__(self, data_dir: Path, *, port: int | None = None) -> None:
        self.data_dir = Path(data_dir)
        self.path = self.data_dir / LOCK_NAME
        self.port = port
        self._key: str | None = None

    def acquire(self) -> DataDirLock:
        if self._key is not None:
            return self
        self.data_dir.mkdir(parents=True, exist_ok=True)
        key = os.path.realpath(self.path)
        with _lock:
            held = _held.get(key)
            if held is None:
                held = _Held(self._take())
                _held[key] = held
            held.count += 1
            self._key = key
        return self

    def _take(self) -> int:
        fd = os.open(self.path, os.O_RDWR | os.O_CREAT | os.O_CLOEXEC, 0o644)
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except OSError as exc:
            holder = _read(fd)
            os.close(fd)
            if exc.errno in (errno.EWOULDBLOCK, errno.EAGAIN, errno.EACCES):
                raise DataDirLocked(self.data_dir, holder) from None
            raise
        info = {"pid": os.getpid(), "host": socket.gethostname(), "since": time.time()}
        if self.port is not None:
            info["port"] = self.port
        try:
            os.ftruncate(fd, 0)
            os.pwrite(fd, (json.dumps(info) + "\n").encode(), 0)
        except OSError:
            pass  # a full disk: the lock holds all the same, only its note is missing
        return fd

    def release(self) -> None:
        key, self._key = self._key, None
        if key is None:
            return
        with _lock:
            held = _held.get(key)
            if held is None:
                return
            held.count -= 1
            if held.count <= 0:
                del _held[key]
                fcntl.flock(held.fd, fcntl.LOCK_UN)
                os.close(held.fd)

    def __enter__(self) -> DataDirLock:
        return self.acquire()

    def __exit__(self, *exc: object) -> None:
        self.release()


def _read(fd: int) -> dict[str, Any]:
    try:
        data = json.loads(os.pread(fd, 4096, 0) or b"{}")
    except (OSError, ValueError):
        return {}
    return data if isinstance(data, dict) else {}
