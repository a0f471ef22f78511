"""Endpoint anchors for ``loss.motion.assignment=anchor``, clustered from a split of the prepared index.

    python bench/endpoint_anchors.py                 # experiment=demo's data, train split, K = 6
    python bench/endpoint_anchors.py --k 6 --override data.num_history_frames=3
    python bench/endpoint_anchors.py --frame agent   # for model.traj_decoder.agent_frame=true
    python bench/endpoint_anchors.py --symmetry rot4 # the demo's: each endpoint also turned by 90, 180, 270 deg

Takes every GT agent of a dynamic class (every class but barrier and traffic_cone) centred
inside the model's BEV range (``model.bev_encoder.bev_range_m``: the agents the loss trains)
with a complete future, and its displacement from the box centre at the last future step
(metres, ego-frame axes; with ``--frame agent`` each agent's frame, x along its GT velocity or,
below 1 m/s, its box yaw). ``--symmetry mirror`` adds each endpoint's left-right mirror,
``rot4`` its three quarter turns (:func:`~pipkit.losses.anchors.symmetric_copies`). K-means (:func:`pipkit.losses.anchors.kmeans_anchors`, seeded; the agents are
:func:`~pipkit.losses.anchors.endpoint_displacements`) clusters
them; the script prints a table (anchor, share of the agents nearest it, mean speed), the
entropy of the shares (what ``mode_cls`` reaches with no features), the mean distance from each
endpoint of the train and the val split to its nearest anchor and how many of each split's
endpoints beyond 10 m lie ahead, left, behind and right, and the
``loss.motion.anchors_m=...`` override, nearest the origin first. Nothing is trained or written.
"""

from __future__ import annotations

import argparse

import numpy as np

from pipkit.commands.build import build_datamodule
from pipkit.config import compose
from pipkit.losses.anchors import SYMMETRIES, endpoint_displacements, kmeans_anchors, symmetric_copies
from pipkit.models.motion.frame import FRAMES


def direction_counts(points_m: np.ndarray, min_m: float = 10.0) -> str:
    """How many endpoints lie farther than ``min_m`` from the centre, by direction (within 45 degrees
    of ahead, left, behind, right)."""
    far = points_m[np.linalg.norm(points_m, axis=1) > min_m]
    angle = np.degrees(np.arctan2(far[:, 1], far[:, 0]))
    counts = {"ahead": np.abs(angle) < 45, "left": (angle >= 45) & (angle < 135),
              "behind": np.abs(angle) >= 135, "right": (angle <= -45) & (angle > -135)}
    return f"of the {len(far)} beyond {min_m:g} m: " + ", ".join(f"{k} {int(v.sum())}" for k, v in counts.items())


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--k", type=int, default=6, help="number of anchors (= model.num_modes)")
    parser.add_argument("--split", default="train", choices=("train", "val"))
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--frame", default="ego", choices=FRAMES, help="the anchors' axes")
    parser.add_argument("--symmetry", default="none", choices=SYMMETRIES,
                        help="cluster the endpoints with their mirror images or quarter turns")
    parser.add_argument("--override", action="append", default=[], help="extra config override (repeatable)")
    args = parser.parse_args()
    cfg = compose("train", ["experiment=demo", "data.num_workers=0", *args.override])
    dm = build_datamodule(cfg, lightning=False)
    dm.setup("fit")
    def endpoints(split: str) -> np.ndarray:
        return endpoint_displacements(dm.index.split(split), cfg.model.bev_encoder.bev_range_m, frame=args.frame,
                                      min_speed_mps=float(cfg.model.traj_decoder.frame_min_speed_mps))

    points = endpoints(args.split)
    anchors = kmeans_anchors(symmetric_copies(points, args.symmetry), args.k, seed=args.seed)
    nearest = ((points[:, None] - anchors[None]) ** 2).sum(-1).argmin(1)
    t_f_s = 0.5 * int(cfg.data.num_future_steps)
    print(f"{len(points)} agents ({args.split}), K = {args.k}, horizon {t_f_s:g} s\n")
    print("| anchor | x (m) | y (m) | share | mean speed (m/s) |\n|---|---|---|---|---|")
    shares = np.bincount(nearest, minlength=args.k) / len(points)
    for k, (x, y) in enumerate(anchors):
        speed = float(np.linalg.norm(points[nearest == k], axis=1).mean() / t_f_s) if shares[k] > 0 else 0.0
        print(f"| {k} | {x:.1f} | {y:.1f} | {shares[k]:.2f} | {speed:.2f} |")
    entropy = float(-(shares[shares > 0] * np.log(shares[shares > 0])).sum())
    print(f"\nentropy of the shares: {entropy:.2f} nats (the mode_cls of a score that knows only them; "
          f"ln {args.k} = {np.log(args.k):.2f})")
    for split in ("train", "val"):
        pts = points if split == args.split else endpoints(split)
        gap = np.linalg.norm(pts[:, None] - anchors[None], axis=-1).min(1).mean() if len(pts) else float("nan")
        print(f"{split}: mean distance of the {len(pts)} endpoints to their nearest anchor {gap:.1f} m; "
              f"{direction_counts(pts)}")
    pairs = ",".join(f"[{x:.1f},{y:.1f}]" for x, y in anchors)
    frame = " loss.motion.anchor_frame=agent model.traj_decoder.agent_frame=true" if args.frame == "agent" else ""
    print(f"\nloss.motion.assignment=anchor 'loss.motion.anchors_m=[{pairs}]'{frame}")


if __name__ == "__main__":
    main()
