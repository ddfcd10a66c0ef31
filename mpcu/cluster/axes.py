"""The kinds of sweep run and each kind's axis, without importing the runs (they need torch; the CLI's parser
does not)."""

from __future__ import annotations

from mpcu.explore.config import STRATEGY_NAMES
from mpcu.learn.model_config import MODEL_KINDS
from mpcu.plan.names import PLANNER_NAMES

AXIS_NAMES: dict[str, tuple[str, ...]] = {"explore": STRATEGY_NAMES, "train": MODEL_KINDS,
                                          "evaluate": tuple(sorted(PLANNER_NAMES))}
"""Each kind of run (:data:`mpcu.cluster.tasks.TASKS`, which checks that they agree) and its axis values, in the
order its table lists them."""
