"""The lab server: FastAPI routes over the job store, the supervisor and the live rerun viewer."""

from __future__ import annotations

import asyncio
import contextlib
import json
import re
import secrets
from collections.abc import AsyncIterator, Callable, MutableMapping
from pathlib import Path
from typing import Annotated, Any, Literal

from fastapi import Depends, FastAPI, HTTPException, Request
from fastapi.exceptions import RequestValidationError
from fastapi.middleware.cors import CORSMiddleware
from fastapi.responses import FileResponse, JSONResponse, Response, StreamingResponse
from fastapi.staticfiles import StaticFiles
from pydantic import BaseModel, ConfigDict, Field, ValidationError

import mpcu
from app.db import JobStore, Status, TransitionError
from app.jobs import KINDS, RESUMABLE, Supervisor, shipped_models
from app.settings import Settings, get_settings
from mpcu.envs import ENV_NAMES
from mpcu.planners import PLANNERS

STATIC_DIR = Path(__file__).resolve().parent.parent / "static"
_ARTIFACT_NAME = re.compile(r"^[A-Za-z0-9][A-Za-z0-9._-]{0,127}$")
_JOB_ID = re.compile(r"^[0-9]{8}-[0-9]{6}-[0-9a-f]{6}$")


class JobRequest(BaseModel):
    """``POST /api/jobs`` body: a kind and its config (the core's config dataclass, as JSON)."""

    model_config = ConfigDict(extra="forbid")
    kind: Literal["generate", "train", "evaluate"]
    config: dict[str, Any] = Field(default_factory=dict)


class Lab:
    """The running lab's state, created in the lifespan hook."""

    def __init__(self, settings: Settings) -> None:
        self.settings = settings
        settings.jobs_dir.mkdir(parents=True, exist_ok=True)
        self.store = JobStore(settings.db_path)
        self.viewer: Any = None
        self.jobs_cache: tuple[int, bytes] | None = None
        self.rerun_web_url: str | None = None
        rerun_grpc: str | None = None
        if settings.rerun_enabled:
            try:
                from app.viewer import LiveViewer

                self.viewer = LiveViewer(grpc_port=settings.rerun_port, web_port=settings.rerun_web_port,
                                         host=settings.host, url_host=settings.link_host,
                                         log_path=settings.data_dir / "rerun-viewer.log", die_with_parent=True)
                self.viewer.start()
                self.rerun_web_url, rerun_grpc = self.viewer.web_url, self.viewer.grpc_url
            except Exception as exc:  # the lab works without the live viewer; recordings still land
                print(f"mpcu: live rerun viewer unavailable: {exc}")
                self.viewer = None
        self.scene: Any = None
        self.scene_url: str | None = None
        if settings.scene_enabled:
            self._start_scene(rerun_grpc)
        self.interrupted = self.store.interrupt_running()
        self.supervisor = Supervisor(self.store, settings.jobs_dir, max_concurrent=settings.max_concurrent_jobs,
                                     rerun_url=rerun_grpc, paused=settings.paused)
        self.supervisor.start()

    def _start_scene(self, rerun_grpc: str | None) -> None:
        from app.jobs import resolve_model
        from app.scene import ModelCatalog, SceneServer

        def models(env: str) -> list[tuple[str, str]]:
            trained = [(j["id"], f"train job {j['id']}") for j in self.store.list_jobs()
                       if j["kind"] == "train" and j["status"] == Status.SUCCEEDED and j["config"].get("env") == env]
            return [(f"default-{env}", "shipped"), *trained]

        def resolve(model_id: str, env: str) -> Path:
            return resolve_model(model_id, env, self.store, self.settings.jobs_dir)

        s = self.settings
        self.scene = SceneServer(ModelCatalog(models, resolve), host=s.host, port=s.viser_port,
                                 live_url=rerun_grpc, sessions_dir=s.data_dir / "scene-sessions").start()
        self.scene_url = f"http://{s.link_host}:{self.scene.port}/"

    def close(self) -> None:
        if self.scene is not None:
            self.scene.stop()
        self.supervisor.stop()
        if self.viewer is not None:
            self.viewer.stop()


def lab_of(request: Request) -> Lab:
    """The running :class:`Lab` (a FastAPI dependency)."""
    lab: Lab = request.app.state.lab
    return lab


