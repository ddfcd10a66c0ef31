"""The robot-arm scenes (arm2d, arm3d) on the scene contract, with real MuJoCo."""

from __future__ import annotations

import json
from typing import Any

import mujoco
import numpy as np
import pytest
import torch

from mpcu.envs import Layout, make_env
from mpcu.envs._arm import ArmEnv
from mpcu.envs.actions import held_ctrl
from mpcu.envs.base import Env, PushScene
from mpcu.sim import simulate
from mpcu.state import ANGVEL, CATEGORY, JOINT_DQ, JOINT_Q, LINVEL, N_FEATURES, POS, Category
from tests.support import Array

ARMS = ("arm2d", "arm3d")
MIN_DIM = {"arm2d": 40, "arm3d": 100}


def _arm(name: str) -> ArmEnv:
    env: Env = make_env(name)
    assert isinstance(env, ArmEnv)
    return env


def _scenarios(env: ArmEnv, n: int, seed: int) -> tuple[Layout, Array, Array, Array]:
    layout = env.sample_layouts(n, generator=np.random.default_rng(seed))
    qpos, qvel = env.initial_qpos_qvel(layout)
    action = env.action_space.sample(n, generator=torch.Generator().manual_seed(seed)).double().numpy()
    return layout, qpos, qvel, action


def _replay(doc: dict[str, Any], qpos: Array, qvel: Array, action: Array) -> tuple[Array, Array]:
    """Plain MuJoCo from the export alone: ``qpos [T + 1, nq]``, ``qvel [T + 1, nv]`` at every control step."""
    model = mujoco.MjModel.from_xml_string(doc["mjcf"])
    data = mujoco.MjData(model)
    data.qpos[:], data.qvel[:] = qpos, qvel
    spc, steps = doc["steps_per_control"], doc["action_space"]["steps"]
    assert steps * spc == doc["physics_steps"]
    qs, vs = [data.qpos.copy()], [data.qvel.copy()]
    for k in range(steps):
        data.ctrl[:] = action[k] if k < len(action) else 0.0
        for _ in range(spc):
            mujoco.mj_step(model, data)
        qs.append(data.qpos.copy())
        vs.append(data.qvel.copy())
    return np.asarray(qs), np.asarray(vs)


@pytest.mark.parametrize("name", ARMS)
def test_arm_builds_on_the_contract(name: str) -> None:
    env = _arm(name)
    space = env.action_space
    assert env.name == name and env.model.nu == space.dim == len(env.joint_names)
    assert space.size >= MIN_DIM[name] and space.horizon >= 20 and space.hold == 1 and space.shape == "box"
    assert env.steps_per_control * env.timestep == pytest.approx(env.control_dt)
    assert env.horizon == pytest.approx(space.steps * env.control_dt)
    assert env.translation_dims == 0
    nj = space.dim
    assert [r.kind for r in env.rows[:nj]] == ["joint"] * nj
    assert all(r.category == Category.JOINT and r.size == 1.0 for r in env.rows[:nj])
    assert env.targets == tuple(range(nj, env.n_objects))
    assert env.layout_fields["joints"] == nj
    assert env.view.planar == (name == "arm2d") and env.view.initial_action == "torques"
    for body in (env.view.actuated_body, *env.view.focus, *(r.body for r in env.rows)):
        assert mujoco.mj_name2id(env.model, mujoco.mjtObj.mjOBJ_BODY, body) >= 0
    assert (env.model.body_gravcomp[[env.model.body(b).id for b in env.arm_bodies]] == 1).all()


@pytest.mark.parametrize("name", ARMS)
def test_random_torques_simulate_finite_and_on_the_table(name: str) -> None:
    env = _arm(name)
    _, qpos, qvel, action = _scenarios(env, 32, seed=1)
    out = simulate(env, qpos, qvel, action)
    t1 = env.action_space.steps + 1
    assert out.states.shape == (32, t1, env.n_objects, N_FEATURES)
    assert np.isfinite(out.states).all() and np.isfinite(out.qvel).all()
    np.testing.assert_array_equal(out.states[..., CATEGORY], np.broadcast_to(env.categories, out.states.shape[:-1]))
    objects = out.states[:, :, len(env.joint_names):]
    sizes = np.asarray([r.size for r in env.rows[len(env.joint_names):]])
    assert (objects[..., 2] > 0.3 * sizes).all()  # no object sinks through the table
    lo, hi = np.asarray(env.joint_ranges).T
    q = out.states[:, :, : len(env.joint_names), JOINT_Q]
    assert (q > lo - 0.05).all() and (q < hi + 0.05).all()  # joint limits hold (soft by a few cm)


