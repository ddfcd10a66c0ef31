"""The white-noise distractor scene (mpcu.envs.distractor, the variant ``tower2d-noise``): its rows, layouts and
hidden coordinates, a shaking that matters only once the distractor is touched, its event, its layouts' validation and
a plain MuJoCo and numpy replay of its export."""

from __future__ import annotations

import json

import mujoco
import numpy as np
import pytest
import torch

from mpcu.data import sample_actions
from mpcu.envs import DistractorEnv, Layout, make_env
from mpcu.envs.distractor import SEED_SCALE
from mpcu.sim import Simulator, simulate
from mpcu.state import POS, Category
from tests.support import Array, sample_start

NOISE = "tower2d-noise"
DISTRACTOR_ROW = 4


def _noise() -> DistractorEnv:
    env = make_env(NOISE)
    assert isinstance(env, DistractorEnv)
    return env


def _push_x(layout: Layout, *, towards: str, force: float) -> Array:
    """Full horizontal pushes ``[B, 1, 2]`` from the ball towards the layout field ``towards``."""
    action = np.zeros((len(layout), 1, 2))
    action[:, 0, 0] = force * np.sign(layout[towards][:, 0] - layout["ball"][:, 0])
    return action


def test_distractor_scene_rows_layouts_and_hidden_coordinates() -> None:
    env = _noise()
    assert [r.name for r in env.rows] == ["ball", "box0", "box1", "box2", "distractor"]
    assert env.targets == (1, 2, 3) and env.rows[DISTRACTOR_ROW].category == Category.BOX
    assert env.model.nu == env.action_space.dim + 1
    layout = env.sample_layouts(2000, generator=np.random.default_rng(4))
    c, s = env.config, env.shake
    # tower2d's draws come first: the same seed gives tower2d's ball and tower.
    plain = make_env("tower2d").sample_layouts(2000, generator=np.random.default_rng(4))
    np.testing.assert_array_equal(layout["ball"], plain["ball"])
    np.testing.assert_array_equal(layout["tower"], plain["tower"])
    # The ball lies between the tower and the distractor, at a gap uniform in [min_gap, max_gap].
    to_tower = layout["tower"][:, 0] - layout["ball"][:, 0]
    to_distractor = layout["distractor"][:, 0] - layout["ball"][:, 0]
    assert (to_tower * to_distractor < 0).all()
    gap = np.abs(to_distractor) - c.ball_radius - c.box_edge / 2
    assert gap.min() >= s.min_gap - 1e-9 and gap.max() <= s.max_gap + 1e-9
    assert gap.max() - gap.min() > 0.9 * (s.max_gap - s.min_gap)
    assert ((layout["shake"] >= 0) & (layout["shake"] < 1)).all() and len(np.unique(layout["shake"])) == 2000
    qpos, qvel = env.initial_qpos_qvel(layout.take(slice(0, 8)))
    rollouts = simulate(env, qpos, qvel, _push_x(layout.take(slice(0, 8)), towards="distractor", force=30.0),
                        nthread=1)
    seed, anchor = (int(env.model.jnt_qposadr[env.model.joint(j).id]) for j in ("shake_seed", "distractor_home"))
    np.testing.assert_array_equal(rollouts.qpos[:, :, seed], np.broadcast_to(qpos[:, seed, None], (8, 21)))
    np.testing.assert_allclose(rollouts.qpos[:, :, anchor], np.broadcast_to(qpos[:, anchor, None], (8, 21)),
                               atol=1e-6)
    states = env.object_states(qpos, qvel)
    np.testing.assert_array_equal(states[:, DISTRACTOR_ROW, 0], layout["distractor"][:8, 0])
    np.testing.assert_allclose(states[:, DISTRACTOR_ROW, 2], s.height / 2, atol=2e-3)  # standing on end


def test_a_distractor_left_alone_stands_still_while_the_tower_stands() -> None:
    env = _noise()
    _, qpos, qvel = sample_start(env, 64, seed=5)
    shaker = env.model.actuator("shaker").id
    assert np.abs(env.disturbance(qpos)[..., shaker]).max() > 0.9 * env.shake.jitter  # shaken...
    rollouts = simulate(env, qpos, qvel, np.zeros((64, 1, 2)), nthread=1)
    pos = rollouts.states[..., POS]
    still = np.linalg.norm(pos - pos[:, :1], axis=-1)
    assert still.max() < 1e-4  # ...yet the cord is slack at home: nothing moves, the distractor included
    assert np.abs(rollouts.states[:, :, DISTRACTOR_ROW, 7]).max() < 1e-4
    outcome = env.measure(rollouts.states, rollouts.qpos)
    assert not outcome.interacted.any() and not outcome.events["distractor"].any()


