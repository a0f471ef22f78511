"""One-to-many auxiliary queries of the detr head (H-DETR's hybrid matching) and their loss."""

from __future__ import annotations

import math
import re

import pytest
import torch

from pipkit.losses.det_map import DetLoss
from pipkit.models.heads import DETRDetHead
from pipkit.models.heads.det import group_attention_mask

BEV_RANGE = (-32.0, 32.0, -16.0, 16.0)
C = 32


def head(query_init: str = "heatmap", num_queries: int = 6, **queries) -> DETRDetHead:
    """A small detr head whose ``query_init`` queries (the part's ``queries`` options; 9 auxiliary ones
    matched to the GT repeated 3 times unless they say otherwise)."""
    return DETRDetHead(embed_dims=C, num_queries=num_queries, num_layers=2, num_heads=4, num_points=2,
                       bev_range_m=BEV_RANGE, dropout=0.0,
                       queries={"name": query_init, "num_aux_queries": 9, "aux_repeat": 3, **queries})


def box(x: float, y: float) -> list[float]:
    return [x, y, 0.0, 2.0, 4.0, 1.5, 0.0, 0.0, 0.0]


def test_group_mask_blocks_attention_across_groups_only() -> None:
    """Groups of 2 and 3: rows 0-1 see columns 0-1, rows 2-4 see columns 2-4 (True = blocked)."""
    got = group_attention_mask([2, 3]).int().tolist()
    assert got == [[0, 0, 1, 1, 1], [0, 0, 1, 1, 1], [1, 1, 0, 0, 0], [1, 1, 0, 0, 0], [1, 1, 0, 0, 0]]


@pytest.mark.parametrize("query_init", ["heatmap", "learned"])
def test_aux_queries_are_decoded_in_training_only_and_leave_the_primary_outputs_unchanged(query_init: str) -> None:
    """Training mode adds det_logits_aux (L, B, N_aux, 10) / det_boxes_aux (L, B, N_aux, 10); eval mode has
    neither. The primary outputs equal those of the same weights without auxiliary queries (no
    information flows from the auxiliary group through the masked self-attention)."""
    torch.manual_seed(0)
    with_aux = head(query_init=query_init).train()
    plain = head(query_init=query_init, num_aux_queries=0).train()
    missing, unexpected = plain.load_state_dict(with_aux.state_dict(), strict=False)
    assert not missing and all(k.startswith("queries.aux_") for k in unexpected)
    bev = torch.randn(2, C, 32, 16)
    out, ref = with_aux(bev), plain(bev)
    assert out["det_logits_aux"].shape == (2, 2, 9, 10) and out["det_boxes_aux"].shape == (2, 2, 9, 10)
    assert out["det_logits"].shape == (2, 2, 6, 10) and out["agent_queries"].shape == (2, 6, C)
    for key in ("det_logits", "det_boxes", "agent_queries"):
        torch.testing.assert_close(out[key], ref[key], atol=1e-5, rtol=1e-5)
    assert "det_logits_aux" not in plain(bev)
    evals = with_aux.eval()(bev)
    assert "det_logits_aux" not in evals and "det_boxes_aux" not in evals
    torch.testing.assert_close(evals["det_logits"], plain.eval()(bev)["det_logits"], atol=1e-5, rtol=1e-5)


def test_heatmap_aux_queries_start_on_the_aux_peak_mode_peaks() -> None:
    """A heatmap whose car and truck peak in the same cell: with aux_peak_mode=per_class the first two
    auxiliary queries start there, one per class; the class_agnostic primary queries hold that cell once."""
    torch.manual_seed(0)
    h = head(peak_mode="class_agnostic", num_queries=2, num_aux_queries=2)
    for branch in h.reg_branches:  # no box offsets: each box centre is its query's start cell
        torch.nn.init.zeros_(branch[-1].weight)
    with torch.no_grad():
        h.queries.heatmap_head[-1].weight.zero_()
        h.queries.heatmap_head[-1].bias.fill_(-30.0)
    bev = torch.randn(1, C, 32, 16)

    def forced_heatmap(_: torch.Tensor) -> torch.Tensor:
        logits = torch.full((1, 10, 32, 16), -30.0)
        logits[0, 0, 21, 5], logits[0, 1, 21, 5], logits[0, 9, 3, 3] = 5.0, 4.0, 2.0
        return logits

    h.queries.heatmap_head.forward = forced_heatmap  # type: ignore[method-assign]
    out = h.train()(bev)
    centre = [(21 + 0.5) * 2 - 32, (5 + 0.5) * 2 - 16]  # row 21 -> x 11 m, col 5 -> y -5 m
    cone = [(3 + 0.5) * 2 - 32, (3 + 0.5) * 2 - 16]
    torch.testing.assert_close(out["det_boxes_aux"][0, 0, :, :2], torch.tensor([centre, centre]))
    torch.testing.assert_close(out["det_boxes"][0, 0, :, :2], torch.tensor([centre, cone]))


