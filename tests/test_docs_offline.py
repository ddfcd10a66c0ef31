"""``/docs`` and ``/redoc`` offline (app/routes/docs.py): real Chromium, a lab with a token, nothing off loopback."""

from __future__ import annotations

import dataclasses
from collections.abc import Iterator
from pathlib import Path
from typing import Any
from urllib.parse import urlsplit

import httpx
import pytest
from playwright.sync_api import Page, expect

from tests.browsers import Browser, console_errors, hermetic_browser, requires_chromium
from tests.servers import server

TOKEN = "docs-Token_7"
RENDER_MS = 60_000
"""Swagger UI and ReDoc parse and lay out the whole spec on the page's first load (a busy 2-core machine)."""

pytestmark = requires_chromium


@dataclasses.dataclass(frozen=True, kw_only=True)
class Lab:
    """A lab server with a token, and its OpenAPI document."""

    url: str
    spec: dict[str, Any]


@pytest.fixture(scope="module")
def lab(tmp_path_factory: pytest.TempPathFactory) -> Iterator[Lab]:
    with server(tmp_path_factory.mktemp("docs-lab"), MPCU_TOKEN=TOKEN) as (_, client):
        assert client.get("/docs").status_code == 401  # the API's rules: the token opens the pages
        spec = client.get("/openapi.json", headers={"Authorization": f"Bearer {TOKEN}"}).json()
        yield Lab(url=str(client.base_url).rstrip("/"), spec=spec)


@dataclasses.dataclass(frozen=True, kw_only=True)
class Tab:
    """A page of a hermetic browser, and the console errors it logged."""

    page: Page
    errors: list[str]
    browser: Browser


@pytest.fixture
def tab(tmp_path: Path) -> Iterator[Tab]:
    """Debian's Chromium at 1280 × 900, fresh profile; every request not to 127.0.0.1 is aborted and recorded."""
    with hermetic_browser(tmp_path / "profile", viewport=(1280, 900), hosts={"127.0.0.1"}) as browser:
        page = browser.context.new_page()
        yield Tab(page=page, errors=console_errors(page), browser=browser)


def operations(spec: dict[str, Any]) -> list[tuple[str, str, dict[str, Any]]]:
    """``(method, path, operation)`` for every operation of an OpenAPI document."""
    methods = {"get", "put", "post", "delete", "patch", "head", "options", "trace"}
    return [(m, path, op) for path, item in spec["paths"].items() for m, op in item.items() if m in methods]


def test_swagger_ui_renders_the_spec_offline(lab: Lab, tab: Tab) -> None:
    page = tab.page
    response = page.goto(f"{lab.url}/docs?token={TOKEN}")  # 303 to /docs with the cookie, as the dashboard
    assert response is not None and response.status == 200 and urlsplit(page.url).query == ""
    post_jobs = page.locator(".opblock.opblock-post .opblock-summary-path[data-path='/api/jobs']")
    expect(post_jobs).to_be_visible(timeout=RENDER_MS)
    expect(page.locator(".opblock")).to_have_count(len(operations(lab.spec)))
    expect(page.locator(".info .title")).to_contain_text(lab.spec["info"]["title"])
    paths = {urlsplit(url).path for url in tab.browser.requested}
    assert {"/static/vendor/swagger-ui/swagger-ui-bundle.js", "/static/vendor/swagger-ui/swagger-ui.css",
            "/openapi.json"} <= paths
    assert tab.browser.blocked == []
    assert tab.errors == []


def test_redoc_renders_the_spec_offline(lab: Lab, tab: Tab) -> None:
    page = tab.page
    response = page.goto(f"{lab.url}/redoc?token={TOKEN}")
    assert response is not None and response.status == 200
    post_jobs = lab.spec["paths"]["/api/jobs"]["post"]
    titles = page.locator("h2:has(a[href*='operation/'])")  # one per operation (tags have their own h2)
    expect(titles.filter(has_text=post_jobs["summary"])).to_be_visible(timeout=RENDER_MS)
    expect(titles).to_have_count(len(operations(lab.spec)))
    # The search index lives in a web worker made from a blob URL: a search finds the operation.
    page.get_by_placeholder("Search...").fill(post_jobs["summary"])
    found = page.locator(f"[data-role='search:results'] li[data-item-id$='operation/{post_jobs['operationId']}']")
    expect(found).to_contain_text(post_jobs["summary"], timeout=RENDER_MS)
    paths = {urlsplit(url).path for url in tab.browser.requested}
    assert {"/static/vendor/redoc/redoc.standalone.js", "/openapi.json"} <= paths
    assert tab.browser.blocked == []
    assert tab.errors == []


def test_vendored_files_are_served(lab: Lab) -> None:
    """Each page names the vendored files, and the lab serves them (no credentials needed, as the dashboard's)."""
    with httpx.Client(base_url=lab.url, headers={"Authorization": f"Bearer {TOKEN}"}) as client:
        for page, asset in (("/docs", "/static/vendor/swagger-ui/swagger-ui-bundle.js"),
                            ("/redoc", "/static/vendor/redoc/redoc.standalone.js")):
            html = client.get(page).text
            assert asset in html and "https://" not in html and "http://" not in html
            assert httpx.get(f"{lab.url}{asset}").status_code == 200
