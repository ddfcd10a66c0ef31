"""Training (mpcu.learn.train) and checkpoints (mpcu.storage.save_run / load_run)."""

from __future__ import annotations

import dataclasses
import json
import math
import shutil
from pathlib import Path

import numpy as np
import pytest
import torch

from mpcu.checks import NonFiniteError
from mpcu.envs import ENV_NAMES, TowerEnv, make_env
from mpcu.learn.models import Normaliser, pose_error, relative_inputs, to_model_state
from mpcu.learn.targets import planning_inputs, scenario_errors, spearman, window_errors
from mpcu.learn.train import PHASES, TrainConfig, train
from mpcu.plan.objectives import predicted_log_error
from mpcu.progress import Progress
from mpcu.storage import CheckpointError, load_dataset, load_run, save_run
from tests.support import TINY_TRAIN, TinyRuns, run_cli, state_dicts_equal

TOWERS = ("tower2d", "tower3d")

QUICK = TrainConfig(steps=30, curiosity_steps=20, eval_every=10, hidden=32, batch_size=256, seed=0)
"""A few hundred milliseconds of training, for properties that need no learning."""

# Measured on the tiny run (600 scenarios, 1000 steps, hidden 64; seeds 0-3), held-out pose error fell to
# 0.10-0.20x (tower2d), 0.28-0.43x (tower3d), 0.08-0.17x (arm2d) and 0.23-0.29x (arm3d) of the first
# evaluation; the held-out loss (normalised MSE) to 0.30-0.36x, 0.59-0.76x, 0.32-0.35x and 0.67-0.86x.
# The thresholds leave margin over the worst; arm3d's loss (20 torque steps into five joints and five
# free objects, most of them at rest) falls least, so it has its own.
POSE_ERROR_RATIO = 0.6
LOSS_RATIO = {"tower2d": 0.85, "tower3d": 0.85, "arm2d": 0.85, "arm3d": 0.95}


@pytest.mark.parametrize("env_name", ENV_NAMES)
def test_learning_reaches_threshold_on_tiny_budget(env_name: str, tiny: TinyRuns) -> None:
    history = tiny.run(env_name).result.history
    dyn = [row for row in history if "heldout_dynamics_loss" in row]
    first, last = dyn[0], dyn[-1]
    assert first["step"] == TINY_TRAIN.eval_every and last["step"] == TINY_TRAIN.steps
    assert last["heldout_dynamics_pose_error"] < POSE_ERROR_RATIO * first["heldout_dynamics_pose_error"]
    assert last["heldout_dynamics_loss"] < LOSS_RATIO[env_name] * first["heldout_dynamics_loss"]
    assert last["dynamics_loss"] < first["dynamics_loss"]


@pytest.mark.parametrize("env_name", ENV_NAMES)
def test_curiosity_fits_trained_dynamics_errors(env_name: str, tiny: TinyRuns) -> None:
    run = tiny.run(env_name)
    models, data = run.result.models, run.dataset
    space = make_env(env_name).action_space
    states = to_model_state(torch.from_numpy(data.states))
    action = torch.from_numpy(data.action)
    log_err = torch.log(scenario_errors(models.dynamics, space, states, action))
    with torch.no_grad():  # what MPCu ascends: the curiosity over the horizon (one step for a tower)
        predicted = predicted_log_error(models, space, states[:, 0], action)
    # The curiosity model tracks the dynamics model's per-scenario error. Measured correlation on the
    # tiny run (seeds 0-3): 0.52-0.56 (tower2d), 0.31-0.38 (tower3d), 0.28-0.51 (arm2d), 0.34-0.45 (arm3d);
    # an untrained net gives ~0.
    corr = float(torch.corrcoef(torch.stack([predicted, log_err]))[0, 1])
    assert corr > 0.25


def _model_data(tiny: TinyRuns, env_name: str) -> tuple[torch.Tensor, torch.Tensor]:
    """The tiny dataset's model states ``[S, T + 1, N, 15]`` and actions ``[S, H, A]``, float32 as training has them."""
    data = tiny.run(env_name).dataset
    states = to_model_state(torch.from_numpy(np.asarray(data.states, dtype=np.float32)))
    return states, torch.from_numpy(np.asarray(data.action, dtype=np.float32))


