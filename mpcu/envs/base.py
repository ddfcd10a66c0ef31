"""The scene contract every environment implements: action space, state rows, layouts, outcomes, view hints.

A scene owns every fact about itself, and every layer (data generation, training, planning,
evaluation, the lab) asks it instead of re-deriving one:

* :class:`ActionSpace` (:mod:`mpcu.envs.actions`): the action ``[B, H, A]``: ``H`` action steps of ``A`` numbers, their
  bounds (a norm ball for a force, a box for torques), projection, sampling, and how each action
  step maps onto the scenario's ``T`` control steps (:meth:`ActionSpace.per_step`).
* :class:`Row`: what each row of the object state ``[B, N, F]`` is (a body or a joint).
* :class:`Layout`: the scene's own named arrays saying where everything starts.
* :class:`Outcome`: what a simulated scenario did (objects moved, events), measured in one place.
* :class:`ViewHints`: how an app should show the scene, so it never guesses (a scene whose user drags an
  end-effector push is also a :class:`PushScene`).
* ``Env.disturbance``: controls outside the agent's action (a randomly shaken distractor), a function of the
  initial ``qpos`` alone, so every simulation (:meth:`mpcu.sim.Simulator.run`) applies them unasked.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Iterator, Mapping
from typing import Any, Literal, Protocol, runtime_checkable

import mujoco
import numpy as np

from mpcu.envs.actions import ActionSpace
from mpcu.state import POS, FloatArray

BoolArray = np.ndarray[Any, np.dtype[np.bool_]]
MOVED_FRACTION = 0.1
"""An object has moved when its centre travelled more than this fraction of its size."""


# -- state rows and layouts ---------------------------------------------------------------------
@dataclasses.dataclass(frozen=True, kw_only=True)
class Row:
    """One row of the object state ``[.., N, F]`` (see :mod:`mpcu.state` for the feature layout)."""

    name: str
    """``ball``, ``box0``, ``shoulder``..."""
    kind: Literal["body", "joint"]
    """A free (or planar) body, or one joint of the arm (``q`` in feature 0, ``dq`` in feature 3)."""
    category: int
    """:class:`mpcu.state.Category` id."""
    size: float
    """The row's length unit: a body's size in metres (edge, diameter), 1 rad for a joint. Pose errors are
    measured in it, and a body has moved when its centre travelled more than 10% of it."""
    body: str
    """The MuJoCo body it describes (a joint: the body the joint moves)."""


class Layout(Mapping[str, FloatArray]):
    """Where a batch of ``B`` scenarios starts: the scene's own named arrays, each ``[B, width]``.

    A mapping (``layout["ball"]``); which names and widths a scene uses is its ``layout_fields``.
    """

    def __init__(self, arrays: Mapping[str, Any]) -> None:
        self._arrays = {k: np.asarray(v, dtype=float) for k, v in arrays.items()}
        sizes = {v.shape[0] if v.ndim else -1 for v in self._arrays.values()}
        if len(sizes) != 1 or min(sizes) < 0 or any(v.ndim != 2 for v in self._arrays.values()):
            raise ValueError("every layout array must be [B, width] with the same B")

    def __getitem__(self, key: str) -> FloatArray:
        return self._arrays[key]

    def __iter__(self) -> Iterator[str]:
        return iter(self._arrays)

    def __len__(self) -> int:
        return int(next(iter(self._arrays.values())).shape[0])

    def __repr__(self) -> str:
        return f"Layout({', '.join(f'{k}={v.shape}' for k, v in self._arrays.items())})"

    def take(self, index: Any) -> Layout:
        """The scenarios ``index`` (a slice, an int array, or an int for a batch of one)."""
        if isinstance(index, int | np.integer):
            index = slice(int(index), int(index) + 1)
        return Layout({k: v[index] for k, v in self._arrays.items()})


def check_layout_fields(layout: Layout, fields: Mapping[str, int], *, limit: float = 100.0) -> None:
    """Raise ``ValueError`` naming the field unless ``layout`` has exactly ``fields`` (name -> width), finite."""
    missing = set(fields) - set(layout)
    if missing:
        raise ValueError(f"layout lacks {sorted(missing)[0]!r}")
    unknown = set(layout) - set(fields)
    if unknown:
        raise ValueError(f"layout has unknown field {sorted(unknown)[0]!r}")
    for name, width in fields.items():
        value = layout[name]
        if value.shape[1] != width:
            raise ValueError(f"{name} must have {width} number(s), got {value.shape[1]}")
        bad = np.argwhere(~np.isfinite(value))
        if bad.size:
            raise ValueError(f"case {int(bad[0, 0])}: {name} has a non-finite number")
        far = np.argwhere(np.abs(value) > limit)
        if far.size:
            raise ValueError(f"case {int(far[0, 0])}: {name} is past {limit:g} m from the origin")


# -- outcomes -----------------------------------------------------------------------------------
@dataclasses.dataclass(frozen=True, kw_only=True)
class Outcome:
    """What simulated scenarios did, per scenario, measured by the scene."""

    targets: tuple[str, ...]
    """``[M]`` names of the objects whose motion counts as interaction."""
    displacement: FloatArray
    """``[B, M]`` how far each target's centre travelled (first to last state), metres."""
    moved: BoolArray
    """``[B, M]`` displacement > 10% of the target's size."""
    events: dict[str, BoolArray]
    """Scene events, each ``[B]`` (``toppled`` for a tower, ``contact`` of the actuator with an object...)."""

    def __len__(self) -> int:
        return int(self.moved.shape[0])

    @property
    def interacted(self) -> BoolArray:
        """``[B]`` at least one target moved."""
        return np.asarray(self.moved.any(-1))

    def take(self, index: Any) -> Outcome:
        """Scenarios ``index`` (an int gives a batch of one)."""
        if isinstance(index, int | np.integer):
            index = slice(int(index), int(index) + 1)
        return Outcome(targets=self.targets, displacement=self.displacement[index], moved=self.moved[index],
                       events={k: v[index] for k, v in self.events.items()})

    def rates(self, prefix: str = "") -> dict[str, float]:
        """``interaction_rate`` (>= 1 target moved), ``multi_interaction_rate`` (>= 2) and ``<event>_rate``."""
        n_moved = self.moved.sum(-1)
        out = {f"{prefix}interaction_rate": float((n_moved >= 1).mean()),
               f"{prefix}multi_interaction_rate": float((n_moved >= 2).mean())}
        for name, flag in self.events.items():
            out[f"{prefix}{_event_rate_name(name)}"] = float(flag.mean())
        return out


