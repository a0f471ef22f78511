"""BEVFormer encoder and BEV grid helpers: shapes, ego-motion alignment, camera projection and
masking, gradients, config keys."""

from __future__ import annotations

import inspect
import math

import pytest
import torch
from omegaconf import OmegaConf

from pipkit import registry
from pipkit.config import compose
from pipkit.errors import ConfigError
from pipkit.geometry import NUSCENES_LIKE_RIG
from pipkit.geometry import rig_img_from_ego as _rig
from pipkit.models import backbones  # noqa: F401  (registers the backbones for the config test)
from pipkit.models.bev import (
    BEVFormerEncoder,
    bev_cell_centers,
    bev_reference_points,
    cur_from_prev_poses,
    ego_xy_to_cell,
    warp_bev,
)
from pipkit.models.bev.bevformer import SpatialCrossAttention, camera_views, count_views
from pipkit.models.ops.deform_attn import multi_scale_deformable_attention

pytestmark = pytest.mark.usefixtures("one_thread")


RIG = NUSCENES_LIKE_RIG  # yaw (deg), position (m), focal (px) of the 1600x900 original
FRONT, FRONT_RIGHT, FRONT_LEFT, BACK, BACK_LEFT, BACK_RIGHT = range(6)


def rig_img_from_ego(image_hw: tuple[int, int]) -> torch.Tensor:
    """``(6, 4, 4)`` intrinsics @ cam_from_ego, camera frame x right, y down, z forward."""
    return torch.from_numpy(_rig(image_hw))


def se2(x: float, y: float, yaw_deg: float) -> torch.Tensor:
    """A planar rigid transform ``(4, 4)``."""
    c, s = math.cos(math.radians(yaw_deg)), math.sin(math.radians(yaw_deg))
    m = torch.eye(4)
    m[:2, :2] = torch.tensor([[c, -s], [s, c]])
    m[0, 3], m[1, 3] = x, y
    return m


def small_encoder(**kw) -> BEVFormerEncoder:
    args = dict(
        embed_dims=32,
        bev_shape=(12, 16),
        bev_range_m=(-24.0, 24.0, -32.0, 32.0),
        num_layers=2,
        num_points=2,
        num_heads=4,
        num_levels=2,
        dropout=0.0,
    )
    args.update(kw)
    return BEVFormerEncoder(**args)


def make_inputs(
    b: int, t_h: int, image_hw: tuple[int, int], strides: tuple[int, ...], c: int = 32, seed: int = 0
):
    """Random features, the rig for every frame, and an ego driving forward and turning."""
    gen = torch.Generator().manual_seed(seed)
    feats = [
        torch.randn(b, t_h, 6, c, math.ceil(image_hw[0] / s), math.ceil(image_hw[1] / s), generator=gen)
        for s in strides
    ]
    img_from_ego = rig_img_from_ego(image_hw).expand(b, t_h, 6, 4, 4).clone()
    poses = [se2(-4.0 * (t_h - 1 - t), 0.3 * (t_h - 1 - t), -5.0 * (t_h - 1 - t)) for t in range(t_h)]
    ego_from_past = torch.stack(poses).expand(b, t_h, 4, 4).clone()
    return feats, img_from_ego, ego_from_past


# --------------------------------------------------------------------------------- shapes
@pytest.mark.parametrize(
    ("t_h", "image_hw", "strides"),
    [(1, (96, 176), (16, 32)), (3, (96, 176), (16, 32)), (1, (64, 112), (32,)), (3, (72, 120), (8, 16, 32))],
)
def test_output_shape_contract(t_h: int, image_hw: tuple[int, int], strides: tuple[int, ...]) -> None:
    """(B, C, H_bev, W_bev) for T_h = 1 and 3, several image sizes and level counts, a non-square
    grid over a non-symmetric range; the attributes of the BEVEncoder contract are exposed."""
    enc = small_encoder(num_levels=len(strides), bev_range_m=(-20.0, 40.0, -16.0, 16.0)).eval()
    feats, img_from_ego, ego_from_past = make_inputs(2, t_h, image_hw, strides)
    with torch.no_grad():
        out = enc(feats, img_from_ego, ego_from_past, image_hw)
    assert out.shape == (2, 32, 12, 16)
    assert torch.isfinite(out).all()
    assert enc.bev_channels == 32 and enc.bev_shape == (12, 16)
    assert enc.bev_range_m == (-20.0, 40.0, -16.0, 16.0)


