"""Evaluation (mpcu.evaluate): cases files, ground-truth measurement, summaries and exports."""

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
from mpcu.data import GenerateConfig
from mpcu.envs import ENV_NAMES, Layout, TowerEnv, make_env
from mpcu.evaluate import (
    MOVED_FRACTION,
    CasesError,
    EvalConfig,
    evaluate,
    export_records,
    held_out_cases,
    load_cases,
    measure,
    parse_cases,
)
from mpcu.planners import PLANNERS
from mpcu.sim import Simulator
from tests.support import TinyRuns, body_positions, plain_replay

SUMMARY_KEYS = {
    "planner", "interaction_rate", "multi_interaction_rate", "topple_rate", "pre_interaction_rate",
    "model_evaluations", "decision_ms_median",
}


def _touching(env: TowerEnv) -> float:
    return env.config.box_edge / 2 + env.config.ball_radius + env.config.min_gap


def _valid_doc(env: TowerEnv) -> dict[str, Any]:
    """A well-formed cases document with two cases: a touching ball and a far one."""
    t = _touching(env)
    if env.action_dim == 2:
        cases = [{"ball": [0.2 - t], "tower": [0.2], "force": [env.max_force, 0.0]},
                 {"ball": [0.9], "tower": [0.0], "force": [-3.0, 1.0]}]
    else:
        cases = [{"ball": [0.2 - t, 0.1], "tower": [0.2, 0.1], "force": [env.max_force, 0.0, 0.0]},
                 {"ball": [0.5, 0.6], "tower": [0.0, 0.0], "force": [-3.0, 1.0, 2.0]}]
    return {"env": env.name, "cases": cases}


@pytest.mark.parametrize("env_name", ENV_NAMES)
def test_parse_cases_accepts_valid_document(env_name: str) -> None:
    env = make_env(env_name)
    doc = _valid_doc(env)
    cases = parse_cases(json.loads(json.dumps(doc)), env)
    d = 1 if env.action_dim == 2 else 2
    assert cases.layout.ball.shape == cases.layout.tower.shape == (2, d)
    assert cases.force.shape == (2, env.action_dim)
    np.testing.assert_array_equal(cases.force[1], doc["cases"][1]["force"])
    # Integers are numbers too.
    doc["cases"][1]["force"] = [int(v) for v in doc["cases"][1]["force"]]
    parse_cases(doc, env)


def _mutations(env: TowerEnv) -> list[tuple[str, Any, str]]:
    """(id, mutate(doc) -> doc, the field the error must name)."""
    other = next(name for name in ENV_NAMES if name != env.name)
    nan, inf = float("nan"), float("inf")
    d = 1 if env.action_dim == 2 else 2

    def case(**change: Any) -> dict[str, Any]:
        doc = _valid_doc(env)
        doc["cases"][1] = {**doc["cases"][1], **change}
        return doc

    def drop(key: str) -> dict[str, Any]:
        doc = _valid_doc(env)
        del doc["cases"][1][key]
        return doc

    over = [0.0] * env.action_dim
    over[0] = env.max_force * 1.01
    overlap = [0.01] * d
    return [
        ("wrong-env", {**_valid_doc(env), "env": other}, "env"),
        ("unknown-env", {**_valid_doc(env), "env": "nope"}, "env"),
        ("no-cases", {"env": env.name}, "cases"),
        ("empty-cases", {"env": env.name, "cases": []}, "cases"),
        ("not-an-object", [1, 2, 3], "object"),
        ("case-not-object", {"env": env.name, "cases": [[0.0]]}, "cases[0]"),
        ("missing-force", drop("force"), "force"),
        ("missing-ball", drop("ball"), "ball"),
        ("missing-tower", drop("tower"), "tower"),
        ("force-too-long", case(force=[1.0] * (env.action_dim + 1)), "force"),
        ("ball-too-long", case(ball=[1.0] * (d + 1)), "ball"),
        ("tower-scalar", case(tower=0.0), "tower"),
        ("force-string", case(force=["1"] * env.action_dim), "force"),
        ("force-bool", case(force=[True] * env.action_dim), "force"),
        ("nan-force", case(force=[nan] * env.action_dim), "force"),
        ("inf-ball", case(ball=[inf] * d), "ball"),
        ("nan-tower", case(tower=[nan] * d), "tower"),
        ("force-past-max", case(force=over), "max_force"),
        ("overlap", case(ball=overlap, tower=[0.0] * d), "overlaps"),
        ("unknown-field", case(speed=[1.0]), "speed"),
    ]


