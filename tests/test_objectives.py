"""Objectives (mpcu.plan.objectives): differentiable maps from actions [B, H, A] to scores [B]."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from mpcu.envs import ENV_NAMES, make_env
from mpcu.learn.models import M_POS, to_model_state
from mpcu.plan.objectives import curiosity_objective, goal_objective
from mpcu.plan.planners import make_planner
from tests.support import TinyRuns


def _state_and_actions(tiny: TinyRuns, env_name: str) -> tuple[torch.Tensor, torch.Tensor]:
    data = tiny.run(env_name).dataset
    state = to_model_state(torch.from_numpy(np.asarray(data.states[0, 0])))
    return state, torch.from_numpy(data.action[:6]).float()


@pytest.mark.parametrize("env_name", ENV_NAMES)
def test_curiosity_objective_is_the_expected_loss_over_the_horizon(env_name: str, tiny: TinyRuns) -> None:
    models = tiny.run(env_name).result.models
    space = make_env(env_name).action_space
    state, action = _state_and_actions(tiny, env_name)
    objective = curiosity_objective(models, space, state)
    action.requires_grad_(True)
    score = objective(action)
    assert score.shape == (6,)
    states = state.expand(6, *state.shape)
    with torch.no_grad():
        if space.horizon == 1:  # the towers' push: exactly the one-step curiosity
            expected = models.curiosity.log_loss(states, action[:, 0])
        else:  # log sum_k w_k exp(c(s_k, a_k)) along the dynamics model's own rollout, written out
            traj = models.dynamics.rollout(states, space.per_step(action))
            terms = []
            for k, (start, end) in enumerate(space.windows()):
                c = models.curiosity.log_loss(traj[:, start], action[:, k])
                terms.append(torch.exp(c) * (end - start) / space.steps)
            expected = torch.log(torch.stack(terms).sum(0))
    torch.testing.assert_close(score.detach(), expected, rtol=1e-4, atol=1e-5)
    score.sum().backward()  # type: ignore[no-untyped-call]
    assert action.grad is not None and (action.grad.norm(dim=-1) > 0).all()  # every step of every action


@pytest.mark.parametrize("env_name", ENV_NAMES)
def test_goal_objective_peaks_at_the_predicted_outcome(env_name: str, tiny: TinyRuns) -> None:
    models = tiny.run(env_name).result.models
    env = make_env(env_name)
    space = env.action_space
    row = env.targets[0]
    state, action = _state_and_actions(tiny, env_name)
    with torch.no_grad():
        reached = models.dynamics.rollout(state[None], space.per_step(action[:1]))[0, -1, row, M_POS]
    objective = goal_objective(models, space, state, reached, row=row)
    action.requires_grad_(True)
    score = objective(action)
    assert score.shape == (6,)
    assert float(score[0].detach()) == pytest.approx(0.0, abs=1e-8)  # the goal is where action 0 is predicted to end
    assert (score[1:] <= 0).all()
    score[1:].sum().backward()  # type: ignore[no-untyped-call]
    assert action.grad is not None and (action.grad[1:].norm(dim=-1) > 0).all()


@pytest.mark.parametrize("env_name", ENV_NAMES)
def test_gradient_planner_improves_goal_objective(env_name: str, tiny: TinyRuns) -> None:
    models = tiny.run(env_name).result.models
    env = make_env(env_name)
    space = env.action_space
    state, _ = _state_and_actions(tiny, env_name)
    row = env.targets[0]
    goal = state[row, M_POS] + torch.tensor([0.1, 0.0, 0.0])
    objective = goal_objective(models, space, state, goal, row=row)
    initial = torch.zeros(space.horizon, space.dim)
    # 64 candidates' worth of transitions: one candidate of the goal objective is a T-step rollout.
    assert objective.cost == space.steps
    plan = make_planner("gradient").plan(objective, initial, space=space, budget=64 * objective.cost,
                                         generator=torch.Generator().manual_seed(0))
    with torch.no_grad():
        start = float(objective(initial[None])[0])
    assert plan.score > start
    assert torch.equal(space.project(plan.action[None])[0], plan.action)
    assert math.isfinite(plan.score)
