"""The explore bench's run directories and their arithmetic, shared by its tables (:mod:`mpcu.bench.explore`), the
equal-wall-time comparison (:mod:`mpcu.bench.explore_wall`), the sweeps' tables and the lab's exploration board: the
finished runs of a scene (``ROOT/ENV/STRATEGY-sSEED``, :attr:`mpcu.cluster.tasks.Task.key`), and the mean with its
95% interval over seeds."""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

import numpy as np

from mpcu.explore.store import read_curves

Printer = Callable[[str], None]
PRIMARY = "aimed_one_step_pose"
"""The error sample efficiency is measured on: the one-step pose error (the loss curiosity predicts)."""
CURVE_METRICS = ("aimed_one_step_pose", "aimed_rollout_position", "uniform_one_step_pose", "uniform_rollout_position",
                 "collected_interaction_rate", "curiosity_spearman")
LONG = "long"
"""The folder under the bench's run root (and the key of the kept JSON) holding the baselines' longer runs."""
BASELINES = ("random", "privileged")
"""Strategies that are not curiosity: the targets' "best curiosity strategy" is chosen among the others, and each
curiosity strategy is also set against ``privileged`` (what knowing the objects' places buys)."""


@dataclasses.dataclass(frozen=True, kw_only=True)
class Runs:
    """The finished runs of one scene: ``curves[strategy][seed]`` is the list of round rows."""

    env: str
    curves: dict[str, dict[int, list[dict[str, Any]]]]
    steps: dict[str, dict[int, int]] = dataclasses.field(default_factory=dict)
    """``steps[strategy][seed]``: the run's dynamics steps a round, for the runs read from their directories (a kept
    run's JSON rows do not say)."""


def load_runs(root: str | Path, env: str, kept: dict[str, Any] | None = None) -> Runs:
    """Every finished run of ``env`` under ``root``, over the runs ``kept`` holds (``{strategy: {seed: rows}}``, as
    ``--json`` writes them for one scene): a run directory replaces the kept run of its strategy and seed."""
    curves: dict[str, dict[int, list[dict[str, Any]]]] = {
        strategy: {int(seed): rows for seed, rows in seeds.items()} for strategy, seeds in (kept or {}).items()}
    steps: dict[str, dict[int, int]] = {}
    for path in sorted((Path(root) / env).glob("*-s*")):
        try:
            blob = read_curves(path)
        except ValueError:
            continue
        config = blob.get("config")
        if not (isinstance(config, dict) and isinstance(config.get("rounds"), int)
                and isinstance(config.get("strategy"), str) and isinstance(config.get("seed"), int)):
            continue  # not a run this code wrote (a hand-edited or foreign file): left out of the tables
        if len(blob["rows"]) != config["rounds"] + 1:
            continue
        curves.setdefault(config["strategy"], {})[config["seed"]] = blob["rows"]
        if isinstance(config.get("steps"), int):
            steps.setdefault(config["strategy"], {})[config["seed"]] = config["steps"]
        else:
            steps.get(config["strategy"], {}).pop(config["seed"], None)  # not the kept run's, if it had a number
    return Runs(env=env, curves=curves, steps=steps)


def mean_ci(values: Sequence[float]) -> tuple[float, float]:
    """Mean and 95% half-width (normal approximation; NaN half-width for one value)."""
    v = np.asarray([x for x in values if x is not None and math.isfinite(x)], dtype=float)
    if len(v) == 0:
        return math.nan, math.nan
    half = 1.96 * float(v.std(ddof=1)) / math.sqrt(len(v)) if len(v) > 1 else math.nan
    return float(v.mean()), half


def fmt_ci(pair: tuple[float, float], digits: int = 3) -> str:
    mean, half = pair
    if math.isnan(mean):
        return "-"
    return f"{mean:.{digits}f}" if math.isnan(half) else f"{mean:.{digits}f} ± {half:.{digits}f}"


def table(out: Printer, header: Sequence[str], rows: Sequence[Sequence[Any]]) -> None:
    """The bench's aligned text table (:mod:`mpcu.bench`'s), line by line to ``out``."""
    from mpcu.bench import _table

    _table(out, header, rows)
