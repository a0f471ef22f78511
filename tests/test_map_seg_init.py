"""Map queries started on the BEV segmentation's lines (`model.map_head.query_init=segmentation`):
the peaks of a hand-drawn segmentation lie on its lines and inside map_range_m, each line's direction
is read within a few degrees at any angle, the start points lie evenly along it, the head decodes
from them (and its first layer refines them), every parameter learns, it trains inside the full
model and under bf16 autocast, `query_init=mixed` starts only the sure slots there, and the bad
options are named."""

from __future__ import annotations

import math
import re

import pytest
import torch

from pipkit.commands.build import build_module
from pipkit.config import compose
from pipkit.data.types import collate_samples
from pipkit.losses.det_map import MapLoss
from pipkit.losses.map_raster import map_segmentation_loss
from pipkit.models.heads.common import metres_to_normalized, normalized_to_metres
from pipkit.models.heads.det import cell_uv
from pipkit.models.heads.map import MapTRHead
from pipkit.models.heads.map_seg_init import line_directions, line_peaks, line_references, sample_bev
from test_pip import TINY, sample

pytestmark = pytest.mark.usefixtures("one_thread")

GRID_RANGE = (-32.0, 32.0, -32.0, 32.0)  # 32 x 32 cells of 2 m, as the demo's BEV
HEAD_BEV_RANGE = (-32.0, 32.0, -16.0, 16.0)  # not square: x and y must not be swapped
MAP_RANGE = (-30.0, 30.0, -15.0, 15.0)
C = 32


def cell_centres(bev_range_m, h: int, w: int) -> tuple[torch.Tensor, torch.Tensor]:
    x_min, x_max, y_min, y_max = bev_range_m
    xs = x_min + (torch.arange(h) + 0.5) * (x_max - x_min) / h
    ys = y_min + (torch.arange(w) + 0.5) * (y_max - y_min) / w
    return torch.meshgrid(xs, ys, indexing="ij")


def drawn_line_logits(deg: float, offset_m: float = 3.0, cls: int = 2, bev_range_m=GRID_RANGE,
                      shape=(32, 32)) -> torch.Tensor:
    """``(1, 3, H, W)`` logits of one 2 m wide line (triangle profile) at ``deg`` to ego x, ``offset_m``
    from the ego along its normal (-sin, cos), in class ``cls``; the other classes at -8."""
    x, y = cell_centres(bev_range_m, *shape)
    a = math.radians(deg)
    prob = (1 - (-x * math.sin(a) + y * math.cos(a) - offset_m).abs() / 2).clamp(min=0)
    logits = torch.full((1, 3, *shape), -8.0)
    logits[0, cls] = torch.logit(prob.clamp(1e-3, 1 - 1e-3))
    return logits


def distance_to_line_m(xy: torch.Tensor, deg: float, offset_m: float) -> torch.Tensor:
    a = math.radians(deg)
    return (-xy[..., 0] * math.sin(a) + xy[..., 1] * math.cos(a) - offset_m).abs()


def angle_off_deg(direction: torch.Tensor, deg: float) -> torch.Tensor:
    """Angle between unit vectors ``(..., 2)`` and the direction ``deg``, modulo 180 deg (a line has no sign)."""
    a = math.radians(deg)
    cos = (direction[..., 0] * math.cos(a) + direction[..., 1] * math.sin(a)).abs().clamp(max=1.0)
    return torch.rad2deg(torch.acos(cos))


def small_head(**kw) -> MapTRHead:
    args = dict(embed_dims=C, num_instances=4, num_points=5, num_layers=2, num_heads=4, num_cross_points=2,
                bev_range_m=GRID_RANGE, map_range_m=MAP_RANGE, dropout=0.0, bev_segmentation=True,
                query_init="segmentation")
    args.update(kw)
    return MapTRHead(**args)


