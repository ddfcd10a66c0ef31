"""The transformer's sigmoid attention (``ModelConfig.attention``), neighbour radius (``ModelConfig.neighbour_radius``),
integrated positions (``ModelConfig.kinematic_dt``), weight-tied passes (``ModelConfig.passes``), the action for the
actuated rows only (``ModelConfig.action_categories``) and noise injection (``TrainConfig.input_noise``)."""

from __future__ import annotations

import dataclasses
import json
from pathlib import Path
from typing import Any

import numpy as np
import pytest
import torch

from mpcu.envs import make_env
from mpcu.learn.attention import SIGMOID_BIAS, neighbour_envelope
from mpcu.learn.model_config import ModelConfig
from mpcu.learn.models import adapt_to_scene, make_dynamics, to_model_state
from mpcu.learn.train import TrainConfig, TrainResult, model_config_for, train
from mpcu.learn.transformer import TransformerDynamics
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
        dataclasses.replace(model_config_for(make_env("tower2d"), TrainConfig(hidden=32, layers=1,
                                                                         model="transformer")),
                            attention="relu")
    # The MLP has no attention: its config keeps the default whatever the train config says.
    mlp = TrainConfig(hidden=32, layers=1, attention="sigmoid")
    assert model_config_for(make_env("tower2d"), mlp).attention == "softmax"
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
    bad = run_cli("train", "--data", path, "--out", tmp_path / "bad", "--layers", "0")
    assert bad.returncode == 2 and "--layers" in bad.stderr and len(bad.stderr.strip().splitlines()) == 1
    bad = run_cli("train", "--data", path, "--out", tmp_path / "bad", "--neighbour-radius", "-2")
    assert bad.returncode != 0 and "neighbour_radius" in bad.stderr and len(bad.stderr.strip().splitlines()) == 1
    assert not (tmp_path / "bad").exists()
    ok = run_cli("train", "--data", path, "--out", tmp_path / "run", "--model", "transformer", "--hidden", "32",
                 "--steps", "10", "--curiosity-steps", "5", "--attention", "sigmoid", "--input-noise", "0.3",
                 "--neighbour-radius", "1.9", "--layers", "2", "--positions", "integrated")
    assert ok.returncode == 0, ok.stderr
    models = load_run(tmp_path / "run")
    assert models.config.layers == 2 and len(models.dynamics.blocks) == 2  # type: ignore[arg-type]
    assert models.config.attention == "sigmoid" and models.meta["train"]["input_noise"] == 0.3
    assert models.config.neighbour_radius == pytest.approx(0.19) and models.meta["train"]["neighbour_radius"] == 1.9
    assert models.config.kinematic_dt == make_env("tower2d").control_dt
    assert models.meta["train"]["positions"] == "integrated"


def test_neighbour_envelope_is_one_near_zero_far_and_looks_ahead() -> None:
    # Rows at x = 0, 0.1, 0.19 and 0.5 m (radius 0.2 m: flat to 0.15, zero from 0.2); row 3 moves at -8 m/s.
    state = torch.zeros(1, 4, 15)
    state[0, :, 0] = torch.tensor([0.0, 0.1, 0.19, 0.5])
    still = neighbour_envelope(state, 0.2, 0.0)[0]
    assert still[0, 1] == 1.0 and 0.0 < still[0, 2] < 0.1 and still[0, 3] == 0.0
    torch.testing.assert_close(still, still.T)
    assert (neighbour_envelope(state, 0.0, 0.05) == 1.0).all()  # radius 0: every pair
    state[0, 3, 3] = -8.0  # in 0.05 s it comes within 0.1 m of row 0... and passes row 1 and 2 on the way
    ahead = neighbour_envelope(state, 0.2, 0.05)[0]
    assert ahead[0, 3] == 1.0 and ahead[1, 3] == 1.0 and still[1, 3] == 0.0


