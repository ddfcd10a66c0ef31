"""The dynamics and curiosity models (torch only; no I/O here).

The dynamics model is one of :data:`MODEL_KINDS` behind one face (:class:`Dynamics`), built by
:func:`make_dynamics` from the kind its config names: ``mlp``, the paper's baseline over the flattened
object-centric state (:class:`DynamicsModel`), or ``transformer``, the paper's object-centric model
(Figure 2, :class:`mpcu.learn.transformer.TransformerDynamics`), which takes any number of objects.
The curiosity model is always the MLP over the flattened state: its input is a fixed ``N``. Internally a
scene's state is the *model state* ``[B, N, 15]``: ``pos(3) linvel(3) rot6d(6) angvel(3)``
(:func:`mpcu.state.rpy_to_rot6d`), world frame; a joint row keeps ``q`` and ``dq`` in the first
position and velocity slots. Inputs are made translation invariant by expressing the scene's
``translation_dims`` horizontal positions relative to row 0 (the tower scenes' ball): a flat floor
has no preferred place, so the model need not learn the same physics at every tower position.
Actions enter one control step at a time, ``[B, A]``, divided by the scene's action scale.
"""

from __future__ import annotations

import dataclasses
from typing import TYPE_CHECKING, Any, ClassVar

import torch
from torch import nn

from mpcu.learn.kinematics import contact_feature_count, contact_features
from mpcu.learn.model_config import MODEL_FEATURES, ModelConfig
from mpcu.state import ANGVEL, LINVEL, POS, RPY, rpy_to_rot6d

if TYPE_CHECKING:
    from mpcu.envs.base import Env

M_POS = slice(0, 3)
M_ROT = slice(6, 12)


def to_model_state(states: torch.Tensor) -> torch.Tensor:
    """Object states ``[..., N, 13]`` (:mod:`mpcu.state`) to model states ``[..., N, 15]``."""
    return torch.cat(
        [states[..., POS], states[..., LINVEL], rpy_to_rot6d(states[..., RPY]), states[..., ANGVEL]], dim=-1
    )


def relative_inputs(model_state: torch.Tensor, horizontal_dims: int) -> torch.Tensor:
    """Flattened inputs ``[B, N * 15]``: the first ``horizontal_dims`` positions relative to row 0."""
    if horizontal_dims == 0:
        return model_state.flatten(start_dim=-2)
    ref = model_state[..., :1, :horizontal_dims]
    rel = torch.cat([model_state[..., :horizontal_dims] - ref, model_state[..., horizontal_dims:]], dim=-1)
    return rel.flatten(start_dim=-2)


def pose_error(pred: torch.Tensor, true: torch.Tensor, *, length_scale: float | torch.Tensor) -> torch.Tensor:
    """The paper's L2 pose error per object, ``[..., N]``.

    Position error is measured in units of ``length_scale`` (each row's size: ``[N]``, or one
    number) so it adds to the rotation error (Euclidean distance of the 6-D rotation features,
    ~ the angle in radians). A joint row's size is 1 rad: its error is the angle error.
    """
    if isinstance(length_scale, torch.Tensor):
        length_scale = length_scale.to(pred)[:, None]
    dpos = (pred[..., M_POS] - true[..., M_POS]) / length_scale
    drot = pred[..., M_ROT] - true[..., M_ROT]
    return torch.sqrt((dpos**2).sum(-1) + (drot**2).sum(-1) + 1e-12)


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


