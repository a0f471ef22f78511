"""Does a checkpoint's pair of BEVs hold the GT velocity, read without any learnt parameter?

    python bench/probe_cost_volume.py CKPT                 # val, 120 samples, radius 3
    python bench/probe_cost_volume.py CKPT --radius 2 --samples 40

For the dynamic GT agents centred inside the BEV grid of the first ``--samples`` val samples
(the same seed-fixed ones as ``pipkit diagnose-agents``) it takes the cosine cost volume between the
current BEV and the aligned previous one at the agent's GT centre cell
(:func:`pipkit.models.ops.local_correlation`) and turns its argmax, and its softmax expectation
at a few temperatures, into a velocity (shift x cell / (0.5 s x the checkpoint's history stride), the sign of
:func:`pipkit.models.heads.velocity.shift_velocities_mps`). It prints, for agents faster than
5 m/s and for standing ones (< 0.5 m/s), the mean speed read, the cosine to the GT velocity and
the median error. The model must compare two frames (a det head velocity part that reads the history).

Where the det head reads velocity from a cost volume of its own (``velocity=cost_volume``, or a track over one), two
more rows read its shift logits at the same cells: their argmax and their softmax expectation
(the velocity map the head outputs), so the raw cosines' argmax against the head's argmax shows
what the learnt correction does to the peak (a demo run of 2026-12-17 23:44 UTC, fast agents'
GT centres, mean speeds: GT 7.06 m/s, the cosines' argmax 6.11, the head's argmax 4.44; docs/experiments.md).
"""

from __future__ import annotations

import argparse

import torch

from pipkit.data.classes import DYNAMIC_LABELS
from pipkit.diagnostics import checkpoint_and_data
from pipkit.losses.heatmap import centre_cells
from pipkit.models.bev.grid import inside_bev_range
from pipkit.models.heads.velocity import CostVolumeVelocity, shift_velocities_mps
from pipkit.models.ops import local_correlation

READERS = ("argmax", 0.02, 0.05, 0.1)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("ckpt")
    parser.add_argument("--samples", type=int, default=120)
    parser.add_argument("--radius", type=int, default=3)
    args = parser.parse_args()
    run = checkpoint_and_data(args.ckpt, [], batch_size=2)
    model, dm = run.model, run.datamodule
    if not getattr(model, "wants_history_bev", False):
        raise SystemExit(f"{args.ckpt}: the model does not compare two frames (its det head's velocity part reads no history)")
    bev_range = model.det_head.bev_range_m
    dynamic = torch.tensor(sorted(DYNAMIC_LABELS))
    own = next((m for m in model.det_head.velocity.modules() if isinstance(m, CostVolumeVelocity)), None)
    readers: list[object] = [*READERS, *(("head argmax", "head expectation") if own is not None else ())]
    read: dict[object, list[torch.Tensor]] = {r: [] for r in readers}
    gts: list[torch.Tensor] = []
    seen = 0
    with torch.no_grad():
        for batch in dm.dataloader("val", shuffle=True):
            bev, history = model.encode(batch)[:2]
            corr = local_correlation(bev.float(), history.float(), args.radius)
            table = shift_velocities_mps(args.radius, bev.shape[-2:], bev_range, 0.5 * model.history_stride)
            if own is not None:
                own_map, own_logits = own(bev, history)
                own_table = own.shift_velocities_mps(bev.shape[-2:])
            for b, boxes in enumerate(batch.gt_boxes):
                keep = inside_bev_range(boxes[:, :2], bev_range) & torch.isin(batch.gt_labels[b], dynamic)
                cell, inside = centre_cells(boxes[:, :2], bev.shape[-2:], bev_range)
                keep &= inside
                if not keep.any():
                    continue
                c = corr[b, :, cell[keep, 0], cell[keep, 1]].T  # (n, K)
                gts.append(boxes[keep, 7:9])
                for r in READERS:
                    read[r].append(table[c.argmax(-1)] if r == "argmax" else (c / r).softmax(-1) @ table)
                if own is not None:
                    rows, cols = cell[keep, 0], cell[keep, 1]
                    read["head argmax"].append(own_table[own_logits[b, :, rows, cols].argmax(0)])
                    read["head expectation"].append(own_map[b, :, rows, cols].T.float())
            seen += len(batch.gt_boxes)
            if seen >= args.samples:
                break
    gt = torch.cat(gts)
    speed = gt.norm(dim=-1)
    print(f"{len(gt)} dynamic GT agents in the grid, {seen} val samples ({args.ckpt}), radius {args.radius}")
    print("| agents | reader | speed read, mean (m/s) | GT speed, mean | cosine to GT, median | error, median (m/s) |")
    print("|---|---|---|---|---|---|")
    for name, rows in (("faster than 5 m/s", speed > 5.0), ("standing (< 0.5 m/s)", speed < 0.5)):
        for r in readers:
            v = torch.cat(read[r])[rows]
            cos = torch.nn.functional.cosine_similarity(v, gt[rows], dim=-1)
            reader = r if isinstance(r, str) else f"softmax, T = {r}"
            cos_text = f"{cos.median():.2f}" if name.startswith("faster") else "-"
            print(f"| {name} ({int(rows.sum())}) | {reader} | {v.norm(dim=-1).mean():.2f} | "
                  f"{speed[rows].mean():.2f} | {cos_text} | {(v - gt[rows]).norm(dim=-1).median():.2f} |")


if __name__ == "__main__":
    main()
