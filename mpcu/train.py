"""Self-supervised training of the dynamics model, then of the curiosity model on its losses.

Paper, section 4: a dynamics model learns one control step of the objects' motion from
50,000 scenarios; a curiosity model learns to predict that model's loss (L2 pose error).
Here the curiosity model is fitted to the *trained* dynamics model's per-scenario error, so
what MPCu ascends is where the shipped dynamics model is actually wrong.
"""

from __future__ import annotations

import dataclasses
import math
import time
from collections.abc import Callable
from typing import Any

import numpy as np
import torch

from mpcu.checks import LR_LIMIT, NonFiniteError, check_seed
from mpcu.envs import ENV_NAMES, make_env
from mpcu.models import (
    CuriosityModel,
    DynamicsModel,
    ModelConfig,
    TrainedModels,
    pose_error,
    relative_inputs,
    to_model_state,
)
from mpcu.progress import Progress, ProgressFn, StopFn, never_stop
from mpcu.storage import Dataset


@dataclasses.dataclass(frozen=True, kw_only=True)
class TrainConfig:
    """What ``mpcu train`` does; the defaults are the shipped ``default`` preset."""

    steps: int = 12000
    """Optimiser steps of the dynamics model."""
    curiosity_steps: int = 6000
    """Optimiser steps of the curiosity model."""
    batch_size: int = 1024
    """Transitions (dynamics) or scenarios (curiosity) per step."""
    lr: float = 2e-3
    """Peak learning rate of Adam; cosine decay to 5% of it."""
    holdout: float = 0.1
    """Fraction of scenarios held out for evaluation."""
    seed: int = 0
    """Seed of the split, initialisation and batches."""
    hidden: int = 256
    """Hidden width of the dynamics model."""
    layers: int = 3
    """Hidden layers of the dynamics model."""
    eval_every: int = 500
    """Steps between held-out evaluations."""

    def __post_init__(self) -> None:
        for name in ("steps", "curiosity_steps", "batch_size", "hidden", "layers", "eval_every"):
            if getattr(self, name) <= 0:
                raise ValueError(f"{name} must be positive, got {getattr(self, name)}")
        if not (0.0 < self.holdout < 1.0):
            raise ValueError(f"holdout must be in (0, 1), got {self.holdout}")
        if not (math.isfinite(self.lr) and 0 < self.lr <= LR_LIMIT):
            raise ValueError(f"lr must be in (0, {LR_LIMIT:g}], got {self.lr}")
        check_seed(self.seed)


@dataclasses.dataclass(frozen=True, kw_only=True)
class TrainJobConfig(TrainConfig):
    """A training request as the lab takes it: where the data comes from, plus :class:`TrainConfig`."""

    env: str = "tower2d"
    """Registered scene name."""
    n: int = 5000
    """Scenarios to generate first (seed ``seed``) when ``data`` is not given."""
    data: str | None = None
    """A dataset to train on instead (in the lab: the id of a succeeded generate job)."""

    def __post_init__(self) -> None:
        super().__post_init__()
        if self.env not in ENV_NAMES:
            raise ValueError(f"unknown scene {self.env!r}; choose one of {', '.join(ENV_NAMES)}")
        if self.n <= 0:
            raise ValueError(f"n must be positive, got {self.n}")

    def train_config(self) -> TrainConfig:
        """The :class:`TrainConfig` part."""
        return TrainConfig(**{f.name: getattr(self, f.name) for f in dataclasses.fields(TrainConfig)})


@dataclasses.dataclass(frozen=True, kw_only=True)
class TrainResult:
    """Trained models plus the loss histories (one row per evaluation)."""

    models: TrainedModels
    history: list[dict[str, float]]
    summary: dict[str, float]


@dataclasses.dataclass(frozen=True, kw_only=True)
class TrainState:
    """Everything needed to continue a dynamics-phase training run where it stopped.

    Emitted at every held-out evaluation through ``on_checkpoint``; passed back as ``resume``.
    The curiosity phase is short (seconds) and reruns from its start on resume.
    """

    step: int
    """Dynamics optimiser steps done."""
    dynamics: dict[str, Any]
    """``DynamicsModel.state_dict()``."""
    optimizer: dict[str, Any]
    """The dynamics optimiser's ``state_dict()``."""
    rng: torch.Tensor
    """The batch generator's state."""
    history: list[dict[str, float]]
    """Rows reported so far."""


CheckpointFn = Callable[[TrainState], None]


@dataclasses.dataclass(frozen=True)
class _Transitions:
    state: torch.Tensor  # [M, N, 15]
    action: torch.Tensor  # [M, A]
    next_state: torch.Tensor  # [M, N, 15]


