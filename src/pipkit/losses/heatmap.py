"""Gaussian centre-heatmap targets for a BEV class heatmap (CenterNet / CenterPoint).

Each GT box puts a 2D Gaussian, peak exactly 1 at the cell that holds its centre, on its
class's channel; overlapping Gaussians of one class take the maximum. The radius r (cells)
is CornerNet's: the largest corner shift at which a box of the object's size (length along
ego x, width along ego y, in cells; heading ignored, as CenterPoint) still overlaps the GT
with IoU >= ``min_overlap``; ``r >= min_radius``; sigma = (2r + 1) / 6 and the Gaussian is
cut to the (2r + 1)² window. Boxes whose centre lies outside the BEV range draw nothing.
The grid convention is :mod:`pipkit.models.bev.grid`'s: rows along ego x, columns along ego y.
"""

from __future__ import annotations

from collections.abc import Sequence

import torch

from pipkit.models.bev.grid import ego_xy_to_cell


def gaussian_radius(length_cells: torch.Tensor, width_cells: torch.Tensor, min_overlap: float = 0.1) -> torch.Tensor:
    """CornerNet's radius ``(N,)`` for boxes of ``length x width`` cells: the minimum of its three cases."""
    h, w, o = length_cells, width_cells, min_overlap
    b1, c1 = h + w, w * h * (1 - o) / (1 + o)
    r1 = (b1 + (b1**2 - 4 * c1).clamp(min=0).sqrt()) / 2
    b2, c2 = 2 * (h + w), (1 - o) * w * h
    r2 = (b2 + (b2**2 - 16 * c2).clamp(min=0).sqrt()) / 2
    a3, b3, c3 = 4 * o, -2 * o * (h + w), (o - 1) * w * h
    r3 = (b3 + (b3**2 - 4 * a3 * c3).clamp(min=0).sqrt()) / 2
    return torch.minimum(torch.minimum(r1, r2), r3)


def centre_cells(xy: torch.Tensor, grid_hw: Sequence[int], bev_range_m: Sequence[float]) -> tuple[torch.Tensor, torch.Tensor]:
    """The cell holding each ego point ``xy (N, 2)``: ``(row, col) (N, 2)`` long and ``inside (N,)`` bool."""
    h, w = int(grid_hw[0]), int(grid_hw[1])
    cell = torch.floor(ego_xy_to_cell(xy, (h, w), bev_range_m) + 0.5).long()
    inside = (cell[:, 0] >= 0) & (cell[:, 0] < h) & (cell[:, 1] >= 0) & (cell[:, 1] < w)
    return cell, inside


def center_heatmap_targets(
    gt_boxes: Sequence[torch.Tensor],
    gt_labels: Sequence[torch.Tensor],
    heatmap_shape: Sequence[int],
    bev_range_m: Sequence[float],
    min_overlap: float = 0.1,
    min_radius: int = 1,
) -> torch.Tensor:
    """Targets ``(B, C, H, W)`` of a class heatmap.

    Args:
        gt_boxes: B tensors ``(M_b, >=6)`` (x, y, z, w, l, h, ...) in the ego frame, metres.
        gt_labels: B tensors ``(M_b,)`` class indices in [0, C).
        heatmap_shape: ``(C, H, W)``.
        bev_range_m: (x_min, x_max, y_min, y_max) the heatmap covers.
        min_overlap: IoU that fixes the radius.
        min_radius: smallest radius in cells.

    Returns:
        Gaussian targets in [0, 1]: exactly 1 at each (in-range) centre cell.
    """
    c, h, w = (int(v) for v in heatmap_shape)
    ref = gt_boxes[0] if len(gt_boxes) else torch.zeros(0)
    targets = torch.zeros(len(gt_boxes) * c, h * w, dtype=torch.float32, device=ref.device)
    boxes = torch.cat([g.reshape(-1, g.shape[-1])[:, :6].float() for g in gt_boxes]) if len(gt_boxes) else None
    if boxes is None or boxes.shape[0] == 0:
        return targets.view(len(gt_boxes), c, h, w)
    labels = torch.cat([lab.reshape(-1) for lab in gt_labels]).long().to(boxes.device)
    sample = torch.cat([torch.full((g.reshape(-1, g.shape[-1]).shape[0],), b, dtype=torch.long, device=boxes.device)
                        for b, g in enumerate(gt_boxes)])
    centre, inside = centre_cells(boxes[:, :2], (h, w), bev_range_m)  # (N, 2) row, col
    inside &= torch.isfinite(boxes).all(dim=1) & (labels >= 0) & (labels < c)
    if not bool(inside.any()):
        return targets.view(len(gt_boxes), c, h, w)
    boxes, labels, sample, centre = boxes[inside], labels[inside], sample[inside], centre[inside]
    x_min, x_max, y_min, y_max = (float(v) for v in bev_range_m)
    length_cells = boxes[:, 4] * (h / (x_max - x_min))
    width_cells = boxes[:, 3] * (w / (y_max - y_min))
    radius = gaussian_radius(length_cells, width_cells, min_overlap).floor().clamp(min=min_radius)
    sigma = (2 * radius + 1) / 6
    rows = torch.arange(h, device=boxes.device, dtype=torch.float32)
    cols = torch.arange(w, device=boxes.device, dtype=torch.float32)
    d_row = rows[None, :] - centre[:, :1].float()  # (N, H)
    d_col = cols[None, :] - centre[:, 1:].float()  # (N, W)
    g_row = torch.exp(-(d_row**2) / (2 * sigma[:, None] ** 2)) * (d_row.abs() <= radius[:, None])
    g_col = torch.exp(-(d_col**2) / (2 * sigma[:, None] ** 2)) * (d_col.abs() <= radius[:, None])
    gaussians = (g_row[:, :, None] * g_col[:, None, :]).view(-1, h * w)  # separable; peak exactly 1
    rows_of = (sample * c + labels)[:, None].expand(-1, h * w)
    targets.scatter_reduce_(0, rows_of, gaussians, "amax", include_self=True)
    return targets.view(len(gt_boxes), c, h, w)


__all__ = ["center_heatmap_targets", "gaussian_radius"]
