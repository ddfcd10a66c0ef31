"""The lab under abuse: non-finite numbers, two servers on one data dir, killed workers, a full disk, many
event streams, slow clients, long job lists. Real SQLite, real worker processes, real uvicorn servers."""

from __future__ import annotations

import asyncio
import json
import os
import shutil
import signal
import socket
import subprocess
import sys
import threading
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import httpx
import pytest
from fastapi.testclient import TestClient

from app.db import JobStore, Status, allowed_actions
from app.feed import EventStream
from app.jobs.worker import describe_error, redact_paths
from app.main import create_app
from tests.servers import TINY_TRAIN, make_settings, server, start_checkpointed_train, wait, wait_for, worker_of


def strict_json(text: str) -> Any:
    """``json.loads`` that refuses ``NaN``/``Infinity``, as a browser's ``JSON.parse`` does."""
    def refuse(name: str) -> None:
        raise ValueError(f"not JSON: {name}")

    return json.loads(text, parse_constant=refuse)


# -- non-finite numbers ------------------------------------------------------------------------------

def test_non_finite_metrics_never_leave_as_bare_nan(tmp_path: Path) -> None:
    with TestClient(create_app(make_settings(tmp_path, paused=True))) as c:
        job = c.post("/api/jobs", json={"kind": "generate", "config": {"env": "tower2d", "n": 10}}).json()
        store = JobStore(tmp_path / "lab.sqlite3")
        store.transition(job["id"], Status.RUNNING)
        store.set_progress(job["id"], 1, {"step": 1, "total": 2, "phase": "x",
                                          "metrics": {"loss": float("nan"), "pose": float("inf"), "ok": 0.5}})
        # A row written before the store cleaned its JSON (bare NaN in the text) reads as null too.
        with store._write() as db:
            db.execute("UPDATE jobs SET result = ? WHERE id = ?", ('{"loss": NaN, "n": [Infinity, 1.0]}', job["id"]))
        listed = strict_json(c.get("/api/jobs").text)["jobs"][0]
        assert listed["progress"]["metrics"] == {"loss": None, "pose": None, "ok": 0.5}
        assert listed["result"] == {"loss": None, "n": [None, 1.0]}
        assert strict_json(c.get(f"/api/jobs/{job['id']}").text)["progress"]["metrics"]["loss"] is None
        with c.stream("GET", f"/api/jobs/{job['id']}/events") as events:
            for line in events.iter_lines():
                if line.startswith("data: "):
                    assert strict_json(line[6:])["progress"]["metrics"]["pose"] is None
                    break


@pytest.mark.parametrize(("config", "field"), [
    ({"lr": 1e30}, "lr"), ({"seed": -1}, "seed"), ({"seed": 2**64 + 1}, "seed"),
])
def test_diverging_or_out_of_range_configs_are_refused_at_submit(tmp_path: Path, config: dict[str, Any],
                                                                 field: str) -> None:
    with TestClient(create_app(make_settings(tmp_path, paused=True))) as c:
        for kind in ("train", "generate", "evaluate"):
            if field == "lr" and kind != "train":
                continue
            r = c.post("/api/jobs", json={"kind": kind, "config": {"env": "tower2d", **config}})
            assert r.status_code == 422, r.text
            assert r.json()["detail"][0]["loc"] == ["body", "config", field]


# -- one server per data directory ---------------------------------------------------------------------

def test_a_second_server_on_the_same_data_dir_exits_and_touches_nothing(tmp_path: Path) -> None:
    with server(tmp_path) as (proc, c):
        train = c.post("/api/jobs", json={"kind": "train", "config": {**TINY_TRAIN, "steps": 40000,
                                                                       "eval_every": 100}}).json()
        wait(c, train["id"], lambda j: j["status"] == "running" and j["progress"]["step"] > 0)
        env = {**os.environ, "MPCU_DATA_DIR": str(tmp_path), "MPCU_RERUN_ENABLED": "false",
               "MPCU_SCENE_ENABLED": "false"}
        second = subprocess.run([sys.executable, "-c", "import sys; from app.cli import main; sys.exit(main())",
                                 "serve", "--port", "1"], env=env, capture_output=True, text=True, timeout=60)
        assert second.returncode == 2
        assert second.stderr.count("\n") == 1, second.stderr
        assert f"in use by the lab server pid {proc.pid}" in second.stderr
        before = c.get(f"/api/jobs/{train['id']}").json()
        assert before["status"] == "running" and before["attempt"] == 1, before
        # Its worker still reports (a rejected progress write would have stopped it).
        after = wait(c, train["id"], lambda j: j["progress"]["step"] > before["progress"]["step"], timeout=60)
        assert after["status"] == "running" and after["attempt"] == 1, after
        assert c.post(f"/api/jobs/{train['id']}/cancel").status_code == 200


