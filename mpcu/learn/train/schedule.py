"""What both training phases share: the learning-rate schedule, the divergence check and the progress reports."""

from __future__ import annotations

import dataclasses
import math
import time

import torch

from mpcu.checks import NonFiniteError
from mpcu.learn.train.config import TrainConfig
from mpcu.progress import Progress, ProgressFn

REPORT_POINTS = 200
"""About how many training-loss reports each phase sends through ``on_progress`` (besides its evaluations)."""


def report_every(steps: int) -> int:
    """Optimiser steps between two training-loss reports of a phase of ``steps`` steps (:data:`REPORT_POINTS`
    reports, or one per step in a shorter phase): a float of a loss already computed, so they cost nothing."""
    return max(1, steps // REPORT_POINTS)


def lr_at(step: int, total: int, peak: float) -> float:
    """The learning rate at optimiser step ``step`` of ``total``: a 200-step linear warm-up to ``peak``, then a
    cosine decay to 5% of it."""
    warm = min(1.0, (step + 1) / 200)
    return peak * warm * (0.05 + 0.95 * 0.5 * (1 + math.cos(math.pi * step / total)))


def check_loss(loss: torch.Tensor, phase: str, step: int, config: TrainConfig) -> None:
    """Stop a diverged run at once: a NaN loss would otherwise train to the end and "succeed"."""
    value = float(loss.detach())
    if not math.isfinite(value):
        raise NonFiniteError(f"the {phase} loss became {value} at step {step + 1}: training diverged "
                             f"(lr {config.lr:g}; try a smaller one)")


@dataclasses.dataclass(kw_only=True)
class Reports:
    """A run's progress: evaluation reports, kept in :attr:`history` and sent on, and training-loss reports
    between them, only sent on (the metrics' names: :func:`mpcu.learn.train.train`)."""

    config: TrainConfig
    on_progress: ProgressFn | None
    history: list[dict[str, float]] = dataclasses.field(default_factory=list)
    """The evaluation reports so far, on one step axis over both phases."""
    t0: float = dataclasses.field(default_factory=time.perf_counter)

    def _total(self, phase: str) -> int:
        return self.config.steps if phase == "dynamics" else self.config.curiosity_steps

    def evaluation(self, step: int, phase: str, metrics: dict[str, float]) -> None:
        """An evaluation at ``step`` of the history's axis (the curiosity phase's steps follow the dynamics')."""
        self.history.append({"step": float(step), "elapsed_s": time.perf_counter() - self.t0, **metrics})
        if self.on_progress is not None:
            # History keeps one axis over both phases; progress counts each phase's own optimiser steps.
            done = step if phase == "dynamics" else step - self.config.steps
            self.on_progress(Progress(step=done, total=self._total(phase), metrics=metrics, phase=phase,
                                      unit="steps"))

    def training(self, done: int, phase: str, metrics: dict[str, float]) -> None:
        """A training-loss report after the phase's own step ``done``."""
        if self.on_progress is not None:
            self.on_progress(Progress(step=done, total=self._total(phase), metrics=metrics, phase=phase,
                                      unit="steps"))
