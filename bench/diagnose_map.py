"""How close a trained checkpoint's vectorized map comes to the GT, and how smooth its dividers are.

    python bench/diagnose_map.py CKPT                  # val split, 120 samples
    python bench/diagnose_map.py CKPT --samples 40 --split train
    python bench/diagnose_map.py CKPT --samples 240 --turned-deg 20   # straight and turned roads apart

On the same samples as ``diagnose_agents.py`` (its fixed seed and data set-up) it prints the map AP
under MapTR's chamfer thresholds (0.5, 1.0, 1.5 m, the in-loop ``val/map_mAP``) and under lenient
ones (1, 2, 3 m), which still separate checkpoints whose polylines lie a metre or two off, as the
demo's do; and, for the predicted dividers scored at least ``--min-score`` (the pictures' 0.3), the
turn between consecutive segments in degrees: a straight GT lane turns by 0, a jagged prediction by
tens of degrees at most of its points. With ``--turned-deg D`` the AP is also given apart for the
samples whose GT dividers lie less and at least D degrees off the ego's axes
(:func:`road_angles.off_axis_deg`): where the ego turns, a map drawn along the ego's own axes
scores on the straight samples only.
"""

from __future__ import annotations

import argparse
import math
from collections import Counter

import torch
from diagnose_agents import checkpoint_and_data
from road_angles import off_axis_deg

from pipkit.errors import PipkitError
from pipkit.metrics.evaluator import batch_targets
from pipkit.metrics.map_ap import MapAP
from pipkit.models.postprocess import postprocess

DIVIDER = 0  # pipkit.data.classes.MAP_CLASSES[0]
LENIENT_M = (1.0, 2.0, 3.0)


def segment_turns_deg(pts: torch.Tensor) -> torch.Tensor:
    """``(M, N, 2)`` polylines -> ``(M * (N - 2),)`` absolute turns (degrees, in [0, 180]) between
    consecutive segments."""
    if pts.shape[0] == 0 or pts.shape[1] < 3:
        return torch.zeros(0)
    seg = pts[:, 1:] - pts[:, :-1]
    angle = torch.atan2(seg[..., 1], seg[..., 0])
    turn = (angle[:, 1:] - angle[:, :-1] + math.pi) % (2 * math.pi) - math.pi
    return turn.abs().flatten() * 180.0 / math.pi


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("ckpt")
    parser.add_argument("--split", default="val", choices=("train", "val"))
    parser.add_argument("--samples", type=int, default=120)
    parser.add_argument("--min-score", type=float, default=0.3)
    parser.add_argument("--turned-deg", type=float, default=None,
                        help="also score the samples with roads less and at least this far off the ego axes apart")
    args = parser.parse_args()
    model, dm, _ = checkpoint_and_data(args.ckpt, [], batch_size=2)
    loader = dm.dataloader(args.split, shuffle=True)
    strict, lenient = MapAP(), MapAP(thresholds_m=LENIENT_M)
    by_angle = {group: (MapAP(), MapAP(thresholds_m=LENIENT_M)) for group in ("straight", "turned")}
    counts = Counter()
    turns: list[torch.Tensor] = []
    seen = 0
    with torch.no_grad():
        for batch in loader:
            preds = postprocess(model(batch), batch.meta)
            targets = [t["map"] for t in batch_targets(batch)]
            maps = [{"pts": p.map_pts, "scores": p.map_scores, "labels": p.map_labels} for p in preds]
            strict.update(maps, targets)
            lenient.update(maps, targets)
            if args.turned_deg is not None:
                for m, t in zip(maps, targets, strict=True):
                    deg = off_axis_deg(t["pts"].numpy(), t["labels"].numpy())
                    group = "turned" if deg >= args.turned_deg else "straight"  # NaN: straight
                    for metric in by_angle[group]:
                        metric.update([m], [t])
                    counts[group] += 1
            for p in preds:
                keep = (p.map_scores >= args.min_score) & (p.map_labels == DIVIDER)
                turns.append(segment_turns_deg(p.map_pts[keep]))
            seen += len(preds)
            if seen >= args.samples:
                break
    print(f"map of {args.ckpt}, {args.split}, {seen} samples")
    for name, metric in (("MapTR thresholds 0.5 / 1 / 1.5 m", strict), ("lenient thresholds 1 / 2 / 3 m", lenient)):
        values = metric.compute()
        per_class = ", ".join(f"{k.removeprefix('map_AP_')} {v:.3f}" for k, v in values.items()
                              if k.startswith("map_AP_") and "@" not in k)
        print(f"{name}: mAP {values['map_mAP']:.3f} ({per_class})")
    if args.turned_deg is not None:
        for group, (g_strict, g_lenient) in by_angle.items():
            if counts[group] == 0:
                print(f"{group} roads (< / >= {args.turned_deg:g} deg off the ego axes): no sample")
                continue
            print(f"{group} roads (< / >= {args.turned_deg:g} deg off the ego axes), {counts[group]} samples: "
                  f"mAP {g_strict.compute()['map_mAP']:.3f}, lenient {g_lenient.compute()['map_mAP']:.3f}")
    t = torch.cat(turns) if turns else torch.zeros(0)
    if len(t):
        print(f"dividers scored >= {args.min_score:g}: {len(t)} turns between segments, median {t.median():.1f} deg, "
              f"mean {t.mean():.1f} deg, share over 20 deg {(t > 20).float().mean():.2f}")
    else:
        print(f"no divider scored >= {args.min_score:g}")


if __name__ == "__main__":
    try:
        main()
    except PipkitError as exc:  # a wrong checkpoint or option: one line, no traceback
        raise SystemExit(f"diagnose_map: {exc}") from None