def test_level_and_channel_mismatch_are_config_errors() -> None:
    """Features with another number of levels or channels than the encoder was built for are rejected."""
    enc = small_encoder(num_levels=2)
    feats, img_from_ego, ego_from_past = make_inputs(1, 1, (64, 96), (32,))
    with pytest.raises(ConfigError, match="num_levels=2 but got 1"):
        enc(feats, img_from_ego, ego_from_past, (64, 96))
    feats, img_from_ego, ego_from_past = make_inputs(1, 1, (64, 96), (16, 32), c=16)
    with pytest.raises(ConfigError, match="out_channels must equal"):
        enc(feats, img_from_ego, ego_from_past, (64, 96))


# ------------------------------------------------------------------------------ alignment
@pytest.mark.parametrize(
    "prev_from_cur",
    [se2(5.0, 0.0, 30.0), se2(8.0, 3.0, -20.0)],
    ids=["5m_forward_30deg_left", "8m_forward_3m_left_20deg_right"],
)
def test_warp_bev_keeps_a_world_point_in_place(prev_from_cur: torch.Tensor) -> None:
    """A one-hot feature at the cell of a fixed world point, warped with the ego's motion, peaks at the
    current-frame cell of the same world point (within a cell) and its centroid is there (0.3 cells)."""
    shape, rng = (40, 48), (-40.0, 40.0, -48.0, 48.0)  # 2 m cells
    cur_from_prev = torch.linalg.inv(prev_from_cur)
    i0, j0 = 27, 19
    prev = torch.zeros(1, 2, *shape)
    prev[0, 1, i0, j0] = 1.0
    point_prev = bev_cell_centers(shape, rng)[i0, j0]
    point_cur = (cur_from_prev[:2, :2] @ point_prev) + cur_from_prev[:2, 3]
    expected = ego_xy_to_cell(point_cur, shape, rng)  # continuous (row, col)
    assert (expected - torch.tensor([i0, j0])).abs().max() > 2.0  # the motion moves the point

    out = warp_bev(prev, cur_from_prev[None], rng)[0, 1]
    assert out.shape == shape
    peak = torch.tensor(divmod(int(out.argmax()), shape[1]), dtype=torch.float32)
    assert torch.linalg.norm(peak - expected) < 1.0, (peak, expected)
    rows, cols = torch.meshgrid(torch.arange(shape[0]), torch.arange(shape[1]), indexing="ij")
    total = out.sum()
    centroid = torch.stack([(out * rows).sum() / total, (out * cols).sum() / total])
    assert torch.linalg.norm(centroid - expected) < 0.3, (centroid, expected)
    assert float(total) == pytest.approx(1.0, abs=0.15)


def test_warp_bev_identity_and_outside() -> None:
    """The identity motion returns the BEV unchanged; a motion beyond the range leaves only zeros."""
    shape, rng = (8, 10), (-8.0, 8.0, -10.0, 10.0)
    prev = torch.randn(2, 3, *shape)
    same = warp_bev(prev, torch.eye(4).expand(2, 4, 4), rng)
    assert torch.allclose(same, prev, atol=1e-5)
    far = warp_bev(prev, se2(100.0, 0.0, 0.0)[None].expand(2, 4, 4), rng)
    assert far.abs().max() == 0.0


def test_step_motions_from_ego_from_past_map_points_between_frames() -> None:
    """cur_from_prev = inv(ego_from_past[t]) @ ego_from_past[t-1] takes a world point's coordinates
    in frame t-1 to its coordinates in frame t (poses given in the current key frame)."""
    poses = torch.stack([se2(-9.0, 1.0, -25.0), se2(-4.0, 0.2, -10.0), torch.eye(4)])[None]
    world_in_key = torch.tensor([12.0, -5.0, 0.0, 1.0])
    in_frame = [torch.linalg.inv(poses[0, t]) @ world_in_key for t in range(3)]
    steps = cur_from_prev_poses(poses)
    assert steps.shape == (1, 2, 4, 4)
    for t in (1, 2):
        assert torch.allclose(steps[0, t - 1] @ in_frame[t - 1], in_frame[t], atol=1e-4)


