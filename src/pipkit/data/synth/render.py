"""Camera rig and OpenCV rendering of the synthetic world.

Cameras follow nuScenes: camera frame x right, y down, z forward; ``ego_from_cam`` is
the calibrated_sensor pose in the ego frame (x forward, y left, z up). The ground is
the z = 0 plane of the global frame. Objects are solid shaded cuboids drawn far to
near (painter's order); everything is clipped at a near plane before projection.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import cv2
import numpy as np
from pyquaternion import Quaternion

from pipkit.data.synth.network import Network
from pipkit.geometry import invert_se3

NEAR_M = 0.3
FAR_M = 90.0

# channel -> (translation in ego (m), yaw in ego (deg), focal px, principal point px) at 1600x900
RIG_1600: dict[str, tuple[tuple[float, float, float], float, float, tuple[float, float]]] = {
    "CAM_FRONT": ((1.70, 0.016, 1.51), 0.0, 1266.4, (816.3, 491.5)),
    "CAM_FRONT_RIGHT": ((1.55, -0.493, 1.50), -55.0, 1260.8, (808.0, 495.3)),
    "CAM_FRONT_LEFT": ((1.52, 0.495, 1.51), 55.0, 1272.6, (826.6, 479.8)),
    "CAM_BACK": ((0.028, 0.003, 1.58), 180.0, 809.2, (829.2, 481.8)),
    "CAM_BACK_LEFT": ((1.036, 0.485, 1.59), 110.0, 1256.7, (792.1, 492.8)),
    "CAM_BACK_RIGHT": ((1.015, -0.481, 1.56), -110.0, 1259.5, (807.3, 501.2)),
}
LIDAR_TRANSLATION = (0.943, 0.0, 1.84)
LIDAR_ROTATION = (math.sqrt(0.5), 0.0, 0.0, -math.sqrt(0.5))  # lidar x right, y forward

# RGB colours
CLASS_RGB: dict[str, tuple[int, int, int]] = {
    "car": (220, 30, 30),
    "truck": (255, 140, 0),
    "construction_vehicle": (139, 90, 43),
    "bus": (30, 80, 240),
    "trailer": (130, 50, 200),
    "barrier": (255, 200, 150),
    "motorcycle": (0, 210, 210),
    "bicycle": (30, 200, 30),
    "pedestrian": (230, 30, 230),
    "traffic_cone": (255, 255, 40),
}
SKY_TOP_RGB, SKY_HORIZON_RGB = (90, 140, 210), (190, 210, 230)
TERRAIN_RGB, WALKWAY_RGB, ROAD_RGB = (96, 110, 82), (165, 160, 150), (72, 72, 76)
WHITE_RGB, YELLOW_RGB = (235, 235, 235), (225, 180, 40)
FACE_SHADE = (0.95, 0.55, 0.75, 0.75, 1.0)  # front, back, left, right, top


@dataclass(frozen=True)
class Camera:
    """One calibrated camera: ``ego_from_cam`` (4, 4) and ``intrinsic`` (3, 3) at the image size."""

    channel: str
    ego_from_cam: np.ndarray
    intrinsic: np.ndarray
    width: int
    height: int

    @property
    def rotation_wxyz(self) -> list[float]:
        q = Quaternion(matrix=self.ego_from_cam[:3, :3], atol=1e-6)
        return [float(v) for v in q.elements]


def camera_rig(width: int, height: int) -> list[Camera]:
    """The six nuScenes cameras with intrinsics scaled from 1600x900 to ``width`` x ``height``."""
    sx, sy = width / 1600.0, height / 900.0
    rig = []
    for channel, (t, yaw_deg, f, (cx, cy)) in RIG_1600.items():
        psi = math.radians(yaw_deg)
        rot = np.column_stack([[math.sin(psi), -math.cos(psi), 0.0], [0.0, 0.0, -1.0],
                               [math.cos(psi), math.sin(psi), 0.0]])
        ego_from_cam = np.eye(4)
        ego_from_cam[:3, :3] = rot
        ego_from_cam[:3, 3] = t
        k = np.array([[f * sx, 0.0, cx * sx], [0.0, f * sy, cy * sy], [0.0, 0.0, 1.0]])
        rig.append(Camera(channel, ego_from_cam, k, width, height))
    return rig


def bgr(rgb: tuple[int, int, int], factor: float = 1.0) -> tuple[int, int, int]:
    return (int(rgb[2] * factor), int(rgb[1] * factor), int(rgb[0] * factor))


def clip_near(pts_cam: np.ndarray, near_m: float = NEAR_M) -> np.ndarray:
    """Sutherland-Hodgman clip of a polygon (K, 3) in camera coordinates to z >= near_m."""
    inside = pts_cam[:, 2] >= near_m
    if inside.all():
        return pts_cam
    if not inside.any():
        return pts_cam[:0]
    out = []
    k = len(pts_cam)
    for a in range(k):
        p, q = pts_cam[a], pts_cam[(a + 1) % k]
        pin, qin = p[2] >= near_m, q[2] >= near_m
        if pin:
            out.append(p)
        if pin != qin:
            t = (near_m - p[2]) / (q[2] - p[2])
            out.append(p + t * (q - p))
    return np.asarray(out)


def project(pts_cam: np.ndarray, intrinsic: np.ndarray) -> np.ndarray:
    """Pixel coordinates (K, 2) of camera points (K, 3) with z > 0."""
    uvw = pts_cam @ intrinsic.T
    return uvw[:, :2] / uvw[:, 2:3]


def _fill(img: np.ndarray, polys_px: list[np.ndarray], color: tuple[int, int, int]) -> None:
    if polys_px:
        cv2.fillPoly(img, [np.round(p * 4).astype(np.int32) for p in polys_px], color, cv2.LINE_8, shift=2)


@dataclass
class PolygonGroup:
    """Ground polygons of one colour: outlines (each (K, 2), global) with bboxes (P, 4)."""

    polys: list[np.ndarray]
    bboxes: np.ndarray
    rgb: tuple[int, int, int]


@dataclass
class QuadGroup:
    """Small ground quads of one colour (markings): corners (Q, 4, 2), centres (Q, 2)."""

    quads: np.ndarray
    centres: np.ndarray
    rgb: tuple[int, int, int]


def _polygon_group(polys: list[np.ndarray], rgb: tuple[int, int, int]) -> PolygonGroup:
    boxes = np.array([[p[:, 0].min(), p[:, 1].min(), p[:, 0].max(), p[:, 1].max()] for p in polys])
    return PolygonGroup(polys, boxes.reshape(-1, 4), rgb)


def _strip_quads(a: np.ndarray, b: np.ndarray, width_m: float, dash_m: float, gap_m: float) -> list[np.ndarray]:
    """Quads (4, 2) of a (dashed when gap_m > 0) painted line from ``a`` to ``b``."""
    length = float(np.linalg.norm(b - a))
    if length < 1e-6:
        return []
    d = (b - a) / length
    n = np.array([-d[1], d[0]]) * width_m / 2
    out, s = [], 0.0
    while s < length:
        e = min(s + dash_m, length)
        p, q = a + d * s, a + d * e
        out.append(np.array([p - n, q - n, q + n, p + n]))
        s = e + gap_m
    return out


def _marking_quads(net: Network) -> tuple[list[np.ndarray], list[np.ndarray]]:
    """White (lane dividers, kerb edge lines, zebra stripes) and yellow (road divider) quads."""
    white, yellow = [], []
    for line in net.lane_dividers:
        white += _strip_quads(line[0], line[1], 0.15, 3.0, 5.0)
    for div in net.road_dividers:
        a, b = div["points"]
        d = (b - a) / max(float(np.linalg.norm(b - a)), 1e-6)
        n = np.array([-d[1], d[0]])
        for side in (-0.15, 0.15):
            yellow += _strip_quads(a + n * side, b + n * side, 0.12, 5.0, 0.0)
    for rb in net.road_blocks:
        p = rb["polygon"]  # start, end, end + right * half, start + right * half
        d = (p[1] - p[0]) / max(float(np.linalg.norm(p[1] - p[0])), 1e-6)
        inset = (p[3] - p[0]) / max(float(np.linalg.norm(p[3] - p[0])), 1e-6) * 0.3
        white += _strip_quads(p[3] - inset, p[2] - inset, 0.15, 5.0, 0.0)
    for cr in net.crossings:
        a, b = cr.ends
        across = (b - a) / float(np.linalg.norm(b - a))
        along = np.array([across[1], -across[0]])
        c = cr.polygon.mean(axis=0)
        half_road = float(np.linalg.norm(cr.polygon[3] - cr.polygon[0])) / 2
        for off in np.arange(-half_road + 0.5, half_road - 0.3, 1.0):
            m = c + across * off
            white += _strip_quads(m - along * 1.6, m + along * 1.6, 0.5, 10.0, 0.0)
    return white, yellow


@dataclass
class GroundLayers:
    """What the cameras see of a map, in drawing order."""

    polygons: list[PolygonGroup]
    quads: list[QuadGroup]


def ground_layers(net: Network) -> GroundLayers:
    """Pre-compute the drawable ground of ``net`` (done once per map and process)."""
    outer = [np.asarray(b.exterior.coords)[:-1] for b in net.blocks]
    inner = []
    for b in net.blocks:
        shrunk = b.buffer(-4.0, join_style=2)
        if not shrunk.is_empty and shrunk.geom_type == "Polygon":
            inner.append(np.asarray(shrunk.exterior.coords)[:-1])
    roads = [s["polygon"] for s in net.road_segments]
    white, yellow = _marking_quads(net)
    quads = [QuadGroup(np.asarray(q), np.asarray(q).mean(axis=1), rgb) for q, rgb in
             ((white, WHITE_RGB), (yellow, YELLOW_RGB)) if q]
    return GroundLayers([_polygon_group(outer, WALKWAY_RGB), _polygon_group(inner, TERRAIN_RGB),
                         _polygon_group(roads, ROAD_RGB)], quads)


def background(width: int, height: int, horizon_px: float) -> np.ndarray:
    """Sky gradient above the horizon row, terrain colour below; (H, W, 3) uint8 BGR."""
    img = np.empty((height, width, 3), dtype=np.uint8)
    rows = np.arange(height, dtype=np.float64)
    t = np.clip(rows / max(horizon_px, 1.0), 0.0, 1.0)[:, None]
    sky = (1 - t) * np.array(bgr(SKY_TOP_RGB)) + t * np.array(bgr(SKY_HORIZON_RGB))
    img[:] = sky[:, None, :].astype(np.uint8)
    img[int(max(0, math.ceil(horizon_px))):] = bgr(TERRAIN_RGB)
    return img


def box_corners(x: float, y: float, yaw: float, size_wlh: tuple[float, float, float]) -> np.ndarray:
    """Corners (8, 3) of a box standing on the ground: bottom 4 then top 4; each ring is
    front-left, front-right, back-right, back-left."""
    w, length, h = size_wlh
    local = np.array([[length / 2, w / 2], [length / 2, -w / 2], [-length / 2, -w / 2], [-length / 2, w / 2]])
    c, s = math.cos(yaw), math.sin(yaw)
    xy = local @ np.array([[c, s], [-s, c]]) + [x, y]
    bottom = np.column_stack([xy, np.zeros(4)])
    top = np.column_stack([xy, np.full(4, h)])
    return np.vstack([bottom, top])


# faces as corner indices, in FACE_SHADE order: front, back, left, right, top
BOX_FACES: tuple[tuple[int, int, int, int], ...] = (
    (0, 1, 5, 4), (2, 3, 7, 6), (3, 0, 4, 7), (1, 2, 6, 5), (4, 5, 6, 7),
)


def _draw_ground(img: np.ndarray, cam: Camera, cam_from_global: np.ndarray, cam_xy: np.ndarray,
                 layers: GroundLayers) -> None:
    rot, t = cam_from_global[:3, :3], cam_from_global[:3, 3]
    for group in layers.polygons:
        b = group.bboxes
        near = (b[:, 0] - FAR_M < cam_xy[0]) & (b[:, 2] + FAR_M > cam_xy[0]) & \
               (b[:, 1] - FAR_M < cam_xy[1]) & (b[:, 3] + FAR_M > cam_xy[1])
        idx = np.flatnonzero(near)
        if not len(idx):
            continue
        pts = np.vstack([group.polys[k] for k in idx]) @ rot[:, :2].T + t
        starts = np.cumsum([0] + [len(group.polys[k]) for k in idx])
        z_max = np.maximum.reduceat(pts[:, 2], starts[:-1])
        z_min = np.minimum.reduceat(pts[:, 2], starts[:-1])
        polys = []
        for n in np.flatnonzero(z_max >= NEAR_M):
            poly = pts[starts[n]:starts[n + 1]]
            poly = poly if z_min[n] >= NEAR_M else clip_near(poly)
            if len(poly) >= 3:
                polys.append(project(poly, cam.intrinsic))
        _fill(img, polys, bgr(group.rgb))
    for group in layers.quads:
        sel = np.linalg.norm(group.centres - cam_xy, axis=1) < 60.0
        if not sel.any():
            continue
        pts = group.quads[sel] @ rot[:, :2].T + t  # (Q, 4, 3)
        z = pts[..., 2]
        full = (z >= NEAR_M).all(axis=1)
        polys = list(project(pts[full].reshape(-1, 3), cam.intrinsic).reshape(-1, 4, 2))
        for k in np.flatnonzero(~full & (z >= NEAR_M).any(axis=1)):
            clipped = clip_near(pts[k])
            if len(clipped) >= 3:
                polys.append(project(clipped, cam.intrinsic))
        _fill(img, polys, bgr(group.rgb))


_FACE_IDX = np.array(BOX_FACES)


def _draw_boxes(img: np.ndarray, cam: Camera, cam_from_global: np.ndarray, cam_pos: np.ndarray,
                boxes: list[tuple[str, np.ndarray]]) -> None:
    """Solid cuboids far to near; ``boxes`` holds (class, corners (8, 3) global)."""
    if not boxes:
        return
    corners = np.stack([b[1] for b in boxes])  # (B, 8, 3)
    rot, t = cam_from_global[:3, :3], cam_from_global[:3, 3]
    cam_pts = corners @ rot.T + t
    z = cam_pts[..., 2]
    front = z >= NEAR_M
    uv = cam_pts[..., :2] / np.maximum(z, NEAR_M)[..., None] * cam.intrinsic[[0, 1], [0, 1]] + \
        cam.intrinsic[[0, 1], [2, 2]]
    all_front = front.all(axis=1)
    off = all_front & ((uv[..., 0] < 0).all(1) | (uv[..., 0] > cam.width).all(1) | (uv[..., 1] < 0).all(1) |
                       (uv[..., 1] > cam.height).all(1))
    keep = front.any(axis=1) & ~off
    centres = corners.mean(axis=1)
    face_c = corners[:, _FACE_IDX].mean(axis=2)  # (B, 5, 3)
    facing = np.einsum("bfk,bfk->bf", face_c - centres[:, None], face_c - cam_pos) < 0
    dist = np.linalg.norm(centres - cam_pos, axis=1)
    for k in np.flatnonzero(keep)[np.argsort(-dist[keep], kind="stable")]:
        cls = boxes[k][0]
        for f in np.flatnonzero(facing[k]):
            face = _FACE_IDX[f]
            if all_front[k]:
                px = uv[k, face]
            else:
                pts = clip_near(cam_pts[k, face])
                if len(pts) < 3:
                    continue
                px = project(pts, cam.intrinsic)
            _fill(img, [px], bgr(CLASS_RGB[cls], FACE_SHADE[f]))


def render_camera(cam: Camera, global_from_ego: np.ndarray, layers: GroundLayers,
                  boxes: list[tuple[str, np.ndarray]], bg: np.ndarray) -> np.ndarray:
    """One BGR image (H, W, 3) uint8 seen by ``cam`` with the ego at ``global_from_ego``."""
    global_from_cam = global_from_ego @ cam.ego_from_cam
    cam_from_global = invert_se3(global_from_cam)
    cam_pos = global_from_cam[:3, 3]
    img = bg.copy()
    _draw_ground(img, cam, cam_from_global, cam_pos[:2], layers)
    _draw_boxes(img, cam, cam_from_global, cam_pos, boxes)
    return img
