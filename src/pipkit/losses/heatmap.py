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
    targets = torch.zeros(len(gt_boxes) * c, h * w, dtype=torch.float32, device=_device_of(gt_boxes))
    boxes, labels, sample = _flatten(gt_boxes, gt_labels)
    keep = (labels >= 0) & (labels < c)
    gaussians, inside = box_gaussians(boxes[keep], (h, w), bev_range_m, min_overlap, min_radius)
    if gaussians.shape[0]:
        rows_of = (sample[keep][inside] * c + labels[keep][inside])[:, None].expand(-1, h * w)
        targets.scatter_reduce_(0, rows_of, gaussians, "amax", include_self=True)
    return targets.view(len(gt_boxes), c, h, w)


def center_velocity_targets(
    gt_boxes: Sequence[torch.Tensor],
    grid_hw: Sequence[int],
    bev_range_m: Sequence[float],
    min_overlap: float = 0.1,
    min_radius: int = 1,
) -> tuple[torch.Tensor, torch.Tensor]:
    """Dense velocity targets over each GT box's heatmap Gaussian, class-agnostic.

    Every cell inside some box's Gaussian window takes the velocity of the box whose Gaussian is
    highest there (ties: the later box) and that Gaussian's value as its weight; the centre cell
    of a box that no other box outshines has weight exactly 1. Boxes without a finite velocity
    draw nothing.

    Args:
        gt_boxes: B tensors ``(M_b, 9)`` (x, y, z, w, l, h, yaw, vx, vy) in the ego frame, m and m/s.
        grid_hw: ``(H, W)`` of the velocity map.
        bev_range_m, min_overlap, min_radius: as :func:`center_heatmap_targets`.

    Returns:
        ``velocity (B, 2, H, W)`` in m/s (0 where no box reaches) and ``weight (B, H, W)`` in [0, 1].
    """
    h, w = int(grid_hw[0]), int(grid_hw[1])
    device = _device_of(gt_boxes)
    velocity = torch.zeros(len(gt_boxes), h * w, 2, dtype=torch.float32, device=device)
    weight = torch.zeros(len(gt_boxes), h * w, dtype=torch.float32, device=device)
    boxes, _, sample = _flatten(gt_boxes, None)
    keep = torch.isfinite(boxes[:, 7:9]).all(dim=1) if boxes.shape[1] >= 9 else torch.zeros_like(sample, dtype=torch.bool)
    gaussians, inside = box_gaussians(boxes[keep], (h, w), bev_range_m, min_overlap, min_radius)
    if not gaussians.shape[0]:
        return velocity.permute(0, 2, 1).reshape(len(gt_boxes), 2, h, w), weight.view(len(gt_boxes), h, w)
    sample, box_velocity = sample[keep][inside], boxes[keep][inside][:, 7:9]
    weight.scatter_reduce_(0, sample[:, None].expand(-1, h * w), gaussians, "amax", include_self=True)
    # the owner of a cell: the (last) box whose Gaussian equals the cell's maximum there
    rank = torch.arange(1, gaussians.shape[0] + 1, device=device, dtype=torch.float32)[:, None]
    is_owner = (gaussians > 0) & (gaussians >= weight[sample])
    owner = torch.zeros_like(weight).scatter_reduce_(
        0, sample[:, None].expand(-1, h * w), is_owner * rank, "amax", include_self=True
    ).long()  # (B, H*W), 0 = no box
    owned = owner > 0
    velocity[owned] = box_velocity[owner[owned] - 1]
    return velocity.permute(0, 2, 1).reshape(len(gt_boxes), 2, h, w), weight.view(len(gt_boxes), h, w)


def box_gaussians(
    boxes: torch.Tensor, grid_hw: Sequence[int], bev_range_m: Sequence[float], min_overlap: float, min_radius: int
) -> tuple[torch.Tensor, torch.Tensor]:
    """Each box's Gaussian over the grid (see the module docstring).

    Args:
        boxes: ``(N, >=6)`` (x, y, z, w, l, h, ...) in the ego frame, metres.

    Returns:
        ``gaussians (N_in, H*W)`` for the boxes that are finite and centred inside the grid, and
        ``inside (N,)``, the mask of those boxes.
    """
    h, w = int(grid_hw[0]), int(grid_hw[1])
    centre, inside = centre_cells(boxes[:, :2], (h, w), bev_range_m)  # (N, 2) row, col
    inside &= torch.isfinite(boxes[:, :6]).all(dim=1)
    boxes, centre = boxes[inside], centre[inside]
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
    return (g_row[:, :, None] * g_col[:, None, :]).view(-1, h * w), inside  # separable; peak exactly 1


def _device_of(gt_boxes: Sequence[torch.Tensor]) -> torch.device:
    return gt_boxes[0].device if len(gt_boxes) else torch.device("cpu")


def _flatten(
    gt_boxes: Sequence[torch.Tensor], gt_labels: Sequence[torch.Tensor] | None
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """All samples' boxes ``(N, D)`` float, labels ``(N,)`` long (zeros without ``gt_labels``) and sample index ``(N,)``."""
    device = _device_of(gt_boxes)
    flat = [g.reshape(-1, g.shape[-1]).float() for g in gt_boxes]
    dim = max((f.shape[1] for f in flat), default=9)
    boxes = torch.cat(flat) if flat else torch.zeros(0, dim, device=device)
    sample = torch.cat([torch.full((f.shape[0],), b, dtype=torch.long, device=device) for b, f in enumerate(flat)]) \
        if flat else torch.zeros(0, dtype=torch.long, device=device)
    if gt_labels is None:
        return boxes, torch.zeros_like(sample), sample
    labels = torch.cat([lab.reshape(-1) for lab in gt_labels]).long().to(device) if len(gt_labels) else sample
    return boxes, labels, sample


__all__ = ["box_gaussians", "center_heatmap_targets", "center_velocity_targets", "gaussian_radius"]
