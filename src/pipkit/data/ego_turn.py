"""A turned ego: the camera rig yawed on the spot, and each image warped to the yawed camera.

:mod:`pipkit.data.bev_rotation` turns a sample's ego frame and leaves the images untouched: the
cameras turn with the frame, so every road still runs along the front camera's axis in its
image, as it does in almost every training frame. A frame where the ego really turns shows the
road at an angle in the images as well. This module makes such a view from an untouched one.

Each camera ``v`` is yawed by ``-theta`` about the ego's +z axis through its own optical centre
(``ego_from_cam'`` = the same centre, orientation ``R_z(-theta) @ R_ego_cam``). A turn about the
optical centre is a pure rotation, so the part of the new view that the old camera saw is a
homography of the old image, exact at every depth. The strip that the turn brings into view is
taken from the neighbouring cameras: each new pixel's ray is cut with the ground plane (z = 0 of
the ego frame) within ``far_m``, else followed to ``far_m``, and that point is projected into the
other cameras; ground markings are exact there, things above the ground off by the cameras'
parallax (their centres lie up to ~1 m apart). A pixel no camera saw (sky beyond an image's top
edge) repeats the camera's nearest border pixel.

Turning the frame by ``+theta`` afterwards (:func:`pipkit.data.bev_rotation.rotate_cameras`) puts
the yawed cameras back on the rig's own orientations, with their centres turned by ``theta``
about the ego origin: the sample is then one of an ego whose heading is ``theta`` off the
road's, which is what a turning ego sees.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

from pipkit.data.bev_rotation import yaw_se3
from pipkit.geometry import invert_se3

NEAR_M = 0.1


def yawed_rig(cam_from_ego: np.ndarray, yaw_rad: float) -> np.ndarray:
    """``(N_v, 4, 4)`` float64 ``cam'_from_ego`` of every camera yawed by ``yaw_rad`` about the
    ego's +z axis through its own optical centre (the centre stays, the orientation turns)."""
    ego_from_cam = invert_se3(np.asarray(cam_from_ego, dtype=np.float64))
    turned = ego_from_cam.copy()
    turned[:, :3, :3] = yaw_se3(yaw_rad)[:3, :3] @ ego_from_cam[:, :3, :3]
    return invert_se3(turned)


def _ray_points(
    intrinsics: np.ndarray, ego_from_cam: np.ndarray, size_hw: tuple[int, int], far_m: float, step: int = 1
) -> np.ndarray:
    """``(N_v, P, 3)`` ego points seen by the pixels of each camera (every ``step``-th row and
    column and the last ones, row-major; ``step`` 1: all ``H*W``): the ray cut with the ground
    within ``far_m``, else the ray's point ``far_m`` from the centre."""
    h, w = size_hw
    rows = np.unique(np.r_[np.arange(0, h, step), h - 1])
    cols = np.unique(np.r_[np.arange(0, w, step), w - 1])
    ys, xs = np.meshgrid(rows, cols, indexing="ij")
    # pixel centres in the pixel-edge convention of the BEV encoders' projection (pixel i spans [i, i + 1))
    pix = np.stack([xs.ravel() + 0.5, ys.ravel() + 0.5, np.ones(xs.size)], axis=0).astype(np.float64)  # (3, P)
    dirs = ((ego_from_cam[:, :3, :3] @ np.linalg.inv(intrinsics)) @ pix).transpose(0, 2, 1)  # (N_v, P, 3)
    dirs /= np.linalg.norm(dirs, axis=-1, keepdims=True)
    centre = ego_from_cam[:, None, :3, 3]  # (N_v, 1, 3)
    with np.errstate(divide="ignore", invalid="ignore"):
        depth = np.where(dirs[..., 2] < -1e-6, -centre[..., 2] / dirs[..., 2], np.inf)
    depth = np.where(centre[..., 2] > 0, np.minimum(depth, far_m), far_m)
    return centre + dirs * depth[..., None]


def _project(pts: np.ndarray, intrinsics: np.ndarray, cam_from_ego: np.ndarray, size_hw: tuple[int, int]):
    """``pts (P, 3)`` ego points into ``S`` cameras: pixel coordinates ``(P, S, 2)`` (pixel-edge
    convention: the image spans [0, W] x [0, H]) and whether each camera saw the point ``(P, S)``
    (in front of it and inside its image)."""
    h, w = size_hw
    n_s = len(cam_from_ego)
    rot = cam_from_ego[:, :3, :3].transpose(2, 0, 1).reshape(3, n_s * 3)  # x @ rot: every R_s x
    cam = (pts @ rot).reshape(len(pts), n_s, 3) + cam_from_ego[:, :3, 3]
    z = np.maximum(cam[..., 2], 1e-6)
    x, y = cam[..., 0] / z, cam[..., 1] / z
    u = intrinsics[:, 0, 0] * x + intrinsics[:, 0, 1] * y + intrinsics[:, 0, 2]
    v = intrinsics[:, 1, 1] * y + intrinsics[:, 1, 2]
    seen = (cam[..., 2] > NEAR_M) & (u >= 0.0) & (u <= w) & (v >= 0.0) & (v <= h)
    return np.stack([u, v], axis=-1), seen


