"""How a checkpoint's detection scores separate boxes on a GT agent from the rest; a table.

    python bench/diagnose_scores.py CKPT                    # val split, 80 samples
    python bench/diagnose_scores.py CKPT --samples 240 --near-m 2

The post-processed detections of each sample (what `pipkit predict` writes and a picture draws:
the top 100 by score) are compared with its GT boxes centred inside the model's BEV range. A
detection within ``--near-m`` of a GT centre (centre distance, any class) is *near*, the others are
*far*. For each score threshold of ``THRESHOLDS`` the table gives the share of GT boxes with a near
detection at or above it (what a picture shows on the GT) and the far detections per sample at or
above it (what it shows elsewhere). Below it: quantiles of each GT's best near score, of the far
scores, of the class probability of the near detections and, where the head returns its heatmap
peak scores (heatmap-initialized queries without ``class_from_heatmap``), of their peaks: the score
is then the geometric mean of the two. The samples are drawn
with the fixed seed of ``diagnose_agents.py``, so two checkpoints see the same ones.
"""

from __future__ import annotations

import argparse

import torch
from diagnose_agents import checkpoint_and_data

from pipkit.errors import PipkitError
from pipkit.models.bev.grid import inside_bev_range
from pipkit.models.postprocess import postprocess

THRESHOLDS = (0.1, 0.15, 0.2, 0.25, 0.3, 0.4, 0.5)
QUANTILES = (0.5, 0.75, 0.9, 0.99)


def sample_scores(pred, gt_xy: torch.Tensor, near_m: float) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """``(best near score per GT (G,), far scores (F,), near mask over the detections (P,))``; a GT
    without a near detection gets 0."""
    if len(gt_xy) == 0:
        return torch.zeros(0), pred.scores, torch.zeros(len(pred.scores), dtype=torch.bool)
    near = torch.cdist(pred.boxes[:, :2], gt_xy) < near_m  # (P, G)
    best = torch.where(near, pred.scores[:, None], torch.zeros_like(near, dtype=pred.scores.dtype)).amax(0)
    is_near = near.any(1)
    return best, pred.scores[~is_near], is_near


def quantiles(x: torch.Tensor) -> str:
    return " / ".join(f"{v:.3f}" for v in x.quantile(torch.tensor(QUANTILES))) if len(x) else "-"


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("ckpt")
    parser.add_argument("--split", default="val", choices=("train", "val"))
    parser.add_argument("--samples", type=int, default=80)
    parser.add_argument("--near-m", type=float, default=2.0, help="centre distance (m) that counts as on a GT box")
    args = parser.parse_args()
    model, dm, _ = checkpoint_and_data(args.ckpt, [], batch_size=2)
    best, far, cls_near, peak_near = [], [], [], []
    seen = 0
    with torch.no_grad():
        for batch in dm.dataloader(args.split, shuffle=True):
            out = model(batch)
            cls_prob = out.det_logits[-1].sigmoid().amax(-1)  # (B, N_A)
            for b, pred in enumerate(postprocess(out, [{}] * len(batch.gt_boxes))):
                gt = batch.gt_boxes[b]
                gt_xy = gt[inside_bev_range(gt[:, :2], model.det_head.bev_range_m), :2]
                g, f, near = sample_scores(pred, gt_xy, args.near_m)
                best.append(g)
                far.append(f)
                cls_near.append(cls_prob[b, pred.query_index][near])
                if out.det_query_scores is not None:
                    peak_near.append(out.det_query_scores[b, pred.query_index][near].float())
            seen += len(batch.gt_boxes)
            if seen >= args.samples:
                break
    best_t, far_t = torch.cat(best), torch.cat(far)
    print(f"detection scores of {args.ckpt}, {args.split}, {seen} samples, {len(best_t)} GT boxes in the grid, "
          f"near = within {args.near_m:g} m of a GT centre")
    print("| score >= | GT with a near detection | far detections per sample |")
    print("|---|---|---|")
    for t in THRESHOLDS:
        print(f"| {t:g} | {(best_t >= t).float().mean().item():.2f} | {(far_t >= t).sum().item() / seen:.2f} |")
    print(f"quantiles {', '.join(f'{q:g}' for q in QUANTILES)}:")
    print(f"  best near score per GT:  {quantiles(best_t)}")
    print(f"  far detections' scores:  {quantiles(far_t)}")
    print(f"  near: class probability {quantiles(torch.cat(cls_near))}")
    if peak_near:
        print(f"  near: heatmap peak      {quantiles(torch.cat(peak_near))}")


if __name__ == "__main__":
    try:
        main()
    except PipkitError as exc:  # a wrong checkpoint or option: one line, no traceback
        raise SystemExit(f"diagnose_scores: {exc}") from None
