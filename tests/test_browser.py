"""The dashboard in real Chromium against a real lab server: start a train job from the form, watch it succeed."""

from __future__ import annotations

import io
import math
import re
import time
from collections.abc import Iterator
from typing import Any
from urllib.parse import urljoin, urlsplit

import numpy as np
import pytest
from playwright.sync_api import expect

from tests.browsers import ARTIFACTS, LOOPBACK_HOSTS, Browser, console_errors, requires_chromium
from tests.servers import server

SERVER_START_S = 120.0
"""The server imports torch, mujoco and rerun and starts the rerun viewer: generous on 2 busy cores."""
JOB_TIMEOUT_MS = 240_000
"""A train job of 300 scenarios and 200 steps (plus its curiosity steps and a short evaluation)."""
SCREENSHOT = ARTIFACTS / "dashboard.png"

pytestmark = requires_chromium


@pytest.fixture(scope="module")
def lab_url(tmp_path_factory: pytest.TempPathFactory) -> Iterator[str]:
    """The real server (``mpcu serve``) with the rerun viewer and the 3-D scene on free loopback ports, with a
    fresh data dir."""
    with server(tmp_path_factory.mktemp("lab"), rerun=True, scene=True, start_timeout_s=SERVER_START_S,
                stop_timeout_s=15) as (_, client):
        yield str(client.base_url).rstrip("/")


def test_dashboard_trains_a_job_from_the_form(lab_url: str, browser: Browser) -> None:
    ARTIFACTS.mkdir(exist_ok=True)
    page = browser.context.new_page()
    errors = console_errors(page)

    response = page.goto(f"{lab_url}/")
    assert response is not None and response.status == 200
    expect(page).to_have_title(re.compile("MPCu Lab"))
    expect(page.locator("#job-form")).to_be_visible()
    expect(page.locator("header a[href='/docs']")).to_be_visible()
    expect(page.locator("#f-env option[value='tower2d']")).to_have_count(1)  # scenes come from /api/info
    info = page.request.get(f"{lab_url}/api/info").json()
    expect(page.locator("#f-env option")).to_have_count(len(info["envs"]))
    # The chosen scene's contract, as the server reports it: its action and its rows.
    page.select_option("#f-env", "tower2d")
    expect(page.locator("#f-env-facts")).to_contain_text("action 1 × 2 (fx, fz; N)")
    expect(page.locator("#f-env-facts")).to_contain_text("rows ball, box0, box1, box2")
    expect(page.locator("#f-env-facts")).to_contain_text("in the 3-D scene")
    # An evaluation picks one of the scene's models: the shipped one of a tower; an arm ships none.
    page.select_option("#f-kind", "evaluate")
    expect(page.locator("#f-run option[value='default-tower2d']")).to_have_count(1)
    for name, facts in info["scenes"].items():  # the arms, once registered: shown, but not in the 3-D scene yet
        if facts["interactive"]:
            continue
        page.select_option("#f-env", name)
        expect(page.locator("#f-env-facts")).to_contain_text("not in the 3-D scene yet")
        if facts["shipped_model"]:
            expect(page.locator(f"#f-run option[value='default-{name}']")).to_have_count(1)
        else:
            expect(page.locator("#f-run")).to_contain_text("no model of this scene yet")

    page.select_option("#f-kind", "train")
    page.select_option("#f-env", "tower2d")
    page.fill("#f-n", "300")
    page.fill("#f-steps", "200")
    page.fill("#f-seed", "0")
    with page.expect_response(lambda r: urlsplit(r.url).path == "/api/jobs" and r.request.method == "POST") as posted:
        page.click("#f-submit")
    assert posted.value.status == 201, posted.value.text()
    job_id = posted.value.json()["id"]

    # The new job appears without a reload, with a progress bar fed by its event stream.
    row = page.locator(f"tr[data-job-id='{job_id}']")
    bar = row.locator("[role=progressbar]")
    expect(bar).to_be_visible()
    expect(row).to_have_attribute("data-status", "succeeded", timeout=JOB_TIMEOUT_MS)
    expect(bar).to_have_attribute("aria-valuenow", "100")
    expect(row.locator(".badge.succeeded")).to_be_visible()
    assert int(row.get_attribute("data-events") or "0") >= 1, "no server-sent event reached the page"

    # Every artifact the API lists is a download link on the row, and the links work.
    listed = page.request.get(f"{lab_url}/api/jobs/{job_id}/artifacts").json()["artifacts"]
    links = row.locator("a.artifact")
    expect(links).to_have_count(len(listed))
    assert {a["name"] for a in listed} == set(links.all_text_contents())
    assert "recording.rrd" in {a["name"] for a in listed}
    href = links.first.get_attribute("href")
    assert href is not None
    assert page.request.get(urljoin(lab_url, href)).status == 200

    rerun = row.locator("a.rerun-link")
    expect(rerun).to_have_count(1)
    viewer_url = rerun.get_attribute("href")
    assert viewer_url is not None

    assert not re.search(r"\b(null|undefined|NaN)\b", row.inner_text()), row.inner_text()

    page.screenshot(path=str(SCREENSHOT), full_page=True)
    assert errors == [], errors
    assert browser.blocked == [], f"the dashboard reached off-host: {browser.blocked}"

    # A config the server refuses (422) is shown inline, on the field it names. Last, because Chromium
    # logs the refused request as a console error.
    page.fill("#f-n", "1000000000")
    page.click("#f-submit")
    expect(page.locator("#form-error")).to_contain_text("n")
    expect(page.locator("#field-n")).to_have_class(re.compile(r"\binvalid\b"))
    expect(page.locator("#field-n .field-error")).to_be_visible()
    expect(page.locator("#jobs-body tr")).to_have_count(1)

    # The live rerun web viewer for this job loads from the lab, on loopback.
    viewer = browser.context.new_page()
    viewer_response = viewer.goto(viewer_url, wait_until="domcontentloaded")
    assert viewer_response is not None and viewer_response.status == 200, viewer_url
    expect(viewer.locator("canvas").first).to_be_visible(timeout=30_000)  # the viewer is one wasm canvas

    # The 3-D scene is linked from the header and from the succeeded train job; it opens its websocket.
    info = page.request.get(f"{lab_url}/api/info").json()
    assert info["scene_url"], info
    expect(page.locator("header #scene-link")).to_have_attribute("href", info["scene_url"])
    expect(row.locator("a.scene-link")).to_have_attribute("href", f"{info['scene_url']}?env=tower2d&model={job_id}")
    scene = browser.context.new_page()
    with scene.expect_websocket(timeout=30_000) as socket_info:
        scene_response = scene.goto(info["scene_url"])
    assert scene_response is not None and scene_response.status == 200
    assert urlsplit(socket_info.value.url).hostname in LOOPBACK_HOSTS
    expect(scene.locator("canvas").first).to_be_visible(timeout=30_000)


