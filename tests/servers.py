"""The lab for tests: its settings and its jobs in-process (through a TestClient of the real ASGI app), and a real
uvicorn server of it on a free loopback port, stopped by PID when done."""

from __future__ import annotations

import json
import os
import socket
import subprocess
import sys
import time
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import IO, Any

import httpx
from fastapi.testclient import TestClient

from app.settings import Settings
from mpcu.storage import load_train_state

TINY_TRAIN = {"env": "tower2d", "n": 120, "steps": 40, "curiosity_steps": 20, "eval_every": 20, "hidden": 32,
              "batch_size": 64}
"""A train job of a few seconds that generates its own dataset (the in-process run's counterpart is
tests/support.py's ``TINY_TRAIN``)."""


def make_settings(tmp: Path, **kw: Any) -> Settings:
    """The lab's settings for a test: data in ``tmp``, no rerun viewer, no 3-D scene, room for the tests' jobs;
    ``kw`` overrides any of them."""
    return Settings(**{"data_dir": tmp, "rerun_enabled": False, "scene_enabled": False, "max_scenarios": 5000,
                       "max_steps": 5000, **kw})


def wait_for(client: TestClient, job_id: str, statuses: set[str], timeout: float = 90) -> dict[str, Any]:
    """Poll a job of the in-process lab until its status is one of ``statuses``; fails the test after ``timeout``
    seconds with the job's last state."""
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        job: dict[str, Any] = client.get(f"/api/jobs/{job_id}").json()
        if job["status"] in statuses:
            return job
        time.sleep(0.1)
    raise AssertionError(f"job {job_id} still {job['status']} after {timeout} s: {job}")


def progress_events(client: httpx.Client, job_id: str, timeout: float = 120) -> list[dict[str, Any]]:
    """Every ``progress`` event of a job's server-sent stream (``/api/jobs/{id}/events``), read until its ``end``
    event; the last is the job's final state."""
    events: list[dict[str, Any]] = []
    with client.stream("GET", f"/api/jobs/{job_id}/events", timeout=timeout) as stream:
        assert stream.headers["content-type"].startswith("text/event-stream")
        name = ""
        for line in stream.iter_lines():
            if line.startswith("event: "):
                name = line[7:]
            elif line.startswith("data: ") and name == "progress":
                events.append(json.loads(line[6:]))
            elif name == "end":
                break
    return events


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def exchange(port: int, data: bytes, *, timeout_s: float = 5.0) -> bytes:
    """Send ``data`` on a fresh connection and read until the gateway closes it."""
    with socket.create_connection(("127.0.0.1", port), timeout=timeout_s) as sock:
        sock.sendall(data)
        chunks = []
        while chunk := sock.recv(65536):
            chunks.append(chunk)
    return b"".join(chunks)


BIND_RACE = "address already in use"
"""What a server logs when a port :func:`free_port` found free was taken before the server bound it (another
process's loopback connection may use it as its own ephemeral port meanwhile)."""
START_ATTEMPTS = 3
"""Starts with fresh ports after such a race, before a test fails."""


@contextmanager
def server(data_dir: Path, *, log_dir: Path | None = None, rerun: bool = False, scene: bool = False,
           start_timeout_s: float = 60, stop_timeout_s: float = 10,
           **env_overrides: str) -> Iterator[tuple[subprocess.Popen[bytes], httpx.Client]]:
    """``mpcu serve`` on a free loopback port with ``data_dir``, yielded once ``GET /healthz`` answers (within
    ``start_timeout_s``) with a client of it; stopped by PID after (SIGKILL ``stop_timeout_s`` after SIGTERM).

    Inherited ``MPCU_*`` settings (a token, other ports) would make the run depend on the caller's shell: none reach
    it. The rerun viewer (``rerun``) and the 3-D scene (``scene``) are off unless asked for, then on free ports;
    ``env_overrides`` (``MPCU_TOKEN="..."``) come last. A start that lost one of its ports to another process
    (:data:`BIND_RACE`) is retried on fresh ports, up to :data:`START_ATTEMPTS` starts; any other exit fails."""
    for attempt in range(1, START_ATTEMPTS + 1):
        started = _start(data_dir, log_dir=log_dir, rerun=rerun, scene=scene, start_timeout_s=start_timeout_s,
                         env_overrides=env_overrides, last=attempt == START_ATTEMPTS)
        if started is not None:
            break
    assert started is not None  # the last attempt fails rather than returning None
    proc, client, log = started
    try:
        yield proc, client
    finally:
        client.close()
        stop(proc, timeout_s=stop_timeout_s)
        log.close()