def _event_rate_name(event: str) -> str:
    return {"toppled": "topple_rate"}.get(event, f"{event}_rate")


def displacement_outcome(rows: tuple[Row, ...], targets: tuple[int, ...], states: FloatArray,
                         events: dict[str, BoolArray]) -> Outcome:
    """An :class:`Outcome` from object states ``[B, T + 1, N, F]``: each target's centre, first against last."""
    pos = states[..., POS]
    disp = np.linalg.norm(pos[:, -1, list(targets)] - pos[:, 0, list(targets)], axis=-1)
    sizes = np.asarray([rows[i].size for i in targets])
    return Outcome(targets=tuple(rows[i].name for i in targets), displacement=disp,
                   moved=disp > MOVED_FRACTION * sizes, events=events)


# -- view hints ---------------------------------------------------------------------------------
@dataclasses.dataclass(frozen=True, kw_only=True)
class Camera:
    """A named camera preset, relative to the point the view frames."""

    name: str
    direction: tuple[float, float, float]
    """Unit vector from the framed point towards the camera."""
    distance: float
    """Metres from the framed point at most: the whole scene is in view from here. A viewer may come closer along
    ``direction`` until the framed bodies and the action fill its view (the 3-D scene does)."""


@dataclasses.dataclass(frozen=True, kw_only=True)
class ViewHints:
    """How to show the scene; an app reads these instead of guessing from shapes."""

    planar: bool
    """Every body moves in one plane."""
    plane_normal: tuple[float, float, float] | None
    """That plane's normal (``None`` for a 3-D scene)."""
    actuated_body: str
    """The MuJoCo body the action drives (the ball; the arm's end effector)."""
    focus: tuple[str, ...]
    """Bodies a default camera frames together with the actuated body."""
    initial_action: Literal["force", "torques"]
    """What a user drags. ``force``: a force arrow on the actuated body's centre, the action along
    ``action_axes``. ``torques``: a push at the actuated body's end-effector point, which the scene maps to an
    initial torque sequence (it then implements :class:`PushScene`: ``push_to_torques``, and the forward
    kinematics a viewer draws the arm and the end effector's path with)."""
    action_axes: tuple[tuple[float, float, float], ...] | None
    """For a ``force``: the world direction of each action dimension (the arrow is ``action @ axes``)."""
    cameras: tuple[Camera, ...]
    """Named camera presets; the first is the default."""
    interactive: bool
    """The 3-D scene implements this scene's drag interaction (every main scene does)."""


