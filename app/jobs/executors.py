"""Where a job attempt runs: a forked process beside the server (``local``, the default) or a Ray task (``ray``).

The :class:`~app.jobs.supervisor.Supervisor` starts each attempt with an :class:`Executor` and watches the
:class:`WorkerHandle` it gets back: whether the attempt still runs, stopping it once a cancel's grace is over (the
cooperative cancel goes through the store either way), and why it ended when it recorded no end state. Both run the
same worker, :func:`app.jobs.worker.run_attempt`: it reads its job from the store under ``MPCU_DATA_DIR`` and writes its
progress, end state and artifacts there, so on Ray every node must see that folder at the same path (shared storage).
A Ray task is never retried by Ray (``max_retries=0``): when its worker or node dies, the job fails and the user's
``resume`` decides, as with a local worker. The same when the cluster's head stops answering (:class:`HeadWatch`),
and sooner than Ray would tell: a Ray driver cannot outlive its cluster (Ray ends this process about 60 s after its
head is gone), so the lab records each running job failed, with why, before that.
"""

from __future__ import annotations

import dataclasses
import multiprocessing
import multiprocessing.forkserver
import multiprocessing.process
import sys
import threading
import time
from types import ModuleType
from typing import Any, Protocol

from app.jobs.worker import EXIT_DISK_FULL, DiskFullExit, WorkerSpec, exit_reason, run_attempt, run_worker


class WorkerHandle(Protocol):
    """One running attempt, as the supervisor sees it (a :class:`multiprocessing.Process`'s subset)."""

    def is_alive(self) -> bool: ...

    def join(self, timeout: float | None = None) -> None: ...

    def terminate(self) -> None:
        """Stop it now (after a cancel's grace, or when the server stops)."""

    def kill(self) -> None:
        """Stop it harder, when :meth:`terminate` did not."""

    def death(self) -> str:
        """Once it ended: why, for the job's error when the attempt recorded no end state."""


class Executor(Protocol):
    """Starts attempts (:meth:`start`); :meth:`close` when the server stops."""

    def start(self, spec: WorkerSpec, *, name: str) -> WorkerHandle: ...

    def close(self) -> None: ...


WORKER_PRELOAD = ("app.jobs.worker", "app.jobs.runners", "torch", "mujoco", "mpcu.data", "mpcu.evaluate",
                  "mpcu.explore.loop", "mpcu.learn.train")
"""What the local workers' fork server imports once, so an attempt starts in a fork instead of importing them."""


class LocalExecutor:
    """Each attempt in a process of this machine (:func:`app.jobs.worker.run_worker`), which dies with the server.

    The processes come from a ``forkserver``: a clean process started once (in the background, when this executor
    is made), which has imported :data:`WORKER_PRELOAD` and forks one worker per attempt, so an attempt starts in
    milliseconds instead of importing torch and MuJoCo anew as a ``spawn`` process does (about 2.5 s here). The fork
    server has run no torch or MuJoCo code, so a fork starts with no threads; it exits when the server does (its
    pipe from the server closes), and each worker dies with its parent (:func:`app.jobs.worker.run_worker`).
    """

    def __init__(self) -> None:
        self._ctx = multiprocessing.get_context("forkserver")
        self._ctx.set_forkserver_preload(list(WORKER_PRELOAD))
        threading.Thread(target=multiprocessing.forkserver.ensure_running, name="mpcu-forkserver", daemon=True).start()

    def start(self, spec: WorkerSpec, *, name: str) -> WorkerHandle:
        proc = self._ctx.Process(target=run_worker, args=(spec,), name=name, daemon=False)
        proc.start()
        return LocalHandle(proc)

    def close(self) -> None:
        pass


class LocalHandle:
    """A local worker process."""

    def __init__(self, proc: multiprocessing.process.BaseProcess) -> None:
        self.proc = proc

    def is_alive(self) -> bool:
        return self.proc.is_alive()

    def join(self, timeout: float | None = None) -> None:
        self.proc.join(timeout)

    def terminate(self) -> None:
        self.proc.terminate()

    def kill(self) -> None:
        self.proc.kill()

    def death(self) -> str:
        return exit_reason(self.proc.exitcode)


