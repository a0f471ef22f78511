"""Hungarian matching of predictions to GT, per sample: 3D boxes and permutation-equivalent polylines.

Cost matrices are built vectorized in torch (no gradients); the assignment itself is scipy's
``linear_sum_assignment`` on CPU, one sample at a time; the returned indices live on the
input's device.

**Detection** (BEVFormer's protocol, 2D): ``cost = cls_weight * focal_cost + center_weight *
L1(x, y in metres) + box_weight * L1(z, log w, log l, log h, sin, cos)`` (velocity never
enters the cost; ``box_weight`` 0 by default).

**Map** (MapTR's protocol): GT polylines are first resampled to the head's N_P points
(:func:`resample_polylines`, evenly along the length, both ends kept). A GT element is
*closed* when its first point equals its last (ped_crossing, closed boundary rings); its
equivalent orders are every cyclic shift of the ring in both directions, ``2 (N_P - 1)`` of
them (:func:`polyline_orders`); an open polyline has its 2 directions. ``cost = cls_weight *
focal_cost + pts_weight * min over orders of mean over points of L1(x, y)``, with points
normalized to [0, 1] by ``map_range_m``; the minimizing order of each matched pair is returned
with the GT points in that order.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import NamedTuple

import torch
from scipy.optimize import linear_sum_assignment

from pipkit.losses.focal import focal_cost

CLOSED_ATOL_M = 1e-3
"""A GT polyline whose first and last points are closer than this (metres) is a closed ring."""


class DetMatch(NamedTuple):
    """One sample's detection assignment: prediction ``pred_idx[k]`` <-> GT ``gt_idx[k]`` (both (n,) long)."""

    pred_idx: torch.Tensor
    gt_idx: torch.Tensor


class MapMatch(NamedTuple):
    """One sample's map assignment.

    Attributes:
        pred_idx, gt_idx: ``(n,)`` long, matched prediction / GT instance.
        order_idx: ``(n,)`` long, index of the chosen equivalent order (see :func:`polyline_orders`;
            0 is the GT as given, resampled).
        gt_pts: ``(n, N_P, 2)`` the matched GT points resampled to N_P and put in the chosen
            order, metres, ego frame.
    """

    pred_idx: torch.Tensor
    gt_idx: torch.Tensor
    order_idx: torch.Tensor
    gt_pts: torch.Tensor


