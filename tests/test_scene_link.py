"""A "3-D scene" link: read from the websocket handshake (its own query, or the cookie the gateway sets) by the scene
server, and through the real lab, where the scene's gateway turns the link's query into that cookie (viser's page
drops the query string when it connects)."""

from __future__ import annotations

from pathlib import Path

import httpx

from app.scene import SceneServer
from app.scene.drag import scene_envs
from app.scene.server import LINK_COOKIE, link_cookie, link_params
from tests.scenes import connect, notification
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


def test_a_link_opens_its_scene_and_model(scene: SceneServer) -> None:
    # The websocket's own query (viser's page opened with ?websocket=ws://.../?env=...).
    client, session = connect(scene, "env=arm2d&model=default-arm2d")
    with client:
        assert (session._env_name, session._model_id) == ("arm2d", "default-arm2d")
        assert session.recorder.plans[-1].env == "arm2d"
        assert session.panel.env.value == "arm2d"
    # The cookie the gateway sets when it serves the page from SCENE_URL?env=ENV&model=MODEL_ID.
    set_cookie = link_cookie("/?env=tower3d&model=default-tower3d")
    assert set_cookie is not None and "SameSite=Strict" in set_cookie
    client, session = connect(scene, cookie="other=1; " + set_cookie.split(";")[0])
    with client:
        assert (session._env_name, session._model_id) == ("tower3d", "default-tower3d")
    # Unknown names: said, and the defaults shown.
    client, session = connect(scene, "env=mars")
    with client:
        assert session._env_name == scene_envs()[0]
        notification(client, "the link's scene 'mars'", after=0)
    client, session = connect(scene, "env=tower3d&model=no-such-model")
    with client:
        assert (session._env_name, session._model_id) == ("tower3d", "default-tower3d")
        notification(client, "unknown model 'no-such-model'", after=0)


def test_link_params_read_the_handshake() -> None:
    assert link_params("/?env=arm3d&model=job-7", None) == {"env": "arm3d", "model": "job-7"}
    cookie = (link_cookie("/?model=job-9&env=arm2d&x=1") or "").split(";")[0]
    assert link_params("/", f"a=b; {cookie}") == {"env": "arm2d", "model": "job-9"}
    assert link_params("/?env=tower2d", cookie) == {"env": "tower2d"}  # the websocket's own query first
    assert link_params("/", None) == link_params(None, "garbage;;=") == {}
    assert link_params("/?env=" + "x" * 1000, None) == {}
    assert link_cookie("/?x=1") is None


