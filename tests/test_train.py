"""Training (mpcu.train) and checkpoints (mpcu.storage.save_run / load_run)."""

from __future__ import annotations

import dataclasses
import json
import shutil
from pathlib import Path

import numpy as np
import pytest
import torch

from mpcu.checks import NonFiniteError
from mpcu.envs import ENV_NAMES
from mpcu.models import to_model_state
from mpcu.progress import Progress
from mpcu.storage import CheckpointError, load_dataset, load_run, save_run
from mpcu.train import TrainConfig, scenario_errors, train
from tests.support import TINY_TRAIN, TinyRuns, state_dicts_equal

QUICK = TrainConfig(steps=30, curiosity_steps=20, eval_every=10, hidden=32, batch_size=256, seed=0)
"""A few hundred milliseconds of training, for properties that need no learning."""

# Measured on the tiny run (600 scenarios, 1000 steps, hidden 64; seeds 0-3): held-out pose error
# fell to 0.11-0.17x (tower2d) and 0.35-0.42x (tower3d) of the first evaluation, the held-out
# loss (normalised MSE) to 0.29-0.32x and 0.61-0.70x. The thresholds leave margin over the worst.
POSE_ERROR_RATIO = 0.6
LOSS_RATIO = 0.85


@pytest.mark.parametrize("env_name", ENV_NAMES)
def test_learning_reaches_threshold_on_tiny_budget(env_name: str, tiny: TinyRuns) -> None:
    history = tiny.run(env_name).result.history
    dyn = [row for row in history if "heldout_dynamics_loss" in row]
    first, last = dyn[0], dyn[-1]
    assert first["step"] == TINY_TRAIN.eval_every and last["step"] == TINY_TRAIN.steps
    assert last["heldout_dynamics_pose_error"] < POSE_ERROR_RATIO * first["heldout_dynamics_pose_error"]
    assert last["heldout_dynamics_loss"] < LOSS_RATIO * first["heldout_dynamics_loss"]
    assert last["dynamics_loss"] < first["dynamics_loss"]


@pytest.mark.parametrize("env_name", ENV_NAMES)
def test_curiosity_fits_trained_dynamics_errors(env_name: str, tiny: TinyRuns) -> None:
    run = tiny.run(env_name)
    models, data = run.result.models, run.dataset
    states = to_model_state(torch.from_numpy(data.states))
    action = torch.from_numpy(data.action)
    log_err = torch.log(scenario_errors(models.dynamics, states, action, int(data.meta["push_steps"])))
    with torch.no_grad():
        predicted = models.curiosity.log_loss(states[:, 0], action)
    # The curiosity model tracks the dynamics model's per-scenario error. Measured correlation on the
    # tiny run (seeds 0-3): 0.51-0.56 (tower2d), 0.35-0.39 (tower3d); an untrained net gives ~0.
    corr = float(torch.corrcoef(torch.stack([predicted, log_err]))[0, 1])
    assert corr > 0.25


def test_training_is_deterministic(tiny: TinyRuns) -> None:
    data = load_dataset(tiny.dataset_path("tower2d"))
    a, b = train(data, QUICK), train(data, QUICK)
    c = train(data, dataclasses.replace(QUICK, seed=1))

    def losses(rows: list[dict[str, float]]) -> list[dict[str, float]]:
        return [{k: v for k, v in row.items() if k != "elapsed_s"} for row in rows]

    assert losses(a.history) == losses(b.history)
    assert state_dicts_equal(a.models.dynamics, b.models.dynamics)
    assert state_dicts_equal(a.models.curiosity, b.models.curiosity)
    assert losses(a.history) != losses(c.history)


def test_progress_callback_and_stop(tiny: TinyRuns) -> None:
    data = load_dataset(tiny.dataset_path("tower2d"))
    reports: list[Progress] = []
    result = train(data, QUICK, on_progress=reports.append)
    total = QUICK.steps + QUICK.curiosity_steps
    assert [p.step for p in reports] == list(range(10, total + 1, 10))
    assert {p.total for p in reports} == {total}
    assert [p.phase for p in reports] == ["dynamics"] * 3 + ["curiosity"] * 2
    assert "heldout_dynamics_loss" in reports[0].metrics and "heldout_curiosity_loss" in reports[-1].metrics
    assert len(result.history) == len(reports)
    calls = [0]

    def should_stop() -> bool:
        calls[0] += 1
        return calls[0] > 5

    with pytest.raises(InterruptedError):
        train(data, QUICK, should_stop=should_stop)


@pytest.mark.parametrize("field", ["steps", "curiosity_steps", "batch_size", "hidden", "eval_every"])
def test_config_rejects_non_positive(field: str) -> None:
    with pytest.raises(ValueError, match=field):
        TrainConfig(**{field: 0})


