"""Depth targets from the LIDAR_TOP sweep: each point's pixel and depth in every camera it falls in.

An LSS-style encoder predicts a depth distribution per image feature cell; BEVDepth showed that
supervising it with LiDAR depth (training only; the model still sees only cameras) makes the lift
put the image features where they belong. pipkit keeps the targets as points, not as a depth map,
so that the loss bins them onto whatever feature grid the backbone gives
(:func:`pipkit.losses.depth.depth_bin_targets`).

- ``read_lidar_points``: a nuScenes ``.pcd.bin`` sweep, float32 records of (x, y, z, intensity,
  ring) in the LIDAR_TOP frame (what the devkit's ``LidarPointCloud.from_file`` reads).
- ``points_in_images``: ego-frame points -> ``(P, 4)`` rows ``(camera, u, v, depth)``: the camera
  index, the pixel in the pixel-edge convention of the resized image (the image spans [0, W] x
  [0, H], as the BEV encoders project), and the depth along the camera's optical axis in metres,
  for every (point, camera) pair in front of the camera and inside its image.
"""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path

import numpy as np

from pipkit.errors import ConfigError, DataFileError
from pipkit.validation import check_bool

LIDAR_POINT_FIELDS = 5
"""Floats per point of a nuScenes LIDAR_TOP ``.pcd.bin``: x, y, z, intensity, ring."""
DEPTH_UVD_COLUMNS: tuple[str, ...] = ("camera", "u_px", "v_px", "depth_m")
"""Columns of :func:`points_in_images`' rows (and of ``Sample.gt_depth_uvd``)."""


def check_lidar_depth(value: object) -> bool:
    """``data.lidar_depth`` checked: a bool, else a ConfigError naming the key."""
    return check_bool("data.lidar_depth", value, error=ConfigError)


def read_lidar_points(path: str | Path) -> np.ndarray:
    """``(N, 5)`` float32 points of a LIDAR_TOP sweep in the sensor frame; a missing file, or one whose
    size is not a whole number of 5-float records, raises :class:`DataFileError` naming it."""
    try:
        raw = np.fromfile(str(path), dtype=np.float32)
    except OSError as exc:
        raise DataFileError(path, f"cannot read LIDAR_TOP sweep ({exc.strerror or exc})") from None
    if raw.size % LIDAR_POINT_FIELDS:
        raise DataFileError(path, f"not a LIDAR_TOP sweep: {raw.size} floats is not a multiple of {LIDAR_POINT_FIELDS}")
    return raw.reshape(-1, LIDAR_POINT_FIELDS)


def points_in_images(
    points_ego: np.ndarray, img_from_ego: np.ndarray, image_size_hw: Sequence[int], min_depth_m: float = 0.5
) -> np.ndarray:
    """Every camera's view of ``points_ego``.

    Args:
        points_ego: ``(N, 3)`` points in the frame ``img_from_ego`` projects from.
        img_from_ego: ``(N_v, 4, 4)`` ego (x, y, z, 1) -> (u * d, v * d, d, 1) of the resized images.
        image_size_hw: (H, W) of those images.
        min_depth_m: points nearer the camera plane than this are dropped.

    Returns:
        ``(P, 4)`` float32 rows ``(camera, u_px, v_px, depth_m)`` (:data:`DEPTH_UVD_COLUMNS`), camera-major,
        for each point with depth >= ``min_depth_m`` and 0 <= u < W, 0 <= v < H.
    """
    h, w = (float(v) for v in image_size_hw)
    pts = np.asarray(points_ego, dtype=np.float64).reshape(-1, 3)
    proj = np.asarray(img_from_ego, dtype=np.float64)
    homo = np.concatenate([pts, np.ones((len(pts), 1))], axis=1)
    uvd = np.einsum("vij,nj->vni", proj[:, :3], homo)  # (N_v, N, 3)
    depth = uvd[..., 2]
    with np.errstate(divide="ignore", invalid="ignore"):
        u, v = uvd[..., 0] / depth, uvd[..., 1] / depth
    keep = (depth >= min_depth_m) & (u >= 0) & (u < w) & (v >= 0) & (v < h)
    cam, idx = np.nonzero(keep)
    return np.stack([cam, u[cam, idx], v[cam, idx], depth[cam, idx]], axis=1).astype(np.float32).reshape(-1, 4)


__all__ = ["DEPTH_UVD_COLUMNS", "LIDAR_POINT_FIELDS", "check_lidar_depth", "points_in_images", "read_lidar_points"]
