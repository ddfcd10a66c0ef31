"""How a sweep's runs execute: one attempt at a run (:func:`run_one`, what a local process or a Ray task runs) and
the executors that start attempts and wait for them (:class:`LocalExecutor`, :class:`RayExecutor`; the
:class:`Executor` protocol :func:`mpcu.cluster.sweep.run_grid` drives). Every node of a Ray sweep imports this
module (its tasks are :func:`_ray_task`).
"""

from __future__ import annotations

import concurrent.futures as cf
import dataclasses
import os
import socket
import sys
import time
from collections.abc import Collection
from concurrent.futures.process import BrokenProcessPool
from pathlib import Path
from typing import TYPE_CHECKING, Any, Literal, Protocol

from mpcu.cluster.tasks import Task

if TYPE_CHECKING:
    from mpcu.cluster.sweep import RunSpec


# ---------------------------------------------------------------- one attempt (what a process or a Ray task runs)


@dataclasses.dataclass(frozen=True, kw_only=True)
class Attempt:
    """One attempt at a run: where it ran, how long, and its error if it failed."""

    node: str | None
    """The Ray node id of the task, or the host name of a local process; ``None`` when the worker was lost."""
    host: str | None
    pid: int | None
    wall_s: float
    """Seconds the attempt ran (a lost one: since it was submitted, its wait included)."""
    error: str | None = None
    """``Type: message`` (first line) of a failed attempt."""
    kind: Literal["exception", "system"] | None = None
    """What failed: the run raised (``exception``), or its worker, node or process pool was lost (``system``)."""

    def to_json(self) -> dict[str, Any]:
        return dataclasses.asdict(self)


class RunFailed(Exception):
    """A run that raised: its :class:`Attempt` (with the error) travels back to the driver inside."""

    def __init__(self, attempt: Attempt) -> None:
        super().__init__(attempt)
        self.attempt = attempt

    def __str__(self) -> str:
        return self.attempt.error or "run failed"


def _one_line(exc: BaseException) -> str:
    text = str(exc).splitlines()[0] if str(exc) else ""
    return f"{type(exc).__name__}: {text}" if text else type(exc).__name__


def run_one(task: Task, out: str | Path, node: str | None = None) -> Attempt:
    """Run (or resume) ``task`` into ``out`` here; its :class:`Attempt`, or :class:`RunFailed` with it."""
    host, pid, t0 = socket.gethostname(), os.getpid(), time.perf_counter()
    try:
        task.run(Path(out))
    except Exception as exc:
        raise RunFailed(Attempt(node=node or host, host=host, pid=pid, wall_s=time.perf_counter() - t0,
                                error=_one_line(exc), kind="exception")) from exc
    return Attempt(node=node or host, host=host, pid=pid, wall_s=time.perf_counter() - t0)


def _ray_task(task: Task, out: str) -> Attempt:
    """What one Ray task runs: :func:`run_one`, recording this node's id."""
    import ray

    return run_one(task, out, node=ray.get_runtime_context().get_node_id())


# ---------------------------------------------------------------- executors


class Executor(Protocol):
    """Runs attempts: ``submit`` starts one and returns a handle, ``wait`` blocks until at least one of ``handles``
    ends and returns those with their :class:`Attempt` (failed ones carry ``error`` and ``kind``)."""

    backend: str

    def submit(self, spec: RunSpec) -> Any: ...

    def wait(self, handles: Collection[Any]) -> list[tuple[Any, Attempt]]: ...

    def describe(self) -> dict[str, Any]:
        """What the manifest records of this executor."""
        ...

    def close(self, pending: Collection[Any]) -> None:
        """Release the workers; ``pending`` handles (an interrupted sweep) are cancelled where possible."""
        ...


def worker_pool(workers: int) -> cf.ProcessPoolExecutor:
    """``workers`` processes, each running torch on ``OMP_NUM_THREADS`` threads (1 unless set)."""
    os.environ.setdefault("OMP_NUM_THREADS", "1")
    return cf.ProcessPoolExecutor(max_workers=workers, initializer=_worker_threads)


def _worker_threads() -> None:
    """A forked worker inherits torch's thread pool from a parent that had imported torch before the variable was
    set (measured: 2 threads per worker on 2 cores, two workers oversubscribing them): size it again."""
    if "torch" in sys.modules:
        try:
            threads = int(os.environ["OMP_NUM_THREADS"])
        except (KeyError, ValueError):
            return
        sys.modules["torch"].set_num_threads(max(1, threads))


