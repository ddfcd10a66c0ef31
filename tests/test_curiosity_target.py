"""A curiosity model of the dynamics model's rollout error (``curiosity_target="rollout"``): its targets, training,
checkpoint, calibration and the explore loop."""

from __future__ import annotations

import dataclasses
import math
from pathlib import Path

import numpy as np
import pytest
import torch

from mpcu.envs import make_env
from mpcu.explore.config import ExploreConfig
from mpcu.explore.loop import explore
from mpcu.learn.models import pose_error, to_model_state
from mpcu.learn.targets import curiosity_errors, heldout_pairs, scenario_errors, window_errors
from mpcu.learn.train import TrainConfig, train
from mpcu.storage import load_dataset, load_run, save_run
from tests.support import TinyRuns, run_cli, state_dicts_equal

QUICK = TrainConfig(steps=30, curiosity_steps=20, eval_every=10, hidden=32, batch_size=256, seed=0)


def _model_data(tiny: TinyRuns, env_name: str) -> tuple[torch.Tensor, torch.Tensor]:
    data = tiny.run(env_name).dataset
    states = to_model_state(torch.from_numpy(np.asarray(data.states, dtype=np.float32)))
    return states[:24], torch.from_numpy(np.asarray(data.action, dtype=np.float32))[:24]


@pytest.mark.parametrize("env_name", ["tower2d", "arm2d"])
def test_rollout_window_errors_follow_the_models_own_prediction_from_the_first_state(env_name: str,
                                                                                    tiny: TinyRuns) -> None:
    env = make_env(env_name)
    space = env.action_space
    dynamics = tiny.run(env_name).result.models.dynamics
    states, action = _model_data(tiny, env_name)
    sizes = torch.tensor([r.size for r in env.rows])
    per_step = space.per_step(action)
    errors, state = [], states[:, 0]
    with torch.no_grad():
        for t in range(space.steps):  # each step from the model's last prediction, never from MuJoCo's state
            state = dynamics.step(state, per_step[:, t])
            errors.append(pose_error(state, states[:, t + 1], length_scale=sizes).mean(-1))
    err = torch.stack(errors, dim=1)  # [S, T]
    expected = torch.stack([err[:, a:b].mean(1) for a, b in space.windows()], dim=1)
    rollout = window_errors(dynamics, space, states, action, target="rollout")
    torch.testing.assert_close(rollout, expected, rtol=1e-4, atol=1e-6)
    torch.testing.assert_close(scenario_errors(dynamics, space, states, action, target="rollout"), err.mean(1),
                               rtol=1e-4, atol=1e-6)
    # Its first step is a one-step prediction from the true first state; after that the errors compound.
    one_step = window_errors(dynamics, space, states, action)
    assert float(rollout.mean()) > float(one_step.mean())
    with pytest.raises(ValueError, match="target must be one of one-step, rollout"):
        window_errors(dynamics, space, states, action, target="dream")


def test_a_rollout_curiosity_learns_the_rollout_error_and_its_checkpoint_says_so(tiny: TinyRuns,
                                                                                 tmp_path: Path) -> None:
    env = make_env("arm2d")
    data = load_dataset(tiny.dataset_path("arm2d"))
    one_step = train(data, QUICK)
    rollout = train(data, dataclasses.replace(QUICK, curiosity_target="rollout"))
    # The dynamics model does not depend on what the curiosity predicts; the curiosity model does.
    assert state_dicts_equal(one_step.models.dynamics, rollout.models.dynamics)
    assert not state_dicts_equal(one_step.models.curiosity, rollout.models.curiosity)
    assert rollout.models.config.curiosity_target == "rollout"
    assert one_step.models.config.curiosity_target == "one-step"
    save_run(tmp_path / "run", rollout.models, history=rollout.history, summary=rollout.summary)
    loaded = load_run(tmp_path / "run")
    assert loaded.config.curiosity_target == "rollout"
    # Calibration compares the curiosity with the error it was trained on.
    states, action = _model_data(tiny, "arm2d")
    objects = np.asarray(data.states)[:24]
    pairs = heldout_pairs(loaded, env, states, action, objects)
    measured = scenario_errors(loaded.dynamics, env.action_space, states, action, target="rollout")
    torch.testing.assert_close(pairs.actual, torch.log(measured))
    torch.testing.assert_close(curiosity_errors(one_step.models, env.action_space, states, action),
                               scenario_errors(one_step.models.dynamics, env.action_space, states, action))
    with pytest.raises(ValueError, match=r"^curiosity_target must be one of one-step, rollout, got 'dream'"):
        TrainConfig(curiosity_target="dream")
    bad = run_cli("train", "--data", tiny.dataset_path("arm2d"), "--out", tmp_path / "bad", "--curiosity-target",
                  "dream")
    assert bad.returncode == 2 and "--curiosity-target" in bad.stderr
    assert len(bad.stderr.strip().splitlines()) == 1 and not (tmp_path / "bad").exists()


def test_the_loop_explores_with_a_rollout_curiosity(tmp_path: Path) -> None:
    config = ExploreConfig(env="arm2d", strategy="mpcu", rounds=1, per_round=6, initial=24, steps=20,
                           curiosity_steps=10, batch_size=64, hidden=32, test_n=10, budget=400,
                           curiosity_target="rollout")
    result = explore(config, tmp_path / "run")
    assert result.models.config.curiosity_target == "rollout"
    assert all(math.isfinite(r[k]) for r in result.rows for k in ("curiosity_spearman", "curiosity_bias",
                                                                    "aimed_rollout_position"))
    with pytest.raises(ValueError, match=r"^curiosity_target must be one of"):
        dataclasses.replace(config, curiosity_target="dream")
