"""``mpcu sweep``: a grid of explore, train or evaluate runs (scenes x strategies, model kinds or planners x seeds)
in local processes or as Ray tasks.

Every run is one :class:`~mpcu.cluster.tasks.Task` into ``ROOT/ENV/NAME-sSEED``: an explore run where ``mpcu bench
--section explore`` puts it (the same grid; :func:`mpcu.bench.explore_runs.load_runs` reads it), so their tables
read a sweep's runs and each resumes the others'; a train run as a run directory ``mpcu evaluate --run`` takes; an
evaluation's summary. A run already finished there is not run again; a partial explore run resumes from its last
finished round; a directory holding another config's run fails that run (it is refused, not overwritten). One root
holds one kind of sweep (its manifest says which).

Execution is pluggable (:mod:`mpcu.cluster.executors`): its ``LocalExecutor`` runs ``workers`` processes at once
(one: in this process), its ``RayExecutor`` one Ray task per run with ``num_cpus`` CPUs (and any custom resources).
On Ray, each task writes its run directory on the node it runs on: **the root must be a path every node sees** (a
shared file system mounted at the same path on the driver and every node: NFS, a cluster file system, or one
machine). The driver reads the root too (finished runs, the tables, the manifest). Every node needs ``mpcu``
installed (the tasks import :mod:`mpcu.cluster.executors`).

Retries are the driver's, one attempt per task (Ray's own retries off), so every attempt is seen and counted: a
system failure (a worker or node lost, a broken process pool) is retried up to ``max_retries`` times, an exception
in the run too when ``retry_exceptions`` (Ray's meaning of both: one budget). A run that still fails is recorded with
its error; the others go on. The sweep ends with ``ROOT/manifest.json`` (every run: config, status, error, attempts,
the node of each attempt, wall times; rewritten as each run ends) and its kind's table per scene
(:func:`mpcu.cluster.tasks.report_kind`: explore's is the bench's). Progress leaves through ``on_progress``: one
report per finished run, and between them, every :data:`POLL_S` seconds, one whose ``note`` tells how far the runs
under way are (each run's own ``progress.json``, :func:`mpcu.cluster.tasks.read_progress`), so a sweep of a few long
runs does not sit at 0 for its whole length.
"""

from __future__ import annotations

import dataclasses
import json
import threading
import time
from collections.abc import Callable, Mapping, Sequence
from pathlib import Path
from typing import Any, Literal

from mpcu.cluster.executors import Attempt, Executor
from mpcu.cluster.tasks import Task, make_tasks, read_progress, report_kind
from mpcu.progress import Progress, ProgressFn
from mpcu.storage import write_json

MANIFEST = "manifest.json"
MANIFEST_FORMAT = 1
Status = Literal["pending", "succeeded", "failed"]


@dataclasses.dataclass(frozen=True, kw_only=True)
class RunSpec:
    """One run of the grid: its task and its directory."""

    task: Task
    out: Path

    @property
    def config(self) -> Any:
        """The task's config: an ``ExploreConfig``, ``TrainJobConfig`` or ``EvalJobConfig``."""
        return self.task.config

    @property
    def kind(self) -> str:
        return self.task.kind

    @property
    def key(self) -> str:
        """``ENV/NAME-sSEED``: the run directory relative to the root."""
        return self.task.key


def grid(root: str | Path, envs: Sequence[str], names: Sequence[str], seeds: int | Sequence[int], *,
         kind: str = "explore", per_name: Mapping[str, Mapping[str, Any]] | None = None,
         **overrides: Any) -> list[RunSpec]:
    """Every env x seed x name of ``kind`` (``names``: strategies, model kinds or planners; ``seeds``: a count,
    ``0..N-1``, or the seeds), with ``overrides`` of its config (explore: ``rounds``, ``per_round``, ``steps``, ...;
    train: ``n``, ``steps``, ``hidden``, ... and the task's ``test_n``; evaluate: ``episodes``, ``budget``, ``run``)
    and, for one name's runs, ``per_name[name]``'s on top (:func:`mpcu.cluster.tasks.make_tasks`).

    Raises:
        ValueError: no env, name or seed, a repeat, or a config its dataclass refuses (unknown scene, strategy, ...).
    """
    seed_list = list(range(seeds)) if isinstance(seeds, int) else list(seeds)
    if not envs or not names or not seed_list:
        raise ValueError("a sweep needs at least one env, name and seed")
    if len(set(names)) != len(names) or len(set(envs)) != len(envs) or len(set(seed_list)) != len(seed_list):
        raise ValueError("a sweep's envs, names and seeds must not repeat")
    tasks = make_tasks(kind, envs, names, seed_list, per_name=per_name, **overrides)
    return [RunSpec(task=t, out=Path(root) / t.key) for t in tasks]


