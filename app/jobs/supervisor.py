"""The supervisor thread in the web process: it starts queued jobs under the concurrency limit with an executor
(:mod:`app.jobs.executors`), reaps their workers, enforces cancel and records why a worker died."""

from __future__ import annotations

import contextlib
import sys
import threading
import time
import traceback
from pathlib import Path
from typing import TYPE_CHECKING, Any

from app.db import JobStore, Status, StoreFullError, TransitionError
from app.jobs.kinds import RESUMES_FROM
from app.jobs.worker import WorkerSpec
from mpcu.storage import remove_scratch

if TYPE_CHECKING:
    from app.jobs.executors import Executor, WorkerHandle


CANCEL_GRACE_S = 1.2
"""A worker gets this long to stop by itself after a cancel before it is terminated."""


class Supervisor:
    """Starts queued jobs under the concurrency limit, reaps workers, enforces cancel."""

    def __init__(
        self, store: JobStore, jobs_dir: Path, *, max_concurrent: int, rerun_url: str | None, paused: bool = False,
        executor: Executor | None = None,
    ) -> None:
        """``executor`` starts each attempt (default: a local forked process,
        :class:`app.jobs.executors.LocalExecutor`); the supervisor closes it when it stops."""
        from app.jobs.executors import LocalExecutor

        self.store, self.jobs_dir = store, jobs_dir
        self.executor: Executor = executor or LocalExecutor()
        self.paused = paused
        self.max_concurrent = max_concurrent
        self.rerun_url = rerun_url
        self._procs: dict[str, tuple[WorkerHandle, int]] = {}
        self._cancel_seen: dict[str, float] = {}
        self._unrecorded: dict[str, tuple[int, Status, str | None]] = {}
        """End states of dead workers not yet written (the disk was full): retried every tick."""
        self._last_error: tuple[str, float] | None = None
        self._wake = threading.Event()
        self._stopping = threading.Event()
        self._thread = threading.Thread(target=self._loop, name="mpcu-supervisor", daemon=True)

    def start(self) -> None:
        self._thread.start()

    def wake(self) -> None:
        self._wake.set()

    def stop(self) -> None:
        self._stopping.set()
        self._wake.set()
        self._thread.join(timeout=5)
        for job_id, (proc, attempt) in list(self._procs.items()):
            proc.terminate()
            proc.join(timeout=3)
            if proc.is_alive():
                proc.kill()
            # On a full disk this write fails too; the next start-up marks the job interrupted instead.
            with contextlib.suppress(TransitionError, KeyError, StoreFullError):
                self.store.transition(job_id, Status.INTERRUPTED, attempt=attempt,
                                      error="the server stopped while this job ran")
        self.executor.close()

    def _loop(self) -> None:
        while not self._stopping.is_set():
            try:
                self._tick()
            except Exception as exc:  # keep supervising; the next tick retries
                self._report(exc)
            self._wake.wait(0.2)
            self._wake.clear()

    def _report(self, exc: Exception) -> None:
        """One line per distinct error, at most every 30 s (a full disk fails every tick)."""
        key, now = f"{type(exc).__name__}: {exc}", time.monotonic()
        if self._last_error is not None and self._last_error[0] == key and now - self._last_error[1] < 30:
            return
        self._last_error = (key, now)
        if isinstance(exc, StoreFullError):
            print(f"mpcu supervisor: {key} (retrying; the lab answers 507 until there is room)", file=sys.stderr)
        else:
            traceback.print_exc()

    def _tick(self) -> None:
        now = time.monotonic()
        for job_id, (attempt, to, error) in list(self._unrecorded.items()):
            with contextlib.suppress(TransitionError, KeyError):
                self.store.transition(job_id, to, attempt=attempt, error=error)
            del self._unrecorded[job_id]
        for job_id, (proc, attempt) in list(self._procs.items()):
            job = self.store.get(job_id)
            if not proc.is_alive():
                proc.join()
                del self._procs[job_id]
                self._cancel_seen.pop(job_id, None)
                if job is not None and job["status"] == Status.RUNNING and job["attempt"] == attempt:
                    to = Status.CANCELLED if job["cancel_requested"] else Status.FAILED
                    error = None if to is Status.CANCELLED else _death(proc.death(), job)
                    self._unrecorded[job_id] = (attempt, to, error)
                    with contextlib.suppress(OSError):
                        remove_scratch(self.jobs_dir / job_id)
                    with contextlib.suppress(TransitionError, KeyError):
                        self.store.transition(job_id, to, attempt=attempt, error=error)
                    del self._unrecorded[job_id]
                continue
            if job is not None and job["cancel_requested"]:
                first = self._cancel_seen.setdefault(job_id, now)
                if now - first > CANCEL_GRACE_S:
                    proc.terminate()
        running = len(self._procs)
        for job in [] if self.paused else self.store.with_status(Status.QUEUED):
            if running >= self.max_concurrent:
                break
            try:
                started = self.store.transition(job["id"], Status.RUNNING)
            except TransitionError:
                continue
            spec = WorkerSpec(db_path=self.store.path, jobs_dir=self.jobs_dir, job_id=job["id"],
                              attempt=started["attempt"], rerun_url=self.rerun_url)
            proc = self.executor.start(spec, name=f"mpcu-job-{job['id']}")
            self._procs[job["id"]] = (proc, started["attempt"])
            running += 1


def _death(why: str, job: dict[str, Any]) -> str:
    """The job's error when its worker ended without recording its end state: ``why`` (the handle's
    :meth:`~app.jobs.executors.WorkerHandle.death`) and what ``resume`` does."""
    where = RESUMES_FROM.get(job["kind"])
    return f"{why}; " + (f"resume continues from {where}" if where else "resume runs it again")
