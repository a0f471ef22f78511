"""The road angle of a BEV map segmentation (`pipkit.metrics.road_angle`, the angle `bench/diagnose_map.py`
compares with the GT dividers'): hand-drawn grids of lines read within 1 deg modulo a quarter turn, noise
without coherence, and float32 under bf16 autocast."""

from __future__ import annotations

import math

import pytest
import torch

from pipkit.metrics.road_angle import road_angle_rad

pytestmark = pytest.mark.usefixtures("one_thread")

GRID_RANGE = (-32.0, 32.0, -32.0, 32.0)  # 32 x 32 cells of 2 m, as the demo's BEV


def cell_centres(bev_range_m, h: int, w: int) -> tuple[torch.Tensor, torch.Tensor]:
    x_min, x_max, y_min, y_max = bev_range_m
    xs = x_min + (torch.arange(h) + 0.5) * (x_max - x_min) / h
    ys = y_min + (torch.arange(w) + 0.5) * (y_max - y_min) / w
    return torch.meshgrid(xs, ys, indexing="ij")


def street_grid_logits(deg: float, bev_range_m=GRID_RANGE, shape=(32, 32), channels: int = 3) -> torch.Tensor:
    """``(1, channels, H, W)`` logits of three parallel lines at ``deg`` to ego x (offsets 0, 7, -10 m)
    and one crossing them at right angles, each 2 m wide (a triangle profile), in channel 0."""
    x, y = cell_centres(bev_range_m, *shape)
    a = math.radians(deg)
    prob = torch.zeros(shape)
    for offset in (0.0, 7.0, -10.0):  # distance along the normal (-sin a, cos a)
        prob = torch.maximum(prob, (1 - (-x * math.sin(a) + y * math.cos(a) - offset).abs() / 2).clamp(min=0))
    prob = torch.maximum(prob, (1 - (x * math.cos(a) + y * math.sin(a) - 5.0).abs() / 2).clamp(min=0))
    logits = torch.full((1, channels, *shape), -8.0)
    logits[0, 0] = torch.logit(prob.clamp(1e-3, 1 - 1e-3))
    return logits


@pytest.mark.parametrize(
    ("deg", "expected_deg"),
    [(0.0, 0.0), (10.0, 10.0), (25.0, 25.0), (-30.0, -30.0), (44.0, 44.0),
     (60.0, -30.0),  # a quarter turn from -30: the same street grid
     (90.0, 0.0)],
    ids=["along-axes", "10deg", "25deg", "minus-30deg", "44deg", "60-is-minus-30", "90-is-0"],
)
def test_road_angle_of_a_drawn_street_grid(deg: float, expected_deg: float) -> None:
    """Lines at deg to ego x and one across them give the angle modulo 90 deg within 1 deg, with a
    coherence past 0.7 (the Scharr gradient's anisotropy on 2 m cells stays under 1 deg)."""
    angle, coherence = road_angle_rad(street_grid_logits(deg), GRID_RANGE)
    assert angle.shape == coherence.shape == (1,)
    assert abs(math.degrees(float(angle)) - expected_deg) < 1.0
    assert float(coherence) > 0.7


def test_a_non_square_grid_keeps_x_and_y_apart() -> None:
    """On a 64 m x 32 m grid of 32 x 16 cells (rows along x, columns along y) the angle is still the
    lines' own: a swap of the axes would read -25 deg for 25."""
    angle, _ = road_angle_rad(street_grid_logits(25.0, (-32.0, 32.0, -16.0, 16.0), (32, 16)), (-32.0, 32.0, -16.0, 16.0))
    assert abs(math.degrees(float(angle)) - 25.0) < 1.0


def test_noise_has_a_low_coherence() -> None:
    """Random logits have a coherence under 0.1, while the drawn grid beside them in the batch keeps
    its own angle and a coherence past 0.7."""
    torch.manual_seed(0)
    logits = torch.cat([torch.randn(1, 3, 32, 32), street_grid_logits(25.0)])
    angle, coherence = road_angle_rad(logits, GRID_RANGE)
    assert float(coherence[0]) < 0.1 and float(coherence[1]) > 0.7
    assert abs(math.degrees(float(angle[1])) - 25.0) < 1.0


def test_the_road_angle_is_float32_under_bf16_autocast() -> None:
    """Under CPU bf16 autocast (the demo's precision where the CPU has bf16) the angle comes back
    float32 and still within 1 deg."""
    with torch.autocast("cpu", dtype=torch.bfloat16):
        angle, coherence = road_angle_rad(street_grid_logits(25.0).bfloat16(), GRID_RANGE)
    assert angle.dtype == coherence.dtype == torch.float32
    assert abs(math.degrees(float(angle)) - 25.0) < 1.0


def test_logits_of_the_wrong_rank_are_refused() -> None:
    with pytest.raises(ValueError, match=r"road_angle_rad needs \(B, C, H, W\) logits, got \(3, 32, 32\)"):
        road_angle_rad(torch.zeros(3, 32, 32), GRID_RANGE)
