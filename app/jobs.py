"""Job kinds, their config schemas (the core's own dataclasses) and the worker processes.

A job runs in a worker process (forked from a fork server that has imported torch and MuJoCo, or a Ray task
with ``MPCU_EXECUTOR=ray``: :mod:`app.executors`), never in the web process, so training never slows the API.
The worker reports through the :class:`~app.db.JobStore`; the :class:`Supervisor` thread in the web process starts
queued jobs under the concurrency limit and enforces cancel.
"""

from __future__ import annotations

import contextlib
import ctypes
import dataclasses
import json
import os
import signal
import sys
import threading
import time
import traceback
from collections.abc import Callable
from pathlib import Path
from typing import TYPE_CHECKING, Any

from pydantic import ConfigDict, TypeAdapter

from app.db import JobStore, Status, StoreFullError, TransitionError, is_disk_full
from mpcu.data import GenerateConfig
from mpcu.evaluate import EvalJobConfig
from mpcu.explore.config import ExploreConfig
from mpcu.learn.targets import HeldoutPairs
from mpcu.learn.train import TrainJobConfig
from mpcu.storage import remove_scratch

if TYPE_CHECKING:
    from app.executors import Executor, WorkerHandle

_STRICT = ConfigDict(extra="forbid", allow_inf_nan=False, str_max_length=256, strict=True)


# The core's dataclasses, unchanged, with pydantic's strictness attached: one schema, no copy.
class GenerateSchema(GenerateConfig):
    __pydantic_config__ = _STRICT


class TrainSchema(TrainJobConfig):
    __pydantic_config__ = _STRICT


class EvaluateSchema(EvalJobConfig):
    __pydantic_config__ = _STRICT


class ExploreSchema(ExploreConfig):
    __pydantic_config__ = _STRICT


KINDS: dict[str, TypeAdapter[Any]] = {
    "generate": TypeAdapter(GenerateSchema),
    "train": TypeAdapter(TrainSchema),
    "evaluate": TypeAdapter(EvaluateSchema),
    "explore": TypeAdapter(ExploreSchema),
}

RESUMES_FROM = {"train": "the last checkpoint", "explore": "the last finished round"}
"""Where ``resume`` continues a job of each kind (any other kind runs again from the start)."""


def has_shipped_model(env: str) -> bool:
    """Whether the core ships a model of scene ``env`` (a run directory is complete once it has ``config.json``,
    :func:`mpcu.storage.save_run`)."""
    from mpcu.storage import default_run_dir

    return (default_run_dir(env) / "config.json").is_file()


def shipped_models() -> list[dict[str, Any]]:
    """The models shipped with the core: one per registered scene that has one (a new scene may ship none)."""
    from mpcu.envs import ENV_NAMES
    from mpcu.storage import default_run_dir

    return [{"id": f"default-{env}", "env": env, "source": "shipped", "job_id": None,
             "path": str(default_run_dir(env))} for env in ENV_NAMES if has_shipped_model(env)]


def resolve_model(run: str | None, env: str, store: JobStore, jobs_dir: Path) -> Path:
    """A model id (``default-ENV`` or a succeeded train job's id) to its run directory."""
    from mpcu.storage import default_run_dir

    if run is None or run == f"default-{env}":
        if not has_shipped_model(env):
            raise ValueError(f"scene {env} ships no model: name a succeeded train job of it as the run")
        return default_run_dir(env)
    job = store.get(run)
    if job is None or job["kind"] != "train" or job["status"] != Status.SUCCEEDED:
        raise ValueError(f"run {run!r} is not a shipped model or a succeeded train job")
    if job["config"].get("env") != env:
        raise ValueError(f"run {run!r} was trained on {job['config'].get('env')}, not {env}")
    return jobs_dir / run


# ---------------------------------------------------------------------------------------
# The worker process
# ---------------------------------------------------------------------------------------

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
    server: with its parent, the fork server (:func:`_die_with_parent`; :meth:`_Reporter.should_stop` also watches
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
    reporter = _Reporter(store, spec, parent)
    try:
        result = _run_kind(job["kind"], job["config"], job_dir, reporter, store, spec)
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
             (str(Path(__file__).resolve().parent.parent), "<lab>"), (sys.prefix, "<python>")]
    for root, name in sorted(roots, key=lambda r: -len(r[0])):
        if root and root not in (".", "/"):
            text = text.replace(root, name)
    return text


