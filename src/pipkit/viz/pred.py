"""BEV pictures of predictions against the GT (the demo's and the W&B panels)."""

from __future__ import annotations

import cv2
import numpy as np

from pipkit.data.types import Sample
from pipkit.models.postprocess import Predictions
from pipkit.viz.colors import TEXT_BGR
from pipkit.viz.gt import BEVView, bev_canvas, draw_boxes, draw_ego, draw_map, draw_path

# One colour per mode (BGR), brightest for the best-scored mode after sorting.
MODE_COLORS_BGR: tuple[tuple[int, int, int], ...] = (
    (0, 0, 255), (0, 165, 255), (0, 255, 255), (0, 255, 0), (255, 255, 0), (255, 0, 255),
    (255, 128, 128), (128, 255, 128),
)

# The ranked modes of a prediction panel: red shades, apart from every map and box colour.
RANKED_MODE_BGR: tuple[tuple[int, int, int], ...] = ((0, 0, 255), (120, 110, 255), (190, 180, 255))
GT_FUTURE_BGR: tuple[int, int, int] = (255, 255, 255)


def _dim(canvas: np.ndarray, factor: float = 0.45) -> None:
    canvas[:] = (canvas.astype(np.float32) * factor).astype(np.uint8)


def gt_layer(sample: Sample, view: BEVView) -> np.ndarray:
    """The backdrop of a prediction panel: the GT map and boxes thick and dimmed, and on them each
    GT future in thin white with a dot per step (the spacing of the dots is the speed)."""
    canvas = bev_canvas(view)
    draw_map(canvas, view, sample.gt_map_pts.numpy(), sample.gt_map_labels.numpy(), thickness=3)
    boxes = sample.gt_boxes.numpy()
    draw_boxes(canvas, view, boxes, sample.gt_labels.numpy(), thickness=3)
    _dim(canvas)
    for box, fut, valid in zip(boxes, sample.gt_future.numpy(), sample.gt_future_valid.numpy(), strict=False):
        draw_path(canvas, view, np.concatenate([box[None, :2], fut[valid]]), GT_FUTURE_BGR, 1, dots=True)
    return canvas


def prediction_panel(
    sample: Sample,
    pred: Predictions,
    view: BEVView | None = None,
    score_threshold: float = 0.3,
    map_score_threshold: float = 0.3,
    max_modes: int = 3,
) -> np.ndarray:
    """GT (dimmed) under the predictions: map elements, boxes and each agent's ``max_modes``
    best-scored modes by colour, the best one drawn thicker (it is the one a reader compares with
    the GT future; six thin modes per agent hide it)."""
    view = view or BEVView()
    canvas = gt_layer(sample, view)
    keep_map = pred.map_scores.numpy() >= map_score_threshold
    draw_map(canvas, view, pred.map_pts.numpy()[keep_map], pred.map_labels.numpy()[keep_map], thickness=1)
    keep = pred.scores.numpy() >= score_threshold
    boxes = pred.boxes.numpy()[keep]
    if pred.trajs is not None:
        trajs = pred.trajs.numpy()[keep]
        mode_scores = pred.mode_scores.numpy()[keep]
        for box, modes, scores in zip(boxes, trajs, mode_scores, strict=False):
            ranked = list(enumerate(np.argsort(-scores)[:max_modes]))
            for rank, k in ranked[::-1]:  # the best mode last, on top
                color = RANKED_MODE_BGR[min(rank, len(RANKED_MODE_BGR) - 1)]
                draw_path(canvas, view, np.concatenate([box[None, :2], modes[k]]), color, 2 if rank == 0 else 1,
                          dots=False)
    draw_boxes(canvas, view, boxes, pred.labels.numpy()[keep], thickness=1)
    draw_ego(canvas, view)
    text = f"pred: {int(keep.sum())} agents >= {score_threshold}, {int(keep_map.sum())} map >= {map_score_threshold}"
    cv2.putText(canvas, text, (8, canvas.shape[0] - 10), cv2.FONT_HERSHEY_SIMPLEX, 0.5, TEXT_BGR, 1, cv2.LINE_AA)
    cv2.putText(canvas, "GT dim, GT future white (dot per step); best mode red, next 2 pink", (8, 20),
                cv2.FONT_HERSHEY_SIMPLEX, 0.45, TEXT_BGR, 1, cv2.LINE_AA)
    return canvas
