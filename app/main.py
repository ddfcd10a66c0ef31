"""The lab server: FastAPI routes over the job store, the supervisor and the live rerun viewer."""

from __future__ import annotations

import asyncio
import contextlib
import json
import re
import shutil
import time
from collections.abc import AsyncIterator, Callable, MutableMapping
from pathlib import Path
from typing import Annotated, Any, Literal

from fastapi import Depends, FastAPI, HTTPException, Query, Request
from fastapi.exceptions import RequestValidationError
from fastapi.middleware.cors import CORSMiddleware
from fastapi.responses import FileResponse, JSONResponse, Response, StreamingResponse
from fastapi.staticfiles import StaticFiles
from pydantic import BaseModel, ConfigDict, Field, ValidationError

import mpcu
from app import lock
from app.db import (
    JobBusyError,
    JobStore,
    QueueFullError,
    Status,
    StoreFullError,
    TransitionError,
    allowed_actions,
)
from app.feed import EventStream, JobFeed
from app.gateway import Gateway, GatewayError, Upstream, forward_to
from app.jobs import KINDS, Supervisor, redact_paths, shipped_models
from app.security import AccessMiddleware, AccessPolicy
from app.settings import Settings, get_settings
from mpcu.envs import ENV_NAMES
from mpcu.planners import PLANNERS

STATIC_DIR = Path(__file__).resolve().parent.parent / "static"
PAGE, MAX_PAGE = 100, 500
"""Jobs per page of ``GET /api/jobs`` by default, and at most."""
KEEPALIVE_S = 5.0
"""An event stream sends a comment at least this often (and so notices a client gone)."""
DISK_FULL_S = 60.0
"""``/healthz`` stays degraded this long after a write failed for lack of space."""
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
        self.policy = AccessPolicy.from_settings(settings)
        settings.jobs_dir.mkdir(parents=True, exist_ok=True)
        self.store = JobStore(settings.db_path)
        self.viewer: Any = None
        self.jobs_cache: tuple[int, bytes] | None = None
        self.rerun_web_url: str | None = None
        rerun_grpc: str | None = None
        if settings.rerun_enabled:
            try:
                from app.viewer import GuardedViewer

                # The CLI listens on loopback only; the public port checks access and lets reads out.
                self.viewer = GuardedViewer(self.policy, port=settings.rerun_web_port, grpc_port=settings.rerun_port,
                                            host=settings.host, url_host=settings.link_host,
                                            log_path=settings.data_dir / "rerun-viewer.log", die_with_parent=True)
                self.viewer.start()
                self.rerun_web_url, rerun_grpc = self.viewer.web_url, self.viewer.grpc_url
            except Exception as exc:  # the lab works without the live viewer; recordings still land
                print(f"mpcu: live rerun viewer unavailable: {exc}")
                self.viewer = None
        self.scene: Any = None
        self.scene_gateway: Gateway | None = None
        self.scene_url: str | None = None
        if settings.scene_enabled:
            self._start_scene(rerun_grpc)
        self.sweep()  # before any worker starts
        self.interrupted = self.store.interrupt_running()
        self.supervisor = Supervisor(self.store, settings.jobs_dir, max_concurrent=settings.max_concurrent_jobs,
                                     rerun_url=rerun_grpc, paused=settings.paused)
        self.supervisor.start()

    def _start_scene(self, rerun_grpc: str | None) -> None:
        from app.jobs import resolve_model
        from app.scene import ModelCatalog, SceneServer

        def models(env: str) -> list[tuple[str, str]]:
            trained = [(j["id"], f"train job {j['id']}") for j in self.trained_models()
                       if j["config"].get("env") == env]
            return [(f"default-{env}", "shipped"), *trained]

        def resolve(model_id: str, env: str) -> Path:
            return resolve_model(model_id, env, self.store, self.settings.jobs_dir)

        s = self.settings
        # Viser has no access hook: it listens on loopback, and the gateway on the scene's public port checks
        # every page request and websocket upgrade (its "Download session (.rrd)" goes over that websocket).
        self.scene = SceneServer(ModelCatalog(models, resolve), host="127.0.0.1", port=0,
                                 live_url=rerun_grpc, sessions_dir=s.data_dir / "scene-sessions").start()
        try:
            self.scene_gateway = Gateway(self.policy, forward_to(Upstream("127.0.0.1", self.scene.port)),
                                         host=s.host, port=s.viser_port, port_tries=100, name="3-D scene").start()
        except GatewayError:
            self.scene.stop()
            self.scene = None
            raise
        link = f"[{s.link_host}]" if ":" in s.link_host else s.link_host
        self.scene_url = f"http://{link}:{self.scene_gateway.port}/"

    def close(self) -> None:
        if self.scene_gateway is not None:
            self.scene_gateway.stop()
        if self.scene is not None:
            self.scene.stop()
        self.supervisor.stop()
        if self.viewer is not None:
            self.viewer.stop()
        self.store.close()

    # -- the store's health and the job files (used by the routes) ------------------------------------
    feed: JobFeed
    streams = 0
    """Event streams open now."""
    store_error: tuple[float, str] | None = None
    """When and why a write last failed for lack of space."""

    def store_health(self) -> dict[str, Any]:
        """Whether the store takes writes: free space under the data directory and the last full-disk error."""
        free = shutil.disk_usage(self.settings.data_dir).free
        recent = self.store_error is not None and time.time() - self.store_error[0] < DISK_FULL_S
        return {"writable": free >= self.settings.min_free_bytes and not recent, "free_bytes": free,
                "error": redact_paths(self.store_error[1], self.settings.data_dir) if recent and self.store_error
                else None}

    def require_space(self) -> None:
        """507 before queueing work that would only fail: the disk under the data directory is (nearly) full."""
        free = shutil.disk_usage(self.settings.data_dir).free
        if free < self.settings.min_free_bytes:
            raise StoreFullError(f"{free} bytes free under the data directory (MPCU_MIN_FREE_BYTES is "
                                 f"{self.settings.min_free_bytes})")

    def trained_models(self) -> list[dict[str, Any]]:
        """Every succeeded train job, newest first (not paged: a model never drops off the list)."""
        return self.store.list_jobs(limit=-1, kind="train", status=Status.SUCCEEDED)

    def remove_job_files(self, job_id: str) -> None:
        """Delete a job's folder: renamed aside first, so a crash midway leaves no half folder under its id."""
        folder = self.settings.jobs_dir / job_id
        if folder.is_dir():
            trash = self.settings.jobs_dir / f".deleted-{job_id}"
            folder.rename(trash)
            shutil.rmtree(trash, ignore_errors=True)

    def sweep(self) -> None:
        """At start-up (this server holds the data directory, so no worker runs): remove what killed work left."""
        from mpcu.storage import remove_scratch

        for entry in self.settings.jobs_dir.glob(".deleted-*"):
            shutil.rmtree(entry, ignore_errors=True)
        for folder in self.settings.jobs_dir.iterdir():
            if folder.is_dir() and _JOB_ID.match(folder.name):
                remove_scratch(folder)


