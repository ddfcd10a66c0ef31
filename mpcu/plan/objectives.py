"""Differentiable objectives over actions ``[B, H, A] -> [B]`` (higher is better).

* :func:`curiosity_objective`: MPCu (paper, Fig. 3a), over the whole horizon: the curiosity
  model's predicted loss of the dynamics model at every action step, along the dynamics
  model's own rollout, to be maximised.
* :func:`goal_objective`: ordinary model predictive control (paper, Fig. 3b): the negated
  distance between the dynamics model's predicted final position of one row and a desired one.
"""

from __future__ import annotations

import math

import torch

from mpcu.envs.actions import ActionSpace
from mpcu.learn.models import M_POS, TrainedModels
from mpcu.plan.base import CostedObjective


def predicted_log_error(models: TrainedModels, space: ActionSpace, model_state: torch.Tensor,
                        action: torch.Tensor) -> torch.Tensor:
    """The curiosity over the horizon, ``[B]``, of states ``[B, N, 15]`` and actions ``[B, H, A]``.

    The value is ``log`` of the dynamics model's expected mean pose error over the scenario:
    ``log sum_k w_k exp(c(s_k, a_k))``, where ``s_k`` is the dynamics model's predicted state where
    action step ``k`` begins (the model's own rollout under the earlier steps), ``c`` the curiosity
    model and ``w_k`` the share of the scenario's control steps that step ``k`` accounts for. The
    gradient reaches every action step through both models. With ``H = 1`` (the towers' push) it is
    exactly ``c(s_0, a_0)``: no rollout, the one-step objective.
    """
    windows = space.windows()
    log_w = torch.tensor([math.log((end - start) / space.steps) for start, end in windows])
    starts = [start for start, _ in windows]
    b, h = action.shape[:2]
    if h == 1:
        return models.curiosity.log_loss(model_state, action[:, 0])
    # The rollout only needs to reach the start of the last action step.
    traj = models.dynamics.rollout(model_state, space.per_step(action)[:, : starts[-1]])
    at_starts = traj[:, starts]  # [B, H, N, 15]
    scores = models.curiosity.log_loss(at_starts.flatten(0, 1), action.flatten(0, 1)).view(b, h)
    return torch.logsumexp(scores + log_w, dim=1)


def curiosity_cost(space: ActionSpace) -> int:
    """Model transitions per candidate of :func:`curiosity_objective`: ``H`` (one per action step)."""
    return space.horizon


def curiosity_objective(models: TrainedModels, space: ActionSpace, model_state: torch.Tensor) -> CostedObjective:
    """MPCu's objective from one state ``[N, 15]`` for actions ``[B, H, A]``: :func:`predicted_log_error`.

    Costs ``H`` model transitions per candidate (one curiosity evaluation per action step, each
    where the dynamics model's rollout puts it).
    """

    def objective(action: torch.Tensor) -> torch.Tensor:
        return predicted_log_error(models, space, model_state.expand(action.shape[0], *model_state.shape), action)

    return CostedObjective(objective, cost=curiosity_cost(space))


def goal_objective(
    models: TrainedModels, space: ActionSpace, model_state: torch.Tensor, goal: torch.Tensor, *, row: int = 0,
    running: float = 0.0, effort: float = 0.0,
) -> CostedObjective:
    """Reach ``goal [3]`` with row ``row``'s position at the scenario's end.

    The action ``[B, H, A]`` becomes every control step's action (the scene's ``per_step``), the
    dynamics model is rolled out by feeding its predictions back, and the gradient flows through
    every step. The score is ``-|p_T - goal|^2``, plus ``running`` times ``-mean_t |p_t - goal|^2``
    over the predicted positions after every control step ``t = 1..T`` (0, the default: the final
    distance only; a running term rewards getting there early, which closed-loop MPC executes), minus
    ``effort`` times the mean squared action in units of its bound, ``mean((a / space.scale)^2)``
    (0, the default: no control cost; a control cost makes doing nothing best once the goal is reached).
    Costs ``T`` model transitions per candidate (the whole scenario's rollout, whatever ``running``).
    """

    def objective(action: torch.Tensor) -> torch.Tensor:
        b = action.shape[0]
        traj = models.dynamics.rollout(model_state.expand(b, *model_state.shape), space.per_step(action))
        squared = ((traj[:, 1:, row, M_POS] - goal) ** 2).sum(-1)  # [B, T]
        score = -squared[:, -1]
        if running:
            score = score - running * squared.mean(1)
        if effort:
            score = score - effort * ((action / space.scale) ** 2).mean((1, 2))
        return score

    return CostedObjective(objective, cost=space.steps)
