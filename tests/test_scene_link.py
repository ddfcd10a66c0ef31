"""A job's "3-D scene" link through the real lab: the scene's gateway turns the link's query into the cookie the
page's websocket carries (viser's page drops the query string when it connects)."""

from __future__ import annotations

from pathlib import Path

import httpx

from app.scene.server import LINK_COOKIE, link_params
from tests.servers import server


def test_the_scene_gateway_sets_the_link_cookie(tmp_path: Path) -> None:
    with server(tmp_path, scene=True, start_timeout_s=120) as (_, client):
        scene_url = client.get("/api/info").json()["scene_url"]
        assert scene_url
        linked = httpx.get(f"{scene_url}?env=arm2d&model=default-arm2d", timeout=30)
        assert linked.status_code == 200 and "<html" in linked.text.lower()
        cookies = [v for k, v in linked.headers.multi_items() if k.lower() == "set-cookie"]
        assert len(cookies) == 1 and cookies[0].startswith(f"{LINK_COOKIE}="), cookies
        assert link_params("/", cookies[0].split(";")[0]) == {"env": "arm2d", "model": "default-arm2d"}
        plain = httpx.get(scene_url, timeout=30)  # no link: no cookie, the scene's defaults
        assert plain.status_code == 200 and "set-cookie" not in {k.lower() for k in plain.headers}
