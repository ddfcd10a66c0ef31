"""Explore jobs in the lab through the real ASGI app and a real uvicorn server: the loop runs in a worker, its curves
and recording land in the job's folder, the board's curves are the bench's arithmetic, bad input names the field,
cancel stops it, a killed lab's job resumes from its last finished round."""

from __future__ import annotations

import json
import math
import os
import re
import signal
import statistics
import subprocess
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import pytest
from fastapi.testclient import TestClient

from app.main import create_app
from app.recording import verify_rrd
from app.routes.explore import _describe
from app.settings import Settings
from app.viewer import rerun_cli
from mpcu.explore.config import MODEL_SIZES, STRATEGY_NAMES, ExploreConfig, default_steps
from mpcu.explore.store import read_curves
from mpcu.learn.model_config import MODEL_KINDS
from tests.servers import free_port, server, stop, wait, worker_of

TINY = {"env": "tower2d", "rounds": 2, "per_round": 8, "initial": 30, "steps": 20, "curiosity_steps": 10,
        "batch_size": 64, "hidden": 32, "test_n": 20, "budget": 48, "ensemble": 2}
"""Two rounds of 8 scenarios after 30 random ones: about 3 s in a worker."""
METRICS = ("aimed_one_step_pose", "uniform_one_step_pose")


def _settings(tmp: Path) -> Settings:
    return Settings(data_dir=tmp, rerun_enabled=False, scene_enabled=False, max_concurrent_jobs=2,
                    max_scenarios=5000, max_steps=5000)


def _submit(client: Any, **config: Any) -> dict[str, Any]:
    response = client.post("/api/explore/jobs", json={"config": {**TINY, **config}})
    assert response.status_code == 201, response.text
    body: dict[str, Any] = response.json()
    return body


def _rrd_print(path: Path) -> str:
    """``rerun rrd print -vvv``: every chunk with its data."""
    return subprocess.run([str(rerun_cli()), "rrd", "print", "-vvv", str(path)], capture_output=True, text=True,
                          timeout=60, check=True).stdout


def _recorded(listing: str, entity: str) -> list[tuple[int, float]]:
    """The ``(scenarios, value)`` points of a scalar entity in ``rerun rrd print -vvv`` output."""
    points = []
    for chunk in listing.split("\nChunk(")[1:]:
        head, _, table = chunk.partition("\n")
        if f" - {entity} - " not in head.rstrip() + " ":
            continue
        points += [(int(x), float(y)) for x, y in re.findall(r"┆ (\d+)\s+┆ \[([-+0-9.eE]+)\]", table)]
    return sorted(points)


def _wait(client: TestClient, job_id: str, statuses: set[str], timeout: float = 300) -> dict[str, Any]:
    deadline = time.monotonic() + timeout
    job: dict[str, Any] = {}
    while time.monotonic() < deadline:
        job = dict(client.get(f"/api/jobs/{job_id}").json())
        if job["status"] in statuses:
            return job
        time.sleep(0.1)
    raise AssertionError(f"job {job_id} still {job.get('status')} after {timeout} s: {job}")


@pytest.fixture(scope="module")
def lab(tmp_path_factory: pytest.TempPathFactory) -> Iterator[tuple[TestClient, Path, dict[str, dict[str, Any]]]]:
    """A lab with three finished tiny explore jobs: mpcu seeds 0 and 1, random seed 0."""
    tmp = tmp_path_factory.mktemp("explore-lab")
    with TestClient(create_app(_settings(tmp))) as client:
        jobs = {name: _submit(client, strategy=strategy, seed=seed)
                for name, strategy, seed in (("mpcu0", "mpcu", 0), ("mpcu1", "mpcu", 1), ("random0", "random", 0))}
        done = {name: _wait(client, job["id"], {"succeeded", "failed", "cancelled"}) for name, job in jobs.items()}
        yield client, tmp, done


