"""PIP's one multi-task loss.

    L = λ1 det_cls + λ2 det_reg + λ3 map_cls + λ4 map_reg + λ5 mot_reg + λ_m mode_cls (+ map_dir)
        (+ λ_h det_heatmap) (+ map_seg, the map head's BEV segmentation) (+ bev_depth)

with the paper's defaults λ1..λ5 = 0.8, 0.1, 0.8, 0.4, 0.2 in ``loss.weights``. A trajectory
decoder may add terms of its own (``TrajDecoder.loss_terms``, e.g. a goal decoder's goal
classification); they belong to the motion task, take their weight from ``loss.weights`` or
else the decoder's ``default_loss_weights``. ``det_heatmap``
is produced only by detection heads that pick their queries from a BEV heatmap
(``model/det_head/queries=heatmap``); for other heads its weight has no effect. ``bev_depth``
(:mod:`pipkit.losses.depth`) trains the depth of an encoder that predicts it, on the batch's LIDAR_TOP
points; it belongs to no task (the encoder serves them all) and needs ``data.lidar_depth``. A task whose
weights are all 0 is switched off: its terms are neither computed nor logged (the paper's
multi-task ablation). A weighted task whose head the model lacks is a ConfigError at
construction. The motion loss needs the detection matching, so detection is matched
whenever motion is trained, even with zero detection weights.

``loss.layer_reduction`` says how the detection and map terms reduce over their decoder layers:
``mean`` (pipkit's default, the demo's) averages each term's per-layer values, ``sum`` adds them as
BEVFormer, MapTR and VAD do (each layer at weight 1; the peer files and lines are in
:func:`pipkit.losses.det_map._reduce_layers`). The motion terms are the last layer's either way (as
VAD's), so with ``sum`` and L layers det / map weigh L times as much against motion for the same
``loss.weights``. ``loss.det.layer_reduction`` / ``loss.map.layer_reduction``, where set, override
it for that task. The logged ``loss/det_cls`` etc. are the reduced values (with ``sum``, the sum
over the layers).

Returned keys: ``loss/<term>`` (unweighted), ``loss_weighted/<term>`` and ``loss/total``.
"""

from __future__ import annotations

from collections.abc import Iterator, Mapping
from contextlib import contextmanager
from typing import Any

import torch
from torch import nn

from pipkit.data.types import Batch
from pipkit.errors import ConfigError, DataError
from pipkit.losses.depth import depth_loss
from pipkit.losses.det_map import LAYER_REDUCTIONS, DetLoss, MapLoss
from pipkit.losses.map_raster import map_segmentation_loss
from pipkit.losses.motion import ANCHOR_FRAMES, ASSIGNMENTS, check_mode_assignment, motion_loss
from pipkit.models.output import PIPOutput
from pipkit.validation import check_choice

TASK_TERMS: dict[str, tuple[str, ...]] = {
    "det": ("det_cls", "det_reg", "det_heatmap", "det_vel_map", "det_vel_shift"),
    "map": ("map_cls", "map_reg", "map_dir", "map_seg"),
    "motion": ("mot_reg", "mode_cls"),
}
ENCODER_TERMS: tuple[str, ...] = ("bev_depth",)
"""Terms that train the BEV encoder alone: computed whenever weighted, whatever tasks are on."""
TERMS: tuple[str, ...] = tuple(t for terms in TASK_TERMS.values() for t in terms) + ENCODER_TERMS
AUXILIARY_TERMS: frozenset[str] = frozenset({"det_heatmap", "det_vel_map", "det_vel_shift", "map_seg"})
"""Terms that train a part of a task but do not switch the task on: with det_cls = det_reg = 0
detection is off whatever the det_heatmap weight (the multi-task ablation needs no extra key)."""


