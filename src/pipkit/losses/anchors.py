"""Endpoint anchors of the motion loss's ``assignment=anchor`` (MultiPath's anchors, MTR's intention points).

:func:`kmeans_anchors` clusters GT endpoint displacements (metres from the agent's centre,
ego-frame or agent-frame axes, at the last future step) into K anchors; ``pipkit anchors`` runs it
on a split of the prepared index and prints them for ``loss.motion.anchors_m``.
"""

from __future__ import annotations

from collections.abc import Iterable, Mapping, Sequence
from typing import Any

import numpy as np
import torch

from pipkit.data.classes import DYNAMIC_LABELS
from pipkit.models.bev.grid import inside_bev_range
from pipkit.models.motion.frame import FRAMES, agent_frame_yaw, rotate_xy
from pipkit.validation import check_choice


def kmeans_anchors(points_m: np.ndarray, k: int, seed: int = 0, iterations: int = 100) -> np.ndarray:
    """K-means (k-means++ seeding, Lloyd iterations) of 2-D points, sorted by distance from the origin.

    Args:
        points_m: ``(N, 2)`` finite endpoint displacements, N >= k.
        k: number of anchors, >= 1.
        seed: seeds the k-means++ draw, so the same points give the same anchors.
        iterations: at most this many Lloyd steps (stops early when no label changes).

    Returns:
        ``(k, 2)`` float64 cluster means, the nearest to (0, 0) first. A cluster that empties
        keeps its last mean.
    """
    pts = np.asarray(points_m, dtype=np.float64)
    if pts.ndim != 2 or pts.shape[1] != 2:
        raise ValueError(f"kmeans_anchors: points must be (N, 2), got {pts.shape}")
    if not np.isfinite(pts).all():
        raise ValueError("kmeans_anchors: points must be finite")
    if not 1 <= int(k) <= len(pts):
        raise ValueError(f"kmeans_anchors: k must be in 1..{len(pts)} (the number of points), got {k}")
    rng = np.random.default_rng(seed)
    centres = [pts[rng.integers(len(pts))]]
    for _ in range(1, int(k)):
        d2 = ((pts[:, None] - np.asarray(centres)[None]) ** 2).sum(-1).min(1)
        total = d2.sum()
        centres.append(pts[rng.choice(len(pts), p=d2 / total)] if total > 0 else pts[rng.integers(len(pts))])
    means = np.asarray(centres)
    labels = None
    for _ in range(int(iterations)):
        new = ((pts[:, None] - means[None]) ** 2).sum(-1).argmin(1)
        if labels is not None and (new == labels).all():
            break
        labels = new
        for j in range(len(means)):
            if (labels == j).any():
                means[j] = pts[labels == j].mean(0)
    return means[np.argsort(np.linalg.norm(means, axis=1), kind="stable")]


SYMMETRIES: tuple[str, ...] = ("none", "mirror", "rot4")
"""Copies :func:`symmetric_copies` can add before clustering."""


def symmetric_copies(points_m: np.ndarray, symmetry: str = "none") -> np.ndarray:
    """``points_m (N, 2)`` and their images under a symmetry of the scene, stacked.

    ``none``: the points alone ``(N, 2)``. ``mirror``: with their left-right mirror
    ``(x, -y)``, ``(2N, 2)``. ``rot4``: with their rotations by 90, 180 and 270 degrees about
    the origin, ``(4N, 2)``: the anchors of a street grid then have a mode for each of its four
    directions, though most agents of a split may drive along the ego's road (a train split
    where crossing traffic is rare gives no anchor to the left otherwise, and an agent driving
    that way gets "stand" as its nearest anchor).
    """
    pts = np.asarray(points_m, dtype=np.float64)
    if pts.ndim != 2 or pts.shape[1] != 2:
        raise ValueError(f"symmetric_copies: points must be (N, 2), got {pts.shape}")
    if symmetry == "none":
        return pts
    if symmetry == "mirror":
        return np.concatenate([pts, pts * np.array([1.0, -1.0])])
    if symmetry == "rot4":
        x, y = pts[:, 0], pts[:, 1]
        return np.concatenate([pts, np.stack([-y, x], 1), -pts, np.stack([y, -x], 1)])
    check_choice("symmetric_copies: symmetry", symmetry, SYMMETRIES)
    raise AssertionError(f"symmetry {symmetry!r} is in SYMMETRIES but has no copies")


def endpoint_displacements(
    records: Iterable[Mapping[str, Any]],
    bev_range_m: Sequence[float],
    dynamic_labels: Sequence[int] = DYNAMIC_LABELS,
    frame: str = "ego",
    min_speed_mps: float = 1.0,
) -> np.ndarray:
    """``(N, 2)`` displacement at the last future step from the box centre (metres) of the
    agents of ``records`` (index records: ``gt_boxes (M, 9)`` x, y, z, w, l, h, yaw, vx, vy,
    ``gt_labels (M,)``, ``gt_future (M, T_f, 2)``, ``gt_future_valid (M, T_f)``) that are of a
    dynamic class, have a complete future and are centred inside ``bev_range_m = (x_min, x_max,
    y_min, y_max)`` (edges included: the agents the detection loss keeps,
    :func:`pipkit.models.bev.grid.inside_bev_range`).

    ``frame="ego"``: ego axes. ``frame="agent"``: each agent's frame
    (:func:`pipkit.models.motion.frame.agent_frame_yaw` of its GT velocity and yaw, with
    ``min_speed_mps``), the axes of a decoder with ``agent_frame``."""
    if frame not in FRAMES:
        raise ValueError(f"endpoint_displacements: frame must be ego or agent, got {frame!r}")
    out = [np.zeros((0, 2))]
    for rec in records:
        boxes = np.asarray(rec["gt_boxes"], np.float64).reshape(-1, 9)
        if len(boxes) == 0:
            continue
        labels = np.asarray(rec["gt_labels"]).reshape(-1)
        future = np.asarray(rec["gt_future"], np.float64).reshape(len(boxes), -1, 2)
        valid = np.asarray(rec["gt_future_valid"], bool).reshape(len(boxes), -1)
        inside = inside_bev_range(torch.from_numpy(boxes[:, :2]), bev_range_m).numpy()
        keep = np.isin(labels, list(dynamic_labels)) & valid.all(1) & inside
        shift = torch.from_numpy(future[keep, -1] - boxes[keep, :2])
        if frame == "agent":
            kept = torch.from_numpy(boxes[keep])
            shift = rotate_xy(shift, -agent_frame_yaw(kept[:, 7:9], kept[:, 6], min_speed_mps))
        out.append(shift.numpy())
    return np.concatenate(out)
