"""The interactive scene's science (mpcu.plan.probe): plans from a given action, MuJoCo and the model side by side."""

from __future__ import annotations

import copy
import math
from collections.abc import Iterator

import numpy as np
import pytest
import torch

from mpcu.envs import ENV_NAMES, Layout, make_env
from mpcu.learn.models import to_model_state
from mpcu.learn.targets import scenario_errors
from mpcu.plan.planners import gradient_budget
from mpcu.plan.probe import NonFiniteError, Probe, ProbeConfig, model_to_object_states
from mpcu.sim import simulate
from mpcu.storage import default_run_dir, load_run
from tests.support import Array, body_positions

TOWERS = ("tower2d", "tower3d")


def _layout(env_name: str, seed: int = 4) -> Layout:
    return make_env(env_name).sample_layouts(1, generator=np.random.default_rng(seed))


def _probe(env_name: str) -> Probe:
    return Probe(env_name, load_run(default_run_dir(env_name)), _layout(env_name))


@pytest.fixture(params=ENV_NAMES)
def probe(request: pytest.FixtureRequest) -> Iterator[Probe]:
    """A probe of every scene, with its shipped model."""
    with _probe(str(request.param)) as p:
        yield p


@pytest.fixture(params=TOWERS)
def tower_probe(request: pytest.FixtureRequest) -> Iterator[Probe]:
    with _probe(str(request.param)) as p:
        yield p


def _towards_tower(probe: Probe, fraction: float = 1.0) -> Array:
    """A horizontal push ``[1, A]`` from the ball straight at the tower, ``fraction`` of the largest force."""
    d = probe.initial_states[1, 0:3] - probe.actuated_position
    d[2] = 0.0
    world = d / np.linalg.norm(d) * fraction * probe.env.action_space.limit[0]
    axes = probe.env.view.action_axes
    assert axes is not None
    return np.asarray(np.asarray(axes) @ world)[None]


def _sampled(probe: Probe, n: int, seed: int) -> Array:
    """``n`` of the scene's random actions ``[n, H, A]``."""
    space = probe.env.action_space
    return np.asarray(space.sample(n, generator=torch.Generator().manual_seed(seed), dtype=torch.float64).numpy())


def _start(probe: Probe) -> Array:
    """A dragged action ``[H, A]``: for a tower a push away from it (a miss), for an arm weak random torques."""
    if probe.env.name in TOWERS:
        return -_towards_tower(probe, 0.4)
    return np.asarray(0.4 * _sampled(probe, 1, seed=3)[0])


def test_config_budget_and_validation() -> None:
    config = ProbeConfig(iterations=5, restarts=7)
    assert config.budget(1) == 7 * (3 * 4 + 1)  # 4 steps of forward + backward, then the last forward
    assert config.budget(20) == 20 * config.budget(1)
    for bad, field in (({"planner": "nope"}, "planner"), ({"iterations": 0}, "iterations"),
                       ({"restarts": 0}, "restarts"), ({"step_size": math.nan}, "step_size"),
                       ({"step_size": 0.0}, "step_size")):
        with pytest.raises(ValueError, match=field):
            ProbeConfig(**bad)


def test_actuated_position_is_the_actuated_body_at_the_start(probe: Probe) -> None:
    env = probe.env
    expected = body_positions(env.export(), probe.qpos[0], [env.view.actuated_body])[0]
    np.testing.assert_allclose(probe.actuated_position, expected, atol=1e-12)
    if env.name in TOWERS:  # the ball's centre, row 0 of the state
        np.testing.assert_allclose(probe.actuated_position, probe.initial_states[0, 0:3], atol=1e-9)


def test_gradient_ascends_from_the_given_action(probe: Probe) -> None:
    space = probe.env.action_space
    start = _start(probe)
    plan = probe.plan(start, ProbeConfig(iterations=6, restarts=4))
    assert plan.all_iterates is not None and plan.all_scores is not None
    assert plan.all_iterates.shape == (6, 4, space.horizon, space.dim)
    assert plan.action.shape == (space.horizon, space.dim)
    assert plan.evaluations == gradient_budget(4, 6, space.horizon)  # the curiosity costs H per candidate
    # Restart 0 starts exactly at the given action; the chosen action is restart best_restart's best iterate.
    np.testing.assert_allclose(plan.all_iterates[0, 0].numpy(), start, rtol=1e-6, atol=1e-7)
    k = int(torch.argmax(plan.all_scores[:, plan.best_restart]))
    assert torch.equal(plan.all_iterates[k, plan.best_restart], plan.action)
    assert plan.score == pytest.approx(float(plan.all_scores.max()))
    # Feasible (float32 may pass a bound by an ulp), and its score is the probe's curiosity of it.
    space.check(plan.action.double().numpy()[None] * (1 - 1e-6))
    assert float(probe.curiosity(plan.action.numpy()[None])[0]) == pytest.approx(plan.score, rel=1e-4, abs=1e-5)
    # Ascent: restart 0's curiosity rises from the dragged action.
    assert float(plan.all_scores[:, 0].max()) > float(plan.all_scores[0, 0])


