"""The object-centric transformer dynamics model (mpcu.learn.transformer), its checkpoints, other tower heights,
multi-step training and the warm start (mpcu.learn.train ``init=``)."""

from __future__ import annotations

import dataclasses
import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import torch

from mpcu.envs import make_env
from mpcu.envs.base import Env
from mpcu.envs.tower import TowerEnv
from mpcu.envs.tower_config import TowerConfig
from mpcu.learn.errors import model_errors
from mpcu.learn.models import DynamicsModel, TrainedModels, adapt_to_scene, make_dynamics, to_model_state
from mpcu.learn.testsets import fixed_cases
from mpcu.learn.train import TrainConfig, TrainResult, model_config_for, rollout_loss, train
from mpcu.learn.transformer import TransformerDynamics
from mpcu.storage import Dataset, default_run_dir, load_dataset, load_run, save_run
from tests.support import REPO_ROOT, TinyRuns, cli_env, run_cli, state_dicts_equal

QUICK = TrainConfig(model="transformer", steps=30, curiosity_steps=20, eval_every=10, hidden=32, layers=1,
                    batch_size=128, seed=0)
"""A second or two of training: properties that need no learning."""


@pytest.fixture(scope="module")
def data(tiny: TinyRuns) -> Dataset:
    return load_dataset(tiny.dataset_path("tower2d"))


@pytest.fixture(scope="module")
def quick(data: Dataset) -> TrainResult:
    return train(data, QUICK)


def _states(data: Dataset, n: int = 8) -> tuple[torch.Tensor, torch.Tensor]:
    """``n`` scenarios' model states ``[n, T + 1, N, 15]`` and control-step actions ``[n, T, A]``."""
    space = make_env("tower2d").action_space
    states = to_model_state(torch.from_numpy(np.asarray(data.states[:n], dtype=np.float32)))
    return states, space.per_step(torch.from_numpy(np.asarray(data.action[:n], dtype=np.float32)))


def _tower_state(env: Env, n: int = 4) -> torch.Tensor:
    qpos, qvel = env.initial_qpos_qvel(env.sample_layouts(n, generator=np.random.default_rng(0)))
    return to_model_state(torch.from_numpy(env.object_states(qpos, qvel)).float())


def test_transformer_learns_on_a_tiny_budget(data: Dataset) -> None:
    result = train(data, dataclasses.replace(QUICK, steps=200))
    assert isinstance(result.models.dynamics, TransformerDynamics)
    dyn = [row for row in result.history if "heldout_dynamics_loss" in row]
    # Measured from step 10 to 200 (seeds 0-2): held-out loss to 0.65-0.67x, pose error to 0.22-0.45x.
    assert dyn[-1]["heldout_dynamics_loss"] < 0.8 * dyn[0]["heldout_dynamics_loss"]
    assert dyn[-1]["heldout_dynamics_pose_error"] < 0.6 * dyn[0]["heldout_dynamics_pose_error"]


def test_checkpoint_round_trip_keeps_the_kind(quick: TrainResult, data: Dataset, tmp_path: Path) -> None:
    save_run(tmp_path / "run", quick.models, history=quick.history, summary=quick.summary)
    config = json.loads((tmp_path / "run" / "config.json").read_text())
    assert config["model_config"]["kind"] == "transformer"
    assert config["model_config"]["categories"] == [0, 1, 1, 1]
    assert config["model_config"]["height_cap"] == pytest.approx(0.15)  # 1.5 box edges
    loaded = load_run(tmp_path / "run")
    assert isinstance(loaded.dynamics, TransformerDynamics)
    assert loaded.config == quick.models.config
    assert state_dicts_equal(loaded.dynamics, quick.models.dynamics)
    states, actions = _states(data)
    with torch.no_grad():
        assert torch.equal(loaded.dynamics.rollout(states[:, 0], actions),
                           quick.models.dynamics.rollout(states[:, 0], actions))


