"""Evaluation (mpcu.evaluate): cases files, ground-truth measurement, summaries and exports, for every scene."""

from __future__ import annotations

import copy
import json
import math
from pathlib import Path
from typing import Any

import numpy as np
import pytest
import torch

from mpcu.checks import NonFiniteError
from mpcu.data import GenerateConfig, sample_actions
from mpcu.envs import ENV_NAMES, Layout, TowerEnv, make_env
from mpcu.envs._arm import ArmEnv
from mpcu.envs.base import MOVED_FRACTION, Env
from mpcu.evaluate import (
    CasesError,
    EvalConfig,
    evaluate,
    export_records,
    held_out_cases,
    load_cases,
    measure,
    parse_cases,
    world_force,
)
from mpcu.learn.models import to_model_state
from mpcu.plan.objectives import curiosity_objective
from mpcu.plan.planners import PLANNERS
from mpcu.sim import Simulator, simulate
from mpcu.state import JOINT_Q
from tests.support import TinyRuns, body_positions, plain_replay

TOWERS = ("tower2d", "tower3d")
ARMS = ("arm2d", "arm3d")
SUMMARY_KEYS = {
    "env", "planner", "cases", "budget", "interaction_rate", "multi_interaction_rate", "contact_rate",
    "pre_interaction_rate", "pre_multi_interaction_rate", "pre_contact_rate", "objective_mean", "pre_objective_mean",
    "model_evaluations", "decision_ms_median", "action_fraction_mean", "action_dim",
}
"""Every scene's summary; a scene with a ``toppled`` event adds ``topple_rate`` and ``pre_topple_rate``."""


def _tower(name: str) -> TowerEnv:
    env = make_env(name)
    assert isinstance(env, TowerEnv)
    return env


def _arm(name: str) -> ArmEnv:
    env = make_env(name)
    assert isinstance(env, ArmEnv)
    return env


def _touching(env: TowerEnv) -> float:
    return env.config.box_edge / 2 + env.config.ball_radius + env.config.min_gap


def _valid_doc(env: Env, seed: int = 0) -> dict[str, Any]:
    """A well-formed cases document for any scene: two sampled layouts and sampled actions ``[H, A]``."""
    layout = env.sample_layouts(2, generator=np.random.default_rng(seed))
    action = sample_actions(2, env, generator=torch.Generator().manual_seed(seed))
    cases = [{**{k: layout[k][i].tolist() for k in env.layout_fields}, "action": action[i].tolist()}
             for i in range(2)]
    return {"env": env.name, "cases": cases}


def _push_doc(env: TowerEnv) -> dict[str, Any]:
    """A tower cases document in the first release's ``force`` format: a touching full push and a far ball."""
    t = _touching(env)
    if env.action_space.dim == 2:
        cases = [{"ball": [0.2 - t], "tower": [0.2], "force": [env.max_force, 0.0]},
                 {"ball": [0.9], "tower": [0.0], "force": [-3.0, 1.0]}]
    else:
        cases = [{"ball": [0.2 - t, 0.1], "tower": [0.2, 0.1], "force": [env.max_force, 0.0, 0.0]},
                 {"ball": [0.5, 0.6], "tower": [0.0, 0.0], "force": [-3.0, 1.0, 2.0]}]
    return {"env": env.name, "cases": cases}


@pytest.mark.parametrize("env_name", ENV_NAMES)
def test_parse_cases_accepts_valid_document(env_name: str) -> None:
    env = make_env(env_name)
    space = env.action_space
    doc = _valid_doc(env)
    cases = parse_cases(json.loads(json.dumps(doc)), env)
    assert isinstance(cases.layout, Layout)
    assert {k: v.shape for k, v in cases.layout.items()} == {k: (2, w) for k, w in env.layout_fields.items()}
    for key in env.layout_fields:
        np.testing.assert_array_equal(cases.layout[key], [case[key] for case in doc["cases"]])
    assert cases.action.shape == (2, space.horizon, space.dim)
    np.testing.assert_array_equal(cases.action, [case["action"] for case in doc["cases"]])
    # Integers are numbers too (truncation keeps the action feasible).
    doc["cases"][1]["action"] = [[int(v) for v in step] for step in doc["cases"][1]["action"]]
    np.testing.assert_array_equal(parse_cases(doc, env).action[1], doc["cases"][1]["action"])


