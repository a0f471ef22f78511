"""Where the ``detr`` det head's box velocity comes from: the ``det_velocity`` kind.

Each entry is built by the head (:class:`~pipkit.models.heads.det.DETRDetHead`) from its
``velocity`` config node, with the head's ``embed_dims`` (C) and ``bev_range_m``. Every box
regresses its own velocity (m/s); a part may add to or replace it:

- ``none``: the box's own regression alone (BEVFormer).
- ``dense_map``: a CenterPoint-style conv head predicts a BEV velocity map ``(B, 2, H_bev, W_bev)``
  (m/s, trained at the GT centres, loss term ``det_vel_map``). With ``history`` it also sees the
  encoder's previous-frame BEV aligned to the current ego frame (BEVDet4D-style: concat -> 3x3
  convs with dilations 1, 2, 4, so it reaches +-7 cells), so a cell can compare where things are
  with where they were; with ``correlation_radius`` r > 0 also the cosine similarity of each
  current cell with the previous BEV's cells within r cells
  (:func:`~pipkit.models.ops.local_correlation`, (2r + 1)**2 channels). With ``from_map`` each
  box's velocity is the map at the box centre (bilinear) plus its own output (CenterPoint reads
  velocity from the dense head at the peak).
- ``cost_volume``: the map is the softmax-expected shift of that cost volume in m/s
  (:class:`~pipkit.models.heads.velocity.CostVolumeVelocity`), trained also by ``det_vel_shift``.
- ``track``: another part (``source``) gives the map; then the last layer's boxes take their
  velocity from a track (:func:`velocity_from_track`): the head also detects in the previous
  frame's aligned BEV (no gradient) and each box is paired with the detection nearest where its
  velocity puts it a frame earlier. Unbiased where the dense velocity shrinks towards 0, and as
  exact as the two centres.
"""

from __future__ import annotations

from collections.abc import Callable, Mapping, Sequence
from typing import Any, NamedTuple

import torch

from pipkit import registry
from pipkit.bases import DetVelocity
from pipkit.models.heads.velocity import CostVolumeVelocity, dilated_conv_head
from pipkit.models.ops.correlation import correlation_shifts, local_correlation
from pipkit.registry import register
from pipkit.validation import check_bool, check_positive, check_range


class VelocityMap(NamedTuple):
    """What a :class:`~pipkit.bases.DetVelocity` part computes from the BEVs.

    Attributes:
        velocity_mps: ``(B, 2, H_bev, W_bev)`` dense velocity (ego vx, vy; m/s), or None.
        shift_logits: ``(B, K, H_bev, W_bev)`` a cost volume's logits over its K shifts, or None.
    """

    velocity_mps: torch.Tensor | None = None
    shift_logits: torch.Tensor | None = None


class ShiftWindow(NamedTuple):
    """A cost volume's window, which the ``det_vel_shift`` loss turns GT velocities into shift targets by."""

    radius: int
    frame_interval_s: float


class PreviousDetections(NamedTuple):
    """The head's detections in the previous frame's aligned BEV, for a track.

    Attributes:
        xy_m: ``(B, P, 2)`` box centres in the current ego frame (m).
        scores: ``(B, P)`` their scores in [0, 1], as the post-processing scores them.
    """

    xy_m: torch.Tensor
    scores: torch.Tensor