@pytest.mark.parametrize("env_name", ENV_NAMES)
def test_curiosity_set_is_apart_from_the_dynamics_training_set(env_name: str, tiny: TinyRuns) -> None:
    run = tiny.run(env_name)
    space = make_env(env_name).action_space
    models, summary, n = run.result.models, run.result.summary, len(run.dataset)
    n_hold, n_cur, n_train = (int(summary[k]) for k in ("heldout_scenarios", "curiosity_scenarios", "train_scenarios"))
    assert (n_hold, n_cur) == (round(TINY_TRAIN.holdout * n), round(TINY_TRAIN.curiosity_fraction * n))
    assert n_hold + n_cur + n_train == n and min(n_hold, n_cur, n_train) > 0
    for name in ("", "_hits", "_misses"):  # calibration on the held-out scenarios, apart from both
        for key in (f"heldout_curiosity_spearman{name}", f"heldout_curiosity_bias{name}"):
            assert math.isfinite(summary[key]), key
    assert -1.0 <= summary["heldout_curiosity_spearman"] <= 1.0
    # The split is the seed's permutation of the scenarios: held out, curiosity, then dynamics training.
    # Each model's fitted normalisers are the statistics of its own set alone.
    perm = torch.randperm(n, generator=torch.Generator().manual_seed(TINY_TRAIN.seed))
    cur, train_set = perm[n_hold : n_hold + n_cur], perm[n_hold + n_cur :]
    assert not set(cur.tolist()) & set(train_set.tolist())
    states, action = _model_data(tiny, env_name)
    dims = models.config.translation_dims

    def fitted(x: torch.Tensor) -> Normaliser:
        norm = Normaliser(x.shape[-1])
        norm.fit(x)
        return norm

    dyn_inputs = fitted(relative_inputs(states[train_set, :-1].flatten(0, 1), dims))
    torch.testing.assert_close(models.dynamics.inputs.mean, dyn_inputs.mean)
    torch.testing.assert_close(models.dynamics.inputs.std, dyn_inputs.std)

    def curiosity_inputs(idx: torch.Tensor) -> Normaliser:
        s_k = planning_inputs(models.dynamics, space, states[idx], space.per_step(action[idx]))
        return fitted(relative_inputs(s_k.flatten(0, 1), dims))

    cur_inputs = curiosity_inputs(cur)
    torch.testing.assert_close(models.curiosity.inputs.mean, cur_inputs.mean)
    torch.testing.assert_close(models.curiosity.inputs.std, cur_inputs.std)
    target = fitted(torch.log(window_errors(models.dynamics, space, states[cur], action[cur])).reshape(-1, 1))
    torch.testing.assert_close(models.curiosity.target.mean, target.mean)
    torch.testing.assert_close(models.curiosity.target.std, target.std)
    # The check tells the sets apart: the training set's statistics are not the curiosity model's.
    assert not torch.allclose(models.curiosity.inputs.mean, curiosity_inputs(train_set).mean)


@pytest.mark.parametrize("env_name", ENV_NAMES)
def test_curiosity_keeps_the_step_with_the_lowest_validation_loss(env_name: str, tiny: TinyRuns) -> None:
    result = tiny.run(env_name).result
    rows = [r for r in result.history if "curiosity_val_loss" in r]
    assert rows, "the curiosity phase reports its validation loss"
    best = min(rows, key=lambda r: r["curiosity_val_loss"])
    config = TINY_TRAIN
    assert result.summary["curiosity_best_step"] == best["step"] - config.steps
    # The kept model's held-out loss is the one reported (not the last step's, unless the last is best).
    kept = next(r for r in rows if r["step"] == best["step"])
    assert result.summary["heldout_curiosity_loss"] == pytest.approx(kept["heldout_curiosity_loss"], rel=1e-5)


