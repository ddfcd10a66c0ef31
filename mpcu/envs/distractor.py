"""The white-noise trap (Kim et al. 2020, "Active World Model Learning with Progress Curiosity"):
``tower2d`` plus a distractor box that white noise throws about once the ball touches it.

The ball sits between the tower and the distractor, so a push one way hits the tower (learnable
physics) and the other way hits the distractor (noise that a curiosity chasing raw prediction error
keeps chasing). The noise is action-dependent: a distractor left alone stands still at its home, and
one the ball touches is seized by a spring of random stiffness and tumbles, hops and slides
unpredictably for the rest of the scenario. The shaking is deterministic per scenario yet hidden from
the object state:

* the layout field ``shake`` (uniform in ``[0, 1)``, drawn by :meth:`DistractorEnv.sample_layouts`)
  seeds the shaking, so the same layout and action give the same simulation and datasets stay
  reproducible by seed;
* ``initial_qpos_qvel`` writes it into the coordinate of ``shake_seed``, a body with one slide joint,
  no geom and nothing acting along its axis, so it never moves: the seed travels with MuJoCo's state to
  every simulation (:meth:`mpcu.sim.Simulator.run` adds :meth:`DistractorEnv.disturbance` of the
  initial ``qpos`` to the action's controls) but is in no row of the object state;
* the distractor (a box ``box_edge`` wide, :attr:`ShakeConfig.height` tall so that a ball lobbed at it
  does not clear it, of the tower boxes' mass) is tied to a hidden anchor at its home (the layout's
  ``distractor``; a coordinate too heavy to move) by two springs: the tether (fixed tendon ``tether``,
  along x, stiffness and damping: it keeps the box near home) and the shaker cord (fixed tendon ``cord``,
  wound :attr:`ShakeConfig.drum` metres round the box's pitch axis, so its stretch is
  ``x - home + drum * pitch`` and a pull on it both drags and twists the box);
* each control step, the actuator ``shaker`` (outside the action space) sets the cord's stiffness to a
  fresh uniform value in ``[-jitter, jitter]`` from ``numpy.random.default_rng(seed)``: the cord's
  force, that stiffness times its stretch (capped at ``max_pull``), is white noise at the control rate,
  independent of everything a model observes, and exactly zero while the box stands at home untilted;
* a touch stretches the cord, and its random drags and twists (up to 1.5 N m at the defaults, against
  the 0.1 N m that tips the box over an edge) tumble the box, which keeps the cord stretched. The pitch
  joint's damping holds the spin to a few tens of rad/s and the tether holds the box within 0.4 m of
  home; a tumbling box hops up to about 0.7 m (in 3000 random pushes at the defaults).

Why action-dependent noise: what the curiosity model learns, and MPCu ascends, is the dynamics model's
pose error over the scenario (positions in box sizes and rotations, every row). Noise the distractor
made whatever the action (the first design: a box jittering a few centimetres around home) added the
same error to every push, and toppling the tower erred more, so MPCu pushed at the tower in every
layout. ``scripts/trap_check.py`` measures the trap: MPCu's rate of touching the distractor against
random pushes', and the trained model's error by what the push did.

Why the seed lives in ``qpos``: :meth:`mpcu.sim.Simulator.run` takes ``(qpos, qvel, action)`` from
every caller (generation, model errors, evaluation, benchmarks, probes, goals), so a disturbance that
is a function of the initial ``qpos`` reaches all of them without a new argument, and a separate seed
field lets a benchmark re-shake one geometry. The ball's push stays the only action; a scene without a
shaken body has no disturbance, so the main scenes' simulations are unchanged.

Limits: closed-loop MPC (:mod:`mpcu.plan.mpc`) re-simulates from the current state at every re-plan,
so the shaking restarts its sequence there (still deterministic, still hidden), and its recorded
``controls`` are ``to_ctrl``'s alone, without the shaking.
"""

from __future__ import annotations

import dataclasses
from typing import Any

import numpy as np

from mpcu.envs.base import BoolArray, Layout, Outcome, Row, contact_between, geoms_of
from mpcu.envs.tower import TowerEnv, _one_push
from mpcu.envs.tower_config import TowerConfig
from mpcu.envs.tower_mjcf import tower_mjcf
from mpcu.state import Category, FloatArray