def velocity_from_track(
    boxes: torch.Tensor,
    previous_xy: torch.Tensor,
    previous_scores: torch.Tensor,
    interval_s: float,
    gate_m: float,
    min_score: float,
    min_speed_mps: float,
) -> torch.Tensor:
    """Each box's velocity from the displacement to its detection in the previous frame.

    A box at ``xy`` with velocity ``v`` was near ``xy - v * interval_s`` a frame earlier; its
    track is the previous-frame detection scored ``>= min_score`` nearest that point, if it lies
    within ``gate_m``. Where the tracked velocity ``(xy - previous) / interval_s`` is at least
    ``min_speed_mps`` it replaces ``v`` (below that, detection noise of ~1 m outweighs the
    displacement, and the box keeps ``v``). No gradient flows through the tracked velocity.

    Args:
        boxes: ``(B, Q, 10)`` (x, y, z, w, l, h, sin, cos, vx, vy), ego frame (m, m/s).
        previous_xy: ``(B, P, 2)`` previous-frame detection centres in the current ego frame (m).
        previous_scores: ``(B, P)`` their scores in [0, 1].

    Returns:
        ``(B, Q, 10)``, only the velocity columns changed.
    """
    xy, velocity = boxes[..., :2].detach().float(), boxes[..., 8:10]
    if previous_xy.shape[1] == 0:
        return boxes
    expected = xy - velocity.detach().float() * interval_s  # (B, Q, 2)
    dist = torch.cdist(expected, previous_xy.detach().float())  # (B, Q, P)
    dist = dist.masked_fill(~(previous_scores >= min_score)[:, None, :], float("inf"))
    nearest, index = dist.min(dim=-1)  # (B, Q)
    matched = previous_xy.detach().float().gather(1, index[..., None].expand(-1, -1, 2))
    tracked = (xy - matched) / interval_s
    use = (nearest <= gate_m) & (tracked.norm(dim=-1) >= min_speed_mps)
    return torch.cat([boxes[..., :8], torch.where(use[..., None], tracked.to(velocity.dtype), velocity)], dim=-1)


@register("det_velocity", "none")
class NoVelocityMap(DetVelocity):
    """No velocity part: each box's velocity is its own regression (BEVFormer).

    Args:
        embed_dims, bev_range_m: given by the head (not used).
    """

    def __init__(self, embed_dims: int, bev_range_m: Sequence[float]) -> None:
        super().__init__()

    def forward(self, bev: torch.Tensor, history_bev: torch.Tensor | None = None) -> VelocityMap:
        """No map: ``VelocityMap(None, None)``."""
        return VelocityMap()


@register("det_velocity", "dense_map")
class DenseVelocityMap(DetVelocity):
    """A conv head's dense velocity map; see the module docstring.

    Args:
        embed_dims, bev_range_m: given by the head.
        history: the head also reads the aligned previous-frame BEV (the det head then needs it).
        correlation_radius: r > 0 also feeds it the (2r + 1)**2 cosines of each current cell with the
            previous BEV's cells within r cells (with 2 m cells and 0.5 s between frames, r = 3 covers
            12 m/s); needs ``history``. 0: off.
        from_map: each box's velocity is the map at its centre plus its own output; false: the map is
            only trained (``det_vel_map``).
    """

    def __init__(self, embed_dims: int, bev_range_m: Sequence[float], *, history: bool = False,
                 correlation_radius: int = 0, from_map: bool = True) -> None:
        super().__init__()
        self.needs_history_bev = check_bool("history", history)
        self.from_map = check_bool("from_map", from_map)
        radius = int(check_range("correlation_radius", correlation_radius, 0))
        if radius != correlation_radius or (radius and not history):
            raise ValueError(f"correlation_radius must be an integer >= 0 and needs history=true, got "
                             f"{correlation_radius} with history={history}")
        self.correlation_radius = radius
        in_channels = embed_dims
        if history:  # the previous BEV, and the cost volume's (2r + 1)**2 cosines
            in_channels += embed_dims + (len(correlation_shifts(radius)) if radius else 0)
        self.map_head = dilated_conv_head(in_channels, embed_dims, 3 if history else 1, 2)

    def forward(self, bev: torch.Tensor, history_bev: torch.Tensor | None = None) -> VelocityMap:
        """``bev`` (and with ``history`` the aligned ``history_bev``), ``(B, C, H, W)`` -> the map ``(B, 2, H, W)``."""
        vel_in = bev if history_bev is None else torch.cat([bev, history_bev], dim=1)
        if self.correlation_radius:
            corr = local_correlation(bev, history_bev, self.correlation_radius)
            vel_in = torch.cat([vel_in, corr.to(vel_in.dtype)], dim=1)
        return VelocityMap(self.map_head(vel_in))


