"""Job persistence in SQLite (the embedded default: no server to install).

Every write is one transaction; WAL mode lets the API read while workers write. A worker's
writes name its ``attempt``, so a worker orphaned by a crash can never overwrite a job that
was since marked ``interrupted`` or resumed.
"""

from __future__ import annotations

import contextlib
import enum
import errno
import json
import math
import shutil
import sqlite3
import threading
import time
import uuid
from collections.abc import Iterator
from pathlib import Path
from typing import Any


class Status(enum.StrEnum):
    """Job lifecycle (the one owner of its rules; the API hands each job's allowed actions to the browser).

    ``queued`` and ``running`` are *active*: a worker may still change them. ``succeeded`` and ``cancelled``
    are *terminal*: no way out. ``interrupted`` (the server stopped) and ``failed`` (an error, or the worker
    died) are at rest but can go back to ``queued``: a train job resumes from its last checkpoint, a generate
    or evaluate job reruns from its start (deterministic for its seed).
    """

    QUEUED = "queued"
    RUNNING = "running"
    SUCCEEDED = "succeeded"
    FAILED = "failed"
    CANCELLED = "cancelled"
    INTERRUPTED = "interrupted"

    def is_terminal(self) -> bool:
        """No transition leaves this state."""
        return not _ALLOWED[self]

    def is_active(self) -> bool:
        """A worker runs, or will run, this job: its row still changes by itself."""
        return self in (Status.QUEUED, Status.RUNNING)


_ALLOWED: dict[Status, set[Status]] = {
    Status.QUEUED: {Status.RUNNING, Status.CANCELLED, Status.INTERRUPTED},
    Status.RUNNING: {Status.SUCCEEDED, Status.FAILED, Status.CANCELLED, Status.INTERRUPTED},
    Status.INTERRUPTED: {Status.QUEUED, Status.CANCELLED},
    Status.FAILED: {Status.QUEUED},
    Status.SUCCEEDED: set(),
    Status.CANCELLED: set(),
}

ACTIONS = ("cancel", "resume", "delete")
"""What a client may ask of a job (``POST .../cancel``, ``POST .../resume``, ``DELETE``)."""


def allowed_actions(status: Status) -> list[str]:
    """The actions the lifecycle allows from ``status``, in :data:`ACTIONS` order."""
    actions = []
    if Status.CANCELLED in _ALLOWED[status]:
        actions.append("cancel")
    if Status.QUEUED in _ALLOWED[status]:
        actions.append("resume")
    if not status.is_active():
        actions.append("delete")
    return actions


_SCHEMA = """
CREATE TABLE IF NOT EXISTS jobs (
    id TEXT PRIMARY KEY,
    kind TEXT NOT NULL,
    config TEXT NOT NULL,
    status TEXT NOT NULL,
    created_at REAL NOT NULL,
    queued_at REAL,
    started_at REAL,
    finished_at REAL,
    error TEXT,
    progress TEXT NOT NULL DEFAULT '{}',
    result TEXT,
    cancel_requested INTEGER NOT NULL DEFAULT 0,
    attempt INTEGER NOT NULL DEFAULT 0,
    updated_at REAL NOT NULL
);
CREATE INDEX IF NOT EXISTS jobs_status ON jobs (status);
"""


class TransitionError(ValueError):
    """A status change the lifecycle forbids."""


class StoreFullError(RuntimeError):
    """The disk under the store is full (SQLite's ``SQLITE_FULL`` or the OS's ``ENOSPC``): nothing was written."""


class QueueFullError(RuntimeError):
    """The queue already holds its maximum of jobs."""


class JobBusyError(RuntimeError):
    """The job is active, or another job still needs it: it cannot be deleted now."""


