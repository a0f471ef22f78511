"""The GT picture of a Sample: 6 camera views with projected 3D boxes and a BEV panel.

Everything is drawn from the :class:`~pipkit.data.types.Sample` itself (images,
``img_from_ego`` and GT in the current ego frame), so the picture shows exactly what a
model is given and asked to predict.
"""

from __future__ import annotations

import os
import tempfile
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np

from pipkit.data.classes import CAMERAS, DET_CLASSES, MAP_CLASSES
from pipkit.data.types import Sample
from pipkit.errors import PipkitError
from pipkit.viz.colors import BACKGROUND_BGR, EGO_BGR, TEXT_BGR, det_color, map_color

IMAGENET_MEAN_RGB = np.array([0.485, 0.456, 0.406], dtype=np.float32)
IMAGENET_STD_RGB = np.array([0.229, 0.224, 0.225], dtype=np.float32)

# nuScenes' usual 2 x 3 layout, by channel name.
CAMERA_GRID: tuple[tuple[str, ...], ...] = (
    ("CAM_FRONT_LEFT", "CAM_FRONT", "CAM_FRONT_RIGHT"),
    ("CAM_BACK_LEFT", "CAM_BACK", "CAM_BACK_RIGHT"),
)
# Box corner signs (x along length, y along width, z along height), bottom face first.
_CORNER_SIGNS = np.array(
    [[1, 1, -1], [1, -1, -1], [-1, -1, -1], [-1, 1, -1], [1, 1, 1], [1, -1, 1], [-1, -1, 1], [-1, 1, 1]],
    dtype=np.float64,
)
_EDGES = ((0, 1), (1, 2), (2, 3), (3, 0), (4, 5), (5, 6), (6, 7), (7, 4), (0, 4), (1, 5), (2, 6), (3, 7))


@dataclass(frozen=True)
class BEVView:
    """A BEV canvas: ego x up, ego y left, ``px_per_m`` pixels per metre."""

    range_m: tuple[float, float, float, float] = (-35.0, 35.0, -35.0, 35.0)  # x_min, x_max, y_min, y_max
    px_per_m: float = 8.0

    @property
    def size_hw(self) -> tuple[int, int]:
        x_min, x_max, y_min, y_max = self.range_m
        return int(round((x_max - x_min) * self.px_per_m)), int(round((y_max - y_min) * self.px_per_m))

    def to_px(self, xy_m: np.ndarray) -> np.ndarray:
        """Ego (..., 2) metres -> (..., 2) pixel (u, v)."""
        x_min, x_max, y_min, y_max = self.range_m
        u = (y_max - xy_m[..., 1]) * self.px_per_m
        v = (x_max - xy_m[..., 0]) * self.px_per_m
        return np.stack([u, v], axis=-1)


def box_corners(boxes: np.ndarray) -> np.ndarray:
    """(M, >=7) boxes (x, y, z, w, l, h, yaw) -> (M, 8, 3) corners in the same frame."""
    half = np.stack([boxes[:, 4], boxes[:, 3], boxes[:, 5]], axis=-1)[:, None, :] / 2.0  # (M, 1, 3): l, w, h
    local = _CORNER_SIGNS[None] * half
    cos, sin = np.cos(boxes[:, 6]), np.sin(boxes[:, 6])
    rot = np.zeros((len(boxes), 3, 3))
    rot[:, 0, 0], rot[:, 0, 1], rot[:, 1, 0], rot[:, 1, 1], rot[:, 2, 2] = cos, -sin, sin, cos, 1.0
    return np.einsum("mij,mkj->mki", rot, local) + boxes[:, None, :3]


def denormalize(img_chw: np.ndarray) -> np.ndarray:
    """(3, H, W) ImageNet-normalized RGB -> (H, W, 3) uint8 BGR."""
    rgb = img_chw.transpose(1, 2, 0) * IMAGENET_STD_RGB + IMAGENET_MEAN_RGB
    return np.ascontiguousarray((np.clip(rgb, 0.0, 1.0) * 255.0).astype(np.uint8)[..., ::-1])