def test_a_worker_of_a_stale_attempt_cannot_end_the_job(tmp_path: Path) -> None:
    store = JobStore(tmp_path / "db.sqlite3")
    job = store.create("train", {})
    store.transition(job["id"], Status.RUNNING)
    store.interrupt_running()  # what a restart does
    # The old worker notices and tries to record "cancelled": refused, the job stays resumable.
    with pytest.raises(ValueError, match="stale"):
        store.transition(job["id"], Status.CANCELLED, attempt=1)
    assert store.get(job["id"])["status"] == Status.INTERRUPTED  # type: ignore[index]
    assert allowed_actions(Status.INTERRUPTED) == ["cancel", "resume", "delete"]
    assert allowed_actions(Status.FAILED) == ["resume", "delete"]
    assert allowed_actions(Status.RUNNING) == ["cancel"]
    assert allowed_actions(Status.SUCCEEDED) == ["delete"]


# -- killed work resumes -----------------------------------------------------------------------------------

def test_a_killed_train_worker_fails_then_resumes_from_its_checkpoint(tmp_path: Path) -> None:
    with server(tmp_path) as (_, c):
        train_id, state = start_checkpointed_train(c, tmp_path)
        train = {"id": train_id}
        os.kill(worker_of(tmp_path, train["id"]), signal.SIGKILL)
        failed = wait(c, train["id"], lambda j: j["status"] == "failed")
        assert "killed by SIGKILL" in failed["error"] and "resume continues from the last checkpoint" in failed["error"]
        assert failed["actions"] == ["resume", "delete"]
        checkpoint = torch_step(state)  # what is on disk now is where the resume must start
        assert c.post(f"/api/jobs/{train['id']}/resume").status_code == 200
        done = wait(c, train["id"], lambda j: j["status"] in ("succeeded", "failed"), timeout=300)
        assert done["status"] == "succeeded", done["error"]
        assert done["attempt"] == 2
        log = (tmp_path / "jobs" / train["id"] / "log.txt").read_text()
        assert f"resuming from step {checkpoint}" in log


def torch_step(path: Path) -> int:
    from mpcu.storage import load_train_state

    return load_train_state(path).step


def test_killed_generation_leaves_no_scratch_and_reruns(tmp_path: Path) -> None:
    with server(tmp_path) as (_, c):
        gen = c.post("/api/jobs", json={"kind": "generate", "config": {"env": "tower2d", "n": 20000,
                                                                         "chunk": 256}}).json()
        folder = tmp_path / "jobs" / gen["id"]
        wait(c, gen["id"], lambda j: j["progress"].get("step", 0) >= 256)
        assert [p.name for p in folder.iterdir() if p.name.startswith(".dataset.npz.")]  # scratch exists
        os.kill(worker_of(tmp_path, gen["id"]), signal.SIGKILL)
        failed = wait(c, gen["id"], lambda j: j["status"] == "failed")
        assert "resume runs it again" in failed["error"]
        assert not [p.name for p in folder.iterdir() if p.name.startswith(".")]  # removed by the supervisor
        assert c.delete(f"/api/jobs/{gen['id']}").status_code == 200
        assert not folder.exists() and c.get(f"/api/jobs/{gen['id']}").status_code == 404


