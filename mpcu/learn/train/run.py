"""One training run (:func:`train`): the split, both phases in order, the held-out calibration."""

from __future__ import annotations

import copy
import dataclasses
import time
from typing import Any, TypeVar

import numpy as np
import torch

from mpcu.envs import make_env
from mpcu.envs.base import Env
from mpcu.learn.model_config import ModelConfig
from mpcu.learn.models import TrainedModels, make_dynamics, row_scales, to_model_state
from mpcu.learn.targets import calibration, heldout_pairs, transitions
from mpcu.learn.train.config import CheckpointFn, TrainConfig, TrainResult, TrainState, model_config_for
from mpcu.learn.train.curiosity import fit_curiosity
from mpcu.learn.train.dynamics import DynamicsData, Windows, fit_dynamics
from mpcu.learn.train.schedule import Reports
from mpcu.progress import ProgressFn, StopFn, never_stop
from mpcu.storage import Dataset

CALIBRATION_MAX = 5000
"""Held-out scenarios the calibration (:func:`mpcu.learn.targets.heldout_pairs`) scores at most."""


def _check_init(init: TrainedModels, env: Env, config: ModelConfig) -> None:
    """Raise ``ValueError`` unless ``init``'s models are the ones this run would make for ``env``."""
    if init.env != env.name:
        raise ValueError(f"init was trained on {init.env}, not on this data's {env.name}")
    for name, net in (("dynamics", init.dynamics.config), ("curiosity", init.curiosity.config)):
        differ = [f.name for f in dataclasses.fields(config) if getattr(net, f.name) != getattr(config, f.name)]
        if differ:
            raise ValueError(f"init's {name} model differs from this config's in {', '.join(differ)}")


_Net = TypeVar("_Net", bound=torch.nn.Module)


def _trainable_copy(net: _Net) -> _Net:
    """A copy of ``net`` to train (the caller's stays as it was, frozen or not)."""
    out = copy.deepcopy(net)
    for p in out.parameters():
        p.requires_grad_(True)
    return out.train()