@dataclass(frozen=True)
class RigWarp:
    """Where every pixel of the yawed cameras is read in the old images laid side by side.

    ``map_x``, ``map_y``: ``(H, N_v * W)`` float32 (the new images side by side; each value a
    coordinate in the old images side by side, camera ``s`` at columns ``s * W`` to
    ``s * W + W - 1``, clamped inside its tile so that a bilinear read never mixes two cameras);
    ``cam_from_ego``: ``(N_v, 4, 4)`` float64 of the yawed cameras.
    """

    map_x: np.ndarray
    map_y: np.ndarray
    cam_from_ego: np.ndarray


def rig_warp(
    intrinsics: np.ndarray, cam_from_ego: np.ndarray, yaw_rad: float, size_hw: tuple[int, int], far_m: float = 60.0
) -> RigWarp:
    """The :class:`RigWarp` of one frame's rig yawed by ``yaw_rad`` (see :func:`warp_to_yawed_rig`).

    A pixel is read from its own camera where that camera saw its ray, else from the camera whose
    axis is nearest the ray among those that saw the ray's point, else from the own camera's
    nearest border pixel. Only the cameras that see some of a new view (on a grid of every 8th
    pixel) are tried for it.
    """
    h, w = size_hw
    cam_from_ego = np.asarray(cam_from_ego, dtype=np.float64)
    intrinsics = np.asarray(intrinsics, dtype=np.float64)
    n_v = len(cam_from_ego)
    new_cam_from_ego = yawed_rig(cam_from_ego, yaw_rad)
    new_ego_from_cam = invert_se3(new_cam_from_ego)
    axes = invert_se3(cam_from_ego)[:, :3, 2]  # (S, 3) the old optical axes in the ego frame
    coarse = _ray_points(intrinsics, new_ego_from_cam, size_hw, far_m, step=8)
    full = _ray_points(intrinsics, new_ego_from_cam, size_hw, far_m)  # (V, HW, 3)
    map_x = np.empty((n_v, h * w), np.float64)
    map_y = np.empty((n_v, h * w), np.float64)
    for v in range(n_v):
        _, seen_coarse = _project(coarse[v], intrinsics, cam_from_ego, size_hw)
        sources = np.array([v] + [s for s in range(n_v) if s != v and seen_coarse[:, s].any()])
        uv, seen = _project(full[v], intrinsics[sources], cam_from_ego[sources], size_hw)  # (HW, S'), ...
        rays = full[v] - new_ego_from_cam[v, :3, 3]
        score = (rays / np.linalg.norm(rays, axis=-1, keepdims=True)) @ axes[sources].T
        score[:, 0] += 4.0  # the camera's own pixels first: a pure rotation, exact at every depth
        pick = np.argmax(np.where(seen, score, -np.inf), axis=-1)
        pick[~seen.any(axis=-1)] = 0  # seen by none (the sky past an image's top): the own border pixel
        picked = uv[np.arange(len(pick)), pick] - 0.5  # (HW, 2) in cv2's convention (pixel i centred at i)
        map_x[v] = np.clip(picked[:, 0], 0.0, w - 1.001) + sources[pick] * w
        map_y[v] = np.clip(picked[:, 1], 0.0, h - 1.0)
    side = lambda a: a.reshape(n_v, h, w).transpose(1, 0, 2).reshape(h, n_v * w).astype(np.float32)  # noqa: E731
    return RigWarp(side(map_x), side(map_y), new_cam_from_ego)


def apply_rig_warp(imgs: np.ndarray, warp: RigWarp) -> np.ndarray:
    """``(N_v, H, W, 3)`` images (any dtype cv2.remap reads) warped by ``warp``; same dtype."""
    n_v, h, w = imgs.shape[:3]
    tiles = np.ascontiguousarray(imgs.transpose(1, 0, 2, 3).reshape(h, n_v * w, 3))
    out = cv2.remap(tiles, warp.map_x, warp.map_y, cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE)
    return np.ascontiguousarray(out.reshape(h, n_v, w, 3).transpose(1, 0, 2, 3))


def warp_to_yawed_rig(
    imgs: np.ndarray,
    intrinsics: np.ndarray,
    cam_from_ego: np.ndarray,
    yaw_rad: float,
    far_m: float = 60.0,
) -> tuple[np.ndarray, np.ndarray]:
    """One frame's images as the cameras of :func:`yawed_rig` see them.

    Args:
        imgs: ``(N_v, H, W, 3)`` RGB, uint8 (0..255) or float (0..1).
        intrinsics: ``(N_v, 3, 3)`` at the images' size.
        cam_from_ego: ``(N_v, 4, 4)`` of that frame.
        yaw_rad: the cameras' yaw about the ego's +z axis.
        far_m: where a ray that misses the ground (or meets it farther) is cut, for the pixels
            taken from another camera.

    Returns:
        ``(imgs', cam'_from_ego)``: ``(N_v, H, W, 3)`` of the input's dtype and ``(N_v, 4, 4)``
        float64 (:func:`rig_warp` says where each pixel comes from).
    """
    if yaw_rad == 0.0:
        return imgs.copy(), yawed_rig(np.asarray(cam_from_ego, dtype=np.float64), 0.0)
    warp = rig_warp(intrinsics, cam_from_ego, yaw_rad, imgs.shape[1:3], far_m)
    return apply_rig_warp(imgs, warp), warp.cam_from_ego


__all__ = ["RigWarp", "apply_rig_warp", "rig_warp", "warp_to_yawed_rig", "yawed_rig"]
