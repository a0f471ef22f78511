"""The road frame of the map heads (`model.map_head.road_frame`): the road angle read from a BEV
segmentation on hand-drawn grids of lines, the BEV resampled in the turned frame (a feature at a
known ego point lands where the turn puts it), and the heads that decode there: points back in
the ego frame and inside map_range_m, the ego frame itself where the roads run along its axes,
gradient to the angle term, and the bad options named."""

from __future__ import annotations

import math

import pytest
import torch
from torch import nn

from pipkit.models.heads.map import MapTRHead
from pipkit.models.heads.map_decoupled import MapTRDecoupledHead
from pipkit.models.heads.road_frame import resample_to_road_frame, road_angle_rad, road_to_ego

pytestmark = pytest.mark.usefixtures("one_thread")

GRID_RANGE = (-32.0, 32.0, -32.0, 32.0)  # 32 x 32 cells of 2 m, as the demo's BEV
HEAD_BEV_RANGE = (-32.0, 32.0, -16.0, 16.0)  # not square: x and y must not be swapped
MAP_RANGE = (-30.0, 30.0, -15.0, 15.0)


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


def test_noise_has_no_road_angle_below_the_coherence_floor() -> None:
    """Random logits have a coherence under 0.1; with min_coherence 0.3 their angle is 0, while the
    drawn grid keeps its angle."""
    torch.manual_seed(0)
    logits = torch.cat([torch.randn(1, 3, 32, 32), street_grid_logits(25.0)])
    free, coherence = road_angle_rad(logits, GRID_RANGE)
    floored, _ = road_angle_rad(logits, GRID_RANGE, min_coherence=0.3)
    assert float(coherence[0]) < 0.1 and float(coherence[1]) > 0.7
    assert float(floored[0]) == 0.0 and float(floored[1]) == pytest.approx(float(free[1]))


@pytest.mark.parametrize("deg", [30.0, -20.0, 45.0], ids=["30deg", "minus-20deg", "45deg"])
def test_resampled_bev_shows_an_ego_point_where_the_turn_puts_it(deg: float) -> None:
    """One hot cell at ego point q: in the BEV resampled in the frame turned by a, the largest
    response lies within one cell (2 m) of the road-frame point R(-a) q, and road_to_ego takes
    that cell's centre back to within a cell of q."""
    bev = torch.zeros(1, 1, 32, 32)
    i, j = 20, 9
    bev[0, 0, i, j] = 1.0
    x, y = cell_centres(GRID_RANGE, 32, 32)
    q = torch.stack([x[i, j], y[i, j]])
    angle = torch.tensor([math.radians(deg)])
    road = resample_to_road_frame(bev, angle, GRID_RANGE)
    k = int(road.flatten().argmax())
    centre = torch.stack([x.flatten()[k], y.flatten()[k]])
    expected = road_to_ego(q[None], -angle, batch_dim=0)[0]
    assert (centre - expected).norm() < 2.0
    assert (road_to_ego(centre[None], angle, batch_dim=0)[0] - q).norm() < 2.0


def test_resampling_at_angle_zero_is_the_identity_and_passes_gradient() -> None:
    """Angle 0 samples the cell centres exactly (a non-square grid included), and the resampled
    BEV sends gradient back to the BEV."""
    torch.manual_seed(1)
    bev = torch.randn(2, 4, 16, 8, requires_grad=True)
    same = resample_to_road_frame(bev, torch.zeros(2), HEAD_BEV_RANGE)
    torch.testing.assert_close(same, bev, rtol=0.0, atol=1e-6)
    resample_to_road_frame(bev, torch.tensor([0.3, -0.5]), HEAD_BEV_RANGE).sum().backward()
    assert bev.grad is not None and bev.grad.abs().sum() > 0


def test_road_to_ego_turns_each_sample_along_its_batch_dim() -> None:
    """(L, B, N, P, 2) points with batch_dim 1: sample 0 turned by +90 deg, sample 1 not."""
    pts = torch.tensor([1.0, 0.0]).expand(2, 2, 3, 4, 2)
    out = road_to_ego(pts, torch.tensor([math.pi / 2, 0.0]), batch_dim=1)
    torch.testing.assert_close(out[:, 0], torch.tensor([0.0, 1.0]).expand(2, 3, 4, 2), rtol=0.0, atol=1e-6)
    torch.testing.assert_close(out[:, 1], pts[:, 1])


def small_head(cls=MapTRHead, **kw) -> MapTRHead:
    args = dict(embed_dims=16, num_instances=6, num_points=5, num_layers=2, num_heads=4, num_cross_points=2,
                bev_range_m=HEAD_BEV_RANGE, map_range_m=MAP_RANGE, dropout=0.0, bev_segmentation=True)
    args.update(kw)
    return cls(**args)


