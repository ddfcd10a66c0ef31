"""Evaluation (mpcu.evaluate): ground-truth measurement, held-out cases, summaries and exports, for every scene (the
cases files it reads: test_cases.py)."""

from __future__ import annotations

import copy
import json
import math

import numpy as np
import pytest
import torch

from mpcu.checks import NonFiniteError
from mpcu.data import GenerateConfig, sample_actions
from mpcu.envs import ENV_NAMES, make_env
from mpcu.envs.base import MOVED_FRACTION
from mpcu.evaluate import (
    EvalConfig,
    evaluate,
    export_records,
    held_out_cases,
    measure,
    parse_cases,
    world_force,
)
from mpcu.learn.models import to_model_state
from mpcu.plan.objectives import curiosity_objective
from mpcu.plan.planners import PLANNERS
from mpcu.sim import Simulator, simulate
from tests.support import TOWERS, TinyRuns, body_positions, cases_doc, plain_replay, push_cases_doc, tower_env

SUMMARY_KEYS = {
    "env", "planner", "cases", "budget", "interaction_rate", "multi_interaction_rate", "contact_rate",
    "pre_interaction_rate", "pre_multi_interaction_rate", "pre_contact_rate", "objective_mean", "pre_objective_mean",
    "model_evaluations", "decision_ms_median", "action_fraction_mean", "action_dim",
}
"""Every scene's summary; a scene with a ``toppled`` event adds ``topple_rate`` and ``pre_topple_rate``."""


@pytest.mark.parametrize("env_name", TOWERS)
def test_measure_full_push_topples_zero_force_does_nothing(env_name: str) -> None:
    env = tower_env(env_name)
    cases = parse_cases(push_cases_doc(env), env)
    qpos, qvel = env.initial_qpos_qvel(cases.layout)
    action = cases.action[:1]  # full force, straight at the tower, from a touching ball
    with Simulator(env) as sim:
        hit = measure(env, sim, qpos[:1], qvel[:1], action)
        rest = measure(env, sim, qpos[:1], qvel[:1], np.zeros_like(action))
    assert hit.targets == env.box_bodies
    assert hit.moved.all() and hit.events["toppled"].all() and hit.events["contact"].all()
    assert (hit.displacement > MOVED_FRACTION * env.box_edge).all()
    assert not rest.moved.any() and not rest.events["toppled"].any() and not rest.events["contact"].any()
    assert rest.displacement.max() < 1e-3


@pytest.mark.parametrize("env_name", ENV_NAMES)
def test_measure_zero_action_moves_nothing(env_name: str) -> None:
    env = make_env(env_name)
    space = env.action_space
    layout = env.sample_layouts(3, generator=np.random.default_rng(5))
    qpos, qvel = env.initial_qpos_qvel(layout)
    with Simulator(env) as sim:
        rest = measure(env, sim, qpos, qvel, np.zeros((3, space.horizon, space.dim)))
    assert rest.targets == tuple(env.rows[i].name for i in env.targets)
    assert rest.displacement.shape == rest.moved.shape == (3, len(env.targets))
    assert not rest.moved.any() and rest.displacement.max() < 1e-3
    assert "contact" in rest.events
    for name, flag in rest.events.items():
        assert flag.shape == (3,) and not flag.any(), name


@pytest.mark.parametrize("env_name", ENV_NAMES)
def test_held_out_cases_are_valid_and_seeded(env_name: str) -> None:
    env = make_env(env_name)
    space = env.action_space
    a, b, c = (held_out_cases(env, 20, seed=s) for s in (0, 0, 1))
    env.validate_layout(a.layout)
    assert a.action.shape == (20, space.horizon, space.dim)
    space.check(a.action)
    np.testing.assert_array_equal(a.action, b.action)
    assert set(a.layout) == set(b.layout) == set(env.layout_fields)
    for key in env.layout_fields:
        np.testing.assert_array_equal(a.layout[key], b.layout[key])
    assert not np.array_equal(a.action, c.action)
    assert all(not np.array_equal(a.layout[key], c.layout[key]) for key in env.layout_fields)
    # A stream apart from generate's: seed 0 here is not generate's seed-0 layouts or actions.
    generated = env.sample_layouts(20, generator=np.random.default_rng(0))
    assert all(not np.array_equal(a.layout[key], generated[key]) for key in env.layout_fields)
    assert not np.array_equal(a.action, sample_actions(20, env, generator=torch.Generator().manual_seed(0)))


