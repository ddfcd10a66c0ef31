"""Restart recovery with a real uvicorn server: SIGKILL mid-training, restart, resume to success."""

from __future__ import annotations

import os
import signal
from pathlib import Path

from mpcu.storage import load_dataset, load_run, load_train_state
from tests.servers import descendants, server, start_checkpointed_train, wait, wait_gone, worker_of


def test_sigkill_restart_interrupted_then_resume_succeeds(tmp_path: Path) -> None:
    with server(tmp_path) as (proc, c):
        train_id, state = start_checkpointed_train(c, tmp_path, curiosity_steps=50)
        gen_id = next(j["id"] for j in c.get("/api/jobs").json()["jobs"] if j["kind"] == "generate")
        train, gen = {"id": train_id}, {"id": gen_id}
        # Freeze the worker, then read the checkpoint it leaves: the resume must start exactly there (a
        # checkpoint replaces the file atomically, so what is on disk is always whole).
        worker = worker_of(tmp_path, train["id"])
        os.kill(worker, signal.SIGSTOP)
        checkpoint = load_train_state(state).step
        below = descendants(proc.pid)  # the worker, the fork server it came from, ...
        assert worker in below and len(below) >= 2, below
        os.kill(proc.pid, signal.SIGKILL)  # the fork server exits with it, the frozen worker with that (PDEATHSIG)
        proc.wait(timeout=10)
        wait_gone(below)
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
        assert resumed == [f"resuming from step {checkpoint}"] and checkpoint >= 300
    models = load_run(tmp_path / "jobs" / train["id"])
    assert models.env == "tower2d"
