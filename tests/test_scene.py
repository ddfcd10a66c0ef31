"""The interactive scene over viser's real websocket protocol: what it draws, a drag and its plans."""

from __future__ import annotations

import math
import re
import subprocess
import time
from collections.abc import Iterator
from pathlib import Path

import mujoco
import numpy as np
import pytest
import viser
from viser import _messages

from app.palette import CHOSEN_RGB, GHOST_RGB, LEGEND, POST_PATH_RGB, PRE_RGB, RAMP_STOPS, USER_RGB, hex_colour
from app.recording import verify_rrd
from app.scene import SceneServer
from app.scene.drag import ARROW_LENGTH, PANEL_WIDTH_PX, scene_envs
from app.scene.geometry import BodySet, Style, add_static
from app.scene.server import link_cookie, link_params
from app.viewer import rerun_cli
from mpcu.envs import ENV_NAMES, make_env
from mpcu.envs.base import PushScene
from tests.scenes import (
    TIMEOUT_S,
    arrow_tips,
    choose_model,
    connect,
    drag_and_plan,
    drag_to,
    gui_uuid,
    notification,
    scene_server,
    send_value,
    wait_until,
)


@pytest.fixture(scope="module")
def scene(tmp_path_factory: pytest.TempPathFactory) -> Iterator[SceneServer]:
    yield from scene_server(tmp_path_factory)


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
        np.testing.assert_allclose(record.pre.action, [[force[0], force[2]]], atol=1e-9)  # the action is (fx, fz)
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
        readout = session.panel.readout.content
        assert "post-MPCu" in readout
        # One row per scene event and the objects moved, out of the scene's targets (the three boxes).
        for row in ("| objects moved |", "| toppled |", "| contact |", "| interaction |"):
            assert row in readout, readout
        assert re.search(r"\| objects moved \| [0-3] of 3", readout), readout
        assert f"fx {force[0]:.1f}, fz {force[2]:.1f}" in readout, readout


def test_the_drag_changes_the_chosen_force(scene: SceneServer) -> None:
    """The drag is the experiment: with the default single ascent, two different drags give two different chosen
    forces, each the best iterate of the ascent that started at that drag, and that is what the screen shows."""
    client, session = connect(scene)
    with client:
        assert session.panel.probe_config().restarts == 1
        chosen = []
        for force in (np.array([-22.0, 0.0, 6.0]), np.array([18.0, 0.0, 14.0])):
            plans = session.plans_done
            before, _ = drag_to(client, session, force)
            wait_until(lambda: session.plans_done > plans)  # noqa: B023 - called before the loop moves on
            record = session.recorder.plans[-1]
            np.testing.assert_allclose(record.iterates[0], force, atol=1e-5)  # the ascent starts at the drag...
            best = int(np.argmax(record.iterate_scores))
            np.testing.assert_allclose(record.chosen, record.iterates[best], atol=1e-5)  # ...and ends at MPCu's force
            assert record.post.predicted_log_error == pytest.approx(float(record.iterate_scores[best]), abs=1e-3)
            # On screen: the chosen arrow, and the curiosity plot of that same ascent.
            shown = client.created("/post/path", after=before, timeout_s=TIMEOUT_S)  # drawn just after the choice
            arrow = [m for m in client.messages[before:client.messages.index(shown)]
                     if m.name == "/force/chosen" and m.type == "ArrowMessage"][-1]
            np.testing.assert_allclose(arrow_tips(arrow)[0],
                                       session.drawing.centre + record.chosen * ARROW_LENGTH / 30.0, atol=1e-5)
            steps, yours = session.panel.curiosity.data[:2]
            np.testing.assert_allclose(yours, record.iterate_scores, atol=1e-9)
            np.testing.assert_array_equal(steps, np.arange(len(record.iterate_scores)))
            assert "the ascent from your action" in session.panel.status.content
            chosen.append(record.chosen)
        assert np.linalg.norm(chosen[0] - chosen[1]) > 1.0, chosen


