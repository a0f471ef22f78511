"""The Motion Interactor as the PIP paper writes it (issue 40, item 2).

- ``Q^CA = FFN(CrossAttention(Q, K, V))``: the motion-map cross-attention is followed by an FFN with
  a post-norm residual before the concat with the self-attention half.
- ``map_source=gt`` (Table 2's "HD map" row): VectorNet encodes each agent's normalized map
  ``R(-psi_A)(p_M - p_A)`` (pipkit's agent frame, :mod:`pipkit.models.motion.frame`: x along the
  agent's heading, y to its left), all agents in one call, filtered-out elements masked.
- ``agent_wise_normalization=false`` turns off exactly the agent-centric quantities of the table in
  :mod:`pipkit.models.motion.interactor` (the PE input on both paths, VectorNet's input on the HD path).
- The predicted-map path gives the numbers it gave before the change, apart from the FFN.
"""

from __future__ import annotations

import itertools
import math

import pytest
import torch
import torch.nn.functional as F

from pipkit.commands.build import build_module
from pipkit.config import compose
from pipkit.data.classes import MAP_CLASSES
from pipkit.data.types import collate_samples
from pipkit.errors import ConfigError
from pipkit.models.motion.filters import DistanceFilter, NoFilter, ScoreDistanceFilter
from pipkit.models.motion.frame import to_agent_frame
from pipkit.models.motion.interactor import MotionInteractor
from pipkit.models.motion.vectornet import VectorNetEncoder
from pipkit.models.pip import pad_polylines
from test_pip import TINY, sample  # the tiny PIP of tests/test_pip.py (tests/ is on sys.path)

C, K, H = 8, 2, 2


def make(map_filter: torch.nn.Module | None = None, **kwargs) -> MotionInteractor:
    torch.manual_seed(0)
    return MotionInteractor(
        embed_dims=C, num_modes=K, num_heads=H,
        map_encoder=VectorNetEncoder(C, num_subgraph_layers=2, in_point_feats=C),
        map_filter=map_filter if map_filter is not None else NoFilter(), **kwargs,
    ).eval()


def scene(seed: int = 3, b: int = 2, n_a: int = 3, n_i: int = 5, n_p: int = 4) -> dict[str, torch.Tensor]:
    g = torch.Generator().manual_seed(seed)
    return {
        "agent_queries": torch.randn(b, n_a, C, generator=g),
        "agent_xy": torch.randn(b, n_a, 2, generator=g) * 8,
        "map_pts": torch.randn(b, n_i, n_p, 2, generator=g) * 12,
        "map_point_feats": torch.randn(b, n_i, n_p, C, generator=g),
        "map_scores": torch.rand(b, n_i, generator=g) * 0.5 + 0.5,
        "agent_yaw_rad": (torch.rand(b, n_a, generator=g) * 2 - 1) * math.pi,
    }


def _detach(v):
    return tuple(_detach(t) for t in v) if isinstance(v, tuple) else v.detach() if torch.is_tensor(v) else v


def capture(module: torch.nn.Module, store: list) -> None:
    """Append ``(args, output)`` of every forward call of ``module`` (detached) to ``store``."""
    module.register_forward_hook(lambda mod, args, out: store.append((_detach(tuple(args)), _detach(out))))


# ----------------------------------------------------------------------------- 1. the FFN after the cross-attention