class LocalExecutor:
    """``workers`` local processes at once (``OMP_NUM_THREADS=1`` unless set); one worker runs in this process."""

    backend = "local"

    def __init__(self, workers: int = 1) -> None:
        self.workers = workers
        self._pool: cf.ProcessPoolExecutor | None = None
        self._queued: dict[int, RunSpec] = {}  # in-process: run at wait, in submission order
        self._submitted: dict[Any, float] = {}
        self._count = 0

    def submit(self, spec: RunSpec) -> Any:
        handle: Any
        if self.workers <= 1:
            handle = self._count = self._count + 1
            self._queued[handle] = spec
        else:
            if self._pool is None:
                self._pool = worker_pool(self.workers)
            handle = self._pool.submit(run_one, spec.task, str(spec.out))
        self._submitted[handle] = time.perf_counter()
        return handle

    def wait(self, handles: Collection[Any]) -> list[tuple[Any, Attempt]]:
        if self.workers <= 1:
            handle = min(handles)
            spec = self._queued.pop(handle)
            self._submitted.pop(handle)
            try:
                return [(handle, run_one(spec.task, spec.out))]
            except RunFailed as exc:
                return [(handle, exc.attempt)]
        done, _ = cf.wait(handles, return_when=cf.FIRST_COMPLETED)
        out = []
        for future in done:
            t0 = self._submitted.pop(future)
            try:
                out.append((future, future.result()))
            except RunFailed as exc:
                out.append((future, exc.attempt))
            except BrokenProcessPool as exc:  # a worker died: every run in the pool is lost, the pool is rebuilt
                if self._pool is not None:
                    self._pool.shutdown(wait=False, cancel_futures=True)
                    self._pool = None
                out.append((future, _lost(t0, exc)))
            except Exception as exc:  # the call itself failed (e.g. a config that does not pickle)
                out.append((future, Attempt(node=None, host=None, pid=None, wall_s=time.perf_counter() - t0,
                                            error=_one_line(exc), kind="exception")))
        return out

    def describe(self) -> dict[str, Any]:
        return {"backend": self.backend, "workers": self.workers, "host": socket.gethostname()}

    def close(self, pending: Collection[Any]) -> None:
        if self._pool is not None:
            self._pool.shutdown(wait=not pending, cancel_futures=True)
            self._pool = None


def _lost(t0: float, exc: BaseException) -> Attempt:
    return Attempt(node=None, host=None, pid=None, wall_s=time.perf_counter() - t0, error=_one_line(exc),
                   kind="system")


class RayExecutor:
    """One Ray task per attempt on the cluster at ``address`` (:func:`mpcu.cluster.ray.connect`), each needing
    ``num_cpus`` CPUs and ``resources`` (custom resources, e.g. ``{"worker": 1}`` to pin the runs to such nodes).

    Raises:
        RayUnavailable: Ray is not installed, or nothing answers at ``address``.
        NoNodeFits: no node of the cluster has ``num_cpus`` CPUs and ``resources`` (the runs would never start).
    """

    backend = "ray"

    def __init__(self, address: str | None = None, *, num_cpus: float = 1,
                 resources: dict[str, float] | None = None) -> None:
        from mpcu.cluster.ray import check_fits, connect

        self.ray = connect(address)
        check_fits(self.ray, num_cpus=num_cpus, resources=resources)
        self.address, self.num_cpus, self.resources = address, num_cpus, dict(resources or {})
        # One attempt per task: the driver retries, so it sees and counts every attempt.
        self._remote = self.ray.remote(_ray_task).options(num_cpus=num_cpus, resources=self.resources or None,
                                                          max_retries=0, retry_exceptions=False)
        self._submitted: dict[Any, float] = {}

    def submit(self, spec: RunSpec) -> Any:
        ref = self._remote.remote(spec.task, str(spec.out))
        self._submitted[ref] = time.perf_counter()
        return ref

    def wait(self, handles: Collection[Any]) -> list[tuple[Any, Attempt]]:
        ready, _ = self.ray.wait(list(handles), num_returns=1)
        out = []
        for ref in ready:
            t0 = self._submitted.pop(ref)
            try:
                out.append((ref, self.ray.get(ref)))
            except self.ray.exceptions.RayTaskError as exc:
                cause = getattr(exc, "cause", None)
                if isinstance(cause, RunFailed):
                    out.append((ref, cause.attempt))
                else:  # the task failed outside the run (e.g. mpcu cannot be imported on that node)
                    out.append((ref, Attempt(node=None, host=None, pid=None, wall_s=time.perf_counter() - t0,
                                             error=_one_line(cause or exc), kind="exception")))
            except self.ray.exceptions.RayError as exc:  # the worker or its node was lost
                out.append((ref, _lost(t0, exc)))
        return out

    def describe(self) -> dict[str, Any]:
        nodes = [n["NodeID"] for n in self.ray.nodes() if n.get("Alive")]
        return {"backend": self.backend, "address": self.address, "num_cpus": self.num_cpus,
                "resources": self.resources, "nodes_alive": len(nodes)}

    def close(self, pending: Collection[Any]) -> None:
        for ref in pending:
            self.ray.cancel(ref, force=True)