def finished(spec: RunSpec) -> bool:
    """Whether ``spec``'s directory holds its run, finished (a run of another config does not count)."""
    return spec.task.finished(spec.out)


# ---------------------------------------------------------------- the grid runner


@dataclasses.dataclass(kw_only=True)
class RunRecord:
    """A run's outcome so far (a manifest entry)."""

    spec: RunSpec
    status: Status = "pending"
    attempts: list[Attempt] = dataclasses.field(default_factory=list)
    reused: bool = False
    """Finished before this sweep (not run again)."""
    previous: dict[str, Any] | None = None
    """A reused run's entry in the manifest of the sweep that ran it, if there was one."""

    @property
    def error(self) -> str | None:
        return self.attempts[-1].error if self.status == "failed" and self.attempts else None

    def to_json(self, root: Path) -> dict[str, Any]:
        task = self.spec.task
        last = self.attempts[-1] if self.attempts else None
        entry: dict[str, Any] = {
            **task.labels(), "dir": _relative(self.spec.out, root), "config": task.config_json(),
            "status": self.status, "error": self.error, "reused": self.reused,
            "attempts": len(self.attempts), "node": last.node if last else None, "host": last.host if last else None,
            "wall_s": last.wall_s if last else None, "history": [a.to_json() for a in self.attempts],
        }
        if self.reused and self.previous is not None:  # where and how it ran, from the sweep that ran it
            entry.update({k: self.previous.get(k) for k in ("attempts", "node", "host", "wall_s", "history")})
        return entry


def _relative(path: Path, root: Path) -> str:
    try:
        return str(path.relative_to(root))
    except ValueError:
        return str(path)


POLL_S = 2.0
"""How often a sweep reads its unfinished runs' progress files for its progress note."""
NOTE_RUNS = 3
"""The most runs under way a progress note names (then ``+K more``)."""


def progress_note(records: Sequence[RunRecord], *, since: float) -> str:
    """How far each unfinished run written to since ``since`` (``time.time()``) is: ``ENV/NAME-sSEED phase
    step/total unit``, runs ``; ``-separated, at most :data:`NOTE_RUNS` of them; empty when none is under way."""
    parts = []
    for record in records:
        if record.status != "pending":
            continue
        p = read_progress(record.spec.out, since=since)
        if p is not None:
            parts.append(f"{record.spec.task.key} {p.phase} {p.step}/{p.total} {p.unit}".replace("  ", " ").strip())
    more = f"; +{len(parts) - NOTE_RUNS} more" if len(parts) > NOTE_RUNS else ""
    return "; ".join(parts[:NOTE_RUNS]) + more


OnChange = Callable[["RunRecord | None", list["RunRecord"]], None]
"""Told of each run that ended (its record) and, once before any runs, of the whole grid (``None``)."""


def run_grid(specs: Sequence[RunSpec], executor: Executor, *, max_retries: int = 2, retry_exceptions: bool = True,
             on_progress: ProgressFn | None = None, on_change: OnChange | None = None,
             poll_s: float = POLL_S) -> list[RunRecord]:
    """Run every spec not :func:`finished` yet on ``executor``, retrying failed attempts (the module docstring).

    ``on_progress`` gets one report per finished run (the reused ones first) and, every ``poll_s`` seconds while runs
    are under way, one noting their progress (:func:`progress_note`; from another thread, never at once with the
    others); ``on_change`` gets that run's record and every record (the manifest's writer), and ``None`` with every
    record once before the first run starts.
    Returns the records in ``specs``' order; a failed run is a record, never an exception.
    """
    if max_retries < 0:
        raise ValueError(f"max_retries must be >= 0, got {max_retries}")
    if not poll_s > 0:
        raise ValueError(f"poll_s must be > 0 seconds, got {poll_s}")
    records = [RunRecord(spec=s) for s in specs]
    done = 0
    started = time.time()
    reporting = threading.Lock()  # the poller's reports and the ended runs' never overlap
    finished_grid = threading.Event()

    def report(note: str = "") -> None:
        if on_progress is None:
            return
        with reporting:
            metrics = {s: float(sum(r.status == s for r in records)) for s in ("succeeded", "failed")}
            on_progress(Progress(step=done, total=len(records), metrics=metrics, unit="runs", phase="runs",
                                 note=note))

    def poll() -> None:
        while not finished_grid.wait(poll_s):
            if note := progress_note(records, since=started):
                report(note)

    def ended(record: RunRecord) -> None:
        nonlocal done
        done += 1
        if on_change is not None:
            on_change(record, records)
        report()

    for record in records:
        if finished(record.spec):
            record.status, record.reused = "succeeded", True
            ended(record)
    if on_change is not None:  # before anything runs: a driver that dies leaves the grid on record
        on_change(None, records)
    pending: dict[Any, RunRecord] = {executor.submit(r.spec): r for r in records if r.status == "pending"}
    poller = threading.Thread(target=poll, name="mpcu-sweep-progress", daemon=True)
    if on_progress is not None and pending:
        poller.start()
    try:
        while pending:
            for handle, attempt in executor.wait(pending.keys()):
                record = pending.pop(handle)
                record.attempts.append(attempt)
                retry = attempt.kind == "system" or (attempt.kind == "exception" and retry_exceptions)
                if attempt.error is None:
                    record.status = "succeeded"
                elif retry and len(record.attempts) <= max_retries:
                    pending[executor.submit(record.spec)] = record
                    continue
                else:
                    record.status = "failed"
                ended(record)
    finally:
        finished_grid.set()
        if poller.is_alive():
            poller.join()
        executor.close(list(pending))
    return records


