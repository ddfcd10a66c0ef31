"""The API the dashboard draws from, through the real ASGI app: each job's lifecycle flags from the store, every config
field with its default and doc, 422s naming the form's fields, a train job's progress by phase in its own units and
the artifacts its curves and calibration scatter are drawn from."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import pytest
import torch
from fastapi.testclient import TestClient

from app.db import JobStore, Status
from app.main import create_app
from tests.servers import TINY_TRAIN, make_settings, progress_events, wait_for


def test_every_status_says_its_lifecycle_from_the_store(tmp_path: Path) -> None:
    """``actions``, ``active`` and ``terminal`` are the store's rules for each status, and the routes act on them."""
    from app.db import allowed_actions

    with TestClient(create_app(make_settings(tmp_path, paused=True))) as c:
        store: JobStore = c.app.state.lab.store  # type: ignore[attr-defined]
        ids = {status: job_in_status(store, status) for status in Status}
        for status, job_id in ids.items():
            job = c.get(f"/api/jobs/{job_id}").json()
            assert job["status"] == status
            assert job["actions"] == allowed_actions(status)
            assert job["active"] is status.is_active() and job["terminal"] is status.is_terminal()
        listed = {j["id"]: j for j in c.get("/api/jobs").json()["jobs"]}
        assert all(listed[i]["actions"] == allowed_actions(s) for s, i in ids.items())
        # What the issue saw the page get wrong: an interrupted job may be cancelled; a cancelled one never resumes.
        assert "cancel" in listed[ids[Status.INTERRUPTED]]["actions"]
        assert listed[ids[Status.INTERRUPTED]]["terminal"] is False
        assert c.post(f"/api/jobs/{ids[Status.CANCELLED]}/resume").status_code == 409
        assert c.post(f"/api/jobs/{ids[Status.INTERRUPTED]}/cancel").json()["status"] == "cancelled"


def job_in_status(store: JobStore, status: Status, kind: str = "generate", *,
                  config: dict[str, Any] | None = None, result: dict[str, Any] | None = None) -> str:
    """A job of ``kind`` taken to ``status`` through the store's own transitions (no worker runs it)."""
    job = store.create(kind, config or {"env": "tower2d", "n": 8, "seed": 0, "chunk": 2048})
    path = {Status.QUEUED: [], Status.RUNNING: [Status.RUNNING],
            Status.SUCCEEDED: [Status.RUNNING, Status.SUCCEEDED], Status.FAILED: [Status.RUNNING, Status.FAILED],
            Status.CANCELLED: [Status.CANCELLED], Status.INTERRUPTED: [Status.RUNNING, Status.INTERRUPTED]}[status]
    for to in path:
        store.transition(job["id"], to, result=result if to is Status.SUCCEEDED else None)
    return str(job["id"])


def test_info_serves_every_config_field_with_its_default_and_doc(client: TestClient) -> None:
    import dataclasses

    from mpcu.data import GenerateConfig
    from mpcu.evaluate import EvalJobConfig
    from mpcu.explore.config import ExploreConfig
    from mpcu.learn.model_config import MODEL_KINDS
    from mpcu.learn.train import TrainJobConfig

    info = client.get("/api/info").json()
    for kind, cls in (("generate", GenerateConfig), ("train", TrainJobConfig), ("evaluate", EvalJobConfig)):
        props = info["configs"][kind]["properties"]
        fields = dataclasses.fields(cls)
        assert set(props) == {f.name for f in fields}, kind
        for f in fields:
            assert props[f.name].get("default") == f.default, (kind, f.name)
            assert props[f.name].get("description"), (kind, f.name)  # the field's docstring, for the form
    assert info["configs"]["train"]["properties"]["curiosity_fraction"]["description"].startswith("Fraction of")
    assert "``" not in json.dumps(info["configs"])  # plain text, not reST
    assert info["dynamics_models"] == list(MODEL_KINDS) and info["train_evaluation_episodes"] == 50
    # The text fields the core allows a few values of carry them as enum (the forms' selects), and only those.
    for kind, choices in (("train", TrainJobConfig.CHOICES), ("explore", ExploreConfig.CHOICES)):
        enums = {k: p["enum"] for k, p in info["configs"][kind]["properties"].items() if "enum" in p}
        assert enums == {k: list(v) for k, v in choices.items()}, kind
    assert enums["curiosity_target"] == ["one-step", "rollout"]
    preset = json.loads((Path("mpcu/presets/tower2d/config.json")).read_text())
    assert info["scenes"]["tower2d"]["shipped_model_scenarios"] == preset["meta"]["dataset"]["n"] > 0


