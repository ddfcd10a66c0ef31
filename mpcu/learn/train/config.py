"""What a training run is asked to do and what it hands back: :class:`TrainConfig` (and the lab's
:class:`TrainJobConfig`), the checkpoint :class:`TrainState`, :class:`TrainResult`, and the models' sizes for a
scene (:func:`model_config_for`)."""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Callable
from typing import TYPE_CHECKING, Any, ClassVar

from mpcu.checks import LR_LIMIT, check_choices, check_seed
from mpcu.envs import check_env_name
from mpcu.envs.arm import ArmEnv
from mpcu.envs.base import Env
from mpcu.learn.model_config import (
    ACTION_TO,
    ATTENTIONS,
    CURIOSITY_INPUTS,
    CURIOSITY_TARGETS,
    INPUT_SCALES,
    JOINT_PLACES,
    MASS_FEATURES,
    MASSES,
    MAX_PASSES,
    MODEL_KINDS,
    POSITIONS,
    VELOCITIES,
    ModelConfig,
)

if TYPE_CHECKING:  # only the results' types: a config (the CLI's help, a lab job's validation) needs no torch
    import torch

    from mpcu.learn.models import TrainedModels
    from mpcu.learn.targets import HeldoutPairs

HEIGHT_CAP_SIZES = 1.5
"""The transformer's height cap (:attr:`ModelConfig.height_cap`) in sizes of the scene's largest body: the floor
(``z = 0`` in every scene) touches a body, or is reached in one control step, only below about that."""


