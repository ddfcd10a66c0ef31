"""The lab's HTTP API through the real ASGI app (real SQLite, real worker processes); what the dashboard draws from:
test_api_dashboard.py. The ``client`` fixture (a TestClient of the lab on ``tmp_path``) is conftest.py's."""

from __future__ import annotations

import json
import time
from pathlib import Path
from typing import Any

import pytest
from fastapi.testclient import TestClient

from app.db import JobStore, Status, TransitionError
from app.jobs.kinds import has_shipped_model
from app.main import create_app
from app.settings import Settings
from mpcu.envs import ENV_NAMES, make_env
from mpcu.storage import load_dataset, load_run
from tests.servers import TINY_TRAIN, make_settings, progress_events, wait_for


def test_health_info_and_openapi(client: TestClient) -> None:
    health = client.get("/healthz")
    assert health.status_code == 200 and health.json()["status"] == "ok"
    assert health.json()["store"]["writable"] is True and health.json()["store"]["free_bytes"] > 0
    head = client.head("/healthz")
    assert head.status_code == 200 and head.content == b""
    info = client.get("/api/info").json()
    assert info["envs"] == list(ENV_NAMES) and info["envs"][:2] == ["tower2d", "tower3d"]
    assert "gradient" in info["planners"]
    # Each scene's contract facts, as the scene states them.
    assert list(info["scenes"]) == list(ENV_NAMES)
    for name, facts in info["scenes"].items():
        env = make_env(name)
        assert facts["action_space"] == env.action_space.describe()
        assert facts["layout_fields"] == env.layout_fields
        assert [r["name"] for r in facts["rows"]] == [r.name for r in env.rows]
        assert [r["kind"] for r in facts["rows"]] == [r.kind for r in env.rows]
        assert facts["targets"] == [env.rows[i].name for i in env.targets]
        assert facts["interactive"] is env.view.interactive
    tower = info["scenes"]["tower2d"]
    assert tower["action_space"]["names"] == ["fx", "fz"] and tower["action_space"]["limit"] == [30.0]
    assert tower["targets"] == ["box0", "box1", "box2"] and tower["interactive"] and tower["shipped_model"]
    spec = client.get("/openapi.json").json()
    assert "/api/jobs" in spec["paths"] and client.get("/docs").status_code == 200


def test_generate_job_runs_to_success_with_artifacts(client: TestClient, tmp_path: Path) -> None:
    job = client.post("/api/jobs", json={"kind": "generate", "config": {"env": "tower2d", "n": 64, "seed": 3}})
    assert job.status_code == 201, job.text
    body = job.json()
    assert body["status"] == "queued" and body["config"]["n"] == 64 and body["created_at"] > 0
    done = wait_for(client, body["id"], {"succeeded", "failed"})
    assert done["status"] == "succeeded", done["error"]
    assert done["started_at"] >= done["created_at"] and done["finished_at"] >= done["started_at"]
    assert done["progress"]["step"] == done["progress"]["total"] == 64
    names = {a["name"] for a in client.get(f"/api/jobs/{body['id']}/artifacts").json()["artifacts"]}
    assert {"dataset.npz", "log.txt"} <= names
    raw = client.get(f"/api/jobs/{body['id']}/artifacts/dataset.npz")
    assert raw.status_code == 200
    (tmp_path / "copy.npz").write_bytes(raw.content)
    assert len(load_dataset(tmp_path / "copy.npz")) == 64