def is_disk_full(exc: BaseException) -> bool:
    """Whether ``exc`` (or what caused it) says the disk or the database is full."""
    while exc is not None:
        if isinstance(exc, StoreFullError):
            return True
        if isinstance(exc, sqlite3.OperationalError) and (
                getattr(exc, "sqlite_errorcode", None) == sqlite3.SQLITE_FULL or "disk is full" in str(exc)):
            return True
        if isinstance(exc, OSError) and exc.errno in (errno.ENOSPC, errno.EDQUOT):
            return True
        exc = exc.__cause__ or exc.__context__  # type: ignore[assignment]
    return False


def _is_io_error(exc: BaseException) -> bool:
    code = getattr(exc, "sqlite_errorcode", None)
    return isinstance(exc, sqlite3.OperationalError) and code is not None and code & 0xFF == sqlite3.SQLITE_IOERR


def finite(obj: Any) -> Any:
    """``obj`` with every NaN or infinity replaced by ``None``: the store's JSON is always strict JSON.

    A diverged metric is unknown, not a number; browsers cannot parse a bare ``NaN``.
    """
    if isinstance(obj, float):
        return obj if math.isfinite(obj) else None
    if isinstance(obj, dict):
        return {k: finite(v) for k, v in obj.items()}
    if isinstance(obj, list | tuple):
        return [finite(v) for v in obj]
    return obj


def _dumps(obj: Any) -> str:
    return json.dumps(finite(obj), allow_nan=False)


