"""Restart recovery with a real uvicorn server: SIGKILL mid-training, restart, resume to success."""

from __future__ import annotations

import os
import signal
import time
from pathlib import Path
from typing import Any

import httpx

from mpcu.storage import load_dataset, load_run
from tests.servers import server


def wait(client: httpx.Client, job_id: str, ok: Any, timeout: float = 120) -> dict[str, Any]:
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        job: dict[str, Any] = client.get(f"/api/jobs/{job_id}").json()
        if ok(job):
            return job
        time.sleep(0.1)
    raise AssertionError(f"timed out: {job}")


def test_sigkill_restart_interrupted_then_resume_succeeds(tmp_path: Path) -> None:
    with server(tmp_path) as (proc, c):
        gen = c.post("/api/jobs", json={"kind": "generate", "config": {"env": "tower2d", "n": 40}}).json()
        wait(c, gen["id"], lambda j: j["status"] == "succeeded")
        train = c.post("/api/jobs", json={"kind": "train", "config": {
            "env": "tower2d", "data": gen["id"], "steps": 8000, "curiosity_steps": 50, "eval_every": 100,
            "hidden": 32, "batch_size": 32}}).json()
        state = tmp_path / "jobs" / train["id"] / "train_state.pt"
        wait(c, train["id"], lambda j: j["progress"].get("step", 0) >= 300 and state.exists())
        os.kill(proc.pid, signal.SIGKILL)
        proc.wait(timeout=10)
    with server(tmp_path) as (_, c):
        jobs = {j["id"]: j for j in c.get("/api/jobs").json()["jobs"]}
        assert set(jobs) == {gen["id"], train["id"]}  # all jobs listed
        assert jobs[train["id"]]["status"] == "interrupted"
        assert jobs[gen["id"]]["status"] == "succeeded"
        raw = c.get(f"/api/jobs/{gen['id']}/artifacts/dataset.npz").content  # finished artifacts intact
        (tmp_path / "check.npz").write_bytes(raw)
        assert len(load_dataset(tmp_path / "check.npz")) == 40
        # Shorten nothing: the same job resumes from its checkpoint and runs to the end.
        assert c.post(f"/api/jobs/{train['id']}/resume").status_code == 200
        done = wait(c, train["id"], lambda j: j["status"] in ("succeeded", "failed"), timeout=300)
        assert done["status"] == "succeeded", done["error"]
        assert done["attempt"] == 2
        log = (tmp_path / "jobs" / train["id"] / "log.txt").read_text()
        resumed = [line for line in log.splitlines() if line.startswith("resuming from step")]
        assert resumed and int(resumed[0].split()[-1]) >= 300
    models = load_run(tmp_path / "jobs" / train["id"])
    assert models.env == "tower2d"
