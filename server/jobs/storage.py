"""A full disk is a state of the service, not an internal error.

When the disk under the job store (SQLite: ``database or disk is full``) or under the frames
(``OSError`` ENOSPC or EDQUOT) is full, the job manager raises :class:`StorageFull` (the HTTP
layer answers 507 Insufficient Storage with Retry-After) and :class:`StorageHealth` remembers
it, so that GET /v1/health says ``degraded`` until a write succeeds again (or, with no write
since, for :data:`HOLD_S`). Health also says so when either disk has less than
``min_free_bytes`` left, before any write fails. Nothing here names a server path: the disks
are "the job store's" and "the frames'".
"""

from __future__ import annotations

import errno
import shutil
import sqlite3
import threading
import time
from collections.abc import Callable
from pathlib import Path

#: errno values of a full disk (or a spent quota)
FULL_ERRNOS = frozenset({errno.ENOSPC, errno.EDQUOT})
#: SQLite's SQLITE_FULL
SQLITE_FULL = 13
#: how long a failed write keeps health degraded when no write has succeeded since
HOLD_S = 60.0
#: seconds a client is told to wait before trying again
RETRY_AFTER_S = 30


def is_disk_full(exc: BaseException | None) -> bool:
    """Whether ``exc`` (or what caused it) is a full disk or a spent quota."""
    seen = 0
    while exc is not None and seen < 8:
        if isinstance(exc, OSError) and exc.errno in FULL_ERRNOS:
            return True
        if isinstance(exc, sqlite3.Error) and (
            getattr(exc, "sqlite_errorcode", None) == SQLITE_FULL
            or "database or disk is full" in str(exc)
        ):
            return True
        exc = exc.__cause__ or exc.__context__
        seen += 1
    return False


class StorageFull(OSError):
    """A write of ``what`` failed because the disk is full; try again later."""

    def __init__(self, what: str) -> None:
        super().__init__(errno.ENOSPC, f"the server's disk is full: {what} could not be written")
        self.what = what


class StorageHealth:
    """What GET /v1/health says of the disks: the problems, none when all is well."""

    def __init__(
        self,
        disks: dict[str, Path],
        *,
        min_free_bytes: int = 0,
        hold_s: float = HOLD_S,
        clock: Callable[[], float] = time.monotonic,
    ) -> None:
        self.disks = dict(disks)
        self.min_free_bytes = min_free_bytes
        self.hold_s = hold_s
        self.clock = clock
        self._lock = threading.Lock()
        self._failed_at: float | None = None
        self._what = ""

    def failed(self, what: str) -> None:
        """A write of ``what`` found the disk full."""
        with self._lock:
            self._failed_at = self.clock()
            self._what = what

    def ok(self) -> None:
        """A write succeeded: the disk has room again."""
        with self._lock:
            self._failed_at = None

    def problems(self) -> list[str]:
        out: list[str] = []
        with self._lock:
            failed_at, what = self._failed_at, self._what
        if failed_at is not None:
            ago = self.clock() - failed_at
            if ago < self.hold_s:
                out.append(
                    f"disk full: {what} could not be written {ago:.0f} s ago, and no write has "
                    "succeeded since"
                )
        if self.min_free_bytes > 0:
            for name, path in self.disks.items():
                free = _free_bytes(path)
                if free is not None and free < self.min_free_bytes:
                    out.append(
                        f"low disk: {name} has {free} bytes free, under the "
                        f"{self.min_free_bytes} of setting min_free_disk_bytes"
                    )
        return out


def _free_bytes(path: Path) -> int | None:
    """Bytes free to this user on ``path``'s file system (its nearest existing parent)."""
    p = Path(path)
    for candidate in (p, *p.parents):
        try:
            return shutil.disk_usage(candidate).free
        except OSError:
            continue
    return None