def test_shipped_models_without_a_kind_load_as_the_mlp() -> None:
    assert "kind" not in json.loads((default_run_dir("tower2d") / "config.json").read_text())["model_config"]
    models = load_run(default_run_dir("tower2d"))
    assert type(models.dynamics) is DynamicsModel and models.config.kind == "mlp"


@pytest.mark.parametrize("boxes", [4, 5])
def test_a_model_of_three_boxes_predicts_taller_towers(boxes: int, quick: TrainResult) -> None:
    env = make_env(f"tower2d-boxes{boxes}")
    adapted = adapt_to_scene(quick.models, env)
    assert adapted.config.n_objects == boxes + 1 and adapted.config.categories == env.categories
    # The same weights: the bound model shares every parameter tensor's storage.
    for a, b in zip(adapted.dynamics.parameters(), quick.models.dynamics.parameters(), strict=True):
        assert a.data_ptr() == b.data_ptr()
    state = _tower_state(env)
    actions = env.action_space.per_step(torch.full((4, 1, 2), 10.0))
    with torch.no_grad():
        traj = adapted.dynamics.rollout(state, actions)
    assert traj.shape == (4, env.action_space.steps + 1, boxes + 1, 15)
    assert torch.isfinite(traj).all()
    s = model_errors(quick.models, env, fixed_cases(env, "aimed", n=3), nthread=1).summary()
    assert all(np.isfinite(s[k]) for k in ("rollout_position", "rollout_rotation", "one_step_pose"))


def test_an_unbound_transformer_refuses_other_rows(quick: TrainResult) -> None:
    state = _tower_state(make_env("tower2d-boxes5"))
    with pytest.raises(ValueError, match="bound to 4 rows, got 6"):
        quick.models.dynamics.step(state, torch.zeros(4, 2))


def test_the_mlp_refuses_another_number_of_objects(tiny: TinyRuns) -> None:
    models = tiny.run("tower2d").result.models
    env = make_env("tower2d-boxes5")
    message = "the MLP's input is a fixed 4-object vector; it cannot take 6 objects: use --model transformer"
    with pytest.raises(ValueError, match=f"^{message}$"):
        model_errors(models, env, fixed_cases(env, "aimed", n=2))
    with pytest.raises(ValueError, match=f"^{message}$"):
        models.dynamics.step(_tower_state(env), torch.zeros(4, 2))


def test_the_mlp_takes_a_scene_with_its_very_rows_and_refuses_other_rows(tiny: TinyRuns) -> None:
    models = tiny.run("tower2d").result.models
    lift = make_env("tower2d-lift")  # the same ball and boxes, lifted in half the layouts
    assert adapt_to_scene(models, lift) is models
    cases = fixed_cases(lift, "aimed", n=4)
    scored = model_errors(models, lift, cases).summary()
    assert all(np.isfinite(scored[k]) for k in ("rollout_position", "one_step_pose"))
    bigger = TowerEnv("tower2d-big", TowerConfig(dims=2, box_edge=0.12))  # four rows, one action space, other sizes
    with pytest.raises(ValueError, match=r"^model was trained on tower2d, not tower2d-big: their rows differ \(the MLP "
                                         r"takes only its own scene's rows: use --model transformer\)$"):
        adapt_to_scene(models, bigger)


