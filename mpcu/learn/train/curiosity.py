"""The curiosity phase: regress log(mean pose error per action step) of the trained dynamics model, one-step or
along its rollout (:attr:`mpcu.learn.model_config.ModelConfig.curiosity_target`), on scenarios it never saw; its
inputs are the states planning will give it (:func:`mpcu.learn.targets.planning_inputs`).

A tenth of the curiosity scenarios picks the step to keep: with 20 action steps of a 100-number torque sequence
the regression overfits long before its last step (arm3d's held-out loss rose from 0.58 at step 500 to 0.71 at
6000), and an overfit curiosity model is what gradient ascent exploits.
"""

from __future__ import annotations

import copy
import dataclasses
import math

import torch

from mpcu.checks import NonFiniteError
from mpcu.envs.actions import ActionSpace
from mpcu.learn.model_config import ModelConfig
from mpcu.learn.models import CuriosityModel, Dynamics
from mpcu.learn.targets import planning_inputs, window_errors
from mpcu.learn.train.config import TrainConfig
from mpcu.learn.train.schedule import Reports, check_loss, lr_at, report_every
from mpcu.progress import StopFn

EVAL_MAX = 50_000
"""(Scenario, step) pairs each curiosity evaluation scores at most."""


@dataclasses.dataclass(frozen=True, kw_only=True)
class CuriosityFit:
    """The curiosity phase's result."""

    model: CuriosityModel
    """The model at its best validation step, in eval mode."""
    best_step: int
    """That step (0: the starting weights)."""
    heldout_loss: float
    """Its loss on the held-out scenarios."""


def fit_curiosity(dyn: Dynamics, space: ActionSpace, states: torch.Tensor, action: torch.Tensor,
                  per_step: torch.Tensor, *, cur_idx: torch.Tensor, hold_idx: torch.Tensor, model_config: ModelConfig,
                  config: TrainConfig, generator: torch.Generator, reports: Reports, should_stop: StopFn,
                  init: CuriosityModel | None) -> CuriosityFit:
    """Train a curiosity model (``init``'s weights and normalisers, or fresh ones fitted on ``cur_idx``'s
    scenarios) for ``config.curiosity_steps`` steps on the errors of ``dyn`` (put in eval mode) on the scenarios
    ``states [S, T + 1, N, 15]``, ``action [S, H, ...]`` (``per_step``: the actions per control step).

    Raises:
        mpcu.checks.NonFiniteError: the dynamics model's errors are not finite, or the loss diverged.
        InterruptedError: ``should_stop`` said so.
    """
    dyn.eval()
    log_err = torch.log(window_errors(dyn, space, states, action, target=model_config.curiosity_target))  # [S, H]
    if not bool(torch.isfinite(log_err).all()):
        raise NonFiniteError("the trained dynamics model's errors are not finite: it cannot train a curiosity model")
    s_k = planning_inputs(dyn, space, states, per_step)  # [S, H, N, 15]
    if init is None:
        cur = CuriosityModel(model_config)
        cur.inputs.fit(cur.features(s_k[cur_idx].flatten(0, 1)))
        cur.target.fit(log_err[cur_idx].reshape(-1, 1))
    else:
        cur = init
    y = cur.target(log_err.reshape(-1, 1)).reshape(log_err.shape)
    h = space.horizon
    n_val = max(1, len(cur_idx) // 10)

    def pairs(scenarios: torch.Tensor) -> torch.Tensor:
        return (scenarios[:, None] * h + torch.arange(h)).flatten()  # (scenario, step) pairs, flat

    cur_samples, val_samples, hold_samples = pairs(cur_idx[n_val:]), pairs(cur_idx[:n_val]), pairs(hold_idx)
    flat_s, flat_a, flat_y = s_k.flatten(0, 1), action.flatten(0, 1), y.flatten()

    def loss_on(samples: torch.Tensor) -> float:
        with torch.no_grad():
            ev = samples[:EVAL_MAX]
            return float(((cur(flat_s[ev], flat_a[ev]) - flat_y[ev]) ** 2).mean())

    best_val, best_step, best_state = math.inf, 0, copy.deepcopy(cur.state_dict())
    opt = torch.optim.Adam(cur.parameters(), lr=config.lr)
    for step in range(config.curiosity_steps):
        if should_stop():
            raise InterruptedError("training stopped")
        idx = cur_samples[torch.randint(len(cur_samples), (config.batch_size,), generator=generator)]
        for group in opt.param_groups:
            group["lr"] = lr_at(step, config.curiosity_steps, config.lr)
        loss = ((cur(flat_s[idx], flat_a[idx]) - flat_y[idx]) ** 2).mean()
        check_loss(loss, "curiosity", step, config)
        opt.zero_grad(set_to_none=True)
        loss.backward()
        opt.step()
        lr = opt.param_groups[0]["lr"]
        if (step + 1) % config.eval_every == 0 or step + 1 == config.curiosity_steps:
            val = loss_on(val_samples)
            if val < best_val:
                best_val, best_step, best_state = val, step + 1, copy.deepcopy(cur.state_dict())
            reports.evaluation(config.steps + step + 1, "curiosity", {
                "curiosity_loss": float(loss.detach()), "curiosity_val_loss": val,
                "heldout_curiosity_loss": loss_on(hold_samples), "lr": lr,
            })
        elif (step + 1) % report_every(config.curiosity_steps) == 0:
            reports.training(step + 1, "curiosity", {"curiosity_loss": float(loss.detach()), "lr": lr})
    cur.load_state_dict(best_state)
    cur.eval()
    return CuriosityFit(model=cur, best_step=best_step, heldout_loss=loss_on(hold_samples))
