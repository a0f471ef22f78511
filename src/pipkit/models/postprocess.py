"""Raw PIPOutput -> per-sample Predictions (DESIGN.md, "Model contract").

Predictions are in the current ego frame: boxes ``(x, y, z, w, l, h, yaw, vx, vy)``,
trajectories as absolute future positions (per-step offsets cumulated and started at the
predicted box centre), map polylines in metres. Everything is batched: no loop over agents.
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import dataclass, field
from typing import Any

import torch

from pipkit.errors import ConfigError
from pipkit.models.output import PIPOutput, cumulate
from pipkit.validation import check_bool, check_positive

POSTPROCESS_DEFAULTS: dict[str, Any] = {"max_agents": 100, "max_map_elements": 50, "nms_radius_m": 0.0,
                                        "nms_class_agnostic": False, "heading_from_velocity_mps": None}
"""The ``postprocess`` options and their defaults (conf/train.yaml)."""


def postprocess_options(options: Mapping[str, Any] | None, overrides: Mapping[str, Any] | None = None) -> dict[str, Any]:
    """:data:`POSTPROCESS_DEFAULTS` updated by ``options`` and then by the non-null ``overrides``, checked:
    an unknown key or a bad value is a :class:`~pipkit.errors.ConfigError` naming ``postprocess.<key>``."""
    merged = {**POSTPROCESS_DEFAULTS, **dict(options or {})}
    merged.update({k: v for k, v in dict(overrides or {}).items() if v is not None})
    unknown = sorted(set(merged) - set(POSTPROCESS_DEFAULTS))
    if unknown:
        raise ConfigError(f"postprocess has unknown options {unknown}; known: {', '.join(POSTPROCESS_DEFAULTS)}")
    for key in ("max_agents", "max_map_elements"):
        value = merged[key]
        if isinstance(value, bool) or not isinstance(value, int) or value < 1:
            raise ConfigError(f"postprocess.{key} must be an integer >= 1, got {value!r}")
    radius = merged["nms_radius_m"]
    if isinstance(radius, bool) or not isinstance(radius, int | float) or not math.isfinite(radius) or radius < 0:
        raise ConfigError(f"postprocess.nms_radius_m must be a distance >= 0 (m; 0 = off), got {radius!r}")
    merged["nms_radius_m"] = float(radius)
    check_bool("postprocess.nms_class_agnostic", merged["nms_class_agnostic"], error=ConfigError)
    if merged["heading_from_velocity_mps"] is not None:
        merged["heading_from_velocity_mps"] = check_positive("postprocess.heading_from_velocity_mps",
                                                             merged["heading_from_velocity_mps"], error=ConfigError)
    return merged


def heading_from_velocity(boxes: torch.Tensor, min_speed_mps: float) -> torch.Tensor:
    """``boxes (..., 10)`` (x, y, z, w, l, h, sin, cos, vx, vy) whose (sin, cos) becomes the unit vector of
    the velocity, ``(vy, vx) / |v|``, where the box moves at ``>= min_speed_mps``; the rest unchanged. A
    road user that moves faster than it can slide sideways drives along its heading."""
    sin_cos, velocity = boxes[..., 6:8], boxes[..., 8:10]
    speed = velocity.norm(dim=-1, keepdim=True)
    along = velocity.flip(-1) / speed.clamp_min(1e-6)  # (vy, vx) / |v| = (sin, cos) of the velocity's yaw
    moving = speed >= min_speed_mps
    return torch.cat([boxes[..., :6], torch.where(moving, along.to(sin_cos.dtype), sin_cos), velocity], dim=-1)


def fused_class_probs(class_probs: torch.Tensor, query_scores: torch.Tensor | None) -> torch.Tensor:
    """``class_probs (B, N, C)`` fused with a heatmap head's ``query_scores`` by geometric mean:
    ``sqrt(p_c * s)`` for peak scores ``(B, N)``, ``sqrt(p_c * s_c)`` for per-class scores ``(B, N, C)``;
    unchanged for None."""
    if query_scores is None:
        return class_probs
    scores = query_scores.to(class_probs)
    return (class_probs * (scores if scores.dim() == 3 else scores[..., None])).sqrt()


def circle_nms_keep(xy_m: torch.Tensor, scores: torch.Tensor, labels: torch.Tensor, radius_m: float) -> torch.Tensor:
    """Which boxes survive a per-class circle NMS on their BEV centres, in its parallel form (YOLACT's
    "fast NMS"): a box is dropped when a box of its class with a higher score (on a tie, the lower index)
    lies strictly within ``radius_m`` of its centre, whether or not that box is dropped itself.

    Args:
        xy_m: ``(B, N, 2)`` box centres (m). scores: ``(B, N)``. labels: ``(B, N)`` classes.

    Returns:
        ``(B, N)`` bool, True where the box is kept.
    """
    n = scores.shape[1]
    order = scores.argsort(dim=1, descending=True, stable=True)  # (B, N)
    xy = xy_m.float().gather(1, order[..., None].expand(-1, -1, 2))
    lab = labels.gather(1, order)
    near = (torch.cdist(xy, xy) < radius_m) & (lab[:, :, None] == lab[:, None, :])  # (B, N, N): [i, j]
    before = torch.ones(n, n, dtype=torch.bool, device=scores.device).triu(1)  # i ranks above j
    dropped = (near & before).any(dim=1)  # (B, N) in rank order
    return torch.zeros_like(dropped).scatter(1, order, ~dropped)


@dataclass
class Predictions:
    """One sample's predictions (P agents, Q map elements, K modes, T_f steps).

    Attributes:
        boxes: ``(P, 9)`` x, y, z, w, l, h, yaw, vx, vy.
        scores: ``(P,)`` max class probability.
        labels: ``(P,)`` detection class.
        trajs: ``(P, K, T_f, 2)`` absolute future x, y (None without a motion head).
        mode_scores: ``(P, K)`` softmax over modes.
        map_pts: ``(Q, N_P, 2)``; map_scores ``(Q,)``; map_labels ``(Q,)``.
        query_index: ``(P,)`` which agent query each prediction came from (for attention maps).
        meta: the sample's meta dict.
    """

    boxes: torch.Tensor
    scores: torch.Tensor
    labels: torch.Tensor
    trajs: torch.Tensor | None
    mode_scores: torch.Tensor | None
    map_pts: torch.Tensor
    map_scores: torch.Tensor
    map_labels: torch.Tensor
    query_index: torch.Tensor
    meta: dict[str, Any] = field(default_factory=dict)

    def to_numpy(self) -> dict[str, Any]:
        """A plain dict of numpy arrays (the documented `pipkit predict` record)."""
        out: dict[str, Any] = {}
        for name, value in self.__dict__.items():
            out[name] = value.detach().cpu().numpy() if isinstance(value, torch.Tensor) else value
        return out


def decode_boxes(boxes10: torch.Tensor) -> torch.Tensor:
    """(..., 10) x, y, z, w, l, h, sin, cos, vx, vy -> (..., 9) with yaw = atan2(sin, cos)."""
    yaw = torch.atan2(boxes10[..., 6], boxes10[..., 7])
    return torch.cat([boxes10[..., :6], yaw[..., None], boxes10[..., 8:10]], dim=-1)


def _gather(x: torch.Tensor, idx: torch.Tensor) -> torch.Tensor:
    """x (B, N, ...) gathered along N with idx (B, P) -> (B, P, ...)."""
    shape = idx.shape + x.shape[2:]
    expanded = idx.view(*idx.shape, *([1] * (x.dim() - 2))).expand(shape)
    return x.gather(1, expanded)


@torch.no_grad()
def postprocess(
    out: PIPOutput,
    metas: list[dict[str, Any]],
    max_agents: int = 100,
    max_map_elements: int = 50,
    nms_radius_m: float = 0.0,
    nms_class_agnostic: bool = False,
    heading_from_velocity_mps: float | None = None,
) -> list[Predictions]:
    """Top ``max_agents`` agents and ``max_map_elements`` map elements of each sample, by score.

    An agent's score is its max class probability; for a head with heatmap-initialized queries
    (``out.det_query_scores`` set) each class probability is first replaced by its geometric
    mean with the query's heatmap peak probability, ``sqrt(p_cls * p_peak)`` (or, for a head with
    ``peak_score="every_class"``, with that class's heatmap probability at the query's cell). With
    ``nms_radius_m`` > 0 the agents first go through :func:`circle_nms_keep` (per class, on the
    BEV centres; CenterPoint's circle NMS; with ``nms_class_agnostic`` across classes), so a sample may
    keep fewer than ``max_agents``. With ``heading_from_velocity_mps`` set, a box that moves at least this
    fast takes its heading from its velocity (:func:`heading_from_velocity`); training scores the head's
    own heading.
    """
    batch = len(metas)
    agents = _agents(out, max_agents, batch, nms_radius_m, nms_class_agnostic, heading_from_velocity_mps)
    kept = agents.pop("kept")
    agents = _float32(agents)
    maps = _float32(_maps(out, max_map_elements, batch))
    return [
        Predictions(**{k: (v[i, :kept[i]] if v is not None else None) for k, v in agents.items()},
                    **{k: v[i] for k, v in maps.items()}, meta=metas[i])
        for i in range(batch)
    ]


def _float32(fields: dict[str, torch.Tensor | None]) -> dict[str, torch.Tensor | None]:
    """Floating tensors as float32: a model run under autocast (bf16 on CPU, fp16 on GPU) gives
    half-precision outputs, which numpy (bf16) and the metrics should not see."""
    return {k: v.float() if v is not None and v.is_floating_point() else v for k, v in fields.items()}


def _agents(
    out: PIPOutput, max_agents: int, batch: int, nms_radius_m: float = 0.0, nms_class_agnostic: bool = False,
    heading_from_velocity_mps: float | None = None,
) -> dict[str, Any]:
    """The top agents' fields ``(B, k, ...)`` and ``kept``: how many of the k lead each sample's list
    (all k without NMS; the boxes NMS dropped are ranked last, at score -1)."""
    if out.det_logits is None:
        empty = torch.zeros(batch, 0)
        return {"boxes": torch.zeros(batch, 0, 9), "scores": empty, "labels": empty.long(), "trajs": None,
                "mode_scores": None, "query_index": empty.long(), "kept": [0] * batch}
    # heatmap-initialized queries: geometric mean with the heatmap's score
    probs = fused_class_probs(out.det_logits[-1].sigmoid(), out.det_query_scores)  # (B, N_A, 10)
    scores, labels = probs.max(dim=-1)
    if nms_radius_m > 0:
        nms_labels = torch.zeros_like(labels) if nms_class_agnostic else labels
        keep = circle_nms_keep(out.det_boxes[-1][..., :2], scores, nms_labels, nms_radius_m)
        scores = torch.where(keep, scores, torch.full_like(scores, -1.0))
    k = min(max_agents, scores.shape[1])
    top_scores, idx = scores.topk(k, dim=1)
    kept = (top_scores >= 0).sum(dim=1).tolist()
    boxes10 = _gather(out.det_boxes[-1], idx)
    if heading_from_velocity_mps is not None:
        boxes10 = heading_from_velocity(boxes10, heading_from_velocity_mps)
    boxes = decode_boxes(boxes10)
    trajs = mode_scores = None
    if out.traj is not None:
        trajs = cumulate(_gather(out.traj, idx), boxes[..., :2])
        mode_scores = _gather(out.mode_logits, idx).softmax(dim=-1)
    return {"boxes": boxes, "scores": top_scores, "labels": labels.gather(1, idx), "trajs": trajs,
            "mode_scores": mode_scores, "query_index": idx, "kept": kept}


def _maps(out: PIPOutput, max_elements: int, batch: int) -> dict[str, torch.Tensor]:
    if out.map_logits is None:
        return {"map_pts": torch.zeros(batch, 0, 2, 2), "map_scores": torch.zeros(batch, 0),
                "map_labels": torch.zeros(batch, 0, dtype=torch.long)}
    probs = out.map_logits[-1].sigmoid()
    scores, labels = probs.max(dim=-1)
    k = min(max_elements, scores.shape[1])
    top, idx = scores.topk(k, dim=1)
    return {"map_pts": _gather(out.map_pts[-1], idx), "map_scores": top, "map_labels": labels.gather(1, idx)}