def test_temporal_attention_samples_the_same_cell() -> None:
    """With zero offsets and identity projections, temporal self-attention at each cell of a non-square
    grid returns query + mean(prev, query) of that very cell: its reference points and value layout
    agree (a transposed or shifted reference grid would mix cells)."""
    enc = small_encoder(bev_shape=(6, 9))
    tsa = enc.layers[0].tsa
    with torch.no_grad():
        for lin in (tsa.value_proj, tsa.output_proj):
            lin.weight.copy_(torch.eye(32))
            lin.bias.zero_()
        tsa.sampling_offsets.bias.zero_()
    query, prev = torch.randn(2, 54, 32), torch.randn(2, 54, 32)
    ref_2d = bev_reference_points((6, 9))
    with torch.no_grad():
        out = tsa.eval()(query, torch.randn(2, 54, 32), prev, ref_2d, (6, 9))
    assert torch.allclose(out, query + 0.5 * (prev + query), atol=1e-5)


# ----------------------------------------------------------------------------- projection
def cell_index(enc: BEVFormerEncoder, x: float, y: float) -> int:
    row, col = ego_xy_to_cell(torch.tensor([x, y]), enc.bev_shape, enc.bev_range_m).round().long().tolist()
    return row * enc.bev_shape[1] + col


def test_pillar_projection_masks_cameras() -> None:
    """With a nuScenes-like rig, the pillar of a cell 20 m ahead is seen by the front camera and not by
    the back one (and vice versa for a cell behind); a cell 20 m to the left is seen by a left camera and
    by no right one; the projected u of the front cell matches the pinhole formula."""
    image_hw = (96, 176)
    enc = small_encoder(bev_shape=(32, 32), bev_range_m=(-32.0, 32.0, -32.0, 32.0))
    ref, visible = enc.project_pillars(rig_img_from_ego(image_hw)[None], image_hw)
    assert ref.shape == (1, 6, 32 * 32, 4, 2) and visible.shape == (1, 6, 32 * 32, 4)
    seen = visible.any(-1)[0]  # (N_v, Q)
    ahead, behind, left = cell_index(enc, 21.0, 1.0), cell_index(enc, -21.0, 1.0), cell_index(enc, 1.0, 21.0)
    assert seen[FRONT, ahead] and not seen[BACK, ahead]
    assert seen[BACK, behind] and not seen[FRONT, behind]
    assert (seen[FRONT_LEFT, left] or seen[BACK_LEFT, left]) and not seen[
        [FRONT_RIGHT, BACK_RIGHT], left
    ].any()
    # cell centre (21, 1), seen from the front camera at x = 1.70, y = 0: u = cx - f * y / depth
    f, cx = 1266.0 * 176 / 1600, 800.0 * 176 / 1600
    assert float(ref[0, FRONT, ahead, 0, 0]) == pytest.approx((cx - f * 1.0 / (21.0 - 1.70)) / 176, abs=1e-4)
    # a pillar point behind a camera is never visible in it, even where u, v would land in the image
    assert not visible[0, BACK, ahead].any()


def test_cross_attention_reads_only_the_cameras_that_see_a_cell() -> None:
    """One layer, one frame: changing the back camera's features changes the BEV of a cell behind the
    ego but not of a cell ahead of it; changing the front camera's changes the cell ahead."""
    image_hw = (96, 176)
    enc = small_encoder(bev_shape=(32, 32), bev_range_m=(-32.0, 32.0, -32.0, 32.0), num_layers=1).eval()
    feats, img_from_ego, ego_from_past = make_inputs(1, 1, image_hw, (16, 32))
    ahead, behind = cell_index(enc, 21.0, 1.0), cell_index(enc, -21.0, 1.0)

    def bev_with(camera: int) -> torch.Tensor:
        changed = [f.clone() for f in feats]
        for f in changed:
            f[:, :, camera] += 3.0 * torch.randn_like(f[:, :, camera])
        with torch.no_grad():
            return enc(changed, img_from_ego, ego_from_past, image_hw).flatten(2)[0]

    with torch.no_grad():
        base = enc(feats, img_from_ego, ego_from_past, image_hw).flatten(2)[0]  # (C, Q)
    back, front = bev_with(BACK), bev_with(FRONT)
    assert torch.allclose(back[:, ahead], base[:, ahead], atol=1e-5)
    assert not torch.allclose(back[:, behind], base[:, behind], atol=1e-3)
    assert not torch.allclose(front[:, ahead], base[:, ahead], atol=1e-3)
    assert torch.allclose(front[:, behind], base[:, behind], atol=1e-5)