# ---------------------------------------------------------------- the sweep


@dataclasses.dataclass(frozen=True, kw_only=True)
class SweepResult:
    records: list[RunRecord]
    manifest: Path
    tables: list[str]
    """The explore table of each scene (:func:`mpcu.bench.explore.report`'s lines), for the caller to print."""
    figures: dict[str, dict[str, Any]]
    """``report``'s figures per scene."""
    wall_s: float

    @property
    def failed(self) -> list[RunRecord]:
        return [r for r in self.records if r.status == "failed"]


def read_manifest(root: str | Path) -> dict[str, Any] | None:
    """``ROOT/manifest.json``, or ``None`` when there is none (or it is unreadable)."""
    try:
        blob = json.loads((Path(root) / MANIFEST).read_text())
    except (OSError, json.JSONDecodeError):
        return None
    return blob if isinstance(blob, dict) and isinstance(blob.get("runs"), list) else None


def sweep(root: str | Path, specs: Sequence[RunSpec], executor: Executor, *, max_retries: int = 2,
          retry_exceptions: bool = True, on_progress: ProgressFn | None = None, poll_s: float = POLL_S) -> SweepResult:
    """Run (or resume) ``specs`` (:func:`grid`, one kind) under ``root`` on ``executor``, write ``ROOT/manifest.json``
    and build each scene's table (the module docstring). A failed run is in the result and the manifest, not raised.

    Raises:
        ValueError: no spec, specs of several kinds, or a root whose manifest is another kind's sweep.
    """
    root = Path(root)
    kinds = {s.kind for s in specs}
    if len(kinds) != 1:
        raise ValueError(f"a sweep runs one kind of task, got {', '.join(sorted(kinds)) or 'none'}")
    (kind,) = kinds
    manifest = read_manifest(root) or {}
    if manifest.get("kind", "explore" if manifest else kind) != kind:
        raise ValueError(f"{root} holds a {manifest.get('kind', 'explore')} sweep: give the {kind} sweep another "
                         "--out")
    t0, started = time.perf_counter(), time.time()
    previous = {(e.get("dir"), json.dumps(e.get("config"), sort_keys=True)): e
                for e in manifest.get("runs", []) if isinstance(e, dict) and e.get("status") == "succeeded"}

    def write(_: RunRecord | None, records: list[RunRecord]) -> None:
        for r in records:
            if r.reused and r.previous is None:
                r.previous = previous.get((_relative(r.spec.out, root),
                                           json.dumps(r.spec.task.config_json(), sort_keys=True)))
        counts = {s: sum(r.status == s for r in records) for s in ("succeeded", "failed", "pending")}
        write_json(root / MANIFEST, {
            "format": MANIFEST_FORMAT, "kind": kind, "executor": executor.describe(), "max_retries": max_retries,
            "retry_exceptions": retry_exceptions, "started": started, "wall_s": time.perf_counter() - t0,
            **counts, "runs": [r.to_json(root) for r in records]})

    records = run_grid(specs, executor, max_retries=max_retries, retry_exceptions=retry_exceptions,
                       on_progress=on_progress, on_change=write, poll_s=poll_s)
    write(None, records)
    tables: list[str] = []
    figures: dict[str, dict[str, Any]] = {}
    for env in dict.fromkeys(r.spec.config.env for r in records):
        figures[env] = report_kind(kind, root, env, tables.append)
    return SweepResult(records=records, manifest=root / MANIFEST, tables=tables, figures=figures,
                       wall_s=time.perf_counter() - t0)