def ray_task_options(resources: dict[str, float]) -> dict[str, Any]:
    """``ray.remote`` options of a job's task: ``resources``' ``CPU`` (default 1) and ``GPU`` as Ray's
    ``num_cpus``/``num_gpus``, the other keys custom resources; never retried by Ray; a fresh worker process per
    attempt (``max_calls=1``: nothing of one job, its stdout or priority, leaks into the next)."""
    custom = dict(resources)
    return {"num_cpus": custom.pop("CPU", 1), "num_gpus": custom.pop("GPU", 0), "resources": custom,
            "max_retries": 0, "max_calls": 1}


class HeadWatch:
    """Whether the Ray cluster's head still answers at ``address``: a TCP connect at most every :data:`EVERY_S`;
    :meth:`lost` says why once it has not answered for :data:`LOST_AFTER_S`."""

    EVERY_S = 2.0
    LOST_AFTER_S = 10.0

    def __init__(self, address: str) -> None:
        self.address = address
        self._checked = -float("inf")
        self._since: float | None = None  # when the head first did not answer (since it last did)
        self._why: str | None = None

    def lost(self) -> str | None:
        """Why the head is gone (``None`` while it answers, or for less than :data:`LOST_AFTER_S`)."""
        from mpcu.cluster.ray import unreachable

        now = time.monotonic()
        if now - self._checked >= self.EVERY_S:
            self._checked = now
            self._why = unreachable(self.address, timeout_s=1.0)
            self._since = None if self._why is None else (self._since if self._since is not None else now)
        if self._since is None or now - self._since < self.LOST_AFTER_S:
            return None
        return (f"the Ray cluster's head at {self.address} stopped answering ({self._why}) "
                f"{now - self._since:.0f} s ago")


class RayExecutor:
    """Each attempt as a Ray task (:func:`ray_attempt`) on the cluster at ``address``
    (:func:`mpcu.cluster.ray.connect`).

    Raises:
        mpcu.cluster.ray.RayUnavailable: Ray is not installed, or the cluster does not answer.
        mpcu.cluster.ray.NoNodeFits: no node has ``resources`` (every job would stay queued).
    """

    def __init__(self, address: str | None, *, resources: dict[str, float] | None = None) -> None:
        from mpcu.cluster.ray import check_fits, connect, head_address, require_ray

        self._owned = not require_ray().is_initialized()
        self.ray = connect(address)
        self.options = ray_task_options(resources or {})
        check_fits(self.ray, num_cpus=self.options["num_cpus"], num_gpus=self.options["num_gpus"],
                   resources=self.options["resources"])
        self._remote = self.ray.remote(**self.options)(ray_attempt)
        self.lab_ip: str = self.ray.util.get_node_ip_address()
        self.head = HeadWatch(head_address(self.ray))

    def start(self, spec: WorkerSpec, *, name: str) -> WorkerHandle:
        # Absolute paths: a Ray worker's working directory is not the server's.
        spec = dataclasses.replace(spec, db_path=spec.db_path.resolve(), jobs_dir=spec.jobs_dir.resolve())
        return RayHandle(self.ray, self._remote.options(name=name).remote(spec, self.lab_ip), self.head)

    def close(self) -> None:
        if self._owned and self.ray.is_initialized():
            self.ray.shutdown()


