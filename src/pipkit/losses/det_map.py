"""Set-prediction losses of the detection and map heads, with auxiliary losses for every decoder layer.

Every decoder layer is matched to the GT on its own (Hungarian, :mod:`pipkit.losses.matching`)
and gets the same losses, with the same weights; ``layer_reduction`` (:data:`LAYER_REDUCTIONS`)
says how a term's per-layer values make the returned term: ``"mean"`` averages them (the scale
does not depend on the number of layers L), ``"sum"`` adds them, each layer at weight 1, the last
one included, as BEVFormer, MapTR and VAD do (see :func:`_reduce_layers`): there a term weighs L
times as much against the motion terms, which are the last layer's only.

Every term is normalized by the number of GT objects in the batch (at least 1; under DDP the mean
over ranks, :func:`pipkit.losses.normalize.global_count`); a sample without GT contributes
background classification only, and a batch without any GT gives finite losses (regression terms
are an exact 0 that still carries a graph).
The returned terms are **unweighted**; the multi-task loss applies ``loss.weights``.

With ``bev_range_m`` set and ``gt_in_bev_range`` (the default), GT boxes whose centre lies outside
the BEV range are dropped before the detection matching (BEVFormer's ``ObjectRangeFilter``): the
head's centres cannot leave its grid, so such a box could only be matched to some query near the
edge and teach it a wrong positive. The returned matches index the GT as given.

- ``det_cls``: sigmoid focal loss summed over all queries and classes (matched queries are
  positives of their GT class, the others background) / num GT. With ``cls_target="varifocal"``
  a matched query's target is instead its quality, the share of the nuScenes centre-distance
  thresholds (0.5, 1, 2, 4 m) its box meets (:func:`centre_quality`), and the loss is
  VarifocalNet's: a positive is not down-weighted, so the score of a good box rises sooner, and
  a box 3 m off learns a lower score than one 0.3 m off.
- ``det_reg``: L1 between the matched predictions and GT encoded as (x, y, z, log w, log l,
  log h, sin yaw, cos yaw, vx, vy), each term times ``code_weights`` (BEVFormer's
  ``1, ..., 1, 0.2, 0.2``), summed over terms and matched boxes / num GT. Non-finite GT
  entries (e.g. an unknown velocity) are left out. With ``heading_symmetric`` the (sin, cos)
  pair is scored against the nearer of yaw and yaw + pi (SECOND's sine-error idea: the axis of a
  box is learnt even where its front cannot be told from its back; the head may then orient it
  along its velocity, ``DETRDetHead(heading_along_velocity_mps=...)``).
- ``det_heatmap`` (only for heads that pick queries from a BEV heatmap): CenterNet's Gaussian
  focal loss between the heatmap logits and :func:`pipkit.losses.heatmap.center_heatmap_targets`
  / number of in-range GT centres.
- ``det_vel_map`` (only for heads with a velocity map, ``model.det_head.velocity``): CenterPoint-style dense velocity, L1
  (m/s, summed over vx, vy) at the cell of each in-range GT centre / their number
  (``velocity_map_target="centre"``), or, with ``"gaussian"``, at every cell of each box's
  heatmap Gaussian weighted by it (:func:`pipkit.losses.heatmap.center_velocity_targets`) / the
  sum of the weights, so that a box read a cell or two off its GT centre is trained too.
  ``velocity_map_loss="mse"`` replaces the L1 by half the squared error (summed over vx, vy): the
  L1 learns the median velocity of what looks alike, 0 while most such agents stand; the squared
  error learns the mean, and pushes hardest on the fast agents it is most wrong about.
- ``det_vel_shift`` (only for heads with a cost-volume velocity): cross-entropy of the shift
  logits at each in-range GT centre cell against the GT velocity as a soft shift target
  (:func:`pipkit.models.heads.velocity.shift_targets`) / their number.
- ``map_cls``: sigmoid focal loss over all instances and the 3 classes / num GT elements.
- ``map_reg``: L1 between the matched points and the GT points (resampled to N_P and put in the
  matched, permutation-equivalent order), in coordinates **normalized to [0, 1] by
  map_range_m**, summed over x and y, **averaged over the N_P points** (so the value does not
  depend on N_P; MapTR sums over points), summed over matched elements / num GT.
- ``map_dir`` (only when ``with_dir``): ``1 - cos`` between consecutive point differences of
  the prediction and of the ordered GT, in metres, averaged over the N_P - 1 segments, summed
  over matched elements / num GT (MapTR's direction loss; its weight there is 0.005).

One-to-many auxiliary detection queries (H-DETR's hybrid matching; ``detr`` with ``num_aux_queries``
returns ``det_logits_aux`` / ``det_boxes_aux`` in training): each layer's auxiliary predictions are
matched, with the same :func:`~pipkit.losses.matching.match_detections`, to each sample's in-range
GT **repeated** ``aux_repeat`` times, normalized by the repeated GT count, and added with weight
``aux_weight`` **into** that layer's ``det_cls`` / ``det_reg`` before the layer reduction (no new loss
keys). The matches returned for the motion loss are always the primary queries'.

One-to-many auxiliary map queries (MapTRv2's hybrid matching; heads such as ``maptr_decoupled`` return
``map_logits_aux`` / ``map_pts_aux`` in training): each layer's auxiliary predictions are matched,
with the same :func:`~pipkit.losses.matching.match_map`, to each sample's GT **repeated**
``aux_repeat`` times (so up to ``aux_repeat`` auxiliary queries learn every element), normalized by
the repeated GT count, and added with weight ``aux_weight`` **into** that layer's ``map_cls`` /
``map_reg`` (/ ``map_dir``) before the layer reduction: no new loss keys, so ``loss.weights``
and the logs stay as they are.
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence

import torch
import torch.nn.functional as F
from torch import nn

from pipkit.losses.focal import gaussian_focal_loss, sigmoid_focal_loss, varifocal_loss
from pipkit.losses.heatmap import center_heatmap_targets, center_velocity_targets, centre_cells
from pipkit.losses.matching import (
    DetMatch,
    MapMatch,
    encode_gt_boxes,
    encode_pred_boxes,
    match_detections,
    match_map,
    normalize_pts,
)
from pipkit.losses.normalize import global_count
from pipkit.models.bev.grid import inside_bev_range
from pipkit.models.heads.velocity import shift_targets
from pipkit.validation import check_choice, check_nonnegative_int

VELOCITY_MAP_TARGETS: tuple[str, ...] = ("centre", "gaussian")
VELOCITY_MAP_LOSSES: tuple[str, ...] = ("l1", "mse")
DEFAULT_CODE_WEIGHTS: tuple[float, ...] = (1.0, 1.0, 1.0, 1.0, 1.0, 1.0, 1.0, 1.0, 0.2, 0.2)
CLS_TARGETS = ("onehot", "varifocal")
#: a term's per-decoder-layer values averaged (pipkit's default) or added (BEVFormer, MapTR, VAD)
LAYER_REDUCTIONS: tuple[str, ...] = ("mean", "sum")
#: the nuScenes detection score's centre-distance thresholds (m), the default of ``quality_thresholds_m``
NUSCENES_DIST_THRESHOLDS_M: tuple[float, ...] = (0.5, 1.0, 2.0, 4.0)


def centre_quality(pred_xy_m: torch.Tensor, gt_xy_m: torch.Tensor, thresholds_m: Sequence[float]) -> torch.Tensor:
    """The share of ``thresholds_m`` at which a box would be a true positive of the nuScenes
    matching: ``mean_t [||pred_xy - gt_xy|| < t]``.

    Args:
        pred_xy_m, gt_xy_m: ``(n, 2)`` BEV centres (m) of matched pairs.
        thresholds_m: the centre-distance thresholds (m).

    Returns:
        ``(n,)`` in {0, 1/T, ..., 1}, no gradient.
    """
    dist_m = (pred_xy_m.detach().float() - gt_xy_m.float()).norm(dim=-1)
    t = torch.tensor(list(thresholds_m), dtype=dist_m.dtype, device=dist_m.device)
    return (dist_m[:, None] < t[None, :]).float().mean(dim=1)


def _with_layers(x: torch.Tensor, ndim_per_layer: int) -> torch.Tensor:
    """Add the leading layer dimension L = 1 to a single layer's output."""
    return x.unsqueeze(0) if x.dim() == ndim_per_layer else x


