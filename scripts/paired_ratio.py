"""One model's scores over another's, seed by seed, from two groups of a train sweep's runs.

A group is a sweep's runs of one name, ``ROOT/ENV/NAME`` (its runs are ``ROOT/ENV/NAME-sSEED``, each with the
``scores.json`` the sweep wrote: :mod:`mpcu.cluster.tasks`). Runs of the same seed trained on the same scenarios (a
train sweep generates a run's data from its seed), so each seed's ratio is a paired comparison; the table gives,
per metric, both groups' mean and the mean of the per-seed ratios, each with its 95% interval (normal approximation,
as every table of the lab), and the ratios' range. The default metrics are the fixed test sets' one-step pose and
20-step rollout errors and the training time.

    .venv/bin/python scripts/paired_ratio.py ROOT/arm2d/transformer ROOT/arm2d/mlp \\
        [--metric aimed.rollout_position ...] [--json FILE]
"""

from __future__ import annotations

import argparse
import json
import math
import re
import sys
from pathlib import Path
from typing import Any

from mpcu.bench.explore_runs import mean_ci

METRICS = ("aimed.rollout_position", "aimed.rollout_rotation", "aimed.one_step_pose", "uniform.rollout_position",
           "uniform.one_step_pose", "train.heldout_curiosity_spearman", "train.train_seconds")
"""What the table shows unless ``--metric`` says otherwise: a section of ``scores.json`` and a key in it."""


def group_scores(prefix: Path) -> dict[int, dict[str, Any]]:
    """Each seed's ``scores.json`` of the runs ``PREFIX-sSEED``, by seed.

    Raises:
        ValueError: no such run holds scores.
    """
    pattern = re.compile(re.escape(prefix.name) + r"-s(\d+)$")
    found = {}
    for run in sorted(prefix.parent.glob(f"{prefix.name}-s*")):
        match = pattern.match(run.name)
        if match and (run / "scores.json").is_file():
            found[int(match.group(1))] = json.loads((run / "scores.json").read_text())
    if not found:
        raise ValueError(f"no scored runs {prefix}-sSEED (each with a scores.json)")
    return found


def value(scores: dict[str, Any], metric: str) -> float:
    """``scores``' ``section.key``; NaN where the run has none."""
    section, _, key = metric.partition(".")
    got = scores.get(section, {}).get(key)
    return float(got) if isinstance(got, (int, float)) else math.nan


def paired(top: dict[int, dict[str, Any]], bottom: dict[int, dict[str, Any]],
           metrics: tuple[str, ...]) -> dict[str, Any]:
    """Per metric: the seeds both groups have, each group's values and the per-seed ratios, with means and
    intervals.

    Raises:
        ValueError: the groups share no seed.
    """
    seeds = sorted(set(top) & set(bottom))
    if not seeds:
        raise ValueError(f"the two groups share no seed (seeds {sorted(top)} against {sorted(bottom)})")
    out: dict[str, Any] = {"seeds": seeds, "metrics": {}}
    for metric in metrics:
        a = [value(top[s], metric) for s in seeds]
        b = [value(bottom[s], metric) for s in seeds]
        ratios = [x / y for x, y in zip(a, b, strict=True) if math.isfinite(x) and math.isfinite(y) and y != 0]
        out["metrics"][metric] = {"values": a, "against": b, "ratios": ratios, "mean": mean_ci(a),
                                  "against_mean": mean_ci(b), "ratio": mean_ci(ratios) if ratios else (math.nan,) * 2}
    return out


def _cell(mean_half: tuple[float, float], digits: int) -> str:
    mean, half = mean_half
    return f"{mean:.{digits}f}" + (f" ± {half:.{digits}f}" if math.isfinite(half) else "")


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("top", type=Path, help="the group whose scores are the numerators: ROOT/ENV/NAME")
    parser.add_argument("bottom", type=Path, help="the group they are divided by: ROOT/ENV/NAME")
    parser.add_argument("--metric", action="append", help=f"section.key of scores.json, repeatable "
                                                          f"(default {', '.join(METRICS)})")
    parser.add_argument("--json", type=Path, help="also write the table's figures here")
    args = parser.parse_args(argv)
    try:
        result = paired(group_scores(args.top), group_scores(args.bottom), tuple(args.metric or METRICS))
    except ValueError as exc:
        print(f"paired_ratio: error: {exc}", file=sys.stderr)
        return 2
    print(f"{args.top} over {args.bottom}, seeds {', '.join(map(str, result['seeds']))}")
    print(f"{'metric':<34} {args.top.name:>18} {args.bottom.name:>18} {'ratio':>16}  range")
    for metric, row in result["metrics"].items():
        digits = 1 if metric.endswith("seconds") else 4
        spread = f"{min(row['ratios']):.2f}-{max(row['ratios']):.2f}" if row["ratios"] else "-"
        print(f"{metric:<34} {_cell(row['mean'], digits):>18} {_cell(row['against_mean'], digits):>18} "
              f"{_cell(row['ratio'], 2) + 'x':>16}  {spread}")
    if args.json:
        args.json.write_text(json.dumps({"top": str(args.top), "bottom": str(args.bottom), **result}, indent=1) + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
