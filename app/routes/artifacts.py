"""``/api/jobs/{id}/artifacts``: a job's files (datasets, models, recordings, logs), listed and downloaded."""

from __future__ import annotations

import re
from typing import Any

from fastapi import APIRouter, HTTPException
from fastapi.responses import FileResponse

from app.lab import LabDep, job_or_404

ARTIFACT_NAME = re.compile(r"^[A-Za-z0-9][A-Za-z0-9._-]{0,127}$")
"""Files a job folder may serve: no dot-files (scratch), no paths."""

router = APIRouter(prefix="/api/jobs", tags=["artifacts"])


@router.get("/{job_id}/artifacts")
def list_artifacts(job_id: str, lab: LabDep) -> dict[str, Any]:
    job_or_404(lab, job_id)
    folder = lab.settings.jobs_dir / job_id
    files = sorted(p for p in folder.iterdir() if p.is_file() and ARTIFACT_NAME.match(p.name)) \
        if folder.is_dir() else []
    return {"artifacts": [{"name": p.name, "size": p.stat().st_size,
                           "url": f"/api/jobs/{job_id}/artifacts/{p.name}"} for p in files]}

@router.get("/{job_id}/artifacts/{name}")
def get_artifact(job_id: str, name: str, lab: LabDep) -> FileResponse:
    job_or_404(lab, job_id)
    path = lab.settings.jobs_dir / job_id / name
    if not ARTIFACT_NAME.match(name) or ".." in name or not path.is_file():
        raise HTTPException(404, "no such artifact")
    return FileResponse(path, filename=name)
