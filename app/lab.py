"""The running lab: its store, supervisor, live viewer and 3-D scene, and what the routes ask of them."""

from __future__ import annotations

import re
import shutil
import time
from pathlib import Path
from typing import Annotated, Any

from fastapi import Depends, HTTPException, Request

from app.db import JobStore, Status, StoreFullError
from app.feed import JobFeed
from app.gateway import Gateway, GatewayError, Upstream, forward_to
from app.http_heads import RequestHead
from app.jobs.executors import make_executor
from app.jobs.supervisor import Supervisor
from app.jobs.worker import redact_paths
from app.security import AccessPolicy
from app.settings import Settings

DISK_FULL_S = 60.0
"""``/healthz`` stays degraded this long after a write failed for lack of space."""
JOB_ID = re.compile(r"^[0-9]{8}-[0-9]{6}-[0-9a-f]{6}$")
"""The form of a job id (``JobStore.create``)."""


class Lab:
    """The running lab's state, created in the lifespan hook."""

    def __init__(self, settings: Settings) -> None:
        self.settings = settings
        self.policy = AccessPolicy.from_settings(settings)
        # First: with MPCU_EXECUTOR=ray, an unreachable cluster fails the start before anything else is up.
        executor = make_executor(settings.executor, ray_address=settings.ray_address,
                                 ray_resources=settings.ray_resources)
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
                                            log_path=settings.data_dir / "rerun-viewer.log", die_with_parent=True,
                                            recordings_dir=settings.jobs_dir)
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
                                     rerun_url=rerun_grpc, paused=settings.paused, executor=executor)
        self.supervisor.start()

    def _start_scene(self, rerun_grpc: str | None) -> None:
        from app.jobs.kinds import has_shipped_model, resolve_model
        from app.scene import ModelCatalog, SceneServer
        from app.scene.draw import scene_envs

        def models(env: str) -> list[tuple[str, str]]:
            """The models of a scene the 3-D scene shows (none of any other): shipped first, then trained."""
            if env not in scene_envs():
                return []
            trained = [(j["id"], f"train job {j['id']}") for j in self.trained_models()
                       if j["config"].get("env") == env]
            return [*([(f"default-{env}", "shipped")] if has_shipped_model(env) else []), *trained]

        def resolve(model_id: str, env: str) -> Path:
            return resolve_model(model_id, env, self.store, self.settings.jobs_dir)

        s = self.settings
        # Viser has no access hook: it listens on loopback, and the gateway on the scene's public port checks
        # every page request and websocket upgrade (its "Download session (.rrd)" goes over that websocket).
        self.scene = SceneServer(ModelCatalog(models, resolve), host="127.0.0.1", port=0,
                                 live_url=rerun_grpc, sessions_dir=s.data_dir / "scene-sessions",
                                 sessions_keep=s.scene_sessions_keep,
                                 sessions_max_bytes=s.scene_sessions_max_bytes).start()
        try:
            self.scene_gateway = Gateway(self.policy, forward_to(Upstream("127.0.0.1", self.scene.port)),
                                         host=s.host, port=s.viser_port, port_tries=100, name="3-D scene",
                                         response_headers=_scene_link_cookie).start()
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
            if folder.is_dir() and JOB_ID.match(folder.name):
                remove_scratch(folder)


async def lab_of(request: Request) -> Lab:
    """The running :class:`Lab` (a FastAPI dependency)."""
    lab: Lab = request.app.state.lab
    return lab


LabDep = Annotated[Lab, Depends(lab_of)]


def job_or_404(lab: Lab, job_id: str) -> dict[str, Any]:
    """The job, or a 404 naming the id."""
    job = lab.store.get(job_id) if JOB_ID.match(job_id) else None
    if job is None:
        raise HTTPException(404, f"no job {job_id[:80]!r}")
    return job


def _scene_link_cookie(head: RequestHead) -> list[tuple[str, str]]:
    """A scene page opened from a link (``?env=ENV&model=MODEL``) sets the cookie its websocket then carries
    (:func:`app.scene.server.link_cookie`): viser's page drops the query string when it connects."""
    from app.scene.server import link_cookie

    cookie = link_cookie(head.target) if head.method == "GET" else None
    return [("Set-Cookie", cookie)] if cookie else []
