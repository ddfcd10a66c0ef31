"""A five-joint 3-D arm on a table with a sphere, a tower of three stacked boxes and a cylinder to push."""

from __future__ import annotations

import dataclasses

import numpy as np

from mpcu.envs._arm import ArmConfig, ArmEnv
from mpcu.envs.base import BoolArray, Camera, Row, ViewHints, mjcf_head
from mpcu.state import Category, FloatArray

JOINTS = ("base_yaw", "shoulder", "elbow", "wrist_pitch", "wrist_roll")
"""Joint (and motor) order: yaw about z, three pitches about the links' y axes, roll about the hand's axis."""


@dataclasses.dataclass(frozen=True, kw_only=True)
class Arm3dConfig(ArmConfig):
    """Geometry, dynamics, limits and layout ranges of ``arm3d`` (timing and noise in :class:`ArmConfig`)."""

    timestep: float = 0.005
    """MuJoCo's physics step, seconds (``implicitfast``): 10 per control step, fast enough for 50k scenarios."""

    shoulder_height: float = 0.25
    """Height of the shoulder axis above the table, metres (the top of the yawing column)."""
    column_radius: float = 0.04
    """Radius of the yawing column, metres."""
    link_lengths: tuple[float, float, float] = (0.3, 0.25, 0.08)
    """Upper arm, forearm and wrist lengths, metres; the hand (a paddle) adds ``2 * hand_size[0]``."""
    link_radii: tuple[float, float, float] = (0.03, 0.025, 0.02)
    """Capsule radii of the upper arm, forearm and wrist, metres."""
    hand_size: tuple[float, float, float] = (0.04, 0.035, 0.01)
    """Half sizes of the box-shaped hand along its axis, across and through, metres: the roll turns it."""
    masses: tuple[float, float, float, float, float] = (1.0, 0.6, 0.4, 0.15, 0.1)
    """Masses of the column, upper arm, forearm, wrist and hand, kg."""
    damping: tuple[float, float, float, float, float] = (1.0, 1.0, 0.5, 0.15, 0.03)
    """Joint damping, N m s/rad, in joint order."""
    armature: float = 0.01
    """Rotor inertia added to each joint, kg m^2."""
    joint_range: tuple[tuple[float, float], ...] = ((-2.9, 2.9), (-1.6, 1.3), (-2.5, 2.5), (-2.0, 2.0),
                                                    (-3.0, 3.0))
    """Range (limit) of each joint, radians; a positive pitch lowers the link beyond it."""
    start_range: tuple[tuple[float, float], ...] = ((-2.6, 2.6), (-1.0, -0.3), (0.3, 1.6), (-1.0, 1.0),
                                                    (-1.5, 1.5))
    """Initial joint angles are uniform in these (arm raised, elbow bent), radians."""
    torque_limits: tuple[float, float, float, float, float] = (4.0, 5.0, 2.5, 0.75, 0.25)
    """Largest motor torque of each joint, N m (exact in float32: sampled actions are clipped to float32 bounds)."""
    sphere_radius: float = 0.04
    """Sphere radius, metres (its row size is the diameter)."""
    sphere_mass: float = 0.1
    """Sphere mass, kg."""
    box_edge: float = 0.06
    """Edge of each of the tower's three cubic boxes, metres (their row size)."""
    box_mass: float = 0.08
    """Mass of each box, kg."""
    cylinder_size: tuple[float, float] = (0.035, 0.05)
    """Upright cylinder's radius and half height, metres (its row size is the diameter)."""
    cylinder_mass: float = 0.12
    """Cylinder mass, kg."""
    friction: float = 0.6
    """Sliding friction of every geom."""
    rolling_friction: float = 0.005
    """Rolling friction of the sphere, metres: a pushed sphere rolls a while and stops."""
    object_distance: tuple[float, float] = (0.25, 0.55)
    """Each object's centre is uniform in this range of distances from the base axis, metres."""
    object_bearing: float = 1.0
    """Each object's bearing is the arm's initial base yaw plus a uniform ``[-bearing, bearing]``, radians."""
    max_push: float = 10.0
    """Largest hand push the 3-D scene's drag maps to torques, newtons: about what saturates the shoulder
    (5 N m) with the arm half stretched."""


class Arm3dEnv(ArmEnv):
    """A yaw-pitch-pitch-pitch-roll arm among a sphere, a three-box tower and a cylinder."""

    def __init__(self, name: str, config: Arm3dConfig) -> None:
        self.arm_config = config
        boxes = tuple(f"box{i}" for i in range(3))
        self.box_bodies = boxes
        objects = (
            Row(name="sphere", kind="body", category=int(Category.BALL), size=2 * config.sphere_radius, body="sphere"),
            *(Row(name=b, kind="body", category=int(Category.BOX), size=config.box_edge, body=b) for b in boxes),
            Row(name="cylinder", kind="body", category=int(Category.CYLINDER), size=2 * config.cylinder_size[0],
                body="cylinder"),
        )
        view = ViewHints(
            planar=False, plane_normal=None, actuated_body="hand", focus=("sphere", *boxes, "cylinder"),
            initial_action="torques", action_axes=None,
            cameras=(Camera(name="oblique", direction=(0.45, -0.75, 0.48), distance=1.8),
                     Camera(name="top", direction=(0.0, -0.05, 1.0), distance=2.0)),
            interactive=True,
        )
        fields = {"sphere": ("sphere",), "tower": boxes, "cylinder": ("cylinder",)}
        super().__init__(name, config, _build_mjcf(name, config), objects=objects, fields=fields, view=view)

    def propose_layouts(self, n: int, generator: np.random.Generator) -> dict[str, FloatArray]:
        """Joints uniform in ``start_range``; each object uniform in distance and bearing about the arm's yaw."""
        c = self.arm_config
        lo, hi = np.asarray(c.start_range).T
        out: dict[str, FloatArray] = {"joints": generator.uniform(lo, hi, size=(n, len(JOINTS)))}
        for field in ("sphere", "tower", "cylinder"):
            distance = generator.uniform(*c.object_distance, size=n)
            bearing = out["joints"][:, 0] + generator.uniform(-c.object_bearing, c.object_bearing, size=n)
            out[field] = distance[:, None] * np.stack([np.cos(bearing), np.sin(bearing)], -1)
        return out

    def extra_events(self, states: FloatArray) -> dict[str, BoolArray]:
        """``toppled``: the top box ended below half its starting height."""
        top_z = states[:, :, self.n_objects - 2, 2]
        return {"toppled": np.asarray(top_z[:, -1] < 0.5 * top_z[:, 0])}