def _start(data_dir: Path, *, log_dir: Path | None, rerun: bool, scene: bool, start_timeout_s: float,
           env_overrides: dict[str, str], last: bool) -> tuple[subprocess.Popen[bytes], httpx.Client, IO[bytes]] | None:
    """One start of :func:`server`'s: the healthy server, its client and open log, or ``None`` after a port race
    (unless ``last``); fails the test on any other exit or on the deadline."""
    port = free_port()
    env = {key: value for key, value in os.environ.items() if not key.startswith("MPCU_")}
    env.update({"MPCU_DATA_DIR": str(data_dir), "MPCU_PORT": str(port), "MPCU_RERUN_ENABLED": str(rerun).lower(),
                "MPCU_SCENE_ENABLED": str(scene).lower(), "OMP_NUM_THREADS": "1"})
    if rerun:
        env.update({"MPCU_RERUN_PORT": str(free_port()), "MPCU_RERUN_WEB_PORT": str(free_port())})
    if scene:
        env["MPCU_VISER_PORT"] = str(free_port())
    env.update(env_overrides)
    log_path = (log_dir or data_dir) / f"server-{port}.log"
    log = open(log_path, "wb")  # noqa: SIM115
    # The product's own start: `mpcu serve` (data-dir lock, header deadline, allocator settings, then uvicorn).
    proc = subprocess.Popen([sys.executable, "-c", "import sys; from app.cli import main; sys.exit(main())", "serve",
                             "--host", "127.0.0.1", "--port", str(port)], env=env, stdout=log, stderr=subprocess.STDOUT)
    client = httpx.Client(base_url=f"http://127.0.0.1:{port}", timeout=10)
    try:
        deadline = time.monotonic() + start_timeout_s
        while True:
            try:
                if client.get("/healthz").status_code == 200:
                    return proc, client, log
            except httpx.TransportError:
                pass
            if proc.poll() is not None:
                text = log_path.read_text()
                assert BIND_RACE in text and not last, text
                client.close()
                log.close()
                return None
            assert time.monotonic() < deadline, f"server did not come up:\n{log_path.read_text()}"
            time.sleep(0.1)
    except BaseException:
        client.close()
        stop(proc)
        log.close()
        raise


def stop(proc: subprocess.Popen[Any], *, timeout_s: float = 5) -> None:
    """End a process this test started, by its PID: SIGTERM, then SIGKILL after ``timeout_s``."""
    if proc.poll() is None:
        proc.terminate()
        try:
            proc.wait(timeout=timeout_s)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait()


def start_checkpointed_train(client: httpx.Client, data_dir: Path, *, curiosity_steps: int = 20) -> tuple[str, Path]:
    """A small generate job, then a train job on it that checkpoints every 100 steps; returns once step 300 is
    reached and a checkpoint is on disk: ``(train job id, its train_state.pt)``."""
    gen = client.post("/api/jobs", json={"kind": "generate", "config": {"env": "tower2d", "n": 40}}).json()
    wait(client, gen["id"], lambda j: j["status"] == "succeeded")
    train = client.post("/api/jobs", json={"kind": "train", "config": {
        "env": "tower2d", "data": gen["id"], "steps": 3000, "curiosity_steps": curiosity_steps, "eval_every": 100,
        "hidden": 32, "batch_size": 32}}).json()
    state = data_dir / "jobs" / train["id"] / "train_state.pt"
    # The checkpoint on disk itself at step 300 (progress reports a step before its checkpoint is written: under load
    # the file read at "step 300" was still step 200's). A checkpoint replaces the file atomically: a read is whole.
    wait(client, train["id"], lambda j: j["progress"].get("step", 0) >= 300 and state.exists()
         and load_train_state(state).step >= 300)
    return train["id"], state


def wait(client: httpx.Client, job_id: str, ok: Callable[[dict[str, Any]], bool],
         timeout: float = 120) -> dict[str, Any]:
    """Poll a job until ``ok(job)``; fails the test after ``timeout`` seconds with the job's last state."""
    deadline = time.monotonic() + timeout
    job: dict[str, Any] = {}
    while time.monotonic() < deadline:
        job = dict(client.get(f"/api/jobs/{job_id}").json())
        if ok(job):
            return job
        time.sleep(0.1)
    raise AssertionError(f"timed out: {job}")


def worker_of(data_dir: Path, job_id: str, attempt: int = 1) -> int:
    """The pid of the worker process running ``attempt`` of a job (its log names it)."""
    for line in (data_dir / "jobs" / job_id / "log.txt").read_text().splitlines():
        if f"attempt {attempt} (worker pid " in line:
            return int(line.split("worker pid ")[1].split(")")[0])
    raise AssertionError(f"no worker of attempt {attempt} of job {job_id} in its log")


def _stat(pid: int) -> list[str] | None:
    """``/proc/PID/stat``'s fields after the command name (state first, then the parent's pid), or ``None``."""
    try:
        return Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
    except (FileNotFoundError, ProcessLookupError):
        return None


def descendants(pid: int) -> list[int]:
    """Every live process below ``pid`` (its children, theirs...), from ``/proc``."""
    parents = {int(p.name): stat[1] for p in Path("/proc").iterdir() if p.name.isdigit()
               if (stat := _stat(int(p.name))) is not None}
    out, frontier = [], [str(pid)]
    while frontier:
        below = [child for child, parent in parents.items() if parent in frontier]
        out += below
        frontier = [str(child) for child in below]
    return out


def wait_gone(pids: list[int], timeout: float = 10.0) -> None:
    """Wait until none of ``pids`` runs (gone, or a zombie no one reaped yet)."""
    deadline = time.monotonic() + timeout
    while running := [p for p in pids if (stat := _stat(p)) is not None and stat[0] != "Z"]:
        assert time.monotonic() < deadline, f"processes {running} outlived the server"
        time.sleep(0.05)
