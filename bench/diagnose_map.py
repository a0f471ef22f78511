"""How close a trained checkpoint's vectorized map comes to the GT, and how smooth its dividers are.

    python bench/diagnose_map.py CKPT                  # val split, 120 samples
    python bench/diagnose_map.py CKPT --samples 40 --split train
    python bench/diagnose_map.py CKPT --samples 240 --turned-deg 20   # straight and turned roads apart
    python bench/diagnose_map.py CKPT --samples 240 --turned-deg 20 --turn-deg 25  # every sample turned by 25 deg
    python bench/diagnose_map.py CKPT --samples 240 --turned-deg 20 --turn-deg 25 --turn-ego  # ... and the images warped
    python bench/diagnose_map.py CKPT --samples 240 --blind   # each image replaced by its mean colour

On the same samples as ``diagnose_agents.py`` (its fixed seed and data set-up) it prints the map AP
under MapTR's chamfer thresholds (0.5, 1.0, 1.5 m, the in-loop ``val/map_mAP``) and under lenient
ones (1, 2, 3 m), which still separate checkpoints whose polylines lie a metre or two off, as the
demo's do; and, for the predicted dividers scored at least ``--min-score`` (the pictures' 0.3), the
turn between consecutive segments in degrees: a straight GT lane turns by 0, a jagged prediction by
tens of degrees at most of its points. With ``--turned-deg D`` the AP, and each class's, is also
given apart for the samples whose GT dividers lie less and at least D degrees off the ego's axes
(:func:`pipkit.data.sampling.road_off_axis_deg`): where the ego turns, a map drawn along the ego's
own axes scores on the straight samples only. ``--turn-deg A`` shows every sample from an ego frame turned by
A degrees (``data.bev_rotation``'s turn, fixed): the same places with their roads off the axes, which
tells a map that fails on the angle from one that fails on the places where the ego turns; with
``--turn-ego`` the cameras keep their place on the car and the images are warped to them
(``data.bev_rotation.warp_images``), so the road is turned in the images too, as where the ego
turns. For a head
with a BEV segmentation the IoU of its cells (sigmoid >= 0.5) against the rasterized GT is given per
class, in each group. ``--blind`` replaces every image by its mean colour (the cameras' poses are
kept): what the map scores without reading the images, the prior of its queries and of the
ego's place on the road.

For such a head it also prints how far the road angle read from the segmentation
(:func:`pipkit.metrics.road_angle.road_angle_rad`) lies from the GT dividers' own direction (both
modulo 90 deg), per group.

It also prints, per GT element, how far (chamfer, metres) the nearest prediction scored at least
``--min-score`` lies from it.
"""

from __future__ import annotations

import argparse
import dataclasses
import math
from collections import Counter
from collections.abc import Sequence

import torch
from diagnose_agents import checkpoint_and_data

from pipkit.data.bev_rotation import BevRotation
from pipkit.data.classes import MAP_CLASSES
from pipkit.data.sampling import road_off_axis_deg
from pipkit.data.types import Batch
from pipkit.errors import PipkitError
from pipkit.losses.map_raster import map_segmentation_targets
from pipkit.metrics.evaluator import batch_targets
from pipkit.metrics.map_ap import MapAP
from pipkit.metrics.road_angle import road_angle_rad
from pipkit.models.output import PIPOutput
from pipkit.models.postprocess import postprocess
from pipkit.validation import check_range

DIVIDER = MAP_CLASSES.index("divider")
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


class FixedTurn(BevRotation):
    """Every sample turned by exactly ``max_deg`` degrees (a diagnosis, not a training draw)."""

    def draw_rad(self, rng: object) -> float:
        return math.radians(self.max_deg)


class SegmentationIoU:
    """Per-class IoU of BEV segmentation logits (sigmoid >= 0.5) against rasterized GT, summed over samples."""

    def __init__(self, num_classes: int) -> None:
        self.counts = torch.zeros(num_classes, 3)  # true positives, false positives, false negatives

    def update(self, logits: torch.Tensor, target: torch.Tensor) -> None:
        """``logits, target (C, H, W)``."""
        pred, gt = logits.sigmoid() >= 0.5, target >= 0.5
        self.counts += torch.stack([(pred & gt).flatten(1).sum(1), (pred & ~gt).flatten(1).sum(1),
                                    (~pred & gt).flatten(1).sum(1)], dim=1).float()

    def compute(self) -> torch.Tensor:
        return self.counts[:, 0] / self.counts.sum(dim=1).clamp(min=1.0)