LabDep = Annotated[Lab, Depends(lab_of)]


def create_app(settings: Settings | None = None) -> FastAPI:
    """Build the ASGI app (``settings`` default: from the environment)."""

    @contextlib.asynccontextmanager
    async def lifespan(app: FastAPI) -> AsyncIterator[None]:
        s = settings or get_settings()
        if s.open_without_token:
            raise RuntimeError("MPCU_HOST is not loopback: set MPCU_TOKEN (mutating requests will require it) "
                               "or MPCU_ALLOW_OPEN=1 for a local demo")
        lab = Lab(s)
        app.state.lab = lab
        try:
            yield
        finally:
            lab.close()

    app = FastAPI(title="MPCu Lab", version=mpcu.__version__, lifespan=lifespan,
                  description="Model Predictive Curiosity lab: data generation, training and evaluation jobs.")
    s0 = settings or get_settings()
    if s0.cors_origins:
        app.add_middleware(CORSMiddleware, allow_origins=s0.cors_origins, allow_methods=["GET", "POST"],
                           allow_headers=["Authorization", "Content-Type"])
    app.add_middleware(_BodyLimit, max_bytes=s0.max_body_bytes)
    app.add_middleware(_RequireToken, get_token=lambda: (settings or get_settings()).token)

    @app.exception_handler(RequestValidationError)
    async def on_invalid(request: Request, exc: RequestValidationError) -> JSONResponse:
        errors = [{"loc": list(e.get("loc", ())), "msg": str(e.get("msg", "")), "type": str(e.get("type", ""))}
                  for e in exc.errors()]
        return JSONResponse({"detail": errors}, status_code=422)

    def job_or_404(lab: Lab, job_id: str) -> dict[str, Any]:
        job = lab.store.get(job_id) if _JOB_ID.match(job_id) else None
        if job is None:
            raise HTTPException(404, f"no job {job_id[:80]!r}")
        return job

    def present(lab: Lab, job: dict[str, Any]) -> dict[str, Any]:
        base = f"/api/jobs/{job['id']}"
        progress = {"step": 0, "total": 0, "phase": "", "metrics": {}, "eta_s": None, **job["progress"]}
        return {
            "id": job["id"], "kind": job["kind"], "config": job["config"], "status": job["status"],
            "created_at": job["created_at"], "started_at": job["started_at"], "finished_at": job["finished_at"],
            "error": job["error"], "progress": progress, "result": job["result"], "attempt": job["attempt"],
            "links": {"self": base, "events": f"{base}/events", "artifacts": f"{base}/artifacts",
                      "rerun": lab.rerun_web_url if job["kind"] == "train" else None,
                      "scene": lab.scene_url if job["kind"] == "train" and job["status"] == Status.SUCCEEDED else None},
        }

    @app.get("/", include_in_schema=False)
    def index() -> FileResponse:
        return FileResponse(STATIC_DIR / "index.html")

    if STATIC_DIR.is_dir():
        app.mount("/static", StaticFiles(directory=STATIC_DIR), name="static")

    @app.get("/healthz")
    def healthz() -> dict[str, str]:
        return {"status": "ok"}

    @app.get("/api/info")
    def info(lab: LabDep) -> dict[str, Any]:
        s = lab.settings
        return {"version": mpcu.__version__, "envs": list(ENV_NAMES), "kinds": list(KINDS),
                "planners": list(PLANNERS), "rerun_web_url": lab.rerun_web_url, "scene_url": lab.scene_url,
                "limits": {"max_scenarios": s.max_scenarios, "max_steps": s.max_steps,
                           "max_episodes": s.max_episodes, "max_concurrent_jobs": s.max_concurrent_jobs}}

    @app.post("/api/jobs", status_code=201)
    def create_job(body: JobRequest, lab: LabDep) -> dict[str, Any]:
        try:
            config = KINDS[body.kind].validate_json(json.dumps(body.config))
        except ValidationError as exc:
            raise RequestValidationError([
                {**e, "loc": ("body", "config", *(e.get("loc") or _field_of(str(e.get("msg", "")))))}
                for e in exc.errors(include_url=False)
            ]) from None
        values = KINDS[body.kind].dump_python(config, mode="json")
        _check_limits(body.kind, values, lab)
        job = lab.store.create(body.kind, values)
        lab.supervisor.wake()
        return present(lab, job)

    @app.get("/api/jobs", response_model=None)
    async def list_jobs(lab: LabDep) -> Response:
        # Dashboards poll this: serve cached bytes until any process writes to the store.
        version = lab.store.version()
        cached = lab.jobs_cache
        if cached is None or cached[0] != version:
            body = json.dumps({"jobs": [present(lab, j) for j in lab.store.list_jobs()]}).encode()
            cached = lab.jobs_cache = (version, body)
        return Response(cached[1], media_type="application/json")

    @app.get("/api/jobs/{job_id}")
    def get_job(job_id: str, lab: LabDep) -> dict[str, Any]:
        return present(lab, job_or_404(lab, job_id))

    @app.post("/api/jobs/{job_id}/cancel")
    def cancel_job(job_id: str, lab: LabDep) -> dict[str, Any]:
        job = job_or_404(lab, job_id)
        status = Status(job["status"])
        if status.is_terminal():
            raise HTTPException(409, f"job is {status}: nothing to cancel")
        if status in (Status.QUEUED, Status.INTERRUPTED):
            with contextlib.suppress(TransitionError):
                lab.store.transition(job_id, Status.CANCELLED)
        else:
            lab.store.request_cancel(job_id)
            lab.supervisor.wake()
        return present(lab, job_or_404(lab, job_id))

    @app.post("/api/jobs/{job_id}/resume")
    def resume_job(job_id: str, lab: LabDep) -> dict[str, Any]:
        job = job_or_404(lab, job_id)
        if job["kind"] not in RESUMABLE or job["status"] != Status.INTERRUPTED:
            raise HTTPException(409, f"only interrupted {'/'.join(sorted(RESUMABLE))} jobs resume; "
                                     f"this is a {job['status']} {job['kind']} job")
        try:
            lab.store.transition(job_id, Status.QUEUED)
        except TransitionError as exc:
            raise HTTPException(409, str(exc)) from None
        lab.supervisor.wake()
        return present(lab, job_or_404(lab, job_id))

    @app.get("/api/jobs/{job_id}/events", response_class=StreamingResponse,
             responses={200: {"content": {"text/event-stream": {}}}})
    async def job_events(job_id: str, request: Request, lab: LabDep) -> StreamingResponse:
        job_or_404(lab, job_id)

        async def stream() -> AsyncIterator[str]:
            last = None
            idle = 0.0
            while True:
                job = await asyncio.to_thread(lab.store.get, job_id)
                if job is None:
                    return
                payload = json.dumps(present(lab, job))
                if payload != last:
                    yield f"event: progress\ndata: {payload}\n\n"
                    last, idle = payload, 0.0
                elif idle > 10:
                    yield ": keep-alive\n\n"
                    idle = 0.0
                if Status(job["status"]).is_terminal() or job["status"] == Status.INTERRUPTED:
                    yield "event: end\ndata: {}\n\n"
                    return
                if await request.is_disconnected():
                    return
                await asyncio.sleep(0.25)
                idle += 0.25

        return StreamingResponse(stream(), media_type="text/event-stream",
                                 headers={"Cache-Control": "no-cache", "X-Accel-Buffering": "no"})

    @app.get("/api/jobs/{job_id}/artifacts")
    def list_artifacts(job_id: str, lab: LabDep) -> dict[str, Any]:
        job_or_404(lab, job_id)
        folder = lab.settings.jobs_dir / job_id
        files = sorted(p for p in folder.iterdir() if p.is_file() and _ARTIFACT_NAME.match(p.name)) \
            if folder.is_dir() else []
        return {"artifacts": [{"name": p.name, "size": p.stat().st_size,
                               "url": f"/api/jobs/{job_id}/artifacts/{p.name}"} for p in files]}

    @app.get("/api/jobs/{job_id}/artifacts/{name}")
    def get_artifact(job_id: str, name: str, lab: LabDep) -> FileResponse:
        job_or_404(lab, job_id)
        path = lab.settings.jobs_dir / job_id / name
        if not _ARTIFACT_NAME.match(name) or ".." in name or not path.is_file():
            raise HTTPException(404, "no such artifact")
        return FileResponse(path, filename=name)

    @app.get("/api/models")
    def list_models(lab: LabDep) -> dict[str, Any]:
        trained = [{"id": j["id"], "env": j["config"].get("env"), "source": "job", "job_id": j["id"]}
                   for j in lab.store.list_jobs() if j["kind"] == "train" and j["status"] == Status.SUCCEEDED]
        shipped = [{k: m[k] for k in ("id", "env", "source", "job_id")} for m in shipped_models()]
        return {"models": shipped + trained}

    return app


