"""Objectives (mpcu.objectives): differentiable maps from actions [B, H, A] to scores [B]."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from mpcu.envs import ENV_NAMES
from mpcu.models import M_POS, to_model_state
from mpcu.objectives import curiosity_objective, goal_objective
from mpcu.planners import make_planner
from tests.support import TinyRuns


def _state_and_actions(tiny: TinyRuns, env_name: str) -> tuple[torch.Tensor, torch.Tensor]:
    data = tiny.run(env_name).dataset
    state = to_model_state(torch.from_numpy(np.asarray(data.states[0, 0])))
    return state, torch.from_numpy(data.action[:6]).float()[:, None, :]


@pytest.mark.parametrize("env_name", ENV_NAMES)
def test_curiosity_objective_is_the_curiosity_and_differentiable(env_name: str, tiny: TinyRuns) -> None:
    models = tiny.run(env_name).result.models
    state, action = _state_and_actions(tiny, env_name)
    objective = curiosity_objective(models, state)
    action.requires_grad_(True)
    score = objective(action)
    assert score.shape == (6,)
    expected = models.curiosity.log_loss(state.expand(6, *state.shape), action[:, 0])
    torch.testing.assert_close(score, expected)
    score.sum().backward()  # type: ignore[no-untyped-call]
    assert action.grad is not None and (action.grad.norm(dim=-1) > 0).all()


@pytest.mark.parametrize("env_name", ENV_NAMES)
def test_goal_objective_peaks_at_the_predicted_outcome(env_name: str, tiny: TinyRuns) -> None:
    run = tiny.run(env_name)
    models, push = run.result.models, int(run.dataset.meta["push_steps"])
    state, action = _state_and_actions(tiny, env_name)
    steps = 6
    per_step = torch.zeros(1, steps, action.shape[-1])
    per_step[:, :push] = action[:1]
    with torch.no_grad():
        reached = models.dynamics.rollout(state[None], per_step)[0, -1, 0, M_POS]
    objective = goal_objective(models, state, reached, push_steps=push, steps=steps)
    action.requires_grad_(True)
    score = objective(action)
    assert score.shape == (6,)
    assert float(score[0].detach()) == pytest.approx(0.0, abs=1e-8)  # the goal is where action 0 is predicted to end
    assert (score[1:] <= 0).all()
    score[1:].sum().backward()  # type: ignore[no-untyped-call]
    assert action.grad is not None and (action.grad[1:].norm(dim=-1) > 0).all()


@pytest.mark.parametrize("env_name", ENV_NAMES)
def test_gradient_planner_improves_goal_objective(env_name: str, tiny: TinyRuns) -> None:
    run = tiny.run(env_name)
    models, push = run.result.models, int(run.dataset.meta["push_steps"])
    state, action = _state_and_actions(tiny, env_name)
    goal = state[0, M_POS] + torch.tensor([0.3, 0.0, 0.0])
    objective = goal_objective(models, state, goal, push_steps=push, steps=6)
    initial = torch.zeros(1, action.shape[-1])
    plan = make_planner("gradient").plan(objective, initial, max_norm=models.config.max_force, budget=64,
                                         generator=torch.Generator().manual_seed(0))
    with torch.no_grad():
        start = float(objective(initial[None])[0])
    assert plan.score > start
    assert float(plan.action.norm()) <= models.config.max_force * (1 + 1e-5)
