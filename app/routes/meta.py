"""The dashboard page, ``/healthz``, ``/api/info`` and ``/api/models``."""

from __future__ import annotations

from pathlib import Path
from typing import Any

from fastapi import APIRouter, Request
from fastapi.responses import FileResponse, JSONResponse

import mpcu
from app.jobs import KINDS, has_shipped_model, shipped_models
from app.lab import Lab, LabDep
from mpcu.envs import ENV_NAMES, make_env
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
            "horizon": env.horizon, "interactive": env.view.interactive, "shipped_model": has_shipped_model(name)}


@router.get("/api/info")
def info(lab: LabDep) -> dict[str, Any]:
    """The lab's version, its scenes (``envs``, and per scene in ``scenes`` its action space, layout fields, state
    rows, targets and whether the 3-D scene shows it), job kinds, planners, links and server limits."""
    s = lab.settings
    return {"version": mpcu.__version__, "envs": list(ENV_NAMES), "scenes": {n: scene_facts(n) for n in ENV_NAMES},
            "kinds": list(KINDS), "planners": list(PLANNERS), "rerun_web_url": lab.rerun_web_url,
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