@pytest.mark.parametrize("attention", ["softmax", "sigmoid"])
def test_an_object_beyond_the_radius_changes_no_other_prediction(attention: str) -> None:
    env = make_env("tower2d-boxes5")
    config = model_config_for(env, TrainConfig(hidden=32, layers=1, model="transformer", attention=attention,
                                               neighbour_radius=1.9))
    assert config.neighbour_radius == pytest.approx(0.19) and config.lookahead == env.control_dt
    torch.manual_seed(0)
    dynamics = make_dynamics(config)
    state, action = _tower_state(5, n=2)
    with torch.no_grad():
        dynamics.fit_normalisers(state, state + 0.01 * torch.randn_like(state))
        base = dynamics(state, action).view(2, 6, 15)
        moved = state.clone()
        moved[:, 5, 3:6] = torch.tensor([0.0, 0.0, 0.3])  # the top box: a new velocity, still out of reach
        out = dynamics(moved, action).view(2, 6, 15)
    # One block carries a change to the neighbours only (box 5 -> 4): the ball and boxes 1-3 never hear of it.
    torch.testing.assert_close(out[:, :4], base[:, :4], rtol=0, atol=0)
    assert not torch.allclose(out[:, 4], base[:, 4])
    everyone = make_dynamics(dataclasses.replace(config, neighbour_radius=0.0, lookahead=0.0))
    everyone.load_state_dict(dynamics.state_dict())
    with torch.no_grad():
        far = everyone(moved, action).view(2, 6, 15)
        assert not torch.allclose(far[:, 0], everyone(state, action).view(2, 6, 15)[:, 0])


def test_neighbour_radius_is_recorded_and_validated(data: Dataset, tmp_path: Path) -> None:
    result = train(data, dataclasses.replace(SIGMOID, steps=10, curiosity_steps=5, neighbour_radius=2.0))
    assert result.models.config.neighbour_radius == pytest.approx(0.2)
    save_run(tmp_path / "run", result.models, history=result.history, summary=result.summary)
    assert load_run(tmp_path / "run").config == result.models.config
    assert ModelConfig().neighbour_radius == 0.0  # checkpoints older than the field: every pair
    with pytest.raises(ValueError, match=r"^neighbour_radius must be >= 0 \(body sizes\), got -1"):
        TrainConfig(neighbour_radius=-1.0)
    with pytest.raises(ValueError, match=r"^lookahead must be >= 0 seconds, got nan"):
        ModelConfig(lookahead=float("nan"))


def test_integrated_positions_follow_the_velocities(data: Dataset) -> None:
    """The position change is the velocities' trapezoid plus the decoded residual, and on MuJoCo's own transitions
    that trapezoid already explains most of it (the residual is what contact does): the prior is in the state's
    units and the scene's control step, else the residual would be as large as the change."""
    env = make_env("tower2d")
    config = model_config_for(env, TrainConfig(hidden=32, layers=1, model="transformer", positions="integrated"))
    assert config.kinematic_dt == env.control_dt > 0
    dyn = make_dynamics(config)
    assert isinstance(dyn, TransformerDynamics)
    states = to_model_state(torch.from_numpy(np.asarray(data.states, dtype=np.float32)))
    before, after = states[:, :-1].reshape(-1, *states.shape[2:]), states[:, 1:].reshape(-1, *states.shape[2:])
    dyn.fit_normalisers(before, after)
    torch.testing.assert_close(dyn.integrate(before, dyn.normalised_delta(before, after)), after)
    moved = (after - before)[..., 0:3]
    residual = moved - 0.5 * env.control_dt * (before[..., 3:6] + after[..., 3:6])
    assert residual.norm(dim=-1).mean() < 0.2 * moved.norm(dim=-1).mean()
    # The residual is scaled by the whole position change's spread, so a position error weighs in the loss as it
    # does with learned positions (not 1/residual-spread times more).
    for k in range(len(dyn.category_ids)):
        rows = moved[:, dyn.row_slots == k].reshape(-1, 3).double()
        spread = torch.where(rows.std(0) > 1e-6, rows.std(0), torch.ones(3, dtype=torch.float64)).float()
        torch.testing.assert_close(dyn.deltas.std[k, 0:3], spread)
    with torch.no_grad():
        change = dyn.step(before[:8], torch.full((8, 2), 20.0)) - before[:8]
        decoded = dyn.deltas.inverse(dyn(before[:8], torch.full((8, 2), 20.0)).view(change.shape), dyn.row_slots)
    follow = 0.5 * env.control_dt * (2 * before[:8, :, 3:6] + change[..., 3:6])
    torch.testing.assert_close(change[..., 0:3], follow + decoded[..., 0:3])


