"""What one run of ``mpcu sweep`` is: an explore run, a training run or an evaluation, into its own directory.

A sweep's grid is one kind of :class:`Task` over scenes x one axis x seeds; each task runs into
``ROOT/ENV/NAME-sSEED`` (``NAME``: the strategy, the model kind or the planner), where the local command would put
it, and knows whether its directory already holds it finished:

* :class:`ExploreTask`: ``mpcu explore`` of an :class:`~mpcu.explore.config.ExploreConfig` (``curves.json``; a partial
  run resumes from its last round).
* :class:`TrainTask`: ``mpcu train`` of a :class:`~mpcu.learn.train.TrainJobConfig`, as a lab train job does it
  (``n`` scenarios generated with the run's seed into ``dataset.npz``, or a dataset every node sees), then the trained
  model scored against MuJoCo on the scene's two fixed test sets (:mod:`mpcu.learn.testsets`), and on those of any
  other scenes it names (``score_envs``: a transformer trained on three boxes scored on towers of four and five):
  a run directory ``mpcu evaluate --run`` and ``mpcu error --run`` take, plus ``scores.json``.
* :class:`EvaluateTask`: ``mpcu evaluate`` of an :class:`~mpcu.evaluate.EvalJobConfig` on a run directory (``run``,
  every node must see it) or the shipped model: ``summary.json``.

Every run writes its latest progress report to ``progress.json`` in its directory as it goes (:func:`progress_file`,
at most once a second), where a sweep's driver reads it (:func:`read_progress`) on any executor: the run directory
is where the driver looks anyway. A train or evaluate run writes ``task.json`` (its kind and config) first and its
result last, so a directory with
both holds a finished run, and a directory holding another config's run is refused, not overwritten. Each kind
prints its own table per scene from the finished run directories under the root (mean and 95% interval over
seeds): explore, the bench's table (:func:`mpcu.bench.explore.report`); train, the errors of each model kind;
evaluate, each planner's interaction.
"""

from __future__ import annotations

import dataclasses
import json
import time
from collections.abc import Callable, Mapping, Sequence
from pathlib import Path
from typing import Any, ClassVar

from mpcu.bench import _table as table
from mpcu.bench.explore import report
from mpcu.bench.explore_runs import fmt_ci, load_runs, mean_ci
from mpcu.cluster.axes import AXIS_NAMES
from mpcu.evaluate import EvalJobConfig
from mpcu.explore.config import ExploreConfig
from mpcu.explore.store import read_curves
from mpcu.learn.testsets import TESTSET_KINDS
from mpcu.learn.train import TrainJobConfig
from mpcu.progress import Progress, ProgressFn
from mpcu.storage import config_json, same_config, write_json

Printer = Callable[[str], None]
TASK_FILE = "task.json"
SCORES = "scores.json"
SUMMARY = "summary.json"
PROGRESS = "progress.json"
PROGRESS_EVERY_S = 1.0
"""A run rewrites its ``progress.json`` at most this often (and always at the end of a phase)."""
TEST_SETS = TESTSET_KINDS


