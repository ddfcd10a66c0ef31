"""Latency benchmark of the interactive scene: release of a drag to first iterate drawn, and to both trajectories.

Starts the real lab (uvicorn, default settings: the live rerun viewer on, the scene's default planner: one
gradient ascent of 8 iterations from the dragged action) on free loopback ports, connects over viser's websocket as
a browser would, and for each scene drags the gizmo ``--drags`` times to random forces (towers) or end-effector
pushes (arms). Each drag sends its start and pose, waits for the drag preview to finish, then releases; the clock
runs from the release leaving the client to the arrival of (a) the first ``<prefix>/iterates`` node (a tower's
arrows, an arm's end-effector paths) and (b) the ``/post/path`` line drawn with both trajectories. The server's own
figures (from the release message to its flush) come from the readout.

    .venv/bin/python scripts/bench_scene.py [--drags 100] [--scenes tower2d tower3d arm2d arm3d]
"""

from __future__ import annotations

import argparse
import json
import re
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
from tqdm import tqdm
from viser import _messages

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))
from app.scene.client import Received, SceneClient
from app.scene.drag import ARROW_LENGTH, PUSH_ARROW_LENGTH, scene_envs
from mpcu.envs import make_env
from mpcu.envs.base import PushScene
from tests.servers import server

TARGET_FIRST_MS = 100.0
TARGET_TRAJECTORIES_MS = 400.0
_SERVER_FIGURES = re.compile(r"Plan (\d+) ms, trajectories shown (\d+) ms")


def percentile(values: list[float], q: float) -> float:
    return float(np.percentile(np.asarray(values), q))


def _centre(client: SceneClient, prefix: str) -> np.ndarray:
    """Where the drag starts (the ball's centre, the end effector): the origin of the dragged arrow last drawn."""
    arrow = [m for m in client.messages if m.name == f"{prefix}/dragged" and m.type == "ArrowMessage"][-1]
    return np.asarray(np.asarray(arrow.body["props"]["points"], dtype=float).reshape(-1, 2, 3)[0, 0])


def drag_of(scene: str) -> tuple[str, float, float, np.ndarray | None]:
    """``(node prefix, largest force or push in N, metres of arrow per N, plane normal or None)`` of a scene."""
    env = make_env(scene)
    normal = np.asarray(env.view.plane_normal, dtype=float) if env.view.planar and env.view.plane_normal else None
    if isinstance(env, PushScene):
        return "/push", env.max_push, PUSH_ARROW_LENGTH / env.max_push, normal
    limit = env.action_space.limit[0]
    return "/force", limit, ARROW_LENGTH / limit, normal


