"""Scene variants (mpcu.envs.VARIANTS): the registry, every variant's contract, taller towers and lifted towers, at
rest, falling, or leaning and turning (the white-noise distractor scene: test_distractor.py)."""

from __future__ import annotations

import dataclasses
import json
from pathlib import Path

import mujoco
import numpy as np
import pytest
import torch

from mpcu.cli import build_parser
from mpcu.data import GenerateConfig, generate, sample_actions
from mpcu.envs import (
    ENV_NAMES,
    REGISTRY,
    SCENE_NAMES,
    VARIANT_NAMES,
    VARIANTS,
    Layout,
    TowerEnv,
    check_env_name,
    make_env,
)
from mpcu.plan.privileged import aim_actions
from mpcu.sim import simulate
from mpcu.state import CATEGORY, POS, Category
from mpcu.storage import load_dataset
from tests.support import plain_replay, sample_start

TALL = ("tower2d-boxes4", "tower2d-boxes5", "tower3d-boxes4", "tower3d-boxes5")
NOISE = "tower2d-noise"
LIFT = "tower2d-lift"
DROP = "tower2d-drop"
TOPPLE = "tower2d-topple"


def _tower(name: str) -> TowerEnv:
    env = make_env(name)
    assert isinstance(env, TowerEnv)
    return env


# -- the registry -------------------------------------------------------------------------------
def test_variants_are_scenes_of_their_own_beside_the_main_ones() -> None:
    assert ENV_NAMES == ("tower2d", "tower3d", "arm2d", "arm3d") and tuple(REGISTRY) == ENV_NAMES
    assert set(VARIANT_NAMES) >= {*TALL, NOISE} and tuple(VARIANTS) == VARIANT_NAMES
    assert not set(VARIANT_NAMES) & set(ENV_NAMES)
    assert SCENE_NAMES == ENV_NAMES + VARIANT_NAMES
    for name in VARIANT_NAMES:
        check_env_name(name)
        assert make_env(name).name == name and make_env(name) is make_env(name)
        assert make_env(name, 1).action_space.horizon == 1
    with pytest.raises(ValueError, match="horizon must be 1 in tower2d-noise"):
        make_env(NOISE, 2)


def test_unknown_scene_error_lists_every_scene() -> None:
    with pytest.raises(ValueError, match="unknown scene 'tower2d-boxes9'") as caught:
        make_env("tower2d-boxes9")
    assert all(name in str(caught.value) for name in SCENE_NAMES)


def test_cli_takes_the_variants_where_a_dataset_or_an_export_is_made(tmp_path: Path) -> None:
    parser = build_parser()
    assert parser.parse_args(["generate", "--env", NOISE, "--n", "2", "--out", str(tmp_path / "x.npz")]).env == NOISE
    assert parser.parse_args(["env", "export", "tower2d-boxes5"]).env == "tower2d-boxes5"
    assert parser.parse_args(["error", "--env", "tower3d-boxes4"]).env == "tower3d-boxes4"
    assert parser.parse_args(["train", "--env", NOISE]).env == NOISE


def test_main_scenes_have_no_disturbance() -> None:
    for name in ENV_NAMES:
        env = make_env(name)
        qpos, _ = env.initial_qpos_qvel(env.sample_layouts(2, generator=np.random.default_rng(0)))
        assert env.disturbance(qpos) is None


# -- every variant --------------------------------------------------------------------------------
@pytest.mark.parametrize("name", VARIANT_NAMES)
def test_every_variant_honours_the_contract(name: str) -> None:
    env = _tower(name)
    main = make_env(name.split("-")[0])
    space = env.action_space
    assert space.describe() == main.action_space.describe()
    assert env.rows[0].category == Category.BALL
    assert all(r.category == Category.BOX and r.kind == "body" for r in env.rows[1:])
    assert env.targets == tuple(range(1, 1 + env.config.n_boxes))
    assert all(mujoco.mj_name2id(env.model, mujoco.mjtObj.mjOBJ_BODY, r.body) >= 0 for r in env.rows)
    layout = env.sample_layouts(64, generator=np.random.default_rng(0))
    assert {k: v.shape[1] for k, v in layout.items()} == env.layout_fields
    env.validate_layout(layout)
    again = env.sample_layouts(64, generator=np.random.default_rng(0))
    assert all(np.array_equal(layout[k], again[k]) for k in layout)
    # The action drives the ball's actuators only: any other column of to_ctrl is zero.
    actions = sample_actions(3, env, generator=torch.Generator().manual_seed(0))
    ctrl = env.to_ctrl(actions)
    assert ctrl.shape == (3, space.steps * env.steps_per_control, env.model.nu)
    per_action = space.hold * env.steps_per_control
    np.testing.assert_array_equal(ctrl[:, :per_action, : space.dim],
                                  np.broadcast_to(actions[:, :1], (3, per_action, space.dim)))
    assert not ctrl[:, per_action:].any() and not ctrl[..., space.dim :].any()
    doc = json.loads(json.dumps(env.export()))
    assert doc["name"] == name and len(doc["box_bodies"]) == env.config.n_boxes


