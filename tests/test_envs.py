"""Scenes (mpcu.envs) and ground-truth simulation (mpcu.sim): the contract for every scene, then the towers."""

from __future__ import annotations

import json

import mujoco
import numpy as np
import pytest
import torch

from mpcu.data import sample_actions
from mpcu.envs import ENV_NAMES, REGISTRY, Layout, TowerEnv, make_env
from mpcu.envs.base import Env
from mpcu.sim import Simulator, simulate
from mpcu.state import ANGVEL, CATEGORY, LINVEL, N_FEATURES, POS, RPY, Category, rpy_to_rot6d
from tests.support import Array, plain_replay

TOWERS = ("tower2d", "tower3d")
CONTRACT_EXPORT_KEYS = {"mjcf", "rows", "action_space", "timestep", "control_dt", "layout_fields", "replay"}
EXPORT_KEYS = CONTRACT_EXPORT_KEYS | {"ball_body", "box_bodies", "box_edge", "push_duration", "horizon", "max_force"}


def _scenarios(env: Env, n: int, seed: int) -> tuple[Array, Array, Array]:
    rng = np.random.default_rng(seed)
    layout = env.sample_layouts(n, generator=rng)
    qpos, qvel = env.initial_qpos_qvel(layout)
    return qpos, qvel, sample_actions(n, env, generator=torch.Generator().manual_seed(seed))


def _tower(name: str) -> TowerEnv:
    env = make_env(name)
    assert isinstance(env, TowerEnv)
    return env


def _forces(action: Array) -> Array:
    """One-step actions ``[B, 1, A]`` from forces ``[B, A]``."""
    return np.asarray(action)[:, None, :]


def _world(env: TowerEnv, action: Array) -> Array:
    return np.asarray(np.asarray(action)[:, 0] @ np.asarray(env.view.action_axes))


def _touching(env: TowerEnv) -> float:
    """Centre distance of a ball that just does not touch the tower."""
    return env.config.box_edge / 2 + env.config.ball_radius + env.config.min_gap


def test_registry_lists_every_scene_and_rejects_unknown() -> None:
    assert set(ENV_NAMES) >= {"tower2d", "tower3d"}
    assert tuple(REGISTRY) == ENV_NAMES
    with pytest.raises(ValueError, match="tower2d"):
        make_env("no-such-scene")


