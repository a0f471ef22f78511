"""Building blocks shared by the query-based heads: BEV deformable attention and a decoder layer.

Coordinates. The BEV ``(B, C, H_bev, W_bev)`` covers ``bev_range_m = (x_min, x_max, y_min,
y_max)`` of the ego frame; row i covers ego x increasing with i, column j ego y increasing with
j, and a cell's centre is at ``(i + 0.5) / H_bev`` of the range (``align_corners=False``).
Reference points are kept in **normalized ego order** ``(u, v) = ((x - x_min) / (x_max - x_min),
(y - y_min) / (y_max - y_min))`` in [0, 1]; only :class:`BEVDeformableAttention` swaps them to
grid_sample's ``(column, row) = (v, u)`` order.
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import torch
from torch import nn

from pipkit.models.ops.checkpointing import run_layer
from pipkit.models.ops.deform_attn import multi_scale_deformable_attention

RangeM = Sequence[float]
"""``(x_min, x_max, y_min, y_max)`` in metres, ego frame."""


def _range_tensors(range_m: RangeM, like: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """``(lo (2,), size (2,))`` of a range, on ``like``'s device and dtype."""
    if len(range_m) != 4:
        raise ValueError(f"a range is (x_min, x_max, y_min, y_max), got {tuple(range_m)}")
    x_min, x_max, y_min, y_max = (float(v) for v in range_m)
    if not (x_max > x_min and y_max > y_min):
        raise ValueError(f"empty range {tuple(range_m)}")
    lo = torch.tensor([x_min, y_min], device=like.device, dtype=like.dtype)
    size = torch.tensor([x_max - x_min, y_max - y_min], device=like.device, dtype=like.dtype)
    return lo, size


def metres_to_normalized(xy_m: torch.Tensor, range_m: RangeM) -> torch.Tensor:
    """Ego ``(..., 2)`` x, y in metres -> ``(..., 2)`` normalized (u, v), 0 / 1 at the range edges."""
    lo, size = _range_tensors(range_m, xy_m)
    return (xy_m - lo) / size


def normalized_to_metres(uv: torch.Tensor, range_m: RangeM) -> torch.Tensor:
    """Normalized ``(..., 2)`` (u, v) -> ego x, y in metres; the inverse of :func:`metres_to_normalized`."""
    lo, size = _range_tensors(range_m, uv)
    return uv * size + lo


def inverse_sigmoid(x: torch.Tensor, eps: float = 1e-5) -> torch.Tensor:
    """``logit(x)`` with x clamped to [eps, 1 - eps] (so refinement in logit space stays finite)."""
    x = x.clamp(min=eps, max=1.0 - eps)
    return torch.log(x / (1.0 - x))


def sine_embedding(uv: torch.Tensor, num_feats: int, temperature: float = 10000.0) -> torch.Tensor:
    """Sinusoidal embedding of normalized points ``(..., 2)`` -> ``(..., 2 * num_feats)``.

    ``num_feats`` (even) frequencies per coordinate, as DETR's positional encoding with the
    coordinate scaled by 2 pi.
    """
    if num_feats % 2:
        raise ValueError(f"num_feats must be even, got {num_feats}")
    dim_t = torch.arange(num_feats, device=uv.device, dtype=uv.dtype)
    dim_t = temperature ** (2 * torch.div(dim_t, 2, rounding_mode="floor") / num_feats)
    pos = uv.unsqueeze(-1) * (2 * math.pi) / dim_t  # (..., 2, F)
    pos = torch.stack((pos[..., 0::2].sin(), pos[..., 1::2].cos()), dim=-1).flatten(-2)  # (..., 2, F)
    return pos.flatten(-2)


def mlp(in_dims: int, hidden_dims: int, out_dims: int, num_layers: int, layer_norm: bool = False) -> nn.Sequential:
    """``num_layers`` Linear layers with ReLU (and optionally LayerNorm) between them."""
    layers: list[nn.Module] = []
    dims = in_dims
    for _ in range(num_layers - 1):
        layers.append(nn.Linear(dims, hidden_dims))
        if layer_norm:
            layers.append(nn.LayerNorm(hidden_dims))
        layers.append(nn.ReLU(inplace=True))
        dims = hidden_dims
    layers.append(nn.Linear(dims, out_dims))
    return nn.Sequential(*layers)