def test_touching_the_distractor_makes_the_outcome_depend_on_the_shake_seed() -> None:
    env = _noise()
    layout, qpos, qvel = sample_start(env, 16, seed=9)
    reseeded = Layout({**layout, "shake": np.random.default_rng(10).random((16, 1))})
    q2, v2 = env.initial_qpos_qvel(reseeded)

    def seed_spread(action: Array) -> Array:
        """``[B]`` mean pose difference (positions in box edges, plus the pitch) of every row between the seeds."""
        a, b = (simulate(env, q, v, action, nthread=1).states for q, v in ((qpos, qvel), (q2, v2)))
        dpos = np.linalg.norm(a[..., POS] - b[..., POS], axis=-1) / env.box_edge
        dpitch = np.abs(np.angle(np.exp(1j * (a[..., 7] - b[..., 7]))))
        return np.asarray((dpos + dpitch).mean((1, 2)))

    at = seed_spread(_push_x(layout, towards="distractor", force=env.max_force))
    away = seed_spread(_push_x(layout, towards="tower", force=env.max_force))
    alone = seed_spread(np.zeros((16, 1, 2)))
    assert alone.max() < 1e-6 and away.max() < 1e-6  # the seed is irrelevant unless the distractor is touched
    assert np.median(at) > 0.3 and at.min() > 0.1  # touched: the shaking decides where everything goes


def test_a_touched_distractor_tumbles_but_stays_near_home() -> None:
    env = _noise()
    layout, qpos, qvel = sample_start(env, 32, seed=12)
    rollouts = simulate(env, qpos, qvel, _push_x(layout, towards="distractor", force=env.max_force), nthread=1)
    d = rollouts.states[:, :, DISTRACTOR_ROW]
    assert np.isfinite(rollouts.states).all()
    assert np.median(np.abs(d[:, :, 7]).max(1)) > 1.0  # it tips over and tumbles...
    assert np.abs(d[..., 0] - layout["distractor"]).max() < 0.5 and d[..., 2].max() < 1.0  # ...near home
    assert np.abs(d[..., 10]).max() < 100  # the pitch damping holds the spin


def test_the_shake_seed_sets_the_shaking_and_only_it() -> None:
    env = _noise()
    layout, qpos, qvel = sample_start(env, 6, seed=6)
    other = Layout({**layout, "shake": np.random.default_rng(7).random((6, 1))})
    q2, v2 = env.initial_qpos_qvel(other)
    action = sample_actions(6, env, generator=torch.Generator().manual_seed(6))
    at = _push_x(layout, towards="distractor", force=env.max_force)
    with Simulator(env, nthread=2) as sim:
        first, again, alone = sim.run(qpos, qvel, action), sim.run(qpos, qvel, action), sim.run(qpos[2:3], qvel[2:3],
                                                                                                  action[2:3])
        hit, hit_shaken_otherwise = sim.run(qpos, qvel, at), sim.run(q2, v2, at)
    np.testing.assert_array_equal(first.qpos, again.qpos)
    np.testing.assert_array_equal(first.qpos[2:3], alone.qpos)
    np.testing.assert_array_equal(first.states, simulate(env, qpos, qvel, action, nthread=1).states)
    # The same geometry shaken by another seed: a touched distractor's path differs.
    path, other_path = hit.states[:, :, DISTRACTOR_ROW, POS], hit_shaken_otherwise.states[:, :, DISTRACTOR_ROW, POS]
    np.testing.assert_array_equal(path[:, 0], other_path[:, 0])
    assert (np.linalg.norm(path[:, 1:] - other_path[:, 1:], axis=-1).max(1) > 5e-3).all()
    # The cord's stiffness is the documented uniform sequence of the seed, in the shaker's column alone.
    shaking = env.disturbance(qpos)
    kicks = shaking[:, :: env.steps_per_control]
    expected = np.random.default_rng(round(float(layout["shake"][0, 0]) * SEED_SCALE)).random(20) * 2 - 1
    shaker = env.model.actuator("shaker").id
    np.testing.assert_array_equal(kicks[0, :, shaker], expected * env.shake.jitter)
    np.testing.assert_array_equal(shaking, np.repeat(kicks, env.steps_per_control, axis=1))
    assert not np.delete(shaking, shaker, axis=-1).any()


