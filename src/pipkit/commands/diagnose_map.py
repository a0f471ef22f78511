"""``pipkit diagnose-map ckpt_path=CKPT``: how close a checkpoint's vectorized map comes to the GT.

On the same samples as ``pipkit diagnose-agents`` (its fixed seed and data set-up,
:func:`pipkit.diagnostics.checkpoint_and_data`) it prints the map AP under MapTR's chamfer thresholds
(0.5, 1.0, 1.5 m, the in-loop ``val/map_mAP``) and under lenient ones (1, 2, 3 m), which still separate
checkpoints whose polylines lie a metre or two off; and, for the predicted dividers scored at least
``min_score`` (the pictures' 0.3), the turn between consecutive segments in degrees: a straight GT lane
turns by 0, a jagged prediction by tens of degrees at most of its points.

``turned_deg=D``: the AP, and each class's, also apart for the samples whose GT dividers lie less and at
least D degrees off the ego's axes (:func:`pipkit.data.sampling.road_off_axis_deg`). ``turn_deg=A``
shows every sample from an ego frame turned by A degrees (``data.bev_rotation``'s turn, fixed): the
same places with their roads off the axes; with ``turn_ego=true`` the cameras keep their place on the
car and the images are warped to them (``data.bev_rotation.warp_images``), so the road turns in the
images too. For a head with a BEV segmentation the IoU of its cells (sigmoid >= 0.5) against the
rasterized GT is given per class, in each group. ``blind=true`` replaces every image by its mean colour
(the cameras' poses are kept): what the map scores without reading the images.

It also prints, per GT element, how far (chamfer, metres) the nearest prediction scored at least
``min_score`` lies from it; and for a head whose queries start on its segmentation
(``model.map_head.query_init`` ``segmentation`` or ``mixed``), how far the nearest start line does, the
share of a sample's start lines with another one within 2 m, and the share of instance slots that
started on the segmentation.
"""

from __future__ import annotations

import dataclasses
import math
from collections import Counter

import torch
from omegaconf import DictConfig

from pipkit.commands.checkpoint import resolve_ckpt
from pipkit.data.bev_rotation import BevRotation
from pipkit.errors import ConfigError
from pipkit.validation import check_choice, check_positive_int, check_range

LENIENT_M = (1.0, 2.0, 3.0)
SPLITS = ("train", "val")
GROUPS = ("straight", "turned")


def divider_label() -> int:
    from pipkit.data.classes import MAP_CLASSES

    return MAP_CLASSES.index("divider")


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
        """``(C,)`` IoU per class (0 where a class has no cell in either)."""
        return self.counts[:, 0] / self.counts.sum(dim=1).clamp(min=1.0)


