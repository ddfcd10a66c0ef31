"""The README's screenshots: a real lab, real jobs, real Chromium (offline), every view saved under docs/screenshots/.

    OMP_NUM_THREADS=1 .venv/bin/python scripts/screenshots.py [--out docs/screenshots]

It starts ``mpcu serve`` on free loopback ports with a fresh data directory, runs a small train job, an evaluate
job and four explore jobs (random and mpcu, two seeds each) through the API, then photographs: the dashboard, a job's
details (loss curves, calibration scatter), the exploration board, the API docs, the train job's rerun recording,
and the 3-D scene of a tower and of an arm (with the error map). About 2-3 minutes on 2 idle cores. The server is
stopped by its PID at the end.
"""

from __future__ import annotations

import argparse
import contextlib
import os
import socket
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from typing import Any
from urllib.parse import urlsplit

import httpx
from playwright.sync_api import Page, Route, sync_playwright

REPO = Path(__file__).resolve().parent.parent
CHROMIUM = Path("/usr/bin/chromium")
ARGS = ["--headless", "--no-sandbox", "--disable-gpu", "--disable-background-networking",
        "--disable-component-update", "--no-first-run"]
TRAIN = {"env": "tower2d", "n": 400, "steps": 300, "curiosity_steps": 150, "eval_every": 50, "hidden": 64,
         "batch_size": 128}
EVALUATE = {"env": "tower2d", "episodes": 20}
EXPLORE = {"env": "tower2d", "rounds": 3, "per_round": 40, "initial": 80, "steps": 300, "curiosity_steps": 60,
           "test_n": 60}


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def start_lab(data: Path) -> tuple[subprocess.Popen[bytes], str]:
    port = free_port()
    env = {k: v for k, v in os.environ.items() if not k.startswith("MPCU_")}
    env.update({"MPCU_DATA_DIR": str(data), "MPCU_PORT": str(port), "MPCU_RERUN_PORT": str(free_port()),
                "MPCU_RERUN_WEB_PORT": str(free_port()), "MPCU_VISER_PORT": str(free_port()),
                "MPCU_MAX_CONCURRENT_JOBS": "2", "OMP_NUM_THREADS": "1"})
    log = open(data / "server.log", "wb")  # noqa: SIM115 (closed with the process)
    serve = "import sys; from app.cli import main; sys.exit(main())"
    proc = subprocess.Popen([sys.executable, "-c", serve, "serve", "--host", "127.0.0.1", "--port", str(port)],
                            cwd=REPO, env=env, stdout=log, stderr=subprocess.STDOUT)
    url = f"http://127.0.0.1:{port}"
    deadline = time.monotonic() + 120
    while True:
        try:
            if httpx.get(f"{url}/healthz", timeout=2).status_code == 200:
                return proc, url
        except httpx.TransportError:
            pass
        if proc.poll() is not None or time.monotonic() > deadline:
            raise SystemExit(f"the lab did not start: see {data / 'server.log'}")
        time.sleep(0.3)


def submit(client: httpx.Client, kind: str, config: dict[str, Any]) -> str:
    response = client.post("/api/jobs", json={"kind": kind, "config": config})
    if response.status_code != 201:
        raise SystemExit(f"{kind} job refused: {response.text}")
    return str(response.json()["id"])


def wait(client: httpx.Client, ids: list[str], *, timeout_s: float = 900) -> dict[str, dict[str, Any]]:
    deadline = time.monotonic() + timeout_s
    while True:
        jobs = {i: client.get(f"/api/jobs/{i}").json() for i in ids}
        if all(j["terminal"] for j in jobs.values()):
            failed = [f"{i}: {j['error']}" for i, j in jobs.items() if j["status"] != "succeeded"]
            if failed:
                raise SystemExit("jobs failed: " + "; ".join(failed))
            return jobs
        if time.monotonic() > deadline:
            raise SystemExit(f"jobs still running after {timeout_s:.0f} s")
        time.sleep(1.0)


def shoot(page: Page, path: Path, *, full_page: bool = False, settle_ms: int = 1500) -> None:
    page.wait_for_timeout(settle_ms)
    page.screenshot(path=str(path), full_page=full_page)
    print(f"wrote {path.relative_to(REPO) if path.is_relative_to(REPO) else path}")