@pytest.mark.parametrize("env_name", ENV_NAMES)
def test_parse_cases_rejects_bad_input_naming_the_field(env_name: str) -> None:
    env = make_env(env_name)
    for name, doc, field in _mutations(env):
        with pytest.raises(CasesError) as info:
            parse_cases(doc, env)
        assert field in str(info.value), (name, str(info.value))
        if name not in ("wrong-env", "unknown-env", "no-cases", "empty-cases", "not-an-object"):
            assert "cases[" in str(info.value) or name == "overlap", (name, str(info.value))


@pytest.mark.parametrize("env_name", ENV_NAMES)
def test_load_cases_reads_files_and_rejects_bad_files(env_name: str, tmp_path: Path) -> None:
    env = make_env(env_name)
    good = tmp_path / "good.json"
    good.write_text(json.dumps(_valid_doc(env)))
    assert len(load_cases(good, env).force) == 2
    with pytest.raises(CasesError, match="does not exist"):
        load_cases(tmp_path / "nope.json", env)
    bad = tmp_path / "bad.json"
    bad.write_text('{"env": "tower2d", "cases": [')
    with pytest.raises(CasesError, match="JSON"):
        load_cases(bad, env)
    literal_nan = tmp_path / "nan.json"
    literal_nan.write_text(json.dumps(_valid_doc(env)).replace(str(env.max_force), "NaN", 1))
    with pytest.raises(CasesError, match="non-finite"):
        load_cases(literal_nan, env)


@pytest.mark.parametrize("env_name", ENV_NAMES)
def test_measure_full_push_topples_zero_force_does_nothing(env_name: str) -> None:
    env = make_env(env_name)
    cases = parse_cases(_valid_doc(env), env)
    qpos, qvel = env.initial_qpos_qvel(cases.layout)
    force = cases.force[:1]  # full force, straight at the tower, from a touching ball
    with Simulator(env) as sim:
        hit = measure(env, sim, qpos[:1], qvel[:1], force)
        rest = measure(env, sim, qpos[:1], qvel[:1], np.zeros_like(force))
    assert hit.moved.all() and hit.toppled.all()
    assert (hit.displacement > MOVED_FRACTION * env.box_edge).all()
    assert not rest.moved.any() and not rest.toppled.any()
    assert rest.displacement.max() < 1e-3


@pytest.mark.parametrize("env_name", ENV_NAMES)
def test_held_out_cases_are_valid_and_seeded(env_name: str) -> None:
    env = make_env(env_name)
    a, b, c = (held_out_cases(env, 20, seed=s) for s in (0, 0, 1))
    env.validate_layout(a.layout)
    np.testing.assert_array_equal(a.force, b.force)
    np.testing.assert_array_equal(a.layout.ball, b.layout.ball)
    assert not np.array_equal(a.force, c.force)
    assert np.linalg.norm(a.force, axis=-1).max() <= env.max_force
    # A stream apart from generate's: seed 0 here is not generate's seed-0 layouts.
    generated = env.sample_layouts(20, generator=np.random.default_rng(0))
    assert not np.array_equal(a.layout.ball, generated.ball)


@pytest.mark.parametrize("planner", sorted(PLANNERS))
@pytest.mark.parametrize("env_name", ENV_NAMES)
def test_evaluate_summary(env_name: str, planner: str, tiny: TinyRuns) -> None:
    env = make_env(env_name)
    models = tiny.run(env_name).result.models
    config = EvalConfig(env=env_name, planner=planner, budget=32, episodes=5, seed=0)
    result = evaluate(config, models)
    s = result.summary
    assert set(s) >= SUMMARY_KEYS
    assert s["planner"] == planner and s["cases"] == 5
    for key in ("interaction_rate", "multi_interaction_rate", "topple_rate", "pre_interaction_rate"):
        assert 0.0 <= s[key] <= 1.0
    assert s["multi_interaction_rate"] <= s["interaction_rate"]
    assert s["decision_ms_median"] >= 0.0 and math.isfinite(s["decision_ms_median"])
    if planner == "random":
        assert s["model_evaluations"] == 0
    else:
        assert 0 < s["model_evaluations"] <= config.budget
    assert result.action.shape == (5, env.action_dim)
    assert (np.linalg.norm(result.action, axis=-1) <= env.max_force * (1 + 1e-9)).all()
    # The rates are MuJoCo's ground truth for the chosen and the initial forces.
    cases = held_out_cases(env, 5, seed=0)
    qpos, qvel = env.initial_qpos_qvel(cases.layout)
    np.testing.assert_array_equal(result.qpos, qpos)
    with Simulator(env) as sim:
        post = measure(env, sim, qpos, qvel, result.action)
        pre = measure(env, sim, qpos, qvel, cases.force)
    assert s["interaction_rate"] == float(post.moved.any(-1).mean())
    assert s["pre_interaction_rate"] == float(pre.moved.any(-1).mean())
    assert s["topple_rate"] == float(post.toppled.mean())