def seg_targets(out: PIPOutput, batch: Batch, bev_range_m: Sequence[float] | None) -> torch.Tensor | None:
    """``(B, C, H, W)`` rasterized GT map for a head with a BEV segmentation and a known BEV range, else None."""
    if out.map_bev_seg is None or bev_range_m is None:
        return None
    c, h, w = out.map_bev_seg.shape[1:]
    return map_segmentation_targets(batch.gt_map_pts, batch.gt_map_labels, c, (h, w), bev_range_m)


def gt_road_angle_deg(pts: torch.Tensor, labels: torch.Tensor) -> float:
    """Signed length-weighted road direction (deg, modulo 90, in (-45, 45]) of the GT dividers, NaN without one."""
    lines = pts[labels == DIVIDER]
    if len(lines) == 0:
        return float("nan")
    seg = (lines[:, 1:] - lines[:, :-1]).reshape(-1, 2)
    weight = seg.norm(dim=1)
    quad = 4.0 * torch.atan2(seg[:, 1], seg[:, 0])
    return math.degrees(math.atan2(float((weight * quad.sin()).sum()), float((weight * quad.cos()).sum())) / 4.0)


def road_angle_error_deg(seg_logits: torch.Tensor, target: dict, bev_range_m: Sequence[float]) -> float:
    """|road_angle_rad of one sample's ``(C, H, W)`` segmentation - its GT dividers' direction|, deg modulo 90."""
    angle, _ = road_angle_rad(seg_logits[None], bev_range_m)
    diff = math.degrees(float(angle)) - gt_road_angle_deg(target["pts"], target["labels"])
    return abs((diff + 45.0) % 90.0 - 45.0)