def _transitions(model_states: torch.Tensor, action: torch.Tensor, push_steps: int) -> _Transitions:
    """Every (s_t, a_t, s_t+1) of scenarios ``[S, T+1, N, 15]``; a_t is the force while it acts."""
    s, t1 = model_states.shape[:2]
    steps = torch.arange(t1 - 1)
    per_step = (steps < push_steps).float()[None, :, None] * action[:, None, :]
    return _Transitions(
        state=model_states[:, :-1].reshape(s * (t1 - 1), *model_states.shape[2:]),
        action=per_step.reshape(s * (t1 - 1), -1),
        next_state=model_states[:, 1:].reshape(s * (t1 - 1), *model_states.shape[2:]),
    )


def scenario_errors(
    dynamics: DynamicsModel, model_states: torch.Tensor, action: torch.Tensor, push_steps: int, *, chunk: int = 4096
) -> torch.Tensor:
    """Mean one-step pose error of ``dynamics`` over each scenario, ``[S]`` (the curiosity target)."""
    out = []
    cfg = dynamics.config
    with torch.no_grad():  # targets only; the planners' path never comes through here
        for lo in range(0, model_states.shape[0], chunk):
            tr = _transitions(model_states[lo : lo + chunk], action[lo : lo + chunk], push_steps)
            pred = dynamics.step(tr.state, tr.action)
            err = pose_error(pred, tr.next_state, length_scale=cfg.length_scale).mean(-1)
            out.append(err.reshape(-1, model_states.shape[1] - 1).mean(-1))
    return torch.cat(out)


def _check_loss(loss: torch.Tensor, phase: str, step: int, config: TrainConfig) -> None:
    """Stop a diverged run at once: a NaN loss would otherwise train to the end and "succeed"."""
    value = float(loss.detach())
    if not math.isfinite(value):
        raise NonFiniteError(f"the {phase} loss became {value} at step {step + 1}: training diverged "
                             f"(lr {config.lr:g}; try a smaller one)")


def _lr_at(step: int, total: int, peak: float) -> float:
    warm = min(1.0, (step + 1) / 200)
    return peak * warm * (0.05 + 0.95 * 0.5 * (1 + math.cos(math.pi * step / total)))