def test_look_alike_aux_queries_are_all_positives_of_the_repeated_gt() -> None:
    """One car GT and three auxiliary queries: two sit exactly on it, sure it is a car, one far away, sure
    of background. With aux_repeat=2 both look-alikes are matched, so the auxiliary terms are ~0 and
    det_cls / det_reg are the primary ones'; with aux_repeat=1 the second look-alike is a negative scored
    1 - 1e-9 and its focal loss (0.75 * p^2 * 20.7 ~ 15.5 per GT) dominates det_cls."""
    gt_boxes, gt_labels = [torch.tensor([box(11.0, -5.0)])], [torch.tensor([0])]
    on_gt = torch.tensor([11.0, -5.0, 0.0, 2.0, 4.0, 1.5, 0.0, 1.0, 0.0, 0.0])
    boxes = torch.stack([on_gt, on_gt, on_gt + torch.tensor([-30.0, 15.0] + [0.0] * 8)])[None, None]  # (1, 1, 3, 10)
    logits = torch.full((1, 1, 3, 10), -20.7)
    logits[0, 0, :2, 0] = 20.7
    primary_logits, primary_boxes = logits[:, :, :1], boxes[:, :, :1]
    alone, _ = DetLoss(bev_range_m=BEV_RANGE)(primary_logits, primary_boxes, gt_boxes, gt_labels)
    two, _ = DetLoss(bev_range_m=BEV_RANGE, aux_repeat=2)(primary_logits, primary_boxes, gt_boxes, gt_labels,
                                                           det_logits_aux=logits, det_boxes_aux=boxes)
    one, _ = DetLoss(bev_range_m=BEV_RANGE, aux_repeat=1)(primary_logits, primary_boxes, gt_boxes, gt_labels,
                                                           det_logits_aux=logits, det_boxes_aux=boxes)
    assert two["det_cls"] == pytest.approx(alone["det_cls"].item(), abs=1e-6)
    assert two["det_reg"] == pytest.approx(alone["det_reg"].item(), abs=1e-6)
    assert one["det_cls"] == pytest.approx(0.75 * 20.7, rel=0.02)  # the focal loss of the unmatched look-alike
    half, _ = DetLoss(bev_range_m=BEV_RANGE, aux_repeat=1, aux_weight=0.5)(
        primary_logits, primary_boxes, gt_boxes, gt_labels, det_logits_aux=logits, det_boxes_aux=boxes)
    assert half["det_cls"] == pytest.approx(0.5 * one["det_cls"].item(), rel=1e-4)


def test_aux_terms_normalize_by_the_repeated_gt_and_return_the_primary_matches() -> None:
    """Two GT, aux_repeat 3: the auxiliary det_reg is the L1 over the 6 matched auxiliary boxes / 6; the
    matches returned (for the motion loss) index the primary queries."""
    gt_boxes, gt_labels = [torch.tensor([box(11.0, -5.0), box(-20.0, 6.0)])], [torch.tensor([0, 8])]
    aux_boxes = torch.zeros(1, 1, 8, 10)
    aux_boxes[..., 3:6], aux_boxes[..., 7] = torch.tensor([2.0, 4.0, 1.5]), 1.0
    aux_boxes[0, 0, :3, :2] = torch.tensor([11.0, -4.0])  # 1 m off the car in y
    aux_boxes[0, 0, 3:6, :2] = torch.tensor([-20.0, 8.0])  # 2 m off the pedestrian in y
    aux_boxes[0, 0, 6:, :2] = torch.tensor([0.0, 0.0])
    aux_logits = torch.full((1, 1, 8, 10), -20.7)
    aux_logits[0, 0, :3, 0] = aux_logits[0, 0, 3:6, 8] = 20.7
    primary_boxes = torch.zeros(1, 1, 2, 10)
    primary_boxes[0, 0, :, :2] = torch.tensor([[-20.0, 6.0], [11.0, -5.0]])
    primary_boxes[..., 3:6], primary_boxes[..., 7] = torch.tensor([2.0, 4.0, 1.5]), 1.0
    primary_logits = torch.full((1, 1, 2, 10), -20.7)
    primary_logits[0, 0, 0, 8] = primary_logits[0, 0, 1, 0] = 20.7
    loss = DetLoss(bev_range_m=BEV_RANGE, aux_repeat=3)
    terms, matches = loss(primary_logits, primary_boxes, gt_boxes, gt_labels, det_logits_aux=aux_logits,
                          det_boxes_aux=aux_boxes)
    assert terms["det_reg"] == pytest.approx((3 * 1.0 + 3 * 2.0) / 6, abs=1e-4)  # the primary boxes are exact
    assert sorted(zip(matches[0].pred_idx.tolist(), matches[0].gt_idx.tolist(), strict=True)) == [(0, 1), (1, 0)]


