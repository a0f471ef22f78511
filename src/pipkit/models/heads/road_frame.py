"""The road frame: the ego frame turned so that the BEV's dominant road direction lies along its axes.

A map head that learns lanes along the ego's axes fails where the ego turns and the roads cross
its BEV at an angle (docs/experiments.md, "The roads that turn"). With ``road_frame`` a head decodes its
queries in another frame: the ego frame turned about +z by ``road_angle`` (rad, in
(-pi/4, pi/4]), the direction its own BEV segmentation says the roads run in, modulo a quarter
turn (lanes and the roads that cross them are at right angles in a street grid, and a polyline
has no preferred end). Its points are turned back into the ego frame afterwards, so every
output keeps the ego frame of the model contract.

- :func:`road_angle_rad` reads the angle from the segmentation's probabilities: their
  gradient is across each drawn line, so the gradient angles, multiplied by 4 (which makes
  directions a quarter turn apart the same) and averaged weighted by the gradient's squared
  length, point along 4 x the road angle (a structure-tensor estimate for four-fold
  symmetry). The length of that mean over the total weight, the coherence in [0, 1], is 1
  where every line lies along one grid direction and near 0 for a blob or noise; below
  ``min_coherence`` the angle is 0 (the ego frame).
- :func:`resample_to_road_frame` resamples the BEV on the same cells of the road frame
  (``grid_sample``, bilinear, zeros outside the grid): with ``ego_from_road`` = R(angle), the
  road-frame cell at p shows what the ego-frame BEV holds at R(angle) p. Angle 0 gives back the
  BEV unchanged (the cell centres are sampled exactly).
- :func:`road_to_ego` turns ``(..., 2)`` road-frame points into the ego frame.
"""

from __future__ import annotations

from collections.abc import Sequence

import torch
import torch.nn.functional as F

from pipkit.models.motion.frame import rotate_xy

_SCHARR_ROWS = torch.tensor([[-3.0, -10.0, -3.0], [0.0, 0.0, 0.0], [3.0, 10.0, 3.0]]) / 32.0
"""d/d(row) of a 3x3 neighbourhood: the derivative along ego x (rows); its transpose is along y."""


def _cell_m(bev_range_m: Sequence[float], height: int, width: int) -> tuple[float, float]:
    x_min, x_max, y_min, y_max = (float(v) for v in bev_range_m)
    return (x_max - x_min) / height, (y_max - y_min) / width


def cell_centres_m(
    bev_range_m: Sequence[float], height: int, width: int, device: torch.device | None = None
) -> torch.Tensor:
    """``(H, W, 2)`` ego x, y (metres, float32) of a grid's cell centres (rows along x, columns along y)."""
    x_min, _, y_min, _ = (float(v) for v in bev_range_m)
    cell_x, cell_y = _cell_m(bev_range_m, height, width)
    xs = x_min + (torch.arange(height, device=device, dtype=torch.float32) + 0.5) * cell_x
    ys = y_min + (torch.arange(width, device=device, dtype=torch.float32) + 0.5) * cell_y
    return torch.stack(torch.meshgrid(xs, ys, indexing="ij"), dim=-1)


def scharr_gradient(prob: torch.Tensor, bev_range_m: Sequence[float]) -> torch.Tensor:
    """``(N, 1, H, W)`` float maps on the grid of ``bev_range_m`` -> ``(N, 2, H, W)``: their derivative along
    ego x (rows) and ego y (columns) per metre; the edges replicated, so no gradient where the grid ends."""
    cell_x, cell_y = _cell_m(bev_range_m, *prob.shape[-2:])
    kernel = torch.stack([_SCHARR_ROWS / cell_x, _SCHARR_ROWS.T / cell_y]).unsqueeze(1).to(prob)
    return F.conv2d(F.pad(prob, (1, 1, 1, 1), mode="replicate"), kernel)


