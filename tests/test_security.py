"""Access to every port of two real labs (app/security.py, app/gateway.py; the rules alone and the gateway against a
toy upstream: tests/test_access_rules.py): uvicorn subprocesses with the 3-D scene and the rerun viewer on free
loopback ports, one with a token, where an unauthenticated client is refused on each port and the token opens each,
and one without, where a foreign ``Host`` is still refused everywhere. Last, real Chromium opens the lab with
``/?token=`` and uses every port.
"""

from __future__ import annotations

import contextlib
import dataclasses
import io
import math
import os
import subprocess
import sys
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any
from urllib.parse import urlsplit

import httpx
import numpy as np
import pytest
import rerun as rr
from websockets.exceptions import InvalidStatus
from websockets.sync.client import connect as ws_connect
from websockets.typing import Origin

from app.http_heads import parse_head
from app.scene.client import SceneClient
from app.security import COOKIE_NAME, AccessPolicy, Decision
from app.viewer import PROXY_READS, GuardedViewer, rerun_cli
from tests.browsers import CHROMIUM, CHROMIUM_ARGS, SCENE_VIEWPORT, THROTTLE_FRAMES, requires_chromium
from tests.servers import exchange, free_port, stop
from tests.support import REPO_ROOT

TOKEN = "s3cret-Token_0"
WRITE = "/rerun.sdk_comms.v1alpha1.MessageProxyService/WriteMessages"
GRPC_WEB = {"Content-Type": "application/grpc-web+proto", "X-Grpc-Web": "1"}
EMPTY_MESSAGE = b"\x00\x00\x00\x00\x00"
"""One gRPC-web frame holding an empty protobuf message."""


# ---------------------------------------------------------------------------------------------------------------
# Two real labs: with a token, and without one on loopback
# ---------------------------------------------------------------------------------------------------------------

@dataclasses.dataclass(frozen=True, kw_only=True)
class LabProcess:
    url: str
    port: int
    viser_port: int
    rerun_web_port: int
    rerun_port: int
    token: str | None
    process: subprocess.Popen[bytes]
    log_path: Path

    @property
    def internal_grpc(self) -> str:
        """Where the lab's own writers stream (loopback only)."""
        return f"rerun+http://127.0.0.1:{self.rerun_port}/proxy"

    def auth(self) -> dict[str, str]:
        return {"Authorization": f"Bearer {self.token}"} if self.token else {}

    def info(self) -> dict[str, Any]:
        info: dict[str, Any] = httpx.get(f"{self.url}/api/info", headers=self.auth(), timeout=10).json()
        return info


def start_lab(root: Path, *, token: str | None) -> LabProcess:
    root.mkdir(parents=True, exist_ok=True)
    port = free_port()
    env = {k: v for k, v in os.environ.items() if not k.startswith("MPCU_")}
    env.update({"MPCU_DATA_DIR": str(root / "data"), "MPCU_PORT": str(port), "MPCU_PAUSED": "true",
                "MPCU_VISER_PORT": str(free_port()), "MPCU_RERUN_PORT": str(free_port()),
                "MPCU_RERUN_WEB_PORT": str(free_port()), "OMP_NUM_THREADS": "1"})
    if token:
        env["MPCU_TOKEN"] = token
    log_path = root / "server.log"
    with log_path.open("wb") as log:
        process = subprocess.Popen([sys.executable, "-m", "uvicorn", "app.main:app", "--host", "127.0.0.1",
                                    "--port", str(port)], cwd=REPO_ROOT, env=env, stdout=log,
                                   stderr=subprocess.STDOUT)
    return LabProcess(url=f"http://127.0.0.1:{port}", port=port, viser_port=int(env["MPCU_VISER_PORT"]),
                      rerun_web_port=int(env["MPCU_RERUN_WEB_PORT"]), rerun_port=int(env["MPCU_RERUN_PORT"]),
                      token=token, process=process, log_path=log_path)


def wait_ready(lab: LabProcess, timeout_s: float = 120.0) -> None:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        assert lab.process.poll() is None, lab.log_path.read_text(errors="replace")[-4000:]
        with contextlib.suppress(httpx.TransportError):
            if httpx.get(f"{lab.url}/healthz", timeout=2).status_code == 200:
                info = lab.info()
                assert info["scene_url"] and info["rerun_web_url"], (info, lab.log_path.read_text()[-4000:])
                return
        time.sleep(0.2)
    pytest.fail(f"lab not ready:\n{lab.log_path.read_text(errors='replace')[-4000:]}")