def test_integrated_positions_are_recorded_and_validated(data: Dataset, tmp_path: Path) -> None:
    result = train(data, dataclasses.replace(SIGMOID, steps=10, curiosity_steps=5, positions="integrated"))
    assert result.models.config.kinematic_dt == make_env("tower2d").control_dt
    save_run(tmp_path / "run", result.models, history=result.history, summary=result.summary)
    assert load_run(tmp_path / "run").config == result.models.config
    assert ModelConfig().kinematic_dt == 0.0  # checkpoints older than the field: positions learned
    # The MLP learns its positions: its config keeps 0 whatever the train config says.
    mlp = TrainConfig(hidden=32, layers=1, positions="integrated")
    assert model_config_for(make_env("tower2d"), mlp).kinematic_dt == 0.0
    with pytest.raises(ValueError, match=r"^positions must be one of learned, integrated, got 'euler'$"):
        TrainConfig(positions="euler")
    with pytest.raises(ValueError, match=r"^kinematic_dt must be >= 0 seconds, got -0.1$"):
        ModelConfig(kinematic_dt=-0.1)


def test_the_height_cap_looks_ahead_along_a_falling_body(data: Dataset, tmp_path: Path) -> None:
    """Above the cap every height looks alike, unless the body falls far enough to pass under it within the
    lookahead: then its token sees the lowest height it reaches, so a low cap still shows the floor coming."""
    env = make_env("tower2d")
    config = model_config_for(env, TrainConfig(hidden=32, layers=1, model="transformer", height_cap=1.0,
                                               height_lookahead=1.0))
    assert config.height_cap == pytest.approx(0.1) and config.height_lookahead == env.control_dt
    now = make_dynamics(dataclasses.replace(config, height_lookahead=0.0))
    ahead = make_dynamics(config)
    assert isinstance(now, TransformerDynamics) and isinstance(ahead, TransformerDynamics)
    state, _ = _tower_state(3, n=1)
    state = state.repeat(3, 1, 1)
    state[:, 3, 2] = 0.5  # the top box, far above the 0.1 m cap...
    state[1, 3, 5] = -2.0  # ...falling: 0.1 m in one 0.05 s step, still above the cap
    state[2, 3, 5] = -9.0  # ...falling: 0.45 m in one step, to 0.05 m, under it
    for dyn in (now, ahead):
        assert torch.allclose(dyn._relative(state)[0, 3, 2], torch.tensor(0.1), atol=1e-3)
    torch.testing.assert_close(now._relative(state)[:, 3, 2], now._relative(state)[:1, 3, 2].expand(3))
    z = ahead._relative(state)[:, 3, 2]
    assert abs(float(z[1]) - 0.1) < 1e-3 and abs(float(z[2]) - 0.05) < 1e-3
    # Rising bodies look no lower; the MLP has no cap; both are recorded and validated.
    state[1, 3, 5] = 9.0
    assert abs(float(ahead._relative(state)[1, 3, 2]) - 0.1) < 1e-3
    mlp = TrainConfig(hidden=32, layers=1, height_cap=1.0, height_lookahead=1.0)
    assert model_config_for(env, mlp).height_lookahead == 0.0
    result = train(data, dataclasses.replace(SIGMOID, steps=10, curiosity_steps=5, height_cap=1.0,
                                             height_lookahead=1.0))
    assert result.models.config.height_cap == pytest.approx(0.1)
    assert result.models.config.height_lookahead == env.control_dt
    save_run(tmp_path / "run", result.models, history=result.history, summary=result.summary)
    assert load_run(tmp_path / "run").config == result.models.config
    assert ModelConfig().height_lookahead == 0.0  # checkpoints older than the field: the height now
    with pytest.raises(ValueError, match=r"^height_cap must be >= 0 \(body sizes\), got -1"):
        TrainConfig(height_cap=-1.0)
    with pytest.raises(ValueError, match=r"^height_lookahead must be in \[0, 10\] control steps, got 11"):
        TrainConfig(height_lookahead=11.0)
    with pytest.raises(ValueError, match=r"^height_lookahead must be >= 0 seconds, got -1"):
        ModelConfig(height_lookahead=-1.0)


