"""Closed-loop goal-reaching MPC (mpcu.plan.mpc, mpcu.plan.goals, ``mpcu mpc``): the loop, goals, errors, replay."""

from __future__ import annotations

import json
import math
from pathlib import Path
from typing import Any

import mujoco
import numpy as np
import pytest
import torch

from mpcu.envs import make_env
from mpcu.evaluate import held_out_cases
from mpcu.learn.models import M_POS, TrainedModels, to_model_state
from mpcu.plan.goals import (
    GOAL_MIN_TRAVEL,
    GoalsError,
    check_goal,
    goal_objects,
    parse_goals,
    plane_axes,
    sample_goals,
    start_positions,
)
from mpcu.plan.mpc import MPCConfig, run_mpc
from mpcu.plan.objectives import goal_objective
from mpcu.storage import default_run_dir, load_run
from tests.support import run_cli

TINY_BUDGET = 20 * 32
"""32 candidates' worth of 20-step rollouts per re-plan: enough to push the object somewhere useful."""


@pytest.fixture(scope="module")
def shipped() -> dict[str, TrainedModels]:
    return {name: load_run(default_run_dir(name)) for name in ("tower2d", "arm2d")}


def _goals_doc(env_name: str, goal: Any, *, n: int = 1) -> dict[str, Any]:
    """A goals file for ``env_name``: ``n`` held-out layouts, each with ``goal`` (written as given)."""
    env = make_env(env_name)
    layout = env.sample_layouts(n, generator=np.random.default_rng(5))
    return {"env": env_name, "cases": [{**{k: v[i].tolist() for k, v in layout.items()}, "goal": goal}
                                       for i in range(n)]}


def _replay(doc: dict[str, Any], episode: dict[str, Any]) -> tuple[np.ndarray[Any, Any], list[float]]:
    """Replay an exported episode's chunks with nothing but MuJoCo, from its initial qpos/qvel, in one run.

    Returns the object's final centre and the largest qpos gap to each chunk's recorded qpos.
    """
    model = mujoco.MjModel.from_xml_string(make_env(doc["env"]).export()["mjcf"])
    data = mujoco.MjData(model)
    data.qpos[:], data.qvel[:] = episode["qpos"], episode["qvel"]
    gaps = []
    for chunk in episode["chunks"]:
        for ctrl in chunk["controls"]:
            data.ctrl[:] = ctrl
            for _ in range(doc["steps_per_control"]):
                mujoco.mj_step(model, data)
        gaps.append(float(np.abs(data.qpos - chunk["qpos"]).max()))
    mujoco.mj_kinematics(model, data)
    return np.array(data.body(doc["object_body"]).xpos), gaps


@pytest.mark.parametrize("env_name", ["tower2d", "arm2d"])
def test_closed_loop_moves_the_object_toward_the_goal(env_name: str, shipped: dict[str, TrainedModels]) -> None:
    config = MPCConfig(env=env_name, episodes=3, seed=0, budget=TINY_BUDGET)
    result = run_mpc(config, shipped[env_name])
    s = result.summary
    env = make_env(env_name)
    assert s["object"] == goal_objects(env)[0]
    assert s["replans"] == 3 * math.ceil(config.time_limit / config.chunk(env))
    assert s["model_evaluations"] <= TINY_BUDGET
    assert s["final_distance_median_m"] < 0.5 * s["initial_distance_median_m"]
    assert s["success_rate"] >= 1 / 3
    for e in result.episodes:
        assert e.success == (e.distance <= env.rows[config.row(env)].size)
        assert sum(len(c.controls) for c in e.chunks) == config.time_limit


def test_goal_objective_running_and_effort_terms(shipped: dict[str, TrainedModels]) -> None:
    models, env = shipped["arm2d"], make_env("arm2d")
    space, row = env.action_space, MPCConfig(env="arm2d").row(env)
    layout = env.sample_layouts(1, generator=np.random.default_rng(0))
    state = to_model_state(torch.from_numpy(env.object_states(*env.initial_qpos_qvel(layout))).float())[0]
    goal = state[row, M_POS] + torch.tensor([0.1, -0.05, 0.0])
    action = space.sample(4, generator=torch.Generator().manual_seed(0))
    with torch.no_grad():
        traj = models.dynamics.rollout(state.expand(4, *state.shape), space.per_step(action))
        squared = ((traj[:, 1:, row, M_POS] - goal) ** 2).sum(-1)
        plain = goal_objective(models, space, state, goal, row=row)
        both = goal_objective(models, space, state, goal, row=row, running=0.5, effort=0.01)
        torch.testing.assert_close(plain(action), -squared[:, -1])
        effort = ((action / space.scale) ** 2).mean((1, 2))
        torch.testing.assert_close(both(action), -squared[:, -1] - 0.5 * squared.mean(1) - 0.01 * effort)
    assert plain.cost == both.cost == space.steps  # the same rollout, whatever the weights


def test_same_seed_same_episodes(shipped: dict[str, TrainedModels]) -> None:
    config = MPCConfig(env="tower2d", episodes=1, seed=3, budget=TINY_BUDGET)
    a, b = run_mpc(config, shipped["tower2d"]), run_mpc(config, shipped["tower2d"])
    assert all(np.array_equal(x.plan, y.plan) and np.array_equal(x.qpos, y.qpos)
               for x, y in zip(a.episodes[0].chunks, b.episodes[0].chunks, strict=True))


