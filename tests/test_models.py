"""Dynamics and curiosity models (mpcu.learn.models) and the shipped default models."""

from __future__ import annotations

import copy
import dataclasses
import json
import math

import numpy as np
import pytest
import torch

from mpcu.envs import ENV_NAMES, make_env
from mpcu.learn.model_config import MODEL_FEATURES
from mpcu.learn.models import TrainedModels, pose_error, relative_inputs, to_model_state
from mpcu.learn.train import TrainConfig, model_config_for
from mpcu.plan.objectives import curiosity_objective
from mpcu.state import N_FEATURES
from mpcu.storage import default_run_dir, load_run
from tests.support import TinyRuns


def _states(tiny: TinyRuns, env_name: str, n: int = 16) -> tuple[TrainedModels, torch.Tensor, torch.Tensor]:
    """The tiny run's models plus ``n`` model states ``[n, N, 15]`` (at rest and mid-motion) and the first
    action step of their scenarios ``[n, A]``."""
    run = tiny.run(env_name)
    data = run.dataset
    raw = torch.from_numpy(np.concatenate([data.states[: n // 2, 0], data.states[: n - n // 2, 3]]))
    action = torch.from_numpy(np.concatenate([data.action[: n // 2, 0], data.action[: n - n // 2, 0]]))
    return run.result.models, to_model_state(raw.float()), action.float()


@pytest.mark.parametrize("env_name", ENV_NAMES)
def test_to_model_state_shape_and_rotation_features(env_name: str, tiny: TinyRuns) -> None:
    data = tiny.run(env_name).dataset
    states = torch.from_numpy(data.states[:4])
    model_state = to_model_state(states)
    assert states.shape[-1] == N_FEATURES
    assert model_state.shape == (*states.shape[:-1], MODEL_FEATURES)
    rot = model_state[..., 6:12]
    # Two orthonormal columns of a rotation matrix.
    torch.testing.assert_close(rot[..., :3].norm(dim=-1), torch.ones(rot.shape[:-1]), atol=1e-5, rtol=0)
    torch.testing.assert_close(rot[..., 3:].norm(dim=-1), torch.ones(rot.shape[:-1]), atol=1e-5, rtol=0)
    torch.testing.assert_close((rot[..., :3] * rot[..., 3:]).sum(-1), torch.zeros(rot.shape[:-1]), atol=1e-5, rtol=0)


@pytest.mark.parametrize("env_name", ENV_NAMES)
def test_actions_get_gradients_through_dynamics(env_name: str, tiny: TinyRuns) -> None:
    models, state, action = _states(tiny, env_name)
    action = action.clone().requires_grad_(True)
    nxt = models.dynamics.step(state, action)
    assert nxt.shape == state.shape
    (nxt[..., :3] ** 2).sum().backward()  # type: ignore[no-untyped-call]
    assert action.grad is not None
    assert torch.isfinite(action.grad).all()
    assert (action.grad.norm(dim=-1) > 0).all()  # every scenario's action, not just some


@pytest.mark.parametrize("env_name", ENV_NAMES)
def test_actions_get_gradients_through_curiosity(env_name: str, tiny: TinyRuns) -> None:
    models, state, action = _states(tiny, env_name)
    action = action.clone().requires_grad_(True)
    score = models.curiosity.log_loss(state, action)
    assert score.shape == (len(action),)
    score.sum().backward()  # type: ignore[no-untyped-call]
    assert action.grad is not None
    assert torch.isfinite(action.grad).all()
    assert (action.grad.norm(dim=-1) > 0).all()


@pytest.mark.parametrize("env_name", ENV_NAMES)
def test_curiosity_gradient_matches_finite_differences(env_name: str, tiny: TinyRuns) -> None:
    models, state, action = _states(tiny, env_name, n=4)
    curiosity = copy.deepcopy(models.curiosity).double()
    state, action = state.double(), action.double().requires_grad_(True)
    curiosity.log_loss(state, action).sum().backward()  # type: ignore[no-untyped-call]
    assert action.grad is not None
    direction = torch.randn(action.shape, generator=torch.Generator().manual_seed(0), dtype=torch.float64)
    eps = 1e-4
    with torch.no_grad():
        plus = curiosity.log_loss(state, action + eps * direction)
        minus = curiosity.log_loss(state, action - eps * direction)
    numeric = (plus - minus) / (2 * eps)
    analytic = (action.grad * direction).sum(-1)
    torch.testing.assert_close(analytic, numeric, rtol=1e-5, atol=1e-8)


@pytest.mark.parametrize("env_name", ENV_NAMES)
def test_rollout_shapes_and_gradient_to_first_action(env_name: str, tiny: TinyRuns) -> None:
    models, state, action = _states(tiny, env_name, n=3)
    horizon = 5
    actions = torch.zeros(3, horizon, action.shape[-1])
    actions[:, 0] = action
    actions.requires_grad_(True)
    traj = models.dynamics.rollout(state, actions)
    assert traj.shape == (3, horizon + 1, *state.shape[1:])
    torch.testing.assert_close(traj[:, 0], state)
    torch.testing.assert_close(traj[:, 1], models.dynamics.step(state, actions[:, 0]))
    traj[:, -1, :, :3].sum().backward()  # type: ignore[no-untyped-call]
    assert actions.grad is not None
    assert (actions.grad[:, 0].norm(dim=-1) > 0).all()


@pytest.mark.parametrize("env_name", ENV_NAMES)
def test_curiosity_objective_reaches_every_action_step(env_name: str, tiny: TinyRuns) -> None:
    # MPCu over a torque sequence: the gradient must reach every step of it, through the dynamics
    # rollout and the curiosity model (the paper's "action selection over trajectories").
    run = tiny.run(env_name)
    env = make_env(env_name)
    state = to_model_state(torch.from_numpy(run.dataset.states[:3, 0]).float())
    action = torch.from_numpy(run.dataset.action[:3]).float().requires_grad_(True)
    score = torch.stack([curiosity_objective(run.result.models, env.action_space, state[i])(action[i : i + 1])[0]
                         for i in range(3)])
    assert torch.isfinite(score).all()
    score.sum().backward()  # type: ignore[no-untyped-call]
    assert action.grad is not None and torch.isfinite(action.grad).all()
    per_step = action.grad.norm(dim=-1)  # [3, H]
    assert (per_step > 0).all(), per_step


@pytest.mark.parametrize("env_name", ENV_NAMES)
def test_dynamics_is_translation_invariant(env_name: str, tiny: TinyRuns) -> None:
    models, state, action = _states(tiny, env_name, n=4)
    d = models.config.translation_dims
    if d == 0:
        pytest.skip(f"{env_name} has a fixed base: positions are absolute")
    shift = torch.zeros(MODEL_FEATURES)
    shift[:d] = torch.tensor([0.37, -0.21][:d])
    with torch.no_grad():
        base = models.dynamics.step(state, action) - state
        moved = models.dynamics.step(state + shift, action) - (state + shift)
        torch.testing.assert_close(moved, base, atol=1e-5, rtol=1e-4)
        torch.testing.assert_close(relative_inputs(state + shift, d), relative_inputs(state, d), atol=1e-6, rtol=0)
        torch.testing.assert_close(models.curiosity.log_loss(state + shift, action),
                                   models.curiosity.log_loss(state, action), atol=1e-5, rtol=1e-4)


def test_pose_error_closed_form() -> None:
    state = torch.zeros(2, 3, MODEL_FEATURES)
    state[..., 6] = 1.0  # identity rotation: columns (1, 0, 0), (0, 1, 0)
    state[..., 10] = 1.0
    assert pose_error(state, state, length_scale=0.1).max() < 1e-5
    shifted = state.clone()
    shifted[..., 0] += 0.05  # half a length scale
    torch.testing.assert_close(pose_error(shifted, state, length_scale=0.1), torch.full((2, 3), 0.5))
    theta = 0.3
    rotated = state.clone()  # rotation by theta about z
    rotated[..., 6:12] = torch.tensor([math.cos(theta), math.sin(theta), 0.0, -math.sin(theta), math.cos(theta), 0.0])
    expected = 2 * math.sqrt(1 - math.cos(theta))
    torch.testing.assert_close(pose_error(rotated, state, length_scale=0.1), torch.full((2, 3), expected))
    # Velocities are not part of the pose.
    moving = state.clone()
    moving[..., 3:6] = 1.0
    assert pose_error(moving, state, length_scale=0.1).max() < 1e-5
    assert (pose_error(shifted, state, length_scale=0.1) > 0).all()


@pytest.mark.parametrize("env_name", ENV_NAMES)
def test_shipped_default_model_loads_and_matches_code(env_name: str) -> None:
    env = make_env(env_name)
    run_dir = default_run_dir(env_name)
    models = load_run(run_dir)  # must exist: the lab starts without training
    config = json.loads((run_dir / "config.json").read_text())
    current = json.loads(json.dumps(dataclasses.asdict(models.config)))
    # Fields added since the presets were made (the model kind, the transformer's, what the curiosity predicts)
    # may be absent: their defaults are what the presets were trained with.
    added = {f.name: json.loads(json.dumps(f.default)) for f in dataclasses.fields(models.config)
             if f.name not in config["model_config"]}
    assert set(added) <= {"kind", "categories", "height_cap", "attention", "neighbour_radius", "lookahead",
                          "kinematic_dt", "height_lookahead", "input_scale", "passes", "action_categories",
                          "pair_forces", "mass_feature", "curiosity_target", "curiosity_kinematics",
                          "joint_kinematics"}
    assert {**config["model_config"], **added} == current
    assert config["env"] == models.env == env_name
    cfg = models.config
    expected = model_config_for(env, TrainConfig(hidden=cfg.hidden, layers=cfg.layers))
    assert cfg == expected  # the scene's rows, action scale and translation invariance, as the code derives them
    size = sum(p.stat().st_size for p in run_dir.iterdir() if p.is_file())
    assert size < 8 * 2**20  # "a few MB at most"
    # It runs on a real scene state.
    qpos, qvel = env.initial_qpos_qvel(env.sample_layouts(4, generator=np.random.default_rng(0)))
    state = to_model_state(torch.from_numpy(env.object_states(qpos, qvel)).float())
    action = torch.zeros(4, env.action_space.dim)
    with torch.no_grad():
        assert torch.isfinite(models.dynamics.step(state, action)).all()
        assert torch.isfinite(models.curiosity.log_loss(state, action)).all()
