"""The exploration board in real Chromium against a real lab server: two explore jobs submitted from its form overlay
live (the values the API computes, while they run and after), the A/B picker hides and shows a run, a refused config
is shown on its field."""

from __future__ import annotations

import math
import re
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any
from urllib.parse import urlsplit

import pytest
from playwright.sync_api import Page, expect

from tests.browsers import ARTIFACTS, console_errors, hermetic_browser, requires_chromium
from tests.servers import server

JOB = {"rounds": 4, "per_round": 8, "initial": 30, "steps": 200, "curiosity_steps": 20, "test_n": 30}
"""What the test types into the form (the other fields keep the server's defaults): rounds of about a second on an
idle core, so the board is seen while the jobs run."""
DEADLINE_S = 240.0

pytestmark = requires_chromium


@pytest.fixture(scope="module")
def lab_url(tmp_path_factory: pytest.TempPathFactory) -> Iterator[str]:
    """A real lab (``mpcu serve``) that runs three jobs at once, on a free loopback port."""
    with server(tmp_path_factory.mktemp("explore-board"), start_timeout_s=120, stop_timeout_s=15,
                MPCU_MAX_CONCURRENT_JOBS="3") as (_, client):
        yield str(client.base_url).rstrip("/")


@pytest.fixture
def page(tmp_path: Path) -> Iterator[Page]:
    """Hermetic Chromium at 1440 × 1100 (tests/browsers.py); after the test, nothing it asked for was off-host."""
    with hermetic_browser(tmp_path / "profile", viewport=(1440, 1100)) as browser:
        yield browser.context.new_page()
    assert browser.blocked == [], f"the board reached off-host: {browser.blocked}"


def expected_panels(curves: dict[str, Any]) -> dict[str, dict[str, Any]]:
    """What the board must draw for an API answer: per metric the series labels and the columns (the union of the
    groups' scenario counts; per group its mean, the band's high and low, null where it has no point)."""
    panels = {}
    for metric in (m["key"] for m in curves["metrics"]):
        xs = sorted({x for g in curves["groups"] for x in g["scenarios"]})
        labels, data = [], [xs]
        for g in curves["groups"]:
            at = {x: i for i, x in enumerate(g["scenarios"])}
            labels += [g["label"], f"{g['label']} (95% high)", f"{g['label']} (95% low)"]
            for part in ("mean", "high", "low"):
                data.append([g["metrics"][metric][part][at[x]] if x in at else None for x in xs])
        panels[metric] = {"labels": labels, "data": data}
    return panels


def drawn(page: Page) -> dict[str, dict[str, Any]]:
    snap: dict[str, Any] = page.evaluate("window.mpcuExploreBoard.snapshot()")
    return {m: {"labels": p["labels"], "data": p["data"]} for m, p in snap["panels"].items()}


def curves_of(page: Page, url: str, ids: list[str]) -> dict[str, Any]:
    body: dict[str, Any] = page.request.get(f"{url}/api/explore/curves?jobs={','.join(ids)}").json()
    return body


def status_of(page: Page, url: str, job_id: str) -> str:
    return str(page.request.get(f"{url}/api/jobs/{job_id}").json()["status"])


def submit(page: Page, strategy: str, seed: int, curiosity_target: str = "one-step") -> str:
    page.select_option("#x-strategy", strategy)
    if not page.locator("#explore-form details").evaluate("d => d.open"):
        page.click("#explore-form summary")  # the model, curiosity and test settings are under "More settings"
    page.select_option("#x-curiosity-target", curiosity_target)
    for name, value in {**JOB, "seed": seed}.items():
        page.fill(f"#explore-form [name={name}]", str(value))
    with page.expect_response(lambda r: urlsplit(r.url).path == "/api/explore/jobs"
                              and r.request.method == "POST") as posted:
        page.click("#explore-submit")
    assert posted.value.status == 201, posted.value.text()
    sent = (posted.value.request.post_data_json or {})["config"]
    assert sent["strategy"] == strategy and sent["curiosity_target"] == curiosity_target
    assert sent["model"] == page.locator("#x-model").input_value()
    job = posted.value.json()
    assert job["config"]["curiosity_target"] == curiosity_target
    return str(job["id"])


