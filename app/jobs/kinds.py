"""The lab's job kinds: each one's config schema (the core's own dataclass, strict), where ``resume`` continues it,
and the models a job may name (the shipped ones, or a succeeded train job's)."""

from __future__ import annotations

from pathlib import Path
from typing import Any

from pydantic import ConfigDict, TypeAdapter

from app.db import JobStore, Status
from mpcu.data import GenerateConfig
from mpcu.evaluate import EvalJobConfig
from mpcu.explore.config import ExploreConfig
from mpcu.learn.train import TrainJobConfig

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
