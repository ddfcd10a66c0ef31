"""What the 3-D scene draws, over viser's real websocket protocol: bodies from the MjModel, every geom kind, the
camera that frames them, the scenes it lists, the hint, legend and palette colours."""

from __future__ import annotations

import math
import time

import mujoco
import numpy as np
import pytest
import viser

from app.palette import CHOSEN_RGB, GHOST_RGB, LEGEND, POST_PATH_RGB, PRE_RGB, RAMP_STOPS, USER_RGB, hex_colour
from app.scene import SceneServer
from app.scene.drag import PANEL_WIDTH_PX, scene_envs
from app.scene.geometry import BodySet, Style, add_static
from mpcu.envs import ENV_NAMES, make_env
from tests.scenes import (
    connect,
    drag_and_plan,
    notification,
    send_value,
)


def test_the_scene_is_built_from_the_mjmodel(scene: SceneServer) -> None:
    client, session = connect(scene)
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
        # The dragged arrow starts at the actuated body (the ball's centre).
        probe = session._probe
        assert probe is not None
        np.testing.assert_allclose(session.drawing.centre, probe.actuated_position, atol=1e-12)
        np.testing.assert_allclose(session.drawing.centre, np.asarray(probe.initial_states[0, 0:3]), atol=1e-9)


def test_every_geom_kind_of_the_registered_scenes_is_drawn() -> None:
    """Spheres, boxes, cylinders and capsules (the arms' links) from the MjModel, each at its size."""
    server = viser.ViserServer(host="127.0.0.1", port=0, verbose=False)
    try:
        for name in ENV_NAMES:
            env = make_env(name)
            for g in range(env.model.ngeom):
                kind, size = int(env.model.geom_type[g]), env.model.geom_size[g]
                if kind == mujoco.mjtGeom.mjGEOM_PLANE:
                    continue
                handle = BodySet._add_geom(server.scene, env.model, g, f"/{name}", Style())
                if kind == mujoco.mjtGeom.mjGEOM_CYLINDER:
                    assert (handle.radius, handle.height) == pytest.approx((size[0], 2 * size[1]))
                elif kind == mujoco.mjtGeom.mjGEOM_SPHERE:
                    assert handle.radius == pytest.approx(size[0])
                elif kind == mujoco.mjtGeom.mjGEOM_BOX:
                    assert tuple(handle.dimensions) == pytest.approx(tuple(2 * size))
                else:  # a capsule: a frame at the geom's pose holding its shaft and end caps
                    assert kind == mujoco.mjtGeom.mjGEOM_CAPSULE
                    np.testing.assert_allclose(handle.position, env.model.geom_pos[g], atol=1e-12)
            bodies = BodySet(server.scene, env, f"/{name}/bodies", Style())
            assert bodies.names == [r.body for r in env.rows if r.kind == "body"]
            add_static(server.scene, env.model)
    finally:
        server.stop()