class Dynamics(nn.Module):
    """What every dynamics model is: the one face planners, objectives, errors and training use.

    A model predicts the *normalised* change of every object's state over one control step
    (:meth:`forward`, a residual), so an object at rest stays at rest and free motion is a small
    correction to learn; :meth:`integrate` turns that into the next state.
    """

    kind: ClassVar[str]
    config: ModelConfig
    action_scale: torch.Tensor

    def forward(self, model_state: torch.Tensor, action: torch.Tensor) -> torch.Tensor:
        """Normalised predicted change ``[B, N * 15]`` for states ``[B, N, 15]``, actions ``[B, A]``."""
        raise NotImplementedError

    def normalised_delta(self, model_state: torch.Tensor, next_state: torch.Tensor) -> torch.Tensor:
        """The change ``[B, N * 15]`` from ``model_state`` to ``next_state`` (``[B, N, 15]``), in forward's units."""
        raise NotImplementedError

    def integrate(self, model_state: torch.Tensor, delta: torch.Tensor) -> torch.Tensor:
        """The state ``[B, N, 15]`` after the normalised change ``delta [B, N * 15]``."""
        raise NotImplementedError

    def fit_normalisers(self, model_state: torch.Tensor, next_state: torch.Tensor) -> None:
        """Fit the fixed input and output normalisation once, on training transitions ``[M, N, 15]`` each."""
        raise NotImplementedError

    def bind_rows(self, categories: tuple[int, ...], length_scales: tuple[float, ...]) -> Dynamics:
        """The same model, sharing its weights, for a scene whose ``N`` rows have these categories and units.

        Raises:
            ValueError: the model cannot take other rows (a flattened input).
        """
        check_fixed_rows(self.config.n_objects, len(categories), f"the {self.kind.upper()}",
                         advice=": use --model transformer")
        return self

    def step(self, model_state: torch.Tensor, action: torch.Tensor) -> torch.Tensor:
        """Next model state ``[B, N, 15]``."""
        return self.integrate(model_state, self(model_state, action))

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


class DynamicsModel(Dynamics):
    """The paper's MLP baseline: one network over the flattened state of a fixed ``N`` objects."""

    kind = "mlp"

    def __init__(self, config: ModelConfig) -> None:
        super().__init__()
        self.config = config
        n_state = config.n_objects * MODEL_FEATURES
        self.inputs = Normaliser(n_state)
        self.deltas = Normaliser(n_state)
        self.net = _mlp(n_state + config.action_dim, n_state, config.hidden, config.layers)
        self.register_buffer("action_scale", torch.tensor(config.action_scale, dtype=torch.float32))

    def forward(self, model_state: torch.Tensor, action: torch.Tensor) -> torch.Tensor:
        """Normalised predicted change ``[B, N * 15]`` for states ``[B, N, 15]``, actions ``[B, A]``.

        Raises:
            ValueError: ``N`` is not the ``n_objects`` the model was built for.
        """
        check_fixed_rows(self.config.n_objects, model_state.shape[-2], "the MLP", advice=": use --model transformer")
        x = self.inputs(relative_inputs(model_state, self.config.translation_dims))
        return self.net(torch.cat([x, action / self.action_scale], dim=-1))  # type: ignore[no-any-return]

    def normalised_delta(self, model_state: torch.Tensor, next_state: torch.Tensor) -> torch.Tensor:
        delta: torch.Tensor = self.deltas((next_state - model_state).flatten(start_dim=-2))
        return delta

    def integrate(self, model_state: torch.Tensor, delta: torch.Tensor) -> torch.Tensor:
        return model_state + self.deltas.inverse(delta).reshape(model_state.shape)

    def fit_normalisers(self, model_state: torch.Tensor, next_state: torch.Tensor) -> None:
        self.inputs.fit(relative_inputs(model_state, self.config.translation_dims))
        self.deltas.fit((next_state - model_state).flatten(1))


def check_fixed_rows(expected: int, got: int, what: str, *, advice: str = "") -> None:
    """Raise the one-line ``ValueError`` of a flattened-input network given another number of objects."""
    if got != expected:
        raise ValueError(f"{what}'s input is a fixed {expected}-object vector; it cannot take {got} objects{advice}")