def test_cross_attention_averages_over_the_cameras_that_see_a_cell() -> None:
    """With identity projections, zero offsets and all-ones features, a cell's cross-attention output is
    the mean, over the cameras that see it, of the fraction of its pillar points each camera sees (the
    uniform initial weights): masked points add nothing, cameras that do not see it do not dilute it,
    a cell seen by two cameras is not counted twice, and a cell no camera sees gets nothing. The
    front-right camera is replaced by a copy of the front one, so that cells ahead are seen twice and
    the front-right sector by no camera."""
    image_hw, strides = (96, 176), (16, 32)
    enc = small_encoder(bev_shape=(32, 32), bev_range_m=(-32.0, 32.0, -32.0, 32.0), num_layers=1).eval()
    sca = enc.layers[0].sca
    with torch.no_grad():
        for lin in (sca.value_proj, sca.output_proj):
            lin.weight.copy_(torch.eye(32))
            lin.bias.zero_()
        sca.sampling_offsets.bias.zero_()
    rig = rig_img_from_ego(image_hw)
    rig[FRONT_RIGHT] = rig[FRONT]
    ref, visible = enc.project_pillars(rig[None], image_hw)  # (1, 6, Q, D, ...)
    feats = [torch.ones(6, 32, math.ceil(image_hw[0] / s), math.ceil(image_hw[1] / s)) for s in strides]
    q = ref.shape[2]
    with torch.no_grad():
        views = camera_views(ref, visible, enc.max_visible_cells)
        out = sca(torch.zeros(1, q, 32), torch.zeros(1, q, 32), feats, views)[0]  # (Q, C)
    seen = visible.any(-1)[0]  # (N_v, Q)
    frac = visible[0].float().mean(-1)  # (N_v, Q)
    expected = (frac * seen).sum(0) / seen.sum(0).clamp(min=1)
    coarse_wh = torch.tensor([math.ceil(image_hw[1] / strides[-1]), math.ceil(image_hw[0] / strides[-1])])
    margin = 0.6 / coarse_wh  # (u, v): the bilinear support lies inside the coarsest level
    clear = ((ref[0] > margin) & (ref[0] < 1 - margin)).all(-1) | ~visible[0]  # (N_v, Q, D)
    usable = clear.all(-1).all(0)  # (Q,)
    assert usable.sum() > 100 and (seen.sum(0)[usable] == 2).any() and (seen.sum(0)[usable] == 0).any()
    assert torch.allclose(out[usable], expected[usable, None].expand(-1, 32), atol=1e-5)


# ------------------------------------------------------------------------------ gradients
def test_gradients_reach_every_parameter_and_the_features() -> None:
    """T_h = 2 (so the temporal memory is used): every encoder parameter and the image features of
    both frames get a nonzero gradient, and the history changes the output. Checked after one SGD
    step: the offset/weight projections start at zero (as in BEVFormer), which holds back the
    positional embedding's gradient on the very first step only."""
    torch.manual_seed(0)
    image_hw = (64, 112)
    enc = small_encoder(bev_shape=(10, 12), bev_range_m=(-30.0, 30.0, -30.0, 30.0)).train()
    feats, img_from_ego, ego_from_past = make_inputs(2, 2, image_hw, (16, 32))
    feats = [f.requires_grad_(True) for f in feats]
    opt = torch.optim.SGD(enc.parameters(), lr=0.1)
    target = torch.randn(2, 32, 10, 12)
    for _ in range(2):
        opt.zero_grad()
        for f in feats:
            f.grad = None
        out = enc(feats, img_from_ego, ego_from_past, image_hw)
        (out * target).sum().backward()
        opt.step()
    for name, p in enc.named_parameters():
        assert p.grad is not None and p.grad.abs().sum() > 0, name
    for f in feats:
        for t in range(2):
            assert f.grad[:, t].abs().sum() > 0
    with torch.no_grad():
        only_last = enc([f[:, 1:] for f in feats], img_from_ego[:, 1:], ego_from_past[:, 1:], image_hw)
    assert not torch.allclose(only_last, out.detach(), atol=1e-4)


def test_history_without_gradients_gives_the_same_bev() -> None:
    """history_grad=False computes the same BEV, every parameter still gets a gradient through the
    current frame, and the history frame's features get none."""
    torch.manual_seed(0)
    image_hw = (64, 112)
    enc = small_encoder(bev_shape=(10, 12), bev_range_m=(-30.0, 30.0, -30.0, 30.0)).eval()
    feats, img_from_ego, ego_from_past = make_inputs(1, 2, image_hw, (16, 32))
    feats = [f.requires_grad_(True) for f in feats]
    with torch.no_grad():
        full = enc(feats, img_from_ego, ego_from_past, image_hw)
    enc.history_grad = False
    out = enc(feats, img_from_ego, ego_from_past, image_hw)
    assert torch.allclose(out, full, atol=1e-6)
    (out * torch.randn_like(out)).sum().backward()
    assert all(p.grad is not None for p in enc.parameters())
    for f in feats:
        assert f.grad[:, 0].abs().sum() == 0 and f.grad[:, 1].abs().sum() > 0


