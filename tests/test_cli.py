"""The ``mpcu`` command line (mpcu.cli), run as a real subprocess on tiny budgets."""

from __future__ import annotations

import json
import shutil
from collections.abc import Callable
from pathlib import Path

import pytest

from mpcu.data import GenerateConfig, generate
from mpcu.envs import ENV_NAMES, make_env
from mpcu.storage import load_dataset, load_run
from tests.support import TinyRuns, run_cli

SUMMARY_KEYS = {
    "planner", "interaction_rate", "multi_interaction_rate", "topple_rate", "pre_interaction_rate",
    "model_evaluations", "decision_ms_median",
}


def _cases_doc(env_name: str, force_x: float | str = 10.0) -> str:
    """A tower2d/tower3d cases file with two cases; ``force_x`` is written verbatim (e.g. ``NaN``)."""
    env = make_env(env_name)
    gap = env.config.box_edge / 2 + env.config.ball_radius + 0.01
    if env.action_dim == 2:
        return (f'{{"env": "{env_name}", "cases": [{{"ball": [{-gap}], "tower": [0.0], "force": [{force_x}, 0.0]}},'
                f' {{"ball": [0.7], "tower": [0.0], "force": [-5.0, 2.0]}}]}}')
    return (f'{{"env": "{env_name}", "cases": [{{"ball": [{-gap}, 0.0], "tower": [0.0, 0.0], '
            f'"force": [{force_x}, 0.0, 0.0]}}, '
            f'{{"ball": [0.3, 0.6], "tower": [0.0, 0.0], "force": [-5.0, 2.0, 1.0]}}]}}')


def test_env_list() -> None:
    proc = run_cli("env", "list")
    assert proc.returncode == 0, proc.stderr
    names = [line.split("\t")[0] for line in proc.stdout.splitlines()]
    assert names == list(ENV_NAMES)


@pytest.mark.parametrize("env_name", ENV_NAMES)
def test_env_export_json(env_name: str) -> None:
    proc = run_cli("env", "export", env_name, "--json")
    assert proc.returncode == 0, proc.stderr
    doc = json.loads(proc.stdout)
    assert {"mjcf", "ball_body", "box_bodies", "box_edge", "push_duration", "horizon", "max_force",
            "timestep"} <= set(doc)
    assert doc == json.loads(json.dumps(make_env(env_name).export()))


def test_generate_tiny_matches_library(tmp_path: Path) -> None:
    out = tmp_path / "d.npz"
    proc = run_cli("generate", "--env", "tower3d", "--n", "12", "--seed", "5", "--out", out)
    assert proc.returncode == 0, proc.stderr
    assert "12" in proc.stdout
    assert len(load_dataset(out)) == 12
    generate(GenerateConfig(env="tower3d", n=12, seed=5), tmp_path / "lib.npz")
    assert out.read_bytes() == (tmp_path / "lib.npz").read_bytes()


def test_train_tiny(tiny: TinyRuns, tmp_path: Path) -> None:
    out = tmp_path / "run"
    proc = run_cli("train", "--data", tiny.dataset_path("tower2d"), "--out", out, "--steps", "12",
                   "--curiosity-steps", "6", "--hidden", "32", "--batch-size", "128", "--seed", "3")
    assert proc.returncode == 0, proc.stderr
    assert "held-out" in proc.stdout
    models = load_run(out)
    assert models.env == "tower2d" and models.config.hidden == 32
    assert models.meta["train"]["steps"] == 12 and models.meta["train"]["seed"] == 3
    assert (out / "metrics.json").is_file()


@pytest.mark.parametrize("planner", ["gradient", "sampling"])
def test_evaluate_episodes_json(planner: str, tiny: TinyRuns) -> None:
    run = tiny.run("tower2d")
    proc = run_cli("evaluate", "--env", "tower2d", "--planner", planner, "--run", run.run_dir,
                   "--episodes", "5", "--budget", "32", "--json")
    assert proc.returncode == 0, proc.stderr
    summary = json.loads(proc.stdout)
    assert set(summary) >= SUMMARY_KEYS
    assert summary["planner"] == planner and summary["cases"] == 5
    assert 0 < summary["model_evaluations"] <= 32


@pytest.mark.parametrize("env_name", ENV_NAMES)
def test_evaluate_cases_and_export(env_name: str, tiny: TinyRuns, tmp_path: Path) -> None:
    run = tiny.run(env_name)
    cases = tmp_path / "cases.json"
    cases.write_text(_cases_doc(env_name))
    export = tmp_path / "export.json"
    proc = run_cli("evaluate", "--env", env_name, "--planner", "gradient", "--run", run.run_dir,
                   "--cases", cases, "--budget", "32", "--json", "--export", export)
    assert proc.returncode == 0, proc.stderr
    summary = json.loads(proc.stdout)
    assert summary["cases"] == 2
    doc = json.loads(export.read_text())
    assert doc["summary"] == summary
    assert len(doc["cases"]) == 2
    for record in doc["cases"]:
        assert {"qpos", "qvel", "force", "box_displacement", "interaction"} <= set(record)
        assert len(record["force"]) == 3
    assert sorted(p.name for p in tmp_path.iterdir()) == ["cases.json", "export.json"]