class _Reporter:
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


def _run_kind(
    kind: str, config: dict[str, Any], job_dir: Path, rep: _Reporter, store: JobStore, spec: WorkerSpec
) -> dict[str, Any]:
    from mpcu.progress import Progress

    stage = {"generate": "generating", "evaluate": "evaluating"}.get(kind, kind)

    def on_progress(p: Progress) -> None:
        rep.progress(step=p.step, total=p.total, phase=stage, unit=p.unit, metrics=dict(p.metrics))

    if kind in ("generate", "evaluate"):
        rep.stages = [stage]
        rep.progress(step=0, total=0, phase=stage, metrics={})
    if kind == "generate":
        from mpcu.data import generate

        meta = generate(GenerateConfig(**config), job_dir / "dataset.npz", on_progress=on_progress,
                        should_stop=rep.should_stop)
        return {"scenarios": meta["n"], "env": meta["env"]}
    if kind == "train":
        return _run_train(TrainJobConfig(**config), job_dir, rep, store, spec)
    if kind == "explore":
        return _run_explore(ExploreConfig(**config), job_dir, rep, spec)
    if kind == "evaluate":
        from mpcu.evaluate import EvalConfig, evaluate, export_records
        from mpcu.storage import load_run, write_json

        cfg = EvalJobConfig(**config)
        models = load_run(resolve_model(cfg.run, cfg.env, store, spec.jobs_dir))
        base = EvalConfig(**{f.name: getattr(cfg, f.name) for f in dataclasses.fields(EvalConfig)})
        result = evaluate(base, models, on_progress=on_progress)
        from mpcu.envs import make_env

        write_json(job_dir / "export.json", export_records(result, make_env(cfg.env)))
        write_json(job_dir / "summary.json", result.summary)
        return {**result.summary, **_dataset_size(models.meta)}
    raise ValueError(f"unknown job kind {kind!r}")


EXPLORE_HEADLINE = ("scenarios", "aimed_one_step_pose", "uniform_one_step_pose", "aimed_rollout_position",
                    "uniform_rollout_position", "curiosity_spearman", "collected_interaction_rate", "elapsed_s")
"""An explore round's figures shown first in the job's progress, and kept in its result (of the last round)."""


def _run_explore(cfg: ExploreConfig, job_dir: Path, rep: _Reporter, spec: WorkerSpec) -> dict[str, Any]:
    """The loop into the job's folder (its run directory): progress in rounds, each finished round's metrics in the
    progress and in ``explore.rrd``. A resumed job continues from its last finished round (``curves.json``)."""
    from app.explore_record import ExploreRecorder
    from mpcu.explore.loop import explore
    from mpcu.explore.store import read_curves
    from mpcu.progress import Progress

    # One stage counted in rounds (the loop's own phases, choose -> simulate -> train, turn over within a round:
    # as stages they would give no pace to estimate the rest from).
    rep.stages = ["exploring"]

    def on_progress(p: Progress) -> None:
        metrics = {**{k: p.metrics[k] for k in EXPLORE_HEADLINE if k in p.metrics}, **p.metrics}
        rep.progress(step=p.step, total=p.total, phase="exploring", unit="rounds", metrics=metrics)

    with contextlib.suppress(ValueError):  # no round finished yet
        print(f"resuming after round {len(read_curves(job_dir)['rows']) - 1}")
    recorder = ExploreRecorder(job_dir, recording_id=spec.job_id, live_url=spec.rerun_url)
    print(f"recording to {recorder.path}; live viewer: {spec.rerun_url if recorder.live else 'off'}")
    with recorder:
        recorder.round_finished()  # the rounds an earlier attempt finished, when resumed
        rep.on_metrics = lambda _step, _metrics: recorder.round_finished()
        try:
            rows = explore(cfg, job_dir, on_progress=on_progress, should_stop=rep.should_stop).rows
        finally:
            rep.on_metrics = None
    last = rows[-1]
    return {"rounds": len(rows) - 1, **{k: last[k] for k in EXPLORE_HEADLINE if k in last}}


