"""An arm in the 3-D scene, in real Chromium: opened by a scene link, a mouse drag on its end-effector gizmo, the
torque ascent animating as end-effector paths, then both trajectories."""

from __future__ import annotations

import time
import urllib.parse
from typing import Any

import numpy as np
from playwright.sync_api import Page, WebSocket, expect

from app.scene.client import decode_frame
from tests.browsers import ARTIFACTS, Browser, console_errors, requires_chromium
from tests.test_browser import _drawn, _project  # the dashboard's browser tests' helpers

pytestmark = requires_chromium


def _wait(page: Page, condition: Any, timeout_s: float, what: str) -> None:
    """Poll ``condition`` through the page, so Playwright keeps handing over its events meanwhile."""
    deadline = time.monotonic() + timeout_s
    while not condition():
        assert time.monotonic() < deadline, what
        page.wait_for_timeout(50)


def test_an_arm_scene_takes_a_mouse_drag_and_animates_its_iterates(scene_server: Any,
                                                                   scene_browser: Browser) -> None:
    ARTIFACTS.mkdir(exist_ok=True)
    page = scene_browser.context.new_page()
    errors = console_errors(page)
    received: list[dict[str, Any]] = []  # every message the page's websocket received, in order

    def record(socket: WebSocket) -> None:
        def frame(payload: str | bytes) -> None:
            if isinstance(payload, bytes):
                received.extend(decode_frame(payload))

        socket.on("framereceived", frame)

    page.on("websocket", record)
    # A scene link: viser's page connects to the websocket its ?websocket= names, whose query the server reads.
    socket_url = f"ws://127.0.0.1:{scene_server.port}/?env=arm2d&model=default-arm2d"
    response = page.goto(f"http://127.0.0.1:{scene_server.port}/?websocket={urllib.parse.quote(socket_url, safe='')}")
    assert response is not None and response.status == 200
    expect(page.locator("canvas").first).to_be_visible(timeout=30_000)
    _wait(page, lambda: scene_server.sessions and next(iter(scene_server.sessions.values())).plans_done, 60,
          "the scene never drew its first plan")
    session = next(iter(scene_server.sessions.values()))
    assert (session._env_name, session._model_id) == ("arm2d", "default-arm2d")
    # The hint stays above the panel; the legend names the colours.
    expect(page.get_by_text("at the end effector to set the arm's initial push")).to_be_visible()
    expect(page.get_by_text("model's ghost", exact=True)).to_be_attached()
    expect(page.locator(".uplot")).to_have_count(1 + session._probe.env.action_space.dim)  # curiosity + torques
    page.wait_for_timeout(2500)  # software WebGL: let the camera settle and a few frames render
    before_png = page.screenshot(path=str(ARTIFACTS / "scene-arm2d-before-drag.png"))
    spread, colours, _ = _drawn(before_png)
    assert spread > 10 and colours > 200, f"the canvas looks blank (std {spread:.1f}, {colours} colours)"

    # Grab the gizmo's x handle where it appears on screen and pull it along +x (the top view's right).
    frame = session._frame_of
    plans, dragged_before = session.plans_done, session.recorder.plans[-1].dragged.copy()
    assert session.drawing.gizmo is not None
    grip = np.asarray(session.drawing.gizmo.position) + np.array([0.075, 0.0, 0.0])
    x, y = _project(session.client.camera, grip)
    far = _project(session.client.camera, grip + np.array([0.1, 0.0, 0.0]))
    step = (np.asarray(far) - np.asarray((x, y))) / 10  # screen pixels per cm of +x
    page.mouse.move(x, y)
    page.mouse.down()
    for k in (2.5, 5.0, 7.5, 10.0):  # 10 cm in four moves: each waits for a software-rendered frame
        page.mouse.move(x + step[0] * k, y + step[1] * k)
        page.wait_for_timeout(30)
    page.mouse.up()
    _wait(page, lambda: session.plans_done > plans, 30, "the server never planned from the mouse drag")
    record_ = session.recorder.plans[-1]
    assert record_.dragged[0] > dragged_before[0] + 0.5, (dragged_before, record_.dragged)  # pushed along +x
    assert record_.env == "arm2d"
    k_iterates, steps = session.panel.probe_config().iterations, frame.env.action_space.steps
    np.testing.assert_allclose(record_.iterates[:, 0], np.tile(frame.origin, (k_iterates, 1)), atol=1e-4)

    # The browser received the release's ascent one more iterate at a time, then the trajectories. (Playwright hands
    # over a frame only while the test calls it: waits below go through the page.)
    def release_run() -> tuple[list[int], np.ndarray] | None:
        """Path counts of the ``/push/iterates`` messages before the last ``/post/path``, from the last count of 1
        (a plan's first iterate), and the last of them; ``None`` until that plan is the release's."""
        names = [m.get("name") if "props" in m else None for m in received]
        if "/post/path" not in names:
            return None
        shown = len(names) - 1 - names[::-1].index("/post/path")
        drawn = [m for m in received[:shown] if m.get("name") == "/push/iterates" and "props" in m]
        counts = [len(np.asarray(m["props"]["points"])) // (6 * steps) for m in drawn]
        if 1 not in counts:
            return None
        start = len(counts) - 1 - counts[::-1].index(1)
        points = np.asarray(drawn[-1]["props"]["points"], dtype=float).reshape(-1, 2, 3)
        if counts[-1] != k_iterates or not np.allclose(points[:steps, 0], record_.iterates[0, :-1], atol=1e-4):
            return None  # still the plan before the release
        return counts[start:], points

    deadline = time.monotonic() + 30
    while (run := release_run()) is None:
        assert time.monotonic() < deadline, "the release's ascent and trajectories never reached the browser"
        page.wait_for_timeout(100)
    counts, points = run
    assert counts == sorted(counts) and counts[-1] == k_iterates and len(set(counts)) >= 3, counts
    np.testing.assert_allclose(points.reshape(k_iterates, steps, 2, 3)[:, :, 0], record_.iterates[:, :-1], atol=1e-4)

    page.wait_for_timeout(1500)
    after_png = page.screenshot(path=str(ARTIFACTS / "scene-arm2d-after-drag.png"))
    assert after_png != before_png
    assert _drawn(after_png)[0] > 10
    assert [e for e in errors if "WebGL" not in e] == [], errors
    assert scene_browser.blocked == [], f"the scene reached off-host: {scene_browser.blocked}"
