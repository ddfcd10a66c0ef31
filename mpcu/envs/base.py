"""The scene contract every environment implements: action space, state rows, layouts, outcomes, view hints.

A scene owns every fact about itself, and every layer (data generation, training, planning,
evaluation, the lab) asks it instead of re-deriving one:

* :class:`ActionSpace`: the action ``[B, H, A]``: ``H`` action steps of ``A`` numbers, their
  bounds (a norm ball for a force, a box for torques), projection, sampling, and how each action
  step maps onto the scenario's ``T`` control steps (:meth:`ActionSpace.per_step`).
* :class:`Row`: what each row of the object state ``[B, N, F]`` is (a body or a joint).
* :class:`Layout`: the scene's own named arrays saying where everything starts.
* :class:`Outcome`: what a simulated scenario did (objects moved, events), measured in one place.
* :class:`ViewHints`: how an app should show the scene, so it never guesses.
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Iterator, Mapping
from typing import Any, Literal, Protocol

import mujoco
import numpy as np
import torch

from mpcu.state import POS, FloatArray

BoolArray = np.ndarray[Any, np.dtype[np.bool_]]
MOVED_FRACTION = 0.1
"""An object has moved when its centre travelled more than this fraction of its size."""


# -- actions ------------------------------------------------------------------------------------
@dataclasses.dataclass(frozen=True, kw_only=True)
class ActionSpace:
    """What the agent controls: ``H`` action steps of ``A`` numbers each, ``[B, H, A]``.

    Action step ``k`` acts over control steps ``[k * hold, (k + 1) * hold)`` of the scenario's
    ``steps`` control steps; after the last action step the action is zero until the end.
    """

    horizon: int
    """``H``: action steps."""
    dim: int
    """``A``: numbers per action step."""
    hold: int
    """Control steps each action step lasts (zero-order hold)."""
    steps: int
    """``T``: control steps of a whole scenario (``>= horizon * hold``)."""
    shape: Literal["ball", "box"]
    """``ball``: each step's Euclidean norm is at most ``limit[0]``; ``box``: ``|a_i| <= limit[i]``."""
    limit: tuple[float, ...]
    """``(radius,)`` for a ball, ``[A]`` per-dimension bounds for a box."""
    names: tuple[str, ...]
    """``[A]`` what each dimension is (``fx``; ``shoulder``), for plots and exports."""
    unit: str
    """Physical unit of the numbers (``N``, ``N m``)."""
    noise_beta: float = 0.0
    """Random samples of a box are coloured noise along ``H`` with power ``~ 1/f^beta`` (0: white)."""
    noise_scale: float = 1.0
    """Standard deviation of a box's random samples, as a fraction of ``limit`` (then clipped)."""

    def __post_init__(self) -> None:
        if self.horizon < 1 or self.dim < 1 or self.hold < 1 or self.steps < self.horizon * self.hold:
            raise ValueError("an action space needs H, A, hold >= 1 and steps >= H * hold")
        if len(self.names) != self.dim:
            raise ValueError(f"names has {len(self.names)} entries for {self.dim} dimensions")
        if len(self.limit) != (1 if self.shape == "ball" else self.dim) or min(self.limit) <= 0:
            raise ValueError("limit must be (radius,) for a ball and one positive bound per dimension for a box")

    @property
    def size(self) -> int:
        """Numbers per action, ``H * A``."""
        return self.horizon * self.dim

    @property
    def scale(self) -> torch.Tensor:
        """``[A]`` the natural unit of each dimension (the ball's radius; the box's bounds), float32."""
        return self.bound(torch.float32)

    def bound(self, dtype: torch.dtype) -> torch.Tensor:
        """``[A]`` :attr:`scale` in ``dtype``, rounded from the exact limits (float64 stays exact)."""
        bound = self.limit * self.dim if self.shape == "ball" else self.limit
        return torch.tensor(bound, dtype=dtype)

    @property
    def radius(self) -> float:
        """Radius of the whole action set in :attr:`scale` units: ``sqrt(H)`` (balls), ``sqrt(H * A)`` (a box).

        A planner's step sizes are fractions of this, so they mean the same in every scene.
        """
        return math.sqrt(self.horizon if self.shape == "ball" else self.size)

    def project(self, action: torch.Tensor) -> torch.Tensor:
        """The nearest feasible actions to ``action [..., H, A]`` (per step onto the ball; clip to the box)."""
        if self.shape == "ball":
            norm = action.norm(dim=-1, keepdim=True).clamp_min(1e-12)
            projected: torch.Tensor = action * (self.limit[0] / norm).clamp(max=1.0)
            return projected
        bound = self.bound(action.dtype)
        return torch.maximum(torch.minimum(action, bound), -bound)

    def sample(self, n: int, *, generator: torch.Generator, dtype: torch.dtype = torch.float32) -> torch.Tensor:
        """``n`` random feasible actions ``[n, H, A]``.

        A ball: every step uniform in the ball. A box: Gaussian coloured noise along ``H``
        (power spectrum ``~ 1/f^noise_beta``, as iCEM, Pinneri et al. 2020), unit variance,
        times ``noise_scale * limit``, clipped to the box: smooth torque sweeps, not jitter.
        """
        shape = (n, self.horizon, self.dim)
        if self.shape == "ball":
            direction = torch.randn(shape, generator=generator, dtype=torch.float64)
            direction = direction / direction.norm(dim=-1, keepdim=True).clamp_min(1e-12)
            radius = torch.rand((n, self.horizon, 1), generator=generator, dtype=torch.float64) ** (1.0 / self.dim)
            ball: torch.Tensor = (direction * radius * self.limit[0]).to(dtype)
            return ball
        white = torch.randn(shape, generator=generator, dtype=torch.float64)
        if self.noise_beta > 0 and self.horizon > 1:
            freq = torch.fft.rfftfreq(self.horizon, dtype=torch.float64)
            gain = torch.where(freq > 0, freq.clamp_min(1e-12) ** (-self.noise_beta / 2), torch.zeros_like(freq))
            gain[0] = gain[1] if len(gain) > 1 else 1.0  # keep a constant component, as strong as the slowest wave
            coloured = torch.fft.irfft(torch.fft.rfft(white, dim=1) * gain[None, :, None], n=self.horizon, dim=1)
            white = coloured / coloured.std(dim=1, keepdim=True).clamp_min(1e-12)
        bound = self.bound(torch.float64)
        return torch.maximum(torch.minimum(white * self.noise_scale * bound, bound), -bound).to(dtype)

    def per_step(self, action: torch.Tensor) -> torch.Tensor:
        """The action at each control step, ``[B, T, A]``, from actions ``[B, H, A]`` (differentiable)."""
        held = action.repeat_interleave(self.hold, dim=1)
        pad = self.steps - held.shape[1]
        if pad == 0:
            return held
        return torch.cat([held, held.new_zeros(held.shape[0], pad, held.shape[2])], dim=1)

    def windows(self) -> list[tuple[int, int]]:
        """Control steps ``[start, end)`` each action step accounts for: ``[k * hold, (k + 1) * hold)``,
        the last one until the scenario ends (a one-step push accounts for the whole scenario)."""
        bounds = [(k * self.hold, (k + 1) * self.hold) for k in range(self.horizon)]
        bounds[-1] = (bounds[-1][0], self.steps)
        return bounds

    def fraction(self, action: FloatArray) -> FloatArray:
        """How much of the bound each action uses, ``[B]`` in ``[0, 1]`` (norm / radius, or ``|a_i| / limit_i``)."""
        a = np.asarray(action, dtype=float)
        if self.shape == "ball":
            return np.asarray(np.linalg.norm(a, axis=-1).mean(-1) / self.limit[0])
        return np.asarray((np.abs(a) / np.asarray(self.limit)).mean(axis=(-2, -1)))

    def check(self, action: FloatArray, *, field: str = "action") -> None:
        """Raise ``ValueError`` naming ``field`` unless ``action [B, H, A]`` is finite, well shaped and feasible."""
        a = np.asarray(action, dtype=float)
        if a.ndim != 3 or a.shape[1:] != (self.horizon, self.dim):
            raise ValueError(f"{field} must have shape [H, A] = [{self.horizon}, {self.dim}], got {list(a.shape[1:])}")
        if not np.all(np.isfinite(a)):
            raise ValueError(f"{field} has a non-finite number")
        if self.shape == "ball":
            norms = np.linalg.norm(a, axis=-1)
            i, k = np.unravel_index(int(np.argmax(norms)), norms.shape)
            if norms[i, k] > self.limit[0] * (1 + 1e-9):
                raise ValueError(f"{field} step {k} has norm {norms[i, k]:.4g} {self.unit}, "
                                 f"past the limit {self.limit[0]:g} {self.unit}")
            return
        over = np.abs(a) / np.asarray(self.limit) - 1
        i, k, j = np.unravel_index(int(np.argmax(over)), over.shape)
        if over[i, k, j] > 1e-9:
            raise ValueError(f"{field} step {k} {self.names[j]} is {a[i, k, j]:.4g} {self.unit}, "
                             f"past the limit {self.limit[j]:g} {self.unit}")

    def describe(self) -> dict[str, Any]:
        """JSON-ready facts (for datasets, checkpoints and ``env export``)."""
        return {"horizon": self.horizon, "dim": self.dim, "hold": self.hold, "steps": self.steps,
                "shape": self.shape, "limit": list(self.limit), "names": list(self.names), "unit": self.unit,
                "noise_beta": self.noise_beta, "noise_scale": self.noise_scale}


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
    """Metres from the framed point."""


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
    """What a user drags: a force arrow on the actuated body, or an end-effector push mapped to torques."""
    action_axes: tuple[tuple[float, float, float], ...] | None
    """For a ``force``: the world direction of each action dimension (the arrow is ``action @ axes``)."""
    cameras: tuple[Camera, ...]
    """Named camera presets; the first is the default."""
    interactive: bool
    """The 3-D scene implements this scene's drag interaction (arms come in a later release)."""


