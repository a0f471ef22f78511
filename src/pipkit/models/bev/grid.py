"""BEV grid helpers shared by the BEV encoders.

The grid covers ``bev_range_m = (x_min, x_max, y_min, y_max)`` of the ego frame (x
forward, y left, metres) with ``bev_shape = (H_bev, W_bev)`` cells: row i covers ego x
increasing with i, column j ego y increasing with j; cell (i, j) is centred at

    x = x_min + (i + 0.5) * (x_max - x_min) / H_bev,   y = y_min + (j + 0.5) * (y_max - y_min) / W_bev.

A BEV tensor ``(B, C, H_bev, W_bev)`` is thus an image whose height axis is ego x and whose
width axis is ego y; :func:`ego_xy_to_grid` gives the matching ``grid_sample`` coordinates
(``align_corners=False``: -1 and +1 are the outer edges of the range).
"""

from __future__ import annotations

from collections.abc import Sequence

import torch
import torch.nn.functional as F

EPS_DEPTH_M = 1e-2
"""Points closer to the image plane than this (or behind it) are not visible."""


def _check_range(bev_range_m: Sequence[float]) -> tuple[float, float, float, float]:
    x_min, x_max, y_min, y_max = (float(v) for v in bev_range_m)
    if not (x_max > x_min and y_max > y_min):
        raise ValueError(
            f"bev_range_m must be (x_min, x_max, y_min, y_max) with min < max, got {bev_range_m}"
        )
    return x_min, x_max, y_min, y_max


def check_bev_grid(
    bev_shape: Sequence[int], bev_range_m: Sequence[float]
) -> tuple[tuple[int, int], tuple[float, float, float, float]]:
    """``(bev_shape, bev_range_m)`` as ints / floats, or a ValueError naming the bad one: 2 positive
    cell counts, and ``(x_min, x_max, y_min, y_max)`` with min < max. Every BEV encoder checks its grid so."""
    shape = tuple(int(v) for v in bev_shape)
    if len(shape) != 2 or min(shape) < 1:
        raise ValueError(f"bev_shape must be 2 positive integers, got {list(bev_shape)}")
    if len(bev_range_m) != 4:
        raise ValueError(f"bev_range_m must be [x_min, x_max, y_min, y_max], got {list(bev_range_m)}")
    return (shape[0], shape[1]), _check_range(bev_range_m)


def bev_cell_centers(
    bev_shape: Sequence[int],
    bev_range_m: Sequence[float],
    device: torch.device | str | None = None,
    dtype: torch.dtype = torch.float32,
) -> torch.Tensor:
    """Ego (x, y) of every cell centre: ``(H_bev, W_bev, 2)`` metres."""
    (h, w), (x_min, x_max, y_min, y_max) = check_bev_grid(bev_shape, bev_range_m)
    xs = x_min + (torch.arange(h, device=device, dtype=dtype) + 0.5) * ((x_max - x_min) / h)
    ys = y_min + (torch.arange(w, device=device, dtype=dtype) + 0.5) * ((y_max - y_min) / w)
    gx, gy = torch.meshgrid(xs, ys, indexing="ij")
    return torch.stack([gx, gy], dim=-1)


def ego_xy_to_cell(xy: torch.Tensor, bev_shape: Sequence[int], bev_range_m: Sequence[float]) -> torch.Tensor:
    """Continuous (row, col) cell coordinates of ego points ``(..., 2)`` -> ``(..., 2)``.

    The centre of cell (i, j) maps to exactly (i, j); ``floor(x + 0.5)`` is the cell index.
    """
    h, w = int(bev_shape[0]), int(bev_shape[1])
    x_min, x_max, y_min, y_max = _check_range(bev_range_m)
    row = (xy[..., 0] - x_min) * (h / (x_max - x_min)) - 0.5
    col = (xy[..., 1] - y_min) * (w / (y_max - y_min)) - 0.5
    return torch.stack([row, col], dim=-1)


