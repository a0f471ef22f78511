"""The direction the roads of a BEV map segmentation run in, modulo a quarter turn.

A diagnosis of a map head's BEV segmentation (``map_bev_seg``): ``bench/diagnose_map.py`` compares
the angle read here with the GT dividers' own direction, which tells a segmentation that sees a
turned road at its angle from one that draws it along the ego's axes.

:func:`road_angle_rad` reads the angle from the segmentation's probabilities: their gradient is
across each drawn line, so the gradient angles, multiplied by 4 (which makes directions a quarter
turn apart the same: lanes and the roads that cross them are at right angles in a street grid, and
a polyline has no preferred end) and averaged weighted by the gradient's squared length, point along
4 x the road angle (a structure-tensor estimate for four-fold symmetry). The length of that mean
over the total weight, the coherence in [0, 1], is 1 where every line lies along one grid direction
and near 0 for a blob or noise.
"""

from __future__ import annotations

from collections.abc import Sequence

import torch
import torch.nn.functional as F

_SCHARR_ROWS = torch.tensor([[-3.0, -10.0, -3.0], [0.0, 0.0, 0.0], [3.0, 10.0, 3.0]]) / 32.0
"""d/d(row) of a 3x3 neighbourhood: the derivative along ego x (rows); its transpose is along y."""


def scharr_gradient(prob: torch.Tensor, bev_range_m: Sequence[float]) -> torch.Tensor:
    """``(N, 1, H, W)`` float maps on the grid of ``bev_range_m`` -> ``(N, 2, H, W)``: their derivative along
    ego x (rows) and ego y (columns) per metre; the edges replicated, so no gradient where the grid ends."""
    x_min, x_max, y_min, y_max = (float(v) for v in bev_range_m)
    height, width = prob.shape[-2:]
    cell_x, cell_y = (x_max - x_min) / height, (y_max - y_min) / width
    kernel = torch.stack([_SCHARR_ROWS / cell_x, _SCHARR_ROWS.T / cell_y]).unsqueeze(1).to(prob)
    return F.conv2d(F.pad(prob, (1, 1, 1, 1), mode="replicate"), kernel)


def road_angle_rad(seg_logits: torch.Tensor, bev_range_m: Sequence[float]) -> tuple[torch.Tensor, torch.Tensor]:
    """The dominant road direction of a BEV map segmentation, modulo a quarter turn.

    Args:
        seg_logits: ``(B, C, H, W)`` per-class map logits (``map_bev_seg``); the classes'
            probabilities are summed into one map of road lines. Not differentiated through.
        bev_range_m: ``(x_min, x_max, y_min, y_max)`` of the grid (rows along x, columns along y).

    Returns:
        ``(angle (B,) rad in (-pi/4, pi/4], coherence (B,) in [0, 1])``, float32 whatever the
        logits' dtype (under bf16 autocast too).
    """
    if seg_logits.dim() != 4:
        raise ValueError(f"road_angle_rad needs (B, C, H, W) logits, got {tuple(seg_logits.shape)}")
    with torch.autocast(device_type=seg_logits.device.type, enabled=False):
        prob = seg_logits.detach().float().sigmoid().sum(dim=1, keepdim=True)
        grad = scharr_gradient(prob, bev_range_m)  # (B, 2, H, W): d/dx, d/dy
        gx, gy = grad[:, 0].flatten(1), grad[:, 1].flatten(1)
        weight = gx.square() + gy.square()
        quad = 4.0 * torch.atan2(gy, gx)
        sum_cos, sum_sin = (weight * quad.cos()).sum(1), (weight * quad.sin()).sum(1)
        coherence = torch.hypot(sum_cos, sum_sin) / weight.sum(1).clamp_min(1e-12)
        return torch.atan2(sum_sin, sum_cos) / 4.0, coherence


__all__ = ["road_angle_rad", "scharr_gradient"]
