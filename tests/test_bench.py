"""``mpcu bench`` (mpcu.bench) on tiny sizes: every section runs and prints its table and checks.

The figures themselves are measured with the real sizes by ``mpcu bench`` (README); here the
sections must run end to end on the shipped models, so a broken bench never reaches a user.
"""

from __future__ import annotations

import pytest

from mpcu import bench


def _printed() -> tuple[list[str], bench.Printer]:
    lines: list[str] = []
    return lines, lines.append


@pytest.mark.parametrize("env_name", ["tower2d", "arm2d"])
def test_planners_section_prints_every_planner_and_the_scenes_targets(env_name: str) -> None:
    lines, out = _printed()
    results = bench.bench_planners(env_name, 3, out)
    assert set(results) == {"gradient", "random", "sampling", "cem"}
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