def dismiss_notices(page: Page) -> None:
    """Close viser's notifications (software WebGL, in a headless browser), so they do not cover the scene."""
    closers = ".mantine-Notification-closeButton, .mantine-Notification-root button, .mantine-CloseButton-root"
    for button in page.locator(closers).all():
        with contextlib.suppress(Exception):  # gone already, or not clickable: the shot is still worth taking
            button.click(timeout=1000)


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--out", type=Path, default=REPO / "docs" / "screenshots", help="where the PNGs go")
    args = parser.parse_args()
    out: Path = args.out
    out.mkdir(parents=True, exist_ok=True)
    with tempfile.TemporaryDirectory(prefix="mpcu-shots-") as tmp:
        proc, url = start_lab(Path(tmp))
        try:
            with httpx.Client(base_url=url, timeout=30) as client:
                info = client.get("/api/info").json()
                train = submit(client, "train", TRAIN)
                explores = [submit(client, "explore", {**EXPLORE, "strategy": s, "seed": seed})
                            for s in ("random", "mpcu") for seed in (0, 1)]
                evaluate = submit(client, "evaluate", EVALUATE)
                jobs = wait(client, [train, evaluate, *explores])
            photograph(url, info, jobs, train, out, Path(tmp))
        finally:
            proc.terminate()
            try:
                proc.wait(timeout=20)
            except subprocess.TimeoutExpired:
                proc.kill()
    return 0


def photograph(url: str, info: dict[str, Any], jobs: dict[str, dict[str, Any]], train: str, out: Path,
               tmp: Path) -> None:
    blocked: list[str] = []

    def loopback_only(route: Route) -> None:
        if urlsplit(route.request.url).hostname in ("127.0.0.1", "localhost"):
            route.continue_()
        else:
            blocked.append(route.request.url)
            route.abort()

    with sync_playwright() as pw:
        context = pw.chromium.launch_persistent_context(str(tmp / "profile"), executable_path=str(CHROMIUM),
                                                        headless=True, args=ARGS,
                                                        viewport={"width": 1440, "height": 900})
        context.route("**/*", loopback_only)
        page = context.new_page()
        page.goto(f"{url}/")
        page.wait_for_selector(f"tr[data-job-id='{train}']")
        shoot(page, out / "dashboard.png")
        page.locator(f"tr[data-job-id='{train}'] button.details-toggle").click()
        page.wait_for_selector(".calibration canvas", timeout=30_000)
        page.locator(f"tr[data-job-id='{train}']").scroll_into_view_if_needed()
        shoot(page, out / "job-details.png")
        page.locator("#explore-board").scroll_into_view_if_needed()
        page.wait_for_selector("#explore-board canvas", timeout=30_000)
        page.locator("#explore-board").screenshot(path=str(out / "explore-board.png"))
        print(f"wrote {out / 'explore-board.png'}")
        page.goto(f"{url}/docs")
        page.wait_for_selector(".opblock", timeout=60_000)
        shoot(page, out / "api-docs.png")
        rerun = jobs[train]["links"].get("rerun")
        if rerun:
            page.goto(rerun)
            page.wait_for_selector("canvas", timeout=60_000)
            shoot(page, out / "rerun-train-job.png", settle_ms=8000)
        scene_url = info.get("scene_url")
        if scene_url:
            for env, name in (("tower2d", "scene-tower2d.png"), ("arm2d", "scene-arm2d.png")):
                page.goto(f"{scene_url}?env={env}&model=default-{env}")
                page.wait_for_selector("canvas", timeout=60_000)
                page.wait_for_timeout(6000)
                dismiss_notices(page)
                shoot(page, out / name, settle_ms=5000)
            _error_map(page, scene_url, out)
        context.close()
    if blocked:
        print(f"note: {len(blocked)} off-host requests were refused, e.g. {blocked[0]}")


def _error_map(page: Page, scene_url: str, out: Path) -> None:
    """The error-map toggle in the scene's panel (a checkbox labelled 'error map')."""
    page.goto(f"{scene_url}?env=tower2d&model=default-tower2d")
    page.wait_for_selector("canvas", timeout=60_000)
    page.wait_for_timeout(6000)
    dismiss_notices(page)
    box = page.get_by_role("checkbox", name="Error map")
    box.evaluate("e => e.scrollIntoView({block: 'center'})")
    page.wait_for_timeout(300)
    bounds = box.bounding_box()
    assert bounds is not None
    page.mouse.click(bounds["x"] + bounds["width"] / 2, bounds["y"] + bounds["height"] / 2)
    page.get_by_text("Spearman").first.wait_for(timeout=120_000)
    page.get_by_text("Spearman").first.evaluate("e => e.scrollIntoView({block: 'start'})")
    shoot(page, out / "scene-error-map.png", settle_ms=8000)


if __name__ == "__main__":
    raise SystemExit(main())
