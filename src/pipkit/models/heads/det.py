"""DETR-style 3D agent detection head on the BEV (BEVFormer's head, 2D reference points).

N_A agent queries, each with a reference point (x, y) in the BEV, go through ``num_layers``
decoder layers (:class:`~pipkit.models.heads.common.DecoderLayer`); after each layer a
classification branch and a regression branch (one per layer) predict the class logits and the
box, and the box centre becomes the next layer's reference point (iterative refinement in logit
space, detached between layers as in Deformable DETR / BEVFormer).

Box regression (per query, 10 numbers) ``(dx, dy, z, log w, log l, log h, sin, cos, vx, vy)``
is decoded to ``(x, y, z, w, l, h, sin, cos, vx, vy)``: ``(x, y) = range(sigmoid(dx, dy +
logit(ref)))`` in metres inside ``bev_range_m``, ``z`` metres, sizes ``exp`` of the log-size
(clamped to [-6, 6] before exp, so always positive), sin / cos of the yaw unnormalized,
velocity in m/s. The query's positional embedding is the query part's plus an MLP of the
sinusoidal embedding of its current reference point (DAB-DETR), so a refined query knows
where it now is.

Two parts of the head are registry kinds of their own, each built from its config node:

- ``queries`` (``det_query_init``, :mod:`pipkit.models.heads.det_queries`): how the queries start,
  ``learned`` (BEVFormer) or on the peaks of a BEV class heatmap (``heatmap``, TransFusion), with
  H-DETR's one-to-many auxiliary queries as an option of either.
- ``velocity`` (``det_velocity``, :mod:`pipkit.models.heads.det_velocity`): where the boxes'
  velocity comes from besides their own regression: ``none``, a dense map (``dense_map``), the
  two BEVs' cost volume (``cost_volume``) or a track to the previous frame's detections (``track``).

**One-to-many auxiliary queries** (H-DETR's hybrid matching; the query part's ``num_aux_queries``
> 0). In training mode the head also decodes them through the same layers and branches, as a
separate group: the self-attention mask is block-diagonal, so no information flows between the
primary and the auxiliary queries, and the primary outputs are those of the head without them (up
to float rounding). Their predictions are returned as ``det_logits_aux (L, B, N_aux, num_classes)``
and ``det_boxes_aux (L, B, N_aux, 10)``; :class:`~pipkit.losses.det_map.DetLoss` matches them to each
sample's GT repeated ``aux_repeat`` times, so up to that many of them learn every object, and the
class branch sees that many more positives per step. In eval mode only the primary queries are
decoded; the motion interactor and the post-processing only ever see those.

Heading rules: ``heading_along_velocity_mps`` turns a box that moves against its heading by pi in
every mode (training included, so the loss and the motion interactor see the box it outputs); the
inference-only rule that points a moving box along its velocity is the post-processing's
(``postprocess.heading_from_velocity_mps``, :func:`pipkit.models.postprocess.heading_from_velocity`).
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from typing import Any, NamedTuple

import torch
from torch import nn

from pipkit import registry
from pipkit.bases import DetHead
from pipkit.models.bev.grid import sample_bev
from pipkit.models.heads.common import (
    DecoderLayer,
    bias_for_prior,
    check_positive,
    inverse_sigmoid,
    mlp,
    normalized_to_metres,
    run_layer,
    sine_embedding,
)
from pipkit.models.heads.det_queries import PEAK_MODES, QueryStart, cell_uv, heatmap_peaks, max_peaks
from pipkit.models.heads.det_velocity import PreviousDetections, ShiftWindow
from pipkit.models.postprocess import fused_class_probs
from pipkit.registry import register
from pipkit.validation import check_bool, check_range

BOX_CODE_SIZE = 10
"""``(x, y, z, w, l, h, sin, cos, vx, vy)``."""
LOG_SIZE_CLAMP = 6.0
LEGACY_KEYS: tuple[tuple[str, str], ...] = (
    ("query_embedding.", "queries.query_embedding."), ("reference_logits", "queries.reference_logits"),
    ("aux_query_embedding.", "queries.aux_query_embedding."), ("aux_reference_logits", "queries.aux_reference_logits"),
    ("heatmap_head.", "queries.heatmap_head."), ("class_embedding.", "queries.class_embedding."),
)
"""State-dict keys of the head before its queries and velocity became parts: old prefix -> new one (the old
``velocity_map_head.`` maps to wherever the velocity part keeps its ``map_head``)."""


def group_attention_mask(group_sizes: Sequence[int], device: torch.device | None = None) -> torch.Tensor:
    """``(Q, Q)`` bool self-attention mask, Q = sum of ``group_sizes``, True (blocked) wherever query i and
    query j lie in different consecutive groups: each group attends only within itself."""
    group = torch.tensor([g for g, n in enumerate(group_sizes) for _ in range(int(n))], dtype=torch.long,
                         device=device)  # from the host's sizes: repeat_interleave with tensor repeats would sync
    return group[:, None] != group[None, :]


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


def orient_along_velocity(boxes: torch.Tensor, min_speed_mps: float) -> torch.Tensor:
    """``boxes (..., 10)`` (x, y, z, w, l, h, sin, cos, vx, vy) with (sin, cos) negated (yaw + pi) where the
    box moves at ``>= min_speed_mps`` against its heading ((cos, sin) . (vx, vy) < 0); the rest unchanged."""
    sin_cos, velocity = boxes[..., 6:8], boxes[..., 8:10]
    along = sin_cos[..., 1] * velocity[..., 0] + sin_cos[..., 0] * velocity[..., 1]
    flip = (velocity.norm(dim=-1) >= min_speed_mps) & (along < 0)
    sign = 1.0 - 2.0 * flip.to(boxes.dtype).detach()
    return torch.cat([boxes[..., :6], sin_cos * sign[..., None], velocity], dim=-1)


class Decoded(NamedTuple):
    """One pass of the decoder (Q queries: N_A, then the N_aux auxiliary ones where decoded).

    Attributes:
        logits: per layer ``(B, Q, num_classes)``.
        boxes: per layer ``(B, Q, 10)``, before the heading rule.
        queries: ``(B, Q, C)`` the last layer's queries.
        start: the :class:`~pipkit.models.heads.det_queries.QueryStart` the queries began from.
    """

    logits: list[torch.Tensor]
    boxes: list[torch.Tensor]
    queries: torch.Tensor
    start: QueryStart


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
        queries: the ``det_query_init`` config node (``name`` + options) of how the queries start;
            built with ``embed_dims``, ``num_queries`` and ``num_classes``.
        velocity: the ``det_velocity`` config node of where the velocity comes from; built with
            ``embed_dims`` and ``bev_range_m``.
        heading_along_velocity_mps: when set, a box that moves at least this fast against its
            predicted heading is turned by pi (:func:`orient_along_velocity`): for a heading
            learnt up to its sign (``loss.det.heading_symmetric``), the velocity tells front
            from back. ``None``: off.
        activation_checkpointing: run each decoder layer under ``torch.utils.checkpoint`` while
            gradients are on (mmcv's ``with_cp``): only the layers' inputs are kept for the backward,
            which recomputes them; same outputs and gradients (dropout masks replayed).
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
        queries: Mapping[str, Any] | str = "learned",
        velocity: Mapping[str, Any] | str = "none",
        heading_along_velocity_mps: float | None = None,
        activation_checkpointing: bool = False,
    ) -> None:
        super().__init__()
        self.activation_checkpointing = check_bool("activation_checkpointing", activation_checkpointing)
        check_positive(
            embed_dims=embed_dims, num_queries=num_queries, num_layers=num_layers,
            num_heads=num_heads, num_points=num_points, num_classes=num_classes,
        )
        if embed_dims % 4:
            raise ValueError(f"embed_dims must be divisible by 4, got {embed_dims}")
        if heading_along_velocity_mps is not None:
            check_range("heading_along_velocity_mps", heading_along_velocity_mps, 0.0)
        self.embed_dims, self.num_queries, self.num_layers = embed_dims, num_queries, num_layers
        self.num_classes = num_classes
        self.bev_range_m = tuple(float(v) for v in bev_range_m)
        self.heading_along_velocity_mps = heading_along_velocity_mps
        self.queries = registry.build("det_query_init", queries, embed_dims=embed_dims, num_queries=num_queries,
                                      num_classes=num_classes)
        self.velocity = registry.build("det_velocity", velocity, embed_dims=embed_dims, bev_range_m=self.bev_range_m)
        self.needs_history_bev = bool(self.velocity.needs_history_bev)
        self.ref_pos_mlp = mlp(embed_dims, embed_dims, embed_dims, 2)
        self.layers = nn.ModuleList(
            DecoderLayer(embed_dims, num_heads, num_points, 2 * embed_dims, dropout) for _ in range(num_layers)
        )
        self.cls_branches = nn.ModuleList(
            mlp(embed_dims, embed_dims, num_classes, 3, layer_norm=True) for _ in range(num_layers)
        )
        self.reg_branches = nn.ModuleList(mlp(embed_dims, embed_dims, BOX_CODE_SIZE, 3) for _ in range(num_layers))
        self.reset_parameters()
        self._register_load_state_dict_pre_hook(self._rename_legacy_keys)

    @property
    def num_aux_queries(self) -> int:
        """N_aux, the query part's one-to-many auxiliary queries (0: none)."""
        return int(self.queries.num_aux_queries)

    @property
    def aux_repeat(self) -> int:
        """How often the loss repeats the GT for the auxiliary queries."""
        return int(self.queries.aux_repeat)

    @property
    def velocity_shift(self) -> ShiftWindow | None:
        """The velocity part's cost-volume window, for ``det_vel_shift``; None without a cost volume."""
        return self.velocity.shift_window

    def reset_parameters(self) -> None:
        """The query part's own initialization; class biases for a 0.01 prior; zero box bias."""
        self.queries.reset_parameters()
        for branch in self.cls_branches:
            nn.init.constant_(branch[-1].bias, bias_for_prior(0.01))
        for branch in self.reg_branches:
            nn.init.zeros_(branch[-1].bias)

    def check_bev_shape(self, bev_shape: tuple[int, int]) -> None:
        """The query part's check (heatmap queries must fit the grid)."""
        self.queries.check_bev_shape(bev_shape)

    def forward(self, bev: torch.Tensor, history_bev: torch.Tensor | None = None) -> dict[str, torch.Tensor]:
        """Detect agents.

        Args:
            bev: ``(B, C, H_bev, W_bev)``.
            history_bev: ``(B, C, H_bev, W_bev)``, the previous frame's BEV aligned to the current ego
                frame; required where the velocity part reads it (``needs_history_bev``), refused elsewhere.

        Returns:
            dict with ``det_logits (L, B, N_A, num_classes)``, ``det_boxes (L, B, N_A, 10)``
            (x, y, z, w, l, h, sin, cos, vx, vy; metres, m/s, ego frame), ``agent_queries (B, N_A, C)``
            (last layer); with heatmap queries ``det_heatmap (B, num_classes, H, W)`` logits and
            ``det_query_scores`` (``(B, N_A)`` or ``(B, N_A, num_classes)``, no gradient); with a velocity
            map ``det_velocity_map (B, 2, H_bev, W_bev)`` and with a cost volume ``det_velocity_logits (B, K,
            H_bev, W_bev)``; in training mode with auxiliary queries also ``det_logits_aux (L, B, N_aux,
            num_classes)`` and ``det_boxes_aux (L, B, N_aux, 10)``.
        """
        extra: dict[str, torch.Tensor] = {}
        if (history_bev is not None) != self.needs_history_bev:
            raise ValueError("detr: history_bev is " + ("required (the velocity part reads the previous frame)"
                                                        if self.needs_history_bev else
                                                        "only taken by a velocity part that reads it"))
        velocity_map = self.velocity(bev, history_bev)
        if velocity_map.velocity_mps is not None:
            extra["det_velocity_map"] = velocity_map.velocity_mps
        if velocity_map.shift_logits is not None:
            extra["det_velocity_logits"] = velocity_map.shift_logits
        with_aux = self.training and self.num_aux_queries > 0
        decoded = self._decode(bev, velocity_map.velocity_mps if self.velocity.from_map else None, with_aux)
        all_logits, all_boxes, query = decoded.logits, decoded.boxes, decoded.queries
        query_scores = decoded.start.peak_scores
        if with_aux:
            n = self.num_queries
            extra["det_logits_aux"] = torch.stack([logits[:, n:] for logits in all_logits])
            extra["det_boxes_aux"] = torch.stack([self._orient(boxes[:, n:]) for boxes in all_boxes])
            all_logits, all_boxes = [x[:, :n] for x in all_logits], [x[:, :n] for x in all_boxes]
            query = query[:, :n]
            query_scores = query_scores[:, :n] if query_scores is not None else None
        if decoded.start.heatmap is not None:
            extra["det_heatmap"] = decoded.start.heatmap
        if query_scores is not None:
            extra["det_query_scores"] = query_scores
        all_boxes[-1] = self.velocity.refine(all_boxes[-1], history_bev, self._previous_detections)
        return {
            "det_logits": torch.stack(all_logits),
            "det_boxes": torch.stack([self._orient(boxes) for boxes in all_boxes]),
            "agent_queries": query,
            **extra,
        }

    def _decode(self, bev: torch.Tensor, velocity_map: torch.Tensor | None, with_aux: bool = False) -> Decoded:
        """The decoder over the queries the query part starts on ``bev``; each box adds ``velocity_map (B, 2,
        H, W)`` at its centre where given. With ``with_aux`` the query dimension holds the N_A primary queries,
        then the N_aux auxiliary ones."""
        start = self.queries(bev, with_aux)
        groups = [self.num_queries] + ([self.num_aux_queries] if with_aux else [])
        attn_mask = group_attention_mask(groups, bev.device) if with_aux else None
        query, reference = start.content, start.reference_uv
        all_logits, all_boxes = [], []
        for layer, cls_branch, reg_branch in zip(self.layers, self.cls_branches, self.reg_branches, strict=True):
            query_pos = start.pos_embed + self.ref_pos_mlp(sine_embedding(reference, self.embed_dims // 2))
            query = run_layer(layer, self.activation_checkpointing, query, query_pos, reference, bev,
                              attn_mask=attn_mask)
            boxes, centre_uv = decode_boxes(reg_branch(query), reference, self.bev_range_m)
            if velocity_map is not None:
                boxes = torch.cat([boxes[..., :8], boxes[..., 8:10] + sample_bev(velocity_map, centre_uv)], dim=-1)
            all_logits.append(cls_branch(query))
            all_boxes.append(boxes)
            reference = centre_uv.detach()
        return Decoded(all_logits, all_boxes, query, start)

    def _previous_detections(self, history_bev: torch.Tensor) -> PreviousDetections:
        """The head's last-layer detections in ``history_bev`` (no gradient, no velocity map), scored as the
        post-processing scores them."""
        with torch.no_grad():
            decoded = self._decode(history_bev, None)
            scores = fused_class_probs(decoded.logits[-1].float().sigmoid(), decoded.start.peak_scores).amax(dim=-1)
        return PreviousDetections(decoded.boxes[-1][..., :2], scores)

    def _orient(self, boxes: torch.Tensor) -> torch.Tensor:
        """``boxes (B, Q, 10)`` turned by pi where they move against their heading (``heading_along_velocity_mps``)."""
        if self.heading_along_velocity_mps is not None:
            boxes = orient_along_velocity(boxes, self.heading_along_velocity_mps)
        return boxes

    def _rename_legacy_keys(self, state_dict: dict[str, torch.Tensor], prefix: str, *args: Any) -> None:
        """Load hook: a state dict saved before the queries and the velocity became parts (keys such as
        ``heatmap_head.0.weight``, ``velocity_map_head.correction.0.weight``) loads under the new keys."""
        velocity_map = next((f"velocity.{name}." for name, _ in self.velocity.named_modules()
                             if name.split(".")[-1] == "map_head"), None)
        renames = [*LEGACY_KEYS, *([("velocity_map_head.", velocity_map)] if velocity_map else [])]
        for key in [k for k in state_dict if k.startswith(prefix)]:
            rest = key[len(prefix):]
            for old, new in renames:
                if rest.startswith(old) and not rest.startswith(new):
                    state_dict[prefix + new + rest[len(old):]] = state_dict.pop(key)
                    break


__all__ = [
    "BOX_CODE_SIZE", "PEAK_MODES", "DETRDetHead", "Decoded", "cell_uv", "decode_boxes", "group_attention_mask",
    "heatmap_peaks", "max_peaks", "orient_along_velocity",
]