@pytest.mark.parametrize("env_name", ENV_NAMES)
def test_every_scene_honours_the_contract(env_name: str) -> None:
    env = make_env(env_name)
    space = env.action_space
    assert env.name == env_name and make_env(env_name) is env
    assert env.model.nu == space.dim
    assert len(env.rows) == env.n_objects == len(env.categories)
    assert env.targets and all(env.rows[i].kind == "body" for i in env.targets)
    # The rows the action acts on are the bodies its actuators' joints move (the ball; each joint's link).
    assert env.actuated and not set(env.actuated) & set(env.targets)
    driven = {int(env.model.jnt_bodyid[env.model.actuator_trnid[a, 0]]) for a in range(space.dim)}
    assert all(env.model.actuator_trntype[a] == mujoco.mjtTrn.mjTRN_JOINT for a in range(space.dim))
    assert driven == {mujoco.mj_name2id(env.model, mujoco.mjtObj.mjOBJ_BODY, env.rows[i].body) for i in env.actuated}
    assert all(r.size > 0 for r in env.rows)
    assert all(mujoco.mj_name2id(env.model, mujoco.mjtObj.mjOBJ_BODY, r.body) >= 0 for r in env.rows)
    assert mujoco.mj_name2id(env.model, mujoco.mjtObj.mjOBJ_BODY, env.view.actuated_body) >= 0
    assert env.steps_per_control * env.timestep == pytest.approx(env.control_dt)
    assert space.steps * env.control_dt == pytest.approx(env.horizon)
    assert space.horizon * space.hold <= space.steps
    assert env.view.planar == (env.view.plane_normal is not None)
    assert (env.view.action_axes is not None) == (env.view.initial_action == "force")
    if env.view.action_axes is not None:
        assert len(env.view.action_axes) == space.dim
    # Layouts: the scene's named arrays, valid, and the same seed gives the same ones.
    layout = env.sample_layouts(64, generator=np.random.default_rng(0))
    assert {k: v.shape[1] for k, v in layout.items()} == env.layout_fields
    env.validate_layout(layout)
    again = env.sample_layouts(64, generator=np.random.default_rng(0))
    assert all(np.array_equal(layout[k], again[k]) for k in layout)
    # Actions: samples are feasible and differ; projection is idempotent and lands inside.
    actions = space.sample(256, generator=torch.Generator().manual_seed(0), dtype=torch.float64)
    assert actions.shape == (256, space.horizon, space.dim)
    space.check(actions.numpy())
    assert torch.equal(space.project(actions), actions)
    wild = actions * 10
    space.check(space.project(wild).numpy())
    with pytest.raises(ValueError, match="past the limit"):
        space.check(wild.numpy())
    with pytest.raises(ValueError, match="shape"):
        space.check(np.zeros((1, space.horizon + 1, space.dim)))
    with pytest.raises(ValueError, match="non-finite"):
        space.check(np.full((1, space.horizon, space.dim), np.nan))
    # to_ctrl: action step k over its documented physics steps, zero after the last one.
    ctrl = env.to_ctrl(actions[:3].numpy())
    per_action = space.hold * env.steps_per_control
    assert ctrl.shape == (3, space.steps * env.steps_per_control, env.model.nu)
    for k in range(space.horizon):
        np.testing.assert_allclose(ctrl[:, k * per_action : (k + 1) * per_action],
                                   np.broadcast_to(actions[:3, k : k + 1].numpy(), (3, per_action, space.dim)))
    assert not ctrl[:, space.horizon * per_action :].any()


@pytest.mark.parametrize("env_name", ENV_NAMES)
def test_every_scene_simulates_finite_states_of_its_rows(env_name: str) -> None:
    env = make_env(env_name)
    qpos, qvel, action = _scenarios(env, 24, seed=1)
    rollouts = simulate(env, qpos, qvel, action)
    t1 = env.action_space.steps + 1
    assert rollouts.states.shape == (24, t1, env.n_objects, N_FEATURES)
    assert np.isfinite(rollouts.states).all()
    np.testing.assert_array_equal(rollouts.qpos[:, 0], qpos)
    categories = np.broadcast_to(env.categories, (24, t1, env.n_objects))
    np.testing.assert_array_equal(rollouts.states[..., CATEGORY], categories)
    joints = [i for i, r in enumerate(env.rows) if r.kind == "joint"]
    assert all(env.rows[i].category == Category.JOINT for i in joints)
    # A joint row holds (q, dq) in features 0 and 3 only.
    others = [f for f in range(N_FEATURES - 1) if f not in (0, 3)]
    assert not rollouts.states[:, :, joints][..., others].any()
    outcome = env.measure(rollouts.states, rollouts.qpos)
    assert outcome.moved.shape == outcome.displacement.shape == (24, len(env.targets))
    assert set(outcome.rates()) >= {"interaction_rate", "multi_interaction_rate", "contact_rate"}
    assert outcome.take(3).moved.shape == (1, len(env.targets))


@pytest.mark.parametrize("env_name", ENV_NAMES)
def test_every_scene_exports_a_replay_plain_mujoco_matches(env_name: str) -> None:
    env = make_env(env_name)
    doc = json.loads(json.dumps(env.export()))
    assert set(doc) >= CONTRACT_EXPORT_KEYS
    model = mujoco.MjModel.from_xml_string(doc["mjcf"])
    assert model.nq == env.model.nq and model.nu == env.action_space.dim
    assert doc["action_space"] == env.action_space.describe()
    qpos, qvel, action = _scenarios(env, 2, seed=7)
    rollouts = simulate(env, qpos, qvel, action)
    for i in range(len(action)):
        np.testing.assert_allclose(plain_replay(doc, qpos[i], qvel[i], action[i]), rollouts.qpos[i], atol=1e-6)


