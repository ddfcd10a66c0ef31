"""The models' stored configuration: :class:`ModelConfig`, written into every checkpoint and read back by
:func:`mpcu.learn.models.make_dynamics`, and the option sets its fields take (torch-free, so a lab validates a job's
model options without building a net)."""

from __future__ import annotations

import dataclasses
import math
from typing import ClassVar

from mpcu.checks import check_choices

MODEL_FEATURES = 15
MAX_PASSES = 8
"""The most times the transformer may apply its blocks (:attr:`ModelConfig.passes`)."""
ACTION_TO = ("all", "actuated")
"""Which of the transformer's tokens see the action (:attr:`mpcu.learn.train.TrainConfig.action_to`)."""
MODEL_KINDS = ("mlp", "transformer")
"""The dynamics architectures :func:`make_dynamics` builds."""
ATTENTIONS = ("softmax", "sigmoid")
"""How the transformer weighs the other objects (:attr:`ModelConfig.attention`)."""
POSITIONS = ("learned", "integrated")
"""How the transformer predicts a position change (:attr:`ModelConfig.kinematic_dt`, ``TrainConfig.positions``)."""
VELOCITIES = ("decoded", "forces")
"""How the transformer predicts a velocity change (:attr:`ModelConfig.pair_forces`, ``TrainConfig.velocities``)."""
MASSES = ("category", "wx")
"""Where the pair forces' masses come from (``TrainConfig.masses``)."""
MASS_FEATURES = {"category": -1, "wx": 12}
"""Each :data:`MASSES` choice's :attr:`ModelConfig.mass_feature` (``wx``: the model state's angular velocity's x)."""
INPUT_SCALES = ("linear", "asinh")
"""How the transformer scales its normalised inputs (:attr:`ModelConfig.input_scale`)."""
JOINT_PLACES = ("angles", "links")
"""Where the transformer places a joint's token for its relations (``TrainConfig.joint_places``): at its angle, the
row's position features, or at the middle of the link its hinge turns (:attr:`ModelConfig.joint_kinematics`)."""
CURIOSITY_TARGETS = ("one-step", "rollout")
"""What the curiosity model predicts of the dynamics model's error (:attr:`ModelConfig.curiosity_target`)."""
CURIOSITY_INPUTS = ("state", "kinematics")
"""What the curiosity model sees besides the action (``TrainConfig.curiosity_inputs``): the model state, or that and
an arm's contact features (:attr:`ModelConfig.curiosity_kinematics`)."""