@pytest.mark.parametrize("env_name", ["tower2d", "arm2d"])
def test_sampled_goals_are_reachable_and_held_out(env_name: str) -> None:
    env = make_env(env_name)
    row = MPCConfig(env=env_name).row(env)
    goals = sample_goals(env, 4, row=row, seed=0)
    start = start_positions(env, goals.layout, row)
    axes = list(plane_axes(env))
    travel = np.linalg.norm((goals.goal - start)[:, axes], axis=-1)
    assert (travel >= GOAL_MIN_TRAVEL * env.rows[row].size).all()
    for i in range(4):
        check_goal(env, row, start[i], goals.goal[i])
    first = next(iter(env.layout_fields))
    evaluate_layouts = held_out_cases(env, 4, seed=0).layout[first]
    generate_layouts = env.sample_layouts(4, generator=np.random.default_rng(0))[first]
    assert not np.allclose(goals.layout[first], evaluate_layouts)
    assert not np.allclose(goals.layout[first], generate_layouts)


def test_bad_config_is_one_line() -> None:
    cases: list[tuple[dict[str, Any], str]] = [
        ({"planner": "nope"}, "unknown planner 'nope'"), ({"object": "box0"}, "no goal object"),
        ({"replan_every": 21}, "replan_every"), ({"budget": 19}, "budget"), ({"effort": math.nan}, "effort"),
    ]
    for kwargs, match in cases:
        with pytest.raises(ValueError, match=match) as info:
            MPCConfig(env="arm2d", **kwargs)
        assert "\n" not in str(info.value)


@pytest.mark.parametrize(("env_name", "goal", "loc", "match"), [
    ("arm2d", [2.0, 0.0], "goal", "out of reach: 2.000 m from the arm base, past the arm's reach"),
    ("arm2d", [0.3, math.nan], "goal", "non-finite"),
    ("arm2d", [0.3, math.inf, 0.05], "goal", "non-finite"),
    ("arm2d", [0.3], "goal", "list of 2 numbers"),
    ("arm2d", [0.3, 0.1, 0.5], "goal", "off the support"),
    ("tower2d", [0.3, 0.2], "goal", "off the scene's plane"),
    ("tower2d", [9.0, 0.0], "goal", "out of reach"),
])
def test_bad_goal_is_one_line_naming_the_field(env_name: str, goal: list[float], loc: str, match: str) -> None:
    env = make_env(env_name)
    row = MPCConfig(env=env_name).row(env)
    doc = json.loads(json.dumps(_goals_doc(env_name, goal, n=2)))  # NaN and Infinity survive, as in a file
    start = start_positions(env, parse_goals(_goals_doc(env_name, [0.3, 0.0], n=2), env, row=row).layout, row)
    doc["cases"][0]["goal"] = start[0, :2].tolist()  # case 0 is fine: the error is case 1's
    with pytest.raises(GoalsError, match=match) as info:
        parse_goals(doc, env, row=row)
    assert "\n" not in str(info.value)
    assert str(info.value).startswith("cases[1].goal")
    assert info.value.loc == ("cases", 1, loc)


def test_cli_rejects_an_unreachable_goal_in_one_line(tmp_path: Path) -> None:
    path = tmp_path / "goals.json"
    path.write_text(json.dumps(_goals_doc("arm2d", [1.5, 0.0])))
    proc = run_cli("mpc", "--env", "arm2d", "--planner", "gradient", "--goals", path, "--budget", "20")
    assert proc.returncode == 2
    assert len(proc.stderr.strip().splitlines()) == 1
    assert proc.stderr.startswith("mpcu: error: cases[0].goal is out of reach")


def test_cli_rejects_an_unknown_planner_in_one_line() -> None:
    proc = run_cli("mpc", "--env", "arm2d", "--planner", "nope")
    assert proc.returncode == 2
    assert len(proc.stderr.strip().splitlines()) == 1 and "nope" in proc.stderr


def test_cli_export_replays_in_plain_mujoco(tmp_path: Path) -> None:
    out = tmp_path / "mpc.json"
    proc = run_cli("mpc", "--env", "tower2d", "--planner", "gradient", "--episodes", "2", "--seed", "1",
                   "--budget", str(TINY_BUDGET), "--json", "--export", out)
    assert proc.returncode == 0, proc.stderr
    summary = json.loads(proc.stdout)
    assert {"env", "planner", "episodes", "success_rate", "final_distance_median_m", "final_distance_median_sizes",
            "plan_ms_median", "replans", "budget"} <= set(summary)
    doc = json.loads(out.read_text())
    assert doc["summary"] == summary and len(doc["episodes"]) == 2
    axes = doc["plane_axes"]
    for episode in doc["episodes"]:
        final, gaps = _replay(doc, episode)
        assert max(gaps) < 1e-6
        np.testing.assert_allclose(final, episode["final_position"], atol=1e-6)
        distance = float(np.linalg.norm((final - np.asarray(episode["goal"]))[axes]))
        assert distance == pytest.approx(episode["final_distance"], abs=1e-6)
        assert episode["success"] == (distance <= doc["success_radius"])


def test_bench_mpc_prints_every_planner_and_the_checks() -> None:
    from mpcu.bench.mpc import PLANNER_ORDER, bench_mpc

    lines: list[str] = []
    results = bench_mpc("tower2d", 1, lines.append)
    peers = [n for n in PLANNER_ORDER if n not in ("gradient", "random")]
    assert list(results) == [*PLANNER_ORDER, *(f"{n}@equal-time" for n in peers)]
    rows = [line.split()[0] for line in lines[3:3 + len(PLANNER_ORDER)]]
    assert rows == list(PLANNER_ORDER)
    assert any(line.startswith("gradient success >= best peer's at equal budget") for line in lines)
    assert lines[-1].startswith("gradient success >= best peer's at equal wall-clock")
    assert lines[-1].endswith(("PASS", "FAIL"))
    # Each peer re-ran with its budget scaled to gradient's planning time, in whole candidates.
    steps = make_env("tower2d").action_space.steps
    assert all(results[f"{n}@equal-time"]["budget"] % steps == 0 for n in peers)