def train(
    data: Dataset,
    config: TrainConfig,
    *,
    on_progress: ProgressFn | None = None,
    should_stop: StopFn = never_stop,
    on_checkpoint: CheckpointFn | None = None,
    resume: TrainState | None = None,
) -> TrainResult:
    """Train both models on a generated dataset.

    ``on_checkpoint`` receives a :class:`TrainState` at every dynamics evaluation; passing the
    last one back as ``resume`` (same data and config) continues from that step.

    Returns:
        :class:`TrainResult`; metrics also leave through ``on_progress`` as they are measured.
    """
    env = make_env(str(data.meta["env"]))
    gen = torch.Generator().manual_seed(config.seed)
    torch.manual_seed(config.seed)  # layer initialisation; the one global seed, at the edge
    model_cfg = ModelConfig(
        n_objects=env.n_objects,
        action_dim=env.action_dim,
        horizontal_dims=1 if env.action_dim == 2 else 2,
        max_force=env.max_force,
        length_scale=env.box_edge,
        hidden=config.hidden,
        layers=config.layers,
    )
    push_steps = int(data.meta["push_steps"])
    states = to_model_state(torch.from_numpy(np.asarray(data.states, dtype=np.float32)))
    action = torch.from_numpy(np.asarray(data.action, dtype=np.float32))
    perm = torch.randperm(len(data), generator=gen)
    n_hold = max(1, round(config.holdout * len(data)))
    hold_idx, train_idx = perm[:n_hold], perm[n_hold:]
    if len(train_idx) == 0:
        raise ValueError("dataset too small: no scenarios left for training after the holdout")
    tr = _transitions(states[train_idx], action[train_idx], push_steps)
    ho = _transitions(states[hold_idx], action[hold_idx], push_steps)
    dyn = DynamicsModel(model_cfg)
    dyn.inputs.fit(relative_inputs(tr.state, model_cfg.horizontal_dims))
    dyn.deltas.fit((tr.next_state - tr.state).flatten(1))
    total = config.steps + config.curiosity_steps
    history: list[dict[str, float]] = []
    t0 = time.perf_counter()

    def report(step: int, phase: str, metrics: dict[str, float]) -> None:
        row = {"step": float(step), "elapsed_s": time.perf_counter() - t0, **metrics}
        history.append(row)
        if on_progress is not None:
            on_progress(Progress(step=step, total=total, metrics=metrics, phase=phase))

    def dyn_loss(batch: _Transitions) -> torch.Tensor:
        target = dyn.deltas((batch.next_state - batch.state).flatten(1))
        mse: torch.Tensor = ((dyn(batch.state, batch.action) - target) ** 2).mean()
        return mse

    def dyn_pose(batch: _Transitions) -> float:
        pred = dyn.step(batch.state, batch.action)
        return float(pose_error(pred, batch.next_state, length_scale=model_cfg.length_scale).mean())

    eval_n = min(len(ho.state), 50_000)
    ho_eval = _Transitions(ho.state[:eval_n], ho.action[:eval_n], ho.next_state[:eval_n])
    opt = torch.optim.Adam(dyn.parameters(), lr=config.lr)
    first = 0
    if resume is not None:
        if not (0 <= resume.step <= config.steps):
            raise ValueError(f"resume step {resume.step} is outside this run's {config.steps} steps")
        dyn.load_state_dict(resume.dynamics)
        opt.load_state_dict(resume.optimizer)
        gen.set_state(resume.rng)
        history.extend(resume.history)
        first = resume.step
    for step in range(first, config.steps):
        if should_stop():
            raise InterruptedError("training stopped")
        idx = torch.randint(len(tr.state), (config.batch_size,), generator=gen)
        for group in opt.param_groups:
            group["lr"] = _lr_at(step, config.steps, config.lr)
        batch = _Transitions(tr.state[idx], tr.action[idx], tr.next_state[idx])
        loss = dyn_loss(batch)
        _check_loss(loss, "dynamics", step, config)
        opt.zero_grad(set_to_none=True)
        loss.backward()  # type: ignore[no-untyped-call]
        opt.step()
        if (step + 1) % config.eval_every == 0 or step + 1 == config.steps:
            with torch.no_grad():
                metrics = {
                    "dynamics_loss": float(loss.detach()), "dynamics_pose_error": dyn_pose(batch),
                    "heldout_dynamics_loss": float(dyn_loss(ho_eval)), "heldout_dynamics_pose_error": dyn_pose(ho_eval),
                }
            report(step + 1, "dynamics", {
                **metrics,
                "lr": opt.param_groups[0]["lr"],
            })
            if on_checkpoint is not None:
                on_checkpoint(TrainState(step=step + 1, dynamics=dyn.state_dict(), optimizer=opt.state_dict(),
                                         rng=gen.get_state(), history=list(history)))

    # Curiosity: regress log(mean one-step pose error) of the trained dynamics model.
    dyn.eval()
    log_err = torch.log(scenario_errors(dyn, states, action, push_steps))
    if not bool(torch.isfinite(log_err).all()):
        raise NonFiniteError("the trained dynamics model's errors are not finite: it cannot train a curiosity model")
    cur = CuriosityModel(model_cfg)
    s0 = states[:, 0]
    cur.inputs.fit(relative_inputs(s0[train_idx], model_cfg.horizontal_dims))
    cur.target.fit(log_err[train_idx, None])
    y = cur.target(log_err[:, None]).squeeze(-1)
    opt_c = torch.optim.Adam(cur.parameters(), lr=config.lr)
    for step in range(config.curiosity_steps):
        if should_stop():
            raise InterruptedError("training stopped")
        idx = train_idx[torch.randint(len(train_idx), (config.batch_size,), generator=gen)]
        for group in opt_c.param_groups:
            group["lr"] = _lr_at(step, config.curiosity_steps, config.lr)
        loss = ((cur(s0[idx], action[idx]) - y[idx]) ** 2).mean()
        _check_loss(loss, "curiosity", step, config)
        opt_c.zero_grad(set_to_none=True)
        loss.backward()
        opt_c.step()
        if (step + 1) % config.eval_every == 0 or step + 1 == config.curiosity_steps:
            with torch.no_grad():
                ho_loss = ((cur(s0[hold_idx], action[hold_idx]) - y[hold_idx]) ** 2).mean()
            report(config.steps + step + 1, "curiosity", {
                "curiosity_loss": float(loss.detach()), "heldout_curiosity_loss": float(ho_loss),
                "lr": opt_c.param_groups[0]["lr"],
            })
    cur.eval()
    last_dyn = next(r for r in reversed(history) if "heldout_dynamics_loss" in r)
    summary = {
        "train_seconds": time.perf_counter() - t0,
        "heldout_dynamics_loss": last_dyn["heldout_dynamics_loss"],
        "heldout_dynamics_pose_error": last_dyn["heldout_dynamics_pose_error"],
        "heldout_curiosity_loss": history[-1]["heldout_curiosity_loss"],
        "train_scenarios": float(len(train_idx)),
        "heldout_scenarios": float(len(hold_idx)),
    }
    meta: dict[str, Any] = {"env": env.name, "dataset": dict(data.meta), "train": dataclasses.asdict(config)}
    return TrainResult(models=TrainedModels(dynamics=dyn, curiosity=cur, env=env.name, meta=meta),
                       history=history, summary=summary)
