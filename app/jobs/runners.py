"""What each job kind does in its worker: generate, train (then a short evaluation and a rerun recording),
evaluate and explore, each into the job's folder and reporting through the worker's :class:`~app.jobs.worker.Reporter`.
"""

from __future__ import annotations

import contextlib
import dataclasses
import json
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

from app.db import JobStore, Status
from app.jobs.kinds import resolve_model
from app.jobs.worker import Reporter, WorkerSpec
from mpcu.data import GenerateConfig
from mpcu.evaluate import EvalJobConfig
from mpcu.explore.config import ExploreConfig
from mpcu.learn.targets import HeldoutPairs
from mpcu.learn.train import TrainJobConfig


def run_kind(
    kind: str, config: dict[str, Any], job_dir: Path, rep: Reporter, store: JobStore, spec: WorkerSpec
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


def _run_explore(cfg: ExploreConfig, job_dir: Path, rep: Reporter, spec: WorkerSpec) -> dict[str, Any]:
    """The loop into the job's folder (its run directory): progress in rounds, each finished round's metrics in the
    progress and in ``explore.rrd``. A resumed job continues from its last finished round (``curves.json``)."""
    from app.recording.explore import ExploreRecorder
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
    cfg: TrainJobConfig, job_dir: Path, rep: Reporter, store: JobStore, spec: WorkerSpec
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
