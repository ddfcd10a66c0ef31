"""Job persistence in SQLite (the embedded default: no server to install).

Every write is one transaction; WAL mode lets the API read while workers write. A worker's
writes name its ``attempt``, so a worker orphaned by a crash can never overwrite a job that
was since marked ``interrupted`` or resumed.
"""

from __future__ import annotations

import contextlib
import enum
import json
import sqlite3
import threading
import time
import uuid
from collections.abc import Iterator
from pathlib import Path
from typing import Any


class Status(enum.StrEnum):
    """Job lifecycle; terminal states have no way out, ``interrupted`` only back to ``queued``."""

    QUEUED = "queued"
    RUNNING = "running"
    SUCCEEDED = "succeeded"
    FAILED = "failed"
    CANCELLED = "cancelled"
    INTERRUPTED = "interrupted"

    def is_terminal(self) -> bool:
        return self in (Status.SUCCEEDED, Status.FAILED, Status.CANCELLED)


_ALLOWED: dict[Status, set[Status]] = {
    Status.QUEUED: {Status.RUNNING, Status.CANCELLED, Status.INTERRUPTED},
    Status.RUNNING: {Status.SUCCEEDED, Status.FAILED, Status.CANCELLED, Status.INTERRUPTED},
    Status.INTERRUPTED: {Status.QUEUED, Status.CANCELLED},
    Status.SUCCEEDED: set(),
    Status.FAILED: set(),
    Status.CANCELLED: set(),
}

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


class JobStore:
    """All job reads and writes; safe to use from several processes at once."""

    def __init__(self, path: Path) -> None:
        self.path = path
        path.parent.mkdir(parents=True, exist_ok=True)
        with self._connect() as db:
            db.execute("PRAGMA journal_mode=WAL")
            db.executescript(_SCHEMA)
        self._watch: sqlite3.Connection | None = None
        self._watch_lock = threading.Lock()

    def version(self) -> int:
        """A number that changes whenever any process commits a write (SQLite's data_version).

        Lets readers cache what they built from the table: one tiny query instead of a scan.
        """
        with self._watch_lock:
            if self._watch is None:
                self._watch = sqlite3.connect(self.path, check_same_thread=False, isolation_level=None)
            return int(self._watch.execute("PRAGMA data_version").fetchone()[0])

    @contextlib.contextmanager
    def _connect(self) -> Iterator[sqlite3.Connection]:
        db = sqlite3.connect(self.path, timeout=30, isolation_level=None)
        db.row_factory = sqlite3.Row
        try:
            db.execute("PRAGMA busy_timeout=30000")
            yield db
        finally:
            db.close()

    @contextlib.contextmanager
    def _write(self) -> Iterator[sqlite3.Connection]:
        with self._connect() as db:
            db.execute("BEGIN IMMEDIATE")
            try:
                yield db
                db.execute("COMMIT")
            except BaseException:
                db.execute("ROLLBACK")
                raise

    # -- reads ---------------------------------------------------------------------------
    def get(self, job_id: str) -> dict[str, Any] | None:
        with self._connect() as db:
            row = db.execute("SELECT * FROM jobs WHERE id = ?", (job_id,)).fetchone()
        return _decode(row) if row else None

    def list_jobs(self, *, limit: int = 500) -> list[dict[str, Any]]:
        with self._connect() as db:
            rows = db.execute("SELECT * FROM jobs ORDER BY created_at DESC, id DESC LIMIT ?", (limit,)).fetchall()
        return [_decode(r) for r in rows]

    def with_status(self, *statuses: Status) -> list[dict[str, Any]]:
        marks = ",".join("?" * len(statuses))
        with self._connect() as db:
            rows = db.execute(
                f"SELECT * FROM jobs WHERE status IN ({marks}) ORDER BY queued_at, created_at", tuple(statuses)
            ).fetchall()
        return [_decode(r) for r in rows]

    # -- writes --------------------------------------------------------------------------
    def create(self, kind: str, config: dict[str, Any]) -> dict[str, Any]:
        job_id = f"{time.strftime('%Y%m%d-%H%M%S')}-{uuid.uuid4().hex[:6]}"
        now = time.time()
        with self._write() as db:
            db.execute(
                "INSERT INTO jobs (id, kind, config, status, created_at, queued_at, updated_at) "
                "VALUES (?, ?, ?, ?, ?, ?, ?)",
                (job_id, kind, json.dumps(config), Status.QUEUED.value, now, now, now),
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
            if attempt is not None and row["attempt"] != attempt:
                raise TransitionError(f"job {job_id} attempt {attempt} is stale")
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
                args.append(json.dumps(result))
            db.execute(f"UPDATE jobs SET {', '.join(sets)} WHERE id = ?", (*args, job_id))
        job = self.get(job_id)
        assert job is not None
        return job

    def set_progress(self, job_id: str, attempt: int, progress: dict[str, Any]) -> bool:
        """Record a running job's progress; ``False`` when the job is no longer this attempt's."""
        with self._write() as db:
            cur = db.execute(
                "UPDATE jobs SET progress = ?, updated_at = ? WHERE id = ? AND attempt = ? AND status = ?",
                (json.dumps(progress), time.time(), job_id, attempt, Status.RUNNING.value),
            )
            return cur.rowcount == 1

    def request_cancel(self, job_id: str) -> None:
        with self._write() as db:
            db.execute("UPDATE jobs SET cancel_requested = 1, updated_at = ? WHERE id = ?", (time.time(), job_id))

    def interrupt_running(self) -> list[str]:
        """At start-up: every job left ``running`` (or ``queued`` by a dead server's queue) is interrupted."""
        ids = [j["id"] for j in self.with_status(Status.RUNNING)]
        for job_id in ids:
            self.transition(job_id, Status.INTERRUPTED, error="the server stopped while this job ran")
        return ids


def _decode(row: sqlite3.Row) -> dict[str, Any]:
    job = dict(row)
    job["config"] = json.loads(job["config"])
    job["progress"] = json.loads(job["progress"] or "{}")
    job["result"] = json.loads(job["result"]) if job["result"] else None
    job["cancel_requested"] = bool(job["cancel_requested"])
    return job
