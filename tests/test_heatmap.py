"""Heatmap query initialization of the detr head: Gaussian targets, peak selection, the loss, gradients."""

from __future__ import annotations

import math

import pytest
import torch

from pipkit.errors import ComponentValueError, ConfigError, RegistryError
from pipkit.losses.det_map import DetLoss
from pipkit.losses.focal import gaussian_focal_loss
from pipkit.losses.heatmap import center_heatmap_targets, center_velocity_targets, gaussian_radius
from pipkit.models.heads import DETRDetHead
from pipkit.models.heads.common import normalized_to_metres
from pipkit.models.heads.det_queries import cell_uv, heatmap_peaks
from pipkit.registry import build

BEV_RANGE = (-32.0, 32.0, -16.0, 16.0)  # 2 m cells along x (32 rows), 2 m along y (16 cols)
SHAPE = (10, 32, 16)
C = 32


def box(x: float, y: float, w: float = 2.0, length: float = 4.0) -> list[float]:
    return [x, y, 0.0, w, length, 1.5, 0.0, 0.0, 0.0]


def test_target_peak_is_one_at_the_centre_cell_of_its_class() -> None:
    """A car at (11, -5) m: row (11+32)/2 - 0.5 = 21, col (-5+16)/2 - 0.5 = 5 holds exactly 1 on channel 0 only."""
    t = center_heatmap_targets([torch.tensor([box(11.0, -5.0)])], [torch.tensor([0])], SHAPE, BEV_RANGE)
    assert t.shape == (1, *SHAPE)
    assert t[0, 0, 21, 5] == 1.0 and (t == 1.0).sum() == 1
    assert t[0, 1:].abs().sum() == 0
    assert 0 < t[0, 0, 22, 5] < 1 and t[0, 0, 22, 5] == pytest.approx(t[0, 0, 20, 5])  # symmetric Gaussian


def test_target_radius_and_sigma_follow_cornernet() -> None:
    """A 4x2-cell box at IoU 0.1 has CornerNet radius min(r1, r2, r3); the neighbour is exp(-1 / (2 sigma^2))."""
    r = float(gaussian_radius(torch.tensor([4.0]), torch.tensor([2.0]), 0.1))
    b1, c1 = 6.0, 8.0 * 0.9 / 1.1
    b2, c2 = 12.0, 0.9 * 8.0
    a3, b3, c3 = 0.4, -1.2, -0.9 * 8.0
    expected = min((b1 + math.sqrt(b1**2 - 4 * c1)) / 2, (b2 + math.sqrt(b2**2 - 16 * c2)) / 2,
                   (b3 + math.sqrt(b3**2 - 4 * a3 * c3)) / 2)
    assert r == pytest.approx(expected, rel=1e-5)
    # 8 m x 4 m box = 4 x 2 cells
    t = center_heatmap_targets([torch.tensor([box(11.0, -5.0, w=4.0, length=8.0)])], [torch.tensor([0])], SHAPE,
                               BEV_RANGE)
    radius = max(1, math.floor(expected))
    sigma = (2 * radius + 1) / 6
    assert float(t[0, 0, 22, 5]) == pytest.approx(math.exp(-1 / (2 * sigma**2)), rel=1e-5)
    assert t[0, 0, 21 + radius + 1, 5] == 0.0  # cut at the radius


def test_target_overlaps_take_the_max_and_out_of_range_boxes_draw_nothing() -> None:
    """Two cars one cell apart both keep their peak of 1; a box beyond the BEV range and an empty sample draw nothing."""
    boxes = torch.tensor([box(11.0, -5.0), box(13.0, -5.0), box(40.0, 0.0)])
    t = center_heatmap_targets([boxes, torch.zeros(0, 9)], [torch.tensor([0, 0, 0]), torch.zeros(0, dtype=torch.long)],
                               SHAPE, BEV_RANGE)
    assert t[0, 0, 21, 5] == 1.0 and t[0, 0, 22, 5] == 1.0 and (t == 1.0).sum() == 2
    assert t[1].abs().sum() == 0


def test_peaks_are_local_maxima_in_score_order() -> None:
    """3x3 NMS keeps one peak per blob: the two blobs' centres come first, by score, with their classes."""
    logits = torch.full((1, 10, 8, 8), -10.0)
    logits[0, 3, 2, 2], logits[0, 3, 2, 3] = 5.0, 4.0  # a blob: (2, 3) is suppressed by (2, 2)
    logits[0, 8, 6, 5] = 3.0
    cells, classes = heatmap_peaks(logits, 2)
    assert cells.tolist() == [[2 * 8 + 2, 6 * 8 + 5]] and classes.tolist() == [[3, 8]]
    uv = cell_uv(cells, (8, 8))
    xy = normalized_to_metres(uv, (-8.0, 8.0, -8.0, 8.0))  # 2 m cells: centre of (2, 2) is -8 + 2.5 * 2 = -3
    assert torch.allclose(xy[0, 0], torch.tensor([-3.0, -3.0]))
    with pytest.raises(ValueError, match="cannot pick"):
        heatmap_peaks(logits, 10 * 64 + 1)


