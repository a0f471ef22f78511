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

Query initialization (``query_init``):

- ``"learned"`` (BEVFormer / ViP3D): N_A learned content vectors and learned reference points.
- ``"heatmap"`` (TransFusion / CenterPoint-style): a small convolutional head predicts a dense
  BEV class heatmap ``det_heatmap (B, num_classes, H_bev, W_bev)`` (logits, trained with a
  Gaussian focal loss, :func:`pipkit.losses.det_map.center_heatmap_targets`); its N_A highest
  local maxima (3×3 max-pool NMS, per class unless ``peak_mode`` says otherwise, see
  :func:`heatmap_peaks`) give the reference points (the cell centres), and each query's
  content is the BEV feature at its cell plus an embedding of the peak's class. Selection is not differentiable (the indices are detached); the heatmap learns
  from its own loss. The peak's heatmap probability is returned as ``det_query_scores`` and
  fused into the final scores by :func:`pipkit.models.postprocess.postprocess` (TransFusion
  multiplies the two; pipkit takes their geometric mean, which keeps a probability's scale). Queries start on likely objects, so the decoder only has to refine, which
  is what makes detection learn in minutes on a CPU.

**One-to-many auxiliary queries** (H-DETR's hybrid matching; ``num_aux_queries`` > 0). In training
mode the head also decodes ``num_aux_queries`` extra queries through the same layers and branches,
as a separate group: the self-attention mask is block-diagonal, so no information flows between
the primary and the auxiliary queries, and the primary outputs are those of the head without them
(up to float rounding). Heatmap-initialized auxiliary queries start on the top peaks of the same
heatmap picked with ``aux_peak_mode`` (default ``"per_class"``, which gives an object several
queries); learned ones have their own embeddings and reference points. Their predictions are
returned as ``det_logits_aux (L, B, N_aux, num_classes)`` and ``det_boxes_aux (L, B, N_aux, 10)``;
:class:`~pipkit.losses.det_map.DetLoss` matches them to each sample's GT repeated ``aux_repeat``
times, so up to that many of them learn every object, and the class branch sees that many more
positives per step. In eval mode only the primary queries are decoded; the motion interactor and
the post-processing only ever see those.
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import torch
import torch.nn.functional as F
from torch import nn

from pipkit.bases import DetHead
from pipkit.models.bev.grid import sample_bev
from pipkit.models.heads.common import (
    DecoderLayer,
    bias_for_prior,
    check_positive,
    inverse_sigmoid,
    mlp,
    normalized_to_metres,
    sine_embedding,
)
from pipkit.models.heads.velocity import CostVolumeVelocity, dilated_conv_head
from pipkit.models.ops.correlation import correlation_shifts, local_correlation
from pipkit.models.postprocess import fused_class_probs
from pipkit.registry import register

BOX_CODE_SIZE = 10
"""``(x, y, z, w, l, h, sin, cos, vx, vy)``."""
LOG_SIZE_CLAMP = 6.0
QUERY_INITS: tuple[str, ...] = ("learned", "heatmap")
PEAK_MODES: tuple[str, ...] = ("per_class", "per_cell", "class_agnostic")
PEAK_SCORES: tuple[str, ...] = ("peak_class", "every_class")
HEATMAP_UPSAMPLE_MODES: tuple[str, ...] = ("bev", "subpixel")


def max_peaks(num_classes: int, bev_shape: Sequence[int], mode: str) -> int:
    """How many peaks :func:`heatmap_peaks` can pick in ``mode`` from a ``num_classes`` x H x W heatmap:
    one per cell and class (``"per_class"``) or one per cell (the others)."""
    if mode not in PEAK_MODES:
        raise ValueError(f"peak mode must be one of {', '.join(PEAK_MODES)}, got {mode!r}")
    cells = int(bev_shape[0]) * int(bev_shape[1])
    return cells * num_classes if mode == "per_class" else cells


def heatmap_peaks(
    heatmap_logits: torch.Tensor, k: int, kernel: int = 3, mode: str = "per_class"
) -> tuple[torch.Tensor, torch.Tensor]:
    """The k highest local maxima of a class heatmap, over all classes.

    Args:
        heatmap_logits: ``(B, C, H, W)``.
        k: peaks per sample (at most ``C * H * W``, or ``H * W`` for the modes that keep one per cell).
        kernel: max-pool NMS window (odd); 1 disables NMS.
        mode: ``"per_class"`` (TransFusion): each class's heatmap is NMS-ed on its own, so one
            cell can give a query per class; ``"per_cell"``: the same, then each cell keeps only
            its best surviving class, so no two queries share a cell; ``"class_agnostic"``
            (CenterPoint's one heatmap): the NMS runs on the max over classes, so no two queries
            lie within ``kernel // 2`` cells of each other.

    Returns:
        ``(cell_index (B, k) long, row-major over H*W; class_index (B, k) long)``, by
        descending score; no gradient.
    """
    b, c, h, w = heatmap_logits.shape
    limit = max_peaks(c, (h, w), mode)
    if k > limit:
        raise ValueError(f"cannot pick {k} peaks from a heatmap of {c}x{h}x{w} cells with peak mode {mode!r}")
    heat = heatmap_logits.detach().sigmoid()
    if mode == "class_agnostic":
        heat, classes = heat.max(dim=1, keepdim=True)  # (B, 1, H, W)
    if kernel > 1:
        pooled = F.max_pool2d(heat, kernel, stride=1, padding=kernel // 2)
        heat = heat * (heat == pooled)
    if mode == "per_cell":
        heat, classes = heat.max(dim=1, keepdim=True)  # the best class surviving its own NMS
    if mode == "per_class":
        top = heat.flatten(1).topk(k, dim=1).indices  # (B, k) over C*H*W
        return top % (h * w), top // (h * w)
    top = heat.flatten(1).topk(k, dim=1).indices  # (B, k) over H*W
    return top, classes.flatten(1).gather(1, top)


def group_attention_mask(group_sizes: Sequence[int], device: torch.device | None = None) -> torch.Tensor:
    """``(Q, Q)`` bool self-attention mask, Q = sum of ``group_sizes``, True (blocked) wherever query i and
    query j lie in different consecutive groups: each group attends only within itself."""
    group = torch.repeat_interleave(torch.arange(len(group_sizes), device=device),
                                    torch.tensor(list(group_sizes), device=device))
    return group[:, None] != group[None, :]


def cell_uv(cell_index: torch.Tensor, bev_shape: Sequence[int]) -> torch.Tensor:
    """Row-major cell index ``(...)`` -> normalized (u along ego x = rows, v along ego y = cols) of
    the cell centre ``(..., 2)`` (the reference-point convention of this head)."""
    h, w = int(bev_shape[0]), int(bev_shape[1])
    row, col = cell_index // w, cell_index % w
    return torch.stack([(row.float() + 0.5) / h, (col.float() + 0.5) / w], dim=-1)


def decode_boxes(
    reg: torch.Tensor, reference_uv: torch.Tensor, bev_range_m: Sequence[float], velocity_scale_mps: float = 1.0
) -> tuple[torch.Tensor, torch.Tensor]:
    """Raw regression -> decoded boxes.

    Args:
        reg: ``(..., 10)`` (dx, dy, z, log w, log l, log h, sin, cos, vx, vy); dx, dy are
            offsets in logit space of the normalized reference.
        reference_uv: ``(..., 2)`` normalized reference points (ego order).
        bev_range_m: (x_min, x_max, y_min, y_max).
        velocity_scale_mps: the decoded velocity is ``reg[..., 8:10] * velocity_scale_mps``.

    Returns:
        ``(boxes (..., 10) (x, y, z, w, l, h, sin, cos, vx, vy), centre_uv (..., 2))``, the
        second normalized, for the next layer's reference points.
    """
    centre_uv = (reg[..., :2] + inverse_sigmoid(reference_uv)).sigmoid()
    xy = normalized_to_metres(centre_uv, bev_range_m)
    sizes = reg[..., 3:6].clamp(-LOG_SIZE_CLAMP, LOG_SIZE_CLAMP).exp()
    velocity = reg[..., 8:10] * velocity_scale_mps if velocity_scale_mps != 1.0 else reg[..., 8:10]
    boxes = torch.cat([xy, reg[..., 2:3], sizes, reg[..., 6:8], velocity], dim=-1)
    return boxes, centre_uv


def orient_along_velocity(boxes: torch.Tensor, min_speed_mps: float) -> torch.Tensor:
    """``boxes (..., 10)`` (x, y, z, w, l, h, sin, cos, vx, vy) with (sin, cos) negated (yaw + pi) where the
    box moves at ``>= min_speed_mps`` against its heading ((cos, sin) . (vx, vy) < 0); the rest unchanged."""
    sin_cos, velocity = boxes[..., 6:8], boxes[..., 8:10]
    along = sin_cos[..., 1] * velocity[..., 0] + sin_cos[..., 0] * velocity[..., 1]
    flip = (velocity.norm(dim=-1) >= min_speed_mps) & (along < 0)
    sign = 1.0 - 2.0 * flip.to(boxes.dtype).detach()
    return torch.cat([boxes[..., :6], sin_cos * sign[..., None], velocity], dim=-1)


def heading_from_velocity(boxes: torch.Tensor, min_speed_mps: float) -> torch.Tensor:
    """``boxes (..., 10)`` (x, y, z, w, l, h, sin, cos, vx, vy) whose (sin, cos) becomes the unit vector of
    the velocity, ``(vy, vx) / |v|``, where the box moves at ``>= min_speed_mps``; the rest unchanged. A
    road user that moves faster than it can slide sideways drives along its heading."""
    sin_cos, velocity = boxes[..., 6:8], boxes[..., 8:10]
    speed = velocity.norm(dim=-1, keepdim=True)
    along = velocity.flip(-1) / speed.clamp_min(1e-6)  # (vy, vx) / |v| = (sin, cos) of the velocity's yaw
    moving = speed >= min_speed_mps
    return torch.cat([boxes[..., :6], torch.where(moving, along.to(sin_cos.dtype), sin_cos), velocity], dim=-1)


def velocity_from_track(
    boxes: torch.Tensor,
    previous_xy: torch.Tensor,
    previous_scores: torch.Tensor,
    interval_s: float,
    gate_m: float,
    min_score: float,
    min_speed_mps: float,
) -> torch.Tensor:
    """Each box's velocity from the displacement to its detection in the previous frame.

    A box at ``xy`` with velocity ``v`` was near ``xy - v * interval_s`` a frame earlier; its
    track is the previous-frame detection scored ``>= min_score`` nearest that point, if it lies
    within ``gate_m``. Where the tracked velocity ``(xy - previous) / interval_s`` is at least
    ``min_speed_mps`` it replaces ``v`` (below that, detection noise of ~1 m outweighs the
    displacement, and the box keeps ``v``). No gradient flows through the tracked velocity.

    Args:
        boxes: ``(B, Q, 10)`` (x, y, z, w, l, h, sin, cos, vx, vy), ego frame (m, m/s).
        previous_xy: ``(B, P, 2)`` previous-frame detection centres in the current ego frame (m).
        previous_scores: ``(B, P)`` their scores in [0, 1].

    Returns:
        ``(B, Q, 10)``, only the velocity columns changed.
    """
    xy, velocity = boxes[..., :2].detach().float(), boxes[..., 8:10]
    if previous_xy.shape[1] == 0:
        return boxes
    expected = xy - velocity.detach().float() * interval_s  # (B, Q, 2)
    dist = torch.cdist(expected, previous_xy.detach().float())  # (B, Q, P)
    dist = dist.masked_fill(~(previous_scores >= min_score)[:, None, :], float("inf"))
    nearest, index = dist.min(dim=-1)  # (B, Q)
    matched = previous_xy.detach().float().gather(1, index[..., None].expand(-1, -1, 2))
    tracked = (xy - matched) / interval_s
    use = (nearest <= gate_m) & (tracked.norm(dim=-1) >= min_speed_mps)
    return torch.cat([boxes[..., :8], torch.where(use[..., None], tracked.to(velocity.dtype), velocity)], dim=-1)


def _check_query_options(
    *, query_init: str, nms_kernel: int, peak_mode: str, peak_score: str, num_aux_queries: int, aux_repeat: int,
    aux_peak_mode: str, class_from_heatmap: bool, heatmap_upsample: int = 1, heatmap_upsample_mode: str = "bev",
) -> None:
    """The query-selection options of :class:`DETRDetHead`; a bad one is a ``ValueError`` naming it."""
    for name, value, choices in (("query_init", query_init, QUERY_INITS), ("peak_mode", peak_mode, PEAK_MODES),
                                 ("peak_score", peak_score, PEAK_SCORES), ("aux_peak_mode", aux_peak_mode, PEAK_MODES),
                                 ("heatmap_upsample_mode", heatmap_upsample_mode, HEATMAP_UPSAMPLE_MODES)):
        if value not in choices:
            raise ValueError(f"{name} must be one of {', '.join(choices)}, got {value!r}")
    if nms_kernel < 1 or nms_kernel % 2 == 0:
        raise ValueError(f"nms_kernel must be a positive odd integer, got {nms_kernel}")
    for name, value, least in (("num_aux_queries", num_aux_queries, 0), ("aux_repeat", aux_repeat, 1),
                               ("heatmap_upsample", heatmap_upsample, 1)):
        if isinstance(value, bool) or not isinstance(value, int) or value < least:
            raise ValueError(f"{name} must be an integer >= {least}, got {value!r}")
    if class_from_heatmap and query_init != "heatmap":
        raise ValueError("class_from_heatmap needs query_init='heatmap' (the class logits start from its peaks)")


def _check_velocity_options(
    *, query_init: str, dense_velocity: bool, velocity_history: bool, velocity_from_map: bool,
    velocity_correlation_radius: int, heading_along_velocity_mps: float | None, heading_from_velocity_mps: float | None,
) -> None:
    """The velocity and heading options of :class:`DETRDetHead`; a bad one is a ``ValueError`` naming it."""
    if dense_velocity and query_init != "heatmap":
        raise ValueError("dense_velocity needs query_init='heatmap' (it is trained at the heatmap's GT centres)")
    for name, on in (("velocity_history", velocity_history), ("velocity_from_map", velocity_from_map)):
        if on and not dense_velocity:
            raise ValueError(f"{name} needs dense_velocity=true")
    if heading_along_velocity_mps is not None and not heading_along_velocity_mps >= 0:
        raise ValueError(f"heading_along_velocity_mps must be >= 0 or null, got {heading_along_velocity_mps}")
    if heading_from_velocity_mps is not None and not heading_from_velocity_mps > 0:
        raise ValueError(f"heading_from_velocity_mps must be > 0 or null, got {heading_from_velocity_mps}")
    if velocity_correlation_radius < 0 or (velocity_correlation_radius and not velocity_history):
        raise ValueError(
            "velocity_correlation_radius must be >= 0 and needs velocity_history=true, got "
            f"{velocity_correlation_radius} with velocity_history={velocity_history}"
        )


def _check_track_options(
    track_velocity: bool, velocity_history: bool, gate_m: float, min_score: float, min_speed_mps: float
) -> None:
    """The track options of :class:`DETRDetHead`; bad ones are one ``ValueError`` naming them."""
    if track_velocity and not velocity_history:
        raise ValueError("track_velocity needs velocity_history=true (the previous frame's BEV)")
    bad = {k: v for k, v in (("track_gate_m", gate_m), ("track_min_speed_mps", min_speed_mps)) if not v > 0}
    if not 0.0 <= min_score <= 1.0:
        bad["track_min_score"] = min_score
    if bad:
        raise ValueError("expected track_gate_m > 0, track_min_speed_mps > 0, 0 <= track_min_score <= 1, got "
                         + ", ".join(f"{k}={v}" for k, v in bad.items()))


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
        query_init: ``"learned"`` or ``"heatmap"`` (see the module docstring).
        nms_kernel: max-pool window of the heatmap peak selection.
        heatmap_upsample: u >= 1: the heatmap (and the queries' start cells and content) lives on the BEV
            upsampled u times (bilinear), so that with 2 m BEV cells and u = 2 two objects 2-3 m apart
            fall in cells that the NMS window does not merge; the targets follow the finer grid.
        heatmap_upsample_mode: how the finer heatmap is made when u > 1. ``"bev"``: the heatmap conv
            runs on the BEV interpolated u times (its 3x3 conv on u**2 times the cells), and the
            queries' content is the interpolated BEV at their cells. ``"subpixel"`` (ESPCN's
            sub-pixel convolution): the conv runs on the BEV's own cells and its last 1x1 layer gives
            u**2 logits per class and cell, rearranged (``pixel_shuffle``) into the u x u finer cells;
            the content is the BEV read bilinearly at the finer cell's centre, the same values as the
            interpolated BEV's (:func:`~pipkit.models.bev.grid.sample_bev`). Unlike interpolated
            logits, whose local maxima can only sit at coarse cells, each finer cell has its own
            logit, so two objects in neighbouring coarse cells keep two peaks. On the demo it costs the
            head what u = 1 does, but neighbouring fine cells of one object peak together and split its
            score: det mAP 0.064 against 0.112 after 1,200 steps (docs/experiments.md, "Depth from the
            LIDAR_TOP points for LSS").
        peak_mode: how the peaks are NMS-ed: ``"per_class"``, ``"per_cell"`` or
            ``"class_agnostic"`` (:func:`heatmap_peaks`).
        peak_score: what ``det_query_scores`` holds for the post-processing to fuse with the class
            probabilities: ``"peak_class"``, the heatmap probability of the peak's own class ``(B, N_A)``
            (every class is scaled by it), or ``"every_class"``, the heatmap probability of every class
            at the query's cell ``(B, N_A, num_classes)``, so that each class is scored by both
            classifiers, the decoder's and the heatmap's.
        class_from_heatmap: with ``query_init="heatmap"``, every layer's class logits are the
            heatmap's logits at the query's peak cell (all classes, no gradient) plus the class
            branch's output, whose last bias starts at 0: a query starts with the heatmap's
            probability, trained densely by ``det_heatmap``, and the branch learns the correction.
            The score is then the class probability alone (no ``det_query_scores``, so no geometric
            mean with the peak in :func:`~pipkit.models.postprocess.postprocess`).
        velocity_scale_mps: the velocity outputs are in units of this many m/s (1.0:
            BEVFormer's raw m/s). Under Adam an output moves about ``lr`` per step whatever the
            loss scale, so a larger unit reaches 5-15 m/s in fewer steps. On the demo it did not
            make velocity learn on its own (docs/experiments.md, "Velocity and trajectories").
        dense_velocity: with ``query_init="heatmap"``, a CenterPoint-style conv head also
            predicts a BEV velocity map ``det_velocity_map (B, 2, H_bev, W_bev)`` (m/s), trained
            at the GT centres (loss term ``det_vel_map``).
        velocity_history: the dense velocity head also sees the encoder's previous-frame BEV
            aligned to the current ego frame (BEVDet4D-style: concat -> 3x3 convs with
            dilations 1, 2, 4, so it reaches +-7 cells), so a cell can compare where things are
            with where they were; the head then ``needs_history_bev``. Needs ``dense_velocity``.
        velocity_from_map: each box's velocity is the dense velocity map at the box centre
            (bilinear) plus the query's own velocity output (CenterPoint reads velocity from the
            dense head at the peak). Needs ``dense_velocity``.
        velocity_correlation_radius: r > 0 also feeds the velocity head the cosine similarity
            of each current cell with the aligned previous BEV's cells within r cells
            (:func:`~pipkit.models.ops.local_correlation`, (2r + 1)**2 channels): an object's
            displacement between the frames, hence its velocity, shows as which channel peaks.
            With 2 m cells and 0.5 s between frames, r = 3 covers 12 m/s. 0: off. Needs
            ``velocity_history``.
        velocity_cost_volume: the velocity map is the softmax-expected shift of that cost
            volume in m/s (:class:`~pipkit.models.heads.velocity.CostVolumeVelocity`) instead of
            a conv regression; needs ``velocity_correlation_radius`` >= 1. ``velocity_scale_mps``
            does not apply to it.
        velocity_correction: what that cost volume's learnt correction may change: ``"full"``
            (one logit per shift) or ``"gate"`` (a zero-shift boost and a sharpness per cell; it
            cannot move the cosines' peak), see :class:`~pipkit.models.heads.velocity.CostVolumeVelocity`.
        velocity_readout: how the map's velocity is read from the shift logits: ``"expectation"``
            (the whole window) or ``"peak"`` (0 where standing is likelier than not, else the
            expectation near the most likely moving shift), see ``CostVolumeVelocity``.
        frame_interval_s: seconds between the previous and the current frame, for
            ``velocity_cost_volume`` (nuScenes key frames: 0.5 times ``data.history_stride``).
        heading_along_velocity_mps: when set, a box that moves at least this fast against its
            predicted heading is turned by pi (:func:`orient_along_velocity`): for a heading
            learnt up to its sign (``loss.det.heading_symmetric``), the velocity tells front
            from back. ``None``: off.
        track_velocity: the last layer's boxes take their velocity from a track
            (:func:`velocity_from_track`): the head also detects in the previous frame's aligned BEV
            (no gradient) and each box is paired with the detection nearest where its velocity
            puts it a frame earlier. Unbiased where the dense velocity shrinks towards 0, and as
            exact as the two centres. Needs ``velocity_history``.
        track_gate_m, track_min_score, track_min_speed_mps: the pairing's radius, the least
            score of a previous detection, and the least tracked speed that replaces the
            velocity (:func:`velocity_from_track`).
        heading_from_velocity_mps: when set, in eval mode (inference, validation) a box that
            moves at least this fast takes its heading from its velocity
            (:func:`heading_from_velocity`); training still scores the head's own heading.
            ``None``: off.
        num_aux_queries: N_aux one-to-many auxiliary queries, decoded in training mode only (see
            the module docstring); 0: off.
        aux_repeat: how often the loss repeats each sample's GT for them (H-DETR: k = 6).
        aux_peak_mode: the ``peak_mode`` that picks heatmap-initialized auxiliary queries.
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
        query_init: str = "learned",
        nms_kernel: int = 3,
        heatmap_upsample: int = 1,
        heatmap_upsample_mode: str = "bev",
        peak_mode: str = "per_class",
        class_from_heatmap: bool = False,
        peak_score: str = "peak_class",
        velocity_scale_mps: float = 1.0,
        dense_velocity: bool = False,
        velocity_history: bool = False,
        velocity_from_map: bool = False,
        heading_along_velocity_mps: float | None = None,
        velocity_correlation_radius: int = 0,
        velocity_cost_volume: bool = False,
        velocity_correction: str = "full",
        velocity_readout: str = "expectation",
        frame_interval_s: float = 0.5,
        heading_from_velocity_mps: float | None = None,
        track_velocity: bool = False,
        track_gate_m: float = 4.0,
        track_min_score: float = 0.3,
        track_min_speed_mps: float = 3.0,
        num_aux_queries: int = 0,
        aux_repeat: int = 6,
        aux_peak_mode: str = "per_class",
    ) -> None:
        super().__init__()
        _check_query_options(query_init=query_init, nms_kernel=nms_kernel, peak_mode=peak_mode, peak_score=peak_score,
                             num_aux_queries=num_aux_queries, aux_repeat=aux_repeat, aux_peak_mode=aux_peak_mode,
                             class_from_heatmap=class_from_heatmap, heatmap_upsample=heatmap_upsample,
                             heatmap_upsample_mode=heatmap_upsample_mode)
        _check_velocity_options(
            query_init=query_init, dense_velocity=dense_velocity, velocity_history=velocity_history,
            velocity_from_map=velocity_from_map, velocity_correlation_radius=velocity_correlation_radius,
            heading_along_velocity_mps=heading_along_velocity_mps, heading_from_velocity_mps=heading_from_velocity_mps,
        )
        _check_track_options(track_velocity, velocity_history, track_gate_m, track_min_score, track_min_speed_mps)
        self.heatmap_upsample = heatmap_upsample
        self.subpixel = heatmap_upsample > 1 and heatmap_upsample_mode == "subpixel"
        self.peak_mode, self.peak_score = peak_mode, peak_score
        self.num_aux_queries, self.aux_repeat, self.aux_peak_mode = num_aux_queries, aux_repeat, aux_peak_mode
        self.class_from_heatmap = bool(class_from_heatmap)
        check_positive(
            embed_dims=embed_dims, num_queries=num_queries, num_layers=num_layers,
            num_heads=num_heads, num_points=num_points, num_classes=num_classes,
        )
        if embed_dims % 4:
            raise ValueError(f"embed_dims must be divisible by 4, got {embed_dims}")
        self.embed_dims, self.num_queries, self.num_layers = embed_dims, num_queries, num_layers
        self.num_classes = num_classes
        self.bev_range_m = tuple(float(v) for v in bev_range_m)
        self.query_init, self.nms_kernel = query_init, nms_kernel
        if not velocity_scale_mps > 0:
            raise ValueError(f"velocity_scale_mps must be positive, got {velocity_scale_mps}")
        self.velocity_scale_mps = float(velocity_scale_mps)
        self._build_query_init(num_aux_queries)
        self.needs_history_bev = bool(velocity_history)
        self.velocity_from_map = bool(velocity_from_map)
        self.heading_along_velocity_mps = heading_along_velocity_mps
        self.heading_from_velocity_mps = heading_from_velocity_mps
        self.track_velocity = bool(track_velocity)
        self.track = {"gate_m": float(track_gate_m), "min_score": float(track_min_score),
                      "min_speed_mps": float(track_min_speed_mps)}
        self.frame_interval_s = float(frame_interval_s)
        self.velocity_correlation_radius = int(velocity_correlation_radius)
        self.velocity_cost_volume = bool(velocity_cost_volume)
        self.velocity_map_head = self._velocity_map_head(
            dense_velocity, velocity_correction=velocity_correction, velocity_readout=velocity_readout
        )
        self.ref_pos_mlp = mlp(embed_dims, embed_dims, embed_dims, 2)
        self.layers = nn.ModuleList(
            DecoderLayer(embed_dims, num_heads, num_points, 2 * embed_dims, dropout) for _ in range(num_layers)
        )
        self.cls_branches = nn.ModuleList(
            mlp(embed_dims, embed_dims, num_classes, 3, layer_norm=True) for _ in range(num_layers)
        )
        self.reg_branches = nn.ModuleList(mlp(embed_dims, embed_dims, BOX_CODE_SIZE, 3) for _ in range(num_layers))
        self.reset_parameters()

    def _build_query_init(self, num_aux_queries: int) -> None:
        """The modules that start the queries: learned embeddings and reference points, or the heatmap."""
        embed_dims, num_classes, u = self.embed_dims, self.num_classes, self.heatmap_upsample
        if self.query_init == "learned":
            self.query_embedding = nn.Embedding(self.num_queries, 2 * embed_dims)  # (positional, content)
            self.reference_logits = nn.Parameter(torch.empty(self.num_queries, 2))
            if num_aux_queries:
                self.aux_query_embedding = nn.Embedding(num_aux_queries, 2 * embed_dims)
                self.aux_reference_logits = nn.Parameter(torch.empty(num_aux_queries, 2))
            return
        self.heatmap_head = nn.Sequential(
            nn.Conv2d(embed_dims, embed_dims, 3, padding=1),
            nn.GroupNorm(math.gcd(32, embed_dims), embed_dims),
            nn.ReLU(inplace=True),
            nn.Conv2d(embed_dims, num_classes * (u ** 2 if self.subpixel else 1), 1),
            *([nn.PixelShuffle(u)] if self.subpixel else []),
        )
        self.class_embedding = nn.Embedding(num_classes, embed_dims)

    def _velocity_map_head(self, dense_velocity: bool, *, velocity_correction: str,
                           velocity_readout: str) -> nn.Module | None:
        """The dense velocity head the options ask for (cost volume, conv over two BEVs, or over one), or None."""
        embed_dims, radius = self.embed_dims, self.velocity_correlation_radius
        if self.velocity_cost_volume:
            return CostVolumeVelocity(embed_dims, radius, self.frame_interval_s, self.bev_range_m,
                                      correction=velocity_correction, readout=velocity_readout)
        if self.needs_history_bev:
            num_shifts = len(correlation_shifts(radius)) if radius else 0
            return dilated_conv_head(2 * embed_dims + num_shifts, embed_dims, 3, 2)
        return dilated_conv_head(embed_dims, embed_dims, 1, 2) if dense_velocity else None

    def reset_parameters(self) -> None:
        """Reference points uniform over the BEV; class biases for a 0.01 prior; zero box bias."""
        if self.query_init == "learned":
            with torch.no_grad():
                self.reference_logits.copy_(inverse_sigmoid(torch.rand(self.num_queries, 2)))
                if self.num_aux_queries:
                    self.aux_reference_logits.copy_(inverse_sigmoid(torch.rand(self.num_aux_queries, 2)))
        else:
            nn.init.constant_(self.heatmap_logits_conv.bias, bias_for_prior(0.01))
        for branch in self.cls_branches:  # a residual on the heatmap's logits starts at 0
            nn.init.constant_(branch[-1].bias, 0.0 if self.class_from_heatmap else bias_for_prior(0.01))
        for branch in self.reg_branches:
            nn.init.zeros_(branch[-1].bias)

    def forward(self, bev: torch.Tensor, history_bev: torch.Tensor | None = None) -> dict[str, torch.Tensor]:
        """Detect agents.

        Args:
            bev: ``(B, C, H_bev, W_bev)``.
            history_bev: ``(B, C, H_bev, W_bev)``, the previous frame's BEV aligned to the
                current ego frame; required with ``velocity_history``, refused without.

        Returns:
            dict with ``det_logits (L, B, N_A, num_classes)``, ``det_boxes (L, B, N_A, 10)``
            (x, y, z, w, l, h, sin, cos, vx, vy; metres, m/s, ego frame),
            ``agent_queries (B, N_A, C)`` (last layer) and, with ``query_init="heatmap"``,
            ``det_heatmap (B, num_classes, u * H_bev, u * W_bev)`` logits (u = ``heatmap_upsample``) and, without ``class_from_heatmap``,
            ``det_query_scores (B, N_A)`` (each query's peak probability, or ``(B, N_A, num_classes)``
            with ``peak_score="every_class"``; no gradient); in training
            mode with ``num_aux_queries`` > 0 also ``det_logits_aux (L, B, N_aux, num_classes)`` and
            ``det_boxes_aux (L, B, N_aux, 10)``.
        """
        extra: dict[str, torch.Tensor] = {}
        if (history_bev is not None) != self.needs_history_bev:
            raise ValueError("detr: history_bev is " + ("required (velocity_history=true)" if self.needs_history_bev
                                                        else "only taken with velocity_history=true"))
        if self.velocity_cost_volume:
            extra["det_velocity_map"], extra["det_velocity_logits"] = self.velocity_map_head(bev, history_bev)
        elif self.velocity_map_head is not None:
            vel_in = bev if history_bev is None else torch.cat([bev, history_bev], dim=1)
            if self.velocity_correlation_radius:
                corr = local_correlation(bev, history_bev, self.velocity_correlation_radius)
                vel_in = torch.cat([vel_in, corr.to(vel_in.dtype)], dim=1)
            extra["det_velocity_map"] = self.velocity_map_head(vel_in) * self.velocity_scale_mps
        velocity_map = extra["det_velocity_map"] if self.velocity_from_map else None
        with_aux = self.training and self.num_aux_queries > 0
        all_logits, all_boxes, query, query_scores, heatmap = self._decode(bev, velocity_map, with_aux)
        if with_aux:
            n = self.num_queries
            extra["det_logits_aux"] = torch.stack([logits[:, n:] for logits in all_logits])
            extra["det_boxes_aux"] = torch.stack([self._orient(boxes[:, n:]) for boxes in all_boxes])
            all_logits, all_boxes = [x[:, :n] for x in all_logits], [x[:, :n] for x in all_boxes]
            query = query[:, :n]
            query_scores = query_scores[:, :n] if query_scores is not None else None
        if heatmap is not None:
            extra["det_heatmap"] = heatmap
        if query_scores is not None:
            extra["det_query_scores"] = query_scores
        if self.track_velocity:
            all_boxes[-1] = self._tracked(all_boxes[-1], history_bev)
        return {
            "det_logits": torch.stack(all_logits),
            "det_boxes": torch.stack([self._orient(boxes) for boxes in all_boxes]),
            "agent_queries": query,
            **extra,
        }

    def _decode(self, bev: torch.Tensor, velocity_map: torch.Tensor | None, with_aux: bool = False) -> tuple:
        """(per-layer logits, per-layer boxes before :meth:`_orient`, last queries, peak scores or None
        (also None with ``class_from_heatmap``, whose logits hold the heatmap), heatmap or None). With
        ``with_aux`` the query dimension holds the N_A primary queries, then the N_aux auxiliary ones."""
        heatmap = query_scores = None
        prior_logits: torch.Tensor | float = 0.0
        groups = [self.num_queries] + ([self.num_aux_queries] if with_aux else [])
        if self.query_init == "heatmap":
            pos_embed, query, reference, heatmap, query_scores, peak_logits = self._heatmap_queries(bev, with_aux)
            if self.class_from_heatmap:
                prior_logits, query_scores = peak_logits, None
        else:
            pos_embed, query, reference = self._learned_queries(bev.shape[0], with_aux)
        attn_mask = group_attention_mask(groups, bev.device) if with_aux else None
        all_logits, all_boxes = [], []
        for layer, cls_branch, reg_branch in zip(self.layers, self.cls_branches, self.reg_branches, strict=True):
            query_pos = pos_embed + self.ref_pos_mlp(sine_embedding(reference, self.embed_dims // 2))
            query = layer(query, query_pos, reference, bev, attn_mask=attn_mask)
            boxes, centre_uv = decode_boxes(reg_branch(query), reference, self.bev_range_m, self.velocity_scale_mps)
            if velocity_map is not None:
                boxes = torch.cat([boxes[..., :8], boxes[..., 8:10] + sample_bev(velocity_map, centre_uv)], dim=-1)
            all_logits.append(cls_branch(query) + prior_logits)
            all_boxes.append(boxes)
            reference = centre_uv.detach()
        return all_logits, all_boxes, query, query_scores, heatmap

    def _tracked(self, boxes: torch.Tensor, history_bev: torch.Tensor) -> torch.Tensor:
        """``boxes (B, Q, 10)`` with the velocity of their track in ``history_bev``'s detections."""
        with torch.no_grad():
            logits, previous, _, peak, _ = self._decode(history_bev, None)
            scores = fused_class_probs(logits[-1].float().sigmoid(), peak).amax(dim=-1)  # as postprocess scores them
        return velocity_from_track(boxes, previous[-1][..., :2], scores, self.frame_interval_s, **self.track)

    def _orient(self, boxes: torch.Tensor) -> torch.Tensor:
        """The heading rules on ``boxes (B, Q, 10)`` once their velocity is final: a box moving against
        its heading turns by pi, and (eval mode) a moving box points along its velocity."""
        if self.heading_along_velocity_mps is not None:
            boxes = orient_along_velocity(boxes, self.heading_along_velocity_mps)
        if self.heading_from_velocity_mps is not None and not self.training:
            boxes = heading_from_velocity(boxes, self.heading_from_velocity_mps)
        return boxes

    @property
    def heatmap_logits_conv(self) -> nn.Conv2d:
        """The heatmap head's last 1x1 conv (before the ``pixel_shuffle`` in ``"subpixel"`` mode)."""
        return self.heatmap_head[3]

    def check_bev_shape(self, bev_shape: tuple[int, int]) -> None:
        """Heatmap queries need ``num_queries`` (and ``num_aux_queries``) peaks: at most one per cell and
        class (``per_class``) or one per cell (``per_cell``, ``class_agnostic``)."""
        if self.query_init != "heatmap":
            return
        u = self.heatmap_upsample
        grid = (bev_shape[0] * u, bev_shape[1] * u)
        where = f"{grid[0]}x{grid[1]} BEV" + (f" (a {bev_shape[0]}x{bev_shape[1]} BEV upsampled {u}x)" if u > 1 else "")
        for name, count, mode_name, mode in (("num_queries", self.num_queries, "peak_mode", self.peak_mode),
                                             ("num_aux_queries", self.num_aux_queries, "aux_peak_mode",
                                              self.aux_peak_mode)):
            limit = max_peaks(self.num_classes, grid, mode)
            if count > limit:
                raise ValueError(f"{name}={count} heatmap queries do not fit a {where} with {mode_name}={mode!r} "
                                 f"(at most {limit})")

    def _learned_queries(self, batch: int, with_aux: bool = False) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """(pos_embed, content, reference_uv), each with a leading batch dim; with ``with_aux`` the
        auxiliary queries follow the primary ones."""
        embedding, reference_logits = self.query_embedding.weight, self.reference_logits
        if with_aux:
            embedding = torch.cat([embedding, self.aux_query_embedding.weight])
            reference_logits = torch.cat([reference_logits, self.aux_reference_logits])
        pos_embed, query = embedding.split(self.embed_dims, dim=-1)
        reference = reference_logits.sigmoid()
        return (pos_embed.unsqueeze(0).expand(batch, -1, -1), query.unsqueeze(0).expand(batch, -1, -1),
                reference.unsqueeze(0).expand(batch, -1, -1))

    def _heatmap_queries(self, bev: torch.Tensor, with_aux: bool = False) -> tuple[torch.Tensor, ...]:
        """(pos_embed, content, reference_uv, heatmap logits, peak probabilities ``(B, Q)`` (with
        ``peak_score="every_class"`` every class's at the peak cell, ``(B, Q, num_classes)``), and with
        ``class_from_heatmap`` every class's heatmap logit at each peak cell ``(B, Q, num_classes)``,
        else None; no gradient) from the BEV's heatmap peaks: Q = N_A peaks picked with ``peak_mode``,
        then with ``with_aux`` N_aux more picked with ``aux_peak_mode``. With ``heatmap_upsample`` u > 1
        the heatmap, the cells and their features are those of the BEV upsampled u times (see
        ``heatmap_upsample_mode`` for how)."""
        if self.heatmap_upsample > 1 and not self.subpixel:
            bev = F.interpolate(bev, scale_factor=self.heatmap_upsample, mode="bilinear", align_corners=False)
        heatmap = self.heatmap_head(bev)
        b, c = bev.shape[:2]
        h, w = heatmap.shape[-2:]
        cells, classes = heatmap_peaks(heatmap, self.num_queries, self.nms_kernel, self.peak_mode)
        if with_aux:
            aux_cells, aux_classes = heatmap_peaks(heatmap, self.num_aux_queries, self.nms_kernel, self.aux_peak_mode)
            cells, classes = torch.cat([cells, aux_cells], dim=1), torch.cat([classes, aux_classes], dim=1)
        reference = cell_uv(cells, (h, w)).to(bev.dtype)
        if self.subpixel:  # the coarse BEV read at the finer cells' centres: the interpolated BEV's values
            content = sample_bev(bev, reference)
        else:
            content = bev.flatten(2).transpose(1, 2).gather(1, cells[..., None].expand(-1, -1, c))  # (B, Q, C)
        content = content + self.class_embedding(classes)
        pos_embed = bev.new_zeros(b, cells.shape[1], c)  # position comes from the reference point alone
        index = cells[:, None, :].expand(-1, self.num_classes, -1)
        cell_logits = heatmap.detach().flatten(2).gather(2, index).transpose(1, 2)  # (B, Q, num_classes)
        if self.peak_score == "every_class":
            peak_scores = cell_logits.sigmoid()
        else:
            peak_scores = cell_logits.gather(2, classes[..., None]).squeeze(2).sigmoid()
        peak_logits = cell_logits if self.class_from_heatmap else None
        return pos_embed, content, reference, heatmap, peak_scores, peak_logits


__all__ = [
    "BOX_CODE_SIZE", "HEATMAP_UPSAMPLE_MODES", "PEAK_MODES", "PEAK_SCORES", "QUERY_INITS", "DETRDetHead", "cell_uv", "decode_boxes", "group_attention_mask",
    "heatmap_peaks", "max_peaks",
]
