"""Dense BEV supervision of the map: the GT polylines drawn into the BEV grid (term ``map_seg``).

MapTR's vectorized loss trains the map through N_I matched instance queries; MapTRv2 adds an
auxiliary BEV segmentation of the same GT so that every BEV cell learns whether a divider,
a ped crossing's outline or a boundary runs through it, which speeds up learning. Here each GT
polyline ``(N_P, 2)`` (ego metres) is sampled at most half a cell apart along its segments, and
every BEV cell that a sample falls in is a positive of the element's class; the
map head's ``map_bev_seg (B, C, H_bev, W_bev)`` logits are scored with a sigmoid focal loss
summed over the cells and divided by the number of positive cells (over DDP ranks).
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import torch

from pipkit.losses.focal import sigmoid_focal_loss
from pipkit.losses.normalize import global_count
from pipkit.models.bev.grid import ego_xy_to_cell

MAX_SAMPLES_PER_SEGMENT = 512
"""Bound on the samples per segment (a segment longer than 256 cells keeps gaps)."""


def rasterize_polylines(
    pts_m: torch.Tensor,
    labels: torch.Tensor,
    num_classes: int,
    grid_hw: Sequence[int],
    bev_range_m: Sequence[float],
) -> torch.Tensor:
    """``(num_classes, H, W)`` float mask: 1 in every cell a polyline of that class passes through.

    Args:
        pts_m: ``(K, N_P, 2)`` ego-frame polylines (m); a closed element repeats its first point.
        labels: ``(K,)`` long classes in ``[0, num_classes)``.
        grid_hw: ``(H, W)`` of the BEV grid, rows along ego x, columns along ego y
            (:func:`pipkit.models.bev.grid.ego_xy_to_cell`).
        bev_range_m: ``(x_min, x_max, y_min, y_max)`` of the grid.

    Every segment is sampled at most half a cell apart (its end is the next segment's start), so
    the drawn line has no gap.
    """
    owner = torch.zeros(pts_m.shape[0], dtype=torch.long, device=pts_m.device)
    return _draw(pts_m, labels, owner, 1, num_classes, grid_hw, bev_range_m)[0]


def map_segmentation_targets(
    gt_map_pts: Sequence[torch.Tensor],
    gt_map_labels: Sequence[torch.Tensor],
    num_classes: int,
    grid_hw: Sequence[int],
    bev_range_m: Sequence[float],
) -> torch.Tensor:
    """``(B, num_classes, H, W)`` masks of B samples' GT map (:func:`rasterize_polylines` of each), drawn
    in one pass over all the batch's polylines."""
    b = len(gt_map_pts)
    device = gt_map_pts[0].device if b else torch.device("cpu")
    keep = [i for i, p in enumerate(gt_map_pts) if p.dim() == 3 and p.shape[0] > 0]
    if not keep:
        h, w = int(grid_hw[0]), int(grid_hw[1])
        return torch.zeros(b, num_classes, h, w, device=device)
    pts = torch.cat([gt_map_pts[i] for i in keep])
    labels = torch.cat([gt_map_labels[i] for i in keep])
    owner = torch.cat([torch.full((gt_map_pts[i].shape[0],), i, dtype=torch.long, device=device) for i in keep])
    return _draw(pts, labels, owner, b, num_classes, grid_hw, bev_range_m)


def _draw(pts_m: torch.Tensor, labels: torch.Tensor, owner: torch.Tensor, num_masks: int, num_classes: int,
          grid_hw: Sequence[int], bev_range_m: Sequence[float]) -> torch.Tensor:
    """``(num_masks, num_classes, H, W)``: polylines ``pts_m (K, N_P, 2)`` of classes ``labels (K,)`` drawn
    into mask ``owner (K,)``, every segment sampled at most half a cell apart."""
    h, w = int(grid_hw[0]), int(grid_hw[1])
    mask = torch.zeros(num_masks, num_classes, h, w, device=pts_m.device)
    if pts_m.shape[0] == 0 or pts_m.shape[1] == 0:
        return mask
    if pts_m.shape[1] == 1:
        dense = pts_m
    else:
        start, step = pts_m[:, :-1], pts_m[:, 1:] - pts_m[:, :-1]  # (K, N_P - 1, 2)
        x_min, x_max, y_min, y_max = (float(v) for v in bev_range_m)
        half_cell_m = 0.5 * min((x_max - x_min) / h, (y_max - y_min) / w)
        samples = int(min(max(math.ceil(float(step.norm(dim=-1).max()) / half_cell_m), 1), MAX_SAMPLES_PER_SEGMENT))
        t = torch.arange(samples, device=pts_m.device, dtype=pts_m.dtype) / samples
        dense = (start[:, :, None] + t[None, None, :, None] * step[:, :, None]).flatten(1, 2)
        dense = torch.cat([dense, pts_m[:, -1:]], dim=1)  # (K, S, 2) with the last point
    cell = torch.floor(ego_xy_to_cell(dense.float(), (h, w), bev_range_m) + 0.5).long()  # (K, S, 2)
    cls, who = labels[:, None].expand(-1, cell.shape[1]), owner[:, None].expand(-1, cell.shape[1])
    inside = (cell[..., 0] >= 0) & (cell[..., 0] < h) & (cell[..., 1] >= 0) & (cell[..., 1] < w)
    mask[who[inside], cls[inside], cell[..., 0][inside], cell[..., 1][inside]] = 1.0
    return mask


def map_segmentation_loss(
    logits: torch.Tensor,
    gt_map_pts: Sequence[torch.Tensor],
    gt_map_labels: Sequence[torch.Tensor],
    bev_range_m: Sequence[float],
    focal_alpha: float = 0.25,
    focal_gamma: float = 2.0,
) -> torch.Tensor:
    """``map_seg``: focal loss of ``logits (B, C, H, W)`` against the rasterized GT, per positive cell."""
    b, c, h, w = logits.shape
    if len(gt_map_pts) != b:
        raise ValueError(f"map_bev_seg holds {b} samples, the batch {len(gt_map_pts)}")
    target = map_segmentation_targets([p.to(logits.device) for p in gt_map_pts],
                                      [lab.to(logits.device) for lab in gt_map_labels], c, (h, w), bev_range_m)
    focal = sigmoid_focal_loss(logits.float(), target, alpha=focal_alpha, gamma=focal_gamma, reduction="sum")
    return focal / global_count(target.sum(), logits.device)


__all__ = ["map_segmentation_loss", "map_segmentation_targets", "rasterize_polylines"]
