"""The interactive scene's science (mpcu.probe): plans from a given force, MuJoCo and the model side by side."""

from __future__ import annotations

import copy
import math

import numpy as np
import pytest
import torch

from mpcu.envs import ENV_NAMES, Layout, make_env
from mpcu.models import to_model_state
from mpcu.probe import NonFiniteError, Probe, ProbeConfig, model_to_object_states
from mpcu.sim import simulate
from mpcu.storage import default_run_dir, load_run
from mpcu.train import scenario_errors


def _layout(env_name: str, seed: int = 4) -> Layout:
    return make_env(env_name).sample_layouts(1, generator=np.random.default_rng(seed))


@pytest.fixture(params=ENV_NAMES)
def probe(request: pytest.FixtureRequest) -> Probe:
    env = str(request.param)
    return Probe(env, load_run(default_run_dir(env)), _layout(env))


def _towards_tower(probe: Probe, fraction: float = 1.0) -> np.ndarray:
    d = probe.initial_states[1, 0:3] - probe.ball_centre
    d[2] = 0.0
    world = d / np.linalg.norm(d) * fraction * probe.env.max_force
    return np.asarray(world[[0, 2]] if probe.env.action_dim == 2 else world)


def test_config_budget_and_validation() -> None:
    config = ProbeConfig(iterations=5, restarts=7)
    assert config.budget == 35
    for bad, field in (({"planner": "nope"}, "planner"), ({"iterations": 0}, "iterations"),
                       ({"restarts": 0}, "restarts"), ({"step_size": math.nan}, "step_size"),
                       ({"step_size": 0.0}, "step_size")):
        with pytest.raises(ValueError, match=field):
            ProbeConfig(**bad)


def test_gradient_ascends_from_the_given_force(probe: Probe) -> None:
    start = -_towards_tower(probe, 0.4)  # pointing away: a miss
    plan = probe.plan(start, ProbeConfig(iterations=6, restarts=4))
    assert plan.all_iterates is not None and plan.all_scores is not None
    assert plan.all_iterates.shape == (6, 4, 1, probe.env.action_dim)
    assert plan.evaluations == 24
    # Restart 0 starts exactly at the given force; the chosen action is restart best_restart's best iterate.
    np.testing.assert_allclose(plan.all_iterates[0, 0, 0].numpy(), start, rtol=1e-6)
    k = int(torch.argmax(plan.all_scores[:, plan.best_restart]))
    assert torch.equal(plan.all_iterates[k, plan.best_restart], plan.action)
    assert plan.score == pytest.approx(float(plan.all_scores.max()))
    # Ascent: restart 0's curiosity rises from the dragged force.
    assert float(plan.all_scores[:, 0].max()) > float(plan.all_scores[0, 0])


def test_forces_past_the_limit_are_clamped(probe: Probe) -> None:
    huge = _towards_tower(probe, 5.0)
    assert np.linalg.norm(probe.clamp(huge)) == pytest.approx(probe.env.max_force)
    (trial,) = probe.trials(huge[None])
    assert np.linalg.norm(trial.force) == pytest.approx(probe.env.max_force)


def test_trials_match_mujoco_and_the_models(probe: Probe) -> None:
    forces = np.stack([-_towards_tower(probe, 0.4), _towards_tower(probe, 1.0)])
    miss, hit = probe.trials(forces)
    forces = np.stack([miss.force, hit.force])  # as clamped (an ulp can separate |f| from max_force)
    truth = simulate(probe.env, np.repeat(probe.qpos, 2, 0), np.repeat(probe.qvel, 2, 0), forces, nthread=1)
    np.testing.assert_array_equal(miss.true_states, truth.states[0])
    np.testing.assert_array_equal(hit.true_states, truth.states[1])
    assert miss.predicted_states.shape == miss.true_states.shape
    np.testing.assert_allclose(miss.predicted_states[0], probe.initial_states, atol=1e-5)
    actual = torch.log(scenario_errors(probe.models.dynamics, to_model_state(torch.from_numpy(truth.states).float()),
                                       torch.from_numpy(forces).float(), probe.env.push_control_steps))
    assert [miss.actual_log_error, hit.actual_log_error] == pytest.approx(actual.tolist(), rel=1e-5)
    assert [miss.predicted_log_error, hit.predicted_log_error] == pytest.approx(probe.curiosity(forces).tolist())
    # A full push straight at the tower knocks it; a push away touches nothing.
    assert hit.interacted and hit.boxes_moved >= 1 and not miss.interacted and miss.boxes_moved == 0
    # The shipped curiosity model ranks the hit above the miss, and so does the model's actual error.
    assert hit.predicted_log_error > miss.predicted_log_error
    assert hit.actual_log_error > miss.actual_log_error


def test_model_states_convert_back_to_object_states() -> None:
    env = make_env("tower3d")
    rng = np.random.default_rng(0)
    states = np.zeros((5, env.n_objects, 13))
    states[..., 0:6] = rng.normal(size=(5, env.n_objects, 6))
    states[..., 6:9] = rng.uniform(-1.2, 1.2, size=(5, env.n_objects, 3))
    states[..., 9:12] = rng.normal(size=(5, env.n_objects, 3))
    states[..., 12] = np.asarray(env.categories, dtype=float)
    back = model_to_object_states(to_model_state(torch.from_numpy(states)), env.categories)
    np.testing.assert_allclose(back, states, atol=1e-9)


def test_a_model_returning_nan_is_reported() -> None:
    models = copy.deepcopy(load_run(default_run_dir("tower2d")))
    with torch.no_grad():
        next(models.curiosity.net.parameters()).fill_(math.nan)
    probe = Probe("tower2d", models, _layout("tower2d"))
    with pytest.raises(NonFiniteError, match="non-finite"):
        probe.plan(np.array([10.0, 0.0]), ProbeConfig(iterations=2, restarts=2))
    with pytest.raises(NonFiniteError, match="non-finite"):
        probe.trials(np.array([[10.0, 0.0]]))


def test_probe_refuses_another_scenes_model_and_batches() -> None:
    with pytest.raises(ValueError, match="trained on tower2d"):
        Probe("tower3d", load_run(default_run_dir("tower2d")), _layout("tower3d"))
    env = make_env("tower2d")
    with pytest.raises(ValueError, match="one layout"):
        Probe(env, load_run(default_run_dir("tower2d")), env.sample_layouts(2, generator=np.random.default_rng(0)))