def _one_of(name: str, value: str, choices: Sequence[str]) -> str:
    return check_choice(name, value, choices)


def _positive_numbers(name: str, values: Sequence[float]) -> tuple[float, ...]:
    """``values`` as a non-empty tuple of finite floats > 0, else a one-line error naming ``loss.det.<name>``."""
    try:
        out = tuple(float(v) for v in values)
    except (TypeError, ValueError):
        out = ()
    if not out or not all(math.isfinite(v) and v > 0 for v in out):
        raise ValueError(f"loss.det.{name} must be a non-empty list of distances > 0 (m), got {values!r}")
    return out


def _number(name: str, value: object, least: float, strict: bool) -> float:
    """``value`` as a finite float above ``least`` (or at least ``least``), else a one-line error naming ``loss.det.<name>``."""
    try:
        out = float(value)  # type: ignore[arg-type]
    except (TypeError, ValueError):
        out = float("nan")
    if isinstance(value, bool) or not math.isfinite(out) or out < least or (strict and out == least):
        raise ValueError(f"loss.det.{name} must be a number {'>' if strict else '>='} {least:g}, got {value!r}")
    return out


def _nearer_heading(
    diff: torch.Tensor, pred: torch.Tensor, gt: torch.Tensor, code_weights: torch.Tensor
) -> torch.Tensor:
    """``diff (n, 10)`` with its (sin, cos) columns 6:8 replaced, per box, by those against -(sin, cos) (yaw + pi)
    where that pair's weighted L1 is smaller."""
    flipped = (pred[:, 6:8] + gt[:, 6:8]).abs() * code_weights[6:8]
    use_flipped = (flipped.sum(dim=1, keepdim=True) < diff[:, 6:8].sum(dim=1, keepdim=True))
    return torch.cat([diff[:, :6], torch.where(use_flipped, flipped, diff[:, 6:8]), diff[:, 8:]], dim=1)


