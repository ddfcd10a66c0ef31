"""The dynamics and curiosity models (torch only; no I/O here).

Both are the paper's MLP baseline over the flattened object-centric state. Internally a
scene's state is the *model state* ``[B, N, 15]``: ``pos(3) linvel(3) rot6d(6) angvel(3)``
(:func:`mpcu.state.rpy_to_rot6d`), world frame. Inputs are made translation invariant by
expressing horizontal positions relative to the first object (the ball): a flat floor has no
preferred place, so the model need not learn the same physics at every tower position.
"""

from __future__ import annotations

import dataclasses
from typing import Any

import torch
from torch import nn

from mpcu.state import ANGVEL, LINVEL, POS, RPY, rpy_to_rot6d

MODEL_FEATURES = 15
M_POS = slice(0, 3)
M_ROT = slice(6, 12)


def to_model_state(states: torch.Tensor) -> torch.Tensor:
    """Object states ``[..., N, 13]`` (:mod:`mpcu.state`) to model states ``[..., N, 15]``."""
    return torch.cat(
        [states[..., POS], states[..., LINVEL], rpy_to_rot6d(states[..., RPY]), states[..., ANGVEL]], dim=-1
    )


def relative_inputs(model_state: torch.Tensor, horizontal_dims: int) -> torch.Tensor:
    """Flattened inputs ``[B, N * 15]``: horizontal positions relative to object 0."""
    ref = model_state[..., :1, :horizontal_dims]
    rel = torch.cat([model_state[..., :horizontal_dims] - ref, model_state[..., horizontal_dims:]], dim=-1)
    return rel.flatten(start_dim=-2)


def pose_error(pred: torch.Tensor, true: torch.Tensor, *, length_scale: float) -> torch.Tensor:
    """The paper's L2 pose error per object, ``[..., N]``.

    Position error is measured in units of ``length_scale`` (the box edge) so it adds to the
    rotation error (Euclidean distance of the 6-D rotation features, ~ the angle in radians).
    """
    dpos = (pred[..., M_POS] - true[..., M_POS]) / length_scale
    drot = pred[..., M_ROT] - true[..., M_ROT]
    return torch.sqrt((dpos**2).sum(-1) + (drot**2).sum(-1) + 1e-12)


@dataclasses.dataclass(frozen=True, kw_only=True)
class ModelConfig:
    """Sizes of both networks; stored with every checkpoint."""

    n_objects: int = 4
    """Objects per scene."""
    action_dim: int = 2
    """Action dimensions (force components)."""
    horizontal_dims: int = 1
    """Horizontal position coordinates made relative (1 in 2-D scenes, 2 in 3-D)."""
    max_force: float = 30.0
    """Actions are divided by this before entering a network."""
    length_scale: float = 0.1
    """Length unit of the pose error (the box edge), metres."""
    hidden: int = 256
    """Width of every hidden layer."""
    layers: int = 3
    """Hidden layers of the dynamics model."""
    curiosity_hidden: int = 128
    """Width of the curiosity model's hidden layers."""
    curiosity_layers: int = 3
    """Hidden layers of the curiosity model."""


def _mlp(n_in: int, n_out: int, hidden: int, layers: int) -> nn.Sequential:
    mods: list[nn.Module] = []
    width = n_in
    for _ in range(layers):
        # SiLU, not ReLU: the planners differentiate through these nets, and smooth
        # activations give gradients that change continuously with the action.
        mods += [nn.Linear(width, hidden), nn.SiLU()]
        width = hidden
    mods.append(nn.Linear(width, n_out))
    return nn.Sequential(*mods)


class Normaliser(nn.Module):
    """Fixed per-feature affine normalisation, fitted once on training data."""

    mean: torch.Tensor
    std: torch.Tensor

    def __init__(self, size: int) -> None:
        super().__init__()
        self.register_buffer("mean", torch.zeros(size))
        self.register_buffer("std", torch.ones(size))

    def fit(self, x: torch.Tensor) -> None:
        flat = x.reshape(-1, x.shape[-1]).double()
        self.mean.copy_(flat.mean(0).float())
        # Constant features (y in a planar scene) keep unit scale instead of dividing by ~0.
        std = flat.std(0).float()
        self.std.copy_(torch.where(std > 1e-6, std, torch.ones_like(std)))

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return (x - self.mean) / self.std

    def inverse(self, y: torch.Tensor) -> torch.Tensor:
        return y * self.std + self.mean