def _field_of(message: str) -> tuple[str, ...]:
    """The field a core ``__post_init__`` check names (its messages start with the field)."""
    if "unknown scene" in message:
        return ("env",)
    if "unknown planner" in message:
        return ("planner",)
    match = re.search(r"(?:Value error, )?([a-z_]+) must", message)
    return (match.group(1),) if match else ()


def _check_limits(kind: str, values: dict[str, Any], lab: Lab) -> None:
    s = lab.settings
    limits = {"n": s.max_scenarios, "steps": s.max_steps, "curiosity_steps": s.max_steps,
              "episodes": s.max_episodes, "budget": 100_000, "chunk": 100_000, "batch_size": 65_536,
              "hidden": 2048, "layers": 16, "eval_every": s.max_steps}
    for field, limit in limits.items():
        if field in values and isinstance(values[field], int) and values[field] > limit:
            raise RequestValidationError([{"loc": ("body", "config", field), "type": "less_than_equal",
                                           "msg": f"{field} must be at most {limit} (server limit)"}])
    for field, want in (("data", "generate"), ("run", "train")):
        ref = values.get(field)
        if ref is None or (field == "run" and ref == f"default-{values.get('env')}"):
            continue
        job = lab.store.get(ref) if isinstance(ref, str) and _JOB_ID.match(ref) else None
        if job is None or job["kind"] != want or job["status"] != Status.SUCCEEDED:
            raise RequestValidationError([{"loc": ("body", "config", field), "type": "value_error",
                                           "msg": f"{field} must name a succeeded {want} job"}])
        if job["config"].get("env") != values.get("env"):
            other = job["config"].get("env")
            raise RequestValidationError([{"loc": ("body", "config", field), "type": "value_error",
                                           "msg": f"{field} is a {other} job, not {values.get('env')}"}])