def project(camera: object, points: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Pixels ``(u, v)`` of world points in a viser camera (position, look-at, +z up, vertical fov, image size)."""
    position, look_at = np.asarray(camera.position), np.asarray(camera.look_at)  # type: ignore[attr-defined]
    forward = (look_at - position) / np.linalg.norm(look_at - position)
    right = np.cross(forward, (0.0, 0.0, 1.0))
    right /= np.linalg.norm(right)
    up = np.cross(right, forward)
    rel = np.asarray(points) - position
    depth = rel @ forward
    assert (depth > 0).all(), "a framed point is behind the camera"
    w, h = camera.image_width, camera.image_height  # type: ignore[attr-defined]
    focal = (h / 2) / math.tan(camera.fov / 2)  # type: ignore[attr-defined]
    return w / 2 + focal * (rel @ right) / depth, h / 2 - focal * (rel @ up) / depth


@pytest.mark.parametrize("env_name", ENV_NAMES)
def test_the_camera_frames_the_bodies_and_the_drag_to_fill_the_view(scene: SceneServer, env_name: str) -> None:
    client, session = connect(scene, f"env={env_name}")
    with client:
        frame, camera = session._frame_of, session.client.camera
        assert frame is not None and session._dragged is not None and session._env_name == env_name
        hint = frame.env.view.cameras[0]
        look_at, position = np.asarray(camera.look_at), np.asarray(camera.position)
        # Along the scene's default camera direction, no farther than its hint...
        offset = position - look_at
        np.testing.assert_allclose(offset / np.linalg.norm(offset), np.asarray(hint.direction)
                                   / np.linalg.norm(hint.direction), atol=1e-6)
        assert np.linalg.norm(offset) <= hint.distance + 1e-9
        # ...every drawn body, the dragged arrow and the gizmo in the view left of the panel, filling most of it (a
        # third before), centred there.
        points = frame.framed(session._dragged)  # the bodies, the dragged arrow, the gizmo's handles
        u, v = project(camera, points)
        w, h = camera.image_width, camera.image_height
        free = w - PANEL_WIDTH_PX
        assert (u >= 0).all() and (u <= free).all() and (v >= 0).all() and (v <= h).all(), (u, v)
        span = max((u.max() - u.min()) / free, (v.max() - v.min()) / h)
        assert span >= 0.6, f"{env_name}: the framed bodies span {span:.0%} of the view"
        assert (u.max() + u.min()) / 2 == pytest.approx(free / 2, abs=0.03 * free)
        assert (v.max() + v.min()) / 2 == pytest.approx(h / 2, abs=0.03 * h)


def test_every_registered_scene_is_in_the_3d_scene(scene: SceneServer) -> None:
    assert scene_envs() == ENV_NAMES
    for name in ENV_NAMES:
        assert make_env(name).view.interactive


def test_the_scene_lists_only_scenes_with_a_drag_and_refuses_the_others(scene: SceneServer) -> None:
    client, session = connect(scene)
    with client:
        dropdown = client.wait_for(lambda m: m.type == "GuiDropdownMessage" and m.body["props"]["label"] == "Scene")
        shown = list(dropdown.body["props"]["options"])
        assert shown == [n for n in ENV_NAMES if make_env(n).view.interactive] == list(scene_envs())
        assert shown[:2] == ["tower2d", "tower3d"]
        later = [n for n in ENV_NAMES if n not in shown]
        if later:  # the arms, once registered: the panel says they come later
            assert all(n in dropdown.body["props"]["hint"] for n in later)
            before = send_value(client, "GuiDropdownMessage", "Scene", {"value": later[0]})
            notification(client, "no drag interaction in the 3-D scene yet", after=before)
            time.sleep(0.3)
            assert session._env_name == "tower2d"



def test_the_hint_stays_and_the_legend_and_colours_are_the_palettes(scene: SceneServer) -> None:
    client, session = connect(scene)
    with client:
        drag_and_plan(client, session, np.array([15.0, 0.0, 10.0]))
        assert "Drag the gizmo" in session.panel.hint.content  # not overwritten by the plan's readout
        status = session.panel.status.content
        assert "Drag the gizmo" not in status and "model transitions" in status
        legend = client.wait_for(lambda m: m.type == "GuiHtmlMessage").body["props"]["content"]
        for entry in LEGEND:
            assert entry.label in legend and entry.meaning in legend
            assert hex_colour(entry.rgb if entry.label != "iterates" else RAMP_STOPS[0]) in legend
        # The plot's axes are labelled and leave room for their tick values.
        plot = client.wait_for(lambda m: m.type == "GuiUplotMessage").body["props"]
        assert [a["label"] for a in plot["axes"]] == ["ascent step", "predicted log loss"]
        assert plot["axes"][1]["size"] >= 50
        # Scene colours: the palette's, none of them the gizmo's red, green or blue.
        def colours(name: str, kind: str) -> set[tuple[int, ...]]:
            found = [m for m in client.messages if m.name == name and m.type == kind][-1].body["props"]["colors"]
            return {tuple(int(c) for c in rgb) for rgb in np.asarray(found).reshape(-1, 3)}

        assert colours("/force/dragged", "ArrowMessage") == {USER_RGB}
        assert colours("/force/chosen", "ArrowMessage") == {CHOSEN_RGB}
        assert colours("/pre/path", "LineSegmentsMessage") == {PRE_RGB}
        assert colours("/post/path", "LineSegmentsMessage") == {POST_PATH_RGB}
        assert colours("/pre/model_path", "LineSegmentsMessage") == {GHOST_RGB}
        ghost = next(m for m in client.messages if m.name == "/pre/model/box0/box0" and "props" in m.body).body["props"]
        pre = next(m for m in client.messages if m.name == "/pre/mujoco/box0/box0" and "props" in m.body).body["props"]
        assert ghost["wireframe"] and tuple(ghost["color"]) == GHOST_RGB
        assert not pre["wireframe"] and pre["opacity"] < 0.5
        assert max(pre["color"]) - min(pre["color"]) < 40  # grey