@pytest.mark.parametrize("env_name", ENV_NAMES)
def test_save_load_round_trip_gives_identical_predictions(env_name: str, tiny: TinyRuns) -> None:
    run = tiny.run(env_name)
    loaded = load_run(run.run_dir)
    original = run.result.models
    assert loaded.env == original.env == env_name
    assert loaded.config == original.config
    assert loaded.meta["train"] == json.loads(json.dumps(original.meta["train"]))
    assert state_dicts_equal(loaded.dynamics, original.dynamics)
    assert state_dicts_equal(loaded.curiosity, original.curiosity)
    state = to_model_state(torch.from_numpy(run.dataset.states[:32, 2]))
    action = torch.from_numpy(run.dataset.action[:32])
    with torch.no_grad():
        assert torch.equal(loaded.dynamics.step(state, action), original.dynamics.step(state, action))
        assert torch.equal(loaded.curiosity.log_loss(state, action), original.curiosity.log_loss(state, action))
    config = json.loads((run.run_dir / "config.json").read_text())
    assert config["model_config"] == dataclasses.asdict(loaded.config)
    metrics = json.loads((run.run_dir / "metrics.json").read_text())
    assert len(metrics["history"]) == len(run.result.history)


@pytest.fixture
def run_copy(tiny: TinyRuns, tmp_path: Path) -> Path:
    """A private copy of the tiny tower2d run directory, free to damage."""
    target = tmp_path / "run"
    shutil.copytree(tiny.run("tower2d").run_dir, target)
    return target


def test_load_missing_dir_raises(tmp_path: Path) -> None:
    with pytest.raises(CheckpointError, match="missing"):
        load_run(tmp_path / "no-such-run")


def test_load_missing_weights_raises(run_copy: Path) -> None:
    (run_copy / "model.pt").unlink()
    with pytest.raises(CheckpointError, match=r"model\.pt"):
        load_run(run_copy)


def test_load_truncated_weights_raises(run_copy: Path) -> None:
    weights = run_copy / "model.pt"
    blob = weights.read_bytes()
    weights.write_bytes(blob[: len(blob) // 2])
    with pytest.raises(CheckpointError):
        load_run(run_copy)


def test_load_garbage_weights_raises(run_copy: Path) -> None:
    (run_copy / "model.pt").write_bytes(np.random.default_rng(0).bytes(4096))
    with pytest.raises(CheckpointError):
        load_run(run_copy)


def test_load_mismatched_config_raises(run_copy: Path) -> None:
    path = run_copy / "config.json"
    config = json.loads(path.read_text())
    config["model_config"]["hidden"] *= 2
    path.write_text(json.dumps(config))
    with pytest.raises(CheckpointError, match="does not match"):
        load_run(run_copy)


def test_load_config_for_other_env_raises(run_copy: Path) -> None:
    path = run_copy / "config.json"
    config = json.loads(path.read_text())
    config["env"] = "tower3d"
    path.write_text(json.dumps(config))
    with pytest.raises(CheckpointError):
        load_run(run_copy)


def test_load_unreadable_config_raises(run_copy: Path) -> None:
    (run_copy / "config.json").write_text("{ not json")
    with pytest.raises(CheckpointError):
        load_run(run_copy)


def test_load_weights_of_another_size_raises(run_copy: Path) -> None:
    # Consistent config.json and model.pt whose tensors do not fit the declared sizes.
    blob = torch.load(run_copy / "model.pt", weights_only=True)
    blob["model_config"]["hidden"] = 16
    torch.save(blob, run_copy / "model.pt")
    path = run_copy / "config.json"
    config = json.loads(path.read_text())
    config["model_config"]["hidden"] = 16
    path.write_text(json.dumps(config))
    with pytest.raises(CheckpointError, match="do not fit"):
        load_run(run_copy)


def test_save_run_overwrites_atomically(tiny: TinyRuns, tmp_path: Path) -> None:
    run = tiny.run("tower2d")
    save_run(tmp_path / "r", run.result.models)
    save_run(tmp_path / "r", run.result.models)
    assert sorted(p.name for p in (tmp_path / "r").iterdir()) == ["config.json", "model.pt"]
    assert state_dicts_equal(load_run(tmp_path / "r").dynamics, run.result.models.dynamics)


def test_diverging_training_fails_with_a_clear_error(tiny: TinyRuns) -> None:
    # One corrupt value in the data is enough to make every loss NaN: the run must stop, not "succeed".
    data = load_dataset(tiny.dataset_path("tower2d"))
    states = np.array(data.states)
    states[:, 3, 0, 0] = np.inf
    bad = dataclasses.replace(data, states=states)
    with pytest.raises(NonFiniteError, match=r"dynamics loss became (nan|inf) at step 1: training diverged"):
        train(bad, QUICK)


def test_train_config_bounds_lr_and_seed() -> None:
    for bad, field in (({"lr": 1e30}, "lr"), ({"lr": 0.0}, "lr"), ({"seed": -1}, "seed"),
                       ({"seed": 2**64 + 1}, "seed")):
        with pytest.raises(ValueError, match=f"^{field} must be"):
            TrainConfig(**bad)
    TrainConfig(seed=2**32 - 1, lr=1.0)
