"""The dashboard's plots, warnings, form and lifecycle in real Chromium against a real lab (``mpcu serve``)."""

from __future__ import annotations

import dataclasses
import json
import re
from collections.abc import Iterator
from pathlib import Path
from typing import Any
from urllib.parse import urlsplit

import httpx
import pytest
from playwright.sync_api import expect

from app.db import JobStore, Status, allowed_actions
from tests.browsers import ARTIFACTS, Browser, console_errors, requires_chromium
from tests.servers import server, wait

TINY = {"steps": 40, "curiosity_steps": 20, "eval_every": 20, "hidden": 32, "batch_size": 64}
"""A train job small enough for two busy cores, with held-out evaluations in both phases."""

pytestmark = requires_chromium


@dataclasses.dataclass(frozen=True, kw_only=True)
class Lab:
    url: str
    client: httpx.Client
    data_dir: Path


@pytest.fixture(scope="module")
def paused_lab(tmp_path_factory: pytest.TempPathFactory) -> Iterator[Lab]:
    """A real lab that queues jobs but starts none: jobs stay in whatever status the test puts them in."""
    data_dir = tmp_path_factory.mktemp("paused-lab")
    with server(data_dir, MPCU_PAUSED="true") as (_, client):
        yield Lab(url=str(client.base_url).rstrip("/"), client=client, data_dir=data_dir)


@pytest.fixture(scope="module")
def lab(tmp_path_factory: pytest.TempPathFactory) -> Iterator[Lab]:
    """A real lab that runs jobs in its worker processes."""
    data_dir = tmp_path_factory.mktemp("lab")
    with server(data_dir) as (_, client):
        yield Lab(url=str(client.base_url).rstrip("/"), client=client, data_dir=data_dir)


def put_job(lab: Lab, status: Status, kind: str = "generate", *, config: dict[str, Any] | None = None,
            result: dict[str, Any] | None = None) -> str:
    """A job taken to ``status`` through the lab's own store (its SQLite file) and its lifecycle transitions."""
    store = JobStore(lab.data_dir / "lab.sqlite3")
    try:
        job = store.create(kind, config or {"env": "tower2d", "n": 8, "seed": 0, "chunk": 2048})
        path = {Status.QUEUED: [], Status.RUNNING: [Status.RUNNING],
                Status.SUCCEEDED: [Status.RUNNING, Status.SUCCEEDED], Status.FAILED: [Status.RUNNING, Status.FAILED],
                Status.CANCELLED: [Status.CANCELLED],
                Status.INTERRUPTED: [Status.RUNNING, Status.INTERRUPTED]}[status]
        for to in path:
            store.transition(job["id"], to, result=result if to is Status.SUCCEEDED else None)
        return str(job["id"])
    finally:
        store.close()


def shown_number(text: str) -> float:
    return float(text.replace("−", "-"))


def test_lifecycle_buttons_are_the_apis_actions_for_every_status(paused_lab: Lab, browser: Browser) -> None:
    ids = {status: put_job(paused_lab, status) for status in Status}
    page = browser.context.new_page()
    errors = console_errors(page)
    page.goto(f"{paused_lab.url}/")
    for status, job_id in ids.items():
        job = paused_lab.client.get(f"/api/jobs/{job_id}").json()
        assert job["actions"] == allowed_actions(status)
        row = page.locator(f"tr[data-job-id='{job_id}']")
        expect(row).to_have_attribute("data-status", status.value)
        buttons = row.locator(".actions button.cancel, .actions button.resume, .actions button.delete")
        expect(buttons).to_have_count(len(job["actions"]))
        assert buttons.all_text_contents() == job["actions"], (status, job["actions"])
        # Only a job a worker may still change (the API's `active`) has a time left to show.
        assert (row.locator(".c-eta").get_attribute("title") == "time left in this phase") is job["active"]
    # The cases the issue saw wrong: an interrupted job offers cancel; a cancelled one never offers resume.
    expect(page.locator(f"tr[data-job-id='{ids[Status.INTERRUPTED]}'] button.cancel")).to_have_count(1)
    expect(page.locator(f"tr[data-job-id='{ids[Status.CANCELLED]}'] button.resume")).to_have_count(0)
    # Cancelling the interrupted job from the page: the server's answer redraws its buttons.
    page.click(f"tr[data-job-id='{ids[Status.INTERRUPTED]}'] button.cancel")
    row = page.locator(f"tr[data-job-id='{ids[Status.INTERRUPTED]}']")
    expect(row).to_have_attribute("data-status", "cancelled")
    expect(row.locator(".actions button")).to_have_text(["delete"])
    assert errors == [], errors
    assert browser.blocked == [], browser.blocked


