"""Where the model is wrong (mpcu.plan.errormap): curiosity beside the actual error, real MuJoCo, shipped models."""

from __future__ import annotations

import copy
import io
import math
import threading
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import numpy as np
import pytest
import rerun as rr
import torch
from PIL import Image
from viser import _messages

from app.recording import verify_rrd
from app.scene import ModelCatalog, SceneServer
from app.scene.client import SceneClient
from app.scene.errormap import marks_of, render
from mpcu.envs import ENV_NAMES, Env, Layout, make_env
from mpcu.learn.models import TrainedModels, pose_error, row_scales, to_model_state
from mpcu.plan.errormap import MAX_CELLS, ErrorMap, action_grid, error_map
from mpcu.plan.probe import NonFiniteError, Probe
from mpcu.sim import simulate
from mpcu.storage import default_run_dir, load_run
from tests.scenes import TIMEOUT_S, connect, drag_and_plan, drag_to, gui_uuid, wait_until
from tests.support import Array

_MODELS: dict[str, TrainedModels] = {}


def shipped(env: str) -> TrainedModels:
    """The scene's shipped model, loaded once per test run."""
    if env not in _MODELS:
        _MODELS[env] = load_run(default_run_dir(env))
    return _MODELS[env]


def layout_of(env: Env, seed: int) -> Layout:
    return env.sample_layouts(1, generator=np.random.default_rng(seed))


def map_of(env: Env, layout: Layout, resolution: tuple[int, int], centre: Array | None = None) -> ErrorMap:
    models = shipped(env.name)
    return error_map(env, models.dynamics, models.curiosity, layout, centre_action=centre, resolution=resolution,
                     simulator=None)


def hand_log_error(env: Env, models: TrainedModels, layout: Layout, action: Array) -> float:
    """The dynamics model's ``log`` mean one-step pose error on MuJoCo's trajectory of one action ``[H, A]``,
    simulated alone and computed without :mod:`mpcu.learn.targets`: every transition predicted from the true state,
    the paper's pose error per row (in the rows' own units), averaged over rows and control steps."""
    qpos, qvel = env.initial_qpos_qvel(layout)
    states = simulate(env, qpos, qvel, np.asarray(action)[None], nthread=1).states[0]  # [T + 1, N, 13]
    model = to_model_state(torch.from_numpy(states).float())  # [T + 1, N, 15]
    per_step = env.action_space.per_step(torch.from_numpy(np.asarray(action)[None]).float())[0]  # [T, A]
    with torch.no_grad():
        predicted = models.dynamics.step(model[:-1], per_step)
        error = pose_error(predicted, model[1:], length_scale=row_scales(models.config))  # [T, N]
    return math.log(float(error.mean()))


@pytest.mark.parametrize("name", ENV_NAMES)
def test_a_map_has_its_shapes_finite_values_and_feasible_actions(name: str) -> None:
    env = make_env(name)
    space = env.action_space
    result = map_of(env, layout_of(env, 1), (5, 4))
    assert result.env == name and result.shape == (5, 4)
    assert result.grid.actions.shape == (20, space.horizon, space.dim)
    space.check(result.grid.actions)
    for values in (result.predicted, result.actual):
        assert values.shape == (5, 4) and np.all(np.isfinite(values))
    assert result.moved.shape == (5, 4) and result.moved.dtype == np.bool_
    for axis, n in zip(result.axes, (5, 4), strict=True):
        assert axis.values.shape == (n,) and axis.low < axis.values[0] < axis.values[-1] < axis.high
        assert axis.name and axis.unit and axis.description
    assert -1.0 <= result.spearman <= 1.0
    # The grid's actions are distinct: a slice, not one action repeated.
    assert len(np.unique(result.grid.actions.reshape(20, -1).round(9), axis=0)) == 20


@pytest.mark.parametrize("name", ENV_NAMES)
def test_a_grid_point_is_that_action_simulated_alone(name: str) -> None:
    """The actual error of one cell equals the error of its action simulated on its own and computed by hand; the
    predicted one equals the probe's curiosity of that action; both equal what the probe's trial reports."""
    env = make_env(name)
    models = shipped(name)
    layout = layout_of(env, 2)
    result = map_of(env, layout, (4, 3))
    i, j = 2, 1
    action = result.grid.actions[i * 3 + j]
    assert result.actual[i, j] == pytest.approx(hand_log_error(env, models, layout, action), abs=1e-4)
    with Probe(env, models, layout) as probe:
        assert result.predicted[i, j] == pytest.approx(float(probe.curiosity(action[None])[0]), abs=1e-4)
        trial = probe.trials(action[None])[0]
        assert result.actual[i, j] == pytest.approx(trial.actual_log_error, abs=1e-4)
        assert bool(result.moved[i, j]) == trial.interacted
        # The probe's face of the same map: the same numbers from its own simulator.
        again = probe.error_map(resolution=(4, 3))
    np.testing.assert_allclose(again.actual, result.actual, atol=1e-5)
    np.testing.assert_allclose(again.predicted, result.predicted, atol=1e-5)