def hungarian(cost: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """Minimum-cost assignment of a ``(Q, G)`` cost matrix -> ``(row_idx, col_idx)`` long, min(Q, G) each.

    Non-finite costs are replaced by a large finite value so scipy never refuses the matrix.
    """
    device = cost.device
    if cost.numel() == 0:
        empty = torch.zeros(0, dtype=torch.long, device=device)
        return empty, empty.clone()
    c = torch.nan_to_num(cost.detach().float(), nan=1e8, posinf=1e8, neginf=-1e8).cpu().numpy()
    rows, cols = linear_sum_assignment(c)
    return torch.as_tensor(rows, dtype=torch.long, device=device), torch.as_tensor(cols, dtype=torch.long, device=device)


# ------------------------------------------------------------------------------------------ boxes
def encode_gt_boxes(gt_boxes: torch.Tensor) -> torch.Tensor:
    """GT ``(M, 9)`` (x, y, z, w, l, h, yaw, vx, vy) -> ``(M, 10)`` regression targets
    (x, y, z, log w, log l, log h, sin yaw, cos yaw, vx, vy)."""
    sizes = gt_boxes[:, 3:6].clamp(min=1e-3).log()
    yaw = gt_boxes[:, 6:7]
    return torch.cat([gt_boxes[:, :3], sizes, yaw.sin(), yaw.cos(), gt_boxes[:, 7:9]], dim=-1)


def encode_pred_boxes(boxes: torch.Tensor) -> torch.Tensor:
    """Decoded predictions ``(..., 10)`` (x, y, z, w, l, h, sin, cos, vx, vy) -> the encoding of
    :func:`encode_gt_boxes` (sizes to log sizes)."""
    return torch.cat([boxes[..., :3], boxes[..., 3:6].clamp(min=1e-6).log(), boxes[..., 6:]], dim=-1)


def det_cost_matrix(
    logits: torch.Tensor,
    boxes: torch.Tensor,
    gt_boxes: torch.Tensor,
    gt_labels: torch.Tensor,
    cls_weight: float = 2.0,
    center_weight: float = 0.25,
    box_weight: float = 0.0,
    alpha: float = 0.25,
    gamma: float = 2.0,
) -> torch.Tensor:
    """``(Q, M)`` matching cost of predictions ``logits (Q, C)``, ``boxes (Q, 10)`` (decoded)
    against ``gt_boxes (M, 9)``, ``gt_labels (M,)``; see the module docstring."""
    cost = cls_weight * focal_cost(logits, gt_labels, alpha, gamma)
    cost = cost + center_weight * torch.cdist(boxes[:, :2], gt_boxes[:, :2].to(boxes.dtype), p=1)
    if box_weight:
        pred = encode_pred_boxes(boxes)[:, 2:8]
        gt = encode_gt_boxes(gt_boxes.to(boxes.dtype))[:, 2:8]
        cost = cost + box_weight * torch.cdist(pred, gt, p=1)
    return cost


@torch.no_grad()
def match_detections(
    logits: torch.Tensor,
    boxes: torch.Tensor,
    gt_boxes: torch.Tensor,
    gt_labels: torch.Tensor,
    cls_weight: float = 2.0,
    center_weight: float = 0.25,
    box_weight: float = 0.0,
    alpha: float = 0.25,
    gamma: float = 2.0,
) -> DetMatch:
    """Hungarian assignment of one sample's ``(Q, C)`` / ``(Q, 10)`` predictions to its M GT boxes."""
    if gt_boxes.shape[0] == 0:
        empty = torch.zeros(0, dtype=torch.long, device=logits.device)
        return DetMatch(empty, empty.clone())
    cost = det_cost_matrix(logits, boxes, gt_boxes, gt_labels, cls_weight, center_weight, box_weight, alpha, gamma)
    return DetMatch(*hungarian(cost))


# -------------------------------------------------------------------------------------- polylines
def resample_polylines(pts: torch.Tensor, num_points: int) -> torch.Tensor:
    """Resample polylines ``(K, N, 2)`` to ``(K, num_points, 2)`` evenly spaced along their length.

    Both end points are kept, so a closed ring (first == last) stays closed. A degenerate
    (zero-length) polyline becomes ``num_points`` copies of its first point. Differentiable,
    vectorized over K.
    """
    k, n, _ = pts.shape
    if n == num_points:
        return pts
    if k == 0 or n < 2:
        return pts[:, :1].expand(k, num_points, 2).clone() if n else pts.new_zeros(k, num_points, 2)
    seg = (pts[:, 1:] - pts[:, :-1]).norm(dim=-1)  # (K, N-1)
    cum = torch.cat([seg.new_zeros(k, 1), seg.cumsum(-1)], dim=-1)  # (K, N)
    total = cum[:, -1:]  # (K, 1)
    targets = torch.linspace(0.0, 1.0, num_points, device=pts.device, dtype=pts.dtype)[None] * total
    idx = torch.searchsorted(cum.contiguous(), targets.contiguous(), right=True).clamp(1, n - 1) - 1  # segment
    start = cum.gather(1, idx)
    length = seg.gather(1, idx)
    t = torch.where(length > 0, (targets - start) / length.clamp(min=1e-12), torch.zeros_like(targets))
    t = t.clamp(0.0, 1.0).unsqueeze(-1)
    a = pts.gather(1, idx.unsqueeze(-1).expand(-1, -1, 2))
    b = pts.gather(1, (idx + 1).unsqueeze(-1).expand(-1, -1, 2))
    out = a + t * (b - a)
    out[:, -1] = pts[:, -1]  # exact end point (and exact closure)
    return out


def is_closed(pts: torch.Tensor, atol_m: float = CLOSED_ATOL_M) -> torch.Tensor:
    """``(K, N, 2)`` -> ``(K,)`` bool, first point == last point (within ``atol_m``)."""
    if pts.shape[1] < 3:
        return torch.zeros(pts.shape[0], dtype=torch.bool, device=pts.device)
    return (pts[:, 0] - pts[:, -1]).abs().amax(-1) <= atol_m


def order_indices(num_points: int, closed: bool, device: torch.device | None = None) -> torch.Tensor:
    """Point-index tables of the equivalent orders of one polyline: ``(S, N_P)`` long.

    Open: ``S = 2`` (as given, reversed). Closed (``pts[0] == pts[-1]``): the ``N_P - 1``
    distinct points of the ring, ``S = 2 (N_P - 1)``: row s < N_P - 1 starts at point s and goes
    forward, row ``N_P - 1 + s`` starts at point s and goes backward; the last index repeats
    the first, so every order is closed again. Row 0 is always the identity.
    """
    j = torch.arange(num_points, device=device)
    if not closed or num_points < 3:
        return torch.stack([j, j.flip(0)])
    m = num_points - 1
    s = torch.arange(m, device=device)[:, None]
    return torch.cat([(s + j) % m, (s - j) % m])


def polyline_orders(pts: torch.Tensor, closed: torch.Tensor | None = None) -> tuple[torch.Tensor, torch.Tensor]:
    """All equivalent orders of GT polylines.

    Args:
        pts: ``(K, N_P, 2)``.
        closed: ``(K,)`` bool; default :func:`is_closed`.

    Returns:
        ``(orders (K, S, N_P, 2), valid (K, S) bool)`` with ``S = 2 (N_P - 1)`` if any element
        is closed (else 2); rows of an open element beyond its 2 orders repeat order 0 and are
        marked invalid. Order indices follow :func:`order_indices`.
    """
    k, n, _ = pts.shape
    closed = is_closed(pts) if closed is None else closed.to(torch.bool)
    open_idx = order_indices(n, False, pts.device)
    if bool(closed.any()) and n >= 3:
        ring_idx = order_indices(n, True, pts.device)
        s = ring_idx.shape[0]
        open_idx = torch.cat([open_idx, open_idx[:1].expand(s - 2, -1)])
        idx = torch.where(closed[:, None, None], ring_idx[None], open_idx[None])  # (K, S, N)
        valid = closed[:, None] | (torch.arange(s, device=pts.device) < 2)[None]
    else:
        idx = open_idx[None].expand(k, -1, -1)
        valid = torch.ones(k, 2, dtype=torch.bool, device=pts.device)
    orders = pts[torch.arange(k, device=pts.device)[:, None, None], idx]
    return orders, valid


def map_cost_matrix(
    logits: torch.Tensor,
    pts_norm: torch.Tensor,
    gt_labels: torch.Tensor,
    gt_orders_norm: torch.Tensor,
    gt_valid: torch.Tensor,
    cls_weight: float = 2.0,
    pts_weight: float = 5.0,
    alpha: float = 0.25,
    gamma: float = 2.0,
) -> tuple[torch.Tensor, torch.Tensor]:
    """Map matching cost.

    Args:
        logits: ``(Q, C)``.
        pts_norm: ``(Q, N_P, 2)`` predicted points, normalized.
        gt_labels: ``(G,)``.
        gt_orders_norm: ``(G, S, N_P, 2)`` from :func:`polyline_orders`, normalized.
        gt_valid: ``(G, S)``.

    Returns:
        ``(cost (Q, G), best_order (Q, G) long)``: the point term is the minimum over valid
        orders of the mean over points of the L1 distance (x + y).
    """
    g, s, n, _ = gt_orders_norm.shape
    q = pts_norm.shape[0]
    dist = torch.cdist(pts_norm.reshape(q, n * 2), gt_orders_norm.reshape(g * s, n * 2).to(pts_norm.dtype), p=1)
    dist = (dist / n).view(q, g, s).masked_fill(~gt_valid[None], float("inf"))
    pts_cost, best_order = dist.min(dim=-1)
    cost = cls_weight * focal_cost(logits, gt_labels, alpha, gamma) + pts_weight * pts_cost
    return cost, best_order


def normalize_pts(pts_m: torch.Tensor, map_range_m: Sequence[float]) -> torch.Tensor:
    """Ego ``(..., 2)`` metres -> normalized to [0, 1] over ``map_range_m`` (x_min, x_max, y_min, y_max)."""
    x_min, x_max, y_min, y_max = (float(v) for v in map_range_m)
    lo = pts_m.new_tensor([x_min, y_min])
    size = pts_m.new_tensor([x_max - x_min, y_max - y_min])
    return (pts_m - lo) / size


@torch.no_grad()
def match_map(
    logits: torch.Tensor,
    pts_m: torch.Tensor,
    gt_pts_m: torch.Tensor,
    gt_labels: torch.Tensor,
    map_range_m: Sequence[float],
    cls_weight: float = 2.0,
    pts_weight: float = 5.0,
    alpha: float = 0.25,
    gamma: float = 2.0,
) -> MapMatch:
    """Hungarian assignment of one sample's map predictions to its GT elements.

    Args:
        logits: ``(Q, C)``; pts_m: ``(Q, N_P, 2)`` metres.
        gt_pts_m: ``(G, N_gt, 2)`` metres (closed elements have first == last); resampled to N_P.
        gt_labels: ``(G,)``.
        map_range_m: normalization range of the point cost.
    """
    q, n, _ = pts_m.shape
    device = logits.device
    if gt_pts_m.shape[0] == 0:
        empty = torch.zeros(0, dtype=torch.long, device=device)
        return MapMatch(empty, empty.clone(), empty.clone(), pts_m.new_zeros(0, n, 2))
    gt_pts_m = gt_pts_m.to(pts_m.dtype)
    closed = is_closed(gt_pts_m)
    orders, valid = polyline_orders(resample_polylines(gt_pts_m, n), closed)
    cost, best_order = map_cost_matrix(
        logits, normalize_pts(pts_m, map_range_m), gt_labels, normalize_pts(orders, map_range_m), valid,
        cls_weight, pts_weight, alpha, gamma,
    )
    pred_idx, gt_idx = hungarian(cost)
    order_idx = best_order[pred_idx, gt_idx]
    return MapMatch(pred_idx, gt_idx, order_idx, orders[gt_idx, order_idx])


__all__ = [
    "CLOSED_ATOL_M",
    "DetMatch",
    "MapMatch",
    "det_cost_matrix",
    "encode_gt_boxes",
    "encode_pred_boxes",
    "hungarian",
    "is_closed",
    "map_cost_matrix",
    "match_detections",
    "match_map",
    "normalize_pts",
    "order_indices",
    "polyline_orders",
    "resample_polylines",
]
