"""The paper's Fig. 1b scene: a two-joint arm in the table's plane pushing a sphere that slides on the table."""

from __future__ import annotations

import dataclasses
import math

import numpy as np

from mpcu.envs._arm import ArmConfig, ArmEnv
from mpcu.envs.base import Camera, Row, ViewHints, mjcf_head
from mpcu.state import Category, FloatArray

GRAVITY = 9.81


@dataclasses.dataclass(frozen=True, kw_only=True)
class Arm2dConfig(ArmConfig):
    """Geometry, dynamics, limits and layout ranges of ``arm2d`` (timing and noise in :class:`ArmConfig`)."""

    link_lengths: tuple[float, float] = (0.3, 0.25)
    """Shoulder-to-elbow and elbow-to-fingertip lengths, metres (reach 0.55 m)."""
    link_radius: float = 0.02
    """Radius of both capsule links, metres; their axes are level with the sphere's centre."""
    link_masses: tuple[float, float] = (0.5, 0.3)
    """Masses of the two links, kg."""
    damping: tuple[float, float] = (0.4, 0.2)
    """Joint damping, N m s/rad: a torque ``tau`` turns a free joint at about ``tau / damping`` rad/s."""
    armature: float = 0.005
    """Rotor inertia added to each joint, kg m^2."""
    joint_range: tuple[tuple[float, float], ...] = ((-2.6, 2.6), (-2.6, 2.6))
    """Range (limit) of each joint, radians."""
    start_range: tuple[tuple[float, float], ...] = ((-2.2, 2.2), (-2.2, 2.2))
    """Initial joint angles are uniform in these (a safe part of the range), radians."""
    torque_limits: tuple[float, float] = (2.0, 1.0)
    """Largest torque of the shoulder and the elbow motor, N m (exact in float32, as the sampler clips in it)."""
    sphere_radius: float = 0.05
    """Sphere radius, metres (its row size is the diameter)."""
    sphere_mass: float = 0.2
    """Sphere mass, kg."""
    sliding_friction: float = 0.3
    """Table-sphere friction coefficient: each slide joint has Coulomb friction ``mu m g`` (MuJoCo frictionloss)."""
    contact_friction: float = 0.5
    """Friction between the arm and the sphere."""
    sphere_distance: tuple[float, float] = (0.15, 0.5)
    """The sphere's centre is uniform in this range of distances from the shoulder, metres."""
    sphere_bearing: float = 2.6
    """The sphere's bearing from the x axis is uniform in ``[-bearing, bearing]``, radians."""
    max_push: float = 4.0
    """Largest fingertip push the 3-D scene's drag maps to torques, newtons: about what saturates the elbow
    (1 N m over its 0.25 m link)."""


class Arm2dEnv(ArmEnv):
    """Two hinges about z (shoulder, elbow) drive capsule links that push a planar sphere ("puck")."""

    def __init__(self, name: str, config: Arm2dConfig) -> None:
        self.arm_config = config
        view = ViewHints(
            planar=True, plane_normal=(0.0, 0.0, 1.0), actuated_body="link2", focus=("sphere",),
            initial_action="torques", action_axes=None,
            cameras=(Camera(name="top", direction=_unit((0.0, -0.05, 1.0)), distance=1.6),
                     Camera(name="oblique", direction=_unit((0.45, -0.75, 0.9)), distance=1.6)),
            interactive=True,
        )
        sphere = Row(name="sphere", kind="body", category=int(Category.BALL), size=2 * config.sphere_radius,
                     body="sphere")
        super().__init__(name, config, _build_mjcf(name, config), objects=(sphere,), fields={"sphere": ("sphere",)},
                         view=view)

    def propose_layouts(self, n: int, generator: np.random.Generator) -> dict[str, FloatArray]:
        """Joints uniform in ``start_range``; the sphere uniform in distance and bearing from the shoulder."""
        c = self.arm_config
        lo, hi = np.asarray(c.start_range).T
        joints = generator.uniform(lo, hi, size=(n, 2))
        distance = generator.uniform(*c.sphere_distance, size=n)
        bearing = generator.uniform(-c.sphere_bearing, c.sphere_bearing, size=n)
        return {"joints": joints, "sphere": distance[:, None] * np.stack([np.cos(bearing), np.sin(bearing)], -1)}