def chamfer_m(a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
    """Symmetric chamfer (the mean of both directions' mean nearest-point distances, metres) between
    every polyline of ``a (G, P, 2)`` and of ``b (Q, R, 2)``: ``(G, Q)``."""
    d = torch.cdist(a.float()[:, None], b.float()[None])  # (G, Q, P, R)
    return 0.5 * (d.min(dim=3).values.mean(dim=2) + d.min(dim=2).values.mean(dim=2))


class StartLines:
    """Records the start lines (metres, ``(B, N_I, N_P, 2)``) of each forward of a maptr head whose queries
    start on its segmentation (``query_init`` ``"segmentation"`` or ``"mixed"``), and which slots started
    on it (``sure``; every slot with ``"segmentation"``); inactive for other heads."""

    def __init__(self, head: torch.nn.Module) -> None:
        from pipkit.models.heads.common import normalized_to_metres

        self.last: torch.Tensor | None = None
        self.on_seg: list[torch.Tensor] = []
        self.active = getattr(head, "query_init", "learned") != "learned"
        if self.active:
            start, seg_start = head.start_queries, head.segmentation_queries

            def recorded(bev: torch.Tensor, seg: torch.Tensor) -> tuple[torch.Tensor, ...]:
                queries = start(bev, seg)
                shape = (bev.shape[0], head.num_instances, head.num_points, 2)
                self.last = normalized_to_metres(queries[2], head.map_range_m).view(shape)
                return queries

            def seg_recorded(bev: torch.Tensor, seg: torch.Tensor) -> tuple[torch.Tensor, ...]:
                queries = seg_start(bev, seg)
                sure = queries[3] if head.query_init == "mixed" else torch.ones_like(queries[3])
                self.on_seg.append(sure.float().flatten())
                return queries

            head.start_queries, head.segmentation_queries = recorded, seg_recorded


def blinded(batch):
    """``batch`` with each image ``(3, H, W)`` replaced by its per-channel mean."""
    return dataclasses.replace(batch, imgs=batch.imgs.mean(dim=(-2, -1), keepdim=True).expand_as(batch.imgs))


def per_class_ap(values: dict[str, torch.Tensor]) -> str:
    """``"divider 0.420, ped_crossing 0.052, boundary 0.330"`` from a MapAP result."""
    return ", ".join(f"{k.removeprefix('map_AP_')} {float(v):.3f}" for k, v in values.items()
                     if k.startswith("map_AP_") and "@" not in k)


class MapScores:
    """Everything :func:`diagnose_map` accumulates over the samples, and its printout."""

    def __init__(self, map_head: torch.nn.Module, turned_deg: float | None, min_score: float) -> None:
        from pipkit.data.classes import MAP_CLASSES
        from pipkit.metrics.map_ap import MapAP

        self.turned_deg, self.min_score = turned_deg, min_score
        self.seg_range_m = getattr(map_head, "bev_range_m", None)
        self.seg_iou = {group: SegmentationIoU(len(MAP_CLASSES)) for group in ("all", *GROUPS)}
        self.strict, self.lenient = MapAP(), MapAP(thresholds_m=LENIENT_M)
        self.by_angle = {group: (MapAP(), MapAP(thresholds_m=LENIENT_M)) for group in GROUPS}
        self.counts: Counter[str] = Counter()
        self.turns: list[torch.Tensor] = []
        self.starts = StartLines(map_head)
        self.nearest: dict[str, list[torch.Tensor]] = {"pred": [], "start": [], "twin": []}
        self.seen = 0

    def update(self, out, batch) -> None:
        """Add one batch's model output ``out`` and GT."""
        from pipkit.data.sampling import road_off_axis_deg
        from pipkit.losses.map_raster import map_segmentation_targets
        from pipkit.metrics.evaluator import batch_targets
        from pipkit.models.postprocess import postprocess

        preds = postprocess(out, batch.meta)
        targets = [t["map"] for t in batch_targets(batch)]
        maps = [{"pts": p.map_pts, "scores": p.map_scores, "labels": p.map_labels} for p in preds]
        self.strict.update(maps, targets)
        self.lenient.update(maps, targets)
        seg_gt = None
        if out.map_bev_seg is not None and self.seg_range_m is not None:
            c, h, w = out.map_bev_seg.shape[1:]
            seg_gt = map_segmentation_targets(batch.gt_map_pts, batch.gt_map_labels, c, (h, w), self.seg_range_m)
        for b, (m, t) in enumerate(zip(maps, targets, strict=True)):
            deg = road_off_axis_deg(t["pts"].numpy(), t["labels"].numpy())  # NaN (no divider): straight
            group = "turned" if self.turned_deg is not None and deg >= self.turned_deg else "straight"
            if self.turned_deg is not None:
                for metric in self.by_angle[group]:
                    metric.update([m], [t])
                self.counts[group] += 1
            if seg_gt is not None:
                for g in ("all", group) if self.turned_deg is not None else ("all",):
                    self.seg_iou[g].update(out.map_bev_seg[b], seg_gt[b])
        for p in preds:
            keep = (p.map_scores >= self.min_score) & (p.map_labels == divider_label())
            self.turns.append(segment_turns_deg(p.map_pts[keep]))
        self._record_nearest(preds, targets)
        self.seen += len(preds)

    def _record_nearest(self, preds: list, targets: list[dict]) -> None:
        """Each GT element's chamfer to its nearest prediction scored >= ``min_score`` (inf where there is
        none), to its nearest start line, and each start line's to its nearest other one."""
        start_lines = self.starts.last
        for b, (p, t) in enumerate(zip(preds, targets, strict=True)):
            gt = t["pts"]
            if len(gt):
                kept = p.map_pts[p.map_scores >= self.min_score]
                self.nearest["pred"].append(chamfer_m(gt, kept).min(dim=1).values if len(kept)
                                            else torch.full((len(gt),), math.inf))
            if start_lines is not None:
                if len(gt):
                    self.nearest["start"].append(chamfer_m(gt, start_lines[b]).min(dim=1).values)
                between = chamfer_m(start_lines[b], start_lines[b]).fill_diagonal_(math.inf)
                self.nearest["twin"].append(between.min(dim=1).values)

    def lines(self) -> list[str]:
        """The printout: AP, AP by road angle, segmentation IoU, nearest distances, divider turns."""
        from pipkit.data.classes import MAP_CLASSES

        out = []
        for name, metric in (("MapTR thresholds 0.5 / 1 / 1.5 m", self.strict),
                             ("lenient thresholds 1 / 2 / 3 m", self.lenient)):
            values = metric.compute()
            out.append(f"{name}: mAP {values['map_mAP']:.3f} ({per_class_ap(values)})")
        if self.turned_deg is not None:
            for group, (g_strict, g_lenient) in self.by_angle.items():
                label = f"{group} roads (< / >= {self.turned_deg:g} deg off the ego axes)"
                if self.counts[group] == 0:
                    out.append(f"{label}: no sample")
                    continue
                values = g_strict.compute()
                out.append(f"{label}, {self.counts[group]} samples: mAP {values['map_mAP']:.3f} "
                           f"({per_class_ap(values)}), lenient {g_lenient.compute()['map_mAP']:.3f}")
        for group, metric in self.seg_iou.items():
            if metric.counts.sum() > 0:
                iou = ", ".join(f"{n} {v:.3f}" for n, v in zip(MAP_CLASSES, metric.compute().tolist(), strict=True))
                out.append(f"BEV segmentation IoU (sigmoid >= 0.5), {group} samples: {iou}")
        out.extend(self._nearest_lines())
        t = torch.cat(self.turns) if self.turns else torch.zeros(0)
        if len(t):
            out.append(f"dividers scored >= {self.min_score:g}: {len(t)} turns between segments, median "
                       f"{float(t.median()):.1f} deg, mean {float(t.mean()):.1f} deg, share over 20 deg "
                       f"{float((t > 20).float().mean()):.2f}")
        else:
            out.append(f"no divider scored >= {self.min_score:g}")
        return out

    def _nearest_lines(self) -> list[str]:
        out = []
        if self.nearest["pred"]:
            d = torch.cat(self.nearest["pred"])
            out.append(f"GT elements ({len(d)}): nearest prediction scored >= {self.min_score:g}, "
                       f"chamfer median {float(d.median()):.2f} m")
        if self.nearest["start"]:
            d, twin = torch.cat(self.nearest["start"]), torch.cat(self.nearest["twin"])
            out.append(f"start lines: nearest to each GT element, chamfer median {float(d.median()):.2f} m; share of "
                       f"start lines with another within 2 m {float((twin <= 2.0).float().mean()):.2f}; share started "
                       f"on the segmentation {float(torch.cat(self.starts.on_seg).mean()):.2f}")
        return out


def diagnose_map(cfg: DictConfig) -> None:
    """``pipkit diagnose-map ckpt_path=CKPT [split=val] [samples=120] [turned_deg=D] [turn_deg=A]
    [turn_ego=true] [blind=true]``: see the module docstring."""
    from pipkit.commands.preflight import check_overrides_match_checkpoint
    from pipkit.diagnostics import checkpoint_and_data

    split = check_choice("split", cfg.split, SPLITS, error=ConfigError)
    samples = check_positive_int("samples", cfg.samples, error=ConfigError)
    min_score = check_range("min_score", cfg.min_score, 0.0, 1.0, error=ConfigError)
    turn_deg = check_range("turn_deg", cfg.turn_deg, 0.0, 180.0, error=ConfigError)
    turned_deg = None if cfg.turned_deg is None else check_range("turned_deg", cfg.turned_deg, 0.0, 90.0,
                                                                 error=ConfigError)
    if cfg.turn_ego and turn_deg == 0.0:
        raise ConfigError("turn_ego=true needs turn_deg=A > 0 (the ego's turn)")
    ckpt = resolve_ckpt(cfg.ckpt_path, cfg)
    run = checkpoint_and_data(ckpt, batch_size=int(cfg.data.batch_size), cfg=cfg, seed=int(cfg.seed))
    check_overrides_match_checkpoint(run.hparams, cfg, ckpt)
    if run.model.map_head is None:
        raise ConfigError(f"ckpt_path={ckpt}: the checkpoint's model has no map head")
    loader = run.datamodule.dataloader(split, shuffle=True)
    if turn_deg > 0.0:
        run.datamodule.datasets[split].bev_rotation = FixedTurn(max_deg=turn_deg, warp_images=bool(cfg.turn_ego))
    scores = MapScores(run.model.map_head, turned_deg, min_score)
    with torch.no_grad():
        for batch in loader:
            scores.update(run.model(blinded(batch) if cfg.blind else batch), batch)
            if scores.seen >= samples:
                break
    turned_by = f", every sample turned by {turn_deg:g} deg" if turn_deg > 0.0 else ""
    turned_by += " (a turned ego: images warped)" if turn_deg > 0.0 and cfg.turn_ego else ""
    blind = ", every image replaced by its mean colour" if cfg.blind else ""
    print(f"map of {ckpt}, {split}, {scores.seen} samples{turned_by}{blind}")
    print("\n".join(scores.lines()))