@pytest.mark.parametrize("name", VARIANT_NAMES)
def test_every_variant_generates_the_same_dataset_from_the_same_seed(name: str, tmp_path: Path) -> None:
    paths = [tmp_path / f"{i}.npz" for i in range(3)]
    for path, seed, nthread in zip(paths, (5, 5, 6), (1, 2, 1), strict=True):
        meta = generate(GenerateConfig(env=name, n=6, seed=seed, chunk=4), path, nthread=nthread)
    a, b, c = (load_dataset(p) for p in paths)
    assert meta["env"] == name and a.states.shape[2] == make_env(name).n_objects
    np.testing.assert_array_equal(a.states, b.states)
    np.testing.assert_array_equal(a.action, b.action)
    assert all(np.array_equal(a.layout[k], b.layout[k]) for k in a.layout)
    assert not np.array_equal(a.states, c.states)
    np.testing.assert_array_equal(a.states[..., CATEGORY], np.broadcast_to(make_env(name).categories,
                                                                           a.states.shape[:-1]))


# -- taller towers ------------------------------------------------------------------------------
@pytest.mark.parametrize("name", TALL)
def test_taller_towers_rest_stacked_and_stand_without_a_push(name: str) -> None:
    env = _tower(name)
    layout, qpos, qvel = sample_start(env, 16, seed=2)
    boxes = env.box_positions(qpos)
    assert boxes.shape == (16, env.config.n_boxes, 3)
    stacked = env.box_edge * (0.5 + np.arange(env.config.n_boxes))
    np.testing.assert_allclose(boxes[..., 2], np.broadcast_to(stacked, boxes[..., 2].shape), atol=2e-3)
    d = layout["tower"].shape[1]
    horizontal = boxes[..., [0]] if d == 1 else boxes[..., 0:2]
    np.testing.assert_allclose(horizontal, np.broadcast_to(layout["tower"][:, None], horizontal.shape), atol=1e-3)
    rollouts = simulate(env, qpos, qvel, np.zeros((16, 1, env.action_space.dim)), nthread=1)
    moved = np.linalg.norm(rollouts.states[:, :, 1:, POS] - rollouts.states[:, :1, 1:, POS], axis=-1)
    assert moved.max() < 1e-3
    outcome = env.measure(rollouts.states, rollouts.qpos)
    assert not outcome.interacted.any() and not outcome.events["toppled"].any()


@pytest.mark.parametrize("name", TALL)
def test_taller_towers_export_a_replay_plain_mujoco_matches(name: str) -> None:
    env = _tower(name)
    doc = json.loads(json.dumps(env.export()))
    _, qpos, qvel = sample_start(env, 2, seed=7)
    action = sample_actions(2, env, generator=torch.Generator().manual_seed(7))
    rollouts = simulate(env, qpos, qvel, action, nthread=1)
    for i in range(2):
        np.testing.assert_allclose(plain_replay(doc, qpos[i], qvel[i], action[i]), rollouts.qpos[i], atol=1e-6)