# ---------------------------------------------------------------------------------------------------------
# The interactive 3-D scene, served in-process so the test can see what the server received
# ---------------------------------------------------------------------------------------------------------



def _project(camera: Any, point: np.ndarray) -> tuple[float, float]:
    """Pixel of a world point in the client's view (viser reports an OpenCV camera: z ahead, y down)."""
    import viser.transforms as vtf

    rotation = vtf.SO3(np.asarray(camera.wxyz)).as_matrix()
    p = rotation.T @ (np.asarray(point, dtype=float) - np.asarray(camera.position))
    focal = (camera.image_height / 2) / math.tan(camera.fov / 2)
    return focal * p[0] / p[2] + camera.image_width / 2, focal * p[1] / p[2] + camera.image_height / 2


def _drawn(png: bytes) -> tuple[float, int, int]:
    """(pixel standard deviation, distinct colours, strongly blue pixels) of a screenshot."""
    from PIL import Image

    rgb = np.asarray(Image.open(io.BytesIO(png)).convert("RGB"), dtype=np.int32)
    blue = int(((rgb[..., 2] > 120) & (rgb[..., 2] > rgb[..., 0] + 60) & (rgb[..., 2] > rgb[..., 1] + 30)).sum())
    return float(rgb.std()), len(np.unique(rgb.reshape(-1, 3), axis=0)), blue


def test_scene_draws_and_takes_a_mouse_drag(scene_server: Any, scene_browser: Browser) -> None:
    ARTIFACTS.mkdir(exist_ok=True)
    page = scene_browser.context.new_page()
    errors = console_errors(page)
    with page.expect_websocket(timeout=30_000) as socket_info:
        response = page.goto(f"http://127.0.0.1:{scene_server.port}/")
    assert response is not None and response.status == 200
    assert urlsplit(socket_info.value.url).port == scene_server.port
    expect(page.locator("canvas").first).to_be_visible(timeout=30_000)

    deadline = time.monotonic() + 60
    while not scene_server.sessions or not next(iter(scene_server.sessions.values())).plans_done:
        assert time.monotonic() < deadline, "the scene never drew its first plan"
        time.sleep(0.1)
    session = next(iter(scene_server.sessions.values()))
    page.wait_for_timeout(2000)  # software WebGL: let a few frames render
    before_png = page.screenshot(path=str(ARTIFACTS / "scene-before-drag.png"))
    spread, colours, blue = _drawn(before_png)
    assert spread > 10 and colours > 200, f"the canvas looks blank (std {spread:.1f}, {colours} colours)"
    assert blue > 200, f"the blue ball is not on screen ({blue} blue pixels)"

    # Grab the gizmo's x handle where it appears on screen and pull it along +x, slightly up.
    plans, dragged_before = session.plans_done, session.recorder.plans[-1].dragged.copy()
    grip = np.asarray(session.drawing.gizmo.position) + np.array([0.1, 0.0, 0.0])
    x, y = _project(session.client.camera, grip)
    page.mouse.move(x, y)
    page.mouse.down()
    for step in (3, 6, 10):  # 120 pixels in three moves: each waits for a software-rendered frame
        page.mouse.move(x + 12 * step, y)
        page.wait_for_timeout(30)
    page.mouse.up()
    deadline = time.monotonic() + 30
    while session.plans_done <= plans:
        assert time.monotonic() < deadline, "the server never planned from the mouse drag"
        time.sleep(0.05)
    dragged = session.recorder.plans[-1].dragged
    assert dragged[0] > dragged_before[0] + 1.0, (dragged_before, dragged)  # the drag reached the server
    np.testing.assert_allclose(session.recorder.plans[-1].iterates[0], dragged, atol=1e-4)  # ascent from it
    page.wait_for_timeout(1000)
    after_png = page.screenshot(path=str(ARTIFACTS / "scene-after-drag.png"))
    assert after_png != before_png
    assert _drawn(after_png)[0] > 10
    assert [e for e in errors if "WebGL" not in e] == [], errors
    assert scene_browser.blocked == [], f"the scene reached off-host: {scene_browser.blocked}"