def test_the_tower2d_slice_is_angle_by_magnitude() -> None:
    env = make_env("tower2d")
    grid = action_grid(env, resolution=(8, 4))
    angle, magnitude = grid.axes
    assert (angle.name, angle.unit, magnitude.name, magnitude.unit) == ("angle", "deg", "magnitude", "N")
    assert (angle.low, angle.high, magnitude.low, magnitude.high) == (-180.0, 180.0, 0.0, 30.0)
    for i, a in enumerate(angle.values):
        for j, f in enumerate(magnitude.values):
            action = grid.actions[i * 4 + j]
            np.testing.assert_allclose(action[0], f * np.array([math.cos(math.radians(a)), math.sin(math.radians(a))]))
            located = grid.locate(action)
            assert located is not None and located == pytest.approx((a, f))
    assert grid.locate(np.zeros((1, 2))) is None  # no direction, no place on the map


def test_the_tower3d_slice_is_every_direction_at_full_force() -> None:
    env = make_env("tower3d")
    grid = action_grid(env, resolution=(6, 5))
    azimuth, elevation = grid.axes
    assert (azimuth.name, elevation.name, elevation.low, elevation.high) == ("azimuth", "elevation", -90.0, 90.0)
    np.testing.assert_allclose(np.linalg.norm(grid.actions[:, 0], axis=-1), 30.0)
    world = grid.actions[:, 0] @ np.asarray(env.view.action_axes)
    up = world[:, 2] / 30.0
    np.testing.assert_allclose(up, np.repeat(np.sin(np.radians(elevation.values))[None], 6, 0).reshape(-1))
    for k in (0, 7, 29):
        located = grid.locate(grid.actions[k])
        assert located is not None and located == pytest.approx((azimuth.values[k // 5], elevation.values[k % 5]))


@pytest.mark.parametrize("name", ["arm2d", "arm3d"])
def test_an_arm_slice_is_a_plane_through_the_initial_action(name: str) -> None:
    """Two joints (the strongest) get constant offsets over the horizon, the others keep the centre's torques."""
    env = make_env(name)
    space = env.action_space
    limits = np.asarray(space.limit)
    centre = 0.3 * np.asarray(space.sample(1, generator=torch.Generator().manual_seed(5), dtype=torch.float64))[0]
    grid = action_grid(env, centre_action=centre, resolution=(6, 6))
    j0, j1 = grid.joints
    assert set(grid.joints) == set(np.argsort(-limits, kind="stable")[:2].tolist()) and j0 < j1
    assert [a.name for a in grid.axes] == [space.names[j0], space.names[j1]]
    assert grid.axes[0].high == limits[j0] and grid.axes[1].low == -limits[j1]
    offsets = grid.actions - centre[None]
    others = [k for k in range(space.dim) if k not in (j0, j1)]
    np.testing.assert_allclose(offsets[..., others], 0.0, atol=1e-12)
    # Where the projection onto the box does not clip, the offset is the cell's, at every action step.
    k = 2 * 6 + 3
    expected = np.clip(centre[:, [j0, j1]] + [grid.axes[0].values[2], grid.axes[1].values[3]],
                       -limits[[j0, j1]], limits[[j0, j1]])
    np.testing.assert_allclose(grid.actions[k][:, [j0, j1]], expected)
    assert grid.locate(centre) == (0.0, 0.0)
    with pytest.raises(ValueError, match="centre_action"):
        action_grid(env, centre_action=np.zeros((1, space.dim)))


def test_bad_resolutions_and_layouts_are_refused() -> None:
    env = make_env("tower2d")
    for bad in ((1, 4), (4, MAX_CELLS + 1)):
        with pytest.raises(ValueError, match="resolution"):
            action_grid(env, resolution=bad)
    models = shipped("tower2d")
    two = env.sample_layouts(2, generator=np.random.default_rng(0))
    with pytest.raises(ValueError, match="one layout"):
        error_map(env, models.dynamics, models.curiosity, two, resolution=(2, 2))


def test_a_non_finite_curiosity_model_is_reported() -> None:
    env = make_env("tower2d")
    broken = copy.deepcopy(shipped("tower2d"))
    with torch.no_grad():
        next(broken.curiosity.net.parameters()).fill_(math.nan)
    with pytest.raises(NonFiniteError, match="curiosity"):
        error_map(env, broken.dynamics, broken.curiosity, layout_of(env, 0), resolution=(3, 3))


def _tower_side_layouts(env: Env) -> list[Layout]:
    """Two layouts, the ball left of the tower in one and right of it in the other."""
    found: dict[bool, Layout] = {}
    for seed in range(50):
        layout = layout_of(env, seed)
        found.setdefault(bool(layout["tower"][0, 0] > layout["ball"][0, 0]), layout)
        if len(found) == 2:
            return list(found.values())
    raise AssertionError("no layouts on both sides")


def test_the_tower2d_model_is_wrong_toward_the_tower() -> None:
    """A physical fact the map must show: strong pushes at the tower topple or shift boxes, and the shipped model
    errs more on those than on the ball rolling away alone."""
    env = make_env("tower2d")
    for layout in _tower_side_layouts(env):
        result = map_of(env, layout, (16, 8))
        angle, magnitude = (a.values for a in result.axes)
        toward = 0.0 if layout["tower"][0, 0] > layout["ball"][0, 0] else 180.0
        off = np.abs((angle - toward + 180.0) % 360.0 - 180.0)  # degrees from straight at the tower
        strong = magnitude >= magnitude.max() / 2
        at = (off <= 45.0)[:, None] & strong[None]
        away = (off >= 135.0)[:, None] & strong[None]
        assert result.moved[at].mean() > 0.5 and not result.moved[away].any()
        assert result.actual[at].mean() > result.actual[away].mean() + 0.5  # over 1.6x the error
        assert result.predicted[at].mean() > result.predicted[away].mean() + 0.5  # and curiosity knows it


def test_curiosity_ranks_the_tower2d_map() -> None:
    """The shipped tower2d model's curiosity orders the slice as its actual error does (measured: 0.96 to 0.98)."""
    env = make_env("tower2d")
    for layout in _tower_side_layouts(env):
        assert map_of(env, layout, (16, 8)).spearman > 0.8


# -- the 3-D scene: the toggle, the panel's image, the session's recording ------------------------------------------
@pytest.fixture(scope="module")
def scene(tmp_path_factory: pytest.TempPathFactory) -> Iterator[SceneServer]:
    """A real viser server on a free loopback port offering the shipped models."""
    def models(env: str) -> list[tuple[str, str]]:
        return [(f"default-{env}", "shipped")]

    def resolve(model_id: str, env: str) -> Path:
        return default_run_dir(env)

    server = SceneServer(ModelCatalog(models, resolve), port=0,
                         sessions_dir=tmp_path_factory.mktemp("errormap") / "sessions").start()
    try:
        yield server
    finally:
        server.stop()


def toggle(client: SceneClient, on: bool) -> None:
    client.send(_messages.GuiUpdateMessage(gui_uuid(client, "GuiCheckboxMessage", "Error map"), {"value": on}))


def last_image(client: SceneClient, uuid: str) -> np.ndarray:
    """The last PNG the server sent the panel's error-map image, decoded ``[h, w, 3]``."""
    client.wait_for(lambda m: m.type == "GuiUpdateMessage" and m.body.get("uuid") == uuid
                    and "_data" in m.body.get("updates", {}), timeout_s=TIMEOUT_S)
    message = [m for m in client.messages if m.type == "GuiUpdateMessage" and m.body.get("uuid") == uuid
               and "_data" in m.body.get("updates", {})][-1]
    assert message.body["updates"].get("_format", "png") == "png"
    return np.asarray(Image.open(io.BytesIO(bytes(message.body["updates"]["_data"]))).convert("RGB"))


def visibility_update(client: SceneClient, uuid: str, *, after: int) -> bool:
    message = client.wait_for(lambda m: m.type == "GuiUpdateMessage" and m.body.get("uuid") == uuid
                              and "visible" in m.body.get("updates", {}), after=after, timeout_s=TIMEOUT_S)
    return bool(message.body["updates"]["visible"])


def test_the_scene_draws_the_map_off_its_thread_and_records_it(scene: SceneServer, tmp_path: Path) -> None:
    client, session = connect(scene)
    with client:
        view = session.error_maps
        image = gui_uuid(client, "GuiImageMessage", "error map")
        assert view.maps_done == 0 and view.map is None  # nothing is computed until asked
        plans = session.plans_done
        toggle(client, True)
        # A drag right after the tick is planned while the map is computed (576 scenarios, seconds): the session's
        # thread never waits on the map.
        drag_to(client, session, np.array([-20.0, 0.0, 6.0]))
        wait_until(lambda: session.plans_done > plans)
        assert view.maps_done == 0
        wait_until(lambda: view.maps_done == 1 and view.images_sent == 1)
        result = view.map
        assert result is not None and result.env == "tower2d" and result.shape == (24, 24)
        # The browser gets exactly the rendered map with your action and MPCu's choice marked.
        plan = session.recorder.plans[-1]
        marks = marks_of(result, plan.pre.action, plan.post.action)
        assert [m.label for m in marks] == ["your action", "MPCu's choice"]
        expected = render(result, marks)
        wait_until(lambda: np.array_equal(last_image(client, image), expected))  # the message may trail the count
        assert marks[0].at == pytest.approx((math.degrees(math.atan2(6.0, -20.0)), math.hypot(20.0, 6.0)))
        assert "Spearman" in view.text.content and view.image.visible
        # It is the map of the session's layout and model: one cell against MuJoCo and the model directly.
        assert session._probe is not None
        with Probe("tower2d", shipped("tower2d"), session._probe.layout) as probe:
            trial = probe.trials(result.grid.actions[5 * 24 + 20][None])[0]
        assert result.actual[5, 20] == pytest.approx(trial.actual_log_error, abs=1e-4)
        # Another drag moves the marks; the slice (every direction, every magnitude) is not computed again.
        drag_and_plan(client, session, np.array([25.0, 0.0, 3.0]))
        wait_until(lambda: view.images_sent == 2)
        plan = session.recorder.plans[-1]
        expected = render(result, marks_of(result, plan.pre.action, plan.post.action))
        wait_until(lambda: np.array_equal(last_image(client, image), expected))
        assert view.maps_done == 1
        # Unticked: hidden.
        before = client.count()
        toggle(client, False)
        assert visibility_update(client, image, after=before) is False
        # The session's recording has both maps (raw values and the scene's image), the marks and the text.
        path = tmp_path / "session.rrd"
        path.write_bytes(session.recorder.export())
    verify_rrd(path)
    stored: dict[str, Any] = {chunk.entity_path: chunk.to_record_batch() for chunk in rr.chunk.RrdReader(path).stream()
                              if chunk.entity_path.startswith("/error_maps/")}
    for name, values in (("predicted", result.predicted), ("actual", result.actual)):
        tensor = stored[f"/error_maps/0/{name}/values"].column("Tensor:data").to_pylist()[0][0]
        assert tensor["shape"] == [24, 24] and tensor["names"] == ["angle (deg)", "magnitude (N)"]
        np.testing.assert_allclose(np.asarray(tensor["buffer"]).reshape(24, 24), values)
        labels = stored[f"/error_maps/0/{name}/marks"].column("Points2D:labels").to_pylist()[0]
        assert labels == ["your action", "MPCu's choice"]
        assert f"/error_maps/0/{name}" in stored  # the image
    text = stored["/error_maps/0/summary"].column("TextDocument:text").to_pylist()[0][0]
    assert "Spearman" in text and "angle from +fx toward +fz" in text


def test_an_arm_map_goes_through_the_dragged_push(scene: SceneServer) -> None:
    """For an arm the slice is a plane through your torques: each new push is a new map."""
    client, session = connect(scene, "env=arm2d")
    with client:
        view = session.error_maps
        toggle(client, True)
        wait_until(lambda: view.maps_done == 1 and view.images_sent == 1)
        result = view.map
        assert result is not None and result.env == "arm2d"
        np.testing.assert_allclose(result.grid.centre, session.recorder.plans[-1].pre.action)
        plans = session.plans_done
        tip = session.drawing.centre + np.array([2.0, 2.0, 0.0]) * session.drawing.arrow_scale
        client.drag(tuple(float(v) for v in tip), name="/push/gizmo",  # type: ignore[arg-type]
                    owner=str(session.client.client_id))
        wait_until(lambda: session.plans_done > plans and view.maps_done == 2 and view.images_sent == 2)
        again = view.map
        assert again is not None and again is not result
        np.testing.assert_allclose(again.grid.centre, session.recorder.plans[-1].pre.action)
        assert not np.allclose(again.grid.centre, result.grid.centre)
        name = f"scene-errormap-{session.client.client_id}"
        assert any(t.name == name for t in threading.enumerate())
    # The map's thread ends with the session.
    wait_until(lambda: session.recorder.closed and not any(t.name == name for t in threading.enumerate()))