@pytest.mark.parametrize(("mode", "cells", "classes"), [
    # per class: the car and the truck peak in the same cell (2, 2) each give a query, and the
    # pedestrian next to it at (2, 3) survives the pedestrian heatmap's own NMS
    pytest.param("per_class", [2 * 8 + 2, 2 * 8 + 2, 2 * 8 + 3], [0, 1, 8], id="per-class"),
    # class agnostic: the pedestrian is within the 3x3 window of the car on the max over classes
    pytest.param("class_agnostic", [2 * 8 + 2, 6 * 8 + 6, 5 * 8 + 0], [0, 9, 2], id="class-agnostic"),
])
def test_peak_modes_share_cells_as_documented(mode: str, cells: list[int], classes: list[int]) -> None:
    """A car (score 5) and a truck (4) peak in cell (2, 2), a pedestrian (3) in (2, 3), a cone (2) in (6, 6), a
    bus (1) in (5, 0): the first three peaks of each mode, with their classes."""
    logits = torch.full((1, 10, 8, 8), -30.0)
    logits[0, 0, 2, 2], logits[0, 1, 2, 2], logits[0, 8, 2, 3], logits[0, 9, 6, 6] = 5.0, 4.0, 3.0, 2.0
    logits[0, 2, 5, 0] = 1.0
    got_cells, got_classes = heatmap_peaks(logits, 3, 3, mode)
    assert got_cells.tolist() == [cells] and got_classes.tolist() == [classes]


def test_bad_peak_modes_fail_naming_the_mode() -> None:
    logits = torch.zeros(1, 10, 4, 4)
    with pytest.raises(ValueError, match="peak mode must be one of"):
        heatmap_peaks(logits, 2, 3, "nms")
    with pytest.raises(ValueError, match="cannot pick 17 peaks.*'class_agnostic'"):
        heatmap_peaks(logits, 17, 3, "class_agnostic")
    assert heatmap_peaks(logits, 17, 3, "per_class")[0].shape == (1, 17)


def test_gaussian_focal_loss_is_small_for_a_right_heatmap_and_finite_for_extremes() -> None:
    """The loss of logits that match the targets is far below that of the prior; +-1e4 logits stay finite."""
    t = center_heatmap_targets([torch.tensor([box(11.0, -5.0)])], [torch.tensor([0])], SHAPE, BEV_RANGE)
    good = torch.logit(t.clamp(1e-4, 1 - 1e-4)) - 4.0 * (t < 1)
    prior = torch.full_like(t, math.log(0.01 / 0.99))
    assert gaussian_focal_loss(good, t) < 0.1 * gaussian_focal_loss(prior, t)
    assert torch.isfinite(gaussian_focal_loss(torch.full_like(t, 1e4), t))
    assert torch.isfinite(gaussian_focal_loss(torch.full_like(t, -1e4), t))


def heatmap_head(queries: dict | None = None, velocity: dict | None = None, **kw) -> DETRDetHead:
    """A small detr head with heatmap queries; ``queries`` / ``velocity`` are options of its two parts (the
    velocity part named by ``velocity["name"]``, none by default)."""
    args = dict(embed_dims=C, num_queries=12, num_layers=2, num_heads=4, num_points=2, bev_range_m=BEV_RANGE,
                dropout=0.0, queries={"name": "heatmap", **(queries or {})}, velocity=velocity or {"name": "none"})
    return DETRDetHead(**{**args, **kw})


def built(**kw) -> DETRDetHead:
    """:func:`heatmap_head` through the registry, as the assembler builds it: a bad option is one line."""
    return build("det_head", {"name": "detr", **kw}, embed_dims=C, num_queries=12, num_layers=2, num_heads=4,
                 num_points=2, bev_range_m=BEV_RANGE, dropout=0.0)


def test_heatmap_head_contract_and_queries_start_at_peaks() -> None:
    """query_init=heatmap adds det_heatmap (B, 10, H, W); the first layer's boxes lie near the chosen peaks."""
    torch.manual_seed(0)
    head = heatmap_head()
    out = head(torch.randn(2, C, 32, 16))
    assert out["det_heatmap"].shape == (2, 10, 32, 16)
    assert out["det_logits"].shape == (2, 2, 12, 10) and out["agent_queries"].shape == (2, 12, C)
    cells, _ = heatmap_peaks(out["det_heatmap"], 12)
    peaks_xy = normalized_to_metres(cell_uv(cells, (32, 16)), BEV_RANGE)
    # untrained box offsets are small in logit space: centres stay within a few metres of their peak
    assert (out["det_boxes"][0, ..., :2] - peaks_xy).norm(dim=-1).median() < 4.0
    with pytest.raises(RegistryError, match="unknown det_query_init 'anchors'; available: heatmap, learned"):
        built(queries={"name": "anchors"})


