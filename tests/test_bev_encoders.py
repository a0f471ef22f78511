"""The lss (Lift-Splat-Shoot) and ipm (inverse perspective mapping) BEV encoders: the BEVEncoder
contract, configs, argument checks, gradients, where camera features land in the BEV (nuScenes-like
rig), history alignment, and a tiny PIP trained one step with each."""

from __future__ import annotations

import inspect
import math

import pytest
import torch
from omegaconf import OmegaConf

# The registry imports its built-in modules lazily; these two may not be listed there yet.
import pipkit.models.bev.ipm  # noqa: F401
import pipkit.models.bev.lss  # noqa: F401
from pipkit import registry
from pipkit.bases import BEVEncoder
from pipkit.commands.build import build_module
from pipkit.config import compose
from pipkit.data.types import collate_samples
from pipkit.errors import ConfigError
from pipkit.geometry import rig_img_from_ego as _rig
from pipkit.models.bev.grid import ego_xy_to_cell, project_to_images
from pipkit.models.bev.ipm import IPMEncoder
from pipkit.models.bev.lss import LSSEncoder, frustum_points_ego
from test_pip import TINY, sample  # the tiny PIP of tests/test_pip.py (tests/ is on sys.path, as for helpers)

ENCODERS = {"lss": LSSEncoder, "ipm": IPMEncoder}
FRONT, FRONT_RIGHT, FRONT_LEFT, BACK, BACK_LEFT, BACK_RIGHT = range(6)
C = 8
# 2 m cells with centres on odd metres; deliberately not square, so a swapped x / y is caught
GRID_SHAPE, GRID_RANGE = (32, 24), (-32.0, 32.0, -24.0, 24.0)
FINE_HW, FINE_STRIDE = (128, 224), 4  # fine features: a one-pixel feature maps to one 2 m cell


pytestmark = pytest.mark.usefixtures("one_thread")


def rig(image_hw: tuple[int, int]) -> torch.Tensor:
    """``(6, 4, 4)`` img_from_ego of the nuScenes-like rig at ``image_hw``."""
    return torch.from_numpy(_rig(image_hw))


def se2(x: float, y: float, yaw_deg: float) -> torch.Tensor:
    c, s = math.cos(math.radians(yaw_deg)), math.sin(math.radians(yaw_deg))
    m = torch.eye(4)
    m[:2, :2] = torch.tensor([[c, -s], [s, c]])
    m[0, 3], m[1, 3] = x, y
    return m


def make_inputs(b: int, t_h: int, image_hw: tuple[int, int], stride: int, c: int = C, seed: int = 0):
    """Random features of one level, the rig for every frame, an ego driving forward and turning."""
    gen = torch.Generator().manual_seed(seed)
    feats = [
        torch.randn(
            b, t_h, 6, c, math.ceil(image_hw[0] / stride), math.ceil(image_hw[1] / stride), generator=gen
        )
    ]
    img_from_ego = rig(image_hw).expand(b, t_h, 6, 4, 4).clone()
    poses = [se2(-4.0 * (t_h - 1 - t), 0.3 * (t_h - 1 - t), -5.0 * (t_h - 1 - t)) for t in range(t_h)]
    return feats, img_from_ego, torch.stack(poses).expand(b, t_h, 4, 4).clone()


def small(name: str, **kw) -> LSSEncoder | IPMEncoder:
    args = dict(embed_dims=C, bev_shape=GRID_SHAPE, bev_range_m=GRID_RANGE, num_layers=2)
    if name == "lss":
        args.update(context_channels=C, depth_bins_m=(1.0, 40.0, 1.0))
    args.update(kw)
    return ENCODERS[name](**args)


def cell_of(x: float, y: float) -> tuple[int, int]:
    row, col = ego_xy_to_cell(torch.tensor([x, y]), GRID_SHAPE, GRID_RANGE).round().long().tolist()
    return row, col


