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
op); the results are averaged over the cameras that attend the cell. Cameras and samples are
batched with no Python loop over them: each (sample, camera) row gathers the queries it sees,
as BEVFormer's "rebatch" does, but padded to a fixed number K of cells instead of the largest
count of the batch (:class:`CameraViews`, built once per frame and shared by the layers). The
largest count is data: shapes that follow it would depend on the data, and reading it would
make the host wait for the device in every layer. K = ceil(``max_visible_share`` * Q): a
camera that sees more than K cells attends only the first K of them (row-major) and the rest
are dropped for that camera, counted in the encoder's :class:`~pipkit.bases.BEVStep`
(``dropped_views``), which the training module reports.

``num_points`` is per reference point: TSA samples ``num_points`` around a cell in each of
its two frames; SCA samples ``num_points`` around each pillar height's projection on each
level (so ``num_points * len(pillar_heights_m)`` per head and level, BEVFormer's 8 with 4
heights and 2 points).
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from typing import NamedTuple

import torch
import torch.nn.functional as F
from torch import nn

from pipkit.bases import BEVEncoder, BEVStep
from pipkit.errors import ConfigError
from pipkit.models.bev.grid import (
    bev_reference_points,
    check_bev_grid,
    cur_from_prev_poses,
    pillar_points,
    project_to_images,
    warp_bev,
)
from pipkit.models.ops.checkpointing import run_layer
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


class CameraViews(NamedTuple):
    """The BEV queries each (sample, camera) row attends in one frame, at a fixed size K: what spatial
    cross-attention reads, the same in every encoder layer (:func:`camera_views`). N = B * N_v rows.

    Attributes:
        sample: ``(N, 1)`` long, the sample each row belongs to.
        idx: ``(N, K)`` long, the query indices of each row: the cells the camera sees first, in
            row-major order, then cells it does not see (padding).
        ref: ``(N, K, D, 2)`` normalized image positions of those cells' pillar points.
        point_mask: ``(N, K, D)`` bool, the point is in front of the camera and in its image (all
            False on padding).
        target: ``(N * K,)`` long, each gathered query's slot in the flattened ``(B * Q)`` BEV.
        camera_count: ``(B, Q, 1)`` float32, the number of cameras that attend the cell, at least 1.
    """

    sample: torch.Tensor
    idx: torch.Tensor
    ref: torch.Tensor
    point_mask: torch.Tensor
    target: torch.Tensor
    camera_count: torch.Tensor


def camera_views(ref_cam: torch.Tensor, visible: torch.Tensor, max_cells: int) -> CameraViews:
    """One frame's :class:`CameraViews` with K = min(``max_cells``, Q), without a host sync.

    ``ref_cam (B, N_v, Q, D, 2)``, ``visible (B, N_v, Q, D)`` bool. A ``topk`` over a score that
    puts the seen cells first and, among them and among the others, the lower index first, gives
    each row its K cells in the order of a stable sort (the order BEVFormer's rebatching gathers);
    a camera that sees more than K cells keeps the first K. The scores are distinct, so the pick is
    the same on every device.
    """
    b, n_v, q, d = visible.shape
    k = min(int(max_cells), q)
    dev = visible.device
    seen = visible.any(-1).flatten(0, 1)  # (N, Q): the camera sees some point of the pillar
    earlier = torch.arange(q, 0, -1, device=dev, dtype=torch.float32)  # q .. 1: ties to the lower index
    idx = (seen.to(torch.float32) * (q + 1) + earlier).topk(k, dim=-1).indices  # (N, K); exact below 2**23
    rows = torch.arange(b * n_v, device=dev).unsqueeze(1)  # (N, 1)
    sample = torch.div(rows, n_v, rounding_mode="floor")
    kept = torch.zeros(b * n_v, q, device=dev).scatter(1, idx, seen.gather(1, idx).to(torch.float32))
    count = kept.view(b, n_v, q).sum(1).clamp(min=1).unsqueeze(-1)  # (B, Q, 1): cameras that attend the cell
    return CameraViews(
        sample=sample, idx=idx, ref=ref_cam.flatten(0, 1)[rows, idx], point_mask=visible.flatten(0, 1)[rows, idx],
        target=(sample * q + idx).flatten(), camera_count=count,
    )