SEED_SCALE = 2**53
"""The shaking's generator is ``numpy.random.default_rng(round(shake * SEED_SCALE))``: every float in
``[0, 1)`` that ``Generator.random`` draws is an exact multiple of ``1 / SEED_SCALE``."""


@dataclasses.dataclass(frozen=True, kw_only=True)
class ShakeConfig:
    """How the distractor is shaken, what it is and where it stands."""

    jitter: float = 1000.0
    """Largest stiffness of the shaker cord, N/m: each control step's is uniform in ``[-jitter, jitter]``."""
    drum: float = 0.15
    """Radius the cord is wound at round the distractor's pitch axis, metres: its stretch is
    ``x - home + drum * pitch``, and a pull ``f`` along it twists the box by ``drum * f``."""
    max_pull: float = 10.0
    """Cap on the cord's force, newtons (the actuator's force range): twists up to ``drum * max_pull``."""
    spin_damping: float = 0.05
    """Damping of the distractor's pitch joint, N m s/rad: the cord alone spins it at most
    ``drum * max_pull / spin_damping`` rad/s (30 at the defaults)."""
    stiffness: float = 100.0
    """The tether's spring, N/m: pulls the distractor back towards its home (its layout position)."""
    damping: float = 1.0
    """The tether's viscous damping, N s/m."""
    height: float = 0.2
    """The distractor's height, metres (its width is the tower boxes' edge, its mass theirs): taller than a
    ball lobbed at it clears."""
    min_gap: float = 0.03
    """Smallest ball-to-distractor surface gap, metres: a distractor left alone does not move at all."""
    max_gap: float = 0.25
    """Largest ball-to-distractor surface gap, metres (the tower's is 0.8): a push reaches it within a few
    control steps, so its noise fills most of the scenario."""


SHAKE_ACTUATORS = ("shaker",)

SHAKE_SEMANTICS = (
    "The distractor (body `distractor`, the last row, a box) is tied to joint `distractor_home` (qpos = the "
    "layout's `distractor`) by two fixed tendons: `tether`, a damped spring of length qpos[distractor_x] - "
    "qpos[distractor_home], and `cord`, of length qpos[distractor_x] - qpos[distractor_home] + drum * "
    "qpos[distractor_pitch], on which the actuator `shaker`, outside the action space, pulls with force "
    "ctrl[shaker] * (the cord's length) (a gain affine in length), clipped to its forcerange [-max_pull, "
    "max_pull]: ctrl[shaker] is the cord's stiffness, N/m, and the force is zero while the distractor stands "
    "at home untilted. The layout's `shake` (in [0, 1), also the qpos of joint `shake_seed`, which never "
    "moves) seeds it: with u = numpy.random.default_rng(round(shake * 2**53)).random(steps) * 2 - 1, control "
    "step k holds ctrl[shaker] = u[k] * jitter over its physics steps."
)


