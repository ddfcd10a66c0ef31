"""``mpcu bench`` (mpcu.bench) on tiny sizes: every section runs and prints its table and checks.

The figures themselves are measured with the real sizes by ``mpcu bench`` (README); here the
sections must run end to end on the shipped models, so a broken bench never reaches a user.
"""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from mpcu import bench
from mpcu.bench.dimension import bench_dimension, load_cells
from mpcu.plan.planners import PLANNERS


def _printed() -> tuple[list[str], bench.Printer]:
    lines: list[str] = []
    return lines, lines.append


@pytest.mark.parametrize("env_name", ["tower2d", "arm2d"])
def test_planners_section_prints_every_planner_and_the_scenes_targets(env_name: str) -> None:
    lines, out = _printed()
    results = bench.bench_planners(env_name, 3, out)
    assert set(results) == set(PLANNERS)
    text = "\n".join(lines)
    assert "interaction_rate" in text and "objective_mean" in text
    assert "gradient interaction >= 0.9" in text and "gradient >= 3x random" in text
    assert ("decision < 50 ms" in text) == (env_name == "tower2d")
    assert ("decision < 300 ms" in text) == (env_name == "arm2d")
    for summary in results.values():
        assert 0.0 <= summary["interaction_rate"] <= 1.0


@pytest.mark.parametrize("env_name", ["tower3d", "arm3d"])
def test_calibration_and_scenes_sections(env_name: str) -> None:
    lines, out = _printed()
    calib = bench.bench_calibration(env_name, 40, out)
    assert -1.0 <= calib["curiosity_spearman"] <= 1.0
    rates = bench.bench_scenes(env_name, 40, out)
    assert 0.0 <= rates["interaction_rate"] <= 1.0 and "contact_rate" in rates
    text = "\n".join(lines)
    assert "Spearman" in text and "hits" in text and "misses" in text
    assert ("random interaction <= 0.30" in text) == env_name.startswith("arm")


def test_generate_section_compares_with_mujocos_own_rollout() -> None:
    lines, out = _printed()
    figures = bench.bench_generate("arm2d", 600, out)
    assert figures["engine"] > 0 and figures["rate"] > 0
    assert any("ratio to mujoco.rollout" in line for line in lines)


def test_dimension_section_sweeps_planners_budgets_and_horizons(tmp_path: Path) -> None:
    lines, out = _printed()
    png = tmp_path / "dimension.png"
    cells = bench_dimension(["tower2d", "arm2d"], 3, out, budgets=(256, 1024), horizons=(5, 10), plot_path=png)
    variants = {(c.env, c.horizon, c.dim) for c in cells}
    assert variants == {("tower2d", 1, 2), ("arm2d", 5, 10), ("arm2d", 10, 20)}
    for c in cells:
        assert c.ci_low <= c.objective <= c.ci_high and 0.0 <= c.interaction <= 1.0 and c.ms > 0
        assert c.evaluations <= c.budget
    # Every peer at every budget it can afford; gradient also at a fifth of each.
    arm = {(c.planner, c.budget) for c in cells if c.horizon == 10}
    assert {b for p, b in arm if p == "gradient"} == {51, 204, 256, 1024}
    assert {b for p, b in arm if p == "icem"} == {256, 1024}
    text = "\n".join(lines)
    assert "95% CI" in text and "ahead at equal time" in text
    assert "every budget: gradient at 1/5" not in text  # no variant reaches 40 numbers here
    assert png.stat().st_size > 10_000 and png.read_bytes()[:4] == b"\x89PNG"
    assert load_cells(str(png) + ".json") == cells
    assert json.loads(Path(str(png) + ".json").read_text())["episodes"] == 3
