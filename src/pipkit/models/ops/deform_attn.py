"""Multi-scale deformable attention sampling (Deformable DETR), written with grid_sample.

No compiled extension: the same code runs on CPU and GPU, and autograd handles the
backward pass.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F


def multi_scale_deformable_attention(
    values: list[torch.Tensor],
    sampling_locations: torch.Tensor,
    attention_weights: torch.Tensor,
) -> torch.Tensor:
    """Attention-weighted bilinear samples of several feature levels.

    Args:
        values: one tensor per level ``(N, M, D, H_l, W_l)``: N batch (or batch x camera),
            M heads, D channels per head.
        sampling_locations: ``(N, Q, M, L, P, 2)`` normalized (x, y) in [0, 1] of each level
            (x along W, y along H); points outside sample zeros.
        attention_weights: ``(N, Q, M, L, P)``, usually a softmax over L * P.

    Returns:
        ``(N, Q, M * D)``.
    """
    n, q, m, num_levels, num_points, _ = sampling_locations.shape
    if len(values) != num_levels:
        raise ValueError(f"{len(values)} value levels but sampling locations for {num_levels}")
    grids = 2.0 * sampling_locations - 1.0
    weights = attention_weights.permute(0, 2, 1, 3, 4)  # (N, M, Q, L, P)
    out = None
    for level, value in enumerate(values):
        d = value.shape[2]
        v = value.flatten(0, 1)  # (N*M, D, H, W)
        g = grids[:, :, :, level].permute(0, 2, 1, 3, 4).flatten(0, 1)  # (N*M, Q, P, 2)
        sampled = F.grid_sample(v, g, mode="bilinear", padding_mode="zeros", align_corners=False)
        # the level's weighted sum over its points, added up level by level: no (N, M, D, Q, L, P) stack
        part = (sampled.view(n, m, d, q, num_points) * weights[:, :, None, :, level]).sum(dim=-1)  # (N, M, D, Q)
        out = part if out is None else out + part
    return out.permute(0, 3, 1, 2).reshape(n, q, m * d)