def test_train_job_streams_events_and_becomes_a_model(client: TestClient) -> None:
    job = client.post("/api/jobs", json={"kind": "train", "config": TINY_TRAIN}).json()
    events = progress_events(client, job["id"])
    assert events[-1]["status"] == "succeeded", events[-1]["error"]
    steps = [e["progress"]["step"] for e in events if e["status"] == "running"]
    assert (steps and steps == sorted(steps)) or len({e["progress"]["phase"] for e in events}) > 1
    # Events carry the latest state (a fast phase may fall between two polls); metrics do arrive,
    # and the result holds the held-out losses.
    assert any(e["progress"]["metrics"] for e in events)
    assert "heldout_dynamics_loss" in events[-1]["result"] and "heldout_curiosity_loss" in events[-1]["result"]
    models = client.get("/api/models").json()["models"]
    assert {"default-tower2d", "default-tower3d", job["id"]} <= {m["id"] for m in models}
    assert all(m["interactive"] for m in models if m["env"] in ("tower2d", "tower3d"))
    names = {a["name"] for a in client.get(f"/api/jobs/{job['id']}/artifacts").json()["artifacts"]}
    assert {"model.pt", "config.json", "recording.rrd", "dataset.npz", "log.txt"} <= names
    # The trained run is first-class: evaluate with it.
    ev = client.post("/api/jobs", json={"kind": "evaluate", "config": {
        "env": "tower2d", "planner": "gradient", "episodes": 5, "budget": 32, "run": job["id"]}})
    assert ev.status_code == 201, ev.text
    done = wait_for(client, ev.json()["id"], {"succeeded", "failed"})
    assert done["status"] == "succeeded", done["error"]
    assert 0.0 <= done["result"]["interaction_rate"] <= 1.0


def test_cancel_takes_effect_within_two_seconds(client: TestClient) -> None:
    job = client.post("/api/jobs", json={"kind": "train", "config": {**TINY_TRAIN, "steps": 5000}}).json()
    running = wait_for(client, job["id"], {"running"})
    while client.get(f"/api/jobs/{job['id']}").json()["progress"].get("phase") in ("", None):
        time.sleep(0.1)  # let the worker get going
    start = time.monotonic()
    assert client.post(f"/api/jobs/{running['id']}/cancel").status_code == 200
    done = wait_for(client, job["id"], {"cancelled", "failed", "succeeded"}, timeout=5)
    assert done["status"] == "cancelled"
    assert time.monotonic() - start < 2.0
    assert client.post(f"/api/jobs/{job['id']}/cancel").status_code == 409  # no way out of a finished state
    assert client.post(f"/api/jobs/{job['id']}/resume").status_code == 409


@pytest.mark.parametrize(("config", "field"), [
    ({"env": "nowhere", "n": 10}, "unknown scene"),
    ({"env": "tower2d", "n": 0}, "n must be positive"),
    ({"env": "tower2d", "n": -5}, "n must be positive"),
    ({"env": "tower2d", "n": 10**9}, "n"),
    ({"env": "tower2d", "n": "10"}, "n"),
    ({"env": "tower2d", "n": 10.5}, "n"),
    ({"env": "tower2d", "n": True}, "n"),
    ({"env": "x" * 100_00, "n": 10}, "env"),
    ({"env": "tower2d", "n": 10, "colour": "red"}, "colour"),
    ({"env": ["tower2d"], "n": 10}, "env"),
])
def test_bad_generate_configs_get_422_naming_the_field(client: TestClient, config: dict[str, Any], field: str) -> None:
    before = client.get("/api/jobs").json()
    r = client.post("/api/jobs", json={"kind": "generate", "config": config})
    assert r.status_code == 422, r.text
    assert field in json.dumps(r.json()["detail"])
    assert client.get("/api/jobs").json() == before  # no bad request changes stored data


@pytest.mark.parametrize("text", ['{"kind": "train", "config": {"lr": NaN}}',
                                  '{"kind": "train", "config": {"lr": Infinity}}',
                                  '{"kind": "train", "config": {"holdout": -Infinity}}'])
def test_non_finite_numbers_get_422(client: TestClient, text: str) -> None:
    r = client.post("/api/jobs", content=text, headers={"content-type": "application/json"})
    assert r.status_code == 422, r.text
    assert client.get("/api/jobs").json()["jobs"] == []


@pytest.mark.parametrize("body", [{"kind": "dance", "config": {}}, {"config": {}}, {"kind": "train", "extra": 1},
                                  {"kind": "train", "config": []}, [1, 2]])
def test_malformed_bodies_get_422(client: TestClient, body: Any) -> None:
    assert client.post("/api/jobs", json=body).status_code == 422