class FixedSegmentation(nn.Module):
    """A segmentation head that shows the same logits ``(1, C, H, W)`` for every BEV."""

    def __init__(self, logits: torch.Tensor) -> None:
        super().__init__()
        self.logits = logits

    def forward(self, bev: torch.Tensor) -> torch.Tensor:
        return self.logits.expand(bev.shape[0], -1, -1, -1)


def with_segmentation(head: MapTRHead, deg: float) -> MapTRHead:
    """``head`` whose segmentation always shows the drawn street grid at ``deg`` (on its BEV grid)."""
    head.seg_head = FixedSegmentation(street_grid_logits(deg, HEAD_BEV_RANGE, (32, 16)))
    return head


@pytest.mark.parametrize("cls", [MapTRHead, MapTRDecoupledHead], ids=["maptr", "maptr_decoupled"])
def test_a_head_in_the_road_frame_returns_ego_points_inside_the_map_range(cls) -> None:
    """Where the segmentation shows roads at 25 deg the points (primary and, in training, the
    auxiliary queries') come back finite and inside map_range_m, and differ from the ego-frame
    decoding of the same weights; where it shows them along the axes the road frame is the ego
    frame: the same outputs as road_frame=false."""
    torch.manual_seed(2)
    road = small_head(cls, road_frame=True)
    plain = small_head(cls, road_frame=False)
    plain.load_state_dict({k: v for k, v in road.state_dict().items() if not k.startswith("road_angle_embed")})
    bev = torch.randn(2, 16, 32, 16)  # 2 m cells
    for head in (road, plain):
        with_segmentation(head, 25.0)
    out = road.train()(bev)
    keys = [k for k in out if k.startswith("map_pts")]
    assert keys == (["map_pts", "map_pts_aux"] if cls is MapTRDecoupledHead else ["map_pts"])
    for key in keys:
        pts = out[key]
        assert torch.isfinite(pts).all()
        assert (pts[..., 0] >= MAP_RANGE[0]).all() and (pts[..., 0] <= MAP_RANGE[1]).all()
        assert (pts[..., 1] >= MAP_RANGE[2]).all() and (pts[..., 1] <= MAP_RANGE[3]).all()
    road.eval()
    plain.eval()
    assert not torch.allclose(road(bev)["map_pts"], plain(bev)["map_pts"], atol=1e-3)
    for head in (road, plain):
        with_segmentation(head, 0.0)
    a, b = road(bev), plain(bev)
    for key in ("map_logits", "map_pts", "map_point_feats"):
        torch.testing.assert_close(a[key], b[key], rtol=0.0, atol=1e-5)


def test_the_road_angle_term_learns() -> None:
    """The angle term (zero at the start) gets gradient from the points where the roads are turned."""
    torch.manual_seed(3)
    head = with_segmentation(small_head(road_frame=True), 25.0)
    assert head.road_angle_embed.weight.abs().sum() == 0
    head(torch.randn(1, 16, 32, 16))["map_pts"].sum().backward()
    assert head.road_angle_embed.weight.grad.abs().sum() > 0


@pytest.mark.parametrize(
    ("kw", "needle"),
    [({"bev_segmentation": False, "road_frame": True}, "needs bev_segmentation=true"),
     ({"road_frame": True, "road_frame_min_coherence": 1.5}, r"road_frame_min_coherence must be in \[0, 1\], got 1.5")],
    ids=["no-segmentation", "coherence-past-1"],
)
def test_bad_road_frame_options_are_named(kw, needle: str) -> None:
    with pytest.raises(ValueError, match=needle):
        small_head(**kw)


def test_the_road_frame_holds_under_bf16_autocast() -> None:
    """Under CPU bf16 autocast (the demo's precision where the CPU has bf16) the angle comes back
    float32 and still within 1 deg, a BEV resampled at angle 0 is the BEV (the grid is built in
    float32, so the cell centres do not move), and a head on axis-aligned roads decodes as without
    the road frame."""
    torch.manual_seed(4)
    bev = torch.randn(1, 16, 32, 16).bfloat16()
    with torch.autocast("cpu", dtype=torch.bfloat16):
        angle, _ = road_angle_rad(street_grid_logits(25.0).bfloat16(), GRID_RANGE)
        same = resample_to_road_frame(bev, torch.zeros(1), HEAD_BEV_RANGE)
        road = with_segmentation(small_head(road_frame=True), 0.0).eval()
        plain = with_segmentation(small_head(road_frame=False), 0.0).eval()
        plain.load_state_dict({k: v for k, v in road.state_dict().items() if not k.startswith("road_angle_embed")})
        a, b = road(bev.float())["map_pts"], plain(bev.float())["map_pts"]
    assert angle.dtype == torch.float32 and abs(math.degrees(float(angle)) - 25.0) < 1.0
    assert same.dtype == torch.bfloat16 and torch.equal(same, bev)
    torch.testing.assert_close(a.float(), b.float(), rtol=0.0, atol=1e-2)