def chamfer_m(a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
    """Symmetric chamfer (the mean of both directions' mean nearest-point distances, metres) between
    every polyline of ``a (G, P, 2)`` and of ``b (Q, R, 2)``: ``(G, Q)``."""
    d = torch.cdist(a.float()[:, None], b.float()[None])  # (G, Q, P, R)
    return 0.5 * (d.min(dim=3).values.mean(dim=2) + d.min(dim=2).values.mean(dim=2))


def blinded(batch: Batch) -> Batch:
    """``batch`` with each image ``(3, H, W)`` replaced by its per-channel mean."""
    return dataclasses.replace(batch, imgs=batch.imgs.mean(dim=(-2, -1), keepdim=True).expand_as(batch.imgs))


def per_class_ap(values: dict[str, torch.Tensor]) -> str:
    """``"divider 0.420, ped_crossing 0.052, boundary 0.330"`` from a MapAP result."""
    return ", ".join(f"{k.removeprefix('map_AP_')} {float(v):.3f}" for k, v in values.items()
                     if k.startswith("map_AP_") and "@" not in k)


def record_nearest(nearest: list[torch.Tensor], preds: list, targets: list[dict], min_score: float) -> None:
    """Append each GT element's chamfer to its nearest prediction scored >= ``min_score`` (inf where
    there is none)."""
    for p, t in zip(preds, targets, strict=True):
        gt = t["pts"]
        if len(gt):
            kept = p.map_pts[p.map_scores >= min_score]
            nearest.append(chamfer_m(gt, kept).min(dim=1).values if len(kept) else torch.full((len(gt),), math.inf))


def print_nearest(nearest: list[torch.Tensor], min_score: float) -> None:
    """The median :func:`record_nearest` collected."""
    if nearest:
        d = torch.cat(nearest)
        print(f"GT elements ({len(d)}): nearest prediction scored >= {min_score:g}, chamfer median {d.median():.2f} m")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("ckpt")
    parser.add_argument("--split", default="val", choices=("train", "val"))
    parser.add_argument("--samples", type=int, default=120)
    parser.add_argument("--min-score", type=float, default=0.3)
    parser.add_argument("--turned-deg", type=float, default=None,
                        help="also score the samples with roads less and at least this far off the ego axes apart")
    parser.add_argument("--turn-deg", type=float, default=0.0,
                        help="show every sample from an ego frame turned by this many degrees (0, the default: as recorded)")
    parser.add_argument("--turn-ego", action="store_true",
                        help="with --turn-deg: the cameras stay on the car and the images are warped (a turned ego)")
    parser.add_argument("--blind", action="store_true", help="replace every image by its mean colour")
    args = parser.parse_args()
    check_range("diagnose_map: --turn-deg", args.turn_deg, 0.0, 180.0, error=SystemExit)
    if args.turn_ego and args.turn_deg == 0.0:
        raise SystemExit("diagnose_map: --turn-ego needs --turn-deg A > 0 (the ego's turn)")
    model, dm, _ = checkpoint_and_data(args.ckpt, [], batch_size=2)
    loader = dm.dataloader(args.split, shuffle=True)
    if args.turn_deg > 0.0:
        dm.datasets[args.split].bev_rotation = FixedTurn(max_deg=args.turn_deg, warp_images=args.turn_ego)
    seg_range_m = getattr(model.map_head, "bev_range_m", None)
    seg_iou = {group: SegmentationIoU(len(MAP_CLASSES)) for group in ("all", "straight", "turned")}
    angle_err: dict[str, list[float]] = {"straight": [], "turned": []}
    strict, lenient = MapAP(), MapAP(thresholds_m=LENIENT_M)
    by_angle = {group: (MapAP(), MapAP(thresholds_m=LENIENT_M)) for group in ("straight", "turned")}
    counts = Counter()
    turns: list[torch.Tensor] = []
    nearest: list[torch.Tensor] = []
    seen = 0
    with torch.no_grad():
        for batch in loader:
            out = model(blinded(batch) if args.blind else batch)
            preds = postprocess(out, batch.meta)
            targets = [t["map"] for t in batch_targets(batch)]
            maps = [{"pts": p.map_pts, "scores": p.map_scores, "labels": p.map_labels} for p in preds]
            strict.update(maps, targets)
            lenient.update(maps, targets)
            seg_gt = seg_targets(out, batch, seg_range_m)
            for b, (m, t) in enumerate(zip(maps, targets, strict=True)):
                deg = road_off_axis_deg(t["pts"].numpy(), t["labels"].numpy())
                group = "turned" if args.turned_deg is not None and deg >= args.turned_deg else "straight"
                if args.turned_deg is not None:  # NaN (no divider): straight
                    for metric in by_angle[group]:
                        metric.update([m], [t])
                    counts[group] += 1
                if seg_gt is not None:
                    for g in ("all", group) if args.turned_deg is not None else ("all",):
                        seg_iou[g].update(out.map_bev_seg[b], seg_gt[b])
                    angle_err[group].append(road_angle_error_deg(out.map_bev_seg[b], t, seg_range_m))
            for p in preds:
                keep = (p.map_scores >= args.min_score) & (p.map_labels == DIVIDER)
                turns.append(segment_turns_deg(p.map_pts[keep]))
            record_nearest(nearest, preds, targets, args.min_score)
            seen += len(preds)
            if seen >= args.samples:
                break
    turned_by = f", every sample turned by {args.turn_deg:g} deg" if args.turn_deg > 0.0 else ""
    turned_by += " (a turned ego: images warped)" if args.turn_deg > 0.0 and args.turn_ego else ""
    blind = ", every image replaced by its mean colour" if args.blind else ""
    print(f"map of {args.ckpt}, {args.split}, {seen} samples{turned_by}{blind}")
    for name, metric in (("MapTR thresholds 0.5 / 1 / 1.5 m", strict), ("lenient thresholds 1 / 2 / 3 m", lenient)):
        values = metric.compute()
        print(f"{name}: mAP {values['map_mAP']:.3f} ({per_class_ap(values)})")
    if args.turned_deg is not None:
        for group, (g_strict, g_lenient) in by_angle.items():
            if counts[group] == 0:
                print(f"{group} roads (< / >= {args.turned_deg:g} deg off the ego axes): no sample")
                continue
            values = g_strict.compute()
            print(f"{group} roads (< / >= {args.turned_deg:g} deg off the ego axes), {counts[group]} samples: "
                  f"mAP {values['map_mAP']:.3f} ({per_class_ap(values)}), lenient {g_lenient.compute()['map_mAP']:.3f}")
    if seg_range_m is not None and seg_iou["all"].counts.sum() > 0:
        for group, metric in seg_iou.items():
            if metric.counts.sum() > 0:
                iou = ", ".join(f"{name} {v:.3f}" for name, v in zip(MAP_CLASSES, metric.compute().tolist(), strict=True))
                print(f"BEV segmentation IoU (sigmoid >= 0.5), {group} samples: {iou}")
    for group, errors in angle_err.items():
        finite = [e for e in errors if math.isfinite(e)]
        if finite:
            e = torch.tensor(finite)
            print(f"road angle read from the segmentation, {group} samples with a GT divider ({len(finite)}): "
                  f"error median {e.median():.1f} deg, 90th percentile {e.quantile(0.9):.1f} deg")
    print_nearest(nearest, args.min_score)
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