def bench_scene(client: SceneClient, scene: str, drags: int, rng: np.random.Generator) -> dict[str, float]:
    owner = client.gizmo_owner()
    dropdown = client.wait_for(lambda m: m.type == "GuiDropdownMessage" and m.body["props"].get("label") == "Scene")
    current = [m for m in client.messages if m.type == "GuiUpdateMessage" and m.body.get("uuid") ==
               dropdown.body["uuid"] and "value" in m.body.get("updates", {})]
    start = client.count()
    if (current[-1].body["updates"]["value"] if current else dropdown.body["value"]) != scene:
        client.send(_messages.GuiUpdateMessage(str(dropdown.body["uuid"]), {"value": scene}))
        client.created("/post/path", after=start, timeout_s=60)
    time.sleep(0.5)
    prefix, limit, scale, normal = drag_of(scene)
    centre = _centre(client, prefix)
    gizmo = f"{prefix}/gizmo"
    first, shown, server_traj = [], [], []
    for _ in tqdm(range(drags), desc=scene, unit="drag"):
        force = rng.normal(size=3)
        if normal is not None:
            force -= (force @ normal) * normal
        force *= rng.uniform(0.2, 1.0) * limit / np.linalg.norm(force)
        x, y, z = (float(v) for v in centre + force * scale)
        tip = (x, y, z)
        client.send(_messages.TransformControlsDragStartMessage(name=gizmo, owner=owner))
        client.send(_messages.TransformControlsUpdateMessage(name=gizmo, wxyz=(1.0, 0.0, 0.0, 0.0),
                                                             position=tip, owner=owner))
        time.sleep(0.15)  # the drag preview plans and draws; the release is measured on its own
        before = client.count()
        released = client.send(_messages.TransformControlsDragEndMessage(name=gizmo, owner=owner))
        arrows = client.wait_for(lambda m: m.name == f"{prefix}/iterates" and "props" in m.body, after=before)
        path = client.created("/post/path", after=before)
        first.append((arrows.at - released) * 1e3)
        shown.append((path.at - released) * 1e3)
        time.sleep(0.35)  # playback runs meanwhile, as it would for a person looking
        # The readout repeats no text it already shows (viser sends changes only), so some releases have none.
        readouts = [m for m in client.messages[before:] if _is_readout(m)]
        match = _SERVER_FIGURES.search(str(readouts[-1].body)) if readouts else None
        if match:
            server_traj.append(float(match.group(2)))
    return {
        "drags": drags,
        "first_iterate_ms_p50": percentile(first, 50), "first_iterate_ms_p95": percentile(first, 95),
        "first_iterate_ms_max": max(first),
        "trajectories_ms_p50": percentile(shown, 50), "trajectories_ms_p95": percentile(shown, 95),
        "trajectories_ms_max": max(shown),
        "server_trajectories_ms_p95": percentile(server_traj, 95) if server_traj else float("nan"),
    }


def _is_readout(m: Received) -> bool:
    return m.type == "GuiUpdateMessage" and "trajectories shown" in str(m.body.get("updates", {}))


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0] if __doc__ else None)
    parser.add_argument("--drags", type=int, default=100, help="releases per scene (default 100)")
    parser.add_argument("--scenes", nargs="+", default=list(scene_envs()), choices=list(scene_envs()))
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--json", action="store_true", help="print the figures as JSON")
    args = parser.parse_args()
    if args.drags < 1:
        parser.error("--drags must be at least 1")
    rng = np.random.default_rng(args.seed)
    results: dict[str, dict[str, float]] = {}
    # The live rerun viewer on, as by default.
    with tempfile.TemporaryDirectory(prefix="mpcu-bench-scene-") as tmp, \
            server(Path(tmp), rerun=True, scene=True) as (_, http):
        scene_url = http.get("/api/info").json()["scene_url"]
        with SceneClient(scene_url.replace("http://", "ws://")) as client:
            client.created("/post/path", timeout_s=120)
            for scene in args.scenes:
                results[scene] = bench_scene(client, scene, args.drags, rng)
    if args.json:
        print(json.dumps(results, indent=2))
        return 0
    print(f"{'scene':<9} {'drags':>5} {'first iterate p50/p95/max (ms)':>32} {'trajectories p50/p95/max (ms)':>31} "
          f"{'server p95':>10}")
    ok = True
    for scene, r in results.items():
        print(f"{scene:<9} {r['drags']:>5.0f} {r['first_iterate_ms_p50']:>14.1f} {r['first_iterate_ms_p95']:>8.1f} "
              f"{r['first_iterate_ms_max']:>8.1f} {r['trajectories_ms_p50']:>13.1f} {r['trajectories_ms_p95']:>8.1f} "
              f"{r['trajectories_ms_max']:>8.1f} {r['server_trajectories_ms_p95']:>10.0f}")
        ok &= r["first_iterate_ms_p95"] < TARGET_FIRST_MS and r["trajectories_ms_p95"] < TARGET_TRAJECTORIES_MS
    print(f"targets: first iterate p95 < {TARGET_FIRST_MS:.0f} ms, trajectories p95 < {TARGET_TRAJECTORIES_MS:.0f} ms:"
          f" {'PASS' if ok else 'FAIL'}")
    return 0 if ok else 1


if __name__ == "__main__":
    sys.exit(main())
