"""``pipkit anchors``: endpoint anchors for ``loss.motion.assignment=anchor``, clustered from a split.

Takes every GT agent of a dynamic class (every class but barrier and traffic_cone) centred inside the
model's BEV range (``model.bev_encoder.bev_range_m``: the agents the loss trains) with a complete
future, and its displacement from the box centre at the last future step (metres,
:func:`~pipkit.losses.anchors.endpoint_displacements`): along the ego-frame axes, or with
``frame=agent`` in each agent's frame (x along its GT velocity, or its box yaw below
``model.traj_decoder.frame_min_speed_mps``), the anchors of ``loss.motion.anchor_frame=agent``. ``symmetry=mirror`` adds each endpoint's
left-right mirror, ``rot4`` (the default: the demo's anchors) its three quarter turns
(:func:`~pipkit.losses.anchors.symmetric_copies`). Seeded k-means
(:func:`~pipkit.losses.anchors.kmeans_anchors`) clusters them. Printed: a table (anchor, share of the
agents nearest it, mean speed), the entropy of the shares (what ``mode_cls`` reaches with no
features), the mean distance from each endpoint of the train and the val split to its nearest anchor
and how many of each split's endpoints beyond 10 m lie ahead, left, behind and right, and the
``loss.motion.anchors_m=...`` override. Nothing is trained or written.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from omegaconf import DictConfig

from pipkit.commands.build import build_datamodule
from pipkit.config import KEY_FRAME_INTERVAL_S
from pipkit.errors import ConfigError
from pipkit.validation import check_choice, check_positive_int

SPLITS = ("train", "val")
FAR_M = 10.0
"""Endpoints farther than this from the centre are counted by direction."""


@dataclass(frozen=True)
class AnchorFit:
    """K anchors clustered from one split's endpoints."""

    anchors_m: np.ndarray
    """``(K, 2)`` the anchors (m, ego-frame axes)."""
    shares: np.ndarray
    """``(K,)`` share of the split's endpoints nearest each anchor."""
    mean_speed_mps: np.ndarray
    """``(K,)`` mean endpoint distance / horizon of the endpoints nearest each anchor (0 where none)."""

    @property
    def entropy_nats(self) -> float:
        """Entropy of :attr:`shares`: the mode-score loss of a score that knows only them."""
        p = self.shares[self.shares > 0]
        return float(-(p * np.log(p)).sum())

    def override(self, frame: str = "ego") -> str:
        """The command-line override that trains with these anchors (in ``frame``'s axes)."""
        pairs = ",".join(f"[{x:.1f},{y:.1f}]" for x, y in self.anchors_m)
        agent = " loss.motion.anchor_frame=agent model.traj_decoder.agent_frame=true" if frame == "agent" else ""
        return f"loss.motion.assignment=anchor 'loss.motion.anchors_m=[{pairs}]'{agent}"


def fit_anchors(points_m: np.ndarray, k: int, symmetry: str, horizon_s: float, seed: int = 0) -> AnchorFit:
    """K-means anchors of ``points_m (N, 2)`` endpoints with their ``symmetry`` copies."""
    from pipkit.losses.anchors import kmeans_anchors, symmetric_copies

    anchors = kmeans_anchors(symmetric_copies(points_m, symmetry), k, seed=seed)
    nearest = ((points_m[:, None] - anchors[None]) ** 2).sum(-1).argmin(1)
    shares = np.bincount(nearest, minlength=k) / max(1, len(points_m))
    speed = np.array([np.linalg.norm(points_m[nearest == j], axis=1).mean() / horizon_s if shares[j] > 0 else 0.0
                      for j in range(k)])
    return AnchorFit(anchors, shares, speed)


def direction_counts(points_m: np.ndarray, min_m: float = FAR_M) -> dict[str, int]:
    """How many endpoints lie farther than ``min_m`` from the centre, by direction (within 45 degrees of
    ahead, left, behind, right)."""
    far = points_m[np.linalg.norm(points_m, axis=1) > min_m]
    angle = np.degrees(np.arctan2(far[:, 1], far[:, 0]))
    counts = {"ahead": np.abs(angle) < 45, "left": (angle >= 45) & (angle < 135),
              "behind": np.abs(angle) >= 135, "right": (angle <= -45) & (angle > -135)}
    return {key: int(mask.sum()) for key, mask in counts.items()}


def anchors(cfg: DictConfig) -> None:
    """``pipkit anchors [k=6] [split=train] [symmetry=rot4] [frame=ego] [seed=0]``: see the module docstring."""
    from pipkit.losses.anchors import SYMMETRIES, endpoint_displacements
    from pipkit.models.motion.frame import FRAMES

    k = check_positive_int("k", cfg.k, error=ConfigError)
    split = check_choice("split", cfg.split, SPLITS, error=ConfigError)
    symmetry = check_choice("symmetry", cfg.symmetry, SYMMETRIES, error=ConfigError)
    frame = check_choice("frame", cfg.frame, FRAMES, error=ConfigError)
    dm = build_datamodule(cfg, lightning=False)
    dm.setup("fit")
    bev_range_m = list(cfg.model.bev_encoder.bev_range_m)
    min_speed_mps = float(cfg.model.traj_decoder.get("frame_min_speed_mps", 1.0))
    points = {s: endpoint_displacements(dm.index.split(s), bev_range_m, frame=frame, min_speed_mps=min_speed_mps)
              for s in SPLITS}
    if len(points[split]) < k:
        raise ConfigError(f"k={k}: split '{split}' has only {len(points[split])} agents with a complete future")
    horizon_s = KEY_FRAME_INTERVAL_S * int(cfg.data.num_future_steps)
    fit = fit_anchors(points[split], k, symmetry, horizon_s, seed=int(cfg.seed))
    print(f"{len(points[split])} agents ({split}), K = {k}, horizon {horizon_s:g} s, symmetry {symmetry}, {frame} frame\n")
    print("| anchor | x (m) | y (m) | share | mean speed (m/s) |\n|---|---|---|---|---|")
    for j, (x, y) in enumerate(fit.anchors_m):
        print(f"| {j} | {x:.1f} | {y:.1f} | {fit.shares[j]:.2f} | {fit.mean_speed_mps[j]:.2f} |")
    print(f"\nentropy of the shares: {fit.entropy_nats:.2f} nats (the mode_cls of a score that knows only them; "
          f"ln {k} = {np.log(k):.2f})")
    for s in SPLITS:
        pts = points[s]
        gap = np.linalg.norm(pts[:, None] - fit.anchors_m[None], axis=-1).min(1).mean() if len(pts) else float("nan")
        counts = ", ".join(f"{key} {n}" for key, n in direction_counts(pts).items())
        far = sum(direction_counts(pts).values())
        print(f"{s}: mean distance of the {len(pts)} endpoints to their nearest anchor {gap:.1f} m; "
              f"of the {far} beyond {FAR_M:g} m: {counts}")
    print(f"\n{fit.override(frame)}")