@pytest.mark.parametrize("planner", sorted(PLANNERS))
@pytest.mark.parametrize("env_name", ENV_NAMES)
def test_evaluate_summary(env_name: str, planner: str, tiny: TinyRuns) -> None:
    env = make_env(env_name)
    space = env.action_space
    models = tiny.run(env_name).result.models
    config = EvalConfig(env=env_name, planner=planner, budget=32, episodes=5, seed=0)
    result = evaluate(config, models)
    s = result.summary
    assert set(s) >= SUMMARY_KEYS
    assert s["env"] == env_name and s["planner"] == planner and s["cases"] == 5 and s["budget"] == 32
    assert s["action_dim"] == space.size
    for key in (k for k in s if k.endswith("_rate")):
        assert 0.0 <= s[key] <= 1.0, key
    assert s["multi_interaction_rate"] <= s["interaction_rate"]
    assert s["decision_ms_median"] >= 0.0 and math.isfinite(s["decision_ms_median"])
    if planner == "random":
        assert s["model_evaluations"] == 0
    else:
        assert 0 < s["model_evaluations"] <= config.budget
    assert result.action.shape == result.initial_action.shape == (5, space.horizon, space.dim)
    space.check(result.action)
    assert s["action_fraction_mean"] == float(np.mean(space.fraction(result.action)))
    assert 0.0 <= s["action_fraction_mean"] <= 1.0
    # The rates are MuJoCo's ground truth for the chosen and the initial actions, measured by the scene.
    cases = held_out_cases(env, 5, seed=0)
    np.testing.assert_array_equal(result.initial_action, cases.action)
    qpos, qvel = env.initial_qpos_qvel(cases.layout)
    np.testing.assert_array_equal(result.qpos, qpos)
    np.testing.assert_array_equal(result.qvel, qvel)
    with Simulator(env) as sim:
        post = measure(env, sim, qpos, qvel, result.action)
        pre = measure(env, sim, qpos, qvel, cases.action)
    assert s["interaction_rate"] == float(post.moved.any(-1).mean())
    assert s["pre_interaction_rate"] == float(pre.moved.any(-1).mean())
    assert s["contact_rate"] == float(post.events["contact"].mean())
    assert s["pre_contact_rate"] == float(pre.events["contact"].mean())
    if "toppled" in post.events:
        assert s["topple_rate"] == float(post.events["toppled"].mean())
        assert s["pre_topple_rate"] == float(pre.events["toppled"].mean())
    assert {k: s[k] for k in post.rates()} == post.rates()
    assert {k: s[k] for k in pre.rates("pre_")} == pre.rates("pre_")
    for got, want in ((result.outcome, post), (result.pre_outcome, pre)):
        np.testing.assert_array_equal(got.displacement, want.displacement)
        np.testing.assert_array_equal(got.moved, want.moved)
        assert got.events.keys() == want.events.keys()
        for name in want.events:
            np.testing.assert_array_equal(got.events[name], want.events[name])
    # The scores are the model's curiosity objective of the chosen actions; the pre figure, of the initial ones.
    states = to_model_state(torch.from_numpy(env.object_states(qpos, qvel)).float())
    with torch.no_grad():
        chosen, initial = (np.array([float(curiosity_objective(models, space, states[i])(
            torch.from_numpy(actions[i : i + 1]).float())[0]) for i in range(5)])
            for actions in (result.action, cases.action))
    np.testing.assert_allclose(result.scores, chosen, rtol=1e-4, atol=1e-5)
    assert s["objective_mean"] == float(np.mean(result.scores))
    assert s["pre_objective_mean"] == pytest.approx(float(np.mean(initial)), rel=1e-4, abs=1e-5)


@pytest.mark.parametrize("env_name", ENV_NAMES)
def test_evaluate_is_deterministic(env_name: str, tiny: TinyRuns) -> None:
    models = tiny.run(env_name).result.models
    config = EvalConfig(env=env_name, planner="gradient", budget=32, episodes=3, seed=2)
    a, b = evaluate(config, models), evaluate(config, models)
    np.testing.assert_array_equal(a.action, b.action)
    np.testing.assert_array_equal(a.initial_action, b.initial_action)
    np.testing.assert_array_equal(a.scores, b.scores)
    timing = "decision_ms_median"
    assert {k: v for k, v in a.summary.items() if k != timing} == {k: v for k, v in b.summary.items() if k != timing}


def test_evaluate_rejects_model_of_another_scene(tiny: TinyRuns) -> None:
    models = tiny.run("tower2d").result.models
    with pytest.raises(ValueError, match="tower2d"):
        evaluate(EvalConfig(env="tower3d", planner="random", episodes=2), models)


def test_eval_config_rejects_non_positive() -> None:
    with pytest.raises(ValueError, match="budget"):
        EvalConfig(budget=0)
    with pytest.raises(ValueError, match="episodes"):
        EvalConfig(episodes=0)


def test_eval_config_budget_is_in_model_transitions_of_the_scene_variant() -> None:
    # One arm candidate's curiosity costs H transitions: a budget below that buys nothing.
    with pytest.raises(ValueError, match=r"budget must be at least one candidate's cost \(20 model transitions"):
        EvalConfig(env="arm2d", budget=19)
    assert EvalConfig(env="arm2d", horizon=5, budget=5).budget == 5
    with pytest.raises(ValueError, match="one push"):
        EvalConfig(env="tower2d", horizon=3)