class DynamicsModel(nn.Module):
    """Predicts the model state one control step ahead from (model state, action).

    The network outputs the normalised change of every object's state (a residual), so an
    object at rest stays at rest and free motion is a small correction to learn.
    """

    def __init__(self, config: ModelConfig) -> None:
        super().__init__()
        self.config = config
        n_state = config.n_objects * MODEL_FEATURES
        self.inputs = Normaliser(n_state)
        self.deltas = Normaliser(n_state)
        self.net = _mlp(n_state + config.action_dim, n_state, config.hidden, config.layers)

    def forward(self, model_state: torch.Tensor, action: torch.Tensor) -> torch.Tensor:
        """Normalised predicted change ``[B, N * 15]`` for states ``[B, N, 15]``, actions ``[B, A]``."""
        x = self.inputs(relative_inputs(model_state, self.config.horizontal_dims))
        return self.net(torch.cat([x, action / self.config.max_force], dim=-1))  # type: ignore[no-any-return]

    def step(self, model_state: torch.Tensor, action: torch.Tensor) -> torch.Tensor:
        """Next model state ``[B, N, 15]``."""
        delta = self.deltas.inverse(self(model_state, action))
        return model_state + delta.reshape(model_state.shape)

    def rollout(self, model_state: torch.Tensor, actions: torch.Tensor) -> torch.Tensor:
        """Multi-step prediction by feeding predictions back.

        Args:
            model_state: ``[B, N, 15]`` at t = 0.
            actions: ``[B, T, A]``, the action at each control step.

        Returns:
            ``[B, T + 1, N, 15]`` predicted states, t = 0 first.
        """
        out = [model_state]
        for t in range(actions.shape[1]):
            out.append(self.step(out[-1], actions[:, t]))
        return torch.stack(out, dim=1)


class CuriosityModel(nn.Module):
    """Predicts ``log`` of the dynamics model's mean pose error over a scenario.

    Input: the scenario's initial model state ``[B, N, 15]`` and its force ``[B, A]``.
    The log compresses the error's range (toppling towers err by orders of magnitude more
    than a rolling ball), which keeps the regression and its gradients well scaled.
    """

    def __init__(self, config: ModelConfig) -> None:
        super().__init__()
        self.config = config
        n_state = config.n_objects * MODEL_FEATURES
        self.inputs = Normaliser(n_state)
        self.target = Normaliser(1)
        self.net = _mlp(n_state + config.action_dim, 1, config.curiosity_hidden, config.curiosity_layers)

    def forward(self, model_state: torch.Tensor, action: torch.Tensor) -> torch.Tensor:
        """Normalised prediction ``[B]``."""
        x = self.inputs(relative_inputs(model_state, self.config.horizontal_dims))
        return self.net(torch.cat([x, action / self.config.max_force], dim=-1)).squeeze(-1)  # type: ignore[no-any-return]

    def log_loss(self, model_state: torch.Tensor, action: torch.Tensor) -> torch.Tensor:
        """Predicted ``log(mean pose error)`` ``[B]``: the curiosity value MPCu ascends."""
        return self.target.inverse(self(model_state, action).unsqueeze(-1)).squeeze(-1)


@dataclasses.dataclass(frozen=True, kw_only=True)
class TrainedModels:
    """A trained pair, as a checkpoint holds it."""

    dynamics: DynamicsModel
    curiosity: CuriosityModel
    env: str
    """The scene the models were trained on."""
    meta: dict[str, Any]
    """Provenance: dataset meta, train config, summary figures."""

    @property
    def config(self) -> ModelConfig:
        return self.dynamics.config