def stop_lab(lab: LabProcess) -> None:
    if lab.process.poll() is None:
        lab.process.terminate()
        try:
            lab.process.wait(timeout=15)
        except subprocess.TimeoutExpired:
            lab.process.kill()
            lab.process.wait(timeout=15)


@pytest.fixture(scope="module")
def labs(tmp_path_factory: pytest.TempPathFactory) -> Iterator[tuple[LabProcess, LabProcess]]:
    """``(with_token, without_token)``: both start at once (their start-up is mostly imports)."""
    root = tmp_path_factory.mktemp("labs")
    started = [start_lab(root / "token", token=TOKEN), start_lab(root / "open", token=None)]
    try:
        for lab in started:
            wait_ready(lab)
        yield started[0], started[1]
    finally:
        for lab in started:
            stop_lab(lab)


@pytest.fixture(scope="module")
def token_lab(labs: tuple[LabProcess, LabProcess]) -> LabProcess:
    return labs[0]


@pytest.fixture(scope="module")
def open_lab(labs: tuple[LabProcess, LabProcess]) -> LabProcess:
    return labs[1]


def cookie_of(lab: LabProcess) -> str:
    """The cookie a browser gets for ``/?token=`` (the redirect's ``Set-Cookie``, up to its attributes)."""
    moved = httpx.get(f"{lab.url}/?token={lab.token}", timeout=10)
    assert moved.status_code == 303 and moved.headers["location"] == "/", moved.headers
    return moved.headers["set-cookie"].split(";")[0]


def test_unauthenticated_clients_are_refused_on_every_port(token_lab: LabProcess) -> None:
    api = token_lab.url
    for path in ("/api/jobs", "/api/info", "/api/models", "/api/jobs/20260101-000000-abcdef/artifacts",
                 "/api/jobs/20260101-000000-abcdef/artifacts/model.pt", "/api/jobs/20260101-000000-abcdef/events",
                 "/docs", "/openapi.json"):
        assert httpx.get(api + path, timeout=10).status_code == 401, path
    assert httpx.post(f"{api}/api/jobs", json={"kind": "generate", "config": {}}, timeout=10).status_code == 401
    health = httpx.get(f"{api}/healthz", timeout=10)
    assert health.status_code == 200 and TOKEN not in health.text
    assert httpx.get(f"{api}/", timeout=10).status_code == 200  # the page loads; its API calls need the token
    assert httpx.get(f"{api}/static/app.js", timeout=10).status_code == 200

    scene = f"127.0.0.1:{token_lab.viser_port}"
    assert httpx.get(f"http://{scene}/", timeout=10).status_code == 401
    with pytest.raises(InvalidStatus) as refused:
        ws_connect(f"ws://{scene}/", open_timeout=10).close()
    assert refused.value.response.status_code == 401
    with pytest.raises(InvalidStatus):
        ws_connect(f"ws://{scene}/?token=wrong", open_timeout=10).close()

    web = f"http://127.0.0.1:{token_lab.rerun_web_port}"
    assert httpx.get(f"{web}/", timeout=10).status_code == 401
    assert httpx.get(f"{web}/re_viewer_bg.wasm", timeout=10).status_code == 401
    read = "/rerun.sdk_comms.v1alpha1.MessageProxyService/ReadMessages"
    assert read in PROXY_READS
    assert httpx.post(web + read, content=EMPTY_MESSAGE, headers=GRPC_WEB, timeout=10).status_code == 401


