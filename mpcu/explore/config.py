"""What ``mpcu explore`` runs: the loop's sizes, budgets and strategy (one frozen dataclass)."""

from __future__ import annotations

import dataclasses
import math
from typing import ClassVar

from mpcu.checks import LR_LIMIT, check_choices, check_seed
from mpcu.envs import check_env_name
from mpcu.learn.model_config import CURIOSITY_INPUTS, CURIOSITY_TARGETS, JOINT_PLACES, MODEL_KINDS

STRATEGY_NAMES: tuple[str, ...] = ("random", "mpcu", "haber", "disagreement", "disagreement-icem", "progress", "local",
                                   "privileged")
"""Registered exploration strategies (:mod:`mpcu.explore.strategies` documents each)."""

DEFAULT_STEPS = 3000
"""Dynamics optimiser steps a round on a scene :data:`SCENE_STEPS` does not name."""
SCENE_STEPS: dict[str, int] = {"arm2d": 6000}
"""Scenes whose rounds need another training budget than :data:`DEFAULT_STEPS` (measured on seed 0's 500 random
scenarios, round 0's aimed one-step error after 3000 / 6000 / 12000 steps): arm2d is undertrained at 3000 (0.1085 /
0.0336 / 0.0343), and conclusions drawn there flip at 6000; tower2d gains 10-21% at 6000 and keeps its order;
arm3d overfits beyond 3000 (0.0928 / 0.1034 / 0.1155). The README's explore section has the tables."""


def default_steps(env: str) -> int:
    """The dynamics steps a round of scene ``env`` trains when a run does not set them."""
    return SCENE_STEPS.get(env, DEFAULT_STEPS)


MODEL_SIZES: dict[str, dict[str, int]] = {"mlp": {"hidden": 128, "layers": 3},
                                          "transformer": {"hidden": 64, "layers": 2}}
"""The hidden width and layers of each dynamics model kind when a run does not set them: the transformer's are its
tokens' width and its attention blocks, as the train section measures it (at the MLP's 128 and 3 a transformer step
on arm3d's 10 objects takes about 0.4 s, so a round of 3000 steps about 20 minutes; at 64 and 2, about 5)."""


