"""The transformer's sigmoid attention (``ModelConfig.attention``) and noise injection (``TrainConfig.input_noise``)."""

from __future__ import annotations

import dataclasses
import json
from pathlib import Path

import numpy as np
import pytest
import torch

from mpcu.envs import make_env
from mpcu.learn.models import ModelConfig, adapt_to_scene, to_model_state
from mpcu.learn.train import TrainConfig, TrainResult, model_config_for, train
from mpcu.learn.transformer import SIGMOID_BIAS
from mpcu.storage import Dataset, load_dataset, load_run, save_run
from tests.support import TinyRuns, run_cli, state_dicts_equal

SIGMOID = TrainConfig(model="transformer", attention="sigmoid", steps=30, curiosity_steps=20, eval_every=10,
                      hidden=32, layers=1, batch_size=128, seed=0)


@pytest.fixture(scope="module")
def data(tiny: TinyRuns) -> Dataset:
    return load_dataset(tiny.dataset_path("tower2d"))


@pytest.fixture(scope="module")
def sigmoid(data: Dataset) -> TrainResult:
    return train(data, SIGMOID)


def _tower_state(boxes: int, n: int = 4) -> tuple[torch.Tensor, torch.Tensor]:
    env = make_env("tower2d" if boxes == 3 else f"tower2d-boxes{boxes}")
    qpos, qvel = env.initial_qpos_qvel(env.sample_layouts(n, generator=np.random.default_rng(0)))
    return to_model_state(torch.from_numpy(env.object_states(qpos, qvel)).float()), torch.full((n, 2), 20.0)


def test_sigmoid_attention_is_recorded_and_reloads(sigmoid: TrainResult, tmp_path: Path) -> None:
    assert sigmoid.models.config.attention == "sigmoid"
    assert all(block.attention == "sigmoid" for block in sigmoid.models.dynamics.blocks)  # type: ignore[union-attr]
    save_run(tmp_path / "run", sigmoid.models, history=sigmoid.history, summary=sigmoid.summary)
    assert json.loads((tmp_path / "run" / "config.json").read_text())["model_config"]["attention"] == "sigmoid"
    loaded = load_run(tmp_path / "run")
    assert loaded.config == sigmoid.models.config and state_dicts_equal(loaded.dynamics, sigmoid.models.dynamics)
    state, action = _tower_state(3)
    with torch.no_grad():
        torch.testing.assert_close(loaded.dynamics(state, action), sigmoid.models.dynamics(state, action))


def test_a_sigmoid_model_of_three_boxes_predicts_five(sigmoid: TrainResult) -> None:
    taller = adapt_to_scene(sigmoid.models, make_env("tower2d-boxes5")).dynamics
    state, action = _tower_state(5)
    with torch.no_grad():
        out = taller(state, action)
    assert out.shape == (4, 6 * 15) and torch.isfinite(out).all()
    assert SIGMOID_BIAS < 0  # each pair's gate starts below one half: five neighbours do not start saturated


def test_sigmoid_is_a_different_model_from_the_same_seed(sigmoid: TrainResult, data: Dataset) -> None:
    softmax = train(data, dataclasses.replace(SIGMOID, attention="softmax"))
    assert softmax.models.config.attention == "softmax"
    state, action = _tower_state(3)
    with torch.no_grad():
        assert not torch.allclose(softmax.models.dynamics(state, action), sigmoid.models.dynamics(state, action))


def test_attention_is_validated_by_name() -> None:
    with pytest.raises(ValueError, match=r"^attention must be one of softmax, sigmoid, got 'linear'$"):
        TrainConfig(attention="linear")
    with pytest.raises(ValueError, match=r"^attention must be one of softmax, sigmoid, got 'relu'$"):
        dataclasses.replace(model_config_for(make_env("tower2d"), hidden=32, layers=1, kind="transformer"),
                            attention="relu")
    # The MLP has no attention: its config keeps the default whatever the train config says.
    assert model_config_for(make_env("tower2d"), hidden=32, layers=1, attention="sigmoid").attention == "softmax"
    assert ModelConfig().attention == "softmax"  # checkpoints older than the field


def test_input_noise_trains_another_model_deterministically(data: Dataset) -> None:
    clean = dataclasses.replace(SIGMOID, attention="softmax", steps=20, eval_every=20)
    noisy = dataclasses.replace(clean, input_noise=0.5)
    a, b, c = train(data, noisy), train(data, noisy), train(data, clean)
    assert state_dicts_equal(a.models.dynamics, b.models.dynamics)  # the noise comes from the run's generator
    assert not state_dicts_equal(a.models.dynamics, c.models.dynamics)
    assert np.isfinite(a.summary["heldout_dynamics_pose_error"])


@pytest.mark.parametrize("value", [-0.1, float("nan"), 11.0])
def test_input_noise_out_of_range_is_named(value: float) -> None:
    with pytest.raises(ValueError, match=r"^input_noise must be in \[0, 10\]"):
        TrainConfig(input_noise=value)


def test_cli_takes_attention_and_noise(tiny: TinyRuns, tmp_path: Path) -> None:
    path = tiny.dataset_path("tower2d")
    bad = run_cli("train", "--data", path, "--out", tmp_path / "bad", "--model", "transformer", "--attention", "max")
    assert bad.returncode == 2 and "--attention" in bad.stderr and len(bad.stderr.strip().splitlines()) == 1
    bad = run_cli("train", "--data", path, "--out", tmp_path / "bad", "--input-noise", "-1")
    assert bad.returncode != 0 and "input_noise" in bad.stderr and len(bad.stderr.strip().splitlines()) == 1
    assert not (tmp_path / "bad").exists()
    ok = run_cli("train", "--data", path, "--out", tmp_path / "run", "--model", "transformer", "--hidden", "32",
                 "--steps", "10", "--curiosity-steps", "5", "--attention", "sigmoid", "--input-noise", "0.3")
    assert ok.returncode == 0, ok.stderr
    models = load_run(tmp_path / "run")
    assert models.config.attention == "sigmoid" and models.meta["train"]["input_noise"] == 0.3
