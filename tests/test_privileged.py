"""The privileged heuristic (mpcu.plan.privileged): feasible, deterministic, aimed, and interacting in MuJoCo."""

from __future__ import annotations

import mujoco
import numpy as np
import pytest

from mpcu.envs import ENV_NAMES, TowerEnv, make_env
from mpcu.envs._arm import ArmEnv
from mpcu.envs.base import Env
from mpcu.evaluate import held_out_cases, measure
from mpcu.plan import privileged
from mpcu.plan.privileged import aim_actions
from mpcu.sim import Simulator

ARMS = ("arm2d", "arm3d")
MIN_INTERACTION = {"tower2d": 0.98, "tower3d": 0.98, "arm2d": 0.95, "arm3d": 0.9}
"""Interaction rate on 50 held-out layouts (seed 1, default horizon) at least; measured: tower2d 1.00,
tower3d 1.00, arm2d 1.00, arm3d 0.98 (random actions on the same layouts: 0.24, 0.02, 0.18, 0.18)."""


def _variants() -> list[tuple[str, int | None]]:
    return [(name, None) for name in ENV_NAMES] + [(name, h) for name in ARMS for h in (5, 40)]


@pytest.mark.parametrize(("name", "horizon"), _variants())
def test_actions_are_feasible(name: str, horizon: int | None) -> None:
    env = make_env(name, horizon)
    layout = env.sample_layouts(6, generator=np.random.default_rng(3))
    action = aim_actions(env, layout)
    space = env.action_space
    assert action.shape == (6, space.horizon, space.dim)
    assert action.dtype == np.float64
    space.check(action)  # finite, [H, A], inside the bounds


@pytest.mark.parametrize("name", ENV_NAMES)
def test_deterministic_and_per_layout(name: str) -> None:
    env = make_env(name)
    layout = env.sample_layouts(4, generator=np.random.default_rng(5))
    action = aim_actions(env, layout)
    np.testing.assert_array_equal(action, aim_actions(env, layout))
    np.testing.assert_array_equal(action[2:3], aim_actions(env, layout.take(2)))  # no case sees another


@pytest.mark.parametrize("name", ENV_NAMES)
def test_interacts_far_more_than_random(name: str) -> None:
    env = make_env(name)
    cases = held_out_cases(env, 50, seed=1)
    qpos, qvel = env.initial_qpos_qvel(cases.layout)
    with Simulator(env, nthread=1) as sim:
        aimed = measure(env, sim, qpos, qvel, aim_actions(env, cases.layout)).interacted.mean()
        random = measure(env, sim, qpos, qvel, cases.action).interacted.mean()
    assert aimed >= MIN_INTERACTION[name]
    assert aimed >= min(1.0, 3 * random)


@pytest.mark.parametrize("name", ("tower2d", "tower3d"))
def test_tower_push_is_full_and_straight_at_the_tower(name: str) -> None:
    env = make_env(name)
    assert isinstance(env, TowerEnv)
    layout = env.sample_layouts(20, generator=np.random.default_rng(0))
    world = aim_actions(env, layout)[:, 0] @ np.asarray(env.view.action_axes)
    np.testing.assert_allclose(np.linalg.norm(world, axis=-1), env.action_space.limit[0])
    d = layout["ball"].shape[1]
    to_tower = layout["tower"] - layout["ball"]
    horizontal = world[:, :d] / np.linalg.norm(world[:, :d], axis=-1, keepdims=True)
    np.testing.assert_allclose(horizontal, to_tower / np.linalg.norm(to_tower, axis=-1, keepdims=True), atol=1e-12)
    np.testing.assert_allclose(world[:, 2], 0.0, atol=1e-12)  # level with the floor


def test_named_target_is_the_one_moved() -> None:
    env = make_env("arm3d")
    cases = held_out_cases(env, 20, seed=1)
    qpos, qvel = env.initial_qpos_qvel(cases.layout)
    with Simulator(env, nthread=1) as sim:
        outcome = measure(env, sim, qpos, qvel, aim_actions(env, cases.layout, target="cylinder"))
    # Measured 1.00 on these 20 layouts (0.98 on 50).
    assert outcome.moved[:, outcome.targets.index("cylinder")].mean() >= 0.85


def test_unknown_target_is_refused() -> None:
    with pytest.raises(ValueError, match="cylinder"):
        aim_actions(make_env("arm2d"), make_env("arm2d").sample_layouts(1, generator=np.random.default_rng(0)),
                    target="cylinder")
    tower = make_env("tower2d")
    with pytest.raises(ValueError, match="tower"):
        aim_actions(tower, tower.sample_layouts(1, generator=np.random.default_rng(0)), target="sphere")


def test_two_link_ik_is_exact_against_mujoco() -> None:
    """The closed-form IK puts arm2d's ``fingertip`` site (MuJoCo's forward kinematics) on reachable goals."""
    env = _arm("arm2d")
    arm = privileged._arm_facts(env)
    solver = privileged._two_link(env, arm)
    assert solver is not None
    rng = np.random.default_rng(0)
    data = mujoco.MjData(env.model)
    site = mujoco.mj_name2id(env.model, mujoco.mjtObj.mjOBJ_SITE, "fingertip")
    for _ in range(20):
        radius, bearing = rng.uniform(0.2, 0.5), rng.uniform(-2.0, 2.0)
        goal = np.array([radius * np.cos(bearing), radius * np.sin(bearing), 0.05])
        q = solver.solve(goal, rng.uniform(-1.0, 1.0, size=2))
        assert np.all(q >= arm.low) and np.all(q <= arm.high)
        data.qpos[arm.qpos] = q
        mujoco.mj_kinematics(env.model, data)
        np.testing.assert_allclose(data.site_xpos[site][:2], goal[:2], atol=1e-9)


def test_damped_least_squares_reaches_in_front_of_arm3d() -> None:
    env = _arm("arm3d")
    arm = privileged._arm_facts(env)
    assert privileged._two_link(env, arm) is None  # five joints: the numerical solver
    data = mujoco.MjData(env.model)
    layout = env.sample_layouts(5, generator=np.random.default_rng(2))
    qpos, _ = env.initial_qpos_qvel(layout)
    for i, point in enumerate(layout["sphere"]):
        data.qpos[:] = qpos[i]
        goal = np.array([*point, 0.04])
        q = privileged._dls(env.model, data, arm, goal, qpos[i, arm.qpos])
        data.qpos[arm.qpos] = q
        mujoco.mj_kinematics(env.model, data)
        np.testing.assert_allclose(privileged._end_effector(data, arm), goal, atol=1e-3)


def _arm(name: str) -> ArmEnv:
    env: Env = make_env(name)
    assert isinstance(env, ArmEnv)
    return env