class CuriosityModel(nn.Module):
    """Predicts ``log`` of the dynamics model's mean pose error over one action step's window.

    Input: the model state ``[B, N, 15]`` where action step ``k`` begins and that step's action
    ``[B, A]``; the target is the dynamics model's mean one-step pose error over the control steps
    the action step covers (the last one: until the scenario ends; so for a one-step action, the
    tower's push, it is the whole scenario). The log compresses the error's range (toppling towers
    err by orders of magnitude more than a rolling ball), which keeps the regression and its
    gradients well scaled.
    """

    def __init__(self, config: ModelConfig) -> None:
        super().__init__()
        self.config = config
        n_in = config.n_objects * MODEL_FEATURES
        if config.curiosity_kinematics:
            n_in += contact_feature_count(config.curiosity_kinematics, config.n_objects)
        self.inputs = Normaliser(n_in)
        self.target = Normaliser(1)
        self.net = _mlp(n_in + config.action_dim, 1, config.curiosity_hidden, config.curiosity_layers)
        self.register_buffer("action_scale", torch.tensor(config.action_scale, dtype=torch.float32))

    action_scale: torch.Tensor

    def features(self, model_state: torch.Tensor) -> torch.Tensor:
        """``[B, F]`` what it sees of a state ``[B, N, 15]`` before normalising: the flattened state, and with
        :attr:`ModelConfig.curiosity_kinematics` an arm's contact features
        (:func:`mpcu.learn.kinematics.contact_features`)."""
        check_fixed_rows(self.config.n_objects, model_state.shape[-2], "the curiosity model")
        x = relative_inputs(model_state, self.config.translation_dims)
        if not self.config.curiosity_kinematics:
            return x
        return torch.cat([x, contact_features(self.config.curiosity_kinematics, model_state)], dim=-1)

    def forward(self, model_state: torch.Tensor, action: torch.Tensor) -> torch.Tensor:
        """Normalised prediction ``[B]``."""
        x = self.inputs(self.features(model_state))
        return self.net(torch.cat([x, action / self.action_scale], dim=-1)).squeeze(-1)  # type: ignore[no-any-return]

    def log_loss(self, model_state: torch.Tensor, action: torch.Tensor) -> torch.Tensor:
        """Predicted ``log(mean pose error)`` ``[B]``: the curiosity value MPCu ascends."""
        return self.target.inverse(self(model_state, action).unsqueeze(-1)).squeeze(-1)


def row_scales(config: ModelConfig) -> torch.Tensor:
    """``[N]`` the rows' pose-error length units as a tensor."""
    return torch.tensor(config.length_scales, dtype=torch.float32)


@dataclasses.dataclass(frozen=True, kw_only=True)
class TrainedModels:
    """A trained pair, as a checkpoint holds it."""

    dynamics: Dynamics
    curiosity: CuriosityModel
    env: str
    """The scene the models were trained on."""
    meta: dict[str, Any]
    """Provenance: dataset meta, train config, summary figures."""

    @property
    def config(self) -> ModelConfig:
        return self.dynamics.config


def make_dynamics(config: ModelConfig) -> Dynamics:
    """A fresh dynamics model of the architecture ``config.kind`` names (:data:`MODEL_KINDS`)."""
    from mpcu.learn.transformer import TransformerDynamics  # it builds on this module's pieces

    kinds: dict[str, type[Dynamics]] = {"mlp": DynamicsModel, "transformer": TransformerDynamics}
    return kinds[config.kind](config)


def adapt_to_scene(models: TrainedModels, env: Env) -> TrainedModels:
    """``models`` ready to predict scene ``env``: themselves on the scene they were trained on or on another with
    the very same rows (``tower2d-lift`` and ``tower2d``), or a transformer bound to another scene's rows (a tower of
    another height) that shares its weights.

    Another scene is accepted when its action space and translation invariance are the trained scene's, and, for an
    MLP, its rows are the trained scene's (names, kinds, categories, sizes, in order: the MLP tells rows apart by
    their place), for a transformer, every row of ``env`` has an encoder; a transformer's curiosity model (an MLP)
    still takes only the trained ``N``.

    Raises:
        ValueError: one line saying why the models cannot predict ``env``.
    """
    config = models.dynamics.config
    if models.env == env.name and env.n_objects == config.n_objects:
        return models
    if config.kind == "mlp":
        check_fixed_rows(config.n_objects, env.n_objects, "the MLP", advice=": use --model transformer")
    why = f"model was trained on {models.env}, not {env.name}"
    space = env.action_space
    recorded = models.meta.get("dataset", {}).get("action_space")
    if (recorded is not None and recorded != space.describe()) or config.action_dim != space.dim or \
            tuple(config.action_scale) != tuple(float(v) for v in space.scale):
        raise ValueError(f"{why}: their action spaces differ")
    if config.translation_dims != env.translation_dims:
        raise ValueError(f"{why}: their translation invariance differs")
    if config.kind == "mlp":
        from mpcu.envs import SCENE_NAMES, make_env  # the trained scene's own rows (the scenes do not import models)

        if models.env not in SCENE_NAMES or make_env(models.env).rows != env.rows:
            raise ValueError(f"{why}: their rows differ (the MLP takes only its own scene's rows: use --model "
                             "transformer)")
        return models
    unknown = sorted(set(env.categories) - set(config.categories))
    if unknown:
        raise ValueError(f"{why}: it has no encoder for categories {unknown}")
    dynamics = models.dynamics.bind_rows(env.categories, tuple(r.size for r in env.rows))
    return dataclasses.replace(models, dynamics=dynamics)
