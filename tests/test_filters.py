"""Agent-wise map filters: hand-computed masks for every entry, and every yaml builds."""

from __future__ import annotations

import math
from pathlib import Path

import pytest
import torch
from omegaconf import OmegaConf

from pipkit import registry
from pipkit.bases import MapFilter
from pipkit.config import config_root
from pipkit.models.motion import filters  # noqa: F401  (registers the entries)
from pipkit.models.motion.filters import (
    DistanceFilter,
    NoFilter,
    ScoreDistanceFilter,
    ScoreFilter,
    TopKNearestFilter,
)

INF = math.inf
# One sample, 4 instances, 2 agents. Scores straddle tau = 0.5 (0.5 itself is kept: >=),
# distances straddle mu = 20.5 (20.5 itself is kept: <=); instance 3 is padding (inf).
SCORES = torch.tensor([[0.9, 0.5, 0.49, 0.95]])
DIST = torch.tensor([[[3.0, 20.5, 1.0, INF], [25.0, 2.0, 20.6, INF]]])

CASES = [
    pytest.param(NoFilter(), [[1, 1, 1, 1], [1, 1, 1, 1]], id="none"),
    pytest.param(ScoreFilter(0.5), [[1, 1, 0, 1], [1, 1, 0, 1]], id="score"),
    pytest.param(DistanceFilter(20.5), [[1, 1, 1, 0], [0, 1, 0, 0]], id="distance"),
    pytest.param(ScoreDistanceFilter(0.5, 20.5), [[1, 1, 0, 0], [0, 1, 0, 0]], id="score_distance"),
    pytest.param(ScoreDistanceFilter(0.95, 30.0), [[0, 0, 0, 0], [0, 0, 0, 0]], id="score_distance-strict"),
    pytest.param(TopKNearestFilter(2), [[1, 0, 1, 0], [0, 1, 1, 0]], id="topk_nearest-2"),
    pytest.param(TopKNearestFilter(10), [[1, 1, 1, 0], [1, 1, 1, 0]], id="topk_nearest-k_above_N_I"),
    pytest.param(TopKNearestFilter(0), [[0, 0, 0, 0], [0, 0, 0, 0]], id="topk_nearest-0"),
]


@pytest.mark.parametrize(("filt", "expected"), CASES)
def test_filter_mask_equals_hand_computed_case(filt: torch.nn.Module, expected: list[list[int]]) -> None:
    """Each filter's (B, N_A, N_I) bool mask equals the mask worked out by hand for SCORES / DIST."""
    mask = filt(SCORES, DIST)
    assert mask.dtype == torch.bool
    assert mask.shape == DIST.shape
    assert mask[0].int().tolist() == expected


def test_score_filter_is_the_same_for_every_agent_and_sample() -> None:
    """The score filter depends only on each sample's scores (B = 2, different scores per sample)."""
    scores = torch.tensor([[0.2, 0.8], [0.7, 0.1]])
    dist = torch.rand(2, 3, 2) * 100
    mask = ScoreFilter(0.5)(scores, dist)
    assert mask.int().tolist() == [[[0, 1]] * 3, [[1, 0]] * 3]


def test_filter_rejects_mismatched_shapes() -> None:
    """N_I of map_scores and closest_dist_m must agree; a mismatch is a ValueError, not a silent broadcast."""
    with pytest.raises(ValueError, match="does not match"):
        ScoreDistanceFilter()(torch.rand(1, 3), torch.rand(1, 2, 4))


@pytest.mark.parametrize("path", sorted((config_root() / "model" / "map_filter").glob("*.yaml")), ids=lambda p: p.stem)
def test_every_filter_yaml_builds_through_the_registry(path: Path) -> None:
    """conf/model/map_filter/<name>.yaml names a registered filter and its keys are exactly its arguments."""
    cfg = OmegaConf.load(path)
    built = registry.build("map_filter", cfg)
    assert isinstance(built, MapFilter)
    mask = built(SCORES, DIST)
    assert mask.shape == DIST.shape and mask.dtype == torch.bool


def test_default_filter_yaml_has_the_paper_values() -> None:
    """score_distance.yaml holds tau = 0.5 and mu = 20.5 m."""
    cfg = OmegaConf.load(config_root() / "model" / "map_filter" / "score_distance.yaml")
    built = registry.build("map_filter", cfg)
    assert (built.score_threshold, built.max_distance_m) == (0.5, 20.5)