def test_head_picks_its_queries_with_its_peak_mode() -> None:
    """queries.peak_mode=class_agnostic: the 12 queries' first-layer boxes start from 12 different cells (the
    cells of heatmap_peaks(..., mode="class_agnostic")); a bad mode fails at construction, in one line naming
    the part and the option; so does an option the part does not take."""
    torch.manual_seed(0)
    head = heatmap_head({"peak_mode": "class_agnostic"})
    out = head(torch.randn(1, C, 32, 16))
    cells, _ = heatmap_peaks(out["det_heatmap"], 12, 3, "class_agnostic")
    assert len(set(cells[0].tolist())) == 12
    peaks_xy = normalized_to_metres(cell_uv(cells, (32, 16)), BEV_RANGE)
    assert (out["det_boxes"][0, ..., :2] - peaks_xy).norm(dim=-1).median() < 4.0
    with pytest.raises(ComponentValueError, match="det_query_init 'heatmap': peak_mode must be one of "
                                                  "per_class, class_agnostic, got 'per_cell'"):
        built(queries={"name": "heatmap", "peak_mode": "per_cell"})
    with pytest.raises(ConfigError, match="det_query_init 'learned'.*'peak_mode'"):
        built(queries={"name": "learned", "peak_mode": "per_class"})
    with pytest.raises(ComponentValueError, match="nms_kernel must be a positive odd integer, got 4"):
        built(queries={"name": "heatmap", "nms_kernel": 4})


def test_gradients_reach_every_heatmap_head_parameter() -> None:
    """det_cls + det_reg + det_heatmap back-propagate a non-zero gradient to every parameter of the heatmap head."""
    torch.manual_seed(0)
    head = heatmap_head()
    out = head(torch.randn(2, C, 32, 16))
    gt_boxes = [torch.tensor([box(11.0, -5.0), box(-20.0, 6.0)]), torch.tensor([box(3.0, 3.0)])]
    gt_labels = [torch.tensor([0, 8]), torch.tensor([3])]
    losses, _ = DetLoss(bev_range_m=BEV_RANGE)(out["det_logits"], out["det_boxes"], gt_boxes, gt_labels,
                                               out["det_heatmap"])
    assert set(losses) == {"det_cls", "det_reg", "det_heatmap"}
    sum(losses.values()).backward()
    silent = [n for n, p in head.named_parameters() if p.grad is None or not p.grad.any()]
    assert not silent, silent


def test_postprocess_fuses_the_peak_score_by_geometric_mean() -> None:
    """With det_query_scores set, a query's score is sqrt(p_cls * p_peak): 0.64 and 0.25 give 0.4."""
    from pipkit.models.output import PIPOutput
    from pipkit.models.postprocess import postprocess

    logits = torch.full((1, 1, 2, 10), -20.0)
    logits[0, 0, 0, 3] = math.log(0.64 / 0.36)
    logits[0, 0, 1, 3] = math.log(0.9 / 0.1)
    out = PIPOutput(det_logits=logits, det_boxes=torch.zeros(1, 1, 2, 10),
                    det_query_scores=torch.tensor([[0.25, 0.01]]))
    pred = postprocess(out, [{}], max_agents=2)[0]
    assert pred.scores.tolist() == pytest.approx([0.4, math.sqrt(0.009)], rel=1e-4)
    assert pred.labels.tolist() == [3, 3] and pred.query_index.tolist() == [0, 1]


def test_every_class_peak_scores_hold_each_class_heatmap_probability_at_the_query_cell() -> None:
    """peak_score=every_class: det_query_scores (B, N_A, 10) is sigmoid(heatmap) of every class at each
    query's peak cell; its entry for the peak's own class is the peak_class score."""
    torch.manual_seed(0)
    head = heatmap_head({"peak_score": "every_class", "peak_mode": "class_agnostic"})
    out = head(torch.randn(2, C, 32, 16))
    cells, classes = heatmap_peaks(out["det_heatmap"], 12, 3, "class_agnostic")
    scores = out["det_query_scores"]
    assert scores.shape == (2, 12, 10)
    rows, cols = cells // 16, cells % 16
    for b in range(2):
        torch.testing.assert_close(scores[b], out["det_heatmap"][b][:, rows[b], cols[b]].T.sigmoid())
    # the peak's own class: what the default peak_class score of the same head holds
    default = heatmap_head({"peak_mode": "class_agnostic"})
    default.load_state_dict(head.state_dict())
    torch.manual_seed(1)
    bev = torch.randn(2, C, 32, 16)
    own, every = default(bev)["det_query_scores"], head(bev)["det_query_scores"]
    _, classes = heatmap_peaks(head.queries.heatmap_head(bev), 12, 3, "class_agnostic")
    assert own.shape == (2, 12)
    torch.testing.assert_close(every.gather(2, classes[..., None]).squeeze(2), own)
    with pytest.raises(ValueError, match="peak_score must be one of peak_class, every_class, got 'max'"):
        heatmap_head({"peak_score": "max"})


