"""Depth supervision of the LSS encoder from LIDAR_TOP points: the targets (pixels, depths, bins), the
loss, the dataset's points in the item's own frame, the model's depth output and the bad options."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest
import torch

from pipkit.data.dataset import NuScenesDataset
from pipkit.data.index import IndexConfig, build_index, load_index
from pipkit.data.lidar_depth import points_in_images, read_lidar_points
from pipkit.data.types import Sample, batch_item, collate_samples
from pipkit.errors import ConfigError, DataError, DataFileError
from pipkit.losses.depth import depth_bin_targets, depth_loss
from pipkit.losses.multitask import MultiTaskLoss
from pipkit.models.bev.lss import LSSEncoder
from pipkit.models.pip import PIP

pytestmark = pytest.mark.usefixtures("one_thread")

K = np.array([[100.0, 0.0, 50.0], [0.0, 100.0, 40.0], [0.0, 0.0, 1.0]])
FRONT = np.array([[0, -1, 0, 0], [0, 0, -1, 0], [1, 0, 0, 0], [0, 0, 0, 1]], dtype=np.float64)  # cam_from_ego
BACK = FRONT @ np.diag([-1.0, -1.0, 1.0, 1.0])  # looking along -x


def _proj(cam_from_ego: np.ndarray) -> np.ndarray:
    out = np.eye(4)
    out[:3, :3] = K
    return out @ cam_from_ego


@pytest.mark.parametrize(
    ("xyz", "expected"),
    [
        ((10.0, 0.0, 0.0), [[0, 50.0, 40.0, 10.0]]),  # straight ahead: the principal point, 10 m deep
        ((10.0, 1.0, 0.5), [[0, 40.0, 35.0, 10.0]]),  # 1 m left, 0.5 m up: u = 50 - 100 / 10, v = 40 - 50 / 10
        ((-5.0, 0.0, 0.0), [[1, 50.0, 40.0, 5.0]]),   # behind: only the back camera, 5 m deep
        ((10.0, 10.0, 0.0), []),                      # u = -50: outside the 100-pixel-wide image
        ((0.2, 0.0, 0.0), []),                        # 0.2 m ahead: nearer than min_depth_m
    ],
    ids=["ahead", "left-up", "behind", "outside", "too-near"],
)
def test_points_in_images_hand_computed(xyz, expected) -> None:
    """A front and a back camera (f = 100 px, principal point (50, 40), 100 x 80 images): each point's rows
    (camera, u, v, depth) by hand."""
    rows = points_in_images(np.array([xyz]), np.stack([_proj(FRONT), _proj(BACK)]), (80, 100), min_depth_m=0.5)
    np.testing.assert_allclose(rows, np.array(expected, dtype=np.float32).reshape(-1, 4), atol=1e-4)


def test_read_lidar_points_round_trip_and_bad_files(tmp_path: Path) -> None:
    """A .pcd.bin of float32 (x, y, z, intensity, ring) records reads back; a missing file or one of 7 floats
    is a DataFileError naming it."""
    pts = np.arange(20, dtype=np.float32).reshape(4, 5)
    good = tmp_path / "sweep.pcd.bin"
    pts.tofile(good)
    np.testing.assert_array_equal(read_lidar_points(good), pts)
    bad = tmp_path / "cut.pcd.bin"
    np.arange(7, dtype=np.float32).tofile(bad)
    with pytest.raises(DataFileError, match=r"cut\.pcd\.bin.*7 floats is not a multiple of 5"):
        read_lidar_points(bad)
    with pytest.raises(DataFileError, match=r"missing\.pcd\.bin"):
        read_lidar_points(tmp_path / "missing.pcd.bin")


def test_depth_bin_targets_keep_the_nearest_point_per_cell() -> None:
    """A 2x2 feature grid over 80 x 100 images (cells of 40 x 50 px), bins [1, 10, 1] (9 bins): two points in
    camera 0's cell (0, 0) at 5.2 and 3.7 m give bin floor(3.7 - 1) = 2; a point at 70 m is past the bins; a
    point at pixel (99.9, 79.9) of camera 1 at 1.0 m is its cell (1, 1), bin 0. The second sample has none."""
    uvd = [torch.tensor([[0, 10.0, 10.0, 5.2], [0, 20.0, 30.0, 3.7], [0, 60.0, 50.0, 70.0], [1, 99.9, 79.9, 1.0]]),
           torch.zeros(0, 4)]
    target, valid = depth_bin_targets(uvd, 2, (2, 2), (80, 100), (1.0, 10.0, 1.0))
    assert target.shape == valid.shape == (2, 2, 2, 2)
    expected_valid = torch.zeros(2, 2, 2, 2, dtype=torch.bool)
    expected_valid[0, 0, 0, 0] = expected_valid[0, 1, 1, 1] = True
    assert torch.equal(valid, expected_valid)
    assert target[0, 0, 0, 0] == 2 and target[0, 1, 1, 1] == 0


def test_depth_loss_is_the_cross_entropy_of_the_scored_cells() -> None:
    """The loss equals the mean cross-entropy over the two scored cells of the case above, sends gradient only
    to their logits, is 0 (with a gradient path) without points, and a bin count that disagrees is named."""
    torch.manual_seed(0)
    logits = torch.randn(2, 2, 9, 2, 2, requires_grad=True)
    uvd = [torch.tensor([[0, 20.0, 30.0, 3.7], [1, 99.9, 79.9, 1.0]]), torch.zeros(0, 4)]
    loss = depth_loss(logits, uvd, (80, 100), (1.0, 10.0, 1.0))
    ce = torch.nn.functional.cross_entropy
    manual = (ce(logits[0, 0, :, 0, 0][None], torch.tensor([2])) + ce(logits[0, 1, :, 1, 1][None], torch.tensor([0]))) / 2
    torch.testing.assert_close(loss, manual)
    loss.backward()
    touched = logits.grad.abs().sum(dim=2) > 0
    assert touched.sum() == 2 and touched[0, 0, 0, 0] and touched[0, 1, 1, 1]
    empty = depth_loss(logits, [torch.zeros(0, 4), torch.zeros(0, 4)], (80, 100), (1.0, 10.0, 1.0))
    assert empty.item() == 0.0 and empty.requires_grad
    with pytest.raises(ValueError, match=r"9 bins, depth_bins_m \[1.0, 10.0, 0.5\] gives 18"):
        depth_loss(logits, uvd, (80, 100), (1.0, 10.0, 0.5))


@pytest.fixture(scope="module")
def index(tiny_synth_root):
    path, _ = build_index(IndexConfig(root=str(tiny_synth_root)), tiny_synth_root.parent / "lidar-depth-cache")
    return load_index(path)


def _ego_points(sample: Sample) -> np.ndarray:
    """The item's depth rows back in its ego frame: ``(P, 3)``."""
    uvd = sample.gt_depth_uvd.numpy().astype(np.float64)
    proj = sample.img_from_ego[-1].numpy().astype(np.float64)
    homo = np.stack([uvd[:, 1] * uvd[:, 3], uvd[:, 2] * uvd[:, 3], uvd[:, 3], np.ones(len(uvd))], axis=1)
    inv = np.linalg.inv(proj[uvd[:, 0].astype(int)])
    return np.einsum("nij,nj->ni", inv, homo)[:, :3]