@pytest.mark.parametrize("name", ["tower2d-boxes5", "tower3d-boxes5"])
def test_a_full_push_topples_the_five_box_tower(name: str) -> None:
    env = _tower(name)
    layout = env.sample_layouts(200, generator=np.random.default_rng(3))
    near = np.linalg.norm(layout["ball"] - layout["tower"], axis=-1) < 0.4
    layout = layout.take(np.flatnonzero(near)[:12])
    qpos, qvel = env.initial_qpos_qvel(layout)
    rollouts = simulate(env, qpos, qvel, aim_actions(env, layout), nthread=1)
    outcome = env.measure(rollouts.states, rollouts.qpos)
    assert len(outcome) == 12 and outcome.events["toppled"].all() and outcome.moved.all()
    # toppled is about the top box: it ends below half its starting height (0.45 m).
    top = rollouts.states[:, :, env.targets[-1], 2]
    assert (top[:, 0] > 0.44).all() and (top[:, -1] < 0.5 * top[:, 0]).all()


# -- lifted towers ------------------------------------------------------------------------------
def test_a_lifted_tower_starts_at_rest_above_its_place_and_lands_stacked() -> None:
    env, flat = _tower(LIFT), _tower("tower2d")
    assert env.layout_fields == {**flat.layout_fields, "lift": 1} and "lift" not in flat.layout_fields
    layout, qpos, qvel = sample_start(env, 64, seed=3)
    same = flat.sample_layouts(64, generator=np.random.default_rng(3))  # the other fields drawn as tower2d draws them
    assert all(np.array_equal(layout[k], same[k]) for k in same)
    lift = layout["lift"][:, 0]
    lifted = lift > 0
    assert 0.3 < lifted.mean() < 0.7 and lift.max() <= env.config.max_lift
    stacked = env.box_edge * (0.5 + np.arange(3))
    np.testing.assert_allclose(env.box_positions(qpos)[..., 2], stacked + lift[:, None], atol=2e-3)
    assert not qvel.any()
    rollouts = simulate(env, qpos, qvel, np.zeros((64, 1, 2)), nthread=1)
    states = rollouts.states
    speed = np.linalg.norm(states[:, :, 1:, 3:6], axis=-1).max(axis=(1, 2))
    # Free fall from the lift: the fastest recorded speed is g times the fall's time sqrt(2 lift / g), to within one
    # recording interval (the states are 0.05 s apart; upper boxes land a moment after the lowest); a standing tower
    # never moves.
    g, fall = 9.81, np.sqrt(2 * lift / 9.81)
    high = lift > 0.1
    assert (np.abs(speed[high] - g * fall[high]) <= g * env.control_dt).all() and speed[~lifted].max() < 1e-2
    np.testing.assert_allclose(states[:, -1, 1:, 2], np.broadcast_to(stacked, (64, 3)), atol=5e-3)
    outcome = env.measure(states, rollouts.qpos)
    assert (outcome.interacted == (lift > 0.1 * env.box_edge)).all()  # it moved as far as it fell
    assert not outcome.events["toppled"].any()  # landed standing: toppling is against the standing tower
    bad = Layout({**layout, "lift": np.where(np.arange(64) == 5, -0.01, lift)[:, None]})
    with pytest.raises(ValueError, match=r"^case 5: lift must be in \[0, 0.3\] m, got -0.01$"):
        env.validate_layout(bad)


def test_a_dropped_tower_starts_falling_as_one_and_lands_stacked() -> None:
    env, lift = _tower(DROP), _tower(LIFT)
    assert env.layout_fields == {**lift.layout_fields, "drop": 1}
    layout, qpos, qvel = sample_start(env, 64, seed=3)
    lifted = layout["lift"][:, 0] > 0
    drop = layout["drop"][:, 0]
    low, high = env.config.drop_speed
    assert ((drop >= low) & (drop <= high))[lifted].all() and not drop[~lifted].any()
    # Every box of a lifted tower falls at the one speed from the start; nothing else moves.
    speeds = qvel.reshape(64, -1, 3)
    np.testing.assert_array_equal(speeds[:, 1:, 1], -np.broadcast_to(drop[:, None], (64, 3)))
    assert not speeds[:, 0].any() and not speeds[..., [0, 2]].any()
    rollouts = simulate(env, qpos, qvel, np.zeros((64, 1, 2)), nthread=1)
    states = rollouts.states
    # No box of a lifted tower is ever at rest in the air before it lands: its first recorded state already falls.
    assert (states[lifted, 0, 1:, 5] < -low + 1e-9).all()
    # It lands faster than from rest: at up to sqrt(drop^2 + 2 g lift), to within one recording interval.
    g = 9.81
    landing = np.sqrt(drop**2 + 2 * g * layout["lift"][:, 0])
    speed = np.linalg.norm(states[:, :, 1:, 3:6], axis=-1).max(axis=(1, 2))
    high_ones = layout["lift"][:, 0] > 0.1
    assert (np.abs(speed[high_ones] - landing[high_ones]) <= g * env.control_dt).all()
    np.testing.assert_allclose(states[:, -1, 1:, 2], np.broadcast_to(env.box_edge * (0.5 + np.arange(3)), (64, 3)),
                               atol=5e-3)
    bad = Layout({**layout, "drop": np.where(np.arange(64) == int(np.argmin(lifted)), 0.5, drop)[:, None]})
    with pytest.raises(ValueError, match=r"^case \d+: drop must be in \[0, 1.5\] m/s, and 0 for a tower on the floor"):
        env.validate_layout(bad)
    with pytest.raises(ValueError, match=r"^drop_speed must be a range 0 <= low <= high m/s, got \(1.0, 0.5\)$"):
        TowerEnv("bad", dataclasses.replace(env.config, drop_speed=(1.0, 0.5)))
    with pytest.raises(ValueError, match=r"^lift_share must be in \[0, 1\], got 1.5$"):
        TowerEnv("bad", dataclasses.replace(env.config, lift_share=1.5))