def test_references_must_name_succeeded_jobs(client: TestClient) -> None:
    r = client.post("/api/jobs", json={"kind": "train", "config": {**TINY_TRAIN, "data": "20990101-000000-abcdef"}})
    assert r.status_code == 422 and "data" in r.text
    r = client.post("/api/jobs", json={"kind": "evaluate", "config": {"env": "tower2d", "run": "../../etc"}})
    assert r.status_code == 422 and "run" in r.text


def test_unknown_jobs_and_bad_artifact_names_are_404(client: TestClient) -> None:
    assert client.get("/api/jobs/nope").status_code == 404
    assert client.get("/api/jobs/20990101-000000-abcdef/events").status_code == 404
    assert client.post("/api/jobs/nope/cancel").status_code == 404
    job = client.post("/api/jobs", json={"kind": "generate", "config": {"env": "tower2d", "n": 8}}).json()
    wait_for(client, job["id"], {"succeeded"})
    # (A literal ".." segment is resolved by the client before it is sent; encoded, it reaches the server.)
    bad = ["...", "%2e%2e", "%2E%2E%2Fconfig.json", "..%2Flab.sqlite3", "%2Fetc%2Fpasswd", ".hidden", "no-such-file"]
    for name in bad:
        r = client.get(f"/api/jobs/{job['id']}/artifacts/{name}")
        assert r.status_code == 404, name
    assert client.get(f"/api/jobs/{job['id']}/artifacts/../../lab.sqlite3").status_code == 404


def test_request_bodies_are_capped(client: TestClient) -> None:
    r = client.post("/api/jobs", content=b"{" + b" " * 100_000 + b"}", headers={"content-type": "application/json"})
    assert r.status_code == 413


def test_token_guards_mutations(tmp_path: Path) -> None:
    with TestClient(create_app(make_settings(tmp_path, token="s3cret", paused=True))) as c:
        body = {"kind": "generate", "config": {"env": "tower2d", "n": 8}}
        assert c.post("/api/jobs", json=body).status_code == 401
        assert c.post("/api/jobs", json=body, headers={"Authorization": "Bearer wrong"}).status_code == 401
        assert c.post("/api/jobs", json=body, headers={"Authorization": "Bearer s3cret"}).status_code == 201
        assert c.get("/api/jobs").status_code == 401  # reads need the token too (tests/test_security.py)
        assert c.get("/api/jobs", headers={"Authorization": "Bearer s3cret"}).status_code == 200


def test_refuses_to_start_beyond_loopback_without_token(tmp_path: Path) -> None:
    app = create_app(make_settings(tmp_path, host="0.0.0.0"))
    with pytest.raises(RuntimeError, match="MPCU_TOKEN"), TestClient(app):
        pass


def test_cors_closed_by_default(client: TestClient) -> None:
    r = client.options("/api/jobs", headers={"Origin": "http://evil.example", "Access-Control-Request-Method": "POST"})
    assert "access-control-allow-origin" not in r.headers


def test_queue_honours_the_concurrency_limit(tmp_path: Path) -> None:
    with TestClient(create_app(make_settings(tmp_path, max_concurrent_jobs=1))) as c:
        ids = [c.post("/api/jobs", json={"kind": "generate", "config": {"env": "tower2d", "n": 300, "seed": i}})
               .json()["id"] for i in range(3)]
        seen_running = 0
        deadline = time.monotonic() + 120
        while time.monotonic() < deadline:
            statuses = [c.get(f"/api/jobs/{i}").json()["status"] for i in ids]
            seen_running = max(seen_running, statuses.count("running"))
            if all(s == "succeeded" for s in statuses):
                break
            time.sleep(0.05)
        assert statuses == ["succeeded"] * 3 and seen_running == 1