@pytest.mark.parametrize("env_name", TOWERS)
def test_simulation_is_finite_and_physical(env_name: str) -> None:
    env = _tower(env_name)
    qpos, qvel, action = _scenarios(env, 48, seed=1)
    rollouts = simulate(env, qpos, qvel, action)
    b, t1 = 48, env.action_space.steps + 1
    assert rollouts.states.shape == (b, t1, env.n_objects, N_FEATURES)
    assert rollouts.qpos.shape == (b, t1, env.model.nq)
    assert rollouts.qvel.shape == (b, t1, env.model.nv)
    assert np.isfinite(rollouts.states).all()
    np.testing.assert_array_equal(rollouts.qpos[:, 0], qpos)
    categories = np.broadcast_to(env.categories, (b, t1, env.n_objects))
    np.testing.assert_array_equal(rollouts.states[..., CATEGORY], categories)
    # Nothing sinks through the floor. MuJoCo's soft contacts let a ball pushed down at full force
    # sink ~2 cm (measured 1.6 cm), so the bound is loose; boxes keep their centre above a third of an edge.
    z = rollouts.states[..., 2]
    assert z[..., 1:].min() > env.box_edge / 3
    assert z[..., 0].min() > 0.7 * env.config.ball_radius


@pytest.mark.parametrize("env_name", TOWERS)
def test_initial_scene_is_a_resting_tower(env_name: str) -> None:
    env = _tower(env_name)
    layout = env.sample_layouts(16, generator=np.random.default_rng(2))
    qpos, qvel = env.initial_qpos_qvel(layout)
    assert not qvel.any()
    boxes = env.box_positions(qpos)
    d = layout["tower"].shape[1]
    horizontal = boxes[..., [0]] if d == 1 else boxes[..., 0:2]
    # The bottom box sits exactly on the tower axis; the settled boxes above it within 1% of an edge.
    np.testing.assert_allclose(horizontal[:, 0], layout["tower"], atol=1e-9)
    np.testing.assert_allclose(horizontal, np.broadcast_to(layout["tower"][:, None, :], horizontal.shape), atol=1e-3)
    stacked = env.box_edge * (0.5 + np.arange(env.config.n_boxes))
    np.testing.assert_allclose(boxes[..., 2], np.broadcast_to(stacked, boxes[..., 2].shape), atol=2e-3)


@pytest.mark.parametrize("env_name", TOWERS)
def test_zero_force_leaves_scene_at_rest(env_name: str) -> None:
    env = _tower(env_name)
    qpos, qvel, _ = _scenarios(env, 32, seed=3)
    rollouts = simulate(env, qpos, qvel, np.zeros((32, 1, env.action_space.dim)))
    start, end = env.box_positions(rollouts.qpos[:, 0]), env.box_positions(rollouts.qpos[:, -1])
    assert np.linalg.norm(end - start, axis=-1).max() < 1e-3
    ball = rollouts.states[:, :, 0, POS]
    assert np.linalg.norm(ball[:, -1] - ball[:, 0], axis=-1).max() < 1e-3
    assert np.abs(rollouts.states[:, -1, :, LINVEL]).max() < 1e-2


