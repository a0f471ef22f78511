"""Why the map's ped crossings score AP ~0: what the head predicts near each GT crossing; a summary.

    python bench/diagnose_crossings.py CKPT                # 120 val samples
    python bench/diagnose_crossings.py CKPT --samples 240
    python bench/diagnose_crossings.py CKPT --split train   # the scenes it trained on

For every GT ped crossing in the map range: the chamfer distance (MapTR's, both resampled to 100
points) to the nearest predicted crossing at any score and that prediction's score; the label of
the best-scored prediction within 1.5 m of it at score >= --min-score; and for the predicted crossings above
--min-score, their size and the chamfer to the nearest GT crossing. Lengths and widths are spans
along a point set's principal axes. Run from the repository root or bench/.
"""

from __future__ import annotations

import argparse
from collections import Counter, defaultdict

import numpy as np
import torch

from pipkit.data.classes import MAP_CLASSES
from pipkit.diagnostics import checkpoint_and_data
from pipkit.errors import PipkitError
from pipkit.metrics.evaluator import batch_targets
from pipkit.metrics.functional.map_ap import MAPTR_NUM_SAMPLE_POINTS, pair_chamfer, resample_polylines
from pipkit.models.postprocess import Predictions, postprocess

CROSSING = MAP_CLASSES.index("ped_crossing")
NEAR_M = 1.5  # MapTR's loosest threshold


def chamfer_matrix(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """``(len(a), len(b))`` chamfer distances (m) of two sets of resampled polylines ``(n, P, 2)``."""
    if len(a) == 0 or len(b) == 0:
        return np.zeros((len(a), len(b)))
    ia, ib = np.meshgrid(np.arange(len(a)), np.arange(len(b)), indexing="ij")
    return pair_chamfer(a[ia.ravel()], b[ib.ravel()])[0].reshape(len(a), len(b))


def extent_m(poly: np.ndarray) -> tuple[float, float]:
    """Length and width (m) of a point set ``(N, 2)`` along its principal axes."""
    centred = poly - poly.mean(axis=0)
    _, _, axes = np.linalg.svd(centred, full_matrices=False)
    spans = np.ptp(centred @ axes.T, axis=0)
    return float(spans[0]), float(spans[1])


def score_sample(pred: Predictions, target: dict, min_score: float, stats: dict, labels_near: Counter) -> None:
    """Add one sample's GT crossings and predictions to ``stats`` (lists) and ``labels_near``."""
    gt = [np.asarray(pts, dtype=np.float64) for pts, label in zip(target["pts"], target["labels"].tolist(), strict=True)
          if label == CROSSING]
    gt_rs = resample_polylines(np.stack(gt), MAPTR_NUM_SAMPLE_POINTS) if gt else np.zeros((0, MAPTR_NUM_SAMPLE_POINTS, 2))
    pred_rs = resample_polylines(pred.map_pts.double().numpy(), MAPTR_NUM_SAMPLE_POINTS)
    labels, scores = pred.map_labels.numpy(), pred.map_scores.numpy()
    crossing, confident = labels == CROSSING, scores >= min_score
    cd_crossing = chamfer_matrix(gt_rs, pred_rs[crossing])  # (G, crossings predicted)
    cd_any = chamfer_matrix(gt_rs, pred_rs)  # (G, Q)
    for g, pts in enumerate(gt):
        length, width = extent_m(pts)
        stats["gt_length"].append(length)
        stats["gt_width"].append(width)
        if crossing.any():
            j = int(cd_crossing[g].argmin())
            stats["best_cd"].append(float(cd_crossing[g, j]))
            stats["best_score"].append(float(scores[crossing][j]))
        near = np.flatnonzero((cd_any[g] <= NEAR_M) & confident)
        labels_near[MAP_CLASSES[int(labels[near[scores[near].argmax()]])] if len(near) else "(none)"] += 1
    for pts in pred.map_pts[crossing & confident].double().numpy():
        length, width = extent_m(pts)
        stats["pred_length"].append(length)
        stats["pred_width"].append(width)
    if len(gt_rs):
        stats["pred_cd"] += chamfer_matrix(pred_rs[crossing & confident], gt_rs).min(axis=1).tolist()
    stats["gt_count"].append(len(gt))
    stats["pred_count"].append(int((crossing & confident).sum()))


def q(values: list[float]) -> str:
    """p10 / median / p90."""
    return " / ".join(f"{v:.2f}" for v in np.quantile(np.asarray(values), [0.1, 0.5, 0.9])) if values else "-"


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("ckpt")
    parser.add_argument("--split", default="val", choices=("train", "val"))
    parser.add_argument("--samples", type=int, default=120)
    parser.add_argument("--min-score", type=float, default=0.3)
    args = parser.parse_args()
    run = checkpoint_and_data(args.ckpt, [], batch_size=2)
    model, dm = run.model, run.datamodule
    loader = dm.dataloader(args.split, shuffle=True)
    stats: dict[str, list[float]] = defaultdict(list)
    labels_near: Counter = Counter()
    seen = 0
    with torch.no_grad():
        for batch in loader:
            preds = postprocess(model(batch), batch.meta)
            for pred, target in zip(preds, batch_targets(batch), strict=True):
                score_sample(pred, target["map"], args.min_score, stats, labels_near)
            seen += len(preds)
            if seen >= args.samples:
                break
    s = args.min_score
    best = np.asarray(stats["best_cd"])
    print(f"ped crossings of {args.ckpt}, {args.split}, {seen} samples: {sum(stats['gt_count'])} GT crossings "
          f"({np.mean(stats['gt_count']):.2f} a sample), {sum(stats['pred_count'])} predicted at score >= {s:g} "
          f"({np.mean(stats['pred_count']):.2f} a sample)")
    print(f"GT crossings, p10 / median / p90: length (m) {q(stats['gt_length'])}, width {q(stats['gt_width'])}")
    print(f"predicted crossings at score >= {s:g}: length (m) {q(stats['pred_length'])}, width {q(stats['pred_width'])}")
    print(f"per GT crossing, the nearest predicted crossing at any score: chamfer (m) {q(stats['best_cd'])}; "
          f"its score {q(stats['best_score'])}")
    for threshold_m in (0.5, 1.0, 1.5, 3.0):
        share = float((best <= threshold_m).sum()) / max(1, sum(stats["gt_count"]))
        print(f"  share of GT crossings with a predicted crossing within {threshold_m:g} m (any score): {share:.2f}")
    total = max(1, sum(labels_near.values()))
    print(f"per GT crossing, the label of the best-scored prediction within {NEAR_M:g} m at score >= {s:g}: "
          + ", ".join(f"{k} {v / total:.2f}" for k, v in labels_near.most_common()))
    print(f"predicted crossings at score >= {s:g}: chamfer to the nearest GT crossing (m) {q(stats['pred_cd'])}")


if __name__ == "__main__":
    try:
        main()
    except PipkitError as exc:  # a wrong checkpoint or option: one line, no traceback
        raise SystemExit(f"diagnose_crossings: {exc}") from None