def train(
    data: Dataset,
    config: TrainConfig,
    *,
    on_progress: ProgressFn | None = None,
    should_stop: StopFn = never_stop,
    on_checkpoint: CheckpointFn | None = None,
    resume: TrainState | None = None,
    init: TrainedModels | None = None,
    split: tuple[torch.Tensor, torch.Tensor, torch.Tensor] | None = None,
) -> TrainResult:
    """Train both models on a generated dataset.

    ``on_checkpoint`` receives a :class:`TrainState` at every dynamics evaluation; passing the
    last one back as ``resume`` (same data and config) continues from that step.

    ``init`` warm-starts both models from its weights and keeps its normalisers (refitting them would
    change what the weights mean); the rest runs as usual, ``config.steps`` and ``config.curiosity_steps``
    steps. It must be of the data's scene and of the architecture ``config`` makes.

    ``split`` fixes which scenarios are held out, train the curiosity model and train the dynamics
    model (three index tensors) instead of ``config.holdout``/``curiosity_fraction`` of a seeded
    shuffle: a warm-started loop (:mod:`mpcu.explore`) keeps every scenario in the split it joined.

    Raises:
        ValueError: the data does not match the scene, or ``init`` does not match the data or ``config``.

    Returns:
        :class:`TrainResult`; metrics also leave through ``on_progress`` as they are measured.

    Progress metrics (their names are stable: the lab plots and stores them). Every :func:`report_every` optimiser
    steps of a phase, a training report: ``dynamics_loss`` (the batch's loss) and ``lr``, then ``curiosity_loss``
    and ``lr``; at every ``eval_every`` steps and a phase's last step, an evaluation report instead, which adds the
    held-out figures: ``dynamics_pose_error``, ``heldout_dynamics_loss``, ``heldout_dynamics_pose_error``, then
    ``curiosity_val_loss``, ``heldout_curiosity_loss``. ``history`` keeps the evaluation reports only.
    """
    env = make_env(str(data.meta["env"]))
    space = env.action_space
    if data.meta.get("action_space") != space.describe():
        raise ValueError(f"dataset's action space {data.meta.get('action_space')} is not scene {env.name}'s "
                         f"{space.describe()}: regenerate it")
    gen = torch.Generator().manual_seed(config.seed)
    torch.manual_seed(config.seed)  # layer initialisation; the one global seed, at the edge
    model_cfg = model_config_for(env, config)
    if init is not None:
        _check_init(init, env, model_cfg)
    if config.rollout_steps > space.steps:
        raise ValueError(f"rollout_steps must be at most the scenarios' {space.steps} control steps, "
                         f"got {config.rollout_steps}")
    states = to_model_state(torch.from_numpy(np.asarray(data.states, dtype=np.float32)))
    action = torch.from_numpy(np.asarray(data.action, dtype=np.float32))
    per_step = space.per_step(action)
    perm = torch.randperm(len(data), generator=gen)
    n_hold = max(1, round(config.holdout * len(data)))
    n_cur = max(1, round(config.curiosity_fraction * len(data)))
    hold_idx, cur_idx, train_idx = perm[:n_hold], perm[n_hold : n_hold + n_cur], perm[n_hold + n_cur :]
    if split is not None:
        hold_idx, cur_idx, train_idx = split
        if min(len(hold_idx), len(cur_idx)) == 0:
            raise ValueError("split needs at least one held-out and one curiosity scenario")
    if len(train_idx) == 0:
        raise ValueError("dataset too small: no scenarios left for training after the holdout")
    tr = transitions(states[train_idx], per_step[train_idx])
    if init is None:
        dyn = make_dynamics(model_cfg)
        dyn.fit_normalisers(tr.state, tr.next_state)
    else:
        dyn = _trainable_copy(init.dynamics)
    phase_data = DynamicsData(train=tr, windows=Windows(states[train_idx], per_step[train_idx], config.rollout_steps),
                              heldout=transitions(states[hold_idx], per_step[hold_idx]), scales=row_scales(model_cfg))
    reports = Reports(config=config, on_progress=on_progress)
    fit_dynamics(dyn, phase_data, config, generator=gen, reports=reports, should_stop=should_stop,
                 on_checkpoint=on_checkpoint, resume=resume)
    fit = fit_curiosity(dyn, space, states, action, per_step, cur_idx=cur_idx, hold_idx=hold_idx,
                        model_config=model_cfg, config=config, generator=gen, reports=reports,
                        should_stop=should_stop, init=None if init is None else _trainable_copy(init.curiosity))
    models = TrainedModels(dynamics=dyn, curiosity=fit.model, env=env.name, meta={})
    hold = hold_idx[:CALIBRATION_MAX]
    heldout = heldout_pairs(models, env, states[hold], action[hold], np.asarray(data.states)[hold.numpy()])
    calib = calibration(heldout.predicted, heldout.actual, heldout.hit)
    history = reports.history
    last_dyn = next(r for r in reversed(history) if "heldout_dynamics_loss" in r)
    summary = {
        "train_seconds": time.perf_counter() - reports.t0,
        "heldout_dynamics_loss": last_dyn["heldout_dynamics_loss"],
        "heldout_dynamics_pose_error": last_dyn["heldout_dynamics_pose_error"],
        "heldout_curiosity_loss": fit.heldout_loss,
        "curiosity_best_step": float(fit.best_step),
        "train_scenarios": float(len(train_idx)),
        "curiosity_scenarios": float(len(cur_idx)),
        "heldout_scenarios": float(len(hold_idx)),
        **{f"heldout_{k}": v for k, v in calib.items()},
    }
    meta: dict[str, Any] = {"env": env.name, "dataset": dict(data.meta), "train": dataclasses.asdict(config)}
    return TrainResult(models=dataclasses.replace(models, meta=meta), history=history, summary=summary,
                       heldout=heldout)
