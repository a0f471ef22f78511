"""Detection and map heads: shape contracts, BEV coordinate conventions, gradients, configs, a tiny overfit."""

from __future__ import annotations

import pytest
import torch

from pipkit.bases import DetHead, MapHead
from pipkit.losses.det_map import DetLoss, MapLoss
from pipkit.models.heads import DETRDetHead, MapDecoderLayer, MapTRHead
from pipkit.models.heads.common import BEVDeformableAttention, metres_to_normalized, normalized_to_metres
from pipkit.models.heads.det import orient_along_velocity
from pipkit.models.postprocess import heading_from_velocity, postprocess, postprocess_options

BEV_RANGE = (-32.0, 32.0, -16.0, 16.0)  # deliberately not square: x and y must not be swapped
MAP_RANGE = (-30.0, 30.0, -15.0, 15.0)
C = 32




def small_det(**kw) -> DETRDetHead:
    args = dict(embed_dims=C, num_queries=12, num_layers=2, num_heads=4, num_points=2, bev_range_m=BEV_RANGE,
                dropout=0.0)
    args.update(kw)
    return DETRDetHead(**args)


def small_map(**kw) -> MapTRHead:
    args = dict(embed_dims=C, num_instances=6, num_points=5, num_layers=2, num_heads=4, num_cross_points=2,
                bev_range_m=BEV_RANGE, map_range_m=MAP_RANGE, dropout=0.0)
    args.update(kw)
    return MapTRHead(**args)


def det_gt() -> tuple[list[torch.Tensor], list[torch.Tensor]]:
    boxes = torch.tensor(
        [[10.0, 3.0, 0.8, 1.9, 4.5, 1.6, 0.3, 2.0, 0.5],
         [-5.0, -6.0, 0.9, 0.7, 0.8, 1.8, -1.2, 0.0, 1.0],
         [20.0, 8.0, 1.0, 2.5, 10.0, 3.2, 3.0, -4.0, 0.0]]
    )
    return [boxes, boxes[:1].clone()], [torch.tensor([0, 8, 3]), torch.tensor([1])]


def test_det_head_output_contract() -> None:
    """detr returns per-layer (L, B, N_A, 10) logits / boxes, (B, N_A, C) queries; sizes > 0, centres in the BEV."""
    head = small_det()
    assert isinstance(head, DetHead)
    out = head(torch.randn(2, C, 16, 8))
    assert out["det_logits"].shape == (2, 2, 12, 10)
    assert out["det_boxes"].shape == (2, 2, 12, 10)
    assert out["agent_queries"].shape == (2, 12, C)
    boxes = out["det_boxes"]
    assert torch.isfinite(boxes).all() and (boxes[..., 3:6] > 0).all()
    assert (boxes[..., 0] >= BEV_RANGE[0]).all() and (boxes[..., 0] <= BEV_RANGE[1]).all()
    assert (boxes[..., 1] >= BEV_RANGE[2]).all() and (boxes[..., 1] <= BEV_RANGE[3]).all()


def test_map_head_output_contract() -> None:
    """maptr returns (L, B, N_I, 3) logits, (L, B, N_I, N_P, 2) points inside map_range_m, (B, N_I, N_P, C) feats."""
    head = small_map()
    assert isinstance(head, MapHead)
    out = head(torch.randn(3, C, 16, 8))
    assert out["map_logits"].shape == (2, 3, 6, 3)
    assert out["map_pts"].shape == (2, 3, 6, 5, 2)
    assert out["map_point_feats"].shape == (3, 6, 5, C)
    pts = out["map_pts"]
    assert (pts[..., 0] >= MAP_RANGE[0]).all() and (pts[..., 0] <= MAP_RANGE[1]).all()
    assert (pts[..., 1] >= MAP_RANGE[2]).all() and (pts[..., 1] <= MAP_RANGE[3]).all()


