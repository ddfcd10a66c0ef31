"""What the curiosity model learns and how well it learns it: the dynamics model's per-window errors, the
states planning feeds the curiosity model, and calibration (Spearman, bias) of predicted against actual log errors.

Shared by training (:mod:`mpcu.learn.train`), the error report (:mod:`mpcu.learn.errors`), the explore loop, the
3-D scene's probe and the benchmarks.
"""

from __future__ import annotations

import dataclasses
import math
from typing import Any

import numpy as np
import torch

from mpcu.envs.actions import ActionSpace
from mpcu.envs.base import Env, displacement_outcome
from mpcu.learn.model_config import CURIOSITY_TARGETS
from mpcu.learn.models import Dynamics, TrainedModels, pose_error, row_scales
from mpcu.plan.objectives import predicted_log_error


@dataclasses.dataclass(frozen=True)
class Transitions:
    state: torch.Tensor  # [M, N, 15]
    action: torch.Tensor  # [M, A]
    next_state: torch.Tensor  # [M, N, 15]


def transitions(model_states: torch.Tensor, per_step: torch.Tensor) -> Transitions:
    """Every (s_t, a_t, s_t+1) of scenarios ``[S, T+1, N, 15]`` with control-step actions ``[S, T, A]``."""
    s, t1 = model_states.shape[:2]
    return Transitions(
        state=model_states[:, :-1].reshape(s * (t1 - 1), *model_states.shape[2:]),
        action=per_step.reshape(s * (t1 - 1), -1),
        next_state=model_states[:, 1:].reshape(s * (t1 - 1), *model_states.shape[2:]),
    )


def window_errors(
    dynamics: Dynamics, space: ActionSpace, model_states: torch.Tensor, action: torch.Tensor, *,
    target: str = "one-step", chunk: int = 4096,
) -> torch.Tensor:
    """The dynamics model's mean pose error over each action step's window, ``[S, H]``.

    Args:
        model_states: ``[S, T + 1, N, 15]`` true states.
        action: ``[S, H, A]``.
        target: ``one-step``: each step predicted from the true one before; ``rollout``: each step of the model's
            own open-loop rollout from the scenario's first state
            (:attr:`mpcu.learn.model_config.ModelConfig.curiosity_target`).

    Returns:
        ``[S, H]``: a curiosity model's targets (before the log) when ``target`` is its ``curiosity_target``.
    """
    if target not in CURIOSITY_TARGETS:
        raise ValueError(f"target must be one of {', '.join(CURIOSITY_TARGETS)}, got {target!r}")
    out = []
    scales = row_scales(dynamics.config)
    windows = space.windows()
    with torch.no_grad():  # targets only; the planners' path never comes through here
        for lo in range(0, model_states.shape[0], chunk):
            states = model_states[lo : lo + chunk]
            per_step = space.per_step(action[lo : lo + chunk])
            if target == "rollout":
                pred = dynamics.rollout(states[:, 0], per_step)[:, 1:]
                err = pose_error(pred, states[:, 1:], length_scale=scales).mean(-1)
            else:
                tr = transitions(states, per_step)
                pred = dynamics.step(tr.state, tr.action)
                err = pose_error(pred, tr.next_state, length_scale=scales).mean(-1).reshape(states.shape[0], -1)
            out.append(torch.stack([err[:, a:b].mean(-1) for a, b in windows], dim=-1))
    return torch.cat(out)


def scenario_errors(
    dynamics: Dynamics, space: ActionSpace, model_states: torch.Tensor, action: torch.Tensor, *,
    target: str = "one-step",
) -> torch.Tensor:
    """Mean pose error of ``dynamics`` over each whole scenario, ``[S]`` (``target``: as :func:`window_errors`)."""
    weights = torch.tensor([(b - a) / space.steps for a, b in space.windows()])
    return (window_errors(dynamics, space, model_states, action, target=target) * weights).sum(-1)


def curiosity_errors(models: TrainedModels, space: ActionSpace, model_states: torch.Tensor,
                     action: torch.Tensor) -> torch.Tensor:
    """``[S]`` what the curiosity model of ``models`` predicts, measured: :func:`scenario_errors` of its dynamics
    model with its ``curiosity_target``. What every calibration compares the curiosity against."""
    return scenario_errors(models.dynamics, space, model_states, action, target=models.config.curiosity_target)


