"""The object-state layout (mpcu.state): rotation conversions agree with each other."""

from __future__ import annotations

import numpy as np
import torch

from mpcu.state import FEATURE_NAMES, N_FEATURES, quat_to_matrix, quat_to_rpy, rpy_to_rot6d


def _random_quats(n: int) -> np.ndarray:
    q = np.random.default_rng(0).normal(size=(n, 4))
    return np.asarray(q / np.linalg.norm(q, axis=-1, keepdims=True))


def test_feature_names_match_layout() -> None:
    assert len(FEATURE_NAMES) == N_FEATURES == 13


def test_rot6d_of_rpy_is_the_quaternion_rotation() -> None:
    q = _random_quats(2000)
    rot = quat_to_matrix(q)
    rot6 = rpy_to_rot6d(torch.from_numpy(quat_to_rpy(q))).numpy()
    np.testing.assert_allclose(rot6[:, :3], rot[:, :, 0], atol=1e-9)
    np.testing.assert_allclose(rot6[:, 3:], rot[:, :, 1], atol=1e-9)


def test_quat_to_matrix_is_a_rotation_and_sign_invariant() -> None:
    q = _random_quats(500)
    rot = quat_to_matrix(q)
    np.testing.assert_allclose(rot @ rot.transpose(0, 2, 1), np.broadcast_to(np.eye(3), rot.shape), atol=1e-12)
    np.testing.assert_allclose(np.linalg.det(rot), 1.0, atol=1e-12)
    np.testing.assert_allclose(quat_to_matrix(-q), rot, atol=1e-12)


def test_rpy_of_axis_rotations() -> None:
    angle = 0.4
    half = angle / 2
    about = {0: [np.cos(half), np.sin(half), 0, 0], 1: [np.cos(half), 0, np.sin(half), 0],
             2: [np.cos(half), 0, 0, np.sin(half)]}
    for axis, quat in about.items():
        expected = np.zeros(3)
        expected[axis] = angle
        np.testing.assert_allclose(quat_to_rpy(np.asarray([quat])), [expected], atol=1e-12)


def test_rotation_conversions_agree() -> None:
    from mpcu.state import matrix_to_rpy, quat_to_matrix, rot6d_to_matrix, rpy_to_matrix, rpy_to_quat, rpy_to_rot6d

    rpy = np.random.default_rng(1).uniform([-3, -1.5, -3], [3, 1.5, 3], size=(200, 3))
    matrix = rpy_to_matrix(rpy)
    np.testing.assert_allclose(matrix @ np.swapaxes(matrix, -1, -2), np.broadcast_to(np.eye(3), matrix.shape),
                               atol=1e-12)
    np.testing.assert_allclose(matrix_to_rpy(matrix), rpy, atol=1e-9)
    np.testing.assert_allclose(quat_to_matrix(rpy_to_quat(rpy)), matrix, atol=1e-12)
    np.testing.assert_allclose(rot6d_to_matrix(rpy_to_rot6d(torch.from_numpy(rpy)).numpy()), matrix, atol=1e-12)
    # Gram-Schmidt turns perturbed features back into the nearest-by-construction rotation.
    noisy = rpy_to_rot6d(torch.from_numpy(rpy)).numpy() * 1.3
    np.testing.assert_allclose(rot6d_to_matrix(noisy), matrix, atol=1e-12)