@dataclasses.dataclass(frozen=True, kw_only=True)
class Task:
    """One run of a sweep (the module docstring). Subclasses set ``kind``, ``axis`` and ``config``."""

    kind: ClassVar[str]
    axis: ClassVar[str]
    """The grid's axis besides scene and seed: ``strategy``, ``model`` or ``planner``."""
    config: Any

    @property
    def env(self) -> str:
        return str(self.config.env)

    @property
    def seed(self) -> int:
        return int(self.config.seed)

    @property
    def name(self) -> str:
        """The run's value on the axis (a strategy, model kind or planner)."""
        return str(getattr(self.config, self.axis))

    @property
    def key(self) -> str:
        """``ENV/NAME-sSEED``: the run directory relative to the root."""
        return f"{self.env}/{self.name}-s{self.seed}"

    def config_json(self) -> dict[str, Any]:
        return config_json(self.config)

    def labels(self) -> dict[str, Any]:
        """What the manifest names the run by."""
        return {"kind": self.kind, "env": self.env, self.axis: self.name, "seed": self.seed}

    def finished(self, out: Path) -> bool:
        """Whether ``out`` holds this run, finished."""
        raise NotImplementedError

    def run(self, out: Path) -> None:
        """Run (or resume) it into ``out``; an exception when it fails (``ValueError``: ``out`` holds another run)."""
        raise NotImplementedError

    # Results: written as a JSON file after ``task.json``, checked against it.
    result_file: ClassVar[str] = ""

    def _claim(self, out: Path) -> None:
        """Write ``task.json``, or check that the one there is this run's."""
        here = _read(out / TASK_FILE)
        if here is None:
            write_json(out / TASK_FILE, {"kind": self.kind, "config": self.config_json()})
        elif not self._is_mine(here):
            raise ValueError(f"{out} holds a {here.get('kind', 'foreign')} run of another config: give this sweep "
                             "another --out")

    def _is_mine(self, task: dict[str, Any] | None) -> bool:
        """Whether ``task`` (a ``task.json``) is this run's: its kind and config, fields added since at their
        defaults (:func:`mpcu.storage.same_config`)."""
        return (task is not None and task.get("kind") == self.kind
                and same_config(task.get("config"), self.config, self.config_json()))

    def _finished_with_result(self, out: Path) -> bool:
        return self._is_mine(_read(out / TASK_FILE)) and _read(out / self.result_file) is not None


def progress_file(out: Path, every_s: float = PROGRESS_EVERY_S) -> ProgressFn:
    """An ``on_progress`` that writes each report to ``out/progress.json`` (atomically, with the wall-clock time it
    was written), at most once every ``every_s`` seconds but always a phase's first and last report."""
    last_s, last_phase = -float("inf"), None

    def write(p: Progress) -> None:
        nonlocal last_s, last_phase
        now = time.monotonic()
        if p.phase == last_phase and p.step < p.total and now - last_s < every_s:
            return
        last_s, last_phase = now, p.phase
        fields = {f.name: getattr(p, f.name) for f in dataclasses.fields(p)}  # metrics may be any Mapping
        metrics = {k: float(v) for k, v in p.metrics.items()}  # numpy scalars too
        write_json(out / PROGRESS, {**fields, "metrics": metrics, "written": time.time()})

    return write


def read_progress(out: Path, *, since: float = 0.0) -> Progress | None:
    """The run's latest report in ``out/progress.json`` if it was written at or after ``since`` (``time.time()``
    seconds; an earlier attempt's file is stale), else ``None``."""
    blob = _read(out / PROGRESS)
    if blob is None or not float(blob.get("written", 0)) >= since:
        return None
    try:
        return Progress(step=int(blob["step"]), total=int(blob["total"]), phase=str(blob.get("phase", "")),
                        unit=str(blob.get("unit", "")), metrics={})
    except (KeyError, TypeError, ValueError):
        return None


def _read(path: Path) -> dict[str, Any] | None:
    """A JSON object file, or ``None`` when it is absent or not one."""
    try:
        blob = json.loads(path.read_text())
    except (OSError, json.JSONDecodeError):
        return None
    return blob if isinstance(blob, dict) else None


@dataclasses.dataclass(frozen=True, kw_only=True)
class ExploreTask(Task):
    """``mpcu explore`` of ``config`` (``curves.json`` with every round)."""

    kind: ClassVar[str] = "explore"
    axis: ClassVar[str] = "strategy"
    config: ExploreConfig

    def finished(self, out: Path) -> bool:
        try:
            blob = read_curves(out)
        except ValueError:
            return False
        return same_config(blob.get("config"), self.config) and len(blob["rows"]) == self.config.rounds + 1

    def run(self, out: Path) -> None:
        from mpcu.explore.loop import explore

        explore(self.config, out, on_progress=progress_file(out))