@pytest.mark.parametrize("deg", [0.0, 25.0, -40.0, 60.0, 90.0], ids=["along-x", "25deg", "minus-40deg", "60deg", "along-y"])
def test_peaks_lie_on_the_drawn_line_with_its_class_and_direction(deg: float) -> None:
    """The 3 strongest peaks of one drawn boundary (class 2) at deg lie within 1 m of it, inside the map
    range, carry class 2, and the direction read there is within 3 deg of deg (modulo 180)."""
    logits = drawn_line_logits(deg)
    cells, classes, _ = line_peaks(logits, 3, GRID_RANGE, MAP_RANGE, kernel=5)
    assert cells.shape == classes.shape == (1, 3)
    assert classes.tolist() == [[2, 2, 2]]
    centre_m = normalized_to_metres(cell_uv(cells, (32, 32)), GRID_RANGE)
    assert (distance_to_line_m(centre_m, deg, 3.0) <= 1.0).all(), centre_m
    assert (centre_m[..., 0].abs() < 30).all() and (centre_m[..., 1].abs() < 15).all()
    direction = line_directions(logits, cells, classes, GRID_RANGE, window=5)
    assert direction.shape == (1, 3, 2)
    torch.testing.assert_close(direction.norm(dim=-1), torch.ones(1, 3))
    assert (angle_off_deg(direction, deg) < 3.0).all(), angle_off_deg(direction, deg)


def test_peaks_are_the_nms_maxima_inside_the_map_range_then_the_strongest_suppressed_cells() -> None:
    """Two lines along x (y = 3 and -9 m, cell centres) whose strength peaks every 16 m (x = -15, 1, 17 m
    inside the map range), and a stronger one at y = 25 m, outside it (the map ends at 15 m): the 6 peaks
    are exactly those maxima, sure at min_prob 0.9 (their probability is 0.95) and not at 0.96; 2 more are
    suppressed cells on the lines, one cell from a maximum, never sure."""
    x, y = cell_centres(GRID_RANGE, 32, 32)
    strength = 0.75 + 0.2 * torch.cos(2 * math.pi * (x - 1.0) / 16.0)
    prob = torch.zeros(32, 32)
    for y0 in (3.0, -9.0):
        prob = torch.maximum(prob, strength * (1 - (y - y0).abs() / 2).clamp(min=0))
    prob = torch.maximum(prob, (1 - (y - 25.0).abs() / 2).clamp(min=0))
    logits = torch.full((1, 3, 32, 32), -8.0)
    logits[0, 0] = torch.logit(prob.clamp(1e-3, 1 - 1e-3))
    cells, classes, sure = line_peaks(logits, 8, GRID_RANGE, MAP_RANGE, kernel=5, min_prob=0.9)
    centre_m = normalized_to_metres(cell_uv(cells, (32, 32)), GRID_RANGE)[0]
    got = {(round(float(px)), round(float(py))) for px, py in centre_m[:6]}
    assert got == {(px, py) for px in (-15, 1, 17) for py in (3, -9)}
    assert (classes == 0).all()
    assert set(centre_m[6:, 1].round().tolist()) <= {3.0, -9.0}  # the fill: on the lines
    next_to_max = (centre_m[6:, 0, None] - torch.tensor([-15.0, 1.0, 17.0])).abs().min(dim=1).values
    assert (next_to_max == 2.0).all()  # a cell from a maximum (the strongest suppressed ones)
    assert sure.tolist() == [[True] * 6 + [False] * 2]  # the maxima (0.95 >= 0.9) are sure, the fill is not
    assert not line_peaks(logits, 8, GRID_RANGE, MAP_RANGE, kernel=5, min_prob=0.96)[2].any()


def test_a_flat_neighbourhood_reads_ego_x_and_a_line_in_another_class_does_not_steer_it() -> None:
    """The direction is read in the peak's own class: a divider along y in class 0 does not turn the
    reading of class 1's empty map there, which is flat and so along ego x."""
    logits = drawn_line_logits(90.0, cls=0)
    cells, _, _ = line_peaks(logits, 1, GRID_RANGE, MAP_RANGE)
    direction = line_directions(logits, cells, torch.ones_like(cells), GRID_RANGE)
    torch.testing.assert_close(direction, torch.tensor([[[1.0, 0.0]]]))


