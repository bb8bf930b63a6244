"""The job store: one SQLite file (``<data_dir>/jobs.sqlite3``) in WAL mode.

Four tables: ``jobs`` (the document, its hash and Idempotency-Key, times, whether a cancel was
asked, the number of its first frame), ``frames`` (one row per frame, keyed by the frame's
number, first_frame + its index in the document: what :class:`~.states.FrameStatus` holds, the
number of tasks made for it, where and how fast it rendered, its merge patch of the job's
scene), ``events`` (the job's log, ids increasing by one per job from 1) and ``job_meshes``
(which stored mesh files each job names, so that a file is not deleted while a job needs it).
Nothing here decides a state: the manager computes every change through :mod:`.states` and
writes it, with its event, inside one :meth:`JobStore.tx` transaction.

One connection, shared by every thread behind a re-entrant lock. WAL with ``synchronous=NORMAL``
survives a killed process (only a power cut may lose the last transactions) and lets other
processes read the file while the service writes it.
"""

from __future__ import annotations

import json
import sqlite3
import threading
from collections.abc import Iterable, Iterator
from contextlib import contextmanager
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from .states import FrameState, FrameStatus

SCHEMA = """
CREATE TABLE IF NOT EXISTS jobs (
    seq              INTEGER PRIMARY KEY AUTOINCREMENT,  -- submission order
    id               TEXT NOT NULL UNIQUE,
    name             TEXT NOT NULL,
    priority         INTEGER NOT NULL,
    created_at       REAL NOT NULL,
    started_at       REAL,
    finished_at      REAL,
    cancel_requested INTEGER NOT NULL DEFAULT 0,
    idempotency_key  TEXT UNIQUE,
    doc_hash         TEXT NOT NULL,          -- sha256 of the canonical JSON of the document
    document         TEXT NOT NULL,
    frame_count      INTEGER NOT NULL,
    last_event       INTEGER NOT NULL DEFAULT 0,
    first_frame      INTEGER NOT NULL DEFAULT 0,
    method_reason    TEXT                    -- render.method 'auto': what the frames run, why
);
CREATE TABLE IF NOT EXISTS frames (
    job_id           TEXT NOT NULL REFERENCES jobs(id) ON DELETE CASCADE,
    frame            INTEGER NOT NULL,
    state            TEXT NOT NULL,
    attempts         INTEGER NOT NULL DEFAULT 0,
    failures         INTEGER NOT NULL DEFAULT 0,
    error            TEXT,
    cancel_requested INTEGER NOT NULL DEFAULT 0,
    dispatches       INTEGER NOT NULL DEFAULT 0,  -- tasks made; the current task's attempt
    started_at       REAL,
    finished_at      REAL,
    worker           TEXT,
    render_s         REAL,
    total_s          REAL,
    bytes            INTEGER,
    sha256           TEXT,
    stats            TEXT,
    patch            TEXT NOT NULL,               -- the frame's merge patch of the job's scene
    spec             TEXT NOT NULL DEFAULT '',
    PRIMARY KEY (job_id, frame)
) WITHOUT ROWID;
CREATE INDEX IF NOT EXISTS frames_by_state ON frames (job_id, state, frame);
CREATE INDEX IF NOT EXISTS frames_running ON frames (state) WHERE state = 'running';
CREATE TABLE IF NOT EXISTS events (
    job_id TEXT NOT NULL REFERENCES jobs(id) ON DELETE CASCADE,
    id     INTEGER NOT NULL,
    type   TEXT NOT NULL,
    data   TEXT NOT NULL,
    at     REAL NOT NULL,
    PRIMARY KEY (job_id, id)
) WITHOUT ROWID;
CREATE TABLE IF NOT EXISTS job_meshes (
    mesh_id TEXT NOT NULL,                       -- a stored file's SHA-256 (meshstore)
    job_id  TEXT NOT NULL REFERENCES jobs(id) ON DELETE CASCADE,
    PRIMARY KEY (mesh_id, job_id)
) WITHOUT ROWID;
CREATE INDEX IF NOT EXISTS job_meshes_by_job ON job_meshes (job_id);
"""

#: columns added after the first release, for stores made before them: (table, column, DDL)
MIGRATIONS = (
    ("jobs", "first_frame", "INTEGER NOT NULL DEFAULT 0"),
    ("jobs", "method_reason", "TEXT"),
)

