"""Focal loss, Hungarian matching (boxes; permutation-equivalent polylines) and the det / map losses."""

from __future__ import annotations

import math

import pytest
import torch

from pipkit.losses.det_map import DetLoss, MapLoss, centre_quality
from pipkit.losses.focal import focal_cost, sigmoid_focal_loss, varifocal_loss
from pipkit.losses.matching import (
    encode_gt_boxes,
    is_closed,
    match_detections,
    match_map,
    order_indices,
    polyline_orders,
    resample_polylines,
)

MAP_RANGE = (-30.0, 30.0, -15.0, 15.0)
SQUARE = torch.tensor([[0.0, 0.0], [4.0, 0.0], [4.0, 4.0], [0.0, 4.0], [0.0, 0.0]])  # closed, 5 points


def test_focal_loss_matches_hand_computation() -> None:
    """sigmoid_focal_loss of a positive at logit 0 and a negative at logit 2 equals the formula by hand."""
    logits = torch.tensor([[0.0, 2.0]])
    targets = torch.tensor([[1.0, 0.0]])
    p2 = 1 / (1 + math.exp(-2.0))
    pos = 0.25 * (1 - 0.5) ** 2 * -math.log(0.5)
    neg = 0.75 * p2**2 * -math.log(1 - p2)
    out = sigmoid_focal_loss(logits, targets, alpha=0.25, gamma=2.0, reduction="none")
    assert torch.allclose(out, torch.tensor([[pos, neg]]), atol=1e-6)
    assert math.isclose(float(sigmoid_focal_loss(logits, targets, reduction="sum")), pos + neg, rel_tol=1e-5)
    assert math.isclose(float(sigmoid_focal_loss(logits, targets, reduction="mean")), (pos + neg) / 2, rel_tol=1e-5)
    assert torch.isfinite(sigmoid_focal_loss(torch.tensor([[-200.0, 200.0]]), torch.tensor([[1.0, 0.0]]))).all()


def test_focal_cost_prefers_the_confident_class() -> None:
    """focal_cost is (Q, G) and lower for the prediction that is confident in the GT's class."""
    logits = torch.tensor([[5.0, -5.0], [-5.0, 5.0]])
    cost = focal_cost(logits, torch.tensor([0, 1, 0]))
    assert cost.shape == (2, 3)
    assert cost[0, 0] < cost[1, 0] and cost[1, 1] < cost[0, 1]


def test_detection_matching_picks_the_obvious_pairs() -> None:
    """2 GT, 3 predictions: each GT goes to the prediction on top of it with its class; the far one is unmatched."""
    gt_boxes = torch.tensor([[10.0, 0.0, 0, 2, 4, 1.5, 0, 0, 0], [-8.0, 5.0, 0, 0.6, 0.6, 1.7, 0, 0, 0]])
    gt_labels = torch.tensor([0, 8])
    boxes = torch.zeros(3, 10)
    boxes[:, :2] = torch.tensor([[-8.2, 5.1], [40.0, 40.0], [10.1, -0.1]])
    logits = torch.full((3, 10), -4.0)
    logits[0, 8] = logits[2, 0] = 3.0
    logits[1, 0] = 1.0  # a confident-ish car far away must not steal GT 0
    match = match_detections(logits, boxes, gt_boxes, gt_labels)
    assert dict(zip(match.gt_idx.tolist(), match.pred_idx.tolist(), strict=True)) == {0: 2, 1: 0}


def test_resampling_keeps_ends_spacing_and_closure() -> None:
    """resample_polylines spaces points evenly along the length, keeps both ends, keeps a ring closed."""
    line = torch.tensor([[[0.0, 0.0], [1.0, 0.0], [1.0, 3.0]]])
    out = resample_polylines(line, 5)
    assert torch.allclose(out, torch.tensor([[[0.0, 0.0], [1.0, 0.0], [1.0, 1.0], [1.0, 2.0], [1.0, 3.0]]]))
    ring = resample_polylines(SQUARE[None], 9)
    assert torch.equal(ring[0, 0], ring[0, -1]) and bool(is_closed(ring)[0])
    assert torch.allclose((ring[0, 1:] - ring[0, :-1]).norm(dim=-1), torch.full((8,), 2.0))