def test_metres_normalized_round_trip_and_edges() -> None:
    """Range edges map to 0 / 1 per axis (x by x range, y by y range) and the inverse restores metres."""
    xy = torch.tensor([[-32.0, -16.0], [32.0, 16.0], [0.0, 8.0]])
    uv = metres_to_normalized(xy, BEV_RANGE)
    assert torch.allclose(uv, torch.tensor([[0.0, 0.0], [1.0, 1.0], [0.5, 0.75]]))
    assert torch.allclose(normalized_to_metres(uv, BEV_RANGE), xy)


def test_cross_attention_reads_row_x_column_y() -> None:
    """With zero offsets the attention reads the BEV cell at its reference point: row i <-> ego x, column j <-> y.

    A single hot cell at (row 12, column 2) of a 16 x 8 BEV is found at that cell's centre in
    metres, and not at the transposed location.
    """
    attn = BEVDeformableAttention(C, num_heads=1, num_points=1, dropout=0.0)
    with torch.no_grad():
        attn.sampling_offsets.bias.zero_()
        attn.value_proj.weight.copy_(torch.eye(C)[:, :, None, None])
        attn.output_proj.weight.copy_(torch.eye(C))
    bev = torch.zeros(1, C, 16, 8)
    bev[0, :, 12, 2] = 1.0
    x_m = BEV_RANGE[0] + (12 + 0.5) * 64.0 / 16
    y_m = BEV_RANGE[2] + (2 + 0.5) * 32.0 / 8
    ref = metres_to_normalized(torch.tensor([[[x_m, y_m]]]), BEV_RANGE)
    hit = attn(torch.zeros(1, 1, C), ref, bev)
    assert torch.allclose(hit, torch.ones(1, 1, C), atol=1e-5)
    transposed = torch.tensor([[[ref[0, 0, 1], ref[0, 0, 0]]]])
    assert attn(torch.zeros(1, 1, C), transposed, bev).abs().max() < 1e-6


def _assert_all_grads(module: torch.nn.Module) -> None:
    missing = [n for n, p in module.named_parameters() if p.grad is None or not torch.isfinite(p.grad).all()]
    zero = [n for n, p in module.named_parameters() if p.grad is not None and p.grad.abs().sum() == 0]
    assert not missing and not zero, f"no gradient: {missing}, zero gradient: {zero}"


def test_gradients_reach_every_det_head_parameter() -> None:
    """DetLoss (cls + reg over every layer) back-propagates a finite, non-zero gradient to every detr parameter."""
    torch.manual_seed(0)
    head = small_det()
    out = head(torch.randn(2, C, 16, 8))
    gt_boxes, gt_labels = det_gt()
    losses, _ = DetLoss()(out["det_logits"], out["det_boxes"], gt_boxes, gt_labels)
    (sum(losses.values()) + out["agent_queries"].sum() * 0).backward()
    _assert_all_grads(head)


def test_gradients_reach_every_map_head_parameter() -> None:
    """MapLoss (cls + reg + dir over every layer) back-propagates to every maptr parameter."""
    torch.manual_seed(0)
    head = small_map()
    out = head(torch.randn(2, C, 16, 8))
    ring = torch.tensor([[0.0, 0.0], [4.0, 0.0], [4.0, 6.0], [0.0, 6.0], [0.0, 0.0]])
    line = torch.stack([torch.linspace(-20, 20, 7), torch.full((7,), 4.0)], -1)
    gt_pts = [torch.stack([line, torch.cat([ring, ring[-1:].expand(2, 2)])]), line[None].flip(1)]
    gt_labels = [torch.tensor([0, 1]), torch.tensor([2])]
    losses, _ = MapLoss(MAP_RANGE, with_dir=True)(out["map_logits"], out["map_pts"], gt_pts, gt_labels)
    assert set(losses) == {"map_cls", "map_reg", "map_dir"}
    sum(losses.values()).backward()
    _assert_all_grads(head)