@register("det_velocity", "cost_volume")
class CostVolumeVelocityMap(DetVelocity):
    """The dense velocity map as the expected shift of the two BEVs' cost volume; see the module docstring.

    Args:
        embed_dims, bev_range_m: given by the head.
        radius: r >= 1 cells; ``(2r + 1)**2`` candidate shifts, speeds up to r cells per frame per axis.
        frame_interval_s: seconds between the previous and the current frame (nuScenes key frames:
            0.5 s times ``data.history_stride``).
        from_map: each box's velocity is the map at its centre plus its own output.
    """

    needs_history_bev = True

    def __init__(self, embed_dims: int, bev_range_m: Sequence[float], *, radius: int, frame_interval_s: float,
                 from_map: bool = True) -> None:
        super().__init__()
        self.from_map = check_bool("from_map", from_map)
        self.map_head = CostVolumeVelocity(embed_dims, radius, frame_interval_s, bev_range_m)
        self.shift_window = ShiftWindow(self.map_head.radius, self.map_head.frame_interval_s)

    def forward(self, bev: torch.Tensor, history_bev: torch.Tensor | None = None) -> VelocityMap:
        """``(bev, history_bev)`` -> the map ``(B, 2, H, W)`` (m/s) and its shift logits ``(B, K, H, W)``."""
        return VelocityMap(*self.map_head(bev, history_bev))


@register("det_velocity", "track")
class TrackVelocity(DetVelocity):
    """Velocity from tracks to the previous frame's detections, over another part's map; see the module docstring.

    Args:
        embed_dims, bev_range_m: given by the head (and handed to ``source``).
        source: the ``det_velocity`` config node of the part that gives the map and the boxes' velocity
            before the track (e.g. ``{name: cost_volume, ...}``).
        frame_interval_s: seconds between the previous and the current frame (a cost-volume source's must be
            the same).
        gate_m: a box pairs with the previous detection nearest where its velocity puts it, within this (m).
        min_score: the least score of a previous-frame detection to pair with.
        min_speed_mps: a tracked velocity slower than this leaves the box's own velocity.
    """

    needs_history_bev = True

    def __init__(self, embed_dims: int, bev_range_m: Sequence[float], *, source: Mapping[str, Any],
                 frame_interval_s: float, gate_m: float = 4.0, min_score: float = 0.3,
                 min_speed_mps: float = 3.0) -> None:
        super().__init__()
        self.frame_interval_s = check_positive("frame_interval_s", frame_interval_s)
        self.track = {"gate_m": check_positive("gate_m", gate_m),
                      "min_score": check_range("min_score", min_score, 0.0, 1.0),
                      "min_speed_mps": check_positive("min_speed_mps", min_speed_mps)}
        if isinstance(source, Mapping) and source.get("name") == "track":
            raise ValueError("a track's source must give a velocity map, not another track")
        self.source = registry.build("det_velocity", source, embed_dims=embed_dims, bev_range_m=bev_range_m)
        self.from_map, self.shift_window = self.source.from_map, self.source.shift_window
        if self.shift_window is not None and self.shift_window.frame_interval_s != self.frame_interval_s:
            raise ValueError(f"frame_interval_s={self.frame_interval_s} differs from its source's "
                             f"{self.shift_window.frame_interval_s}: both frames are the same two")

    def forward(self, bev: torch.Tensor, history_bev: torch.Tensor | None = None) -> VelocityMap:
        """The source's map (it gets ``history_bev`` where it reads it)."""
        return self.source(bev, history_bev if self.source.needs_history_bev else None)

    def refine(self, boxes: torch.Tensor, history_bev: torch.Tensor,
               detect: Callable[[torch.Tensor], PreviousDetections]) -> torch.Tensor:
        """``boxes (B, Q, 10)`` with the velocity of their track in ``detect(history_bev)``'s detections."""
        previous = detect(history_bev)
        return velocity_from_track(boxes, previous.xy_m, previous.scores, self.frame_interval_s, **self.track)


__all__ = ["CostVolumeVelocityMap", "DenseVelocityMap", "NoVelocityMap", "PreviousDetections", "ShiftWindow",
           "TrackVelocity", "VelocityMap", "velocity_from_track"]