@pytest.mark.parametrize("env_name", TOWERS)
def test_one_step_scenario_errors_are_the_first_releases_mean_one_step_error(env_name: str, tiny: TinyRuns) -> None:
    env = make_env(env_name)
    assert isinstance(env, TowerEnv) and env.action_space.horizon == 1
    dynamics = tiny.run(env_name).result.models.dynamics
    states, action = _model_data(tiny, env_name)
    states, force = states[:64], action[:64, 0]  # [S, T + 1, N, 15], [S, A]
    # Written out as the first release had it: the force while the push lasts, then none; the error of
    # each one-step prediction from the true state in box edges; the mean over the scenario's steps.
    push_steps = round(env.push_duration / env.control_dt)
    errors = []
    with torch.no_grad():
        for t in range(states.shape[1] - 1):
            a_t = force if t < push_steps else torch.zeros_like(force)
            pred = dynamics.step(states[:, t], a_t)
            errors.append(pose_error(pred, states[:, t + 1], length_scale=env.box_edge).mean(-1))
    expected = torch.stack(errors, dim=1).mean(1)
    torch.testing.assert_close(scenario_errors(dynamics, env.action_space, states, force[:, None]), expected,
                               rtol=1e-5, atol=1e-7)
    torch.testing.assert_close(window_errors(dynamics, env.action_space, states, force[:, None]), expected[:, None],
                               rtol=1e-5, atol=1e-7)


@pytest.mark.parametrize("env_name", ENV_NAMES)
def test_window_errors_are_each_action_steps_mean_one_step_error(env_name: str, tiny: TinyRuns) -> None:
    env = make_env(env_name)
    space = env.action_space
    dynamics = tiny.run(env_name).result.models.dynamics
    states, action = _model_data(tiny, env_name)
    states, action = states[:32], action[:32]
    sizes = torch.tensor([r.size for r in env.rows])
    steps = states.shape[1] - 1
    assert steps == space.steps
    errors = []
    with torch.no_grad():
        for t in range(steps):  # zero-order hold of each action step over `hold` control steps, then nothing
            k = t // space.hold
            a_t = action[:, k] if k < space.horizon else torch.zeros_like(action[:, 0])
            pred = dynamics.step(states[:, t], a_t)
            errors.append(pose_error(pred, states[:, t + 1], length_scale=sizes).mean(-1))
    err = torch.stack(errors, dim=1)  # [S, T]
    # Step k accounts for control steps [k * hold, (k + 1) * hold); the last one until the scenario ends.
    bounds = [(k * space.hold, (k + 1) * space.hold if k < space.horizon - 1 else steps) for k in range(space.horizon)]
    expected = torch.stack([err[:, a:b].mean(1) for a, b in bounds], dim=1)
    torch.testing.assert_close(window_errors(dynamics, space, states, action), expected, rtol=1e-5, atol=1e-7)
    # The scenario's error is the mean over all its control steps.
    torch.testing.assert_close(scenario_errors(dynamics, space, states, action), err.mean(1), rtol=1e-5, atol=1e-7)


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


def test_weight_decay_trains_another_model_deterministically_and_is_recorded(tiny: TinyRuns, tmp_path: Path) -> None:
    data = load_dataset(tiny.dataset_path("tower2d"))
    decayed = dataclasses.replace(QUICK, weight_decay=0.5)
    a, b, plain = train(data, decayed), train(data, decayed), train(data, QUICK)
    assert state_dicts_equal(a.models.dynamics, b.models.dynamics)
    assert not state_dicts_equal(a.models.dynamics, plain.models.dynamics)
    save_run(tmp_path / "run", a.models, history=a.history, summary=a.summary)
    assert load_run(tmp_path / "run").meta["train"]["weight_decay"] == 0.5
    with pytest.raises(ValueError, match=r"^weight_decay must be in \[0, 1\], got 2"):
        TrainConfig(weight_decay=2.0)
    bad = run_cli("train", "--data", tiny.dataset_path("tower2d"), "--out", tmp_path / "bad", "--weight-decay", "-1")
    assert bad.returncode == 2 and "weight_decay must be in [0, 1]" in bad.stderr
    assert len(bad.stderr.strip().splitlines()) == 1 and not (tmp_path / "bad").exists()