class JobStore:
    """All job reads and writes; safe to use from several processes at once."""

    def __init__(self, path: Path) -> None:
        self.path = path
        path.parent.mkdir(parents=True, exist_ok=True)
        with self._connect() as db:
            db.execute("PRAGMA journal_mode=WAL")
            db.executescript(_SCHEMA)
        # Held open for the store's life: it keeps SQLite's shared-memory file mapped, so that on a full disk
        # reads still work and writes fail cleanly with SQLITE_FULL (a first connection would need to grow
        # that file, and fail every read with "disk I/O error"). Also answers :meth:`version`.
        self._watch = sqlite3.connect(self.path, check_same_thread=False, isolation_level=None)
        self._watch.execute("SELECT COUNT(*) FROM jobs").fetchone()
        self._watch_lock = threading.Lock()

    def version(self) -> int:
        """A number that changes whenever any process commits a write (SQLite's data_version).

        Lets readers cache what they built from the table: one tiny query instead of a scan.
        """
        with self._watch_lock:
            return int(self._watch.execute("PRAGMA data_version").fetchone()[0])

    def close(self) -> None:
        with self._watch_lock:
            self._watch.close()

    @contextlib.contextmanager
    def _connect(self) -> Iterator[sqlite3.Connection]:
        """A connection; a full disk raises :class:`StoreFullError` (whatever SQLite calls it)."""
        try:
            db = sqlite3.connect(self.path, timeout=30, isolation_level=None)
            db.row_factory = sqlite3.Row
            try:
                db.execute("PRAGMA busy_timeout=30000")
                yield db
            finally:
                db.close()
        except (sqlite3.OperationalError, OSError) as exc:
            if is_disk_full(exc) or (_is_io_error(exc) and shutil.disk_usage(self.path.parent).free < 1 << 20):
                raise StoreFullError(f"the disk is full: {exc}") from exc
            raise

    @contextlib.contextmanager
    def _write(self) -> Iterator[sqlite3.Connection]:
        """One write transaction; a full disk raises :class:`StoreFullError` with nothing written."""
        with self._connect() as db:
            db.execute("BEGIN IMMEDIATE")
            try:
                yield db
                db.execute("COMMIT")
            except BaseException:
                # SQLite rolls back by itself on SQLITE_FULL; a second ROLLBACK would raise over the cause.
                if db.in_transaction:
                    db.execute("ROLLBACK")
                raise

    # -- reads ---------------------------------------------------------------------------
    def get(self, job_id: str) -> dict[str, Any] | None:
        with self._connect() as db:
            row = db.execute("SELECT * FROM jobs WHERE id = ?", (job_id,)).fetchone()
        return _decode(row) if row else None

    def list_jobs(self, *, limit: int = 500, before: tuple[float, str] | None = None,
                  kind: str | None = None, status: Status | None = None) -> list[dict[str, Any]]:
        """Newest first; ``before`` = ``(created_at, id)`` of the last job of the previous page (keyset paging)."""
        where: list[str] = []
        args: list[Any] = []
        if before is not None:
            where.append("(created_at < ? OR (created_at = ? AND id < ?))")
            args += [before[0], before[0], before[1]]
        if kind is not None:
            where.append("kind = ?")
            args.append(kind)
        if status is not None:
            where.append("status = ?")
            args.append(status.value)
        clause = f"WHERE {' AND '.join(where)}" if where else ""
        with self._connect() as db:
            rows = db.execute(f"SELECT * FROM jobs {clause} ORDER BY created_at DESC, id DESC LIMIT ?",
                              (*args, limit)).fetchall()
        return [_decode(r) for r in rows]

    def count(self, *statuses: Status) -> int:
        marks = ",".join("?" * len(statuses))
        with self._connect() as db:
            row = db.execute(f"SELECT COUNT(*) FROM jobs WHERE status IN ({marks})", tuple(statuses)).fetchone()
        return int(row[0])

    def get_many(self, job_ids: list[str]) -> dict[str, dict[str, Any]]:
        """The jobs among ``job_ids`` that exist, by id (one query)."""
        if not job_ids:
            return {}
        marks = ",".join("?" * len(job_ids))
        with self._connect() as db:
            rows = db.execute(f"SELECT * FROM jobs WHERE id IN ({marks})", tuple(job_ids)).fetchall()
        return {r["id"]: _decode(r) for r in rows}

    def check(self) -> str:
        """SQLite's own ``integrity_check`` of the database file (``"ok"`` when sound)."""
        with self._connect() as db:
            return str(db.execute("PRAGMA integrity_check").fetchone()[0])

    def with_status(self, *statuses: Status) -> list[dict[str, Any]]:
        marks = ",".join("?" * len(statuses))
        with self._connect() as db:
            rows = db.execute(
                f"SELECT * FROM jobs WHERE status IN ({marks}) ORDER BY queued_at, created_at", tuple(statuses)
            ).fetchall()
        return [_decode(r) for r in rows]

    # -- writes --------------------------------------------------------------------------
    def create(self, kind: str, config: dict[str, Any], *, max_queued: int | None = None) -> dict[str, Any]:
        """Store a new ``queued`` job; :class:`QueueFullError` when ``max_queued`` jobs already wait."""
        job_id = f"{time.strftime('%Y%m%d-%H%M%S')}-{uuid.uuid4().hex[:6]}"
        now = time.time()
        with self._write() as db:
            if max_queued is not None:
                waiting = db.execute("SELECT COUNT(*) FROM jobs WHERE status = ?", (Status.QUEUED.value,)).fetchone()[0]
                if waiting >= max_queued:
                    raise QueueFullError(f"the queue is full ({waiting} jobs wait); try again when some have run")
            db.execute(
                "INSERT INTO jobs (id, kind, config, status, created_at, queued_at, updated_at) "
                "VALUES (?, ?, ?, ?, ?, ?, ?)",
                (job_id, kind, _dumps(config), Status.QUEUED.value, now, now, now),
            )
        job = self.get(job_id)
        assert job is not None
        return job

    def transition(
        self, job_id: str, to: Status, *, attempt: int | None = None, error: str | None = None,
        result: dict[str, Any] | None = None,
    ) -> dict[str, Any]:
        """Move a job to ``to`` (setting that state's timestamp); ``attempt`` guards worker writes."""
        now = time.time()
        with self._write() as db:
            row = db.execute("SELECT status, attempt FROM jobs WHERE id = ?", (job_id,)).fetchone()
            if row is None:
                raise KeyError(job_id)
            current = Status(row["status"])
            if attempt is not None and (row["attempt"] != attempt or current is not Status.RUNNING):
                # A worker (or the supervisor for it) only ends its own running attempt, never a job that
                # was since interrupted, resumed or cancelled by someone else.
                raise TransitionError(f"job {job_id} attempt {attempt} is stale ({current}, attempt {row['attempt']})")
            if to not in _ALLOWED[current]:
                raise TransitionError(f"job {job_id} cannot go from {current} to {to}")
            sets = ["status = ?", "updated_at = ?"]
            args: list[Any] = [to.value, now]
            if to is Status.RUNNING:
                sets += ["started_at = ?", "attempt = attempt + 1", "error = NULL"]
                args.append(now)
            elif to is Status.QUEUED:
                sets += ["queued_at = ?", "finished_at = NULL", "cancel_requested = 0"]
                args.append(now)
            else:
                sets.append("finished_at = ?")
                args.append(now)
            if error is not None:
                sets.append("error = ?")
                args.append(error[:4000])
            if result is not None:
                sets.append("result = ?")
                args.append(_dumps(result))
            db.execute(f"UPDATE jobs SET {', '.join(sets)} WHERE id = ?", (*args, job_id))
        job = self.get(job_id)
        assert job is not None
        return job

    def set_progress(self, job_id: str, attempt: int, progress: dict[str, Any]) -> bool:
        """Record a running job's progress; ``False`` when the job is no longer this attempt's."""
        with self._write() as db:
            cur = db.execute(
                "UPDATE jobs SET progress = ?, updated_at = ? WHERE id = ? AND attempt = ? AND status = ?",
                (_dumps(progress), time.time(), job_id, attempt, Status.RUNNING.value),
            )
            return cur.rowcount == 1

    def request_cancel(self, job_id: str) -> None:
        with self._write() as db:
            db.execute("UPDATE jobs SET cancel_requested = 1, updated_at = ? WHERE id = ?", (time.time(), job_id))

    def delete(self, job_id: str) -> None:
        """Remove a job's row; :class:`JobBusyError` while it is active or an active job uses it as data."""
        with self._write() as db:
            row = db.execute("SELECT status FROM jobs WHERE id = ?", (job_id,)).fetchone()
            if row is None:
                raise KeyError(job_id)
            if Status(row["status"]).is_active():
                raise JobBusyError(f"job {job_id} is {row['status']}: cancel it first")
            users = db.execute(
                "SELECT id FROM jobs WHERE status IN (?, ?, ?) AND (json_extract(config, '$.data') = ? "
                "OR json_extract(config, '$.run') = ?) LIMIT 1",
                (Status.QUEUED.value, Status.RUNNING.value, Status.INTERRUPTED.value, job_id, job_id)).fetchone()
            if users is not None:
                raise JobBusyError(f"job {users['id']} uses job {job_id}: delete or finish it first")
            db.execute("DELETE FROM jobs WHERE id = ?", (job_id,))

    def interrupt_running(self) -> list[str]:
        """At start-up: every job left ``running`` (or ``queued`` by a dead server's queue) is interrupted."""
        ids = [j["id"] for j in self.with_status(Status.RUNNING)]
        for job_id in ids:
            self.transition(job_id, Status.INTERRUPTED, error="the server stopped while this job ran")
        return ids


def _decode(row: sqlite3.Row) -> dict[str, Any]:
    job = dict(row)
    job["config"] = finite(json.loads(job["config"]))
    # Rows written before the store cleaned its JSON may hold a bare NaN: clean on the way out as well.
    job["progress"] = finite(json.loads(job["progress"] or "{}"))
    job["result"] = finite(json.loads(job["result"])) if job["result"] else None
    job["cancel_requested"] = bool(job["cancel_requested"])
    return job