def test_the_distractor_event_fires_for_a_push_at_it_and_not_for_one_away() -> None:
    env = _noise()
    layout, qpos, qvel = sample_start(env, 24, seed=8)
    at = _push_x(layout, towards="distractor", force=env.max_force)
    away = _push_x(layout, towards="tower", force=env.max_force)
    hit = env.measure(*_simulated(env, qpos, qvel, at))
    miss = env.measure(*_simulated(env, qpos, qvel, away))
    assert hit.events["distractor"].all() and not miss.events["distractor"].any()
    assert miss.events["contact"].all() and miss.interacted.all()
    assert hit.rates()["distractor_rate"] == 1.0 and miss.rates()["distractor_rate"] == 0.0
    assert env.aimed_at_distractor(layout, at).all() and not env.aimed_at_distractor(layout, away).any()


def test_aimed_at_distractor_is_the_sign_of_the_push_along_ball_to_distractor() -> None:
    env = _noise()
    layout = Layout({"ball": [[0.0], [0.0], [1.0], [1.0]], "tower": [[0.5], [0.5], [0.0], [0.0]],
                     "distractor": [[-0.5], [-0.5], [1.6], [1.6]], "shake": [[0.1], [0.2], [0.3], [0.4]]})
    env.validate_layout(layout)
    action = np.asarray([[[-3.0, 20.0]], [[3.0, -1.0]], [[0.5, 0.0]], [[0.0, 30.0]]])
    np.testing.assert_array_equal(env.aimed_at_distractor(layout, action), [True, False, True, False])


def test_distractor_layouts_are_validated_with_the_field_and_case() -> None:
    env = _noise()
    good = {"ball": [[0.0]], "tower": [[0.5]], "distractor": [[-0.5]], "shake": [[0.25]]}
    env.validate_layout(Layout(good))
    for change, match in (({"distractor": [[-0.1]]}, "case 0: the distractor overlaps the ball"),
                          ({"distractor": [[0.45]]}, "case 0: the distractor overlaps the tower"),
                          ({"shake": [[1.0]]}, "case 0: shake must be in"),
                          ({"shake": [[np.nan]]}, "case 0: shake has a non-finite number")):
        with pytest.raises(ValueError, match=match):
            env.validate_layout(Layout({**good, **change}))
    with pytest.raises(ValueError, match="lacks 'shake'"):
        env.validate_layout(Layout({k: v for k, v in good.items() if k != "shake"}))


def test_the_distractor_export_replays_with_plain_mujoco_and_numpy() -> None:
    env = _noise()
    doc = json.loads(json.dumps(env.export()))
    assert "shake.semantics" in doc["replay"] and "default_rng" in doc["shake"]["semantics"]
    assert doc["distractor_body"] == "distractor" and doc["shake"]["jitter"] == env.shake.jitter
    model = mujoco.MjModel.from_xml_string(doc["mjcf"])
    data = mujoco.MjData(model)
    layout, qpos, qvel = sample_start(env, 2, seed=11)
    action = _push_x(layout, towards="distractor", force=20.0)
    rollouts = simulate(env, qpos, qvel, action, nthread=1)
    every = round(doc["control_dt"] / doc["timestep"])
    push_steps = round(doc["push_duration"] / doc["timestep"])
    ids = {a: model.actuator(a).id for a in ("force_x", "force_z", *doc["shake"]["actuators"])}
    for i in range(2):
        shake = float(layout["shake"][i, 0])
        kicks = np.random.default_rng(round(shake * 2**53)).random(doc["action_space"]["steps"]) * 2 - 1
        data.qpos[:], data.qvel[:] = qpos[i], qvel[i]
        assert data.qpos[model.jnt_qposadr[model.joint(doc["shake"]["seed_joint"]).id]] == shake
        out = [data.qpos.copy()]
        for k in range(round(doc["horizon"] / doc["timestep"])):
            data.ctrl[:] = 0.0
            if k < push_steps:
                data.ctrl[[ids["force_x"], ids["force_z"]]] = action[i, 0]
            data.ctrl[ids["shaker"]] = kicks[k // every] * doc["shake"]["jitter"]
            mujoco.mj_step(model, data)
            if (k + 1) % every == 0:
                out.append(data.qpos.copy())
        np.testing.assert_allclose(np.asarray(out), rollouts.qpos[i], atol=1e-6)


def _simulated(env: DistractorEnv, qpos: Array, qvel: Array, action: Array) -> tuple[Array, Array]:
    rollouts = simulate(env, qpos, qvel, action, nthread=1)
    return rollouts.states, rollouts.qpos