def draw_boxes_in_camera(
    canvas: np.ndarray, corners_ego: np.ndarray, labels: np.ndarray, img_from_ego: np.ndarray, scale: float,
    thickness: int = 2, brightness: float = 1.0,
) -> None:
    """Draw (M, 8, 3) box corners into ``canvas`` with near-plane clipping of every edge
    (class colours scaled by ``brightness``: < 1 dims them, as for GT under predictions)."""
    near_m = 0.2
    homog = np.concatenate([corners_ego, np.ones(corners_ego.shape[:-1] + (1,))], axis=-1)
    proj = homog @ img_from_ego[:3].T  # (M, 8, 3): u*d, v*d, d
    for m in range(len(corners_ego)):
        if (proj[m, :, 2] <= near_m).all():
            continue
        color = tuple(int(c * brightness) for c in det_color(labels[m]))
        for a, b in _EDGES:
            pa, pb = proj[m, a], proj[m, b]
            if pa[2] <= near_m and pb[2] <= near_m:
                continue
            if pa[2] < near_m or pb[2] < near_m:  # move the hidden end onto the near plane
                t = (near_m - pa[2]) / (pb[2] - pa[2])
                clipped = pa + t * (pb - pa)
                pa, pb = (clipped, pb) if pa[2] < near_m else (pa, clipped)
            ua = (pa[:2] / pa[2] * scale).round().astype(int)
            ub = (pb[:2] / pb[2] * scale).round().astype(int)
            cv2.line(canvas, tuple(int(v) for v in ua), tuple(int(v) for v in ub), color, thickness, cv2.LINE_AA)


BoxLayer = tuple[np.ndarray, np.ndarray, int, float]
"""Boxes drawn into every camera: ``(boxes (M, >=7) ego frame, labels (M,), thickness px, brightness)``."""


def camera_grid(sample: Sample, frame: int, cam_width_px: int, layers: list[BoxLayer]) -> np.ndarray:
    """The 6 views of one history frame in a 2 x 3 grid, each box layer drawn in order into every view."""
    imgs = sample.imgs[frame].numpy()
    img_from_ego = sample.img_from_ego[frame].numpy().astype(np.float64)
    height, width = imgs.shape[-2:]
    scale = cam_width_px / width
    cam_h = int(round(height * scale))
    drawn = [(box_corners(b.astype(np.float64)) if len(b) else np.zeros((0, 8, 3)), labels, thickness, brightness)
             for b, labels, thickness, brightness in layers]
    rows = []
    for names in CAMERA_GRID:
        tiles = []
        for name in names:
            v = CAMERAS.index(name)
            tile = cv2.resize(denormalize(imgs[v]), (cam_width_px, cam_h), interpolation=cv2.INTER_LINEAR)
            for corners, labels, thickness, brightness in drawn:
                draw_boxes_in_camera(tile, corners, labels, img_from_ego[v], scale, thickness, brightness)
            cv2.putText(tile, name, (8, 22), cv2.FONT_HERSHEY_SIMPLEX, 0.6, TEXT_BGR, 2, cv2.LINE_AA)
            tiles.append(tile)
        rows.append(np.concatenate(tiles, axis=1))
    return np.concatenate(rows, axis=0)


def camera_panel(sample: Sample, frame: int = -1, cam_width_px: int = 480) -> np.ndarray:
    """The 6 views of one history frame (default: current) in a 2 x 3 grid, with GT boxes."""
    current = frame in (-1, len(sample.imgs) - 1)  # GT lives in the current frame
    layers = [(sample.gt_boxes.numpy(), sample.gt_labels.numpy(), 2, 1.0)] if current else []
    return camera_grid(sample, frame, cam_width_px, layers)


def draw_map(canvas: np.ndarray, view: BEVView, pts: np.ndarray, labels: np.ndarray, thickness: int = 2) -> None:
    """Polylines (Q, N_P, 2) in their map-class colours."""
    for line, label in zip(pts, labels, strict=False):
        cv2.polylines(canvas, [view.to_px(line).round().astype(np.int32)], False, map_color(label), thickness,
                      cv2.LINE_AA)


def draw_boxes(canvas: np.ndarray, view: BEVView, boxes: np.ndarray, labels: np.ndarray, thickness: int = 2) -> None:
    """Box footprints (M, >=7) with a heading tick, in class colours."""
    for box, label in zip(boxes.astype(np.float64), labels, strict=False):
        color = det_color(label)
        footprint = view.to_px(box_corners(box[None])[0, :4, :2]).round().astype(np.int32)
        cv2.polylines(canvas, [footprint], True, color, thickness, cv2.LINE_AA)
        tip = box[:2] + box[4] / 2 * np.array([np.cos(box[6]), np.sin(box[6])])
        nose = view.to_px(np.stack([box[:2], tip])).round().astype(int)
        cv2.line(canvas, tuple(nose[0]), tuple(nose[1]), color, thickness)