@dataclasses.dataclass(frozen=True, kw_only=True)
class TrainTask(Task):
    """``mpcu train`` of ``config`` as a lab train job (the module docstring), then ``scores.json``: the training's
    summary and the model's errors on ``test_n`` cases of each fixed test set."""

    kind: ClassVar[str] = "train"
    axis: ClassVar[str] = "model"
    result_file: ClassVar[str] = SCORES
    config: TrainJobConfig
    test_n: int = 200
    score_envs: tuple[str, ...] = ()
    """Other scenes whose fixed test sets score the model too (``scores.json``'s ``scenes``); a model that cannot
    predict one (the MLP on another number of objects) is recorded as refusing it, with the reason."""

    def __post_init__(self) -> None:
        from mpcu.envs import SCENE_NAMES

        if self.test_n <= 0:
            raise ValueError(f"test_n must be positive, got {self.test_n}")
        for name in self.score_envs:
            if name not in SCENE_NAMES:
                raise ValueError(f"score_envs: unknown scene {name!r}; choose from {', '.join(SCENE_NAMES)}")
        if self.config.env in self.score_envs or len(set(self.score_envs)) != len(self.score_envs):
            raise ValueError(f"score_envs must name other scenes than the run's ({self.config.env}), each once, "
                             f"got {', '.join(self.score_envs)}")

    def config_json(self) -> dict[str, Any]:
        # score_envs only when given: run directories written before the field stay this task's.
        return {**config_json(self.config), "test_n": self.test_n,
                **({"score_envs": list(self.score_envs)} if self.score_envs else {})}

    def finished(self, out: Path) -> bool:
        return self._finished_with_result(out) and (out / "config.json").is_file()

    def run(self, out: Path) -> None:
        from mpcu.data import GenerateConfig, generate
        from mpcu.envs import make_env
        from mpcu.learn.errors import model_errors
        from mpcu.learn.testsets import fixed_cases
        from mpcu.learn.train import train
        from mpcu.storage import load_dataset, save_run

        cfg = self.config
        self._claim(out)
        report = progress_file(out)
        data_path = Path(cfg.data) if cfg.data is not None else out / "dataset.npz"
        if cfg.data is None and not data_path.exists():
            generate(GenerateConfig(env=cfg.env, n=cfg.n, seed=cfg.seed), data_path,
                     on_progress=lambda p: report(dataclasses.replace(p, phase=p.phase or "generate")))
        data = load_dataset(data_path)
        if data.meta["env"] != cfg.env:
            raise ValueError(f"dataset {data_path} is for {data.meta['env']}, not {cfg.env}")
        result = train(data, cfg.train_config(), on_progress=report)
        save_run(out, result.models, history=result.history, summary=result.summary)
        scenes = (cfg.env, *self.score_envs)
        report(Progress(step=0, total=len(scenes), phase="scoring", unit="scenes", metrics={}))

        def scores(env_name: str) -> dict[str, Any]:
            env = make_env(env_name)
            try:
                return {kind: model_errors(result.models, env, fixed_cases(env, kind, self.test_n)).summary()
                        for kind in TEST_SETS}
            except ValueError as exc:  # refused before MuJoCo runs (mpcu.learn.models.adapt_to_scene)
                if env_name == cfg.env:
                    raise
                return {"refused": str(exc)}

        own = scores(cfg.env)
        others: dict[str, Any] = {}
        for k, name in enumerate(self.score_envs, start=1):
            report(Progress(step=k, total=len(scenes), phase="scoring", unit="scenes", metrics={}))
            others[name] = scores(name)
        report(Progress(step=len(scenes), total=len(scenes), phase="scoring", unit="scenes", metrics={}))
        write_json(out / SCORES, {"train": result.summary, **own, **({"scenes": others} if others else {})})


@dataclasses.dataclass(frozen=True, kw_only=True)
class EvaluateTask(Task):
    """``mpcu evaluate`` of ``config`` on its ``run`` (a run directory; ``None``: the shipped model):
    ``summary.json``."""

    kind: ClassVar[str] = "evaluate"
    axis: ClassVar[str] = "planner"
    result_file: ClassVar[str] = SUMMARY
    config: EvalJobConfig

    def finished(self, out: Path) -> bool:
        return self._finished_with_result(out)

    def run(self, out: Path) -> None:
        from mpcu.evaluate import EvalConfig, evaluate
        from mpcu.storage import default_run_dir, load_run

        cfg = self.config
        self._claim(out)
        models = load_run(cfg.run or default_run_dir(cfg.env))
        base = EvalConfig(**{f.name: getattr(cfg, f.name) for f in dataclasses.fields(EvalConfig)})
        summary = evaluate(base, models, on_progress=progress_file(out)).summary
        write_json(out / SUMMARY, {**summary, "run": cfg.run})


