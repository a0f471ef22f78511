"""The figures of ``pipkit viz pred|attention|modes|scene``: predictions against the GT in the
cameras and the BEV, the motion-map attention of one agent, the endpoints of each mode query,
and a scene as a video (MP4 with OpenCV, GIF with Pillow)."""

from __future__ import annotations

import os
import tempfile
from pathlib import Path

import cv2
import numpy as np

from pipkit.data.types import Sample
from pipkit.errors import PipkitError
from pipkit.models.postprocess import Predictions
from pipkit.viz.colors import BACKGROUND_BGR, TEXT_BGR
from pipkit.viz.gt import (
    BEVView,
    camera_grid,
    draw_boxes,
    draw_ego,
    draw_path,
)
from pipkit.viz.pred import MODE_COLORS_BGR, gt_layer, prediction_panel

ATTENTION_BGR: tuple[tuple[int, int, int], ...] = ((0, 0, 255), (0, 128, 255), (0, 230, 255), (200, 255, 0))
"""Colours of the top attended map elements, strongest first."""


def _title(body: np.ndarray, text: str) -> np.ndarray:
    title = np.full((36, body.shape[1], 3), BACKGROUND_BGR, dtype=np.uint8)
    cv2.putText(title, text, (10, 25), cv2.FONT_HERSHEY_SIMPLEX, 0.7, TEXT_BGR, 2, cv2.LINE_AA)
    return np.concatenate([title, body], axis=0)


def _beside(left: np.ndarray, right: np.ndarray) -> np.ndarray:
    """``right`` scaled to ``left``'s height, to its right."""
    width = int(round(right.shape[1] * left.shape[0] / right.shape[0]))
    return np.concatenate([left, cv2.resize(right, (width, left.shape[0]), interpolation=cv2.INTER_AREA)], axis=1)


def camera_panel_pred(sample: Sample, pred: Predictions, score_threshold: float = 0.3,
                      cam_width_px: int = 480) -> np.ndarray:
    """The current frame's 6 views (2 x 3): GT boxes dim and thin, predicted boxes bright."""
    keep = pred.scores.numpy() >= score_threshold
    return camera_grid(sample, -1, cam_width_px, [
        (sample.gt_boxes.numpy(), sample.gt_labels.numpy(), 1, 0.5),
        (pred.boxes.numpy()[keep], pred.labels.numpy()[keep], 2, 1.0),
    ])


def render_prediction(sample: Sample, pred: Predictions, score_threshold: float = 0.3,
                      cam_width_px: int = 480) -> np.ndarray:
    """Cameras (predicted boxes bright, GT dim) left, the BEV prediction panel right, a title on top."""
    cams = camera_panel_pred(sample, pred, score_threshold, cam_width_px)
    body = _beside(cams, prediction_panel(sample, pred, score_threshold=score_threshold))
    meta = sample.meta
    n = int((pred.scores.numpy() >= score_threshold).sum())
    return _title(body, f"{meta.get('scene_name', '?')}  sample {meta.get('sample_token', '?')}  "
                        f"pred: {n} agents >= {score_threshold} (bright), GT: {len(sample.gt_boxes)} (dim)")


# ------------------------------------------------------------------ attention
def top_attended(attn_kn: np.ndarray, mask_n: np.ndarray | None = None, k: int = 4) -> tuple[np.ndarray, np.ndarray]:
    """The ``k`` map instances one agent attends to most.

    Args:
        attn_kn: ``(K, N_I)`` the agent's cross-attention weights per mode (or ``(N_I,)``).
        mask_n: ``(N_I,)`` bool, the instances the map filter kept (others never count).
        k: how many.

    Returns:
        ``(idx, weight)``: instance indices, strongest first, and their mode-averaged weight;
        fewer than ``k`` when fewer instances carry weight.
    """
    weights = np.asarray(attn_kn, dtype=np.float64)
    weights = weights.mean(axis=0) if weights.ndim == 2 else weights
    valid = weights > 0
    if mask_n is not None:
        valid &= np.asarray(mask_n, dtype=bool)
    order = [int(i) for i in np.argsort(-weights, kind="stable") if valid[i]][:k]
    idx = np.asarray(order, dtype=np.int64)
    return idx, weights[idx]