@pytest.mark.parametrize("env_name", TOWERS)
def test_parse_cases_takes_the_first_release_force(env_name: str) -> None:
    env = _tower(env_name)
    doc = _push_doc(env)
    cases = parse_cases(doc, env)
    assert cases.action.shape == (2, 1, env.action_space.dim)
    np.testing.assert_array_equal(cases.action[:, 0], [case["force"] for case in doc["cases"]])
    # The same cases in the action format parse to the same thing.
    as_action = {"env": env.name, "cases": [{**{k: v for k, v in case.items() if k != "force"},
                                             "action": [case["force"]]} for case in doc["cases"]]}
    again = parse_cases(as_action, env)
    np.testing.assert_array_equal(again.action, cases.action)
    for key in env.layout_fields:
        np.testing.assert_array_equal(again.layout[key], cases.layout[key])


def _mutations(env: Env) -> list[tuple[str, Any, tuple[str, ...]]]:
    """(id, the bad document, substrings the error must contain: the field it names and what is wrong)."""
    other = next(name for name in ENV_NAMES if name != env.name)
    nan, inf = float("nan"), float("inf")
    space = env.action_space
    h, a = space.horizon, space.dim
    good = _valid_doc(env)["cases"][1]["action"]

    def case(**change: Any) -> dict[str, Any]:
        doc = _valid_doc(env)
        doc["cases"][1] = {**doc["cases"][1], **change}
        return doc

    def drop(key: str) -> dict[str, Any]:
        doc = _valid_doc(env)
        del doc["cases"][1][key]
        return doc

    def action_with(k: int, j: int, value: float) -> list[list[float]]:
        action: list[list[float]] = copy.deepcopy(good)
        action[k][j] = value
        return action

    step = min(3, h - 1)
    if space.shape == "ball":
        over = [[0.0] * a for _ in range(h)]
        over[step][0] = 1.01 * space.limit[0]
        past: tuple[str, ...] = (f"cases[1].action step {step} has norm", "past the limit")
    else:
        j = a - 1
        over = action_with(step, j, -1.01 * space.limit[j])
        past = (f"cases[1].action step {step} {space.names[j]} is", "past the limit")
    shape = (f"cases[1].action must be [H, A] = {h} lists of {a} numbers",)
    out: list[tuple[str, Any, tuple[str, ...]]] = [
        ("wrong-env", {**_valid_doc(env), "env": other}, ("env", repr(other))),
        ("unknown-env", {**_valid_doc(env), "env": "nope"}, ("env", "'nope'")),
        ("no-cases", {"env": env.name}, ("cases", "non-empty")),
        ("empty-cases", {"env": env.name, "cases": []}, ("cases", "non-empty")),
        ("not-an-object", [1, 2, 3], ("object",)),
        ("case-not-object", {"env": env.name, "cases": [[0.0]]}, ("cases[0]", "object")),
        ("missing-action", drop("action"), shape),
        ("action-too-long", case(action=[*good, good[0]]), shape),
        ("action-too-short", case(action=good[:-1]), shape),
        ("action-step-too-wide", case(action=[[*s, 0.0] for s in good]), shape),
        ("action-flat", case(action=good[0]), shape),
        ("action-string", case(action=[["1"] * a for _ in range(h)]), shape),
        ("action-bool", case(action=[[True] * a for _ in range(h)]), shape),
        ("nan-action", case(action=action_with(step, 0, nan)), ("cases[1].action", "non-finite")),
        ("inf-action", case(action=action_with(0, a - 1, inf)), ("cases[1].action", "non-finite")),
        ("action-past-limit", case(action=over), past),
        ("force-and-action", case(force=[0.0] * a), ("cases[1]", "unknown field 'force'")),
        ("unknown-field", case(speed=[1.0]), ("cases[1]", "unknown field 'speed'")),
        # Every object at the origin: on the tower (towers), into the arm's base (arms).
        ("overlap", case(**{k: [0.0] * w for k, w in env.layout_fields.items() if k != "joints"}),
         ("case 1", "overlaps")),
    ]
    if h > 1:  # the first release's force is a one-step action only
        doc = drop("action")
        doc["cases"][1]["force"] = good[0]
        out.append(("force-on-a-multi-step-scene", doc, ("cases[1]", "unknown field 'force'")))
    for key, width in env.layout_fields.items():
        numbers = (f"cases[1].{key} must be a list of {width} numbers",)
        out += [
            (f"missing-{key}", drop(key), numbers),
            (f"{key}-too-long", case(**{key: [0.1] * (width + 1)}), numbers),
            (f"{key}-scalar", case(**{key: 0.0}), numbers),
            (f"{key}-string", case(**{key: ["1"] * width}), numbers),
            (f"{key}-bool", case(**{key: [True] * width}), numbers),
            (f"nan-{key}", case(**{key: [nan] * width}), (f"cases[1].{key}", "non-finite")),
            (f"inf-{key}", case(**{key: [inf] * width}), (f"cases[1].{key}", "non-finite")),
            (f"far-{key}", case(**{key: [1e3] * width}), (key, "past 100")),
        ]
    if "joints" in env.layout_fields:
        out.append(("joints-past-range", case(joints=[10.0] * env.layout_fields["joints"]),
                    ("case 1", "joints[0]", "past the joint range")))
    return out


