"""Map queries that start on the BEV segmentation's lines (``query_init="segmentation"`` or ``"mixed"``).

The learned queries of :class:`~pipkit.models.heads.map.MapTRHead` start every sample from the same
points: a map of where lanes usually lie around the ego. Where a road crosses the BEV at an angle the
segmentation can read it (docs/experiments.md, "The sampler with more turned samples": its angle
improves) while the points, which start along the ego's axes, do not follow. Starting each instance on
a line the segmentation draws, along that line, is the map's counterpart of the detection head's
heatmap queries:

- :func:`line_peaks`: the ``k`` highest local maxima of the segmentation inside ``map_range_m``,
  NMS-ed on the max over classes (so no two of them lie within ``kernel // 2`` cells of each other;
  where fewer stand out, the strongest suppressed cells fill up), with the class whose probability is
  highest there;
- :func:`line_directions`: the direction of that class's line at each peak, from its probability's
  structure tensor (the squared Scharr gradient in metres, averaged over a ``window`` x ``window``
  neighbourhood): the line runs across its dominant gradient, a unit vector in the ego frame, sign
  arbitrary (a polyline has no preferred end);
- :func:`line_references`: ``num_points`` points evenly spaced over ``2 * half_length_m`` along that
  direction, centred on the peak, in map-normalized coordinates kept inside (0.01, 0.99).

None of it is differentiated: the segmentation learns from its own loss (``map_seg``), as the
heatmap does from ``det_heatmap``. On the demo neither start beats the learned queries: with
``"segmentation"`` the start lines crowd onto the strongest roads and the map does not learn, with
``"mixed"`` it maps less (docs/experiments.md, "Map queries that start on the segmentation").
"""

from __future__ import annotations

from collections.abc import Sequence

import torch
import torch.nn.functional as F

from pipkit.models.heads.common import metres_to_normalized, normalized_to_metres
from pipkit.models.heads.det import cell_uv
from pipkit.models.heads.road_frame import cell_centres_m, scharr_gradient

_SUPPRESSED = 0.1
"""A cell the NMS suppresses ranks with this fraction of its probability: a line cell of probability 0.9
comes after every maximum above 0.09 and before the maxima of a near-flat background."""

_EDGE_UV = 0.01
"""Start points stay this far inside the map range (normalized), so their logits stay finite and small."""


def cells_inside(
    bev_shape: Sequence[int], bev_range_m: Sequence[float], map_range_m: Sequence[float],
    device: torch.device | None = None,
) -> torch.Tensor:
    """``(H, W)`` bool on ``device``: the cells of a ``bev_shape`` grid over ``bev_range_m`` whose centre lies
    strictly inside ``map_range_m``, the cells an instance may start on."""
    centres = cell_centres_m(bev_range_m, int(bev_shape[0]), int(bev_shape[1]), device)
    x_min, x_max, y_min, y_max = (float(v) for v in map_range_m)
    return ((centres[..., 0] > x_min) & (centres[..., 0] < x_max)
            & (centres[..., 1] > y_min) & (centres[..., 1] < y_max))