def test_asinh_inputs_are_recorded_and_validated(data: Dataset, tmp_path: Path) -> None:
    """``--inputs asinh``: the encoders see ``asinh`` of the normalised token and relation features (nearly linear
    within a spread, logarithmic beyond); the MLP keeps linear inputs whatever the train config says."""
    env = make_env("tower2d")
    config = model_config_for(env, TrainConfig(hidden=32, layers=1, model="transformer", inputs="asinh"))
    assert config.input_scale == "asinh"
    assert model_config_for(env, TrainConfig(hidden=32, layers=1, inputs="asinh")).input_scale == "linear"
    x = torch.tensor([0.0, 0.1, 30.0])
    squash = make_dynamics(config)
    assert isinstance(squash, TransformerDynamics)
    torch.testing.assert_close(squash._scale(x), torch.asinh(x))
    linear = make_dynamics(dataclasses.replace(config, input_scale="linear"))
    assert isinstance(linear, TransformerDynamics)
    torch.testing.assert_close(linear._scale(x), x)
    linear.load_state_dict(squash.state_dict())
    state, action = _tower_state(3)
    state[:, 3, 5] = -2.5  # the top box falling fast: far out in its normalised vertical velocity
    with torch.no_grad():
        assert not torch.allclose(squash(state, action), linear(state, action))
    result = train(data, dataclasses.replace(SIGMOID, steps=10, curiosity_steps=5, inputs="asinh"))
    assert result.models.config.input_scale == "asinh"
    save_run(tmp_path / "run", result.models, history=result.history, summary=result.summary)
    assert load_run(tmp_path / "run").config == result.models.config
    assert ModelConfig().input_scale == "linear"  # checkpoints older than the field
    with pytest.raises(ValueError, match=r"^inputs must be one of linear, asinh, got 'log'$"):
        TrainConfig(inputs="log")
    with pytest.raises(ValueError, match=r"^input_scale must be one of linear, asinh, got 'log'$"):
        ModelConfig(input_scale="log")


def test_passes_apply_the_same_blocks_again(data: Dataset, tmp_path: Path) -> None:
    """``passes``: the blocks run that many times in turn with the same weights, so a model of two passes has a
    one-pass model's parameters and differs from it only in how often they are applied."""
    env = make_env("tower2d")
    config = model_config_for(env, TrainConfig(hidden=32, layers=1, model="transformer", passes=3))
    assert config.passes == 3
    assert model_config_for(env, TrainConfig(hidden=32, layers=1, passes=3)).passes == 1  # the MLP has no blocks
    torch.manual_seed(0)
    three = make_dynamics(config)
    once = make_dynamics(dataclasses.replace(config, passes=1))
    once.load_state_dict(three.state_dict())  # the very same keys: no weight is added per pass
    assert isinstance(three, TransformerDynamics) and isinstance(once, TransformerDynamics)
    state, action = _tower_state(3)
    with torch.no_grad():
        x = once.inputs(once._relative(state), once.row_slots)
        scaled = (action / once.action_scale).unsqueeze(1).expand(len(state), 4, 2)
        tokens = once._per_category(once.encoders, torch.cat([x, scaled], dim=-1))
        features = once._relation_features(state)
        relations = once.relation_encoder(once.relations(features))
        envelope = neighbour_envelope(state, 0.0, 0.0)
        for _ in range(3):  # by hand: the one block, three times
            tokens = once.blocks[0](tokens, relations, features[..., 6], envelope)
        by_hand = once._per_category(once.decoders, once.norm_out(tokens)).flatten(start_dim=-2)
        torch.testing.assert_close(three(state, action), by_hand)
        assert not torch.allclose(once(state, action), by_hand)
    result = train(data, dataclasses.replace(SIGMOID, steps=10, curiosity_steps=5, passes=2))
    save_run(tmp_path / "run", result.models, history=result.history, summary=result.summary)
    loaded = load_run(tmp_path / "run")
    assert loaded.config.passes == 2 and loaded.meta["train"]["passes"] == 2
    assert ModelConfig().passes == 1  # checkpoints older than the field: each block once
    with pytest.raises(ValueError, match=r"^passes must be in \[1, 8\], got 0$"):
        TrainConfig(passes=0)
    with pytest.raises(ValueError, match=r"^passes must be in \[1, 8\], got 9$"):
        ModelConfig(passes=9)
    bad = run_cli("train", "--data", "x.npz", "--out", tmp_path / "bad", "--passes", "0")
    assert bad.returncode == 2 and "--passes" in bad.stderr and len(bad.stderr.strip().splitlines()) == 1