@pytest.mark.parametrize("env_name", ENV_NAMES)
def test_export_records_replay_with_plain_mujoco(env_name: str, tiny: TinyRuns) -> None:
    env = make_env(env_name)
    space = env.action_space
    models = tiny.run(env_name).result.models
    cases = parse_cases(push_cases_doc(tower_env(env_name)) if env_name in TOWERS else cases_doc(env), env)
    result = evaluate(EvalConfig(env=env_name, planner="gradient", budget=32), models, cases)
    doc = json.loads(json.dumps(export_records(result, env)))
    scene = json.loads(json.dumps(env.export()))
    assert doc["env"] == env_name and len(doc["cases"]) == 2
    assert set(doc["summary"]) >= SUMMARY_KEYS
    # The movement threshold per target, from the exported rows: 10% of each target's size.
    rows = scene["rows"]
    targets = [rows[i] for i in env.targets]
    assert doc["moved_threshold"] == pytest.approx({r["name"]: MOVED_FRACTION * r["size"] for r in targets})
    if env_name in TOWERS:
        assert doc["moved_threshold"] == pytest.approx(
            {b: MOVED_FRACTION * scene["box_edge"] for b in scene["box_bodies"]})
    events = set(result.outcome.events)
    force = env.view.initial_action == "force"
    for i, record in enumerate(doc["cases"]):
        keys = {"qpos", "qvel", "action", "initial_action", "objective", "displacement", "interaction",
                "objects_moved", *events}
        assert set(record) == keys | ({"force", "initial_force"} if force else set())
        action = np.asarray(record["action"])
        assert action.shape == (space.horizon, space.dim)
        space.check(action[None])
        np.testing.assert_array_equal(record["initial_action"], cases.action[i])
        assert record["objective"] == float(result.scores[i])
        # Plain MuJoCo from the export and the record alone: the same trajectory as the simulator...
        qpos, qvel = np.asarray(record["qpos"]), np.asarray(record["qvel"])
        replay = plain_replay(scene, qpos, qvel, action)
        rollouts = simulate(env, qpos[None], qvel[None], action[None], nthread=1)
        np.testing.assert_allclose(replay, rollouts.qpos[0], atol=1e-6)
        # ... and the record's displacement of every target, measured on the bodies by MuJoCo's kinematics.
        bodies = [r["body"] for r in targets]
        start, final = body_positions(scene, qpos, bodies), body_positions(scene, replay[-1], bodies)
        moved = np.linalg.norm(final - start, axis=-1)
        assert list(record["displacement"]) == [r["name"] for r in targets]
        np.testing.assert_allclose(list(record["displacement"].values()), moved, atol=1e-6)
        over = moved > np.asarray([doc["moved_threshold"][r["name"]] for r in targets])
        assert record["interaction"] == bool(over.any())
        assert record["objects_moved"] == int(over.sum())
        # The events are the scene's measurement of that re-simulation.
        remeasured = env.measure(rollouts.states, rollouts.qpos)
        assert {name: record[name] for name in events} == {k: bool(v[0]) for k, v in remeasured.events.items()}
        if env_name in TOWERS:  # toppled: the top box ended below half its starting height
            assert record["toppled"] == bool(final[-1, 2] < 0.5 * start[-1, 2])
        if force:
            world = np.asarray(record["force"])
            assert world.shape == (3,)
            assert np.linalg.norm(world) <= scene["max_force"] * (1 + 1e-9)
            np.testing.assert_allclose(world, action[0] @ np.asarray(env.view.action_axes))
            if env_name == "tower2d":
                assert world[1] == 0.0
            initial_force = world_force(env, cases.action[i : i + 1])
            assert initial_force is not None
            np.testing.assert_allclose(record["initial_force"], initial_force[0])
            # ctrl: the world force's components along the exported actuators (force_x, force_z, ...).
            ctrl = np.array([[world["xyz".index(name[-1])] for name in scene["actuators"]]])
            np.testing.assert_allclose(plain_replay(scene, qpos, qvel, ctrl), replay, atol=1e-9)
    if env_name in TOWERS:
        assert world_force(env, result.action) is not None
    else:
        assert world_force(env, result.action) is None


def test_evaluate_refuses_a_model_with_non_finite_scores(tiny: TinyRuns) -> None:
    models = copy.deepcopy(tiny.run("tower2d").result.models)
    with torch.no_grad():
        for p in models.curiosity.parameters():
            p.fill_(float("nan"))
    with pytest.raises(NonFiniteError, match="curiosity score is nan"):
        evaluate(EvalConfig(env="tower2d", planner="gradient", episodes=2), models)


def test_configs_bound_seeds() -> None:
    for make in (EvalConfig, GenerateConfig):
        with pytest.raises(ValueError, match=r"^seed must be in \[0, 2\*\*32\)"):
            make(seed=-1)
        with pytest.raises(ValueError, match=r"^seed must be in"):
            make(seed=2**64 + 1)