def test_a_toppling_stack_starts_leaning_away_from_the_ball_and_turning_rigidly() -> None:
    env, drop = _tower(TOPPLE), _tower(DROP)
    assert env.layout_fields == {**drop.layout_fields, "tilt": 1, "spin": 1}
    layout, qpos, qvel = sample_start(env, 64, seed=4)
    lift, tilt, spin = (layout[k][:, 0] for k in ("lift", "tilt", "spin"))
    lifted = lift > 0
    assert (tilt[lifted] <= env.config.max_tilt).all() and (np.abs(spin[lifted]) <= env.config.max_spin).all()
    assert not tilt[~lifted].any() and not spin[~lifted].any() and tilt[lifted].max() > 0.5
    pos, vel = qpos[:, 3:12].reshape(64, 3, 3), qvel[:, 3:12].reshape(64, 3, 3)  # the boxes' (x, z, angle)
    side = np.sign(layout["ball"][:, 0] - layout["tower"][:, 0])
    # Every box is turned by the one angle, the stack leaning away from the ball, and stays one box apart from the
    # next (a rigid stack); each box's velocity is the rigid turning about its bottom edge plus the drop.
    np.testing.assert_allclose(pos[..., 2], np.broadcast_to((-side * tilt)[:, None], (64, 3)), atol=1e-3)
    gaps = np.linalg.norm(np.diff(pos[..., :2], axis=1), axis=-1)
    np.testing.assert_allclose(gaps, env.box_edge, atol=2e-3)
    lean = np.sign(pos[:, 2, 0] - pos[:, 0, 0])
    assert (lean[tilt > 0.01] == -side[tilt > 0.01]).all()
    np.testing.assert_array_equal(vel[..., 2], np.broadcast_to(spin[:, None], (64, 3)))
    dpos, dvel = np.diff(pos[..., :2], axis=1), np.diff(vel[..., :2], axis=1)
    np.testing.assert_allclose(dvel, np.stack([spin[:, None] * dpos[..., 1], -spin[:, None] * dpos[..., 0]], -1),
                               atol=1e-9)
    # It meets neither the floor nor the ball: MuJoCo finds no deeper contact than a standing tower's.
    data = mujoco.MjData(env.model)
    for k in range(64):
        data.qpos[:], data.qvel[:] = qpos[k], qvel[k]
        mujoco.mj_forward(env.model, data)
        assert all(c.dist > -1e-3 for c in data.contact[: data.ncon])
    bad = Layout({**layout, "tilt": np.where(np.arange(64) == int(np.argmin(lifted)), 0.2, tilt)[:, None]})
    with pytest.raises(ValueError, match=r"^case \d+: tilt must be in \[0, 0.8\] rad, and 0 for a tower on the floor"):
        env.validate_layout(bad)
    with pytest.raises(ValueError, match=r"^max_tilt and max_spin are for planar towers \(dims 2\) only$"):
        TowerEnv("bad", dataclasses.replace(env.config, dims=3))
