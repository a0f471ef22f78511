"""MapTR (v1) vectorized-map head: hierarchical instance x point queries on the BEV.

Each of the N_I x N_P queries is ``instance_embedding[i] + point_embedding[j]`` (both learned,
split into a positional and a content half). Its initial reference point is a sigmoid of a
linear map of its positional half, in coordinates normalized to ``map_range_m``. Every
decoder layer runs self-attention over all N_I * N_P queries (MapTR v1; overridable, see
:class:`MapDecoderLayer`), deformable cross-attention to the BEV around each query's current
point, and an FFN; then a per-layer regression branch refines every point in logit space
(``sigmoid(delta + logit(ref))``, detached for the next layer) and a per-layer classification
branch scores each instance from the mean of its point features. Points are returned in metres
in the ego frame, always inside ``map_range_m``.
"""

from __future__ import annotations

from collections.abc import Sequence

import torch
from torch import nn

from pipkit.bases import MapHead
from pipkit.models.heads.common import (
    DecoderLayer,
    bias_for_prior,
    init_map_head,
    inverse_sigmoid,
    map_segmentation_conv,
    metres_to_normalized,
    mlp,
    normalized_to_metres,
    run_layer,
)
from pipkit.registry import register
from pipkit.validation import check_bool


class MapDecoderLayer(DecoderLayer):
    """A :class:`DecoderLayer` over the flattened ``(B, N_I * N_P, C)`` map queries.

    :meth:`self_attention` receives ``num_instances`` and ``num_points`` so that a subclass can
    attend within / across instances (MapTRv2's decoupled self-attention) instead of over all
    queries at once, which is what this class does.
    """

    def self_attention(
        self, query: torch.Tensor, query_pos: torch.Tensor, num_instances: int = 0, num_points: int = 0, **_: object
    ) -> torch.Tensor:
        """Self-attention over all N_I * N_P queries: ``(B, N_I * N_P, C)`` -> same shape."""
        return super().self_attention(query, query_pos)