def test_postprocess_fuses_per_class_peak_scores_class_by_class() -> None:
    """Per-class scores (B, N_A, 10): the decoder says car 0.64 / truck 0.36, the heatmap car 0.25 / truck
    0.81: sqrt(0.64 * 0.25) = 0.4 < sqrt(0.36 * 0.81) = 0.54, so the box is a truck scored 0.54."""
    from pipkit.models.output import PIPOutput
    from pipkit.models.postprocess import postprocess

    logits = torch.full((1, 1, 1, 10), -20.0)
    logits[0, 0, 0, 0], logits[0, 0, 0, 1] = math.log(0.64 / 0.36), math.log(0.36 / 0.64)
    heat = torch.full((1, 1, 10), 1e-4)
    heat[0, 0, 0], heat[0, 0, 1] = 0.25, 0.81
    out = PIPOutput(det_logits=logits, det_boxes=torch.zeros(1, 1, 1, 10), det_query_scores=heat)
    pred = postprocess(out, [{}], max_agents=1)[0]
    assert pred.labels.tolist() == [1] and pred.scores.tolist() == pytest.approx([0.54], rel=1e-4)


def test_dense_velocity_loss_reads_the_centre_cell_of_each_in_range_gt() -> None:
    """det_vel_map is the L1 (m/s, summed over vx, vy) at each in-range GT centre's cell / their number:
    a map holding (1, -2) at (21, 5) and 0 elsewhere gives |1-3| + |-2-(-2)| = 2 for a car at (11, -5)
    moving (3, -2) m/s, 0 for an exact map, and a box outside the range is not counted."""
    vel_map = torch.zeros(1, 2, 32, 16)
    vel_map[0, :, 21, 5] = torch.tensor([1.0, -2.0])
    car = box(11.0, -5.0)
    car[7:9] = [3.0, -2.0]
    outside = box(50.0, 0.0)
    outside[7:9] = [9.0, 9.0]
    loss = DetLoss(bev_range_m=BEV_RANGE).velocity_map_loss(vel_map, [torch.tensor([car, outside])])
    assert loss.item() == pytest.approx(2.0)
    vel_map[0, :, 21, 5] = torch.tensor([3.0, -2.0])
    assert DetLoss(bev_range_m=BEV_RANGE).velocity_map_loss(vel_map, [torch.tensor([car])]).item() == 0.0
    empty = DetLoss(bev_range_m=BEV_RANGE).velocity_map_loss(vel_map.requires_grad_(True), [torch.zeros(0, 9)])
    assert empty.item() == 0.0 and empty.requires_grad


def moving(x: float, y: float, vx: float, vy: float) -> list[float]:
    b = box(x, y)
    b[7:9] = [vx, vy]
    return b


def test_gaussian_velocity_targets_cover_each_box_window_with_its_velocity_and_heatmap_weight() -> None:
    """A car at (11, -5) m moving (3, -2) m/s: its centre cell (21, 5) has weight exactly 1 and target (3, -2);
    the neighbour (22, 5) the heatmap's own Gaussian value and the same target; a far cell weight 0 and
    target 0; a box with an unknown (NaN) velocity draws nothing."""
    unknown = moving(-20.0, 10.0, float("nan"), 0.0)
    vel, weight = center_velocity_targets([torch.tensor([moving(11.0, -5.0, 3.0, -2.0), unknown])], (32, 16), BEV_RANGE)
    heat = center_heatmap_targets([torch.tensor([box(11.0, -5.0)])], [torch.tensor([0])], SHAPE, BEV_RANGE)[0, 0]
    assert vel.shape == (1, 2, 32, 16) and weight.shape == (1, 32, 16)
    assert weight[0, 21, 5] == 1.0 and vel[0, :, 21, 5].tolist() == [3.0, -2.0]
    assert 0 < weight[0, 22, 5] < 1 and weight[0, 22, 5] == pytest.approx(heat[22, 5].item())
    assert vel[0, :, 22, 5].tolist() == [3.0, -2.0]
    assert torch.equal(weight[0], heat)  # the same window and values as the class heatmap
    assert weight[0, 0, 0] == 0 and vel[0, :, 0, 0].tolist() == [0.0, 0.0]


def test_gaussian_velocity_targets_give_a_shared_cell_to_the_box_that_outshines_there() -> None:
    """A 16 m x 8 m truck at row 21 (radius 2 cells, sigma 5/6) and a car at row 24 (radius 1, sigma 1/2), same
    column: row 23 is in both windows and goes to the car (e^-2 = 0.135 against the truck's e^-2.88 = 0.056),
    row 22 only in the truck's; each centre keeps its own velocity with weight 1; samples do not mix."""
    truck, car = moving(11.0, -5.0, 1.0, 0.0), moving(17.0, -5.0, -4.0, 2.0)
    truck[3:5] = [8.0, 16.0]
    vel, weight = center_velocity_targets([torch.tensor([truck, car]), torch.zeros(0, 9)], (32, 16), BEV_RANGE)
    assert vel[0, :, 21, 5].tolist() == [1.0, 0.0] and vel[0, :, 22, 5].tolist() == [1.0, 0.0]
    assert weight[0, 22, 5].item() == pytest.approx(math.exp(-1 / (2 * (5 / 6) ** 2)))
    assert vel[0, :, 23, 5].tolist() == [-4.0, 2.0] and weight[0, 23, 5].item() == pytest.approx(math.exp(-2.0))
    assert weight[0, 21, 5] == 1.0 and weight[0, 24, 5] == 1.0 and vel[0, :, 24, 5].tolist() == [-4.0, 2.0]
    assert weight[1].abs().sum() == 0 and vel[1].abs().sum() == 0