@pytest.mark.parametrize(("kind", "config", "field"), [
    ("train", {"model": "cnn"}, "model"),
    ("train", {"curiosity_steps": 0}, "curiosity_steps"),
    ("train", {"curiosity_fraction": 0.95}, "curiosity_fraction"),
    ("train", {"rollout_steps": "2"}, "rollout_steps"),
    ("train", {"data": 7}, "data"),
    ("train", {"model": "transformer", "velocities": "forces"}, "velocities"),
    ("train", {"env": "arm2d", "model": "transformer", "positions": "integrated", "velocities": "forces"},
     "velocities"),
    ("train", {"env": "tower3d", "model": "transformer", "positions": "integrated", "velocities": "forces",
               "masses": "wx"}, "masses"),
    ("evaluate", {"budget": 0}, "budget"),
    ("evaluate", {"horizon": 1.5}, "horizon"),
])
def test_the_forms_new_fields_get_422_naming_them(client: TestClient, kind: str, config: dict[str, Any],
                                                   field: str) -> None:
    r = client.post("/api/jobs", json={"kind": kind, "config": {"env": "tower2d", **config}})
    assert r.status_code == 422, r.text
    assert any(e["loc"][:3] == ["body", "config", field] for e in r.json()["detail"]), r.json()


def test_train_job_reports_each_phase_in_its_own_units_and_keeps_its_curves(client: TestClient) -> None:
    from mpcu.learn.targets import spearman

    job = client.post("/api/jobs", json={"kind": "train", "config": TINY_TRAIN}).json()
    seen = progress_events(client, job["id"])
    done = seen[-1]
    assert done["status"] == "succeeded", done["error"]
    assert done["active"] is False and done["terminal"] is True
    stages = ["generating", "dynamics", "curiosity", "evaluating"]
    want = {"generating": (TINY_TRAIN["n"], "scenarios"), "dynamics": (TINY_TRAIN["steps"], "steps"),
            "curiosity": (TINY_TRAIN["curiosity_steps"], "steps"), "evaluating": (50, "episodes")}
    running = [e["progress"] for e in seen if e["status"] == "running" and e["progress"]["total"]]
    assert len({p["phase"] for p in running}) >= 2, running
    for p in running:  # what was asked, in its unit: never one total over every stage
        assert p["stages"] == stages and (p["total"], p["unit"]) == want[p["phase"]], p
        assert 0 <= p["step"] <= p["total"]
    assert done["progress"]["phase"] == "evaluating" and done["progress"]["step"] == done["progress"]["total"] == 50
    assert done["result"]["dataset_scenarios"] == TINY_TRAIN["n"]

    files = {a["name"]: a["url"] for a in client.get(f"/api/jobs/{job['id']}/artifacts").json()["artifacts"]}
    assert {"losses.json", "calibration.json", "metrics.json"} <= set(files)
    rows = client.get(files["losses.json"]).json()["history"]
    for phase, total in (("dynamics", TINY_TRAIN["steps"]), ("curiosity", TINY_TRAIN["curiosity_steps"])):
        steps = [r["step"] for r in rows if r["phase"] == phase]
        assert len(steps) > 1 and steps == sorted(set(steps)) and steps[-1] == total, (phase, steps)
        assert all(f"{phase}_loss" in r for r in rows if r["phase"] == phase)
    # The scatter's pairs are the ones the job's calibration figures were computed from.
    pairs = client.get(files["calibration.json"]).json()
    result = done["result"]
    assert len(pairs["predicted"]) == len(pairs["actual"]) == len(pairs["hit"]) == result["heldout_scenarios"]
    predicted, actual = torch.tensor(pairs["predicted"]), torch.tensor(pairs["actual"])
    assert spearman(predicted, actual) == pytest.approx(result["heldout_curiosity_spearman"], abs=1e-3)
    assert float((predicted - actual).mean()) == pytest.approx(result["heldout_curiosity_bias"], abs=1e-3)
    assert done["links"]["scene"] is None  # this lab runs no 3-D scene

    # An evaluation of that model says how much data the model saw (the dashboard's below-random hint).
    ev = client.post("/api/jobs", json={"kind": "evaluate", "config": {
        "env": "tower2d", "episodes": 3, "budget": 32, "run": job["id"]}}).json()
    evaluated = wait_for(client, ev["id"], {"succeeded", "failed"})
    assert evaluated["status"] == "succeeded", evaluated["error"]
    assert evaluated["result"]["dataset_scenarios"] == TINY_TRAIN["n"]
    assert evaluated["progress"]["stages"] == ["evaluating"] and evaluated["progress"]["unit"] == "episodes"