BadArgs = Callable[[dict[str, Path]], list[str | Path]]


def _eval(env: str, *extra: str | Path) -> list[str | Path]:
    return ["evaluate", "--env", env, "--planner", "gradient", "--budget", "16", "--json", *extra]


BAD_INPUTS: dict[str, BadArgs] = {
    "unknown-env-generate": lambda p: ["generate", "--env", "tower9d", "--n", "5", "--out", p["out"] / "d.npz"],
    "unknown-env-evaluate": lambda p: [*_eval("tower9d", "--run", p["run"], "--episodes", "2"),
                                       "--export", p["out"] / "e.json"],
    "unknown-planner": lambda p: ["evaluate", "--env", "tower2d", "--planner", "telepathy", "--run", p["run"],
                                  "--episodes", "2", "--export", p["out"] / "e.json"],
    "malformed-cases": lambda p: _eval("tower2d", "--run", p["run"], "--cases", p["malformed"],
                                       "--export", p["out"] / "e.json"),
    "non-finite-case": lambda p: _eval("tower2d", "--run", p["run"], "--cases", p["nan"],
                                       "--export", p["out"] / "e.json"),
    "force-past-max": lambda p: _eval("tower2d", "--run", p["run"], "--cases", p["over"],
                                      "--export", p["out"] / "e.json"),
    "missing-cases-file": lambda p: _eval("tower2d", "--run", p["run"], "--cases", p["out"] / "none.json",
                                          "--export", p["out"] / "e.json"),
    "missing-checkpoint": lambda p: _eval("tower2d", "--run", p["out"] / "no-run", "--episodes", "2",
                                          "--export", p["out"] / "e.json"),
    "corrupt-checkpoint": lambda p: _eval("tower2d", "--run", p["corrupt"], "--episodes", "2",
                                          "--export", p["out"] / "e.json"),
    "model-of-other-scene": lambda p: _eval("tower3d", "--run", p["run"], "--episodes", "2",
                                            "--export", p["out"] / "e.json"),
    "cases-and-episodes": lambda p: _eval("tower2d", "--run", p["run"], "--cases", p["good"], "--episodes", "2",
                                          "--export", p["out"] / "e.json"),
    "n-zero": lambda p: ["generate", "--env", "tower2d", "--n", "0", "--out", p["out"] / "d.npz"],
    "missing-dataset": lambda p: ["train", "--data", p["out"] / "none.npz", "--out", p["out"] / "run",
                                  "--steps", "2"],
    "corrupt-dataset": lambda p: ["train", "--data", p["garbage_npz"], "--out", p["out"] / "run", "--steps", "2"],
    "dataset-too-small": lambda p: ["train", "--data", p["one_npz"], "--out", p["out"] / "run", "--steps", "2"],
}


@pytest.fixture
def bad_files(tiny: TinyRuns, tmp_path: Path) -> dict[str, Path]:
    """Inputs for the bad-input runs; ``out`` is an empty folder that must stay empty."""
    run = tiny.run("tower2d").run_dir
    corrupt = tmp_path / "corrupt-run"
    shutil.copytree(run, corrupt)
    (corrupt / "model.pt").write_bytes(b"\x00garbage\xff" * 300)
    files = {"run": run, "corrupt": corrupt, "out": tmp_path / "out"}
    files["out"].mkdir()
    for name, text in {
        "malformed": '{"env": "tower2d", "cases": [{"ball": [0.5], ',
        "nan": _cases_doc("tower2d", "NaN"),
        "over": _cases_doc("tower2d", 30.5),
        "good": _cases_doc("tower2d"),
    }.items():
        files[name] = tmp_path / f"{name}.json"
        files[name].write_text(text)
    json.loads(files["nan"].read_text())  # Python's json accepts the literal NaN: parse_cases must catch it
    files["garbage_npz"] = tmp_path / "garbage.npz"
    files["garbage_npz"].write_bytes(b"PK\x03\x04 not really a zip")
    files["one_npz"] = tmp_path / "one.npz"  # one scenario: nothing left to train on after the holdout
    generate(GenerateConfig(env="tower2d", n=1, seed=0), files["one_npz"])
    return files


@pytest.mark.parametrize("case", sorted(BAD_INPUTS))
def test_bad_input_one_line_error_no_output(case: str, bad_files: dict[str, Path]) -> None:
    proc = run_cli(*BAD_INPUTS[case](bad_files))
    assert proc.returncode != 0
    lines = proc.stderr.strip().splitlines()
    assert len(lines) == 1, proc.stderr
    assert lines[0].startswith("mpcu: error:"), proc.stderr
    assert proc.stdout == ""
    assert list(bad_files["out"].iterdir()) == []