class _RequireToken:
    """With a token configured, mutating requests need ``Authorization: Bearer <token>`` (401)."""

    def __init__(self, app: Any, *, get_token: Callable[[], str | None]) -> None:
        self.app, self.get_token = app, get_token

    async def __call__(self, scope: MutableMapping[str, Any], receive: Any, send: Any) -> None:
        token = self.get_token()
        if scope["type"] == "http" and token and scope["method"] not in ("GET", "HEAD", "OPTIONS"):
            given = dict(scope.get("headers", [])).get(b"authorization", b"")
            if not secrets.compare_digest(given, f"Bearer {token}".encode()):
                await JSONResponse({"detail": "missing or wrong bearer token"}, status_code=401)(scope, receive, send)
                return
        await self.app(scope, receive, send)


class _BodyLimit:
    """Refuse request bodies past ``max_bytes`` (413) before they reach a handler."""

    def __init__(self, app: Any, *, max_bytes: int) -> None:
        self.app, self.max_bytes = app, max_bytes

    async def __call__(self, scope: MutableMapping[str, Any], receive: Any, send: Any) -> None:
        if scope["type"] != "http":
            await self.app(scope, receive, send)
            return
        for key, value in scope.get("headers", []):
            if key == b"content-length" and value.isdigit() and int(value) > self.max_bytes:
                await JSONResponse({"detail": f"request body over {self.max_bytes} bytes"},
                                   status_code=413)(scope, receive, send)
                return
        seen = 0

        async def limited() -> Any:
            nonlocal seen
            message = await receive()
            if message["type"] == "http.request":
                seen += len(message.get("body", b""))
                if seen > self.max_bytes:
                    raise HTTPException(413, f"request body over {self.max_bytes} bytes")
            return message

        await self.app(scope, limited, send)


app = create_app()
