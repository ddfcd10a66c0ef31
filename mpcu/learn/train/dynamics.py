"""The dynamics phase: the model learns single control steps, or ``rollout_steps``-step open-loop windows
(:func:`rollout_loss`), from the training transitions; held-out evaluations and checkpoints every ``eval_every``."""

from __future__ import annotations

import copy
import dataclasses

import torch
from torch.optim.swa_utils import AveragedModel, get_ema_multi_avg_fn

from mpcu.learn.models import Dynamics, pose_error
from mpcu.learn.targets import Transitions
from mpcu.learn.train.config import CheckpointFn, TrainConfig, TrainState
from mpcu.learn.train.schedule import Reports, check_loss, lr_at, report_every
from mpcu.progress import StopFn

HELDOUT_EVAL_MAX = 50_000
"""Held-out transitions each evaluation scores at most."""


@dataclasses.dataclass(frozen=True)
class Windows:
    """Every run of ``k`` consecutive control steps in scenarios ``[S, T + 1, N, 15]`` (actions ``[S, T, A]``)."""

    states: torch.Tensor
    actions: torch.Tensor
    k: int

    def sample(self, n: int, *, generator: torch.Generator) -> tuple[torch.Tensor, torch.Tensor]:
        """``n`` random windows: true states ``[n, k + 1, N, 15]`` and actions ``[n, k, A]``."""
        s, t = self.actions.shape[:2]
        starts = t - self.k + 1
        flat = torch.randint(s * starts, (n,), generator=generator)
        scenario, first = flat // starts, flat % starts
        steps = first[:, None] + torch.arange(self.k + 1)
        return (self.states[scenario[:, None], steps], self.actions[scenario[:, None], steps[:, :-1]])


def change_scale(tr: Transitions) -> torch.Tensor:
    """``[N, 15]`` each feature's std of its one-step change over ``tr``; 0 where it never changes."""
    std = (tr.next_state - tr.state).double().std(0).float()
    return torch.where(std > 1e-6, std, torch.zeros_like(std))


def rollout_loss(dynamics: Dynamics, true: torch.Tensor, actions: torch.Tensor) -> torch.Tensor:
    """Mean normalised squared error of an open-loop rollout from ``true[:, 0]`` under ``actions [B, k, A]``.

    At each step the target is the change that takes the model's own state back to the true one
    (``true [B, k + 1, N, 15]``), so the first step's term is the one-step loss and later ones teach it to
    correct its own drift; the gradient flows through the whole rollout.
    """
    state, total = true[:, 0], true.new_zeros(())
    for j in range(actions.shape[1]):
        out = dynamics(state, actions[:, j])
        total = total + ((out - dynamics.normalised_delta(state, true[:, j + 1])) ** 2).mean()
        state = dynamics.integrate(state, out)
    return total / actions.shape[1]


@dataclasses.dataclass(frozen=True, kw_only=True)
class DynamicsData:
    """What the dynamics phase trains and evaluates on."""

    train: Transitions
    """The training scenarios' transitions."""
    windows: Windows
    """The training scenarios as ``rollout_steps``-step windows."""
    heldout: Transitions
    """The held-out scenarios' transitions."""
    scales: torch.Tensor
    """``[N]`` the rows' pose-error units."""