# -- the scene ----------------------------------------------------------------------------------
@runtime_checkable
class PushScene(Protocol):
    """What a scene whose view hints say ``initial_action="torques"`` offers besides :class:`Env`: the push a
    person drags at its end effector, and the kinematics a viewer draws the arm with (``mpcu.envs._arm``)."""

    arm_bodies: tuple[str, ...]
    """``[L]`` the MuJoCo bodies the joint rows move, in joint order."""

    @property
    def max_push(self) -> float:
        """The largest push :meth:`push_to_torques` maps, newtons."""
        ...

    def push_to_torques(self, layout: Layout, push: FloatArray) -> FloatArray:
        """Torques ``[B, H, A]`` of world pushes ``[B, 3]`` (newtons) at the end effector, for ``B`` layouts."""
        ...

    def forward_kinematics(self, states: FloatArray) -> tuple[FloatArray, FloatArray, FloatArray]:
        """Link positions ``[..., L, 3]``, orientations ``[..., L, 4]`` and the end effector's point ``[..., 3]``
        from the joint rows of states ``[..., N, F]``."""
        ...


class Env(Protocol):
    """A MuJoCo scene: model, layouts, state rows, action space, measurement and view.

    Every consumer (data generation, training, planning, evaluation, the lab) talks to scenes
    only through this face. A new scene is one module and one line in :data:`mpcu.envs.REGISTRY` (a main
    scene) or :data:`mpcu.envs.VARIANTS` (a research variant).
    """

    name: str
    model: mujoco.MjModel
    mjcf: str
    action_space: ActionSpace
    rows: tuple[Row, ...]
    """``[N]`` what each row of the object state is."""
    targets: tuple[int, ...]
    """Rows whose motion counts as interaction."""
    actuated: tuple[int, ...]
    """Rows the action acts on directly: the towers' ball (the force is on its centre), an arm's joints (a torque
    each); every other row moves only through contact."""
    layout_fields: dict[str, int]
    """Name -> width of each layout array."""
    translation_dims: int
    """Horizontal coordinates the models make relative to row 0 (a flat floor has no preferred place);
    0 where row 0 is not a free body (an arm's base is fixed)."""
    control_dt: float
    """Seconds per control step (the dynamics model's single step)."""
    timestep: float
    """MuJoCo's physics step, seconds."""
    view: ViewHints

    @property
    def n_objects(self) -> int:
        """``N``, rows of the object state."""
        ...

    @property
    def categories(self) -> tuple[int, ...]:
        """``[N]`` category id of each row."""
        ...

    @property
    def steps_per_control(self) -> int: ...

    @property
    def horizon(self) -> float:
        """Seconds simulated per scenario (``T * control_dt``)."""
        ...

    def sample_layouts(self, n: int, *, generator: np.random.Generator) -> Layout: ...

    def validate_layout(self, layout: Layout) -> None:
        """Raise ``ValueError`` naming the field if a layout is malformed, out of range or overlapping."""
        ...

    def initial_qpos_qvel(self, layout: Layout) -> tuple[FloatArray, FloatArray]:
        """Resting ``qpos [B, nq]`` and ``qvel [B, nv]`` for a layout."""
        ...

    def object_states(self, qpos: FloatArray, qvel: FloatArray) -> FloatArray:
        """Object states ``[B, N, F]`` from MuJoCo ``qpos [B, nq]`` and ``qvel [B, nv]``."""
        ...

    def to_ctrl(self, action: FloatArray) -> FloatArray:
        """MuJoCo's ``ctrl [B, T * steps_per_control, nu]`` over the whole scenario for actions ``[B, H, A]``."""
        ...

    def disturbance(self, qpos: FloatArray) -> FloatArray | None:
        """Controls ``[B, T * steps_per_control, nu]`` the scene adds to ``to_ctrl``'s, outside the agent's
        action, for scenarios starting at ``qpos [B, nq]``; ``None``: none (every main scene).

        A function of the initial ``qpos`` only (what it depends on lives in hidden coordinates there), so
        :meth:`mpcu.sim.Simulator.run` applies it for every caller without a new argument.
        """
        ...

    def measure(self, states: FloatArray, qpos: FloatArray) -> Outcome:
        """The outcome of simulated scenarios from states ``[B, T + 1, N, F]`` and ``qpos [B, T + 1, nq]``."""
        ...

    def export(self) -> dict[str, Any]:
        """Everything needed to re-simulate a scenario with plain MuJoCo, JSON-serialisable."""
        ...