def test_interrupted_generate_and_evaluate_jobs_can_be_resumed(tmp_path: Path) -> None:
    with server(tmp_path, MPCU_PAUSED="true") as (_, c):
        gen = c.post("/api/jobs", json={"kind": "generate", "config": {"env": "tower2d", "n": 30}}).json()
        ev = c.post("/api/jobs", json={"kind": "evaluate", "config": {"env": "tower2d", "episodes": 3}}).json()
    store = JobStore(tmp_path / "lab.sqlite3")
    for job in (gen, ev):  # as if the server died while they ran
        store.transition(job["id"], Status.RUNNING)
    with server(tmp_path) as (_, c):
        for job in (gen, ev):
            assert c.get(f"/api/jobs/{job['id']}").json()["status"] == "interrupted"
            assert c.post(f"/api/jobs/{job['id']}/resume").status_code == 200
        for job in (gen, ev):
            done = wait(c, job["id"], lambda j: j["status"] in ("succeeded", "failed"))
            assert done["status"] == "succeeded", done["error"]


def test_delete_refuses_active_and_needed_jobs(tmp_path: Path) -> None:
    with TestClient(create_app(make_settings(tmp_path))) as c:
        gen = c.post("/api/jobs", json={"kind": "generate", "config": {"env": "tower2d", "n": 30}}).json()
        wait_for(c, gen["id"], {"succeeded"})
    with TestClient(create_app(make_settings(tmp_path, paused=True))) as c:
        train = c.post("/api/jobs", json={"kind": "train", "config": {**TINY_TRAIN, "data": gen["id"]}}).json()
        assert c.delete(f"/api/jobs/{train['id']}").status_code == 409  # queued
        r = c.delete(f"/api/jobs/{gen['id']}")
        assert r.status_code == 409 and train["id"] in r.json()["detail"]  # a queued job trains on it
        assert c.post(f"/api/jobs/{train['id']}/cancel").status_code == 200
        assert c.delete(f"/api/jobs/{gen['id']}").status_code == 200
        assert not (tmp_path / "jobs" / gen["id"]).exists()
        assert c.delete(f"/api/jobs/{gen['id']}").status_code == 404
        assert c.post(f"/api/jobs/{train['id']}/resume").status_code == 409  # cancelled: no way out


# -- a full disk -----------------------------------------------------------------------------------------

@pytest.fixture
def small_disk(tmp_path: Path) -> Iterator[Path]:
    """A 24 MiB tmpfs of the test's own (needs root, as in CI); unmounted afterwards."""
    if os.geteuid() != 0:
        pytest.skip("mounting a size-limited tmpfs needs root (CI runs as root)")
    mount = tmp_path / "small"
    mount.mkdir()
    r = subprocess.run(["mount", "-t", "tmpfs", "-o", "size=24m", "tmpfs", str(mount)], capture_output=True,
                       text=True)
    if r.returncode != 0:
        pytest.skip(f"cannot mount a tmpfs here: {r.stderr.strip()}")
    try:
        yield mount
    finally:
        subprocess.run(["umount", "-l", str(mount)], check=False)


def fill(folder: Path, *, leave: int = 0) -> Path:
    """Fill the file system under ``folder`` up to ``leave`` bytes free."""
    filler = folder / "filler.bin"
    with open(filler, "ab") as f:
        while shutil.disk_usage(folder).free > leave:
            try:
                f.write(b"\0" * min(1 << 20, max(4096, shutil.disk_usage(folder).free - leave)))
                f.flush()
            except OSError:
                break
    return filler


