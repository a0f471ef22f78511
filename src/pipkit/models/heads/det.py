"""DETR-style 3D agent detection head on the BEV (BEVFormer's head, 2D reference points).

N_A agent queries, each with a learned reference point (x, y) in the BEV, go through
``num_layers`` decoder layers (:class:`~pipkit.models.heads.common.DecoderLayer`); after each
layer a classification branch and a regression branch (one per layer) predict the class
logits and the box, and the box centre becomes the next layer's reference point (iterative
refinement in logit space, detached between layers as in Deformable DETR / BEVFormer).

Box regression (per query, 10 numbers) ``(dx, dy, z, log w, log l, log h, sin, cos, vx, vy)``
is decoded to ``(x, y, z, w, l, h, sin, cos, vx, vy)``: ``(x, y) = range(sigmoid(dx, dy +
logit(ref)))`` in metres inside ``bev_range_m``, ``z`` metres, sizes ``exp`` of the log-size
(clamped to [-6, 6] before exp, so always positive), sin / cos of the yaw unnormalized,
velocity in m/s. The query's positional embedding is a learned vector plus an MLP of the
sinusoidal embedding of its current reference point (DAB-DETR), so a refined query knows
where it now is.
"""

from __future__ import annotations

from collections.abc import Sequence

import torch
from torch import nn

from pipkit.bases import DetHead
from pipkit.models.heads.common import (
    DecoderLayer,
    bias_for_prior,
    check_positive,
    inverse_sigmoid,
    mlp,
    normalized_to_metres,
    sine_embedding,
)
from pipkit.registry import register

BOX_CODE_SIZE = 10
"""``(x, y, z, w, l, h, sin, cos, vx, vy)``."""
LOG_SIZE_CLAMP = 6.0


def decode_boxes(
    reg: torch.Tensor, reference_uv: torch.Tensor, bev_range_m: Sequence[float]
) -> tuple[torch.Tensor, torch.Tensor]:
    """Raw regression -> decoded boxes.

    Args:
        reg: ``(..., 10)`` (dx, dy, z, log w, log l, log h, sin, cos, vx, vy); dx, dy are
            offsets in logit space of the normalized reference.
        reference_uv: ``(..., 2)`` normalized reference points (ego order).
        bev_range_m: (x_min, x_max, y_min, y_max).

    Returns:
        ``(boxes (..., 10) (x, y, z, w, l, h, sin, cos, vx, vy), centre_uv (..., 2))``, the
        second normalized, for the next layer's reference points.
    """
    centre_uv = (reg[..., :2] + inverse_sigmoid(reference_uv)).sigmoid()
    xy = normalized_to_metres(centre_uv, bev_range_m)
    sizes = reg[..., 3:6].clamp(-LOG_SIZE_CLAMP, LOG_SIZE_CLAMP).exp()
    boxes = torch.cat([xy, reg[..., 2:3], sizes, reg[..., 6:10]], dim=-1)
    return boxes, centre_uv


@register("det_head", "detr")
class DETRDetHead(DetHead):
    """DETR detection head with iterative reference-point refinement; see the module docstring.

    Args:
        embed_dims: C, query width; must equal the BEV channels and be divisible by 4 and by
            ``num_heads``.
        num_queries: N_A.
        num_layers: decoder layers L (each gets its own class / box branches).
        num_heads: attention heads (self- and cross-attention).
        num_points: deformable sampling points per head.
        num_classes: detection classes (sigmoid, focal loss), 10 for nuScenes.
        bev_range_m: (x_min, x_max, y_min, y_max) of the BEV grid; passed by the assembler.
        dropout: in attention and FFN.
    """

    def __init__(
        self,
        embed_dims: int = 256,
        num_queries: int = 300,
        num_layers: int = 6,
        num_heads: int = 8,
        num_points: int = 4,
        num_classes: int = 10,
        *,
        bev_range_m: Sequence[float],
        dropout: float = 0.1,
    ) -> None:
        super().__init__()
        check_positive(
            embed_dims=embed_dims, num_queries=num_queries, num_layers=num_layers,
            num_heads=num_heads, num_points=num_points, num_classes=num_classes,
        )
        if embed_dims % 4:
            raise ValueError(f"embed_dims must be divisible by 4, got {embed_dims}")
        self.embed_dims, self.num_queries, self.num_layers = embed_dims, num_queries, num_layers
        self.num_classes = num_classes
        self.bev_range_m = tuple(float(v) for v in bev_range_m)
        self.query_embedding = nn.Embedding(num_queries, 2 * embed_dims)  # (positional, content)
        self.reference_logits = nn.Parameter(torch.empty(num_queries, 2))
        self.ref_pos_mlp = mlp(embed_dims, embed_dims, embed_dims, 2)
        self.layers = nn.ModuleList(
            DecoderLayer(embed_dims, num_heads, num_points, 2 * embed_dims, dropout) for _ in range(num_layers)
        )
        self.cls_branches = nn.ModuleList(
            mlp(embed_dims, embed_dims, num_classes, 3, layer_norm=True) for _ in range(num_layers)
        )
        self.reg_branches = nn.ModuleList(mlp(embed_dims, embed_dims, BOX_CODE_SIZE, 3) for _ in range(num_layers))
        self.reset_parameters()

    def reset_parameters(self) -> None:
        """Reference points uniform over the BEV; class bias for a 0.01 prior; zero box bias."""
        with torch.no_grad():
            self.reference_logits.copy_(inverse_sigmoid(torch.rand(self.num_queries, 2)))
        for branch in self.cls_branches:
            nn.init.constant_(branch[-1].bias, bias_for_prior(0.01))
        for branch in self.reg_branches:
            nn.init.zeros_(branch[-1].bias)

    def forward(self, bev: torch.Tensor) -> dict[str, torch.Tensor]:
        """Detect agents.

        Args:
            bev: ``(B, C, H_bev, W_bev)``.

        Returns:
            dict with ``det_logits (L, B, N_A, num_classes)``, ``det_boxes (L, B, N_A, 10)``
            (x, y, z, w, l, h, sin, cos, vx, vy; metres, m/s, ego frame) and
            ``agent_queries (B, N_A, C)`` (last layer).
        """
        b = bev.shape[0]
        pos_embed, query = self.query_embedding.weight.split(self.embed_dims, dim=-1)
        pos_embed = pos_embed.unsqueeze(0).expand(b, -1, -1)
        query = query.unsqueeze(0).expand(b, -1, -1)
        reference = self.reference_logits.sigmoid().unsqueeze(0).expand(b, -1, -1)
        all_logits, all_boxes = [], []
        for layer, cls_branch, reg_branch in zip(self.layers, self.cls_branches, self.reg_branches, strict=True):
            query_pos = pos_embed + self.ref_pos_mlp(sine_embedding(reference, self.embed_dims // 2))
            query = layer(query, query_pos, reference, bev)
            boxes, centre_uv = decode_boxes(reg_branch(query), reference, self.bev_range_m)
            all_logits.append(cls_branch(query))
            all_boxes.append(boxes)
            reference = centre_uv.detach()
        return {
            "det_logits": torch.stack(all_logits),
            "det_boxes": torch.stack(all_boxes),
            "agent_queries": query,
        }


__all__ = ["BOX_CODE_SIZE", "DETRDetHead", "decode_boxes"]