def _unit(v: tuple[float, float, float]) -> tuple[float, float, float]:
    n = math.sqrt(sum(x * x for x in v))
    return (v[0] / n, v[1] / n, v[2] / n)


def _build_mjcf(name: str, c: Arm2dConfig) -> str:
    z, r = c.sphere_radius, c.link_radius
    (l1, l2), (m1, m2), (d1, d2), (t1, t2) = c.link_lengths, c.link_masses, c.damping, c.torque_limits
    (lo1, hi1), (lo2, hi2) = c.joint_range
    slide_friction = c.sliding_friction * c.sphere_mass * GRAVITY
    # Collision bits: the links (contype 2) hit the sphere (conaffinity 2) and nothing else; the
    # sphere slides on joint friction, not on contacts with the table.
    arm_geom = f'contype="2" conaffinity="0" friction="{c.contact_friction} 0.005 0.0001" rgba="0.3 0.3 0.35 1"'
    joint = f'type="hinge" axis="0 0 1" limited="true" armature="{c.armature}"'
    return f"""{mjcf_head(name, c.timestep)}
  <worldbody>
    <light pos="0 -1 2" dir="0 0.5 -1"/>
    <geom name="table" type="plane" size="0 0 0.05" contype="1" conaffinity="1" rgba="0.8 0.8 0.8 1"/>
    <geom name="base" type="cylinder" size="0.04 {z / 2}" pos="0 0 {z / 2}" contype="0" conaffinity="0"
      rgba="0.2 0.2 0.2 1"/>
    <body name="link1" pos="0 0 {z}" gravcomp="1">
      <joint name="shoulder" {joint} range="{lo1} {hi1}" damping="{d1}"/>
      <geom name="link1" type="capsule" fromto="0 0 0 {l1} 0 0" size="{r}" mass="{m1}" {arm_geom}/>
      <body name="link2" pos="{l1} 0 0" gravcomp="1">
        <joint name="elbow" {joint} range="{lo2} {hi2}" damping="{d2}"/>
        <geom name="link2" type="capsule" fromto="0 0 0 {l2} 0 0" size="{r}" mass="{m2}" {arm_geom}/>
        <site name="fingertip" pos="{l2} 0 0" size="0.01"/>
      </body>
    </body>
    <body name="sphere" pos="0 0 {z}">
      <joint name="sphere_x" type="slide" axis="1 0 0" frictionloss="{slide_friction:.6g}"/>
      <joint name="sphere_y" type="slide" axis="0 1 0" frictionloss="{slide_friction:.6g}"/>
      <joint name="sphere_yaw" type="hinge" axis="0 0 1" frictionloss="{slide_friction * z / 2:.6g}"/>
      <geom name="sphere" type="sphere" size="{z}" mass="{c.sphere_mass}" contype="0" conaffinity="2"
        friction="{c.contact_friction} 0.005 0.0001" rgba="0.2 0.4 0.9 1"/>
    </body>
  </worldbody>
  <actuator>
    <motor name="shoulder" joint="shoulder" gear="1" ctrllimited="true" ctrlrange="{-t1} {t1}"/>
    <motor name="elbow" joint="elbow" gear="1" ctrllimited="true" ctrlrange="{-t2} {t2}"/>
  </actuator>
</mujoco>
"""


def make_arm2d(horizon: int | None = None) -> Arm2dEnv:
    """The paper's planar arm scene (Fig. 1b); ``horizon``: action steps per scenario (default 20, one second)."""
    return Arm2dEnv("arm2d", Arm2dConfig() if horizon is None else Arm2dConfig(action_steps=horizon))