def test_restarts_are_opt_in_and_the_plot_shows_yours_beside_the_winner(scene: SceneServer) -> None:
    client, session = connect(scene)
    with client:
        slider = client.wait_for(lambda m: m.type == "GuiSliderMessage" and m.body["props"]["label"] == "Restarts")
        assert slider.body["value"] == 1
        assert [s["label"] for s in session.panel.curiosity.series] == ["ascent step", "your ascent"]
        plans = session.plans_done
        send_value(client, "GuiSliderMessage", "Restarts", {"value": 32})
        wait_until(lambda: session.plans_done > plans and session.panel.probe_config().restarts == 32)
        # Weak pushes away from the tower: the ascent from one of them should lose to a random restart.
        away = session.drawing.centre - session._probe.initial_states[1, 0:3]  # type: ignore[union-attr]
        away = np.array([np.sign(away[0]), 0.0, 0.3])
        for size in (1.0, 2.0, 4.0, 0.5):
            drag_and_plan(client, session, away * size)
            assert session._result is not None
            plan = session._result[0]
            if plan.best_restart != 0:
                break
        assert plan.best_restart != 0, "every ascent from a weak push away from the tower won"
        labels = [s["label"] for s in session.panel.curiosity.series]
        assert labels == ["ascent step", "your ascent", f"winner (restart {plan.best_restart})"]
        _, yours, winner = session.panel.curiosity.data
        assert plan.all_scores is not None
        np.testing.assert_allclose(yours, plan.all_scores[:, 0].double().numpy(), atol=1e-9)
        np.testing.assert_allclose(winner, plan.iterate_scores.double().numpy(), atol=1e-9)
        assert f"restart {plan.best_restart} of 32" in session.panel.status.content
        assert session._dragged is not None
        np.testing.assert_allclose(session.recorder.plans[-1].iterates[0], session._dragged, atol=1e-5)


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