def _inside_boxes(xyz: np.ndarray, boxes: np.ndarray, margin_m: float) -> np.ndarray:
    """``(P,)`` whether each point lies in some box ``(M, 9)`` grown by ``margin_m``."""
    d = xyz[:, None, :2] - boxes[None, :, :2]
    c, s = np.cos(boxes[:, 6]), np.sin(boxes[:, 6])
    along, across = d[..., 0] * c + d[..., 1] * s, -d[..., 0] * s + d[..., 1] * c
    dz = xyz[:, None, 2] - boxes[None, :, 2]
    return ((np.abs(along) <= boxes[:, 4] / 2 + margin_m) & (np.abs(across) <= boxes[:, 3] / 2 + margin_m)
            & (np.abs(dz) <= boxes[:, 5] / 2 + margin_m)).any(axis=1)


def test_dataset_depth_points_lie_on_the_ground_and_the_boxes(index) -> None:
    """The item's LIDAR_TOP rows, taken back into its ego frame through its own cameras, lie on the synthetic
    world's flat ground (z = 0) or on a GT box: so the sweep was put in the ego frame with the right
    calibration. Every row is inside its image, and the cameras see a few hundred points."""
    ds = NuScenesDataset(index, "train", image_size=(72, 128), lidar_depth=True)
    sample = ds[len(ds) // 2]
    uvd = sample.gt_depth_uvd
    assert uvd.shape[1] == 4 and len(uvd) > 100
    assert (uvd[:, 1] >= 0).all() and (uvd[:, 1] < 128).all() and (uvd[:, 2] >= 0).all() and (uvd[:, 2] < 72).all()
    xyz = _ego_points(sample)
    on_ground = np.abs(xyz[:, 2]) < 0.05
    on_box = _inside_boxes(xyz, sample.gt_boxes.numpy().astype(np.float64), margin_m=0.1)
    assert on_ground.sum() > 50 and (on_ground | on_box).mean() > 0.98


def test_turned_item_sees_the_same_points(index) -> None:
    """The BEV rotation turns the frame and the cameras together, so the turned item's rows (pixels, depths)
    are the unturned item's, while its points in the ego frame are turned by the item's yaw."""
    plain = NuScenesDataset(index, "train", image_size=(72, 128), lidar_depth=True)
    turned = NuScenesDataset(index, "train", image_size=(72, 128), lidar_depth=True,
                             bev_rotation={"max_deg": 40.0, "share": 1.0}, seed=3)
    i = len(plain) // 2
    a, b = plain[i], turned[i]
    yaw = b.meta["bev_rotation_rad"]
    assert abs(yaw) > 1e-3
    torch.testing.assert_close(a.gt_depth_uvd, b.gt_depth_uvd, atol=2e-3, rtol=1e-4)
    c, s = math.cos(yaw), math.sin(yaw)
    xa, xb = _ego_points(a), _ego_points(b)
    np.testing.assert_allclose(xb[:, :2], np.stack([c * xa[:, 0] - s * xa[:, 1], s * xa[:, 0] + c * xa[:, 1]], 1),
                               atol=2e-2)


def test_batch_lists_depth_points_only_when_every_sample_has_them(index) -> None:
    """collate_samples lists gt_depth_uvd, batch_item gives it back, Batch.to keeps it; samples without it
    (data.lidar_depth off) give a batch whose gt_depth_uvd is None."""
    ds = NuScenesDataset(index, "train", image_size=(72, 128), lidar_depth=True)
    batch = collate_samples([ds[0], ds[1]]).to("cpu")
    assert len(batch.gt_depth_uvd) == 2 and torch.equal(batch_item(batch, 1).gt_depth_uvd, ds[1].gt_depth_uvd)
    plain = NuScenesDataset(index, "train", image_size=(72, 128))
    assert plain[0].gt_depth_uvd is None and collate_samples([plain[0]]).to("cpu").gt_depth_uvd is None


def test_dataset_without_sweeps_or_with_a_bad_option_is_refused(index, monkeypatch: pytest.MonkeyPatch) -> None:
    """data.lidar_depth on an index whose samples have no LIDAR_TOP sweep, or not a bool, is a ConfigError."""
    ds = NuScenesDataset(index, "val", image_size=(72, 128))
    for rec in ds.records:
        monkeypatch.setitem(rec, "lidar_filename", None)
    n = len(ds.records)
    with pytest.raises(ConfigError, match=rf"data.lidar_depth=true but {n} of the {n} val samples .* no LIDAR_TOP"):
        NuScenesDataset(index, "val", image_size=(72, 128), lidar_depth=True)
    with pytest.raises(ConfigError, match="data.lidar_depth must be true or false, got 'yes'"):
        NuScenesDataset(index, "train", image_size=(72, 128), lidar_depth="yes")


def _lss(**kw) -> LSSEncoder:
    return LSSEncoder(embed_dims=16, bev_shape=(16, 16), bev_range_m=(-32, 32, -32, 32), depth_bins_m=(1.0, 41.0, 2.0),
                      context_channels=8, num_layers=1, **kw)


def test_lss_depth_output_is_the_lift_s_own_distribution() -> None:
    """With depth_supervision the encoder returns (bev, depth logits (B, N_v, D, h, w)) of the current frame;
    the BEV equals forward()'s, and the softmax of the logits is the distribution the lift splats. Without
    it forward_with_depth is refused."""
    torch.manual_seed(0)
    enc = _lss(depth_supervision=True).eval()
    feats = [torch.randn(2, 2, 6, 16, 6, 11)]
    proj = torch.from_numpy(np.stack([_proj(FRONT)] * 6)).float().expand(2, 2, 6, 4, 4)
    past = torch.eye(4).expand(2, 2, 4, 4)
    bev, logits = enc.forward_with_depth(feats, proj, past, (48, 88))
    assert logits.shape == (2, 6, 20, 6, 11)
    torch.testing.assert_close(bev, enc(feats, proj, past, (48, 88)))
    direct, _ = enc.depth_and_context(feats[0][:, -1].flatten(0, 1))
    torch.testing.assert_close(logits.flatten(0, 1), direct)
    with pytest.raises(NotImplementedError, match="predicts no depth"):
        _lss().forward_with_depth(feats, proj, past, (48, 88))
    with pytest.raises(ValueError, match="depth_supervision must be true or false"):
        _lss(depth_supervision="on")


def _model(depth: bool) -> PIP:
    return PIP(
        backbone={"name": "resnet_lite", "out_channels": 16, "num_levels": 1, "max_stride": 8,
                  "stage_channels": [8, 16, 16, 16], "stem_channels": 8},
        bev_encoder={"name": "lss", "embed_dims": 16, "bev_shape": [16, 16], "bev_range_m": [-32, 32, -32, 32],
                     "depth_bins_m": [1.0, 41.0, 2.0], "context_channels": 8, "num_layers": 1,
                     "depth_supervision": depth},
        det_head=None, map_head={"name": "maptr", "embed_dims": 16, "num_instances": 4, "num_points": 5,
                                 "num_layers": 1, "num_heads": 2, "num_cross_points": 2, "dropout": 0.0},
        map_encoder={"name": "vectornet"}, map_filter={"name": "none"}, traj_decoder=None,
        embed_dims=16, num_cameras=6, num_history_frames=3, num_heads=2,
    )


def test_bev_depth_trains_the_depth_head_and_bad_setups_are_named(index) -> None:
    """A model whose LSS predicts depth returns bev_depth_logits; bev_depth sends gradient into the encoder's
    depth head and the backbone. Weighted without an encoder that predicts depth it is a ConfigError at
    construction; a training batch without depth points is a DataError, an evaluation batch gives no term."""
    torch.manual_seed(0)
    ds = NuScenesDataset(index, "train", image_size=(48, 88), lidar_depth=True)
    batch = collate_samples([ds[0]])
    model = _model(depth=True)
    loss = MultiTaskLoss({"map_cls": 0.0, "bev_depth": 1.0}, model)
    out = model(batch)
    assert out.bev_depth_logits.shape == (1, 6, 20, 6, 11)
    terms = loss(out, batch)
    assert set(terms) == {"loss/bev_depth", "loss_weighted/bev_depth", "loss/total"}
    terms["loss/total"].backward()
    assert model.bev_encoder.depth_head.weight.grad.abs().sum() > 0
    assert all(p.grad is not None for p in model.backbone.parameters() if p.requires_grad)
    assert _model(depth=False)(batch).bev_depth_logits is None
    with pytest.raises(ConfigError, match="loss.weights.bev_depth > 0 needs a bev_encoder that predicts depth"):
        MultiTaskLoss({"bev_depth": 1.0}, _model(depth=False))
    bare = collate_samples([NuScenesDataset(index, "train", image_size=(48, 88))[0]])
    with pytest.raises(DataError, match="no LIDAR_TOP depth points .* set data.lidar_depth=true"):
        loss.train()(model(bare), bare)
    evaluated = MultiTaskLoss({"map_cls": 1.0, "bev_depth": 1.0}, model).eval()(model(bare), bare)
    assert "loss/bev_depth" not in evaluated and "loss/map_cls" in evaluated