def test_start_lines_are_even_centred_and_clamped_inside_the_map() -> None:
    """5 points over 2 x 8 m along (cos 30, sin 30) through a cell centre: 4 m apart, centred on it; a
    line through a cell near the map's x edge is clamped into [0.01, 0.99]."""
    cell = torch.tensor([[16 * 32 + 16, 1 * 32 + 16]])  # (1, 2): the cell at (1, 1) m and one at (-29, 1) m
    a = math.radians(30.0)
    direction = torch.tensor([[[math.cos(a), math.sin(a)], [1.0, 0.0]]])
    uv = line_references(cell, direction, 5, 8.0, (32, 32), GRID_RANGE, MAP_RANGE)
    assert uv.shape == (1, 2, 5, 2)
    pts_m = normalized_to_metres(uv, MAP_RANGE)[0, 0]
    torch.testing.assert_close(pts_m[2], torch.tensor([1.0, 1.0]))
    torch.testing.assert_close(pts_m.diff(dim=0).norm(dim=-1), torch.full((4,), 4.0))
    assert (uv >= 0.01).all() and (uv <= 0.99).all()
    assert uv[0, 1, 0, 0] == pytest.approx(0.01) and uv[0, 1, -1, 0] > 0.01  # -37 m is clamped, -21 m is not


def test_sample_bev_reads_the_feature_of_the_cell_under_a_point() -> None:
    """A BEV that holds each cell's ego (x, y) at its centre gives back a point's own coordinates there
    (rows along x, columns along y, on a non-square grid)."""
    x, y = cell_centres(HEAD_BEV_RANGE, 16, 8)
    bev = torch.stack([x, y])[None]  # (1, 2, 16, 8)
    pts_m = torch.tensor([[[10.0, -6.0], [-26.0, 2.0]]])  # cell centres
    got = sample_bev(bev, metres_to_normalized(pts_m, HEAD_BEV_RANGE))
    torch.testing.assert_close(got, pts_m)


def test_the_head_starts_on_the_segmentation_and_refines_from_there() -> None:
    """With the segmentation head drawing a line at 25 deg (its conv replaced by a constant map), the
    start points of every instance lie along it, and the first layer's points start there: with the
    point branch's last layer zeroed the head returns exactly the start lines (metres)."""
    torch.manual_seed(0)
    head = small_head().eval()
    drawn = drawn_line_logits(25.0)
    head.seg_head = torch.nn.Sequential()  # identity: the BEV's channels are the logits
    bev = torch.cat([drawn, torch.full((1, C - 3, 32, 32), -8.0)], dim=1)  # the line is the strongest channel
    for branch in head.reg_branches:
        torch.nn.init.zeros_(branch[-1].weight)
        torch.nn.init.zeros_(branch[-1].bias)
    _, _, reference, _ = head.segmentation_queries(bev, drawn)
    with torch.no_grad():
        out = head(bev)
    start_m = normalized_to_metres(reference, MAP_RANGE).view(1, 4, 5, 2)
    torch.testing.assert_close(out["map_pts"][0], start_m, atol=1e-4, rtol=0)
    torch.testing.assert_close(out["map_pts"][1], start_m, atol=1e-4, rtol=0)
    inside = (start_m[..., 0].abs() < 29.5) & (start_m[..., 1].abs() < 14.5)  # not clamped onto the edge
    assert inside.sum() >= 10
    assert (distance_to_line_m(start_m[inside], 25.0, 3.0) <= 1.5).all()
    steps = start_m.diff(dim=2)
    steps_dir = steps / steps.norm(dim=-1, keepdim=True)
    assert (angle_off_deg(steps_dir[inside[..., 1:]], 25.0) < 3.0).all()