def test_actions_past_the_limit_are_clamped(probe: Probe) -> None:
    space = probe.env.action_space
    huge = _towards_tower(probe, 5.0) if probe.env.name in TOWERS else 5 * _sampled(probe, 1, seed=1)[0]
    clamped = probe.clamp(huge)
    assert clamped.shape == huge.shape == (space.horizon, space.dim)
    if space.shape == "ball":  # onto the ball's surface, same direction
        norm = np.linalg.norm(huge, axis=-1, keepdims=True)
        assert (norm > space.limit[0]).all()
        np.testing.assert_allclose(clamped, huge * space.limit[0] / norm, rtol=1e-12)
        assert np.linalg.norm(clamped, axis=-1) == pytest.approx(space.limit[0])
    else:  # clipped per torque: the ones past the limit to the limit, the others untouched
        limit = np.asarray(space.limit)
        assert (np.abs(huge) > limit).any() and (np.abs(huge) < limit).any()
        np.testing.assert_array_equal(clamped, np.clip(huge, -limit, limit))
    (trial,) = probe.trials(huge[None])
    np.testing.assert_allclose(trial.action, clamped, rtol=1e-12)
    space.check(trial.action[None])


def _pair(probe: Probe) -> Array:
    """Two actions ``[2, H, A]``: for a tower a miss and a full push at it, for an arm two random ones."""
    if probe.env.name in TOWERS:
        return np.stack([-_towards_tower(probe, 0.4), _towards_tower(probe, 1.0)])
    return _sampled(probe, 2, seed=2)


def test_trials_match_mujoco_and_the_models(probe: Probe) -> None:
    env = probe.env
    space = env.action_space
    trials = probe.trials(_pair(probe))
    assert len(trials) == 2
    actions = np.stack([t.action for t in trials])  # as clamped (an ulp can separate |f| from max_force)
    truth = simulate(env, np.repeat(probe.qpos, 2, 0), np.repeat(probe.qvel, 2, 0), actions, nthread=1)
    outcome = env.measure(truth.states, truth.qpos)
    action = torch.from_numpy(actions).float()
    actual = torch.log(scenario_errors(probe.models.dynamics, space,
                                       to_model_state(torch.from_numpy(truth.states).float()), action))
    with torch.no_grad():  # the dynamics model's free-running prediction from the probe's start
        free = probe.models.dynamics.rollout(probe.model_state.expand(2, *probe.model_state.shape),
                                             space.per_step(action))
    predicted = model_to_object_states(free, env.categories)
    curiosity = probe.curiosity(actions)
    for i, trial in enumerate(trials):
        np.testing.assert_array_equal(trial.true_states, truth.states[i])
        assert trial.predicted_states.shape == trial.true_states.shape
        np.testing.assert_allclose(trial.predicted_states[0], probe.initial_states, atol=1e-5)
        np.testing.assert_allclose(trial.predicted_states, predicted[i], atol=1e-6)
        assert trial.actual_log_error == pytest.approx(float(actual[i]), rel=1e-5)
        assert trial.predicted_log_error == pytest.approx(float(curiosity[i]))
        # The outcome is the scene's measurement of MuJoCo's trajectory.
        np.testing.assert_array_equal(trial.outcome.displacement, outcome.displacement[i : i + 1])
        assert trial.interacted == bool(outcome.moved[i].any())
        assert trial.objects_moved == int(outcome.moved[i].sum())
        assert set(trial.outcome.events) == set(outcome.events) and "contact" in outcome.events
        for name, flag in outcome.events.items():
            assert trial.event(name) is bool(flag[i])
        assert trial.event("no-such-event") is None
    assert (trials[0].event("toppled") is None) == ("toppled" not in outcome.events)


def test_full_push_at_the_tower_hits_and_is_ranked_above_a_miss(tower_probe: Probe) -> None:
    miss, hit = tower_probe.trials(_pair(tower_probe))
    # A full push straight at the tower knocks it; a push away touches nothing.
    assert hit.interacted and hit.objects_moved >= 1 and hit.event("contact")
    assert not miss.interacted and miss.objects_moved == 0 and not miss.event("contact")
    assert not miss.event("toppled")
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


@pytest.mark.parametrize("env_name", ENV_NAMES)
def test_a_model_returning_nan_is_reported(env_name: str) -> None:
    models = copy.deepcopy(load_run(default_run_dir(env_name)))
    with torch.no_grad():
        next(models.curiosity.net.parameters()).fill_(math.nan)
    space = make_env(env_name).action_space
    action = np.zeros((space.horizon, space.dim))
    action[0, 0] = 0.3 * space.limit[0]
    with Probe(env_name, models, _layout(env_name)) as probe:
        with pytest.raises(NonFiniteError, match="non-finite"):
            probe.plan(action, ProbeConfig(iterations=2, restarts=2))
        with pytest.raises(NonFiniteError, match="non-finite"):
            probe.trials(action[None])


def test_probe_refuses_another_scenes_model_bad_layouts_and_batches() -> None:
    with pytest.raises(ValueError, match="trained on tower2d"):
        Probe("tower3d", load_run(default_run_dir("tower2d")), _layout("tower3d"))
    with pytest.raises(ValueError, match="trained on tower2d"):
        Probe("arm2d", load_run(default_run_dir("tower2d")), _layout("arm2d"))
    env = make_env("tower2d")
    with pytest.raises(ValueError, match="one layout"):
        Probe(env, load_run(default_run_dir("tower2d")), env.sample_layouts(2, generator=np.random.default_rng(0)))
    with pytest.raises(ValueError, match="overlaps"):
        Probe(env, load_run(default_run_dir("tower2d")), Layout({"ball": [[0.0]], "tower": [[0.0]]}))