def test_map_self_attention_is_overridable() -> None:
    """A head whose layer_cls overrides self_attention gets it called with (B, N_I*N_P, C) and N_I, N_P."""
    calls: list[tuple] = []

    class Recording(MapDecoderLayer):
        def self_attention(self, query, query_pos, num_instances=0, num_points=0, **_):
            calls.append((tuple(query.shape), num_instances, num_points))
            return torch.zeros_like(query)

    class Variant(MapTRHead):
        layer_cls = Recording

    Variant(**{**dict(embed_dims=C, num_instances=6, num_points=5, num_layers=2, num_heads=4, num_cross_points=2),
               "bev_range_m": BEV_RANGE, "map_range_m": MAP_RANGE})(torch.randn(1, C, 8, 8))
    assert calls == [((1, 30, C), 6, 5)] * 2


def test_configs_build_through_the_registry() -> None:
    """conf/model/{det_head/detr, map_head/maptr}.yaml hold exactly the constructor arguments (less the ranges)."""
    from pipkit.config import compose
    from pipkit.registry import build

    cfg = compose("train", ["model.embed_dims=32", "model.num_agent_queries=7", "model.det_head.num_layers=1",
                            "model.map_head.num_layers=1", "model.map_head.num_instances=3"])
    det = build("det_head", cfg.model.det_head, bev_range_m=BEV_RANGE)
    mp = build("map_head", cfg.model.map_head, bev_range_m=BEV_RANGE, map_range_m=list(cfg.data.map_range_m))
    assert isinstance(det, DETRDetHead) and det.num_queries == 7 and det.embed_dims == 32
    assert isinstance(mp, MapTRHead) and mp.map_range_m == tuple(cfg.data.map_range_m)
    assert mp(torch.randn(1, 32, 8, 8))["map_pts"].shape == (1, 1, 3, cfg.model.map_head.num_points, 2)


def test_orient_along_velocity_turns_only_boxes_that_move_against_their_heading() -> None:
    """Heading (cos, sin) = (1, 0) driving (-3, 0) m/s turns to (-1, 0); driving (3, 0), or (-0.5, 0) under the
    1 m/s threshold, or sideways (0, 3), it stays; the other columns never change."""
    def box(sin_cos, velocity):
        return [1.0, 2.0, 0.5, 2.0, 4.0, 1.5, *sin_cos, *velocity]

    boxes = torch.tensor([box((0.0, 1.0), (-3.0, 0.0)), box((0.0, 1.0), (3.0, 0.0)),
                          box((0.0, 1.0), (-0.5, 0.0)), box((0.0, 1.0), (0.0, 3.0)), box((0.8, 0.6), (-1.0, -2.0))])
    out = orient_along_velocity(boxes, 1.0)
    expected = torch.tensor([[0.0, -1.0], [0.0, 1.0], [0.0, 1.0], [0.0, 1.0], [-0.8, -0.6]])
    assert torch.allclose(out[:, 6:8], expected)
    assert torch.equal(out[:, :6], boxes[:, :6]) and torch.equal(out[:, 8:], boxes[:, 8:])
    torch.manual_seed(0)
    raw, oriented = small_det(), small_det(heading_along_velocity_mps=0.0)  # the head: every moving box
    oriented.load_state_dict(raw.state_dict())
    bev = torch.randn(1, C, 16, 8)
    a, b = raw(bev)["det_boxes"], oriented(bev)["det_boxes"]
    along = (a[..., 6:8].flip(-1) * a[..., 8:10]).sum(-1)
    assert (along < 0).any() and (along > 0).any()  # the random head has boxes of both kinds
    assert torch.allclose(b[..., 6:8], torch.where((along < 0)[..., None], -a[..., 6:8], a[..., 6:8]))


