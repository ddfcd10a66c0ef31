"""A model's one-step and rollout errors against MuJoCo (mpcu.learn.errors, ``mpcu error``), on the shipped models."""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np
import pytest
import torch

from mpcu.envs import make_env
from mpcu.envs.base import Env
from mpcu.evaluate import held_out_cases
from mpcu.learn.ensemble import mean_of
from mpcu.learn.errors import model_errors
from mpcu.learn.models import M_POS, to_model_state
from mpcu.learn.testsets import TESTSET_KINDS, fixed_cases
from mpcu.sim import simulate
from mpcu.state import FloatArray
from mpcu.storage import default_run_dir, load_run
from tests.support import TinyRuns, run_cli


@pytest.mark.parametrize("env_name", ["tower2d", "arm2d"])
def test_errors_split_by_hits_and_grow_over_the_rollout(env_name: str) -> None:
    env = make_env(env_name)
    models = load_run(default_run_dir(env_name))
    cases = held_out_cases(env, 40, seed=1)
    errors = model_errors(models, env, cases)
    s = errors.summary()
    assert s["cases"] == 40 and 0 < s["hits"] < 40
    for key, value in s.items():
        if key not in ("cases", "hits"):
            assert value is not None and math.isfinite(value) and value >= 0, key
    # The overall figure is the case-weighted mean of hits and misses.
    for name in ("one_step_pose", "rollout_position"):
        mixed = (s[f"{name}_hits"] * s["hits"] + s[f"{name}_misses"] * (40 - s["hits"])) / 40
        assert s[name] == pytest.approx(mixed, rel=1e-9)
    # Open loop, errors compound: the rollout's end is worse than the average single step, and hits are harder.
    assert s["rollout_position"] > s["one_step_position"]
    assert s["one_step_pose_hits"] > s["one_step_pose_misses"]


def test_rollout_error_is_the_open_loop_prediction_against_mujoco() -> None:
    env = make_env("arm2d")
    models = load_run(default_run_dir("arm2d"))
    cases = held_out_cases(env, 3, seed=4)
    errors = model_errors(models, env, cases)
    # By hand: MuJoCo's end state vs the dynamics model fed its own predictions, the sphere in its size.
    qpos, qvel = env.initial_qpos_qvel(cases.layout)
    true = to_model_state(torch.from_numpy(simulate(env, qpos, qvel, cases.action).states).float())
    with torch.no_grad():
        end = models.dynamics.rollout(true[:, 0], env.action_space.per_step(torch.from_numpy(cases.action).float()))
    row = env.targets[0]
    by_hand = (end[:, -1, row, M_POS] - true[:, -1, row, M_POS]).norm(dim=-1) / env.rows[row].size
    np.testing.assert_allclose(errors.rollout_position, by_hand.numpy(), rtol=1e-5)


def test_per_object_errors_are_each_targets_own_and_average_to_the_summary() -> None:
    env = make_env("tower2d")
    models = load_run(default_run_dir("tower2d"))
    cases = fixed_cases(env, "aimed", 6)
    errors = model_errors(models, env, cases)
    assert errors.objects == tuple(env.rows[i].name for i in env.targets) == ("box0", "box1", "box2")
    qpos, qvel = env.initial_qpos_qvel(cases.layout)
    action = env.action_space.project(torch.from_numpy(cases.action)).numpy()
    true = to_model_state(torch.from_numpy(simulate(env, qpos, qvel, action).states).float())
    per_step = env.action_space.per_step(torch.from_numpy(action).float())
    with torch.no_grad():
        end = models.dynamics.rollout(true[:, 0], per_step)[:, -1]
        one = models.dynamics.step(true[:, :-1].flatten(0, 1), per_step.flatten(0, 1)).view(true[:, 1:].shape)
    per = errors.per_object()
    for k, row in enumerate(env.targets):
        by_hand = (end[:, row, M_POS] - true[:, -1, row, M_POS]).norm(dim=-1) / env.rows[row].size
        np.testing.assert_allclose(per[env.rows[row].name]["rollout_position"], by_hand.mean().item(), rtol=1e-5)
        np.testing.assert_allclose(errors.object_rollout_position[:, k], by_hand.numpy(), rtol=1e-5)
        by_hand = ((one[:, :, row, M_POS] - true[:, 1:, row, M_POS]).norm(dim=-1) / env.rows[row].size).mean(1)
        np.testing.assert_allclose(errors.object_one_step_position[:, k], by_hand.numpy(), rtol=1e-5)
        np.testing.assert_allclose(per[env.rows[row].name]["one_step_position"], by_hand.mean().item(), rtol=1e-5)
    summary = errors.summary()
    np.testing.assert_allclose(np.mean([e["rollout_position"] for e in per.values()]), summary["rollout_position"])
    np.testing.assert_allclose(np.mean([e["rollout_rotation"] for e in per.values()]), summary["rollout_rotation"])
    for name in ("one_step_position", "one_step_rotation"):
        np.testing.assert_allclose(np.mean([e[name] for e in per.values()]), summary[name], rtol=1e-6)


def test_a_model_of_another_scene_is_refused() -> None:
    env = make_env("tower3d")
    with pytest.raises(ValueError, match="trained on tower2d"):
        model_errors(load_run(default_run_dir("tower2d")), env, held_out_cases(env, 2, seed=0))