@pytest.mark.parametrize("name", ARMS)
def test_zero_torques_leave_the_scene_at_rest(name: str) -> None:
    env = _arm(name)
    _, qpos, qvel, action = _scenarios(env, 32, seed=2)
    out = simulate(env, qpos, qvel, np.zeros_like(action))
    nj = len(env.joint_names)
    joints = out.states[:, :, :nj, JOINT_Q]
    assert np.abs(joints - joints[:, :1]).max() < 1e-6  # gravity compensation holds the arm
    pos = out.states[:, :, nj:, POS]
    assert np.linalg.norm(pos - pos[:, :1], axis=-1).max() < 1e-4
    assert np.abs(out.qvel).max() < 1e-3


@pytest.mark.parametrize("name", ARMS)
def test_positive_torque_turns_its_joint_forward(name: str) -> None:
    env = _arm(name)
    _, qpos, qvel, _ = _scenarios(env, 8, seed=3)
    space = env.action_space
    for j in range(space.dim):
        action = np.zeros((8, space.horizon, space.dim))
        action[:, :, j] = 0.5 * space.limit[j]
        out = simulate(env, qpos, qvel, action)
        dq = out.states[:, 1, j, JOINT_Q] - out.states[:, 0, j, JOINT_Q]
        assert (dq > 1e-3).all(), (env.joint_names[j], dq)
        assert (out.states[:, 1, j, JOINT_DQ] > 0).all()


@pytest.mark.parametrize("name", ARMS)
def test_to_ctrl_holds_each_action_step_over_its_physics_steps(name: str) -> None:
    env = _arm(name)
    _, _, _, action = _scenarios(env, 3, seed=4)
    ctrl = env.to_ctrl(action)
    spc = env.steps_per_control
    assert ctrl.shape == (3, env.action_space.steps * spc, env.model.nu)
    for k in range(env.action_space.horizon):
        np.testing.assert_array_equal(ctrl[:, k * spc : (k + 1) * spc], np.repeat(action[:, k : k + 1], spc, axis=1))


@pytest.mark.parametrize("name", ARMS)
def test_plain_mujoco_replay_from_export_matches_simulator(name: str) -> None:
    env = _arm(name)
    doc = json.loads(json.dumps(env.export()))
    assert doc["joints"] == doc["actuators"] == list(env.joint_names)
    assert doc["torque_limits"] == list(env.action_space.limit)
    assert doc["timestep"] * doc["steps_per_control"] == pytest.approx(doc["control_dt"])
    assert set(doc["object_sizes"]) == set(doc["object_bodies"]) and "gravcomp" in doc["added_to_actions"]
    assert doc["layout_fields"] == env.layout_fields and doc["action_space"] == env.action_space.describe()
    layout = env.sample_layouts(16, generator=np.random.default_rng(5))
    qpos, qvel = env.initial_qpos_qvel(layout)
    action = env.action_space.sample(16, generator=torch.Generator().manual_seed(5)).double().numpy()
    action[0] = 0.0
    out = simulate(env, qpos, qvel, action)
    moved = env.measure(out.states, out.qpos).interacted
    cases = [0, 1, *np.nonzero(moved)[0][:2]]  # at rest, one random, two that pushed an object
    for i in cases:
        q, v = _replay(doc, qpos[i], qvel[i], action[i])
        np.testing.assert_allclose(q, out.qpos[i], atol=1e-6)
        np.testing.assert_allclose(env.object_states(q, v), out.states[i], atol=1e-6)


@pytest.mark.parametrize("name", ARMS)
def test_object_states_match_mujoco(name: str) -> None:
    env = _arm(name)
    _, qpos, qvel, action = _scenarios(env, 4, seed=6)
    out = simulate(env, qpos, qvel, action)
    q, v = out.qpos[:, 10], out.qvel[:, 10]
    states = env.object_states(q, v)
    m, d = env.model, mujoco.MjData(env.model)
    nj = len(env.joint_names)
    for i in range(len(q)):
        d.qpos[:], d.qvel[:] = q[i], v[i]
        mujoco.mj_forward(m, d)
        for j, joint in enumerate(env.joint_names):
            assert (states[i, j, JOINT_Q], states[i, j, JOINT_DQ]) == (d.joint(joint).qpos[0], d.joint(joint).qvel[0])
        for j, row in enumerate(env.rows[nj:], start=nj):
            np.testing.assert_allclose(states[i, j, POS], d.body(row.body).xpos, atol=1e-9)
            vel = np.zeros(6)  # [angular, linear], world frame, at the body's centre of mass
            mujoco.mj_objectVelocity(m, d, mujoco.mjtObj.mjOBJ_BODY, m.body(row.body).id, vel, 0)
            np.testing.assert_allclose(states[i, j, ANGVEL], vel[:3], atol=1e-9)
            np.testing.assert_allclose(states[i, j, LINVEL], vel[3:], atol=1e-9)


