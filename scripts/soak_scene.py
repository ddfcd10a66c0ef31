"""Soak test of the 3-D scene: connect, drag, disconnect, repeat; the server's threads and memory must come back.

Starts the real lab (uvicorn on free loopback ports, the 3-D scene on, the live rerun viewer on as by default
and again with ``MPCU_RERUN_ENABLED=false``), then, over viser's websocket as a browser would (``SceneClient``):

1. one session: connect, one drag, disconnect (the baseline: everything a first visitor loads is loaded);
2. ``--clients`` clients at once, each dragging the gizmo ``--drags`` times, then all disconnect;
3. ``--cycles`` sessions one after another, each connecting, dragging once and disconnecting.

After each phase it prints the server process's thread count (``/proc/<pid>/task``, Python and native threads
alike), its resident memory (``VmRSS``) and the ``.rrd`` files in ``scene-sessions/``. PASS: after phases 2 and
3 the threads and RSS are within ``--margin`` (10%) of their level after phase 1, and the saved sessions stay
within ``MPCU_SCENE_SESSIONS_KEEP``.

    .venv/bin/python scripts/soak_scene.py [--clients 10] [--drags 30] [--cycles 50] [--rerun on off]
"""

from __future__ import annotations

import argparse
import collections
import concurrent.futures
import contextlib
import dataclasses
import os
import sys
import tempfile
import threading
import time
from collections.abc import Callable
from pathlib import Path

import numpy as np
from tqdm import tqdm

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))
from app.scene.client import SceneClient
from tests.servers import free_port, server

TIMEOUT_S = 180.0
ARROW_SCALE = 0.5 / 30.0
"""Metres of gizmo offset per newton (``app.scene.draw.ARROW_LENGTH`` over tower2d's largest force, its action
space's ``limit[0]``)."""


@dataclasses.dataclass(frozen=True)
class Figures:
    """The server process at one moment."""

    threads: int
    rss_mb: float
    names: dict[str, int]
    """Thread name (``/proc/<pid>/task/*/comm``) -> count, the most common first."""
    files: int
    file_mb: float


def measure(pid: int, sessions_dir: Path) -> Figures:
    names: collections.Counter[str] = collections.Counter()
    for task in os.listdir(f"/proc/{pid}/task"):
        with contextlib.suppress(OSError):  # the thread ended meanwhile
            names[Path(f"/proc/{pid}/task/{task}/comm").read_text().strip()] += 1
    rss_kb = next(int(line.split()[1]) for line in Path(f"/proc/{pid}/status").read_text().splitlines()
                  if line.startswith("VmRSS:"))
    files = list(sessions_dir.glob("*.rrd")) if sessions_dir.is_dir() else []
    return Figures(threads=len(os.listdir(f"/proc/{pid}/task")), rss_mb=rss_kb / 1024, names=dict(names.most_common()),
                   files=len(files), file_mb=sum(f.stat().st_size for f in files) / 1e6)


def settle(pid: int, sessions_dir: Path, *, files: int = 0, quiet_s: float = 3.0, timeout_s: float = 60.0) -> Figures:
    """The figures once ``files`` session recordings are saved (closing sessions save theirs in the background)
    and neither the thread count nor the files have changed for ``quiet_s``."""
    deadline = time.monotonic() + timeout_s
    last, since = measure(pid, sessions_dir), time.monotonic()
    while time.monotonic() < deadline:
        time.sleep(0.25)
        now = measure(pid, sessions_dir)
        if now.threads != last.threads or now.files != last.files:
            last, since = now, time.monotonic()
        elif time.monotonic() - since >= quiet_s and now.files >= files:
            return now
    return measure(pid, sessions_dir)


def _centre(client: SceneClient) -> np.ndarray:
    """The ball centre: the origin of the dragged-force arrow most recently drawn."""
    arrow = [m for m in client.messages if m.name == "/force/dragged" and m.type == "ArrowMessage"][-1]
    return np.asarray(np.asarray(arrow.body["props"]["points"], dtype=float).reshape(-1, 2, 3)[0, 0])


def session(url: str, drags: int, rng: np.random.Generator, on_drag: Callable[[], None] | None = None) -> None:
    """One browser's visit: connect, wait for the first plan, drag ``drags`` times (each until its trajectories
    are drawn), disconnect."""
    with SceneClient(url, timeout_s=TIMEOUT_S) as client:
        client.created("/post/path", timeout_s=TIMEOUT_S)
        owner = client.gizmo_owner(timeout_s=TIMEOUT_S)
        centre = _centre(client)
        for _ in range(drags):
            force = rng.normal(size=3)
            force[1] = 0.0  # tower2d: the gizmo moves in the x-z plane
            force *= rng.uniform(0.2, 1.0) * 30.0 / max(float(np.linalg.norm(force)), 1e-9)
            tip = tuple(float(v) for v in centre + force * ARROW_SCALE)
            before = client.count()
            client.drag(tip, owner=owner)  # type: ignore[arg-type]
            client.created("/post/path", after=before, timeout_s=TIMEOUT_S)
            if on_drag is not None:
                on_drag()


