"""``/api/jobs``: submit, list (paged), read, cancel, resume, delete, and follow jobs (server-sent events)."""

from __future__ import annotations

import contextlib
import json
import re
import time
from collections.abc import AsyncIterator
from typing import Annotated, Any, Literal, get_args
from urllib.parse import urlencode

from fastapi import APIRouter, HTTPException, Query
from fastapi.exceptions import RequestValidationError
from fastapi.responses import Response, StreamingResponse
from pydantic import BaseModel, ConfigDict, Field, ValidationError

from app.db import JobBusyError, QueueFullError, Status, TransitionError, allowed_actions
from app.feed import EventStream
from app.jobs.kinds import KINDS, RESUMES_FROM, has_shipped_model
from app.lab import JOB_ID, Lab, LabDep, job_or_404

PAGE, MAX_PAGE = 100, 500
"""Jobs per page of ``GET /api/jobs`` by default, and at most."""
KEEPALIVE_S = 5.0
"""An event stream sends a comment at least this often (and so notices a client gone)."""

router = APIRouter(prefix="/api/jobs", tags=["jobs"])


class JobRequest(BaseModel):
    """``POST /api/jobs`` body: a kind and its config (the core's config dataclass, as JSON)."""

    model_config = ConfigDict(extra="forbid")
    kind: Literal["generate", "train", "evaluate", "explore"]
    """One of :data:`app.jobs.kinds.KINDS` (checked at import: the list cannot drift from the kinds the workers run)."""
    config: dict[str, Any] = Field(default_factory=dict)


assert set(get_args(JobRequest.model_fields["kind"].annotation)) == set(KINDS), "JobRequest.kind != KINDS"


def present(lab: Lab, job: dict[str, Any]) -> dict[str, Any]:
    """A job as the API shows it: its row, what its status means and allows (the store's lifecycle: ``actions``,
    ``active``: a worker may still change it, ``terminal``: nothing ever will), and links. ``progress`` counts
    the current ``phase`` (one of ``stages``, when known) in its own ``unit``."""
    base = f"/api/jobs/{job['id']}"
    status = Status(job["status"])
    progress = {"step": 0, "total": 0, "phase": "", "unit": "", "stages": [], "metrics": {}, "eta_s": None,
                **job["progress"]}
    return {
        "id": job["id"], "kind": job["kind"], "config": job["config"], "status": job["status"],
        "created_at": job["created_at"], "started_at": job["started_at"], "finished_at": job["finished_at"],
        "error": job["error"], "progress": progress, "result": job["result"], "attempt": job["attempt"],
        "actions": allowed_actions(status), "active": status.is_active(), "terminal": status.is_terminal(),
        "resumes_from": RESUMES_FROM.get(job["kind"], "the start"),
        "links": {"self": base, "events": f"{base}/events", "artifacts": f"{base}/artifacts",
                  "rerun": rerun_link(lab, job),
                  "scene": scene_link(lab, job)},
    }


def rerun_link(lab: Lab, job: dict[str, Any]) -> str | None:
    """The rerun viewer on a train job: its live stream while it is active, its own recording once at rest
    (:func:`app.viewer.job_viewer_url`); ``None`` without the viewer."""
    if job["kind"] != "train" or lab.viewer is None:
        return None
    from app.viewer import job_viewer_url  # imports rerun: only when the lab runs its viewer

    return job_viewer_url(lab.viewer, job_id=job["id"], active=Status(job["status"]).is_active(),
                          jobs_dir=lab.settings.jobs_dir)


def scene_link(lab: Lab, job: dict[str, Any]) -> str | None:
    """The 3-D scene opened on the job's scene and model (``?env=ENV&model=MODEL_ID``): a succeeded train job's
    own model, or the model an evaluate job evaluates; ``None`` without a scene or a model to show. The lab's
    credential travels as its cookie, never in a link."""
    env = job["config"].get("env")
    if lab.scene_url is None or not isinstance(env, str):
        return None
    if job["kind"] == "train" and job["status"] == Status.SUCCEEDED:
        model = job["id"]
    elif job["kind"] == "evaluate":
        model = job["config"].get("run") or f"default-{env}"
    else:
        return None
    return f"{lab.scene_url}?{urlencode({'env': env, 'model': model})}"