def test_cross_attention_is_followed_by_an_ffn_with_residual_and_post_norm() -> None:
    """The cross-attention half is ``Norm2(h + FFN(h))`` with ``h = Norm1(CrossAttention(...))``; the FFN is
    Linear(C, 2C) -> ReLU -> Dropout -> Linear(2C, C) -> Dropout. Zeroing its last Linear reduces the block to
    ``Norm2(h)``; other FFN weights change the cross half and leave the self-attention half as it was."""
    m = make(DistanceFilter(15.0))
    kinds = [type(x) for x in m.ffn_ca]
    assert kinds == [torch.nn.Linear, torch.nn.ReLU, torch.nn.Dropout, torch.nn.Linear, torch.nn.Dropout]
    assert (m.ffn_ca[0].in_features, m.ffn_ca[0].out_features, m.ffn_ca[3].out_features) == (C, 2 * C, C)
    assert isinstance(m.norm_ffn_ca, torch.nn.LayerNorm)
    x = scene()
    x["agent_xy"][0, 2] = torch.tensor([500.0, 500.0])  # far from every element: no key, exact zeros
    seen: list = []
    capture(m.cross_attn, seen)
    with torch.no_grad():
        out = m(**x)
        ca = seen[-1][1][0]  # the cross-attention's output before any norm
        has_key = out.mask.any(-1)[:, :, None, None].float()
        assert not out.mask[0, 2].any() and out.mask.any()
        h = m.norm_ca(ca)
        assert torch.allclose(out.motion_queries[..., C:], m.norm_ffn_ca(h + m.ffn_ca(h)) * has_key, atol=1e-6)
        assert (out.motion_queries[0, 2, :, C:] == 0).all()
        m.ffn_ca[3].weight.zero_()
        m.ffn_ca[3].bias.zero_()
        zeroed = m(**x)
        assert torch.allclose(zeroed.motion_queries[..., C:], m.norm_ffn_ca(h) * has_key, atol=1e-6)
        m.ffn_ca[3].weight.normal_()
        changed = m(**x)
    assert not torch.allclose(changed.motion_queries[..., C:], zeroed.motion_queries[..., C:])
    assert torch.equal(changed.motion_queries[..., :C], out.motion_queries[..., :C])


# ----------------------------------------------------------------------------- 2. the HD-map path


def test_hd_map_vectornet_sees_each_agents_normalized_map_hand_case() -> None:
    """map_source=gt: one agent at (10, 5) heading 90 degrees; the ego point (10, 7) enters VectorNet at (2, 0)
    (pipkit's agent frame: x along the heading, y to its left) and (13, 5) at (0, -3). An element beyond the
    filter's 20.5 m is masked, and VectorNet's input has the agent dimension (B, N_A, N_I, N_P, 2)."""
    m = make(DistanceFilter(20.5), map_source="gt")
    seen: list = []
    capture(m.map_encoder, seen)
    x = {
        "agent_queries": torch.randn(1, 1, C),
        "agent_xy": torch.tensor([[[10.0, 5.0]]]),
        "agent_yaw_rad": torch.tensor([[math.pi / 2]]),
        "map_pts": torch.tensor([[[[10.0, 7.0], [13.0, 5.0]], [[60.0, 5.0], [70.0, 5.0]]]]),
        "map_point_feats": torch.zeros(1, 2, 2, C),
        "map_scores": torch.ones(1, 2),
    }
    out = m(**x)
    (pts, feats), enc = seen[0]
    assert len(seen) == 1 and pts.shape == (1, 1, 2, 2, 2) and enc.shape == (1, 1, 2, C)
    assert torch.allclose(pts[0, 0, 0], torch.tensor([[2.0, 0.0], [0.0, -3.0]]), atol=1e-6)
    assert torch.allclose(pts[0, 0, 1, 0], torch.tensor([0.0, -50.0]), atol=1e-5)
    assert feats.shape == (1, 1, 2, 2, C)  # the elements' own features, broadcast over the agents
    assert out.mask.tolist() == [[[True, False]]]
    assert (out.attn[0, 0, :, 1] == 0).all()