def test_a_tiny_explore_job_succeeds_with_its_curves_and_recording(lab: tuple[TestClient, Path, Any]) -> None:
    client, tmp, done = lab
    job = done["mpcu0"]
    assert job["status"] == "succeeded", job["error"]
    assert job["kind"] == "explore" and job["config"]["strategy"] == "mpcu" and job["attempt"] == 1
    folder = tmp / "jobs" / job["id"]
    rows = read_curves(folder)["rows"]
    assert [r["scenarios"] for r in rows] == [30, 38, 46]
    # Progress in rounds; the last round's figures in the progress (headline first) and the result.
    assert job["progress"]["step"] == job["progress"]["total"] == 3
    assert (job["progress"]["phase"], job["progress"]["unit"]) == ("exploring", "rounds")
    metrics = job["progress"]["metrics"]
    assert list(metrics)[:3] == ["scenarios", "aimed_one_step_pose", "uniform_one_step_pose"]
    assert metrics["aimed_one_step_pose"] == pytest.approx(rows[-1]["aimed_one_step_pose"])
    assert job["result"]["rounds"] == 2 and job["result"]["scenarios"] == 46
    assert job["result"]["uniform_one_step_pose"] == pytest.approx(rows[-1]["uniform_one_step_pose"])
    names = {a["name"] for a in client.get(f"/api/jobs/{job['id']}/artifacts").json()["artifacts"]}
    assert {"curves.json", "data.npz", "explore.rrd", "log.txt"} <= names
    # The recording is complete, holds every round of the headline curves, and the rounds' scenarios in 3-D.
    verify_rrd(folder / "explore.rrd")
    listing = _rrd_print(folder / "explore.rrd")
    for metric in METRICS:
        assert _recorded(listing, f"/curves/{metric}") == [(r["scenarios"], r[metric]) for r in rows]
    assert all(f" - /round/{r}/0/ball/ball - " in listing for r in range(3))  # collected scenarios in 3-D


def test_the_curves_endpoint_groups_seeds_with_the_benchs_mean_and_95_interval(
        lab: tuple[TestClient, Path, Any]) -> None:
    client, tmp, done = lab
    assert {j["status"] for j in done.values()} == {"succeeded"}
    ids = [done[n]["id"] for n in ("mpcu0", "mpcu1", "random0")]
    body = client.get("/api/explore/curves", params={"jobs": ",".join(ids)}).json()
    assert [m["key"] for m in body["metrics"]] == list(METRICS)
    groups = {g["strategy"]: g for g in body["groups"]}
    assert [g["strategy"] for g in body["groups"]] == ["random", "mpcu"]  # STRATEGY_NAMES order
    assert groups["mpcu"]["label"] == "mpcu" and groups["mpcu"]["seeds"] == [0, 1]
    assert set(groups["mpcu"]["jobs"]) == {ids[0], ids[1]} and groups["random"]["jobs"] == [ids[2]]
    a, b = (read_curves(tmp / "jobs" / i)["rows"] for i in ids[:2])
    for metric in METRICS:
        series = groups["mpcu"]["metrics"][metric]
        assert groups["mpcu"]["scenarios"] == [30, 38, 46] and series["n"] == [2, 2, 2]
        for k in range(3):
            pair = [a[k][metric], b[k][metric]]
            half = 1.96 * statistics.stdev(pair) / math.sqrt(2)
            assert series["mean"][k] == pytest.approx(statistics.mean(pair), rel=1e-12)
            assert series["half"][k] == pytest.approx(half, rel=1e-9)
            assert series["low"][k] == pytest.approx(statistics.mean(pair) - half, rel=1e-9)
            assert series["high"][k] == pytest.approx(statistics.mean(pair) + half, rel=1e-9)
        # One seed: its own values, and no interval.
        single = groups["random"]["metrics"][metric]
        own = [r[metric] for r in read_curves(tmp / "jobs" / ids[2])["rows"]]
        assert single["mean"] == pytest.approx(own, rel=1e-12) and single["n"] == [1, 1, 1]
        assert single["half"] == single["low"] == single["high"] == [None, None, None]
    # Each run's own points come along; picking one seed leaves a group of one.
    runs = {r["id"]: r for r in body["runs"]}
    assert runs[ids[1]]["metrics"]["aimed_one_step_pose"] == pytest.approx([r["aimed_one_step_pose"] for r in b])
    one = client.get("/api/explore/curves", params={"jobs": ids[1]}).json()["groups"]
    assert len(one) == 1 and one[0]["jobs"] == [ids[1]] and one[0]["metrics"]["aimed_one_step_pose"]["n"] == [1] * 3
    assert client.get("/api/explore/curves", params={"jobs": ""}).json()["groups"] == []
    listed = {r["id"]: r for r in client.get("/api/explore/runs").json()["runs"]}
    assert set(ids) <= set(listed) and listed[ids[0]]["group"] == listed[ids[1]]["group"] != listed[ids[2]]["group"]
    every = client.get("/api/explore/curves").json()["groups"]  # default: every explore job (newest first)
    assert [{**g, "jobs": sorted(g["jobs"])} for g in every] == \
        [{**g, "jobs": sorted(g["jobs"])} for g in body["groups"]]


def test_groups_of_other_settings_are_named_by_what_differs(lab: tuple[TestClient, Path, Any]) -> None:
    client, _, done = lab
    other = _submit(client, strategy="mpcu", seed=0, steps=30)
    assert _wait(client, other["id"], {"succeeded", "failed"})["status"] == "succeeded"
    ids = ",".join([done["mpcu0"]["id"], other["id"]])
    labels = sorted(g["label"] for g in client.get("/api/explore/curves", params={"jobs": ids}).json()["groups"])
    assert labels == ["mpcu · steps=20", "mpcu · steps=30"]