async def lab_of(request: Request) -> Lab:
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
        # Before anything touches the store: a second server must not interrupt the first one's jobs.
        held = lock.acquire(s.data_dir, holder={"url": f"http://{s.link_host}:{s.port}/"})
        try:
            lab = Lab(s)
            app.state.lab = lab
            feed = lab.feed = JobFeed(lab.store)
            await feed.start()
            try:
                yield
            finally:
                await feed.stop()
                lab.close()
        finally:
            lock.release(held)

    app = FastAPI(title="MPCu Lab", version=mpcu.__version__, lifespan=lifespan,
                  description="Model Predictive Curiosity lab: data generation, training and evaluation jobs.")
    s0 = settings or get_settings()
    if s0.cors_origins:
        app.add_middleware(CORSMiddleware, allow_origins=s0.cors_origins, allow_methods=["GET", "POST"],
                           allow_headers=["Authorization", "Content-Type"])
    app.add_middleware(_BodyLimit, max_bytes=s0.max_body_bytes, timeout_s=s0.body_timeout_s)
    app.add_middleware(AccessMiddleware, policy=_policy_of(lambda: settings or get_settings()))

    @app.exception_handler(StoreFullError)
    async def on_full(request: Request, exc: StoreFullError) -> JSONResponse:
        lab = getattr(request.app.state, "lab", None)
        if lab is not None:
            lab.store_error = (time.time(), str(exc))
        return JSONResponse({"detail": "the disk under the lab's data is full: nothing was written; free some "
                                       "space (or delete finished jobs) and try again"}, status_code=507)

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
            "actions": allowed_actions(Status(job["status"])),
            "links": {"self": base, "events": f"{base}/events", "artifacts": f"{base}/artifacts",
                      "rerun": lab.rerun_web_url if job["kind"] == "train" else None,
                      "scene": lab.scene_url if job["kind"] == "train" and job["status"] == Status.SUCCEEDED else None},
        }

    @app.get("/", include_in_schema=False)
    def index() -> FileResponse:
        return FileResponse(STATIC_DIR / "index.html")

    if STATIC_DIR.is_dir():
        app.mount("/static", StaticFiles(directory=STATIC_DIR), name="static")

    @app.head("/healthz", include_in_schema=False, response_model=None)
    @app.get("/healthz", response_model=None)
    def healthz(request: Request) -> JSONResponse:
        """``200 {"status": "ok"}`` while the store can take writes; ``503 {"status": "degraded"}`` when its disk
        is (nearly) full or a write just failed for lack of space."""
        lab: Lab | None = getattr(request.app.state, "lab", None)
        if lab is None:
            return JSONResponse({"status": "starting"}, status_code=503)
        store = lab.store_health()
        return JSONResponse({"status": "ok" if store["writable"] else "degraded", "store": store},
                            status_code=200 if store["writable"] else 503)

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
        lab.require_space()
        try:
            job = lab.store.create(body.kind, values, max_queued=lab.settings.max_queued_jobs)
        except QueueFullError as exc:
            raise HTTPException(429, str(exc), headers={"Retry-After": "10"}) from None
        lab.supervisor.wake()
        return present(lab, job)

    @app.get("/api/jobs", response_model=None)
    async def list_jobs(
        lab: LabDep,
        limit: Annotated[int, Query(ge=1, le=MAX_PAGE, description="Jobs per page, newest first")] = PAGE,
        before: Annotated[str | None, Query(description="The `next` of the previous page: jobs older than this "
                                                        "job id", max_length=64)] = None,
    ) -> Response:
        """A page of jobs, newest first, and ``next``: pass it as ``before`` for the next page (null at the end)."""
        cursor = None
        if before is not None:
            anchor = lab.store.get(before) if _JOB_ID.match(before) else None
            if anchor is None:
                raise RequestValidationError([{"loc": ("query", "before"), "type": "value_error",
                                               "msg": "before must be the id of a listed job (a page's next)"}])
            cursor = (anchor["created_at"], anchor["id"])
        # Dashboards poll the first page: serve cached bytes until any process writes to the store.
        version = lab.store.version()
        cached = lab.jobs_cache if cursor is None and limit == PAGE else None
        if cached is None or cached[0] != version:
            jobs = lab.store.list_jobs(limit=limit + 1, before=cursor)
            more = len(jobs) > limit
            page = [present(lab, j) for j in jobs[:limit]]
            body = json.dumps({"jobs": page, "next": page[-1]["id"] if more else None}, allow_nan=False).encode()
            cached = (version, body)
            if cursor is None and limit == PAGE:
                lab.jobs_cache = cached
        return Response(cached[1], media_type="application/json")

    @app.get("/api/jobs/{job_id}")
    def get_job(job_id: str, lab: LabDep) -> dict[str, Any]:
        return present(lab, job_or_404(lab, job_id))

    def refuse(job: dict[str, Any], action: str) -> None:
        """409 unless the lifecycle allows ``action`` on ``job`` (the store's rules; nothing re-derived here)."""
        if action not in allowed_actions(Status(job["status"])):
            allowed = ", ".join(allowed_actions(Status(job["status"]))) or "nothing"
            raise HTTPException(409, f"a {job['status']} job cannot {action} (it allows: {allowed})")

    @app.post("/api/jobs/{job_id}/cancel")
    def cancel_job(job_id: str, lab: LabDep) -> dict[str, Any]:
        job = job_or_404(lab, job_id)
        refuse(job, "cancel")
        if job["status"] in (Status.QUEUED, Status.INTERRUPTED):
            with contextlib.suppress(TransitionError):
                lab.store.transition(job_id, Status.CANCELLED)
        else:
            lab.store.request_cancel(job_id)
            lab.supervisor.wake()
        return present(lab, job_or_404(lab, job_id))

    @app.post("/api/jobs/{job_id}/resume")
    def resume_job(job_id: str, lab: LabDep) -> dict[str, Any]:
        """Queue an interrupted or failed job again: a train job continues from its last checkpoint
        (``train_state.pt``), a generate or evaluate job runs again from its start (the same seed gives the
        same result). A dead worker's scratch files are removed first."""
        job = job_or_404(lab, job_id)
        refuse(job, "resume")
        lab.require_space()
        try:
            lab.store.transition(job_id, Status.QUEUED)
        except TransitionError as exc:
            raise HTTPException(409, str(exc)) from None
        lab.supervisor.wake()
        return present(lab, job_or_404(lab, job_id))

    @app.delete("/api/jobs/{job_id}")
    def delete_job(job_id: str, lab: LabDep) -> dict[str, Any]:
        """Remove a job that is at rest (not queued or running) and every file of it; 409 while it is active or
        an unfinished job uses it as its data or model."""
        job = job_or_404(lab, job_id)
        refuse(job, "delete")
        try:
            lab.store.delete(job_id)
        except JobBusyError as exc:
            raise HTTPException(409, str(exc)) from None
        except KeyError:
            raise HTTPException(404, f"no job {job_id!r}") from None
        lab.remove_job_files(job_id)
        return {"deleted": job_id}

    @app.get("/api/jobs/{job_id}/events", response_class=StreamingResponse, response_model=None,
             responses={200: {"content": {"text/event-stream": {}}}})
    async def job_events(job_id: str, lab: LabDep) -> EventStream:
        """The job's JSON on every change (``event: progress``), ``event: end`` once it is at rest.

        One shared feed reads the store for every stream; a client that stops reading is dropped.
        """
        job_or_404(lab, job_id)
        if lab.streams >= lab.settings.max_event_streams:
            raise HTTPException(503, f"{lab.streams} event streams are open, the most this lab serves; "
                                     "poll GET /api/jobs/{id} instead", headers={"Retry-After": "10"})

        async def stream() -> AsyncIterator[str]:
            lab.streams += 1
            try:
                with lab.feed.watching(job_id):
                    last, seen, started = None, -1, time.monotonic()
                    while time.monotonic() - started < lab.settings.event_stream_max_s:
                        job, seen, known = await lab.feed.next(job_id, seen, timeout_s=KEEPALIVE_S)
                        if not known:
                            yield ": keep-alive\n\n"
                            continue
                        if job is None:
                            return
                        payload = json.dumps(present(lab, job), allow_nan=False)
                        if payload != last:
                            yield f"event: progress\ndata: {payload}\n\n"
                            last = payload
                        else:
                            yield ": keep-alive\n\n"
                        if not Status(job["status"]).is_active():
                            yield "event: end\ndata: {}\n\n"
                            return
            finally:
                lab.streams -= 1

        return EventStream(stream(), send_timeout_s=lab.settings.event_send_timeout_s)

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
        """The shipped models, then every succeeded train job (all of them: this list is not paged)."""
        trained = [{"id": j["id"], "env": j["config"].get("env"), "source": "job", "job_id": j["id"]}
                   for j in lab.trained_models()]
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


