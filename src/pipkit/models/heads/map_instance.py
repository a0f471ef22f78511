"""Instance-query map head: one query per map element (the cheap baseline beside ``maptr``).

N_I instance queries, each a learned positional + content vector with a learned reference point
(a sigmoid of a linear map of its positional half, normalized to ``map_range_m``), go through
``num_layers`` :class:`~pipkit.models.heads.common.DecoderLayer` s: self-attention over the N_I
instances, deformable cross-attention to the BEV around the instance's reference point, FFN.
After each layer, per-layer branches predict

- ``map_logits``: the instance's class logits,
- ``map_pts``: N_P points as offsets around the reference in logit space,
  ``sigmoid(logit(ref) + delta_j)`` (normalized, so always inside ``map_range_m``), then metres.

The next layer's reference point is the mean of the predicted points (detached, as in Deformable
DETR's refinement), and the query's positional embedding is the learned one plus an MLP of the
sinusoidal embedding of the current reference (DAB-DETR), so a refined query knows where it is.
``map_point_feats (B, N_I, N_P, C)`` is an MLP of ``[instance query, point-index embedding]``
of the last layer. Self-attention costs ``N_I ** 2`` per layer, against ``(N_I * N_P) ** 2``
(maptr) or ``N_I * N_P * (N_I + N_P)`` (maptr_decoupled).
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
    sine_embedding,
)
from pipkit.registry import register
from pipkit.validation import check_bool


@register("map_head", "instance")
class InstanceMapHead(MapHead):
    """One query per map element; see the module docstring.

    Args:
        embed_dims: C; must equal the BEV channels and be divisible by ``num_heads`` and by 4.
        num_instances: N_I instance queries.
        num_points: N_P points per instance.
        num_layers: decoder layers L (each with its own class / point branches).
        num_heads: attention heads.
        num_cross_points: deformable sampling points per head in the cross-attention.
        num_classes: map classes (0 divider, 1 ped_crossing, 2 boundary).
        bev_range_m: (x_min, x_max, y_min, y_max) of the BEV grid; passed by the assembler.
        map_range_m: (x_min, x_max, y_min, y_max) the points may cover (data.map_range_m).
        dropout: in attention and FFN.
        bev_segmentation: also predict ``map_bev_seg (B, num_classes, H_bev, W_bev)`` logits from the BEV
            (:func:`~pipkit.models.heads.common.map_segmentation_conv`; loss term ``map_seg``).
        activation_checkpointing: run each decoder layer under ``torch.utils.checkpoint`` while
            gradients are on (mmcv's ``with_cp``): only the layers' inputs are kept for the backward,
            which recomputes them; same outputs and gradients (dropout masks replayed).
    """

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
        if embed_dims % 4:
            raise ValueError(f"embed_dims must be divisible by 4 (sine embedding), got {embed_dims}")
        self.instance_embedding = nn.Embedding(num_instances, 2 * embed_dims)
        self.reference_points = nn.Linear(embed_dims, 2)
        self.ref_pos = mlp(embed_dims, embed_dims, embed_dims, 2)
        self.layers = nn.ModuleList(
            DecoderLayer(embed_dims, num_heads, num_cross_points, 2 * embed_dims, dropout) for _ in range(num_layers)
        )
        self.cls_branches = nn.ModuleList(
            mlp(embed_dims, embed_dims, num_classes, 3, layer_norm=True) for _ in range(num_layers)
        )
        self.pts_branches = nn.ModuleList(mlp(embed_dims, embed_dims, 2 * num_points, 3) for _ in range(num_layers))
        self.point_index_embedding = nn.Embedding(num_points, embed_dims)
        self.point_feats = mlp(2 * embed_dims, embed_dims, embed_dims, 2)
        self.reset_parameters()

    def reset_parameters(self) -> None:
        """Xavier reference projection, 0.01-prior class bias; the points start spread along x.

        The last point branch's bias puts point j at logit offset ``linspace(-1, 1)[j]`` along x
        around the reference, so the initial polylines are not collapsed to one point.
        """
        nn.init.xavier_uniform_(self.reference_points.weight)
        nn.init.zeros_(self.reference_points.bias)
        for branch in self.cls_branches:
            nn.init.constant_(branch[-1].bias, bias_for_prior(0.01))
        spread = torch.zeros(self.num_points, 2)
        spread[:, 0] = torch.linspace(-1.0, 1.0, self.num_points)
        for branch in self.pts_branches:
            with torch.no_grad():
                branch[-1].bias.copy_(spread.flatten())

    def forward(self, bev: torch.Tensor) -> dict[str, torch.Tensor]:
        """Predict map instances.

        Args:
            bev: ``(B, C, H_bev, W_bev)``.

        Returns:
            dict with ``map_logits (L, B, N_I, num_classes)``, ``map_pts (L, B, N_I, N_P, 2)``
            (ego x, y in metres inside ``map_range_m``), ``map_point_feats (B, N_I, N_P, C)``
            (last layer) and, with ``bev_segmentation``, ``map_bev_seg (B, num_classes, H_bev, W_bev)``.
        """
        b = bev.shape[0]
        n_i, n_p, c = self.num_instances, self.num_points, self.embed_dims
        pos, query = self.instance_embedding.weight.split(c, dim=-1)  # (N_I, C) each
        reference = self.reference_points(pos).sigmoid().unsqueeze(0).expand(b, -1, -1)  # (B, N_I, 2)
        pos, query = pos.unsqueeze(0).expand(b, -1, -1), query.unsqueeze(0).expand(b, -1, -1)
        all_logits, all_pts = [], []
        for layer, cls_branch, pts_branch in zip(self.layers, self.cls_branches, self.pts_branches, strict=True):
            query_pos = pos + self.ref_pos(sine_embedding(reference, c // 2))
            bev_uv = metres_to_normalized(normalized_to_metres(reference, self.map_range_m), self.bev_range_m)
            query = run_layer(layer, self.activation_checkpointing, query, query_pos, bev_uv, bev)
            delta = pts_branch(query).view(b, n_i, n_p, 2)
            pts_uv = (inverse_sigmoid(reference)[:, :, None, :] + delta).sigmoid()  # (B, N_I, N_P, 2)
            all_pts.append(normalized_to_metres(pts_uv, self.map_range_m))
            all_logits.append(cls_branch(query))
            reference = pts_uv.mean(dim=2).detach()
        index = self.point_index_embedding.weight[None, None].expand(b, n_i, n_p, c)
        feats = self.point_feats(torch.cat([query[:, :, None, :].expand(b, n_i, n_p, c), index], dim=-1))
        out = {"map_logits": torch.stack(all_logits), "map_pts": torch.stack(all_pts), "map_point_feats": feats}
        if self.seg_head is not None:
            out["map_bev_seg"] = self.seg_head(bev)
        return out


__all__ = ["InstanceMapHead"]