def test_store_lifecycle_has_no_way_out_of_finished_states(tmp_path: Path) -> None:
    store = JobStore(tmp_path / "db.sqlite3")
    job = store.create("generate", {"n": 1})
    running = store.transition(job["id"], Status.RUNNING)
    assert running["started_at"] is not None and running["attempt"] == 1
    done = store.transition(job["id"], Status.SUCCEEDED, attempt=1, result={"ok": 1})
    assert done["finished_at"] is not None and done["result"] == {"ok": 1}
    for to in Status:
        with pytest.raises(TransitionError):
            store.transition(job["id"], to)
    other = store.create("train", {})
    store.transition(other["id"], Status.RUNNING)
    assert store.interrupt_running() == [other["id"]]
    assert store.get(other["id"])["status"] == Status.INTERRUPTED  # type: ignore[index]
    assert not store.set_progress(other["id"], 1, {"step": 5})  # an orphaned worker can't write
    store.transition(other["id"], Status.QUEUED)
    with pytest.raises(TransitionError):
        store.transition(other["id"], Status.SUCCEEDED, attempt=1)


def test_finished_run_loads(client: TestClient, tmp_path: Path) -> None:
    job = client.post("/api/jobs", json={"kind": "train", "config": TINY_TRAIN}).json()
    done = wait_for(client, job["id"], {"succeeded", "failed"})
    assert done["status"] == "succeeded", done["error"]
    models = load_run(tmp_path / "jobs" / job["id"])
    assert models.env == "tower2d"


def test_train_job_records_and_streams_to_the_live_viewer(tmp_path: Path) -> None:
    from app.recording import verify_rrd
    from tests.servers import free_port

    settings = Settings(data_dir=tmp_path, rerun_port=free_port(), rerun_web_port=free_port(), scene_enabled=False,
                        max_scenarios=5000, max_steps=5000)
    with TestClient(create_app(settings)) as c:
        info = c.get("/api/info").json()
        assert info["rerun_web_url"].startswith(f"http://127.0.0.1:{settings.rerun_web_port}/")
        job = c.post("/api/jobs", json={"kind": "train", "config": TINY_TRAIN}).json()
        assert job["links"]["rerun"] == info["rerun_web_url"]
        done = wait_for(c, job["id"], {"succeeded", "failed"})
        assert done["status"] == "succeeded", done["error"]
        import httpx

        assert httpx.get(info["rerun_web_url"], timeout=10).status_code == 200
    verify_rrd(tmp_path / "jobs" / job["id"] / "recording.rrd")


def test_mpcu_serve_refuses_a_public_bind_without_token(tmp_path: Path) -> None:
    import os
    import subprocess
    import sys

    env = {k: v for k, v in os.environ.items() if k != "MPCU_TOKEN"} | {"MPCU_DATA_DIR": str(tmp_path)}
    r = subprocess.run([sys.executable, "-c", "import sys; from app.cli import main; sys.exit(main())",
                        "serve", "--host", "0.0.0.0", "--port", "1"], env=env, capture_output=True, text=True,
                       timeout=60)
    assert r.returncode == 2
    assert r.stderr.count("\n") == 1 and "MPCU_TOKEN" in r.stderr


def test_the_lab_serves_the_3d_scene_and_links_it(tmp_path: Path) -> None:
    import httpx

    with TestClient(create_app(make_settings(tmp_path, scene_enabled=True, viser_port=0))) as c:
        info = c.get("/api/info").json()
        scene_url = info["scene_url"]
        assert scene_url.startswith("http://127.0.0.1:") and not scene_url.endswith(":0/"), scene_url
        page = httpx.get(scene_url, timeout=30)
        assert page.status_code == 200 and "<html" in page.text.lower()  # viser's client, from its wheel
        # The scene's catalog offers models of the scenes the 3-D scene shows only (their shipped ones first).
        catalog = c.app.state.lab.scene.catalog  # type: ignore[attr-defined]
        for name in ENV_NAMES:
            offered = catalog.models(name)
            assert bool(offered) is make_env(name).view.interactive, (name, offered)
        assert catalog.models("tower2d")[0] == ("default-tower2d", "shipped")
        job = c.post("/api/jobs", json={"kind": "train", "config": TINY_TRAIN}).json()
        assert job["links"]["scene"] is None  # linked once the job has a model to show
        done = wait_for(c, job["id"], {"succeeded", "failed"})
        assert done["status"] == "succeeded", done["error"]
        # The job's link opens the scene on its own scene and model.
        assert c.get(f"/api/jobs/{job['id']}").json()["links"]["scene"] == f"{scene_url}?env=tower2d&model={job['id']}"
        ev = c.post("/api/jobs", json={"kind": "evaluate", "config": {"env": "tower3d", "episodes": 2}}).json()
        assert ev["links"]["scene"] == f"{scene_url}?env=tower3d&model=default-tower3d"