@pytest.mark.parametrize("name", ARMS)
def test_layouts_are_valid_repeatable_and_checked(name: str) -> None:
    env = _arm(name)
    layout = env.sample_layouts(64, generator=np.random.default_rng(7))
    env.validate_layout(layout)
    again = env.sample_layouts(64, generator=np.random.default_rng(7))
    assert all(np.array_equal(layout[k], again[k]) for k in env.layout_fields)
    assert {k: layout[k].shape[1] for k in layout} == env.layout_fields
    # A sphere on the end effector (arm2d: the links are level with it) or at the column's foot overlaps the arm.
    one = {k: v[:1].copy() for k, v in layout.items()}
    d = mujoco.MjData(env.model)
    d.qpos[:] = env.initial_qpos_qvel(Layout(one))[0][0]
    mujoco.mj_kinematics(env.model, d)
    one["sphere"][0] = d.body(env.view.actuated_body).xpos[:2] if name == "arm2d" else (0.05, 0.0)
    with pytest.raises(ValueError, match="sphere overlaps the arm"):
        env.validate_layout(Layout(one))
    bad = {k: v[:1].copy() for k, v in layout.items()}
    bad["joints"][0, 1] = env.joint_ranges[1][1] + 0.1
    with pytest.raises(ValueError, match=r"joints\[1\].*past the joint range"):
        env.validate_layout(Layout(bad))
    with pytest.raises(ValueError, match="joints"):
        env.validate_layout(Layout({**layout, "joints": layout["joints"][:, :1]}))
    if name == "arm3d":
        stacked = {k: v[:1].copy() for k, v in layout.items()}
        stacked["cylinder"] = stacked["tower"] + 0.02
        with pytest.raises(ValueError, match="cylinder overlaps the tower"):
            env.validate_layout(Layout(stacked))


@pytest.mark.parametrize("name", ARMS)
def test_action_check_rejects_torques_past_the_limits(name: str) -> None:
    env = _arm(name)
    space = env.action_space
    sample = space.sample(8, generator=torch.Generator().manual_seed(8), dtype=torch.float64).numpy()
    space.check(sample)
    assert (np.abs(sample) <= np.asarray(space.limit)).all()
    sample[3, 5, -1] = 1.01 * space.limit[-1]
    with pytest.raises(ValueError, match=f"{space.names[-1]}.*past the limit"):
        space.check(sample)


@pytest.mark.parametrize("name", ["tower2d", *ARMS])
def test_simulated_controls_are_the_models_per_step_actions_held(name: str) -> None:
    # What MuJoCo is driven with (numpy) is what the models see (torch), each control step's action held over its
    # physics steps; after the last action step (tower2d: a push of 2 control steps in a scenario of 20), zeros.
    space = make_env(name, horizon=None if name == "tower2d" else 3).action_space
    action = space.sample(4, generator=torch.Generator().manual_seed(4), dtype=torch.float64)
    held = held_ctrl(space, action.numpy(), 5)
    assert held.shape == (4, space.steps * 5, space.dim)
    np.testing.assert_array_equal(held[:, ::5], space.per_step(action).numpy())
    np.testing.assert_array_equal(held[:, 4::5], held[:, ::5])
    acted = space.horizon * space.hold * 5
    assert held[:, :acted].all() and not held[:, acted:].any()
    assert name != "tower2d" or acted < held.shape[1]


@pytest.mark.parametrize("name", ARMS)
def test_random_torques_interact_sometimes_and_can_touch_every_object(name: str) -> None:
    env = _arm(name)
    _, qpos, qvel, action = _scenarios(env, 300, seed=9)
    out = simulate(env, qpos, qvel, action)
    outcome = env.measure(out.states, out.qpos)
    rates = outcome.rates()
    assert 0.02 < rates["interaction_rate"] <= 0.35, rates
    assert rates["contact_rate"] > 0.02, rates
    assert outcome.moved.any(axis=0).all(), outcome.moved.sum(0)  # every object was pushed in some scenario
    if name == "arm3d":
        assert 0 < rates["topple_rate"] <= rates["interaction_rate"]