def test_the_ensemble_script_scores_the_mean_of_runs(tiny: TinyRuns, tmp_path: Path) -> None:
    """``scripts/ensemble_rollout.py``: one run twice is that run (the mean of equal predictions); a run of another
    scene is refused with one line."""
    run = tiny.run("tower2d").run_dir
    script = REPO_ROOT / "scripts" / "ensemble_rollout.py"

    def call(*args: str | Path) -> subprocess.CompletedProcess[str]:
        return subprocess.run([sys.executable, str(script), *map(str, args)], capture_output=True, text=True,
                              env=cli_env(), timeout=300, check=False)

    done = call(run, run, "--scenes", "tower2d", "--n", "4", "--json", tmp_path / "e.json")
    assert done.returncode == 0, done.stderr
    figures = json.loads((tmp_path / "e.json").read_text())
    alone, mean = figures["runs"][str(run)]["tower2d"], figures["ensemble"]["tower2d"]
    assert alone["rollout_position"] > 0
    assert mean == pytest.approx(alone, rel=1e-5)
    other = tmp_path / "other"
    save_run(other, dataclasses.replace(load_run(run), env="tower2d-lift"), history=[], summary={})
    refused = call(run, other, "--scenes", "tower2d", "--n", "4")
    assert refused.returncode == 1
    assert refused.stderr.strip() == "error: the runs were trained on different scenes: tower2d, tower2d-lift"


def test_other_scenes_are_refused_with_one_line(quick: TrainResult) -> None:
    with pytest.raises(ValueError, match=r"^model was trained on tower2d, not tower3d: their action spaces differ$"):
        adapt_to_scene(quick.models, make_env("tower3d"))


def test_actions_get_gradients_through_the_rollout(quick: TrainResult, data: Dataset) -> None:
    states, actions = _states(data)
    actions = actions.clone().requires_grad_(True)
    traj = quick.models.dynamics.rollout(states[:, 0], actions)
    (traj[:, -1, :, :3] ** 2).sum().backward()  # type: ignore[no-untyped-call]
    assert actions.grad is not None and torch.isfinite(actions.grad).all()
    assert (actions.grad[:, 0].norm(dim=-1) > 0).all()  # every scenario's first action


def test_translation_invariant_and_equivariant_to_box_order(quick: TrainResult, data: Dataset) -> None:
    dyn = quick.models.dynamics
    states, actions = _states(data)
    state, action = states[:, 3], actions[:, 0]
    with torch.no_grad():
        out = dyn(state, action).view(state.shape)
        shifted = state.clone()
        shifted[..., 0] += 0.7
        torch.testing.assert_close(dyn(shifted, action).view(state.shape), out, atol=1e-5, rtol=0)
        order = [0, 3, 1, 2]  # the boxes are tokens: permuting them permutes their predictions
        torch.testing.assert_close(dyn(state[:, order], action).view(state.shape), out[:, order], atol=1e-5, rtol=0)


def test_normalisers_are_per_category(quick: TrainResult) -> None:
    dyn = quick.models.dynamics
    assert isinstance(dyn, TransformerDynamics)
    assert dyn.inputs.mean.shape == dyn.deltas.std.shape == (2, 15)  # ball, box
    assert dyn.category_ids.tolist() == [0, 1]


def test_a_one_step_rollout_loss_is_the_one_step_loss(data: Dataset) -> None:
    torch.manual_seed(0)
    dyn = make_dynamics(model_config_for(make_env("tower2d"), TrainConfig(hidden=32, layers=1, model="transformer")))
    states, actions = _states(data)
    dyn.fit_normalisers(states[:, :-1].flatten(0, 1), states[:, 1:].flatten(0, 1))
    s, a, nxt = states[:, 2], actions[:, 2], states[:, 3]
    one = ((dyn(s, a) - dyn.normalised_delta(s, nxt)) ** 2).mean()
    torch.testing.assert_close(rollout_loss(dyn, states[:, 2:4], actions[:, 2:3]), one)
    assert torch.isfinite(rollout_loss(dyn, states[:, :6], actions[:, :5]))


def test_multi_step_training_runs(data: Dataset) -> None:
    result = train(data, dataclasses.replace(QUICK, rollout_steps=4))
    assert np.isfinite(result.summary["heldout_dynamics_loss"])
    with pytest.raises(ValueError, match="rollout_steps must be at most"):
        train(data, dataclasses.replace(QUICK, rollout_steps=21))


