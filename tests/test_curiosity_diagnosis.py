"""``scripts/curiosity_diagnosis.py``: the rank correlations of a run's measured errors with the curiosity and with
simple features, on the shipped arm2d model and a few test cases."""

from __future__ import annotations

import json
import math
import subprocess
import sys
from pathlib import Path
from types import ModuleType

import pytest
import torch

from mpcu.storage import default_run_dir
from tests.scripts import SCRIPTS, load_script

SCRIPT = SCRIPTS / "curiosity_diagnosis.py"


@pytest.fixture(scope="module")
def script() -> ModuleType:
    return load_script("curiosity_diagnosis")


def test_a_binary_features_spearman_ranks_its_ties_alike(script: ModuleType) -> None:
    values = torch.tensor([0.1, 0.4, 0.2, 0.9, 0.5, 0.3])
    flag = torch.tensor([False, True, False, True, True, False])
    # By hand: the values' ranks 0 3 1 5 4 2 against the flag's mean ranks (1 for the three false, 4 for the true)
    ranks = torch.tensor([0.0, 3, 1, 5, 4, 2])
    mean_ranks = torch.where(flag, 4.0, 1.0)
    assert script._binary_spearman(flag, values) == pytest.approx(float(torch.corrcoef(torch.stack([mean_ranks,
                                                                                                    ranks]))[0, 1]))
    assert script._binary_spearman(flag, -values) == pytest.approx(-script._binary_spearman(flag, values))


def test_the_diagnosis_scores_both_test_sets(script: ModuleType, tmp_path: Path) -> None:
    figures = script.diagnose(default_run_dir("arm2d"), "arm2d", 24)
    assert set(figures) == {"uniform", "aimed"}
    for f in figures.values():
        assert f["cases"] == 24 and 0.0 <= f["hit_share"] <= 1.0
        assert set(f["spearman"]) == {"curiosity", "hit", "object_displacement", "predicted_object_path",
                                      "action_size"}
        assert all(-1.0 <= v <= 1.0 for v in f["spearman"].values() if not math.isnan(v))
        assert not math.isnan(f["spearman"]["curiosity"])
    assert figures["aimed"]["hit_share"] > figures["uniform"]["hit_share"]  # aimed actions reach the sphere
    out = tmp_path / "d.json"
    done = subprocess.run([sys.executable, str(SCRIPT), str(default_run_dir("arm2d")), "--env", "arm2d", "--n", "24",
                           "--json", str(out)], capture_output=True, text=True, timeout=300, check=False)
    assert done.returncode == 0, done.stderr
    assert json.loads(out.read_text())["figures"]["uniform"]["cases"] == 24
    assert "uniform (24 cases" in done.stdout
    bad = subprocess.run([sys.executable, str(SCRIPT), str(tmp_path)], capture_output=True, text=True, timeout=120,
                         check=False)
    assert bad.returncode == 2 and "holds no trained run" in bad.stderr
