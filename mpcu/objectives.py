"""Differentiable objectives over actions ``[B, H, A] -> [B]`` (higher is better).

* :func:`curiosity_objective`: MPCu (paper, Fig. 3a): the curiosity model's predicted log
  error of the dynamics model, to be maximised.
* :func:`goal_objective`: ordinary model predictive control (paper, Fig. 3b): the negated
  distance between the dynamics model's predicted final ball position and a desired one.
"""

from __future__ import annotations

import torch

from mpcu.models import M_POS, TrainedModels
from mpcu.planners import Objective


def curiosity_objective(models: TrainedModels, model_state: torch.Tensor) -> Objective:
    """MPCu's objective for one state ``[N, 15]``; actions are ``[B, 1, A]`` (one push)."""

    def objective(action: torch.Tensor) -> torch.Tensor:
        state = model_state.expand(action.shape[0], *model_state.shape)
        return models.curiosity.log_loss(state, action[:, 0])

    return objective


def goal_objective(
    models: TrainedModels, model_state: torch.Tensor, goal: torch.Tensor, *, push_steps: int, steps: int
) -> Objective:
    """Reach ``goal [3]`` with object 0 (the ball) after ``steps`` control steps.

    The push ``[B, 1, A]`` acts for ``push_steps`` control steps, then zero; the dynamics model
    is rolled out by feeding its predictions back, and the gradient flows through every step.
    """

    def objective(action: torch.Tensor) -> torch.Tensor:
        b = action.shape[0]
        per_step = torch.zeros(b, steps, action.shape[-1])
        per_step = per_step + action[:, :1] * (torch.arange(steps) < push_steps).float()[None, :, None]
        traj = models.dynamics.rollout(model_state.expand(b, *model_state.shape), per_step)
        final = traj[:, -1, 0, M_POS]
        return -((final - goal) ** 2).sum(-1)

    return objective