def test_gaussian_dense_velocity_loss_is_the_weighted_mean_l1_over_the_windows() -> None:
    """velocity_map_target=gaussian: a zero map against one car moving (3, -2) gives |3| + |-2| = 5 at every
    weighted cell, so 5 overall; the exact target map gives 0; a map off by (1, 0) only at the centre gives
    1 / (sum of weights); an unknown option is refused by name."""
    car = moving(11.0, -5.0, 3.0, -2.0)
    loss_fn = DetLoss(bev_range_m=BEV_RANGE, velocity_map_target="gaussian")
    zero = torch.zeros(1, 2, 32, 16, requires_grad=True)
    loss = loss_fn.velocity_map_loss(zero, [torch.tensor([car])])
    assert loss.item() == pytest.approx(5.0)
    loss.backward()
    assert zero.grad[0, :, 0, 0].abs().sum() == 0 and zero.grad[0, :, 21, 5].abs().sum() > 0
    target, weight = center_velocity_targets([torch.tensor([car])], (32, 16), BEV_RANGE)
    assert loss_fn.velocity_map_loss(target, [torch.tensor([car])]).item() == 0.0
    off = target.clone()
    off[0, 0, 21, 5] += 1.0
    assert loss_fn.velocity_map_loss(off, [torch.tensor([car])]).item() == pytest.approx(1.0 / weight.sum().item())
    with pytest.raises(ValueError, match="velocity_map_target"):
        DetLoss(bev_range_m=BEV_RANGE, velocity_map_target="everywhere")


def test_mse_dense_velocity_loss_is_half_the_squared_error() -> None:
    """velocity_map_loss=mse: a map holding (1, -2) at the centre cell of a car moving (3, -2) m/s gives
    (2^2 + 0^2) / 2 = 2 at the centre (l1: 2 as well), and a zero map 0.5 * (9 + 4) = 6.5 (l1: 5); an unknown
    option is refused by name."""
    car = moving(11.0, -5.0, 3.0, -2.0)
    vel_map = torch.zeros(1, 2, 32, 16)
    mse = DetLoss(bev_range_m=BEV_RANGE, velocity_map_loss="mse")
    assert mse.velocity_map_loss(vel_map, [torch.tensor([car])]).item() == pytest.approx(6.5)
    vel_map[0, :, 21, 5] = torch.tensor([1.0, -2.0])
    assert mse.velocity_map_loss(vel_map, [torch.tensor([car])]).item() == pytest.approx(2.0)
    gaussian = DetLoss(bev_range_m=BEV_RANGE, velocity_map_loss="mse", velocity_map_target="gaussian")
    assert gaussian.velocity_map_loss(torch.zeros(1, 2, 32, 16), [torch.tensor([car])]).item() == pytest.approx(6.5)
    with pytest.raises(ValueError, match="velocity_map_loss"):
        DetLoss(bev_range_m=BEV_RANGE, velocity_map_loss="huber")


def test_dense_velocity_head_output_gradients_and_learned_queries() -> None:
    """velocity dense_map adds det_velocity_map (B, 2, H, W) in m/s; det_vel_map sends gradient to every
    parameter of its conv head; learned queries take a dense map as well (it trains at the GT centres, not at
    the heatmap's)."""
    torch.manual_seed(0)
    head = heatmap_head(velocity={"name": "dense_map", "from_map": False})
    out = head(torch.randn(2, C, 32, 16))
    assert out["det_velocity_map"].shape == (2, 2, 32, 16)
    gt_boxes = [torch.tensor([box(11.0, -5.0)]), torch.tensor([box(3.0, 3.0)])]
    gt_labels = [torch.tensor([0]), torch.tensor([3])]
    losses, _ = DetLoss(bev_range_m=BEV_RANGE)(out["det_logits"], out["det_boxes"], gt_boxes, gt_labels,
                                               out["det_heatmap"], out["det_velocity_map"])
    assert set(losses) == {"det_cls", "det_reg", "det_heatmap", "det_vel_map"}
    losses["det_vel_map"].backward()
    silent = [n for n, p in head.velocity.map_head.named_parameters() if p.grad is None or not p.grad.any()]
    assert not silent, silent
    learned = heatmap_head(queries={"name": "learned"}, velocity={"name": "dense_map"})
    assert learned(torch.randn(1, C, 32, 16))["det_velocity_map"].shape == (1, 2, 32, 16)


