"""Multi-scale deformable attention over chunks of queries, each chunk under activation checkpointing.

The reference op (:func:`pipkit.models.ops.deform_attn.multi_scale_deformable_attention`) samples a
per-level ``(N * M, D, Q, P)`` tensor and autograd keeps it for the backward pass: for BEVFormer's
spatial cross-attention at 200 x 200 cells, six cameras and 8 points that tensor is the largest
activation of a layer. Here the queries are split into chunks of ``chunk_queries``; each chunk calls
the reference op (so whatever kernel serves that entry point serves each chunk) and, when gradients
are on, runs under ``torch.utils.checkpoint`` so that only its inputs are kept and its samples are
recomputed chunk by chunk in the backward (the chunked im2col of mmcv's deformable convolution,
``im2col_step``, applied to the queries; the result is the same up to float summation order, which
does not change here: each query's sum is computed whole inside its chunk).
"""

from __future__ import annotations

import torch
import torch.utils.checkpoint

from pipkit.models.ops import deform_attn


def chunked_deformable_attention(
    values: list[torch.Tensor],
    sampling_locations: torch.Tensor,
    attention_weights: torch.Tensor,
    chunk_queries: int | None,
) -> torch.Tensor:
    """The reference op's result, computed ``chunk_queries`` queries at a time.

    Args:
        values: one tensor per level ``(N, M, D, H_l, W_l)``.
        sampling_locations: ``(N, Q, M, L, P, 2)`` normalized (x, y) in [0, 1].
        attention_weights: ``(N, Q, M, L, P)``.
        chunk_queries: queries per chunk; ``None`` (or at least Q): one call of the reference op,
            as if unchunked (no checkpointing either).

    Returns:
        ``(N, Q, M * D)``.
    """
    q = sampling_locations.shape[1]
    if chunk_queries is None or chunk_queries >= q:
        return deform_attn.multi_scale_deformable_attention(values, sampling_locations, attention_weights)
    outs = []
    for start in range(0, q, chunk_queries):
        loc = sampling_locations[:, start:start + chunk_queries]
        weights = attention_weights[:, start:start + chunk_queries]
        if torch.is_grad_enabled():
            outs.append(torch.utils.checkpoint.checkpoint(
                deform_attn.multi_scale_deformable_attention, values, loc, weights, use_reentrant=False))
        else:
            outs.append(deform_attn.multi_scale_deformable_attention(values, loc, weights))
    return torch.cat(outs, dim=1)


__all__ = ["chunked_deformable_attention"]