def _policy_of(get_settings_now: Callable[[], Settings]) -> Callable[[], AccessPolicy]:
    """The API's access policy (``app/security.py``), built once per settings object (the settings resolve lazily:
    ``app = create_app()`` runs at import, before tests override the environment)."""
    cached: list[tuple[Settings, AccessPolicy]] = []

    def policy() -> AccessPolicy:
        settings = get_settings_now()
        if not cached or cached[0][0] is not settings:
            cached[:] = [(settings, AccessPolicy.from_settings(settings))]
        return cached[0][1]

    return policy


class _BodyLimit:
    """Refuse request bodies past ``max_bytes`` (413) before they reach a handler."""

    def __init__(self, app: Any, *, max_bytes: int, timeout_s: float = 30.0) -> None:
        self.app, self.max_bytes, self.timeout_s = app, max_bytes, timeout_s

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
            try:
                # A body shorter than its Content-Length would otherwise be waited on forever.
                message = await asyncio.wait_for(receive(), self.timeout_s)
            except TimeoutError:
                raise HTTPException(408, f"the request body did not arrive within {self.timeout_s:g} s") from None
            if message["type"] == "http.request":
                seen += len(message.get("body", b""))
                if seen > self.max_bytes:
                    raise HTTPException(413, f"request body over {self.max_bytes} bytes")
            return message

        await self.app(scope, limited, send)


app = create_app()