def one_pixel_features(point_xyz: tuple[float, float, float], camera: int, vector: torch.Tensor):
    """Zero features ``(1, 6, C, h, w)`` (FINE_HW at FINE_STRIDE) but ``vector`` at the feature pixel of
    ``camera`` that the ego point projects into; also returns the point's depth in that camera."""
    mats = rig(FINE_HW)
    uv, visible = project_to_images(torch.tensor([point_xyz]), mats[None], FINE_HW)
    assert visible[0, camera, 0], "the test point must be seen by the camera"
    h, w = FINE_HW[0] // FINE_STRIDE, FINE_HW[1] // FINE_STRIDE
    col, row = int(uv[0, camera, 0, 0] * w), int(uv[0, camera, 0, 1] * h)
    feats = torch.zeros(1, 6, C, h, w)
    feats[0, camera, :, row, col] = vector
    depth = float((mats[camera] @ torch.tensor([*point_xyz, 1.0]))[2])
    return feats, mats[None], depth, (row, col)


def force_depth(enc: LSSEncoder, depth_m: float) -> None:
    """Make the depth head output a one-hot at the bin centred on ``depth_m`` and the context head the
    identity of the features (so zero features splat nothing)."""
    k = int(torch.argmin((enc.depths_m - depth_m).abs()))
    assert abs(float(enc.depths_m[k]) - depth_m) < 1e-4, "the bins must have a centre at depth_m"
    d = enc.num_depth_bins
    with torch.no_grad():
        enc.depth_head.weight.zero_()
        enc.depth_head.bias.fill_(-40.0)
        enc.depth_head.bias[k] = 40.0
        enc.depth_head.bias[d:] = 0.0
        enc.depth_head.weight[d:, :, 0, 0] = torch.eye(C)


# --------------------------------------------------------------------------------- contract
@pytest.mark.parametrize("name", sorted(ENCODERS))
def test_output_contract_through_the_registry(name: str) -> None:
    """conf/model/bev_encoder/<name>.yaml holds exactly the constructor's arguments, follows
    model.embed_dims, builds through the registry, and the encoder returns finite (B, C, H_bev, W_bev) for
    T_h = 1 and 3 on a non-square grid over a non-symmetric range, exposing the contract's attributes."""
    cfg = compose(
        "train",
        [
            "model.embed_dims=16",
            f"model/bev_encoder={name}",
            "model.bev_encoder.bev_shape=[12,10]",
            "model.bev_encoder.bev_range_m=[-20.0,40.0,-16.0,16.0]",
        ],
    )
    node = OmegaConf.to_container(cfg.model.bev_encoder, resolve=True)
    params = [p for p in inspect.signature(ENCODERS[name].__init__).parameters if p != "self"]
    assert sorted(k for k in node if k != "name") == sorted(params)
    enc = registry.build("bev_encoder", node).eval()
    assert isinstance(enc, ENCODERS[name]) and isinstance(enc, BEVEncoder)
    assert enc.bev_channels == 16 and enc.bev_shape == (12, 10)
    assert enc.bev_range_m == (-20.0, 40.0, -16.0, 16.0)
    for t_h in (1, 3):
        feats, img_from_ego, ego_from_past = make_inputs(2, t_h, (64, 112), 16, c=16)
        with torch.no_grad():
            out = enc(feats, img_from_ego, ego_from_past, (64, 112))
        assert out.shape == (2, 16, 12, 10) and torch.isfinite(out).all()
        assert out.abs().sum() > 0


@pytest.mark.parametrize("name", sorted(ENCODERS))
def test_gradients_reach_every_parameter(name: str) -> None:
    """T_h = 2: every parameter and the current frame's features get a nonzero gradient; the history
    frame's features get one only where the encoder fuses history (lss: temporal, ipm: not)."""
    torch.manual_seed(0)
    enc = small(name, bev_shape=(10, 12), bev_range_m=(-30.0, 30.0, -30.0, 30.0)).train()
    feats, img_from_ego, ego_from_past = make_inputs(2, 2, (64, 112), 8)
    feats = [f.requires_grad_(True) for f in feats]
    out = enc(feats, img_from_ego, ego_from_past, (64, 112))
    (out * torch.randn_like(out)).sum().backward()
    for pname, p in enc.named_parameters():
        assert p.grad is not None and p.grad.abs().sum() > 0, pname
    assert feats[0].grad[:, 1].abs().sum() > 0
    assert (feats[0].grad[:, 0].abs().sum() > 0) == (name == "lss")
    assert enc.history_grad == (name == "lss")


