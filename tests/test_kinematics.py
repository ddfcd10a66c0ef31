"""An arm's forward kinematics in torch (:mod:`mpcu.learn.kinematics`) against MuJoCo's, and a curiosity model that
sees the arm's contact features (``curiosity_inputs="kinematics"``): training, checkpoint, gradients, the loop, and the
scenes that refuse it."""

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
from mpcu.learn.kinematics import (
    LINK_FIELDS,
    contact_feature_count,
    contact_features,
    joint_places,
    link_middles,
    link_positions,
    links,
)
from mpcu.learn.models import to_model_state
from mpcu.learn.train import TrainConfig, TrainJobConfig, train
from mpcu.plan.objectives import predicted_log_error
from mpcu.storage import load_dataset, load_run, save_run
from tests.support import TinyRuns, run_cli

QUICK = TrainConfig(steps=30, curiosity_steps=20, eval_every=10, hidden=32, batch_size=256, seed=0,
                    curiosity_inputs="kinematics")


@pytest.mark.parametrize("env_name", ["arm2d", "arm3d"])
def test_the_torch_kinematics_are_mujocos(env_name: str) -> None:
    env = make_env(env_name)
    chain = env.kinematic_chain()  # type: ignore[attr-defined]
    rng = np.random.default_rng(3)
    layout = env.sample_layouts(12, generator=rng)
    states = env.object_states(*env.initial_qpos_qvel(layout))
    joints = len(env.actuated)
    states[:, :joints, 0] += rng.uniform(-1.5, 1.5, (12, joints))  # far from the resting pose
    positions, _, tips = env.forward_kinematics(states)  # type: ignore[attr-defined]
    points = link_positions(chain, to_model_state(torch.from_numpy(states).float())).double().numpy()
    assert len(links(chain)) == joints + 1  # a link per joint, then the end effector
    np.testing.assert_allclose(points[:, :joints], positions, atol=1e-6)
    np.testing.assert_allclose(points[:, -1], tips, atol=1e-6)
    # It computes on the state's own dtype (and device: CUDA is optional, never assumed).
    wide = link_positions(chain, to_model_state(torch.from_numpy(states)))
    assert wide.dtype == torch.float64
    np.testing.assert_allclose(wide[:, -1].numpy(), tips, atol=1e-7)


def test_contact_features_are_offsets_from_the_objects_and_differentiable_in_the_angles() -> None:
    env = make_env("arm3d")
    chain = env.kinematic_chain()  # type: ignore[attr-defined]
    layout = env.sample_layouts(4, generator=np.random.default_rng(0))
    state = to_model_state(torch.from_numpy(env.object_states(*env.initial_qpos_qvel(layout))).float())
    state.requires_grad_(True)
    features = contact_features(chain, state)
    n_links, n_objects = len(links(chain)), env.n_objects - len(env.actuated)
    assert features.shape == (4, contact_feature_count(chain, env.n_objects)) == (4, n_links * n_objects * 4)
    grouped = features.reshape(4, n_links, n_objects, 4)
    tip_to_sphere = link_positions(chain, state)[:, -1] - state[:, len(env.actuated), :3]
    torch.testing.assert_close(grouped[:, -1, 0, :3], tip_to_sphere)
    torch.testing.assert_close(grouped[..., 3], grouped[..., :3].norm(dim=-1))
    grouped[:, -1, :, 3].sum().backward()  # type: ignore[no-untyped-call]
    assert state.grad is not None and bool((state.grad[:, : len(env.actuated), 0].abs() > 0).any())
    with pytest.raises(ValueError, match=f"{LINK_FIELDS} floats a link"):
        links(chain[:-1])