def ego_xy_to_grid(xy: torch.Tensor, bev_range_m: Sequence[float]) -> torch.Tensor:
    """``grid_sample`` coordinates of ego points ``(..., 2)`` -> ``(..., 2)`` = (gx along W = ego y,
    gy along H = ego x), in [-1, 1] inside the range (``align_corners=False``)."""
    x_min, x_max, y_min, y_max = _check_range(bev_range_m)
    gx = (xy[..., 1] - y_min) * (2.0 / (y_max - y_min)) - 1.0
    gy = (xy[..., 0] - x_min) * (2.0 / (x_max - x_min)) - 1.0
    return torch.stack([gx, gy], dim=-1)


def inside_bev_range(xy: torch.Tensor, bev_range_m: Sequence[float]) -> torch.Tensor:
    """``(...,)`` bool: the ego points ``xy (..., 2)`` inside ``bev_range_m`` (x_min, x_max, y_min, y_max), edges included."""
    x_min, x_max, y_min, y_max = _check_range(bev_range_m)
    return (xy[..., 0] >= x_min) & (xy[..., 0] <= x_max) & (xy[..., 1] >= y_min) & (xy[..., 1] <= y_max)


def sample_bev(grid: torch.Tensor, uv: torch.Tensor) -> torch.Tensor:
    """Bilinear values of ``grid (B, D, H, W)`` at normalized ego points ``uv (B, N, 2)`` (u along
    the rows = ego x, v along the columns = ego y, cell centres at (i + 0.5) / H, the heads'
    reference-point convention) -> ``(B, N, D)``; points outside the grid read the border."""
    xy = uv.flip(-1).to(grid.dtype) * 2 - 1  # grid_sample's (x = column = v, y = row = u)
    out = F.grid_sample(grid, xy.unsqueeze(2), mode="bilinear", padding_mode="border", align_corners=False)
    return out.squeeze(-1).transpose(1, 2)


def bev_reference_points(
    bev_shape: Sequence[int], device: torch.device | str | None = None, dtype: torch.dtype = torch.float32
) -> torch.Tensor:
    """Normalized (x along W, y along H) in [0, 1] of each cell centre, row-major: ``(H*W, 2)``.

    The layout of :func:`pipkit.models.ops.deform_attn.multi_scale_deformable_attention`'s
    sampling locations when a BEV is the value map.
    """
    h, w = int(bev_shape[0]), int(bev_shape[1])
    ys = (torch.arange(h, device=device, dtype=dtype) + 0.5) / h
    xs = (torch.arange(w, device=device, dtype=dtype) + 0.5) / w
    gy, gx = torch.meshgrid(ys, xs, indexing="ij")
    return torch.stack([gx, gy], dim=-1).reshape(h * w, 2)


def pillar_points(
    bev_shape: Sequence[int],
    bev_range_m: Sequence[float],
    heights_m: Sequence[float],
    device: torch.device | str | None = None,
    dtype: torch.dtype = torch.float32,
) -> torch.Tensor:
    """Each cell centre lifted to every height: ``(H_bev * W_bev, D, 3)`` ego (x, y, z), row-major."""
    xy = bev_cell_centers(bev_shape, bev_range_m, device, dtype).reshape(-1, 1, 2)
    z = torch.as_tensor([float(v) for v in heights_m], device=device, dtype=dtype)
    q, d = xy.shape[0], z.shape[0]
    return torch.cat([xy.expand(q, d, 2), z.view(1, d, 1).expand(q, d, 1)], dim=-1)