class RayHandle:
    """A job's Ray task (its ``ObjectRef``): done once the ref is ready, stopped by ``ray.cancel(force=True)``;
    ended too once the cluster's head is lost (``head``), whose task's fate Ray can no longer tell."""

    CANCEL_EVERY_S = 5.0
    """:meth:`terminate` asks Ray again after this long if the task still runs."""

    def __init__(self, ray: ModuleType, ref: Any, head: HeadWatch) -> None:
        self.ray, self.ref, self.head = ray, ref, head
        self._why: str | None = None
        self._cancelled_at: float | None = None

    def is_alive(self) -> bool:
        if self._why is None and (lost := self.head.lost()) is not None:
            self._why = lost
        self.join(0)
        return self._why is None

    def join(self, timeout: float | None = None) -> None:
        if self._why is None:
            ready, _ = self.ray.wait([self.ref], timeout=timeout)
            if ready:
                self._why = self._outcome()

    def _outcome(self) -> str:
        """Why the task ended (only used when the attempt recorded no end state)."""
        exc = self.ray.exceptions
        try:
            code = self.ray.get(self.ref, timeout=10)
        except exc.TaskCancelledError:
            return "the Ray task was cancelled"
        except exc.RayTaskError as err:  # the worker raised past its own handlers
            return f"the worker failed on its Ray node: {_first_line(err.cause if err.cause is not None else err)}"
        except exc.NodeDiedError as err:
            return f"the Ray node running the worker died: {_first_line(err)}"
        except exc.RayError as err:  # WorkerCrashedError, OutOfMemoryError, LocalRayletDiedError, ...
            return (f"the Ray worker died (its process or its node was killed?): "
                    f"{type(err).__name__}: {_first_line(err)}")
        return exit_reason(code if isinstance(code, int) else None)

    def terminate(self) -> None:
        if self.head.lost() is not None:
            return  # no cluster to ask
        now = time.monotonic()
        if self._cancelled_at is None or now - self._cancelled_at > self.CANCEL_EVERY_S:
            self._cancelled_at = now
            self.ray.cancel(self.ref, force=True)

    def kill(self) -> None:
        self._cancelled_at = None
        self.terminate()

    def death(self) -> str:
        return self._why or "the Ray task ended"


def _first_line(exc: BaseException) -> str:
    """The first sentence of an exception's message (Ray's run on for a paragraph)."""
    lines = [line.strip() for line in str(exc).splitlines() if line.strip()]
    return lines[0].split(". ")[0].rstrip(".") if lines else type(exc).__name__


def ray_attempt(spec: WorkerSpec, lab_ip: str | None) -> int:
    """A job's Ray task: :func:`app.jobs.worker.run_attempt` in this Ray worker, with the CPUs Ray gave it, and
    without the parent-death watch (the server is no parent here: when it dies, Ray ends its tasks, and an attempt
    that outlives it stops at its next report, which the next server's store refuses). The live rerun stream goes to
    the lab's loopback proxy, so only a task on the lab's own machine keeps it (the ``.rrd`` recording is written
    either way).
    Returns the worker's exit status (0, or :data:`app.jobs.worker.EXIT_DISK_FULL`)."""
    from mpcu.cluster.ray import require_ray

    ray = require_ray()

    context = ray.get_runtime_context()
    cpus = int(context.get_assigned_resources().get("CPU", 1))
    ip = ray.util.get_node_ip_address()
    if spec.rerun_url is not None and ip != lab_ip:
        spec = dataclasses.replace(spec, rerun_url=None)
    saved = sys.stdout, sys.stderr
    try:
        run_attempt(spec, parent=None, threads=max(1, cpus), where=f"on Ray node {context.get_node_id()} ({ip})")
    except DiskFullExit:
        return EXIT_DISK_FULL
    finally:
        log = sys.stdout
        sys.stdout, sys.stderr = saved
        if log is not saved[0]:
            log.close()
    return 0


def make_executor(executor: str, *, ray_address: str | None = None,
                  ray_resources: dict[str, float] | None = None) -> Executor:
    """The executor a lab's settings name (``MPCU_EXECUTOR``)."""
    if executor == "ray":
        return RayExecutor(ray_address, resources=ray_resources)
    if executor == "local":
        return LocalExecutor()
    raise ValueError(f"MPCU_EXECUTOR must be local or ray, not {executor!r}")