def test_a_kinematic_curiosity_trains_loads_and_steers_mpcu(tiny: TinyRuns, tmp_path: Path) -> None:
    env = make_env("arm2d")
    data = load_dataset(tiny.dataset_path("arm2d"))
    plain = train(data, dataclasses.replace(QUICK, curiosity_inputs="state"))
    kin = train(data, QUICK)
    assert kin.models.config.curiosity_kinematics == env.kinematic_chain()  # type: ignore[attr-defined]
    assert plain.models.config.curiosity_kinematics == ()
    # It sees more: its inputs are the state's and the contact features.
    n_state = env.n_objects * 15
    assert kin.models.curiosity.inputs.mean.shape == (n_state + contact_feature_count(
        kin.models.config.curiosity_kinematics, env.n_objects),)
    assert math.isfinite(kin.summary["heldout_curiosity_spearman"])
    save_run(tmp_path / "run", kin.models, history=kin.history, summary=kin.summary)
    loaded = load_run(tmp_path / "run")
    states = to_model_state(torch.from_numpy(np.asarray(data.states[:8], dtype=np.float32)))
    action = torch.from_numpy(np.asarray(data.action[:8], dtype=np.float32)).requires_grad_(True)
    value = predicted_log_error(loaded, env.action_space, states[:, 0], action)
    torch.testing.assert_close(value, predicted_log_error(kin.models, env.action_space, states[:, 0], action))
    # MPCu's ascent reaches the torques through the kinematics too.
    value.sum().backward()  # type: ignore[no-untyped-call]
    assert action.grad is not None and bool((action.grad.abs() > 0).any())


def test_the_loop_explores_with_a_kinematic_curiosity_and_towers_refuse_it(tmp_path: Path) -> None:
    config = ExploreConfig(env="arm2d", strategy="mpcu", rounds=1, per_round=6, initial=24, steps=20,
                           curiosity_steps=10, batch_size=64, hidden=32, test_n=10, budget=400,
                           curiosity_inputs="kinematics")
    result = explore(config, tmp_path / "run")
    assert result.models.config.curiosity_kinematics
    assert all(math.isfinite(r["curiosity_spearman"]) for r in result.rows)
    for make in (lambda: dataclasses.replace(config, env="tower2d"),
                 lambda: TrainJobConfig(env="tower2d", curiosity_inputs="kinematics")):
        with pytest.raises(ValueError, match=r"^curiosity_inputs must be state for tower2d: kinematics needs"):
            make()
    with pytest.raises(ValueError, match=r"^curiosity_inputs must be one of state, kinematics, got 'eyes'"):
        TrainConfig(curiosity_inputs="eyes")
    bad = run_cli("explore", "--env", "tower2d", "--strategy", "mpcu", "--curiosity-inputs", "kinematics", "--out",
                  tmp_path / "bad")
    assert bad.returncode != 0 and "curiosity_inputs must be state for tower2d" in bad.stderr
    assert len(bad.stderr.strip().splitlines()) == 1 and not (tmp_path / "bad").exists()


def test_joint_places_put_each_joint_token_at_its_links_middle_moving_with_it() -> None:
    env = make_env("arm3d")
    chain = env.kinematic_chain()  # type: ignore[attr-defined]
    layout = env.sample_layouts(5, generator=np.random.default_rng(1))
    state = to_model_state(torch.from_numpy(env.object_states(*env.initial_qpos_qvel(layout)))).double()
    joints = list(range(len(env.actuated)))
    state[:, joints, 3] = torch.linspace(-1.0, 1.0, len(joints), dtype=torch.float64)  # the joints turning
    pos, vel = joint_places(chain, state)
    points = link_positions(chain, state)  # [B, joints + 1 (the end effector), 3]
    torch.testing.assert_close(pos[:, joints], 0.5 * (points[:, :-1] + points[:, 1:]))
    torch.testing.assert_close(pos[:, len(joints):], state[:, len(joints):, 0:3])  # the objects' own
    torch.testing.assert_close(vel[:, len(joints):], state[:, len(joints):, 3:6])
    # A middle's velocity: its derivative along the joint speeds (forward mode), to the finite step's order.
    def middles(angles: torch.Tensor) -> torch.Tensor:
        turned = state.clone()
        turned[:, joints, 0] = angles
        return link_middles(chain, turned)

    exact = torch.func.jvp(middles, (state[:, joints, 0],), (state[:, joints, 3],))[1]
    torch.testing.assert_close(vel[:, joints], exact, atol=5e-3, rtol=0)
    assert float((vel[:, joints] - exact).abs().max()) > 0  # a finite step, not the derivative itself