def refuse(job: dict[str, Any], action: str) -> None:
    """409 unless the lifecycle allows ``action`` on ``job`` (the store's rules; nothing re-derived here)."""
    if action not in allowed_actions(Status(job["status"])):
        allowed = ", ".join(allowed_actions(Status(job["status"]))) or "nothing"
        raise HTTPException(409, f"a {job['status']} job cannot {action} (it allows: {allowed})")


@router.post("", status_code=201)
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

@router.get("", response_model=None)
async def list_jobs(
    lab: LabDep,
    limit: Annotated[int, Query(ge=1, le=MAX_PAGE, description="Jobs per page, newest first")] = PAGE,
    before: Annotated[str | None, Query(description="The `next` of the previous page: jobs older than this "
                                                    "job id", max_length=64)] = None,
) -> Response:
    """A page of jobs, newest first, and ``next``: pass it as ``before`` for the next page (null at the end)."""
    cursor = None
    if before is not None:
        anchor = lab.store.get(before) if JOB_ID.match(before) else None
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

@router.get("/{job_id}")
def get_job(job_id: str, lab: LabDep) -> dict[str, Any]:
    return present(lab, job_or_404(lab, job_id))

@router.post("/{job_id}/cancel")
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

@router.post("/{job_id}/resume")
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

@router.delete("/{job_id}")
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

@router.get("/{job_id}/events", response_class=StreamingResponse, response_model=None,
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
    if kind == "explore":
        _check_explore_limits(values, lab)
    env = values.get("env")
    if kind == "evaluate" and values.get("run") in (None, f"default-{env}") and not has_shipped_model(str(env)):
        raise RequestValidationError([{"loc": ("body", "config", "run"), "type": "value_error",
                                       "msg": f"run must name a succeeded train job: scene {env} ships no model"}])
    for field, want in (("data", "generate"), ("run", "train")):
        ref = values.get(field)
        if ref is None or (field == "run" and ref == f"default-{env}"):
            continue
        job = lab.store.get(ref) if isinstance(ref, str) and JOB_ID.match(ref) else None
        if job is None or job["kind"] != want or job["status"] != Status.SUCCEEDED:
            raise RequestValidationError([{"loc": ("body", "config", field), "type": "value_error",
                                           "msg": f"{field} must name a succeeded {want} job"}])
        if job["config"].get("env") != values.get("env"):
            other = job["config"].get("env")
            raise RequestValidationError([{"loc": ("body", "config", field), "type": "value_error",
                                           "msg": f"{field} is a {other} job, not {values.get('env')}"}])


MAX_ROUNDS = 100
"""Rounds an explore job may ask for (server limit)."""


def _check_explore_limits(values: dict[str, Any], lab: Lab) -> None:
    """The server's bounds on an explore job's size (422 naming the field); ``values`` passed the schema."""
    s = lab.settings

    def refuse(field: str, message: str) -> None:
        raise RequestValidationError([{"loc": ("body", "config", field), "type": "less_than_equal", "msg": message}])

    for field, limit in (("rounds", MAX_ROUNDS), ("test_n", s.max_episodes), ("ensemble", 16)):
        if values[field] > limit:
            refuse(field, f"{field} must be at most {limit} (server limit)")
    total = values["initial"] + values["rounds"] * values["per_round"]
    if total > s.max_scenarios:
        field = "initial" if values["initial"] >= values["rounds"] * values["per_round"] else "per_round"
        refuse(field, f"{field} must keep initial + rounds x per_round at most {s.max_scenarios} scenarios "
                      f"(server limit), got {total}")
