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
peak scores (heatmap-initialized queries), of their peaks: the score
is then the geometric mean of the two. Last, the look-alikes: how many detections lie near each
GT box, the class probability of its best and its second-best near detection, and, for a heatmap
head, how many distinct cells its queries start from (``model.det_head.queries.peak_mode``); and the GT
boxes without any near detection, by class and by the distance to their nearest neighbour; and the
classes of the near detections: how often their post-processed label and the decoder's most probable
class are that of the nearest GT, the
probability of that GT class and the sum of the class probabilities (a sum well above the top
class's probability means the head spreads a box over look-alike classes). The samples
are drawn with the fixed seed of :func:`pipkit.diagnostics.checkpoint_and_data`, so two checkpoints see the same ones.
"""

from __future__ import annotations

import argparse
import math

import torch

from pipkit.data.classes import DET_CLASSES
from pipkit.data.source import PIPData
from pipkit.diagnostics import checkpoint_and_data
from pipkit.errors import PipkitError
from pipkit.models.bev.grid import inside_bev_range
from pipkit.models.heads.det import DETRDetHead, heatmap_peaks
from pipkit.models.pip import PIP
from pipkit.models.postprocess import Predictions, postprocess

THRESHOLDS = (0.1, 0.15, 0.2, 0.25, 0.3, 0.4, 0.5)
QUANTILES = (0.5, 0.75, 0.9, 0.99)


def near_pairs(pred: Predictions, gt_xy: torch.Tensor, near_m: float) -> torch.Tensor:
    """``(P, G)``: detection p lies within ``near_m`` of GT centre g."""
    if len(gt_xy) == 0:
        return torch.zeros(len(pred.scores), 0, dtype=torch.bool)
    return torch.cdist(pred.boxes[:, :2], gt_xy) < near_m


def sample_scores(pred: Predictions, near: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """``(best near score per GT (G,), far scores (F,), near mask over the detections (P,))`` from
    :func:`near_pairs`; a GT without a near detection gets 0."""
    best = torch.where(near, pred.scores[:, None], torch.zeros_like(near, dtype=pred.scores.dtype))
    is_near = near.any(1)
    return (best.amax(0) if near.shape[1] else torch.zeros(0)), pred.scores[~is_near], is_near


def near_per_gt(near: torch.Tensor, cls_prob: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Per GT: ``(number of near detections (G,), class probability of the best near one (G,), of the
    second-best (G,))``, NaN where there is none; ``cls_prob (P,)`` is each detection's max class probability."""
    scored = torch.where(near, cls_prob[:, None], torch.full_like(near, -math.inf, dtype=cls_prob.dtype))
    top2 = torch.cat([scored, scored.new_full((2, near.shape[1]), -math.inf)]).topk(2, dim=0).values
    top2 = top2.masked_fill(top2.isinf(), math.nan)
    return near.sum(0), top2[0], top2[1]


def near_classes(
    pred: Predictions, gt_xy: torch.Tensor, gt_labels: torch.Tensor, near: torch.Tensor, class_probs: torch.Tensor
) -> tuple[torch.Tensor, ...]:
    """For each near detection (``near (P,)`` from :func:`sample_scores`), against its nearest GT: ``(the
    decoder's most probable class is the GT's (n,) bool, the probability of the GT's class (n,), the sum of
    its class probabilities (n,), its post-processed label is the GT's (n,) bool)``; ``class_probs (N_A, C)``
    are the decoder's, indexed by ``pred.query_index``."""
    if not near.any():
        return torch.zeros(0, dtype=torch.bool), torch.zeros(0), torch.zeros(0), torch.zeros(0, dtype=torch.bool)
    nearest = torch.cdist(pred.boxes[near, :2], gt_xy).argmin(1)
    labels = gt_labels[nearest].long()
    probs = class_probs[pred.query_index[near]]  # (n, C)
    return (probs.argmax(1) == labels, probs.gather(1, labels[:, None]).squeeze(1), probs.sum(1),
            pred.labels[near] == labels)


def quantiles(x: torch.Tensor) -> str:
    x = x[~x.isnan()]
    return " / ".join(f"{v:.3f}" for v in x.quantile(torch.tensor(QUANTILES))) if len(x) else "-"


def nearest_other_m(gt_xy: torch.Tensor) -> torch.Tensor:
    """``(G,)`` each GT centre's distance (m) to the nearest other GT centre of its sample (inf when alone)."""
    dist = torch.cdist(gt_xy, gt_xy)
    return dist.fill_diagonal_(float("inf")).amin(1) if len(gt_xy) else torch.zeros(0)


def collect(model: PIP, dm: PIPData, args: argparse.Namespace) -> tuple[dict[str, list], int]:
    """Per-sample results of the first ``args.samples`` samples, as lists of tensors by name."""
    acc: dict[str, list] = {k: [] for k in ("best", "far", "cls_near", "peak_near", "count", "first", "second",
                                            "label", "gap", "right", "p_gt", "p_sum", "label_right")}
    acc["cells"] = []
    head, seen = model.det_head, 0
    with torch.no_grad():
        for batch in dm.dataloader(args.split, shuffle=True):
            out = model(batch)
            class_probs = out.det_logits[-1].float().sigmoid()  # (B, N_A, C)
            cls_prob = class_probs.amax(-1)  # (B, N_A)
            for b, pred in enumerate(postprocess(out, [{}] * len(batch.gt_boxes))):
                inside = inside_bev_range(batch.gt_boxes[b][:, :2], head.bev_range_m)
                gt_xy = batch.gt_boxes[b][inside, :2]
                pairs = near_pairs(pred, gt_xy, args.near_m)
                g, f, near = sample_scores(pred, pairs)
                acc["best"].append(g)
                acc["far"].append(f)
                acc["cls_near"].append(cls_prob[b, pred.query_index][near])
                if out.det_query_scores is not None:
                    peak = out.det_query_scores[b, pred.query_index][near].float()
                    acc["peak_near"].append(peak.amax(-1) if peak.dim() == 2 else peak)  # every_class: the cell's best
                for key, value in zip(("count", "first", "second"),
                                      near_per_gt(pairs, cls_prob[b, pred.query_index]),
                                      strict=True):
                    acc[key].append(value)
                acc["label"].append(batch.gt_labels[b][inside])
                acc["gap"].append(nearest_other_m(gt_xy))
                for key, value in zip(("right", "p_gt", "p_sum", "label_right"), near_classes(
                        pred, gt_xy, batch.gt_labels[b][inside], near, class_probs[b]), strict=True):
                    acc[key].append(value)
            if out.det_heatmap is not None:
                picked, _ = heatmap_peaks(out.det_heatmap, head.num_queries, head.queries.nms_kernel,
                                          head.queries.peak_mode)
                acc["cells"].extend(len(set(row.tolist())) for row in picked)
            seen += len(batch.gt_boxes)
            if seen >= args.samples:
                break
    return acc, seen


def report(acc: dict[str, list], args: argparse.Namespace, seen: int, head: DETRDetHead) -> None:
    """Print the table and the quantiles of :func:`collect`'s results."""
    best_t, far_t = torch.cat(acc["best"]), torch.cat(acc["far"])
    print(f"detection scores of {args.ckpt}, {args.split}, {seen} samples, {len(best_t)} GT boxes in the grid, "
          f"near = within {args.near_m:g} m of a GT centre")
    print("| score >= | GT with a near detection | far detections per sample |")
    print("|---|---|---|")
    for t in THRESHOLDS:
        print(f"| {t:g} | {(best_t >= t).float().mean().item():.2f} | {(far_t >= t).sum().item() / seen:.2f} |")
    print(f"quantiles {', '.join(f'{q:g}' for q in QUANTILES)}:")
    print(f"  best near score per GT:  {quantiles(best_t)}")
    print(f"  far detections' scores:  {quantiles(far_t)}")
    print(f"  near: class probability {quantiles(torch.cat(acc['cls_near']))}")
    if acc["peak_near"]:
        print(f"  near: heatmap peak      {quantiles(torch.cat(acc['peak_near']))}")
    print(f"  per GT: best near class probability   {quantiles(torch.cat(acc['first']))}")
    print(f"  per GT: second near class probability {quantiles(torch.cat(acc['second']))}")
    n = torch.cat(acc["count"]).float()
    print(f"near detections per GT: mean {n.mean().item():.2f}; share with 0 / 1 / 2 / >= 3: "
          + " / ".join(f"{v:.2f}" for v in ((n == 0).float().mean(), (n == 1).float().mean(),
                                             (n == 2).float().mean(), (n >= 3).float().mean())))
    missed, labels, gap = n == 0, torch.cat(acc["label"]), torch.cat(acc["gap"])
    by_class = ", ".join(f"{DET_CLASSES[c]} {missed[labels == c].float().mean().item():.2f}"
                         for c in range(len(DET_CLASSES)) if (labels == c).any())
    print(f"GT without a near detection, by class: {by_class}")
    print(f"  nearest other GT (m), median: {gap[missed].median().item() if missed.any() else float('nan'):.1f} "
          f"without a near detection, {gap[~missed].median().item() if (~missed).any() else float('nan'):.1f} with one")
    right, label_right = torch.cat(acc["right"]).float(), torch.cat(acc["label_right"]).float()
    print(f"near detections labelled as the nearest GT: {label_right.mean().item():.2f} (post-processed), "
          f"{right.mean().item():.2f} (the decoder's top class); the decoder's "
          f"probability of the GT's class {quantiles(torch.cat(acc['p_gt']))}; "
          f"sum over the classes {quantiles(torch.cat(acc['p_sum']))}")
    if acc["cells"]:
        cells = acc["cells"]
        print(f"distinct cells of the {head.num_queries} queries (peak_mode {head.queries.peak_mode}): "
              f"mean {sum(cells) / len(cells):.1f}, min {min(cells)}, max {max(cells)}")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("ckpt")
    parser.add_argument("--split", default="val", choices=("train", "val"))
    parser.add_argument("--samples", type=int, default=80)
    parser.add_argument("--near-m", type=float, default=2.0, help="centre distance (m) that counts as on a GT box")
    args = parser.parse_args()
    run = checkpoint_and_data(args.ckpt, [], batch_size=2)
    model, dm = run.model, run.datamodule
    acc, seen = collect(model, dm, args)
    report(acc, args, seen, model.det_head)


if __name__ == "__main__":
    try:
        main()
    except PipkitError as exc:  # a wrong checkpoint or option: one line, no traceback
        raise SystemExit(f"diagnose_scores: {exc}") from None
