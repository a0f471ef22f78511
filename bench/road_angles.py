"""How far the roads of each split lie off the ego's axes, from the prepared index's GT dividers.

    python bench/road_angles.py                                # experiment=demo's data
    python bench/road_angles.py --override data.synthetic.seed=1
    python bench/road_angles.py --per-scene                    # also each scene's count of turned frames
    python bench/road_angles.py --override data.turned_sampling.weight=4   # ... and the share of draws turned

For each key frame: the length-weighted mean, over its GT divider segments, of each segment's
angle to the nearest ego axis (0 deg: along x or y; 45 deg: diagonal;
:func:`pipkit.data.sampling.road_off_axis_deg`); a frame without a divider counts as unknown.
Prints, per split, the quantiles of that angle and the share of frames past 10 and 20 deg: what
``data.bev_rotation`` and ``data.turned_sampling`` are for where val turns more than train. With
``--per-scene`` it also prints, per split, each scene's number of key frames whose ego heading is
more than 20 deg off the map's axes: whether a split's share comes from all its scenes or a few.
With ``data.turned_sampling`` on, it also prints the share of the train draws that fall on its
turned frames, and each map class's GT instances per train frame, plain and per draw, beside val's:
whether the sampler starves a class.
Nothing is trained or written.
"""

from __future__ import annotations

import argparse
import math
from collections import Counter

import numpy as np

from pipkit.commands.build import build_datamodule
from pipkit.config import compose
from pipkit.data.classes import MAP_CLASSES
from pipkit.data.sampling import road_off_axis_deg
from pipkit.data.source import PIPData
from pipkit.geometry import yaw_from_rotation


def axis_offset_deg(yaw_rad: float) -> float:
    """The angle (deg, in [0, 45]) from ``yaw_rad`` to the nearest axis of its frame."""
    folded = math.fmod(yaw_rad, math.pi / 2) % (math.pi / 2)
    return math.degrees(min(folded, math.pi / 2 - folded))


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--override", action="append", default=[], help="extra config override (repeatable)")
    parser.add_argument("--per-scene", action="store_true",
                        help="also print each scene's number of key frames with the ego > 20 deg off the map axes")
    args = parser.parse_args()
    cfg = compose("train", ["experiment=demo", "data.num_workers=0", *args.override])
    dm = build_datamodule(cfg, lightning=False)
    dm.setup("fit")
    print("| split | frames | with a divider | median (deg) | 90th pct (deg) | share > 10 deg | share > 20 deg "
          "| ego heading > 20 deg off the map axes |")
    print("|---|---|---|---|---|---|---|---|")
    for split in sorted(dm.index.splits):
        records = dm.index.split(split)
        deg = np.array([road_off_axis_deg(r["gt_map_pts"], r["gt_map_labels"]) for r in records])
        known = deg[np.isfinite(deg)]
        ego = np.mean([axis_offset_deg(yaw_from_rotation(r["global_from_ego"][-1])) > 20 for r in records])
        if len(known) == 0:
            print(f"| {split} | {len(records)} | 0 | – | – | – | – | {ego:.3f} |")
            continue
        q50, q90 = np.percentile(known, [50, 90])
        print(f"| {split} | {len(records)} | {len(known)} | {q50:.1f} | {q90:.1f} | {np.mean(known > 10):.3f} | "
              f"{np.mean(known > 20):.3f} | {ego:.3f} |")
    rule = dm.turned_sampling
    if rule.enabled:
        weights = rule.frame_weights(dm.index.split(dm.train_split))
        turned = weights != 1.0
        print(f"data.turned_sampling (min_deg {rule.min_deg:g}, weight {rule.weight:g}): {int(turned.sum())} of "
              f"{len(weights)} {dm.train_split} frames turned, {weights[turned].sum() / weights.sum():.3f} of the draws")
        print(class_counts_table(dm, weights))
    if args.per_scene:
        for split in sorted(dm.index.splits):
            print(f"{split}: " + ", ".join(f"{scene} {turned}/{frames}" for scene, (turned, frames)
                                          in scene_turns(dm.index.split(split)).items()))


def class_counts_table(dm: PIPData, weights: np.ndarray) -> str:
    """Markdown: per map class, the GT instances per train frame (plain, and weighted by the sampler's
    ``weights``, shape (N_train,)) and per val frame."""
    train, val = dm.index.split(dm.train_split), dm.index.split(dm.val_split)
    rows = [f"| map class | GT per {dm.train_split} frame | per draw | GT per {dm.val_split} frame |", "|---|---|---|---|"]
    columns = np.stack([instances_per_frame(train), instances_per_frame(train, weights), instances_per_frame(val)], 1)
    for name, (plain, drawn, in_val) in zip(MAP_CLASSES, columns, strict=True):
        rows.append(f"| {name} | {plain:.3f} | {drawn:.3f} | {in_val:.3f} |")
    return "\n".join(rows)


def instances_per_frame(records: list[dict], weights: np.ndarray | None = None) -> np.ndarray:
    """(C,) GT map instances of each class per frame, the frames weighted by ``weights`` (N,) if given."""
    weights = np.ones(len(records)) if weights is None else np.asarray(weights, dtype=np.float64)
    labels = [np.asarray(r["gt_map_labels"], dtype=np.int64).reshape(-1) for r in records]
    per_instance = np.repeat(weights, [len(x) for x in labels])
    total = np.bincount(np.concatenate([*labels, np.zeros(0, np.int64)]), weights=per_instance,
                        minlength=len(MAP_CLASSES))[: len(MAP_CLASSES)]
    return total / max(weights.sum(), 1e-12)


def scene_turns(records: list[dict]) -> dict[str, tuple[int, int]]:
    """Per scene (in order of first appearance): key frames with the ego heading > 20 deg off the
    map's axes, and all its key frames."""
    turned, frames = Counter(), Counter()
    for r in records:
        frames[r["scene_name"]] += 1
        turned[r["scene_name"]] += axis_offset_deg(yaw_from_rotation(r["global_from_ego"][-1])) > 20
    return {scene: (turned[scene], n) for scene, n in frames.items()}


if __name__ == "__main__":
    main()