def test_below_random_warning_with_the_models_data_size(paused_lab: Lab, browser: Browser) -> None:
    info = paused_lab.client.get("/api/info").json()
    reference = info["scenes"]["tower2d"]["shipped_model_scenarios"]
    config = {"env": "tower2d", "planner": "gradient", "episodes": 50, "seed": 0, "budget": None, "horizon": None,
              "run": None}
    figures = {"objective_mean": -2.5, "pre_objective_mean": -3.0, "multi_interaction_rate": 0.04,
               "pre_multi_interaction_rate": 0.1}
    below = put_job(paused_lab, Status.SUCCEEDED, "evaluate", config=config, result={
        "interaction_rate": 0.12, "pre_interaction_rate": 0.30, "dataset_scenarios": 300, **figures})
    above = put_job(paused_lab, Status.SUCCEEDED, "evaluate", config=config, result={
        "interaction_rate": 0.62, "pre_interaction_rate": 0.30, "dataset_scenarios": 300, **figures})
    page = browser.context.new_page()
    errors = console_errors(page)
    page.goto(f"{paused_lab.url}/")
    warning = page.locator(f"tr[data-job-id='{below}'] .below-random")
    expect(warning).to_have_count(1)
    expect(warning).to_contain_text("MPCu interacted 0.12 vs 0.30 before")
    expect(warning).to_contain_text(f"only 300 scenarios; train on more data (≥ {reference}")
    expect(page.locator(f"tr[data-job-id='{above}'] .below-random")).to_have_count(0)
    ARTIFACTS.mkdir(exist_ok=True)
    page.screenshot(path=str(ARTIFACTS / "dashboard-below-random.png"), full_page=True)
    # Pre vs post bars: every figure the result has both ways, with its values.
    bars = page.locator(f"tr[data-job-id='{above}'] .pp")
    expect(bars).to_have_count(3)
    rate = page.locator(f"tr[data-job-id='{above}'] .pp[data-key='interaction_rate']")
    assert [shown_number(t) for t in rate.locator(".pp-value").all_text_contents()] == [0.30, 0.62]
    widths = rate.locator(".pp-bar i").evaluate_all("(bars) => bars.map((b) => b.getBoundingClientRect().width)")
    assert widths[1] > 2 * widths[0] * 0.95  # 0.62 vs 0.30 on one scale
    assert errors == [], errors