def test_heading_from_velocity_takes_the_velocity_yaw_of_fast_boxes_in_the_post_processing() -> None:
    """Threshold 2 m/s: a box driving (0, 3) m/s takes yaw pi/2, (sin, cos) = (1, 0); one driving (-3, -4)
    takes (-0.8, -0.6); one at (1, 0) m/s (too slow) and a standing one keep their (sin, cos); the other
    columns never change. It is a post-processing rule: the predictions of a head's output take the
    velocity's yaw, the output itself (what the loss scores) keeps the head's own heading. A threshold <= 0
    is refused naming postprocess.heading_from_velocity_mps."""
    def box(sin_cos, velocity):
        return [1.0, 2.0, 0.5, 2.0, 4.0, 1.5, *sin_cos, *velocity]

    boxes = torch.tensor([box((0.0, 1.0), (0.0, 3.0)), box((0.6, 0.8), (-3.0, -4.0)),
                          box((0.6, 0.8), (1.0, 0.0)), box((0.0, 1.0), (0.0, 0.0))])
    out = heading_from_velocity(boxes, 2.0)
    expected = torch.tensor([[1.0, 0.0], [-0.8, -0.6], [0.6, 0.8], [0.0, 1.0]])
    assert torch.allclose(out[:, 6:8], expected)
    assert torch.equal(out[:, :6], boxes[:, :6]) and torch.equal(out[:, 8:], boxes[:, 8:])
    from pipkit.errors import ConfigError
    from pipkit.models.output import PIPOutput

    torch.manual_seed(0)
    det = small_det().eval()(torch.randn(1, C, 16, 8))
    out = PIPOutput(det_logits=det["det_logits"], det_boxes=det["det_boxes"].clone())
    own, along = (postprocess(out, [{}], heading_from_velocity_mps=mps)[0].boxes for mps in (None, 1e-3))
    velocity = along[:, 7:9]
    torch.testing.assert_close(along[:, 6], torch.atan2(velocity[:, 1], velocity[:, 0]))
    assert not torch.allclose(own[:, 6], along[:, 6], atol=1e-2)
    assert torch.equal(own[:, :6], along[:, :6]) and torch.equal(own[:, 7:], along[:, 7:])
    assert torch.equal(out.det_boxes, det["det_boxes"])
    assert postprocess_options({"heading_from_velocity_mps": 2})["heading_from_velocity_mps"] == 2.0
    with pytest.raises(ConfigError, match=r"postprocess.heading_from_velocity_mps must be in \(0, inf\), got 0"):
        postprocess_options({"heading_from_velocity_mps": 0})


@pytest.mark.parametrize("bad", [{"embed_dims": 30}, {"num_layers": 0}, {"heading_along_velocity_mps": -1.0},
                                 {"queries": {"name": "heatmap", "upsample": 0}}])
def test_bad_arguments_are_refused(bad: dict) -> None:
    """Non-positive sizes and embed_dims not divisible by the heads / 4 raise a ValueError at construction."""
    with pytest.raises(ValueError):
        small_det(**bad)


def test_det_head_overfits_three_boxes(one_thread) -> None:
    """detr + DetLoss on one fixed random BEV and 3 GT boxes: 100 Adam steps at least halve the loss."""
    torch.manual_seed(0)
    head = small_det(num_queries=16)
    bev = torch.randn(1, C, 16, 8)
    gt_boxes, gt_labels = det_gt()
    gt_boxes, gt_labels = gt_boxes[:1], gt_labels[:1]
    loss_fn = DetLoss()
    opt = torch.optim.Adam(head.parameters(), lr=2e-3)
    history = []
    for _ in range(100):
        out = head(bev)
        losses, _ = loss_fn(out["det_logits"], out["det_boxes"], gt_boxes, gt_labels)
        loss = losses["det_cls"] + losses["det_reg"]
        opt.zero_grad()
        loss.backward()
        opt.step()
        history.append(loss.item())
    assert history[-1] < 0.5 * history[0], (history[0], history[-1])