def repeat_gt(
    gt: list[torch.Tensor], labels: list[torch.Tensor], repeat: int, device: torch.device
) -> tuple[list[torch.Tensor], list[torch.Tensor], torch.Tensor]:
    """Each sample's GT ``(M_b, ...)`` and labels ``(M_b,)`` repeated ``repeat`` times along M (the
    targets of one-to-many auxiliary queries), and their :func:`global_count`, the normalizer."""
    rep = [g.repeat(repeat, *([1] * (g.dim() - 1))) for g in gt]
    rep_labels = [lab.repeat(repeat) for lab in labels]
    return rep, rep_labels, global_count(sum(int(g.shape[0]) for g in rep), device)


def _reduce_layers(per_layer: list[dict[str, torch.Tensor]], reduction: str) -> dict[str, torch.Tensor]:
    """Each term's per-layer values averaged (``"mean"``) or added (``"sum"``).

    ``"sum"`` is the peers' reduction. Their heads return the last layer's losses as ``loss_cls``,
    ``loss_bbox``, ... and every other layer's as ``d{i}.loss_cls``, ... with the same loss modules
    and weights (hustvl/MapTR@a6872d8, ``projects/mmdet3d_plugin/maptr/dense_heads/maptr_head.py``
    ``MapTRHead.loss``, lines 718-736; hustvl/VAD@1688c4b, ``projects/mmdet3d_plugin/VAD/VAD_head.py``
    ``VADHead.loss``, lines 1609-1619 and 1640-1660, detection and map; BEVFormer's
    ``BEVFormerHead.loss`` alike), and mmdet's ``BaseDetector._parse_losses``
    (``mmdet/models/detectors/base.py``) sums every entry whose key contains ``loss``: each layer
    adds its loss at weight 1, with no division by the number of layers. VAD's motion losses are
    the last layer's only: its trajectories are predicted once, from the last layer's queries, and
    only ``loss_traj[-1]`` / ``loss_traj_cls[-1]`` are kept (``VAD_head.py`` lines 617-620, 1612-1613).
    """
    stacked = {k: torch.stack([d[k] for d in per_layer]) for k in per_layer[0]}
    if reduction == "mean":
        return {k: v.mean() for k, v in stacked.items()}
    return {k: v.sum() for k, v in stacked.items()}


def _flat_matches(matches: Sequence[DetMatch | MapMatch], device: torch.device) -> tuple[torch.Tensor, ...]:
    """``(batch_idx, pred_idx, gt_idx)`` of all matched pairs of a batch, concatenated."""
    b_idx = [torch.full_like(m.pred_idx, b) for b, m in enumerate(matches)]
    cat = lambda xs: torch.cat(xs) if xs else torch.zeros(0, dtype=torch.long, device=device)  # noqa: E731
    return cat(b_idx), cat([m.pred_idx for m in matches]), cat([m.gt_idx for m in matches])


def _class_targets(logits: torch.Tensor, b_idx: torch.Tensor, p_idx: torch.Tensor, labels: torch.Tensor) -> torch.Tensor:
    """One-hot ``(B, Q, C)`` targets: matched queries get their GT class, others are all zero."""
    targets = torch.zeros_like(logits)
    targets[b_idx, p_idx, labels] = 1.0
    return targets


