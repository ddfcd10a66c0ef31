"""The paper's test scene: a ball on the floor beside a tower of three equal stacked boxes.

``tower2d`` is the replica of the paper's Box2D scene (every body moves in the vertical x-z
plane, the action is ``(fx, fz)``); ``tower3d`` is the same objects in 3-D with a 3-D force.
The variants ``tower2d-boxes4`` ... ``tower3d-boxes5`` (:func:`tower_variant`) stack four or five boxes;
``tower2d-lift``, ``tower2d-drop`` and ``tower2d-topple`` start half their towers lifted: at rest, falling, or
falling, leaning and turning (:class:`~mpcu.envs.tower_config.TowerConfig`). The MJCF is :mod:`mpcu.envs.tower_mjcf`'s.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable
from typing import Any

import mujoco
import numpy as np

from mpcu.envs.actions import ActionSpace, held_ctrl
from mpcu.envs.base import (
    Camera,
    Layout,
    Outcome,
    Row,
    SceneFacts,
    ViewHints,
    check_layout_fields,
    contact_between,
    displacement_outcome,
    geoms_of,
)
from mpcu.envs.tower_config import TowerConfig
from mpcu.envs.tower_mjcf import tower_mjcf
from mpcu.state import (
    ANGVEL,
    CATEGORY,
    LINVEL,
    N_FEATURES,
    POS,
    RPY,
    Category,
    FloatArray,
    quat_to_matrix,
    quat_to_rpy,
)

ACTION_SEMANTICS = (
    "The action [H=1, A] is a force vector on the ball's centre of mass, in newtons, world frame. "
    "It acts for `push_duration` seconds from t=0, then the scene runs freely until "
    "`horizon` seconds. Its Euclidean norm is at most `max_force`. In tower2d the action is "
    "(fx, fz) and every body moves only in the vertical x-z plane; in tower3d it is (fx, fy, fz)."
)


class TowerEnv(SceneFacts):
    """A ball beside a tower of boxes; see :data:`ACTION_SEMANTICS`."""

    def __init__(self, name: str, config: TowerConfig) -> None:
        if config.dims not in (2, 3):
            raise ValueError(f"dims must be 2 or 3, got {config.dims}")
        if not 0.0 <= config.lift_share <= 1.0:
            raise ValueError(f"lift_share must be in [0, 1], got {config.lift_share}")
        low, high = config.drop_speed
        if not 0.0 <= low <= high:
            raise ValueError(f"drop_speed must be a range 0 <= low <= high m/s, got {config.drop_speed}")
        if not (config.max_tilt >= 0 and config.max_spin >= 0):
            raise ValueError(f"max_tilt and max_spin must be >= 0, got {config.max_tilt}, {config.max_spin}")
        if config.dims == 3 and (config.max_tilt > 0 or config.max_spin > 0):
            raise ValueError("max_tilt and max_spin are for planar towers (dims 2) only")
        self.name = name
        self.config = config
        self.dims = config.dims
        self.max_force = config.max_force
        self.push_duration = config.push_duration
        self.control_dt = config.control_dt
        self.box_edge = config.box_edge
        self.timestep = config.timestep
        self.mjcf = self._build_mjcf()
        self.model = mujoco.MjModel.from_xml_string(self.mjcf)
        self.ball_body = "ball"
        self.box_bodies = tuple(f"box{i}" for i in range(config.n_boxes))
        planar = self.dims == 2
        self.action_space = ActionSpace(
            horizon=1, dim=2 if planar else 3, hold=round(config.push_duration / config.control_dt),
            steps=round(config.horizon / config.control_dt), shape="ball", limit=(config.max_force,),
            names=("fx", "fz") if planar else ("fx", "fy", "fz"), unit="N",
        )
        # The ball's length unit is the box edge too: one unit for every pose error, as the towers always had.
        self.rows = (Row(name="ball", kind="body", category=int(Category.BALL), size=config.box_edge, body="ball"),
                     *(Row(name=b, kind="body", category=int(Category.BOX), size=config.box_edge, body=b)
                       for b in self.box_bodies))
        self.targets = tuple(range(1, 1 + config.n_boxes))
        self.actuated: tuple[int, ...] = (0,)
        d = 1 if planar else 2
        self.layout_fields = {"ball": d, "tower": d, **({"lift": 1} if config.max_lift > 0 else {}),
                              **{name: 1 for name, _, _ in self._lifted_fields()}}
        self.translation_dims = d
        axes = ((1.0, 0.0, 0.0), (0.0, 0.0, 1.0)) if planar else ((1.0, 0.0, 0.0), (0.0, 1.0, 0.0), (0.0, 0.0, 1.0))
        self.view = ViewHints(
            planar=planar, plane_normal=(0.0, 1.0, 0.0) if planar else None, actuated_body="ball",
            focus=(self.box_bodies[0],), initial_action="force", action_axes=axes,
            cameras=(Camera(name="side" if planar else "oblique",
                            direction=(0.0, -0.985, 0.174) if planar else (0.45, -0.75, 0.48), distance=2.2),
                     Camera(name="top", direction=(0.0, -0.05, 1.0), distance=2.5)),
            interactive=True,
        )
        # Per-body coordinate counts: planar bodies have (x, z, theta); free bodies pos+quat.
        self._nq_body = 3 if self.dims == 2 else 7
        self._nv_body = 3 if self.dims == 2 else 6
        self._ball_geoms = geoms_of(self.model, ["ball"])
        self._box_geoms = geoms_of(self.model, list(self.box_bodies))
        self._rest_qpos = self._settle()
        self._rest_top_z = float(self.box_positions(self._rest_qpos[None])[0, -1, 2])

    # -- layouts -------------------------------------------------------------------------
    def sample_layouts(self, n: int, *, generator: np.random.Generator) -> Layout:
        """Random tower positions, ball sides or bearings and gaps; see :class:`TowerConfig`."""
        c = self.config
        d = 1 if self.dims == 2 else 2
        tower = generator.uniform(-c.tower_range, c.tower_range, size=(n, d))
        gap = generator.uniform(c.min_gap, c.max_gap, size=n)
        if self.dims == 2:
            side = np.where(generator.random(n) < 0.5, -1.0, 1.0)
            offset = (side * (c.box_edge / 2 + c.ball_radius + gap))[:, None]
        else:
            bearing = generator.uniform(-np.pi, np.pi, size=n)
            direction = np.stack([np.cos(bearing), np.sin(bearing)], axis=-1)
            offset = direction * _distance_for_gap(direction, c.box_edge / 2, c.ball_radius + gap)[:, None]
        fields = {"ball": tower + offset, "tower": tower}
        if c.max_lift > 0:
            lifted = generator.random(n) < c.lift_share
            fields["lift"] = np.where(lifted, generator.uniform(0.0, c.max_lift, size=n), 0.0)[:, None]
            ranges = {"drop": c.drop_speed, "tilt": (0.0, c.max_tilt), "spin": (-c.max_spin, c.max_spin)}
            for name, _, _ in self._lifted_fields():
                fields[name] = np.where(lifted, generator.uniform(*ranges[name], size=n), 0.0)[:, None]
        return Layout(fields)

    def validate_layout(self, layout: Layout) -> None:
        check_layout_fields(layout, self.layout_fields)
        delta = np.abs(layout["ball"] - layout["tower"]) - self.config.box_edge / 2
        clearance = np.linalg.norm(np.maximum(delta, 0.0), axis=-1)
        bad = np.nonzero(clearance < self.config.ball_radius - 1e-9)[0]
        if bad.size:
            raise ValueError(f"case {int(bad[0])}: the ball overlaps the tower")
        if "lift" in layout:
            lift = layout["lift"][:, 0]
            bad = np.nonzero(~((lift >= 0) & (lift <= self.config.max_lift)))[0]
            if bad.size:
                raise ValueError(f"case {int(bad[0])}: lift must be in [0, {self.config.max_lift:g}] m, "
                                 f"got {lift[bad[0]]:g}")
        for name, (low, high), unit in self._lifted_fields():
            if name not in layout:
                continue
            value = layout[name][:, 0]
            bad = np.nonzero(~((value >= low) & (value <= high) & ((value == 0) | (layout["lift"][:, 0] > 0))))[0]
            if bad.size:
                raise ValueError(f"case {int(bad[0])}: {name} must be in [{low:g}, {high:g}] {unit}, and 0 for a "
                                 f"tower on the floor, got {value[bad[0]]:g}")

    def _lifted_fields(self) -> tuple[tuple[str, tuple[float, float], str], ...]:
        """The layout fields only a lifted tower has (:attr:`TowerConfig.drop_speed`, ``max_tilt``, ``max_spin``):
        name, the range of its values and their unit."""
        c = self.config
        fields = (("drop", (0.0, c.drop_speed[1]), "m/s"), ("tilt", (0.0, c.max_tilt), "rad"),
                  ("spin", (-c.max_spin, c.max_spin), "rad/s"))
        return tuple(f for f in fields if c.max_lift > 0 and f[1][1] > 0)

    def initial_qpos_qvel(self, layout: Layout) -> tuple[FloatArray, FloatArray]:
        b = len(layout)
        qpos = np.tile(self._rest_qpos, (b, 1))
        nqb = self._nq_body
        if self.dims == 2:
            qpos[:, 0] += layout["ball"][:, 0]
            for i in range(self.config.n_boxes):
                qpos[:, nqb * (i + 1)] += layout["tower"][:, 0]
        else:
            qpos[:, 0:2] += layout["ball"]
            for i in range(self.config.n_boxes):
                start = nqb * (i + 1)
                qpos[:, start : start + 2] += layout["tower"]
        if "lift" in layout:
            up = 1 if self.dims == 2 else 2  # z among a body's coordinates
            for i in range(self.config.n_boxes):
                qpos[:, nqb * (i + 1) + up] += layout["lift"][:, 0]
        qvel = np.zeros((b, self.model.nv))
        if "drop" in layout:
            up = 1 if self.dims == 2 else 2  # z among a body's velocities
            for i in range(self.config.n_boxes):
                qvel[:, self._nv_body * (i + 1) + up] = -layout["drop"][:, 0]
        if "tilt" in layout or "spin" in layout:
            self._tilt_and_spin(layout, qpos, qvel)
        return qpos, qvel

    def _tilt_and_spin(self, layout: Layout, qpos: FloatArray, qvel: FloatArray) -> None:
        """Turn each lifted stack, rigidly, by ``tilt`` about its bottom edge on the side away from the ball (so it
        meets neither the ball nor the floor), and set it turning at ``spin`` about that edge, on top of its
        ``drop``: the stack moves as the upper boxes of a taller, toppling tower do. In place; planar scenes only."""
        b, h, n = len(layout), self.config.box_edge / 2, self.config.n_boxes
        side = np.sign(layout["ball"][:, 0] - layout["tower"][:, 0])
        # A positive hinge angle turns +z towards +x; the stack leans away from the ball.
        angle = -side * (layout["tilt"][:, 0] if "tilt" in layout else np.zeros(b))
        spin = layout["spin"][:, 0] if "spin" in layout else np.zeros(b)
        pivot_x = layout["tower"][:, 0] - side * h
        pivot_z = qpos[:, self._nq_body + 1] - h  # the bottom box's underside, lift included
        cos, sin = np.cos(angle), np.sin(angle)
        for i in range(n):
            q, v = self._nq_body * (i + 1), self._nv_body * (i + 1)
            rx, rz = qpos[:, q] - pivot_x, qpos[:, q + 1] - pivot_z
            x, z = rx * cos + rz * sin, -rx * sin + rz * cos
            qpos[:, q], qpos[:, q + 1], qpos[:, q + 2] = pivot_x + x, pivot_z + z, qpos[:, q + 2] + angle
            # Rigid turning about the edge (angular velocity along y): v = w x r = (w z, -w x).
            qvel[:, v] += spin * z
            qvel[:, v + 1] += -spin * x
            qvel[:, v + 2] = spin

    # -- state ---------------------------------------------------------------------------
    def object_states(self, qpos: FloatArray, qvel: FloatArray) -> FloatArray:
        b, n = qpos.shape[0], self.n_objects
        out = np.zeros((b, n, N_FEATURES))
        # The rows are the first bodies; a scene may keep hidden coordinates after them.
        q = qpos[:, : n * self._nq_body].reshape(b, n, self._nq_body)
        v = qvel[:, : n * self._nv_body].reshape(b, n, self._nv_body)
        if self.dims == 2:
            out[..., 0], out[..., 2] = q[..., 0], q[..., 1]
            out[..., 3], out[..., 5] = v[..., 0], v[..., 1]
            out[..., 7] = np.mod(q[..., 2] + np.pi, 2 * np.pi) - np.pi
            out[..., 10] = v[..., 2]
        else:
            out[..., POS] = q[..., 0:3]
            out[..., LINVEL] = v[..., 0:3]
            out[..., RPY] = quat_to_rpy(q[..., 3:7])
            # Free-joint angular velocity is in the body frame; the state is world-frame.
            rot = quat_to_matrix(q[..., 3:7])
            out[..., ANGVEL] = np.einsum("bnij,bnj->bni", rot, v[..., 3:6])
        out[..., CATEGORY] = np.asarray(self.categories, dtype=float)
        return out

    def box_positions(self, qpos: FloatArray) -> FloatArray:
        """Box centres ``[B, n_boxes, 3]``, bottom to top."""
        n = self.config.n_boxes
        q = qpos[:, self._nq_body : self._nq_body * (1 + n)].reshape(qpos.shape[0], n, self._nq_body)
        if self.dims == 2:
            return np.stack([q[..., 0], np.zeros_like(q[..., 0]), q[..., 1]], axis=-1)
        return np.asarray(q[..., 0:3])

    def to_ctrl(self, action: FloatArray) -> FloatArray:
        # The actuators are the force's components along x (, y), z: the action is the control.
        return held_ctrl(self.action_space, action, self.steps_per_control)

    def measure(self, states: FloatArray, qpos: FloatArray) -> Outcome:
        """Boxes moved; ``toppled``: the top box ended below half its height in the standing tower; ``contact``: ball
        on a box."""
        top_z = states[:, :, self.targets[-1], 2]
        events = {"toppled": top_z[:, -1] < 0.5 * self._rest_top_z,
                  "contact": contact_between(self.model, qpos, self._ball_geoms, self._box_geoms)}
        return displacement_outcome(self.rows, self.targets, states, events)

    def export(self) -> dict[str, Any]:
        return {
            "name": self.name,
            "mjcf": self.mjcf,
            "rows": [dataclasses.asdict(r) for r in self.rows],
            "ball_body": self.ball_body,
            "box_bodies": list(self.box_bodies),
            "box_edge": self.box_edge,
            "ball_radius": self.config.ball_radius,
            "push_duration": self.push_duration,
            "horizon": self.horizon,
            "max_force": self.max_force,
            "timestep": self.timestep,
            "control_dt": self.control_dt,
            "action_space": self.action_space.describe(),
            "actuators": [mujoco.mj_id2name(self.model, mujoco.mjtObj.mjOBJ_ACTUATOR, i) for i in range(self.model.nu)],
            "action_semantics": ACTION_SEMANTICS,
            "layout_fields": self.layout_fields,
            "replay": (
                "Load `mjcf`, set qpos/qvel from a case, set data.ctrl to the case's action "
                "(the force's components along the actuators) for round(push_duration/timestep) "
                "steps, zero ctrl for the rest, round(horizon/timestep) mj_step calls in all."
            ),
        }

    # -- internals -----------------------------------------------------------------------
    def _build_mjcf(self) -> str:
        """The scene's MJCF (a variant with more bodies extends it)."""
        return tower_mjcf(self.name, self.config)

    def _settle(self) -> FloatArray:
        """Let the canonical layout (tower at 0, ball far away) come to rest; layouts translate it."""
        data = mujoco.MjData(self.model)
        data.qpos[:] = self._canonical_qpos()
        mujoco.mj_forward(self.model, data)
        for _ in range(int(1.0 / self.config.timestep)):
            mujoco.mj_step(self.model, data)
        return self._rest_from(data.qpos.copy())

    def _canonical_qpos(self) -> FloatArray:
        """``[nq]`` the tower stacked at the origin, the ball 5 m away (zeros after the tower's bodies)."""
        c = self.config
        h = c.box_edge / 2
        q = np.zeros(self.model.nq)
        if self.dims == 2:
            q[0:3] = [-5.0, c.ball_radius, 0.0]
            for i in range(c.n_boxes):
                q[3 * (i + 1) : 3 * (i + 2)] = [0.0, h + 2 * h * i, 0.0]
        else:
            q[0:7] = [-5.0, 0.0, c.ball_radius, 1, 0, 0, 0]
            for i in range(c.n_boxes):
                q[7 * (i + 1) : 7 * (i + 2)] = [0.0, 0.0, h + 2 * h * i, 1, 0, 0, 0]
        return q

    def _rest_from(self, settled: FloatArray) -> FloatArray:
        """The rest ``qpos [nq]`` layouts translate, from the settled canonical one."""
        c = self.config
        rest = settled
        rest[0] += 5.0  # the ball's horizontal offset is added per layout
        if self.dims == 2:
            for i in range(c.n_boxes):
                rest[3 * (i + 1)] -= rest[3]  # keep the tower's horizontal offset exactly 0
                rest[3 * (i + 1) + 2] = 0.0
            rest[2] = 0.0
        else:
            for i in range(c.n_boxes):
                rest[7 * (i + 1) : 7 * (i + 1) + 2] -= rest[7:9].copy()
        return np.asarray(rest, dtype=float)


