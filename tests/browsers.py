"""Real Chromium for the browser tests: Debian's build, a fresh profile, nothing reached off loopback (hermetic).

Playwright is imported when a browser starts, so importing this module (tests/conftest.py does) needs none.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Collection, Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import TYPE_CHECKING
from urllib.parse import urlsplit

import pytest

from tests.support import REPO_ROOT

if TYPE_CHECKING:
    from playwright.sync_api import BrowserContext, ConsoleMessage, Page, Route

CHROMIUM = Path("/usr/bin/chromium")
"""Debian's Chromium (``apt-get install chromium``); the tests never download a browser."""
CHROMIUM_ARGS = [
    "--headless", "--no-sandbox", "--disable-gpu", "--disable-background-networking",
    "--disable-component-update", "--no-first-run",
]
LOOPBACK_HOSTS = frozenset({"127.0.0.1", "localhost"})
FRAME_INTERVAL_MS = 100
"""Every page draws at most one animation frame per this many ms (10 per second, not the display's 60): software WebGL
draws each frame on the CPU, and at 60 a 3-D view kept Chromium's main thread busy enough that a click waited 19 s
for it on two shared cores. What is drawn is unchanged, only how often (``requestAnimationFrame``, init script)."""
THROTTLE_FRAMES = f"""(() => {{
  const raf = window.requestAnimationFrame.bind(window), caf = window.cancelAnimationFrame.bind(window);
  const pending = new Map();
  let last = 0, next = 1;
  window.requestAnimationFrame = (callback) => {{
    const id = next++, wait = Math.max(0, last + {FRAME_INTERVAL_MS} - performance.now());
    const timer = setTimeout(() => pending.set(id, {{frame: raf((t) => {{
      pending.delete(id);
      last = performance.now();
      callback(t);
    }})}}), wait);
    pending.set(id, {{timer}});
    return id;
  }};
  window.cancelAnimationFrame = (id) => {{
    const p = pending.get(id);
    if (p === undefined) return;
    if (p.timer !== undefined) clearTimeout(p.timer);
    if (p.frame !== undefined) caf(p.frame);
    pending.delete(id);
  }};
}})();"""
SCENE_VIEWPORT = (960, 640)
"""The page size of a test of a 3-D view (viser's scene, rerun's viewer): software WebGL draws every pixel on the CPU,
and such a test needs the drawing, not its size. Measured: the arm scene's test took 65 s at 1440 x 900 and 38 s
at this; the tower's, 41 s and 21 s."""
ARTIFACTS = REPO_ROOT / "test-artifacts"
"""Screenshots the browser tests keep (git-ignored; CI can collect the folder)."""

requires_chromium = pytest.mark.chromium
"""The mark of a test that drives Chromium: tests/conftest.py skips it where :data:`CHROMIUM` is missing and runs the
tests of its file one after another with every other Chromium test (software WebGL takes a core each)."""


def chromium_missing() -> str | None:
    """Why a Chromium test cannot run here (:data:`CHROMIUM` missing), or ``None``."""
    return None if CHROMIUM.exists() else f"{CHROMIUM} missing (apt-get install chromium)"


@dataclasses.dataclass(frozen=True, kw_only=True)
class Browser:
    """A Chromium context that only reaches loopback, and the requests it saw."""

    context: BrowserContext
    blocked: list[str]
    """The requests that would have left loopback (aborted)."""
    requested: list[str]
    """Every URL the context asked for (loopback or not)."""


@contextmanager
def hermetic_browser(profile_dir: Path, *, viewport: tuple[int, int] = (1440, 900),
                     hosts: Collection[str] = LOOPBACK_HOSTS) -> Iterator[Browser]:
    """Debian's Chromium, headless, with a fresh profile in ``profile_dir`` and a ``viewport`` of (width, height);
    every request of the context (its pages, their workers, any popup) to a host not in ``hosts`` is aborted."""
    from playwright.sync_api import sync_playwright

    requested: list[str] = []
    blocked: list[str] = []

    def only_loopback(route: Route) -> None:
        requested.append(route.request.url)
        if urlsplit(route.request.url).hostname in hosts:
            route.continue_()
        else:
            blocked.append(route.request.url)
            route.abort()

    with sync_playwright() as playwright:
        width, height = viewport
        context = playwright.chromium.launch_persistent_context(
            str(profile_dir), executable_path=str(CHROMIUM), headless=True, args=CHROMIUM_ARGS,
            viewport={"width": width, "height": height})
        try:
            context.route("**/*", only_loopback)
            context.add_init_script(THROTTLE_FRAMES)
            yield Browser(context=context, blocked=blocked, requested=requested)
        finally:
            context.close()


def console_errors(page: Page) -> list[str]:
    """A list that fills with the page's console errors and uncaught exceptions."""
    errors: list[str] = []

    def on_console(message: ConsoleMessage) -> None:
        if message.type == "error":
            errors.append(f"console: {message.text} ({message.location.get('url', '')})")

    page.on("console", on_console)
    page.on("pageerror", lambda error: errors.append(f"pageerror: {error}"))
    return errors
