"""``bev_depth``: explicit depth supervision of a lifting BEV encoder from LIDAR_TOP points (BEVDepth).

An LSS encoder lifts each feature cell of each camera along a softmax over D depth bins
(``depth_bins_m = [d_min, d_max, step]``, bin k covering ``[d_min + k * step, d_min + (k + 1) *
step)``). The target of a cell is the bin of the nearest LIDAR_TOP point whose pixel falls in it
(BEVDepth keeps the minimum depth per downsampled cell: the first surface along the ray); cells
without a point, or whose nearest point lies outside the bins, are not scored. The term is the
cross-entropy of the cell's depth logits against that bin, averaged over the scored cells of the
batch (0, with a gradient path, when there are none).

Pixels follow the pixel-edge convention: feature cell (i, j) of an (h, w) map over an (H, W) image
covers ``[j, j + 1) * W / w`` by ``[i, i + 1) * H / h``, as the encoder's frustum does.
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import torch
import torch.nn.functional as F

from pipkit.models.bev.lss import depth_bin_centers


def depth_bin_targets(
    depth_uvd: Sequence[torch.Tensor],
    num_cameras: int,
    feat_hw: Sequence[int],
    image_size_hw: Sequence[int],
    depth_bins_m: Sequence[float],
) -> tuple[torch.Tensor, torch.Tensor]:
    """Each feature cell's target bin.

    Args:
        depth_uvd: B tensors ``(P_b, 4)`` of rows (camera, u px, v px, depth m) (``Batch.gt_depth_uvd``).
        num_cameras: N_v.
        feat_hw: (h, w) of the depth logits' grid.
        image_size_hw: (H, W) of the images the pixels are in.
        depth_bins_m: [d_min, d_max, step]; D = ceil((d_max - d_min) / step) bins.

    Returns:
        ``target (B, N_v, h, w)`` long, the bin of the cell's nearest point (0 where not scored), and
        ``valid (B, N_v, h, w)`` bool, the cells that are scored.
    """
    d_min, _, step = (float(v) for v in depth_bins_m)
    num_bins = len(depth_bin_centers(depth_bins_m))
    h, w = int(feat_hw[0]), int(feat_hw[1])
    img_h, img_w = float(image_size_hw[0]), float(image_size_hw[1])
    b = len(depth_uvd)
    if b == 0:
        raise ValueError("depth_bin_targets needs at least one sample")
    device = depth_uvd[0].device
    rows = torch.cat([F.pad(p.float().reshape(-1, 4), (1, 0), value=float(i)) for i, p in enumerate(depth_uvd)])
    sample, cam, u, v, depth = rows.unbind(dim=1)
    col = torch.floor(u * (w / img_w)).long().clamp(0, w - 1)
    row = torch.floor(v * (h / img_h)).long().clamp(0, h - 1)
    cell = ((sample.long() * num_cameras + cam.long()) * h + row) * w + col
    nearest = torch.full((b * num_cameras * h * w,), math.inf, device=device)
    nearest = nearest.scatter_reduce(0, cell, depth, reduce="amin", include_self=True)
    k = torch.floor((nearest - d_min) / step)
    valid = torch.isfinite(nearest) & (k >= 0) & (k < num_bins)
    target = torch.where(valid, k, torch.zeros_like(k)).long()
    shape = (b, num_cameras, h, w)
    return target.view(shape), valid.view(shape)


def depth_loss(
    depth_logits: torch.Tensor,
    depth_uvd: Sequence[torch.Tensor],
    image_size_hw: Sequence[int],
    depth_bins_m: Sequence[float],
) -> torch.Tensor:
    """Mean cross-entropy of ``depth_logits (B, N_v, D, h, w)`` against :func:`depth_bin_targets` over
    the scored cells; a scalar (0 with a gradient path when no cell is scored)."""
    b, n_v, num_bins, h, w = depth_logits.shape
    expected = len(depth_bin_centers(depth_bins_m))
    if num_bins != expected:
        raise ValueError(f"bev_depth: the depth logits have {num_bins} bins, depth_bins_m {list(depth_bins_m)} "
                         f"gives {expected}")
    if len(depth_uvd) != b:
        raise ValueError(f"bev_depth: {len(depth_uvd)} samples of depth points for a batch of {b}")
    target, valid = depth_bin_targets(depth_uvd, n_v, (h, w), image_size_hw, depth_bins_m)
    log_probs = F.log_softmax(depth_logits.float(), dim=2)
    picked = log_probs.gather(2, target.unsqueeze(2)).squeeze(2)  # (B, N_v, h, w)
    scored = valid.to(picked.dtype)
    return -(picked * scored).sum() / scored.sum().clamp(min=1.0)


__all__ = ["depth_bin_targets", "depth_loss"]