def soak(*, rerun: bool, clients: int, drags: int, cycles: int, seed: int, keep: int) -> dict[str, Figures]:
    """Run the three phases against a fresh lab; returns the figures after each."""
    rng = np.random.default_rng(seed)
    figures: dict[str, Figures] = {}
    with tempfile.TemporaryDirectory(prefix="mpcu-soak-scene-") as tmp:
        data = Path(tmp)
        sessions_dir = data / "scene-sessions"
        env = {"MPCU_SCENE_ENABLED": "true", "MPCU_VISER_PORT": str(free_port()),
               "MPCU_RERUN_ENABLED": "true" if rerun else "false",
               "MPCU_RERUN_PORT": str(free_port()), "MPCU_RERUN_WEB_PORT": str(free_port())}
        with server(data, log_dir=None, **env) as (proc, http):
            url = str(http.get("/api/info").json()["scene_url"]).replace("http://", "ws://")
            figures["start"] = settle(proc.pid, sessions_dir)
            session(url, 1, rng)
            figures["after the first session"] = settle(proc.pid, sessions_dir, files=min(keep, 1))

            lock = threading.Lock()
            with tqdm(total=clients * drags, desc=f"{clients} clients x {drags} drags", unit="drag") as bar:
                def dragged() -> None:
                    with lock:
                        bar.update()

                with concurrent.futures.ThreadPoolExecutor(max_workers=clients) as pool:
                    futures = [pool.submit(session, url, drags, stream, dragged) for stream in rng.spawn(clients)]
                    for future in futures:
                        future.result()
            figures["after the drags"] = settle(proc.pid, sessions_dir, files=min(keep, 1 + clients))

            for _ in tqdm(range(cycles), desc="connect, drag, disconnect", unit="cycle"):
                session(url, 1, rng)
            figures["after the cycles"] = settle(proc.pid, sessions_dir, files=min(keep, 1 + clients + cycles))
    return figures


def report(label: str, figures: dict[str, Figures], *, margin: float, keep: int | None) -> bool:
    base = figures["after the first session"]
    print(f"\n{label}")
    print(f"  {'':<26} {'threads':>8} {'RSS (MB)':>9} {'session files':>14} {'(MB)':>7}  most common threads")
    for name, f in figures.items():
        common = ", ".join(f"{n} {c}" for n, c in list(f.names.items())[:4])
        print(f"  {name:<26} {f.threads:>8} {f.rss_mb:>9.0f} {f.files:>14} {f.file_mb:>7.1f}  {common}")
    ok = True
    for name in ("after the drags", "after the cycles"):
        f = figures[name]
        threads_ok = f.threads <= base.threads * (1 + margin)
        rss_ok = f.rss_mb <= base.rss_mb * (1 + margin)
        ok &= threads_ok and rss_ok
        print(f"  {name}: threads {f.threads} vs {base.threads} ({'ok' if threads_ok else 'over'}), "
              f"RSS {f.rss_mb:.0f} vs {base.rss_mb:.0f} MB ({'ok' if rss_ok else 'over'})")
    drags, cycles = figures["after the drags"], figures["after the cycles"]
    print(f"  over the cycles alone: threads {cycles.threads - drags.threads:+d}, "
          f"RSS {cycles.rss_mb - drags.rss_mb:+.0f} MB (a leak grows here; a high-water mark does not)")
    files = figures["after the cycles"].files
    if keep is not None:
        files_ok = files <= keep
        ok &= files_ok
        print(f"  session files {files} (keep {keep}: {'ok' if files_ok else 'over'})")
    print(f"  target: threads and RSS within {margin:.0%} of their level after the first session: "
          f"{'PASS' if ok else 'FAIL'}")
    return ok


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0] if __doc__ else None)
    parser.add_argument("--clients", type=int, default=10, help="clients dragging at once (default 10)")
    parser.add_argument("--drags", type=int, default=30, help="drags per client (default 30)")
    parser.add_argument("--cycles", type=int, default=50, help="connect/drag/disconnect cycles (default 50)")
    parser.add_argument("--rerun", nargs="+", default=["on", "off"], choices=["on", "off"],
                        help="run with the live rerun viewer on, off, or both (default both)")
    parser.add_argument("--margin", type=float, default=0.10, help="allowed growth over the baseline (0.10)")
    parser.add_argument("--seed", type=int, default=0)
    args = parser.parse_args()
    if min(args.clients, args.drags) < 1 or args.cycles < 0:
        parser.error("--clients and --drags must be at least 1, --cycles at least 0")
    keep_env = os.environ.get("MPCU_SCENE_SESSIONS_KEEP")
    keep = int(keep_env) if keep_env else 20
    ok = True
    for mode in args.rerun:
        figures = soak(rerun=mode == "on", clients=args.clients, drags=args.drags, cycles=args.cycles, seed=args.seed,
                       keep=keep)
        ok &= report(f"live rerun viewer {mode}", figures, margin=args.margin, keep=keep)
    print(f"\nsoak: {'PASS' if ok else 'FAIL'}")
    return 0 if ok else 1


if __name__ == "__main__":
    sys.exit(main())