@register("map_head", "maptr")
class MapTRHead(MapHead):
    """MapTR map head; see the module docstring.

    Args:
        embed_dims: C; must equal the BEV channels and be divisible by ``num_heads``.
        num_instances: N_I instance queries.
        num_points: N_P points per instance (GT is resampled to this by the loss).
        num_layers: decoder layers L (each with its own class / point branches).
        num_heads: attention heads.
        num_cross_points: deformable sampling points per head in the cross-attention.
        num_classes: map classes (0 divider, 1 ped_crossing, 2 boundary).
        bev_range_m: (x_min, x_max, y_min, y_max) of the BEV grid; passed by the assembler.
        map_range_m: (x_min, x_max, y_min, y_max) the points may cover (data.map_range_m).
        dropout: in attention and FFN.
        bev_segmentation: also predict ``map_bev_seg (B, num_classes, H_bev, W_bev)`` logits from
            the BEV with a 3x3 + 1x1 conv (MapTRv2's auxiliary BEV segmentation), trained by the
            loss term ``map_seg`` (:mod:`pipkit.losses.map_raster`).
        activation_checkpointing: run each decoder layer under ``torch.utils.checkpoint`` while
            gradients are on (mmcv's ``with_cp``): only the layers' inputs are kept for the backward,
            which recomputes them; same outputs and gradients (dropout masks replayed).
    """

    layer_cls: type[MapDecoderLayer] = MapDecoderLayer
    """The decoder layer class :meth:`make_layer` builds; a variant head swaps it."""

    def __init__(
        self,
        embed_dims: int = 256,
        num_instances: int = 100,
        num_points: int = 20,
        num_layers: int = 6,
        num_heads: int = 8,
        num_cross_points: int = 4,
        num_classes: int = 3,
        *,
        bev_range_m: Sequence[float],
        map_range_m: Sequence[float],
        dropout: float = 0.1,
        bev_segmentation: bool = False,
        activation_checkpointing: bool = False,
    ) -> None:
        super().__init__()
        self.activation_checkpointing = check_bool("activation_checkpointing", activation_checkpointing)
        init_map_head(self, embed_dims, num_instances, num_points, num_layers, num_heads, num_cross_points,
                      num_classes, bev_range_m, map_range_m, dropout)
        self.bev_segmentation = bool(bev_segmentation)
        self.seg_head = map_segmentation_conv(embed_dims, num_classes) if self.bev_segmentation else None
        self.point_embedding = nn.Embedding(self.num_points, 2 * self.embed_dims)
        self.instance_embedding = nn.Embedding(self.num_instances, 2 * self.embed_dims)
        self.reference_points = nn.Linear(self.embed_dims, 2)
        self.layers = nn.ModuleList(self.make_layer() for _ in range(num_layers))
        self.cls_branches = nn.ModuleList(
            mlp(embed_dims, embed_dims, num_classes, 3, layer_norm=True) for _ in range(num_layers)
        )
        self.reg_branches = nn.ModuleList(mlp(embed_dims, embed_dims, 2, 3) for _ in range(num_layers))
        self.reset_parameters()

    def make_layer(self) -> DecoderLayer:
        """One decoder layer (an instance of :attr:`layer_cls`)."""
        return self.layer_cls(
            self.embed_dims, self.num_heads, self.num_cross_points, 2 * self.embed_dims, self.dropout
        )

    def reset_parameters(self) -> None:
        """Xavier reference-point projection, 0.01-prior class bias, zero point-offset bias."""
        nn.init.xavier_uniform_(self.reference_points.weight)
        nn.init.zeros_(self.reference_points.bias)
        for branch in self.cls_branches:
            nn.init.constant_(branch[-1].bias, bias_for_prior(0.01))
        for branch in self.reg_branches:
            nn.init.zeros_(branch[-1].bias)

    def initial_queries(self, batch_size: int) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """``(query_pos, query (B, N_I * N_P, C), reference (B, N_I * N_P, 2) map-normalized)``."""
        embed = self.instance_embedding.weight[:, None, :] + self.point_embedding.weight[None, :, :]
        pos, query = embed.flatten(0, 1).split(self.embed_dims, dim=-1)  # (N_I * N_P, C) each
        reference = self.reference_points(pos).sigmoid()
        expand = (batch_size, -1, -1)
        return pos.unsqueeze(0).expand(expand), query.unsqueeze(0).expand(expand), reference.unsqueeze(0).expand(expand)

    def forward(self, bev: torch.Tensor) -> dict[str, torch.Tensor]:
        """Predict map instances.

        Args:
            bev: ``(B, C, H_bev, W_bev)``.

        Returns:
            dict with ``map_logits (L, B, N_I, num_classes)``, ``map_pts (L, B, N_I, N_P, 2)``
            (ego x, y in metres inside ``map_range_m``), ``map_point_feats (B, N_I, N_P, C)``
            (last layer) and, with ``bev_segmentation``, ``map_bev_seg (B, num_classes, H_bev, W_bev)``;
            a subclass's :meth:`decode` may add more.
        """
        # the segmentation first: the order the autograd graph sums the BEV's two gradients in (under
        # bf16 that order changes the update, so keeping it keeps a trained demo reproducible)
        seg = self.seg_head(bev) if self.seg_head is not None else None
        out = self.decode(bev)
        if seg is not None:
            out["map_bev_seg"] = seg
        return out

    def decode(self, bev: torch.Tensor) -> dict[str, torch.Tensor]:
        """The decoder on a BEV: ``map_logits``, ``map_pts`` and ``map_point_feats`` as :meth:`forward`
        describes them."""
        b = bev.shape[0]
        n_i, n_p, c = self.num_instances, self.num_points, self.embed_dims
        query_pos, query, reference = self.initial_queries(b)
        all_logits, all_pts = [], []
        for layer, cls_branch, reg_branch in zip(self.layers, self.cls_branches, self.reg_branches, strict=True):
            bev_uv = metres_to_normalized(normalized_to_metres(reference, self.map_range_m), self.bev_range_m)
            query = run_layer(layer, self.activation_checkpointing, query, query_pos, bev_uv, bev,
                              num_instances=n_i, num_points=n_p)
            new_ref = (reg_branch(query) + inverse_sigmoid(reference)).sigmoid()  # (B, N_I * N_P, 2)
            pts_m = normalized_to_metres(new_ref, self.map_range_m).view(b, n_i, n_p, 2)
            all_pts.append(pts_m)
            all_logits.append(cls_branch(query.view(b, n_i, n_p, c).mean(dim=2)))
            reference = new_ref.detach()
        return {
            "map_logits": torch.stack(all_logits),
            "map_pts": torch.stack(all_pts),
            "map_point_feats": query.view(b, n_i, n_p, c),
        }


__all__ = ["MapDecoderLayer", "MapTRHead"]
