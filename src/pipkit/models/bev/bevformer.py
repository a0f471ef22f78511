"""BEVFormer-style BEV encoder: learnable BEV queries, temporal self-attention over the
previous frame's (ego-motion aligned) BEV, and spatial cross-attention into every camera.

Per encoder layer: TSA -> norm -> SCA -> norm -> FFN -> norm (post-norm, as BEVFormer).
History frames are encoded oldest first; the BEV of frame t-1 is warped into frame t's ego
frame (:func:`pipkit.models.bev.grid.warp_bev`) and becomes frame t's temporal memory. Each
frame's BEV lies in that frame's own ego frame, so the last one is in the current ego frame.

Spatial cross-attention: every BEV cell is lifted to a pillar of points at
``pillar_heights_m`` and projected into every camera with ``img_from_ego``; points behind a
camera or outside its image are masked. A cell attends, in each camera that sees one of its
pillar points, to ``num_points`` learned offsets around each projected point, on every
feature level (per head/level/point softmax weights; the shared pure-PyTorch deformable
op); the results are averaged over the cameras that see the cell. Cameras and samples are
batched: each (sample, camera) keeps only the queries it sees, padded to the largest count
(BEVFormer's "rebatch"), with no Python loop over them.

``num_points`` is per reference point: TSA samples ``num_points`` around a cell in each of
its two frames; SCA samples ``num_points`` around each pillar height's projection on each
level (so ``num_points * len(pillar_heights_m)`` per head and level, BEVFormer's 8 with 4
heights and 2 points).
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import torch
import torch.nn.functional as F
from torch import nn

from pipkit.bases import BEVEncoder
from pipkit.errors import ConfigError
from pipkit.models.bev.grid import (
    bev_reference_points,
    check_bev_grid,
    cur_from_prev_poses,
    pillar_points,
    project_to_images,
    warp_bev,
)
from pipkit.models.heads.common import run_layer
from pipkit.models.ops.deform_attn import multi_scale_deformable_attention
from pipkit.models.ops.deform_attn_chunked import chunked_deformable_attention
from pipkit.registry import register
from pipkit.validation import check_bool, check_positive_int, check_range


def _init_offset_bias(bias: torch.Tensor, num_heads: int, repeat: int, num_points: int, inner: int) -> None:
    """Initial sampling offsets: head m points along angle 2*pi*m/M, point p at distance p+1.

    ``bias`` is viewed as ``(M, repeat, num_points, inner, 2)`` (feature-map pixels).
    """
    thetas = torch.arange(num_heads, dtype=torch.float32) * (2.0 * math.pi / num_heads)
    grid = torch.stack([thetas.cos(), thetas.sin()], -1)
    grid = grid / grid.abs().max(-1, keepdim=True).values
    grid = grid.view(num_heads, 1, 1, 1, 2).repeat(1, repeat, num_points, inner, 1)
    grid = grid * torch.arange(1, num_points + 1, dtype=torch.float32).view(1, 1, -1, 1, 1)
    with torch.no_grad():
        bias.copy_(grid.flatten())


def _xavier(linear: nn.Linear) -> None:
    nn.init.xavier_uniform_(linear.weight)
    nn.init.zeros_(linear.bias)


def _rebatch(seen: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """Indices of the queries each row sees, seen ones first, padded to the largest count.

    ``seen (N, Q) bool -> idx (N, K) long, keep (N, K) bool`` with K = max row count (>= 1).
    """
    k = max(int(seen.sum(-1).max().item()), 1) if seen.numel() else 1
    order = torch.sort((~seen).to(torch.int32), dim=-1, stable=True).indices[:, :k]
    return order, torch.gather(seen, 1, order)


class TemporalSelfAttention(nn.Module):
    """Deformable self-attention over [previous aligned BEV, current queries] (a queue of 2).

    Offsets and weights come from ``concat(prev, query + pos)``; each head samples
    ``num_points`` points around the cell in each queue frame; the two frames' results are
    averaged. Without a previous BEV the current queries stand in for it.
    """

    def __init__(self, embed_dims: int, num_heads: int, num_points: int, dropout: float) -> None:
        super().__init__()
        self.num_heads, self.num_points = num_heads, num_points
        self.sampling_offsets = nn.Linear(2 * embed_dims, 2 * num_heads * num_points * 2)
        self.attention_weights = nn.Linear(2 * embed_dims, 2 * num_heads * num_points)
        self.value_proj = nn.Linear(embed_dims, embed_dims)
        self.output_proj = nn.Linear(embed_dims, embed_dims)
        self.dropout = nn.Dropout(dropout)
        nn.init.zeros_(self.sampling_offsets.weight)
        _init_offset_bias(self.sampling_offsets.bias, num_heads, 2, num_points, 1)
        nn.init.zeros_(self.attention_weights.weight)
        nn.init.zeros_(self.attention_weights.bias)
        _xavier(self.value_proj)
        _xavier(self.output_proj)

    def forward(
        self,
        query: torch.Tensor,
        query_pos: torch.Tensor,
        prev: torch.Tensor | None,
        ref_2d: torch.Tensor,
        bev_shape: tuple[int, int],
    ) -> torch.Tensor:
        """``query, query_pos, prev (B, Q, C)``, ``ref_2d (Q, 2)`` in [0, 1] -> ``(B, Q, C)``."""
        b, q, c = query.shape
        h, w = bev_shape
        m, p = self.num_heads, self.num_points
        prev = query if prev is None else prev
        mixed = torch.cat([prev, query + query_pos], dim=-1)  # (B, Q, 2C)
        value = self.value_proj(torch.cat([prev, query], dim=0))  # (2B, Q, C): queue-major
        value = value.transpose(1, 2).reshape(2 * b, m, c // m, h, w)
        offsets = self.sampling_offsets(mixed).view(b, q, m, 2, p, 2).permute(3, 0, 1, 2, 4, 5)
        weights = self.attention_weights(mixed).view(b, q, m, 2, p).softmax(-1).permute(3, 0, 1, 2, 4)
        scale = torch.tensor([w, h], device=query.device, dtype=offsets.dtype)
        loc = ref_2d.to(offsets.dtype).view(1, 1, q, 1, 1, 2) + offsets / scale  # (2, B, Q, M, P, 2)
        loc = loc.reshape(2 * b, q, m, 1, p, 2)
        out = multi_scale_deformable_attention([value], loc, weights.reshape(2 * b, q, m, 1, p))
        out = out.view(2, b, q, c).mean(0)
        return self.dropout(self.output_proj(out)) + query


class SpatialCrossAttention(nn.Module):
    """Deformable attention from BEV pillars into the cameras that see them; see the module doc.

    ``sampling_chunk_queries`` (set by the encoder; None: whole) samples that many queries per
    camera at a time (:func:`~pipkit.models.ops.deform_attn_chunked.chunked_deformable_attention`).
    """

    sampling_chunk_queries: int | None = None

    def __init__(
        self,
        embed_dims: int,
        num_heads: int,
        num_levels: int,
        num_points: int,
        num_heights: int,
        dropout: float,
    ) -> None:
        super().__init__()
        self.num_heads, self.num_levels = num_heads, num_levels
        self.num_points, self.num_heights = num_points, num_heights
        n = num_heads * num_levels * num_points * num_heights
        self.sampling_offsets = nn.Linear(embed_dims, n * 2)
        self.attention_weights = nn.Linear(embed_dims, n)
        self.value_proj = nn.Linear(embed_dims, embed_dims)
        self.output_proj = nn.Linear(embed_dims, embed_dims)
        self.dropout = nn.Dropout(dropout)
        nn.init.zeros_(self.sampling_offsets.weight)
        _init_offset_bias(self.sampling_offsets.bias, num_heads, num_levels, num_points, num_heights)
        nn.init.zeros_(self.attention_weights.weight)
        nn.init.zeros_(self.attention_weights.bias)
        _xavier(self.value_proj)
        _xavier(self.output_proj)

    def project_values(self, feats: list[torch.Tensor]) -> list[torch.Tensor]:
        """``[(N, C, h_l, w_l)]`` (N = B * N_v) -> per-head values ``[(N, M, C / M, h_l, w_l)]``."""
        weight = self.value_proj.weight[:, :, None, None]
        out = []
        for f in feats:
            v = F.conv2d(f, weight, self.value_proj.bias)  # the Linear, applied per pixel
            out.append(v.view(v.shape[0], self.num_heads, -1, v.shape[2], v.shape[3]))
        return out

    def forward(
        self,
        query: torch.Tensor,
        query_pos: torch.Tensor,
        feats: list[torch.Tensor],
        ref_cam: torch.Tensor,
        visible: torch.Tensor,
    ) -> torch.Tensor:
        """Cross-attend the cameras.

        Args:
            query, query_pos: ``(B, Q, C)``.
            feats: per level ``(B * N_v, C, h_l, w_l)`` camera features (level embedding added).
            ref_cam: ``(B, N_v, Q, D, 2)`` normalized image positions of the pillar points.
            visible: ``(B, N_v, Q, D)`` bool, the point is in front of the camera and in its image.

        Returns:
            ``(B, Q, C)``.
        """
        b, q, c = query.shape
        n_v, d = ref_cam.shape[1], ref_cam.shape[3]
        m, lv, p = self.num_heads, self.num_levels, self.num_points
        x = query + query_pos
        offsets = self.sampling_offsets(x).view(b, q, m * lv * p * d * 2)
        weights = self.attention_weights(x).view(b, q, m, lv * p * d).softmax(-1).view(b, q, m * lv * p * d)
        seen = visible.any(-1)  # (B, N_v, Q): the camera sees some point of the pillar
        idx, keep = _rebatch(seen.flatten(0, 1))  # (N, K)
        n, k = idx.shape
        rows = torch.arange(n, device=query.device).unsqueeze(1)  # (N, 1)
        sample_of = torch.div(rows, n_v, rounding_mode="floor")
        offsets = offsets[sample_of, idx].view(n, k, m, lv, p, d, 2)
        weights = weights[sample_of, idx].view(n, k, m, lv, p, d)
        ref = ref_cam.flatten(0, 1)[rows, idx].to(offsets.dtype)  # (N, K, D, 2)
        vis = visible.flatten(0, 1)[rows, idx] & keep.unsqueeze(-1)  # (N, K, D)
        values = self.project_values(feats)
        sizes = [(v.shape[-1], v.shape[-2]) for v in values]
        scale = torch.tensor(sizes, device=query.device, dtype=offsets.dtype).view(1, 1, 1, lv, 1, 1, 2)
        loc = ref.view(n, k, 1, 1, 1, d, 2) + offsets / scale
        weights = weights * vis.view(n, k, 1, 1, 1, d).to(weights.dtype)
        out = chunked_deformable_attention(
            values,
            loc.reshape(n, k, m, lv, p * d, 2).to(values[0].dtype),
            weights.reshape(n, k, m, lv, p * d),
            self.sampling_chunk_queries,
        )  # (N, K, C)
        target = (sample_of * q + idx).flatten()
        slots = query.new_zeros(b * q, c).index_add(0, target, out.flatten(0, 1).to(query.dtype))
        count = seen.sum(1).clamp(min=1).to(query.dtype).view(b, q, 1)
        slots = slots.view(b, q, c) / count
        return self.dropout(self.output_proj(slots)) + query


class BEVFormerLayer(nn.Module):
    """TSA -> norm -> SCA -> norm -> FFN -> norm."""

    def __init__(
        self,
        embed_dims: int,
        num_heads: int,
        num_levels: int,
        num_points: int,
        num_heights: int,
        dropout: float,
    ) -> None:
        super().__init__()
        self.tsa = TemporalSelfAttention(embed_dims, num_heads, num_points, dropout)
        self.sca = SpatialCrossAttention(embed_dims, num_heads, num_levels, num_points, num_heights, dropout)
        self.ffn = nn.Sequential(
            nn.Linear(embed_dims, 2 * embed_dims),
            nn.ReLU(inplace=True),
            nn.Dropout(dropout),
            nn.Linear(2 * embed_dims, embed_dims),
            nn.Dropout(dropout),
        )
        self.norms = nn.ModuleList(nn.LayerNorm(embed_dims) for _ in range(3))

    def forward(
        self,
        query: torch.Tensor,
        query_pos: torch.Tensor,
        prev: torch.Tensor | None,
        ref_2d: torch.Tensor,
        bev_shape: tuple[int, int],
        feats: list[torch.Tensor],
        ref_cam: torch.Tensor,
        visible: torch.Tensor,
    ) -> torch.Tensor:
        """``query (B, Q, C)`` -> ``(B, Q, C)``; other arguments as in the two attentions."""
        x = self.norms[0](self.tsa(query, query_pos, prev, ref_2d, bev_shape))
        x = self.norms[1](self.sca(x, query_pos, feats, ref_cam, visible))
        return self.norms[2](x + self.ffn(x))


@register("bev_encoder", "bevformer")
class BEVFormerEncoder(BEVEncoder):
    """BEVFormer encoder; see the module docstring and :class:`pipkit.bases.BEVEncoder`.

    It builds the previous frame's aligned BEV anyway (for temporal self-attention), so
    :meth:`forward_with_history` returns that one (``forward(..., return_history=True)``).

    Args:
        embed_dims: C of the queries, the image features (the backbone's ``out_channels``) and the BEV.
        bev_shape: (H_bev, W_bev) queries.
        bev_range_m: (x_min, x_max, y_min, y_max) of the ego frame that the grid covers.
        pillar_heights_m: ego z of the pillar points each cell is lifted to.
        num_layers: encoder layers.
        num_points: sampling points per head, level and reference point (see module doc).
        num_heads: attention heads (must divide ``embed_dims``).
        num_levels: image feature levels; must equal the backbone's ``num_levels``.
        dropout: in the attention outputs and the FFN.
        history_grad: backpropagate through the history frames' BEVs (True), or build them
            without gradients as BEVFormer does (False: only the current frame's pass is
            differentiated; cheaper in time and much cheaper in memory, and the history
            frames' image features get no gradient).
        temporal_conv_layers: 0 (BEVFormer): the history reaches the BEV through TSA only.
            n > 0 adds BEVDet4D-style fusion after the current frame's layers: concat(current BEV,
            aligned previous BEV) -> n 3x3 convolutions (dilations 1, 2, 4, ...; receptive field
            +-(2**n - 1) cells) -> added to the current BEV (last conv zero-initialized, so it
            starts as the identity), so a cell can compare where things are now with where they
            were.
        activation_checkpointing: run each encoder layer under ``torch.utils.checkpoint`` while
            gradients are on (BEVFormer's ``with_cp``): only the layers' inputs are kept for the
            backward, which runs each layer's forward once more. Same outputs and gradients
            (dropout masks replayed).
        sampling_chunk_queries: the spatial cross-attention samples this many queries per camera
            at a time, each chunk under checkpointing, so that one chunk's sample tensor is alive
            instead of the whole layer's (null: all at once). Same outputs and gradients.
        temporal_self_attention: True (BEVFormer): the current frame's layers attend to the aligned
            previous BEV. False: each frame's BEV is built from its own images alone (TSA attends
            to the frame's own queries), so the history reaches the current BEV only through
            ``temporal_conv_layers``, and a head that compares the current BEV with the previous
            one (a cost volume) sees two frames that were not mixed before the fusion.
    """

    def __init__(
        self,
        embed_dims: int = 256,
        bev_shape: Sequence[int] = (200, 200),
        bev_range_m: Sequence[float] = (-51.2, 51.2, -51.2, 51.2),
        pillar_heights_m: Sequence[float] = (-1.0, 0.5, 2.0, 3.5),
        num_layers: int = 6,
        num_points: int = 2,
        num_heads: int = 8,
        num_levels: int = 1,
        dropout: float = 0.1,
        history_grad: bool = True,
        temporal_conv_layers: int = 0,
        temporal_self_attention: bool = True,
        activation_checkpointing: bool = False,
        sampling_chunk_queries: int | None = None,
    ) -> None:
        super().__init__()
        self.activation_checkpointing = check_bool("bevformer: activation_checkpointing", activation_checkpointing,
                                                   error=ConfigError)
        if sampling_chunk_queries is not None:
            check_positive_int("bevformer: sampling_chunk_queries", sampling_chunk_queries, error=ConfigError)
        self.history_grad = bool(history_grad)
        self.temporal_self_attention = bool(temporal_self_attention)
        self.embed_dims = self.bev_channels = int(embed_dims)
        self.bev_shape, self.bev_range_m = check_bev_grid(bev_shape, bev_range_m)
        self.pillar_heights_m = tuple(float(v) for v in pillar_heights_m)
        self.num_levels, self.num_heads = int(num_levels), int(num_heads)
        if len(self.bev_range_m) != 4 or len(bev_shape) != 2:
            raise ConfigError("bevformer: bev_shape is (H, W) and bev_range_m (x_min, x_max, y_min, y_max)")
        if self.embed_dims % self.num_heads:
            raise ConfigError(f"bevformer: num_heads={num_heads} must divide embed_dims={embed_dims}")
        if not self.pillar_heights_m:
            raise ConfigError("bevformer: pillar_heights_m must hold at least one height")
        for name, value in (("num_layers", num_layers), ("num_points", num_points), ("num_levels", num_levels)):
            check_positive_int(f"bevformer: {name}", value, error=ConfigError)
        h, w = self.bev_shape
        c = self.embed_dims
        self.bev_queries = nn.Parameter(torch.randn(h * w, c))  # one learned query per cell
        self.row_embed = nn.Parameter(torch.rand(h, c // 2))  # positional embedding: ego x ...
        self.col_embed = nn.Parameter(torch.rand(w, c - c // 2))  # ... and ego y
        self.level_embeds = nn.Parameter(torch.randn(self.num_levels, c) * 0.02)
        d = len(self.pillar_heights_m)
        self.layers = nn.ModuleList(
            BEVFormerLayer(c, self.num_heads, self.num_levels, int(num_points), d, float(dropout))
            for _ in range(int(num_layers))
        )
        for layer in self.layers:
            layer.sca.sampling_chunk_queries = sampling_chunk_queries
        check_range("bevformer: temporal_conv_layers", temporal_conv_layers, 0.0, error=ConfigError)
        self.temporal_fusion = temporal_fusion_convs(c, int(temporal_conv_layers)) if temporal_conv_layers else None

    def forward_with_history(
        self,
        feats: list[torch.Tensor],
        img_from_ego: torch.Tensor,
        ego_from_past: torch.Tensor,
        image_size_hw: Sequence[int],
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """``(bev, history_bev)``: see :meth:`forward` with ``return_history=True``."""
        return self(feats, img_from_ego, ego_from_past, image_size_hw, return_history=True)

    def query_pos(self) -> torch.Tensor:
        """Learned positional embedding of every cell, row-major: ``(H_bev * W_bev, C)``."""
        h, w = self.bev_shape
        rows = self.row_embed.view(h, 1, -1).expand(h, w, -1)
        cols = self.col_embed.view(1, w, -1).expand(h, w, -1)
        return torch.cat([rows, cols], dim=-1).reshape(h * w, -1)

    def project_pillars(
        self, img_from_ego: torch.Tensor, image_size_hw: Sequence[int]
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """Pillar points of every cell in every camera.

        ``img_from_ego (B, N_v, 4, 4)`` -> ``ref_cam (B, N_v, Q, D, 2)`` normalized (u / W,
        v / H) and ``visible (B, N_v, Q, D)`` bool; Q = H_bev * W_bev row-major.
        """
        pts = pillar_points(self.bev_shape, self.bev_range_m, self.pillar_heights_m, img_from_ego.device)
        q, d = pts.shape[:2]
        uv, vis = project_to_images(pts.view(q * d, 3), img_from_ego, image_size_hw)
        b, n_v = img_from_ego.shape[:2]
        return uv.view(b, n_v, q, d, 2), vis.view(b, n_v, q, d)

    def _check_inputs(
        self, feats: list[torch.Tensor], img_from_ego: torch.Tensor, ego_from_past: torch.Tensor
    ) -> None:
        if len(feats) != self.num_levels:
            raise ConfigError(
                f"bevformer was built with num_levels={self.num_levels} but got {len(feats)} feature levels "
                "(set bev_encoder.num_levels to the backbone's num_levels)"
            )
        for f in feats:
            if f.dim() != 6 or f.shape[3] != self.embed_dims:
                raise ConfigError(
                    f"bevformer expects features (B, T_h, N_v, {self.embed_dims}, h, w), got {tuple(f.shape)} "
                    "(backbone out_channels must equal bev_encoder embed_dims)"
                )
        b, t, n_v = feats[0].shape[:3]
        if tuple(img_from_ego.shape) != (b, t, n_v, 4, 4) or tuple(ego_from_past.shape) != (b, t, 4, 4):
            raise ValueError(
                f"bevformer: img_from_ego {tuple(img_from_ego.shape)} / ego_from_past {tuple(ego_from_past.shape)} "
                f"do not match features with (B, T_h, N_v) = {(b, t, n_v)}"
            )

    def forward(
        self,
        feats: list[torch.Tensor],
        img_from_ego: torch.Tensor,
        ego_from_past: torch.Tensor,
        image_size_hw: Sequence[int],
        return_history: bool = False,
    ) -> torch.Tensor | tuple[torch.Tensor, torch.Tensor]:
        """The current frame's BEV.

        Args:
            feats: per level ``(B, T_h, N_v, C, h_l, w_l)``, finest first, oldest frame first.
            img_from_ego: ``(B, T_h, N_v, 4, 4)``, frame t's ego -> its (resized) images.
            ego_from_past: ``(B, T_h, 4, 4)``, each frame's ego pose in the current ego frame.
            image_size_hw: (H, W) of the images.
            return_history: also return the previous frame's BEV aligned to the current ego
                frame (the one temporal self-attention saw; the current frame's own BEV before
                fusion when T_h = 1), for heads that compare the two frames.

        Returns:
            ``(B, C, H_bev, W_bev)`` in the current ego frame, or ``(bev, history_bev)``, both
            ``(B, C, H_bev, W_bev)``, with ``return_history``.
        """
        self._check_inputs(feats, img_from_ego, ego_from_past)
        b, t_h, n_v = feats[0].shape[:3]
        h, w = self.bev_shape
        dtype = feats[0].dtype
        ref_cam, visible = self.project_pillars(img_from_ego.flatten(0, 1), image_size_hw)
        ref_cam = ref_cam.view(b, t_h, *ref_cam.shape[1:])
        visible = visible.view(b, t_h, *visible.shape[1:])
        steps = cur_from_prev_poses(ego_from_past)  # (B, T_h - 1, 4, 4)
        ref_2d = bev_reference_points(self.bev_shape, feats[0].device, dtype)
        pos = self.query_pos().to(dtype).unsqueeze(0).expand(b, -1, -1)
        queries = self.bev_queries.to(dtype).unsqueeze(0).expand(b, h * w, -1)
        prev: torch.Tensor | None = None
        aligned: torch.Tensor | None = None  # the previous frame's BEV in the current frame, (B, Q, C)
        bev = queries
        for t in range(t_h):
            track = torch.is_grad_enabled() and (self.history_grad or t == t_h - 1)
            with torch.set_grad_enabled(track):
                level_feats = [
                    f[:, t].reshape(b * n_v, *f.shape[3:])
                    + self.level_embeds[lvl].to(dtype).view(1, -1, 1, 1)
                    for lvl, f in enumerate(feats)
                ]
                if prev is not None:
                    grid_prev = prev.transpose(1, 2).reshape(b, self.embed_dims, h, w)
                    prev = warp_bev(grid_prev, steps[:, t - 1], self.bev_range_m).flatten(2).transpose(1, 2)
                bev = queries
                for layer in self.layers:
                    bev = run_layer(
                        layer, self.activation_checkpointing,
                        bev, pos, prev if self.temporal_self_attention else None, ref_2d, self.bev_shape,
                        level_feats, ref_cam[:, t], visible[:, t],
                    )
            aligned, prev = prev, bev
        grid = bev.transpose(1, 2).reshape(b, self.embed_dims, h, w)
        past = grid if aligned is None else aligned.transpose(1, 2).reshape(b, self.embed_dims, h, w)
        if self.temporal_fusion is not None:
            grid = grid + self.temporal_fusion(torch.cat([grid, past], dim=1))
        return (grid, past) if return_history else grid


def temporal_fusion_convs(channels: int, num_layers: int) -> nn.Sequential:
    """(B, 2C, H, W) -> (B, C, H, W): ``num_layers`` 3x3 convs, dilations 1, 2, 4, ..., the last zero-initialized."""
    layers: list[nn.Module] = []
    for i in range(num_layers):
        dilation = 2**i
        layers.append(nn.Conv2d(2 * channels if i == 0 else channels, channels, 3, padding=dilation, dilation=dilation))
        if i < num_layers - 1:
            layers += [nn.GroupNorm(math.gcd(32, channels), channels), nn.ReLU(inplace=True)]
    nn.init.zeros_(layers[-1].weight)
    nn.init.zeros_(layers[-1].bias)
    return nn.Sequential(*layers)


__all__ = ["BEVFormerEncoder", "BEVFormerLayer", "SpatialCrossAttention", "TemporalSelfAttention", "temporal_fusion_convs"]