@dataclasses.dataclass(frozen=True, kw_only=True)
class TrainConfig:
    """What ``mpcu train`` does; the defaults are the shipped ``default`` preset."""

    CHOICES: ClassVar[dict[str, tuple[str, ...]]] = {
        "model": MODEL_KINDS, "curiosity_target": CURIOSITY_TARGETS, "curiosity_inputs": CURIOSITY_INPUTS,
        "action_to": ACTION_TO, "attention": ATTENTIONS, "inputs": INPUT_SCALES, "positions": POSITIONS,
        "velocities": VELOCITIES, "masses": MASSES, "joint_places": JOINT_PLACES}
    """Each text field's allowed values (checked on construction; the lab's schemas list them as ``enum``)."""

    steps: int = 12000
    """Optimiser steps of the dynamics model."""
    curiosity_steps: int = 6000
    """Optimiser steps of the curiosity model."""
    batch_size: int = 1024
    """Transitions (dynamics) or scenarios (curiosity) per step."""
    lr: float = 2e-3
    """Peak learning rate of Adam; cosine decay to 5% of it."""
    ema: float = 0.0
    """When above 0, the dynamics model kept is the exponential moving average of its weights over the steps, this
    the decay per step (0.999: about the last thousand steps; Polyak averaging), and its held-out errors are the
    ones reported; 0: the last step's weights."""
    weight_decay: float = 0.0
    """Decoupled weight decay of the dynamics model's optimiser (AdamW, Loshchilov and Hutter 2019: each step shrinks
    every weight by ``lr * weight_decay`` of itself); 0: plain Adam."""
    holdout: float = 0.1
    """Fraction of scenarios held out from both models, for evaluation and calibration."""
    curiosity_fraction: float = 0.2
    """Fraction of scenarios kept from the dynamics model, on whose errors the curiosity model trains."""
    curiosity_target: str = "one-step"
    """What the curiosity model predicts of the dynamics model's error in each action step's window
    (:data:`mpcu.learn.model_config.CURIOSITY_TARGETS`): its ``one-step`` error from MuJoCo's states, or its
    ``rollout`` error along its own open-loop prediction
    (:attr:`mpcu.learn.model_config.ModelConfig.curiosity_target`)."""
    curiosity_inputs: str = "state"
    """What the curiosity model sees besides the action (:data:`mpcu.learn.model_config.CURIOSITY_INPUTS`): the
    ``state``, or on an arm that and its ``kinematics``' contact features, where each link is from each object
    (:attr:`mpcu.learn.model_config.ModelConfig.curiosity_kinematics`)."""
    seed: int = 0
    """Seed of the split, initialisation and batches."""
    hidden: int = 256
    """Hidden width of the dynamics model (the transformer's token width: 64-128 is plenty)."""
    layers: int = 3
    """Hidden layers of the dynamics model (the transformer's attention blocks: 2-3)."""
    action_to: str = "all"
    """Which of the transformer's tokens see the action (:data:`mpcu.learn.model_config.ACTION_TO`): ``all``, or
    ``actuated``, only those of the rows the action acts on (``Env.actuated``: the ball, the joints;
    :attr:`mpcu.learn.model_config.ModelConfig.action_categories`). The MLP sees it whole."""
    passes: int = 1
    """How many times the transformer applies its attention blocks, sharing their weights
    (:attr:`mpcu.learn.model_config.ModelConfig.passes`); the MLP has none."""
    eval_every: int = 500
    """Steps between held-out evaluations."""
    model: str = "mlp"
    """The dynamics architecture: ``mlp`` (flattened state, a fixed ``N``) or ``transformer`` (tokens, any ``N``)."""
    rollout_steps: int = 1
    """Control steps of each training window: 1 learns single steps; ``k > 1`` learns ``k``-step open-loop
    rollouts from true states (each step's target: the change back to the true state; ``batch_size // k``
    windows per step, so each step still sees ``batch_size`` transitions)."""
    attention: str = "softmax"
    """The transformer's attention over the other objects, ``softmax`` or ``sigmoid``
    (:attr:`mpcu.learn.model_config.ModelConfig.attention`); the MLP has none."""
    joint_places: str = "angles"
    """Where the transformer places an arm's joint tokens in their relations (:data:`JOINT_PLACES`): at their
    ``angles`` (the row's own features), or at the middle of their ``links``
    (:attr:`mpcu.learn.model_config.ModelConfig.joint_kinematics`); an arm's option only, none of the MLP's."""
    neighbour_radius: float = 0.0
    """The transformer's interaction radius in sizes of the scene's largest body (1.9: a stacked box's neighbours
    are the boxes on and under it, not the ones beyond), at one control step's lookahead
    (:attr:`mpcu.learn.model_config.ModelConfig.neighbour_radius`); 0: every pair interacts. The MLP has none."""
    height_cap: float = HEIGHT_CAP_SIZES
    """The transformer's height cap in sizes of the scene's largest body
    (:attr:`mpcu.learn.model_config.ModelConfig.height_cap`): its tokens see any height above it as it, so the
    floor acts only on what is near it; 0: no cap. The MLP has none."""
    height_lookahead: float = 0.0
    """Control steps over which the capped height looks ahead along the row's downward velocity
    (:attr:`mpcu.learn.model_config.ModelConfig.height_lookahead`), so a low cap still shows a falling box the floor it
    reaches within the step; 0: the height now."""
    positions: str = "learned"
    """How the transformer predicts a position change (:data:`mpcu.learn.model_config.POSITIONS`): ``learned`` as every
    other feature's, or ``integrated``, the trapezoid of the velocity and the predicted next velocity over one
    control step plus a learned residual (:attr:`mpcu.learn.model_config.ModelConfig.kinematic_dt`). The MLP
    learns it."""
    velocities: str = "decoded"
    """How the transformer predicts a velocity change (:data:`mpcu.learn.model_config.VELOCITIES`): ``decoded`` from its
    token as every other feature's, or ``forces``: its own acceleration plus the floor's and antisymmetric pair
    forces over a learned mass per category, Newton's third law by construction
    (:attr:`mpcu.learn.model_config.ModelConfig.pair_forces`; needs ``positions="integrated"`` and a scene of
    bodies)."""
    masses: str = "category"
    """The pair forces' masses (``velocities="forces"``; :data:`mpcu.learn.model_config.MASSES`): one learned per
    category, or that times ``exp`` of each row's ``wx`` (a planar scene's unused feature, where
    ``scripts/tower_mass_pilot.py`` writes each box's log mass factor;
    :attr:`mpcu.learn.model_config.ModelConfig.mass_feature`)."""
    inputs: str = "linear"
    """How the transformer scales its normalised inputs (:data:`mpcu.learn.model_config.INPUT_SCALES`): ``linear``, or
    ``asinh``, logarithmic beyond about one spread (:attr:`mpcu.learn.model_config.ModelConfig.input_scale`). The MLP's
    are linear."""
    input_noise: float = 0.0
    """Noise injection (as GNS, Sanchez-Gonzalez et al. 2020): each training input state gets Gaussian noise of
    this many times each feature's per-step change (its std over the training transitions; features that never
    change get none), and the target is the change from the noisy state to the true next one, so the model
    learns to pull a drifting rollout back instead of compounding its own errors. 0: clean inputs."""

    def __post_init__(self) -> None:
        for name in ("steps", "curiosity_steps", "batch_size", "hidden", "layers", "eval_every", "rollout_steps"):
            if getattr(self, name) <= 0:
                raise ValueError(f"{name} must be positive, got {getattr(self, name)}")
        if not 1 <= self.passes <= MAX_PASSES:
            raise ValueError(f"passes must be in [1, {MAX_PASSES}], got {self.passes}")
        check_choices(self, self.CHOICES)
        if not (math.isfinite(self.neighbour_radius) and self.neighbour_radius >= 0):
            raise ValueError(f"neighbour_radius must be >= 0 (body sizes), got {self.neighbour_radius}")
        if not (math.isfinite(self.height_cap) and self.height_cap >= 0):
            raise ValueError(f"height_cap must be >= 0 (body sizes), got {self.height_cap}")
        if not (math.isfinite(self.height_lookahead) and 0 <= self.height_lookahead <= 10):
            raise ValueError(f"height_lookahead must be in [0, 10] control steps, got {self.height_lookahead}")
        if self.velocities == "forces" and self.positions != "integrated":
            raise ValueError("velocities must be decoded unless positions=integrated (forces need positions that "
                             "follow the velocities)")
        if self.masses == "wx" and self.velocities != "forces":
            raise ValueError("masses must be category unless velocities=forces (wx masses divide the pair forces)")
        if self.model == "transformer" and self.hidden % 4:
            raise ValueError(f"hidden must be a multiple of 4 for the transformer (its heads), got {self.hidden}")
        if not (0.0 < self.holdout < 1.0):
            raise ValueError(f"holdout must be in (0, 1), got {self.holdout}")
        if not (0.0 < self.curiosity_fraction < 1.0 - self.holdout):
            raise ValueError(f"curiosity_fraction must be in (0, 1 - holdout), got {self.curiosity_fraction}")
        if not (math.isfinite(self.lr) and 0 < self.lr <= LR_LIMIT):
            raise ValueError(f"lr must be in (0, {LR_LIMIT:g}], got {self.lr}")
        if not (math.isfinite(self.ema) and 0.0 <= self.ema < 1.0):
            raise ValueError(f"ema must be in [0, 1), got {self.ema}")
        if not (math.isfinite(self.weight_decay) and 0.0 <= self.weight_decay <= 1.0):
            raise ValueError(f"weight_decay must be in [0, 1], got {self.weight_decay}")
        if not (math.isfinite(self.input_noise) and 0.0 <= self.input_noise <= 10.0):
            raise ValueError(f"input_noise must be in [0, 10], got {self.input_noise}")
        check_seed(self.seed)


