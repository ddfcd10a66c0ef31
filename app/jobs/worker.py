"""A job attempt's process: it reads its job from the :class:`~app.db.JobStore`, runs it
(:func:`app.jobs.runners.run_kind`), reports progress and records its end state there, and dies with the server.

A local worker is forked from the executor's fork server (:func:`run_worker`); a Ray task calls :func:`run_attempt`
directly (:mod:`app.jobs.executors`).
"""

from __future__ import annotations

import contextlib
import ctypes
import dataclasses
import os
import signal
import sys
import time
import traceback
from collections.abc import Callable
from pathlib import Path
from typing import Any

from app.db import JobStore, Status, StoreFullError, TransitionError, is_disk_full
from mpcu.storage import remove_scratch

LAB_ROOT = Path(__file__).resolve().parents[2]
"""The installation's folder (above ``app/``), shown as ``<lab>`` in users' errors (:func:`redact_paths`)."""


@dataclasses.dataclass(frozen=True, kw_only=True)
class WorkerSpec:
    """What a worker process needs (picklable)."""

    db_path: Path
    jobs_dir: Path
    job_id: str
    attempt: int
    rerun_url: str | None


def _die_with_parent() -> None:
    """Ask Linux to SIGKILL this worker when the server dies (even by SIGKILL)."""
    with contextlib.suppress(OSError, AttributeError):
        libc = ctypes.CDLL("libc.so.6", use_errno=True)
        libc.prctl(1, signal.SIGKILL)  # PR_SET_PDEATHSIG


def _release_fork_server() -> None:
    """Close this forked worker's copy of the fork server's keep-alive pipe (CPython hands one to every child, so
    that it could fork its own): the fork server then exits as soon as the server does, not when the last worker
    does, and takes its workers with it (:func:`_die_with_parent`). Nothing to do in a ``spawn`` process."""
    from multiprocessing import forkserver

    server = getattr(forkserver, "_forkserver", None)
    fd = getattr(server, "_forkserver_alive_fd", None)
    if isinstance(fd, int):
        with contextlib.suppress(OSError):
            os.close(fd)
        server._forkserver_alive_fd = None  # type: ignore[union-attr]


def run_worker(spec: WorkerSpec) -> None:
    """Entry point of a local worker process: run one job attempt, record its end state; the worker dies with the
    server: with its parent, the fork server (:func:`_die_with_parent`; :meth:`Reporter.should_stop` also watches
    the parent's pid), which exits with the server (:func:`_release_fork_server`)."""
    _die_with_parent()
    _release_fork_server()
    try:
        run_attempt(spec, parent=os.getppid())
    except DiskFullExit:
        os._exit(EXIT_DISK_FULL)


class DiskFullExit(Exception):
    """The full disk kept a worker from recording its end state: its entry ends with :data:`EXIT_DISK_FULL`."""


def run_attempt(
    spec: WorkerSpec, *, parent: int | None, threads: int | None = None, where: str | None = None
) -> None:
    """One job attempt in this process, its output in the job's ``log.txt`` (``sys.stdout``/``sys.stderr`` point
    there from now on), its end state recorded in the store. ``parent``: the server's pid, when this process is its
    child (the attempt ends when it changes); ``threads``: torch's threads (default: all cores but one); ``where``:
    a line for the log saying where the attempt runs.

    Raises:
        DiskFullExit: the end state could not be written (the caller exits with :data:`EXIT_DISK_FULL`).
    """
    job_dir = spec.jobs_dir / spec.job_id
    job_dir.mkdir(parents=True, exist_ok=True)
    log = open(job_dir / "log.txt", "a", buffering=1)  # noqa: SIM115 - lives as long as the process
    sys.stdout = sys.stderr = log
    store = JobStore(spec.db_path)
    job = store.get(spec.job_id)
    assert job is not None
    import torch

    # Leave a core to the API and run below its priority: a training job never slows the lab
    # (and OpenMP spin-waiting on every core stalls both when they compete).
    torch.set_num_threads(threads or max(1, len(os.sched_getaffinity(0)) - 1))
    with contextlib.suppress(OSError):
        os.nice(10)
    print(f"{time.strftime('%H:%M:%S')} attempt {spec.attempt} (worker pid {os.getpid()}): {job['kind']} "
          f"{job['config']}")
    if where:
        print(where)
    removed = remove_scratch(job_dir)
    if removed:
        print(f"removed scratch of an earlier attempt: {', '.join(removed)}")
    from app.jobs.runners import run_kind

    reporter = Reporter(store, spec, parent)
    try:
        result = run_kind(job["kind"], job["config"], job_dir, reporter, store, spec)
    except InterruptedError:
        if reporter.moved_on:
            print("stopped: this attempt is no longer the job's (the job was interrupted or resumed elsewhere)")
        else:
            print("stopped: cancel requested")
            _finish(store, spec, Status.CANCELLED)
    except Exception as exc:
        traceback.print_exc()
        _finish(store, spec, Status.FAILED, error=describe_error(exc, spec.jobs_dir.parent))
    else:
        print("succeeded")
        _finish(store, spec, Status.SUCCEEDED, result=result)
    finally:
        with contextlib.suppress(OSError):
            log.flush()


