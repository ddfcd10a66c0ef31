"""Each train job's rerun link in real Chromium: the web viewer opens that job's own recording, through the lab's
guarded viewer port, with the lab's token as its cookie (a real lab server, real train jobs, offline)."""

from __future__ import annotations

import dataclasses
import io
import time
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any
from urllib.parse import parse_qs, urlsplit

import httpx
import numpy as np
import pytest

from app import palette
from app.security import COOKIE_NAME
from tests.browsers import ARTIFACTS, SCENE_VIEWPORT, hermetic_browser, requires_chromium
from tests.servers import free_port, server, wait

TOKEN = "rerun-link-test-token"
JOB = {"env": "tower2d", "n": 80, "steps": 30, "curiosity_steps": 20, "eval_every": 15, "hidden": 32,
       "batch_size": 64}

pytestmark = requires_chromium


@dataclasses.dataclass(frozen=True, kw_only=True)
class Lab:
    """A lab server (``mpcu serve``) with a token and the rerun viewer, on free loopback ports."""

    url: str
    viewer_port: int
    jobs_dir: Path


@pytest.fixture(scope="module")
def lab(tmp_path_factory: pytest.TempPathFactory) -> Iterator[tuple[Lab, dict[str, Any], list[dict[str, Any]]]]:
    """The lab, its info, and two finished tiny train jobs (the second one's link while it waited in the queue
    as ``queued_link``)."""
    data_dir, viewer_port = tmp_path_factory.mktemp("lab"), free_port()
    with server(data_dir, rerun=True, start_timeout_s=120, stop_timeout_s=15, MPCU_TOKEN=TOKEN,
                MPCU_RERUN_WEB_PORT=str(viewer_port)) as (_, client):
        client.headers["Authorization"] = f"Bearer {TOKEN}"
        info: dict[str, Any] = client.get("/api/info").json()
        assert info["rerun_web_url"], info
        posted = [client.post("/api/jobs", json={"kind": "train", "config": {**JOB, "seed": seed}}).json()
                  for seed in (0, 1)]
        jobs = []
        for job in posted:
            done = wait(client, job["id"], lambda j: j["status"] in ("succeeded", "failed", "cancelled"), timeout=240)
            assert done["status"] == "succeeded", done
            jobs.append({**done, "queued_link": job["links"]["rerun"]})
        yield Lab(url=str(client.base_url).rstrip("/"), viewer_port=viewer_port, jobs_dir=data_dir / "jobs"), info, jobs


def recording_of(link: str) -> str:
    """The ``.rrd`` URL a viewer link tells the viewer to open."""
    (url,) = parse_qs(urlsplit(link).query)["url"]
    return url


def test_each_finished_job_links_to_its_own_recording_behind_the_token(
    lab: tuple[Lab, dict[str, Any], list[dict[str, Any]]],
) -> None:
    server, info, jobs = lab
    for job in jobs:
        assert job["queued_link"] == info["rerun_web_url"]  # queued or running: the live stream
        link = job["links"]["rerun"]
        assert link != info["rerun_web_url"]
        parts = urlsplit(link)
        assert (parts.hostname, parts.port) == ("127.0.0.1", server.viewer_port)
        rrd = recording_of(link)
        file = f"http://127.0.0.1:{server.viewer_port}/recordings/{job['id']}.rrd"  # same origin as the viewer
        assert rrd.startswith(f"{file}?key=")
        written = (server.jobs_dir / job["id"] / "recording.rrd").read_bytes()
        # The viewer fetches files without cookies: the signed URL opens this one file, and nothing else does
        # without the lab's token.
        signed = httpx.get(rrd, timeout=30)
        assert signed.status_code == 200 and signed.content == written
        assert httpx.get(file, timeout=10).status_code == 401
        assert httpx.get(f"{file}?key={'0' * 32}", timeout=10).status_code == 401
        assert httpx.head(rrd, timeout=10).status_code == 200 and httpx.post(rrd, timeout=10).status_code == 401
        bearer = httpx.get(file, headers={"Authorization": f"Bearer {TOKEN}"}, timeout=30)
        assert bearer.status_code == 200 and bearer.content == written
    first, second = (recording_of(job["links"]["rerun"]) for job in jobs)
    assert first != second
    swapped = first.replace(jobs[0]["id"], jobs[1]["id"])  # one job's key does not open another's file
    assert httpx.get(swapped, timeout=10).status_code == 401
    missing = f"http://127.0.0.1:{server.viewer_port}/recordings/20000101-000000-abcdef.rrd"
    assert httpx.get(missing, headers={"Authorization": f"Bearer {TOKEN}"}, timeout=10).status_code == 404
    traversal = f"http://127.0.0.1:{server.viewer_port}/recordings/..%2Flab.sqlite3"
    assert httpx.get(traversal, headers={"Authorization": f"Bearer {TOKEN}"}, timeout=10).status_code == 404