def test_every_parameter_learns_and_two_elements_overfit() -> None:
    """Head + MapLoss + the map_seg raster on one fixed BEV: every parameter gets a gradient, and 80 Adam
    steps at least halve the loss (the segmentation chooses the start cells, which move as it learns)."""
    torch.manual_seed(0)
    head = small_head(num_instances=8).train()
    bev = torch.randn(1, C, 32, 32)
    line = torch.stack([torch.linspace(-20, 20, 7), torch.full((7,), 4.0)], -1)
    ring = torch.tensor([[0.0, -8.0], [6.0, -8.0], [6.0, -3.0], [0.0, -3.0], [0.0, -8.0], [0.0, -8.0], [0.0, -8.0]])
    gt_pts, gt_labels = [torch.stack([line, ring])], [torch.tensor([0, 1])]
    loss_fn = MapLoss(MAP_RANGE)
    opt = torch.optim.Adam(head.parameters(), lr=2e-3)
    history = []
    for step in range(80):
        out = head(bev)
        losses, _ = loss_fn(out["map_logits"], out["map_pts"], gt_pts, gt_labels)
        loss = losses["map_cls"] + losses["map_reg"] + map_segmentation_loss(out["map_bev_seg"], gt_pts, gt_labels, GRID_RANGE)
        opt.zero_grad()
        loss.backward()
        if step == 0:
            dead = [n for n, p in head.named_parameters() if p.grad is None or not p.grad.any()]
            assert not dead, dead
        opt.step()
        history.append(loss.item())
    assert history[-1] < 0.5 * history[0], (history[0], history[-1])


def test_the_head_trains_inside_the_full_model() -> None:
    """A tiny PIP (the demo's bev_segmentation) with model.map_head.query_init=segmentation: forward, the
    multi-task loss and backward are finite, and the start-point MLP and class embedding get gradients."""
    torch.manual_seed(0)
    module = build_module(compose("train", [*TINY, "model.map_head.query_init=segmentation"]))
    head = module.model.map_head
    assert head.query_init == "segmentation" and not hasattr(head, "instance_embedding")
    batch = collate_samples([sample(0), sample(1)])
    out = module.model.train()(batch)
    assert out.map_logits.shape == (2, 2, 6, 3) and out.map_pts.shape == (2, 2, 6, 8, 2)
    losses = module.criterion(out, batch)
    assert all(torch.isfinite(v).all() for v in losses.values())
    losses["loss/total"].backward()
    for param in (head.start_pos[0].weight, head.class_embedding.weight, head.point_embedding.weight):
        assert param.grad is not None and torch.isfinite(param.grad).all() and param.grad.any()


def test_mixed_starts_where_the_segmentation_is_sure_and_at_the_learned_points_elsewhere() -> None:
    """query_init=mixed with one drawn line at 25 deg (one NMS maximum inside the map, probability 0.99):
    slot 0 starts on it, slots 1-3 at their learned points with their learned embeddings; with a
    background-only segmentation the head decodes exactly as from its learned queries."""
    torch.manual_seed(0)
    head = small_head(query_init="mixed").eval()
    drawn = drawn_line_logits(25.0)
    bev = torch.randn(1, C, 32, 32)
    seg_pos, seg_query, seg_ref, sure = head.segmentation_queries(bev, drawn)
    assert sure.tolist() == [[True, False, False, False]]
    pos, query, ref = head.start_queries(bev, drawn)
    learned = head.initial_queries(1)
    n_p = head.num_points
    for got, seg_part, learned_part in zip((pos, query, ref), (seg_pos, seg_query, seg_ref), learned, strict=True):
        torch.testing.assert_close(got[:, :n_p], seg_part[:, :n_p])
        torch.testing.assert_close(got[:, n_p:], learned_part[:, n_p:])
    head.seg_head = torch.nn.Sequential()  # identity: a BEV of -8 everywhere is a background segmentation
    background = torch.full((1, C, 32, 32), -8.0)
    with torch.no_grad():
        torch.testing.assert_close(head(background)["map_pts"], head.decode(background, None)["map_pts"])


