"""How well an LSS checkpoint's lift knows depth, against the LIDAR_TOP points; a table.

    python bench/diagnose_depth.py CKPT                  # val split, 80 samples
    python bench/diagnose_depth.py CKPT --samples 240 --split train

Runs a checkpoint whose BEV encoder lifts with a depth distribution (``model/bev_encoder=lss``, with or
without ``depth_supervision``: the distribution is read either way) on samples read with
``data.lidar_depth=true``, and scores each feature cell that holds a LIDAR_TOP point against the
nearest one's depth bin, as the ``bev_depth`` term does (:func:`pipkit.losses.depth.depth_bin_targets`):
the cross-entropy (nats; a uniform distribution scores ln D), the share whose most likely bin is the
target's or within one bin of it, and the error of the expected depth (the distribution's mean) against
the target bin's centre, median and mean in metres. The last row is the error of one constant depth,
the median target, for scale. Samples are drawn with the fixed seed of :func:`pipkit.diagnostics.checkpoint_and_data`.
"""

from __future__ import annotations

import argparse
import math

import torch

from pipkit.diagnostics import checkpoint_and_data
from pipkit.errors import PipkitError
from pipkit.losses.depth import depth_bin_targets


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("ckpt")
    parser.add_argument("--split", default="val", choices=("train", "val"))
    parser.add_argument("--samples", type=int, default=80)
    parser.add_argument("--override", action="append", default=[], help="extra config override (repeatable)")
    args = parser.parse_args()
    run = checkpoint_and_data(args.ckpt, ["data.lidar_depth=true", *args.override], batch_size=2)
    model, dm = run.model, run.datamodule
    enc = model.bev_encoder
    if not hasattr(enc, "depths_m"):
        raise PipkitError(f"{args.ckpt}: its bev_encoder {type(enc).__name__} lifts without a depth distribution")
    enc.predicts_depth = True  # read the distribution the lift uses, supervised or not
    bins = enc.depth_bins_m
    centres = enc.depths_m.double()
    ce, top1, near1, err, depth = [], [], [], [], []
    seen = 0
    with torch.no_grad():
        for batch in dm.dataloader(args.split, shuffle=True):
            logits = model(batch).bev_depth_logits.double()  # (B, N_v, D, h, w)
            target, valid = depth_bin_targets(batch.gt_depth_uvd, logits.shape[1], logits.shape[-2:],
                                              tuple(batch.imgs.shape[-2:]), bins)
            cells = logits.permute(0, 1, 3, 4, 2)[valid]  # (S, D)
            k = target[valid]
            log_p = cells.log_softmax(-1)
            ce.append(-log_p.gather(1, k[:, None]).squeeze(1))
            best = cells.argmax(-1)
            top1.append((best == k).double())
            near1.append(((best - k).abs() <= 1).double())
            truth = centres[k]
            err.append((log_p.exp() @ centres - truth).abs())
            depth.append(truth)
            seen += len(batch)
            if seen >= args.samples:
                break
    ce_t, err_t, depth_t = torch.cat(ce), torch.cat(err), torch.cat(depth)
    constant = (depth_t - depth_t.median()).abs()
    d = len(centres)
    print(f"{args.ckpt}: {seen} {args.split} samples, {len(ce_t):,} feature cells with a LIDAR_TOP point, "
          f"{d} bins of {bins[2]:g} m from {bins[0]:g} m\n")
    print("| what | value |\n|---|---|")
    print(f"| cross-entropy (nats; uniform {math.log(d):.2f}) | {ce_t.mean():.3f} |")
    print(f"| most likely bin = target | {torch.cat(top1).mean():.3f} |")
    print(f"| most likely bin within 1 of target | {torch.cat(near1).mean():.3f} |")
    print(f"| expected depth error, median / mean (m) | {err_t.median():.2f} / {err_t.mean():.2f} |")
    print(f"| the median target depth ({depth_t.median():.1f} m) everywhere: error median / mean (m) | "
          f"{constant.median():.2f} / {constant.mean():.2f} |")


if __name__ == "__main__":
    main()
