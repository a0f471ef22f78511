"""BEV rotation augmentation (`data.bev_rotation`): hand-computed box and point turns, the
rotated sample seeing the same world (projections, past poses, map), and its option handling.

Runs on the tiny synthetic world of the session fixture ``tiny_synth_root``.
"""

from __future__ import annotations

import math

import numpy as np
import pytest
import shapely
from shapely.geometry import Point

from pipkit.data.bev_rotation import BevRotation, rotate_boxes, rotate_cameras, rotate_xy, yaw_se3
from pipkit.data.dataset import NuScenesDataset
from pipkit.data.index import IndexConfig, MapFiles, build_index, load_index
from pipkit.data.map_vectors import map_geometry
from pipkit.errors import ConfigError

H, W = 64, 112


@pytest.fixture(scope="module")
def index(tiny_synth_root, tmp_path_factory):
    path, _ = build_index(IndexConfig(root=str(tiny_synth_root)), tmp_path_factory.mktemp("rot-cache"))
    return load_index(path)


@pytest.mark.parametrize(
    ("box", "yaw_deg", "expected"),
    [
        # ahead 10 m, heading and moving +x at 5 m/s; a quarter turn left puts it 10 m to the left, heading +y
        ([10, 0, 1.0, 2, 4, 1.5, 0.0, 5, 0], 90, [0, 10, 1.0, 2, 4, 1.5, math.pi / 2, 0, 5]),
        # behind-left (-3, 4) facing -y, moving (1, -2): a half turn negates x, y and the velocity, yaw -pi/2 -> pi/2
        ([-3, 4, 0.0, 1, 1, 1, -math.pi / 2, 1, -2], 180, [3, -4, 0.0, 1, 1, 1, math.pi / 2, -1, 2]),
        # yaw 3.0 rad turned by 60 deg passes pi: wrapped to 3.0 + pi/3 - 2 pi
        ([0, 0, 0, 1, 1, 1, 3.0, 0, 0], 60, [0, 0, 0, 1, 1, 1, 3.0 + math.pi / 3 - 2 * math.pi, 0, 0]),
    ],
    ids=["quarter-turn", "half-turn", "yaw-wraps"],
)
def test_rotate_boxes_hand_cases(box, yaw_deg, expected) -> None:
    """Centre and velocity turn about the origin, z and size stay, yaw adds the turn wrapped to [-pi, pi)."""
    out = rotate_boxes(np.array([box], np.float64), math.radians(yaw_deg))
    np.testing.assert_allclose(out[0], expected, atol=1e-9)


def _pixel(img_from_ego: np.ndarray, xyz: np.ndarray) -> np.ndarray:
    uvd = img_from_ego.astype(np.float64) @ np.array([*xyz, 1.0])
    return uvd[:2] / uvd[2]


def test_rotated_cameras_and_past_poses_see_the_same_world(index) -> None:
    """A point of the current ego frame, turned by the rotation, projects through the rotated
    img_from_ego of every history frame (reached through the rotated ego_from_past) onto the same
    pixel as the unturned point does through the original ones: the images need no change."""
    ds = NuScenesDataset(index, "train", image_size=(H, W))
    s = ds[len(ds) - 1]
    proj, past = s.img_from_ego.numpy(), s.ego_from_past.numpy()
    yaw = math.radians(37.0)
    proj_r, past_r = rotate_cameras(proj, past, yaw)
    assert proj_r.dtype == proj.dtype and past_r.dtype == past.dtype
    rot = yaw_se3(yaw)
    checked = 0
    for xyz in ([12.0, 1.0, 0.5], [-8.0, 6.0, 1.0], [3.0, -15.0, 0.0]):
        p = np.array([*xyz, 1.0])
        for t in range(proj.shape[0]):
            in_past = np.linalg.inv(past[t].astype(np.float64)) @ p
            in_past_r = np.linalg.inv(past_r[t].astype(np.float64)) @ (rot @ p)
            for v in range(proj.shape[1]):
                depth = (proj[t, v].astype(np.float64) @ in_past)[2]
                if depth <= 0.5:
                    continue
                np.testing.assert_allclose(_pixel(proj_r[t, v], in_past_r[:3]), _pixel(proj[t, v], in_past[:3]),
                                           atol=1e-3)
                checked += 1
    assert checked >= 3 * proj.shape[0]


