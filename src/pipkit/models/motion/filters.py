"""Agent-wise map filters: which map instances each agent's motion queries may attend to.

Every filter follows the :class:`~pipkit.bases.MapFilter` contract::

    forward(map_scores (B, N_I), closest_dist_m (B, N_A, N_I)) -> mask (B, N_A, N_I) bool

``map_scores`` is the max class probability of each map instance, ``closest_dist_m`` the
distance (metres) from each agent centre to the closest point of each instance. True keeps
the instance. An instance the caller wants gone for sure (padding) arrives with an infinite
distance; every filter but ``none`` then drops it, and the Motion Interactor additionally
ANDs its own validity mask, so ``none`` is safe too.

Entries (``model/map_filter=<name>``):

- ``score_distance`` (the paper's default): score >= tau and distance <= mu.
- ``score``: score >= tau only.
- ``distance``: distance <= mu only.
- ``topk_nearest``: the k instances closest to each agent (finite distances only).
- ``none``: keep everything.
"""

from __future__ import annotations

import torch

from pipkit.bases import MapFilter
from pipkit.registry import register


def _check(map_scores: torch.Tensor, closest_dist_m: torch.Tensor) -> None:
    if map_scores.dim() != 2 or closest_dist_m.dim() != 3:
        raise ValueError(
            f"map filter expects map_scores (B, N_I) and closest_dist_m (B, N_A, N_I), got "
            f"{tuple(map_scores.shape)} and {tuple(closest_dist_m.shape)}"
        )
    if map_scores.shape[0] != closest_dist_m.shape[0] or map_scores.shape[1] != closest_dist_m.shape[2]:
        raise ValueError(
            f"map filter: map_scores {tuple(map_scores.shape)} does not match closest_dist_m "
            f"{tuple(closest_dist_m.shape)} in B or N_I"
        )


@register("map_filter", "none")
class NoFilter(MapFilter):
    """Keeps every instance for every agent."""

    def forward(self, map_scores: torch.Tensor, closest_dist_m: torch.Tensor) -> torch.Tensor:
        """-> (B, N_A, N_I) all True."""
        _check(map_scores, closest_dist_m)
        return torch.ones_like(closest_dist_m, dtype=torch.bool)


@register("map_filter", "score")
class ScoreFilter(MapFilter):
    """Keeps instances whose max class score is >= ``score_threshold`` (the same for every agent)."""

    def __init__(self, score_threshold: float = 0.5) -> None:
        super().__init__()
        self.score_threshold = float(score_threshold)

    def forward(self, map_scores: torch.Tensor, closest_dist_m: torch.Tensor) -> torch.Tensor:
        """-> (B, N_A, N_I): ``map_scores >= tau`` broadcast over agents."""
        _check(map_scores, closest_dist_m)
        keep = map_scores >= self.score_threshold  # (B, N_I)
        return keep[:, None, :].expand_as(closest_dist_m).clone()


@register("map_filter", "distance")
class DistanceFilter(MapFilter):
    """Keeps instances whose closest point lies within ``max_distance_m`` of the agent."""

    def __init__(self, max_distance_m: float = 20.5) -> None:
        super().__init__()
        self.max_distance_m = float(max_distance_m)

    def forward(self, map_scores: torch.Tensor, closest_dist_m: torch.Tensor) -> torch.Tensor:
        """-> (B, N_A, N_I): ``closest_dist_m <= mu``."""
        _check(map_scores, closest_dist_m)
        return closest_dist_m <= self.max_distance_m


@register("map_filter", "score_distance")
class ScoreDistanceFilter(MapFilter):
    """The paper's filter: score >= tau (``score_threshold``) AND distance <= mu (``max_distance_m``)."""

    def __init__(self, score_threshold: float = 0.5, max_distance_m: float = 20.5) -> None:
        super().__init__()
        self.score_threshold = float(score_threshold)
        self.max_distance_m = float(max_distance_m)

    def forward(self, map_scores: torch.Tensor, closest_dist_m: torch.Tensor) -> torch.Tensor:
        """-> (B, N_A, N_I): ``(map_scores >= tau)[:, None] & (closest_dist_m <= mu)``."""
        _check(map_scores, closest_dist_m)
        by_score = (map_scores >= self.score_threshold)[:, None, :]
        return by_score & (closest_dist_m <= self.max_distance_m)


@register("map_filter", "topk_nearest")
class TopKNearestFilter(MapFilter):
    """Keeps, for each agent, the ``k`` instances with the smallest closest-point distance.

    Ties are broken by ``torch.topk``; infinite distances (padding) are never kept, so an
    agent may keep fewer than ``k``. ``k >= N_I`` keeps every finite instance.
    """

    def __init__(self, k: int = 16) -> None:
        super().__init__()
        if int(k) < 0:
            raise ValueError(f"topk_nearest: k must be >= 0, got {k}")
        self.k = int(k)

    def forward(self, map_scores: torch.Tensor, closest_dist_m: torch.Tensor) -> torch.Tensor:
        """-> (B, N_A, N_I): True at the k nearest finite instances of each agent."""
        _check(map_scores, closest_dist_m)
        k = min(self.k, closest_dist_m.shape[-1])
        idx = closest_dist_m.topk(k, dim=-1, largest=False).indices  # (B, N_A, k)
        keep = torch.zeros_like(closest_dist_m, dtype=torch.bool)
        keep.scatter_(-1, idx, True)
        return keep & torch.isfinite(closest_dist_m)