@pytest.mark.parametrize("env_name", TOWERS)
def test_push_moves_ball_along_force(env_name: str) -> None:
    env = _tower(env_name)
    rng = np.random.default_rng(4)
    n = 64
    layout = env.sample_layouts(n, generator=rng)
    qpos, qvel = env.initial_qpos_qvel(layout)
    direction = rng.normal(size=(n, env.action_space.dim))
    direction[:, -1] = np.abs(direction[:, -1])  # never into the floor, which would hold the ball
    direction /= np.linalg.norm(direction, axis=-1, keepdims=True)
    action = _forces(direction * env.max_force * rng.uniform(0.3, 1.0, size=(n, 1)))
    rollouts = simulate(env, qpos, qvel, action)
    world = _world(env, action)
    # While the force acts (the ball may bounce off the tower later).
    moved = rollouts.states[:, env.action_space.hold, 0, POS] - rollouts.states[:, 0, 0, POS]
    assert np.linalg.norm(moved, axis=-1).min() > 1e-3
    assert ((moved * world).sum(-1) > 0).all()
    # A horizontal push moves the ball almost exactly along it.
    horizontal = direction.copy()
    horizontal[:, -1] = 0.0
    horizontal /= np.linalg.norm(horizontal, axis=-1, keepdims=True)
    rollouts = simulate(env, qpos, qvel, _forces(horizontal * env.max_force))
    moved = rollouts.states[:, env.action_space.hold, 0, POS] - rollouts.states[:, 0, 0, POS]
    world = _world(env, _forces(horizontal))
    cosine = (moved * world).sum(-1) / np.linalg.norm(moved, axis=-1)
    assert cosine.min() > 0.95
    if env_name == "tower2d":
        assert not rollouts.states[..., 1].any()  # every body stays in the x-z plane
        assert not rollouts.states[..., [4, 6, 8, 9, 11]].any()


@pytest.mark.parametrize("env_name", TOWERS)
def test_action_is_world_force_at_ball_centre(env_name: str) -> None:
    env = _tower(env_name)
    qpos, qvel, action = _scenarios(env, 5, seed=5)
    world, ctrl = _world(env, action), env.to_ctrl(action)[:, 0]
    np.testing.assert_allclose(np.linalg.norm(world, axis=-1), np.linalg.norm(action[:, 0], axis=-1))
    m, d = env.model, mujoco.MjData(env.model)
    ball = m.body(env.ball_body).id
    for i in range(len(action)):
        d.qpos[:], d.qvel[:], d.ctrl[:] = qpos[i], qvel[i], ctrl[i]
        mujoco.mj_forward(m, d)
        expected = np.zeros(m.nv)
        mujoco.mj_applyFT(m, d, world[i], np.zeros(3), d.xipos[ball], ball, expected)
        np.testing.assert_allclose(d.qfrc_actuator, expected, atol=1e-9)


@pytest.mark.parametrize("env_name", TOWERS)
def test_object_states_match_mujoco(env_name: str) -> None:
    env = _tower(env_name)
    qpos, qvel, action = _scenarios(env, 4, seed=6)
    rollouts = simulate(env, qpos, qvel, action)
    q, v = rollouts.qpos[:, env.action_space.hold + 2], rollouts.qvel[:, env.action_space.hold + 2]
    states = env.object_states(q, v)
    m, d = env.model, mujoco.MjData(env.model)
    bodies = [env.ball_body, *env.box_bodies]
    for i in range(len(q)):
        d.qpos[:], d.qvel[:] = q[i], v[i]
        mujoco.mj_forward(m, d)
        for j, name in enumerate(bodies):
            body = d.body(name)
            np.testing.assert_allclose(states[i, j, POS], body.xpos, atol=1e-9)
            rot = body.xmat.reshape(3, 3)
            rot6 = rpy_to_rot6d(torch.from_numpy(states[i, j, RPY])).numpy()
            np.testing.assert_allclose(rot6, np.concatenate([rot[:, 0], rot[:, 1]]), atol=1e-9)
            vel = np.zeros(6)  # [angular, linear], world frame, at the body's centre of mass
            mujoco.mj_objectVelocity(m, d, mujoco.mjtObj.mjOBJ_BODY, m.body(name).id, vel, 0)
            np.testing.assert_allclose(states[i, j, ANGVEL], vel[:3], atol=1e-9)
            np.testing.assert_allclose(states[i, j, LINVEL], vel[3:], atol=1e-9)