class MultiTaskLoss(nn.Module):
    """Weighted sum of the task losses of a :class:`~pipkit.models.pip.PIP` output.

    Args:
        weights: term -> weight, a subset of :data:`TERMS`; missing terms weigh 0.
        model: the model it trains (to check that every weighted task has its head).
        focal_alpha, focal_gamma: focal-loss parameters of the det and map classification.
        layer_reduction: how the det and map terms reduce over decoder layers, ``mean`` | ``sum``
            (:data:`~pipkit.losses.det_map.LAYER_REDUCTIONS`; ``sum`` is BEVFormer's, MapTR's and VAD's).
        det, map: extra arguments of :class:`DetLoss` / :class:`MapLoss` (their ``layer_reduction``,
            where given, overrides ``layer_reduction``).
        motion: options of the winner-take-all loss: ``assignment`` (``fde`` | ``anchor``, see
            :mod:`pipkit.losses.motion`), ``anchors_m`` (K x [x, y] endpoint anchors in metres,
            needed by ``anchor``; K = the model's ``num_modes``) and ``anchor_frame`` (``ego`` |
            ``agent``: the anchors' axes, which must be the trajectory decoder's frame).
    """

    def __init__(
        self,
        weights: Mapping[str, float],
        model: nn.Module,
        focal_alpha: float = 0.25,
        focal_gamma: float = 2.0,
        layer_reduction: str = "mean",
        det: Mapping[str, Any] | None = None,
        map: Mapping[str, Any] | None = None,  # noqa: A002 - the config key
        motion: Mapping[str, Any] | None = None,
    ) -> None:
        super().__init__()
        decoder = getattr(model, "traj_decoder", None)
        decoder_terms = tuple(getattr(decoder, "loss_terms", ()))
        clash = sorted(set(decoder_terms) & set(TERMS))
        if clash:
            raise ConfigError(f"{type(decoder).__name__}.loss_terms reuse pipkit's term names {clash}")
        task_terms = {**TASK_TERMS, "motion": TASK_TERMS["motion"] + decoder_terms}
        known = TERMS + decoder_terms
        unknown = sorted(set(weights) - set(known))
        if unknown:
            raise ConfigError(f"loss.weights has unknown terms {unknown}; known: {', '.join(known)}")
        bad = {k: v for k, v in weights.items() if not float(v) >= 0.0}
        if bad:
            raise ConfigError(f"loss.weights must be >= 0, got {bad}")
        defaults = dict(getattr(decoder, "default_loss_weights", {}) or {})
        self.weights = {t: float(weights.get(t, defaults.get(t, 0.0))) for t in known}
        self.decoder_terms = decoder_terms
        # a plain tuple, not a submodule: the decoder's parameters belong to the model only
        self._decoder_box = (decoder,) if decoder_terms else (None,)
        self.active = {
            task: any(self.weights[t] > 0 for t in terms if t not in AUXILIARY_TERMS)
            for task, terms in task_terms.items()
        }
        heads = {"det": model.det_head is not None, "map": model.map_head is not None, "motion": model.has_motion}
        for task, on in self.active.items():
            if on and not heads[task]:
                terms = [t for t in task_terms[task] if self.weights[t] > 0 and t not in AUXILIARY_TERMS]
                raise ConfigError(
                    f"loss.weights {terms} are > 0 but the model has no {task} head; set them to 0 or add the head"
                )
        focal = {"focal_alpha": focal_alpha, "focal_gamma": focal_gamma}
        reduction = {"layer_reduction": _check_layer_reduction(layer_reduction)}
        need_det = self.active["det"] or self.active["motion"]
        det_args = {"bev_range_m": getattr(model.det_head, "bev_range_m", None),
                    "velocity_shift": _velocity_shift(model.det_head), **reduction, **dict(det or {})}
        if getattr(model.det_head, "num_aux_queries", 0):  # a head with one-to-many auxiliary queries
            det_args.setdefault("aux_repeat", model.det_head.aux_repeat)
        with _named_options("loss.det"):
            self.det_loss = DetLoss(**focal, **det_args) if need_det else None
        map_args = {"with_dir": self.weights["map_dir"] > 0, **reduction, **dict(map or {})}
        if hasattr(model.map_head, "aux_repeat"):  # a head with one-to-many auxiliary queries
            map_args.setdefault("aux_repeat", model.map_head.aux_repeat)
        with _named_options("loss.map"):
            self.map_loss = MapLoss(model.map_range_m, **focal, **map_args) if self.active["map"] else None
        self.focal = focal
        self.seg_bev_range_m = _map_segmentation_range(model.map_head, self.weights["map_seg"] > 0 and self.active["map"])
        self.depth_bins_m = depth_bins(getattr(model, "bev_encoder", None), self.weights["bev_depth"] > 0)
        self.mode_assignment, anchors = check_motion_options(dict(motion or {}), int(getattr(model, "num_modes", 0)))
        self.anchor_frame = _anchor_frame(dict(motion or {}), getattr(model, "traj_decoder", None))
        self.register_buffer("anchors_m", anchors, persistent=False)

    def forward(self, out: PIPOutput, batch: Batch) -> dict[str, torch.Tensor]:
        terms: dict[str, torch.Tensor] = {}
        assignment = None
        if self.det_loss is not None:
            det_terms, matches = self.det_loss(
                out.det_logits, out.det_boxes, batch.gt_boxes, batch.gt_labels, out.det_heatmap,
                out.det_velocity_map, out.det_velocity_logits, out.det_logits_aux, out.det_boxes_aux,
            )
            assignment = [(m.pred_idx, m.gt_idx) for m in matches]
            if self.active["det"]:
                terms.update(det_terms)
        if self.map_loss is not None:
            map_terms, _ = self.map_loss(out.map_logits, out.map_pts, batch.gt_map_pts, batch.gt_map_labels,
                                         out.map_logits_aux, out.map_pts_aux)
            terms.update(map_terms)
            if self.seg_bev_range_m is not None:
                terms["map_seg"] = map_segmentation_loss(out.map_bev_seg, batch.gt_map_pts, batch.gt_map_labels,
                                                         self.seg_bev_range_m, **self.focal)
        if self.depth_bins_m is not None:
            terms.update(self._depth_terms(out, batch))
        if self.active["motion"]:
            terms.update(motion_loss(out.traj, out.mode_logits, assignment, batch, decoder=self._decoder_box[0],
                                     extras=out.extras, mode_assignment=self.mode_assignment,
                                     anchors_m=self.anchors_m, anchor_frame=self.anchor_frame))
        return self.combine(terms)

    def _depth_terms(self, out: PIPOutput, batch: Batch) -> dict[str, torch.Tensor]:
        """``{"bev_depth": ...}``; a training batch without depth points is a DataError, an evaluation
        batch without them (``pipkit eval`` without ``data.lidar_depth``) gives no term."""
        if batch.gt_depth_uvd is None:
            if self.training:
                raise DataError("loss.weights.bev_depth > 0 but the batch has no LIDAR_TOP depth points "
                                "(gt_depth_uvd); set data.lidar_depth=true")
            return {}
        return {"bev_depth": depth_loss(out.bev_depth_logits, batch.gt_depth_uvd, tuple(batch.imgs.shape[-2:]),
                                        self.depth_bins_m)}

    def combine(self, terms: Mapping[str, torch.Tensor]) -> dict[str, torch.Tensor]:
        """Raw terms -> logged dict with the weighted terms and the total."""
        result: dict[str, torch.Tensor] = {}
        total = None
        for name, value in terms.items():
            weight = self.weights.get(name, 0.0)
            if weight == 0.0:
                continue
            weighted = weight * value
            result[f"loss/{name}"] = value
            result[f"loss_weighted/{name}"] = weighted
            total = weighted if total is None else total + weighted
        if total is None:
            raise ConfigError("every loss weight is 0: nothing to train")
        result["loss/total"] = total
        return result