def project_to_images(
    points_ego: torch.Tensor, img_from_ego: torch.Tensor, image_size_hw: Sequence[int]
) -> tuple[torch.Tensor, torch.Tensor]:
    """Project ego points into every camera.

    Args:
        points_ego: ``(P, 3)`` ego points (shared by the batch) or ``(B, P, 3)``.
        img_from_ego: ``(B, N_v, 4, 4)``: ego (x, y, z, 1) -> (u*d, v*d, d, 1), pixels.
        image_size_hw: (H, W) of the images ``img_from_ego`` refers to.

    Returns:
        ``uv (B, N_v, P, 2)`` normalized (u / W, v / H) (pixel-edge convention: the image
        spans [0, 1]) and ``visible (B, N_v, P)`` bool: in front of the camera (depth >
        :data:`EPS_DEPTH_M`) and inside the image. Computed in float32 or wider.
    """
    work = torch.promote_types(img_from_ego.dtype, torch.float32)
    proj = img_from_ego.to(work)
    pts = points_ego.to(work)
    if pts.dim() == 2:
        pts = pts.unsqueeze(0).expand(proj.shape[0], -1, -1)
    homo = torch.cat([pts, torch.ones_like(pts[..., :1])], dim=-1)  # (B, P, 4)
    cam = torch.einsum("bvij,bpj->bvpi", proj, homo)  # (B, N_v, P, 4)
    depth = cam[..., 2]
    in_front = depth > EPS_DEPTH_M
    uv = cam[..., :2] / depth.clamp(min=EPS_DEPTH_M).unsqueeze(-1)
    h, w = float(image_size_hw[0]), float(image_size_hw[1])
    uv = uv / torch.tensor([w, h], device=uv.device, dtype=uv.dtype)
    inside = (uv > 0.0).all(-1) & (uv < 1.0).all(-1)
    return uv, in_front & inside


def warp_bev(
    prev_bev: torch.Tensor, cur_from_prev: torch.Tensor, bev_range_m: Sequence[float]
) -> torch.Tensor:
    """Resample a previous frame's BEV into the current ego frame.

    Cell (i, j) of the result holds the previous BEV bilinearly sampled at the previous-frame
    position of the current cell centre, ``prev_from_cur @ centre``, with ``prev_from_cur =
    inv(cur_from_prev)``; only the planar part (x, y and yaw) of the motion is used. Cells
    that the previous grid did not cover are zero.

    Args:
        prev_bev: ``(B, C, H_bev, W_bev)`` in the previous ego frame.
        cur_from_prev: ``(B, 4, 4)`` pose of the previous ego frame in the current one.
        bev_range_m: (x_min, x_max, y_min, y_max) of both grids.

    Returns:
        ``(B, C, H_bev, W_bev)`` in the current ego frame.
    """
    b, _, h, w = prev_bev.shape
    work = torch.promote_types(cur_from_prev.dtype, torch.float32)
    prev_from_cur = invert_transforms(cur_from_prev.to(work))
    centres = bev_cell_centers((h, w), bev_range_m, prev_bev.device, work).reshape(1, h * w, 2)
    rot = prev_from_cur[:, :2, :2]  # (B, 2, 2)
    trans = prev_from_cur[:, :2, 3]  # (B, 2)
    prev_xy = torch.einsum("bij,bqj->bqi", rot, centres.expand(b, -1, -1)) + trans[:, None, :]
    grid = ego_xy_to_grid(prev_xy, bev_range_m).view(b, h, w, 2).to(prev_bev.dtype)
    return F.grid_sample(prev_bev, grid, mode="bilinear", padding_mode="zeros", align_corners=False)


def cur_from_prev_poses(ego_from_past: torch.Tensor) -> torch.Tensor:
    """Step motions of a history: ``ego_from_past (B, T_h, 4, 4) -> (B, T_h - 1, 4, 4)``.

    Entry t-1 is ``inv(ego_from_past[:, t]) @ ego_from_past[:, t - 1]``: the pose of frame
    t-1's ego in frame t's ego (both poses being given in the current key frame's ego).
    """
    work = torch.promote_types(ego_from_past.dtype, torch.float32)
    poses = ego_from_past.to(work)
    return invert_transforms(poses[:, 1:]) @ poses[:, :-1]


def invert_transforms(matrices: torch.Tensor) -> torch.Tensor:
    """Inverses of ``(..., 4, 4)`` poses or camera projections, which are never singular.

    ``torch.linalg.inv_ex``: the inverse ``torch.linalg.inv`` computes, without its check of the
    solver's error code, which reads that code on the host (on a GPU the host would wait for the
    device in every forward).
    """
    return torch.linalg.inv_ex(matrices).inverse


__all__ = [
    "inside_bev_range",
    "EPS_DEPTH_M",
    "bev_cell_centers",
    "bev_reference_points",
    "cur_from_prev_poses",
    "ego_xy_to_cell",
    "ego_xy_to_grid",
    "invert_transforms",
    "pillar_points",
    "project_to_images",
    "sample_bev",
    "warp_bev",
]