def test_hd_map_path_is_batched_and_equals_a_per_agent_reference() -> None:
    """The whole HD-map cross-attention half, computed in one call for B x N_A agents, equals a per-agent
    loop written here: rotate and translate the map by hand, VectorNet on that agent's copy, attention over
    the kept elements only (keys k_proj(enc) + PE(closest point p_M - p_A)), norm, FFN, norm; within 1e-5.
    Filtered-out and padded elements have no influence: changing them leaves the output unchanged."""
    m = make(ScoreDistanceFilter(0.6, 14.0), map_source="gt")
    x = scene(seed=11)
    valid = torch.ones(2, 5, dtype=torch.bool)
    valid[1, 3:] = False
    seen: list = []
    capture(m.map_encoder, seen)
    with torch.no_grad():
        out = m(**x, map_valid=valid)
    assert len(seen) == 1 and seen[0][0][0].shape == (2, 3, 5, 4, 2)  # one call, every agent
    assert out.mask.any() and not out.mask.all()
    q_sa = out.motion_queries[..., :C]
    d = C // H
    with torch.no_grad():
        for b, a in itertools.product(range(2), range(3)):
            keep = out.mask[b, a]
            if not keep.any():
                assert (out.motion_queries[b, a, :, C:] == 0).all()
                continue
            yaw = x["agent_yaw_rad"][b, a]
            rel = x["map_pts"][b] - x["agent_xy"][b, a]  # (N_I, N_P, 2)
            cos, sin = torch.cos(yaw), torch.sin(yaw)
            local = torch.stack([cos * rel[..., 0] + sin * rel[..., 1], -sin * rel[..., 0] + cos * rel[..., 1]], -1)
            enc = m.map_encoder(local, x["map_point_feats"][b])  # (N_I, C), this agent alone
            assert torch.allclose(enc, seen[0][1][b, a], atol=1e-5), (b, a)
            closest = rel.gather(1, rel.norm(dim=-1).argmin(1)[:, None, None].expand(-1, 1, 2))[:, 0]  # (N_I, 2)
            kk = (m.cross_attn.k_proj(enc) + m.pe(closest))[keep].view(-1, H, d).transpose(0, 1)
            vv = m.cross_attn.v_proj(enc)[keep].view(-1, H, d).transpose(0, 1)
            qq = m.cross_attn.q_proj(q_sa[b, a]).view(K, H, d).transpose(0, 1)
            att = F.scaled_dot_product_attention(qq, kk, vv).transpose(0, 1).reshape(K, C)
            h = m.norm_ca(m.cross_attn.out_proj(att))
            ref = m.norm_ffn_ca(h + m.ffn_ca(h))
            assert torch.allclose(out.motion_queries[b, a, :, C:], ref, atol=1e-5), (b, a)
        dropped = ~out.mask.any(1)  # (B, N_I) elements no agent kept (filtered out or padding)
        assert (dropped & valid).any()
        moved = dict(x, map_point_feats=x["map_point_feats"] + dropped[..., None, None] * 1.0)
        moved["map_pts"] = x["map_pts"] + (~valid)[..., None, None] * 3.0  # padding may lie anywhere
        again = m(**moved, map_valid=valid)
    assert torch.equal(again.mask, out.mask)
    assert torch.allclose(again.motion_queries, out.motion_queries, atol=1e-6)


def test_hd_map_path_needs_the_headings_and_checks_map_source() -> None:
    """The HD path with normalization refuses to run without agent_yaw_rad (one line naming it); an unknown
    map_source is a ConfigError naming model.map_source."""
    x = scene()
    x.pop("agent_yaw_rad")
    with pytest.raises(ValueError, match="agent_yaw_rad"):
        make(map_source="gt")(**x)
    make(map_source="gt", agent_wise_normalization=False)(**x)  # without normalization it is not read
    with pytest.raises(ConfigError, match=r"^model\.map_source must be one of predicted, gt, got 'hd'$"):
        make(map_source="hd")


def test_vectornet_broadcast_point_feats_equal_the_expanded_ones() -> None:
    """VectorNet with point features whose leading dims broadcast ((B, 1, N_I, N_P, F) for (B, N_A, N_I, N_P, 2)
    points) gives what the concatenation of the expanded features gives, within 1e-5; a shape that does not
    broadcast is refused."""
    torch.manual_seed(0)
    enc = VectorNetEncoder(C, num_subgraph_layers=3, in_point_feats=6)
    pts, feats = torch.randn(2, 3, 5, 4, 2) * 10, torch.randn(2, 1, 5, 4, 6)
    assert torch.allclose(enc(pts, feats), enc(pts, feats.expand(2, 3, 5, 4, 6)), atol=1e-5)
    with pytest.raises(ValueError, match="point_feats"):
        enc(pts, torch.randn(2, 2, 5, 4, 6))