def test_velocity_history_head_reads_the_aligned_previous_bev_and_is_required_both_ways() -> None:
    """velocity dense_map with history=true (from_map=false): the dense velocity head takes concat(bev,
    history_bev) through dilated convs (1, 2, 4), so changing only history_bev changes det_velocity_map but
    not the boxes; the head needs_history_bev, refuses a call without it, and a plain head refuses one with
    it; a non-bool history is refused naming it."""
    torch.manual_seed(0)
    head = heatmap_head(velocity={"name": "dense_map", "history": True, "from_map": False}).eval()
    assert head.needs_history_bev and not heatmap_head().needs_history_bev
    dilations = [m.dilation[0] for m in head.velocity.map_head if isinstance(m, torch.nn.Conv2d)]
    assert dilations == [1, 2, 4, 1]
    bev = torch.randn(1, C, 32, 16)
    with torch.no_grad():
        a, b = head(bev, torch.randn(1, C, 32, 16)), head(bev, torch.randn(1, C, 32, 16))
    assert (a["det_velocity_map"] - b["det_velocity_map"]).abs().mean() > 1e-4
    assert torch.equal(a["det_boxes"], b["det_boxes"])
    with pytest.raises(ValueError, match="history_bev is required"):
        head(bev)
    with pytest.raises(ValueError, match="only taken by a velocity part that reads it"):
        heatmap_head()(bev, bev)
    with pytest.raises(ComponentValueError, match="det_velocity 'dense_map': history must be true or false"):
        built(velocity={"name": "dense_map", "history": "yes"})


def test_velocity_from_map_reads_the_dense_map_at_each_box_centre() -> None:
    """velocity dense_map, from_map=true: with the query's own velocity output zeroed, every layer's box velocity is
    the dense map at its centre: a map that is (x, y) of each cell centre in metres (a linear field, so
    bilinear sampling is exact inside the grid) gives each box velocity == its own (x, y); the map gets
    gradient through the boxes."""
    torch.manual_seed(0)
    head = heatmap_head(velocity={"name": "dense_map", "from_map": True})
    for branch in head.reg_branches:
        with torch.no_grad():
            branch[-1].weight[8:10] = 0.0
            branch[-1].bias[8:10] = 0.0
    rows = normalized_to_metres(cell_uv(torch.arange(32 * 16), (32, 16)), BEV_RANGE)  # (H*W, 2) ego x, y
    field = rows.T.reshape(1, 2, 32, 16).requires_grad_(True)
    head.velocity.map_head.register_forward_hook(lambda m, i, o: field)
    out = head(torch.randn(1, C, 32, 16))
    boxes = out["det_boxes"]  # (L, 1, N, 10)
    inside = ((boxes[..., 0].abs() < 31.0) & (boxes[..., 1].abs() < 15.0))
    assert inside.any()
    assert torch.allclose(boxes[..., 8:10][inside], boxes[..., :2][inside], atol=1e-4)
    boxes[..., 8:10].sum().backward()
    assert field.grad is not None and field.grad.abs().sum() > 0


def test_velocity_correlation_feeds_the_cost_volume_to_the_velocity_head() -> None:
    """dense_map with correlation_radius=2: the velocity head's first conv takes 2C + 25 channels (the two
    BEVs and their 5x5 cost volume). With the weights of the 2C BEV channels zeroed the map reads the cost
    volume only: a rescaled history (same cosines) gives the same map, a shifted one another. A radius
    without history, or a negative one, is refused."""
    torch.manual_seed(0)
    head = heatmap_head(velocity={"name": "dense_map", "history": True, "correlation_radius": 2}).eval()
    first = head.velocity.map_head[0]
    assert first.in_channels == 2 * C + 25
    with torch.no_grad():
        first.weight[:, : 2 * C] = 0.0
        bev, history = torch.randn(1, C, 32, 16), torch.randn(1, C, 32, 16)
        a = head(bev, history)["det_velocity_map"]
        scaled = head(bev, 3.0 * history)["det_velocity_map"]
        shifted = head(bev, history.roll(1, dims=-1))["det_velocity_map"]
    assert a.shape == (1, 2, 32, 16)
    assert torch.allclose(a, scaled, atol=1e-5) and (a - shifted).abs().mean() > 1e-4
    with pytest.raises(ComponentValueError, match="correlation_radius must be an integer >= 0 and needs history"):
        built(velocity={"name": "dense_map", "history": False, "correlation_radius": 2})
    with pytest.raises(ComponentValueError, match="correlation_radius must be in"):
        built(velocity={"name": "dense_map", "history": True, "correlation_radius": -1})


def test_cost_volume_velocity_reads_the_shift_of_an_object_in_m_per_s() -> None:
    """velocity cost_volume: a static random background and one object whose feature sits at row 10 now and
    row 11 (ego x + 2 m on this 2 m grid) a frame (0.5 s) earlier: before any training the map at the object
    reads (-4, 0) m/s; shifted a column the other way it reads (0, +4); the background reads ~0 where each
    cell matches itself. It needs a radius >= 1."""
    torch.manual_seed(0)
    head = heatmap_head(velocity={"name": "cost_volume", "radius": 2, "frame_interval_s": 0.5}).eval()
    assert head.needs_history_bev and head.velocity_shift == (2, 0.5)
    h, w = 32, 16
    assert (BEV_RANGE[1] - BEV_RANGE[0]) / h == 2.0 and (BEV_RANGE[3] - BEV_RANGE[2]) / w == 2.0
    background = torch.randn(1, C, h, w)
    obj = 5.0 * torch.randn(C)
    for (pr, pc), expected in (((11, 8), (-4.0, 0.0)), ((10, 7), (0.0, 4.0))):
        bev, history = background.clone(), background.clone()
        bev[0, :, 10, 8] = obj
        history[0, :, pr, pc] = obj
        with torch.no_grad():
            velocity = head(bev, history)["det_velocity_map"]
        assert velocity.shape == (1, 2, h, w)
        assert torch.allclose(velocity[0, :, 10, 8], torch.tensor(expected), atol=0.1)
        assert velocity[0, :, 20, 4].abs().max() < 0.1  # a background cell far from the object
    with pytest.raises(ComponentValueError, match="det_velocity 'cost_volume': the cost-volume velocity needs radius >= 1"):
        built(velocity={"name": "cost_volume", "radius": 0, "frame_interval_s": 0.5})
    with pytest.raises(ComponentValueError, match="frame_interval_s must be positive, got 0"):
        built(velocity={"name": "cost_volume", "radius": 2, "frame_interval_s": 0})