class DetLoss(nn.Module):
    """``det_cls`` and ``det_reg`` of the detection head; see the module docstring.

    Args:
        num_classes: detection classes.
        focal_alpha, focal_gamma: focal loss (and matching cost) parameters.
        code_weights: per-term weights of ``det_reg`` (10 values).
        cls_cost_weight, center_cost_weight, box_cost_weight: Hungarian cost weights
            (:func:`pipkit.losses.matching.det_cost_matrix`).
        layer_reduction: ``"mean"`` or ``"sum"`` over decoder layers (:func:`_reduce_layers`).
        bev_range_m: (x_min, x_max, y_min, y_max) a heatmap covers (needed for ``det_heatmap``).
        heatmap_min_overlap, heatmap_min_radius: the Gaussian radius of the heatmap targets.
        velocity_map_target: where ``det_vel_map`` trains the dense velocity map: ``"centre"``
            (the GT centre cells, CenterPoint) or ``"gaussian"`` (every cell of each box's
            heatmap Gaussian, weighted by it).
        velocity_map_loss: ``"l1"`` (CenterPoint) or ``"mse"`` (half the squared error) for ``det_vel_map``.
        velocity_shift: ``{radius, frame_interval_s}`` of a cost-volume velocity head, for
            ``det_vel_shift`` (set by :class:`~pipkit.losses.multitask.MultiTaskLoss` from the head).
        velocity_shift_window: w >= 0: ``det_vel_shift`` scores every cell within w cells of
            each GT centre (a (2w + 1)^2 window, cut at the grid's edge) against that GT's shift
            target, averaged per GT; 0 scores the centre cell only.
        heading_symmetric: score (sin, cos) against the nearer of yaw and yaw + pi.
        gt_in_bev_range: drop GT boxes centred outside ``bev_range_m`` before matching.
        cls_target: ``"onehot"`` (a matched query's class target is 1, sigmoid focal loss) or
            ``"varifocal"`` (it is the match's quality :func:`centre_quality`, varifocal loss,
            :func:`pipkit.losses.focal.varifocal_loss`).
        quality_thresholds_m: the centre-distance thresholds (m) of ``"varifocal"``'s quality.
        varifocal_alpha, varifocal_gamma: the weight and focusing exponent of its negatives.
        aux_repeat: how often the GT is repeated for the one-to-many auxiliary predictions (the
            multi-task loss sets it from the det head's ``aux_repeat``).
        aux_weight: weight of the auxiliary terms inside ``det_cls`` / ``det_reg``.
    """

    def __init__(
        self,
        num_classes: int = 10,
        focal_alpha: float = 0.25,
        focal_gamma: float = 2.0,
        code_weights: Sequence[float] = DEFAULT_CODE_WEIGHTS,
        cls_cost_weight: float = 2.0,
        center_cost_weight: float = 0.25,
        box_cost_weight: float = 0.0,
        layer_reduction: str = "mean",
        bev_range_m: Sequence[float] | None = None,
        heatmap_min_overlap: float = 0.1,
        heatmap_min_radius: int = 1,
        velocity_map_target: str = "centre",
        velocity_map_loss: str = "l1",
        velocity_shift: Mapping[str, float] | None = None,
        velocity_shift_window: int = 0,
        heading_symmetric: bool = False,
        gt_in_bev_range: bool = True,
        cls_target: str = "onehot",
        quality_thresholds_m: Sequence[float] = NUSCENES_DIST_THRESHOLDS_M,
        varifocal_alpha: float = 0.75,
        varifocal_gamma: float = 2.0,
        aux_repeat: int = 6,
        aux_weight: float = 1.0,
    ) -> None:
        super().__init__()
        if isinstance(aux_repeat, bool) or not isinstance(aux_repeat, int) or aux_repeat < 1:
            raise ValueError(f"loss.det.aux_repeat must be an integer >= 1, got {aux_repeat!r}")
        self.aux_repeat = aux_repeat
        self.aux_weight = _number("aux_weight", aux_weight, 0.0, strict=False)
        self.cls_target = _one_of("cls_target", cls_target, CLS_TARGETS)
        self.quality_thresholds_m = _positive_numbers("quality_thresholds_m", quality_thresholds_m)
        self.varifocal = {"alpha": _number("varifocal_alpha", varifocal_alpha, 0.0, strict=True),
                          "gamma": _number("varifocal_gamma", varifocal_gamma, 0.0, strict=False)}
        self.velocity_map_target = _one_of("velocity_map_target", velocity_map_target, VELOCITY_MAP_TARGETS)
        self.velocity_map_loss_kind = _one_of("velocity_map_loss", velocity_map_loss, VELOCITY_MAP_LOSSES)
        self.velocity_shift = dict(velocity_shift) if velocity_shift else None
        self.velocity_shift_window = check_nonnegative_int("loss.det.velocity_shift_window", velocity_shift_window)
        self.heading_symmetric = bool(heading_symmetric)
        self.gt_in_bev_range = bool(gt_in_bev_range)
        if len(code_weights) != 10:
            raise ValueError(f"code_weights needs 10 values, got {len(code_weights)}")
        self.num_classes, self.alpha, self.gamma = num_classes, focal_alpha, focal_gamma
        self.register_buffer("code_weights", torch.tensor(list(code_weights), dtype=torch.float32), persistent=False)
        self.cost = {"cls_weight": cls_cost_weight, "center_weight": center_cost_weight, "box_weight": box_cost_weight}
        self.layer_reduction = _one_of("layer_reduction", layer_reduction, LAYER_REDUCTIONS)
        self.bev_range_m = tuple(float(v) for v in bev_range_m) if bev_range_m is not None else None
        self.heatmap = {"min_overlap": heatmap_min_overlap, "min_radius": heatmap_min_radius}

    def heatmap_loss(
        self, heatmap_logits: torch.Tensor, gt_boxes: list[torch.Tensor], gt_labels: list[torch.Tensor]
    ) -> torch.Tensor:
        """``det_heatmap`` of ``heatmap_logits (B, C, H, W)``."""
        if self.bev_range_m is None:
            raise ValueError("DetLoss needs bev_range_m to train a detection heatmap")
        targets = center_heatmap_targets(
            [g.to(heatmap_logits.device) for g in gt_boxes], gt_labels, heatmap_logits.shape[1:],
            self.bev_range_m, **self.heatmap,
        )
        num_peaks = global_count(targets.eq(1.0).sum(), heatmap_logits.device)
        return gaussian_focal_loss(heatmap_logits.float(), targets, num_peaks=num_peaks)

    def velocity_map_loss(self, velocity_map: torch.Tensor, gt_boxes: list[torch.Tensor]) -> torch.Tensor:
        """``det_vel_map`` of ``velocity_map (B, 2, H, W)`` (m/s); see the module docstring."""
        if self.bev_range_m is None:
            raise ValueError("DetLoss needs bev_range_m to train a dense velocity map")
        if self.velocity_map_target == "gaussian":
            return self._gaussian_velocity_loss(velocity_map, gt_boxes)
        sample, cell, boxes = self._gt_centres(gt_boxes, velocity_map.shape[-2:], velocity_map.device)
        pred = velocity_map[sample, :, cell[:, 0], cell[:, 1]]  # (N, 2)
        count = global_count(pred.shape[0], velocity_map.device)
        return self._velocity_error(pred.float() - boxes[:, 7:9]).sum() / count + 0.0 * velocity_map.sum()

    def _gt_centres(
        self, gt_boxes: list[torch.Tensor], grid_hw: Sequence[int], device: torch.device
    ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """The GT boxes with a finite velocity centred inside the grid: their sample index ``(N,)``,
        centre cell ``(N, 2)`` (row, col) and the boxes ``(N, 9)`` float."""
        boxes = torch.cat([g.reshape(-1, 9).to(device).float() for g in gt_boxes]) if gt_boxes else None
        if boxes is None:
            boxes = torch.zeros(0, 9, device=device)
        sizes = torch.tensor([g.reshape(-1, 9).shape[0] for g in gt_boxes], dtype=torch.long, device=device)
        sample = torch.repeat_interleave(torch.arange(len(gt_boxes), device=device), sizes)
        cell, keep = centre_cells(boxes[:, :2], grid_hw, self.bev_range_m)
        keep &= torch.isfinite(boxes[:, 7:9]).all(dim=1)
        return sample[keep], cell[keep], boxes[keep]

    def velocity_shift_loss(self, shift_logits: torch.Tensor, gt_boxes: list[torch.Tensor]) -> torch.Tensor:
        """``det_vel_shift`` of ``shift_logits (B, K, H, W)``: cross-entropy at each GT centre cell
        against the GT velocity's soft shift target (:func:`~pipkit.models.heads.velocity.shift_targets`)."""
        if self.bev_range_m is None or self.velocity_shift is None:
            raise ValueError("DetLoss needs bev_range_m and velocity_shift to train shift logits")
        grid_hw = shift_logits.shape[-2:]
        sample, cell, boxes = self._gt_centres(gt_boxes, grid_hw, shift_logits.device)
        target = shift_targets(boxes[:, 7:9], int(self.velocity_shift["radius"]), grid_hw, self.bev_range_m,
                               float(self.velocity_shift["frame_interval_s"]))  # (N, K)
        w = self.velocity_shift_window
        span = torch.arange(-w, w + 1, device=cell.device)
        offsets = torch.stack(torch.meshgrid(span, span, indexing="ij"), dim=-1).reshape(-1, 2)  # (M, 2)
        cells = cell[:, None, :] + offsets[None]  # (N, M, 2)
        inside = ((cells >= 0) & (cells < torch.tensor(list(grid_hw), device=cell.device))).all(dim=-1)  # (N, M)
        cells = torch.minimum(cells.clamp_min(0), torch.tensor([grid_hw[0] - 1, grid_hw[1] - 1], device=cell.device))
        logits = shift_logits.permute(0, 2, 3, 1)[sample[:, None], cells[..., 0], cells[..., 1]].float()  # (N, M, K)
        cross_entropy = -(target[:, None, :] * logits.log_softmax(dim=-1)).sum(dim=-1)  # (N, M)
        per_gt = (cross_entropy * inside).sum(dim=1) / inside.sum(dim=1).clamp_min(1)
        return per_gt.sum() / global_count(per_gt.shape[0], shift_logits.device) + 0.0 * shift_logits.sum()

    def _velocity_error(self, diff: torch.Tensor) -> torch.Tensor:
        """Elementwise error of a velocity difference (m/s): ``|d|`` or ``d**2 / 2``."""
        return diff.abs() if self.velocity_map_loss_kind == "l1" else 0.5 * diff.square()

    def _gaussian_velocity_loss(self, velocity_map: torch.Tensor, gt_boxes: list[torch.Tensor]) -> torch.Tensor:
        target, weight = center_velocity_targets(
            [g.to(velocity_map.device) for g in gt_boxes], velocity_map.shape[-2:], self.bev_range_m, **self.heatmap
        )
        error = self._velocity_error(velocity_map.float() - target).sum(dim=1)  # (B, H, W)
        return (error * weight).sum() / global_count(weight.sum(), velocity_map.device) + 0.0 * velocity_map.sum()

    def layer_loss(
        self,
        logits: torch.Tensor,
        boxes: torch.Tensor,
        gt_boxes: list[torch.Tensor],
        gt_labels: list[torch.Tensor],
        num_gt: torch.Tensor | None = None,
    ) -> tuple[dict[str, torch.Tensor], list[DetMatch]]:
        """One layer: ``logits (B, N_A, C)``, ``boxes (B, N_A, 10)`` -> (losses, per-sample matches).

        ``num_gt`` is the normalizer (default: :func:`global_count` of this batch's GT)."""
        matches = [
            match_detections(logits[b], boxes[b], gt_boxes[b], gt_labels[b], alpha=self.alpha, gamma=self.gamma,
                             **self.cost)
            for b in range(logits.shape[0])
        ]
        if num_gt is None:
            num_gt = global_count(sum(int(g.shape[0]) for g in gt_boxes), logits.device)
        b_idx, p_idx, g_idx = _flat_matches(matches, logits.device)
        labels = torch.cat([gt_labels[b][m.gt_idx] for b, m in enumerate(matches)]).to(logits.device).long()
        targets = _class_targets(logits, b_idx, p_idx, labels)
        gt = torch.cat([gt_boxes[b][m.gt_idx] for b, m in enumerate(matches)]).to(boxes).reshape(-1, 9)
        if self.cls_target == "varifocal":
            targets[b_idx, p_idx, labels] = centre_quality(boxes[b_idx, p_idx, :2], gt[:, :2],
                                                           self.quality_thresholds_m).to(targets)
            det_cls = varifocal_loss(logits, targets, reduction="sum", **self.varifocal) / num_gt
        else:
            det_cls = sigmoid_focal_loss(logits, targets, self.alpha, self.gamma, reduction="sum") / num_gt
        pred = encode_pred_boxes(boxes[b_idx, p_idx])  # (n, 10)
        gt = encode_gt_boxes(gt)
        finite = torch.isfinite(gt)
        target = torch.where(finite, gt, pred.detach())
        diff = (pred - target).abs() * self.code_weights.to(pred)
        if self.heading_symmetric:
            diff = _nearer_heading(diff, pred, target, self.code_weights.to(pred))
        det_reg = diff.sum() / num_gt + 0.0 * boxes.sum()
        return {"det_cls": det_cls, "det_reg": det_reg}, matches

    def forward(
        self,
        det_logits: torch.Tensor,
        det_boxes: torch.Tensor,
        gt_boxes: list[torch.Tensor],
        gt_labels: list[torch.Tensor],
        det_heatmap: torch.Tensor | None = None,
        det_velocity_map: torch.Tensor | None = None,
        det_velocity_logits: torch.Tensor | None = None,
        det_logits_aux: torch.Tensor | None = None,
        det_boxes_aux: torch.Tensor | None = None,
    ) -> tuple[dict[str, torch.Tensor], list[DetMatch]]:
        """Losses of every layer, reduced over layers.

        Args:
            det_logits: ``(L, B, N_A, C)`` (or ``(B, N_A, C)`` for one layer).
            det_boxes: ``(L, B, N_A, 10)`` decoded boxes.
            gt_boxes: B tensors ``(M_b, 9)`` (x, y, z, w, l, h, yaw, vx, vy).
            gt_labels: B tensors ``(M_b,)`` long.
            det_heatmap: ``(B, C, H, W)`` heatmap logits, if the head has one.
            det_velocity_map: ``(B, 2, H, W)`` dense velocity (m/s), if the head has one.
            det_velocity_logits: ``(B, K, H, W)`` its shift logits, if it is a cost volume's.
            det_logits_aux, det_boxes_aux: ``(L, B, N_aux, C)`` / ``(L, B, N_aux, 10)`` one-to-many
                auxiliary predictions (both or neither); matched to the GT repeated ``aux_repeat``
                times and added, times ``aux_weight``, into the same terms.

        Returns:
            ``({"det_cls", "det_reg"[, "det_heatmap"]} scalars, the last layer's per-sample
            DetMatch list, indexing the GT as given)``.
        """
        det_logits, det_boxes = _with_layers(det_logits, 3), _with_layers(det_boxes, 3)
        kept = self.gt_kept(gt_boxes)
        if kept is not None:
            gt_boxes = [g[k] for g, k in zip(gt_boxes, kept, strict=True)]
            gt_labels = [lab[k] for lab, k in zip(gt_labels, kept, strict=True)]
        num_gt = global_count(sum(int(g.shape[0]) for g in gt_boxes), det_logits.device)
        aux = self._aux_inputs(det_logits, det_logits_aux, det_boxes_aux, gt_boxes, gt_labels)
        per_layer, matches = [], []
        for layer, (logits, boxes) in enumerate(zip(det_logits, det_boxes, strict=True)):
            losses, matches = self.layer_loss(logits, boxes, gt_boxes, gt_labels, num_gt)
            if aux is not None:
                aux_losses, _ = self.layer_loss(aux[0][layer], aux[1][layer], *aux[2:])
                losses = {k: v + self.aux_weight * aux_losses[k] for k, v in losses.items()}
            per_layer.append(losses)
        terms = _reduce_layers(per_layer, self.layer_reduction)
        if det_heatmap is not None:
            terms["det_heatmap"] = self.heatmap_loss(det_heatmap, gt_boxes, gt_labels)
        if det_velocity_map is not None:
            terms["det_vel_map"] = self.velocity_map_loss(det_velocity_map, gt_boxes)
        if det_velocity_logits is not None:
            terms["det_vel_shift"] = self.velocity_shift_loss(det_velocity_logits, gt_boxes)
        if kept is not None:  # back to the indices of the GT as given
            matches = [DetMatch(m.pred_idx, k.nonzero().squeeze(1)[m.gt_idx.to(k.device)].to(m.gt_idx.device))
                       for m, k in zip(matches, kept, strict=True)]
        return terms, matches

    def _aux_inputs(
        self,
        det_logits: torch.Tensor,
        logits_aux: torch.Tensor | None,
        boxes_aux: torch.Tensor | None,
        gt_boxes: list[torch.Tensor],
        gt_labels: list[torch.Tensor],
    ) -> tuple | None:
        """``(logits (L, B, N_aux, C), boxes (L, B, N_aux, 10), repeated GT boxes, repeated labels, their
        count)`` for the auxiliary layer losses, or None without auxiliary predictions."""
        if (logits_aux is None) != (boxes_aux is None):
            raise ValueError("det_logits_aux and det_boxes_aux come together")
        if logits_aux is None:
            return None
        logits_aux, boxes_aux = _with_layers(logits_aux, 3), _with_layers(boxes_aux, 3)
        if logits_aux.shape[0] != det_logits.shape[0]:
            raise ValueError(f"{logits_aux.shape[0]} auxiliary layers for {det_logits.shape[0]} layers")
        return logits_aux, boxes_aux, *repeat_gt(gt_boxes, gt_labels, self.aux_repeat, det_logits.device)

    def gt_kept(self, gt_boxes: list[torch.Tensor]) -> list[torch.Tensor] | None:
        """Per sample, the ``(M_b,)`` mask of GT boxes centred inside ``bev_range_m`` (None: keep all)."""
        if self.bev_range_m is None or not self.gt_in_bev_range:
            return None
        return [inside_bev_range(g.reshape(-1, g.shape[-1])[:, :2], self.bev_range_m) for g in gt_boxes]


class MapLoss(nn.Module):
    """``map_cls``, ``map_reg`` (and optionally ``map_dir``) of the map head; see the module docstring.

    Args:
        map_range_m: (x_min, x_max, y_min, y_max) normalizing the point cost and ``map_reg``.
        num_classes: map classes.
        focal_alpha, focal_gamma: focal loss (and matching cost) parameters.
        cls_cost_weight, pts_cost_weight: Hungarian cost weights
            (:func:`pipkit.losses.matching.map_cost_matrix`).
        with_dir: also return ``map_dir``.
        layer_reduction: ``"mean"`` or ``"sum"`` over decoder layers (:func:`_reduce_layers`).
        aux_repeat: how often the GT is repeated for the one-to-many auxiliary predictions (the
            multi-task loss sets it from the map head's ``aux_repeat``).
        aux_weight: weight of the auxiliary terms inside ``map_cls`` / ``map_reg`` / ``map_dir``.
    """

    def __init__(
        self,
        map_range_m: Sequence[float],
        num_classes: int = 3,
        focal_alpha: float = 0.25,
        focal_gamma: float = 2.0,
        cls_cost_weight: float = 2.0,
        pts_cost_weight: float = 5.0,
        with_dir: bool = False,
        layer_reduction: str = "mean",
        aux_repeat: int = 6,
        aux_weight: float = 1.0,
    ) -> None:
        super().__init__()
        if int(aux_repeat) != aux_repeat or aux_repeat < 1:
            raise ValueError(f"aux_repeat must be a positive integer, got {aux_repeat}")
        if len(map_range_m) != 4:
            raise ValueError(f"map_range_m is (x_min, x_max, y_min, y_max), got {tuple(map_range_m)}")
        self.map_range_m = tuple(float(v) for v in map_range_m)
        self.num_classes, self.alpha, self.gamma = num_classes, focal_alpha, focal_gamma
        self.cost = {"cls_weight": cls_cost_weight, "pts_weight": pts_cost_weight}
        self.with_dir = with_dir
        self.layer_reduction = _one_of("layer_reduction", layer_reduction, LAYER_REDUCTIONS)
        self.aux_repeat, self.aux_weight = int(aux_repeat), float(aux_weight)

    def layer_loss(
        self,
        logits: torch.Tensor,
        pts: torch.Tensor,
        gt_pts: list[torch.Tensor],
        gt_labels: list[torch.Tensor],
        num_gt: torch.Tensor | None = None,
    ) -> tuple[dict[str, torch.Tensor], list[MapMatch]]:
        """One layer: ``logits (B, N_I, C)``, ``pts (B, N_I, N_P, 2)`` metres -> (losses, matches).

        ``num_gt`` is the normalizer (default: :func:`global_count` of this batch's GT)."""
        matches = [
            match_map(logits[b], pts[b], gt_pts[b], gt_labels[b], self.map_range_m, alpha=self.alpha,
                      gamma=self.gamma, **self.cost)
            for b in range(logits.shape[0])
        ]
        if num_gt is None:
            num_gt = global_count(sum(int(g.shape[0]) for g in gt_pts), logits.device)
        b_idx, p_idx, _ = _flat_matches(matches, logits.device)
        labels = torch.cat([gt_labels[b][m.gt_idx] for b, m in enumerate(matches)]).to(logits.device).long()
        targets = _class_targets(logits, b_idx, p_idx, labels)
        map_cls = sigmoid_focal_loss(logits, targets, self.alpha, self.gamma, reduction="sum") / num_gt
        pred = pts[b_idx, p_idx]  # (n, N_P, 2) metres
        gt = torch.cat([m.gt_pts for m in matches]).to(pred)
        diff = (normalize_pts(pred, self.map_range_m) - normalize_pts(gt, self.map_range_m)).abs()
        zero = 0.0 * pts.sum()
        losses = {"map_cls": map_cls, "map_reg": diff.sum(-1).mean(-1).sum() / num_gt + zero}
        if self.with_dir:
            cos = F.cosine_similarity(pred[:, 1:] - pred[:, :-1], gt[:, 1:] - gt[:, :-1], dim=-1, eps=1e-6)
            losses["map_dir"] = (1.0 - cos).mean(-1).sum() / num_gt + zero
        return losses, matches

    def forward(
        self,
        map_logits: torch.Tensor,
        map_pts: torch.Tensor,
        gt_map_pts: list[torch.Tensor],
        gt_map_labels: list[torch.Tensor],
        map_logits_aux: torch.Tensor | None = None,
        map_pts_aux: torch.Tensor | None = None,
    ) -> tuple[dict[str, torch.Tensor], list[MapMatch]]:
        """Losses of every layer, reduced over layers.

        Args:
            map_logits: ``(L, B, N_I, C)`` (or ``(B, N_I, C)``).
            map_pts: ``(L, B, N_I, N_P, 2)`` metres (or ``(B, N_I, N_P, 2)``).
            gt_map_pts: B tensors ``(K_b, N_gt, 2)`` metres; closed elements have first == last.
            gt_map_labels: B tensors ``(K_b,)`` long.
            map_logits_aux, map_pts_aux: ``(L, B, N_aux, C)`` / ``(L, B, N_aux, N_P, 2)``
                one-to-many auxiliary predictions (both or neither); matched to the GT repeated
                ``aux_repeat`` times and added, times ``aux_weight``, into the same terms.

        Returns:
            ``({"map_cls", "map_reg"[, "map_dir"]} scalars, the last layer's MapMatch list of the
            primary predictions)``.
        """
        map_logits, map_pts = _with_layers(map_logits, 3), _with_layers(map_pts, 4)
        num_gt = global_count(sum(int(g.shape[0]) for g in gt_map_pts), map_logits.device)
        if (map_logits_aux is None) != (map_pts_aux is None):
            raise ValueError("map_logits_aux and map_pts_aux come together")
        aux = None
        if map_logits_aux is not None:
            aux_logits, aux_pts = _with_layers(map_logits_aux, 3), _with_layers(map_pts_aux, 4)
            if aux_logits.shape[0] != map_logits.shape[0]:
                raise ValueError(f"{aux_logits.shape[0]} auxiliary layers for {map_logits.shape[0]} layers")
            aux = (aux_logits, aux_pts, *repeat_gt(gt_map_pts, gt_map_labels, self.aux_repeat, map_logits.device))
        per_layer, matches = [], []
        for layer, (logits, pts) in enumerate(zip(map_logits, map_pts, strict=True)):
            losses, matches = self.layer_loss(logits, pts, gt_map_pts, gt_map_labels, num_gt)
            if aux is not None:
                aux_losses, _ = self.layer_loss(aux[0][layer], aux[1][layer], aux[2], aux[3], aux[4])
                losses = {k: v + self.aux_weight * aux_losses[k] for k, v in losses.items()}
            per_layer.append(losses)
        return _reduce_layers(per_layer, self.layer_reduction), matches


__all__ = ["DEFAULT_CODE_WEIGHTS", "LAYER_REDUCTIONS", "DetLoss", "MapLoss"]
