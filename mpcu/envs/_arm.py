"""Shared machinery of the torque-driven arm scenes: joint and object rows, layouts, overlap checks, export."""

from __future__ import annotations

import dataclasses
import threading
from typing import Any

import mujoco
import numpy as np

from mpcu.envs.actions import ActionSpace, held_ctrl
from mpcu.envs.base import (
    BoolArray,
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
from mpcu.state import (
    ANGVEL,
    CATEGORY,
    JOINT_DQ,
    JOINT_Q,
    LINVEL,
    N_FEATURES,
    POS,
    RPY,
    Category,
    FloatArray,
    quat_to_matrix,
    quat_to_rpy,
)

TABLE, ARM = 0, 1
"""Overlap groups of geoms: the table (and every fixed geom), the arm, then one per object layout field."""
SETTLE_SECONDS = 1.0
"""Seconds the canonical scene is simulated with zero torques before its resting pose is recorded."""


@dataclasses.dataclass(frozen=True, kw_only=True)
class ArmConfig:
    """Timing, random torques and layout clearance shared by the arm scenes."""

    timestep: float = 0.002
    """MuJoCo's physics step, seconds (``implicitfast`` integrator)."""
    control_dt: float = 0.05
    """Seconds per control step; action step ``k`` holds its torques over control step ``k``."""
    action_steps: int = 20
    """``H = T``: action steps per scenario (hold 1): one second at the default ``control_dt``."""
    noise_beta: float = 2.0
    """Colour of random torques along ``H`` (power ``~ 1/f^beta``): smooth sweeps, not jitter."""
    noise_scale: float = 0.5
    """Standard deviation of random torques, as a fraction of each joint's limit (then clipped)."""
    gap: float = 0.01
    """Smallest clearance, metres, between the arm, the objects and (3-D) the table in sampled layouts."""
    max_tries: int = 200
    """Rejection-sampling rounds before :meth:`ArmEnv.sample_layouts` gives up."""
    max_push: float = 5.0
    """Largest end-effector push, newtons, that :meth:`ArmEnv.push_to_torques` maps (the 3-D scene's drag)."""
    push_decay: float = 0.8
    """Each action step of a push's torques is this fraction of the step before (``0.8``: the push fades over
    about five control steps, a quarter second, rather than sweeping the arm into its joint limits)."""


def end_effector_point(model: mujoco.MjModel, body: int) -> FloatArray:
    """``[3]`` the end effector's point in ``body``'s frame: its first site (``fingertip``), else the far end of its
    first geom along that geom's x axis (``arm3d``'s hand)."""
    for s in range(model.nsite):
        if int(model.site_bodyid[s]) == body:
            return np.array(model.site_pos[s], dtype=float)
    for g in range(model.ngeom):
        if int(model.geom_bodyid[g]) == body:
            rot = np.zeros(9)
            mujoco.mju_quat2Mat(rot, model.geom_quat[g])
            centre, half = model.geom_aabb[g, :3], model.geom_aabb[g, 3:]
            return np.asarray(model.geom_pos[g] + rot.reshape(3, 3) @ (centre + np.array([half[0], 0.0, 0.0])))
    raise ValueError(f"body {model.body(body).name!r} has neither a site nor a geom to push with")


class ArmEnv(SceneFacts):
    """A fixed-base arm driven by joint torques, on a table with objects to push.

    Subclasses write the MJCF (motors in joint order, objects at far-away canonical places) and
    propose layouts; this class derives rows, the action space, resting poses, overlap checks,
    measurement and the export from the compiled model. Rows: the joints (actuator order), then
    ``objects``. ``fields`` maps each object layout field (an ``(x, y)`` on the table) to its bodies.
    """

    translation_dims = 0

    def __init__(self, name: str, config: ArmConfig, mjcf: str, *, objects: tuple[Row, ...],
                 fields: dict[str, tuple[str, ...]], view: ViewHints) -> None:
        self.name, self.config, self.mjcf, self.view = name, config, mjcf, view
        self.model = m = mujoco.MjModel.from_xml_string(mjcf)
        self.timestep = float(m.opt.timestep)
        self.control_dt = config.control_dt
        jids = [int(m.actuator_trnid[i, 0]) for i in range(m.nu)]
        self.joint_names = tuple(str(m.joint(j).name) for j in jids)
        self.actuator_names = tuple(str(m.actuator(i).name) for i in range(m.nu))
        self.torque_limits = tuple(float(m.actuator_ctrlrange[i, 1]) for i in range(m.nu))
        self.joint_ranges = tuple((float(m.jnt_range[j, 0]), float(m.jnt_range[j, 1])) for j in jids)
        self.action_space = ActionSpace(
            horizon=config.action_steps, dim=m.nu, hold=1, steps=config.action_steps, shape="box",
            limit=self.torque_limits, names=self.joint_names, unit="N m",
            noise_beta=config.noise_beta, noise_scale=config.noise_scale,
        )
        self.arm_bodies = tuple(str(m.body(int(m.jnt_bodyid[j])).name) for j in jids)
        joints = tuple(Row(name=n, kind="joint", category=int(Category.JOINT), size=1.0, body=b)
                       for n, b in zip(self.joint_names, self.arm_bodies, strict=True))
        self.rows: tuple[Row, ...] = joints + objects
        self.targets = tuple(range(len(joints), len(self.rows)))
        self.actuated: tuple[int, ...] = tuple(range(len(joints)))
        self.object_bodies = tuple(r.body for r in objects)
        self.fields = fields
        self.layout_fields = {"joints": m.nu, **{f: 2 for f in fields}}
        self._jq = np.asarray([m.jnt_qposadr[j] for j in jids])
        self._jv = np.asarray([m.jnt_dofadr[j] for j in jids])
        # Per object: (qpos address, dof address, free joint?, body position in its parent).
        self._objects: list[tuple[int, int, bool, FloatArray]] = []
        for body in self.object_bodies:
            b = m.body(body).id
            j = int(m.body_jntadr[b])
            free = int(m.jnt_type[j]) == int(mujoco.mjtJoint.mjJNT_FREE)
            if not free and np.any(m.body_pos[b][:2] != 0):
                raise ValueError(f"puck {body!r} must sit at x = y = 0 in the MJCF (its slides are world x, y)")
            self._objects.append((int(m.jnt_qposadr[j]), int(m.jnt_dofadr[j]), free, np.array(m.body_pos[b])))
        self._arm_geoms = geoms_of(m, self.arm_bodies)
        self._object_geoms = geoms_of(m, self.object_bodies)
        self._group = np.full(m.ngeom, TABLE)
        self._group[list(self._arm_geoms)] = ARM
        for k, bodies in enumerate(fields.values()):
            self._group[list(geoms_of(m, bodies))] = ARM + 1 + k
        self._group_names = ("table", "joints", *fields)
        # A copy whose geoms report contacts within `gap`: what sampled layouts must keep clear of.
        self._gap_model = mujoco.MjModel.from_xml_string(mjcf)
        self._gap_model.geom_margin[:] = config.gap
        self._rest = self._settle()
        self._link_ids = np.asarray([m.body(b).id for b in self.arm_bodies])
        self._tip_body = int(m.body(view.actuated_body).id)
        self._tip_point = end_effector_point(m, self._tip_body)
        self._scratch = threading.local()  # one MjData per thread for kinematics: scenes are shared by every thread

    # -- layouts -------------------------------------------------------------------------
    def propose_layouts(self, n: int, generator: np.random.Generator) -> dict[str, FloatArray]:
        """Candidate layouts, each field ``[n, width]``, before the overlap test (a subclass's ranges)."""
        raise NotImplementedError

    def sample_layouts(self, n: int, *, generator: np.random.Generator) -> Layout:
        """Random layouts from :meth:`propose_layouts`, redrawn until nothing is within ``gap`` of another thing."""
        arrays = self.propose_layouts(n, generator)
        todo = np.arange(n)
        for _ in range(self.config.max_tries):
            clash = self._clashes(Layout({k: v[todo] for k, v in arrays.items()}), self._gap_model, self.config.gap)
            todo = todo[[c is not None for c in clash]]
            if todo.size == 0:
                return Layout(arrays)
            for k, v in self.propose_layouts(todo.size, generator).items():
                arrays[k][todo] = v
        raise RuntimeError(f"{self.name}: no free layout for {todo.size} case(s) in {self.config.max_tries} tries")

    def validate_layout(self, layout: Layout) -> None:
        """Raise ``ValueError`` naming the field: malformed, a joint past its range, or overlapping things."""
        check_layout_fields(layout, self.layout_fields)
        q = layout["joints"]
        lo, hi = np.asarray(self.joint_ranges).T
        bad = np.argwhere((q < lo - 1e-12) | (q > hi + 1e-12))
        if bad.size:
            i, j = (int(x) for x in bad[0])
            raise ValueError(f"case {i}: joints[{j}] ({self.joint_names[j]}) is {q[i, j]:.4g} rad, "
                             f"past the joint range [{lo[j]:.4g}, {hi[j]:.4g}]")
        for i, clash in enumerate(self._clashes(layout, self.model, -1e-9)):
            if clash is not None:
                raise ValueError(f"case {i}: {clash}")

    def initial_qpos_qvel(self, layout: Layout) -> tuple[FloatArray, FloatArray]:
        """Resting ``qpos [B, nq]``, zero ``qvel [B, nv]``: the settled objects moved to the layout's places."""
        b = len(layout)
        qpos = np.tile(self._rest, (b, 1))
        qpos[:, self._jq] = layout["joints"]
        for field, bodies in self.fields.items():
            for body in bodies:
                adr = self._objects[self.object_bodies.index(body)][0]
                qpos[:, adr : adr + 2] += layout[field]
        return qpos, np.zeros((b, self.model.nv))

    # -- state, actions, outcomes ----------------------------------------------------------
    def object_states(self, qpos: FloatArray, qvel: FloatArray) -> FloatArray:
        """Rows ``[B, N, 13]``: joints ``(q, dq)``; pucks ``(x, y, z0, yaw)``; free bodies as in ``tower3d``."""
        b, nj = qpos.shape[0], len(self.joint_names)
        out = np.zeros((b, self.n_objects, N_FEATURES))
        out[:, :nj, JOINT_Q] = qpos[:, self._jq]
        out[:, :nj, JOINT_DQ] = qvel[:, self._jv]
        for i, (qa, va, free, pos0) in enumerate(self._objects, start=nj):
            if free:
                q, v = qpos[:, qa : qa + 7], qvel[:, va : va + 6]
                out[:, i, POS], out[:, i, LINVEL], out[:, i, RPY] = q[:, :3], v[:, :3], quat_to_rpy(q[:, 3:])
                # Free-joint angular velocity is in the body frame; the state is world-frame.
                out[:, i, ANGVEL] = np.einsum("bij,bj->bi", quat_to_matrix(q[:, 3:]), v[:, 3:])
            else:  # a puck: slide x, slide y, hinge z
                out[:, i, 0:2] = pos0[:2] + qpos[:, qa : qa + 2]
                out[:, i, 2] = pos0[2]
                out[:, i, 3:5] = qvel[:, va : va + 2]
                out[:, i, 8] = np.mod(qpos[:, qa + 2] + np.pi, 2 * np.pi) - np.pi
                out[:, i, 11] = qvel[:, va + 2]
        out[..., CATEGORY] = np.asarray(self.categories, dtype=float)
        return out

    def to_ctrl(self, action: FloatArray) -> FloatArray:
        """Torques ``[B, T * steps_per_control, nu]``: action step ``k`` held over control step ``k``."""
        return held_ctrl(self.action_space, action, self.steps_per_control)

    def extra_events(self, states: FloatArray) -> dict[str, BoolArray]:
        """Scene events besides ``contact``, each ``[B]``, from states ``[B, T + 1, N, F]``."""
        return {}

    def measure(self, states: FloatArray, qpos: FloatArray) -> Outcome:
        """Objects moved; ``contact``: an arm geom touched an object geom at a recorded instant."""
        events = {"contact": contact_between(self.model, qpos, self._arm_geoms, self._object_geoms),
                  **self.extra_events(states)}
        return displacement_outcome(self.rows, self.targets, states, events)

    def export(self) -> dict[str, Any]:
        """The MJCF, rows, joint/actuator order, limits, timing, layout fields and the replay recipe (JSON)."""
        spc = self.steps_per_control
        return {
            "name": self.name,
            "mjcf": self.mjcf,
            "rows": [dataclasses.asdict(r) for r in self.rows],
            "joints": list(self.joint_names),
            "actuators": list(self.actuator_names),
            "torque_limits": list(self.torque_limits),
            "joint_ranges": [list(r) for r in self.joint_ranges],
            "timestep": self.timestep,
            "control_dt": self.control_dt,
            "steps_per_control": spc,
            "horizon": self.horizon,
            "physics_steps": self.action_space.steps * spc,
            "ctrl_schedule": (f"action step k (k = 0..{self.action_space.horizon - 1}, hold 1) sets data.ctrl to "
                              f"action[k] (N m, actuator order) for physics steps [k*{spc}, (k+1)*{spc})"),
            "action_space": self.action_space.describe(),
            "action_semantics": (
                f"The action [H={self.action_space.horizon}, A={self.model.nu}] is each joint's motor torque in N m "
                "(actuator order, |a_i| <= torque_limits[i]); a positive torque turns its joint's angle up."),
            "added_to_actions": ("nothing: gravity compensation is MuJoCo's gravcomp=\"1\" on every arm body, "
                                 "in the MJCF; ctrl is exactly the action's joint torques"),
            "object_bodies": list(self.object_bodies),
            "object_sizes": {r.body: r.size for r in self.rows[len(self.joint_names):]},
            "layout_fields": self.layout_fields,
            "replay": (
                "Load `mjcf`, set qpos/qvel from a case, then for each action step k set data.ctrl = action[k] "
                "and call mj_step `steps_per_control` times; the state after action step k is the recorded "
                "state k + 1 (horizon / timestep mj_step calls in all)."
            ),
        }

    # -- the end effector: kinematics and the 3-D scene's push --------------------------------
    @property
    def max_push(self) -> float:
        """The largest end-effector push :meth:`push_to_torques` maps, newtons."""
        return self.config.max_push

    def forward_kinematics(self, states: FloatArray) -> tuple[FloatArray, FloatArray, FloatArray]:
        """Where the arm is for the joint rows of object states ``[..., N, F]`` (MuJoCo's ``mj_kinematics``).

        Only the joint rows' angles are read, so the dynamics model's predicted rows work as MuJoCo's do.

        Returns:
            ``(positions [..., L, 3], orientations [..., L, 4], tips [..., 3])``: the world pose of each of
            :attr:`arm_bodies` (quaternions ``w, x, y, z``) and the end effector's point (``arm2d``'s
            ``fingertip`` site, the far end of ``arm3d``'s hand).
        """
        s = np.asarray(states, dtype=float)
        lead = s.shape[:-2]
        q = s.reshape(-1, *s.shape[-2:])[:, : len(self.joint_names), JOINT_Q]
        m = self.model
        data = self._kinematics_data()
        data.qpos[:] = self._rest
        n, links = len(q), len(self._link_ids)
        pos, quat, tip = np.empty((n, links, 3)), np.empty((n, links, 4)), np.empty((n, 3))
        for i in range(n):
            data.qpos[self._jq] = q[i]
            mujoco.mj_kinematics(m, data)
            pos[i], quat[i] = data.xpos[self._link_ids], data.xquat[self._link_ids]
            tip[i] = data.xpos[self._tip_body] + data.xmat[self._tip_body].reshape(3, 3) @ self._tip_point
        return pos.reshape(*lead, links, 3), quat.reshape(*lead, links, 4), tip.reshape(*lead, 3)

    def kinematic_chain(self) -> tuple[float, ...]:
        """The arm's chain as :mod:`mpcu.learn.kinematics` takes it (its docstring): one link per joint row, in row
        order, then the end effector's point; a link whose parent is not a joint's body is placed by that parent's
        world pose at rest (a fixed mount)."""
        m = self.model
        data = self._kinematics_data()
        data.qpos[:] = self._rest
        mujoco.mj_kinematics(m, data)
        ids = [int(i) for i in self._link_ids]
        chain: list[float] = []
        for row, body in enumerate(ids):
            parent = int(m.body_parentid[body])
            offset, quat = np.array(m.body_pos[body], dtype=float), np.array(m.body_quat[body], dtype=float)
            if parent in ids[:row]:
                link_parent = ids.index(parent)
            elif parent in ids:
                raise ValueError(f"{self.name}: joint row {row}'s body comes before its parent's")
            else:  # fixed to the world: fold the parent's pose at rest into the offset
                link_parent = -1
                rot = data.xmat[parent].reshape(3, 3)
                offset = data.xpos[parent] + rot @ offset
                composed = np.zeros(4)
                mujoco.mju_mulQuat(composed, data.xquat[parent], quat)
                quat = composed
            j = int(m.body_jntadr[body])
            if int(m.body_jntnum[body]) != 1 or int(m.jnt_type[j]) != int(mujoco.mjtJoint.mjJNT_HINGE):
                raise ValueError(f"{self.name}: body {m.body(body).name!r} must have one hinge joint")
            chain += [link_parent, row, float(m.qpos0[m.jnt_qposadr[j]]), *offset, *quat, *m.jnt_pos[j],
                      *m.jnt_axis[j]]
        chain += [ids.index(self._tip_body), -1, 0.0, *self._tip_point, 1.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0,
                  0.0, 0.0, 1.0]
        return tuple(float(v) for v in chain)

    def _kinematics_data(self) -> mujoco.MjData:
        """This thread's scratch ``MjData`` (making one costs ~0.5 ms on ``arm3d``, more than the kinematics)."""
        data: mujoco.MjData | None = getattr(self._scratch, "data", None)
        if data is None:
            data = self._scratch.data = mujoco.MjData(self.model)
        return data

    def push_to_torques(self, layout: Layout, push: FloatArray) -> FloatArray:
        """The torque sequence of an end-effector push: what a person drags in the 3-D scene.

        A push ``p`` (newtons, world frame, at the end effector's point) becomes the joint torques that exert it
        there in the layout's starting pose, fading over the horizon (the transpose-Jacobian map of
        operational-space control, Khatib 1987):
        ``tau_k = clip(push_decay**k * J(q0)^T p, -torque_limits, torque_limits)`` for ``k = 0 .. H - 1``, with
        ``J(q0)`` the point's ``[3, A]`` translational Jacobian (MuJoCo's ``mj_jac``) and ``p`` first shortened
        to :attr:`max_push` when longer. Only the part of ``p`` the joints can exert acts (in ``arm2d``, the
        table's plane). Clipping keeps each joint in its bound; a push that saturates a joint turns a little
        off its direction.

        Args:
            layout: ``B`` layouts; their joint angles are ``q0``.
            push: ``[B, 3]`` world forces at the end effector, newtons (``[3]``: the same for every layout).

        Returns:
            ``[B, H, A]`` torques in N m, inside the action space's bounds.

        Raises:
            ValueError: a push is not three finite numbers.
        """
        p = np.broadcast_to(np.asarray(push, dtype=float), (len(layout), 3)) if np.ndim(push) == 1 else \
            np.asarray(push, dtype=float)
        if p.shape != (len(layout), 3) or not np.all(np.isfinite(p)):
            raise ValueError(f"push must be {len(layout)} finite world vectors of 3 numbers, got shape {p.shape}")
        norm = np.linalg.norm(p, axis=-1, keepdims=True)
        p = p * np.minimum(1.0, self.max_push / np.maximum(norm, 1e-12))
        qpos, _ = self.initial_qpos_qvel(layout)
        m = self.model
        data = mujoco.MjData(m)
        jacp = np.zeros((3, m.nv))
        space = self.action_space
        decay = self.config.push_decay ** np.arange(space.horizon)  # [H]
        limits = np.asarray(self.torque_limits)
        out = np.empty((len(layout), space.horizon, space.dim))
        for i in range(len(layout)):
            data.qpos[:] = qpos[i]
            mujoco.mj_kinematics(m, data)
            mujoco.mj_comPos(m, data)
            point = data.xpos[self._tip_body] + data.xmat[self._tip_body].reshape(3, 3) @ self._tip_point
            mujoco.mj_jac(m, data, jacp, None, point, self._tip_body)
            tau = jacp[:, self._jv].T @ p[i]  # [A]
            out[i] = np.clip(decay[:, None] * tau[None, :], -limits, limits)
        return out

    # -- internals -----------------------------------------------------------------------
    def _clashes(self, layout: Layout, model: mujoco.MjModel, limit: float) -> list[str | None]:
        """Per case, the first pair of things nearer than ``limit`` metres (``model``'s margins must reach it)."""
        qpos, _ = self.initial_qpos_qvel(layout)
        data = mujoco.MjData(model)
        out: list[str | None] = []
        for q in qpos:
            data.qpos[:] = q
            mujoco.mj_kinematics(model, data)
            mujoco.mj_collision(model, data)
            n = data.ncon
            ga, gb = self._group[data.contact.geom[:n, 0]], self._group[data.contact.geom[:n, 1]]
            lo, hi = np.minimum(ga, gb), np.maximum(ga, gb)
            bad = np.nonzero((lo != hi) & ((lo != TABLE) | (hi == ARM)) & (data.contact.dist[:n] < limit))[0]
            if not bad.size:
                out.append(None)
            elif lo[bad[0]] == TABLE:
                out.append("joints put the arm into the table")
            else:
                out.append(f"{self._group_names[hi[bad[0]]]} overlaps the "
                           f"{'arm' if lo[bad[0]] == ARM else self._group_names[lo[bad[0]]]}")
        return out

    def _settle(self) -> FloatArray:
        """Rest the objects at their MJCF places with zero torques, the arm not colliding meanwhile.

        Returns ``qpos [nq]`` with the joint angles zero and each field's objects relative to the
        field's first body, whose ``(x, y)`` is exactly 0: layouts add their ``(x, y)``.
        """
        model = mujoco.MjModel.from_xml_string(self.mjcf)
        arm = list(self._arm_geoms)
        model.geom_contype[arm] = 0
        model.geom_conaffinity[arm] = 0
        data = mujoco.MjData(model)
        mujoco.mj_forward(model, data)
        for _ in range(round(SETTLE_SECONDS / self.timestep)):
            mujoco.mj_step(model, data)
        rest = np.array(data.qpos, dtype=float)
        rest[self._jq] = 0.0
        for bodies in self.fields.values():
            adrs = [self._objects[self.object_bodies.index(b)][0] for b in bodies]
            origin = rest[adrs[0] : adrs[0] + 2].copy()
            for a in adrs:
                rest[a : a + 2] -= origin
        return rest
