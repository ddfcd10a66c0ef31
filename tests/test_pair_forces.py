"""The transformer's velocity changes as forces (``ModelConfig.pair_forces``, ``TrainConfig.velocities="forces"``):
Newton's third law between objects, the floor only under what touches it."""

from __future__ import annotations

import dataclasses
import json
from pathlib import Path

import numpy as np
import pytest
import torch

from mpcu.envs import make_env
from mpcu.learn.model_config import ModelConfig
from mpcu.learn.models import adapt_to_scene, to_model_state
from mpcu.learn.train import TrainConfig, TrainResult, model_config_for, train
from mpcu.learn.transformer import TransformerDynamics
from mpcu.storage import Dataset, load_dataset, load_run, save_run
from tests.support import TinyRuns, run_cli, state_dicts_equal

FORCES = TrainConfig(model="transformer", attention="sigmoid", positions="integrated", velocities="forces",
                     action_to="actuated", steps=20, curiosity_steps=5, eval_every=10, hidden=32, layers=1,
                     batch_size=128, seed=0)


@pytest.fixture(scope="module")
def forces(tiny: TinyRuns) -> TrainResult:
    data: Dataset = load_dataset(tiny.dataset_path("tower2d"))
    return train(data, FORCES)


def _standing(boxes: int, *, lift: float = 0.0) -> torch.Tensor:
    env = make_env("tower2d" if boxes == 3 else f"tower2d-boxes{boxes}")
    qpos, qvel = env.initial_qpos_qvel(env.sample_layouts(4, generator=np.random.default_rng(1)))
    state = to_model_state(torch.from_numpy(env.object_states(qpos, qvel)).float())
    state[..., 2] += lift
    return state


def _bound(result: TrainResult, boxes: int) -> TransformerDynamics:
    dyn = adapt_to_scene(result.models, make_env("tower2d" if boxes == 3 else f"tower2d-boxes{boxes}")).dynamics
    assert isinstance(dyn, TransformerDynamics)
    return dyn


@pytest.mark.parametrize("boxes", [3, 5])
def test_the_pair_forces_conserve_momentum_and_make_the_prediction(forces: TrainResult, boxes: int) -> None:
    """Each body's predicted velocity change is its own term, the floor's and the pair forces', and the pair forces'
    momentum sums to 0 over the objects, on the three boxes trained on and on five."""
    dyn = _bound(forces, boxes)
    state, push = _standing(boxes), torch.tensor([[20.0, 5.0]]).expand(4, 2)
    with torch.no_grad():
        terms = dyn.velocity_terms(state, push)
        change = dyn.step(state, push)[..., 3:6] - state[..., 3:6]
    assert terms.pairs.abs().max() > 1e-4  # forces there are, and they balance
    momentum = (terms.mass.unsqueeze(-1) * terms.pairs).sum(1)
    torch.testing.assert_close(momentum, torch.zeros_like(momentum), atol=1e-6, rtol=0)
    planar = torch.tensor([1.0, 0.0, 1.0])  # y never moves in tower2d, and the model holds it
    torch.testing.assert_close(change, (terms.own + terms.floor + terms.pairs) * planar, atol=1e-6, rtol=0)
    assert not change[..., 1].any()


def test_the_floor_pushes_only_what_touches_it(forces: TrainResult) -> None:
    """The floor's gate is 1 under the ball and the bottom box of a standing tower, 0 from the second box up, 0 for
    every body lifted a metre, and 1 again for a body falling onto the floor within the step."""
    dyn = _bound(forces, 5)
    state = _standing(5)
    gate = dyn.floor_gate(state)
    assert torch.all(gate[:, :2] == 1.0) and not gate[:, 2:].any()
    lifted = _standing(5, lift=1.0)
    assert not dyn.floor_gate(lifted).any()
    with torch.no_grad():
        assert not dyn.velocity_terms(lifted, torch.zeros(4, 2)).floor.any()
    falling = _standing(5, lift=0.1)  # one box edge up, about to land: 0.1 m in one 0.05 s step at 2 m/s
    falling[..., 5] = -2.0
    assert torch.all(dyn.floor_gate(falling)[:, :2] == 1.0)


def test_pair_forces_are_recorded_and_reload(forces: TrainResult, tmp_path: Path) -> None:
    save_run(tmp_path / "run", forces.models, history=forces.history, summary=forces.summary)
    recorded = json.loads((tmp_path / "run" / "config.json").read_text())
    loaded = load_run(tmp_path / "run")
    assert recorded["model_config"]["pair_forces"] is True and loaded.meta["train"]["velocities"] == "forces"
    assert loaded.config == forces.models.config and state_dicts_equal(loaded.dynamics, forces.models.dynamics)
    assert isinstance(loaded.dynamics, TransformerDynamics) and loaded.dynamics.force_unit > 0
    state = _standing(3)
    with torch.no_grad():
        push = torch.ones(4, 2)
        torch.testing.assert_close(loaded.dynamics(state, push), forces.models.dynamics(state, push))
    assert ModelConfig().pair_forces is False  # checkpoints older than the field decode their velocities