def test_an_arm_drag_ascends_from_its_push_and_plays_both_trajectories(scene: SceneServer, tmp_path: Path) -> None:
    for env_name in ("arm2d", "arm3d"):
        client, session = connect(scene, f"env={env_name}")
        with client:
            frame = session._frame_of
            assert frame is not None and frame.prefix == "/push" and isinstance(frame.env, PushScene)
            env, probe = frame.env, frame.probe
            # The gizmo sits at the end effector's point, where the push acts.
            gizmo = [m for m in client.messages if m.type == "TransformControlsMessage"][-1]
            assert gizmo.name == "/push/gizmo"
            tip0 = env.forward_kinematics(probe.initial_states)[2]
            np.testing.assert_allclose(session.drawing.centre, tip0, atol=1e-12)
            push = np.array([2.5, -1.5, 0.0]) if env.view.planar else np.array([4.0, -3.0, 2.0])
            plans, before = session.plans_done, client.count()
            tip = session.drawing.centre + push * session.drawing.arrow_scale
            released = client.drag(tuple(float(v) for v in tip), name="/push/gizmo",  # type: ignore[arg-type]
                                   owner=str(session.client.client_id))
            shown = client.created("/post/path", after=before, timeout_s=TIMEOUT_S)
            wait_until(lambda: session.plans_done > plans)  # noqa: B023
            record = session.recorder.plans[-1]
            np.testing.assert_allclose(record.dragged, push, atol=1e-9)
            np.testing.assert_allclose(record.pre.action, env.push_to_torques(probe.layout, push[None])[0], atol=1e-9)
            # Each iterate is drawn as the end-effector path the dynamics model predicts for its torques.
            k, steps = session.panel.probe_config().iterations, env.action_space.steps
            assert record.iterates.shape == (k, steps + 1, 3)
            np.testing.assert_allclose(record.iterates[0],
                                       env.forward_kinematics(probe.predict(record.pre.action[None]))[2][0], atol=1e-6)
            np.testing.assert_allclose(record.iterates[:, 0], np.tile(tip0, (k, 1)), atol=1e-4)  # from the end effector
            # They animate: one path at the release, then more, up to all k, before the trajectories appear.
            drawn = [m for m in client.messages[before:client.messages.index(shown)]
                     if m.name == "/push/iterates" and "props" in m.body]
            counts = [len(np.asarray(m.body["props"]["points"])) // (6 * steps) for m in drawn]
            assert counts[0] == 1 and counts[-1] == k and len(set(counts)) >= 3, counts
            assert drawn[0].at - released < 5.0
            last = np.asarray(drawn[-1].body["props"]["points"], dtype=float).reshape(-1, 2, 3)
            np.testing.assert_allclose(last[:steps, 0], record.iterates[0, :-1], atol=1e-5)
            # MPCu's torques: the best iterate of the ascent from the push, more curious than the push.
            assert record.post.predicted_log_error >= record.pre.predicted_log_error - 1e-6
            np.testing.assert_allclose(record.chosen, record.iterates[int(np.argmax(record.iterate_scores))], atol=1e-5)
            # The trajectories: MuJoCo's end-effector path, and the arm's links moving in playback.
            path = np.asarray(shown.body["props"]["points"], dtype=float).reshape(-1, 2, 3)
            np.testing.assert_allclose(path[:, 0], env.forward_kinematics(record.post.true_states)[2][:-1], atol=1e-5)
            link = env.arm_bodies[-1]
            moved = client.wait_for(lambda m: m.type == "SetPositionMessage" and m.name == f"/post/mujoco/{link}",  # noqa: B023
                                    after=before, timeout_s=TIMEOUT_S)
            assert moved.at >= released
            # Per-joint torque plots, pre beside post.
            plots = session.panel.torque_plots
            assert len(plots) == env.action_space.dim and session.panel.torques_folder.visible
            for j, plot in enumerate(plots):
                times, pre, post = plot.data
                np.testing.assert_allclose(times, np.arange(steps) * env.control_dt, atol=1e-12)
                np.testing.assert_allclose(pre, record.pre.action[:, j], atol=1e-12)
                np.testing.assert_allclose(post, record.post.action[:, j], atol=1e-12)
            assert "end effector" in session.panel.hint.content
            if env_name == "arm2d":  # the plan's recording: the end-effector paths and both trajectories
                rrd = tmp_path / "arm.rrd"
                rrd.write_bytes(session.recorder.export())
                verify_rrd(rrd)
                printed = subprocess.run([str(rerun_cli()), "rrd", "print", str(rrd)], capture_output=True, text=True,
                                         timeout=120, check=True).stdout
                for entity in ("push/iterates", "push/chosen", "push/dragged", "post/mujoco", "pre/model"):
                    assert re.search(rf"/plans/\d+/{entity}", printed), entity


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


def test_the_planar_drag_stays_in_plane_and_the_force_is_clamped(scene: SceneServer) -> None:
    client, session = connect(scene)
    with client:
        drag_and_plan(client, session, np.array([80.0, 40.0, 60.0]))  # off-plane and past max_force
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
        drag_and_plan(other, other_session, np.array([12.0, 0.0, 12.0]))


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
        drag_and_plan(again, fresh, np.array([-25.0, 0.0, 5.0]))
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
        before, plans = client.count(), session.plans_done
        client.send(_messages.GuiUpdateMessage(gui_uuid(client, "GuiDropdownMessage", "Scene"), {"value": "tower3d"}))
        # The count, not the record: the record is logged a moment before the count moves, and a drag read
        # against the old count would take the new layout's own plan for the drag's.
        wait_until(lambda: session.plans_done > plans and session.recorder.plans[-1].env == "tower3d")
        gizmo = [m for m in client.messages[before:] if m.type == "TransformControlsMessage"][-1]
        assert gizmo.body["props"]["active_axes"] == [True, True, True]
        force = np.array([10.0, -12.0, 8.0])
        drag_and_plan(client, session, force)
        np.testing.assert_allclose(session.recorder.plans[-1].dragged, force, atol=1e-9)
        assert session.recorder.plans[-1].model == "default-tower3d"
        centre = session.drawing.centre.copy()
        plans = session.plans_done
        client.send(_messages.GuiUpdateMessage(gui_uuid(client, "GuiButtonMessage", "Randomise layout"),
                                               {"value": True}))
        wait_until(lambda: session.plans_done > plans)
        assert not np.allclose(session.drawing.centre, centre)