def test_closed_rings_get_every_shift_in_both_directions() -> None:
    """A closed N_P = 5 ring has 2 (N_P - 1) = 8 distinct closed orders; an open line has 2 (others invalid)."""
    line = torch.stack([torch.arange(5.0), torch.zeros(5)], -1)
    orders, valid = polyline_orders(torch.stack([SQUARE, line]))
    assert orders.shape == (2, 8, 5, 2) and valid[0].all() and valid[1].tolist() == [True, True] + [False] * 6
    ring_orders = orders[0]
    assert torch.equal(ring_orders[:, 0], ring_orders[:, -1])  # every order is closed
    assert len({tuple(o.flatten().tolist()) for o in ring_orders}) == 8
    assert torch.equal(orders[1, 1], line.flip(0))
    assert order_indices(5, True)[0].tolist() == [0, 1, 2, 3, 0]


def _single_instance_match(pred_pts: torch.Tensor, gt_pts: torch.Tensor):
    logits = torch.full((2, 3), -2.0)
    preds = torch.stack([pred_pts, pred_pts + 20.0])  # the second prediction is far away
    return match_map(logits, preds, gt_pts[None], torch.tensor([1]), MAP_RANGE)


def test_map_matching_picks_the_reversed_order_for_a_reversed_polyline() -> None:
    """A GT line given back to front matches the forward prediction with order 1 (reversed) and zero point cost."""
    line = torch.stack([torch.linspace(-10, 10, 5), torch.linspace(0, 3, 5)], -1)
    match = _single_instance_match(line, line.flip(0))
    assert match.pred_idx.tolist() == [0] and match.order_idx.tolist() == [1]
    assert torch.allclose(match.gt_pts[0], line)


def test_map_matching_picks_the_cyclic_shift_of_a_closed_polygon() -> None:
    """A closed GT ring started at another vertex (and also reversed) is put back in the prediction's order."""
    gt = torch.cat([SQUARE[2:4], SQUARE[:3]])  # starts at vertex 2: (4,4) (0,4) (0,0) (4,0) (4,4)
    match = _single_instance_match(SQUARE, gt)
    assert match.order_idx.tolist() == [2]  # forward, started at GT point 2 == SQUARE[0]
    assert torch.allclose(match.gt_pts[0], SQUARE)
    reversed_gt = gt.flip(0)  # (4,4) (4,0) (0,0) (0,4) (4,4)
    match = _single_instance_match(SQUARE, reversed_gt)
    assert match.order_idx.tolist() == [4 + 2]  # backward rows come after the 4 forward ones
    assert torch.allclose(match.gt_pts[0], SQUARE)


def test_map_matching_resamples_gt_to_the_head_points() -> None:
    """GT with 9 points matched against 5-point predictions: returned GT points have the head's N_P."""
    gt = resample_polylines(SQUARE[None], 9)[0]
    match = _single_instance_match(SQUARE, gt)
    assert match.gt_pts.shape == (1, 5, 2) and torch.allclose(match.gt_pts[0], SQUARE, atol=1e-5)