def test_velocity_from_track_pairs_each_box_with_the_previous_detection_its_velocity_points_to() -> None:
    """Frames 1 s apart, gate 4 m, least score 0.3, least tracked speed 3 m/s. Box 0 at (10, 0) reads (4, 0)
    m/s, so it was near (6, 0): the detection at (3.5, 0) (2.5 m away) is its track and it takes (6.5, 0);
    the one at (6.2, 0) is nearer but scored 0.01, below the least score. Box 1 stands at (0, 10) with a
    detection at (0, 10.5): 0.5 m/s is under 3 m/s, so it keeps (0, 0). Box 2 at (-10, 0) has its nearest
    detection 6 m away, outside the gate, and keeps its velocity. Only the velocity columns change, the
    tracked velocity carries no gradient, and no previous detection leaves the boxes as they are."""
    from pipkit.models.heads.det_velocity import velocity_from_track

    def box(x, y, vx, vy):
        return [x, y, 0.5, 2.0, 4.0, 1.5, 0.0, 1.0, vx, vy]

    boxes = torch.tensor([[box(10.0, 0.0, 4.0, 0.0), box(0.0, 10.0, 0.0, 0.0), box(-10.0, 0.0, 0.0, 0.0)]],
                         requires_grad=True)
    previous = torch.tensor([[[3.5, 0.0], [6.2, 0.0], [0.0, 10.5], [-10.0, 6.0]]])
    scores = torch.tensor([[0.9, 0.01, 0.9, 0.9]])
    out = velocity_from_track(boxes, previous, scores, interval_s=1.0, gate_m=4.0, min_score=0.3, min_speed_mps=3.0)
    assert torch.allclose(out[0, :, 8:10], torch.tensor([[6.5, 0.0], [0.0, 0.0], [0.0, 0.0]]))
    assert torch.equal(out[..., :8], boxes[..., :8])
    out[..., 8:10].sum().backward()
    assert boxes.grad[0, 0, 8:10].abs().sum() == 0 and boxes.grad[0, 1:, 8:10].abs().sum() == 4
    assert torch.equal(velocity_from_track(boxes, torch.zeros(1, 0, 2), torch.zeros(1, 0), 1.0, 4.0, 0.3, 3.0), boxes)


def test_track_velocity_changes_only_the_last_layers_velocity() -> None:
    """velocity track over a dense map (every previous detection and every tracked speed accepted, an
    unlimited gate): the head gives the same logits and the same boxes as with the map alone, except the last
    layer's velocity, which some boxes change; its map module's parameters are the source's. A track needs
    the history BEV even over a source that does not read it. A non-positive gate, a score outside [0, 1], a
    track as its own source or a frame interval other than its cost volume's is refused, naming the option."""
    torch.manual_seed(0)
    source = {"name": "dense_map", "history": True, "from_map": True}
    plain = heatmap_head(velocity=source).eval()
    track = {"name": "track", "source": source, "frame_interval_s": 0.5}
    tracked = heatmap_head(velocity={**track, "gate_m": 1e3, "min_score": 0.0, "min_speed_mps": 1e-3}).eval()
    assert {n.replace("velocity.source.", "velocity.") for n, _ in tracked.named_parameters()} == {
        n for n, _ in plain.named_parameters()}
    tracked.load_state_dict({k.replace("velocity.", "velocity.source."): v for k, v in plain.state_dict().items()})
    bev, history = torch.randn(1, C, 32, 16), torch.randn(1, C, 32, 16)
    with torch.no_grad():
        a, b = plain(bev, history), tracked(bev, history)
    assert torch.equal(a["det_logits"], b["det_logits"]) and torch.equal(a["det_boxes"][:-1], b["det_boxes"][:-1])
    assert torch.equal(a["det_boxes"][-1, ..., :8], b["det_boxes"][-1, ..., :8])
    assert (a["det_boxes"][-1, ..., 8:10] - b["det_boxes"][-1, ..., 8:10]).abs().max() > 1e-3
    assert heatmap_head(velocity={**track, "source": {"name": "none"}}).needs_history_bev
    cost_volume = {"name": "cost_volume", "radius": 2, "frame_interval_s": 1.0}
    for bad in ({"gate_m": 0.0}, {"min_score": 1.5}, {"min_speed_mps": -1.0}, {"source": track},
                {"frame_interval_s": 0.5, "source": cost_volume}):
        with pytest.raises(ComponentValueError, match=f"det_velocity 'track': {next(iter(bad))}|another track|"
                                                      "frame_interval_s=0.5 differs from its source's 1.0"):
            built(velocity={**track, **bad})


