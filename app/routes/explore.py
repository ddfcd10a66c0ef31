"""``/api/explore``: the exploration board's data: explore jobs, their learning curves grouped across seeds, a submit.

A group is the runs of one setting but for the seed (scene, strategy and every other field alike); its curve is the
mean over seeds per scenario count with the 95% interval of ``mpcu bench --section explore``
(:func:`mpcu.bench.explore_runs.mean_ci`), so the board and the benchmark's tables are one arithmetic.
"""

from __future__ import annotations

import hashlib
import json
import math
from typing import Annotated, Any

from fastapi import APIRouter, Query
from fastapi.exceptions import RequestValidationError
from pydantic import BaseModel, ConfigDict, Field

from app.db import Status, allowed_actions, finite
from app.jobs.kinds import KINDS, ExploreSchema
from app.lab import JOB_ID, Lab, LabDep
from app.routes.jobs import MAX_ROUNDS, JobRequest, create_job
from mpcu.bench.explore_runs import CURVE_METRICS, mean_ci
from mpcu.envs import SCENE_NAMES
from mpcu.explore.config import MODEL_SIZES, STRATEGY_NAMES, ExploreConfig, default_steps
from mpcu.explore.store import read_curves
from mpcu.storage import config_json_defaults

BOARD_METRICS = ("aimed_one_step_pose", "uniform_one_step_pose")
"""The board's two panels: one-step pose error on the interaction-rich (``aimed``) and the ``uniform`` test set."""
METRIC_TITLES = {"aimed_one_step_pose": "aimed test set: one-step pose error",
                 "uniform_one_step_pose": "uniform test set: one-step pose error",
                 "aimed_rollout_position": "aimed test set: rollout position error",
                 "uniform_rollout_position": "uniform test set: rollout position error",
                 "collected_interaction_rate": "interaction rate of the collected actions",
                 "curiosity_spearman": "curiosity calibration (held-out Spearman)"}
MAX_RUNS = 200
"""Explore jobs the board lists (newest first) and that one curves request may name."""

router = APIRouter(prefix="/api/explore", tags=["explore"])


class ExploreRequest(BaseModel):
    """``POST /api/explore/jobs`` body: an explore config (:class:`mpcu.explore.config.ExploreConfig` as JSON)."""

    model_config = ConfigDict(extra="forbid")
    config: dict[str, Any] = Field(default_factory=dict)


@router.get("/options")
def options(lab: LabDep) -> dict[str, Any]:
    """What the board's form offers: scenes, each text field's allowed values (``choices``: the core config's, the
    strategies and model kinds among them), every field's default (the core's config, on its default scene), each
    scene's dynamics steps a round (``scene_steps``: the core's :func:`~mpcu.explore.config.default_steps`), each model
    kind's width and layers (``model_sizes``: :data:`~mpcu.explore.config.MODEL_SIZES`) and the server's limits."""
    s = lab.settings
    return {"envs": list(SCENE_NAMES),
            "choices": {name: list(values) for name, values in ExploreConfig.CHOICES.items()},
            "defaults": KINDS["explore"].dump_python(ExploreSchema(), mode="json"),
            "scene_steps": {env: default_steps(env) for env in SCENE_NAMES},
            "model_sizes": MODEL_SIZES,
            "metrics": [{"key": k, "title": METRIC_TITLES[k]} for k in BOARD_METRICS],
            "limits": {"max_scenarios": s.max_scenarios, "max_rounds": MAX_ROUNDS, "max_steps": s.max_steps,
                       "max_test_n": s.max_episodes}}


@router.post("/jobs", status_code=201)
def submit(body: ExploreRequest, lab: LabDep) -> dict[str, Any]:
    """Queue an explore job (the job of kind ``explore``, validated strictly: 422 names the field). Resume and cancel
    it as any job (``/api/jobs/{id}/...``); a resumed job continues from its last finished round."""
    # One path for every job's validation, server limits and write: ``POST /api/jobs`` with kind ``explore``.
    return create_job(JobRequest(kind="explore", config=body.config), lab)


@router.get("/runs")
def runs(lab: LabDep) -> dict[str, Any]:
    """Every explore job, newest first (at most :data:`MAX_RUNS`), with its setting, group, rounds and status: the
    board's A/B picker."""
    return {"runs": [_describe(job) for job in lab.store.list_jobs(limit=MAX_RUNS, kind="explore")]}


@router.get("/curves")
def curves(
    lab: LabDep,
    jobs: Annotated[str | None, Query(description="Comma-separated explore job ids (default: every explore job); "
                                                  "empty: none", max_length=MAX_RUNS * 23)] = None,
    metrics: Annotated[str | None, Query(description="Comma-separated metrics (default: the aimed and uniform "
                                                     f"one-step pose error); any of {', '.join(CURVE_METRICS)}",
                                         max_length=512)] = None,
) -> dict[str, Any]:
    """Learning curves of the chosen explore jobs, read from each job's ``curves.json`` (a running job's finished
    rounds included): per run its points, and per group (the same setting but for the seed) the mean over seeds
    at every scenario count with the 95% interval (``half``: its half-width; null from one seed), and ``n``, the
    seeds that reached that count."""
    chosen = _metrics_of(metrics)
    picked = lab.store.list_jobs(limit=MAX_RUNS, kind="explore") if jobs is None else _jobs_of(jobs, lab)
    described = []
    for job in picked:
        run = _describe(job)
        rows = _rows(lab, job)
        run["rounds_done"] = len(rows)
        run["scenarios"] = [int(r["scenarios"]) for r in rows]
        run["metrics"] = {m: [_number(r.get(m)) for r in rows] for m in chosen}
        described.append(run)
    groups = _groups(described, chosen)
    body: dict[str, Any] = finite({"metrics": [{"key": k, "title": METRIC_TITLES.get(k, k)} for k in chosen],
                                   "runs": described, "groups": groups})
    return body