PRESET_OVERRIDES: dict[str, dict[str, Any]] = {}
"""Per-scene changes to :class:`TrainConfig` for ``mpcu train --preset default`` (the shipped models)."""


def default_preset(env: str) -> TrainConfig:
    """The config the shipped model of scene ``env`` was trained with."""
    return dataclasses.replace(TrainConfig(), **PRESET_OVERRIDES.get(env, {}))


@dataclasses.dataclass(frozen=True, kw_only=True)
class TrainJobConfig(TrainConfig):
    """A training request as the lab takes it: where the data comes from, plus :class:`TrainConfig`."""

    env: str = "tower2d"
    """Registered scene name."""
    n: int = 5000
    """Scenarios to generate first (seed ``seed``) when ``data`` is not given."""
    data: str | None = None
    """A dataset to train on instead (in the lab: the id of a succeeded generate job)."""

    def __post_init__(self) -> None:
        super().__post_init__()
        check_env_name(self.env)
        if self.n <= 0:
            raise ValueError(f"n must be positive, got {self.n}")
        if self.curiosity_inputs != "state" or (self.model == "transformer" and (
                self.velocities != "decoded" or self.masses != "category" or self.joint_places != "angles")):
            from mpcu.envs import make_env

            model_config_for(make_env(self.env), self)  # the options the scene refuses, refused with the request

    def train_config(self) -> TrainConfig:
        """The :class:`TrainConfig` part."""
        return TrainConfig(**{f.name: getattr(self, f.name) for f in dataclasses.fields(TrainConfig)})


PHASES = ("dynamics", "curiosity")
"""The phases :func:`train` reports through ``on_progress``, in order; each counts its own optimiser ``"steps"``."""


@dataclasses.dataclass(frozen=True, kw_only=True)
class TrainResult:
    """Trained models plus the loss histories (one row per evaluation)."""

    models: TrainedModels
    history: list[dict[str, float]]
    summary: dict[str, float]
    heldout: HeldoutPairs | None = None
    """The held-out calibration's pairs (``summary``'s ``heldout_curiosity_spearman`` and ``_bias`` are theirs)."""