def test_bad_arguments_name_the_argument() -> None:
    """Invalid constructor arguments are ValueErrors naming the argument; a feature level or channel
    count the backbone does not deliver is a ConfigError naming the config key."""
    bad = [
        ("lss", dict(depth_bins_m=(10.0, 5.0, 1.0)), "depth_bins_m"),
        ("lss", dict(depth_bins_m=(1.0, 5.0)), "depth_bins_m"),
        ("lss", dict(z_range_m=(3.0, -5.0)), "z_range_m"),
        ("lss", dict(context_channels=0), "context_channels"),
        ("ipm", dict(heights_m=[]), "heights_m"),
        ("ipm", dict(bev_range_m=(10.0, -10.0, -5.0, 5.0)), "bev_range_m"),
        ("ipm", dict(bev_shape=(0, 8)), "bev_shape"),
        ("lss", dict(num_layers=0), "num_layers"),
        ("ipm", dict(dropout=1.0), "dropout"),
        ("lss", dict(feature_level=-1), "feature_level"),
    ]
    for name, kw, needle in bad:
        with pytest.raises(ValueError, match=needle):
            small(name, **kw)
    feats, img_from_ego, ego_from_past = make_inputs(1, 1, (64, 112), 16)
    with pytest.raises(ConfigError, match="feature_level=1 but got 1 feature levels"):
        small("ipm", feature_level=1)(feats, img_from_ego, ego_from_past, (64, 112))
    feats, img_from_ego, ego_from_past = make_inputs(1, 1, (64, 112), 16, c=C + 1)
    with pytest.raises(ConfigError, match="out_channels must equal"):
        small("lss")(feats, img_from_ego, ego_from_past, (64, 112))


# --------------------------------------------------------------------------------- geometry
CASES = [((13.0, -3.0), FRONT), ((-11.0, 5.0), BACK), ((3.0, 13.0), FRONT_LEFT)]
CASE_IDS = ["front_13_-3", "back_-11_5", "front_left_3_13"]


def test_frustum_points_project_back_to_their_pixels() -> None:
    """inv(img_from_ego) @ (u d, v d, d, 1) gives ego points that img_from_ego projects back to the
    feature pixel centres (pixel-edge convention) at depth d, for every camera of the rig."""
    hw, (h, w) = (64, 112), (8, 14)
    mats = rig(hw)[None]
    depths = torch.tensor([2.0, 7.5, 30.0])
    pts = frustum_points_ego(mats, depths, (h, w), hw)  # (1, 6, D, h, w, 3)
    assert pts.shape == (1, 6, 3, h, w, 3)
    homo = torch.cat([pts, torch.ones_like(pts[..., :1])], -1)
    cam = torch.einsum("nvij,nvdhwj->nvdhwi", mats, homo)
    assert torch.allclose(cam[..., 2], depths.view(1, 1, 3, 1, 1).expand_as(cam[..., 2]), atol=1e-4)
    u = cam[..., 0] / cam[..., 2]
    v = cam[..., 1] / cam[..., 2]
    assert torch.allclose(u[0, 2, 1, 0, :], (torch.arange(w) + 0.5) * hw[1] / w, atol=1e-3)
    assert torch.allclose(v[0, 4, 2, :, 3], (torch.arange(h) + 0.5) * hw[0] / h, atol=1e-3)
    # the front camera looks along +x: its points 7.5 m deep are 7.5 m ahead of the camera (x = 1.70)
    assert torch.allclose(pts[0, FRONT, 1, ..., 0], torch.full((h, w), 1.70 + 7.5), atol=1e-4)


