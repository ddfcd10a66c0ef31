"""The seam between science and UI: progress reports out, stop requests in."""

from __future__ import annotations

import dataclasses
from collections.abc import Callable, Mapping


@dataclasses.dataclass(frozen=True, kw_only=True)
class Progress:
    """One progress report from a long-running core function."""

    step: int
    """Units done so far in this phase (scenarios, optimiser steps, episodes)."""
    total: int
    """Units in all in this phase: each phase counts its own (a train run's curiosity phase starts again at 0)."""
    metrics: Mapping[str, float]
    """Latest figures, e.g. ``{"dynamics_loss": 0.12}``; empty when there are none."""
    phase: str = ""
    """Which part of the job this is (``"dynamics"``, ``"curiosity"``, ...)."""
    unit: str = ""
    """What ``step`` and ``total`` count, plural (``"scenarios"``, ``"steps"``, ``"episodes"``); empty: unnamed."""
    note: str = ""
    """What is under way, in words, for a progress bar's postfix (a sweep's: its running runs' own progress)."""


ProgressFn = Callable[[Progress], None]
StopFn = Callable[[], bool]


def never_stop() -> bool:
    """The default ``should_stop``: run to completion."""
    return False