@pytest.mark.parametrize(
    ("kw", "needle"),
    [({"query_init": "peaks"}, "map_head.query_init must be one of learned, segmentation, mixed"),
     ({"bev_segmentation": False}, "needs bev_segmentation=true"),
     ({"road_frame": True}, "do not combine"),
     ({"embed_dims": 30, "num_heads": 2}, "embed_dims divisible by 4, got 30"),
     ({"seg_peak_kernel": 4}, "map_head.seg_peak_kernel must be a positive odd"),
     ({"seg_structure_window": 0}, "map_head.seg_structure_window must be a positive odd"),
     ({"seg_half_length_m": 0.0}, "map_head.seg_half_length_m must be > 0"),
     ({"query_init": "mixed", "seg_min_prob": 1.5}, "map_head.seg_min_prob must be in [0, 1], got 1.5"),
     ({"query_init": "mixed", "bev_segmentation": False}, "query_init='mixed' starts the queries on the BEV")],
    ids=["unknown", "no-segmentation", "road-frame", "embed-dims", "even-kernel", "zero-window", "zero-length",
         "min-prob", "mixed-no-segmentation"],
)
def test_bad_options_are_named(kw: dict, needle: str) -> None:
    with pytest.raises(ValueError, match=re.escape(needle)):
        small_head(**kw)


def test_more_instances_than_cells_in_the_map_range_is_named() -> None:
    """A 4 x 4 BEV over 64 m has cells of 16 m: their centres at +-8 and +-24 m, so 4 rows x 2 columns
    lie in the map range (|x| < 30 m, |y| < 15 m)."""
    head = small_head(num_instances=9)
    with pytest.raises(ValueError, match="cannot start 9 map instances on the 8 BEV cells inside map_range_m"):
        head(torch.randn(1, C, 4, 4))


def test_the_start_queries_hold_under_bf16_autocast() -> None:
    """Under CPU bf16 autocast (the demo's precision where the CPU has bf16) a segmentation-started head
    returns finite points inside the map range, and the start lines lie within 1e-2 of float32's."""
    torch.manual_seed(0)
    head = small_head().eval()
    bev = torch.randn(1, C, 32, 32)
    drawn = drawn_line_logits(25.0)
    _, _, ref32, _ = head.segmentation_queries(bev, drawn)
    with torch.no_grad(), torch.autocast("cpu", dtype=torch.bfloat16):
        _, _, ref16, _ = head.segmentation_queries(bev, drawn)
        pts = head(bev)["map_pts"]
    torch.testing.assert_close(ref16.float(), ref32, atol=1e-2, rtol=0)
    assert torch.isfinite(pts).all() and (pts[..., 0].abs() <= 30).all() and (pts[..., 1].abs() <= 15).all()


def test_more_instances_than_the_bev_holds_in_the_map_range_is_a_config_error_at_build() -> None:
    """The tiny PIP's 16 x 16 BEV over 64 m has 4 m cells, 14 x 8 of them inside the map range (|x| < 30 m,
    |y| < 15 m): 113 segmentation-started instances are a one-line ConfigError when the model is built,
    before any batch; 112 build, and learned queries are not limited by the grid."""
    from pipkit.errors import ConfigError

    with pytest.raises(ConfigError, match=re.escape("model.map_head: num_instances=113 map queries with "
                                                    "query_init='mixed' do not fit the 112 cells of the 16x16 BEV")):
        build_module(compose("train", [*TINY, "model.map_head.query_init=mixed", "model.map_head.num_instances=113"]))
    build_module(compose("train", [*TINY, "model.map_head.query_init=mixed", "model.map_head.num_instances=112"]))
    build_module(compose("train", [*TINY, "model.map_head.num_instances=113"]))
