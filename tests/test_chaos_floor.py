"""``scripts/transformer_vs_mlp.py``'s floors: MuJoCo scored against itself with its pushes perturbed, one draw and
the mean of several."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path
from types import ModuleType

import pytest

from mpcu.learn.errors import simulate_cases
from mpcu.learn.testsets import fixed_cases
from tests.scripts import SCRIPTS, load_script

SCRIPT = SCRIPTS / "transformer_vs_mlp.py"


@pytest.fixture(scope="module")
def script() -> ModuleType:
    return load_script("transformer_vs_mlp")


def test_an_unperturbed_rerun_is_exact_and_one_draw_is_its_own_mean(script: ModuleType) -> None:
    env = script.tower(3)
    cases = fixed_cases(env, "aimed", n=6)
    true = simulate_cases(env, cases, nthread=1)
    exact = script.chaos_floor(env, cases, true, 0.0, draws=3)
    for f in ("position", "rotation"):
        assert exact["one"][f] == [0.0] * 4  # the same push is the same run
        assert exact["mean"][f] == pytest.approx([0.0] * 4, abs=1e-6)  # float32 rounding of the mean
    single = script.chaos_floor(env, cases, true, 1e-2, draws=1)
    assert single["mean"] == single["one"]
    assert single["one"]["position"][-1] > 0  # a 1% push apart ends somewhere else after 20 steps
    several = script.chaos_floor(env, cases, true, 1e-2, draws=4)
    assert several["one"] == single["one"]  # draw 0 is the same draw whatever the count
    assert several["mean"] != several["one"]


def test_floor_only_writes_both_floors_and_trains_nothing(tmp_path: Path) -> None:
    done = subprocess.run([sys.executable, SCRIPT, "--floor-only", "--cases", "4", "--out", str(tmp_path)],
                          capture_output=True, text=True, timeout=600, check=False)
    assert done.returncode == 0, done.stderr
    floors = json.loads((tmp_path / "floors.json").read_text())
    assert floors["models"] == {}
    assert set(floors["chaos_floor"]) == set(floors["chaos_mean_floor"]) == {"3", "4", "5"}
    assert len(floors["chaos_mean_floor"]["5"]["0.001"]["position"]) == 4  # the four horizons
    assert "mean of 16" in done.stdout
    assert not list(tmp_path.glob("*.npz"))