def _build_mjcf(name: str, c: Arm3dConfig) -> str:
    (l1, l2, l3), (r1, r2, r3), (hx, hy, hz) = c.link_lengths, c.link_radii, c.hand_size
    m0, m1, m2, m3, m4 = c.masses
    e, (cr, ch) = c.box_edge / 2, c.cylinder_size
    ranges = [f'range="{lo} {hi}"' for lo, hi in c.joint_range]

    def joint(i: int, axis: str) -> str:
        return (f'<joint name="{JOINTS[i]}" type="hinge" axis="{axis}" limited="true" {ranges[i]} '
                f'damping="{c.damping[i]}" armature="{c.armature}"/>')

    # Collision bits: the arm (contype 2, conaffinity 1) hits the table and the objects, not itself;
    # the objects (contype 1, conaffinity 3) hit the table, each other and the arm.
    arm = 'contype="2" conaffinity="1" rgba="0.3 0.3 0.35 1"'
    obj = 'contype="1" conaffinity="3"'
    motors = "\n    ".join(f'<motor name="{j}" joint="{j}" gear="1" ctrllimited="true" ctrlrange="{-t} {t}"/>'
                           for j, t in zip(JOINTS, c.torque_limits, strict=True))
    boxes = "\n    ".join(
        f'<body name="box{i}" pos="0.8 0 {e + 2 * e * i}"><freejoint name="box{i}_free"/><geom name="box{i}" '
        f'type="box" size="{e} {e} {e}" mass="{c.box_mass}" {obj} rgba="0.85 0.45 0.2 1"/></body>'
        for i in range(3))
    return f"""{mjcf_head(name, c.timestep, c.friction)}
  <worldbody>
    <light pos="0 -1.5 2.5" dir="0 0.6 -1"/>
    <geom name="table" type="plane" size="0 0 0.05" contype="1" conaffinity="3" rgba="0.8 0.8 0.8 1"/>
    <body name="base" gravcomp="1">
      {joint(0, "0 0 1")}
      <geom name="column" type="cylinder" fromto="0 0 0.03 0 0 {c.shoulder_height}" size="{c.column_radius}"
        mass="{m0}" {arm}/>
      <body name="upper_arm" pos="0 0 {c.shoulder_height}" gravcomp="1">
        {joint(1, "0 1 0")}
        <geom name="upper_arm" type="capsule" fromto="0 0 0 {l1} 0 0" size="{r1}" mass="{m1}" {arm}/>
        <body name="forearm" pos="{l1} 0 0" gravcomp="1">
          {joint(2, "0 1 0")}
          <geom name="forearm" type="capsule" fromto="0 0 0 {l2} 0 0" size="{r2}" mass="{m2}" {arm}/>
          <body name="wrist" pos="{l2} 0 0" gravcomp="1">
            {joint(3, "0 1 0")}
            <geom name="wrist" type="capsule" fromto="0 0 0 {l3} 0 0" size="{r3}" mass="{m3}" {arm}/>
            <body name="hand" pos="{l3} 0 0" gravcomp="1">
              {joint(4, "1 0 0")}
              <geom name="hand" type="box" pos="{hx} 0 0" size="{hx} {hy} {hz}" mass="{m4}" {arm}/>
            </body>
          </body>
        </body>
      </body>
    </body>
    <body name="sphere" pos="0.8 0.4 {c.sphere_radius}"><freejoint name="sphere_free"/><geom name="sphere"
      type="sphere" size="{c.sphere_radius}" mass="{c.sphere_mass}" condim="6"
      friction="{c.friction} 0.005 {c.rolling_friction}" {obj} rgba="0.2 0.4 0.9 1"/></body>
    {boxes}
    <body name="cylinder" pos="0.8 -0.4 {ch}"><freejoint name="cylinder_free"/><geom name="cylinder"
      type="cylinder" size="{cr} {ch}" mass="{c.cylinder_mass}" {obj} rgba="0.3 0.7 0.3 1"/></body>
  </worldbody>
  <actuator>
    {motors}
  </actuator>
</mujoco>
"""


def make_arm3d(horizon: int | None = None) -> Arm3dEnv:
    """The 3-D arm scene; ``horizon``: action steps per scenario (default 20, one second)."""
    return Arm3dEnv("arm3d", Arm3dConfig() if horizon is None else Arm3dConfig(action_steps=horizon))