def test_only_the_actuated_rows_tokens_see_the_action(data: Dataset, tmp_path: Path) -> None:
    """``action_to="actuated"``: the action enters only the tokens of the rows it acts on (the towers' ball, an arm's
    joints: ``Env.actuated``); the boxes' encoders see zeros in its place, on three boxes and, re-bound, on five."""
    from mpcu.state import Category

    tower = make_env("tower2d")
    config = model_config_for(tower, TrainConfig(hidden=32, layers=1, model="transformer", action_to="actuated"))
    assert tower.actuated == (0,) and config.action_categories == (int(Category.BALL),)
    arm = make_env("arm2d")
    assert model_config_for(arm, TrainConfig(hidden=32, layers=1, model="transformer", action_to="actuated")
                            ).action_categories == (int(Category.JOINT),)
    assert model_config_for(tower, TrainConfig(hidden=32, layers=1, action_to="actuated")).action_categories == ()
    assert model_config_for(tower, TrainConfig(hidden=32, layers=1, model="transformer")).action_categories == ()
    result = train(data, dataclasses.replace(SIGMOID, steps=10, curiosity_steps=5, action_to="actuated"))
    save_run(tmp_path / "run", result.models, history=result.history, summary=result.summary)
    loaded = load_run(tmp_path / "run")
    assert loaded.config.action_categories == (int(Category.BALL),) and loaded.meta["train"]["action_to"] == "actuated"
    seen: dict[str, torch.Tensor] = {}  # what each category's encoder was given

    def keep(name: str) -> Any:
        return lambda _module, args, _out: seen.__setitem__(name, args[0])

    for boxes in (3, 5):
        models = adapt_to_scene(loaded, make_env("tower2d" if boxes == 3 else f"tower2d-boxes{boxes}"))
        dyn = models.dynamics
        assert isinstance(dyn, TransformerDynamics)
        hooks = [net.register_forward_hook(keep(k)) for k, net in zip(("ball", "box"), dyn.encoders, strict=True)]
        state, action = _tower_state(boxes)
        with torch.no_grad():
            out = dyn(state, action)
        for hook in hooks:
            hook.remove()
        assert seen["ball"].shape[1] == 1 and seen["box"].shape[1] == boxes and torch.isfinite(out).all()
        torch.testing.assert_close(seen["ball"][:, 0, -2:], action / dyn.action_scale)
        assert not seen["box"][..., -2:].any()  # every box's action inputs are zeros
        with torch.no_grad():  # ...yet the push still reaches the boxes, through the ball's token
            assert not torch.allclose(dyn(state, action * 0)[:, 15:], out[:, 15:])
    assert ModelConfig().action_categories == ()  # checkpoints older than the field: every token sees the action
    with pytest.raises(ValueError, match=r"^action_to must be one of all, actuated, got 'ball'$"):
        TrainConfig(action_to="ball")
    bad = run_cli("train", "--data", "x.npz", "--out", tmp_path / "bad", "--action-to", "ball")
    assert bad.returncode == 2 and "--action-to" in bad.stderr and len(bad.stderr.strip().splitlines()) == 1
