"""Lab jobs on a Ray cluster (``MPCU_EXECUTOR=ray``): a real lab server whose jobs run as Ray tasks on the tests'
two-node loopback cluster, pinned to its worker node (``MPCU_RAY_RESOURCES``): progress over SSE, cancel, a killed
node, start-up errors, a lost head (on a cluster of its own). The node-killing test comes last: it takes the session
cluster's worker node down, and brings a fresh one back for whatever runs after."""

from __future__ import annotations

import json
import os
import subprocess
import sys
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import httpx
import pytest

from app.jobs.executors import ray_task_options
from mpcu.cluster.local import driver_env, group_pids
from mpcu.cluster.ray import INSTALL_HINT
from tests.servers import progress_events, server, wait, worker_of

PIN = {"worker": 1}
"""Every job's task asks for the worker node's own resource: it runs there, not beside the lab on the head."""
LONG = {"kind": "generate", "config": {"env": "tower2d", "n": 100_000, "chunk": 64}}
"""A generate job that runs for minutes, reporting (and checking for a cancel) every 64 scenarios."""


@pytest.fixture(scope="module")
def lab(ray_cluster: Any, tmp_path_factory: pytest.TempPathFactory) -> Iterator[tuple[httpx.Client, Path]]:
    """A lab server on the session cluster, jobs pinned to its worker node: ``(client, data_dir)``."""
    data_dir = tmp_path_factory.mktemp("ray-lab")
    # The fixture put the cluster's driver variables (its token) in this process's environment: server() passes
    # them on with everything but MPCU_*.
    assert all(os.environ.get(k) == v for k, v in driver_env(ray_cluster.token).items())
    with server(data_dir, start_timeout_s=120, MPCU_EXECUTOR="ray", MPCU_RAY_ADDRESS=ray_cluster.address,
                MPCU_RAY_RESOURCES=json.dumps(PIN)) as (_, client):
        yield client, data_dir


def _on_worker_node(cluster: Any, data_dir: Path, job_id: str) -> bool:
    """Whether the job's worker process belongs to the cluster's worker node (a Ray task there, not a local child)."""
    return worker_of(data_dir, job_id) in group_pids([cluster.nodes["worker"].pid])


def test_task_options_map_cpus_and_never_retry() -> None:
    assert ray_task_options({}) == {"num_cpus": 1, "num_gpus": 0, "resources": {}, "max_retries": 0, "max_calls": 1}
    assert ray_task_options({"CPU": 2, "GPU": 1, "worker": 1})["resources"] == {"worker": 1}


def test_job_runs_as_a_ray_task_with_sse_progress(lab: tuple[httpx.Client, Path]) -> None:
    client, data_dir = lab
    job = client.post("/api/jobs", json={"kind": "generate", "config": {"env": "tower2d", "n": 300, "chunk": 50}})
    assert job.status_code == 201, job.text
    job_id = job.json()["id"]
    events = progress_events(client, job_id)
    assert events[-1]["status"] == "succeeded", events[-1]["error"]
    steps = [e["progress"].get("step", 0) for e in events if e["status"] == "running"]
    assert steps == sorted(steps) and any(0 < s < 300 for s in steps), steps  # progress arrived while it ran
    assert events[-1]["result"]["scenarios"] == 300
    assert (data_dir / "jobs" / job_id / "dataset.npz").is_file()
    assert "on Ray node" in (data_dir / "jobs" / job_id / "log.txt").read_text()


def test_cancel_stops_a_ray_job_within_seconds(ray_cluster: Any, lab: tuple[httpx.Client, Path]) -> None:
    client, data_dir = lab
    job_id = client.post("/api/jobs", json=LONG).json()["id"]
    wait(client, job_id, lambda j: j["progress"].get("step", 0) > 0, timeout=90)
    assert _on_worker_node(ray_cluster, data_dir, job_id)
    asked = time.monotonic()
    assert client.post(f"/api/jobs/{job_id}/cancel").status_code == 200
    done = wait(client, job_id, lambda j: j["status"] not in ("queued", "running"), timeout=30)
    assert done["status"] == "cancelled", done
    assert time.monotonic() - asked < 10


def test_lab_restart_interrupts_its_ray_jobs(ray_cluster: Any, tmp_path: Path) -> None:
    """A lab killed while its job runs on Ray: the next lab marks the job interrupted, and the old task stops."""
    ray_env = {"MPCU_EXECUTOR": "ray", "MPCU_RAY_ADDRESS": ray_cluster.address, "MPCU_RAY_RESOURCES": json.dumps(PIN)}
    with server(tmp_path, start_timeout_s=120, **ray_env) as (proc, client):
        job_id = client.post("/api/jobs", json=LONG).json()["id"]
        wait(client, job_id, lambda j: j["progress"].get("step", 0) > 0, timeout=90)
        pid = worker_of(tmp_path, job_id)
        proc.kill()  # no shutdown hook runs
        proc.wait()
    with server(tmp_path, start_timeout_s=120, **ray_env) as (_, client):
        job = client.get(f"/api/jobs/{job_id}").json()
        assert job["status"] == "interrupted" and "server stopped" in job["error"], job
        deadline = time.monotonic() + 60  # Ray ends a dead driver's tasks; else the refused report stops it
        while pid in group_pids([ray_cluster.nodes["worker"].pid]):
            assert time.monotonic() < deadline, "the dead lab's Ray task still runs"
            time.sleep(0.5)
        assert client.get(f"/api/jobs/{job_id}").json()["status"] == "interrupted"


