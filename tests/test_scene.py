"""The interactive scene over viser's real websocket protocol: a client drags the gizmo as a browser would."""

from __future__ import annotations

import copy
import math
import re
import subprocess
import time
from collections.abc import Iterator
from pathlib import Path

import numpy as np
import pytest
import torch
from viser import _messages

from app.recording import verify_rrd
from app.scene import ModelCatalog, SceneServer
from app.scene.client import Received, SceneClient
from app.scene.draw import ARROW_LENGTH
from app.scene.session import Session
from app.viewer import rerun_cli
from mpcu.storage import default_run_dir, load_run, save_run

TIMEOUT_S = 60.0


@pytest.fixture(scope="module")
def scene(tmp_path_factory: pytest.TempPathFactory) -> Iterator[SceneServer]:
    """A real viser server on a free loopback port; besides the shipped models it offers a model whose
    checkpoint is garbage and one whose curiosity net returns NaN."""
    root = tmp_path_factory.mktemp("scene")
    (root / "broken").mkdir()
    (root / "broken" / "config.json").write_text("{not json")
    nan_models = copy.deepcopy(load_run(default_run_dir("tower2d")))
    with torch.no_grad():
        next(nan_models.curiosity.net.parameters()).fill_(math.nan)
    save_run(root / "nan", nan_models)
    runs = {"broken-model": root / "broken", "nan-model": root / "nan"}

    def models(env: str) -> list[tuple[str, str]]:
        return [(f"default-{env}", "shipped"), *((k, k) for k in runs if env == "tower2d")]

    def resolve(model_id: str, env: str) -> Path:
        if model_id == f"default-{env}":
            return default_run_dir(env)
        if model_id in runs:
            return runs[model_id]
        raise ValueError(f"no model {model_id!r}")

    server = SceneServer(ModelCatalog(models, resolve), port=0, sessions_dir=root / "sessions").start()
    try:
        yield server
    finally:
        server.stop()


def connect(scene: SceneServer) -> tuple[SceneClient, Session]:
    """A client whose first plan (from the starting force) has been drawn, and its server-side session."""
    client = SceneClient(f"ws://127.0.0.1:{scene.port}")
    client.created("/post/path", timeout_s=TIMEOUT_S)
    deadline = time.monotonic() + TIMEOUT_S
    while not scene.sessions or not any(s.plans_done for s in scene.sessions.values()):
        assert time.monotonic() < deadline
        time.sleep(0.02)
    owner = client.gizmo_owner()
    session = next(s for s in scene.sessions.values() if str(s.client.client_id) == owner)
    wait_until(lambda: session.plans_done >= 1)
    return client, session


def wait_until(condition: object, timeout_s: float = TIMEOUT_S) -> None:
    deadline = time.monotonic() + timeout_s
    while not condition():  # type: ignore[operator]
        assert time.monotonic() < deadline, "condition not reached in time"
        time.sleep(0.02)


def gui_uuid(client: SceneClient, kind: str, label: str) -> str:
    message = client.wait_for(lambda m: m.type == kind and m.body.get("props", {}).get("label") == label)
    return str(message.body["uuid"])


def choose_model(client: SceneClient, model_id: str, *, expect_error: str) -> None:
    """Pick ``model_id`` in the Model dropdown and wait for the error notification that names ``expect_error``."""
    before = client.count()
    client.send(_messages.GuiUpdateMessage(gui_uuid(client, "GuiDropdownMessage", "Model"), {"value": model_id}))
    client.wait_for(lambda m: m.type == "NotificationShowMessage" and expect_error in str(m.body), after=before,
                    timeout_s=TIMEOUT_S)


def drag_to(client: SceneClient, session: Session, world_force: np.ndarray) -> tuple[int, float]:
    """Drag the gizmo so the arrow shows ``world_force``; returns (message index before, release time)."""
    tip = session.drawing.centre + np.asarray(world_force) * session.drawing.arrow_scale
    before = client.count()
    path = [tuple(session.drawing.centre + f * (tip - session.drawing.centre)) for f in (0.3, 0.6)]
    released = client.drag(tuple(float(v) for v in tip), path=path, owner=str(session.client.client_id))  # type: ignore[arg-type]
    return before, released


def arrow_tips(message: Received) -> np.ndarray:
    return np.asarray(message.body["props"]["points"], dtype=float).reshape(-1, 2, 3)[:, 1]


