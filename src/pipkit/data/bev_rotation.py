"""BEV rotation augmentation: a key frame seen from an ego frame turned about +z.

BEVDet's BEV data augmentation (rotation only): the ego frame of a training sample is replaced
by ``rotated`` = the ego frame turned by a yaw ``theta`` about +z, and everything the sample holds
follows, so the images are untouched and the network sees the same world with the road at
another angle to its axes. The ego frame's origin does not move, so no agent leaves or enters
the annotated radius.

With ``rotated_from_ego`` = R (a rotation by ``theta``; a point p of the ego frame is R p in the
rotated one):

- each history frame's projection ``img_from_ego`` becomes ``img_from_ego @ R^-1`` (the past
  frames are turned by the same R, so the BEV encoder's warp stays consistent);
- ``ego_from_past`` becomes ``R @ ego_from_past @ R^-1``;
- boxes: centre (x, y) and velocity turned by R, yaw + theta (wrapped to (-pi, pi]), z and
  size kept; future positions turned by R;
- the map is vectorized again for the pose ``global_from_ego @ R^-1``
  (:func:`pipkit.data.map_vectors.vectorize_map`): the patch is axis-aligned with the rotated
  frame, so elements that the rotation brings into the patch appear and clipped ends are
  clipped where the new patch edge is, as in an unrotated sample. Rotating the old points would
  leave corners outside the patch and cut-offs at the old edges.

Why here: in the default synthetic world 5 % of the train samples have roads more than 20 deg
off the ego's axes, against 18 % of the val samples (val's map is a layout no train scene saw),
so without it the model meets turned roads mostly at test time (README).
"""

from __future__ import annotations

import math

import numpy as np


def yaw_se3(yaw_rad: float) -> np.ndarray:
    """``(4, 4)`` float64 rotation by ``yaw_rad`` about +z (``rotated_from_ego``)."""
    c, s = math.cos(yaw_rad), math.sin(yaw_rad)
    out = np.eye(4, dtype=np.float64)
    out[:2, :2] = [[c, -s], [s, c]]
    return out


def rotate_xy(xy: np.ndarray, yaw_rad: float) -> np.ndarray:
    """``(..., 2)`` vectors or points turned by ``yaw_rad`` about the origin (same dtype)."""
    c, s = math.cos(yaw_rad), math.sin(yaw_rad)
    x, y = xy[..., 0], xy[..., 1]
    return np.stack([c * x - s * y, s * x + c * y], axis=-1).astype(xy.dtype, copy=False)


def wrap_angle(angle_rad: np.ndarray) -> np.ndarray:
    """Angles wrapped to (-pi, pi]."""
    return np.pi - np.mod(np.pi - angle_rad, 2.0 * np.pi)


def rotate_boxes(boxes: np.ndarray, yaw_rad: float) -> np.ndarray:
    """``(M, 9)`` boxes (x, y, z, w, l, h, yaw, vx, vy; :data:`pipkit.data.types.BOX_FIELDS`) in
    the frame turned by ``yaw_rad``: centre and velocity turned, yaw + ``yaw_rad`` wrapped."""
    out = np.array(boxes, copy=True)
    out[:, 0:2] = rotate_xy(boxes[:, 0:2], yaw_rad)
    out[:, 6] = wrap_angle(boxes[:, 6] + yaw_rad)
    out[:, 7:9] = rotate_xy(boxes[:, 7:9], yaw_rad)
    return out


def rotate_cameras(img_from_ego: np.ndarray, ego_from_past: np.ndarray, yaw_rad: float) -> tuple[np.ndarray, np.ndarray]:
    """``img_from_ego (T_h, N_v, 4, 4)`` and ``ego_from_past (T_h, 4, 4)`` for the frames turned
    by ``yaw_rad`` (every history frame by the same rotation); dtypes kept."""
    rot = yaw_se3(yaw_rad)
    inv = rot.T  # a rotation's inverse
    proj = (img_from_ego.astype(np.float64) @ inv).astype(img_from_ego.dtype)
    past = (rot @ ego_from_past.astype(np.float64) @ inv).astype(ego_from_past.dtype)
    return proj, past


def check_max_rotation_deg(value: object, name: str = "data.bev_rotation_deg") -> float:
    """``value`` as a float in [0, 180] (the yaw is drawn from [-value, value] degrees), else a
    ValueError naming ``name``."""
    try:
        deg = float(value)  # type: ignore[arg-type]
    except (TypeError, ValueError):
        raise ValueError(f"{name} must be a number of degrees in [0, 180], got {value!r}") from None
    if isinstance(value, bool) or not 0.0 <= deg <= 180.0:
        raise ValueError(f"{name} must be a number of degrees in [0, 180], got {value!r}")
    return deg


__all__ = ["check_max_rotation_deg", "rotate_boxes", "rotate_cameras", "rotate_xy", "wrap_angle", "yaw_se3"]
