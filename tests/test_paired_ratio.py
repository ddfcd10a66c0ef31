"""``scripts/paired_ratio.py``: one group of a train sweep's runs over another, seed by seed, against a hand count."""

from __future__ import annotations

import json
import math
import subprocess
import sys
from pathlib import Path

import pytest

from tests.scripts import SCRIPTS, load_script

paired_ratio = load_script("paired_ratio")


def _group(root: Path, name: str, rollouts: dict[int, float]) -> Path:
    """Runs ``root/NAME-sSEED`` whose ``scores.json`` holds an aimed rollout error, as a train sweep writes it."""
    for seed, value in rollouts.items():
        run = root / f"{name}-s{seed}"
        run.mkdir(parents=True)
        (run / "scores.json").write_text(json.dumps({"aimed": {"rollout_position": value}, "train": {}}))
    return root / name


def test_the_ratios_are_each_shared_seeds_and_their_mean_and_interval_are_the_hand_counts(tmp_path: Path) -> None:
    top = _group(tmp_path, "transformer", {0: 1.0, 1: 3.0, 2: 5.0, 7: 9.0})  # seed 7: only in this group
    bottom = _group(tmp_path, "mlp", {0: 2.0, 1: 4.0, 2: 5.0})
    (tmp_path / "mlp-s3").mkdir()  # a run with no scores yet: not a seed of the group
    result = paired_ratio.paired(paired_ratio.group_scores(top), paired_ratio.group_scores(bottom),
                                 ("aimed.rollout_position", "train.train_seconds"))
    assert result["seeds"] == [0, 1, 2]
    row = result["metrics"]["aimed.rollout_position"]
    assert row["ratios"] == [0.5, 0.75, 1.0]
    mean, half = row["ratio"]
    assert mean == pytest.approx(0.75) and half == pytest.approx(1.96 * 0.25 / math.sqrt(3))
    assert result["metrics"]["train.train_seconds"]["ratios"] == []  # no run has it: no ratio, not a zero

    out = tmp_path / "ratios.json"
    done = subprocess.run([sys.executable, str(SCRIPTS / "paired_ratio.py"), str(top), str(bottom), "--metric",
                           "aimed.rollout_position", "--json", str(out)], capture_output=True, text=True, check=False)
    assert done.returncode == 0, done.stderr
    assert "0.75 ± 0.28x" in done.stdout and "0.50-1.00" in done.stdout
    assert json.loads(out.read_text())["metrics"]["aimed.rollout_position"]["ratios"] == [0.5, 0.75, 1.0]


def test_a_group_without_scored_runs_or_seeds_in_common_is_a_one_line_error(tmp_path: Path) -> None:
    top = _group(tmp_path, "transformer", {0: 1.0})
    other = _group(tmp_path, "mlp", {4: 1.0})
    for bottom, message in ((tmp_path / "cnn", "no scored runs"), (other, "share no seed")):
        done = subprocess.run([sys.executable, str(SCRIPTS / "paired_ratio.py"), str(top), str(bottom)],
                              capture_output=True, text=True, check=False)
        assert done.returncode == 2 and message in done.stderr
        assert len(done.stderr.strip().splitlines()) == 1