def line_peaks(
    seg_logits: torch.Tensor, k: int, bev_range_m: Sequence[float], map_range_m: Sequence[float], kernel: int = 5,
    min_prob: float = 0.5,
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """The ``k`` strongest line cells of a map segmentation inside ``map_range_m``.

    Args:
        seg_logits: ``(B, C, H, W)`` per-class logits on the BEV grid (``map_bev_seg``).
        k: peaks per sample; at most the number of cells whose centre lies in ``map_range_m``.
        bev_range_m, map_range_m: ``(x_min, x_max, y_min, y_max)`` of the grid and of the map.
        kernel: odd max-pool NMS window in cells (1: no NMS).
        min_prob: the probability a maximum needs to count as sure (the third output).

    Returns:
        ``(cell_index (B, k) long, row-major over H * W; class_index (B, k) long; sure (B, k) bool: the
        cell is an NMS maximum of probability >= min_prob)``: the maxima that
        survive the NMS, strongest first, and the strongest cells the NMS suppresses, ranked at a tenth
        of their probability (so they fill up where fewer than ``k`` maxima stand out of the
        background); all inside ``map_range_m``, no gradient.
    """
    if seg_logits.dim() != 4:
        raise ValueError(f"line_peaks needs (B, C, H, W) logits, got {tuple(seg_logits.shape)}")
    if kernel < 1 or kernel % 2 == 0:
        raise ValueError(f"the NMS kernel must be a positive odd number of cells, got {kernel}")
    inside = cells_inside(seg_logits.shape[-2:], bev_range_m, map_range_m, seg_logits.device)
    if k > int(inside.sum()):
        raise ValueError(f"cannot start {k} map instances on the {int(inside.sum())} BEV cells inside map_range_m")
    prob, classes = seg_logits.detach().float().sigmoid().max(dim=1)  # (B, H, W)
    is_max = prob == F.max_pool2d(prob[:, None], kernel, stride=1, padding=kernel // 2)[:, 0]
    score = torch.where(is_max, prob, _SUPPRESSED * prob).masked_fill(~inside, -1.0)
    top = score.flatten(1).topk(k, dim=1).indices  # (B, k) over H * W
    sure = (is_max & (prob >= min_prob)).flatten(1).gather(1, top)
    return top, classes.flatten(1).gather(1, top), sure


def line_directions(
    seg_logits: torch.Tensor, cell_index: torch.Tensor, class_index: torch.Tensor,
    bev_range_m: Sequence[float], window: int = 5,
) -> torch.Tensor:
    """The direction of the segmented line of class ``class_index`` at each cell ``cell_index``.

    Args:
        seg_logits: ``(B, C, H, W)`` per-class logits.
        cell_index, class_index: ``(B, K)`` long, as :func:`line_peaks` returns them.
        bev_range_m: ``(x_min, x_max, y_min, y_max)`` of the grid.
        window: odd side, in cells, of the neighbourhood the structure tensor is averaged over.

    Returns:
        ``(B, K, 2)`` unit vectors (ego x, y) along the line, float32; no gradient. Where the
        neighbourhood is flat the direction is ego x.
    """
    if window < 1 or window % 2 == 0:
        raise ValueError(f"the structure-tensor window must be a positive odd number of cells, got {window}")
    b, c, h, w = seg_logits.shape
    with torch.autocast(device_type=seg_logits.device.type, enabled=False):
        prob = seg_logits.detach().float().sigmoid().flatten(0, 1).unsqueeze(1)  # (B * C, 1, H, W)
        grad = scharr_gradient(prob, bev_range_m)  # (B * C, 2, H, W)
        gx, gy = grad[:, 0], grad[:, 1]
        tensor = torch.stack([gx * gx, gx * gy, gy * gy], dim=1)  # (B * C, 3, H, W)
        tensor = F.avg_pool2d(tensor, window, stride=1, padding=window // 2, count_include_pad=False)
        tensor = tensor.view(b, c, 3, h * w)
        flat = class_index * (h * w) + cell_index  # (B, K) over C * H * W
        jxx, jxy, jyy = (tensor[:, :, i].flatten(1).gather(1, flat) for i in range(3))
        across = 0.5 * torch.atan2(2.0 * jxy, jxx - jyy)  # the dominant gradient's angle
        along = across + 0.5 * torch.pi
        flat_nbhd = (jxx + jyy) <= 1e-12
        along = torch.where(flat_nbhd, torch.zeros_like(along), along)
        return torch.stack([along.cos(), along.sin()], dim=-1)


def line_references(
    cell_index: torch.Tensor, direction: torch.Tensor, num_points: int, half_length_m: float,
    bev_shape: Sequence[int], bev_range_m: Sequence[float], map_range_m: Sequence[float],
) -> torch.Tensor:
    """Start points of each instance: ``num_points`` evenly over ``[-half_length_m, half_length_m]``
    along ``direction (B, K, 2)`` through the centre of cell ``cell_index (B, K)``.

    Returns:
        ``(B, K, num_points, 2)`` map-normalized (u along ego x, v along ego y), inside
        ``[0.01, 0.99]`` (a point the line takes past the map's edge is clamped onto it).
    """
    if num_points < 2 or half_length_m <= 0:
        raise ValueError(f"a start line needs num_points >= 2 and half_length_m > 0, got {num_points}, {half_length_m}")
    centre_m = normalized_to_metres(cell_uv(cell_index, bev_shape).to(direction), bev_range_m)  # (B, K, 2)
    offsets = torch.linspace(-half_length_m, half_length_m, num_points, device=direction.device, dtype=direction.dtype)
    pts_m = centre_m[:, :, None, :] + offsets[None, None, :, None] * direction[:, :, None, :]
    return metres_to_normalized(pts_m, map_range_m).clamp(_EDGE_UV, 1.0 - _EDGE_UV)


def sample_bev(bev: torch.Tensor, uv: torch.Tensor) -> torch.Tensor:
    """Bilinear BEV features at BEV-normalized points: ``bev (B, C, H, W)``, ``uv (B, N, 2)`` (u along
    rows = ego x, v along columns = ego y; 0 / 1 at the grid's edges) -> ``(B, N, C)`` in ``bev``'s dtype,
    zeros outside. The sampling runs in float32: a bf16 grid would move the points by up to an eighth of a cell."""
    grid = (2.0 * uv.float().flip(-1) - 1.0).unsqueeze(2)  # grid x = column = v, grid y = row = u
    with torch.autocast(device_type=bev.device.type, enabled=False):
        out = F.grid_sample(bev.float(), grid, mode="bilinear", padding_mode="zeros", align_corners=False)
    return out[..., 0].transpose(1, 2).to(bev.dtype)


__all__ = ["cells_inside", "line_directions", "line_peaks", "line_references", "sample_bev"]