EVAL_EPISODES = 50
"""Held-out layouts of the evaluation that ends every train job."""
RECORDED_CHOICES = 3
"""Of those, the first few whose start action and MPCu's choice the job's recording shows in 3-D."""


def _run_train(
    cfg: TrainJobConfig, job_dir: Path, rep: _Reporter, store: JobStore, spec: WorkerSpec
) -> dict[str, Any]:
    from app.recording import TrainRecorder
    from mpcu.data import generate
    from mpcu.envs import make_env
    from mpcu.evaluate import EvalConfig, evaluate, held_out_cases
    from mpcu.learn.train import PHASES, train
    from mpcu.progress import Progress
    from mpcu.storage import (
        load_dataset,
        load_train_state,
        save_run,
        save_train_state,
        write_json,
    )

    env = make_env(cfg.env)
    # Each stage reports in its own units (scenarios, each phase's optimiser steps, evaluation episodes).
    generating = cfg.data is None and not (job_dir / "dataset.npz").exists()
    rep.stages = [*(["generating"] if generating else []), *PHASES, "evaluating"]
    rep.progress(step=0, total=0, phase=rep.stages[0], metrics={})
    losses: LossLog | None = None

    def staged(phase: str | None = None) -> Callable[[Progress], None]:
        def on_progress(p: Progress) -> None:
            if p.metrics and losses is not None:
                losses.add(phase or p.phase, p.step, dict(p.metrics))
            rep.progress(step=p.step, total=p.total, phase=phase or p.phase, unit=p.unit, metrics=dict(p.metrics))

        return on_progress

    if cfg.data is not None:
        source = store.get(cfg.data)
        if source is None or source["kind"] != "generate" or source["status"] != Status.SUCCEEDED:
            raise ValueError(f"data {cfg.data!r} is not a succeeded generate job")
        data_path = spec.jobs_dir / cfg.data / "dataset.npz"
    else:
        data_path = job_dir / "dataset.npz"
        if not data_path.exists():
            generate(GenerateConfig(env=cfg.env, n=cfg.n, seed=cfg.seed, chunk=progress_chunk(cfg.n)), data_path,
                     on_progress=staged("generating"), should_stop=rep.should_stop)
    data = load_dataset(data_path)
    if data.meta["env"] != cfg.env:
        raise ValueError(f"dataset is for {data.meta['env']}, not {cfg.env}")
    state_path = job_dir / "train_state.pt"
    resume = load_train_state(state_path) if state_path.exists() else None
    if resume is not None:
        print(f"resuming from step {resume.step}")
    # What an earlier attempt logged past its checkpoint is trained again; the rest is kept.
    losses = LossLog(job_dir / "losses.json", keep=(PHASES[0], resume.step) if resume is not None else None)
    recorder = TrainRecorder(job_dir / "recording.rrd", recording_id=f"{spec.job_id}-{spec.attempt}",
                             live_url=spec.rerun_url)
    print(f"recording to {job_dir / 'recording.rrd'}; live viewer: "
          f"{spec.rerun_url if recorder.live else 'off'}")

    def recorded(on_progress: Callable[[Progress], None]) -> Callable[[Progress], None]:
        """``on_progress`` that also records every report with figures, at the phase's own optimiser step."""

        def both(p: Progress) -> None:
            on_progress(p)
            if p.metrics:
                recorder.log_metrics(p.step, dict(p.metrics), phase=p.phase)

        return both

    with recorder:
        if resume is not None:  # checkpoints are taken in the dynamics phase: every row is the dynamics model's
            for row in resume.history:
                recorder.log_metrics(int(row["step"]), {k: v for k, v in row.items() if k not in ("step", "elapsed_s")},
                                     phase=PHASES[0])
        try:
            result = train(data, cfg.train_config(), on_progress=recorded(staged()),
                           should_stop=rep.should_stop,
                           on_checkpoint=lambda s: save_train_state(state_path, s), resume=resume)
        finally:
            losses.flush()
        save_run(job_dir, result.models, history=result.history, summary=result.summary)
        if result.heldout is not None:
            write_json(job_dir / "calibration.json", calibration_artifact(result.heldout))
            recorder.log_calibration(result.heldout.predicted.numpy(), result.heldout.actual.numpy(),
                                     hit=result.heldout.hit.numpy(), figures=result.summary)
        cases = held_out_cases(env, EVAL_EPISODES, seed=1)
        evaluation = evaluate(EvalConfig(env=cfg.env, planner="gradient", episodes=EVAL_EPISODES, seed=1),
                              result.models, cases, on_progress=staged("evaluating"))
        summary = evaluation.summary
        recorder.log_evaluation(summary)
        shown = slice(0, RECORDED_CHOICES)  # the first few cases, as they come: no cherry-picking
        recorder.log_choices(env, result.models, cases.layout.take(shown), evaluation.initial_action[shown],
                             evaluation.action[shown])
        write_json(job_dir / "evaluation.json", summary)
    return {**result.summary, "interaction_rate": summary["interaction_rate"],
            "pre_interaction_rate": summary["pre_interaction_rate"], **_dataset_size(result.models.meta)}