def test_pip_hd_map_feeds_vectornet_the_gt_map_in_each_agents_frame() -> None:
    """In the assembled model with model.map_source=gt, VectorNet's input is to_agent_frame(padded GT points,
    det centres, det headings) for every agent query, and each point's feature is the one-hot of its element's
    class (zeros for the padded slots and the channels past the classes)."""
    torch.manual_seed(0)
    module = build_module(compose("train", [*TINY, "model.map_source=gt"]))
    model = module.model.eval()
    batch = collate_samples([sample(4, num_map=3), sample(5, num_map=2)])
    seen: list = []
    capture(model.interactor.map_encoder, seen)
    dets: list = []
    model.det_head.register_forward_hook(lambda mod, args, out: dets.append(out["det_boxes"][-1].detach()))
    with torch.no_grad():
        model(batch)
    (pts, feats), _ = seen[0]
    boxes = dets[0]
    gt, valid = pad_polylines(batch.gt_map_pts, boxes)
    expected = to_agent_frame(gt, boxes[..., :2], torch.atan2(boxes[..., 6], boxes[..., 7]))
    assert pts.shape == (2, 12, 3, gt.shape[2], 2)
    assert torch.allclose(pts, expected, atol=1e-5)
    n = len(MAP_CLASSES)
    labels = [lab.tolist() for lab in batch.gt_map_labels]
    assert feats.shape[-1] == model.interactor.map_encoder.in_point_feats and feats.shape[1] == 1
    for b, labs in enumerate(labels):
        for i, lab in enumerate(labs):
            assert feats[b, 0, i, :, :n].argmax(-1).eq(lab).all() and (feats[b, 0, i, :, :n].sum(-1) == 1).all()
        assert (feats[b, 0, len(labs):] == 0).all()
    assert (feats[..., n:] == 0).all() and not valid[1, 2]


def test_pip_hd_map_refuses_too_few_point_feature_channels_for_the_classes() -> None:
    """With map_source=gt the GT points carry their class one-hot, so 0 < in_point_feats < 3 is one line
    naming model.map_encoder.in_point_feats."""
    with pytest.raises(ConfigError, match=r"model\.map_encoder\.in_point_feats must be 0 or at least 3"):
        build_module(compose("train", [*TINY, "model.map_source=gt", "model.map_encoder.in_point_feats=2"]))


# ----------------------------------------------------------------------------- 3. the normalization switch


@pytest.mark.parametrize("map_source", ["predicted", "gt"])
@pytest.mark.parametrize("norm", [True, False], ids=["norm_on", "norm_off"])
def test_agent_wise_normalization_switches_exactly_the_listed_quantities(map_source: str, norm: bool) -> None:
    """The table of pipkit.models.motion.interactor, on one input: the PE gets p_M - p_A with the switch on and
    p_M off (both paths); VectorNet gets R(-psi_A)(p_M - p_A) per agent on the HD path with it on, and the
    ego-frame points once per map otherwise (the predicted path always). The filter's mask and the
    self-attention half do not depend on the switch."""
    x = scene(seed=5)
    m = make(DistanceFilter(15.0), map_source=map_source, agent_wise_normalization=norm)
    pe_in, enc_in = [], []
    capture(m.pe, pe_in)
    capture(m.map_encoder, enc_in)
    with torch.no_grad():
        out = m(**x)
    rel = x["map_pts"][:, None] - x["agent_xy"][:, :, None, None]  # (B, N_A, N_I, N_P, 2)
    idx = rel.norm(dim=-1).argmin(-1)[..., None, None].expand(*rel.shape[:3], 1, 2)
    closest_rel = rel.gather(-2, idx)[..., 0, :]
    closest_ego = x["map_pts"][:, None].expand_as(rel).gather(-2, idx)[..., 0, :]
    assert torch.allclose(pe_in[0][0][0], closest_rel if norm else closest_ego, atol=1e-6)
    pts = enc_in[0][0][0]
    if map_source == "gt" and norm:
        assert pts.shape == (2, 3, 5, 4, 2)
        assert torch.allclose(pts, to_agent_frame(x["map_pts"], x["agent_xy"], x["agent_yaw_rad"]), atol=1e-5)
        assert not torch.allclose(pts, rel, atol=1e-2)  # rotated, not only translated
    else:
        assert torch.equal(pts, x["map_pts"])  # ego frame, (B, N_I, N_P, 2), once per map
    other = make(DistanceFilter(15.0), map_source=map_source, agent_wise_normalization=not norm)
    with torch.no_grad():
        flipped = other(**x)
    assert torch.equal(flipped.mask, out.mask)
    assert torch.equal(flipped.motion_queries[..., :C], out.motion_queries[..., :C])
    assert not torch.allclose(flipped.motion_queries[..., C:], out.motion_queries[..., C:])


# ----------------------------------------------------------------------------- 4. the predicted-map path