TINY_ARM = {"n": 64, "steps": 20, "curiosity_steps": 10, "eval_every": 10, "hidden": 32, "batch_size": 32}


@pytest.mark.skipif("arm2d" not in ENV_NAMES, reason="the arm2d scene is not registered in mpcu.envs.REGISTRY yet")
def test_an_arm2d_train_job_and_an_evaluate_job_of_its_model_run(client: TestClient, tmp_path: Path,
                                                                 monkeypatch: pytest.MonkeyPatch) -> None:
    """Every registered scene works through the API: the arm (torque actions [20, 2]) too."""
    shipped = [m for m in client.get("/api/models").json()["models"] if m["source"] == "shipped"]
    assert ("default-arm2d" in {m["id"] for m in shipped}) is has_shipped_model("arm2d")  # offered iff it exists
    assert make_env("arm2d").view.interactive  # the arms have their own interaction in the 3-D scene
    assert all(m["interactive"] is True for m in shipped if m["env"] == "arm2d")
    # A scene without a shipped model: evaluating "the shipped model" is refused up front, naming the run.
    monkeypatch.setattr("app.routes.jobs.has_shipped_model", lambda env: env != "arm2d")
    r = client.post("/api/jobs", json={"kind": "evaluate", "config": {"env": "arm2d", "episodes": 4, "budget": 40}})
    assert r.status_code == 422 and "run" in r.text and "ships no model" in r.text, r.text
    monkeypatch.undo()
    job = client.post("/api/jobs", json={"kind": "train", "config": {"env": "arm2d", **TINY_ARM}})
    assert job.status_code == 201, job.text
    done = wait_for(client, job.json()["id"], {"succeeded", "failed"}, timeout=240)
    assert done["status"] == "succeeded", done["error"]
    assert "heldout_dynamics_loss" in done["result"] and 0.0 <= done["result"]["interaction_rate"] <= 1.0
    run = load_run(tmp_path / "jobs" / done["id"])
    assert run.env == "arm2d" and run.dynamics.config.action_dim == 2
    names = {a["name"] for a in client.get(f"/api/jobs/{done['id']}/artifacts").json()["artifacts"]}
    assert {"model.pt", "config.json", "recording.rrd", "dataset.npz", "evaluation.json"} <= names
    from app.recording import verify_rrd

    verify_rrd(tmp_path / "jobs" / done["id"] / "recording.rrd")
    listed = {m["id"]: m for m in client.get("/api/models").json()["models"]}
    assert listed[done["id"]]["env"] == "arm2d" and listed[done["id"]]["interactive"] is True
    # Its model evaluates, from the scene's own random layouts and torque actions.
    ev = client.post("/api/jobs", json={"kind": "evaluate", "config": {
        "env": "arm2d", "planner": "gradient", "episodes": 4, "budget": 40, "run": done["id"]}})
    assert ev.status_code == 201, ev.text
    evaluated = wait_for(client, ev.json()["id"], {"succeeded", "failed"}, timeout=240)
    assert evaluated["status"] == "succeeded", evaluated["error"]
    result = evaluated["result"]
    assert result["action_dim"] == 40 and 0.0 <= result["action_fraction_mean"] <= 1.0
    assert 0.0 <= result["interaction_rate"] <= 1.0 and 0.0 <= result["contact_rate"] <= 1.0
    assert "topple_rate" not in result  # the arm has no tower to topple
    export = client.get(f"/api/jobs/{evaluated['id']}/artifacts/export.json")
    assert export.status_code == 200
    # A tower model is not an arm model.
    r = client.post("/api/jobs", json={"kind": "evaluate", "config": {"env": "tower2d", "run": done["id"]}})
    assert r.status_code == 422 and "arm2d" in r.text