TASKS: dict[str, type[Task]] = {t.kind: t for t in (ExploreTask, TrainTask, EvaluateTask)}
if tuple(TASKS) != tuple(AXIS_NAMES):  # the kinds the CLI offers before it imports any run
    raise ImportError(f"mpcu.cluster.axes.AXIS_NAMES {tuple(AXIS_NAMES)} must list the kinds {tuple(TASKS)}")


# ---------------------------------------------------------------- the tables


def _finished_runs(root: Path, env: str, kind: str, result_file: str) -> dict[str, list[dict[str, Any]]]:
    """``{name: [result, ...]}`` of every finished ``kind`` run of ``env`` under ``root`` (by seed)."""
    out: dict[str, dict[int, dict[str, Any]]] = {}
    for path in sorted((root / env).glob("*-s*")):
        task, result = _read(path / TASK_FILE), _read(path / result_file)
        config = task.get("config") if task else None
        if task is None or result is None or task.get("kind") != kind or not isinstance(config, dict):
            continue
        name, seed = config.get(TASKS[kind].axis), config.get("seed")
        if isinstance(name, str) and isinstance(seed, int):
            out.setdefault(name, {})[seed] = result
    order = AXIS_NAMES[kind]
    names = sorted(out, key=lambda n: (order.index(n) if n in order else len(order), n))
    return {n: [out[n][s] for s in sorted(out[n])] for n in names}


def _num(blob: dict[str, Any], *path: str) -> float:
    value: Any = blob
    for key in path:
        value = value.get(key) if isinstance(value, dict) else None
    return float(value) if isinstance(value, int | float) and not isinstance(value, bool) else float("nan")


def report_train(root: Path, env: str, out: Printer) -> dict[str, Any]:
    """The train runs of ``env``: held-out error, each fixed test set's one-step and rollout errors, train time."""
    runs = _finished_runs(root, env, "train", SCORES)
    out(f"\n## train on {env}: {', '.join(f'{m} ({len(r)} seeds)' for m, r in runs.items()) or 'no finished run'}")
    columns = {"held-out pose error": ("train", "heldout_dynamics_pose_error"),
               "held-out Spearman": ("train", "heldout_curiosity_spearman"),
               **{f"{k} one-step": (k, "one_step_pose") for k in TEST_SETS},
               **{f"{k} rollout pos": (k, "rollout_position") for k in TEST_SETS},
               **{f"{k} rollout rot": (k, "rollout_rotation") for k in TEST_SETS},
               "train s": ("train", "train_seconds")}
    figures = {m: {c: mean_ci([_num(r, *p) for r in rs]) for c, p in columns.items()} for m, rs in runs.items()}
    table(out, ["model", "seeds", *columns],
          [[m, len(runs[m]), *(fmt_ci(f[c], 1 if c == "train s" else 4) for c in columns)] for m, f in figures.items()])
    scenes = sorted({name for rs in runs.values() for r in rs for name in r.get("scenes", {})})
    others = {"scenes": {scene: _report_scene(runs, scene, out) for scene in scenes}} if scenes else {}
    return {**figures, **others}