class SceneFacts:
    """The contract's derived facts, from a scene's ``rows``, ``action_space`` and timing: every scene
    inherits these instead of writing them again."""

    rows: tuple[Row, ...]
    action_space: ActionSpace
    control_dt: float
    timestep: float

    @property
    def n_objects(self) -> int:
        """``N``, rows of the object state."""
        return len(self.rows)

    @property
    def categories(self) -> tuple[int, ...]:
        """``[N]`` category id of each row."""
        return tuple(r.category for r in self.rows)

    @property
    def steps_per_control(self) -> int:
        """Physics steps per control step."""
        return round(self.control_dt / self.timestep)

    @property
    def horizon(self) -> float:
        """Seconds simulated per scenario (``T * control_dt``)."""
        return self.action_space.steps * self.control_dt

    def disturbance(self, qpos: FloatArray) -> FloatArray | None:
        """No controls outside the agent's action (a scene that shakes something overrides this)."""
        return None


def contact_between(model: mujoco.MjModel, qpos: FloatArray, geoms_a: set[int], geoms_b: set[int]) -> BoolArray:
    """``[B]``: at any recorded instant of ``qpos [B, T + 1, nq]``, a geom of ``geoms_a`` touches one of ``geoms_b``.

    Collision detection on each recorded state (MuJoCo's ``mj_fwdPosition``); a touch shorter than
    one control step can fall between two instants.
    """
    data = mujoco.MjData(model)
    b, t1 = qpos.shape[:2]
    out = np.zeros(b, dtype=bool)
    for i in range(b):
        for t in range(t1):
            data.qpos[:] = qpos[i, t]
            mujoco.mj_fwdPosition(model, data)
            for c in data.contact[: data.ncon]:
                g1, g2 = int(c.geom1), int(c.geom2)
                if c.dist <= 0 and ((g1 in geoms_a and g2 in geoms_b) or (g2 in geoms_a and g1 in geoms_b)):
                    out[i] = True
                    break
            if out[i]:
                break
    return out


def mjcf_head(name: str, timestep: float, friction: float | None = None) -> str:
    """The opening every scene's MJCF shares: model name, radians, the physics step with the implicit-fast
    integrator, the default geom friction (``None``: MuJoCo's) and the offscreen size the renders use."""
    default = "" if friction is None else \
        f'\n  <default><geom friction="{friction} 0.005 0.0001" condim="3"/></default>'
    return (f'<mujoco model="{name}">\n  <compiler angle="radian"/>\n'
            f'  <option timestep="{timestep}" integrator="implicitfast"/>{default}\n'
            '  <visual><global offwidth="640" offheight="480"/></visual>')


def geoms_of(model: mujoco.MjModel, bodies: tuple[str, ...] | list[str]) -> set[int]:
    """Geom ids of the named bodies."""
    ids = {mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_BODY, b) for b in bodies}
    return {g for g in range(model.ngeom) if int(model.geom_bodyid[g]) in ids}
