"""The ``mpcu`` command line (mpcu.cli, and the console script app/cli.py), run as a real subprocess on tiny budgets."""

from __future__ import annotations

import argparse
import json
import queue
import re
import shutil
import subprocess
import sys
import threading
import time
import typing
from collections.abc import Callable
from pathlib import Path

import httpx
import numpy as np
import pytest
import torch

from app.cli import build_parser as console_parser
from app.security import COOKIE_NAME
from mpcu.cli import main
from mpcu.data import GenerateConfig, generate
from mpcu.envs import ENV_NAMES, SCENE_NAMES, make_env
from mpcu.storage import load_dataset, load_run
from tests.servers import free_port, stop
from tests.support import REPO_ROOT, TinyRuns, cli_env, run_cli

SUMMARY_KEYS = {
    "planner", "interaction_rate", "multi_interaction_rate", "contact_rate", "pre_interaction_rate",
    "objective_mean", "model_evaluations", "decision_ms_median",
}


def _cases_doc(env_name: str, first: float | str = 0.5, *, step: int = 0) -> str:
    """A two-case cases file for any scene, in the documented format (layout arrays + ``action [H, A]``).

    ``first`` scales action step ``step``'s first number of the first case, as a fraction of its bound;
    it is written verbatim when a string (e.g. ``NaN``).
    """
    env = make_env(env_name)
    space = env.action_space
    layout = env.sample_layouts(2, generator=np.random.default_rng(3))
    action = np.zeros((2, space.horizon, space.dim))
    action[1] = 0.3 * space.bound(torch.float64).numpy()
    cases = [{**{k: v[i].tolist() for k, v in layout.items()}, "action": action[i].tolist()} for i in range(2)]
    text = json.dumps({"env": env_name, "cases": cases})
    bound = space.limit[0]
    value = first if isinstance(first, str) else repr(float(first) * bound)
    marker = json.dumps(cases[0]["action"])
    steps = [[0.0] * space.dim for _ in range(space.horizon)]
    steps[step][0] = 1234.5
    return text.replace(marker, json.dumps(steps).replace("1234.5", value), 1)


def _short_action_doc(env_name: str) -> str:
    """A valid cases file but for an action one step short of ``[H, A]``."""
    doc = json.loads(_cases_doc(env_name))
    doc["cases"][0]["action"] = doc["cases"][0]["action"][:-1]
    return json.dumps(doc)


def test_env_list() -> None:
    proc = run_cli("env", "list")
    assert proc.returncode == 0, proc.stderr
    lines = proc.stdout.splitlines()
    assert [line.split("\t")[0] for line in lines] == list(SCENE_NAMES)
    assert [line.split("\t")[0] for line in lines if "variant" not in line] == list(ENV_NAMES)


@pytest.mark.parametrize("env_name", ENV_NAMES)
def test_env_export_json(env_name: str) -> None:
    proc = run_cli("env", "export", env_name, "--json")
    assert proc.returncode == 0, proc.stderr
    doc = json.loads(proc.stdout)
    assert {"mjcf", "rows", "action_space", "timestep", "control_dt", "layout_fields", "replay"} <= set(doc)
    assert doc == json.loads(json.dumps(make_env(env_name).export()))


def test_env_rates_prints_what_random_actions_do_in_each_scene() -> None:
    from mpcu.sim import random_action_rates

    proc = run_cli("env", "rates", "--env", "arm2d", "--env", "tower2d", "--n", "40", "--seed", "3", "--json")
    assert proc.returncode == 0, proc.stderr
    docs = [json.loads(line) for line in proc.stdout.splitlines()]
    assert [d["env"] for d in docs] == ["arm2d", "tower2d"]
    for doc in docs:
        library = random_action_rates(make_env(doc["env"]), n=40, seed=3)
        for key, value in library.items():
            if key.endswith("_rate"):  # the same scenarios: the same rates (the speeds are timings)
                assert doc[key] == value and 0.0 <= value <= 1.0
        assert doc["scenarios_per_s"] > 0 and doc["engine_scenarios_per_s"] > 0
    assert "topple_rate" in docs[1] and "topple_rate" not in docs[0]  # an arm has no tower to topple
    proc = run_cli("env", "rates", "--n", "0")
    assert proc.returncode == 2 and proc.stderr.count("\n") == 1 and "--n" in proc.stderr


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
    env = make_env(env_name)
    for record in doc["cases"]:
        assert {"qpos", "qvel", "action", "initial_action", "displacement", "interaction", "contact"} <= set(record)
        assert np.asarray(record["action"]).shape == (env.action_space.horizon, env.action_space.dim)
        assert set(record["displacement"]) == {env.rows[i].name for i in env.targets}
        if env.view.initial_action == "force":
            assert len(record["force"]) == 3
    assert sorted(p.name for p in tmp_path.iterdir()) == ["cases.json", "export.json"]