def test_train_job_from_the_form_draws_curves_that_survive_a_reload_and_its_calibration(
        lab: Lab, browser: Browser) -> None:
    gen = lab.client.post("/api/jobs", json={"kind": "generate", "config": {"env": "tower2d", "n": 120}}).json()
    wait(lab.client, gen["id"], lambda j: j["status"] == "succeeded")
    page = browser.context.new_page()
    errors = console_errors(page)
    page.goto(f"{lab.url}/")
    page.select_option("#f-kind", "train")
    page.select_option("#f-env", "tower2d")
    # The dataset picker offers the scene's succeeded generate job; a picked dataset needs no scenario count.
    expect(page.locator(f"#f-data option[value='{gen['id']}']")).to_contain_text("120 scenarios")
    page.select_option("#f-data", gen["id"])
    expect(page.locator("#field-n")).to_be_hidden()
    page.fill("#f-steps", str(TINY["steps"]))
    expect(page.locator("#f-curiosity_steps")).to_have_value("100")  # follows the dynamics steps until set
    page.fill("#f-curiosity_steps", str(TINY["curiosity_steps"]))
    page.click("#f-more summary")
    for key in ("eval_every", "hidden", "batch_size"):  # fields from the server's schema, with its defaults
        schema = lab.client.get("/api/info").json()["configs"]["train"]["properties"][key]
        expect(page.locator(f"#f-{key}")).to_have_value(str(schema["default"]))
        page.fill(f"#f-{key}", str(TINY[key]))
    # A text field the core allows a few values of is a select of them (the schema's enum), its default chosen.
    properties = lab.client.get("/api/info").json()["configs"]["train"]["properties"]
    for key in ("model", "curiosity_target", "attention"):
        select = page.locator(f"select#f-{key}")
        assert select.locator("option").evaluate_all("os => os.map((o) => o.value)") == properties[key]["enum"]
        expect(select).to_have_value(properties[key]["default"])
    page.select_option("#f-curiosity_target", "rollout")
    expect(page.locator("#f-estimate")).to_contain_text(re.compile(r"≈ \d+s \(rough: dynamics"))
    with page.expect_response(lambda r: urlsplit(r.url).path == "/api/jobs" and r.request.method == "POST") as posted:
        page.click("#f-submit")
    assert posted.value.status == 201, posted.value.text()
    job_id = posted.value.json()["id"]
    config = posted.value.json()["config"]
    assert config["data"] == gen["id"] and all(config[k] == v for k, v in TINY.items()), config
    assert config["curiosity_target"] == "rollout" and config["model"] == "mlp", config

    row = page.locator(f"tr[data-job-id='{job_id}']")
    expect(row).to_have_attribute("data-status", "succeeded", timeout=240_000)
    # The last phase's own count and unit, not one total over every stage.
    expect(row.locator(".pct")).to_have_text("50/50 episodes · 100%")
    expect(row.locator(".phase")).to_have_text("3/3 evaluating")
    job = lab.client.get(f"/api/jobs/{job_id}").json()
    losses = lab.client.get(f"/api/jobs/{job_id}/artifacts/losses.json").json()["history"]
    want = {phase: len({r["step"] for r in losses if r["phase"] == phase}) for phase in ("dynamics", "curiosity")}
    assert want["dynamics"] > 1 and want["curiosity"] > 1

    def drawn() -> dict[str, Any]:
        page.wait_for_function(
            "(id) => { const p = window.mpcuDashboard.drawnPlots(id).loss;"
            " return p.dynamics && p.curiosity && p.dynamics.steps > 1 && p.curiosity.steps > 1; }",
            arg=job_id, timeout=30_000)
        plots: dict[str, Any] = page.evaluate("(id) => window.mpcuDashboard.drawnPlots(id)", job_id)
        return plots

    before = drawn()
    page.reload()
    after = drawn()  # drawn again from the job's stored loss history, not from a live stream
    assert after["loss"] == before["loss"]
    for phase, steps in want.items():
        chart = after["loss"][phase]
        assert chart["canvas"] and chart["steps"] == steps, (phase, chart)
        loss = next(s for s in chart["series"] if s["label"] == f"{phase}_loss")
        assert loss["points"] == sum(1 for r in losses if r["phase"] == phase and f"{phase}_loss" in r)
    expect(row.locator(".loss-plot canvas")).to_have_count(2)

    # The calibration scatter: every held-out pair drawn, with the job's own Spearman and bias beside it.
    pairs = lab.client.get(f"/api/jobs/{job_id}/artifacts/calibration.json").json()
    row.locator("button.details-toggle").click()
    details = page.locator(f"tr.details[data-details-for='{job_id}']")
    expect(details.locator(".calibration-plot canvas").first).to_be_visible()
    page.wait_for_function("(id) => window.mpcuDashboard.drawnPlots(id).calibration !== null", arg=job_id)
    calibration = page.evaluate("(id) => window.mpcuDashboard.drawnPlots(id).calibration", job_id)
    assert calibration["canvas"]
    assert calibration["points"] == len(pairs["predicted"]) == job["result"]["heldout_scenarios"]
    spearman = shown_number(details.locator(".spearman").inner_text())
    assert spearman == pytest.approx(job["result"]["heldout_curiosity_spearman"], abs=1e-3)
    assert shown_number(details.locator(".bias").inner_text()) == pytest.approx(job["result"]["heldout_curiosity_bias"],
                                                                                abs=1e-3)
    # Pre vs post from the job's own evaluation, and the warning exactly when MPCu fell below its random start.
    result = job["result"]
    expect(row.locator(".pp[data-key='interaction_rate']")).to_have_count(1)
    expect(row.locator(".below-random")).to_have_count(int(result["interaction_rate"] < result["pre_interaction_rate"]))
    ARTIFACTS.mkdir(exist_ok=True)
    page.screenshot(path=str(ARTIFACTS / "dashboard-plots.png"), full_page=True)
    assert errors == [], errors
    assert browser.blocked == [], browser.blocked

    # A value the core refuses, in a field of "More options": the 422 names it and the page marks it. Last:
    # Chromium logs the refused request as a console error.
    page.select_option("#f-data", "")
    page.fill("#f-n", "120")
    page.locator("#f-more").evaluate("(more) => { more.open = true; }")  # closed again by the reload
    page.fill("#f-curiosity_fraction", "0.95")
    with page.expect_response(lambda r: urlsplit(r.url).path == "/api/jobs" and r.request.method == "POST") as bad:
        page.click("#f-submit")
    assert bad.value.status == 422
    assert any(e["loc"][-1] == "curiosity_fraction" for e in json.loads(bad.value.text())["detail"])
    field = page.locator("#job-form .field[data-field='curiosity_fraction']")
    expect(field).to_have_class(re.compile(r"\binvalid\b"))
    expect(field.locator(".field-error")).to_be_visible()