def planning_inputs(dynamics: Dynamics, space: ActionSpace, model_states: torch.Tensor, per_step: torch.Tensor,
                    *, chunk: int = 4096) -> torch.Tensor:
    """The states the curiosity model sees where each action step begins, ``[S, H, N, 15]``.

    At planning time MPCu feeds it the dynamics model's own open-loop prediction from the first
    state (:func:`mpcu.plan.objectives.predicted_log_error`), so it trains on the same: the rollout of
    ``dynamics`` under the scenario's actions, not MuJoCo's true states. Trained on true states, it
    would meet predicted ones only when planning, and gradient ascent finds where the two differ
    (predicted states no true scenario reaches, scored as curious) rather than where the dynamics
    model is wrong. For a one-step action (the towers) this is exactly the true first state.
    """
    starts = [a for a, _ in space.windows()]
    if starts == [0]:
        return model_states[:, :1]
    out = []
    with torch.no_grad():
        for lo in range(0, model_states.shape[0], chunk):
            traj = dynamics.rollout(model_states[lo : lo + chunk, 0], per_step[lo : lo + chunk, : starts[-1]])
            out.append(traj[:, starts])
    return torch.cat(out)


def spearman(x: torch.Tensor, y: torch.Tensor) -> float:
    """Spearman rank correlation of two ``[M]`` samples (NaN below 3 points)."""
    if len(x) < 3:
        return math.nan
    rx = torch.argsort(torch.argsort(x)).double()
    ry = torch.argsort(torch.argsort(y)).double()
    return float(torch.corrcoef(torch.stack([rx, ry]))[0, 1])


def calibration(predicted: torch.Tensor, actual: torch.Tensor, hit: torch.Tensor) -> dict[str, float]:
    """How well predicted log errors ``[M]`` match the actual ones: Spearman and bias (mean predicted - actual),
    overall and on hits (an object moved) and misses apart."""
    out: dict[str, float] = {}
    for name, mask in (("", torch.ones_like(hit)), ("_hits", hit), ("_misses", ~hit)):
        p, a = predicted[mask], actual[mask]
        out[f"curiosity_spearman{name}"] = spearman(p, a)
        out[f"curiosity_bias{name}"] = float((p - a).mean()) if len(p) else math.nan
    return out


@dataclasses.dataclass(frozen=True, kw_only=True)
class HeldoutPairs:
    """Per held-out scenario (at most 5000), what the summary's calibration figures are computed from."""

    predicted: torch.Tensor
    """``[S]`` what MPCu ascends: the curiosity over the horizon (:func:`mpcu.plan.objectives.predicted_log_error`)."""
    actual: torch.Tensor
    """``[S]`` ``log`` of what the curiosity predicts, measured on MuJoCo's trajectory (:func:`curiosity_errors`)."""
    hit: torch.Tensor
    """``[S]`` bool: an object moved."""



def heldout_pairs(models: TrainedModels, env: Env, model_states: torch.Tensor, action: torch.Tensor,
                  object_states: Any) -> HeldoutPairs:
    """What MPCu ascends beside what it should have, per scenario neither model trained on.

    Predicted: the objective over the horizon (:func:`mpcu.plan.objectives.predicted_log_error`, along the
    dynamics model's own rollout); actual: ``log`` of the error it predicts (:func:`curiosity_errors`) on
    MuJoCo's trajectory; hits: an object moved (``object_states [S, T + 1, N, F]``).
    """
    with torch.no_grad():
        predicted = torch.cat([predicted_log_error(models, env.action_space, model_states[lo : lo + 1024, 0],
                                                   action[lo : lo + 1024])
                               for lo in range(0, len(action), 1024)])
        actual = torch.log(curiosity_errors(models, env.action_space, model_states, action))
    hit = torch.from_numpy(displacement_outcome(env.rows, env.targets, np.asarray(object_states), {}).interacted)
    return HeldoutPairs(predicted=predicted, actual=actual, hit=hit)


def heldout_calibration(models: TrainedModels, env: Env, model_states: torch.Tensor, action: torch.Tensor,
                        object_states: Any) -> dict[str, float]:
    """Calibration (:func:`calibration`) of :func:`heldout_pairs`: Spearman and bias, overall and on hits and misses."""
    pairs = heldout_pairs(models, env, model_states, action, object_states)
    return calibration(pairs.predicted, pairs.actual, pairs.hit)