# ------------------------------------------------------------------------ temporal fusion
def test_temporal_conv_fusion_starts_as_the_identity_and_then_reads_the_aligned_past() -> None:
    """temporal_conv_layers=3 gives, with the same attention weights, exactly the TSA-only BEV at
    init (last conv zero); once that conv is nonzero, changing only the history frame's features
    changes the output more than with TSA alone, and every fusion parameter gets a gradient."""
    torch.manual_seed(0)
    image_hw = (64, 112)
    args = dict(bev_shape=(10, 12), bev_range_m=(-30.0, 30.0, -30.0, 30.0), num_layers=1)
    plain, fused = small_encoder(**args).eval(), small_encoder(temporal_conv_layers=3, **args).eval()
    fused.load_state_dict(plain.state_dict(), strict=False)
    feats, img_from_ego, ego_from_past = make_inputs(1, 2, image_hw, (16, 32))
    with torch.no_grad():
        assert torch.equal(fused(feats, img_from_ego, ego_from_past, image_hw),
                           plain(feats, img_from_ego, ego_from_past, image_hw))
    dilations = [m.dilation[0] for m in fused.temporal_fusion if isinstance(m, torch.nn.Conv2d)]
    assert dilations == [1, 2, 4]
    out = fused(feats, img_from_ego, ego_from_past, image_hw)
    out.sum().backward()
    last = [m for m in fused.temporal_fusion if isinstance(m, torch.nn.Conv2d)][-1]
    assert last.weight.grad.abs().sum() > 0  # the zero-initialized conv learns from the first step
    with torch.no_grad():
        torch.nn.init.normal_(last.weight, std=0.1)
        other_past = [f.clone() for f in feats]
        for f in other_past:
            f[:, 0] = torch.randn_like(f[:, 0])
        delta_fused = (fused(other_past, img_from_ego, ego_from_past, image_hw)
                       - fused(feats, img_from_ego, ego_from_past, image_hw)).abs().mean()
        delta_plain = (plain(other_past, img_from_ego, ego_from_past, image_hw)
                       - plain(feats, img_from_ego, ego_from_past, image_hw)).abs().mean()
    assert delta_fused > delta_plain


def test_without_temporal_self_attention_each_frame_is_its_own_bev() -> None:
    """temporal_self_attention=False: the current BEV of a 2-frame input is exactly the BEV of the current
    frame given alone (T_h = 1), whatever the history frame holds, and the returned history BEV is the
    previous frame's alone; with TSA (the default) the history frame changes the current BEV."""
    torch.manual_seed(0)
    image_hw = (64, 112)
    args = dict(bev_shape=(10, 12), bev_range_m=(-30.0, 30.0, -30.0, 30.0))
    alone, tsa = small_encoder(temporal_self_attention=False, **args).eval(), small_encoder(**args).eval()
    tsa.load_state_dict(alone.state_dict())
    feats, img_from_ego, ego_from_past = make_inputs(1, 2, image_hw, (16, 32))
    eye = torch.eye(4).expand(1, 2, 4, 4).clone()
    with torch.no_grad():
        bev, history = alone(feats, img_from_ego, eye, image_hw, return_history=True)
        current_only = alone([f[:, 1:] for f in feats], img_from_ego[:, 1:], eye[:, 1:], image_hw)
        previous_only = alone([f[:, :1] for f in feats], img_from_ego[:, :1], eye[:, :1], image_hw)
        assert torch.allclose(bev, current_only, atol=1e-6)
        assert torch.allclose(history, previous_only, atol=1e-5)
        other = [f.clone() for f in feats]
        for f in other:
            f[:, 0] = torch.randn_like(f[:, 0])
        assert torch.allclose(alone(other, img_from_ego, ego_from_past, image_hw),
                              alone(feats, img_from_ego, ego_from_past, image_hw), atol=1e-6)
        assert not torch.allclose(tsa(other, img_from_ego, ego_from_past, image_hw),
                                  tsa(feats, img_from_ego, ego_from_past, image_hw), atol=1e-4)