def _report_scene(runs: dict[str, list[dict[str, Any]]], scene: str, out: Printer) -> dict[str, Any]:
    """Each model's rollout errors on ``scene``'s test sets (``score_envs``), and each as a multiple of the same
    run's on its own scene (the growth; mean over seeds of the per-seed ratio), or why the model refused it."""
    out(f"\n### scored on {scene} (x own: the same run's error on its own scene)")
    labels = {"rollout_position": "rollout pos", "rollout_rotation": "rollout rot"}
    columns = [(k, f) for k in TEST_SETS for f in labels]
    rows, figures = [], {}
    for model, rs in runs.items():
        scored = [r for r in rs if scene in r.get("scenes", {})]
        refused = [r["scenes"][scene]["refused"] for r in scored if "refused" in r["scenes"][scene]]
        if refused:
            figures[model] = {"refused": refused[0]}
            rows.append([model, len(scored), *(["-"] * (2 * len(columns))), f"refused: {refused[0]}"])
            continue
        f: dict[str, Any] = {}
        for k, name in columns:
            f[f"{k} {name}"] = mean_ci([_num(r, "scenes", scene, k, name) for r in scored])
            f[f"{k} {name} x own"] = mean_ci([_num(r, "scenes", scene, k, name) / _num(r, k, name) for r in scored])
        figures[model] = f
        rows.append([model, len(scored), *(fmt_ci(v, 4 if i % 2 == 0 else 2) for i, v in enumerate(f.values())), ""])
    head = [f"{k} {labels[name]}{x}" for k, name in columns for x in ("", " x own")]
    table(out, ["model", "seeds", *head, "note"], rows)
    return figures


def report_evaluate(root: Path, env: str, out: Printer) -> dict[str, Any]:
    """The evaluations of ``env``: each planner's interaction rates, objective, cost and decision time."""
    runs = _finished_runs(root, env, "evaluate", SUMMARY)
    out(f"\n## evaluate on {env}: {', '.join(f'{p} ({len(r)} seeds)' for p, r in runs.items()) or 'no finished run'}")
    columns = ("interaction_rate", "pre_interaction_rate", "multi_interaction_rate", "objective_mean",
               "model_evaluations", "decision_ms_median")
    figures = {p: {c: mean_ci([_num(r, c) for r in rs]) for c in columns} for p, rs in runs.items()}
    table(out, ["planner", "seeds", "interaction", "pre-MPCu interaction", "multi", "objective", "model transitions",
                "ms/decision"],
          [[p, len(runs[p]), *(fmt_ci(f[c], 0 if c == "model_evaluations" else 3) for c in columns)]
           for p, f in figures.items()])
    return figures


def report_kind(kind: str, root: Path, env: str, out: Printer) -> dict[str, Any]:
    """The table of ``kind``'s finished runs of ``env`` under ``root``; returns its figures."""
    if kind == "explore":
        return report(load_runs(root, env), out)
    return (report_train if kind == "train" else report_evaluate)(root, env, out)


def make_tasks(kind: str, envs: Sequence[str], names: Sequence[str], seeds: Sequence[int], *,
               per_name: Mapping[str, Mapping[str, Any]] | None = None, **overrides: Any) -> list[Task]:
    """Every env x seed x name of ``kind`` with ``overrides`` of its config (train's ``test_n`` and ``score_envs``
    are the task's), and ``per_name[name]``'s on top of them for that name's runs (the MLP's width and the
    transformer's in one train sweep).

    Raises:
        ValueError: an unknown kind, or a config its dataclass refuses (unknown scene, strategy, planner, ...).
    """
    if kind not in TASKS:
        raise ValueError(f"unknown sweep kind {kind!r}; choose one of {', '.join(TASKS)}")
    cls = TASKS[kind]
    extra = {f: overrides.pop(f) for f in ("test_n", "score_envs") if kind == "train" and f in overrides}
    if "score_envs" in extra:
        extra["score_envs"] = tuple(extra["score_envs"])
    config_cls = {"explore": ExploreConfig, "train": TrainJobConfig, "evaluate": EvalJobConfig}[kind]
    own = dict(per_name or {})
    if unknown := sorted(set(own) - set(names)):
        raise ValueError(f"options for {', '.join(unknown)}, which the sweep does not run (its {cls.axis}s: "
                         f"{', '.join(names)})")
    return [cls(config=config_cls(env=env, seed=seed, **{cls.axis: name}, **{**overrides, **own.get(name, {})}),
                **extra)
            for env in envs for seed in seeds for name in names]