def _check_layer_reduction(value: object) -> str:
    """``loss.layer_reduction`` if it is one of :data:`~pipkit.losses.det_map.LAYER_REDUCTIONS`, else a
    one-line ConfigError naming it."""
    return str(check_choice("loss.layer_reduction", value, LAYER_REDUCTIONS, error=ConfigError))


def _map_segmentation_range(map_head: nn.Module | None, weighted: bool) -> tuple[float, ...] | None:
    """The BEV range ``map_seg`` draws the GT into (the map head's), or None where the term is off; a
    weighted ``map_seg`` without a head that segments is a ConfigError."""
    if not weighted:
        return None
    if not getattr(map_head, "bev_segmentation", False):
        raise ConfigError("loss.weights.map_seg > 0 needs a map head with bev_segmentation=true "
                          "(model.map_head.bev_segmentation=true)")
    return tuple(float(v) for v in map_head.bev_range_m)


def depth_bins(bev_encoder: nn.Module | None, weighted: bool) -> tuple[float, ...] | None:
    """The encoder's ``depth_bins_m`` that ``bev_depth`` bins the LIDAR_TOP depths into, or None where the
    term is off; a weighted ``bev_depth`` with an encoder that predicts no depth is a ConfigError."""
    if not weighted:
        return None
    if not getattr(bev_encoder, "predicts_depth", False):
        raise ConfigError("loss.weights.bev_depth > 0 needs a bev_encoder that predicts depth "
                          "(model/bev_encoder=lss model.bev_encoder.depth_supervision=true)")
    return tuple(float(v) for v in bev_encoder.depth_bins_m)