def test_a_full_disk_is_reported_and_nothing_is_corrupted(small_disk: Path) -> None:
    data = small_disk / "lab"
    data.mkdir()
    with server(data, log_dir=small_disk.parent, MPCU_MIN_FREE_BYTES="0") as (_, c):
        first = c.post("/api/jobs", json={"kind": "generate", "config": {"env": "tower2d", "n": 30}}).json()
        wait(c, first["id"], lambda j: j["status"] == "succeeded")
        # A job that runs out of room while it writes its dataset (about 90 MB, with 3 MiB left: a few 1 MB
        # chunks in, so the test does not wait for thousands of scenarios to be simulated first).
        fill(small_disk, leave=3 << 20)
        big = c.post("/api/jobs", json={"kind": "generate", "config": {"env": "tower2d", "n": 20000,
                                                                         "chunk": 256}}).json()
        failed = wait(c, big["id"], lambda j: j["status"] == "failed", timeout=180)
        assert "disk is full" in failed["error"], failed["error"]
        assert str(data) not in failed["error"]  # no absolute server paths
        filler = fill(small_disk)
        r = c.post("/api/jobs", json={"kind": "generate", "config": {"env": "tower2d", "n": 30}})
        assert r.status_code == 507, r.text
        assert "disk" in r.json()["detail"] and "full" in r.json()["detail"]
        health = c.get("/healthz")
        assert health.status_code == 503 and health.json()["status"] == "degraded"
        assert c.get("/api/jobs").status_code == 200  # reading still works
        assert c.get(f"/api/jobs/{first['id']}/artifacts/dataset.npz").status_code == 200
        assert c.post(f"/api/jobs/{first['id']}/cancel").status_code == 409  # a clear answer, not a 500
        filler.unlink()
        again = c.post("/api/jobs", json={"kind": "generate", "config": {"env": "tower2d", "n": 30}})
        assert again.status_code == 201, again.text
        assert wait(c, again.json()["id"], lambda j: j["status"] in ("succeeded", "failed"))["status"] == "succeeded"
    assert JobStore(data / "lab.sqlite3").check() == "ok"
    log = next(small_disk.parent.glob("server-*.log")).read_text()
    assert log.count("Traceback") <= 2, log[-3000:]


# -- event streams, slow clients, timeouts ----------------------------------------------------------

def test_many_event_streams_share_one_feed(tmp_path: Path) -> None:
    streams = 40
    with server(tmp_path) as (proc, c):
        job = c.post("/api/jobs", json={"kind": "train", "config": {**TINY_TRAIN, "steps": 300}}).json()
        threads_before = len(os.listdir(f"/proc/{proc.pid}/task"))
        ends = []

        async def follow(client: httpx.AsyncClient) -> None:
            async with client.stream("GET", f"/api/jobs/{job['id']}/events") as r:
                async for line in r.aiter_lines():
                    if line == "event: end":
                        ends.append(1)
                        return

        async def main() -> int:
            async with httpx.AsyncClient(base_url=str(c.base_url), timeout=120,
                                         limits=httpx.Limits(max_connections=streams + 5)) as client:
                tasks = [asyncio.create_task(follow(client)) for _ in range(streams)]
                await asyncio.sleep(2.0)
                peak = len(os.listdir(f"/proc/{proc.pid}/task"))
                await asyncio.gather(*tasks)
                return peak

        peak = asyncio.run(main())
        assert len(ends) == streams  # every stream saw the end
        # No thread (and no SQLite connection) per stream: the server's threads barely move.
        assert peak <= threads_before + 6, (threads_before, peak)


def test_an_event_stream_drops_a_client_that_stops_reading() -> None:
    async def events() -> Any:
        while True:
            yield "event: progress\ndata: {}\n\n"
            await asyncio.sleep(0)

    sent = []

    async def stalled_send(message: dict[str, Any]) -> None:
        sent.append(message["type"])
        if message["type"] == "http.response.body":
            await asyncio.Event().wait()  # the socket never drains

    async def receive() -> dict[str, Any]:
        await asyncio.Event().wait()
        return {}

    start = time.monotonic()
    asyncio.run(EventStream(events(), send_timeout_s=0.3)({"type": "http"}, receive, stalled_send))
    assert 0.3 <= time.monotonic() - start < 2.0 and sent == ["http.response.start", "http.response.body"]