def test_evaluate_takes_the_first_releases_tower_cases(tiny: TinyRuns, tmp_path: Path) -> None:
    cases = tmp_path / "cases.json"
    cases.write_text('{"env": "tower2d", "cases": [{"ball": [-0.2], "tower": [0.0], "force": [10.0, 0.0]}]}')
    proc = run_cli("evaluate", "--env", "tower2d", "--planner", "sampling", "--run", tiny.run("tower2d").run_dir,
                   "--cases", cases, "--budget", "16", "--json")
    assert proc.returncode == 0, proc.stderr
    assert json.loads(proc.stdout)["cases"] == 1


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
    "torque-past-limit": lambda p: _eval("arm2d", "--cases", p["arm_over"], "--export", p["out"] / "e.json"),
    "non-finite-torque": lambda p: _eval("arm2d", "--cases", p["arm_nan"], "--export", p["out"] / "e.json"),
    "wrong-action-shape": lambda p: _eval("arm2d", "--cases", p["arm_short"], "--export", p["out"] / "e.json"),
    "case-for-another-scene": lambda p: _eval("arm3d", "--cases", p["arm_over"], "--export", p["out"] / "e.json"),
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
        "over": _cases_doc("tower2d", 1.02),
        "good": _cases_doc("tower2d"),
        "arm_over": _cases_doc("arm2d", 1.1, step=7),
        "arm_nan": _cases_doc("arm2d", "NaN", step=19),
        "arm_short": _short_action_doc("arm2d"),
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
def test_bad_input_one_line_error_no_output(case: str, bad_files: dict[str, Path],
                                            capsys: pytest.CaptureFixture[str]) -> None:
    # In this process (``mpcu.cli.main``, what ``python -m mpcu`` runs): the same code, without an interpreter's
    # start-up per case; the subprocess path is the last case's, below.
    try:
        code = main([str(a) for a in BAD_INPUTS[case](bad_files)])
    except SystemExit as exc:  # argparse's own refusals
        code = int(exc.code or 0)
    out = capsys.readouterr()
    assert code != 0
    lines = out.err.strip().splitlines()
    assert len(lines) == 1, out.err
    assert lines[0].startswith("mpcu: error:"), out.err
    assert out.out == ""
    assert list(bad_files["out"].iterdir()) == []


def test_bad_input_through_python_m_mpcu_is_one_line_and_exit_2(bad_files: dict[str, Path]) -> None:
    proc = run_cli(*BAD_INPUTS["corrupt-dataset"](bad_files))
    assert proc.returncode == 2 and proc.stdout == ""
    assert len(proc.stderr.strip().splitlines()) == 1 and proc.stderr.startswith("mpcu: error:"), proc.stderr
    assert list(bad_files["out"].iterdir()) == []


# -- the console script: help and `mpcu serve` ---------------------------------------------------------------

def run_console(*args: str, env: dict[str, str] | None = None) -> subprocess.CompletedProcess[str]:
    """Run the ``mpcu`` console script's entry (``app.cli:main``) with ARGS, 80 columns wide."""
    return subprocess.run([sys.executable, "-m", "app.cli", *args], capture_output=True, text=True, cwd=REPO_ROOT,
                          env={**(env or cli_env()), "COLUMNS": "80"}, timeout=120, check=False)


def commands_of(parser: argparse.ArgumentParser) -> dict[str, argparse.ArgumentParser]:
    """A parser's subcommands, name -> parser, in the order they were added."""
    group = next(a for a in parser._actions if isinstance(a, argparse._SubParsersAction))
    return dict(group.choices)


def shows_default(action: argparse.Action) -> bool:
    """Whether an option has a default its help must show (``None``: the help says what happens; flags: off)."""
    return bool(action.option_strings) and not any(action.default is v for v in (None, False, argparse.SUPPRESS))


def flat(text: str) -> str:
    """``text`` with every run of whitespace as one space (argparse wraps help at the terminal's width)."""
    return " ".join(text.split())


