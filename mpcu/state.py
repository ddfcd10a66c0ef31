"""Object-centric state layout shared by every scene, dataset and model.

Each object's state is one row of ``F = 13`` features, object-major ``[..., N, F]``:

    pos(3)  linvel(3)  rpy(3)  angvel(3)  category(1)

``pos`` and ``linvel`` are world-frame, ``rpy`` is (roll, pitch, yaw) as in the paper
(extrinsic x-y-z, i.e. ``R = Rz(yaw) @ Ry(pitch) @ Rx(roll)``), ``angvel`` is the world-frame
angular velocity and ``category`` is a :class:`Category` id stored as a float.

A joint of a robot arm is a row too, as the paper states it, ``(q_i, dq_i)``: its angle (rad) in
feature 0 (``x``), its angular velocity (rad/s) in feature 3 (``vx``), zeros elsewhere, category
``JOINT``. A scene's ``rows`` say which row is which (:class:`mpcu.envs.base.Row`).
"""

from __future__ import annotations

import enum
from typing import TYPE_CHECKING

import numpy as np
import numpy.typing as npt

if TYPE_CHECKING:  # imported where it is used: the scenes and the CLI's parser need no torch
    import torch

FloatArray = npt.NDArray[np.floating]

POS = slice(0, 3)
LINVEL = slice(3, 6)
RPY = slice(6, 9)
ANGVEL = slice(9, 12)
CATEGORY = 12
N_FEATURES = 13
JOINT_Q = 0
"""Feature of a joint row holding its angle ``q``, radians."""
JOINT_DQ = 3
"""Feature of a joint row holding its angular velocity ``dq``, rad/s."""
FEATURE_NAMES = (
    "x", "y", "z", "vx", "vy", "vz", "roll", "pitch", "yaw", "wx", "wy", "wz", "category",
)


class Category(enum.IntEnum):
    """Object categories; the id carries shape information (the models use no shape parameters)."""

    BALL = 0
    BOX = 1
    JOINT = 2
    CYLINDER = 3


def quat_to_rpy(quat: FloatArray) -> FloatArray:
    """Convert MuJoCo quaternions ``(w, x, y, z)`` ``[..., 4]`` to ``(roll, pitch, yaw)`` ``[..., 3]``."""
    w, x, y, z = (quat[..., i] for i in range(4))
    roll = np.arctan2(2.0 * (w * x + y * z), 1.0 - 2.0 * (x * x + y * y))
    pitch = np.arcsin(np.clip(2.0 * (w * y - z * x), -1.0, 1.0))
    yaw = np.arctan2(2.0 * (w * z + x * y), 1.0 - 2.0 * (y * y + z * z))
    return np.stack([roll, pitch, yaw], axis=-1)


def quat_to_matrix(quat: FloatArray) -> FloatArray:
    """Rotation matrices ``[..., 3, 3]`` from MuJoCo quaternions ``(w, x, y, z)`` ``[..., 4]``."""
    q = quat / np.linalg.norm(quat, axis=-1, keepdims=True)
    w, x, y, z = (q[..., i] for i in range(4))
    rows = [
        [1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
        [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
        [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)],
    ]
    return np.stack([np.stack(r, axis=-1) for r in rows], axis=-2)


def rpy_to_matrix(rpy: FloatArray) -> FloatArray:
    """Rotation matrices ``[..., 3, 3]`` from roll, pitch, yaw ``[..., 3]`` (``R = Rz Ry Rx``)."""
    cr, sr = np.cos(rpy[..., 0]), np.sin(rpy[..., 0])
    cp, sp = np.cos(rpy[..., 1]), np.sin(rpy[..., 1])
    cy, sy = np.cos(rpy[..., 2]), np.sin(rpy[..., 2])
    rows = [
        [cy * cp, cy * sp * sr - sy * cr, cy * sp * cr + sy * sr],
        [sy * cp, sy * sp * sr + cy * cr, sy * sp * cr - cy * sr],
        [-sp, cp * sr, cp * cr],
    ]
    return np.stack([np.stack(r, axis=-1) for r in rows], axis=-2)


def matrix_to_rpy(matrix: FloatArray) -> FloatArray:
    """Roll, pitch, yaw ``[..., 3]`` of rotation matrices ``[..., 3, 3]`` (inverse of :func:`rpy_to_matrix`)."""
    roll = np.arctan2(matrix[..., 2, 1], matrix[..., 2, 2])
    pitch = np.arcsin(np.clip(-matrix[..., 2, 0], -1.0, 1.0))
    yaw = np.arctan2(matrix[..., 1, 0], matrix[..., 0, 0])
    return np.stack([roll, pitch, yaw], axis=-1)


def rot6d_to_matrix(rot6d: FloatArray) -> FloatArray:
    """The nearest rotation ``[..., 3, 3]`` to 6-D features ``[..., 6]`` (Gram-Schmidt on the two columns).

    A model's predicted features need not be orthonormal; this is the projection of
    Zhou et al. 2019 that turns them back into a rotation.
    """
    a, b = rot6d[..., 0:3], rot6d[..., 3:6]
    c0 = a / np.maximum(np.linalg.norm(a, axis=-1, keepdims=True), 1e-12)
    b = b - (c0 * b).sum(-1, keepdims=True) * c0
    c1 = b / np.maximum(np.linalg.norm(b, axis=-1, keepdims=True), 1e-12)
    return np.stack([c0, c1, np.cross(c0, c1)], axis=-1)


def rpy_to_quat(rpy: FloatArray) -> FloatArray:
    """Quaternions ``(w, x, y, z)`` ``[..., 4]`` (MuJoCo's and viser's order) from roll, pitch, yaw ``[..., 3]``."""
    half = np.asarray(rpy, dtype=np.float64) / 2.0
    cr, cp, cy = np.cos(half[..., 0]), np.cos(half[..., 1]), np.cos(half[..., 2])
    sr, sp, sy = np.sin(half[..., 0]), np.sin(half[..., 1]), np.sin(half[..., 2])
    return np.stack([
        cr * cp * cy + sr * sp * sy,
        sr * cp * cy - cr * sp * sy,
        cr * sp * cy + sr * cp * sy,
        cr * cp * sy - sr * sp * cy,
    ], axis=-1)


def rpy_to_rot6d(rpy: torch.Tensor) -> torch.Tensor:
    """Continuous 6-D rotation features (first two columns of ``R``) from rpy ``[..., 3]``.

    Roll-pitch-yaw wraps and has a singularity; the models work on these smooth features
    instead (Zhou et al. 2019, "On the Continuity of Rotation Representations").

    Returns:
        ``[..., 6]``: ``R[:, 0]`` then ``R[:, 1]``.
    """
    import torch

    cr, sr = torch.cos(rpy[..., 0]), torch.sin(rpy[..., 0])
    cp, sp = torch.cos(rpy[..., 1]), torch.sin(rpy[..., 1])
    cy, sy = torch.cos(rpy[..., 2]), torch.sin(rpy[..., 2])
    col0 = torch.stack([cy * cp, sy * cp, -sp], dim=-1)
    col1 = torch.stack([cy * sp * sr - sy * cr, sy * sp * sr + cy * cr, cp * sr], dim=-1)
    return torch.cat([col0, col1], dim=-1)