def draw_path(canvas: np.ndarray, view: BEVView, path_xy: np.ndarray, color: tuple[int, int, int],
              thickness: int = 1, dots: bool = True) -> None:
    """A trajectory (T, 2) from its first point, with a dot per step."""
    if len(path_xy) < 2:
        return
    px = view.to_px(path_xy).round().astype(np.int32)
    cv2.polylines(canvas, [px], False, color, thickness, cv2.LINE_AA)
    if dots:
        for p in px[1:]:
            cv2.circle(canvas, (int(p[0]), int(p[1])), 2, color, -1, cv2.LINE_AA)


def draw_ego(canvas: np.ndarray, view: BEVView) -> None:
    ego = view.to_px(box_corners(np.array([[0.0, 0.0, 0.0, 1.9, 4.6, 1.7, 0.0]]))[0, :4, :2])
    cv2.fillPoly(canvas, [ego.round().astype(np.int32)], EGO_BGR)


def bev_canvas(view: BEVView) -> np.ndarray:
    h, w = view.size_hw
    return np.full((h, w, 3), BACKGROUND_BGR, dtype=np.uint8)


def bev_panel(sample: Sample, view: BEVView | None = None) -> np.ndarray:
    """BEV of the GT: map polylines, boxes with heading, future trajectories, the ego car."""
    view = view or BEVView()
    canvas = bev_canvas(view)
    draw_map(canvas, view, sample.gt_map_pts.numpy(), sample.gt_map_labels.numpy())
    boxes = sample.gt_boxes.numpy().astype(np.float64)
    labels = sample.gt_labels.numpy()
    for box, label, fut, valid in zip(boxes, labels, sample.gt_future.numpy(), sample.gt_future_valid.numpy(), strict=False):
        draw_path(canvas, view, np.concatenate([box[None, :2], fut[valid]], axis=0), det_color(label))
    draw_boxes(canvas, view, boxes, labels)
    draw_ego(canvas, view)
    _legend(canvas)
    return canvas


def _legend(canvas: np.ndarray) -> None:
    y = 20
    for i, name in enumerate(MAP_CLASSES):
        cv2.line(canvas, (10, y - 5), (34, y - 5), map_color(i), 3)
        cv2.putText(canvas, name, (40, y), cv2.FONT_HERSHEY_SIMPLEX, 0.45, TEXT_BGR, 1, cv2.LINE_AA)
        y += 18
    for i, name in enumerate(DET_CLASSES):
        cv2.rectangle(canvas, (10, y - 11), (34, y - 1), det_color(i), -1)
        cv2.putText(canvas, name, (40, y), cv2.FONT_HERSHEY_SIMPLEX, 0.45, TEXT_BGR, 1, cv2.LINE_AA)
        y += 18


def render_sample_gt(sample: Sample, cam_width_px: int = 480) -> np.ndarray:
    """The whole GT picture (H, W, 3) uint8 BGR: camera grid left, BEV panel right, title on top."""
    cams = camera_panel(sample, cam_width_px=cam_width_px)
    bev = bev_panel(sample)
    bev = cv2.resize(bev, (int(round(bev.shape[1] * cams.shape[0] / bev.shape[0])), cams.shape[0]))
    body = np.concatenate([cams, bev], axis=1)
    title = np.full((36, body.shape[1], 3), BACKGROUND_BGR, dtype=np.uint8)
    meta = sample.meta
    text = f"{meta.get('scene_name', '?')}  sample {meta.get('sample_token', '?')}  GT: {len(sample.gt_boxes)} agents, "
    text += f"{len(sample.gt_map_pts)} map elements"
    cv2.putText(title, text, (10, 25), cv2.FONT_HERSHEY_SIMPLEX, 0.7, TEXT_BGR, 2, cv2.LINE_AA)
    return np.concatenate([title, body], axis=0)


def write_png(path: str | Path, image_bgr: np.ndarray) -> Path:
    """Write ``image_bgr`` as a PNG atomically (a failed write leaves no file behind)."""
    path = Path(path)
    if path.suffix.lower() != ".png":
        raise PipkitError(f"out={path}: the picture is written as PNG; give a path ending in .png")
    path.parent.mkdir(parents=True, exist_ok=True)
    ok, buf = cv2.imencode(".png", image_bgr)
    if not ok:
        raise PipkitError(f"{path}: could not encode the picture")
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=".tmp")
    try:
        with os.fdopen(fd, "wb") as fh:
            fh.write(buf.tobytes())
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise
    return path
