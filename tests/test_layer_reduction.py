"""``loss.layer_reduction``: the det and map terms averaged over the decoder layers (``mean``, pipkit's
default) or added, each layer at weight 1 (``sum``, BEVFormer's, MapTR's and VAD's)."""

from __future__ import annotations

import math

import pytest
import torch
from torch import nn

from pipkit.commands.build import build_module
from pipkit.config import compose
from pipkit.data.types import Batch
from pipkit.errors import ConfigError
from pipkit.losses.multitask import MultiTaskLoss
from pipkit.models.output import PIPOutput
from test_pip import TINY

MAP_RANGE = (-10.0, 10.0, -10.0, 10.0)  # 20 m wide: a point 2 m off in x costs 0.1 of map_reg
DET_OFFSETS_M = (0.1, 0.2, 0.4)  # each layer's one box is this far off its GT in x: det_reg of that layer
MAP_OFFSETS_M = (2.0, 4.0, 6.0)  # each layer's one element is this far off its GT in x: map_reg 0.1, 0.2, 0.3
WEIGHTS = {"det_cls": 0.8, "det_reg": 0.1, "map_cls": 0.8, "map_reg": 0.4}


class _Heads(nn.Module):
    """The parts of a PIP model MultiTaskLoss reads: a det and a map head, no motion."""

    def __init__(self) -> None:
        super().__init__()
        self.det_head, self.map_head = nn.Identity(), nn.Identity()
        self.has_motion, self.map_range_m = False, MAP_RANGE


def _output() -> PIPOutput:
    """Three decoder layers of one box and one map element, each a known distance off its only GT."""
    gt_box = [1.0, 2.0, 0.5, 2.0, 4.0, 1.5, 0.0, 1.0, 0.0, 0.0]  # x, y, z, w, l, h, sin, cos, vx, vy
    boxes = torch.tensor([[[[gt_box[0] + d, *gt_box[1:]]]] for d in DET_OFFSETS_M])  # (L, B, 1, 10)
    det_logits = torch.tensor([[[[2.0] + [-3.0] * 9]], [[[0.5] + [-1.0] * 9]],
                               [[[-1.0] + [0.0] * 9]]])  # (L, B, 1, C), a different score in each layer
    line = torch.stack([torch.zeros(5), torch.linspace(-5.0, 5.0, 5)], dim=-1)  # (5, 2) along y
    pts = torch.stack([(line + torch.tensor([d, 0.0]))[None, None] for d in MAP_OFFSETS_M])  # (L, B, 1, 5, 2)
    map_logits = torch.tensor([[[[1.0, -2.0, -2.0]]], [[[0.0, 0.0, -1.0]]],
                               [[[-1.0, 1.0, 0.0]]]])  # (L, B, 1, C)
    return PIPOutput(det_logits=det_logits, det_boxes=boxes, map_logits=map_logits, map_pts=pts)


def _batch() -> Batch:
    """One sample: one box at (1, 2) and one map element along y, both of class 0."""
    gt_boxes = torch.tensor([[1.0, 2.0, 0.5, 2.0, 4.0, 1.5, 0.0, 0.0, 0.0]])
    gt_map = torch.stack([torch.zeros(5), torch.linspace(-5.0, 5.0, 5)], dim=-1)[None]
    return Batch(imgs=torch.zeros(1, 1, 1, 3, 1, 1), img_from_ego=torch.eye(4).expand(1, 1, 1, 4, 4),
                 ego_from_past=torch.eye(4).expand(1, 1, 4, 4), gt_boxes=[gt_boxes],
                 gt_labels=[torch.tensor([0])], gt_future=[torch.zeros(1, 12, 2)],
                 gt_future_valid=[torch.ones(1, 12, dtype=torch.bool)], gt_map_pts=[gt_map],
                 gt_map_labels=[torch.tensor([0])], meta=[{}])


def _per_layer(loss: MultiTaskLoss, out: PIPOutput, batch: Batch) -> dict[str, list[float]]:
    """Each term's value in each layer alone (the det / map loss's ``layer_loss``)."""
    terms: dict[str, list[float]] = {}
    for logits, boxes in zip(out.det_logits, out.det_boxes, strict=True):
        for k, v in loss.det_loss.layer_loss(logits, boxes, batch.gt_boxes, batch.gt_labels)[0].items():
            terms.setdefault(k, []).append(v.item())
    for logits, pts in zip(out.map_logits, out.map_pts, strict=True):
        for k, v in loss.map_loss.layer_loss(logits, pts, batch.gt_map_pts, batch.gt_map_labels)[0].items():
            terms.setdefault(k, []).append(v.item())
    return terms


def _mean(values: list[float]) -> float:
    return sum(values) / len(values)