def test_gradients_reach_the_learned_aux_queries() -> None:
    """With learned queries the auxiliary embeddings and reference points get a gradient from the loss."""
    torch.manual_seed(0)
    h = head(query_init="learned").train()
    out = h(torch.randn(1, C, 32, 16))
    terms, _ = DetLoss(bev_range_m=BEV_RANGE, aux_repeat=3)(
        out["det_logits"], out["det_boxes"], [torch.tensor([box(11.0, -5.0)])], [torch.tensor([0])],
        det_logits_aux=out["det_logits_aux"], det_boxes_aux=out["det_boxes_aux"])
    sum(terms.values()).backward()
    for p in (h.queries.aux_query_embedding.weight, h.queries.aux_reference_logits):
        assert p.grad is not None and p.grad.abs().sum() > 0


@pytest.mark.parametrize(
    ("kwargs", "needle"),
    [
        ({"num_aux_queries": -1}, "num_aux_queries must be an integer >= 0, got -1"),
        ({"num_aux_queries": 2.5}, "num_aux_queries must be an integer >= 0, got 2.5"),
        ({"aux_repeat": 0}, "aux_repeat must be a positive integer, got 0"),
        ({"aux_peak_mode": "nms"}, "aux_peak_mode must be one of per_class, class_agnostic, got 'nms'"),
    ],
    ids=["negative", "fraction", "zero-repeat", "bad-mode"],
)
def test_bad_aux_options_fail_at_construction_naming_them(kwargs: dict, needle: str) -> None:
    """A bad option of the query part is one line naming the part and the option."""
    with pytest.raises(ValueError, match="^det_query_init 'heatmap': " + re.escape(needle) + "$"):
        head(**kwargs)


def test_too_many_aux_peaks_fail_the_bev_check_naming_the_option() -> None:
    """aux_peak_mode=class_agnostic keeps one peak per cell: 9 auxiliary queries do not fit a 2x4 grid."""
    h = head(aux_peak_mode="class_agnostic", num_queries=2)
    h.check_bev_shape((4, 4))
    with pytest.raises(ValueError, match=r"num_aux_queries=9 heatmap queries do not fit a 2x4 BEV with "
                                         r"aux_peak_mode='class_agnostic' \(at most 8\)"):
        h.check_bev_shape((2, 4))


@pytest.mark.parametrize(("kwargs", "needle"), [
    ({"aux_repeat": 0}, "loss.det.aux_repeat must be an integer >= 1, got 0"),
    ({"aux_weight": -1.0}, "loss.det.aux_weight must be a number >= 0, got -1.0"),
    ({"aux_weight": math.nan}, "loss.det.aux_weight must be a number >= 0, got nan"),
], ids=["repeat", "negative-weight", "nan-weight"])
def test_bad_aux_loss_options_fail_naming_them(kwargs: dict, needle: str) -> None:
    with pytest.raises(ValueError, match="^" + needle + "$"):
        DetLoss(bev_range_m=BEV_RANGE, **kwargs)


def test_aux_queries_train_inside_the_full_model() -> None:
    """A tiny PIP (the demo's detr_tracked head) with model.det_head.queries.num_aux_queries=20: the aux outputs reach
    PIPOutput in training and the multi-task loss matches them with the head's aux_repeat; the loss is
    finite and its gradient finite; the motion interactor still sees the N_A primary agents; eval mode has
    no aux outputs."""
    from pipkit.commands.build import build_module
    from pipkit.config import compose
    from pipkit.data.types import collate_samples
    from test_pip import TINY, sample

    torch.manual_seed(0)
    module = build_module(compose("train", [*TINY, "model.det_head.queries.num_aux_queries=20",
                                            "model.det_head.queries.aux_repeat=2"]))
    assert module.criterion.det_loss.aux_repeat == module.model.det_head.aux_repeat == 2
    batch = collate_samples([sample(0), sample(1)])
    module.train()
    out = module.model(batch)
    assert out.det_logits_aux.shape == (2, 2, 20, 10) and out.det_boxes_aux.shape == (2, 2, 20, 10)
    assert out.det_logits.shape == (2, 2, 12, 10) and out.traj.shape[:2] == (2, 12)
    losses = module.criterion(out, batch)
    assert all(torch.isfinite(v).all() for v in losses.values())
    losses["loss/total"].backward()
    grads = [p.grad for p in module.model.det_head.parameters() if p.grad is not None]
    assert grads and all(torch.isfinite(g).all() for g in grads)
    module.eval()
    with torch.no_grad():
        out = module.model(batch)
    assert out.det_logits_aux is None and out.det_boxes_aux is None
