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
- boxes: centre (x, y) and velocity turned by R, yaw + theta (wrapped to [-pi, pi)), z and
  size kept; future positions turned by R;
- the map is vectorized again for the pose ``global_from_ego @ R^-1``
  (:func:`pipkit.data.map_vectors.vectorize_map`): the patch is axis-aligned with the rotated
  frame, so elements that the rotation brings into the patch appear and clipped ends are
  clipped where the new patch edge is, as in an unrotated sample. Rotating the old points would
  leave corners outside the patch and cut-offs at the old edges.

Why here: the default synthetic world's street grids are axis-aligned, so roads lie off the ego's
axes only in the frames where the ego turns, and its val split has more of those than its train
split (`python bench/road_angles.py` counts them); without the turn the model meets turned roads
mostly at test time.
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any

import numpy as np

from pipkit.config import dataclass_from_node, is_finite_number
from pipkit.errors import ConfigError
from pipkit.geometry import wrap_angle
from pipkit.validation import check_bool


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


def rotate_boxes(boxes: np.ndarray, yaw_rad: float) -> np.ndarray:
    """``(M, 9)`` boxes (x, y, z, w, l, h, yaw, vx, vy; :data:`pipkit.data.types.BOX_FIELDS`) in
    the frame turned by ``yaw_rad``: centre and velocity turned, yaw + ``yaw_rad`` wrapped to [-pi, pi)."""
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


@dataclass(frozen=True)
class BevRotation:
    """The draw of a sample's turn: with probability ``share`` a yaw uniform in
    [-``max_deg``, ``max_deg``] degrees, else none (``max_deg`` 0: off). A bad field is a
    ConfigError naming ``data.bev_rotation.<field>``.

    ``warp_images`` False (BEVDet's rotation): the cameras turn with the frame and the images
    stay as they are, so the road keeps its angle in the images. True: the cameras keep their
    orientation on the car and each image is warped to it (:mod:`pipkit.data.ego_turn`), so the
    sample is what an ego turned by the yaw against the road would see: the road turned in the
    BEV and in the images alike, as where the ego really turns."""

    max_deg: float = 0.0
    share: float = 1.0
    warp_images: bool = False

    def __post_init__(self) -> None:
        for name, value, high in (("max_deg", self.max_deg, 180.0), ("share", self.share, 1.0)):
            ok = is_finite_number(value) and 0.0 <= float(value) <= high
            if not ok:
                raise ConfigError(f"data.bev_rotation.{name} must be a number in [0, {high:g}], got {value!r}")
            object.__setattr__(self, name, float(value))
        check_bool("data.bev_rotation.warp_images", self.warp_images, error=ConfigError)

    @classmethod
    def from_config(cls, value: BevRotation | Mapping[str, Any] | None) -> BevRotation:
        """From a mapping of the fields (the ``data.bev_rotation`` node), an instance or None (off)."""
        return dataclass_from_node(cls, value, "data.bev_rotation")

    @property
    def enabled(self) -> bool:
        return self.max_deg > 0.0 and self.share > 0.0

    def draw_rad(self, rng: np.random.Generator) -> float:
        """One sample's yaw (rad): 0.0 when off or not drawn for this sample."""
        if not self.enabled or rng.uniform() >= self.share:
            return 0.0
        return math.radians(float(rng.uniform(-self.max_deg, self.max_deg)))


__all__ = ["BevRotation", "rotate_boxes", "rotate_cameras", "rotate_xy", "yaw_se3"]