@dataclasses.dataclass(frozen=True, kw_only=True)
class ExploreConfig:
    """One exploration run. The defaults are the tower2d benchmark's settings (``mpcu bench --section explore``):
    about 2-4 minutes a run on one core."""

    CHOICES: ClassVar[dict[str, tuple[str, ...]]] = {
        "strategy": STRATEGY_NAMES, "model": MODEL_KINDS, "curiosity_target": CURIOSITY_TARGETS,
        "curiosity_inputs": CURIOSITY_INPUTS, "joint_places": JOINT_PLACES}
    """Each text field's allowed values but the scene's (checked on construction; the lab's schemas list them as
    ``enum``)."""
    FORMER: ClassVar[dict[str, int]] = {"layers": 3}
    """What a run stored before a field existed ran with (:func:`mpcu.storage.config_json_defaults`): 3 layers,
    whatever the model kind."""

    env: str = "tower2d"
    """Scene name (a main scene or a research variant such as ``tower2d-noise``)."""
    strategy: str = "random"
    """How each round's actions are chosen: one of :data:`STRATEGY_NAMES`."""
    rounds: int = 5
    """Rounds of choose -> simulate -> retrain after the initial random data."""
    per_round: int = 300
    """Scenarios (layouts, each with one chosen action) added per round."""
    initial: int = 500
    """Random scenarios the first models train on (round 0; the same for every strategy of a seed)."""
    seed: int = 0
    """Seed of the initial data, every round's layouts, the planners and training."""
    model: str = "mlp"
    """Dynamics model kind (``mlp`` or ``transformer``)."""
    steps: int | None = None
    """Dynamics optimiser steps of every round's training; ``None`` (the default): the scene's,
    :func:`default_steps` (set on construction, so a made config always holds a number: read it as
    :attr:`round_steps`)."""
    warm_start: bool = False
    """Continue each round from the last round's models instead of training afresh. Off by default: a warm
    start keeps the round-0 normalisers, fitted on random data, so data that a strategy shifts (more contact)
    trains worse than it would from scratch, and the comparison would judge the optimiser, not the data
    (the closing note of issue 12 has the figures)."""
    curiosity_steps: int = 600
    """Curiosity optimiser steps per round."""
    curiosity_target: str = "one-step"
    """What every round's curiosity model predicts (:data:`mpcu.learn.model_config.CURIOSITY_TARGETS`): the dynamics
    model's ``one-step`` error, or its ``rollout`` error along its own open-loop prediction over the scenario, which
    the strategies then seek (and the calibration figures measure)."""
    curiosity_inputs: str = "state"
    """What every round's curiosity model sees besides the action
    (:attr:`mpcu.learn.train.TrainConfig.curiosity_inputs`): the ``state``, or on an arm that and its ``kinematics``'
    contact features."""
    joint_places: str = "angles"
    """Where every round's transformer places an arm's joint tokens in their relations
    (:attr:`mpcu.learn.train.TrainConfig.joint_places`): at their ``angles``, or at the middle of their ``links``; an
    arm's option only, none of the MLP's."""
    batch_size: int = 256
    """Transitions (dynamics) or scenarios (curiosity) per optimiser step."""
    hidden: int | None = None
    """Hidden width of the dynamics model (a transformer's token width); ``None`` (the default): the model kind's,
    :data:`MODEL_SIZES` (set on construction: read it as :attr:`dynamics_hidden`)."""
    layers: int | None = None
    """Hidden layers of the MLP, attention blocks of a transformer; ``None`` (the default): the model kind's,
    :data:`MODEL_SIZES` (set on construction: read it as :attr:`dynamics_layers`)."""
    lr: float = 2e-3
    """Peak learning rate of a training from scratch."""
    warm_lr: float = 5e-4
    """Peak learning rate of a warm-started round (``warm_start``): restarting at ``lr`` knocks the models back
    out of the minimum they reached."""
    budget: int | None = None
    """Model transitions per decision (:mod:`mpcu.plan.base`'s convention); ``None``: 256 candidates' worth of
    the strategy's objective (256 transitions for a tower's curiosity); 32 candidates' worth for the disagreement
    strategies (32 x 5 x 20 transitions on a tower: their objective costs 100x more, see
    :data:`mpcu.explore.strategies.ENSEMBLE_CANDIDATES`)."""
    ensemble: int = 5
    """Dynamics models of the disagreement strategies' ensemble: member 0 is the scored model; the others are the
    strategy's own machinery: dynamics only (no curiosity model), a quarter of ``steps`` a round, warm-started every
    round from the last round's members, all trained at once as one stacked network
    (:func:`mpcu.learn.ensemble.train_ensemble`) and rolled out together with member 0 when choosing."""
    temperature: float = 0.5
    """``haber``: Boltzmann temperature over the candidates' predicted log errors."""
    mix: float = 0.5
    """``progress`` and ``privileged``: share of each round's actions drawn at random (coverage); the rest ascend
    learning progress (``progress``) or are aimed at an object with the scene's true geometry (``privileged``)."""
    radius: float = 0.3
    """``local``: the trust region around each random anchor action, as a share of the action bound."""
    test_n: int = 300
    """Cases in each of the two fixed test sets (:func:`mpcu.learn.testsets.fixed_cases`)."""

    def __post_init__(self) -> None:
        check_env_name(self.env)
        check_choices(self, self.CHOICES)
        if self.steps is None:
            object.__setattr__(self, "steps", default_steps(self.env))
        for name, value in MODEL_SIZES[self.model].items():
            if getattr(self, name) is None:
                object.__setattr__(self, name, value)
        if self.curiosity_inputs != "state" or self.joint_places != "angles":
            from mpcu.envs import make_env
            from mpcu.learn.train.config import curiosity_chain, joint_chain

            env = make_env(self.env)  # what the scene refuses, refused now
            curiosity_chain(env, self.curiosity_inputs)
            joint_chain(env, self.joint_places)
        for name in ("rounds", "per_round", "initial", "steps", "curiosity_steps", "batch_size", "hidden",
                     "layers", "test_n"):
            if getattr(self, name) <= 0:
                raise ValueError(f"{name} must be positive, got {getattr(self, name)}")
        if self.initial < 20:
            raise ValueError(f"initial must be at least 20 scenarios (the models' splits need them), "
                             f"got {self.initial}")
        if self.ensemble < 2:
            raise ValueError(f"ensemble must be at least 2 models, got {self.ensemble}")
        if self.budget is not None and self.budget <= 0:
            raise ValueError(f"budget must be positive, got {self.budget}")
        if not (math.isfinite(self.temperature) and self.temperature > 0):
            raise ValueError(f"temperature must be positive, got {self.temperature}")
        if not (0.0 < self.radius <= 2.0):
            raise ValueError(f"radius must be in (0, 2], got {self.radius}")
        if not (0.0 <= self.mix <= 1.0):
            raise ValueError(f"mix must be in [0, 1], got {self.mix}")
        for name in ("lr", "warm_lr"):
            if not (math.isfinite(getattr(self, name)) and 0 < getattr(self, name) <= LR_LIMIT):
                raise ValueError(f"{name} must be in (0, {LR_LIMIT:g}], got {getattr(self, name)}")
        check_seed(self.seed)

    @property
    def round_steps(self) -> int:
        """Dynamics optimiser steps of every round's training (:attr:`steps`, the scene's default filled in)."""
        return self._filled("steps")

    @property
    def dynamics_hidden(self) -> int:
        """The dynamics model's hidden width (:attr:`hidden`, the model kind's default filled in)."""
        return self._filled("hidden")

    @property
    def dynamics_layers(self) -> int:
        """The dynamics model's layers (:attr:`layers`, the model kind's default filled in)."""
        return self._filled("layers")

    def _filled(self, name: str) -> int:
        value = getattr(self, name)
        assert isinstance(value, int)  # a default of None is filled in by __post_init__
        return value

    @property
    def total(self) -> int:
        """Scenarios collected by the end of the run."""
        return self.initial + self.rounds * self.per_round
