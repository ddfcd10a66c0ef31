"""The interactive scene over viser's real websocket protocol: a drag and its plans, restarts, an arm's push, two
clients, failing models, the session's download and scrubbing (what it draws: test_scene_view.py)."""

from __future__ import annotations

import re
import subprocess
import time
from pathlib import Path

import numpy as np
import pytest
from viser import _messages

from app.recording import verify_rrd
from app.scene import SceneServer
from app.scene.drag import ARROW_LENGTH
from app.viewer import rerun_cli
from mpcu.envs.base import PushScene
from tests.scenes import (
    TIMEOUT_S,
    arrow_tips,
    choose_model,
    connect,
    drag_and_plan,
    drag_to,
    gui_uuid,
    send_value,
    wait_until,
)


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