def _distance_for_gap(direction: FloatArray, half: float, clearance: FloatArray) -> FloatArray:
    """Distance along unit ``direction [B, 2]`` from a square's centre to where a point is
    ``clearance [B]`` from the square ``[-half, half]^2`` (bisection, exact to 1e-9 m)."""
    lo = np.zeros(len(direction))
    hi = np.full(len(direction), half * np.sqrt(2) + clearance + 1.0)
    for _ in range(60):
        mid = (lo + hi) / 2
        point = np.abs(direction * mid[:, None]) - half
        dist = np.linalg.norm(np.maximum(point, 0.0), axis=-1)
        inside = dist < clearance
        lo = np.where(inside, mid, lo)
        hi = np.where(inside, hi, mid)
    return np.asarray(hi, dtype=float)


def _one_push(name: str, horizon: int | None) -> None:
    if horizon not in (None, 1):
        raise ValueError(f"horizon must be 1 in {name} (its action is one push), got {horizon}")


def make_tower2d(horizon: int | None = None) -> TowerEnv:
    """The paper's planar scene (one push: ``horizon`` may only be 1)."""
    _one_push("tower2d", horizon)
    return TowerEnv("tower2d", TowerConfig(dims=2))


def make_tower3d(horizon: int | None = None) -> TowerEnv:
    """The same objects in 3-D (one push: ``horizon`` may only be 1)."""
    _one_push("tower3d", horizon)
    return TowerEnv("tower3d", TowerConfig(dims=3))


def tower_variant(name: str, config: TowerConfig) -> Callable[[int | None], TowerEnv]:
    """A factory of ``horizon`` for the tower scene variant ``name`` (``tower2d-boxes5``: five boxes).

    Same action space, rows of the same categories (one more box row per box), its own name.
    """

    def make(horizon: int | None = None) -> TowerEnv:
        _one_push(name, horizon)
        return TowerEnv(name, config)

    make.__doc__ = f"The tower variant {name!r} (one push: ``horizon`` may only be 1)."
    return make
