"""MapTRv2-style map head: decoupled self-attention and one-to-many auxiliary queries.

The queries, reference points, cross-attention, FFN and per-layer branches are those of the
``maptr`` head (:class:`~pipkit.models.heads.map.MapTRHead`); two things change.

**Decoupled self-attention** (:class:`DecoupledMapDecoderLayer`). Instead of one attention over
all N_I * N_P queries, each layer attends

1. *intra-instance*: among the N_P points of each instance (B * N_I sequences of length N_P),
   then, on ``LayerNorm(query + intra)``,
2. *inter-instance*: among the instances, separately for every point index j (B * N_P
   sequences of length N_I: point j of instance i attends to point j of every instance).

The attention matrices hold ``N_I * N_P * (N_P + N_I)`` entries per head instead of
``(N_I * N_P) ** 2``. The inter-instance attention reads ``LayerNorm(q + intra)``; the layer
returns ``intra + inter`` to :class:`DecoderLayer`'s residual, so the block's output is
``norm1(q + dropout(intra + inter))``.

**One-to-many auxiliary queries** (MapTRv2's hybrid matching). In training mode the head also
decodes ``num_aux_instances`` extra instance queries (their own instance embeddings; point
embeddings, reference projection, layers and branches shared) in the same forward. They are a
separate group: intra-instance attention never mixes instances, and the inter-instance attention
runs on the primary and the auxiliary instances separately (a block-diagonal mask, realised as
two calls), so no information flows from the auxiliary queries to the primary ones and the
primary outputs are those of the head without them (up to float rounding). Their predictions
are returned as ``map_logits_aux (L, B, N_aux, 3)`` and ``map_pts_aux (L, B, N_aux, N_P, 2)``;
:class:`~pipkit.losses.det_map.MapLoss` matches them to each sample's GT repeated
``aux_repeat`` times. In eval mode only the N_I primary queries are decoded, and they are all the
interactor ever sees (``map_point_feats`` is the primary queries' in both modes).
"""

from __future__ import annotations

from collections.abc import Sequence

import torch
from torch import nn

from pipkit.models.heads.common import (
    inverse_sigmoid,
    metres_to_normalized,
    normalized_to_metres,
    run_layer,
)
from pipkit.models.heads.map import MapDecoderLayer, MapTRHead
from pipkit.registry import register
from pipkit.validation import check_positive_int, check_range


class DecoupledMapDecoderLayer(MapDecoderLayer):
    """A :class:`MapDecoderLayer` with MapTRv2's decoupled (intra- then inter-instance) self-attention.

    ``self_attn`` (of the base layer) is the intra-instance attention; ``inter_attn`` the
    inter-instance one.
    """

    def __init__(
        self, embed_dims: int, num_heads: int = 8, num_points: int = 4, ffn_dims: int | None = None,
        dropout: float = 0.1,
    ) -> None:
        super().__init__(embed_dims, num_heads, num_points, ffn_dims, dropout)
        self.inter_attn = nn.MultiheadAttention(embed_dims, num_heads, dropout=dropout, batch_first=True)
        self.norm_intra = nn.LayerNorm(embed_dims)

    def self_attention(
        self,
        query: torch.Tensor,
        query_pos: torch.Tensor,
        num_instances: int = 0,
        num_points: int = 0,
        instance_groups: Sequence[int] | None = None,
        **_: object,
    ) -> torch.Tensor:
        """Decoupled self-attention of ``(B, N_I * N_P, C)`` queries -> same shape (no outer residual).

        Args:
            query, query_pos: ``(B, N * N_P, C)``, instance-major (query ``i * N_P + j`` is point
                j of instance i), N = ``num_instances``.
            instance_groups: sizes of consecutive instance groups that must not attend to each
                other (default: one group of all N instances).
        """
        b, q, c = query.shape
        n, p = num_instances, num_points
        if n * p != q:
            raise ValueError(f"{q} queries are not num_instances={n} x num_points={p}")
        groups = list(instance_groups) if instance_groups is not None else [n]
        if sum(groups) != n:
            raise ValueError(f"instance groups {groups} do not add up to {n} instances")
        # 1. intra-instance: (B * N, N_P, C)
        qk = (query + query_pos).reshape(b * n, p, c)
        intra, _ = self.self_attn(qk, qk, query.reshape(b * n, p, c), need_weights=False)
        intra = intra.reshape(b, n, p, c)
        mid = self.norm_intra(query.reshape(b, n, p, c) + intra)
        # 2. inter-instance, per point index and per group: (B * N_P, N_g, C)
        mid_t = mid.transpose(1, 2)  # (B, N_P, N, C)
        pos_t = query_pos.reshape(b, n, p, c).transpose(1, 2)
        outs = []
        for value, pos in zip(mid_t.split(groups, dim=2), pos_t.split(groups, dim=2), strict=True):
            n_g = value.shape[2]
            value = value.reshape(b * p, n_g, c)
            qk = value + pos.reshape(b * p, n_g, c)
            out, _ = self.inter_attn(qk, qk, value, need_weights=False)
            outs.append(out.reshape(b, p, n_g, c))
        inter = torch.cat(outs, dim=2).transpose(1, 2)  # (B, N, N_P, C)
        return (intra + inter).reshape(b, q, c)