# The output of the interactor before the FFN was added (commit 5c3e434), on make_golden()'s seeded
# model and golden_inputs(): the self-attention half, the cross-attention half (then norm_ca(CA) * has_key),
# the attention weights and the mask.
GOLDEN_SA = [
    -0.8841834, 0.363916, 1.8255928, -0.8465866, 0.6505702, 0.8296385, -1.1193181, -0.8196293,
    -1.4186589, 0.8686934, 2.0110159, -0.2907157, -0.1283157, 0.1931546, -0.9966652, -0.2385082,
    -0.3959627, -1.1557437, 0.1764499, 1.8541565, -0.6000041, 0.46426, -1.2679253, 0.9247696,
    -0.5303984, -0.7548651, 0.1468732, 1.8999161, -1.090543, 0.0986112, -0.9553083, 1.1857144,
    -0.8906759, -1.1892086, -1.5533562, 0.2309656, 1.1840819, 0.8694894, 0.3147982, 1.0339056,
    -1.1498661, -0.9042969, -1.5631176, 0.7446334, 0.4194669, 0.3597472, 0.6191985, 1.4742346,
]
GOLDEN_CA = [
    1.3146892, -0.4190516, 0.1883078, 0.3481541, -0.8790247, 1.6049913, -0.7177492, -1.440317,
    1.3172289, -0.4171917, 0.1874782, 0.3466409, -0.8778585, 1.6024685, -0.7147508, -1.4440159,
    1.3219393, -0.4111937, 0.1895767, 0.3431151, -0.8767439, 1.5960102, -0.7110803, -1.4516233,
    1.3221592, -0.4106396, 0.189952, 0.3428778, -0.8767495, 1.5955806, -0.7111672, -1.4520131,
] + [0.0] * 16
GOLDEN_ATTN = [
    0.3065633, 0.2854702, 0.0, 0.4079666, 0.304838, 0.3132599, 0.0, 0.3819022,
    0.3546955, 0.3372669, 0.0, 0.3080376, 0.3595961, 0.3379514, 0.0, 0.3024524,
] + [0.0] * 8
GOLDEN_MASK = [[[True, True, False, True], [True, True, False, True], [False, False, False, False]]]


def make_golden() -> MotionInteractor:
    torch.manual_seed(0)
    return MotionInteractor(
        embed_dims=8, num_modes=2, num_heads=2,
        map_encoder=VectorNetEncoder(8, num_subgraph_layers=2, in_point_feats=8),
        map_filter=ScoreDistanceFilter(0.5, 12.0),
    ).eval()


def golden_inputs() -> dict[str, torch.Tensor]:
    g = torch.Generator().manual_seed(7)
    return {
        "agent_queries": torch.randn(1, 3, 8, generator=g),
        "agent_xy": torch.tensor([[[0.0, 0.0], [6.0, -2.0], [40.0, 30.0]]]),
        "map_pts": torch.randn(1, 4, 3, 2, generator=g) * 8,
        "map_point_feats": torch.randn(1, 4, 3, 8, generator=g),
        "map_scores": torch.tensor([[0.9, 0.7, 0.3, 0.8]]),
    }


def test_predicted_map_path_gives_the_numbers_it_gave_before_apart_from_the_ffn() -> None:
    """On the predicted map the self-attention half, the attention weights and the mask equal the pre-change
    code's (within 1e-5), and the cross-attention half equals the FFN block applied to the pre-change half:
    ``Norm2(h + FFN(h)) * has_key`` with h the old ``norm_ca(CA) * has_key``; VectorNet ran once on the
    ego-frame points. The headings, given or not, change nothing on this path."""
    m = make_golden()
    seen: list = []
    capture(m.map_encoder, seen)
    x = golden_inputs()
    with torch.no_grad():
        out = m(**x)
        turned = m(**x, agent_yaw_rad=torch.tensor([[0.3, -2.0, 1.0]]))
        h = torch.tensor(GOLDEN_CA).view(1, 3, 2, 8)
        has_key = torch.tensor(GOLDEN_MASK).any(-1)[:, :, None, None].float()
        expected_ca = m.norm_ffn_ca(h + m.ffn_ca(h)) * has_key
    assert out.mask.tolist() == GOLDEN_MASK
    assert torch.allclose(out.motion_queries[..., :8], torch.tensor(GOLDEN_SA).view(1, 3, 2, 8), atol=1e-5)
    assert torch.allclose(out.attn, torch.tensor(GOLDEN_ATTN).view(1, 3, 2, 4), atol=1e-5)
    assert torch.allclose(out.motion_queries[..., 8:], expected_ca, atol=1e-5)
    assert all(torch.equal(args[0], x["map_pts"]) for args, _ in seen)
    assert torch.equal(turned.motion_queries, out.motion_queries)