def test_help_lists_every_command_on_one_line() -> None:
    proc = run_console("--help")
    assert proc.returncode == 0, proc.stderr
    section = proc.stdout.split("\ncommands:\n", 1)[1].split("\n\n", 1)[0].splitlines()
    assert section[0].strip() == "COMMAND"
    listed = [re.fullmatch(r" {4}(\S+) {2,}\S.*", line) for line in section[1:]]
    assert all(listed), section  # one line per command: no wrapped continuation lines
    names = [m.group(1) for m in listed if m]
    assert names == list(commands_of(console_parser()))
    assert "serve" in names
    assert set(names) - {"serve"} == set(commands_of(build_core_parser()))


def build_core_parser() -> argparse.ArgumentParser:
    from mpcu.cli import build_parser

    return build_parser()


def test_demo_help_has_a_description_and_shows_defaults() -> None:
    proc = run_console("demo", "--help")
    assert proc.returncode == 0, proc.stderr
    demo = commands_of(console_parser())["demo"]
    assert demo.description and flat(demo.description) in flat(proc.stdout)
    shown = [a for a in demo._actions if shows_default(a)]
    assert {a.dest for a in shown} == {"env", "n", "steps", "episodes"}
    for action in shown:
        assert f"(default {action.default})" in flat(proc.stdout), action.dest


@pytest.mark.parametrize("command", list(commands_of(console_parser())))
def test_every_command_help_has_a_description_help_per_option_and_defaults(command: str) -> None:
    parser = commands_of(console_parser())[command]
    text = flat(parser.format_help())
    assert parser.description and flat(parser.description) in text
    for action in parser._actions:
        assert action.help, f"{command} {action.option_strings or action.dest}: no help text"
        if shows_default(action):
            assert f"default {action.default}" in text, f"{command} {action.option_strings[0]}"


def test_serve_prints_every_url_when_ready_and_each_answers(tmp_path: Path) -> None:
    token = "cli-Tok/en+1"
    env = {k: v for k, v in cli_env().items() if not k.startswith("MPCU_")}
    port = free_port()
    env.update({"MPCU_DATA_DIR": str(tmp_path / "data"), "MPCU_TOKEN": token, "MPCU_VISER_PORT": str(free_port()),
                "MPCU_RERUN_WEB_PORT": str(free_port()), "MPCU_RERUN_PORT": str(free_port())})
    stderr = (tmp_path / "stderr.log").open("wb")
    proc = subprocess.Popen([sys.executable, "-m", "app.cli", "serve", "--port", str(port)], cwd=REPO_ROOT, env=env,
                            stdout=subprocess.PIPE, stderr=stderr, text=True)
    lines: queue.Queue[str] = queue.Queue()
    assert proc.stdout is not None

    def read(out: typing.IO[str]) -> None:
        for line in out:
            lines.put(line)

    threading.Thread(target=read, args=(proc.stdout,), daemon=True).start()
    pages: dict[str, str] = {}
    try:
        deadline = time.monotonic() + 180
        while len(pages) < 4:
            assert proc.poll() is None and time.monotonic() < deadline, (tmp_path / "stderr.log").read_text()[-3000:]
            try:
                line = lines.get(timeout=1)
            except queue.Empty:
                continue
            found = re.fullmatch(r" {2}(dashboard|3-D scene|rerun viewer|API docs): +(\S+)\n?", line)
            if found:
                pages[found.group(1)] = found.group(2)
        quoted = "token=cli-Tok%2Fen%2B1"
        assert pages["dashboard"] == f"http://127.0.0.1:{port}/?{quoted}"
        assert pages["API docs"] == f"http://127.0.0.1:{port}/docs?{quoted}"
        assert pages["3-D scene"].endswith(f":{env['MPCU_VISER_PORT']}/?{quoted}")
        assert f":{env['MPCU_RERUN_WEB_PORT']}/?url=" in pages["rerun viewer"] and pages["rerun viewer"].endswith(
            f"&{quoted}")
        for name, url in pages.items():
            # A fresh client each: the URL alone opens its page (the token is traded for a cookie, 303, then 200).
            with httpx.Client(timeout=30, follow_redirects=True) as client:
                assert client.get(url).status_code == 200, name
                assert COOKIE_NAME in client.cookies, name
            if name != "dashboard":  # the dashboard's page loads for anyone (its API calls need the token)
                bare = url.replace(f"?{quoted}", "").replace(f"&{quoted}", "")
                assert httpx.get(bare, timeout=30).status_code == 401, name
    finally:
        stop(proc, timeout_s=20)
        stderr.close()
    assert proc.returncode is not None