@pytest.mark.parametrize(("point", "camera"), CASES, ids=CASE_IDS)
def test_ipm_puts_a_camera_feature_in_the_cell_of_its_ground_point(point, camera) -> None:
    """A feature vector at the pixel where ego ground point (x, y, 0) projects (zeros elsewhere) lands,
    before the BEV conv, in the cell containing (x, y) and only there (nothing in the x/y-transposed
    cell); the cell holds a positive multiple of the vector (its bilinear weight, averaged over the
    cameras that see the cell)."""
    vec = torch.tensor([1.0, -2.0, 3.0, 0.5, 0.0, 1.5, -1.0, 2.0])
    feats, mats, _, _ = one_pixel_features((*point, 0.0), camera, vec)
    enc = small("ipm").eval()
    with torch.no_grad():
        lifted = enc.lift(feats, mats, FINE_HW)[0]  # (C, H_bev, W_bev)
    assert lifted.shape == (C, *GRID_SHAPE)
    r, c = cell_of(*point)
    rt, ct = cell_of(point[1], point[0])
    assert (rt, ct) != (r, c) and 0 <= rt < GRID_SHAPE[0] and 0 <= ct < GRID_SHAPE[1]
    scale = float(lifted[0, r, c])
    assert scale > 0.1
    assert torch.allclose(lifted[:, r, c], scale * vec, atol=1e-5)
    assert lifted[:, rt, ct].abs().max() == 0.0
    rest = lifted.abs().sum(0)
    rest[r, c] = 0.0
    assert rest.max() == 0.0, torch.nonzero(rest)


@pytest.mark.parametrize(("point", "camera"), CASES, ids=CASE_IDS)
def test_lss_splats_a_feature_at_its_true_depth_into_the_cell_of_the_point(point, camera) -> None:
    """With the depth distribution forced to a one-hot at the true depth of ego ground point (x, y, 0),
    the feature at its pixel is splatted, whole, into the cell containing (x, y) and nowhere else (not
    into the x/y-transposed cell)."""
    vec = torch.tensor([1.0, -2.0, 3.0, 0.5, 0.0, 1.5, -1.0, 2.0])
    feats, mats, depth, _ = one_pixel_features((*point, 0.0), camera, vec)
    enc = small("lss", depth_bins_m=(depth - 5.5, depth + 4.5, 1.0)).eval()
    force_depth(enc, depth)
    with torch.no_grad():
        lifted = enc.lift(feats, mats, FINE_HW)[0]
    r, c = cell_of(*point)
    rt, ct = cell_of(point[1], point[0])
    assert torch.allclose(lifted[:, r, c], vec, atol=1e-5)
    assert lifted[:, rt, ct].abs().max() < 1e-6  # the forced softmax leaves ~1e-35 in the other bins
    rest = lifted.abs().sum(0)
    rest[r, c] = 0.0
    assert rest.max() < 1e-6


def test_lss_drops_points_outside_the_range_and_the_height_band() -> None:
    """A feature whose depth puts it beyond the BEV range, or above z_range_m (a sky pixel at the top
    of the image), is not splatted: the lifted BEV is (numerically) all zeros; the same feature at a depth inside the
    range and band is."""
    vec = torch.ones(C)
    feats, mats, depth, _ = one_pixel_features((13.0, -3.0, 0.0), FRONT, vec)
    enc = small("lss", depth_bins_m=(0.5, 60.5, 1.0)).eval()  # bin centres on whole metres
    force_depth(enc, round(depth))
    with torch.no_grad():
        assert enc.lift(feats, mats, FINE_HW).abs().sum() > 0
        force_depth(enc, 50.0)  # 51.7 m ahead: beyond x_max = 32
        assert enc.lift(feats, mats, FINE_HW).abs().max() < 1e-6
        sky = torch.zeros_like(feats)
        sky[0, FRONT, :, 0, 28] = vec  # top row, centre column: ~ 20 m deep, z ~ 1.55 + 20 * 62 / 180 m
        force_depth(enc, 20.0)
        pts = frustum_points_ego(mats, torch.tensor([20.0]), sky.shape[-2:], FINE_HW)[0, FRONT, 0, 0, 28]
        assert pts[2] > enc.z_range_m[1] and abs(float(pts[1])) < GRID_RANGE[3]  # x, y in range, z not
        assert enc.lift(sky, mats, FINE_HW).abs().max() < 1e-6