def fit_dynamics(dyn: Dynamics, data: DynamicsData, config: TrainConfig, *, generator: torch.Generator,
                 reports: Reports, should_stop: StopFn, on_checkpoint: CheckpointFn | None,
                 resume: TrainState | None) -> None:
    """Train ``dyn`` in place for ``config.steps`` optimiser steps (from ``resume``'s step when given), drawing
    every batch from ``generator``.

    Raises:
        ValueError: ``resume`` is outside this run's steps.
        InterruptedError: ``should_stop`` said so.
        mpcu.checks.NonFiniteError: the loss diverged.
    """
    tr = data.train
    noise_scale = config.input_noise * change_scale(tr)

    def loss_of(batch: Transitions, model: Dynamics = dyn) -> torch.Tensor:
        target = model.normalised_delta(batch.state, batch.next_state)
        mse: torch.Tensor = ((model(batch.state, batch.action) - target) ** 2).mean()
        return mse

    def pose_of(batch: Transitions, model: Dynamics = dyn) -> float:
        pred = model.step(batch.state, batch.action)
        return float(pose_error(pred, batch.next_state, length_scale=data.scales).mean())

    n = min(len(data.heldout.state), HELDOUT_EVAL_MAX)
    ho = Transitions(data.heldout.state[:n], data.heldout.action[:n], data.heldout.next_state[:n])
    opt = (torch.optim.AdamW(dyn.parameters(), lr=config.lr, weight_decay=config.weight_decay) if config.weight_decay
           else torch.optim.Adam(dyn.parameters(), lr=config.lr))
    first = 0
    if resume is not None:
        if not (0 <= resume.step <= config.steps):
            raise ValueError(f"resume step {resume.step} is outside this run's {config.steps} steps")
        dyn.load_state_dict(resume.dynamics)
        opt.load_state_dict(resume.optimizer)
        generator.set_state(resume.rng)
        reports.history.extend(resume.history)
        first = resume.step
    # The exponential moving average of the weights (TrainConfig.ema), from the weights it starts from; what is kept.
    average = get_ema_multi_avg_fn(config.ema) if config.ema else None  # type: ignore[no-untyped-call]
    averaged = AveragedModel(dyn, multi_avg_fn=average) if average is not None else None
    if averaged is not None and resume is not None and resume.averaged is not None:
        averaged.load_state_dict(resume.averaged)
    kept: Dynamics = averaged.module if averaged is not None else dyn  # type: ignore[assignment]
    for step in range(first, config.steps):
        if should_stop():
            raise InterruptedError("training stopped")
        for group in opt.param_groups:
            group["lr"] = lr_at(step, config.steps, config.lr)
        if config.rollout_steps == 1:
            idx = torch.randint(len(tr.state), (config.batch_size,), generator=generator)
            batch = Transitions(tr.state[idx], tr.action[idx], tr.next_state[idx])
            if config.input_noise > 0:
                noisy = batch.state + torch.randn(batch.state.shape, generator=generator) * noise_scale
                loss = loss_of(Transitions(noisy, batch.action, batch.next_state))
            else:
                loss = loss_of(batch)
        else:
            true, acts = data.windows.sample(max(1, config.batch_size // config.rollout_steps), generator=generator)
            loss = rollout_loss(dyn, true, acts)
            batch = Transitions(true[:, 0], acts[:, 0], true[:, 1])
        check_loss(loss, "dynamics", step, config)
        opt.zero_grad(set_to_none=True)
        loss.backward()  # type: ignore[no-untyped-call]
        opt.step()
        if averaged is not None:
            averaged.update_parameters(dyn)
        lr = opt.param_groups[0]["lr"]
        if (step + 1) % config.eval_every == 0 or step + 1 == config.steps:
            with torch.no_grad():
                metrics = {  # held out: the model that is kept (with an average, the average)
                    "dynamics_loss": float(loss.detach()), "dynamics_pose_error": pose_of(batch),
                    "heldout_dynamics_loss": float(loss_of(ho, kept)), "heldout_dynamics_pose_error": pose_of(ho, kept),
                }
            reports.evaluation(step + 1, "dynamics", {**metrics, "lr": lr})
            if on_checkpoint is not None:
                # A snapshot (state_dict()s hold the live tensors, which later steps change in place).
                on_checkpoint(copy.deepcopy(TrainState(
                    step=step + 1, dynamics=dyn.state_dict(), optimizer=opt.state_dict(), rng=generator.get_state(),
                    history=list(reports.history), averaged=None if averaged is None else averaged.state_dict())))
        elif (step + 1) % report_every(config.steps) == 0:
            reports.training(step + 1, "dynamics", {"dynamics_loss": float(loss.detach()), "lr": lr})
    if averaged is not None:  # the run keeps the average
        with torch.no_grad():
            for weight, mean in zip(dyn.parameters(), averaged.module.parameters(), strict=True):
                weight.copy_(mean)
