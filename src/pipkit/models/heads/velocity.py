"""Dense BEV velocity as the expected shift of a cost volume (GC-Net's soft-argmin, for motion).

The current BEV and the previous frame's BEV aligned to the current ego frame are compared
cell by cell within ``radius`` cells (:func:`~pipkit.models.ops.local_correlation`). Each cell
gets one logit per shift (dy, dx): the cosine scaled by a learnt inverse temperature, plus a
correction from convs over (both BEVs, the cosines) whose last layer starts at zero. The
velocity is the softmax-expected shift turned into m/s: an object at cell (i, j) now that was
at (i + dy, j + dx) a frame earlier moved by (-dy, -dx) cells in ``frame_interval_s``.

Before any training this already reads the direction of fast agents from the BEVs (on a demo
checkpoint whose velocity head had learnt nothing: cosine to the GT velocity 0.91 median for
agents above 5 m/s, docs/experiments.md); what it must learn is to tell standing objects, whose window is
flat, from moving ones. Trained by the L1 ``det_vel_map`` loss on the expectation, as
GC-Net / PSMNet train disparity, and by ``det_vel_shift``, a cross-entropy of the shift
logits at each GT centre against the GT displacement split over its 4 neighbouring shifts
(:func:`shift_targets`): a classification has no pull towards the median, which is what
kept the L1-trained velocity at 0 while most agents stand. Speeds reach ``radius`` cells per
frame along each axis.
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import torch
from torch import nn

from pipkit.models.ops.correlation import correlation_shifts, local_correlation


def dilated_conv_head(in_channels: int, channels: int, num_convs: int, out_channels: int) -> nn.Sequential:
    """(B, in_channels, H, W) -> (B, out_channels, H, W): ``num_convs`` 3x3 convs to ``channels``
    (dilations 1, 2, 4, ...) with GroupNorm and ReLU, then a 1x1 conv (the velocity heads' stack)."""
    layers: list[nn.Module] = []
    for i in range(num_convs):
        layers += [nn.Conv2d(in_channels if i == 0 else channels, channels, 3, padding=2**i, dilation=2**i),
                   nn.GroupNorm(math.gcd(32, channels), channels), nn.ReLU(inplace=True)]
    return nn.Sequential(*layers, nn.Conv2d(channels, out_channels, 1))


class CostVolumeVelocity(nn.Module):
    """``(bev, history_bev)`` -> velocity map ``(B, 2, H, W)`` (m/s, ego x / y).

    Args:
        embed_dims: C, the channels of both BEVs.
        radius: r, cells; ``(2r + 1)**2`` candidate shifts.
        frame_interval_s: seconds between the previous and the current frame (nuScenes key
            frames: 0.5 s times ``data.history_stride``).
        bev_range_m: ``(x_min, x_max, y_min, y_max)`` of the grid (rows: ego x, columns: ego y).
        num_convs: 3x3 convs (dilations 1, 2, 4, ...) of the logit correction.
        temperature: the initial softmax temperature of the cosines.
    """

    def __init__(
        self,
        embed_dims: int,
        radius: int,
        frame_interval_s: float,
        bev_range_m: Sequence[float],
        num_convs: int = 3,
        temperature: float = 0.05,
    ) -> None:
        super().__init__()
        if radius < 1:
            raise ValueError(f"the cost-volume velocity needs radius >= 1, got {radius}")
        if not frame_interval_s > 0:
            raise ValueError(f"frame_interval_s must be positive, got {frame_interval_s}")
        self.radius, self.frame_interval_s = int(radius), float(frame_interval_s)
        self.bev_range_m = tuple(float(v) for v in bev_range_m)
        k, c = (2 * self.radius + 1) ** 2, embed_dims
        self.correction = dilated_conv_head(2 * c + k, c, num_convs, k)
        nn.init.zeros_(self.correction[-1].weight)
        nn.init.zeros_(self.correction[-1].bias)
        self.log_inv_temperature = nn.Parameter(torch.tensor(-math.log(temperature)))

    def shift_velocities_mps(self, grid_hw: Sequence[int]) -> torch.Tensor:
        """``(K, 2)`` ego (vx, vy) in m/s of an object that sat ``correlation_shifts(radius)[k]`` cells
        away one frame earlier."""
        return shift_velocities_mps(self.radius, grid_hw, self.bev_range_m, self.frame_interval_s)

    def forward(self, bev: torch.Tensor, history_bev: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """``(velocity (B, 2, H, W) m/s, shift logits (B, K, H, W))``; the BEVs are detached, so
        the velocity terms do not reshape the BEV that detection and the map read."""
        bev, history_bev = bev.detach(), history_bev.detach()
        corr = local_correlation(bev, history_bev, self.radius).to(bev.dtype)  # (B, K, H, W)
        logits = corr * self.log_inv_temperature.exp() + self.correction(torch.cat([bev, history_bev, corr], dim=1))
        shift_mps = self.shift_velocities_mps(bev.shape[-2:]).to(corr.device)
        prob = logits.float().softmax(dim=1)
        velocity = torch.einsum("bkhw,kd->bdhw", prob, shift_mps)
        return velocity.to(bev.dtype), logits


def _cell_m(grid_hw: Sequence[int], bev_range_m: Sequence[float]) -> torch.Tensor:
    """``(2,)`` metres per cell along the rows (ego x) and the columns (ego y)."""
    x_min, x_max, y_min, y_max = (float(v) for v in bev_range_m)
    return torch.tensor([(x_max - x_min) / grid_hw[0], (y_max - y_min) / grid_hw[1]])


def shift_velocities_mps(
    radius: int, grid_hw: Sequence[int], bev_range_m: Sequence[float], frame_interval_s: float
) -> torch.Tensor:
    """``(K, 2)`` ego (vx, vy) m/s of each shift of :func:`~pipkit.models.ops.correlation_shifts`:
    an object now at a cell that sat (dy, dx) cells away one frame earlier (rows: ego x, columns: ego y)."""
    return -correlation_shifts(radius).float() * _cell_m(grid_hw, bev_range_m) / float(frame_interval_s)


def shift_targets(
    velocity_mps: torch.Tensor, radius: int, grid_hw: Sequence[int], bev_range_m: Sequence[float],
    frame_interval_s: float,
) -> torch.Tensor:
    """Soft class targets ``(N, K)`` over the shifts for GT velocities ``(N, 2)`` (ego vx, vy, m/s).

    The GT displacement in cells, ``-v * frame_interval_s / cell``, is clamped to the window
    (a faster agent gets the window's edge) and split bilinearly over its 4 neighbouring
    integer shifts, so the softmax-expected velocity of the target is the (clamped) GT
    velocity. Rows sum to 1.
    """
    cell_m = _cell_m(grid_hw, bev_range_m).to(velocity_mps)
    shift = (-velocity_mps * float(frame_interval_s) / cell_m).clamp(-radius, radius)  # (N, 2) cells
    low = shift.floor().clamp(-radius, radius - 1)
    frac = shift - low
    side = 2 * radius + 1
    target = velocity_mps.new_zeros(len(velocity_mps), side * side)
    for a in (0, 1):
        for b in (0, 1):
            dy, dx = low[:, 0] + a, low[:, 1] + b
            weight = (frac[:, 0] if a else 1 - frac[:, 0]) * (frac[:, 1] if b else 1 - frac[:, 1])
            index = ((dy + radius) * side + (dx + radius)).long().clamp(0, side * side - 1)
            target.scatter_add_(1, index[:, None], weight[:, None])
    return target


__all__ = ["CostVolumeVelocity", "dilated_conv_head", "shift_targets", "shift_velocities_mps"]