EXIT_DISK_FULL = 28
"""A worker's exit status when the full disk kept it from recording its end state (ENOSPC's number)."""


def _finish(store: JobStore, spec: WorkerSpec, to: Status, **kw: Any) -> None:
    try:
        store.transition(spec.job_id, to, attempt=spec.attempt, **kw)
    except (TransitionError, KeyError):
        pass  # the job moved on without this attempt
    except StoreFullError:
        # The supervisor records the end state when there is room again; the exit status says why.
        with contextlib.suppress(OSError):
            print(f"could not record {to}: the disk is full")
        raise DiskFullExit from None


def describe_error(exc: BaseException, data_dir: Path) -> str:
    """A job's error for users: the exception in one line, a full disk said plainly, no absolute server paths."""
    text = f"{type(exc).__name__}: {exc}"
    if is_disk_full(exc):
        text = f"the disk is full (no space left for the lab's data): {text}"
    return redact_paths(text, data_dir)


def redact_paths(text: str, data_dir: Path) -> str:
    """``text`` with the data directory and the installation's folders shown relative, not as absolute paths."""
    roots = [(str(data_dir.resolve()), "$MPCU_DATA_DIR"), (str(data_dir), "$MPCU_DATA_DIR"),
             (str(LAB_ROOT), "<lab>"), (sys.prefix, "<python>")]
    for root, name in sorted(roots, key=lambda r: -len(r[0])):
        if root and root not in (".", "/"):
            text = text.replace(root, name)
    return text


class Reporter:
    """The job's ``on_progress`` and ``should_stop``, backed by the store (throttled)."""

    def __init__(self, store: JobStore, spec: WorkerSpec, parent: int | None) -> None:
        self.store, self.spec, self.parent = store, spec, parent
        self.started = time.time()
        self._last_check = 0.0
        self._stop = False
        self._metrics: dict[str, float] = {}
        self.moved_on = False
        """The job is no longer this attempt's (interrupted by a restart, or resumed): stop without writing."""
        self.on_metrics: Callable[[int, dict[str, float]], None] | None = None
        self.stages: list[str] = []
        """The job's phases in order, as its progress names them (``phase`` is one of them), when known."""
        self._phase_start: tuple[str, int, float] | None = None

    def progress(self, *, step: int, total: int, phase: str, metrics: dict[str, float], unit: str = "") -> None:
        """Record one report: ``step`` of ``total`` ``unit`` of ``phase`` (each phase counts its own units)."""
        now = time.time()
        if self._phase_start is None or self._phase_start[0] != phase:
            self._phase_start = (phase, step, now)
        # The phase's remaining time at its own pace (a resumed phase starts past 0).
        _, first, since = self._phase_start
        eta = (now - since) * (total - step) / (step - first) if step > first and total >= step else None
        # The latest value of every figure stays on show: a training report (loss, lr every few steps) does not
        # hide the held-out figures of the last evaluation, and a report without figures keeps them all.
        self._metrics = {**self._metrics, **metrics}
        ok = self.store.set_progress(self.spec.job_id, self.spec.attempt, {
            "step": step, "total": total, "phase": phase, "unit": unit, "stages": self.stages,
            "metrics": self._metrics, "eta_s": eta,
        })
        if not ok:  # the job moved on without us (cancelled, interrupted): stop
            self._stop = True
            job = self.store.get(self.spec.job_id)
            self.moved_on = job is None or job["attempt"] != self.spec.attempt or job["status"] != Status.RUNNING
        if metrics and self.on_metrics is not None:
            self.on_metrics(step, metrics)

    def should_stop(self) -> bool:
        if self.parent is not None and os.getppid() != self.parent:
            os._exit(1)  # the server is gone; its successor marks this job interrupted
        now = time.monotonic()
        if now - self._last_check > 0.25:
            self._last_check = now
            job = self.store.get(self.spec.job_id)
            self._stop = self._stop or job is None or job["cancel_requested"]
        return self._stop


def exit_reason(exitcode: int | None) -> str:
    """Why a worker process ended, from its exit status (negative: the signal that killed it)."""
    if exitcode == EXIT_DISK_FULL:
        why = "the disk is full: the worker could not record its end state"
    elif exitcode is not None and exitcode < 0:
        name = signal.Signals(-exitcode).name if -exitcode in signal.Signals._value2member_map_ else str(-exitcode)
        why = f"the worker was killed by {name}" + (" (out of memory?)" if name == "SIGKILL" else "")
    else:
        why = f"the worker exited with code {exitcode}"
    return why
