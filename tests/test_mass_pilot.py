"""``scripts/tower_mass_pilot.py``: ``tower2d-lift``'s own scenarios re-simulated with each box's mass scaled, the
log factors in the box rows' ``wx`` (a planar scene's unused feature)."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import numpy as np

from mpcu.data import GenerateConfig, generate
from mpcu.storage import load_dataset

SCRIPT = Path(__file__).resolve().parents[1] / "scripts" / "tower_mass_pilot.py"


def _run(*args: str | Path) -> subprocess.CompletedProcess[str]:
    return subprocess.run([sys.executable, SCRIPT, *map(str, args)], capture_output=True, text=True, timeout=300,
                          check=False)


def test_the_pilot_rewrites_the_sweeps_scenarios_with_heavier_and_lighter_boxes(tmp_path: Path) -> None:
    done = _run(tmp_path / "root", "--seeds", "1", "--n", "40", "--low", "0.5", "--high", "3")
    assert done.returncode == 0, done.stderr
    pilot = load_dataset(tmp_path / "root" / "tower2d-lift" / "transformer-s0" / "dataset.npz")
    generate(GenerateConfig(env="tower2d-lift", n=40, seed=0), tmp_path / "nominal.npz")
    nominal = load_dataset(tmp_path / "nominal.npz")
    assert pilot.meta["env"] == "tower2d-lift"
    assert pilot.meta["pilot"] == {"box_mass_factor": [0.5, 3.0], "mass_slot": 9}
    for field in nominal.layout:  # the very scenarios a train sweep of seed 0 makes
        np.testing.assert_array_equal(pilot.layout[field], nominal.layout[field])
    np.testing.assert_array_equal(pilot.action, nominal.action)
    states, reference = np.asarray(pilot.states), np.asarray(nominal.states)
    np.testing.assert_array_equal(states[:, 0, :, :9], reference[:, 0, :, :9])  # the same start...
    assert np.abs(states[..., :9] - reference[..., :9]).max() > 1e-3  # ...moved by other masses
    log_factor = states[:, :, 1:, 9]
    assert not states[:, :, 0, 9].any()  # the ball keeps its mass
    assert np.all(log_factor == log_factor[:, :1]) and np.log(0.5) <= log_factor.min() < log_factor.max() <= np.log(3)
    assert not reference[..., 9].any()  # nominal towers read 0 = log 1 there, as the test sets do


def test_bad_ranges_are_one_line_errors(tmp_path: Path) -> None:
    for args in (["--low", "2", "--high", "1"], ["--low", "0"], ["--seeds", "0"]):
        bad = _run(tmp_path / "root", *args)
        assert bad.returncode == 1 and bad.stderr.strip().count("\n") == 0 and "error:" in bad.stderr, bad.stderr
    assert not (tmp_path / "root").exists()
