"""Self-supervised training of the dynamics model, then of the curiosity model on its losses.

Paper, section 4: a dynamics model learns one control step of the objects' motion from
50,000 scenarios; a curiosity model learns to predict that model's loss (L2 pose error).
Here the curiosity model is fitted to the *trained* dynamics model's errors on scenarios it
never trained on (a share of the data kept from it), so what MPCu ascends is where the shipped
dynamics model is wrong on new data, not where it failed to fit its own training set. The
curiosity target is per action step (the mean one-step error over the control steps the step
covers, see :class:`mpcu.learn.models.CuriosityModel`); its calibration is reported on held-out data.

The dynamics model is the architecture ``TrainConfig.model`` names (:func:`mpcu.learn.models.make_dynamics`);
it learns single control steps, or ``rollout_steps``-step open-loop rollouts (:func:`rollout_loss`). A run
may start from trained models (``train(..., init=...)``: their weights and normalisers) instead of from scratch.

The modules: :mod:`~mpcu.learn.train.config` (what a run is asked and hands back), :mod:`~mpcu.learn.train.run`
(:func:`train`: the split, both phases, the calibration), :mod:`~mpcu.learn.train.dynamics` and
:mod:`~mpcu.learn.train.curiosity` (the two phases) and :mod:`~mpcu.learn.train.schedule` (what both share: the
learning rate, the divergence check, the progress reports).
"""

import importlib
from typing import TYPE_CHECKING, Any

from mpcu.learn.train.config import (
    PHASES,
    PRESET_OVERRIDES,
    CheckpointFn,
    TrainConfig,
    TrainJobConfig,
    TrainResult,
    TrainState,
    default_preset,
    model_config_for,
)

if TYPE_CHECKING:
    from mpcu.learn.train.dynamics import rollout_loss
    from mpcu.learn.train.run import train
    from mpcu.learn.train.schedule import REPORT_POINTS, lr_at, report_every

_NEEDS_TORCH = {"rollout_loss": "dynamics", "train": "run", "REPORT_POINTS": "schedule", "lr_at": "schedule",
                "report_every": "schedule"}
"""The names that import torch, each from its module, on first use (PEP 562): the configs above need none, so
the CLI's parser and a lab job's validation start without it."""


def __getattr__(name: str) -> Any:
    if name in _NEEDS_TORCH:
        return getattr(importlib.import_module(f"{__name__}.{_NEEDS_TORCH[name]}"), name)
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")


__all__ = [
    "PHASES", "PRESET_OVERRIDES", "REPORT_POINTS", "CheckpointFn", "TrainConfig", "TrainJobConfig", "TrainResult",
    "TrainState", "default_preset", "lr_at", "model_config_for", "report_every", "rollout_loss", "train",
]