def test_the_token_opens_every_port(token_lab: LabProcess) -> None:
    cookie = cookie_of(token_lab)
    assert cookie.startswith(f"{COOKIE_NAME}=") and TOKEN not in cookie
    for headers in (token_lab.auth(), {"Cookie": cookie}):
        assert httpx.get(f"{token_lab.url}/api/jobs", headers=headers, timeout=10).status_code == 200
        assert httpx.get(f"{token_lab.url}/docs", headers=headers, timeout=10).status_code == 200
    info = token_lab.info()
    assert urlsplit(info["scene_url"]).port == token_lab.viser_port
    assert info["rerun_web_url"] == (f"http://127.0.0.1:{token_lab.rerun_web_port}/?url=rerun%2Bhttp%3A%2F%2F"
                                     f"127.0.0.1%3A{token_lab.rerun_web_port}%2Fproxy")  # stream on the same port

    # The scene: the page, and viser's websocket with the cookie (a browser's way) or ?token= (a script's).
    scene = f"127.0.0.1:{token_lab.viser_port}"
    page = httpx.get(f"http://{scene}/", headers={"Cookie": cookie}, timeout=30)
    assert page.status_code == 200 and "<html" in page.text.lower()
    moved = httpx.get(f"http://{scene}/?token={TOKEN}", timeout=10)
    assert moved.status_code == 303 and moved.headers["set-cookie"].split(";")[0] == cookie
    with SceneClient(f"ws://{scene}/", additional_headers={"Cookie": cookie}, timeout_s=30) as client:
        client.wait_for(lambda m: m.name is not None and "props" in m.body, timeout_s=60)  # the scene arrives
    ws_connect(f"ws://{scene}/?token={TOKEN}", open_timeout=10).close()

    # The viewer: its page and files, and the stream's read method.
    web = f"http://127.0.0.1:{token_lab.rerun_web_port}"
    assert httpx.get(info["rerun_web_url"], headers={"Cookie": cookie}, timeout=10).status_code == 200
    assert httpx.get(f"{web}/re_viewer.js", headers=token_lab.auth(), timeout=10).status_code == 200
    read = "/rerun.sdk_comms.v1alpha1.MessageProxyService/ReadMessages"
    with httpx.stream("POST", web + read, content=EMPTY_MESSAGE, headers={**GRPC_WEB, "Cookie": cookie},
                      timeout=10) as stream:
        assert stream.status_code == 200 and stream.headers["content-type"].startswith("application/grpc-web")
    # Even with the token, nothing outside the machine writes into the live stream.
    assert httpx.post(web + WRITE, content=EMPTY_MESSAGE, headers={**GRPC_WEB, "Cookie": cookie},
                      timeout=10).status_code == 403
    assert TOKEN not in token_lab.log_path.read_text(errors="replace")  # not even in the access log


def test_guarded_viewer_picks_its_loopback_ports(tmp_path: Path) -> None:
    policy = AccessPolicy(TOKEN, ["127.0.0.1"])
    with GuardedViewer(policy, port=free_port(), grpc_port=0, log_path=tmp_path / "viewer.log") as viewer:
        internal = urlsplit(viewer.grpc_url)
        assert internal.hostname == "127.0.0.1" and internal.port not in (None, 0, viewer.port)
        assert viewer.running and viewer.gateway is not None
        write = parse_head(f"POST {WRITE} HTTP/1.1\r\nHost: x\r\n\r\n".encode())
        assert write is not None
        refused = viewer.gateway.route(write)
        assert isinstance(refused, Decision) and refused.status == 403
    assert not viewer.running


def downloaded(grpc_url: str, folder: Path, *, until: str, timeout_s: float = 20.0) -> str:
    """``rerun rrd print`` of what the proxy at ``grpc_url`` serves to a late reader, once ``until`` is in it."""
    reader = subprocess.Popen([str(rerun_cli()), "download", "--output-dir", str(folder), grpc_url],
                              stdin=subprocess.DEVNULL, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL,
                              env={**os.environ, "CI": "1"})
    listing = ""
    try:
        deadline = time.monotonic() + timeout_s
        while until not in listing and time.monotonic() < deadline:
            time.sleep(0.3)
            listing = ""
            for part in folder.glob("*.rrd"):
                printed = subprocess.run([str(rerun_cli()), "rrd", "print", "--continue-on-error=true", str(part)],
                                         capture_output=True, text=True, timeout=30)
                listing += printed.stdout + printed.stderr
    finally:
        stop(reader)
    return listing


def test_a_grpc_write_from_outside_never_lands(token_lab: LabProcess, tmp_path: Path) -> None:
    # The rerun SDK speaks HTTP/2 gRPC; the public port speaks only checked HTTP/1.1 and refuses it.
    intruder = rr.RecordingStream("intruder", recording_id="intruder")
    intruder.set_sinks(rr.GrpcSink(f"rerun+http://127.0.0.1:{token_lab.rerun_web_port}/proxy"))
    intruder.log("intruder/secret", rr.Scalars(1.0))
    with contextlib.suppress(RuntimeError):  # "gRPC connection severed ... h2 protocol error": refused
        intruder.flush(timeout_sec=3.0)
    with contextlib.suppress(RuntimeError):
        intruder.disconnect()
    # The lab's own writers stream to the loopback port: that one lands, and is all that landed.
    marker = rr.RecordingStream("marker", recording_id="marker")
    marker.set_sinks(rr.GrpcSink(token_lab.internal_grpc))
    marker.log("marker/written_inside", rr.Scalars(2.0))
    marker.flush(timeout_sec=10.0)
    listing = downloaded(token_lab.internal_grpc, tmp_path, until="/marker/written_inside")
    assert "/marker/written_inside" in listing, listing[-2000:]
    assert "intruder" not in listing, listing[-2000:]
    marker.disconnect()