@pytest.mark.parametrize("env_name", ENV_NAMES)
def test_parse_cases_rejects_bad_input_naming_the_field(env_name: str) -> None:
    env = make_env(env_name)
    for name, doc, expected in _mutations(env):
        with pytest.raises(CasesError) as info:
            parse_cases(doc, env)
        for part in expected:
            assert part in str(info.value), (name, part, str(info.value))


@pytest.mark.parametrize("env_name", ENV_NAMES)
def test_load_cases_reads_files_and_rejects_bad_files(env_name: str, tmp_path: Path) -> None:
    env = make_env(env_name)
    space = env.action_space
    good = tmp_path / "good.json"
    good.write_text(json.dumps(_valid_doc(env)))
    assert load_cases(good, env).action.shape == (2, space.horizon, space.dim)
    with pytest.raises(CasesError, match="does not exist"):
        load_cases(tmp_path / "nope.json", env)
    bad = tmp_path / "bad.json"
    bad.write_text(f'{{"env": "{env_name}", "cases": [')
    with pytest.raises(CasesError, match="JSON"):
        load_cases(bad, env)
    # A literal NaN (json.dumps writes one; json.loads reads it) is refused, naming the action.
    doc = _valid_doc(env)
    doc["cases"][0]["action"][0][0] = float("nan")
    literal_nan = tmp_path / "nan.json"
    literal_nan.write_text(json.dumps(doc))
    assert "NaN" in literal_nan.read_text()
    with pytest.raises(CasesError, match=r"cases\[0\]\.action has a non-finite"):
        load_cases(literal_nan, env)


@pytest.mark.parametrize("env_name", TOWERS)
def test_measure_full_push_topples_zero_force_does_nothing(env_name: str) -> None:
    env = _tower(env_name)
    cases = parse_cases(_push_doc(env), env)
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
    cases = parse_cases(_push_doc(_tower(env_name)) if env_name in TOWERS else _valid_doc(env), env)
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


@pytest.mark.parametrize("env_name", ENV_NAMES)
def test_parse_cases_does_not_mutate_input(env_name: str) -> None:
    env = make_env(env_name)
    docs = [_valid_doc(env), *([_push_doc(_tower(env_name))] if env_name in TOWERS else [])]
    for doc in docs:
        before = copy.deepcopy(doc)
        parse_cases(doc, env)
        assert doc == before


def test_layout_from_cases_matches_documented_coordinates() -> None:
    env = _tower("tower3d")
    cases = parse_cases(_push_doc(env), env)
    qpos, _ = env.initial_qpos_qvel(cases.layout)
    boxes = env.box_positions(qpos)
    np.testing.assert_allclose(boxes[0, 0, :2], cases.layout["tower"][0], atol=1e-9)
    states = env.object_states(qpos, np.zeros((2, env.model.nv)))
    np.testing.assert_allclose(states[:, 0, :2], cases.layout["ball"], atol=1e-9)
    np.testing.assert_allclose(states[:, 0, 2], env.config.ball_radius, atol=2e-3)  # resting on the floor
    assert isinstance(cases.layout, Layout)


@pytest.mark.parametrize("env_name", ARMS)
def test_arm_layout_from_cases_matches_documented_coordinates(env_name: str) -> None:
    env = _arm(env_name)
    cases = parse_cases(_valid_doc(env), env)
    qpos, qvel = env.initial_qpos_qvel(cases.layout)
    states = env.object_states(qpos, qvel)
    nj = env.action_space.dim
    np.testing.assert_allclose(states[:, :nj, JOINT_Q], cases.layout["joints"], atol=1e-12)
    # Each object field is the table (x, y) of its first body (a tower: its bottom box).
    names = [r.body for r in env.rows]
    for field, bodies in env.fields.items():
        np.testing.assert_allclose(states[:, names.index(bodies[0]), :2], cases.layout[field], atol=1e-9)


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


def test_first_release_force_errors_name_force() -> None:
    env = make_env("tower2d")
    base = {"ball": [-0.3], "tower": [0.0]}
    with pytest.raises(CasesError, match=r"cases\[0\]\.force step 0 has norm 31"):
        parse_cases({"env": "tower2d", "cases": [{**base, "force": [31.0, 0.0]}]}, env)
    with pytest.raises(CasesError, match=r"cases\[0\]\.force must be a list of 2 numbers"):
        parse_cases({"env": "tower2d", "cases": [{**base, "force": [1.0]}]}, env)
