"""The dashboard page, ``/healthz``, ``/api/info`` and ``/api/models``."""

from __future__ import annotations

import ast
import dataclasses
import functools
import inspect
import itertools
import json
import re
import textwrap
from pathlib import Path
from typing import Any

from fastapi import APIRouter, Request
from fastapi.responses import FileResponse, JSONResponse

import mpcu
from app.jobs.kinds import KINDS, has_shipped_model, shipped_models
from app.jobs.runners import EVAL_EPISODES
from app.lab import Lab, LabDep
from mpcu.envs import ENV_NAMES, make_env
from mpcu.learn.model_config import MODEL_KINDS
from mpcu.plan.planners import PLANNERS

STATIC_DIR = Path(__file__).resolve().parent.parent.parent / "static"

router = APIRouter()


@router.get("/", include_in_schema=False)
def index() -> FileResponse:
    return FileResponse(STATIC_DIR / "index.html")


@router.head("/healthz", include_in_schema=False, response_model=None)
@router.get("/healthz", response_model=None)
def healthz(request: Request) -> JSONResponse:
    """``200 {"status": "ok"}`` while the store can take writes; ``503 {"status": "degraded"}`` when its disk
    is (nearly) full or a write just failed for lack of space."""
    lab: Lab | None = getattr(request.app.state, "lab", None)
    if lab is None:
        return JSONResponse({"status": "starting"}, status_code=503)
    store = lab.store_health()
    return JSONResponse({"status": "ok" if store["writable"] else "degraded", "store": store},
                        status_code=200 if store["writable"] else 503)


def scene_facts(name: str) -> dict[str, Any]:
    """What a client needs to know of scene ``name``, asked of the scene itself (its contract)."""
    env = make_env(name)
    return {"action_space": env.action_space.describe(), "layout_fields": dict(env.layout_fields),
            "rows": [{"name": r.name, "kind": r.kind} for r in env.rows],
            "targets": [env.rows[i].name for i in env.targets], "control_dt": env.control_dt,
            "horizon": env.horizon, "interactive": env.view.interactive, "shipped_model": has_shipped_model(name),
            "shipped_model_scenarios": shipped_dataset_size(name)}


@functools.cache
def shipped_dataset_size(env: str) -> int | None:
    """Scenarios in the dataset the shipped model of ``env`` trained on (its provenance), or ``None``."""
    from mpcu.storage import default_run_dir

    try:
        n = json.loads((default_run_dir(env) / "config.json").read_text())["meta"]["dataset"]["n"]
    except (OSError, ValueError, KeyError, TypeError):
        return None
    return n if isinstance(n, int) else None


def field_docs(cls: type) -> dict[str, str]:
    """The docstring under each field of dataclass ``cls`` and of its dataclass bases (the core's configs document
    every field so)."""
    docs: dict[str, str] = {}
    for base in reversed(cls.__mro__):
        if not dataclasses.is_dataclass(base):
            continue
        try:
            body = ast.parse(textwrap.dedent(inspect.getsource(base))).body[0]
        except (OSError, TypeError, SyntaxError, IndexError):
            continue
        statements = getattr(body, "body", [])
        for field, doc in itertools.pairwise(statements):
            if (isinstance(field, ast.AnnAssign) and isinstance(field.target, ast.Name) and isinstance(doc, ast.Expr)
                    and isinstance(doc.value, ast.Constant) and isinstance(doc.value.value, str)):
                docs[field.target.id] = _plain(inspect.cleandoc(doc.value.value))
    return docs


def _plain(doc: str) -> str:
    """A docstring as plain text: reST roles and literals (``:mod:`x```, ````x````) as their text, one line."""
    return " ".join(re.sub(r"``([^`]*)``", r"\1", re.sub(r":[a-z]+:`~?([^`]*)`", r"\1", doc)).split())


@functools.cache
def config_schemas() -> dict[str, Any]:
    """Each job kind's config as JSON Schema (the strict schema ``POST /api/jobs`` validates with: names, types,
    defaults), each property with its field's docstring as ``description`` and, for a text field the core allows a
    few values of (the config's ``CHOICES``), those as ``enum``. Bounds are not in it: the core checks them, and a
    422 names the field."""
    out: dict[str, Any] = {}
    for kind, adapter in KINDS.items():
        schema = adapter.json_schema()
        cls = adapter.core_schema["cls"] if adapter.core_schema.get("type") == "dataclass" else None
        docs = field_docs(cls) if cls is not None else {}
        choices = getattr(cls, "CHOICES", {})
        for name, prop in schema.get("properties", {}).items():
            if name in docs:
                prop["description"] = docs[name]
            if name in choices:
                prop["enum"] = list(choices[name])
        out[kind] = schema
    return out


@router.get("/api/info")
def info(lab: LabDep) -> dict[str, Any]:
    """The lab's version, its scenes (``envs``, and per scene in ``scenes`` its action space, layout fields, state
    rows, targets, whether the 3-D scene shows it and the size of its shipped model's dataset), job kinds and each
    kind's config schema (``configs``), planners, dynamics architectures (``dynamics_models``), the episodes of the
    evaluation that ends a train job (``train_evaluation_episodes``), links and server limits."""
    s = lab.settings
    return {"version": mpcu.__version__, "envs": list(ENV_NAMES), "scenes": {n: scene_facts(n) for n in ENV_NAMES},
            "kinds": list(KINDS), "configs": config_schemas(), "planners": list(PLANNERS),
            "dynamics_models": list(MODEL_KINDS), "train_evaluation_episodes": EVAL_EPISODES,
            "rerun_web_url": lab.rerun_web_url,
            "scene_url": lab.scene_url,
            "limits": {"max_scenarios": s.max_scenarios, "max_steps": s.max_steps,
                       "max_episodes": s.max_episodes, "max_concurrent_jobs": s.max_concurrent_jobs}}


@router.get("/api/models")
def list_models(lab: LabDep) -> dict[str, Any]:
    """The shipped models, then every succeeded train job (all of them: this list is not paged); ``interactive``:
    the 3-D scene offers the model (its scene has a drag interaction there)."""
    trained = [{"id": j["id"], "env": j["config"].get("env"), "source": "job", "job_id": j["id"]}
               for j in lab.trained_models()]
    shipped = [{k: m[k] for k in ("id", "env", "source", "job_id")} for m in shipped_models()]
    return {"models": [{**m, "interactive": m["env"] in ENV_NAMES and make_env(m["env"]).view.interactive}
                       for m in shipped + trained]}