def test_slow_headers_and_short_bodies_time_out(tmp_path: Path) -> None:
    with server(tmp_path, MPCU_HEADER_TIMEOUT_S="1", MPCU_BODY_TIMEOUT_S="1") as (_, c):
        host, port = c.base_url.host, c.base_url.port
        assert port is not None
        slow = socket.create_connection((host, port))
        slow.sendall(b"GET /healthz HTTP/1.1\r\nHost: 127.0.0.1\r\n")  # and never the blank line
        slow.settimeout(10)
        start = time.monotonic()
        answer = slow.recv(4096)
        assert answer.startswith(b"HTTP/1.1 408") and time.monotonic() - start < 5
        short = socket.create_connection((host, port))
        short.sendall(b"POST /api/jobs HTTP/1.1\r\nHost: 127.0.0.1\r\nContent-Type: application/json\r\n"
                      b"Content-Length: 100\r\n\r\n{\"kind\":")
        short.settimeout(10)
        answer = short.recv(4096)
        assert answer.startswith(b"HTTP/1.1 408"), answer
        for s in (slow, short):
            s.close()
        assert c.get("/healthz").status_code == 200


# -- long lists and a bounded queue ---------------------------------------------------------------

def test_job_list_pages_and_models_never_drop_off(tmp_path: Path) -> None:
    store = JobStore(tmp_path / "lab.sqlite3")
    trained = []
    for i in range(620):
        job = store.create("train" if i % 2 else "generate", {"env": "tower2d", "i": i})
        if i % 2:
            store.transition(job["id"], Status.RUNNING)
            store.transition(job["id"], Status.SUCCEEDED, attempt=1, result={})
            trained.append(job["id"])
    with TestClient(create_app(make_settings(tmp_path, paused=True))) as c:
        seen: list[str] = []
        before = None
        while True:
            page = c.get("/api/jobs", params={"limit": 250, **({"before": before} if before else {})}).json()
            seen += [j["id"] for j in page["jobs"]]
            before = page["next"]
            if before is None:
                break
        assert len(seen) == 620 and len(set(seen)) == 620
        assert c.get("/api/jobs").json()["next"] is not None and len(c.get("/api/jobs").json()["jobs"]) == 100
        assert c.get("/api/jobs", params={"limit": 501}).status_code == 422
        r = c.get("/api/jobs", params={"before": "nope"})
        assert r.status_code == 422 and r.json()["detail"][0]["loc"] == ["query", "before"]
        models = {m["id"] for m in c.get("/api/models").json()["models"]}
        assert set(trained) <= models


def test_the_queue_is_bounded(tmp_path: Path) -> None:
    with TestClient(create_app(make_settings(tmp_path, paused=True, max_queued_jobs=3))) as c:
        for i in range(3):
            assert c.post("/api/jobs", json={"kind": "generate", "config": {"n": 10, "seed": i}}).status_code == 201
        r = c.post("/api/jobs", json={"kind": "generate", "config": {"n": 10}})
        assert r.status_code == 429 and "queue is full" in r.json()["detail"] and r.headers["retry-after"]


def test_errors_name_no_absolute_server_paths(tmp_path: Path) -> None:
    exc = OSError(28, "No space left on device", str(tmp_path / "jobs" / "x" / "dataset.npz"))
    text = describe_error(exc, tmp_path)
    assert text.startswith("the disk is full") and str(tmp_path) not in text and "$MPCU_DATA_DIR/jobs/x" in text
    assert sys.prefix not in redact_paths(f"{sys.prefix}/lib/thing.py failed", tmp_path)


def test_concurrent_deletes_and_lists_keep_the_store_sound(tmp_path: Path) -> None:
    with TestClient(create_app(make_settings(tmp_path, paused=True, max_queued_jobs=1000))) as c:
        ids = [c.post("/api/jobs", json={"kind": "generate", "config": {"n": 10, "seed": i}}).json()["id"]
               for i in range(30)]
        for job_id in ids:
            c.post(f"/api/jobs/{job_id}/cancel")
        errors: list[int] = []

        def delete(part: list[str]) -> None:
            errors.extend(r.status_code for r in (c.delete(f"/api/jobs/{j}") for j in part) if r.status_code != 200)

        workers = [threading.Thread(target=delete, args=(ids[k::3],)) for k in range(3)]
        for w in workers:
            w.start()
        for _ in range(10):
            assert c.get("/api/jobs").status_code == 200
        for w in workers:
            w.join()
        assert errors == [] and c.get("/api/jobs").json()["jobs"] == []
    assert JobStore(tmp_path / "lab.sqlite3").check() == "ok"