@pytest.mark.parametrize("reduction, combine", [("sum", sum), ("mean", _mean)], ids=["sum", "mean"])
def test_det_and_map_terms_are_the_sum_or_the_mean_of_the_layers(reduction: str, combine) -> None:
    """Three layers whose one box is 0.1, 0.2, 0.4 m off its GT (det_reg 0.1, 0.2, 0.4) and whose one
    element is 2, 4, 6 m off in a 20 m range (map_reg 0.1, 0.2, 0.3): with loss.layer_reduction=sum
    det_reg is 0.7 and map_reg 0.6, with mean 0.7 / 3 and 0.2; det_cls and map_cls are the sum / mean
    of what each layer gives alone."""
    loss = MultiTaskLoss(WEIGHTS, _Heads(), layer_reduction=reduction)
    out, batch = _output(), _batch()
    logged = loss(out, batch)
    per_layer = _per_layer(loss, out, batch)
    assert per_layer["det_reg"] == pytest.approx(list(DET_OFFSETS_M), abs=1e-6)
    assert per_layer["map_reg"] == pytest.approx([d / 20.0 for d in MAP_OFFSETS_M], abs=1e-6)
    assert logged["loss/det_reg"].item() == pytest.approx(combine(DET_OFFSETS_M), abs=1e-6)
    map_reg = combine([d / 20.0 for d in MAP_OFFSETS_M])
    assert logged["loss/map_reg"].item() == pytest.approx(map_reg, abs=1e-6)
    for term in ("det_cls", "map_cls"):
        assert len(set(per_layer[term])) == 3  # the layers differ, so sum and mean tell apart
        assert logged[f"loss/{term}"].item() == pytest.approx(combine(per_layer[term]), rel=1e-6)


def test_logged_terms_weigh_into_the_total() -> None:
    """With sum, each loss_weighted/<term> is its weight times loss/<term> (the sum over the layers), and
    loss/total is their sum: 0.1 * 0.7 + 0.4 * 0.6 from the regressions plus the weighted classifications."""
    logged = MultiTaskLoss(WEIGHTS, _Heads(), layer_reduction="sum")(_output(), _batch())
    assert sorted(k for k in logged if k.startswith("loss/") and k != "loss/total") == sorted(
        f"loss/{t}" for t in WEIGHTS)
    for term, weight in WEIGHTS.items():
        assert logged[f"loss_weighted/{term}"].item() == pytest.approx(weight * logged[f"loss/{term}"].item())
    expected = 0.1 * 0.7 + 0.4 * 0.6 + 0.8 * (logged["loss/det_cls"].item() + logged["loss/map_cls"].item())
    assert logged["loss/total"].item() == pytest.approx(expected, rel=1e-6)


def test_a_task_s_own_layer_reduction_overrides_the_loss_wide_one() -> None:
    """loss.layer_reduction=sum with loss.map.layer_reduction=mean: det_reg is summed (0.7), map_reg
    averaged (0.2)."""
    loss = MultiTaskLoss(WEIGHTS, _Heads(), layer_reduction="sum", map={"layer_reduction": "mean"})
    logged = loss(_output(), _batch())
    assert (loss.det_loss.layer_reduction, loss.map_loss.layer_reduction) == ("sum", "mean")
    assert math.isclose(logged["loss/det_reg"].item(), 0.7, abs_tol=1e-6)
    assert math.isclose(logged["loss/map_reg"].item(), 0.2, abs_tol=1e-6)


def test_the_default_and_the_demo_average_over_layers() -> None:
    """conf/loss/default.yaml holds loss.layer_reduction=mean, the demo keeps it, and the loss built
    without it averages."""
    assert compose("train", ["experiment=demo"]).loss.layer_reduction == "mean"
    loss = MultiTaskLoss(WEIGHTS, _Heads())
    assert (loss.det_loss.layer_reduction, loss.map_loss.layer_reduction) == ("mean", "mean")


@pytest.mark.parametrize("bad", ["median", "Sum", None])
def test_a_bad_layer_reduction_is_one_line_naming_the_option(bad: object) -> None:
    """A value other than mean / sum is a one-line ConfigError naming loss.layer_reduction and its choices."""
    with pytest.raises(ConfigError) as err:
        MultiTaskLoss(WEIGHTS, _Heads(), layer_reduction=bad)
    assert str(err.value) == f"loss.layer_reduction must be one of mean, sum, got {bad!r}"


def test_the_config_s_layer_reduction_reaches_both_losses() -> None:
    """loss.layer_reduction=sum in the config builds a module whose det and map losses sum; =median fails the
    build with the one-line ConfigError naming loss.layer_reduction."""
    criterion = build_module(compose("train", [*TINY, "loss.layer_reduction=sum"])).criterion
    assert (criterion.det_loss.layer_reduction, criterion.map_loss.layer_reduction) == ("sum", "sum")
    with pytest.raises(ConfigError, match="^loss.layer_reduction must be one of mean, sum, got 'median'$"):
        build_module(compose("train", [*TINY, "loss.layer_reduction=median"]))
