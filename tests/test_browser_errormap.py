"""The 3-D scene's error map in real Chromium: tick the box with the mouse, and the panel shows the very map."""

from __future__ import annotations

import base64
import io
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from PIL import Image
from playwright.sync_api import Page, expect

from app.scene import SceneServer
from app.scene.errormap import marks_of, render
from app.scene.session import Session
from tests.browsers import ARTIFACTS, SCENE_VIEWPORT, console_errors, hermetic_browser, requires_chromium

MAP_TIMEOUT_S = 240.0
"""576 MuJoCo scenarios: about 2 s on two idle cores, 30 s when other test runs share them."""
UI_TIMEOUT_MS = 60_000
"""A round trip through the server and a re-render of the page, on two busy cores."""

pytestmark = requires_chromium


@pytest.fixture
def page(tmp_path: Path) -> Iterator[tuple[Page, list[str]]]:
    """A page of Debian's Chromium with a fresh profile; requests off loopback are aborted and listed."""
    with hermetic_browser(tmp_path / "profile", viewport=SCENE_VIEWPORT) as browser:
        browser.context.set_default_timeout(120_000)  # software WebGL on two shared cores
        yield browser.context.new_page(), browser.blocked


def wait_for(condition: Any, timeout_s: float, what: str) -> None:
    deadline = time.monotonic() + timeout_s
    while not condition():
        assert time.monotonic() < deadline, what
        time.sleep(0.1)


def click_checkbox(page: Page, name: str, *, checked: bool) -> None:
    """Scroll the panel to the checkbox, click it with the mouse, and see it take the state ``checked``."""
    box = page.get_by_role("checkbox", name=name)
    box.evaluate("e => e.scrollIntoView({block: 'center'})")
    page.wait_for_timeout(300)
    bounds = box.bounding_box()
    assert bounds is not None
    page.mouse.click(bounds["x"] + bounds["width"] / 2, bounds["y"] + bounds["height"] / 2)
    expect(box).to_be_checked(checked=checked, timeout=UI_TIMEOUT_MS)


def decoded(page: Page, selector: str) -> np.ndarray:
    """The pixels Chromium decoded for an ``<img>``, read back through a canvas, ``[h, w, 3]`` uint8."""
    url = page.locator(selector).evaluate(
        "img => { const c = document.createElement('canvas'); c.width = img.naturalWidth; "
        "c.height = img.naturalHeight; c.getContext('2d').drawImage(img, 0, 0); return c.toDataURL('image/png'); }")
    png = base64.b64decode(str(url).split(",", 1)[1])
    return np.asarray(Image.open(io.BytesIO(png)).convert("RGB"))


def test_the_error_map_draws_in_chromium(scene_server: SceneServer, page: tuple[Page, list[str]]) -> None:
    tab, blocked = page
    errors = console_errors(tab)
    tab.goto(f"http://127.0.0.1:{scene_server.port}/")
    wait_for(lambda: scene_server.sessions and next(iter(scene_server.sessions.values())).plans_done, 120,
             "the scene never drew its first plan")
    session: Session = next(iter(scene_server.sessions.values()))
    view = session.error_maps
    assert view.images_sent == 0
    click_checkbox(tab, "Error map", checked=True)
    wait_for(lambda: view.images_sent >= 1, MAP_TIMEOUT_S, "the map was never drawn")
    result = view.map
    assert result is not None and result.env == "tower2d"
    plan = session.recorder.plans[-1]
    expected = render(result, marks_of(result, plan.pre.action, plan.post.action))
    # The panel's image is the map, pixel for pixel, as Chromium decoded it: both maps, the marks, the colour bar.
    image = "img[src^='blob:']"
    expect(tab.locator(image)).to_have_count(1, timeout=UI_TIMEOUT_MS)
    tab.wait_for_function(f"() => document.querySelector(\"{image}\").naturalWidth === {expected.shape[1]}")
    expect(tab.locator(image)).to_be_visible(timeout=UI_TIMEOUT_MS)
    shown = decoded(tab, image)
    assert shown.shape == expected.shape
    assert np.abs(shown.astype(int) - expected.astype(int)).max() <= 2
    expect(tab.get_by_text(f"Spearman ρ = {result.spearman:.2f}")).to_be_visible(timeout=UI_TIMEOUT_MS)
    expect(tab.get_by_text("angle from +fx toward +fz")).to_be_visible(timeout=UI_TIMEOUT_MS)
    tab.get_by_text("Spearman").first.evaluate("e => e.scrollIntoView({block: 'start'})")
    tab.wait_for_timeout(500)
    ARTIFACTS.mkdir(exist_ok=True)
    tab.screenshot(path=str(ARTIFACTS / "scene-error-map.png"))
    # Unticked with the mouse: gone from the panel.
    click_checkbox(tab, "Error map", checked=False)
    wait_for(lambda: not view.image.visible, 60, "the server never hid the map")
    expect(tab.locator(image)).to_be_hidden(timeout=UI_TIMEOUT_MS)
    assert [e for e in errors if "WebGL" not in e] == [], errors
    assert blocked == [], f"the scene reached off-host: {blocked}"