@pytest.mark.parametrize("env_name", TOWERS)
def test_export_has_documented_keys_and_is_json(env_name: str) -> None:
    env = _tower(env_name)
    doc = json.loads(json.dumps(env.export()))
    assert set(doc) >= EXPORT_KEYS
    model = mujoco.MjModel.from_xml_string(doc["mjcf"])
    assert model.nq == env.model.nq and model.nu == env.action_space.dim
    assert doc["ball_body"] == env.ball_body
    assert len(doc["box_bodies"]) == env.config.n_boxes
    for name in [doc["ball_body"], *doc["box_bodies"]]:
        assert mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_BODY, name) >= 0
    assert (doc["box_edge"], doc["push_duration"], doc["horizon"], doc["max_force"], doc["timestep"]) == (
        env.box_edge, env.push_duration, env.horizon, env.max_force, model.opt.timestep)


@pytest.mark.parametrize("env_name", TOWERS)
def test_plain_mujoco_replay_matches_simulator(env_name: str) -> None:
    env = _tower(env_name)
    doc = json.loads(json.dumps(env.export()))
    qpos, qvel, action = _scenarios(env, 3, seed=7)
    action[0] = 0.0
    action[1] *= env.max_force / np.linalg.norm(action[1, 0])
    rollouts = simulate(env, qpos, qvel, action)
    for i in range(len(action)):
        replay = plain_replay(doc, qpos[i], qvel[i], action[i])
        np.testing.assert_allclose(replay[-1], rollouts.qpos[i, -1], atol=1e-6)
        np.testing.assert_allclose(replay, rollouts.qpos[i], atol=1e-6)


@pytest.mark.parametrize("env_name", TOWERS)
def test_simulation_does_not_depend_on_batching_or_threads(env_name: str) -> None:
    env = _tower(env_name)
    qpos, qvel, action = _scenarios(env, 12, seed=8)
    with Simulator(env) as sim:
        batch = sim.run(qpos, qvel, action)
        again = sim.run(qpos, qvel, action)
        alone = sim.run(qpos[5:6], qvel[5:6], action[5:6])
    single = simulate(env, qpos, qvel, action, nthread=1)
    np.testing.assert_array_equal(batch.qpos, again.qpos)
    np.testing.assert_array_equal(batch.qpos[5:6], alone.qpos)
    np.testing.assert_array_equal(batch.states, single.states)


def test_one_model_per_scenario_simulates_each_with_its_own() -> None:
    """``Simulator.run(models=...)``: the scene's own model for every scenario is the plain run; a scenario whose
    ball is ten times as heavy moves otherwise, and only that one; a list of the wrong length is refused."""
    import copy

    import mujoco

    env = _tower("tower2d")
    qpos, qvel, action = _scenarios(env, 6, seed=8)
    heavy = copy.copy(env.model)
    ball = mujoco.mj_name2id(heavy, mujoco.mjtObj.mjOBJ_BODY, "ball")
    heavy.body_mass[ball] *= 10
    with Simulator(env) as sim:
        plain = sim.run(qpos, qvel, action)
        same = sim.run(qpos, qvel, action, models=[env.model] * 6)
        mixed = sim.run(qpos, qvel, action, models=[env.model] * 2 + [heavy] + [env.model] * 3)
        with pytest.raises(ValueError, match=r"^models must give one model per scenario, got 5 for 6$"):
            sim.run(qpos, qvel, action, models=[env.model] * 5)
    np.testing.assert_array_equal(same.qpos, plain.qpos)
    np.testing.assert_array_equal(np.delete(mixed.qpos, 2, axis=0), np.delete(plain.qpos, 2, axis=0))
    assert np.abs(mixed.qpos[2, -1] - plain.qpos[2, -1]).max() > 1e-3