def test_temporal_conv_fusion_with_one_frame_and_a_bad_count() -> None:
    """With T_h = 1 the current BEV stands in for the past (finite output of the contract's shape);
    a negative temporal_conv_layers is a ConfigError naming the key."""
    enc = small_encoder(temporal_conv_layers=2).eval()
    feats, img_from_ego, ego_from_past = make_inputs(2, 1, (64, 112), (16, 32))
    with torch.no_grad():
        out = enc(feats, img_from_ego, ego_from_past, (64, 112))
    assert out.shape == (2, 32, 12, 16) and torch.isfinite(out).all()
    with pytest.raises(ConfigError, match=r"bevformer: temporal_conv_layers must be in \[0, inf\), got -1"):
        small_encoder(temporal_conv_layers=-1)


@pytest.mark.parametrize(
    ("kw", "needle"),
    [({"num_layers": 0}, "bevformer: num_layers must be a positive integer, got 0"),
     ({"num_points": 1.5}, "bevformer: num_points must be a positive integer, got 1.5"),
     ({"pillar_heights_m": []}, "bevformer: pillar_heights_m must hold at least one height")],
    ids=["no-layers", "fractional-points", "no-heights"],
)
def test_bad_encoder_sizes_are_config_errors_naming_the_option(kw, needle: str) -> None:
    with pytest.raises(ConfigError, match=needle):
        small_encoder(**kw)


def test_return_history_is_the_previous_frames_own_bev_aligned_to_the_current_frame() -> None:
    """return_history=True gives (bev, history_bev): the BEV is the one without the flag; with the
    previous ego pose equal to the current one (an identity warp) history_bev is exactly the BEV the
    encoder makes of the previous frame alone; with T_h = 1 the history is the current frame's own
    (unfused) BEV; forward_with_history is the same pair."""
    torch.manual_seed(0)
    image_hw = (64, 112)
    enc = small_encoder(num_layers=1, temporal_conv_layers=2).eval()
    with torch.no_grad():
        [m for m in enc.temporal_fusion if isinstance(m, torch.nn.Conv2d)][-1].weight.normal_(std=0.1)
    feats, img_from_ego, ego_from_past = make_inputs(1, 2, image_hw, (16, 32))
    ego_from_past[:, 0] = torch.eye(4)
    with torch.no_grad():
        bev, history = enc(feats, img_from_ego, ego_from_past, image_hw, return_history=True)
        assert torch.equal(bev, enc(feats, img_from_ego, ego_from_past, image_hw))
        first = [f[:, :1] for f in feats]
        alone = enc(first, img_from_ego[:, :1], ego_from_past[:, 1:], image_hw, return_history=True)[1]
    assert torch.allclose(history, alone, atol=1e-5)
    assert not torch.allclose(history, bev, atol=1e-3)
    with torch.no_grad():
        pair = enc.forward_with_history(feats, img_from_ego, ego_from_past, image_hw)
    assert torch.equal(pair[0], bev) and torch.equal(pair[1], history)


# --------------------------------------------------------------------------------- config
def test_config_keys_are_the_constructor_arguments() -> None:
    """conf/model/bev_encoder/bevformer.yaml has exactly the constructor's arguments; embed_dims and
    num_levels follow the model and the backbone, and it builds through the registry."""
    overrides = [
        "model.embed_dims=32",
        "model.bev_encoder.bev_shape=[8,8]",
        "model.bev_encoder.num_layers=1",
        "model.bev_encoder.num_heads=4",
        "model.backbone.num_levels=3",
    ]
    cfg = compose("train", overrides)
    node = OmegaConf.to_container(cfg.model.bev_encoder, resolve=True)
    params = [p for p in inspect.signature(BEVFormerEncoder.__init__).parameters if p != "self"]
    assert sorted(k for k in node if k != "name") == sorted(params)
    assert node["num_levels"] == 3 and node["embed_dims"] == 32
    enc = registry.build("bev_encoder", node)
    assert isinstance(enc, BEVFormerEncoder) and enc.bev_channels == 32 and enc.bev_shape == (8, 8)