def attention_panel(sample: Sample, pred: Predictions, agent: int, map_pts: np.ndarray, attn_kn: np.ndarray,
                    mask_n: np.ndarray | None, top_k: int = 4, view: BEVView | None = None) -> np.ndarray:
    """BEV of one agent (prediction ``agent``): its modes, every map instance the interactor saw
    in grey (brightness by attention), the ``top_k`` strongest highlighted and numbered."""
    view = view or BEVView()
    canvas = gt_layer(sample, view)
    weights = np.asarray(attn_kn, dtype=np.float64).mean(axis=0)
    peak = float(weights.max()) if weights.size and weights.max() > 0 else 1.0
    for line, w in zip(map_pts, weights, strict=False):
        grey = int(70 + 110 * w / peak)
        cv2.polylines(canvas, [view.to_px(line).round().astype(np.int32)], False, (grey, grey, grey), 1, cv2.LINE_AA)
    idx, top_w = top_attended(attn_kn, mask_n, top_k)
    for rank, i in enumerate(idx):
        color = ATTENTION_BGR[rank % len(ATTENTION_BGR)]
        px = view.to_px(map_pts[i]).round().astype(np.int32)
        cv2.polylines(canvas, [px], False, color, 4, cv2.LINE_AA)
        mid = px[len(px) // 2]
        cv2.putText(canvas, f"{rank + 1}", (int(mid[0]) + 4, int(mid[1]) - 4), cv2.FONT_HERSHEY_SIMPLEX, 0.6, color,
                    2, cv2.LINE_AA)
    box = pred.boxes.numpy()[agent]
    if pred.trajs is not None:
        modes, scores = pred.trajs.numpy()[agent], pred.mode_scores.numpy()[agent]
        for rank, k in enumerate(np.argsort(-scores)):
            color = MODE_COLORS_BGR[rank % len(MODE_COLORS_BGR)]
            draw_path(canvas, view, np.concatenate([box[None, :2], modes[k]]), color, 2, dots=True)
    draw_boxes(canvas, view, box[None], pred.labels.numpy()[agent:agent + 1], thickness=3)
    draw_ego(canvas, view)
    y = 20
    cv2.putText(canvas, f"agent {agent} (score {float(pred.scores[agent]):.2f}): top-{top_k} map attention",
                (8, y), cv2.FONT_HERSHEY_SIMPLEX, 0.5, TEXT_BGR, 1, cv2.LINE_AA)
    for rank, w in enumerate(top_w):
        y += 18
        cv2.putText(canvas, f"{rank + 1}: instance {int(idx[rank])}  weight {w:.3f}", (8, y),
                    cv2.FONT_HERSHEY_SIMPLEX, 0.45, ATTENTION_BGR[rank % len(ATTENTION_BGR)], 1, cv2.LINE_AA)
    if not len(idx):
        cv2.putText(canvas, "no map instance kept by the filter for this agent", (8, y + 18),
                    cv2.FONT_HERSHEY_SIMPLEX, 0.45, TEXT_BGR, 1, cv2.LINE_AA)
    return canvas


# ------------------------------------------------------------------ modes
def mode_endpoints(preds: list[Predictions], score_threshold: float, heading: bool = True) -> np.ndarray:
    """``(N, K, 2)`` endpoint minus agent centre of every prediction scoring ``>= score_threshold``,
    per mode query; ``heading``: rotated into the agent's frame (x along its predicted yaw)."""
    out = []
    for pred in preds:
        if pred.trajs is None:
            raise PipkitError("viz modes: the checkpoint's model has no motion head (no trajectories)")
        keep = pred.scores.numpy() >= score_threshold
        boxes, trajs = pred.boxes.numpy()[keep].astype(np.float64), pred.trajs.numpy()[keep].astype(np.float64)
        rel = trajs[:, :, -1, :] - boxes[:, None, :2]  # (P, K, 2)
        if heading:
            cos, sin = np.cos(boxes[:, 6])[:, None], np.sin(boxes[:, 6])[:, None]
            rel = np.stack([cos * rel[..., 0] + sin * rel[..., 1], -sin * rel[..., 0] + cos * rel[..., 1]], -1)
        out.append(rel)
    return np.concatenate(out, axis=0) if out else np.zeros((0, 0, 2))


def modes_grid(endpoints: np.ndarray, num_modes: int, range_m: float = 40.0, panel_px: int = 360,
               title: str = "") -> np.ndarray:
    """One panel per mode query (agent at the centre, x forward = up), its endpoints as dots."""
    cols = min(num_modes, 3)
    rows = (num_modes + cols - 1) // cols
    view = BEVView(range_m=(-range_m, range_m, -range_m, range_m), px_per_m=panel_px / (2 * range_m))
    panels = []
    for k in range(num_modes):
        canvas = np.full((panel_px, panel_px, 3), BACKGROUND_BGR, dtype=np.uint8)
        c = panel_px // 2
        cv2.line(canvas, (c, 0), (c, panel_px), (80, 80, 80), 1)
        cv2.line(canvas, (0, c), (panel_px, c), (80, 80, 80), 1)
        for r_m in (10.0, 20.0, 30.0):
            if r_m < range_m:
                cv2.circle(canvas, (c, c), int(round(r_m * view.px_per_m)), (60, 60, 60), 1, cv2.LINE_AA)
        color = MODE_COLORS_BGR[k % len(MODE_COLORS_BGR)]
        pts = endpoints[:, k] if endpoints.size and k < endpoints.shape[1] else np.zeros((0, 2))
        for p in view.to_px(pts).round().astype(int):
            if 0 <= p[0] < panel_px and 0 <= p[1] < panel_px:
                cv2.circle(canvas, (int(p[0]), int(p[1])), 3, color, -1, cv2.LINE_AA)
        cv2.fillPoly(canvas, [np.array([[c, c - 8], [c - 5, c + 5], [c + 5, c + 5]], np.int32)], (0, 255, 0))
        cv2.putText(canvas, f"mode {k}: {len(pts)} endpoints", (8, 20), cv2.FONT_HERSHEY_SIMPLEX, 0.5, TEXT_BGR, 1,
                    cv2.LINE_AA)
        cv2.putText(canvas, f"+-{range_m:.0f} m, x forward (up)", (8, panel_px - 10), cv2.FONT_HERSHEY_SIMPLEX, 0.4,
                    TEXT_BGR, 1, cv2.LINE_AA)
        cv2.rectangle(canvas, (0, 0), (panel_px - 1, panel_px - 1), (120, 120, 120), 1)
        panels.append(canvas)
    while len(panels) < rows * cols:
        panels.append(np.full((panel_px, panel_px, 3), BACKGROUND_BGR, dtype=np.uint8))
    grid = np.concatenate([np.concatenate(panels[r * cols:(r + 1) * cols], axis=1) for r in range(rows)], axis=0)
    return _title(grid, title) if title else grid


# ------------------------------------------------------------------ videos
VIDEO_FORMATS = ("mp4", "gif")


def write_video(path: str | Path, frames: list[np.ndarray], fps: float = 2.0) -> Path:
    """Frames (H, W, 3) uint8 BGR, all one size, as ``.mp4`` (OpenCV, mp4v) or ``.gif`` (Pillow),
    written atomically."""
    path = Path(path)
    fmt = path.suffix.lower().lstrip(".")
    if fmt not in VIDEO_FORMATS:
        raise PipkitError(f"out={path}: a scene is written as {' or '.join(VIDEO_FORMATS)}; end the path in .mp4 or .gif")
    if not frames:
        raise PipkitError(f"{path}: no frames to write")
    if fps <= 0:
        raise PipkitError(f"fps={fps}: must be > 0")
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.stem}.", suffix=path.suffix)
    os.close(fd)
    try:
        if fmt == "mp4":
            _write_mp4(tmp, frames, fps)
        else:
            _write_gif(tmp, frames, fps)
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise
    return path


def _write_mp4(path: str, frames: list[np.ndarray], fps: float) -> None:
    h, w = frames[0].shape[:2]
    h2, w2 = h - h % 2, w - w % 2  # codecs want even sizes
    writer = cv2.VideoWriter(path, cv2.VideoWriter_fourcc(*"mp4v"), float(fps), (w2, h2))
    if not writer.isOpened():
        raise PipkitError(f"{path}: OpenCV cannot write mp4v video here; try format=gif")
    try:
        for frame in frames:
            writer.write(np.ascontiguousarray(frame[:h2, :w2]))
    finally:
        writer.release()


def _write_gif(path: str, frames: list[np.ndarray], fps: float) -> None:
    try:
        from PIL import Image
    except ImportError:
        raise PipkitError("format=gif needs Pillow: pip install pillow (or use format=mp4)") from None
    # a fast palette per frame (Pillow's default median cut is ~10x slower on large frames)
    images = [Image.fromarray(np.ascontiguousarray(f[..., ::-1])).quantize(
        colors=256, method=Image.Quantize.FASTOCTREE, dither=Image.Dither.NONE) for f in frames]
    images[0].save(path, format="GIF", save_all=True, append_images=images[1:], duration=int(round(1000 / fps)),
                   loop=0)