def test_losses_are_zero_for_perfect_predictions_in_any_equivalent_order() -> None:
    """det_reg is 0 when the decoded box equals the GT; map_reg / map_dir are 0 for a reversed, shifted ring."""
    gt_boxes = torch.tensor([[1.0, 2.0, 0.5, 2.0, 4.0, 1.5, 0.7, 1.0, -1.0]])
    enc = encode_gt_boxes(gt_boxes)
    boxes = torch.cat([enc[:, :3], enc[:, 3:6].exp(), enc[:, 6:]], -1)[None].repeat(1, 2, 1)
    boxes[0, 1, :2] = 25.0
    det, _ = DetLoss()(boxes.new_zeros(1, 2, 10), boxes, [gt_boxes], [torch.tensor([0])])
    assert float(det["det_reg"]) < 1e-5
    ring = torch.cat([SQUARE[1:], SQUARE[1:2]]).flip(0)
    pts = torch.stack([SQUARE, SQUARE + 10.0])[None]
    mp, matches = MapLoss(MAP_RANGE, with_dir=True)(torch.zeros(1, 2, 3), pts, [ring[None]], [torch.tensor([1])])
    assert matches[0].pred_idx.tolist() == [0]
    assert float(mp["map_reg"]) < 1e-6 and float(mp["map_dir"]) < 1e-5


def test_samples_without_gt_give_finite_losses_and_gradients() -> None:
    """A batch with no GT at all and a batch mixing empty / non-empty samples: finite losses and finite grads."""
    torch.manual_seed(0)
    logits = torch.randn(2, 2, 4, 10, requires_grad=True)
    boxes = torch.randn(2, 2, 4, 10).abs().requires_grad_()
    map_logits = torch.randn(2, 2, 3, 3, requires_grad=True)
    map_pts = torch.randn(2, 2, 3, 5, 2, requires_grad=True)
    empty_boxes = torch.zeros(0, 9)
    for gt_boxes, gt_map in (
        ([empty_boxes, empty_boxes], [torch.zeros(0, 20, 2), torch.zeros(0, 20, 2)]),
        ([empty_boxes, torch.tensor([[1.0, 1, 0, 1, 1, 1, 0, float("nan"), 0]])], [torch.zeros(0, 20, 2), SQUARE[None]]),
    ):
        gt_labels = [torch.zeros(len(b), dtype=torch.long) for b in gt_boxes]
        det, matches = DetLoss()(logits, boxes, gt_boxes, gt_labels)
        mp, _ = MapLoss(MAP_RANGE, with_dir=True)(map_logits, map_pts, gt_map, [torch.ones(len(g), dtype=torch.long)
                                                                                 for g in gt_map])
        total = sum(det.values()) + sum(mp.values())
        assert all(torch.isfinite(v) for v in (*det.values(), *mp.values())), (det, mp)
        assert len(matches) == 2 and matches[0].pred_idx.numel() == 0
        total.backward()
        for t in (logits, boxes, map_logits, map_pts):
            assert torch.isfinite(t.grad).all()
            t.grad = None


def test_det_loss_normalizes_by_the_number_of_gt_and_averages_layers() -> None:
    """Doubling a layer keeps the mean over layers; duplicating every GT sample keeps det_cls / det_reg."""
    torch.manual_seed(1)
    logits, boxes = torch.randn(1, 1, 5, 10), torch.randn(1, 1, 5, 10).abs() + 0.1
    gt = [torch.tensor([[0.5, 0.5, 0, 1, 1, 1, 0, 0, 0], [2.0, 1.0, 0, 1, 2, 1, 1, 0, 0]])]
    labels = [torch.tensor([1, 2])]
    one, m1 = DetLoss()(logits, boxes, gt, labels)
    two, _ = DetLoss()(logits.repeat(2, 1, 1, 1), boxes.repeat(2, 1, 1, 1), gt, labels)
    dup, _ = DetLoss()(logits.repeat(1, 2, 1, 1), boxes.repeat(1, 2, 1, 1), gt * 2, labels * 2)
    for k in one:
        assert torch.allclose(one[k], two[k]) and torch.allclose(one[k], dup[k])
    assert sorted(m1[0].gt_idx.tolist()) == [0, 1]