def test_ipm_averages_over_the_cameras_that_see_a_cell_and_masks_the_others() -> None:
    """With camera k's features all equal to k + 1, each cell away from image borders holds the mean
    of k + 1 over the cameras that see its ground point (not a sum: cells seen by two cameras exist),
    and 0 where none sees it; cells behind a camera are masked even where dividing by their negative
    depth would put them inside that camera's image (checked with a rig of six front cameras)."""
    hw, stride = (64, 112), 8
    h, w = hw[0] // stride, hw[1] // stride
    enc = small("ipm").eval()
    mats = rig(hw)[None]
    feats = torch.arange(1.0, 7.0).view(1, 6, 1, 1, 1).expand(1, 6, C, h, w).contiguous()
    with torch.no_grad():
        lifted = enc.lift(feats, mats, hw)[0, 0].flatten()  # (Q,)
    uv, visible = enc.project_cells(mats, hw)  # (1, 6, Q, 2), (1, 6, Q)
    seen = visible[0].float()
    expected = (seen * torch.arange(1.0, 7.0)[:, None]).sum(0) / seen.sum(0).clamp(min=1)
    margin = 0.6 / torch.tensor([w, h])
    clear = (((uv[0] > margin) & (uv[0] < 1 - margin)).all(-1) | ~visible[0]).all(0)  # (Q,)
    count = seen.sum(0)
    assert (count[clear] == 2).any() and (count[clear] == 0).any() and (count[clear] == 1).any()
    assert torch.allclose(lifted[clear], expected[clear], atol=1e-5)
    assert (lifted[count == 0] == 0).all()

    fronts = mats[:, [FRONT] * 6]
    with torch.no_grad():
        lifted = enc.lift(torch.ones(1, 6, C, h, w), fronts, hw)[0, 0]
    centres = torch.stack(
        torch.meshgrid(
            *[GRID_RANGE[2 * a] + 1.0 + 2.0 * torch.arange(n) for a, n in enumerate(GRID_SHAPE)],
            indexing="ij",
        ),
        -1,
    )  # (H_bev, W_bev, 2) ego x, y of the 2 m cells
    behind = centres[..., 0] < 1.70  # the front camera sits at x = 1.70
    homo = torch.cat([centres, torch.zeros_like(centres[..., :1]), torch.ones_like(centres[..., :1])], -1)
    cam = torch.einsum("ij,hwj->hwi", fronts[0, 0], homo)
    naive = cam[..., :2] / cam[..., 2:3] / torch.tensor([hw[1], hw[0]])
    fooled = behind & ((naive > 0) & (naive < 1)).all(-1)
    assert fooled.sum() > 10  # without the depth mask these cells would read the image
    assert lifted[behind].abs().max() == 0.0 and lifted[~behind].max() > 0.5


# --------------------------------------------------------------------------------- history
def test_lss_history_is_warped_into_the_current_ego_frame() -> None:
    """T_h = 2, the ego moved 4 m forward and 2 m right since frame 0 (frame 0's ego is at (-4, 2) in the
    current one): a feature splatted at world point W in frame 0 (W = (17, -5) there) appears in the history half of the fused BEV at W's current
    cell (13, -3); the current half stays empty (its features are zero); the output depends on history."""
    vec = torch.tensor([1.0, -2.0, 3.0, 0.5, 0.0, 1.5, -1.0, 2.0])
    feats0, mats, depth, _ = one_pixel_features((17.0, -5.0, 0.0), FRONT, vec)
    enc = small("lss", depth_bins_m=(depth - 5.5, depth + 4.5, 1.0)).eval()
    force_depth(enc, depth)
    feats = [torch.stack([feats0, torch.zeros_like(feats0)], dim=1)]  # (1, 2, 6, C, h, w)
    img_from_ego = mats[:, None].expand(1, 2, 6, 4, 4)
    ego_from_past = torch.stack([se2(-4.0, 2.0, 0.0), torch.eye(4)])[None]  # frame 0's ego in the current
    with torch.no_grad():
        fused = enc.lift_frames(feats, img_from_ego, ego_from_past, FINE_HW)[0]
    assert fused.shape == (2 * C, *GRID_SHAPE)
    assert fused[:C].abs().max() == 0.0
    r, c = cell_of(13.0, -3.0)
    assert torch.allclose(fused[C:, r, c], vec, atol=1e-4)
    rest = fused[C:].abs().sum(0)
    rest[r, c] = 0.0
    assert rest.max() < 1e-4
    with torch.no_grad():
        one = enc(feats, img_from_ego, ego_from_past, FINE_HW)
        alone = enc([f[:, 1:] for f in feats], img_from_ego[:, 1:], ego_from_past[:, 1:], FINE_HW)
    assert not torch.allclose(one, alone)