class ViewCount(NamedTuple):
    """What a per-camera cap of K cells does to a batch: ``dropped (B,)`` long, the (frame, camera,
    cell) views beyond the cap, and ``visible_share (B,)`` float32, the largest share of the Q cells
    one camera of the sample sees in one frame (the ``max_visible_share`` that drops none)."""

    dropped: torch.Tensor
    visible_share: torch.Tensor


def count_views(visible: torch.Tensor, max_cells: int) -> ViewCount:
    """``visible (B, T_h, N_v, Q, D)`` bool and the cap K -> :class:`ViewCount` (tensors: no host sync)."""
    seen = visible.any(-1).sum(-1)  # (B, T_h, N_v): cells each camera sees
    dropped = (seen - int(max_cells)).clamp(min=0).flatten(1).sum(1)
    return ViewCount(dropped, seen.flatten(1).amax(1).to(torch.float32) / visible.shape[-2])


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

    ``sampling_chunk_queries`` (None: whole) samples that many queries per camera at a time
    (:func:`~pipkit.models.ops.deform_attn_chunked.chunked_deformable_attention`).
    """

    def __init__(
        self,
        embed_dims: int,
        num_heads: int,
        num_levels: int,
        num_points: int,
        num_heights: int,
        dropout: float,
        sampling_chunk_queries: int | None = None,
    ) -> None:
        super().__init__()
        self.sampling_chunk_queries = sampling_chunk_queries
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
        self, query: torch.Tensor, query_pos: torch.Tensor, feats: list[torch.Tensor], views: CameraViews
    ) -> torch.Tensor:
        """Cross-attend the cameras.

        Args:
            query, query_pos: ``(B, Q, C)``.
            feats: per level ``(B * N_v, C, h_l, w_l)`` camera features (level embedding added).
            views: the frame's :class:`CameraViews` (K queries per camera).

        Returns:
            ``(B, Q, C)``.
        """
        b, q, c = query.shape
        n, k, d = views.point_mask.shape
        m, lv, p = self.num_heads, self.num_levels, self.num_points
        x = query + query_pos
        offsets = self.sampling_offsets(x).view(b, q, m * lv * p * d * 2)
        weights = self.attention_weights(x).view(b, q, m, lv * p * d).softmax(-1).view(b, q, m * lv * p * d)
        offsets = offsets[views.sample, views.idx].view(n, k, m, lv, p, d, 2)
        weights = weights[views.sample, views.idx].view(n, k, m, lv, p, d)
        ref = views.ref.to(offsets.dtype)  # (N, K, D, 2)
        values = self.project_values(feats)
        sizes = [(v.shape[-1], v.shape[-2]) for v in values]
        scale = torch.tensor(sizes, device=query.device, dtype=offsets.dtype).view(1, 1, 1, lv, 1, 1, 2)
        loc = ref.view(n, k, 1, 1, 1, d, 2) + offsets / scale
        weights = weights * views.point_mask.view(n, k, 1, 1, 1, d).to(weights.dtype)
        out = chunked_deformable_attention(
            values,
            loc.reshape(n, k, m, lv, p * d, 2).to(values[0].dtype),
            weights.reshape(n, k, m, lv, p * d),
            self.sampling_chunk_queries,
        )  # (N, K, C)
        slots = query.new_zeros(b * q, c).index_add(0, views.target, out.flatten(0, 1).to(query.dtype))
        slots = slots.view(b, q, c) / views.camera_count.to(query.dtype)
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
        sampling_chunk_queries: int | None = None,
    ) -> None:
        super().__init__()
        self.tsa = TemporalSelfAttention(embed_dims, num_heads, num_points, dropout)
        self.sca = SpatialCrossAttention(embed_dims, num_heads, num_levels, num_points, num_heights, dropout,
                                         sampling_chunk_queries)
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
        views: CameraViews,
    ) -> torch.Tensor:
        """``query (B, Q, C)`` -> ``(B, Q, C)``; other arguments as in the two attentions."""
        x = self.norms[0](self.tsa(query, query_pos, prev, ref_2d, bev_shape))
        x = self.norms[1](self.sca(x, query_pos, feats, views))
        return self.norms[2](x + self.ffn(x))


@register("bev_encoder", "bevformer")
class BEVFormerEncoder(BEVEncoder):
    """BEVFormer encoder; see the module docstring and :class:`pipkit.bases.BEVEncoder`.

    It builds the previous frame's aligned BEV anyway (for temporal self-attention), so
    :meth:`forward_with_history` returns that one (``forward(..., return_history=True)``). It streams
    (``streams``): the history reaches frame t only through frame t-1's BEV, so :meth:`stream_step`
    computes a frame from its own images and the previous frame's state, as BEVFormer's test mode does.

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
        max_visible_share: the share of the Q BEV cells one camera's cross-attention gathers, in (0, 1]:
            K = ceil(share * Q) cells per camera, a fixed size, so the forward needs no host sync
            (BEVFormer pads to the largest count of the batch, read on the host in every layer). A
            camera that sees more cells drops the rest (counted in :class:`~pipkit.bases.BEVStep`,
            ``dropped_views``); 1 never drops. The default 0.28 is the largest per-camera share of
            the rigs pipkit ships, with a margin: the synthetic world's rig and the nuScenes one (its
            calibrated intrinsics and extrinsics) see up to 0.25 of the cells in one camera (the rear
            camera, about 90 deg wide) at BEVFormer's 200 x 200 cells over +-51.2 m, 4 pillar heights
            and 448 x 800 images and at the demo's 32 x 32 grid, at any turn of the ego frame
            (``data.bev_rotation``), and up to 0.27 on grids as coarse as 12 x 16 cells, where a cell
            on a field-of-view edge weighs more; ``bench/bench_sca_rebatch.py --shares`` measures it.
            The gather then samples K / (the largest count), about 1.1 times what the batch needs.
    """

    streams = True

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
        max_visible_share: float = 0.28,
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
        check_range("bevformer: max_visible_share", max_visible_share, 0.0, 1.0, low_open=True, error=ConfigError)
        self.max_visible_share = float(max_visible_share)
        self.max_visible_cells = max(1, min(h * w, math.ceil(self.max_visible_share * h * w)))  # K
        c = self.embed_dims
        self.bev_queries = nn.Parameter(torch.randn(h * w, c))  # one learned query per cell
        self.row_embed = nn.Parameter(torch.rand(h, c // 2))  # positional embedding: ego x ...
        self.col_embed = nn.Parameter(torch.rand(w, c - c // 2))  # ... and ego y
        self.level_embeds = nn.Parameter(torch.randn(self.num_levels, c) * 0.02)
        d = len(self.pillar_heights_m)
        self.layers = nn.ModuleList(
            BEVFormerLayer(c, self.num_heads, self.num_levels, int(num_points), d, float(dropout),
                           sampling_chunk_queries)
            for _ in range(int(num_layers))
        )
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

    def forward(
        self,
        feats: list[torch.Tensor],
        img_from_ego: torch.Tensor,
        ego_from_past: torch.Tensor | None,
        image_size_hw: Sequence[int],
        return_history: bool = False,
        *,
        step: bool = False,
        prev_bev: torch.Tensor | None = None,
        cur_from_prev: torch.Tensor | None = None,
    ) -> torch.Tensor | tuple[torch.Tensor, torch.Tensor] | BEVStep:
        """The current frame's BEV ``(B, C, H_bev, W_bev)`` in the current ego frame, or with
        ``return_history`` ``(bev, history_bev)``.

        The streaming contract (:class:`~pipkit.bases.BEVEncoder`), through the module call so that
        hooks on the encoder see it: ``step=True`` gives the window's :class:`~pipkit.bases.BEVStep`
        (:meth:`forward_step`: also the frame's state for streaming and the views the cross-attention
        dropped); ``cur_from_prev`` given (``ego_from_past`` then unused) gives one streamed frame's
        :class:`~pipkit.bases.BEVStep` from ``prev_bev`` (:meth:`stream_step`)."""
        if cur_from_prev is not None:
            return self.stream_step(feats, img_from_ego, prev_bev, cur_from_prev, image_size_hw)
        out = self.forward_step(feats, img_from_ego, ego_from_past, image_size_hw)
        if step:
            return out
        return (out.bev, out.history_bev) if return_history else out.bev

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

    def forward_step(
        self,
        feats: list[torch.Tensor],
        img_from_ego: torch.Tensor,
        ego_from_past: torch.Tensor,
        image_size_hw: Sequence[int],
    ) -> BEVStep:
        """The window, oldest frame first: frame t's layers (:meth:`frame_step`) read frame t-1's BEV
        warped into frame t; the first frame has no previous one.

        Args:
            feats: per level ``(B, T_h, N_v, C, h_l, w_l)``, finest first, oldest frame first.
            img_from_ego: ``(B, T_h, N_v, 4, 4)``, frame t's ego -> its (resized) images.
            ego_from_past: ``(B, T_h, 4, 4)``, each frame's ego pose in the current ego frame.
            image_size_hw: (H, W) of the images.

        Returns:
            The last frame's :class:`~pipkit.bases.BEVStep`: ``bev (B, C, H_bev, W_bev)`` in the current
            ego frame; ``history_bev``, the previous frame's BEV aligned to the current ego frame (the one
            temporal self-attention saw; the current frame's own BEV before fusion when T_h = 1), for
            heads that compare the two frames; ``state`` for the next frame's :meth:`stream_step`;
            ``dropped_views`` and ``visible_share`` (:func:`count_views` over all frames).
        """
        self._check_inputs(feats, img_from_ego, ego_from_past)
        b, t_h = feats[0].shape[:2]
        ref_cam, visible = self.project_pillars(img_from_ego.flatten(0, 1), image_size_hw)
        ref_cam = ref_cam.view(b, t_h, *ref_cam.shape[1:])
        visible = visible.view(b, t_h, *visible.shape[1:])
        counted = count_views(visible, self.max_visible_cells)
        steps = cur_from_prev_poses(ego_from_past)  # (B, T_h - 1, 4, 4)
        prev: torch.Tensor | None = None
        aligned: torch.Tensor | None = None  # the previous frame's BEV in the current frame, (B, Q, C)
        for t in range(t_h):
            track = torch.is_grad_enabled() and (self.history_grad or t == t_h - 1)
            with torch.set_grad_enabled(track):
                if prev is not None:
                    prev = self._warp(prev, steps[:, t - 1])
                bev = self.frame_step(self._level_feats(feats, t), ref_cam[:, t], visible[:, t], prev)
            aligned, prev = prev, bev
        return self._finish(bev, aligned, counted)

    def stream_step(
        self,
        feats: list[torch.Tensor],
        img_from_ego: torch.Tensor,
        prev_bev: torch.Tensor | None,
        cur_from_prev: torch.Tensor,
        image_size_hw: Sequence[int],
    ) -> BEVStep:
        """One frame (see :meth:`pipkit.bases.BEVEncoder.stream_step`): the previous frame's state warped
        into the current ego frame is this frame's temporal memory, as in :meth:`forward_step`'s loop, and
        BEVFormer's test mode (its ``prev_bev``)."""
        b = feats[0].shape[0]
        own_pose = torch.eye(4, dtype=cur_from_prev.dtype, device=cur_from_prev.device).expand(b, 1, 4, 4)
        self._check_inputs(feats, img_from_ego, own_pose)
        if feats[0].shape[1] != 1:
            raise ValueError(f"bevformer: stream_step takes one frame, got features {tuple(feats[0].shape)}")
        ref_cam, visible = self.project_pillars(img_from_ego[:, 0], image_size_hw)
        prev = None
        if prev_bev is not None:
            work = torch.promote_types(cur_from_prev.dtype, torch.float32)
            prev = warp_bev(prev_bev.to(feats[0].dtype), cur_from_prev.to(work), self.bev_range_m)
            prev = prev.flatten(2).transpose(1, 2)
        counted = count_views(visible[:, None], self.max_visible_cells)
        return self._finish(self.frame_step(self._level_feats(feats, 0), ref_cam, visible, prev), prev, counted)

    def frame_step(
        self,
        level_feats: list[torch.Tensor],
        ref_cam: torch.Tensor,
        visible: torch.Tensor,
        prev: torch.Tensor | None,
    ) -> torch.Tensor:
        """One frame's encoder layers, the step both the window and the stream run.

        Args:
            level_feats: per level ``(B * N_v, C, h_l, w_l)`` with the level embedding added.
            ref_cam, visible: the frame's pillar projections (:meth:`project_pillars`); the cells each
                camera's cross-attention gathers (:func:`camera_views`) are picked from them once, for
                all the layers.
            prev: ``(B, Q, C)`` the previous frame's BEV in this frame's ego frame, or None.

        Returns:
            ``(B, Q, C)`` the frame's BEV before any temporal fusion.
        """
        b = ref_cam.shape[0]
        dtype = level_feats[0].dtype
        ref_2d = bev_reference_points(self.bev_shape, level_feats[0].device, dtype)
        pos = self.query_pos().to(dtype).unsqueeze(0).expand(b, -1, -1)
        bev = self.bev_queries.to(dtype).unsqueeze(0).expand(b, -1, -1)
        memory = prev if self.temporal_self_attention else None
        views = camera_views(ref_cam, visible, self.max_visible_cells)  # shared by the layers
        for layer in self.layers:
            bev = run_layer(layer, self.activation_checkpointing, bev, pos, memory, ref_2d, self.bev_shape,
                            level_feats, views)
        return bev

    def _level_feats(self, feats: list[torch.Tensor], t: int) -> list[torch.Tensor]:
        """Frame t's levels ``(B * N_v, C, h_l, w_l)`` with each level's embedding added."""
        dtype = feats[0].dtype
        return [
            f[:, t].reshape(-1, *f.shape[3:]) + self.level_embeds[lvl].to(dtype).view(1, -1, 1, 1)
            for lvl, f in enumerate(feats)
        ]

    def _grid(self, tokens: torch.Tensor) -> torch.Tensor:
        """``(B, Q, C)`` row-major cells -> ``(B, C, H_bev, W_bev)``."""
        return tokens.transpose(1, 2).reshape(tokens.shape[0], self.embed_dims, *self.bev_shape)

    def _warp(self, tokens: torch.Tensor, cur_from_prev: torch.Tensor) -> torch.Tensor:
        """A ``(B, Q, C)`` BEV of the previous frame resampled into the current ego frame, ``(B, Q, C)``."""
        return warp_bev(self._grid(tokens), cur_from_prev, self.bev_range_m).flatten(2).transpose(1, 2)

    def _finish(self, bev: torch.Tensor, aligned: torch.Tensor | None, counted: ViewCount) -> BEVStep:
        """The frame's pre-fusion BEV ``(B, Q, C)``, the aligned previous one and the views counted ->
        :class:`BEVStep`, with the temporal fusion convs applied to the output BEV."""
        state = self._grid(bev)
        past = state if aligned is None else self._grid(aligned)
        out = state
        if self.temporal_fusion is not None:
            out = state + self.temporal_fusion(torch.cat([state, past], dim=1))
        return BEVStep(bev=out, history_bev=past, state=state, dropped_views=counted.dropped,
                       visible_share=counted.visible_share)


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


__all__ = [
    "BEVFormerEncoder", "BEVFormerLayer", "CameraViews", "SpatialCrossAttention", "TemporalSelfAttention", "ViewCount",
    "camera_views", "count_views", "temporal_fusion_convs",
]