def ghost_pixels(png: bytes) -> int:
    """Magenta pixels (the model's ghost, :data:`app.palette.GHOST_RGB`, as the viewer shades it) in the 3-D view of
    the default layout: the right-hand column's upper half (the plots on the left have colours of their own)."""
    from PIL import Image

    image = np.asarray(Image.open(io.BytesIO(png)).convert("RGB"), dtype=np.int32)
    height, width = image.shape[:2]
    view = image[int(0.1 * height) : int(0.5 * height), int(0.42 * width) :]
    red, green, blue = view[..., 0], view[..., 1], view[..., 2]
    assert palette.GHOST_RGB[0] - palette.GHOST_RGB[1] > 50 and palette.GHOST_RGB[2] - palette.GHOST_RGB[1] > 50
    return int(((red - green > 50) & (blue - green > 50)).sum())


def recordings_into(fetched: list[Any]) -> Callable[[Any], None]:
    """A ``response`` handler keeping the page's responses for job recordings in ``fetched``."""

    def keep(response: Any) -> None:
        if "/recordings/" in response.url:
            fetched.append(response)

    return keep


def test_chromium_opens_the_viewer_on_that_jobs_recording(
    lab: tuple[Lab, dict[str, Any], list[dict[str, Any]]], tmp_path: Path,
) -> None:
    from playwright.sync_api import Response

    server, _, jobs = lab
    # The viewer asks for fonts off-host: hermetic, never reached.
    with hermetic_browser(tmp_path / "profile", viewport=SCENE_VIEWPORT, hosts={"127.0.0.1"}) as browser:
        context = browser.context
        page = context.new_page()
        opened = page.goto(f"{server.url}/?token={TOKEN}")  # the dashboard, once with the token
        assert opened is not None and opened.status == 200
        assert [c["name"] for c in context.cookies()] == [COOKIE_NAME]
        for job, other in ((jobs[0], jobs[1]), (jobs[1], jobs[0])):
            viewer = context.new_page()
            fetched: list[Response] = []
            viewer.on("response", recordings_into(fetched))
            shown = viewer.goto(job["links"]["rerun"], wait_until="domcontentloaded")
            assert shown is not None and shown.status == 200
            own = recording_of(job["links"]["rerun"])
            deadline = time.monotonic() + 60
            while not any(r.url == own for r in fetched) and time.monotonic() < deadline:
                viewer.wait_for_timeout(200)
            mine = [r for r in fetched if r.url == own]
            assert mine and all(r.status == 200 for r in mine), [(r.url, r.status) for r in fetched]
            size = (server.jobs_dir / job["id"] / "recording.rrd").stat().st_size
            assert len(mine[0].body()) == size  # the whole file, through the gateway, with the cookie
            assert not [r for r in fetched if r.url == recording_of(other["links"]["rerun"])]
            # The default view (the `step` timeline, beside the plots) shows MPCu's first choice in 3-D, posed:
            # its model ghost, which only the timelines pose. Software rendering: the first frame is slow.
            deadline, ghost = time.monotonic() + 120, 0
            while time.monotonic() < deadline:
                viewer.wait_for_timeout(1000)
                ghost = ghost_pixels(viewer.screenshot(timeout=120_000))
                if ghost > 50:
                    break
            ARTIFACTS.mkdir(exist_ok=True)
            viewer.screenshot(path=str(ARTIFACTS / f"rerun-job-{job['id']}.png"), timeout=120_000)
            assert ghost > 50, f"no model ghost in the 3-D view ({ghost} pixels)"
            viewer.close()
    assert all(urlsplit(url).hostname != "127.0.0.1" for url in browser.blocked)
