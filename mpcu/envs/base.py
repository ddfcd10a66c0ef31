"""The scene interface every environment implements, and the shared action semantics."""

from __future__ import annotations

import dataclasses
from typing import Any, Protocol

import mujoco
import numpy as np

from mpcu.state import FloatArray

ACTION_SEMANTICS = (
    "The action is a force vector on the ball's centre of mass, in newtons, world frame. "
    "It acts for `push_duration` seconds from t=0, then the scene runs freely until "
    "`horizon` seconds. Its Euclidean norm is at most `max_force`. In tower2d the action is "
    "(fx, fz) and every body moves only in the vertical x-z plane; in tower3d it is (fx, fy, fz)."
)


@dataclasses.dataclass(frozen=True, kw_only=True)
class Layout:
    """Where the objects start, for a batch of ``B`` scenarios.

    Positions are the centres' horizontal coordinates in metres (``x`` in 2-D, ``x, y`` in 3-D);
    every object rests on the floor or on the box below it.
    """

    ball: FloatArray
    """``[B, D]`` horizontal coordinates of the ball's centre (``D`` = 1 or 2)."""
    tower: FloatArray
    """``[B, D]`` horizontal coordinates of the tower's axis."""

    def __len__(self) -> int:
        return int(self.ball.shape[0])


class Env(Protocol):
    """A MuJoCo scene: a model, how layouts are sampled, and what an action does.

    Later scenes (robot arms) implement the same face; every consumer (data generation,
    evaluation, the lab) talks to scenes only through it.
    """

    name: str
    model: mujoco.MjModel
    action_dim: int
    n_objects: int
    categories: tuple[int, ...]
    """Category id of each object slot, ``[N]``."""
    max_force: float
    push_duration: float
    horizon: float
    control_dt: float
    """Seconds between recorded states (the control rate)."""
    box_edge: float

    @property
    def steps_per_control(self) -> int: ...

    @property
    def n_control_steps(self) -> int: ...

    @property
    def push_control_steps(self) -> int: ...

    def sample_layouts(self, n: int, *, generator: np.random.Generator) -> Layout: ...

    def initial_qpos_qvel(self, layout: Layout) -> tuple[FloatArray, FloatArray]:
        """Resting ``qpos [B, nq]`` and ``qvel [B, nv]`` for a layout."""
        ...

    def validate_layout(self, layout: Layout) -> None:
        """Raise ``ValueError`` naming the problem if objects overlap or coordinates are bad."""
        ...

    def object_states(self, qpos: FloatArray, qvel: FloatArray) -> FloatArray:
        """Object states ``[B, N, F]`` from MuJoCo ``qpos [B, nq]`` and ``qvel [B, nv]``."""
        ...

    def world_force(self, action: FloatArray) -> FloatArray:
        """The 3-D world-frame force ``[B, 3]`` of actions ``[B, A]``."""
        ...

    def action_to_ctrl(self, action: FloatArray) -> FloatArray:
        """MuJoCo ``ctrl [B, nu]`` that applies actions ``[B, A]``."""
        ...

    def box_positions(self, qpos: FloatArray) -> FloatArray:
        """Box centres ``[B, n_boxes, 3]``, bottom to top."""
        ...

    def export(self) -> dict[str, Any]:
        """Everything needed to re-simulate a scenario with plain MuJoCo, JSON-serialisable."""
        ...


def project_to_ball(action: FloatArray, max_norm: float) -> FloatArray:
    """Project actions ``[B, A]`` onto the ball ``|a| <= max_norm`` (Euclidean)."""
    norm = np.linalg.norm(action, axis=-1, keepdims=True)
    scale = np.minimum(1.0, max_norm / np.maximum(norm, 1e-12))
    return np.asarray(action * scale)