_JOB_COLUMNS = (
    "seq, id, name, priority, created_at, started_at, finished_at, cancel_requested, "
    "idempotency_key, doc_hash, document, frame_count, last_event, first_frame, method_reason"
)
_FRAME_COLUMNS = (
    "job_id, frame, state, attempts, failures, error, cancel_requested, dispatches, started_at, "
    "finished_at, worker, render_s, total_s, bytes, sha256, stats, patch, spec"
)
#: frame columns a state change may write besides the status itself
FRAME_EXTRA = frozenset(
    {
        "dispatches",
        "started_at",
        "finished_at",
        "worker",
        "render_s",
        "total_s",
        "bytes",
        "sha256",
        "stats",
    }
)
_JOB_UPDATABLE = frozenset({"started_at", "finished_at", "cancel_requested"})


@dataclass(frozen=True)
class JobRow:
    seq: int
    id: str
    name: str
    priority: int
    created_at: float
    started_at: float | None
    finished_at: float | None
    cancel_requested: bool
    idempotency_key: str | None
    doc_hash: str
    document: str
    frame_count: int
    last_event: int
    #: the number of the job's first frame (its frames are first_frame ... + frame_count - 1)
    first_frame: int = 0
    #: render.method 'auto': the method the job's frames run and why (model.MethodPin)
    method_reason: str | None = None


@dataclass(frozen=True)
class FrameRow:
    job_id: str
    frame: int
    status: FrameStatus
    dispatches: int
    started_at: float | None
    finished_at: float | None
    worker: str | None
    render_s: float | None
    total_s: float | None
    bytes: int | None
    sha256: str | None
    stats: dict[str, Any] | None
    patch: str
    spec: str


@dataclass(frozen=True)
class EventRow:
    job_id: str
    id: int
    type: str
    data: dict[str, Any]
    at: float


def _job(row: tuple[Any, ...]) -> JobRow:
    r = list(row)
    r[7] = bool(r[7])
    return JobRow(*r)


def _frame(row: tuple[Any, ...]) -> FrameRow:
    (job_id, frame, state, attempts, failures, error, cancel, dispatches, *rest) = row
    status = FrameStatus(FrameState(state), attempts, failures, bool(cancel), error)
    started_at, finished_at, worker, render_s, total_s, nbytes, sha256, stats, patch, spec = rest
    return FrameRow(
        job_id,
        frame,
        status,
        dispatches,
        started_at,
        finished_at,
        worker,
        render_s,
        total_s,
        nbytes,
        sha256,
        json.loads(stats) if stats else None,
        patch,
        spec,
    )