@dataclasses.dataclass(frozen=True, kw_only=True)
class TrainState:
    """Everything needed to continue a dynamics-phase training run where it stopped.

    Emitted at every held-out evaluation through ``on_checkpoint``; passed back as ``resume``.
    The curiosity phase is short (seconds) and reruns from its start on resume.
    """

    step: int
    """Dynamics optimiser steps done."""
    dynamics: dict[str, Any]
    """The dynamics model's ``state_dict()``."""
    optimizer: dict[str, Any]
    """The dynamics optimiser's ``state_dict()``."""
    rng: torch.Tensor
    """The batch generator's state."""
    history: list[dict[str, float]]
    """Rows reported so far."""
    averaged: dict[str, Any] | None = None
    """The moving average of the dynamics weights (:attr:`TrainConfig.ema`), its ``state_dict()``; ``None`` without
    one (and in states written before the field)."""


CheckpointFn = Callable[[TrainState], None]


def model_config_for(env: Env, config: TrainConfig) -> ModelConfig:
    """The models' sizes and units for a scene (its rows, action scale, translation invariance) and a train config:
    the transformer's ``neighbour_radius`` in sizes of its largest body (:attr:`TrainConfig.neighbour_radius`), its
    ``positions`` (:attr:`TrainConfig.positions`: ``integrated`` integrates over the scene's control step), its
    ``height_cap`` in body sizes and ``height_lookahead`` in control steps (:attr:`TrainConfig.height_cap`), and how
    it scales its ``inputs`` (:attr:`TrainConfig.inputs`); the MLP keeps every transformer option at its default."""
    kind, height_cap = config.model, config.height_cap
    transformer = kind == "transformer"
    if transformer and config.masses == "wx" and env.view.plane_normal != (0.0, 1.0, 0.0):
        raise ValueError(f"masses must be category for {env.name}: wx holds a mass only in a scene in the x-z plane, "
                         "whose wx never moves")
    if transformer and config.velocities == "forces" and any(r.kind != "body" for r in env.rows):
        raise ValueError(f"velocities must be decoded for {env.name}: pair forces need a scene of bodies, and it has "
                         "joint rows")
    bodies = [r.size for r in env.rows if r.kind == "body"]
    radius = config.neighbour_radius * max(bodies) if transformer and bodies else 0.0
    return ModelConfig(
        kind=kind, n_objects=env.n_objects, action_dim=env.action_space.dim, translation_dims=env.translation_dims,
        action_scale=tuple(float(v) for v in env.action_space.scale), length_scales=tuple(r.size for r in env.rows),
        hidden=config.hidden, layers=config.layers, categories=env.categories if transformer else (),
        height_cap=height_cap * max(bodies) if transformer and bodies else 0.0,
        height_lookahead=config.height_lookahead * env.control_dt if transformer and bodies and height_cap else 0.0,
        attention=config.attention if transformer else "softmax",
        neighbour_radius=radius, lookahead=env.control_dt if radius else 0.0,
        kinematic_dt=env.control_dt if transformer and config.positions == "integrated" else 0.0,
        input_scale=config.inputs if transformer else "linear", passes=config.passes if transformer else 1,
        action_categories=tuple(sorted({env.categories[i] for i in env.actuated}))
        if transformer and config.action_to == "actuated" else (),
        pair_forces=transformer and config.velocities == "forces",
        mass_feature=MASS_FEATURES[config.masses] if transformer else -1,
        curiosity_target=config.curiosity_target,
        curiosity_kinematics=curiosity_chain(env, config.curiosity_inputs),
        joint_kinematics=joint_chain(env, config.joint_places) if transformer else (),
    )


def joint_chain(env: Env, joint_places: str) -> tuple[float, ...]:
    """The kinematic chain by which a transformer of ``joint_places`` places ``env``'s joint tokens
    (:attr:`ModelConfig.joint_kinematics`; ``()``: at their angles).

    Raises:
        ValueError: ``links`` in a scene without an arm.
    """
    return _arm_chain(env, "joint_places", joint_places, wants="links", otherwise="angles")


def curiosity_chain(env: Env, curiosity_inputs: str) -> tuple[float, ...]:
    """The kinematic chain a curiosity model of ``curiosity_inputs`` sees in ``env``
    (:attr:`ModelConfig.curiosity_kinematics`; ``()``: the state alone).

    Raises:
        ValueError: ``kinematics`` in a scene without an arm.
    """
    return _arm_chain(env, "curiosity_inputs", curiosity_inputs, wants="kinematics", otherwise="state")


def _arm_chain(env: Env, field: str, value: str, *, wants: str, otherwise: str) -> tuple[float, ...]:
    """``env``'s kinematic chain when ``field`` is ``wants`` (refused but on an arm), else ``()``."""
    if value != wants:
        return ()
    if not isinstance(env, ArmEnv):
        raise ValueError(f"{field} must be {otherwise} for {env.name}: {wants} needs an arm's joints")
    return env.kinematic_chain()