def _velocity_shift(det_head: nn.Module | None) -> dict[str, float] | None:
    """``{radius, frame_interval_s}`` of a det head whose velocity is a cost volume's expected shift
    (what ``det_vel_shift`` needs to turn GT velocities into shift targets), else None."""
    window = getattr(det_head, "velocity_shift", None)
    return None if window is None else {"radius": window.radius, "frame_interval_s": window.frame_interval_s}


@contextmanager
def _named_options(group: str) -> Iterator[None]:
    """A bad option of a task loss (its ValueError / TypeError) becomes a ConfigError naming ``group``."""
    try:
        yield
    except (TypeError, ValueError) as exc:
        text = str(exc)
        raise ConfigError(text if text.startswith(group) else f"{group}: {text}") from None


def _anchor_frame(motion: dict[str, Any], decoder: nn.Module | None) -> str:
    """``loss.motion.anchor_frame``, checked against the decoder's frame; a mismatch is a ConfigError."""
    frame = motion.get("anchor_frame", "ego")
    check_choice("loss.motion.anchor_frame", frame, ANCHOR_FRAMES, error=ConfigError)
    if motion.get("assignment", "fde") != "anchor":
        if frame != "ego":
            raise ConfigError("loss.motion.anchor_frame=agent needs loss.motion.assignment=anchor")
        return frame
    decoder_frame = "agent" if getattr(decoder, "agent_frame", False) else "ego"
    if frame != decoder_frame:
        raise ConfigError(
            f"loss.motion.anchor_frame={frame} but the trajectory decoder predicts in the {decoder_frame} frame "
            f"(model.traj_decoder.agent_frame={decoder_frame == 'agent'}); the anchors must be in the decoder's "
            "frame (`pipkit anchors frame=agent` clusters agent-frame anchors)"
        )
    return frame


def check_motion_options(motion: dict[str, Any], num_modes: int) -> tuple[str, torch.Tensor | None]:
    """``loss.motion`` -> (assignment, anchors ``(K, 2)`` float tensor or None); a bad value is a ConfigError.

    The module runs it before it builds the model, so a bad ``loss.motion.anchors_m`` is named as the
    loss's option, not as the decoder's ``anchors_m`` that ``regression_cv`` interpolates from it."""
    known = ("assignment", "anchors_m", "anchor_frame")
    unknown = sorted(set(motion) - set(known))
    if unknown:
        raise ConfigError(f"loss.motion has unknown keys {unknown}; known: {', '.join(known)}")
    mode = motion.get("assignment", "fde")
    check_choice("loss.motion.assignment", mode, ASSIGNMENTS, error=ConfigError)
    raw = motion.get("anchors_m")
    if mode != "anchor":
        return mode, None
    try:
        anchors = torch.as_tensor(raw, dtype=torch.float32)
        check_mode_assignment(mode, anchors, num_modes)
    except (TypeError, ValueError, RuntimeError):
        raise ConfigError(
            f"loss.motion.anchors_m must be {num_modes} finite [x, y] pairs (one per mode, model.num_modes="
            f"{num_modes}) for assignment=anchor, got {raw!r}; `pipkit anchors k={num_modes}` "
            "clusters them from the train split"
        ) from None
    return mode, anchors