def test_symmetric_heading_scores_the_nearer_of_yaw_and_yaw_plus_pi() -> None:
    """One GT at yaw 0 ((sin, cos) = (0, 1)) and a prediction matched to it whose (sin, cos) is (0, -1), the box
    turned round: det_reg's heading part is |0| + |-1 - 1| = 2 by default and 0 with heading_symmetric; a
    prediction (0.6, 0.8) off the axis costs |0.6| + |0.8 - 1| = 0.8 either way (yaw is nearer than yaw + pi)."""
    logits = torch.full((1, 1, 10), -5.0)
    logits[0, 0, 0] = 5.0
    gt = [torch.tensor([[1.0, 2.0, 0.5, 2.0, 4.0, 1.5, 0.0, 0.0, 0.0]])]
    labels = [torch.tensor([0])]

    def det_reg(sin_cos: tuple[float, float], **kw) -> float:
        boxes = torch.tensor([[[1.0, 2.0, 0.5, 2.0, 4.0, 1.5, *sin_cos, 0.0, 0.0]]])
        return DetLoss(**kw)(logits, boxes, gt, labels)[0]["det_reg"].item()

    assert math.isclose(det_reg((0.0, -1.0)), 2.0, abs_tol=1e-6)
    assert math.isclose(det_reg((0.0, -1.0), heading_symmetric=True), 0.0, abs_tol=1e-6)
    assert math.isclose(det_reg((0.6, 0.8)), 0.8, abs_tol=1e-6)
    assert math.isclose(det_reg((0.6, 0.8), heading_symmetric=True), 0.8, abs_tol=1e-6)


def test_gt_outside_the_bev_range_is_dropped_before_matching_and_matches_index_the_given_gt() -> None:
    """BEV range x, y in [-32, 32] m: of GT [(50, 0) outside, (10, 3) inside, (-20, -40) outside] only index 1 is
    matched (a query's centre cannot leave the grid) and det_reg is normalized by 1 GT; with
    gt_in_bev_range=false all three are matched."""
    bev_range = (-32.0, 32.0, -32.0, 32.0)
    gt = [torch.tensor([[50.0, 0.0, 0.5, 2.0, 4.0, 1.5, 0.0, 0.0, 0.0],
                        [10.0, 3.0, 0.5, 2.0, 4.0, 1.5, 0.0, 0.0, 0.0],
                        [-20.0, -40.0, 0.5, 2.0, 4.0, 1.5, 0.0, 0.0, 0.0]])]
    labels = [torch.tensor([0, 3, 0])]
    logits = torch.zeros(1, 4, 10)
    boxes = torch.tensor([[[31.0, 0.0, 0.5, 2.0, 4.0, 1.5, 0.0, 1.0, 0.0, 0.0],
                           [10.0, 4.0, 0.5, 2.0, 4.0, 1.5, 0.0, 1.0, 0.0, 0.0],
                           [-20.0, -31.0, 0.5, 2.0, 4.0, 1.5, 0.0, 1.0, 0.0, 0.0],
                           [0.0, 0.0, 0.5, 2.0, 4.0, 1.5, 0.0, 1.0, 0.0, 0.0]]])
    terms, matches = DetLoss(bev_range_m=bev_range)(logits, boxes, gt, labels)
    assert matches[0].gt_idx.tolist() == [1] and matches[0].pred_idx.tolist() == [1]
    # det_reg: the matched pair differs only by 1 m in y
    assert math.isclose(terms["det_reg"].item(), 1.0, abs_tol=1e-5)
    _, every = DetLoss(bev_range_m=bev_range, gt_in_bev_range=False)(logits, boxes, gt, labels)
    assert sorted(every[0].gt_idx.tolist()) == [0, 1, 2]


def test_varifocal_loss_matches_hand_computation() -> None:
    """varifocal_loss at logit 0 (p = 0.5): a positive of quality 0.75 costs 0.75 * BCE(0.5, 0.75) = 0.75 ln 2,
    a negative 0.75 * 0.5^2 * ln 2; finite for extreme logits."""
    logits = torch.tensor([[0.0, 0.0]])
    targets = torch.tensor([[0.75, 0.0]])
    out = varifocal_loss(logits, targets, alpha=0.75, gamma=2.0, reduction="none")
    assert torch.allclose(out, torch.tensor([[0.75 * math.log(2.0), 0.75 * 0.25 * math.log(2.0)]]), atol=1e-6)
    assert math.isclose(float(varifocal_loss(logits, targets, reduction="mean")), float(out.mean()), rel_tol=1e-6)
    assert torch.isfinite(varifocal_loss(torch.tensor([[-200.0, 200.0]]), torch.tensor([[1.0, 0.0]]))).all()