def test_a_transformer_with_its_joints_at_their_links_trains_loads_and_towers_refuse_it(tiny: TinyRuns,
                                                                                      tmp_path: Path) -> None:
    env = make_env("arm2d")
    data = load_dataset(tiny.dataset_path("arm2d"))
    config = dataclasses.replace(QUICK, curiosity_inputs="state", model="transformer", joint_places="links")
    result = train(data, config)
    assert result.models.config.joint_kinematics == env.kinematic_chain()  # type: ignore[attr-defined]
    assert train(data, dataclasses.replace(config, joint_places="angles")).models.config.joint_kinematics == ()
    assert math.isfinite(result.summary["heldout_dynamics_pose_error"])
    # Its relations see a joint's link where the link is: the offset of an object from the first joint's token.
    states = to_model_state(torch.from_numpy(np.asarray(data.states[:4, 0], dtype=np.float32)))
    features = result.models.dynamics._relation_features(states)  # type: ignore[operator]
    places, _ = joint_places(env.kinematic_chain(), states)  # type: ignore[attr-defined]
    first_object = len(env.actuated)
    torch.testing.assert_close(features[:, 0, first_object, :3], states[:, first_object, :3] - places[:, 0])
    save_run(tmp_path / "run", result.models, history=result.history, summary=result.summary)
    loaded = load_run(tmp_path / "run")
    assert loaded.config.joint_kinematics == result.models.config.joint_kinematics
    torch.testing.assert_close(loaded.dynamics(states, torch.zeros(4, env.action_space.dim)),
                               result.models.dynamics(states, torch.zeros(4, env.action_space.dim)))
    with pytest.raises(ValueError, match=r"^joint_places must be angles for tower2d: links needs an arm's joints"):
        TrainJobConfig(env="tower2d", model="transformer", joint_places="links")
    with pytest.raises(ValueError, match=r"^joint_places must be one of angles, links, got 'hands'"):
        TrainConfig(joint_places="hands")
    bad = run_cli("train", "--data", tiny.dataset_path("tower2d"), "--model", "transformer", "--joint-places", "links",
                  "--steps", "5", "--out", tmp_path / "bad")
    assert bad.returncode != 0 and "joint_places must be angles for tower2d" in bad.stderr
    assert len(bad.stderr.strip().splitlines()) == 1 and not (tmp_path / "bad").exists()


def test_the_loop_trains_its_transformers_with_the_joints_at_their_links(tmp_path: Path) -> None:
    config = ExploreConfig(env="arm2d", strategy="disagreement", model="transformer", rounds=1, per_round=4,
                           initial=24, steps=10, curiosity_steps=5, batch_size=32, hidden=16, layers=1, test_n=6,
                           ensemble=2, budget=400, joint_places="links")
    result = explore(config, tmp_path / "run")
    chain = make_env("arm2d").kinematic_chain()  # type: ignore[attr-defined]
    assert result.models.config.joint_kinematics == chain  # the scored model's
    assert all(math.isfinite(r["curiosity_spearman"]) for r in result.rows)
    members = sorted((tmp_path / "run").glob("round-0/ensemble-*"))  # the disagreement ensemble's, round 0's
    assert members and all(load_run(m).config.joint_kinematics == chain for m in members)
    with pytest.raises(ValueError, match=r"^joint_places must be angles for tower2d: links needs an arm's joints"):
        dataclasses.replace(config, env="tower2d")
    bad = run_cli("explore", "--env", "tower2d", "--strategy", "random", "--model", "transformer", "--joint-places",
                  "links", "--out", tmp_path / "bad")
    assert bad.returncode != 0 and "joint_places must be angles for tower2d" in bad.stderr
    assert len(bad.stderr.strip().splitlines()) == 1 and not (tmp_path / "bad").exists()