def _heldout_loss(models: TrainedModels, data: Dataset, config: TrainConfig) -> float:
    """The dynamics model's loss on the transitions of the scenarios ``train`` holds out under ``config``."""
    perm = torch.randperm(len(data), generator=torch.Generator().manual_seed(config.seed))  # train's split
    hold = perm[: max(1, round(config.holdout * len(data)))]
    states = to_model_state(torch.from_numpy(np.asarray(data.states, dtype=np.float32)))[hold]
    per_step = make_env("tower2d").action_space.per_step(torch.from_numpy(np.asarray(data.action, dtype=np.float32)))
    s, nxt, a = states[:, :-1].flatten(0, 1), states[:, 1:].flatten(0, 1), per_step[hold].flatten(0, 1)
    dyn = models.dynamics
    with torch.no_grad():
        return float(((dyn(s, a) - dyn.normalised_delta(s, nxt)) ** 2).mean())


@pytest.mark.parametrize("kind", ["mlp", "transformer"])
def test_warm_start_continues_from_the_given_models(kind: str, data: Dataset) -> None:
    first = train(data, dataclasses.replace(QUICK, model=kind, steps=60))
    # Other data (the second half, reordered), so refitted normalisers would differ; a learning rate too
    # small to move the weights, so the run's first loss is the given model's.
    other = dataclasses.replace(data, states=data.states[300:][::-1].copy(), action=data.action[300:][::-1].copy())
    still = dataclasses.replace(QUICK, model=kind, steps=3, curiosity_steps=3, eval_every=1, lr=1e-12)
    warm = train(other, still, init=first.models)
    for name in ("dynamics", "curiosity"):
        a, b = getattr(warm.models, name), getattr(first.models, name)
        assert state_dicts_equal(a.inputs, b.inputs)  # kept, not refitted
        for p, q in zip(a.parameters(), b.parameters(), strict=True):
            torch.testing.assert_close(p, q, atol=1e-8, rtol=0)
    # The first evaluation (after one step at lr ~0) is the given model's held-out loss on the new data.
    expected = _heldout_loss(first.models, other, still)
    assert warm.history[0]["heldout_dynamics_loss"] == pytest.approx(expected, rel=1e-5)
    assert train(other, still).history[0]["heldout_dynamics_loss"] != pytest.approx(expected, rel=1e-2)
    # The caller's models are not trained in place.
    assert all(p.requires_grad for p in first.models.dynamics.parameters())


def test_warm_start_refuses_other_models(data: Dataset, quick: TrainResult) -> None:
    with pytest.raises(ValueError, match="init's dynamics model differs from this config's in kind"):
        train(data, dataclasses.replace(QUICK, model="mlp"), init=quick.models)
    with pytest.raises(ValueError, match="init was trained on tower3d"):
        train(data, QUICK, init=dataclasses.replace(quick.models, env="tower3d"))


def test_config_names_the_bad_model_field() -> None:
    with pytest.raises(ValueError, match=r"^model must be one of mlp, transformer, got 'gnn'$"):
        TrainConfig(model="gnn")
    with pytest.raises(ValueError, match=r"^hidden must be a multiple of 4"):
        TrainConfig(model="transformer", hidden=30)


def test_cli_trains_a_transformer_and_refuses_a_bad_model(tiny: TinyRuns, tmp_path: Path) -> None:
    path = tiny.dataset_path("tower2d")
    bad = run_cli("train", "--data", path, "--out", tmp_path / "bad", "--model", "gnn")
    assert bad.returncode == 2 and bad.stdout == ""
    lines = bad.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("mpcu: error:") and "--model" in lines[0], bad.stderr
    assert not (tmp_path / "bad").exists()
    ok = run_cli("train", "--data", path, "--out", tmp_path / "run", "--model", "transformer", "--hidden", "32",
                 "--steps", "10", "--curiosity-steps", "5", "--rollout-steps", "2")
    assert ok.returncode == 0, ok.stderr
    models = load_run(tmp_path / "run")
    assert isinstance(models.dynamics, TransformerDynamics) and models.meta["train"]["rollout_steps"] == 2