class DistractorEnv(TowerEnv):
    """``tower2d`` with a shaken distractor box on the ball's other side; see the module docstring."""

    def __init__(self, name: str, config: TowerConfig, shake: ShakeConfig) -> None:
        if config.dims != 2:
            raise ValueError(f"the distractor scene is planar (dims=2), got dims={config.dims}")
        if not 0 < shake.min_gap < shake.max_gap:
            raise ValueError(f"the distractor's gap range [{shake.min_gap:g}, {shake.max_gap:g}] must be non-empty "
                             "and above 0")
        self.shake = shake  # _build_mjcf and _settle, called by TowerEnv.__init__, need it
        super().__init__(name, config)
        self.distractor_body = "distractor"
        self.rows = (*self.rows, Row(name="distractor", kind="body", category=int(Category.BOX),
                                     size=config.box_edge, body=self.distractor_body))
        self.layout_fields = {"ball": 1, "tower": 1, "distractor": 1, "shake": 1}
        self.view = dataclasses.replace(self.view, focus=(self.box_bodies[0], self.distractor_body))
        self._distractor_geoms = geoms_of(self.model, [self.distractor_body])
        joint = self.model.joint
        self._distractor_x = int(self.model.jnt_qposadr[joint("distractor_x").id])
        self._seed_index = int(self.model.jnt_qposadr[joint("shake_seed").id])
        self._anchor_index = int(self.model.jnt_qposadr[joint("distractor_home").id])
        self._shaker = int(self.model.actuator("shaker").id)

    # -- layouts -------------------------------------------------------------------------
    def sample_layouts(self, n: int, *, generator: np.random.Generator) -> Layout:
        """``tower2d``'s layouts (the same draws first), then the distractor beyond the ball and the shake seed."""
        c, s = self.config, self.shake
        base = super().sample_layouts(n, generator=generator)
        away = np.sign(base["ball"] - base["tower"])  # from the tower through the ball
        gap = generator.uniform(s.min_gap, s.max_gap, size=(n, 1))
        distractor = base["ball"] + away * (c.ball_radius + c.box_edge / 2 + gap)
        return Layout({**base, "distractor": distractor, "shake": generator.random((n, 1))})

    def validate_layout(self, layout: Layout) -> None:
        super().validate_layout(layout)
        c = self.config
        h = c.box_edge / 2
        checks = (
            (np.abs(layout["distractor"] - layout["ball"])[:, 0] < h + c.ball_radius - 1e-9, "overlaps the ball"),
            (np.abs(layout["distractor"] - layout["tower"])[:, 0] < 2 * h - 1e-9, "overlaps the tower"),
        )
        for bad, what in checks:
            if bad.any():
                raise ValueError(f"case {int(np.argmax(bad))}: the distractor {what}")
        shake = layout["shake"][:, 0]
        outside = (shake < 0) | (shake >= 1)
        if outside.any():
            raise ValueError(f"case {int(np.argmax(outside))}: shake must be in [0, 1), got {shake[outside][0]:g}")

    def initial_qpos_qvel(self, layout: Layout) -> tuple[FloatArray, FloatArray]:
        qpos, qvel = super().initial_qpos_qvel(layout)
        qpos[:, self._distractor_x] += layout["distractor"][:, 0]
        qpos[:, self._anchor_index] = layout["distractor"][:, 0]
        qpos[:, self._seed_index] = layout["shake"][:, 0]
        return qpos, qvel

    def aimed_at_distractor(self, layout: Layout, action: FloatArray) -> BoolArray:
        """``[B]``: the push's horizontal component points from the ball towards the distractor.

        Args:
            layout: ``B`` layouts of this scene.
            action: ``[B, 1, 2]`` pushes ``(fx, fz)``.
        """
        fx = np.asarray(action, dtype=float)[:, 0, 0]
        return np.asarray(fx * np.sign(layout["distractor"][:, 0] - layout["ball"][:, 0]) > 0)

    # -- simulation ----------------------------------------------------------------------
    def to_ctrl(self, action: FloatArray) -> FloatArray:
        # The action drives the ball's actuators; the shaking columns are the disturbance's.
        held = super().to_ctrl(action)
        ctrl = np.zeros((*held.shape[:2], self.model.nu))
        ctrl[..., : held.shape[2]] = held
        return ctrl

    def disturbance(self, qpos: FloatArray) -> FloatArray:
        """The shaking ``[B, T * steps_per_control, nu]`` for scenarios starting at ``qpos [B, nq]``
        (:data:`SHAKE_SEMANTICS`; zero in the action's columns).

        Raises:
            ValueError: a ``shake_seed`` coordinate is outside ``[0, 1)``.
        """
        seeds = np.asarray(qpos, dtype=float)[:, self._seed_index]
        if ((seeds < 0) | (seeds >= 1)).any():
            raise ValueError("the shake_seed coordinate must be in [0, 1)")
        steps, spc = self.action_space.steps, self.steps_per_control
        out = np.zeros((len(seeds), steps * spc, self.model.nu))
        for i, seed in enumerate(seeds):
            u = np.random.default_rng(round(float(seed) * SEED_SCALE)).random(steps) * 2 - 1
            out[i, :, self._shaker] = np.repeat(u * self.shake.jitter, spc)
        return out

    def measure(self, states: FloatArray, qpos: FloatArray) -> Outcome:
        """``tower2d``'s outcome (the tower's boxes; ``toppled``, ``contact``) plus ``distractor``: the ball
        touched the distractor at a recorded instant."""
        outcome = super().measure(states, qpos)
        touched = contact_between(self.model, qpos, self._ball_geoms, self._distractor_geoms)
        return dataclasses.replace(outcome, events={**outcome.events, "distractor": touched})

    def export(self) -> dict[str, Any]:
        doc = super().export()
        doc.update({
            "distractor_body": self.distractor_body,
            "shake": {**dataclasses.asdict(self.shake), "seed_joint": "shake_seed",
                      "actuators": list(SHAKE_ACTUATORS), "semantics": SHAKE_SEMANTICS},
            "replay": (
                "Load `mjcf`, set qpos/qvel from a case (qpos of joint `shake_seed` = the layout's `shake`), "
                "set data.ctrl[force_x, force_z] to the case's action for round(push_duration/timestep) steps "
                "and zero after, and data.ctrl[shaker] as `shake.semantics` says at every step, "
                "round(horizon/timestep) mj_step calls in all."
            ),
        })
        return doc

    # -- internals -----------------------------------------------------------------------
    def _build_mjcf(self) -> str:
        c, h, k = self.config, self.config.box_edge / 2, self.shake
        density = c.box_mass / (c.box_edge**2 * k.height)
        bodies = (
            '\n    <body name="distractor"><joint name="distractor_x" type="slide" axis="1 0 0"/>'
            '<joint name="distractor_z" type="slide" axis="0 0 1"/><joint name="distractor_pitch" type="hinge" '
            f'axis="0 1 0" damping="{k.spin_damping:g}"/><geom name="distractor" type="box" '
            f'size="{h} {h} {k.height / 2:g}" density="{density:.6g}" rgba="0.6 0.25 0.75 1"/></body>'
            # Hidden state, in no row: the springs' anchor (so heavy that they do not move it) and the shake
            # seed (nothing acts along its axis: it never moves). Neither has a geom.
            '\n    <body name="distractor_home"><joint name="distractor_home" type="slide" axis="1 0 0" '
            'armature="1e9"/><inertial pos="0 0 0" mass="1" diaginertia="1 1 1"/></body>'
            '\n    <body name="shake_seed"><joint name="shake_seed" type="slide" axis="1 0 0"/>'
            '<inertial pos="0 0 0" mass="1" diaginertia="1 1 1"/></body>'
        )
        home = '<joint joint="distractor_x" coef="1"/><joint joint="distractor_home" coef="-1"/>'
        tendon = (f'\n  <tendon>\n    <fixed name="tether" stiffness="{k.stiffness:g}" damping="{k.damping:g}" '
                  f'springlength="0">{home}</fixed>'
                  f'\n    <fixed name="cord">{home}<joint joint="distractor_pitch" coef="{k.drum:g}"/></fixed>'
                  '\n  </tendon>')
        # The cord's force is ctrl times its length (a gain affine in length): ctrl is its stiffness.
        actuators = (f'\n    <general name="shaker" tendon="cord" gaintype="affine" gainprm="0 1 0" '
                     f'forcelimited="true" forcerange="{-k.max_pull:g} {k.max_pull:g}"/>')
        return tower_mjcf(self.name, c, extra_bodies=bodies, extra_actuators=actuators, extra_sections=tendon)

    def _canonical_qpos(self) -> FloatArray:
        q = super()._canonical_qpos()
        start = 3 * (1 + self.config.n_boxes)
        q[start : start + 4] = [5.0, self.shake.height / 2, 0.0, 5.0]  # far from the tower; the anchor under it
        return q

    def _rest_from(self, settled: FloatArray) -> FloatArray:
        rest = super()._rest_from(settled)
        start = 3 * (1 + self.config.n_boxes)
        rest[start] = 0.0  # the distractor's horizontal offset is added per layout
        rest[start + 2] = 0.0
        rest[start + 3 :] = 0.0  # the springs' anchor and the shake seed: set per layout
        return rest


def make_tower2d_noise(horizon: int | None = None) -> DistractorEnv:
    """``tower2d`` with a distractor box that noise throws about once touched, the white-noise trap (one push:
    ``horizon`` may only be 1)."""
    _one_push("tower2d-noise", horizon)
    return DistractorEnv("tower2d-noise", TowerConfig(dims=2), ShakeConfig())