def test_upsampled_heatmap_starts_queries_on_the_finer_cells() -> None:
    """queries.upsample=2 on a 32x16 BEV of 2 m cells: det_heatmap is 64x32 (1 m cells), and a peak forced
    at fine cell (43, 10) starts its query (zero box offsets) at that cell's centre, x = -32 + 43.5 = 11.5 m,
    y = -16 + 10.5 = -5.5 m. The peak count check counts the finer cells; 0 is refused."""
    torch.manual_seed(0)
    head = heatmap_head({"upsample": 2, "peak_mode": "class_agnostic"}, num_queries=1)
    for branch in head.reg_branches:
        torch.nn.init.zeros_(branch[-1].weight)

    def forced(fine_bev: torch.Tensor) -> torch.Tensor:
        assert fine_bev.shape[-2:] == (64, 32)
        logits = torch.full((fine_bev.shape[0], 10, 64, 32), -30.0)
        logits[:, 3, 43, 10] = 4.0
        return logits

    head.queries.heatmap_head.forward = forced  # type: ignore[method-assign]
    out = head(torch.randn(1, C, 32, 16))
    assert out["det_heatmap"].shape == (1, 10, 64, 32)
    torch.testing.assert_close(out["det_boxes"][0, 0, 0, :2], torch.tensor([11.5, -5.5]))
    head.check_bev_shape((2, 1))  # 2x1 BEV cells -> 4x2 = 8 heatmap cells for 1 query
    with pytest.raises(ValueError, match=r"num_queries=20 heatmap queries do not fit a 4x2 BEV \(a 2x1 BEV "
                                         r"upsampled 2x\) with peak_mode='class_agnostic' \(at most 8\)"):
        heatmap_head({"upsample": 2, "peak_mode": "class_agnostic"}, num_queries=20).check_bev_shape((2, 1))
    with pytest.raises(ComponentValueError, match="upsample must be a positive integer, got 0"):
        built(queries={"name": "heatmap", "upsample": 0})


def test_heatmap_targets_follow_the_upsampled_grid() -> None:
    """The det_heatmap loss of a 64x32 heatmap over the same range draws each GT centre's peak on the finer
    grid: a perfect fine heatmap scores far below one built on the coarse grid and upsampled."""
    gt = [torch.tensor([box(11.0, -5.0)])]
    fine = center_heatmap_targets(gt, [torch.tensor([0])], (10, 64, 32), BEV_RANGE)
    coarse = center_heatmap_targets(gt, [torch.tensor([0])], SHAPE, BEV_RANGE)
    assert fine[0, 0].argmax() == 43 * 32 + 11 and fine.shape == (1, 10, 64, 32)  # x 11 m -> row 43, y -5 m -> col 11
    as_logits = lambda t: torch.logit(t.clamp(1e-4, 1 - 1e-4)) - 4.0 * (t < 1)  # noqa: E731
    loss = DetLoss(bev_range_m=BEV_RANGE).heatmap_loss
    upsampled = torch.nn.functional.interpolate(coarse, scale_factor=2, mode="nearest")
    assert loss(as_logits(fine), gt, [torch.tensor([0])]) < 0.5 * loss(as_logits(upsampled), gt, [torch.tensor([0])])


def test_a_state_dict_from_before_the_parts_loads_under_their_keys() -> None:
    """A det head's state dict saved when the queries and the velocity were attributes of the head itself
    (``heatmap_head.*``, ``class_embedding.*``, ``velocity_map_head.*``; learned: ``query_embedding.*``,
    ``reference_logits``) loads into the head with parts, tensor for tensor, for a track over a cost volume
    (whose map is the track's source's) and for learned queries with auxiliary ones."""
    track = {"name": "track", "source": {"name": "cost_volume", "radius": 2, "frame_interval_s": 0.5},
             "frame_interval_s": 0.5}
    renames = {"queries.": "", "velocity.source.map_head.": "velocity_map_head.", "velocity.map_head.": "velocity_map_head."}
    for kw in ({"velocity": track}, {"queries": {"name": "learned", "num_aux_queries": 3}}):
        torch.manual_seed(0)
        source = heatmap_head(**kw)
        old = {}
        for key, tensor in source.state_dict().items():
            prefix = next((p for p in renames if key.startswith(p)), None)
            old[key if prefix is None else renames[prefix] + key[len(prefix):]] = tensor
        assert any(k.startswith(("heatmap_head.", "query_embedding.")) for k in old)
        torch.manual_seed(1)
        target = heatmap_head(**kw)
        target.load_state_dict(old, strict=True)
        assert all(torch.equal(target.state_dict()[k], v) for k, v in source.state_dict().items())