def test_foreign_host_names_are_refused_on_every_port(open_lab: LabProcess, token_lab: LabProcess) -> None:
    for lab in (open_lab, token_lab):
        evil = {"Host": "evil.example", **lab.auth()}
        api = lab.url
        assert httpx.get(f"{api}/api/jobs", headers=lab.auth(), timeout=10).status_code == 200
        assert httpx.get(f"{api}/api/jobs", headers=evil, timeout=10).status_code == 403
        assert httpx.post(f"{api}/api/jobs", json={"kind": "generate", "config": {}}, headers=evil,
                          timeout=10).status_code == 403
        assert httpx.get(f"{api}/healthz", headers=evil, timeout=10).status_code == 200  # probes name any address
        for port in (lab.viser_port, lab.rerun_web_port):
            assert httpx.get(f"http://127.0.0.1:{port}/", headers=evil, timeout=10).status_code == 403
            assert httpx.get(f"http://localhost:{port}/", headers=lab.auth(), timeout=30).status_code == 200
        upgrade = ("GET / HTTP/1.1\r\nHost: evil.example\r\nUpgrade: websocket\r\nConnection: Upgrade\r\n"
                   "Sec-WebSocket-Key: dGhlIHNhbXBsZSBub25jZQ==\r\nSec-WebSocket-Version: 13\r\n\r\n")
        assert exchange(lab.viser_port, upgrade.encode()).startswith(b"HTTP/1.1 403")


def test_tokenless_lab_refuses_cross_site_writes_and_websockets(open_lab: LabProcess) -> None:
    job = {"kind": "generate", "config": {"env": "tower2d", "n": 8}}
    evil = {"Origin": "http://evil.example"}
    assert httpx.post(f"{open_lab.url}/api/jobs", json=job, headers=evil, timeout=10).status_code == 403
    same = {"Origin": open_lab.url}
    assert httpx.post(f"{open_lab.url}/api/jobs", json=job, headers=same, timeout=10).status_code == 201
    with pytest.raises(InvalidStatus) as refused:
        ws_connect(f"ws://127.0.0.1:{open_lab.viser_port}/", origin=Origin("http://evil.example"),
                   open_timeout=10).close()
    assert refused.value.response.status_code == 403
    with SceneClient(f"ws://127.0.0.1:{open_lab.viser_port}/", timeout_s=30) as client:  # no token needed
        client.wait_for(lambda m: m.name is not None and "props" in m.body, timeout_s=60)


# ---------------------------------------------------------------------------------------------------------------
# Real Chromium: /?token= once, then the dashboard, the live viewer and the scene work; without it nothing does
# ---------------------------------------------------------------------------------------------------------------

MAGENTA = (255, 0, 255)


def magenta_pixels(png: bytes) -> int:
    from PIL import Image

    rgb = np.asarray(Image.open(io.BytesIO(png)).convert("RGB"), dtype=np.int32)
    return int(((rgb[..., 0] > 180) & (rgb[..., 2] > 180) & (rgb[..., 1] < 90)).sum())