def test_the_scene_is_built_from_the_mjmodel(scene: SceneServer) -> None:
    client, _ = connect(scene)
    with client:
        names = {m.name for m in client.messages if m.name}
        for copy_name in ("/post/mujoco", "/pre/mujoco", "/post/model", "/pre/model"):
            for body in ("ball", "box0", "box1", "box2"):
                assert f"{copy_name}/{body}" in names
        assert {"/world/floor", "/world/grid", "/force/gizmo", "/force/dragged", "/force/iterates",
                "/force/chosen", "/post/path", "/pre/path"} <= names
        ball = next(m for m in client.messages if m.name == "/post/mujoco/ball/ball" and "props" in m.body)
        assert ball.body["props"]["radius"] == pytest.approx(0.08)
        # The gizmo of the planar scene moves only in the x-z plane.
        gizmo = next(m for m in client.messages if m.type == "TransformControlsMessage")
        assert gizmo.body["props"]["active_axes"] == [True, False, True]


def test_a_drag_plans_from_the_dragged_force_and_moves_the_scene(scene: SceneServer) -> None:
    client, session = connect(scene)
    with client:
        plans = session.plans_done
        force = np.array([-14.0, 0.0, 6.0])
        before, released = drag_to(client, session, force)
        shown = client.created("/post/path", after=before, timeout_s=TIMEOUT_S)
        # The last iterates drawn before the trajectories: the whole animated ascent of restart 0.
        iterates = [m for m in client.messages[before:client.messages.index(shown)]
                    if m.name == "/force/iterates" and m.type == "ArrowMessage"][-1]
        wait_until(lambda: session.plans_done > plans)
        record = session.recorder.plans[-1]
        # The plan started from the dragged force: restart 0's first iterate is exactly it.
        np.testing.assert_allclose(record.dragged, force, atol=1e-9)
        np.testing.assert_allclose(record.iterates[0], force, atol=1e-5)
        np.testing.assert_allclose(record.pre.force, [force[0], force[2]], atol=1e-9)
        # One arrow per iterate; the first points at the dragged force, at the documented scale.
        tips = arrow_tips(iterates)
        assert len(tips) == session.panel.probe_config().iterations
        np.testing.assert_allclose(tips[0], session.drawing.centre + force * ARROW_LENGTH / 30.0, atol=1e-5)
        np.testing.assert_allclose(tips, session.drawing.centre + record.iterates * ARROW_LENGTH / 30.0, atol=1e-5)
        # Scene nodes changed: the bodies move (playback) after the release.
        moved = client.wait_for(lambda m: m.type == "SetPositionMessage" and m.name == "/post/mujoco/ball",
                                after=before, timeout_s=TIMEOUT_S)
        assert moved.at >= released
        # MPCu's force differs from the drag and is predicted more curious.
        assert record.post.predicted_log_error >= record.pre.predicted_log_error
        assert "post-MPCu" in session.panel.readout.content


def test_the_planar_drag_stays_in_plane_and_the_force_is_clamped(scene: SceneServer) -> None:
    client, session = connect(scene)
    with client:
        plans = session.plans_done
        drag_to(client, session, np.array([80.0, 40.0, 60.0]))  # off-plane and past max_force
        wait_until(lambda: session.plans_done > plans)
        record = session.recorder.plans[-1]
        assert record.dragged[1] == 0.0
        assert np.linalg.norm(record.dragged) == pytest.approx(30.0)
        np.testing.assert_allclose(record.dragged / np.linalg.norm(record.dragged),
                                   np.array([80.0, 0.0, 60.0]) / 100.0, atol=1e-9)


def test_two_clients_never_share_a_scene(scene: SceneServer) -> None:
    a, session_a = connect(scene)
    b, session_b = connect(scene)
    with a, b:
        assert session_a is not session_b
        plans_b, seen_b = session_b.plans_done, b.count()
        before, _ = drag_to(a, session_a, np.array([20.0, 0.0, 3.0]))
        a.created("/post/path", after=before, timeout_s=TIMEOUT_S)
        time.sleep(0.3)
        assert session_b.plans_done == plans_b
        assert not [m for m in b.messages[seen_b:] if m.name == "/force/iterates"]


def test_a_model_that_fails_to_load_is_reported_and_others_keep_working(scene: SceneServer) -> None:
    client, session = connect(scene)
    other, other_session = connect(scene)
    with client, other:
        choose_model(client, "broken-model", expect_error="broken-model")
        assert "could not be loaded" in session.panel.status.content
        plans = other_session.plans_done
        drag_to(other, other_session, np.array([12.0, 0.0, 12.0]))
        wait_until(lambda: other_session.plans_done > plans)


def test_a_non_finite_model_is_reported(scene: SceneServer) -> None:
    client, session = connect(scene)
    with client:
        choose_model(client, "nan-model", expect_error="non-finite")
        assert "non-finite" in session.panel.status.content