def test_ema_keeps_the_average_of_the_weights_and_a_resume_continues_it(tiny: TinyRuns) -> None:
    """``ema``: the model kept is the moving average of the weights (not the last step's), checkpointed with the
    rest, so a run resumed mid-way ends with exactly the weights of one that was never stopped."""
    from mpcu.learn.train import TrainState

    data = load_dataset(tiny.dataset_path("tower2d"))
    config = dataclasses.replace(QUICK, ema=0.9)
    states: list[TrainState] = []
    full = train(data, config, on_checkpoint=states.append)
    last = states[-1]
    assert last.step == config.steps and last.averaged is not None
    for name, weight in full.models.dynamics.named_parameters():
        torch.testing.assert_close(weight, last.averaged[f"module.{name}"], rtol=0, atol=0)
        assert not torch.equal(weight, last.dynamics[name])  # the average, not the last step's weights
    resumed = train(data, config, resume=states[0])  # from step 10 of 30
    assert states[0].step == 10 and state_dicts_equal(resumed.models.dynamics, full.models.dynamics)
    assert not state_dicts_equal(train(data, QUICK).models.dynamics, full.models.dynamics)
    assert full.models.meta["train"]["ema"] == 0.9
    assert TrainState(step=0, dynamics={}, optimizer={}, rng=torch.zeros(1), history=[]).averaged is None
    with pytest.raises(ValueError, match=r"^ema must be in \[0, 1\), got 1.0$"):
        TrainConfig(ema=1.0)


def test_progress_callback_and_stop(tiny: TinyRuns) -> None:
    data = load_dataset(tiny.dataset_path("tower2d"))
    reports: list[Progress] = []
    result = train(data, QUICK, on_progress=reports.append)
    # Each phase counts its own optimiser steps, up to its own total (never one total over both phases).
    assert [p.phase for p in reports] == sorted((p.phase for p in reports), key=PHASES.index)
    for phase, total in zip(PHASES, (QUICK.steps, QUICK.curiosity_steps), strict=True):
        steps = [p.step for p in reports if p.phase == phase]
        assert steps == sorted(set(steps)) and steps[-1] == total, (phase, steps)
        assert {(p.total, p.unit) for p in reports if p.phase == phase} == {(total, "steps")}
    first_eval = next(p for p in reports if p.phase == "dynamics" and p.step == QUICK.eval_every)
    assert "heldout_dynamics_loss" in first_eval.metrics and "heldout_curiosity_loss" in reports[-1].metrics
    held = [p for p in reports if {"heldout_dynamics_loss", "heldout_curiosity_loss"} & set(p.metrics)]
    assert len(result.history) == len(held)
    # The calibration figures are those of the held-out pairs the run keeps (the lab draws them).
    assert result.heldout is not None and len(result.heldout.predicted) == result.summary["heldout_scenarios"]
    assert spearman(result.heldout.predicted, result.heldout.actual) == result.summary["heldout_curiosity_spearman"]
    calls = [0]

    def should_stop() -> bool:
        calls[0] += 1
        return calls[0] > 5

    with pytest.raises(InterruptedError):
        train(data, QUICK, should_stop=should_stop)


@pytest.mark.parametrize("field", ["steps", "curiosity_steps", "batch_size", "hidden", "eval_every"])
def test_config_rejects_non_positive(field: str) -> None:
    with pytest.raises(ValueError, match=field):
        TrainConfig(**{field: 0})  # type: ignore[arg-type]  # an int field, whatever mypy infers from the dict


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
    action = torch.from_numpy(run.dataset.action[:32, 0])  # one control step's action [B, A]
    with torch.no_grad():
        assert torch.equal(loaded.dynamics.step(state, action), original.dynamics.step(state, action))
        assert torch.equal(loaded.curiosity.log_loss(state, action), original.curiosity.log_loss(state, action))
    config = json.loads((run.run_dir / "config.json").read_text())
    assert config["model_config"] == json.loads(json.dumps(dataclasses.asdict(loaded.config)))  # tuples as lists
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