def test_a_job_stored_before_a_config_field_existed_groups_with_its_default(lab: tuple[TestClient, Path, Any]) -> None:
    _, _, done = lab
    job = done["mpcu0"]
    older = {**job, "config": {k: v for k, v in job["config"].items() if k != "layers"}}  # written before `layers`
    assert "layers" in job["config"] and _describe(older)["group"] == _describe(job)["group"]
    assert _describe(older)["config"] == _describe(job)["config"]
    assert _describe({**job, "config": {**job["config"], "layers": 2}})["group"] != _describe(job)["group"]


def test_the_options_are_the_core_configs_choices_and_defaults(lab: tuple[TestClient, Path, Any]) -> None:
    client, _, _ = lab
    options = client.get("/api/explore/options").json()
    assert options["choices"] == {k: list(v) for k, v in ExploreConfig.CHOICES.items()}
    assert options["choices"]["strategy"] == list(STRATEGY_NAMES) and options["choices"]["model"] == list(MODEL_KINDS)
    assert "strategies" not in options and "models" not in options  # one list each: the core config's choices
    assert all(options["defaults"][k] in v for k, v in options["choices"].items())
    assert options["scene_steps"] == {env: default_steps(env) for env in options["envs"]}
    assert options["defaults"]["steps"] == options["scene_steps"][options["defaults"]["env"]]
    assert options["model_sizes"] == MODEL_SIZES and set(options["model_sizes"]) == set(MODEL_KINDS)
    assert all(options["defaults"][k] == v for k, v in options["model_sizes"][options["defaults"]["model"]].items())


@pytest.mark.parametrize(("config", "field"), [
    ({"strategy": "curious"}, "strategy"),
    ({"env": "mars"}, "env"),
    ({"model": "cnn"}, "model"),
    ({"rounds": 0}, "rounds"),
    ({"rounds": "2"}, "rounds"),  # strict: a string is not a number
    ({"per_round": -3}, "per_round"),
    ({"initial": 5}, "initial"),
    ({"seed": -1}, "seed"),
    ({"temperature": 0.0}, "temperature"),
    ({"curiosity_target": "dream"}, "curiosity_target"),
    ({"curiosity_inputs": "eyes"}, "curiosity_inputs"),
    ({"env": "tower2d", "curiosity_inputs": "kinematics"}, "curiosity_inputs"),  # an arm's option only
    ({"joint_places": "hands"}, "joint_places"),
    ({"env": "tower2d", "model": "transformer", "joint_places": "links"}, "joint_places"),  # an arm's option only
    ({"bogus": 1}, "bogus"),
    ({"rounds": 101}, "rounds"),  # server limits
    ({"per_round": 4000}, "per_round"),
    ({"steps": 10_000}, "steps"),
    ({"env": "arm2d", "steps": None}, "steps"),  # the scene's own 6000 steps, over this lab's 5000
    ({"test_n": 100_000}, "test_n"),
])
def test_bad_fields_get_422_naming_the_field(lab: tuple[TestClient, Path, Any], config: dict[str, Any],
                                             field: str) -> None:
    client, _, _ = lab
    before = len(client.get("/api/explore/runs").json()["runs"])
    response = client.post("/api/explore/jobs", json={"config": {**TINY, **config}})
    assert response.status_code == 422, response.text
    assert [d["loc"] for d in response.json()["detail"]] == [["body", "config", field]], response.text
    assert len(client.get("/api/explore/runs").json()["runs"]) == before  # nothing queued


def test_bad_curve_queries_get_422_naming_the_parameter(lab: tuple[TestClient, Path, Any]) -> None:
    client, _, _ = lab
    generate = client.post("/api/jobs", json={"kind": "generate", "config": {"env": "tower2d", "n": 4}}).json()
    for params, name in (({"jobs": "not-an-id"}, "jobs"), ({"jobs": "20990101-000000-abcdef"}, "jobs"),
                         ({"jobs": generate["id"]}, "jobs"), ({"metrics": "loss"}, "metrics")):
        response = client.get("/api/explore/curves", params=params)
        assert response.status_code == 422, (params, response.text)
        assert response.json()["detail"][0]["loc"] == ["query", name]
    assert client.post("/api/explore/jobs", json={"config": {}, "kind": "train"}).status_code == 422