def test_bad_executor_fails_start_up_naming_the_variable(tmp_path: Path) -> None:
    out = _serve(tmp_path, MPCU_EXECUTOR="threads")
    assert out.returncode == 2 and "MPCU_EXECUTOR" in out.stderr, out.stderr
    out = _serve(tmp_path, MPCU_EXECUTOR="ray", MPCU_RAY_RESOURCES="{worker: 1}")
    assert out.returncode == 2 and "MPCU_RAY_RESOURCES" in out.stderr, out.stderr


def test_resources_no_node_has_fail_start_up_instead_of_queueing_for_ever(ray_cluster: Any, tmp_path: Path) -> None:
    out = _serve(tmp_path, MPCU_EXECUTOR="ray", MPCU_RAY_ADDRESS=ray_cluster.address,
                 MPCU_RAY_RESOURCES=json.dumps({"gpu_node": 1, "CPU": 1}))
    assert out.returncode == 2, out.stderr
    (line,) = out.stderr.strip().splitlines()
    assert line.startswith("mpcu: error: MPCU_RAY_RESOURCES: no node of the Ray cluster has CPU 1, gpu_node 1 "
                           "(its 2 alive nodes have at most CPU 1, gpu_node 0)"), line


def test_ray_executor_without_ray_says_how_to_install_it(tmp_path: Path) -> None:
    fake = tmp_path / "no-ray" / "ray"
    fake.mkdir(parents=True)
    (fake / "__init__.py").write_text("raise ImportError('no ray here')\n")
    out = _serve(tmp_path, MPCU_EXECUTOR="ray", PYTHONPATH=str(fake.parent))
    assert out.returncode == 2, out.stderr
    assert out.stderr.strip().splitlines() == [f"mpcu: error: MPCU_EXECUTOR=ray: {INSTALL_HINT}"]


def _serve(data_dir: Path, **env: str) -> subprocess.CompletedProcess[str]:
    """``mpcu serve`` that is expected to refuse to start."""
    base = {k: v for k, v in os.environ.items() if not k.startswith("MPCU_")}
    return subprocess.run([sys.executable, "-c", "import sys; from app.cli import main; sys.exit(main())", "serve"],
                          env={**base, "MPCU_DATA_DIR": str(data_dir), **env}, capture_output=True, text=True,
                          timeout=60)


def test_a_lost_head_fails_the_running_job_and_the_next_saying_so(tmp_path: Path,
                                                                    monkeypatch: pytest.MonkeyPatch) -> None:
    """On a cluster of its own (the session's keeps its head): the head killed under a running job. Ray ends a
    driver about 60 s after its head is gone, so the lab must record why before that."""
    from mpcu.cluster.local import ray_cluster as start_cluster

    with start_cluster() as cluster:
        for key, value in driver_env(cluster.token).items():  # server() passes this process's environment on
            monkeypatch.setenv(key, value)
        with server(tmp_path, start_timeout_s=120, stop_timeout_s=15, MPCU_EXECUTOR="ray",
                    MPCU_RAY_ADDRESS=cluster.address, MPCU_RAY_RESOURCES=json.dumps(PIN)) as (_, client):
            job_id = client.post("/api/jobs", json=LONG).json()["id"]
            wait(client, job_id, lambda j: j["progress"].get("step", 0) > 0, timeout=90)
            cluster.kill_node("head")
            killed = time.monotonic()
            done = wait(client, job_id, lambda j: j["status"] != "running", timeout=45)
            took = time.monotonic() - killed
            lost = f"the Ray cluster's head at {cluster.address} stopped answering"
            assert done["status"] == "failed", done
            assert lost in done["error"] and "resume runs it again" in done["error"], done
            assert took < 30, f"failed {took:.1f} s after the head was killed"
            print(f"failed {took:.1f} s after the head was killed: {done['error']}")
            # The lab still answers, and a job submitted now fails at once, saying the same.
            assert client.get("/healthz").status_code == 200
            again = client.post("/api/jobs", json={"kind": "generate", "config": {"env": "tower2d", "n": 64}}).json()
            after = wait(client, again["id"], lambda j: j["status"] not in ("queued", "running"), timeout=30)
            assert after["status"] == "failed" and lost in after["error"], after


def test_killed_worker_node_fails_its_job_clearly(ray_cluster: Any, lab: tuple[httpx.Client, Path]) -> None:
    """Last: the session cluster loses its worker node (a fresh one joins again after)."""
    client, data_dir = lab
    job_id = client.post("/api/jobs", json=LONG).json()["id"]
    wait(client, job_id, lambda j: j["progress"].get("step", 0) > 0, timeout=90)
    assert _on_worker_node(ray_cluster, data_dir, job_id)
    try:
        ray_cluster.kill_node("worker")
        killed = time.monotonic()
        done = wait(client, job_id, lambda j: j["status"] not in ("queued", "running"), timeout=90)
        took = time.monotonic() - killed
    finally:
        ray_cluster.add_worker("worker")
    assert done["status"] == "failed", done
    assert "Ray" in done["error"] and "died" in done["error"] and "resume runs it again" in done["error"], done
    print(f"failed {took:.1f} s after the node was killed: {done['error']}")
    # The user's resume works as today: a new attempt, on the fresh worker node.
    assert client.post(f"/api/jobs/{job_id}/resume").status_code == 200
    wait(client, job_id, lambda j: j["attempt"] == 2 and j["progress"].get("step", 0) > 0, timeout=90)
    assert client.post(f"/api/jobs/{job_id}/cancel").status_code == 200
    assert wait(client, job_id, lambda j: j["status"] != "running", timeout=30)["status"] == "cancelled"