def test_a_client_leaving_mid_plan_leaves_the_server_serving(scene: SceneServer) -> None:
    client, session = connect(scene)
    drag_to(client, session, np.array([25.0, 0.0, 5.0]))
    client.close()  # the release was just sent: the plan is in flight
    wait_until(lambda: session not in scene.sessions.values())
    again, fresh = connect(scene)
    with again:
        plans = fresh.plans_done
        drag_to(again, fresh, np.array([-25.0, 0.0, 5.0]))
        wait_until(lambda: fresh.plans_done > plans)
    # The departed session's plans were saved as a complete recording.
    saved = scene.sessions_dir / f"{session.id}.rrd" if scene.sessions_dir else None
    assert saved is not None
    wait_until(lambda: saved.exists())
    verify_rrd(saved)


def test_the_session_downloads_as_a_complete_rrd(scene: SceneServer, tmp_path: Path) -> None:
    client, _ = connect(scene)
    with client:
        before = client.count()
        client.send(_messages.GuiUpdateMessage(gui_uuid(client, "GuiButtonMessage", "Download session (.rrd)"),
                                               {"value": True}))
        start = client.wait_for(lambda m: m.type == "FileTransferStartDownload", after=before, timeout_s=TIMEOUT_S)
        assert str(start.body["filename"]).endswith(".rrd")
        count = int(start.body["part_count"])
        client.wait_for(lambda m: m.type == "FileTransferPart" and m.body["part_index"] == count - 1, after=before,
                        timeout_s=TIMEOUT_S)
        parts = sorted((m for m in client.messages[before:] if m.type == "FileTransferPart"),
                       key=lambda m: int(m.body["part_index"]))
        content = b"".join(bytes(m.body["content"]) for m in parts)
        assert len(content) == start.body["size_bytes"]
        path = tmp_path / "session.rrd"
        path.write_bytes(content)
        verify_rrd(path)
        # Each plan: curiosity per iterate, the force iterates as arrows, both trajectories with their ghosts.
        printed = subprocess.run([str(rerun_cli()), "rrd", "print", str(path)], capture_output=True, text=True,
                                 timeout=120, check=True).stdout
        for entity in ("curiosity", "curiosity_by_iterate", "force/iterates", "force/dragged", "force/chosen",
                       "pre/mujoco/ball", "pre/model/ball", "post/mujoco/box2", "post/model/box2", "summary"):
            assert re.search(rf"/plans/\d+/{entity} ", printed), entity


def test_scrubbing_time_pauses_and_places_the_bodies(scene: SceneServer) -> None:
    client, session = connect(scene)
    with client:
        before = client.count()
        client.send(_messages.GuiUpdateMessage(gui_uuid(client, "GuiSliderMessage", "Time (s)"), {"value": 0.5}))
        wait_until(lambda: not session._playing)
        time.sleep(0.3)
        record = session.recorder.plans[-1]
        frame = round(0.5 / 0.05)
        moves = [m for m in client.messages[before:]
                 if m.type == "SetPositionMessage" and m.name == "/post/mujoco/ball"]
        assert moves, "scrubbing moved nothing"
        np.testing.assert_allclose(moves[-1].body["position"], record.post.true_states[frame, 0, 0:3], atol=1e-6)
        ghost = [m for m in client.messages[before:] if m.type == "SetPositionMessage" and m.name == "/post/model/ball"]
        np.testing.assert_allclose(ghost[-1].body["position"], record.post.predicted_states[frame, 0, 0:3], atol=1e-6)
        # Paused: no more frames arrive.
        count = client.count()
        time.sleep(0.4)
        assert not [m for m in client.messages[count:] if m.name == "/post/mujoco/ball"]


def test_the_3d_scene_and_a_new_layout(scene: SceneServer) -> None:
    client, session = connect(scene)
    with client:
        before = client.count()
        client.send(_messages.GuiUpdateMessage(gui_uuid(client, "GuiDropdownMessage", "Scene"), {"value": "tower3d"}))
        wait_until(lambda: session.recorder.plans[-1].env == "tower3d")
        gizmo = [m for m in client.messages[before:] if m.type == "TransformControlsMessage"][-1]
        assert gizmo.body["props"]["active_axes"] == [True, True, True]
        plans = session.plans_done
        force = np.array([10.0, -12.0, 8.0])
        drag_to(client, session, force)
        wait_until(lambda: session.plans_done > plans)
        np.testing.assert_allclose(session.recorder.plans[-1].dragged, force, atol=1e-9)
        assert session.recorder.plans[-1].model == "default-tower3d"
        centre = session.drawing.centre.copy()
        plans = session.plans_done
        client.send(_messages.GuiUpdateMessage(gui_uuid(client, "GuiButtonMessage", "Randomise layout"),
                                               {"value": True}))
        wait_until(lambda: session.plans_done > plans)
        assert not np.allclose(session.drawing.centre, centre)