def road_angle_rad(
    seg_logits: torch.Tensor, bev_range_m: Sequence[float], min_coherence: float = 0.0
) -> tuple[torch.Tensor, torch.Tensor]:
    """The dominant road direction of a BEV map segmentation, modulo a quarter turn.

    Args:
        seg_logits: ``(B, C, H, W)`` per-class map logits (``map_bev_seg``); the classes'
            probabilities are summed into one map of road lines. Not differentiated through.
        bev_range_m: ``(x_min, x_max, y_min, y_max)`` of the grid (rows along x, columns along y).
        min_coherence: below this coherence a sample's angle is 0.

    Returns:
        ``(angle (B,) rad in (-pi/4, pi/4], coherence (B,) in [0, 1])``, float32 whatever the
        logits' dtype (under bf16 autocast too).
    """
    if seg_logits.dim() != 4:
        raise ValueError(f"road_angle_rad needs (B, C, H, W) logits, got {tuple(seg_logits.shape)}")
    with torch.autocast(device_type=seg_logits.device.type, enabled=False):
        return _road_angle(seg_logits.detach().float(), bev_range_m, min_coherence)


def _road_angle(seg_logits: torch.Tensor, bev_range_m: Sequence[float], min_coherence: float) -> tuple[torch.Tensor, ...]:
    """:func:`road_angle_rad` in float32."""
    prob = seg_logits.sigmoid().sum(dim=1, keepdim=True)
    grad = scharr_gradient(prob, bev_range_m)  # (B, 2, H, W): d/dx, d/dy
    gx, gy = grad[:, 0].flatten(1), grad[:, 1].flatten(1)
    weight = gx.square() + gy.square()
    quad = 4.0 * torch.atan2(gy, gx)
    sum_cos, sum_sin = (weight * quad.cos()).sum(1), (weight * quad.sin()).sum(1)
    coherence = torch.hypot(sum_cos, sum_sin) / weight.sum(1).clamp_min(1e-12)
    angle = torch.atan2(sum_sin, sum_cos) / 4.0
    angle = torch.where(coherence >= min_coherence, angle, torch.zeros_like(angle))
    return angle, coherence


def resample_to_road_frame(bev: torch.Tensor, angle_rad: torch.Tensor, bev_range_m: Sequence[float]) -> torch.Tensor:
    """``(B, C, H, W)`` ego-frame BEV -> the same grid in the road frame turned by ``angle_rad (B,)``
    (the cell at road-frame point p holds the BEV at ego point R(angle) p; zeros outside the grid).
    Differentiable in ``bev``; the sampling runs in float32 (a bf16 grid would move the cell centres
    by up to an eighth of a cell) and the result has ``bev``'s dtype."""
    b, _, h, w = bev.shape
    x_min, x_max, y_min, y_max = (float(v) for v in bev_range_m)
    with torch.autocast(device_type=bev.device.type, enabled=False):
        road_xy = cell_centres_m(bev_range_m, h, w, bev.device).expand(b, h, w, 2)
        ego_xy = rotate_xy(road_xy, angle_rad.float())  # (B, H, W, 2)
        grid = torch.stack(
            [2.0 * (ego_xy[..., 1] - y_min) / (y_max - y_min) - 1.0,  # grid x = column = ego y
             2.0 * (ego_xy[..., 0] - x_min) / (x_max - x_min) - 1.0],  # grid y = row = ego x
            dim=-1,
        )
        out = F.grid_sample(bev.float(), grid, mode="bilinear", padding_mode="zeros", align_corners=False)
    return out.to(bev.dtype)


def road_to_ego(pts_m: torch.Tensor, angle_rad: torch.Tensor, batch_dim: int) -> torch.Tensor:
    """Road-frame points ``(..., B, ..., 2)`` (metres) -> ego frame, ``angle_rad (B,)`` turning
    the samples along dim ``batch_dim`` of ``pts_m``."""
    shape = [1] * (pts_m.dim() - 1)
    shape[batch_dim] = -1
    yaw = angle_rad.to(pts_m.dtype).view(shape).expand(pts_m.shape[:-1])
    return rotate_xy(pts_m, yaw)


__all__ = ["cell_centres_m", "resample_to_road_frame", "road_angle_rad", "road_to_ego", "scharr_gradient"]
