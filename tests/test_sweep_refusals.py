"""``mpcu sweep``'s refusals: bad flags, an option of another kind of sweep, a bad ``--for``, Ray missing or a Ray
cluster that can run nothing; each is one line on stderr naming what is wrong, before anything is written."""

from __future__ import annotations

import sys
from pathlib import Path
from typing import Any

import pytest

from mpcu.cli import main
from mpcu.cluster.ray import INSTALL_HINT


@pytest.mark.parametrize(("args", "flag"), [
    (["--strategies", "random,nope"], "--strategies"),
    (["--env", "nope"], "--env"),
    (["--seeds", "0"], "--seeds"),
    (["--retries", "-1"], "--retries"),
])
def test_bad_input_is_one_line_naming_the_flag_and_writes_nothing(args: list[str], flag: str, tmp_path: Path,
                                                                  capsys: pytest.CaptureFixture[str]) -> None:
    base = {"--env": "tower2d", "--strategies": "random", "--seeds": "1", "--retries": "2"}
    argv = ["sweep", "--out", str(tmp_path / "root"), *[x for k, v in base.items() if k != flag for x in (k, v)], *args]
    with pytest.raises(SystemExit) as exc:
        main(argv)
    assert exc.value.code == 2
    err = capsys.readouterr().err
    assert len(err.strip().splitlines()) == 1 and f"argument {flag}" in err
    assert not (tmp_path / "root").exists()


def test_ray_missing_is_the_install_hint_and_writes_nothing(monkeypatch: pytest.MonkeyPatch, tmp_path: Path,
                                                            capsys: pytest.CaptureFixture[str]) -> None:
    monkeypatch.setitem(sys.modules, "ray", None)  # import ray fails, as without the extra
    code = main(["sweep", "--env", "tower2d", "--strategies", "random", "--seeds", "1", "--out", str(tmp_path / "root"),
                 "--ray"])
    assert code == 2
    assert capsys.readouterr().err == f"mpcu: error: {INSTALL_HINT}\n"
    assert not (tmp_path / "root").exists()


def test_a_ray_sweep_nothing_can_run_is_refused_at_once(ray_cluster: Any, tmp_path: Path,
                                                        capsys: pytest.CaptureFixture[str]) -> None:
    code = main(["sweep", "--env", "tower2d", "--strategies", "random", "--seeds", "1", "--out", str(tmp_path / "r"),
                 "--ray", ray_cluster.address, "--ray-cpus", "64"])
    assert code == 2
    err = capsys.readouterr().err
    assert err.startswith("mpcu: error: no node of the Ray cluster has CPU 64") and len(err.splitlines()) == 1
    assert not (tmp_path / "r").exists()


@pytest.mark.parametrize(("args", "message"), [
    (["train", "--strategies", "random"], "--strategies is for explore sweeps, not train (`mpcu sweep explore ...`)"),
    (["evaluate", "--rounds", "2"], "--rounds is for explore sweeps, not evaluate (`mpcu sweep explore ...`)"),
    (["explore", "--passes", "2"], "--passes is for train sweeps, not explore (`mpcu sweep train ...`)"),
    (["evaluate", "--run", "/no/such/run"], "--run /no/such/run is not a run directory (no config.json)"),
    (["train", "--data", "/no/such.npz"], "--data /no/such.npz is not a file"),
    (["explore", "--score-envs", "tower2d-boxes4"], "--score-envs is for train sweeps, not explore "
     "(`mpcu sweep train ...`)"),
    (["train", "--score-envs", "tower2d-boxes4,tower2d"], "score_envs must name other scenes than the run's (tower2d), "
     "each once, got tower2d-boxes4, tower2d"),
])
def test_an_option_of_another_kind_is_one_line_and_writes_nothing(args: list[str], message: str, tmp_path: Path,
                                                                  capsys: pytest.CaptureFixture[str]) -> None:
    code = main(["sweep", *args, "--env", "tower2d", "--seeds", "1", "--out", str(tmp_path / "root")])
    assert code == 2
    assert capsys.readouterr().err == f"mpcu: error: {message}\n"
    assert not (tmp_path / "root").exists()


@pytest.mark.parametrize(("given", "message"), [
    ("mlp", "--for mlp: expected NAME:OPTION=VALUE[,OPTION=VALUE...]"),
    ("mlp:hidden", "--for mlp:hidden: 'hidden' is not OPTION=VALUE with an option of train sweeps"),
    ("mlp:rounds=2", "--for mlp:rounds=2: 'rounds=2' is not OPTION=VALUE with an option of train sweeps"),
    ("mlp:hidden=0", "--for mlp:hidden=0: --hidden: expected a positive integer, got 0"),
    ("transformer:attention=max", "--for transformer:attention=max: --attention must be one of softmax, sigmoid"),
    ("mlp:data=/no/such.npz", "--data /no/such.npz is not a file"),
    ("transformer:hidden=8", "options for transformer, which the sweep does not run (its models: mlp)"),
])
def test_a_bad_for_is_one_line_and_writes_nothing(given: str, message: str, tmp_path: Path,
                                                  capsys: pytest.CaptureFixture[str]) -> None:
    code = main(["sweep", "train", "--env", "tower2d", "--models", "mlp", "--seeds", "1", "--for", given,
                 "--out", str(tmp_path / "root")])
    assert code == 2
    assert capsys.readouterr().err == f"mpcu: error: {message}\n"
    assert not (tmp_path / "root").exists()
    twice = main(["sweep", "train", "--env", "tower2d", "--seeds", "1", "--for", "mlp:hidden=8", "--for",
                  "mlp:layers=1", "--out", str(tmp_path / "root")])
    assert twice == 2 and "mlp has its --for already" in capsys.readouterr().err