def wait_until_drawn(page: Page, url: str, ids: list[str], *, groups: int,
                     running: list[str] | None = None) -> dict[str, Any]:
    """Until the board draws exactly what the API answers for ``ids`` (``groups`` groups, each with a point), ask it
    to refresh (what its own timer does every 1.5 s while a job runs: asked here, the API's answer and the board's
    are moments apart) and compare; with ``running``, only while one of those jobs still runs (checked after the
    match). Returns that answer."""
    deadline, last = time.monotonic() + DEADLINE_S, None
    while time.monotonic() < deadline:
        page.evaluate("() => window.mpcuExploreBoard.refresh()")
        curves = curves_of(page, url, ids)
        if len(curves["groups"]) == groups and all(g["scenarios"] for g in curves["groups"]):
            last = (expected_panels(curves), drawn(page))
            if last[0] == last[1] and (not running or "running" in {status_of(page, url, i) for i in running}):
                return curves
        if running and not {"queued", "running"} & {status_of(page, url, i) for i in running}:
            pytest.fail(f"the jobs finished before the board was seen drawing them live: {last}")
        time.sleep(0.2)
    pytest.fail(f"the board never drew the API's curves: {last}")


def test_the_board_overlays_two_running_jobs_and_the_picker_hides_and_shows_one(lab_url: str, page: Page) -> None:
    ARTIFACTS.mkdir(exist_ok=True)
    errors = console_errors(page)
    options = page.request.get(f"{lab_url}/api/explore/options").json()

    assert page.goto(f"{lab_url}/") is not None
    board = page.locator("#explore-board")
    expect(board).to_be_visible()
    # The form's choices and defaults are the server's.
    expect(page.locator("#x-strategy option")).to_have_count(len(options["choices"]["strategy"]))
    expect(page.locator("#x-env option")).to_have_count(len(options["envs"]))
    expect(page.locator("#x-rounds")).to_have_value(str(options["defaults"]["rounds"]))
    expect(page.locator("#x-steps")).to_have_value(str(options["defaults"]["steps"]))
    # Steps a round follow the chosen scene's default (arm2d trains more) until the user sets them.
    assert options["scene_steps"]["arm2d"] != options["scene_steps"]["tower2d"] == options["defaults"]["steps"]
    page.select_option("#x-env", "arm2d")
    expect(page.locator("#x-steps")).to_have_value(str(options["scene_steps"]["arm2d"]))
    page.select_option("#x-env", "tower2d")
    expect(page.locator("#x-steps")).to_have_value(str(options["scene_steps"]["tower2d"]))
    # The model's width and layers follow the chosen model kind (a transformer is narrower) in the same way.
    page.click("#explore-form summary")  # under "More settings"
    page.select_option("#x-model", "transformer")
    for name in ("hidden", "layers"):
        expect(page.locator(f"#x-{name}")).to_have_value(str(options["model_sizes"]["transformer"][name]))
    page.select_option("#x-model", options["defaults"]["model"])
    for name in ("hidden", "layers"):
        expect(page.locator(f"#x-{name}")).to_have_value(str(options["defaults"][name]))
    for name in ("strategy", "model", "curiosity_target", "curiosity_inputs", "joint_places"):  # the core's values
        select = page.locator(f"#explore-form select[name={name}]")
        assert select.locator("option").evaluate_all("os => os.map((o) => o.value)") == options["choices"][name]
        expect(select).to_have_value(options["defaults"][name])

    # Two strategies (mpcu curious about its rollout error), and a second seed of mpcu (its band), run at once.
    first = submit(page, "random", 0)
    second, third = submit(page, "mpcu", 0, "rollout"), submit(page, "mpcu", 1, "rollout")
    page.select_option("#x-env", "arm2d")  # steps the user set stay set
    expect(page.locator("#x-steps")).to_have_value(str(JOB["steps"]))
    page.select_option("#x-env", "tower2d")
    ids = [first, second, third]
    picker = page.locator("#explore-runs")
    expect(picker.locator("li")).to_have_count(3)
    expect(picker.locator(f"li[data-job-id='{first}'] input[type=checkbox]")).to_be_checked()

    # Live, by the board's own polling: both strategies' curves appear while their jobs run.
    page.wait_for_function("""() => {
        const rows = [...document.querySelectorAll("#explore-groups-body tr")];
        return rows.length === 2 && rows.every((r) => r.dataset.active === "true" && r.querySelector("td[data-x]")
          && r.querySelector("td[data-x]").dataset.x !== "");
    }""", timeout=DEADLINE_S * 1000)
    page.screenshot(path=str(ARTIFACTS / "explore-board-live.png"), full_page=True)
    # ... with exactly the API's means and bands, while one of the two still runs.
    live = wait_until_drawn(page, lab_url, ids, groups=2, running=ids[:2])
    assert sorted(g["strategy"] for g in live["groups"]) == ["mpcu", "random"]
    assert "curiosity_target=rollout" in next(g["label"] for g in live["groups"] if g["strategy"] == "mpcu")

    # Finished: the final curves, every round of both.
    deadline = time.monotonic() + DEADLINE_S
    while {status_of(page, lab_url, i) for i in ids} != {"succeeded"}:
        assert time.monotonic() < deadline, [status_of(page, lab_url, i) for i in ids]
        assert not {"failed", "cancelled"} & {status_of(page, lab_url, i) for i in ids}
        time.sleep(0.5)
    final = wait_until_drawn(page, lab_url, ids, groups=2)
    rows = JOB["rounds"] + 1
    assert [len(g["scenarios"]) for g in final["groups"]] == [rows, rows]
    assert final["groups"][0]["scenarios"] == [30 + 8 * r for r in range(rows)]
    for g in final["groups"]:
        row = board.locator(f"#explore-groups-body tr[data-group='{g['key']}']")
        expect(row).to_have_attribute("data-label", g["label"])
        for metric in ("aimed_one_step_pose", "uniform_one_step_pose"):
            cell = row.locator(f"td[data-metric={metric}]")
            assert float(cell.get_attribute("data-mean") or "nan") == g["metrics"][metric]["mean"][-1]
            if g["strategy"] == "mpcu":  # two seeds: a 95% interval, drawn as the band between high and low
                assert g["seeds"] == [0, 1] and g["metrics"][metric]["n"] == [2] * rows
                assert float(cell.get_attribute("data-half") or "nan") == g["metrics"][metric]["half"][-1] > 0
                mean, half = g["metrics"][metric]["mean"][-1], g["metrics"][metric]["half"][-1]
                digits = max(0, 1 - math.floor(math.log10(half)))  # at the half-width's two significant digits
                expect(cell).to_have_text(f"{mean:.{digits}f} ± {half:.{digits}f}")
            else:
                assert g["seeds"] == [0] and cell.get_attribute("data-half") == ""
        expect(row.locator("td[data-x]")).to_have_attribute("data-x", str(g["scenarios"][-1]))
    expect(picker.locator(f"li[data-job-id='{first}'] .run-rounds")).to_have_text(f"{rows}/{rows} rounds")
    expect(picker.locator(".badge.succeeded")).to_have_count(3)
    page.screenshot(path=str(ARTIFACTS / "explore-board.png"), full_page=True)

    # A/B: unticking the random run takes its series off both panels; ticking it brings it back.
    random_label = next(g["label"] for g in final["groups"] if g["strategy"] == "random")
    picker.locator(f"li[data-job-id='{first}'] input[type=checkbox]").uncheck()
    expect(board.locator("#explore-groups-body tr")).to_have_count(1)
    only = drawn(page)
    assert only == expected_panels(curves_of(page, lab_url, [second, third]))
    assert all(random_label not in p["labels"] for p in only.values())
    page.reload()  # the pick survives a reload
    expect(picker.locator(f"li[data-job-id='{first}'] input[type=checkbox]")).not_to_be_checked()
    expect(board.locator("#explore-groups-body tr")).to_have_count(1)
    picker.locator(f"li[data-job-id='{first}'] input[type=checkbox]").check()
    expect(board.locator("#explore-groups-body tr")).to_have_count(2)
    assert drawn(page) == expected_panels(curves_of(page, lab_url, ids))
    assert errors == [], errors

    # A config the server refuses (422) is shown on the field it names, and nothing is queued.
    page.fill("#x-rounds", "0")
    page.click("#explore-submit")
    expect(page.locator("#explore-form-error")).to_contain_text("rounds")
    expect(page.locator("#explore-form .field[data-field=rounds]")).to_have_class(re.compile(r"\binvalid\b"))
    expect(page.locator("#explore-form .field[data-field=rounds] .field-error")).to_contain_text("rounds must be")
    assert len(page.request.get(f"{lab_url}/api/explore/runs").json()["runs"]) == 3