@pytest.mark.parametrize("env_name", TOWERS)
def test_sampled_layouts_never_overlap_and_gaps_in_range(env_name: str) -> None:
    env = _tower(env_name)
    c = env.config
    layout = env.sample_layouts(4000, generator=np.random.default_rng(9))
    env.validate_layout(layout)
    assert np.abs(layout["tower"]).max() <= c.tower_range
    square = np.maximum(np.abs(layout["ball"] - layout["tower"]) - c.box_edge / 2, 0.0)
    gap = np.linalg.norm(square, axis=-1) - c.ball_radius
    assert gap.min() >= c.min_gap - 1e-9
    assert gap.max() <= c.max_gap + 1e-9
    assert gap.max() - gap.min() > 0.9 * (c.max_gap - c.min_gap)  # the whole range is used
    offset = layout["ball"] - layout["tower"]
    if env_name == "tower2d":
        assert (offset[:, 0] > 0).any() and (offset[:, 0] < 0).any()  # both sides
    else:
        quadrants = {(bool(x > 0), bool(y > 0)) for x, y in offset}
        assert len(quadrants) == 4  # every bearing


@pytest.mark.parametrize("env_name", TOWERS)
def test_validate_layout_rejects_overlap_and_bad_coordinates(env_name: str) -> None:
    env = _tower(env_name)
    d = 1 if env_name == "tower2d" else 2
    tower = np.zeros((1, d))
    inside = np.full((1, d), 0.5 * _touching(env) / np.sqrt(d))
    with pytest.raises(ValueError, match="overlaps"):
        env.validate_layout(Layout({"ball": inside, "tower": tower}))
    touching = np.zeros((1, d))
    touching[0, 0] = _touching(env)
    env.validate_layout(Layout({"ball": touching, "tower": tower}))
    with pytest.raises(ValueError, match="non-finite"):
        env.validate_layout(Layout({"ball": np.full((1, d), np.nan), "tower": tower}))
    with pytest.raises(ValueError, match="ball must have"):
        env.validate_layout(Layout({"ball": np.zeros((1, d + 1)), "tower": np.zeros((1, d + 1))}))
    with pytest.raises(ValueError, match="lacks 'tower'"):
        env.validate_layout(Layout({"ball": touching}))


@pytest.mark.parametrize("env_name", TOWERS)
def test_same_seed_same_layouts(env_name: str) -> None:
    env = _tower(env_name)
    a = env.sample_layouts(50, generator=np.random.default_rng(10))
    b = env.sample_layouts(50, generator=np.random.default_rng(10))
    c = env.sample_layouts(50, generator=np.random.default_rng(11))
    np.testing.assert_array_equal(a["ball"], b["ball"])
    np.testing.assert_array_equal(a["tower"], b["tower"])
    assert not np.array_equal(a["ball"], c["ball"])


@pytest.mark.parametrize("name", ["arm2d", "arm3d"])
def test_torque_scenes_take_any_horizon_and_keep_their_name(name: str) -> None:
    base = make_env(name)
    for h in (5, 40):
        env = make_env(name, h)
        space = env.action_space
        assert env.name == name and (space.horizon, space.steps, space.hold) == (h, h, 1)
        assert space.dim == base.action_space.dim and space.limit == base.action_space.limit
        assert env.horizon == pytest.approx(h * base.horizon / base.action_space.horizon)
        assert make_env(name, h) is env  # cached per horizon
    assert make_env(name, None) is base


@pytest.mark.parametrize(("name", "horizon", "match"), [
    ("tower2d", 5, "horizon must be 1 in tower2d"), ("tower3d", 2, "one push"), ("arm2d", 0, "horizon must be in"),
    ("arm3d", 10_000, "horizon must be in"),
])
def test_bad_horizons_are_refused(name: str, horizon: int, match: str) -> None:
    with pytest.raises(ValueError, match=match):
        make_env(name, horizon)
    assert make_env("tower2d", 1).action_space.horizon == 1