def test_a_decoding_transformer_has_no_velocity_terms(tiny: TinyRuns) -> None:
    data = load_dataset(tiny.dataset_path("tower2d"))
    plain = train(data, dataclasses.replace(FORCES, velocities="decoded", steps=5, curiosity_steps=2))
    with pytest.raises(ValueError, match="decodes its velocity changes"):
        plain.models.dynamics.velocity_terms(_standing(3), torch.zeros(4, 2))  # type: ignore[operator]


def test_velocities_are_validated(tmp_path: Path) -> None:
    with pytest.raises(ValueError, match=r"^velocities must be one of decoded, forces, got 'newton'$"):
        TrainConfig(velocities="newton")
    with pytest.raises(ValueError, match=r"^velocities must be decoded unless positions=integrated"):
        TrainConfig(model="transformer", velocities="forces")
    with pytest.raises(ValueError, match=r"^velocities must be decoded for arm2d: pair forces need a scene of bodies"):
        model_config_for(make_env("arm2d"), dataclasses.replace(FORCES))
    from mpcu.learn.train import TrainJobConfig

    with pytest.raises(ValueError, match=r"^velocities must be decoded for arm2d"):  # a lab job, at once
        TrainJobConfig(**{**dataclasses.asdict(FORCES), "env": "arm2d"})
    assert TrainJobConfig(**{**dataclasses.asdict(FORCES), "env": "tower2d-boxes5"}).velocities == "forces"
    with pytest.raises(ValueError, match="pair_forces needs the transformer with kinematic_dt > 0"):
        ModelConfig(pair_forces=True)
    assert not model_config_for(make_env("tower2d"), dataclasses.replace(FORCES, model="mlp")).pair_forces
    for args in (["--velocities", "newton"], ["--velocities", "forces"]):
        bad = run_cli("train", "--data", "x.npz", "--out", tmp_path / "bad", "--model", "transformer", *args)
        assert bad.returncode == 2 and len(bad.stderr.strip().splitlines()) == 1, bad.stderr
        assert "velocities" in bad.stderr


def test_row_masses_from_wx_scale_the_pair_forces_and_still_balance() -> None:
    """``masses="wx"`` (``ModelConfig.mass_feature``): each row's mass is its category's times ``exp(wx)``, what
    ``scripts/tower_mass_pilot.py`` writes; the pair forces' momentum still sums to 0 with unequal boxes."""
    from mpcu.learn.models import make_dynamics

    config = model_config_for(make_env("tower2d"), dataclasses.replace(FORCES, masses="wx"))
    assert config.mass_feature == 12 and config.pair_forces
    dyn = make_dynamics(config)
    assert isinstance(dyn, TransformerDynamics)
    state = _standing(3)
    state[:, 1:, 12] = torch.log(torch.tensor([0.5, 1.0, 3.0]))  # the boxes' log mass factors
    with torch.no_grad():
        terms = dyn.velocity_terms(state, torch.tensor([[20.0, 5.0]]).expand(4, 2))
    base = torch.exp(-dyn.log_inverse_mass)[dyn.row_slots]
    torch.testing.assert_close(terms.mass, (base * torch.tensor([1.0, 0.5, 1.0, 3.0])).expand(4, 4))
    momentum = (terms.mass.unsqueeze(-1) * terms.pairs).sum(1)
    assert terms.pairs.abs().max() > 1e-4
    torch.testing.assert_close(momentum, torch.zeros_like(momentum), atol=1e-6, rtol=0)


def test_masses_are_validated(tmp_path: Path) -> None:
    with pytest.raises(ValueError, match=r"^masses must be one of category, wx, got 'kg'$"):
        TrainConfig(masses="kg")
    with pytest.raises(ValueError, match=r"^masses must be category unless velocities=forces"):
        TrainConfig(model="transformer", masses="wx")
    with pytest.raises(ValueError, match=r"^masses must be category for tower3d: wx holds a mass only in a scene"):
        model_config_for(make_env("tower3d"), dataclasses.replace(FORCES, masses="wx"))
    with pytest.raises(ValueError, match=r"^mass_feature must be -1 or, with pair_forces, a feature in \[0, 15\)"):
        ModelConfig(mass_feature=12)
    bad = run_cli("train", "--data", "x.npz", "--out", tmp_path / "bad", "--masses", "kg")
    assert bad.returncode == 2 and len(bad.stderr.strip().splitlines()) == 1 and "--masses" in bad.stderr