def progress_chunk(n: int) -> int:
    """Scenarios per generated chunk in a train job: about ten progress reports, in chunks of 256 to 2048."""
    return max(256, min(2048, -(-n // 10)))


def _dataset_size(meta: dict[str, Any]) -> dict[str, int]:
    """``dataset_scenarios``: the size of the dataset a model trained on (all its splits), from its provenance."""
    n = meta.get("dataset", {}).get("n") if isinstance(meta.get("dataset"), dict) else None
    return {"dataset_scenarios": int(n)} if isinstance(n, int) else {}


def calibration_artifact(pairs: HeldoutPairs) -> dict[str, Any]:
    """``calibration.json``: per held-out scenario, predicted and actual log error and whether an object moved
    (the job's result holds their Spearman and bias)."""
    return {"predicted": [round(float(v), 5) for v in pairs.predicted.tolist()],
            "actual": [round(float(v), 5) for v in pairs.actual.tolist()],
            "hit": [bool(v) for v in pairs.hit.tolist()]}


class LossLog:
    """A train job's loss history as its reports arrive, in ``losses.json`` (``{"history": [{"phase", "step",
    metric: value, ...}]}``, ``step`` counted within its phase), rewritten atomically at most every ``every_s``:
    the dashboard draws it while the job runs and after a reload."""

    def __init__(self, path: Path, *, keep: tuple[str, int] | None = None, every_s: float = 1.0) -> None:
        """``keep=(phase, step)``: a resumed run keeps an earlier attempt's rows of ``phase`` up to ``step``."""
        from mpcu.storage import write_json

        self.path, self.every_s, self._write = path, every_s, write_json
        self.rows: list[dict[str, Any]] = []
        if keep is not None and path.is_file():
            with contextlib.suppress(OSError, ValueError, AttributeError):
                old = json.loads(path.read_text()).get("history", [])
                self.rows = [r for r in old if isinstance(r, dict) and r.get("phase") == keep[0]
                             and isinstance(r.get("step"), int) and r["step"] <= keep[1]]
        self._written = 0.0

    def add(self, phase: str, step: int, metrics: dict[str, float]) -> None:
        self.rows.append({"phase": phase, "step": step, **metrics})
        if time.monotonic() - self._written >= self.every_s:
            self.flush()

    def flush(self) -> None:
        self._write(self.path, {"history": self.rows})
        self._written = time.monotonic()


# ---------------------------------------------------------------------------------------
# The supervisor (in the web process)
# ---------------------------------------------------------------------------------------

CANCEL_GRACE_S = 1.2
"""A worker gets this long to stop by itself after a cancel before it is terminated."""


class Supervisor:
    """Starts queued jobs under the concurrency limit, reaps workers, enforces cancel."""

    def __init__(
        self, store: JobStore, jobs_dir: Path, *, max_concurrent: int, rerun_url: str | None, paused: bool = False,
        executor: Executor | None = None,
    ) -> None:
        """``executor`` starts each attempt (default: a local forked process, :class:`app.executors.LocalExecutor`);
        the supervisor closes it when it stops."""
        from app.executors import LocalExecutor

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
    :meth:`~app.executors.WorkerHandle.death`) and what ``resume`` does."""
    hint = {"train": "resume continues from its last checkpoint",
            "explore": "resume continues from its last finished round"}.get(job["kind"], "resume runs it again")
    return f"{why}; {hint}"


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