@pytest.mark.parametrize("env_name", ENV_NAMES)
def test_evaluate_is_deterministic(env_name: str, tiny: TinyRuns) -> None:
    models = tiny.run(env_name).result.models
    config = EvalConfig(env=env_name, planner="gradient", budget=32, episodes=3, seed=2)
    a, b = evaluate(config, models), evaluate(config, models)
    np.testing.assert_array_equal(a.action, b.action)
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


@pytest.mark.parametrize("env_name", ENV_NAMES)
def test_export_records_replay_with_plain_mujoco(env_name: str, tiny: TinyRuns) -> None:
    env = make_env(env_name)
    models = tiny.run(env_name).result.models
    cases = parse_cases(_valid_doc(env), env)
    result = evaluate(EvalConfig(env=env_name, planner="gradient", budget=32), models, cases)
    doc = json.loads(json.dumps(export_records(result, env)))
    scene = json.loads(json.dumps(env.export()))
    assert doc["env"] == env_name and len(doc["cases"]) == 2
    assert doc["moved_threshold"] == pytest.approx(MOVED_FRACTION * scene["box_edge"])
    assert set(doc["summary"]) >= SUMMARY_KEYS
    for i, record in enumerate(doc["cases"]):
        force = np.asarray(record["force"])
        assert force.shape == (3,)
        assert np.linalg.norm(force) <= scene["max_force"] * (1 + 1e-9)
        if env_name == "tower2d":
            assert force[1] == 0.0
        np.testing.assert_allclose(record["initial_force"], env.world_force(cases.force[i : i + 1])[0])
        # ctrl: the world force's components along the exported actuators (force_x, force_z, ...).
        ctrl = np.array([force["xyz".index(name[-1])] for name in scene["actuators"]])
        qpos, qvel = np.asarray(record["qpos"]), np.asarray(record["qvel"])
        final = plain_replay(scene, qpos, qvel, ctrl)[-1]
        boxes = list(scene["box_bodies"])
        moved = np.linalg.norm(body_positions(scene, final, boxes) - body_positions(scene, qpos, boxes), axis=-1)
        np.testing.assert_allclose(moved, record["box_displacement"], atol=1e-6)
        assert record["interaction"] == bool((moved > doc["moved_threshold"]).any())
        assert record["toppled"] == bool(
            body_positions(scene, final, boxes)[-1, 2] < 0.5 * body_positions(scene, qpos, boxes)[-1, 2])


def test_parse_cases_does_not_mutate_input() -> None:
    env = make_env("tower2d")
    doc = _valid_doc(env)
    before = copy.deepcopy(doc)
    parse_cases(doc, env)
    assert doc == before


def test_layout_from_cases_matches_documented_coordinates() -> None:
    env = make_env("tower3d")
    cases = parse_cases(_valid_doc(env), env)
    qpos, _ = env.initial_qpos_qvel(cases.layout)
    boxes = env.box_positions(qpos)
    np.testing.assert_allclose(boxes[0, 0, :2], cases.layout.tower[0], atol=1e-9)
    states = env.object_states(qpos, np.zeros((2, env.model.nv)))
    np.testing.assert_allclose(states[:, 0, :2], cases.layout.ball, atol=1e-9)
    np.testing.assert_allclose(states[:, 0, 2], env.config.ball_radius, atol=2e-3)  # resting on the floor
    assert isinstance(cases.layout, Layout)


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
