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

With ``road_frame`` (needs ``bev_segmentation``) the queries are decoded in the road frame of
:mod:`pipkit.models.heads.road_frame`: the BEV is resampled in the ego frame turned by the angle its
own segmentation gives the roads, the queries' positional embeddings get a learned term of that
angle (zero at the start), and the points are turned back into the ego frame (and clamped into
``map_range_m``). Where the segmentation reads a turned road, the learned queries then meet it
along their axes. On the demo's checkpoints it does not read them yet (its angle is 20-26 deg off
there), so the option changes nothing there (docs/experiments.md, "A road frame for the map head").

With ``query_init="segmentation"`` (needs ``bev_segmentation``) the queries do not start from learned
points: each instance starts on a line of the head's own segmentation
(:mod:`pipkit.models.heads.map_seg_init`). Its N_P reference points lie evenly along the line's
local direction through one of the segmentation's N_I strongest cells (class-agnostic NMS inside
``map_range_m``). Point j's content is the BEV feature at its start point plus the learned content of
point index j and an embedding of the cell's class; its positional embedding is the learned one of
point index j plus an MLP of the start point's sinusoidal embedding. There is no instance embedding then.
With ``query_init="mixed"`` instance slot i starts so only where the segmentation is sure of it (its
i-th strongest cell is an NMS maximum of probability >= ``seg_min_prob``), and at its learned point
with its learned embedding elsewhere.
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
    sine_embedding,
)
from pipkit.models.heads.map_seg_init import (
    cells_inside,
    line_directions,
    line_peaks,
    line_references,
    sample_bev,
)
from pipkit.models.heads.road_frame import resample_to_road_frame, road_angle_rad, road_to_ego
from pipkit.registry import register