_FIELD_DEFAULTS = {k: v for k, v in config_json_defaults(ExploreConfig).items() if v is not None}
"""Each explore config field's default: a job stored before the field existed ran as it (the core's rule,
:func:`mpcu.storage.config_differences`), so it is described, and grouped, with it filled in."""


def _describe(job: dict[str, Any]) -> dict[str, Any]:
    config = {**_FIELD_DEFAULTS, **job["config"]}
    progress = job["progress"] or {}
    return {"id": job["id"], "status": job["status"], "actions": allowed_actions(Status(job["status"])),
            "env": config.get("env"), "strategy": config.get("strategy"), "seed": config.get("seed"),
            "model": config.get("model"), "rounds": config.get("rounds"), "group": _group_key(config),
            "config": config, "created_at": job["created_at"], "phase": progress.get("phase", ""),
            "rounds_done": max(0, int(progress.get("step") or 0))}


def _group_key(config: dict[str, Any]) -> str:
    """Runs of one group share every setting but the seed (the key: a digest of those settings)."""
    settings = json.dumps({k: v for k, v in sorted(config.items()) if k != "seed"}, separators=(",", ":"))
    return hashlib.sha256(settings.encode()).hexdigest()[:12]


def _rows(lab: Lab, job: dict[str, Any]) -> list[dict[str, Any]]:
    """The finished rounds of a job (none before round 0 is committed, or for a folder that holds no run)."""
    try:
        rows: list[dict[str, Any]] = read_curves(lab.settings.jobs_dir / job["id"])["rows"]
    except ValueError:
        return []
    return rows


def _number(value: Any) -> float | None:
    return float(value) if isinstance(value, int | float) and not isinstance(value, bool) else None


def _groups(runs: list[dict[str, Any]], metrics: list[str]) -> list[dict[str, Any]]:
    """The runs grouped by setting, each group's mean and 95% interval over seeds per scenario count."""
    by_key: dict[str, list[dict[str, Any]]] = {}
    for run in runs:
        by_key.setdefault(run["group"], []).append(run)
    configs = [members[0]["config"] for members in by_key.values()]
    # Name a group by its strategy, and by its scene and other settings only where the groups shown differ in them.
    varying = [k for k in sorted({k for c in configs for k in c}) if k not in ("strategy", "seed")
               and len({json.dumps(c.get(k)) for c in configs}) > 1]
    order = {s: i for i, s in enumerate(STRATEGY_NAMES)}
    out = []
    for key, members in by_key.items():
        config = members[0]["config"]
        xs = sorted({x for run in members for x in run["scenarios"]})
        series: dict[str, Any] = {}
        for m in metrics:
            mean, half, n = [], [], []
            for x in xs:
                values = [v for run in members for sx, v in zip(run["scenarios"], run["metrics"][m], strict=True)
                          if sx == x and v is not None]
                mu, h = mean_ci(values)
                mean.append(mu)
                half.append(h)
                n.append(len(values))
            series[m] = {"mean": mean, "half": half, "n": n,
                         "low": [mu - h if math.isfinite(h) else None for mu, h in zip(mean, half, strict=True)],
                         "high": [mu + h if math.isfinite(h) else None for mu, h in zip(mean, half, strict=True)]}
        label = " · ".join([str(config.get("strategy")), *(f"{config.get(k)}" if k == "env" else
                                                          f"{k}={config.get(k)}" for k in varying)])
        out.append({"key": key, "label": label, "env": config.get("env"), "strategy": config.get("strategy"),
                    "jobs": [run["id"] for run in members], "seeds": sorted(run["seed"] for run in members),
                    "active": any(Status(run["status"]).is_active() for run in members),
                    "scenarios": xs, "metrics": series})
    out.sort(key=lambda g: (str(g["env"]), order.get(str(g["strategy"]), len(order)), g["label"]))
    return out


def _jobs_of(text: str, lab: Lab) -> list[dict[str, Any]]:
    ids = list(dict.fromkeys(part.strip() for part in text.split(",") if part.strip()))
    if len(ids) > MAX_RUNS:
        _refuse("jobs", f"jobs must name at most {MAX_RUNS} explore jobs, got {len(ids)}")
    for job_id in ids:
        if not JOB_ID.match(job_id):
            _refuse("jobs", f"jobs must be comma-separated job ids; {job_id[:40]!r} is not one")
    found = lab.store.get_many(ids)
    for job_id in ids:
        job = found.get(job_id)
        if job is None or job["kind"] != "explore":
            _refuse("jobs", f"jobs must name explore jobs; {job_id} is " +
                    ("no job" if job is None else f"a {job['kind']} job"))
    return [found[i] for i in ids]


def _metrics_of(text: str | None) -> list[str]:
    if text is None:
        return list(BOARD_METRICS)
    names = list(dict.fromkeys(part.strip() for part in text.split(",") if part.strip()))
    unknown = [n for n in names if n not in CURVE_METRICS]
    if not names or unknown:
        _refuse("metrics", f"metrics must be some of {', '.join(CURVE_METRICS)}"
                + (f"; {unknown[0][:40]!r} is not one" if unknown else ""))
    return names


def _refuse(field: str, message: str) -> None:
    raise RequestValidationError([{"loc": ("query", field), "type": "value_error", "msg": message}])