class JobStore:
    """The SQLite job store; every method is safe to call from any thread."""

    def __init__(self, path: Path) -> None:
        path.parent.mkdir(parents=True, exist_ok=True)
        self.path = path
        self._lock = threading.RLock()
        self._depth = 0
        self._conn = sqlite3.connect(path, check_same_thread=False, isolation_level=None)
        self._conn.execute("PRAGMA journal_mode=WAL")
        self._conn.execute("PRAGMA synchronous=NORMAL")
        self._conn.execute("PRAGMA foreign_keys=ON")
        self._conn.execute("PRAGMA busy_timeout=5000")
        self._conn.executescript(SCHEMA)
        for table, column, ddl in MIGRATIONS:
            have = {r[1] for r in self._conn.execute(f"PRAGMA table_info({table})")}
            if column not in have:
                self._conn.execute(f"ALTER TABLE {table} ADD COLUMN {column} {ddl}")

    def close(self) -> None:
        with self._lock:
            self._conn.close()

    @contextmanager
    def tx(self) -> Iterator[None]:
        """One transaction (nested calls join the outer one); rolled back on an exception."""
        with self._lock:
            if self._depth:
                self._depth += 1
                try:
                    yield
                finally:
                    self._depth -= 1
                return
            self._conn.execute("BEGIN IMMEDIATE")
            self._depth = 1
            try:
                yield
            except BaseException:
                if self._conn.in_transaction:
                    self._conn.execute("ROLLBACK")
                raise
            else:
                try:
                    self._conn.execute("COMMIT")
                except BaseException:
                    # a COMMIT that fails (a full disk) leaves the transaction open: every
                    # later BEGIN would fail too
                    if self._conn.in_transaction:
                        self._conn.execute("ROLLBACK")
                    raise
            finally:
                self._depth = 0

    def _all(self, sql: str, args: Iterable[Any] = ()) -> list[tuple[Any, ...]]:
        with self._lock:
            return self._conn.execute(sql, tuple(args)).fetchall()

    def _one(self, sql: str, args: Iterable[Any] = ()) -> tuple[Any, ...] | None:
        with self._lock:
            return self._conn.execute(sql, tuple(args)).fetchone()

    # -- jobs
    def insert_job(
        self,
        *,
        job_id: str,
        name: str,
        priority: int,
        created_at: float,
        idempotency_key: str | None,
        doc_hash: str,
        document: str,
        frames: list[tuple[str, str]],
        first_frame: int = 0,
        meshes: Iterable[str] = (),
        method_reason: str | None = None,
    ) -> None:
        """A new job and its frames (``(patch JSON, spec)`` each, all queued, numbered from
        ``first_frame``), the stored mesh files it names, and what its 'auto' runs and why."""
        with self.tx():
            self._conn.execute(
                "INSERT INTO jobs (id, name, priority, created_at, idempotency_key, doc_hash, "
                "document, frame_count, first_frame, method_reason) "
                "VALUES (?, ?, ?, ?, ?, ?, ?, ?, ?, ?)",
                (
                    job_id,
                    name,
                    priority,
                    created_at,
                    idempotency_key,
                    doc_hash,
                    document,
                    len(frames),
                    first_frame,
                    method_reason,
                ),
            )
            self._conn.executemany(
                "INSERT INTO frames (job_id, frame, state, patch, spec) VALUES (?, ?, ?, ?, ?)",
                (
                    (job_id, n, FrameState.queued.value, patch, spec)
                    for n, (patch, spec) in enumerate(frames, start=first_frame)
                ),
            )
            self._conn.executemany(
                "INSERT OR IGNORE INTO job_meshes (mesh_id, job_id) VALUES (?, ?)",
                ((mesh_id, job_id) for mesh_id in meshes),
            )

    def job(self, job_id: str) -> JobRow | None:
        row = self._one(f"SELECT {_JOB_COLUMNS} FROM jobs WHERE id = ?", (job_id,))
        return _job(row) if row else None

    def job_by_key(self, key: str) -> JobRow | None:
        row = self._one(f"SELECT {_JOB_COLUMNS} FROM jobs WHERE idempotency_key = ?", (key,))
        return _job(row) if row else None

    def jobs(self) -> list[JobRow]:
        """Every job, newest first."""
        return [_job(r) for r in self._all(f"SELECT {_JOB_COLUMNS} FROM jobs ORDER BY seq DESC")]

    def update_job(self, job_id: str, **cols: Any) -> None:
        bad = set(cols) - _JOB_UPDATABLE
        if bad:
            raise ValueError(f"not an updatable job column: {sorted(bad)}")
        sets = ", ".join(f"{c} = ?" for c in cols)
        with self._lock:
            self._conn.execute(f"UPDATE jobs SET {sets} WHERE id = ?", (*cols.values(), job_id))

    def delete_job(self, job_id: str) -> None:
        with self.tx():
            self._conn.execute("DELETE FROM job_meshes WHERE job_id = ?", (job_id,))
            self._conn.execute("DELETE FROM events WHERE job_id = ?", (job_id,))
            self._conn.execute("DELETE FROM frames WHERE job_id = ?", (job_id,))
            self._conn.execute("DELETE FROM jobs WHERE id = ?", (job_id,))

    # -- stored mesh files the jobs name
    def job_meshes(self, job_id: str) -> list[str]:
        """Ids of the stored mesh files the job names."""
        rows = self._all("SELECT mesh_id FROM job_meshes WHERE job_id = ? ORDER BY mesh_id",
                         (job_id,))
        return [r[0] for r in rows]

    def mesh_jobs(self, mesh_id: str) -> list[str]:
        """Ids of the jobs that name the stored mesh file, in submission order."""
        rows = self._all(
            "SELECT j.id FROM job_meshes m JOIN jobs j ON j.id = m.job_id WHERE m.mesh_id = ? "
            "ORDER BY j.seq",
            (mesh_id,),
        )
        return [r[0] for r in rows]

    # -- frames
    def frame(self, job_id: str, frame: int) -> FrameRow | None:
        row = self._one(
            f"SELECT {_FRAME_COLUMNS} FROM frames WHERE job_id = ? AND frame = ?", (job_id, frame)
        )
        return _frame(row) if row else None

    def frames(self, job_id: str, states: Iterable[FrameState] | None = None) -> list[FrameRow]:
        """The job's frames in order, only those in ``states`` when given."""
        if states is None:
            rows = self._all(
                f"SELECT {_FRAME_COLUMNS} FROM frames WHERE job_id = ? ORDER BY frame", (job_id,)
            )
        else:
            wanted = [s.value for s in states]
            marks = ", ".join("?" * len(wanted))
            rows = self._all(
                f"SELECT {_FRAME_COLUMNS} FROM frames WHERE job_id = ? AND state IN ({marks}) "
                "ORDER BY frame",
                (job_id, *wanted),
            )
        return [_frame(r) for r in rows]

    def running_frames(self) -> list[FrameRow]:
        """Frames of every job that are running, by job submission then frame."""
        rows = self._all(
            f"SELECT {', '.join('f.' + c.strip() for c in _FRAME_COLUMNS.split(','))} "
            "FROM frames f JOIN jobs j ON j.id = f.job_id "
            "WHERE f.state = 'running' ORDER BY j.seq, f.frame"
        )
        return [_frame(r) for r in rows]

    def counts(self, job_id: str) -> dict[FrameState, int]:
        """Frames per state (every state, zeros included)."""
        out = dict.fromkeys(FrameState, 0)
        for state, n in self._all(
            "SELECT state, COUNT(*) FROM frames WHERE job_id = ? GROUP BY state", (job_id,)
        ):
            out[FrameState(state)] = n
        return out

    def all_counts(self) -> dict[str, dict[FrameState, int]]:
        out: dict[str, dict[FrameState, int]] = {}
        for job_id, state, n in self._all(
            "SELECT job_id, state, COUNT(*) FROM frames GROUP BY job_id, state"
        ):
            out.setdefault(job_id, dict.fromkeys(FrameState, 0))[FrameState(state)] = n
        return out

    def mean_total_s(self, job_id: str) -> float | None:
        """Mean seconds a done frame of the job took (render, encode and write)."""
        row = self._one(
            "SELECT AVG(COALESCE(total_s, render_s)) FROM frames "
            "WHERE job_id = ? AND state = 'done'",
            (job_id,),
        )
        return row[0] if row and row[0] is not None else None

    def put_frame(self, job_id: str, frame: int, status: FrameStatus, **extra: Any) -> None:
        """Writes ``status`` (and any of :data:`FRAME_EXTRA`) to the frame's row."""
        bad = set(extra) - FRAME_EXTRA
        if bad:
            raise ValueError(f"not a frame column: {sorted(bad)}")
        if "stats" in extra and extra["stats"] is not None:
            extra["stats"] = json.dumps(extra["stats"], separators=(",", ":"), default=str)
        cols = {
            "state": status.state.value,
            "attempts": status.attempts,
            "failures": status.failures,
            "error": status.error,
            "cancel_requested": int(status.cancel_requested),
            **extra,
        }
        sets = ", ".join(f"{c} = ?" for c in cols)
        with self._lock:
            self._conn.execute(
                f"UPDATE frames SET {sets} WHERE job_id = ? AND frame = ?",
                (*cols.values(), job_id, frame),
            )

    def set_dispatches(self, job_id: str, frame: int, dispatches: int) -> None:
        with self._lock:
            self._conn.execute(
                "UPDATE frames SET dispatches = ? WHERE job_id = ? AND frame = ?",
                (dispatches, job_id, frame),
            )

    def queued_jobs(self) -> list[tuple[str, int]]:
        """``(id, priority)`` of jobs with queued frames, in dispatch order: priority high to
        low, then submission order."""
        return [
            (r[0], r[1])
            for r in self._all(
                "SELECT j.id, j.priority FROM jobs j WHERE EXISTS (SELECT 1 FROM frames f "
                "WHERE f.job_id = j.id AND f.state = 'queued') ORDER BY j.priority DESC, j.seq"
            )
        ]

    def queued_frames(self, job_id: str, limit: int) -> list[FrameRow]:
        rows = self._all(
            f"SELECT {_FRAME_COLUMNS} FROM frames WHERE job_id = ? AND state = 'queued' "
            "ORDER BY frame LIMIT ?",
            (job_id, limit),
        )
        return [_frame(r) for r in rows]

    # -- events
    def add_event(self, job_id: str, type: str, data: dict[str, Any], at: float) -> int:
        """Appends an event to the job's log; its id (one more than the last)."""
        with self.tx():
            self._conn.execute(
                "UPDATE jobs SET last_event = last_event + 1 WHERE id = ?", (job_id,)
            )
            row = self._conn.execute(
                "SELECT last_event FROM jobs WHERE id = ?", (job_id,)
            ).fetchone()
            if row is None:
                raise KeyError(job_id)
            self._conn.execute(
                "INSERT INTO events (job_id, id, type, data, at) VALUES (?, ?, ?, ?, ?)",
                (job_id, row[0], type, json.dumps(data, separators=(",", ":")), at),
            )
            return int(row[0])

    def events(self, job_id: str, after: int = 0, limit: int | None = None) -> list[EventRow]:
        rows = self._all(
            "SELECT job_id, id, type, data, at FROM events WHERE job_id = ? AND id > ? "
            "ORDER BY id LIMIT ?",
            (job_id, after, -1 if limit is None else limit),
        )
        return [EventRow(j, i, t, json.loads(d), a) for j, i, t, d, a in rows]