@register("map_head", "maptr_decoupled", aliases=("maptrv2",))
class MapTRDecoupledHead(MapTRHead):
    """MapTRv2-style head; see the module docstring. Arguments as :class:`MapTRHead`, plus:

    Args:
        num_aux_instances: N_aux one-to-many instance queries, used in training only; None =
            ``aux_repeat * num_instances`` (MapTRv2: 300 beside 50); 0 turns them off.
        aux_repeat: how often the loss repeats each sample's GT for the auxiliary queries
            (MapTRv2's k = 6); read by the multi-task loss, which passes it to ``MapLoss``.
    """

    layer_cls = DecoupledMapDecoderLayer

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
        num_aux_instances: int | None = None,
        aux_repeat: int = 6,
        bev_segmentation: bool = False,
        activation_checkpointing: bool = False,
    ) -> None:
        super().__init__(
            embed_dims, num_instances, num_points, num_layers, num_heads, num_cross_points, num_classes,
            bev_range_m=bev_range_m, map_range_m=map_range_m, dropout=dropout, bev_segmentation=bev_segmentation,
            activation_checkpointing=activation_checkpointing,
        )
        aux_repeat = check_positive_int("aux_repeat", aux_repeat)
        if num_aux_instances is None:
            num_aux_instances = aux_repeat * num_instances
        self.num_aux_instances = int(check_range("num_aux_instances", num_aux_instances, 0.0))
        self.aux_repeat = aux_repeat
        self.aux_instance_embedding = (
            nn.Embedding(self.num_aux_instances, 2 * embed_dims) if self.num_aux_instances else None
        )

    def _group_queries(self, instance_weight: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """``(pos, query (N * N_P, C), reference (N * N_P, 2))`` of one group of instance embeddings."""
        embed = instance_weight[:, None, :] + self.point_embedding.weight[None, :, :]
        pos, query = embed.flatten(0, 1).split(self.embed_dims, dim=-1)
        return pos, query, self.reference_points(pos).sigmoid()

    def decode(self, bev: torch.Tensor) -> dict[str, torch.Tensor]:
        """The decoder on a BEV (:meth:`MapTRHead.decode`): ``map_logits``, ``map_pts`` and
        ``map_point_feats`` of the primary queries and, in training mode with N_aux > 0,
        ``map_logits_aux (L, B, N_aux, num_classes)`` and ``map_pts_aux (L, B, N_aux, N_P, 2)``
        (:meth:`MapTRHead.forward` adds ``map_bev_seg``).
        """
        b = bev.shape[0]
        n_i, n_p, c = self.num_instances, self.num_points, self.embed_dims
        with_aux = self.training and self.aux_instance_embedding is not None
        groups = [n_i]
        parts = [self._group_queries(self.instance_embedding.weight)]
        if with_aux:
            groups.append(self.num_aux_instances)
            parts.append(self._group_queries(self.aux_instance_embedding.weight))
        n = sum(groups)
        query_pos, query, reference = (torch.cat(t).unsqueeze(0).expand(b, -1, -1) for t in zip(*parts, strict=True))
        all_logits, all_pts = [], []
        for layer, cls_branch, reg_branch in zip(self.layers, self.cls_branches, self.reg_branches, strict=True):
            bev_uv = metres_to_normalized(normalized_to_metres(reference, self.map_range_m), self.bev_range_m)
            query = run_layer(layer, self.activation_checkpointing, query, query_pos, bev_uv, bev, num_instances=n,
                              num_points=n_p, instance_groups=groups)
            new_ref = (reg_branch(query) + inverse_sigmoid(reference)).sigmoid()  # (B, N * N_P, 2)
            all_pts.append(normalized_to_metres(new_ref, self.map_range_m).view(b, n, n_p, 2))
            all_logits.append(cls_branch(query.view(b, n, n_p, c).mean(dim=2)))
            reference = new_ref.detach()
        logits, pts = torch.stack(all_logits), torch.stack(all_pts)  # (L, B, N, ...)
        out = {
            "map_logits": logits[:, :, :n_i],
            "map_pts": pts[:, :, :n_i],
            "map_point_feats": query.view(b, n, n_p, c)[:, :n_i],
        }
        if with_aux:
            out["map_logits_aux"], out["map_pts_aux"] = logits[:, :, n_i:], pts[:, :, n_i:]
        return out


__all__ = ["DecoupledMapDecoderLayer", "MapTRDecoupledHead"]
