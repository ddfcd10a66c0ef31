"""Cases files (mpcu.evaluate.parse_cases, load_cases), for every scene: the documents they take (and the first
release's ``force`` format), errors naming the field, and the layouts they give."""

from __future__ import annotations

import copy
import json
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from mpcu.envs import ENV_NAMES, Layout, make_env
from mpcu.envs._arm import ArmEnv
from mpcu.envs.base import Env
from mpcu.evaluate import CasesError, load_cases, parse_cases
from mpcu.state import JOINT_Q
from tests.support import TOWERS, cases_doc, push_cases_doc, tower_env

ARMS = ("arm2d", "arm3d")


def _arm(name: str) -> ArmEnv:
    env = make_env(name)
    assert isinstance(env, ArmEnv)
    return env


@pytest.mark.parametrize("env_name", ENV_NAMES)
def test_parse_cases_accepts_valid_document(env_name: str) -> None:
    env = make_env(env_name)
    space = env.action_space
    doc = cases_doc(env)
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
    env = tower_env(env_name)
    doc = push_cases_doc(env)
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
    good = cases_doc(env)["cases"][1]["action"]

    def case(**change: Any) -> dict[str, Any]:
        doc = cases_doc(env)
        doc["cases"][1] = {**doc["cases"][1], **change}
        return doc

    def drop(key: str) -> dict[str, Any]:
        doc = cases_doc(env)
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
        ("wrong-env", {**cases_doc(env), "env": other}, ("env", repr(other))),
        ("unknown-env", {**cases_doc(env), "env": "nope"}, ("env", "'nope'")),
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
    good.write_text(json.dumps(cases_doc(env)))
    assert load_cases(good, env).action.shape == (2, space.horizon, space.dim)
    with pytest.raises(CasesError, match="does not exist"):
        load_cases(tmp_path / "nope.json", env)
    bad = tmp_path / "bad.json"
    bad.write_text(f'{{"env": "{env_name}", "cases": [')
    with pytest.raises(CasesError, match="JSON"):
        load_cases(bad, env)
    # A literal NaN (json.dumps writes one; json.loads reads it) is refused, naming the action.
    doc = cases_doc(env)
    doc["cases"][0]["action"][0][0] = float("nan")
    literal_nan = tmp_path / "nan.json"
    literal_nan.write_text(json.dumps(doc))
    assert "NaN" in literal_nan.read_text()
    with pytest.raises(CasesError, match=r"cases\[0\]\.action has a non-finite"):
        load_cases(literal_nan, env)


@pytest.mark.parametrize("env_name", ENV_NAMES)
def test_parse_cases_does_not_mutate_input(env_name: str) -> None:
    env = make_env(env_name)
    docs = [cases_doc(env), *([push_cases_doc(tower_env(env_name))] if env_name in TOWERS else [])]
    for doc in docs:
        before = copy.deepcopy(doc)
        parse_cases(doc, env)
        assert doc == before


def test_layout_from_cases_matches_documented_coordinates() -> None:
    env = tower_env("tower3d")
    cases = parse_cases(push_cases_doc(env), env)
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
    cases = parse_cases(cases_doc(env), env)
    qpos, qvel = env.initial_qpos_qvel(cases.layout)
    states = env.object_states(qpos, qvel)
    nj = env.action_space.dim
    np.testing.assert_allclose(states[:, :nj, JOINT_Q], cases.layout["joints"], atol=1e-12)
    # Each object field is the table (x, y) of its first body (a tower: its bottom box).
    names = [r.body for r in env.rows]
    for field, bodies in env.fields.items():
        np.testing.assert_allclose(states[:, names.index(bodies[0]), :2], cases.layout[field], atol=1e-9)


def test_first_release_force_errors_name_force() -> None:
    env = make_env("tower2d")
    base = {"ball": [-0.3], "tower": [0.0]}
    with pytest.raises(CasesError, match=r"cases\[0\]\.force step 0 has norm 31"):
        parse_cases({"env": "tower2d", "cases": [{**base, "force": [31.0, 0.0]}]}, env)
    with pytest.raises(CasesError, match=r"cases\[0\]\.force must be a list of 2 numbers"):
        parse_cases({"env": "tower2d", "cases": [{**base, "force": [1.0]}]}, env)
