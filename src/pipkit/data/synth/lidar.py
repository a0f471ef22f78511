"""A small LIDAR_TOP sweep: points on the visible faces of objects plus ground rings.

Occlusion is tested in bird's-eye view (2D line of sight from the sensor, blocked by boxes
taller than 1.2 m). The same test gives each object's visible fraction, which becomes its
nuScenes visibility level. Points are returned in the LIDAR_TOP frame as (N, 5) float32
x, y, z, intensity, ring.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from pipkit.data.synth.render import BOX_FACES
from pipkit.geometry import invert_se3

OCCLUDER_MIN_HEIGHT_M = 1.2


@dataclass
class Sweep:
    """One sweep: ``points_lidar`` (N, 5) float32, and per queried object the number of
    points on it (M,) and the fraction of its sampled surface in line of sight (M,)."""

    points_lidar: np.ndarray
    num_pts: np.ndarray
    visible_frac: np.ndarray


def blocked(origin_xy: np.ndarray, targets_xy: np.ndarray, centres: np.ndarray, yaws: np.ndarray,
            half_lw: np.ndarray, stop_u: float = 0.97) -> np.ndarray:
    """(P, M) bool: segment origin -> target (first ``stop_u`` of it) crosses box m's
    footprint. ``centres`` (M, 2), ``yaws`` (M,), ``half_lw`` (M, 2) half length / width."""
    if len(centres) == 0 or len(targets_xy) == 0:
        return np.zeros((len(targets_xy), len(centres)), dtype=bool)
    c, s = np.cos(yaws), np.sin(yaws)

    def to_box(p: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        dx, dy = p[..., 0, None] - centres[:, 0], p[..., 1, None] - centres[:, 1]
        return dx * c + dy * s, -dx * s + dy * c

    ox, oy = to_box(origin_xy[None, :])  # (1, M)
    tx, ty = to_box(targets_xy)  # (P, M)
    dx, dy = tx - ox, ty - oy
    u0 = np.zeros_like(tx)
    u1 = np.full_like(tx, stop_u)
    ok = np.ones_like(tx, dtype=bool)
    hl, hw = half_lw[:, 0], half_lw[:, 1]
    for p, q in ((-dx, ox + hl), (dx, hl - ox), (-dy, oy + hw), (dy, hw - oy)):
        q = np.broadcast_to(q, p.shape)
        zero = np.abs(p) < 1e-12
        ok &= ~(zero & (q < 0))
        with np.errstate(divide="ignore", invalid="ignore"):
            r = np.where(zero, 0.0, q / np.where(zero, 1.0, p))
        u0 = np.where(~zero & (p < 0), np.maximum(u0, r), u0)
        u1 = np.where(~zero & (p > 0), np.minimum(u1, r), u1)
    return ok & (u0 <= u1)


def _surface_samples(corners: np.ndarray, sensor: np.ndarray, rng: np.random.Generator,
                     density: float = 1500.0, cap: int = 80) -> np.ndarray:
    """Random points (P, 3) on the faces of a box (corners (8, 3)) that face ``sensor``."""
    centre = corners.mean(axis=0)
    out = []
    best_face, best_n = None, -1.0
    for face in BOX_FACES:
        quad = corners[list(face)]
        fc = quad.mean(axis=0)
        normal = fc - centre
        to_sensor = sensor - fc
        dist = float(np.linalg.norm(to_sensor))
        cos = float(np.dot(normal, to_sensor)) / max(float(np.linalg.norm(normal)) * dist, 1e-9)
        if cos <= 0:
            continue
        area = float(np.linalg.norm(quad[1] - quad[0]) * np.linalg.norm(quad[3] - quad[0]))
        n = density * area * cos / dist ** 2
        if n > best_n:
            best_face, best_n = quad, n
        k = int(min(n, cap))
        if k > 0:
            uv = rng.random((k, 2))
            out.append(quad[0] + uv[:, :1] * (quad[1] - quad[0]) + uv[:, 1:] * (quad[3] - quad[0]))
    if not out and best_face is not None:  # far objects still get one return
        out.append(best_face.mean(axis=0, keepdims=True))
    return np.vstack(out)[:cap] if out else np.zeros((0, 3))


def sweep(global_from_lidar: np.ndarray, boxes: list[dict], query: list[int], n_ground: int,
          rng: np.random.Generator) -> Sweep:
    """Simulate one sweep. ``boxes``: dicts with ``corners`` (8, 3), ``xy``, ``yaw``,
    ``size_wlh`` (global); ``query``: indices of the boxes to count points for."""
    sensor = global_from_lidar[:3, 3]
    centres = np.array([b["xy"] for b in boxes]).reshape(-1, 2)
    yaws = np.array([b["yaw"] for b in boxes])
    half_lw = np.array([[b["size_wlh"][1] / 2, b["size_wlh"][0] / 2] for b in boxes]).reshape(-1, 2)
    tall = np.array([b["size_wlh"][2] > OCCLUDER_MIN_HEIGHT_M for b in boxes], dtype=bool)
    pts_all, num, vis = [], np.zeros(len(query), dtype=np.int64), np.zeros(len(query))
    cands = [_surface_samples(boxes[k]["corners"], sensor, rng) for k in query]
    owner = np.concatenate([np.full(len(c), qi) for qi, c in enumerate(cands)] + [np.zeros(0, dtype=int)])
    if len(owner):
        cand = np.vstack(cands)
        occ_idx = np.flatnonzero(tall)
        hit = blocked(sensor[:2], cand[:, :2], centres[occ_idx], yaws[occ_idx], half_lw[occ_idx])
        own = np.asarray(query)[owner]
        hit &= occ_idx[None, :] != own[:, None]  # an object does not hide itself
        seen = ~hit.any(axis=1)
        total = np.bincount(owner, minlength=len(query))
        num = np.bincount(owner, weights=seen, minlength=len(query)).astype(np.int64)
        vis = num / np.maximum(total, 1)
        pts_all.append(np.column_stack([cand[seen], rng.uniform(30, 90, int(seen.sum()))]))
    if n_ground > 0:
        pts_all.append(_ground_points(sensor, centres, yaws, half_lw, tall, n_ground, rng))
    world = np.vstack(pts_all) if pts_all else np.zeros((0, 4))
    lidar_from_global = invert_se3(global_from_lidar)
    local = world[:, :3] @ lidar_from_global[:3, :3].T + lidar_from_global[:3, 3]
    r = np.linalg.norm(local[:, :2], axis=1)
    ring = np.clip(np.round((np.degrees(np.arctan2(local[:, 2], np.maximum(r, 1e-3))) + 30.67) / 1.33), 0, 31)
    out = np.column_stack([local, world[:, 3], ring]).astype(np.float32)
    return Sweep(out, num, vis)


def _ground_points(sensor: np.ndarray, centres: np.ndarray, yaws: np.ndarray, half_lw: np.ndarray,
                   tall: np.ndarray, n_ground: int, rng: np.random.Generator) -> np.ndarray:
    """Ground returns (P, 4) x, y, z, intensity on rings of 3-45 m, minus occluded ones."""
    n_rings = 12
    per_ring = max(1, n_ground // n_rings)
    radii = np.geomspace(3.0, 45.0, n_rings)
    az = np.linspace(0, 2 * math.pi, per_ring, endpoint=False)
    rr, aa = np.meshgrid(radii, az + rng.uniform(0, 2 * math.pi / per_ring), indexing="ij")
    xy = np.column_stack([sensor[0] + (rr * np.cos(aa)).ravel(), sensor[1] + (rr * np.sin(aa)).ravel()])
    if len(centres):
        inside = _inside(xy, centres, yaws, half_lw).any(axis=1)
        shadow = blocked(sensor[:2], xy, centres[tall], yaws[tall], half_lw[tall]).any(axis=1)
        xy = xy[~inside & ~shadow]
    return np.column_stack([xy, np.zeros(len(xy)), rng.uniform(2, 20, len(xy))])


def _inside(xy: np.ndarray, centres: np.ndarray, yaws: np.ndarray, half_lw: np.ndarray) -> np.ndarray:
    """(P, M) bool: point p lies in box m's footprint."""
    dx, dy = xy[:, 0, None] - centres[:, 0], xy[:, 1, None] - centres[:, 1]
    c, s = np.cos(yaws), np.sin(yaws)
    return (np.abs(dx * c + dy * s) <= half_lw[:, 0]) & (np.abs(-dx * s + dy * c) <= half_lw[:, 1])
