"""Rigid transforms in the conventions of DESIGN.md.

Transforms are 4x4 homogeneous matrices named ``<to>_from_<from>``; they compose left to
right: ``ego_from_global @ global_from_cam == ego_from_cam``. Quaternions are nuScenes'
``(w, x, y, z)``. Angles are radians; lengths metres.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np
from pyquaternion import Quaternion


def se3(rotation_wxyz: Sequence[float], translation: Sequence[float]) -> np.ndarray:
    """4x4 transform from a nuScenes (w, x, y, z) rotation and an (x, y, z) translation."""
    mat = np.eye(4, dtype=np.float64)
    mat[:3, :3] = Quaternion(list(rotation_wxyz)).rotation_matrix
    mat[:3, 3] = np.asarray(translation, dtype=np.float64)
    return mat


def invert_se3(mat: np.ndarray) -> np.ndarray:
    """Inverse of a rigid transform ``(..., 4, 4)`` (one or a batch) without a general matrix inverse."""
    rot_t = np.swapaxes(mat[..., :3, :3], -1, -2)
    inv = np.zeros_like(mat)
    inv[..., :3, :3] = rot_t
    inv[..., :3, 3] = -(rot_t @ mat[..., :3, 3:4])[..., 0]
    inv[..., 3, 3] = 1
    return inv


def transform_points(mat: np.ndarray, points: np.ndarray) -> np.ndarray:
    """Apply a 4x4 transform to points ``(..., 3)`` (or ``(..., 2)`` on the z=0 plane)."""
    points = np.asarray(points, dtype=np.float64)
    dim = points.shape[-1]
    if dim == 2:
        xyz = np.concatenate([points, np.zeros(points.shape[:-1] + (1,))], axis=-1)
    elif dim == 3:
        xyz = points
    else:
        raise ValueError(f"points must end in 2 or 3 coordinates, got shape {points.shape}")
    out = xyz @ mat[:3, :3].T + mat[:3, 3]
    return out[..., :dim]


def yaw_from_rotation(mat: np.ndarray) -> float:
    """Heading (rad) of the x axis of a rotation or transform, about +z."""
    return float(np.arctan2(mat[1, 0], mat[0, 0]))


def quat_from_yaw(yaw_rad: float) -> list[float]:
    """nuScenes (w, x, y, z) quaternion of a rotation by ``yaw_rad`` about +z."""
    return [float(np.cos(yaw_rad / 2.0)), 0.0, 0.0, float(np.sin(yaw_rad / 2.0))]


def wrap_angle(angle_rad: np.ndarray | float) -> np.ndarray | float:
    """Wrap angles to [-pi, pi)."""
    return (np.asarray(angle_rad) + np.pi) % (2.0 * np.pi) - np.pi


# A nuScenes-like camera rig, in pipkit's camera order (CAM_FRONT, _FRONT_RIGHT, _FRONT_LEFT,
# _BACK, _BACK_LEFT, _BACK_RIGHT): optical-axis yaw (deg, ego frame), position (m, ego frame)
# and focal length (px) of the 1600x900 original images.
NUSCENES_LIKE_RIG: tuple[tuple[float, tuple[float, float, float], float], ...] = (
    (0.0, (1.70, 0.00, 1.55), 1266.0),
    (-55.0, (1.55, -0.49, 1.50), 1260.0),
    (55.0, (1.52, 0.49, 1.51), 1257.0),
    (180.0, (0.03, 0.00, 1.57), 800.0),
    (110.0, (1.04, 0.48, 1.56), 1256.0),
    (-110.0, (1.05, -0.48, 1.55), 1259.0),
)


def rig_img_from_ego(image_hw: tuple[int, int], rig=NUSCENES_LIKE_RIG) -> np.ndarray:
    """``(N_v, 4, 4)`` intrinsics @ cam_from_ego of a level camera rig, scaled to ``image_hw``.

    Camera frame x right, y down, z forward; for tests and benchmarks that need plausible
    calibrations without a dataset.
    """
    h, w = image_hw
    sx, sy = w / 1600.0, h / 900.0
    mats = []
    for yaw_deg, position_m, focal_px in rig:
        yaw = np.radians(yaw_deg)
        cam_from_ego = np.eye(4)
        cam_from_ego[:3, :3] = [[np.sin(yaw), -np.cos(yaw), 0.0], [0.0, 0.0, -1.0], [np.cos(yaw), np.sin(yaw), 0.0]]
        cam_from_ego[:3, 3] = -cam_from_ego[:3, :3] @ np.asarray(position_m)
        k = np.eye(4)
        k[:3, :3] = [[focal_px * sx, 0.0, 800.0 * sx], [0.0, focal_px * sy, 450.0 * sy], [0.0, 0.0, 1.0]]
        mats.append(k @ cam_from_ego)
    return np.stack(mats).astype(np.float32)
