"""The lab server: ``create_app`` wires the routers, the access and body-size middleware and the lifespan."""

from __future__ import annotations

import asyncio
import contextlib
import time
from collections.abc import AsyncIterator, Callable, MutableMapping
from typing import Any

from fastapi import FastAPI, HTTPException, Request
from fastapi.exceptions import RequestValidationError
from fastapi.middleware.cors import CORSMiddleware
from fastapi.responses import JSONResponse
from fastapi.staticfiles import StaticFiles

import mpcu
from app import lock
from app.db import StoreFullError
from app.feed import JobFeed
from app.lab import Lab
from app.routes import artifacts, docs, explore, jobs, meta
from app.routes.meta import STATIC_DIR
from app.security import AccessMiddleware, AccessPolicy
from app.settings import Settings, get_settings

__all__ = ["Lab", "create_app"]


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
                  description="Model Predictive Curiosity lab: data generation, training and evaluation jobs.",
                  docs_url=None, redoc_url=None)  # served from vendored files by app/routes/docs.py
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

    if STATIC_DIR.is_dir():
        app.mount("/static", StaticFiles(directory=STATIC_DIR), name="static")
    for module in (meta, jobs, artifacts, docs):
        app.include_router(module.router)
    app.include_router(explore.router)  # the exploration board's data (app/routes/explore.py)
    return app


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