def test_history_grad_off_gives_the_same_bev_without_history_gradients() -> None:
    """lss with history_grad=False computes the same BEV, every parameter still gets a gradient, the
    history features get none; ipm (temporal off) ignores the history features altogether."""
    torch.manual_seed(0)
    feats, img_from_ego, ego_from_past = make_inputs(1, 2, (64, 112), 8)
    feats = [f.requires_grad_(True) for f in feats]
    enc = small("lss").eval()
    with torch.no_grad():
        full = enc(feats, img_from_ego, ego_from_past, (64, 112))
    enc.history_grad = False
    out = enc(feats, img_from_ego, ego_from_past, (64, 112))
    assert torch.allclose(out, full, atol=1e-6)
    (out * torch.randn_like(out)).sum().backward()
    assert all(p.grad is not None and p.grad.abs().sum() > 0 for p in enc.parameters())
    assert feats[0].grad[:, 0].abs().sum() == 0 and feats[0].grad[:, 1].abs().sum() > 0

    ipm = small("ipm").eval()
    other = [f.detach().clone() for f in feats]
    other[0][:, 0] = torch.randn_like(other[0][:, 0])
    with torch.no_grad():
        a = ipm([f.detach() for f in feats], img_from_ego, ego_from_past, (64, 112))
        b = ipm(other, img_from_ego, ego_from_past, (64, 112))
    assert torch.equal(a, b) and not ipm.history_grad


@pytest.mark.parametrize("name", sorted(ENCODERS))
def test_forward_with_history_warps_the_previous_frames_own_bev(name: str) -> None:
    """The default forward_with_history (lss, ipm): the BEV is forward's; the history is the encoder's BEV of
    frame T_h-2 alone warped by its pose: with the ego 4 m back and 2 m to the left then, the previous BEV's
    cell of ego point (x, y) lands at the current cell of (x - 4, y + 2); with T_h = 1 it is the BEV itself."""
    torch.manual_seed(0)
    enc = small(name).eval()
    feats, img_from_ego, _ = make_inputs(1, 2, (64, 112), 8)
    ego_from_past = torch.stack([se2(-4.0, 2.0, 0.0), torch.eye(4)])[None]
    with torch.no_grad():
        bev, history = enc.forward_with_history(feats, img_from_ego, ego_from_past, (64, 112))
        assert torch.equal(bev, enc(feats, img_from_ego, ego_from_past, (64, 112)))
        prev = enc([f[:, :1] for f in feats], img_from_ego[:, :1], torch.eye(4)[None, None], (64, 112))
        one = [f[:, 1:] for f in feats]
        single = enc.forward_with_history(one, img_from_ego[:, 1:], ego_from_past[:, 1:], (64, 112))
    r0, c0 = cell_of(9.0, -5.0)
    r1, c1 = cell_of(5.0, -3.0)
    assert torch.allclose(history[0, :, r1, c1], prev[0, :, r0, c0], atol=1e-4)
    assert torch.equal(single[0], single[1])


# ------------------------------------------------------------------------------ end to end
@pytest.mark.parametrize("name", sorted(ENCODERS))
def test_tiny_pip_trains_a_step_with_the_encoder(name: str) -> None:
    """The tiny PIP of tests/test_pip.py with model/bev_encoder=<name>: the model uses it, the total loss
    is finite and its backward reaches the encoder's parameters."""
    torch.manual_seed(0)
    module = build_module(compose("train", [*TINY, f"model/bev_encoder={name}"]))
    assert isinstance(module.model.bev_encoder, ENCODERS[name])
    batch = collate_samples([sample(0), sample(1)])
    losses = module.criterion(module.model(batch), batch)
    assert torch.isfinite(losses["loss/total"])
    losses["loss/total"].backward()
    for pname, p in module.model.bev_encoder.named_parameters():
        assert p.grad is not None and torch.isfinite(p.grad).all() and p.grad.abs().sum() > 0, pname