# -- the scene ----------------------------------------------------------------------------------
class Env(Protocol):
    """A MuJoCo scene: model, layouts, state rows, action space, measurement and view.

    Every consumer (data generation, training, planning, evaluation, the lab) talks to scenes
    only through this face. A new scene is one module and one line in :data:`mpcu.envs.REGISTRY`.
    """

    name: str
    model: mujoco.MjModel
    mjcf: str
    action_space: ActionSpace
    rows: tuple[Row, ...]
    """``[N]`` what each row of the object state is."""
    targets: tuple[int, ...]
    """Rows whose motion counts as interaction."""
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


def held_ctrl(space: ActionSpace, action: FloatArray, steps_per_control: int) -> FloatArray:
    """Controls ``[B, T * steps_per_control, A]``: each control step's action held over its physics steps."""
    per_step = space.per_step(torch.from_numpy(np.asarray(action, dtype=np.float64))).numpy()
    return np.repeat(per_step, steps_per_control, axis=1)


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


def geoms_of(model: mujoco.MjModel, bodies: tuple[str, ...] | list[str]) -> set[int]:
    """Geom ids of the named bodies."""
    ids = {mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_BODY, b) for b in bodies}
    return {g for g in range(model.ngeom) if int(model.geom_bodyid[g]) in ids}