# -- the 3-D scene's push and the kinematics it draws with ------------------------------------------------
@pytest.mark.parametrize("name", ARMS)
def test_the_arm_is_a_push_scene_with_mujocos_forward_kinematics(name: str) -> None:
    env = _arm(name)
    assert isinstance(env, PushScene) and env.view.interactive and env.view.initial_action == "torques"
    _, qpos, qvel, action = _scenarios(env, 4, seed=11)
    out = simulate(env, qpos, qvel, action)
    positions, orientations, tips = env.forward_kinematics(out.states)  # from the joint rows alone
    links = len(env.arm_bodies)
    assert positions.shape == (4, out.states.shape[1], links, 3) and orientations.shape[-2:] == (links, 4)
    m, d = env.model, mujoco.MjData(env.model)
    ids = [m.body(b).id for b in env.arm_bodies]
    tip_body = m.body(env.view.actuated_body).id
    for i, t in ((0, 0), (1, 7), (3, -1)):
        d.qpos[:] = out.qpos[i, t]
        mujoco.mj_forward(m, d)
        np.testing.assert_allclose(positions[i, t], d.xpos[ids], atol=1e-9)
        same = np.abs(np.sum(orientations[i, t] * d.xquat[ids], axis=-1))  # q and -q are one rotation
        np.testing.assert_allclose(same, 1.0, atol=1e-9)
        if name == "arm2d":  # the fingertip site
            expected = d.site("fingertip").xpos
        else:  # the far end of the hand's box, along its axis
            geom = next(g for g in range(m.ngeom) if m.geom_bodyid[g] == tip_body)
            expected = d.geom_xpos[geom] + d.geom_xmat[geom].reshape(3, 3)[:, 0] * m.geom_size[geom, 0]
        np.testing.assert_allclose(tips[i, t], expected, atol=1e-9)


def _tip_jacobian(env: ArmEnv, states: Array, eps: float = 1e-6) -> Array:
    """``[B, 3, A]`` the end effector's translational Jacobian by central differences of forward kinematics."""
    out = np.zeros((len(states), 3, env.action_space.dim))
    for j in range(env.action_space.dim):
        up, down = states.copy(), states.copy()
        up[:, j, JOINT_Q] += eps
        down[:, j, JOINT_Q] -= eps
        out[:, :, j] = (env.forward_kinematics(up)[2] - env.forward_kinematics(down)[2]) / (2 * eps)
    return out


@pytest.mark.parametrize("name", ARMS)
def test_a_push_becomes_the_transposed_jacobian_torques_fading_inside_the_bounds(name: str) -> None:
    env = _arm(name)
    rng = np.random.default_rng(12)
    layout = env.sample_layouts(8, generator=rng)
    states = env.object_states(*env.initial_qpos_qvel(layout))
    push = rng.normal(size=(8, 3))
    push *= 0.3 * env.max_push / np.linalg.norm(push, axis=-1, keepdims=True)
    torques = env.push_to_torques(layout, push)
    space = env.action_space
    assert torques.shape == (8, space.horizon, space.dim)
    # Virtual work: the torques that exert p at the tip are J^T p (clipped to the motors' bounds).
    limits = np.asarray(env.torque_limits)
    expected = np.clip(np.einsum("bij,bi->bj", _tip_jacobian(env, states), push), -limits, limits)
    np.testing.assert_allclose(torques[:, 0], expected, atol=1e-6)
    decay = env.config.push_decay ** np.arange(space.horizon)
    free = (np.abs(expected) < limits).all(0)  # joints no layout saturates: the push fades geometrically
    assert free.any()
    np.testing.assert_allclose(torques[:, :, free], decay[None, :, None] * expected[:, None, free], atol=1e-9)
    space.check(torques)
    # A push past the largest is the largest along its direction, and always inside the bounds.
    huge = env.push_to_torques(layout, push * 1e6)
    along = env.push_to_torques(layout, push / np.linalg.norm(push, axis=-1, keepdims=True) * env.max_push)
    np.testing.assert_allclose(huge, along, atol=1e-9)
    assert (np.abs(huge) <= limits + 1e-12).all()
    if env.view.planar:  # only the table's plane acts
        np.testing.assert_allclose(env.push_to_torques(layout, np.array([0.0, 0.0, 3.0])), 0.0, atol=1e-12)
    with pytest.raises(ValueError, match="finite"):
        env.push_to_torques(layout, np.array([np.nan, 0.0, 0.0]))


@pytest.mark.parametrize("name", ARMS)
def test_a_push_moves_the_end_effector_its_way_in_mujoco(name: str) -> None:
    """J M^-1 J^T is positive semi-definite: the first motion of the tip under J^T p has a positive part along p."""
    env = _arm(name)
    rng = np.random.default_rng(13)
    layout = env.sample_layouts(16, generator=rng)
    qpos, qvel = env.initial_qpos_qvel(layout)
    push = rng.normal(size=(16, 3))
    if env.view.planar:
        push[:, 2] = 0.0
    push *= 0.2 * env.max_push / np.linalg.norm(push, axis=-1, keepdims=True)
    out = simulate(env, qpos, qvel, env.push_to_torques(layout, push))
    tips = env.forward_kinematics(out.states[:, :2])[2]
    moved = tips[:, 1] - tips[:, 0]
    assert (np.einsum("bi,bi->b", moved, push) > 0).all(), np.einsum("bi,bi->b", moved, push)