def test_an_explore_job_streams_every_round_to_the_live_viewer(tmp_path: Path) -> None:
    settings = Settings(data_dir=tmp_path / "data", rerun_port=free_port(), rerun_web_port=free_port(),
                        scene_enabled=False, max_scenarios=5000, max_steps=5000)
    with TestClient(create_app(settings)) as client:
        grpc_url = client.app.state.lab.viewer.grpc_url  # type: ignore[attr-defined]
        job = _submit(client, strategy="local")
        done = _wait(client, job["id"], {"succeeded", "failed"})
        assert done["status"] == "succeeded", done["error"]
        folder = settings.jobs_dir / job["id"]
        assert f"live viewer: {grpc_url}" in (folder / "log.txt").read_text()
        rows = read_curves(folder)["rows"]
        want = [(r["scenarios"], r["aimed_one_step_pose"]) for r in rows]
        # What a late reader of the live stream gets (``rerun download``, stopped by its PID once it has them).
        (tmp_path / "download").mkdir()
        reader = subprocess.Popen([str(rerun_cli()), "download", "--output-dir", str(tmp_path / "download"),
                                   grpc_url], stdin=subprocess.DEVNULL, stdout=subprocess.DEVNULL,
                                  stderr=subprocess.DEVNULL, env={**os.environ, "CI": "1"})
        got: list[tuple[int, float]] = []
        try:
            deadline = time.monotonic() + 30
            while got != want and time.monotonic() < deadline:
                time.sleep(0.3)
                for part in (tmp_path / "download").glob("*.rrd"):
                    listing = subprocess.run([str(rerun_cli()), "rrd", "print", "-vvv", "--continue-on-error=true",
                                              str(part)], capture_output=True, text=True, timeout=60).stdout
                    got = _recorded(listing, "/curves/aimed_one_step_pose") or got
        finally:
            stop(reader)
        assert got == want
    verify_rrd(folder / "explore.rrd")
    assert _recorded(_rrd_print(folder / "explore.rrd"), "/curves/aimed_one_step_pose") == want


def test_cancel_stops_a_running_explore_job_between_rounds(tmp_path: Path) -> None:
    with TestClient(create_app(_settings(tmp_path))) as client:
        job = _submit(client, rounds=80)
        deadline = time.monotonic() + 120
        while client.get(f"/api/jobs/{job['id']}").json()["progress"]["step"] < 2:
            assert time.monotonic() < deadline, "the job never finished a round"
            time.sleep(0.05)
        running = client.get(f"/api/jobs/{job['id']}").json()
        assert running["status"] == "running" and running["actions"][0] == "cancel"
        assert client.post(f"/api/jobs/{job['id']}/cancel").status_code == 200
        done = _wait(client, job["id"], {"cancelled", "succeeded", "failed"}, timeout=30)
        assert done["status"] == "cancelled", done
        assert done["finished_at"] - running["started_at"] < 60
        folder = tmp_path / "jobs" / job["id"]
        rows = read_curves(folder)["rows"]
        assert 2 <= len(rows) < 81
        assert "stopped: cancel requested" in (folder / "log.txt").read_text()
        verify_rrd(folder / "explore.rrd")  # rewritten whole after every round: complete, whenever it stops
        assert client.post(f"/api/jobs/{job['id']}/resume").status_code == 409


def test_a_killed_lab_resumes_an_explore_job_from_its_last_finished_round(tmp_path: Path) -> None:
    config = {**TINY, "rounds": 12, "steps": 150}
    with server(tmp_path) as (proc, c):
        job = c.post("/api/explore/jobs", json={"config": config}).json()
        wait(c, job["id"], lambda j: j["progress"].get("step", 0) >= 3)
        # Freeze the worker, then read what it committed: the resume must continue exactly there.
        os.kill(worker_of(tmp_path, job["id"]), signal.SIGSTOP)
        before = read_curves(tmp_path / "jobs" / job["id"])["rows"]
        os.kill(proc.pid, signal.SIGKILL)  # the frozen worker dies with it (PR_SET_PDEATHSIG)
        proc.wait(timeout=10)
    assert 3 <= len(before) < 13
    with server(tmp_path) as (_, c):
        assert c.get(f"/api/jobs/{job['id']}").json()["status"] == "interrupted"
        assert c.post(f"/api/jobs/{job['id']}/resume").status_code == 200
        done = wait(c, job["id"], lambda j: j["status"] in ("succeeded", "failed"), timeout=300)
        assert done["status"] == "succeeded", done["error"]
        assert done["attempt"] == 2 and done["result"]["rounds"] == 12
    rows = read_curves(tmp_path / "jobs" / job["id"])["rows"]
    # The finished rounds were kept as they were (their wall times too: not run again), the rest were added.
    assert json.dumps(rows[:len(before)]) == json.dumps(before)
    assert [r["round"] for r in rows] == list(range(13))
    log = (tmp_path / "jobs" / job["id"] / "log.txt").read_text()
    assert [line for line in log.splitlines() if line.startswith("resuming after round")] == \
        [f"resuming after round {len(before) - 1}"]
    verify_rrd(tmp_path / "jobs" / job["id"] / "explore.rrd")
