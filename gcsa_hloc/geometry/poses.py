"""Pose algebra (numpy): quaternions, rotation matrices, 4x4 rigid transforms.

Poses are 4x4 matrices. LaMAR stores camera-to-world (T_w<-c), COLMAP and hloc
world-to-camera; the helpers here convert between the two and between quaternion layouts.
"""
from __future__ import annotations

import numpy as np


def qvec_to_rotmat(qvec: np.ndarray) -> np.ndarray:
    """Rotation matrices (..., 3, 3) from Hamilton quaternions (..., 4), scalar first, any norm."""
    q = np.asarray(qvec, np.float64)
    q = q / np.linalg.norm(q, axis=-1, keepdims=True)
    w, x, y, z = np.moveaxis(q, -1, 0)
    R = np.stack(
        [
            1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y),
            2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x),
            2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y),
        ],
        -1,
    )
    return R.reshape(q.shape[:-1] + (3, 3))


def rotmat_to_qvec(R: np.ndarray) -> np.ndarray:
    """Hamilton quaternion (w, x, y, z) with w >= 0 of a rotation matrix (3, 3)."""
    R = np.asarray(R, np.float64)
    K = np.array(
        [
            [R[0, 0] - R[1, 1] - R[2, 2], 0, 0, 0],
            [R[1, 0] + R[0, 1], R[1, 1] - R[0, 0] - R[2, 2], 0, 0],
            [R[2, 0] + R[0, 2], R[2, 1] + R[1, 2], R[2, 2] - R[0, 0] - R[1, 1], 0],
            [R[2, 1] - R[1, 2], R[0, 2] - R[2, 0], R[1, 0] - R[0, 1], R[0, 0] + R[1, 1] + R[2, 2]],
        ]
    ) / 3.0
    eigvals, eigvecs = np.linalg.eigh(K)
    q = eigvecs[[3, 0, 1, 2], np.argmax(eigvals)]
    return q if q[0] >= 0 else -q


def pose_matrix(qvec: np.ndarray, tvec: np.ndarray) -> np.ndarray:
    """4x4 matrix [R(q) | t] from a quaternion (w, x, y, z) and a translation."""
    T = np.eye(4)
    T[:3, :3] = qvec_to_rotmat(qvec)
    T[:3, 3] = tvec
    return T


def pose_to_qvec_tvec(T: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Quaternion (w, x, y, z) and translation of a 4x4 rigid transform."""
    return rotmat_to_qvec(T[:3, :3]), np.asarray(T[:3, 3], np.float64)


def invert_pose(T: np.ndarray) -> np.ndarray:
    """Inverse of rigid transforms (..., 4, 4)."""
    T = np.asarray(T, np.float64)
    R = T[..., :3, :3]
    t = T[..., :3, 3]
    inv = np.zeros_like(T)
    inv[..., :3, :3] = np.swapaxes(R, -1, -2)
    inv[..., :3, 3] = -np.einsum("...ji,...j->...i", R, t)
    inv[..., 3, 3] = 1
    return inv


def rotation_error_deg(R_est: np.ndarray, R_gt: np.ndarray) -> np.ndarray:
    """Angle in degrees of R_est^T R_gt, batched over leading axes."""
    tr = np.einsum("...ji,...ji->...", R_est, R_gt)
    return np.rad2deg(np.arccos(np.clip((tr - 1) / 2, -1.0, 1.0)))