QUERY_INITS: tuple[str, ...] = ("learned", "segmentation", "mixed")
"""Where the map queries start (``query_init``)."""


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
        road_frame: decode in the road frame that the segmentation gives (module docstring);
            needs ``bev_segmentation``.
        road_frame_min_coherence: a sample whose segmentation has a lower coherence
            (:func:`~pipkit.models.heads.road_frame.road_angle_rad`, in [0, 1]) is decoded in the
            ego frame.
        query_init: ``"learned"`` (MapTR), ``"segmentation"`` or ``"mixed"`` (module docstring; the
            last two need ``bev_segmentation``, not with ``road_frame``, and ``embed_dims`` divisible by 4).
        seg_peak_kernel: odd NMS window, in BEV cells, between two instances' start cells.
        seg_structure_window: odd side, in BEV cells, of the neighbourhood a start line's direction is read over.
        seg_half_length_m: a start line reaches this far on either side of its cell.
        seg_min_prob: with ``"mixed"``, the probability in [0, 1] a start cell needs.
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
        road_frame: bool = False,
        road_frame_min_coherence: float = 0.3,
        query_init: str = "learned",
        seg_peak_kernel: int = 5,
        seg_structure_window: int = 5,
        seg_half_length_m: float = 8.0,
        seg_min_prob: float = 0.5,
    ) -> None:
        super().__init__()
        init_map_head(self, embed_dims, num_instances, num_points, num_layers, num_heads, num_cross_points,
                      num_classes, bev_range_m, map_range_m, dropout)
        self.bev_segmentation = bool(bev_segmentation)
        self.seg_head = map_segmentation_conv(embed_dims, num_classes) if self.bev_segmentation else None
        if road_frame and not self.bev_segmentation:
            raise ValueError("road_frame=true reads the road angle from the BEV segmentation: it needs bev_segmentation=true")
        if not 0.0 <= float(road_frame_min_coherence) <= 1.0:
            raise ValueError(f"road_frame_min_coherence must be in [0, 1], got {road_frame_min_coherence}")
        self.road_frame, self.road_frame_min_coherence = bool(road_frame), float(road_frame_min_coherence)
        self.road_angle_embed = nn.Linear(2, embed_dims) if self.road_frame else None
        self._build_query_init(query_init, seg_peak_kernel, seg_structure_window, seg_half_length_m, seg_min_prob)
        self.layers = nn.ModuleList(self.make_layer() for _ in range(num_layers))
        self.cls_branches = nn.ModuleList(
            mlp(embed_dims, embed_dims, num_classes, 3, layer_norm=True) for _ in range(num_layers)
        )
        self.reg_branches = nn.ModuleList(mlp(embed_dims, embed_dims, 2, 3) for _ in range(num_layers))
        self.reset_parameters()

    def _build_query_init(
        self, query_init: str, peak_kernel: int, window: int, half_length_m: float, min_prob: float
    ) -> None:
        """Check the query-start options and build what they need: the instance embedding and reference
        projection (``"learned"``, ``"mixed"``), the class embedding and start-point MLP (``"segmentation"``,
        ``"mixed"``)."""
        if query_init not in QUERY_INITS:
            raise ValueError(f"map_head.query_init must be one of {', '.join(QUERY_INITS)}, got {query_init!r}")
        self.query_init = query_init
        self.point_embedding = nn.Embedding(self.num_points, 2 * self.embed_dims)
        if query_init != "segmentation":
            self.instance_embedding = nn.Embedding(self.num_instances, 2 * self.embed_dims)
            self.reference_points = nn.Linear(self.embed_dims, 2)
        if query_init == "learned":
            return
        if not self.bev_segmentation:
            raise ValueError(f"map_head.query_init={query_init!r} starts the queries on the BEV segmentation: "
                             "it needs bev_segmentation=true")
        if self.road_frame:
            raise ValueError(f"map_head.query_init={query_init!r} and road_frame=true do not combine: "
                             "the start lines are read in the ego frame")
        if self.embed_dims % 4:
            raise ValueError(f"map_head.query_init={query_init!r} needs embed_dims divisible by 4, got {self.embed_dims}")
        if not 0.0 <= float(min_prob) <= 1.0:
            raise ValueError(f"map_head.seg_min_prob must be in [0, 1], got {min_prob}")
        self.seg_min_prob = float(min_prob)
        for name, value in (("seg_peak_kernel", peak_kernel), ("seg_structure_window", window)):
            if int(value) != value or value < 1 or value % 2 == 0:
                raise ValueError(f"map_head.{name} must be a positive odd number of cells, got {value}")
        if not float(half_length_m) > 0:
            raise ValueError(f"map_head.seg_half_length_m must be > 0, got {half_length_m}")
        self.seg_peak_kernel, self.seg_structure_window = int(peak_kernel), int(window)
        self.seg_half_length_m = float(half_length_m)
        self.class_embedding = nn.Embedding(self.num_classes, self.embed_dims)
        self.start_pos = mlp(self.embed_dims, self.embed_dims, self.embed_dims, 2)

    def check_bev_shape(self, bev_shape: tuple[int, int]) -> None:
        """Queries started on the segmentation need ``num_instances`` cells of the BEV inside ``map_range_m``."""
        if self.query_init == "learned":
            return
        cells = int(cells_inside(bev_shape, self.bev_range_m, self.map_range_m).sum())
        if self.num_instances > cells:
            raise ValueError(f"num_instances={self.num_instances} map queries with query_init={self.query_init!r} do not "
                             f"fit the {cells} cells of the {bev_shape[0]}x{bev_shape[1]} BEV inside map_range_m")

    def make_layer(self) -> DecoderLayer:
        """One decoder layer (an instance of :attr:`layer_cls`)."""
        return self.layer_cls(
            self.embed_dims, self.num_heads, self.num_cross_points, 2 * self.embed_dims, self.dropout
        )

    def reset_parameters(self) -> None:
        """Xavier reference-point projection (learned queries), 0.01-prior class bias, zero point-offset bias."""
        if self.query_init != "segmentation":
            nn.init.xavier_uniform_(self.reference_points.weight)
            nn.init.zeros_(self.reference_points.bias)
        for branch in self.cls_branches:
            nn.init.constant_(branch[-1].bias, bias_for_prior(0.01))
        for branch in self.reg_branches:
            nn.init.zeros_(branch[-1].bias)
        if self.road_angle_embed is not None:  # the road frame's angle term starts at 0
            nn.init.zeros_(self.road_angle_embed.weight)
            nn.init.zeros_(self.road_angle_embed.bias)

    def initial_queries(self, batch_size: int) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """``(query_pos, query (B, N_I * N_P, C), reference (B, N_I * N_P, 2) map-normalized)``."""
        embed = self.instance_embedding.weight[:, None, :] + self.point_embedding.weight[None, :, :]
        pos, query = embed.flatten(0, 1).split(self.embed_dims, dim=-1)  # (N_I * N_P, C) each
        reference = self.reference_points(pos).sigmoid()
        expand = (batch_size, -1, -1)
        return pos.unsqueeze(0).expand(expand), query.unsqueeze(0).expand(expand), reference.unsqueeze(0).expand(expand)

    def segmentation_queries(self, bev: torch.Tensor, seg: torch.Tensor) -> tuple[torch.Tensor, ...]:
        """``(query_pos, query (B, N_I * N_P, C), reference (B, N_I * N_P, 2) map-normalized, sure (B, N_I)
        bool)`` started on the lines of ``seg (B, num_classes, H_bev, W_bev)`` (module docstring); ``sure``
        marks the start cells that are NMS maxima of probability >= ``seg_min_prob``."""
        b, n_i, n_p, c = bev.shape[0], self.num_instances, self.num_points, self.embed_dims
        cells, classes, sure = line_peaks(seg, n_i, self.bev_range_m, self.map_range_m, self.seg_peak_kernel,
                                          min_prob=self.seg_min_prob)
        direction = line_directions(seg, cells, classes, self.bev_range_m, self.seg_structure_window)
        reference = line_references(cells, direction, n_p, self.seg_half_length_m, seg.shape[-2:],
                                    self.bev_range_m, self.map_range_m).to(bev.dtype).flatten(1, 2)
        bev_uv = metres_to_normalized(normalized_to_metres(reference, self.map_range_m), self.bev_range_m)
        point_pos, point_query = self.point_embedding.weight.split(c, dim=-1)  # (N_P, C) each
        query = (sample_bev(bev, bev_uv).view(b, n_i, n_p, c) + point_query
                 + self.class_embedding(classes)[:, :, None, :]).flatten(1, 2)
        pos = (self.start_pos(sine_embedding(reference, c // 2)).view(b, n_i, n_p, c) + point_pos).flatten(1, 2)
        return pos, query, reference, sure

    def start_queries(self, bev: torch.Tensor, seg: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """``(query_pos, query, reference)`` of ``"segmentation"`` (:meth:`segmentation_queries`) or of
        ``"mixed"``: per instance slot, the segmentation's where it is sure, else :meth:`initial_queries`."""
        *started, sure = self.segmentation_queries(bev, seg)
        if self.query_init == "segmentation":
            return tuple(started)
        use = sure.repeat_interleave(self.num_points, dim=1)[:, :, None]  # (B, N_I * N_P, 1)
        learned = self.initial_queries(bev.shape[0])
        return tuple(torch.where(use, s, q.to(s.dtype)) for s, q in zip(started, learned, strict=True))

    def forward(self, bev: torch.Tensor) -> dict[str, torch.Tensor]:
        """Predict map instances.

        Args:
            bev: ``(B, C, H_bev, W_bev)``.

        Returns:
            dict with ``map_logits (L, B, N_I, num_classes)``, ``map_pts (L, B, N_I, N_P, 2)``
            (ego x, y in metres inside ``map_range_m``), ``map_point_feats (B, N_I, N_P, C)``
            (last layer) and, with ``bev_segmentation``, ``map_bev_seg (B, num_classes, H_bev, W_bev)``;
            a subclass's :meth:`decode` may add more (points under keys ``map_pts*`` are turned
            back from the road frame as ``map_pts`` is).
        """
        seg = self.seg_head(bev) if self.seg_head is not None else None
        if self.query_init != "learned":
            out = self.decode(bev, None, self.start_queries(bev, seg))
        elif not self.road_frame:
            out = self.decode(bev, None)
        else:
            angle, _ = road_angle_rad(seg, self.bev_range_m, self.road_frame_min_coherence)
            pos_offset = None
            if self.road_angle_embed is not None:
                pos_offset = self.road_angle_embed(torch.stack([angle.cos(), angle.sin()], dim=-1))[:, None, :]
            out = self.decode(resample_to_road_frame(bev, angle, self.bev_range_m), pos_offset)
            for key in [k for k in out if k.startswith("map_pts")]:
                out[key] = self._clamp_to_map_range(road_to_ego(out[key], angle, batch_dim=1))
        if seg is not None:
            out["map_bev_seg"] = seg
        return out

    def _clamp_to_map_range(self, pts_m: torch.Tensor) -> torch.Tensor:
        """``(..., 2)`` metres clamped into ``map_range_m`` (the ends a turn takes past its edges)."""
        x_min, x_max, y_min, y_max = self.map_range_m
        return torch.stack([pts_m[..., 0].clamp(x_min, x_max), pts_m[..., 1].clamp(y_min, y_max)], dim=-1)

    def decode(
        self, bev: torch.Tensor, pos_offset: torch.Tensor | None,
        start: tuple[torch.Tensor, torch.Tensor, torch.Tensor] | None = None,
    ) -> dict[str, torch.Tensor]:
        """The decoder on a BEV (in the frame the points come out in): ``map_logits``, ``map_pts``
        (metres in that frame) and ``map_point_feats`` as :meth:`forward` describes them.
        ``pos_offset (B, 1, C)``, if given, is added to every query's positional embedding. ``start``, if
        given, is ``(query_pos, query, reference)`` from :meth:`start_queries`, used instead of
        the learned :meth:`initial_queries`."""
        b = bev.shape[0]
        n_i, n_p, c = self.num_instances, self.num_points, self.embed_dims
        query_pos, query, reference = self.initial_queries(b) if start is None else start
        if pos_offset is not None:
            query_pos = query_pos + pos_offset
        all_logits, all_pts = [], []
        for layer, cls_branch, reg_branch in zip(self.layers, self.cls_branches, self.reg_branches, strict=True):
            bev_uv = metres_to_normalized(normalized_to_metres(reference, self.map_range_m), self.bev_range_m)
            query = layer(query, query_pos, bev_uv, bev, num_instances=n_i, num_points=n_p)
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


__all__ = ["QUERY_INITS", "MapDecoderLayer", "MapTRHead"]