def test_cli_scores_a_cases_file_and_refuses_bad_input(tmp_path: Path) -> None:
    env = make_env("tower2d")
    layout = env.sample_layouts(3, generator=np.random.default_rng(5))
    doc = {"env": "tower2d", "cases": [{**{k: v[i].tolist() for k, v in layout.items()},
                                        "action": [[20.0 * (i - 1), 5.0]]} for i in range(3)]}
    cases = tmp_path / "cases.json"
    cases.write_text(json.dumps(doc))
    proc = run_cli("error", "--env", "tower2d", "--cases", cases, "--json")
    assert proc.returncode == 0, proc.stderr
    summary = json.loads(proc.stdout)
    assert summary["env"] == "tower2d" and summary["cases"] == 3
    assert summary["rollout_rotation"] >= 0
    assert list(summary["per_object"]) == ["box0", "box1", "box2"]
    plain = run_cli("error", "--env", "tower2d", "--cases", cases)
    assert plain.returncode == 0, plain.stderr
    assert "per target, one-step and rollout at the end: box0 " in plain.stdout
    bad_inputs: list[tuple[list[str | Path], str]] = [
        (["--env", "tower3d", "--cases", cases], "not 'tower3d'"),
        (["--env", "tower2d", "--cases", cases, "--episodes", "3"], "give one of"),
        (["--env", "tower2d", "--cases", tmp_path / "missing.json"], "does not exist"),
    ]
    for bad, message in bad_inputs:
        proc = run_cli("error", *bad)
        assert proc.returncode == 2
        lines = proc.stderr.strip().splitlines()
        assert len(lines) == 1 and lines[0].startswith("mpcu: error:") and message in lines[0], proc.stderr


@pytest.mark.parametrize("env_name", ["tower3d", "arm3d"])
def test_fixed_test_sets_are_reproducible_and_the_aimed_one_is_interaction_rich(env_name: str) -> None:
    env = make_env(env_name)
    rates = {}
    for kind in TESTSET_KINDS:
        a, b = fixed_cases(env, kind, 60), fixed_cases(env, kind, 60)
        np.testing.assert_array_equal(a.action, b.action)
        for key in a.layout:
            np.testing.assert_array_equal(a.layout[key], b.layout[key])
        env.action_space.check(a.action)
        qpos, qvel = env.initial_qpos_qvel(a.layout)
        rates[kind] = float(env.measure(*_states_qpos(env, qpos, qvel, a.action)).interacted.mean())
    # Measured on 300 cases: uniform 0.06 (tower3d) / 0.21 (arm3d); aimed 0.95 / 0.94.
    assert rates["uniform"] < 0.4 and rates["aimed"] > 0.8, rates
    with pytest.raises(ValueError, match="testset must be one of"):
        fixed_cases(env, "sideways", 5)  # type: ignore[arg-type]


def _states_qpos(env: Env, qpos: FloatArray, qvel: FloatArray, action: FloatArray) -> tuple[FloatArray, FloatArray]:
    r = simulate(env, qpos, qvel, action)
    return r.states, r.qpos


def test_cli_scores_the_fixed_test_set() -> None:
    proc = run_cli("error", "--env", "tower2d", "--testset", "aimed", "--n", "20", "--json")
    assert proc.returncode == 0, proc.stderr
    summary = json.loads(proc.stdout)
    assert summary["cases"] == 20 and summary["hits"] >= 15


def test_several_runs_score_as_their_mean(tiny: TinyRuns) -> None:
    """``mpcu error --run A --run B``: each step the mean of the runs' predictions (mpcu.learn.ensemble.mean_of);
    runs of different scenes are refused with one line."""
    shipped, small = default_run_dir("tower2d"), tiny.run("tower2d").run_dir
    a, b = load_run(shipped), load_run(small)
    mean = mean_of([a, b])
    env = make_env("tower2d")
    cases = fixed_cases(env, "aimed", 6)
    state = to_model_state(torch.from_numpy(np.asarray(env.object_states(*env.initial_qpos_qvel(cases.layout)),
                                                        dtype=np.float32)))
    action = env.action_space.per_step(torch.from_numpy(np.asarray(cases.action, dtype=np.float32)))[:, 0]
    with torch.no_grad():
        expected = (a.dynamics.step(state, action) + b.dynamics.step(state, action)) / 2
        torch.testing.assert_close(mean.dynamics.step(state, action), expected)
    assert mean_of([a]) is a
    proc = run_cli("error", "--env", "tower2d", "--run", shipped, "--run", small, "--testset", "aimed", "--n", "6",
                   "--json")
    assert proc.returncode == 0, proc.stderr
    summary = json.loads(proc.stdout)
    assert summary["runs"] == 2
    assert summary["rollout_position"] == pytest.approx(model_errors(mean, env, cases).summary()["rollout_position"])
    alone = [model_errors(m, env, cases).summary()["rollout_position"] for m in (a, b)]
    assert summary["rollout_position"] not in alone
    refused = run_cli("error", "--env", "tower2d", "--run", shipped, "--run", default_run_dir("tower3d"), "--n", "2")
    assert refused.returncode == 2
    assert refused.stderr.strip() == "mpcu: error: the runs were trained on different scenes: tower2d, tower3d"