class BEVDeformableAttention(nn.Module):
    """Deformable cross-attention from queries to one BEV level (Deformable DETR, L = 1).

    Each query samples ``num_points`` points per head around its reference point, at offsets
    (in BEV cells) and with softmax weights both predicted from the query.
    """

    def __init__(self, embed_dims: int, num_heads: int = 8, num_points: int = 4, dropout: float = 0.1) -> None:
        super().__init__()
        if embed_dims % num_heads:
            raise ValueError(f"embed_dims {embed_dims} is not divisible by num_heads {num_heads}")
        self.embed_dims, self.num_heads, self.num_points = embed_dims, num_heads, num_points
        self.value_proj = nn.Conv2d(embed_dims, embed_dims, kernel_size=1)
        self.sampling_offsets = nn.Linear(embed_dims, num_heads * num_points * 2)
        self.attention_weights = nn.Linear(embed_dims, num_heads * num_points)
        self.output_proj = nn.Linear(embed_dims, embed_dims)
        self.dropout = nn.Dropout(dropout)
        self.reset_parameters()

    def reset_parameters(self) -> None:
        """Deformable DETR's init: offsets start on rings around the reference, uniform weights."""
        nn.init.zeros_(self.sampling_offsets.weight)
        angles = torch.arange(self.num_heads, dtype=torch.float32) * (2.0 * math.pi / self.num_heads)
        grid = torch.stack([angles.cos(), angles.sin()], -1)
        grid = grid / grid.abs().max(-1, keepdim=True).values  # (M, 2)
        grid = grid[:, None, :].repeat(1, self.num_points, 1)
        grid = grid * torch.arange(1, self.num_points + 1, dtype=torch.float32)[None, :, None]
        with torch.no_grad():
            self.sampling_offsets.bias.copy_(grid.flatten())
        nn.init.zeros_(self.attention_weights.weight)
        nn.init.zeros_(self.attention_weights.bias)
        nn.init.xavier_uniform_(self.value_proj.weight)
        nn.init.zeros_(self.value_proj.bias)
        nn.init.xavier_uniform_(self.output_proj.weight)
        nn.init.zeros_(self.output_proj.bias)

    def forward(self, query: torch.Tensor, reference_uv: torch.Tensor, bev: torch.Tensor) -> torch.Tensor:
        """Sample the BEV around each query's reference point.

        Args:
            query: ``(B, Q, C)`` (positional embedding already added).
            reference_uv: ``(B, Q, 2)`` normalized ego-order (u along rows / x, v along
                columns / y) reference points in the BEV.
            bev: ``(B, C, H_bev, W_bev)``.

        Returns:
            ``(B, Q, C)`` attended features (projected, dropout applied; no residual).
        """
        b, q, _ = query.shape
        if bev.shape[1] != self.embed_dims:
            raise ValueError(f"BEV has {bev.shape[1]} channels, the head expects embed_dims={self.embed_dims}")
        m, p = self.num_heads, self.num_points
        h_bev, w_bev = bev.shape[-2:]
        value = self.value_proj(bev).view(b, m, self.embed_dims // m, h_bev, w_bev)
        offsets = self.sampling_offsets(query).view(b, q, m, 1, p, 2)  # grid order (col, row), cells
        weights = self.attention_weights(query).view(b, q, m, p).softmax(-1).view(b, q, m, 1, p)
        ref_grid = reference_uv.flip(-1)  # (u, v) -> grid_sample's (x = column = v, y = row = u)
        normalizer = torch.tensor([w_bev, h_bev], device=bev.device, dtype=query.dtype)
        locations = ref_grid[:, :, None, None, None, :] + offsets / normalizer
        out = multi_scale_deformable_attention([value], locations, weights)
        return self.dropout(self.output_proj(out))


class DecoderLayer(nn.Module):
    """Post-norm transformer decoder layer over queries on the BEV.

    self-attention -> add & norm -> deformable cross-attention to the BEV -> add & norm ->
    FFN -> add & norm. Subclasses change the self-attention by overriding :meth:`self_attention`
    (extra keyword arguments of :meth:`forward` are passed to it).
    """

    def __init__(
        self,
        embed_dims: int,
        num_heads: int = 8,
        num_points: int = 4,
        ffn_dims: int | None = None,
        dropout: float = 0.1,
    ) -> None:
        super().__init__()
        ffn_dims = ffn_dims or 2 * embed_dims
        self.self_attn = nn.MultiheadAttention(embed_dims, num_heads, dropout=dropout, batch_first=True)
        self.cross_attn = BEVDeformableAttention(embed_dims, num_heads, num_points, dropout)
        self.ffn = nn.Sequential(
            nn.Linear(embed_dims, ffn_dims),
            nn.ReLU(inplace=True),
            nn.Dropout(dropout),
            nn.Linear(ffn_dims, embed_dims),
        )
        self.dropout = nn.Dropout(dropout)
        self.norm1 = nn.LayerNorm(embed_dims)
        self.norm2 = nn.LayerNorm(embed_dims)
        self.norm3 = nn.LayerNorm(embed_dims)

    def self_attention(
        self, query: torch.Tensor, query_pos: torch.Tensor, attn_mask: torch.Tensor | None = None, **kwargs: object
    ) -> torch.Tensor:
        """Self-attention over the ``(B, Q, C)`` queries -> ``(B, Q, C)`` (no residual); ``attn_mask (Q, Q)``
        bool, True where query i may **not** attend to query j (None: all to all)."""
        qk = query + query_pos
        out, _ = self.self_attn(qk, qk, query, attn_mask=attn_mask, need_weights=False)
        return out

    def forward(
        self,
        query: torch.Tensor,
        query_pos: torch.Tensor,
        reference_uv: torch.Tensor,
        bev: torch.Tensor,
        **self_attn_kwargs: object,
    ) -> torch.Tensor:
        """One decoder layer.

        Args:
            query: ``(B, Q, C)`` content queries.
            query_pos: ``(B, Q, C)`` positional embeddings (added to query for attention).
            reference_uv: ``(B, Q, 2)`` normalized BEV reference points, ego order.
            bev: ``(B, C, H_bev, W_bev)``.

        Returns:
            ``(B, Q, C)`` updated queries.
        """
        query = self.norm1(query + self.dropout(self.self_attention(query, query_pos, **self_attn_kwargs)))
        query = self.norm2(query + self.cross_attn(query + query_pos, reference_uv, bev))
        return self.norm3(query + self.dropout(self.ffn(query)))


def bias_for_prior(prior_prob: float = 0.01) -> float:
    """Classification bias so that the initial sigmoid equals ``prior_prob`` (focal-loss init)."""
    return -math.log((1.0 - prior_prob) / prior_prob)


def map_segmentation_conv(embed_dims: int, num_classes: int) -> nn.Sequential:
    """BEV ``(B, C, H, W)`` -> per-class map logits ``(B, num_classes, H, W)``: a 3x3 conv, ReLU and a 1x1
    conv whose bias starts at the 0.01 prior (MapTRv2's auxiliary BEV segmentation; loss term ``map_seg``)."""
    conv = nn.Sequential(nn.Conv2d(embed_dims, embed_dims, 3, padding=1), nn.ReLU(inplace=True),
                         nn.Conv2d(embed_dims, num_classes, 1))
    nn.init.constant_(conv[-1].bias, bias_for_prior(0.01))
    return conv


def check_positive(**values: int) -> None:
    """Raise a ValueError naming every argument that is not a positive integer."""
    bad = [f"{k}={v}" for k, v in values.items() if int(v) != v or v <= 0]
    if bad:
        raise ValueError("expected positive integers: " + ", ".join(bad))


def init_map_head(
    head: nn.Module,
    embed_dims: int,
    num_instances: int,
    num_points: int,
    num_layers: int,
    num_heads: int,
    num_cross_points: int,
    num_classes: int,
    bev_range_m: Sequence[float],
    map_range_m: Sequence[float],
    dropout: float,
) -> None:
    """Validate a map head's shared arguments (ValueError naming them) and set them as its attributes."""
    check_positive(
        embed_dims=embed_dims, num_instances=num_instances, num_points=num_points, num_layers=num_layers,
        num_heads=num_heads, num_cross_points=num_cross_points, num_classes=num_classes,
    )
    if num_points < 2:
        raise ValueError(f"a polyline needs num_points >= 2, got {num_points}")
    head.embed_dims, head.num_instances, head.num_points = embed_dims, num_instances, num_points
    head.num_layers, head.num_heads, head.num_cross_points = num_layers, num_heads, num_cross_points
    head.num_classes, head.dropout = num_classes, dropout
    head.bev_range_m = tuple(float(v) for v in bev_range_m)
    head.map_range_m = tuple(float(v) for v in map_range_m)


__all__ = [
    "BEVDeformableAttention",
    "init_map_head",
    "DecoderLayer",
    "bias_for_prior",
    "check_positive",
    "map_segmentation_conv",
    "inverse_sigmoid",
    "metres_to_normalized",
    "mlp",
    "normalized_to_metres",
    "run_layer",
    "sine_embedding",
]