def test_rotated_sample_turns_the_gt_and_revectorizes_the_map(index) -> None:
    """With data.bev_rotation the item's boxes and futures are the index's turned by meta's
    bev_rotation_rad; its map lies inside the map range and on the map's own lines once taken to
    the global frame through meta's (rotated) global_from_ego; with 0 the item is the index's."""
    ds = NuScenesDataset(index, "train", image_size=(H, W), bev_rotation={"max_deg": 45.0}, seed=5)
    plain = NuScenesDataset(index, "train", image_size=(H, W))
    item = len(ds) // 2
    rec = ds.records[item]
    s, p = ds[item], plain[item]
    yaw = s.meta["bev_rotation_rad"]
    assert p.meta["bev_rotation_rad"] == 0.0 and 0.0 < abs(yaw) <= math.radians(45.0)
    np.testing.assert_allclose(p.gt_map_pts.numpy(), rec["gt_map_pts"])
    np.testing.assert_allclose(s.gt_boxes.numpy(), rotate_boxes(rec["gt_boxes"], yaw), atol=1e-5)
    np.testing.assert_allclose(s.gt_future.numpy(), rotate_xy(rec["gt_future"], yaw), atol=1e-5)
    np.testing.assert_array_equal(s.gt_labels.numpy(), p.gt_labels.numpy())
    x_min, x_max, y_min, y_max = index.config["map_range_m"]
    pts = s.gt_map_pts.numpy()
    assert len(pts) > 0 and pts.shape[1:] == tuple(rec["gt_map_pts"].shape[1:])
    assert (pts[..., 0] >= x_min).all() and (pts[..., 0] <= x_max).all()
    assert (pts[..., 1] >= y_min).all() and (pts[..., 1] <= y_max).all()
    global_from_rotated = np.array(s.meta["global_from_ego"])
    np.testing.assert_allclose(global_from_rotated, rec["global_from_ego"][-1] @ yaw_se3(yaw).T, atol=1e-9)
    geometry = map_geometry(MapFiles(ds.root)(rec["location"]))
    dividers = shapely.union_all(geometry._geoms["road_divider"] + geometry._geoms["lane_divider"])
    road = shapely.union_all(geometry._geoms["road_segment"] + geometry._geoms["lane"]).boundary
    for pts_i, label in zip(pts, s.gt_map_labels.numpy(), strict=True):
        if label == 1:
            continue  # crossings: closed rings of a union clipped to the patch
        lines = dividers if label == 0 else road
        xy_global = (global_from_rotated[:2, :2] @ pts_i.T).T + global_from_rotated[:2, 3]
        far = [float(lines.distance(Point(*q))) for q in xy_global]
        assert max(far) < 0.05, (label, max(far))


def test_rotation_draws_repeat_per_seed_and_vary_per_item(index) -> None:
    """Two datasets of the same seed draw the same yaw per item; the items' yaws differ and stay in range."""
    a = NuScenesDataset(index, "train", image_size=(H, W), bev_rotation={"max_deg": 30.0}, seed=11)
    b = NuScenesDataset(index, "train", image_size=(H, W), bev_rotation={"max_deg": 30.0}, seed=11)
    yaws_a = [a[i].meta["bev_rotation_rad"] for i in range(4)]
    yaws_b = [b[i].meta["bev_rotation_rad"] for i in range(4)]
    assert yaws_a == yaws_b and len(set(yaws_a)) == 4
    assert all(abs(y) <= math.radians(30.0) for y in yaws_a)


def test_only_the_train_split_is_rotated(tiny_synth_root, tmp_path) -> None:
    """PIPData passes bev_rotation to the train dataset only: val (the fit loop, eval, predict) is not turned."""
    from pipkit.data.datamodule import PIPDataModule

    dm = PIPDataModule(root=str(tiny_synth_root), cache_dir=str(tmp_path), image_size=(H, W),
                       bev_rotation={"max_deg": 20.0, "share": 0.5})
    dm.prepare_data()
    dm.setup("fit")
    assert dm.datasets["train"].bev_rotation == BevRotation(max_deg=20.0, share=0.5)
    assert not dm.datasets["val"].bev_rotation.enabled
    assert next(iter(dm.val_dataloader())).meta[0]["bev_rotation_rad"] == 0.0


@pytest.mark.parametrize(
    ("share", "turned"), [(0.0, 0), (1.0, 40), (0.5, None)], ids=["share-0-none", "share-1-all", "share-half-some"]
)
def test_share_of_turned_samples(share: float, turned: int | None) -> None:
    """share 0 turns no draw, 1 every draw, 0.5 some and not all (40 seeded draws)."""
    rng = np.random.default_rng(0)
    rotation = BevRotation(max_deg=30.0, share=share)
    yaws = [rotation.draw_rad(rng) for _ in range(40)]
    count = sum(y != 0.0 for y in yaws)
    assert count == turned if turned is not None else 5 < count < 35
    assert all(abs(y) <= math.radians(30.0) for y in yaws)


@pytest.mark.parametrize(
    ("bad", "needle"),
    [
        ({"max_deg": -1.0}, r"data.bev_rotation.max_deg must be a number in \[0, 180\], got -1.0"),
        ({"max_deg": 181}, r"data.bev_rotation.max_deg must be a number in \[0, 180\], got 181"),
        ({"max_deg": "left"}, r"data.bev_rotation.max_deg must be a number in \[0, 180\], got 'left'"),
        ({"max_deg": 10.0, "share": 1.5}, r"data.bev_rotation.share must be a number in \[0, 1\], got 1.5"),
        ({"max_deg": True}, r"data.bev_rotation.max_deg must be a number in \[0, 180\], got True"),
        ({"max_degree": 10.0}, r"data.bev_rotation has unknown keys \['max_degree'\]"),
        (30.0, r"data.bev_rotation must be a mapping with keys max_deg, share, warp_images, got 30.0"),
    ],
    ids=["negative", "past-180", "text", "share-past-1", "bool", "unknown-key", "not-a-mapping"],
)
def test_a_bad_rotation_is_named(tiny_synth_root, tmp_path, bad, needle: str) -> None:
    from pipkit.data.datamodule import PIPDataModule

    with pytest.raises(ConfigError, match=needle):
        PIPDataModule(root=str(tiny_synth_root), cache_dir=str(tmp_path), bev_rotation=bad)