@pytest.mark.parametrize(("dist_m", "quality"), [
    pytest.param(0.3, 1.0, id="within-0.5m"),
    pytest.param(0.5, 0.75, id="at-0.5m-strict"),
    pytest.param(1.5, 0.5, id="within-2m"),
    pytest.param(3.0, 0.25, id="within-4m"),
    pytest.param(5.0, 0.0, id="beyond-4m"),
])
def test_centre_quality_is_the_share_of_nuscenes_thresholds_met(dist_m: float, quality: float) -> None:
    """A box dist_m from its GT meets the nuScenes thresholds 0.5, 1, 2, 4 m (strict <, as the devkit's
    accumulate) that exceed dist_m; the quality is their share."""
    pred = torch.tensor([[10.0 + dist_m, -4.0]])
    gt = torch.tensor([[10.0, -4.0]])
    assert math.isclose(float(centre_quality(pred, gt, (0.5, 1.0, 2.0, 4.0))[0]), quality, abs_tol=1e-6)


def test_varifocal_det_cls_scores_the_match_against_its_quality() -> None:
    """One GT car and two queries, one 0.3 m from it (quality 1) and one far: with cls_target=varifocal
    det_cls equals varifocal_loss against a target 1 at the near query's car logit; moving that query 1.5 m
    off makes the target 0.5. The default onehot target gives the focal loss instead."""
    gt = [torch.tensor([[5.0, 2.0, 0.5, 2.0, 4.0, 1.5, 0.0, 0.0, 0.0]])]
    labels = [torch.tensor([0])]
    logits = torch.full((1, 2, 10), -2.0)
    logits[0, 0, 0] = 0.5

    def boxes_at(dx_m: float) -> torch.Tensor:
        return torch.tensor([[[5.0 + dx_m, 2.0, 0.5, 2.0, 4.0, 1.5, 0.0, 1.0, 0.0, 0.0],
                              [-20.0, 20.0, 0.5, 2.0, 4.0, 1.5, 0.0, 1.0, 0.0, 0.0]]])

    for dx_m, quality in ((0.3, 1.0), (1.5, 0.5)):
        targets = torch.zeros(1, 2, 10)
        targets[0, 0, 0] = quality
        got = DetLoss(cls_target="varifocal")(logits, boxes_at(dx_m), gt, labels)[0]["det_cls"]
        assert torch.allclose(got, varifocal_loss(logits, targets, reduction="sum"), atol=1e-6)
    onehot = torch.zeros(1, 2, 10)
    onehot[0, 0, 0] = 1.0
    got = DetLoss()(logits, boxes_at(0.3), gt, labels)[0]["det_cls"]
    assert torch.allclose(got, sigmoid_focal_loss(logits, onehot, reduction="sum"), atol=1e-6)


@pytest.mark.parametrize(("kwargs", "names"), [
    pytest.param({"cls_target": "iou"}, "cls_target", id="unknown-target"),
    pytest.param({"quality_thresholds_m": []}, "quality_thresholds_m", id="no-thresholds"),
    pytest.param({"quality_thresholds_m": [1.0, -2.0]}, "quality_thresholds_m", id="negative-threshold"),
    pytest.param({"varifocal_alpha": 0.0}, "varifocal_alpha", id="zero-alpha"),
    pytest.param({"varifocal_gamma": "two"}, "varifocal_gamma", id="gamma-not-a-number"),
])
def test_bad_varifocal_options_fail_naming_the_option(kwargs: dict, names: str) -> None:
    with pytest.raises(ValueError, match=names):
        DetLoss(**kwargs)