@requires_chromium
def test_chromium_uses_every_port_after_opening_the_token_link(token_lab: LabProcess, tmp_path: Path) -> None:
    from playwright.sync_api import Response, Route, expect, sync_playwright

    # Live data for the viewer, written where the lab's own writers write; a magenta curve to look for.
    stream = rr.RecordingStream("security-test", recording_id="through-the-gateway")
    stream.set_sinks(rr.GrpcSink(token_lab.internal_grpc))
    stream.log("curve", rr.SeriesLines(colors=[MAGENTA], widths=4.0), static=True)
    for step in range(100):
        stream.set_time("step", sequence=step)
        stream.log("curve", rr.Scalars(math.sin(step / 8)))
    stream.flush(timeout_sec=10.0)

    blocked: list[str] = []

    def only_loopback(route: Route) -> None:
        if urlsplit(route.request.url).hostname == "127.0.0.1":
            route.continue_()
        else:  # the rerun viewer asks for fonts and telemetry off-host: hermetic, never reached
            blocked.append(route.request.url)
            route.abort()

    with sync_playwright() as playwright:
        context = playwright.chromium.launch_persistent_context(
            str(tmp_path / "profile"), executable_path=str(CHROMIUM), headless=True, args=CHROMIUM_ARGS,
            viewport={"width": SCENE_VIEWPORT[0], "height": SCENE_VIEWPORT[1]})
        try:
            context.route("**/*", only_loopback)
            context.add_init_script(THROTTLE_FRAMES)
            page = context.new_page()
            statuses: dict[str, int] = {}  # of GET requests, by path
            page.on("response", lambda r: statuses.__setitem__(urlsplit(r.url).path, r.status)
                    if r.request.method == "GET" else None)
            response = page.goto(f"{token_lab.url}/?token={TOKEN}")
            assert response is not None and response.status == 200
            assert page.url == f"{token_lab.url}/"  # the token left the address bar
            (cookie,) = [c for c in context.cookies() if c["name"] == COOKIE_NAME]
            assert cookie["httpOnly"] and cookie["sameSite"] == "Strict"
            expect(page.locator("#f-env option[value='tower2d']")).to_have_count(1)  # /api/info with the cookie
            page.select_option("#f-kind", "generate")
            page.fill("#f-n", "50")
            with page.expect_response(lambda r: urlsplit(r.url).path == "/api/jobs"
                                      and r.request.method == "POST") as posted:
                page.click("#f-submit")
            assert posted.value.status == 201, posted.value.text()  # a write with the cookie, same origin
            job_id = posted.value.json()["id"]
            expect(page.locator(f"tr[data-job-id='{job_id}']")).to_have_attribute("data-status", "queued")
            events = f"/api/jobs/{job_id}/events"
            deadline = time.monotonic() + 15
            while events not in statuses and time.monotonic() < deadline:
                page.wait_for_timeout(100)
            assert statuses.get(events) == 200, statuses  # EventSource carries the cookie
            assert statuses.get("/api/jobs") == 200 and page.locator("#notice").is_hidden()

            info = page.request.get(f"{token_lab.url}/api/info").json()
            viewer = context.new_page()
            reads: list[Response] = []
            viewer.on("response", lambda r: reads.append(r) if urlsplit(r.url).path in PROXY_READS else None)
            opened = viewer.goto(info["rerun_web_url"], wait_until="domcontentloaded")
            assert opened is not None and opened.status == 200
            deadline = time.monotonic() + 60
            shown = 0
            while time.monotonic() < deadline:
                viewer.wait_for_timeout(1000)
                shown = magenta_pixels(viewer.screenshot())
                if reads and shown > 200:
                    break
            assert reads and all(r.status == 200 for r in reads), [(r.url, r.status) for r in reads]
            assert urlsplit(reads[0].url).port == token_lab.rerun_web_port  # the stream came through the gateway
            assert shown > 200, f"the live curve is not on screen ({shown} magenta pixels)"
            (REPO_ROOT / "test-artifacts").mkdir(exist_ok=True)
            viewer.screenshot(path=str(REPO_ROOT / "test-artifacts" / "viewer-through-gateway.png"))

            scene = context.new_page()
            with scene.expect_websocket(timeout=30_000) as socket_info:
                scene_response = scene.goto(info["scene_url"])
            assert scene_response is not None and scene_response.status == 200
            socket_info.value.wait_for_event("framereceived", timeout=30_000)  # viser's scene over the websocket
        finally:
            context.close()

        # A browser without the cookie gets nothing but refusals (and the dashboard's page itself).
        fresh = playwright.chromium.launch_persistent_context(
            str(tmp_path / "fresh"), executable_path=str(CHROMIUM), headless=True, args=CHROMIUM_ARGS)
        try:
            fresh.route("**/*", only_loopback)
            other = fresh.new_page()
            for url in (info["scene_url"], info["rerun_web_url"], f"{token_lab.url}/api/jobs"):
                refused = other.goto(url)
                assert refused is not None and refused.status == 401, url
            other.goto(f"{token_lab.url}/")
            expect(other.locator("#notice")).to_contain_text("token")
        finally:
            fresh.close()
    stream.disconnect()