# ------------------------------------------------------------------------------ the fixed-size gather
def old_rebatch(seen: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """The encoder's former ``_rebatch``: ``seen (N, Q) bool -> idx (N, K) long, keep (N, K) bool``, the
    queries each row sees first, padded to K = the largest row count, read on the host (a sync)."""
    k = max(int(seen.sum(-1).max().item()), 1) if seen.numel() else 1
    order = torch.sort((~seen).to(torch.int32), dim=-1, stable=True).indices[:, :k]
    return order, torch.gather(seen, 1, order)


def rebatched_cross_attention(sca, query, query_pos, feats, ref_cam, visible) -> torch.Tensor:
    """The reference: the cross-attention's former forward, BEVFormer's rebatching padded to the batch's
    largest count (:func:`old_rebatch`), as it was before the per-camera cap."""
    b, q, c = query.shape
    n_v, d = ref_cam.shape[1], ref_cam.shape[3]
    m, lv, p = sca.num_heads, sca.num_levels, sca.num_points
    x = query + query_pos
    offsets = sca.sampling_offsets(x).view(b, q, m * lv * p * d * 2)
    weights = sca.attention_weights(x).view(b, q, m, lv * p * d).softmax(-1).view(b, q, m * lv * p * d)
    seen = visible.any(-1)
    idx, keep = old_rebatch(seen.flatten(0, 1))
    n, k = idx.shape
    rows = torch.arange(n).unsqueeze(1)
    sample_of = torch.div(rows, n_v, rounding_mode="floor")
    offsets = offsets[sample_of, idx].view(n, k, m, lv, p, d, 2)
    weights = weights[sample_of, idx].view(n, k, m, lv, p, d)
    ref = ref_cam.flatten(0, 1)[rows, idx].to(offsets.dtype)
    vis = visible.flatten(0, 1)[rows, idx] & keep.unsqueeze(-1)
    values = sca.project_values(feats)
    sizes = [(v.shape[-1], v.shape[-2]) for v in values]
    scale = torch.tensor(sizes, dtype=offsets.dtype).view(1, 1, 1, lv, 1, 1, 2)
    loc = ref.view(n, k, 1, 1, 1, d, 2) + offsets / scale
    weights = weights * vis.view(n, k, 1, 1, 1, d).to(weights.dtype)
    out = multi_scale_deformable_attention(
        values, loc.reshape(n, k, m, lv, p * d, 2).to(values[0].dtype), weights.reshape(n, k, m, lv, p * d)
    )
    target = (sample_of * q + idx).flatten()
    slots = query.new_zeros(b * q, c).index_add(0, target, out.flatten(0, 1).to(query.dtype))
    slots = slots.view(b, q, c) / seen.sum(1).clamp(min=1).to(query.dtype).view(b, q, 1)
    return sca.dropout(sca.output_proj(slots)) + query


def random_views(b: int = 2, n_v: int = 3, q: int = 40, d: int = 4, seed: int = 0):
    """Random image positions (some outside the image) and visibility: cameras that see about 10, 50 and
    90 % of the points, 5 cells no camera sees, 3 cells every camera sees."""
    g = torch.Generator().manual_seed(seed)
    share = torch.tensor([0.1, 0.5, 0.9])[:n_v].view(1, n_v, 1, 1)
    visible = torch.rand(b, n_v, q, d, generator=g) < share
    visible[:, :, :5] = False
    visible[:, :, 5:8] = True
    ref_cam = torch.rand(b, n_v, q, d, 2, generator=g) * 1.4 - 0.2
    return ref_cam, visible


def random_sca(c: int, d: int, dtype: torch.dtype) -> SpatialCrossAttention:
    """A cross-attention with random (non-zero) offset and weight projections."""
    sca = SpatialCrossAttention(c, num_heads=4, num_levels=2, num_points=2, num_heights=d, dropout=0.0).to(dtype)
    with torch.no_grad():
        for lin in (sca.sampling_offsets, sca.attention_weights):
            lin.weight.normal_(0.0, 0.5)
    return sca


@pytest.mark.parametrize("dtype", [torch.float64, torch.float32])
@pytest.mark.parametrize("extra", [0, 7])
def test_capped_cross_attention_equals_the_old_rebatching_where_the_cap_holds(dtype: torch.dtype, extra: int) -> None:
    """With a cap K equal to the largest count a camera sees, or above it, the fixed-size gather gives the
    old rebatched path's output and input gradient (to 1e-12 in float64, 1e-5 in float32) and drops
    nothing."""
    torch.manual_seed(0)
    b, n_v, q, d, c = 2, 3, 40, 4, 16
    sca = random_sca(c, d, dtype)
    ref_cam, visible = random_views(b, n_v, q, d)
    ref_cam = ref_cam.to(dtype)
    feats = [torch.randn(b * n_v, c, h, w, dtype=dtype) for h, w in [(12, 20), (6, 10)]]
    query_pos = torch.randn(b, q, c, dtype=dtype)
    query = torch.randn(b, q, c, dtype=dtype, requires_grad=True)
    cap = int(visible.any(-1).sum(-1).max()) + extra
    new = sca(query, query_pos, feats, camera_views(ref_cam, visible, cap))
    (grad_new,) = torch.autograd.grad(new.square().sum(), query)
    ref = rebatched_cross_attention(sca, query, query_pos, feats, ref_cam, visible)
    (grad_ref,) = torch.autograd.grad(ref.square().sum(), query)
    tol = 1e-12 if dtype == torch.float64 else 1e-5
    assert torch.allclose(new, ref, atol=tol, rtol=0) and torch.allclose(grad_new, grad_ref, atol=10 * tol, rtol=0)
    assert not torch.allclose(new[:, 5:8], query[:, 5:8], atol=1e-3)  # the cross-attention did something
    assert int(count_views(visible[:, None], cap).dropped.sum()) == 0


def test_an_undersized_cap_drops_and_counts_exactly_the_excess() -> None:
    """With a cap K below what the cameras see, each camera attends its first K seen cells (row-major) and
    drops the rest: the count is sum over (sample, camera) of max(seen - K, 0); the output equals the
    old rebatching on the visibility with the dropped cells hidden from that camera; visible_share is
    the largest count over Q."""
    torch.manual_seed(0)
    b, n_v, q, d, c, cap = 2, 3, 40, 4, 16, 12
    sca = random_sca(c, d, torch.float64)
    ref_cam, visible = random_views(b, n_v, q, d, seed=1)
    seen = visible.any(-1)  # (B, N_v, Q)
    counts = seen.sum(-1)
    assert (counts > cap).any() and (counts <= cap).any()
    counted = count_views(visible[:, None], cap)  # one frame
    assert counted.dropped.tolist() == (counts - cap).clamp(min=0).sum(1).tolist()
    assert torch.allclose(counted.visible_share, counts.amax(1).float() / q)
    rank = seen.cumsum(-1)  # the how-many-th seen cell of its camera
    kept = visible & (rank <= cap).unsqueeze(-1)
    views = camera_views(ref_cam.double(), visible, cap)
    assert views.idx.shape == (b * n_v, cap)
    feats = [torch.randn(b * n_v, c, h, w, dtype=torch.float64) for h, w in [(12, 20), (6, 10)]]
    query, query_pos = torch.randn(b, q, c, dtype=torch.float64), torch.randn(b, q, c, dtype=torch.float64)
    with torch.no_grad():
        new = sca(query, query_pos, feats, views)
        ref = rebatched_cross_attention(sca, query, query_pos, feats, ref_cam.double(), kept)
    assert torch.allclose(new, ref, atol=1e-12, rtol=0)


def test_the_encoder_reports_its_dropped_views_and_the_cap_is_checked() -> None:
    """The encoder's :meth:`encode` counts the views its cap drops over all frames (none at the default on
    the nuScenes-like rig, some with a tiny cap, where the BEV changes), and max_visible_share outside
    (0, 1] is a ConfigError naming it."""
    image_hw = (64, 112)
    rig = rig_img_from_ego(image_hw)
    feats = [torch.randn(1, 2, 6, 32, 8, 14), torch.randn(1, 2, 6, 32, 4, 7)]
    proj, past = rig.expand(1, 2, 6, 4, 4), torch.eye(4).expand(1, 2, 4, 4)
    torch.manual_seed(0)
    enc = small_encoder(bev_shape=(32, 32), bev_range_m=(-32.0, 32.0, -32.0, 32.0)).eval()
    with torch.no_grad():
        full = enc.forward_step(feats, proj, past, image_hw)
        enc.max_visible_cells = 100
        capped = enc.forward_step(feats, proj, past, image_hw)
    ref, visible = enc.project_pillars(rig[None], image_hw)
    counts = visible.any(-1).sum(-1)[0]  # (N_v,): one frame
    assert int(full.dropped_views) == 0 and torch.allclose(full.visible_share, counts.max() / 1024.0)
    assert 0.2 < float(full.visible_share) <= enc.max_visible_share
    assert int(capped.dropped_views) == 2 * int((counts - 100).clamp(min=0).sum()) > 0
    assert not torch.allclose(capped.bev, full.bev, atol=1e-4)
    for bad in (0.0, 1.5, float("nan")):
        with pytest.raises(ConfigError, match="max_visible_share"):
            small_encoder(max_visible_share=bad)