@dataclasses.dataclass(frozen=True, kw_only=True)
class ModelConfig:
    """Sizes of both networks; stored with every checkpoint."""

    CHOICES: ClassVar[dict[str, tuple[str, ...]]] = {
        "kind": MODEL_KINDS, "attention": ATTENTIONS, "curiosity_target": CURIOSITY_TARGETS,
        "input_scale": INPUT_SCALES}
    """Each text field's allowed values (checked on construction)."""

    kind: str = "mlp"
    """The dynamics model's architecture, one of :data:`MODEL_KINDS` (checkpoints older than the field: ``mlp``)."""
    n_objects: int = 4
    """Rows of the object state, ``N``."""
    action_dim: int = 2
    """Action dimensions per control step, ``A``."""
    translation_dims: int = 1
    """Horizontal position coordinates made relative to row 0 (the scene's ``translation_dims``)."""
    action_scale: tuple[float, ...] = (30.0, 30.0)
    """``[A]`` each action dimension is divided by this before entering a network (the scene's bounds)."""
    length_scales: tuple[float, ...] = (0.1, 0.1, 0.1, 0.1)
    """``[N]`` length unit of each row's pose error (the rows' sizes: metres, or 1 rad for a joint)."""
    hidden: int = 256
    """Width of every hidden layer."""
    layers: int = 3
    """Hidden layers of the dynamics model."""
    curiosity_hidden: int = 128
    """Width of the curiosity model's hidden layers."""
    curiosity_layers: int = 3
    """Hidden layers of the curiosity model."""
    curiosity_target: str = "one-step"
    """The error the curiosity model learns to predict for each action step's window (:data:`CURIOSITY_TARGETS`;
    :func:`mpcu.learn.targets.window_errors`): ``one-step`` (checkpoints older than the field), the dynamics model's
    mean one-step pose error there, each step predicted from MuJoCo's true state; or ``rollout``, its mean error
    there along its own open-loop rollout from the scenario's first state, what a multi-step prediction gets
    wrong (errors that compound as well as errors made). MPCu then ascends the predicted rollout error."""
    curiosity_kinematics: tuple[float, ...] = ()
    """An arm's kinematic chain (:mod:`mpcu.learn.kinematics`), whose contact features the curiosity model sees
    beside the state: where each link and the end effector are from each object, from the joint angles (along the
    dynamics model's rollout when planning), so it need not learn forward kinematics to foresee a touch. ``()``
    (checkpoints older than the field): the state alone."""
    joint_kinematics: tuple[float, ...] = ()
    """An arm's kinematic chain (:mod:`mpcu.learn.kinematics`) by which the transformer places each joint row's token
    at the middle of the link its hinge turns, and moves it at that point's speed, in its relations to the other
    tokens (:func:`mpcu.learn.kinematics.joint_places`), so a link near an object is near it as a pair; ``()``
    (checkpoints older than the field): the joint rows' own features, their angles and speeds."""
    categories: tuple[int, ...] = ()
    """``[N]`` each row's category id (:class:`mpcu.state.Category`): the transformer's encoder per row; ``()`` for
    the MLP, which tells rows apart by their place in its input vector."""
    height_cap: float = 0.0
    """Metres: the transformer's tokens see heights ``z`` above this as this (smoothly), so the floor acts only on
    what is near it and a taller tower's upper boxes are told apart by their relations alone; 0 for the MLP."""
    height_lookahead: float = 0.0
    """Seconds: the capped height is the lowest the row's centre reaches over this much of its vertical velocity,
    ``min(z, z + v_z t)``, so a box falling from above the cap still sees the floor it will reach within the step;
    0 (checkpoints older than the field): the height now."""
    attention: str = "softmax"
    """The transformer's weights over the other objects (:data:`ATTENTIONS`): ``softmax``, normalised over them
    (checkpoints older than the field), or ``sigmoid``, each pair gated on its own and the messages summed, as
    forces add, so a box with another box above it gets a message it never had to share (Ramapuram et al. 2024's
    sigmoid attention; sum aggregation as in interaction networks)."""
    neighbour_radius: float = 0.0
    """Metres: the transformer's objects interact only with those nearer than this (GNS's connectivity radius,
    Sanchez-Gonzalez et al. 2020), through a smooth envelope that is 1 up to 3/4 of it and 0 beyond, so a taller
    tower's boxes see the neighbours a three-box tower's had, never a crowd it did not; 0 (checkpoints older than
    the field): every pair."""
    lookahead: float = 0.0
    """Seconds: a pair's distance for :attr:`neighbour_radius` is its closest approach over this much of its
    relative motion (one control step), so a fast ball is a neighbour of the box it will hit within the step."""
    input_scale: str = "linear"
    """How the transformer sees its normalised inputs (:data:`INPUT_SCALES`; tokens and relations alike): ``linear``
    (checkpoints older than the field), or ``asinh``: linear within about one spread of the mean, logarithmic
    beyond, so a box falling faster than any in training is an input the encoders have nearly seen (a box falling at
    2 m/s, as a taller tower's top box does, is 27 spreads of a box's vertical velocity, 0.073 m/s, out; 99% of
    three-box box transitions stay within about 12)."""
    action_categories: tuple[int, ...] = ()
    """The categories whose tokens see the action (the transformer's): those of the scene's actuated rows (the
    towers' ball, an arm's joints), so every other object learns what a push does only through its contacts, as in
    the physics; ``()`` (checkpoints older than the field): every token sees it."""
    passes: int = 1
    """How many times the transformer applies its :attr:`layers` attention blocks in turn, the same weights each
    time (weight-tied message passing, as a contact solver sweeps its constraints until they agree), so how far
    a push travels up a stack is set by the passes, not by a block per box; 1 (checkpoints older than the field):
    each block once."""
    kinematic_dt: float = 0.0
    """Seconds (one control step): when above 0, the transformer's positions follow its velocities. A row's position
    change is the trapezoid ``dt * (v + v') / 2`` of its velocity and its predicted next velocity, plus a learned
    residual (what contact does within the step), so a rollout moves each body as far as its predicted velocity says,
    also at speeds a taller tower's upper boxes reach and training never showed; 0 (checkpoints older than the
    field): the position change is learned on its own, as every other feature's."""
    pair_forces: bool = False
    """The transformer's velocity changes obey Newton's third law between objects (needs :attr:`kinematic_dt`, so
    positions follow the velocities). A row's change is ``a_own + (f_floor + sum_j f_ij) / m_c``: ``a_own`` from the
    row's own state and the action alone (gravity, the push), before any attention; ``f_floor`` from its token after
    attention, gated off smoothly above half a body size off the floor (the floor pushes only what touches it);
    and ``f_ij = -f_ji``, a pair force from both tokens and their relation, antisymmetric by construction, over a
    learned mass per category ``m_c``. So a box off the floor changes speed only by what its neighbours push on it,
    and pushes them back as hard: the stack's momentum is the physics', however tall (Battaglia et al. 2016's
    interaction networks sum pair effects too, without the antisymmetry). Rotations stay decoded. ``False``
    (checkpoints older than the field): decoded from the token, as every other feature's."""
    mass_feature: int = -1
    """With :attr:`pair_forces`: the model-state feature that holds each row's log mass factor, so a row's mass is its
    category's times ``exp`` of it (data whose bodies differ in mass per scenario: ``scripts/tower_mass_pilot.py``
    writes it into ``wx``, feature 12, which a planar scene never moves); -1 (checkpoints older than the field): one
    mass per category."""

    def __post_init__(self) -> None:
        check_choices(self, self.CHOICES)
        if not (math.isfinite(self.height_lookahead) and self.height_lookahead >= 0):
            raise ValueError(f"height_lookahead must be >= 0 seconds, got {self.height_lookahead}")
        if not (math.isfinite(self.neighbour_radius) and self.neighbour_radius >= 0):
            raise ValueError(f"neighbour_radius must be >= 0 metres, got {self.neighbour_radius}")
        if not (math.isfinite(self.lookahead) and self.lookahead >= 0):
            raise ValueError(f"lookahead must be >= 0 seconds, got {self.lookahead}")
        if not (math.isfinite(self.kinematic_dt) and self.kinematic_dt >= 0):
            raise ValueError(f"kinematic_dt must be >= 0 seconds, got {self.kinematic_dt}")
        if not 1 <= self.passes <= MAX_PASSES:
            raise ValueError(f"passes must be in [1, {MAX_PASSES}], got {self.passes}")
        if self.mass_feature != -1 and not (self.pair_forces and 0 <= self.mass_feature < MODEL_FEATURES):
            raise ValueError(f"mass_feature must be -1 or, with pair_forces, a feature in [0, {MODEL_FEATURES}), "
                             f"got {self.mass_feature}")
        if self.pair_forces and not (self.kind == "transformer" and self.kinematic_dt > 0):
            raise ValueError("pair_forces needs the transformer with kinematic_dt > 0 (positions integrated)")
        if self.kind == "transformer" and len(self.categories) != self.n_objects:
            raise ValueError(f"categories must name each of the {self.n_objects} rows' category, got {self.categories}")
